//! The session with its devices: lockstep runs on a mocked clock (no
//! sleeps in the loop's logic), and short real-time runs for the faults
//! that only time shows (a stall, a frozen camera).

use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use super::core::Request;
use super::faults::Fault;
use super::padio::PadFeed;
use super::pilot::ScriptedPilot;
use super::runtime::{Injections, ReplayTarget, Runtime, Session, SessionConfig};
use super::session::{SessionCommand, TickUpdate};
use crate::devices::pad::{PadAxis, PadButton, PadInput};
use crate::rig::StickKey;
use crate::rig::{Axis, CommandSource, EventKind, JoystickState, Mode, Target};

fn goal() -> Target {
    Target::new(3).unwrap()
}

fn lockstep(pilot: Option<ScriptedPilot>) -> SessionConfig {
    let mut cfg = SessionConfig { lockstep: true, goal: Some(goal()), ..Default::default() };
    cfg.sim.camera.width = 64;
    cfg.sim.camera.height = 64;
    cfg.model_input = 64;
    cfg.pilot = pilot.map(|p| Box::new(p) as Box<dyn super::pilot::Pilot>);
    cfg
}

fn engage(rt: &mut Runtime) -> TickUpdate {
    rt.handle(SessionCommand::Loop(Request::EngageAutonomy { goal: goal(), confirmed: true }));
    rt.step()
}

fn texts(rt: &mut Runtime) -> Vec<String> {
    rt.take_events().into_iter().map(|e| e.text).collect()
}

#[test]
fn lockstep_drives_the_simulated_rig_with_the_pilot_tick_by_tick() {
    let mut rt = Runtime::new(lockstep(Some(ScriptedPilot::constant(JoystickState::new(0.5, 0.0, 0.0))))).unwrap();
    let t0 = rt.clock().now();
    for _ in 0..3 {
        rt.step();
    }
    let u = engage(&mut rt);
    assert_eq!(u.record.mode, Mode::Autonomous);
    assert_eq!(u.record.source, CommandSource::Policy);
    let seq: Vec<f32> = (0..3).map(|_| rt.step().record.commanded.translation).collect();
    assert_eq!(seq, vec![0.5, 0.5, 0.5], "the gate's ramp (0.25 per tick) reached 0.5 on the first autonomous tick");
    assert_eq!(u.record.commanded.translation, 0.25);
    // The mocked clock moved exactly one tick per step.
    let ticks = (rt.clock().now() - t0).as_secs_f64() * rt.loop_config().fps;
    assert!((ticks - 7.0).abs() < 1e-6, "{ticks}");
    let p = rt.step().policy.unwrap();
    assert!(p.kept_up_ticks >= 4, "{p:?}");
}

#[test]
fn the_keyboard_stick_drives_and_the_stop_latches_until_re_armed() {
    let mut rt = Runtime::new(lockstep(None)).unwrap();
    let x0 = rt.step().record.positions.translation_mm;
    rt.handle(SessionCommand::KeyReleases(true));
    rt.handle(SessionCommand::StickKey(StickKey::Press(Axis::Translation, 1.0)));
    let mut u = rt.step();
    for _ in 0..10 {
        u = rt.step();
    }
    assert_eq!(u.record.commanded.translation, 1.0);
    assert!(u.record.positions.translation_mm > x0, "the catheter advanced");
    rt.handle(SessionCommand::Loop(Request::Stop));
    let u = rt.step();
    assert_eq!((u.record.mode, u.record.commanded), (Mode::Stopped, JoystickState::ZERO));
    assert_eq!(rt.step().record.mode, Mode::Stopped, "latched");
    rt.handle(SessionCommand::Loop(Request::ReArm));
    let u = rt.step();
    assert_eq!(u.record.mode, Mode::Manual);
    assert_eq!(u.record.commanded.translation, 0.25, "after a re-arm motion starts from zero again");
}

#[test]
fn autonomy_is_refused_without_a_policy_and_a_keyboard_key_takes_over() {
    let mut rt = Runtime::new(lockstep(None)).unwrap();
    rt.step();
    let u = engage(&mut rt);
    assert_eq!(u.record.mode, Mode::Manual);
    assert!(texts(&mut rt).iter().any(|t| t.contains("load a policy")));

    let mut rt = Runtime::new(lockstep(Some(ScriptedPilot::constant(JoystickState::new(0.2, 0.0, 0.0))))).unwrap();
    rt.step();
    engage(&mut rt);
    rt.step();
    rt.handle(SessionCommand::StickKey(StickKey::Press(Axis::Knob, -1.0)));
    let u = rt.step();
    assert!(u.record.intervention);
    assert_eq!((u.record.mode, u.record.commanded), (Mode::Manual, JoystickState::ZERO), "zero and manual in the same tick");
    assert_eq!(u.last_reason, Some(Fault::Override));
    assert!(rt.take_events().iter().any(|e| e.kind == EventKind::Intervention));
}

fn pilot_fault(bad: JoystickState) -> (TickUpdate, Vec<String>) {
    let p = ScriptedPilot::new("bad at tick 6", move |t| if t >= 6 { bad } else { JoystickState::new(0.3, 0.0, 0.0) }, |_| Duration::ZERO);
    let mut rt = Runtime::new(lockstep(Some(p))).unwrap();
    rt.step();
    engage(&mut rt);
    let mut last = rt.step();
    for _ in 0..10 {
        let u = rt.step();
        assert!(u.record.commanded.is_finite() && u.record.commanded.to_array().iter().all(|v| v.abs() <= 1.0));
        if u.record.mode != Mode::Autonomous {
            last = u;
            break;
        }
    }
    (last, texts(&mut rt))
}

#[test]
fn a_policy_nan_hands_back_with_zero() {
    let (u, ev) = pilot_fault(JoystickState::new(f32::NAN, 0.0, 0.0));
    assert_eq!((u.record.mode, u.record.commanded), (Mode::Manual, JoystickState::ZERO));
    assert_eq!(u.last_reason, Some(Fault::PolicyNonFinite));
    assert!(ev.iter().any(|t| t.contains("NaN")), "{ev:?}");
}

#[test]
fn an_out_of_range_proposal_hands_back_with_zero() {
    let (u, _) = pilot_fault(JoystickState::new(0.3, 4.0, 0.0));
    assert_eq!((u.record.mode, u.record.commanded), (Mode::Manual, JoystickState::ZERO));
    assert_eq!(u.last_reason, Some(Fault::PolicyOutOfRange));
}

#[test]
fn a_corrupt_checkpoint_is_refused_and_autonomy_stays_off() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("broken");
    std::fs::create_dir_all(&ck).unwrap();
    std::fs::write(ck.join("policy.toml"), "format = 1\n[head]\npreset = 'small'\n").unwrap();
    std::fs::write(ck.join("policy.safetensors"), b"\x08\x00\x00\x00\x00\x00\x00\x00{garbage").unwrap();
    let mut rt = Runtime::new(lockstep(None)).unwrap();
    rt.handle(SessionCommand::LoadPolicy(ck.clone()));
    assert!(!rt.wait_policy(Duration::from_secs(30)));
    rt.step();
    let u = engage(&mut rt);
    assert_eq!(u.record.mode, Mode::Manual);
    assert!(u.policy.is_none());
    let ev = texts(&mut rt);
    assert!(ev.iter().any(|t| t.contains("cannot load the policy") && t.contains("broken")), "{ev:?}");
}

#[test]
fn a_full_disk_stops_the_recording_and_the_loop_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = lockstep(Some(ScriptedPilot::constant(JoystickState::new(0.3, 0.0, 0.0))));
    cfg.inject = Injections { recording_full_after: Some(30_000), ..Default::default() };
    cfg.recordings = dir.path().to_path_buf();
    let mut rt = Runtime::new(cfg).unwrap();
    rt.step();
    engage(&mut rt);
    rt.handle(SessionCommand::StartRecording { operator: None });
    let mut failed_at = None;
    for i in 0..120 {
        let u = rt.step();
        if u.faults.contains(&Fault::RecordingFailed) {
            failed_at = Some(i);
        }
        if failed_at.is_some() && i > failed_at.unwrap_or(0) + 5 {
            assert_eq!(u.record.mode, Mode::Autonomous, "driving goes on");
            assert!(u.recording.open.is_none());
            break;
        }
        std::thread::sleep(Duration::from_millis(1)); // the recorder runs on its own thread
    }
    assert!(failed_at.is_some(), "the write error reached the loop");
    let ev = texts(&mut rt);
    assert!(ev.iter().any(|t| t.contains("stopped") && t.contains("No space left")), "{ev:?}");
}

#[test]
fn a_recording_replays_through_the_same_gate_to_the_rig_or_only_to_the_view() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = lockstep(None);
    cfg.recordings = dir.path().to_path_buf();
    let mut rt = Runtime::new(cfg).unwrap();
    rt.handle(SessionCommand::KeyReleases(true));
    rt.step();
    rt.handle(SessionCommand::StartRecording { operator: Some("test".into()) });
    rt.handle(SessionCommand::StickKey(StickKey::Press(Axis::Translation, 1.0)));
    let mut sent = Vec::new();
    for _ in 0..20 {
        sent.push(rt.step().record.commanded);
    }
    rt.handle(SessionCommand::StopRecording { outcome: super::session::EpisodeOutcome::Succeeded });
    drop(rt); // the recorder closes the episode
    let file = walk(dir.path()).into_iter().find(|p| p.extension().is_some_and(|e| e == "mcap")).expect("a closed recording");

    let mut played = 0;
    for to in [ReplayTarget::Rig, ReplayTarget::View] {
        let mut cfg = lockstep(None);
        cfg.replay_to = to;
        let mut rt = Runtime::new(cfg).unwrap();
        let x0 = rt.step().record.positions.translation_mm;
        rt.handle(SessionCommand::LoadReplay(file.clone()));
        rt.handle(SessionCommand::Loop(Request::StartReplay));
        let mut got = Vec::new();
        let mut u = rt.step();
        while u.record.mode == Mode::Replay {
            got.push(u.record.commanded);
            u = rt.step();
        }
        let moved = u.record.positions.translation_mm - x0;
        match to {
            ReplayTarget::Rig => {
                assert_eq!(got, sent, "the recorded commands, through the same gate");
                assert!(moved > 1.0, "{moved}");
            }
            ReplayTarget::View => {
                assert!(got.iter().all(|c| c.is_zero()), "nothing moves");
                assert!(moved.abs() < 1e-9);
            }
        }
        assert_eq!(u.record.mode, Mode::Manual, "the replay ended in manual");
        played = got.len();
    }
    // `replay --speed 2` asks while the recording is still loading: it
    // plays in half the ticks (the speed was dropped, issue 43 item 8).
    let mut rt = Runtime::new(lockstep(None)).unwrap();
    rt.step();
    rt.handle(SessionCommand::LoadReplay(file.clone()));
    rt.handle(SessionCommand::ReplaySpeed(2.0));
    rt.handle(SessionCommand::Loop(Request::StartReplay));
    let mut fast = 0usize;
    while rt.step().record.mode == Mode::Replay {
        fast += 1;
    }
    assert!(fast.abs_diff(played / 2) <= 2, "{fast} ticks at speed 2, {played} at 1");
}

fn walk(d: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(d).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// A real-time session on the simulated rig with a scripted pad.
fn realtime(pilot: ScriptedPilot, inject: Injections) -> (super::session::SessionHandle, std::thread::JoinHandle<super::runtime::SessionReport>, mpsc::Sender<PadInput>) {
    let (tx, rx) = mpsc::channel();
    let mut cfg = lockstep(Some(pilot));
    cfg.lockstep = false;
    cfg.inject = inject;
    cfg.pad_feed = Some(PadFeed::Channel(rx));
    let (h, j) = Session::spawn(cfg).unwrap();
    tx.send(PadInput::Connected { name: "scripted".into() }).unwrap();
    (h, j, tx)
}

fn until(h: &super::session::SessionHandle, secs: f64, mut f: impl FnMut(&TickUpdate) -> bool) -> Option<TickUpdate> {
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < secs {
        if let Some(u) = h.take_update()
            && f(&u)
        {
            return Some(u);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    None
}

fn engage_live(h: &super::session::SessionHandle) {
    until(h, 2.0, |u| u.frame.is_some()).expect("frames");
    h.send(SessionCommand::Loop(Request::EngageAutonomy { goal: goal(), confirmed: true })).unwrap();
    until(h, 2.0, |u| u.record.mode == Mode::Autonomous).expect("autonomy");
}

#[test]
fn a_500_ms_inference_stall_hands_back_within_the_proposal_budget() {
    let stall_from = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(u64::MAX));
    let s2 = stall_from.clone();
    let p = ScriptedPilot::new("stalls", |_| JoystickState::new(0.3, 0.0, 0.0), move |t| if t >= s2.load(std::sync::atomic::Ordering::Relaxed) { Duration::from_millis(500) } else { Duration::ZERO });
    let (h, j, _pad) = realtime(p, Injections::default());
    engage_live(&h);
    let u = until(&h, 1.0, |u| u.record.mode == Mode::Autonomous).unwrap();
    stall_from.store(u.record.tick, std::sync::atomic::Ordering::Relaxed);
    let back = until(&h, 2.0, |u| u.record.mode != Mode::Autonomous).expect("handed back");
    assert_eq!(back.record.commanded, JoystickState::ZERO);
    assert!(matches!(back.last_reason, Some(Fault::StaleProposal | Fault::PolicyTooSlow)), "{:?}", back.last_reason);
    let ticks = back.record.tick - u.record.tick;
    assert!(ticks <= 6, "handed back {ticks} ticks after the stall began");
    h.send(SessionCommand::Shutdown).unwrap();
    j.join().unwrap();
}

/// Engaging while the policy is warming up (its answers slower than a
/// tick) waits for a fresh proposal instead of engaging and handing back
/// a tick later ("policy proposal too old" 20 ms after the yes); it
/// engages once one is there. Operator input cancels the wait.
#[test]
fn engaging_waits_for_a_fresh_proposal() {
    let warm = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let w2 = warm.clone();
    let p = ScriptedPilot::new("warming", |_| JoystickState::new(0.3, 0.0, 0.0), move |_| if w2.load(std::sync::atomic::Ordering::Relaxed) { Duration::ZERO } else { Duration::from_millis(200) });
    let (h, j, pad) = realtime(p, Injections::default());
    until(&h, 2.0, |u| u.frame.is_some()).expect("frames");
    std::thread::sleep(Duration::from_millis(300)); // a first, slow answer is there
    h.send(SessionCommand::Loop(Request::EngageAutonomy { goal: goal(), confirmed: true })).unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let u = until(&h, 1.0, |_| true).unwrap();
    assert_eq!((u.record.mode, u.last_reason), (Mode::Manual, None), "engaged on a stale proposal and handed back");
    let ev: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
    assert!(ev.iter().any(|e| e.contains("as soon as the policy has a fresh proposal")), "{ev:?}");
    warm.store(true, std::sync::atomic::Ordering::Relaxed);
    let u = until(&h, 2.0, |u| u.record.mode == Mode::Autonomous).expect("engaged once the proposal was fresh");
    assert_eq!(u.last_reason, None);
    // Back to manual; a new wait is cancelled by the operator's stick.
    h.send(SessionCommand::Loop(Request::Disengage)).unwrap();
    until(&h, 1.0, |u| u.record.mode == Mode::Manual).unwrap();
    warm.store(false, std::sync::atomic::Ordering::Relaxed);
    std::thread::sleep(Duration::from_millis(500));
    h.send(SessionCommand::Loop(Request::EngageAutonomy { goal: goal(), confirmed: true })).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    pad.send(PadInput::Axis(PadAxis::RightStickX, 0.5)).unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let ev: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
    assert!(ev.iter().any(|e| e.contains("cancelled: the operator drove")), "{ev:?}");
    warm.store(true, std::sync::atomic::Ordering::Relaxed);
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(until(&h, 1.0, |_| true).unwrap().record.mode, Mode::Manual, "a cancelled engage stays cancelled");
    h.send(SessionCommand::Shutdown).unwrap();
    j.join().unwrap();
}

/// Wall contact is an event when it begins (the advance crawls), and on
/// the snapshot while it lasts.
#[test]
fn wall_contact_is_an_event_and_on_the_snapshot() {
    let mut rt = Runtime::new(lockstep(None)).unwrap();
    rt.handle(SessionCommand::KeyReleases(true));
    rt.handle(SessionCommand::StickKey(StickKey::Press(crate::rig::Axis::Translation, 1.0)));
    let mut touched = false;
    for _ in 0..900 {
        touched |= rt.step().contact;
    }
    let ev = texts(&mut rt);
    assert!(touched, "straight ahead meets a wall within 30 s: {ev:?}");
    let n = ev.iter().filter(|e| e.starts_with("wall contact")).count();
    assert!(n >= 1, "{ev:?}");
}

/// An idle console in manual mode does not run the policy (it cost 55 to
/// 100 % of a core); opening the engage question warms it.
#[test]
fn the_policy_idles_in_manual_until_the_operator_asks() {
    let answered = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let a2 = answered.clone();
    let p = ScriptedPilot::new(
        "counts",
        move |_| {
            a2.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            JoystickState::ZERO
        },
        |_| Duration::ZERO,
    );
    let mut cfg = lockstep(Some(p));
    cfg.lockstep = false;
    let mut rt = Runtime::new(cfg).unwrap();
    for _ in 0..40 {
        rt.step();
        std::thread::sleep(Duration::from_millis(1));
    }
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(answered.load(std::sync::atomic::Ordering::Relaxed), 0, "the policy ran in manual with nobody about to engage");
    let u = rt.step();
    assert!(u.policy.as_ref().is_some_and(|p| p.latency_p50_ms.is_nan()), "an idle policy shows no stale latency: {:?}", u.policy);
    rt.handle(SessionCommand::WarmPolicy);
    for _ in 0..60 {
        rt.step();
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(answered.load(std::sync::atomic::Ordering::Relaxed) > 0, "the engage question warms the policy");
    let u = rt.step();
    assert!(u.policy.as_ref().is_some_and(|p| p.latency_p50_ms.is_finite() && p.warm >= 1), "{:?}", u.policy);
}

#[test]
fn a_frozen_camera_hands_back() {
    let (h, j, _pad) = realtime(ScriptedPilot::constant(JoystickState::new(0.3, 0.0, 0.0)), Injections { camera_freeze_after: Some(20), ..Default::default() });
    engage_live(&h);
    let back = until(&h, 3.0, |u| u.record.mode != Mode::Autonomous).expect("handed back");
    assert_eq!(back.last_reason, Some(Fault::StaleFrame));
    assert_eq!(back.record.commanded, JoystickState::ZERO);
    std::thread::sleep(Duration::from_millis(300)); // the freeze check's own 200 ms
    let ev: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
    assert!(ev.iter().any(|t| t.contains("camera frozen")), "{ev:?}");
    h.send(SessionCommand::Shutdown).unwrap();
    j.join().unwrap();
}

#[test]
fn pad_disconnect_stops_and_a_stuck_button_keeps_autonomy_from_driving() {
    let (h, j, pad) = realtime(ScriptedPilot::constant(JoystickState::new(0.3, 0.0, 0.0)), Injections::default());
    // A stuck button: autonomy hands back on its first tick.
    pad.send(PadInput::Button(PadButton::X, true)).unwrap();
    std::thread::sleep(Duration::from_millis(50));
    until(&h, 2.0, |u| u.frame.is_some()).unwrap();
    h.send(SessionCommand::Loop(Request::EngageAutonomy { goal: goal(), confirmed: true })).unwrap();
    let mut drove = false;
    let mut events = Vec::new();
    // Engaged on a fresh proposal, it hands back on its first tick; asked
    // before one was fresh, the waiting engage is cancelled by the button.
    let u = until(&h, 1.0, |u| {
        drove |= u.record.mode == Mode::Autonomous && !u.record.commanded.is_zero();
        events.extend(h.drain_events().into_iter().map(|e| e.text));
        u.last_reason == Some(Fault::Override) || events.iter().any(|e| e.contains("cancelled: the operator drove"))
    })
    .expect("handed back, or the engage cancelled");
    assert!(!drove, "autonomy never moved the rig");
    assert_eq!(u.record.commanded, JoystickState::ZERO);
    pad.send(PadInput::Button(PadButton::X, false)).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    // A pad that goes away during autonomy stops the rig (latched).
    engage_live(&h);
    pad.send(PadInput::Disconnected { name: "scripted".into() }).unwrap();
    let u = until(&h, 1.0, |u| u.record.mode == Mode::Stopped).expect("stopped");
    assert_eq!(u.last_reason, Some(Fault::PadDisconnected));
    assert_eq!(u.record.commanded, JoystickState::ZERO);
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(until(&h, 1.0, |_| true).unwrap().record.mode, Mode::Stopped, "latched");
    h.send(SessionCommand::Shutdown).unwrap();
    let r = j.join().unwrap();
    assert!(r.ticks > 3, "{r:?}");
}

/// The real pad path (raw input, the pad map's dead zone of 0.1, the loop):
/// just under the configured deflection nothing happens, just over it the
/// operator takes over. (The loop used to test the rescaled value against
/// the dead zone again: the override fired only past 0.19 raw.)
#[test]
fn a_pad_deflection_past_the_dead_zone_takes_over_in_the_same_tick() {
    let (h, j, pad) = realtime(ScriptedPilot::constant(JoystickState::new(0.3, 0.0, 0.0)), Injections::default());
    engage_live(&h);
    pad.send(PadInput::Axis(PadAxis::RightStickX, 0.099)).unwrap(); // just inside the dead zone
    std::thread::sleep(Duration::from_millis(150));
    assert_eq!(until(&h, 1.0, |_| true).unwrap().record.mode, Mode::Autonomous);
    pad.send(PadInput::Axis(PadAxis::RightStickX, 0.11)).unwrap(); // just past it
    let u = until(&h, 1.0, |u| u.record.mode != Mode::Autonomous).expect("handed back");
    assert!(u.record.intervention);
    assert_eq!(u.record.commanded, JoystickState::ZERO);
    assert_eq!(u.last_reason, Some(Fault::Override));
    // Information, not a fault: one line in the operator's words.
    std::thread::sleep(Duration::from_millis(50));
    let ev = h.drain_events();
    assert!(ev.iter().any(|e| e.kind == EventKind::Intervention && e.text.contains("operator took over")), "{ev:?}");
    assert!(!ev.iter().any(|e| e.kind == EventKind::Fault || e.text.contains("HandBack")), "{ev:?}");
    h.send(SessionCommand::Shutdown).unwrap();
    j.join().unwrap();
}

#[test]
fn device_words_parse_into_a_session_config_and_bad_ones_name_the_choices() {
    let c = SessionConfig::from_choices("emulator", "file:ep.mcap", "none").unwrap();
    assert_eq!(c.devices.rig, crate::rig::link::RigChoice::Emulator);
    assert!(matches!(c.devices.camera, crate::devices::camera::CameraChoice::File(_)));
    for (r, cam, p, want) in [
        ("usb", "sim", "auto", "serial:/dev/ttyACM0"),
        ("sim", "webcam", "auto", "v4l:INDEX"),
        ("sim", "sim", "xbox", "auto or none"),
        // A port that exists (any file does here): then the camera is the problem.
        ("serial:/dev/null", "sim", "auto", "v4l:0"),
        // A port that does not: that is said first, before the camera.
        ("serial:/dev/cathnav-no-such-port", "sim", "auto", "no such port"),
    ] {
        let e = SessionConfig::from_choices(r, cam, p).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains(want), "{r} {cam} {p}: {e}");
    }
    let e = Runtime::new(SessionConfig { lockstep: true, ..SessionConfig::from_choices("emulator", "sim", "none").unwrap() }).err().map(|e| e.to_string());
    assert!(e.is_some_and(|e| e.contains("lockstep needs --rig sim")));
}

/// A pilot whose every step takes 150 ms (the paper's model on a CPU
/// takes about 200) at 30 Hz, stepped as the session thread steps: planning
/// 15 ticks per answer it keeps driving and is never stale; planning one it
/// hands back as stale. The override zeroes the command in its own tick in both.
#[test]
fn a_slow_pilot_drives_on_its_chunks_and_hands_back_on_single_commands() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};
    for horizon in [15usize, 1] {
        let slow = Arc::new(AtomicBool::new(false));
        let s2 = slow.clone();
        let plan = move |_| (0..horizon).map(|j| JoystickState::new(0.3, 0.01 * j as f32, 0.0)).collect();
        let p = ScriptedPilot::planning("slow", plan, move |_| if s2.load(Ordering::Relaxed) { Duration::from_millis(150) } else { Duration::ZERO });
        let (tx, rx) = mpsc::channel();
        let mut cfg = lockstep(Some(p));
        cfg.lockstep = false;
        cfg.pad_feed = Some(PadFeed::Channel(rx));
        let mut rt = Runtime::new(cfg).unwrap();
        tx.send(PadInput::Connected { name: "scripted".into() }).unwrap();
        let tick = rt.loop_config().tick();
        let start = Instant::now();
        let mut k = 0u32;
        // One tick at its deadline, as the session thread runs them.
        let mut step = |rt: &mut Runtime| {
            k += 1;
            if let Some(w) = (start + tick * k).checked_duration_since(Instant::now()) {
                std::thread::sleep(w);
            }
            rt.step()
        };
        let engage = |rt: &mut Runtime, step: &mut dyn FnMut(&mut Runtime) -> TickUpdate| {
            rt.handle(SessionCommand::Loop(Request::EngageAutonomy { goal: goal(), confirmed: true }));
            (0..90).map(|_| step(rt)).find(|u| u.record.mode == Mode::Autonomous).expect("engaged")
        };
        // The operator's stick takes over in its own tick: that tick's command is zero.
        let takes_over = |rt: &mut Runtime, step: &mut dyn FnMut(&mut Runtime) -> TickUpdate| {
            tx.send(PadInput::Axis(PadAxis::RightStickX, 0.5)).unwrap();
            let u = (0..30).map(|_| step(rt)).find(|u| u.record.intervention).expect("the override");
            assert_eq!((u.record.mode, u.record.commanded), (Mode::Manual, JoystickState::ZERO), "horizon {horizon}");
            assert_eq!(u.last_reason, Some(Fault::Override));
            tx.send(PadInput::Axis(PadAxis::RightStickX, 0.0)).unwrap();
            for _ in 0..5 {
                step(rt);
            }
        };
        for _ in 0..10 {
            step(&mut rt);
        }
        engage(&mut rt, &mut step);
        takes_over(&mut rt, &mut step);
        engage(&mut rt, &mut step);
        slow.store(true, Ordering::Relaxed);
        let mut last = None;
        let mut deepest = 0;
        for _ in 0..60 {
            let u = step(&mut rt);
            if u.record.mode != Mode::Autonomous {
                last = Some(u);
                break;
            }
            assert!(!u.faults.iter().any(|f| matches!(f, Fault::StaleProposal | Fault::PolicyTooSlow)), "horizon {horizon}: {:?}", u.faults);
            deepest = deepest.max(u.record.plan.expect("a policy tick names its plan").entry);
            last = Some(u);
        }
        let u = last.unwrap();
        if horizon == 15 {
            assert_eq!(u.record.mode, Mode::Autonomous, "with chunks it keeps driving: {:?}", u.last_reason);
            assert!(deepest >= 4, "later entries of the chunks drove (deepest {deepest})");
            let p = u.policy.clone().unwrap();
            assert!(p.rate_hz < 10.0 && p.planned_ahead > 0 && p.age_ms > 100.0, "{p:?}");
            takes_over(&mut rt, &mut step);
        } else {
            assert_eq!((u.record.mode, u.last_reason, u.record.commanded), (Mode::Manual, Some(Fault::StaleProposal), JoystickState::ZERO), "one command at a time is stale");
        }
    }
}

/// A policy whose window runs at 10 fps sees every third frame of the 30 Hz
/// loop (and plans there, its chunk driving the ticks between); one at a
/// rate the loop's is no whole multiple of is refused with the reason.
#[test]
fn a_window_slower_than_the_loop_sees_every_nth_frame_and_an_odd_rate_is_refused() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
    let s2 = seen.clone();
    let plan = move |t| {
        s2.lock().unwrap().push(t);
        vec![JoystickState::new(0.4, 0.0, 0.0); 15]
    };
    let p = ScriptedPilot::planning("ten", plan, |_| Duration::ZERO).with_window_fps(10.0);
    let mut rt = Runtime::new(lockstep(Some(p))).unwrap();
    for _ in 0..3 {
        rt.step();
    }
    engage(&mut rt);
    let mut entries = Vec::new();
    for _ in 0..30 {
        let u = rt.step();
        assert_eq!(u.record.mode, Mode::Autonomous, "{:?}", u.last_reason);
        entries.push(u.record.plan.unwrap().entry);
    }
    let ticks = seen.lock().unwrap().clone();
    assert!(ticks.len() >= 10 && ticks.iter().all(|t| t % 3 == 0), "{ticks:?}");
    assert!(entries.contains(&2) && !entries.iter().any(|&e| e > 2), "each plan drives three ticks: {entries:?}");
    let count = Arc::new(AtomicU64::new(0));
    let c2 = count.clone();
    let odd = ScriptedPilot::new(
        "seven",
        move |_| {
            c2.fetch_add(1, Ordering::Relaxed);
            JoystickState::ZERO
        },
        |_| Duration::ZERO,
    )
    .with_window_fps(7.0);
    let mut rt = Runtime::new(lockstep(Some(odd))).unwrap();
    let ev = texts(&mut rt);
    assert!(ev.iter().any(|e| e.contains("cannot load the policy") && e.contains("7 fps")), "{ev:?}");
    assert!(!rt.policy_state().0, "no policy installed");
}

/// A session over the emulator on a pty, with the simulated camera, run in
/// real time tick by tick (`sleep` between the steps).
fn over_the_emulator() -> Runtime {
    let mut cfg = SessionConfig::from_choices("emulator", "sim", "none").unwrap();
    cfg.sim.camera.width = 64;
    cfg.sim.camera.height = 64;
    cfg.model_input = 64;
    cfg.lock_dir = tempfile::tempdir().unwrap().keep();
    Runtime::new(cfg).unwrap()
}

fn live_steps(rt: &mut Runtime, n: usize) -> TickUpdate {
    let mut u = rt.step();
    for _ in 1..n {
        std::thread::sleep(rt.loop_config().tick());
        u = rt.step();
    }
    u
}

/// `n` on the emulator puts the catheter back at the entry and the
/// firmware's counters with it: telemetry (which the recording and the
/// policy read) agrees with the picture again. Before, the firmware kept
/// counting from where the last episode ended (53 to 202 mm off).
#[test]
fn a_new_episode_on_the_emulator_puts_its_motors_back_at_the_entry_too() {
    let mut rt = over_the_emulator();
    live_steps(&mut rt, 10);
    rt.handle(SessionCommand::KeyReleases(true));
    rt.handle(SessionCommand::StickKey(StickKey::Press(Axis::Translation, 1.0)));
    let u = live_steps(&mut rt, 45);
    assert!(u.record.positions.translation_mm > 5.0, "the catheter advanced: {:?}", u.record.positions);
    rt.handle(SessionCommand::StickKey(StickKey::Release(Axis::Translation, 1.0)));
    live_steps(&mut rt, 5);
    rt.handle(SessionCommand::ResetEpisode);
    let u = live_steps(&mut rt, 10);
    let sim = rt.rig.simulated().unwrap().lock().unwrap().rig.state().positions;
    assert!(u.record.positions.translation_mm.abs() < 1.0 && sim.translation_mm.abs() < 1.0, "telemetry {:?}, the picture's catheter {sim:?}", u.record.positions);
}

/// The rig's port fails (the board loses power): one event says the link is
/// lost, not one a tick; the stop's reason is the link, not the rig's own
/// fault; and the re-arm key is refused while nothing answers (it re-armed
/// a dead link for a tick, which then stopped again).
#[test]
fn a_lost_link_is_said_once_as_a_lost_link_and_is_not_re_armed() {
    let mut rt = over_the_emulator();
    let u = live_steps(&mut rt, 15);
    assert_eq!(u.record.mode, Mode::Manual, "{:?}", u.last_reason);
    rt.take_events();
    assert!(rt.rig.pull_plug());
    let u = live_steps(&mut rt, 60);
    assert_eq!((u.record.mode, u.last_reason), (Mode::Stopped, Some(Fault::StaleTelemetry)));
    assert!(!u.health.rig_ok && u.health.rig.starts_with("lost"), "{:?}", u.health);
    let ev = texts(&mut rt);
    let about_the_rig = ev.iter().filter(|e| e.contains("rig")).count();
    assert!(about_the_rig <= 3, "the loss is said once (with the stop), not every tick: {ev:?}");
    assert!(ev.iter().any(|e| e.contains("rig link lost")), "{ev:?}");
    assert!(!ev.iter().any(|e| e.contains("reports a fault")), "a lost link is not the rig's own fault: {ev:?}");
    rt.handle(SessionCommand::Loop(Request::ReArm));
    let u = live_steps(&mut rt, 3);
    assert_eq!(u.record.mode, Mode::Stopped, "a dead link stays stopped");
    let ev = texts(&mut rt);
    assert!(ev.iter().any(|e| e.contains("refused: the rig link is lost")), "{ev:?}");
    assert!(!ev.iter().any(|e| e.contains("-> MANUAL")), "not re-armed even for a tick: {ev:?}");
}

/// Issue 43 item 8: a window slower than the loop (16 frames at 2.5 fps:
/// 6.4 s to fill, as the paper policy's 50 take 20 s) is waited for at its
/// own rate, the wait says the window is filling and how full it is, and
/// it engages once full. The old wait (5 s plus the window's frames at the
/// loop's 30 fps: 5.5 s) gave up first and blamed latency.
#[test]
fn engaging_waits_for_a_slow_window_to_fill_and_says_how_full_it_is() {
    let p = ScriptedPilot::constant(JoystickState::new(0.2, 0.0, 0.0)).with_window_fps(2.5).with_window(16);
    let (h, j, _pad) = realtime(p, Injections::default());
    until(&h, 2.0, |u| u.frame.is_some()).expect("frames");
    h.send(SessionCommand::Loop(Request::EngageAutonomy { goal: goal(), confirmed: true })).unwrap();
    let filling = until(&h, 2.0, |u| u.policy.as_ref().is_some_and(|p| p.engaging.is_some() && p.warm >= 2)).expect("an engage that waits");
    let p = filling.policy.unwrap();
    assert_eq!((p.window, p.engaging), (16, Some(goal())));
    assert!((p.window_s - 6.4).abs() < 0.05, "{p:?}");
    let ev: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
    assert!(ev.iter().any(|e| e.contains("window has filled") && e.contains("of 16 frames at 2.5 fps")), "{ev:?}");
    let u = until(&h, 12.0, |u| u.record.mode == Mode::Autonomous).expect("engaged once the window was full");
    assert_eq!(u.last_reason, None);
    let ev: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
    assert!(!ev.iter().any(|e| e.contains("cancelled")), "{ev:?}");
    h.send(SessionCommand::Shutdown).unwrap();
    j.join().unwrap();
}

/// Issue 44 item 1: a pilot planning 4 times per window frame (a 2.5 fps
/// window planned at 10 Hz) is fed every third tick, not every twelfth, and
/// the engage waits for its window's 4 frames at their spacing behind the
/// newest (13 fed frames); one whose plans do not come at whole ticks is refused.
#[test]
fn a_pilot_planning_between_window_frames_is_fed_every_third_tick_and_fills_its_window_at_its_spacing() {
    let fed = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let log = fed.clone();
    let p = ScriptedPilot::planning(
        "between",
        move |t| {
            log.lock().unwrap().push(t);
            vec![JoystickState::new(0.2, 0.0, 0.0); 12]
        },
        |_| Duration::ZERO,
    )
    .with_window_fps(2.5)
    .with_window(4)
    .with_spacing(4);
    let (h, j, _pad) = realtime(p, Injections::default());
    until(&h, 2.0, |u| u.frame.is_some()).expect("frames");
    h.send(SessionCommand::Loop(Request::EngageAutonomy { goal: goal(), confirmed: true })).unwrap();
    let filling = until(&h, 2.0, |u| u.policy.as_ref().is_some_and(|p| p.engaging.is_some())).expect("an engage that waits");
    let p = filling.policy.unwrap();
    assert_eq!(p.window, 4, "the status counts the window's frames, not the fed ones: {p:?}");
    assert!((p.window_s - 1.6).abs() < 0.05, "4 frames at 2.5 fps: {p:?}");
    let ev: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
    assert!(ev.iter().any(|e| e.contains("window has filled") && e.contains("of 4 frames at 2.5 fps")), "{ev:?}");
    until(&h, 6.0, |u| u.record.mode == Mode::Autonomous).expect("engaged once 13 frames were fed");
    h.send(SessionCommand::Shutdown).unwrap();
    j.join().unwrap();
    let ticks = fed.lock().unwrap().clone();
    assert!(ticks.len() >= 13, "{ticks:?}");
    assert!(ticks.iter().all(|t| t % 3 == 0), "fed every third tick: {ticks:?}");
    assert!(ticks.windows(2).any(|w| w[1] - w[0] == 3), "and planned on each: {ticks:?}");

    // 5 plans per window frame do not divide its 12 ticks: refused, naming the key.
    let p = ScriptedPilot::constant(JoystickState::ZERO).with_window_fps(2.5).with_spacing(5);
    let (h, j, _pad) = realtime(p, Injections::default());
    until(&h, 2.0, |u| u.frame.is_some()).expect("frames");
    std::thread::sleep(Duration::from_millis(100));
    let ev: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
    assert!(ev.iter().any(|e| e.contains("cannot load the policy") && e.contains("plan_hz")), "{ev:?}");
    h.send(SessionCommand::Shutdown).unwrap();
    j.join().unwrap();
}

/// A camera that stops: an engage asked then is refused at once, naming
/// the camera (it waited 7 s and blamed latency), and one that was waiting
/// for the window to fill gives up when the window stops filling.
#[test]
fn a_camera_that_stops_refuses_the_engage_at_once_and_ends_a_waiting_one() {
    let p = || ScriptedPilot::constant(JoystickState::new(0.2, 0.0, 0.0)).with_window_fps(2.5).with_window(16);
    let (h, j, _pad) = realtime(p(), Injections { camera_freeze_after: Some(15), ..Default::default() });
    until(&h, 3.0, |u| u.faults.contains(&Fault::StaleFrame)).expect("the camera froze");
    h.drain_events();
    h.send(SessionCommand::Loop(Request::EngageAutonomy { goal: goal(), confirmed: true })).unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let ev: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
    assert!(ev.iter().any(|e| e.contains("refused: the camera gives no new frames")), "{ev:?}");
    assert!(until(&h, 0.5, |u| u.policy.as_ref().is_some_and(|p| p.engaging.is_some())).is_none(), "no engage waits on a dead camera");
    h.send(SessionCommand::Shutdown).unwrap();
    j.join().unwrap();

    // Frozen after about two seconds of a 6.4 s fill.
    let (h, j, _pad) = realtime(p(), Injections { camera_freeze_after: Some(60), ..Default::default() });
    until(&h, 2.0, |u| u.frame.is_some()).expect("frames");
    h.send(SessionCommand::Loop(Request::EngageAutonomy { goal: goal(), confirmed: true })).unwrap();
    let t0 = Instant::now();
    let mut ev = Vec::new();
    while t0.elapsed() < Duration::from_secs(6) && !ev.iter().any(|e: &String| e.contains("cancelled")) {
        ev.extend(h.drain_events().into_iter().map(|e| e.text));
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(ev.iter().any(|e| e.contains("cancelled: the policy's window stopped filling at") && e.contains("no new camera frame")), "{ev:?}");
    assert!(super::bridge::engage_gave_up(ev.iter().find(|e| e.contains("cancelled")).unwrap()));
    assert_eq!(until(&h, 1.0, |_| true).unwrap().record.mode, Mode::Manual);
    h.send(SessionCommand::Shutdown).unwrap();
    j.join().unwrap();
}

/// Issue 43 items 8 and 9: `g` in a paused replay to the view saves the
/// recording's frame it shows (it showed the replayed frame and saved the
/// live one), which is how a goal image is taken from a recording; and a
/// recording does not go on across a replay or a new episode (`n`).
#[test]
fn a_goal_captured_in_a_replay_is_the_recorded_frame_and_a_replay_or_a_reset_ends_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = lockstep(None);
    cfg.recordings = dir.path().join("recordings");
    let mut rt = Runtime::new(cfg).unwrap();
    rt.handle(SessionCommand::KeyReleases(true));
    rt.step();
    rt.handle(SessionCommand::StartRecording { operator: Some("test".into()) });
    rt.handle(SessionCommand::StickKey(StickKey::Press(Axis::Translation, 1.0)));
    for _ in 0..40 {
        rt.step();
    }
    rt.handle(SessionCommand::StopRecording { outcome: super::session::EpisodeOutcome::Succeeded });
    drop(rt);
    let file = walk(&dir.path().join("recordings")).into_iter().find(|p| p.extension().is_some_and(|e| e == "mcap")).expect("a closed recording");

    let mut cfg = lockstep(None);
    cfg.replay_to = ReplayTarget::View;
    cfg.recordings = dir.path().join("recordings");
    cfg.goal_library = Some(dir.path().join("goals"));
    let mut rt = Runtime::new(cfg).unwrap();
    let live = rt.step().frame.unwrap();
    rt.handle(SessionCommand::StartRecording { operator: Some("test".into()) });
    assert!(recording_open_becomes(&mut rt, true), "recording");
    rt.handle(SessionCommand::LoadReplay(file));
    rt.handle(SessionCommand::Loop(Request::StartReplay));
    let mut u = rt.step();
    for _ in 0..30 {
        u = rt.step();
    }
    assert_eq!(u.record.mode, Mode::Replay);
    let ev = texts(&mut rt);
    assert!(ev.iter().any(|e| e.contains("recording stopped: a replay began")), "{ev:?}");
    assert!(recording_open_becomes(&mut rt, false), "no recording across a replay");
    assert_eq!(rt.step().record.mode, Mode::Replay);
    rt.handle(SessionCommand::ReplayPause(true));
    let shown = rt.step().frame.unwrap();
    assert_ne!(shown.content_hash(), live.content_hash(), "the replayed frame is not the live one");
    rt.handle(SessionCommand::CaptureGoal(goal()));
    drop(rt); // the recorder saves the goal before it ends
    let saved = crate::rig::Frame::open_image(&dir.path().join("goals").join(format!("{}.png", goal()))).expect("the goal image saved");
    assert_eq!(saved.rgb, shown.rgb, "the goal saved is the frame shown");

    let mut cfg = lockstep(None);
    cfg.recordings = dir.path().join("recordings");
    let mut rt = Runtime::new(cfg).unwrap();
    rt.step();
    rt.handle(SessionCommand::StartRecording { operator: Some("test".into()) });
    rt.step();
    rt.handle(SessionCommand::ResetEpisode);
    let u = rt.step();
    let ev = texts(&mut rt);
    assert!(ev.iter().any(|e| e.contains("recording stopped: a new episode began")), "{ev:?}");
    assert!(u.recording.open.is_none() || recording_open_becomes(&mut rt, false), "no recording across a new episode");
}

/// Steps (the recorder answers on its own thread) until the recording is open or closed, as asked.
fn recording_open_becomes(rt: &mut Runtime, open: bool) -> bool {
    (0..400).any(|_| {
        std::thread::sleep(Duration::from_millis(5));
        rt.step().recording.open.is_some() == open
    })
}

/// The scripted expert as a pilot (lockstep tests of what a policy that
/// reaches its goals does): it reads the simulated catheter it drives.
struct ExpertPilot {
    sim: super::rigio::SharedSim,
    expert: Option<crate::sim::Expert>,
    answers: std::collections::VecDeque<crate::policy::Answer>,
}

impl super::pilot::Pilot for ExpertPilot {
    fn submit(&mut self, tick: u64, _f: &crate::rig::Frame, _sent: JoystickState, _p: Option<crate::rig::AxisPositions>) -> Result<(), String> {
        let s = self.sim.lock().unwrap();
        let (cfg, state) = (*s.rig.config(), s.rig.state());
        let stick = self.expert.as_mut().map_or(JoystickState::ZERO, |e| e.act(&cfg, &state));
        self.answers.push_back(crate::policy::Answer { tick, plan: vec![stick], latency: Duration::ZERO, frames_encoded: 1 });
        Ok(())
    }
    fn latest(&mut self) -> Option<Result<crate::policy::Answer, String>> {
        self.answers.drain(..).next_back().map(Ok)
    }
    fn wait(&mut self, _t: Duration) -> Option<Result<crate::policy::Answer, String>> {
        self.answers.pop_front().map(Ok)
    }
    fn set_goal(&mut self, target: Target, _goal: &crate::rig::Frame) -> Result<(), String> {
        let s = self.sim.lock().unwrap();
        self.expert = Some(crate::sim::Expert::new(s.rig.config(), s.rig.phantom(), target, 5));
        Ok(())
    }
    fn describe(&self) -> String {
        "the scripted expert".into()
    }
}

/// Issue 42: a trial of 2 targets x 2 attempts walked by the session on
/// the simulated rig: each attempt from the entry, recorded under the
/// plan's name, ended and marked at its goal by itself, a takeover counted
/// (reached after a takeover), a crash mid-attempt (the attempt cut, done
/// again), the same trial resumed at its next attempt, nothing counted twice.
#[test]
fn a_trial_walks_its_plan_marks_its_goals_and_resumes_after_a_crash() {
    use super::trial_plan::{AttemptOutcome, PROGRESS_FILE, Progress, TrialSetup};
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("plan.toml"), "name = \"two by two\"\ntargets = \"P1,P3\"\nattempts = 2\nseed = 3\ntime_limit_s = 40\n").unwrap();
    let open = || {
        let mut cfg = lockstep(None);
        cfg.trial = Some(TrialSetup::open(dir.path()).unwrap());
        let mut rt = Runtime::new(cfg).unwrap();
        let sim = rt.rig.simulated().unwrap();
        assert!(rt.install_pilot(Box::new(ExpertPilot { sim, expert: None, answers: Default::default() })));
        rt
    };
    // Runs the attempt under way: engaged, optionally taken over once, until it is counted.
    let attempt = |rt: &mut Runtime, take_over: bool| {
        let u = rt.step();
        let t = u.trial.unwrap();
        let (done, target) = (t.done, t.current.unwrap().target);
        assert_eq!(u.goal, Some(target), "the attempt's goal is the session's");
        rt.handle(SessionCommand::Loop(Request::EngageAutonomy { goal: target, confirmed: true }));
        for i in 0..1500 {
            if take_over && i == 60 {
                rt.handle(SessionCommand::StickKey(StickKey::Press(Axis::Rotation, 1.0)));
                rt.step();
                rt.handle(SessionCommand::StickKey(StickKey::Release(Axis::Rotation, 1.0)));
                rt.handle(SessionCommand::CentreStick);
                rt.step();
                rt.handle(SessionCommand::Loop(Request::EngageAutonomy { goal: target, confirmed: true }));
            }
            if rt.step().trial.unwrap().done > done {
                return target;
            }
        }
        panic!("attempt at {target} not counted: {:?}", texts(rt));
    };
    let mut rt = open();
    rt.handle(SessionCommand::KeyReleases(true));
    // The attempt's goal is the only one to engage for (the console's own
    // goal once drove attempt 2, for P7, to P1 and counted it as P7's).
    let t = rt.step().trial.unwrap().current.unwrap().target;
    let other = Target::all().find(|g| *g != t).unwrap();
    rt.handle(SessionCommand::SetGoal(other));
    rt.handle(SessionCommand::Loop(Request::EngageAutonomy { goal: other, confirmed: true }));
    let u = rt.step();
    assert_eq!((u.record.mode, u.goal), (Mode::Manual, Some(t)));
    let ev = texts(&mut rt);
    assert!(ev.iter().any(|e| e.contains(&format!("refused: this attempt's goal is {t}"))) && ev.iter().any(|e| e.contains("in a trial each attempt's goal is the plan's")), "{ev:?}");
    attempt(&mut rt, false);
    attempt(&mut rt, true);
    // The third begins and the console goes (a crash, as far as the trial knows).
    let u = rt.step();
    assert_eq!(u.trial.as_ref().unwrap().done, 2);
    rt.handle(SessionCommand::Loop(Request::EngageAutonomy { goal: u.trial.unwrap().current.unwrap().target, confirmed: true }));
    for _ in 0..30 {
        rt.step();
    }
    drop(rt);
    std::thread::sleep(Duration::from_millis(200));

    let mut rt = open();
    let ev = texts(&mut rt);
    assert!(ev.iter().any(|e| e.contains("attempt 3") && e.contains("cut")), "{ev:?}");
    assert!(ev.iter().any(|e| e.contains("resumed: 2 of 4 attempts done")), "{ev:?}");
    let u = rt.step();
    assert_eq!(u.trial.as_ref().unwrap().current.as_ref().unwrap().index, 2, "the cut attempt again");
    rt.handle(SessionCommand::MarkAttempt(super::session::EpisodeOutcome::Failed));
    attempt(&mut rt, false);
    let u = rt.step();
    let t = u.trial.unwrap();
    assert!(t.current.is_none() && t.done == 4, "{t:?}");
    let ev = texts(&mut rt);
    assert!(ev.iter().any(|e| e.contains("trial two by two done: 3 of 4 reached (1 after a takeover)")), "{ev:?}");
    drop(rt);
    std::thread::sleep(Duration::from_millis(200));

    let p: Progress = toml::from_str(&std::fs::read_to_string(dir.path().join(PROGRESS_FILE)).unwrap()).unwrap();
    let outcomes: Vec<AttemptOutcome> = p.attempts.iter().map(|a| a.outcome).collect();
    assert_eq!(outcomes, [AttemptOutcome::Reached, AttemptOutcome::ReachedAfterTakeover, AttemptOutcome::Cut, AttemptOutcome::Failed, AttemptOutcome::Reached]);
    assert_eq!(p.attempts[1].takeovers, 1);
    // One recording per attempt, each under the plan's name, the cut one kept.
    let mut files: Vec<String> = walk(&dir.path().join("episodes")).iter().filter(|f| f.extension().is_some_and(|e| e == "mcap")).map(|f| f.file_name().unwrap().to_string_lossy().into_owned()).collect();
    files.sort();
    assert_eq!(files.len(), 5, "{files:?}");
    assert!(files.iter().any(|f| f.starts_with("a03-") && f.contains("-redo1")), "{files:?}");
    for r in &p.attempts {
        let path = dir.path().join(r.episode.as_ref().unwrap());
        let outcome = crate::record::outcome_of(&path);
        let want = match r.outcome {
            AttemptOutcome::Reached | AttemptOutcome::ReachedAfterTakeover => super::session::EpisodeOutcome::Succeeded,
            AttemptOutcome::Failed => super::session::EpisodeOutcome::Failed,
            AttemptOutcome::Cut => super::session::EpisodeOutcome::Unmarked,
        };
        assert_eq!(outcome, want, "{path:?} marked in the file as the progress says");
    }
    // The report counts from the files alone what the trial counted, and an
    // independent reader (Python's mcap) counts the same.
    let at = crate::learn::report::read(dir.path()).unwrap();
    assert_eq!((at.rows.len(), at.skipped.len()), (4, 1), "the cut episode is not counted: {:?}", at.skipped);
    let table = crate::learn::report::table(&at.rows);
    let all = table.last().unwrap();
    assert_eq!((all.attempts, all.reached, all.after_takeover, all.takeovers), (4, 3, 1, 1));
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python");
    let out = std::process::Command::new(&python).arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/report-check.py")).arg(dir.path()).output().expect("the project's Python (scripts/setup.sh installs it)");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let counted: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for r in &table[..table.len() - 1] {
        let c = &counted[r.name()];
        assert_eq!((c["attempts"].as_u64(), c["reached"].as_u64(), c["takeovers"].as_u64()), (Some(r.attempts as u64), Some(r.reached as u64), Some(r.takeovers as u64)), "{}: {counted}", r.name());
    }
}
