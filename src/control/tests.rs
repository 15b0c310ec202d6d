//! The loop's safety, on a mocked clock, without sleeps.

use std::sync::Arc;
use std::time::Duration;

use proptest::prelude::*;

use super::*;
use crate::rig::{AxisPositions, JoystickState, Target};

const TICK: Duration = Duration::from_nanos(33_333_333);

struct Bench {
    clock: MockClock,
    lp: ControlLoop,
    positions: AxisPositions,
}

impl Bench {
    fn new() -> Self {
        let clock = MockClock::new();
        clock.set(Duration::from_secs(10));
        let mut lp = ControlLoop::new(LoopConfig::default(), Arc::new(clock.clone()));
        lp.request(Request::PolicyLoaded(true)).unwrap();
        let mut b = Self { clock, lp, positions: AxisPositions { translation_mm: 100.0, ..Default::default() } };
        for _ in 0..10 {
            b.step(|_| {}); // the first frames arrive
        }
        b
    }

    /// Inputs as a healthy rig gives them: a fresh frame and telemetry, a
    /// policy proposal for this tick, a replay state, and a pad at rest.
    fn healthy(&self) -> TickInputs {
        let now = self.clock.now();
        TickInputs {
            pad: PadSample { connected: true, ..Default::default() },
            keyboard: JoystickState::ZERO,
            frame_at: Some(now),
            telemetry: Some(Telemetry { positions: self.positions, at: now, rig_fault: false, link_lost: false }),
            proposal: Some(Proposal::one(JoystickState::new(0.2, 0.1, -0.2), self.lp.next_index(), Duration::from_millis(10))),
            replay: Some(JoystickState::new(0.2, 0.0, 0.1)),
        }
    }

    fn step(&mut self, edit: impl FnOnce(&mut TickInputs)) -> TickOutcome {
        self.clock.advance(TICK);
        let mut i = self.healthy();
        edit(&mut i);
        self.lp.tick(&i)
    }

    fn engage(&mut self) {
        self.lp.request(Request::EngageAutonomy { goal: Target::new(4).unwrap(), confirmed: true }).unwrap();
        let o = self.step(|_| {});
        assert_eq!(o.mode, Mode::Autonomous);
        assert_eq!(o.source, CommandSource::Policy);
        assert_eq!(o.command, JoystickState::new(0.2, 0.1, -0.2));
    }
}

fn pad_input() -> impl Strategy<Value = (PadSample, JoystickState)> {
    let axis = prop_oneof![Just(0.0f32), -1.0f32..1.0, Just(f32::NAN)];
    let key = prop_oneof![Just(0.0f32), Just(1.0f32), Just(-1.0f32)];
    (axis.clone(), axis.clone(), axis, any::<bool>(), key.clone(), key.clone(), key).prop_map(|(t, r, k, b, kt, kr, kk)| (PadSample { stick: JoystickState::new(t, r, k), button: b, connected: true }, JoystickState::new(kt, kr, kk)))
}

/// A damaged recording's command (far past full deflection, or NaN) is a
/// fault in replay as a policy's would be: zero in that tick and the replay
/// handed back, never clamped into full speed.
#[test]
fn a_replayed_command_past_full_deflection_ends_the_replay_with_zero() {
    for bad in [JoystickState::new(9_999_999.0, 0.0, 0.0), JoystickState::new(0.2, f32::NAN, 0.0)] {
        let mut b = Bench::new();
        b.lp.request(Request::StartReplay).unwrap();
        let o = b.step(|_| {});
        assert_eq!((o.mode, o.source), (Mode::Replay, CommandSource::Replay));
        let o = b.step(|i| i.replay = Some(bad));
        assert_eq!((o.mode, o.command), (Mode::Manual, JoystickState::ZERO), "{bad:?}: {:?}", o.faults);
        assert!(o.faults.contains(&Fault::ReplayOutOfRange), "{:?}", o.faults);
    }
}

/// A regression overshoots a little: up to the margin it is full deflection
/// (the gate clamps it, autonomy goes on); past it, or not finite, it hands back.
#[test]
fn proposals_a_hair_past_full_deflection_are_clamped_only() {
    let mut b = Bench::new();
    b.engage();
    // Ramp up under the rate limit first, so the clamp alone is seen.
    let mut o = b.step(|_| {});
    for _ in 0..8 {
        o = b.step(|i| i.proposal = i.proposal.map(|p| p.map(|_| JoystickState::new(1.03, -1.04, 0.5))));
    }
    assert_eq!(o.mode, Mode::Autonomous, "{:?}", o.faults);
    assert!(!o.faults.contains(&Fault::PolicyOutOfRange));
    assert_eq!(o.command, JoystickState::new(1.0, -1.0, 0.5));
    // What the DAgger policies propose at full stick is clamped too.
    let mut o = b.step(|_| {});
    for _ in 0..4 {
        o = b.step(|i| i.proposal = i.proposal.map(|p| p.map(|_| JoystickState::new(1.0, -1.0, 1.3))));
    }
    assert_eq!((o.mode, o.command), (Mode::Autonomous, JoystickState::new(1.0, -1.0, 1.0)), "{:?}", o.faults);
    let o = b.step(|i| i.proposal = i.proposal.map(|p| p.map(|_| JoystickState::new(1.6, 0.0, 0.0))));
    assert_eq!((o.mode, o.command), (Mode::Manual, JoystickState::ZERO));
    assert!(o.faults.contains(&Fault::PolicyOutOfRange));
    let mut b = Bench::new();
    b.engage();
    let o = b.step(|i| i.proposal = i.proposal.map(|p| p.map(|_| JoystickState::new(0.0, f32::NAN, 0.0))));
    assert_eq!((o.mode, o.command), (Mode::Manual, JoystickState::ZERO));
}

proptest! {
    #[test]
    fn any_operator_input_during_autonomy_or_replay_takes_over_in_the_same_tick(
        (pad, keys) in pad_input(),
        replay in any::<bool>(),
        warmup in 0usize..20,
    ) {
        let mut b = Bench::new();
        if replay {
            b.lp.request(Request::StartReplay).unwrap();
        } else {
            b.engage();
        }
        for _ in 0..warmup {
            b.step(|_| {});
        }
        let o = b.step(|i| { i.pad = pad; i.keyboard = keys; });
        // The pad's sample is past its dead zone already: anything off zero moved.
        let moved = pad.stick.to_array().iter().any(|v| !v.is_finite() || *v != 0.0) || pad.button || !keys.is_zero();
        if moved {
            prop_assert_eq!(o.command, JoystickState::ZERO);
            prop_assert_eq!(o.mode, Mode::Manual);
            prop_assert!(o.intervention);
            let handed_back = o.events.iter().any(|e| matches!(e, LoopEvent::ModeChanged { to: Mode::Manual, reason: Some(Fault::Override), .. }));
            prop_assert!(handed_back);
            prop_assert_eq!(b.lp.last_reason(), Some(Fault::Override));
        } else {
            prop_assert!(!o.intervention);
            prop_assert_eq!(o.mode, if replay { Mode::Replay } else { Mode::Autonomous });
            prop_assert!(!o.command.is_zero());
        }
    }

    #[test]
    fn no_wrong_number_reaches_the_rig(
        t in prop_oneof![Just(f32::NAN), Just(f32::INFINITY), Just(f32::NEG_INFINITY), -1e6f32..1e6],
        r in prop_oneof![Just(f32::NAN), -5.0f32..5.0],
        k in -3.0f32..3.0,
    ) {
        let mut b = Bench::new();
        b.engage();
        let o = b.step(|i| i.proposal = i.proposal.map(|p| p.map(|_| JoystickState::new(t, r, k))));
        prop_assert!(o.command.is_finite());
        prop_assert!(o.command.to_array().iter().all(|v| v.abs() <= 1.0));
        let m = 1.0 + LoopConfig::default().range_margin;
        let bad = !(t.is_finite() && r.is_finite()) || t.abs() > m || r.abs() > m || k.abs() > m;
        if bad {
            prop_assert_eq!(o.command, JoystickState::ZERO);
            prop_assert_eq!(o.mode, Mode::Manual);
            prop_assert!(o.faults.iter().any(|f| matches!(f, Fault::PolicyNonFinite | Fault::PolicyOutOfRange)));
        }
    }
}

#[test]
fn each_stale_input_gives_zero_and_a_hand_back() {
    type MakeStale = Box<dyn Fn(&mut TickInputs, Duration)>;
    // Each case: the edit, and the ticks it lasts before the fault (the
    // last chunk covers its tick and two more, holding its command).
    let cases: Vec<(&str, Fault, u32, MakeStale)> = vec![
        ("frame", Fault::StaleFrame, 1, Box::new(|i, now| i.frame_at = Some(now - Duration::from_millis(150)))),
        ("proposal", Fault::StaleProposal, 3, Box::new(|i, _| i.proposal.as_mut().unwrap().first_tick -= 3)),
        ("no proposal", Fault::StaleProposal, 3, Box::new(|i, _| i.proposal = None)),
        ("slow policy", Fault::PolicyTooSlow, 1, Box::new(|i, _| i.proposal.as_mut().unwrap().latency = Duration::from_millis(500))),
        ("rig fault", Fault::RigFault, 1, Box::new(|i, _| i.telemetry.as_mut().unwrap().rig_fault = true)),
        ("pad gone", Fault::PadDisconnected, 1, Box::new(|i, _| i.pad.connected = false)),
    ];
    for (name, fault, ticks, edit) in cases {
        let mut b = Bench::new();
        b.engage();
        for k in 1..ticks {
            let now = b.clock.now() + TICK;
            let o = b.step(|i| edit(i, now));
            assert_eq!((o.mode, o.command), (Mode::Autonomous, JoystickState::new(0.2, 0.1, -0.2)), "{name}: tick {k} still holds the last chunk's command");
        }
        let now = b.clock.now() + TICK;
        let o = b.step(|i| edit(i, now));
        assert_eq!(o.command, JoystickState::ZERO, "{name}");
        assert!(o.faults.contains(&fault), "{name}: {:?}", o.faults);
        assert!(o.events.contains(&LoopEvent::Fault(fault)), "{name}");
        let expect = if fault.action() == FaultAction::Stop { Mode::Stopped } else { Mode::Manual };
        assert_eq!(o.mode, expect, "{name}");
        assert_eq!(b.lp.last_reason(), Some(fault), "{name}");
    }
}

#[test]
fn a_stale_frame_in_manual_zeroes_the_command_but_keeps_the_mode() {
    let mut b = Bench::new();
    let o = b.step(|i| i.keyboard = JoystickState::new(1.0, 0.0, 0.0));
    assert_eq!(o.command.translation, 0.25, "rate limited from rest");
    let o = b.step(|i| {
        i.keyboard = JoystickState::new(1.0, 0.0, 0.0);
        i.frame_at = None;
    });
    assert_eq!((o.command, o.mode), (JoystickState::ZERO, Mode::Manual));
}

#[test]
fn the_stop_latches_and_needs_a_re_arm() {
    let mut b = Bench::new();
    b.engage();
    b.lp.request(Request::Stop).unwrap();
    for _ in 0..30 {
        let o = b.step(|i| i.keyboard = JoystickState::new(1.0, 0.0, 0.0));
        assert_eq!((o.mode, o.command), (Mode::Stopped, JoystickState::ZERO));
    }
    assert_eq!(b.lp.request(Request::EngageAutonomy { goal: Target::new(1).unwrap(), confirmed: true }), Err(Refusal::Stopped));
    assert_eq!(b.lp.request(Request::StartReplay), Err(Refusal::Stopped));
    b.lp.request(Request::ReArm).unwrap();
    let o = b.step(|i| i.keyboard = JoystickState::new(1.0, 0.0, 0.0));
    assert_eq!(o.mode, Mode::Manual);
    assert_eq!(o.command.translation, 0.25, "after a stop, motion starts again from zero");
    assert_eq!(b.lp.request(Request::ReArm), Err(Refusal::NotStopped));
}

#[test]
fn link_loss_stops_and_does_not_re_arm_by_itself() {
    let mut b = Bench::new();
    b.engage();
    let o = b.step(|i| i.telemetry = None);
    assert_eq!(o.mode, Mode::Autonomous, "one missed STATUS is within budget");
    let mut last = o;
    for _ in 0..3 {
        last = b.step(|i| i.telemetry = None);
    }
    assert_eq!((last.mode, last.command), (Mode::Stopped, JoystickState::ZERO));
    assert!(last.events.contains(&LoopEvent::Fault(Fault::StaleTelemetry)));
    assert_eq!(b.lp.last_reason(), Some(Fault::StaleTelemetry));
    for _ in 0..10 {
        assert_eq!(b.step(|_| {}).mode, Mode::Stopped, "telemetry back, still stopped");
    }
}

#[test]
fn soft_limits_hold_in_every_mode() {
    let mut b = Bench::new();
    b.positions.translation_mm = 549.6;
    let o = b.step(|i| i.keyboard = JoystickState::new(1.0, 0.0, 0.0));
    assert_eq!(o.command.translation, 0.0);
    assert!(o.faults.contains(&Fault::SoftLimit));
    assert_eq!(o.mode, Mode::Manual, "a soft limit changes no mode");
    b.lp.request(Request::EngageAutonomy { goal: Target::new(2).unwrap(), confirmed: true }).unwrap();
    let o = b.step(|_| {});
    assert_eq!((o.mode, o.command.translation), (Mode::Autonomous, 0.0));
    let o = b.step(|i| i.proposal = i.proposal.map(|p| p.map(|_| JoystickState::new(-0.2, 0.0, 0.0))));
    assert_eq!(o.command.translation, -0.2, "away from the limit is allowed");
}

#[test]
fn autonomy_takes_a_deliberate_act() {
    let clock = MockClock::new();
    let mut lp = ControlLoop::new(LoopConfig::default(), Arc::new(clock.clone()));
    let goal = Target::new(5).unwrap();
    assert_eq!(lp.request(Request::EngageAutonomy { goal, confirmed: false }), Err(Refusal::NotConfirmed));
    assert_eq!(lp.request(Request::EngageAutonomy { goal, confirmed: true }), Err(Refusal::NoPolicy));
    lp.request(Request::PolicyLoaded(true)).unwrap();
    assert_eq!(lp.request(Request::EngageAutonomy { goal, confirmed: true }), Err(Refusal::NoCamera));
    assert!(lp.take_events().iter().all(|e| matches!(e, LoopEvent::Refused(_))));
    assert_eq!(lp.mode(), Mode::Manual);
}

#[test]
fn replay_plays_the_recording_and_ends_in_manual() {
    let mut b = Bench::new();
    b.lp.request(Request::StartReplay).unwrap();
    let o = b.step(|_| {});
    assert_eq!((o.mode, o.source, o.command), (Mode::Replay, CommandSource::Replay, JoystickState::new(0.2, 0.0, 0.1)));
    let o = b.step(|i| i.replay = None);
    assert_eq!((o.mode, o.command), (Mode::Manual, JoystickState::ZERO));
    assert!(!o.intervention, "the end of a recording is not an intervention");
}

#[test]
fn faults_are_reported_when_they_begin() {
    let mut b = Bench::new();
    b.positions.translation_mm = 550.0;
    let mut reports = 0;
    for _ in 0..5 {
        let o = b.step(|i| i.keyboard = JoystickState::new(1.0, 0.0, 0.0));
        assert!(o.faults.contains(&Fault::SoftLimit));
        reports += o.events.iter().filter(|e| matches!(e, LoopEvent::Fault(Fault::SoftLimit))).count();
    }
    assert_eq!(reports, 1);
}
