//! Measurements of the session end to end: the override (from the pad event
//! to the zero MOTION on the wire, over the emulator on a pty with the
//! simulated camera and a real policy checkpoint), and the loop's jitter.
//! `cathnav bench-loop` runs them; the end-to-end tests run them small.

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::time::{Duration, Instant};

use super::core::Request;
use super::padio::PadFeed;
use super::runtime::{Session, SessionConfig, SessionReport};
use super::session::{SessionCommand, SessionHandle, TickUpdate};
use crate::devices::pad::{PadAxis, PadInput};
use crate::policy::{EncoderConfig, EncoderSource, HeadConfig, Policy, StateStats};
use crate::rig::{JoystickState, Mode, Target};
use crate::stats::percentiles;

/// Writes a small, untrained checkpoint (small head, tiny synthetic encoder)
/// whose outputs stay well inside [-1, 1]: enough to drive autonomy in tests.
pub fn write_small_checkpoint(dir: &Path, seed: i64) -> Result<(), String> {
    tch::manual_seed(seed);
    let mut p = Policy::new("small", HeadConfig::small(), EncoderSource::Synthetic { seed: seed as u64, config: EncoderConfig::TINY }, tch::Device::Cpu).map_err(|e| e.to_string())?;
    p.toml.stats = StateStats { mean: [0.3, 0.1, -0.1], std: [0.1, 0.1, 0.1] };
    p.save(dir).map_err(|e| e.to_string())
}

/// What the override benchmark found.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct OverrideBench {
    pub overrides: usize,
    /// Pad event to the first zero MOTION the emulator accepted, ms.
    pub latencies_ms: Vec<f64>,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    /// The most nonzero MOTION frames seen between a pad event and the zero
    /// (frames already on their way from the tick before; expect 0 or 1).
    pub max_nonzero_after_event: u32,
    /// Overrides whose every tick carried the override (the update said intervention).
    pub interventions_seen: usize,
    /// Autonomy handed back or stopped before the pad moved (retried).
    pub lost_autonomy: usize,
    /// Why autonomy was lost before the pad moved, with counts.
    pub reasons: std::collections::BTreeMap<String, usize>,
}

fn wait_update(h: &SessionHandle, timeout: Duration, mut f: impl FnMut(&TickUpdate) -> bool) -> Option<TickUpdate> {
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        if let Some(u) = h.take_update()
            && f(&u)
        {
            return Some(u);
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    None
}

/// The session, its thread, the pad it reads, and the wire tap (when each
/// command frame left, and its three axes).
type EmulatorSession = (SessionHandle, std::thread::JoinHandle<SessionReport>, mpsc::Sender<PadInput>, Receiver<(Instant, [i16; 3])>);

/// A session over the emulator (pty, firmware, the simulated rig driven by
/// it, its camera) with `checkpoint` loaded, a pad the caller scripts, and a
/// tap on the wire.
/// `checkpoint` None: a scripted pilot (a constant proposal, answered at
/// once) instead of the policy, to time many overrides on a busy machine.
pub fn emulator_session(checkpoint: Option<&Path>, lock_dir: &Path, flip: Arc<AtomicBool>) -> Result<EmulatorSession, String> {
    let (pad_tx, pad_rx) = mpsc::channel();
    let (tap_tx, tap_rx) = mpsc::channel();
    let mut cfg = SessionConfig::from_choices("emulator", "sim", "none").map_err(|e| e.to_string())?;
    cfg.pad_feed = Some(PadFeed::Channel(pad_rx));
    cfg.wire_tap = Some(tap_tx);
    cfg.lock_dir = lock_dir.to_path_buf();
    cfg.goal = Target::new(3).ok();
    match checkpoint {
        Some(c) => cfg.policy = Some(c.to_path_buf()),
        None => {
            // It drives one way, then the other (as the bench flips it), so
            // a thousand runs stay clear of the soft limits.
            let f = flip.clone();
            let s = crate::rig::JoystickState::new(0.3, 0.1, -0.1);
            let sign = move || if f.load(std::sync::atomic::Ordering::Relaxed) { -1.0 } else { 1.0 };
            let p = super::pilot::ScriptedPilot::new("constant, flipped per run", move |_| JoystickState::new(s.translation * sign(), s.rotation * sign(), s.knob * sign()), |_| Duration::ZERO);
            cfg.pilot = Some(Box::new(p));
        }
    }
    cfg.recordings = lock_dir.join("recordings");
    let (h, j) = Session::spawn(cfg).map_err(|e| e.to_string())?;
    let _ = pad_tx.send(PadInput::Connected { name: "scripted pad".into() });
    // The policy loads on its own thread.
    let loaded = wait_update(&h, Duration::from_secs(60), |u| u.policy.is_some());
    if loaded.is_none() {
        let ev: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
        return Err(format!("the policy did not load: {ev:?}"));
    }
    Ok((h, j, pad_tx, tap_rx))
}

/// `n` overrides during autonomy: engage, let the policy drive a few ticks,
/// deflect the pad, time the first zero MOTION on the wire, let go.
pub fn run_override_bench(n: usize, checkpoint: Option<&Path>, lock_dir: &Path, mut progress: impl FnMut(usize)) -> Result<OverrideBench, String> {
    let flip = Arc::new(AtomicBool::new(false));
    let (h, j, pad, tap) = emulator_session(checkpoint, lock_dir, flip.clone())?;
    let mut failures_in_a_row = 0;
    let goal = Target::new(3).map_err(|e| e.to_string())?;
    let period = super::core::LoopConfig::default().tick();
    let mut out = OverrideBench::default();
    let mut attempts = 0;
    while out.latencies_ms.len() < n {
        attempts += 1;
        if failures_in_a_row >= 30 || attempts > n * 10 + 100 {
            // Report what was measured, with the reasons, rather than nothing.
            *out.reasons.entry(format!("gave up after {failures_in_a_row} failed attempts in a row")).or_default() += 1;
            break;
        }
        failures_in_a_row += 1;
        // From manual, at rest.
        let u = wait_update(&h, Duration::from_secs(2), |_| true).ok_or("no updates from the session")?;
        if u.record.mode == Mode::Stopped {
            out.lost_autonomy += 1;
            *out.reasons.entry(format!("stopped: {}", u.last_reason.map(|r| r.to_string()).unwrap_or_default())).or_default() += 1;
            let _ = h.send(SessionCommand::Loop(Request::ReArm));
            std::thread::sleep(Duration::from_millis(300));
            continue;
        }
        let _ = h.send(SessionCommand::Loop(Request::EngageAutonomy { goal, confirmed: true }));
        let mut autonomous = 0;
        let engaged = wait_update(&h, Duration::from_secs(3), |u| {
            if u.record.mode == Mode::Autonomous && !u.record.commanded.is_zero() {
                autonomous += 1;
            } else if u.record.mode != Mode::Autonomous && autonomous > 0 {
                autonomous = 0;
            }
            autonomous >= 3
        });
        if engaged.is_none() {
            out.lost_autonomy += 1;
            let reason = h.take_update().and_then(|u| u.last_reason).map(|r| r.to_string()).unwrap_or_else(|| "never engaged".into());
            *out.reasons.entry(reason).or_default() += 1;
            let evs: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
            if let Some(l) = evs.last() {
                *out.reasons.entry(l.clone()).or_default() += 1;
            }
            let _ = h.send(SessionCommand::Loop(Request::Disengage));
            continue;
        }
        // A real pad event comes at any moment of the tick: a random phase,
        // not just after an update (which would always wait a whole tick).
        std::thread::sleep(Duration::from_secs_f64(rand::random::<f64>() * period.as_secs_f64()));
        while tap.try_recv().is_ok() {}
        let sign = if out.latencies_ms.len() % 2 == 0 { 0.6 } else { -0.6 };
        let t0 = Instant::now();
        let _ = pad.send(PadInput::Axis(PadAxis::LeftStickY, sign));
        let mut nonzero = 0;
        let mut zero_at = None;
        while t0.elapsed() < Duration::from_secs(1) {
            match tap.recv_timeout(Duration::from_millis(200)) {
                Ok((at, v)) if at >= t0 => {
                    if v == [0, 0, 0] {
                        zero_at = Some(at);
                        break;
                    }
                    nonzero += 1;
                }
                Ok(_) => {}
                Err(_) => {}
            }
        }
        let _ = pad.send(PadInput::Axis(PadAxis::LeftStickY, 0.0));
        // Did the loop see the override (and not some other hand-back)?
        let after = wait_update(&h, Duration::from_millis(500), |u| u.record.mode != Mode::Autonomous);
        if after.as_ref().is_some_and(|u| u.last_reason == Some(super::faults::Fault::Override)) {
            out.interventions_seen += 1;
        }
        match zero_at {
            Some(z) => {
                failures_in_a_row = 0;
                flip.store(!flip.load(Ordering::Relaxed), Ordering::Relaxed);
                out.latencies_ms.push(z.duration_since(t0).as_secs_f64() * 1e3);
                out.max_nonzero_after_event = out.max_nonzero_after_event.max(nonzero);
                progress(out.latencies_ms.len());
            }
            None => *out.reasons.entry("no zero MOTION within 1 s of the pad event".into()).or_default() += 1,
        }
        // Manual, pad at rest, a few ticks.
        let mut rest = 0;
        wait_update(&h, Duration::from_secs(1), |u| {
            if u.record.mode == Mode::Manual && u.record.commanded.is_zero() {
                rest += 1;
            }
            rest >= 2
        });
        h.drain_events();
    }
    let _ = h.send(SessionCommand::Shutdown);
    let _ = j.join();
    let [p50, p99, max] = percentiles(out.latencies_ms.clone(), [50.0, 99.0, 100.0]);
    out.overrides = out.latencies_ms.len();
    out.p50_ms = p50;
    out.p99_ms = p99;
    out.max_ms = max;
    Ok(out)
}

/// Runs a session for `seconds` and reports its tick lateness; an ending
/// signal (`ended` says which came) ends it early through the session's ending.
pub fn run_jitter_bench(cfg: SessionConfig, seconds: f64, ended: impl Fn() -> Option<super::Ending>) -> Result<(SessionReport, Option<super::Ending>), String> {
    let (h, j) = Session::spawn(cfg).map_err(|e| e.to_string())?;
    let t0 = std::time::Instant::now();
    let mut why = None;
    while t0.elapsed().as_secs_f64() < seconds && why.is_none() {
        std::thread::sleep(Duration::from_millis(10).min(Duration::from_secs_f64(seconds)));
        why = ended();
    }
    let _ = h.send(why.map_or(SessionCommand::Shutdown, SessionCommand::End));
    j.join().map(|r| (r, why)).map_err(|_| "the loop thread panicked".to_string())
}
