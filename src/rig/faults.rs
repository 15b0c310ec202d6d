//! The fault-injection run: console link -> (injected faults) -> real pty ->
//! emulated firmware, moving at full speed; measures how long the motors take
//! to stand still after the last valid MOTION, against the budget
//! (watchdog + deceleration from top speed + slack).

use std::io::{self, Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::rig::JoystickState;
use crate::rig::emulator::{self, Firmware, FirmwareConfig};
use crate::rig::link::Link;
use crate::rig::protocol::{FaultCode, Message};

/// What is done to the console's bytes once injection starts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum Injection {
    /// Each byte corrupted with this probability.
    ByteErrors(f64),
    /// `len` consecutive bytes corrupted every `every_ms`.
    Bursts { len: usize, every_ms: u64 },
    /// Every frame lost.
    Drop,
    /// Every frame sent twice.
    Duplicate,
    /// Frames swapped in pairs.
    Reorder,
    /// The console's end of the pty closed mid-move.
    Close,
}

impl Injection {
    pub fn standard() -> Vec<Injection> {
        vec![Injection::ByteErrors(1e-3), Injection::Bursts { len: 16, every_ms: 250 }, Injection::Drop, Injection::Duplicate, Injection::Reorder, Injection::Close]
    }
}

/// The console's port with faults in its write path.
struct Faulty<P> {
    inner: Option<P>,
    mode: Option<Injection>,
    rng: ChaCha8Rng,
    held: Option<Vec<u8>>,
    burst_at: Option<Instant>,
    corrupted_bytes: u64,
}

impl<P: Read + Write> Faulty<P> {
    fn corrupt(&mut self, b: &mut u8) {
        *b ^= self.rng.random_range(1..=255u8);
        self.corrupted_bytes += 1;
    }
}

impl<P: Read + Write> Read for Faulty<P> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match &mut self.inner {
            Some(p) => p.read(buf),
            None => Err(io::Error::new(io::ErrorKind::BrokenPipe, "port closed")),
        }
    }
}

impl<P: Read + Write> Write for Faulty<P> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let mut frame = buf.to_vec();
        let mut out: Vec<Vec<u8>> = Vec::new();
        match self.mode {
            None => out.push(frame),
            Some(Injection::ByteErrors(rate)) => {
                for b in frame.iter_mut() {
                    if self.rng.random_bool(rate) {
                        self.corrupt(b);
                    }
                }
                out.push(frame);
            }
            Some(Injection::Bursts { len, every_ms }) => {
                let now = Instant::now();
                if self.burst_at.is_none_or(|t| now >= t) {
                    self.burst_at = Some(now + Duration::from_millis(every_ms));
                    let start = self.rng.random_range(0..frame.len());
                    for b in frame.iter_mut().skip(start).take(len) {
                        self.corrupt(b);
                    }
                }
                out.push(frame);
            }
            Some(Injection::Drop) => {}
            Some(Injection::Duplicate) => {
                out.push(frame.clone());
                out.push(frame);
            }
            Some(Injection::Reorder) => match self.held.take() {
                None => self.held = Some(frame),
                Some(h) => {
                    out.push(frame);
                    out.push(h);
                }
            },
            Some(Injection::Close) => {
                self.inner = None;
                return Err(io::Error::new(io::ErrorKind::BrokenPipe, "port closed"));
            }
        }
        match &mut self.inner {
            Some(p) => {
                for f in out {
                    p.write_all(&f)?;
                }
                Ok(buf.len())
            }
            None => Err(io::Error::new(io::ErrorKind::BrokenPipe, "port closed")),
        }
    }

    fn flush(&mut self) -> io::Result<()> {
        match &mut self.inner {
            Some(p) => p.flush(),
            None => Ok(()),
        }
    }
}

/// One run's figures.
#[derive(Clone, Debug, Serialize)]
pub struct InjectionResult {
    pub injection: Injection,
    /// The faults the firmware latched, in order.
    pub faults: Vec<String>,
    /// From the last MOTION the firmware accepted to the first fault.
    pub trip_ms: Option<f64>,
    /// From the last MOTION the firmware accepted to every axis at rest.
    pub stop_ms: Option<f64>,
    pub budget_ms: f64,
    pub within_budget: bool,
    pub frames_sent: u64,
    pub bytes_corrupted: u64,
    pub firmware_dropped: u64,
    pub firmware_accepted: u64,
    /// The console noticed the loss (or the fault) and said so.
    pub console_saw: Option<String>,
}

#[derive(Default)]
struct Timeline {
    faults: Vec<FaultCode>,
    last_fed_before_fault: Option<Duration>,
    faulted_at: Option<Duration>,
    stopped_at: Option<Duration>,
    dropped: u64,
    accepted: u64,
}

/// Moves at full speed for `settle`, injects, and waits up to `watch` for the
/// motors to stop. Real time: about `settle + watch` at most.
pub fn run_one(injection: Injection, settle: Duration, watch: Duration, seed: u64) -> io::Result<InjectionResult> {
    let cfg = FirmwareConfig::default();
    let decel_s = cfg.axes.iter().map(|a| a.max_speed as f64 / a.acceleration.max(1) as f64).fold(0.0, f64::max);
    let budget_ms = cfg.watchdog.as_secs_f64() * 1e3 + decel_s * 1e3 + 2.0 * cfg.status_period.as_secs_f64() * 1e3;
    let (mut master, slave) = serialport::TTYPort::pair().map_err(io::Error::other)?;
    serialport::SerialPort::set_timeout(&mut master, Duration::from_millis(1)).map_err(io::Error::other)?;
    let path = serialport::SerialPort::name(&slave).unwrap_or_default();
    let done = Arc::new(AtomicBool::new(false));
    let timeline = Arc::new(Mutex::new(Timeline::default()));
    let start = Instant::now();
    let fw_thread = {
        let done = done.clone();
        let timeline = timeline.clone();
        std::thread::spawn(move || {
            let mut fw = Firmware::new(cfg);
            let _keep = slave;
            let r = emulator::serve(&mut master, &mut fw, None, start, |fw| {
                if let Ok(mut t) = timeline.lock() {
                    let f = fw.fault();
                    if f != FaultCode::None && f != FaultCode::Reset && t.faults.last() != Some(&f) {
                        t.faults.push(f);
                        if t.last_fed_before_fault.is_none() {
                            t.last_fed_before_fault = Some(fw.last_fed());
                            t.faulted_at = Some(start.elapsed());
                        }
                    }
                    if t.last_fed_before_fault.is_some() && t.stopped_at.is_none() && fw.standstill() {
                        t.stopped_at = Some(start.elapsed());
                    }
                    t.dropped = fw.counters.dropped_corrupt + fw.counters.dropped_stale;
                    t.accepted = fw.counters.accepted;
                }
                done.load(Ordering::Relaxed)
            });
            r.map(|_| ())
        })
    };
    let port = serialport::new(&path, 115_200).timeout(Duration::ZERO).open().map_err(io::Error::other)?;
    let faulty = Faulty { inner: Some(port), mode: None, rng: ChaCha8Rng::seed_from_u64(seed), held: None, burst_at: None, corrupted_bytes: 0 };
    let mut link = Link::new(faulty, Instant::now());
    let _ = link.send(Message::Arm, Instant::now());
    let tick = Duration::from_millis(33);
    let t0 = Instant::now();
    let mut next = t0;
    let mut console_saw = None;
    while t0.elapsed() < settle + watch {
        let now = Instant::now();
        if now >= next {
            if t0.elapsed() >= settle {
                link.port_mut().mode = Some(injection);
            }
            let _ = link.motion(JoystickState::new(1.0, 1.0, 1.0), now);
            next += tick;
        }
        for e in link.poll(Instant::now()) {
            if console_saw.is_none() {
                match e {
                    crate::rig::link::LinkEvent::Lost(c) => console_saw = Some(format!("link lost: {c}")),
                    crate::rig::link::LinkEvent::Fault(f) if f != FaultCode::Reset => console_saw = Some(format!("fault {f}")),
                    _ => {}
                }
            }
        }
        let stopped = timeline.lock().map(|t| t.stopped_at.is_some()).unwrap_or(false);
        if stopped && console_saw.is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    done.store(true, Ordering::Relaxed);
    let _ = fw_thread.join();
    let t = timeline.lock().map_err(|_| io::Error::other("timeline poisoned"))?;
    let stop_ms = match (t.last_fed_before_fault, t.stopped_at) {
        (Some(a), Some(b)) => Some(b.saturating_sub(a).as_secs_f64() * 1e3),
        _ => None,
    };
    let trip_ms = match (t.last_fed_before_fault, t.faulted_at) {
        (Some(a), Some(b)) => Some(b.saturating_sub(a).as_secs_f64() * 1e3),
        _ => None,
    };
    let faulted = !t.faults.is_empty();
    Ok(InjectionResult {
        injection,
        faults: t.faults.iter().map(|f| f.to_string()).collect(),
        trip_ms,
        stop_ms,
        budget_ms,
        // No fault at all (mild byte errors) is within budget: it kept moving
        // on valid frames only.
        within_budget: if faulted { stop_ms.is_some_and(|s| s <= budget_ms) } else { true },
        frames_sent: link.counters().sent,
        bytes_corrupted: link.port_mut().corrupted_bytes,
        firmware_dropped: t.dropped,
        firmware_accepted: t.accepted,
        console_saw,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lost_and_duplicated_frames_stop_the_motors_over_a_pty() {
        for inj in [Injection::Drop, Injection::Duplicate, Injection::Close] {
            let r = run_one(inj, Duration::from_millis(400), Duration::from_millis(800), 1).unwrap();
            assert!(!r.faults.is_empty(), "{r:?}");
            assert!(r.stop_ms.is_some(), "the motors stopped: {r:?}");
            assert!(r.console_saw.is_some(), "the console said so: {r:?}");
        }
    }
}
