//! The session on its own thread: commands handled as they come, each tick
//! started on its deadline, every snapshot and event passed to the clients.

use std::sync::mpsc::RecvTimeoutError;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::open::{SessionConfig, SessionError};
use super::runtime::{Runtime, SessionReport};
use super::session::{SessionCommand, SessionEnds, SessionHandle, TickUpdate, channels};

/// The session on its own thread.
pub struct Session;

impl Session {
    /// Opens the devices (errors come back here), then runs the loop on its
    /// own thread until `Shutdown` or until every client handle is dropped
    /// (the rig is brought to rest either way). The thread's result is the
    /// session's report (ticks, overruns, jitter).
    pub fn spawn(cfg: SessionConfig) -> Result<(SessionHandle, JoinHandle<SessionReport>), SessionError> {
        let (handle, ends) = channels();
        let rt = Runtime::new(cfg)?;
        let j = std::thread::Builder::new().name("control-loop".into()).spawn(move || run(rt, ends)).map_err(SessionError::Thread)?;
        Ok((handle, j))
    }
}

fn publish(rt: &mut Runtime, ends: &SessionEnds, u: TickUpdate) {
    for e in rt.take_events() {
        ends.event(e);
    }
    ends.publish(u);
}

fn run(mut rt: Runtime, ends: SessionEnds) -> SessionReport {
    raise_priority();
    let period = rt.loop_config().tick();
    let mut ticks = 0u64;
    let mut deadline = Instant::now() + period;
    loop {
        if rt.lockstep() {
            loop {
                match ends.commands.try_recv() {
                    Ok(c) => rt.handle(c),
                    Err(std::sync::mpsc::TryRecvError::Empty) => break,
                    Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                        rt.handle(SessionCommand::Shutdown);
                        break;
                    }
                }
            }
        } else {
            // Commands are handled as they come; the tick starts on its deadline.
            loop {
                let now = Instant::now();
                if now >= deadline {
                    break;
                }
                let left = deadline - now;
                if left > Duration::from_millis(2) {
                    match ends.commands.recv_timeout(left - Duration::from_millis(1)) {
                        Ok(c) => rt.handle(c),
                        Err(RecvTimeoutError::Timeout) => {}
                        Err(RecvTimeoutError::Disconnected) => rt.handle(SessionCommand::Shutdown),
                    }
                    if rt.ended() {
                        break;
                    }
                } else if left > Duration::from_micros(300) {
                    std::thread::sleep(left - Duration::from_micros(200));
                } else {
                    std::thread::yield_now();
                }
            }
            let late = Instant::now().saturating_duration_since(deadline);
            let overrun = late > period;
            rt.record_jitter(late, overrun);
            deadline += period;
            if overrun {
                // Missed ticks are skipped, not run in a burst.
                deadline = Instant::now() + period;
            }
        }
        if rt.ended() {
            // The last tick (zero to the rig) is a tick too: counted as its mode is.
            let u = rt.step();
            ticks += 1;
            publish(&mut rt, &ends, u);
            break;
        }
        let u = rt.step();
        ticks += 1;
        publish(&mut rt, &ends, u);
    }
    rt.report(ticks)
}

/// A loop thread that shares its cores with a console, a policy and
/// whatever else runs wants to be first: a real-time priority (SCHED_FIFO)
/// where the system allows it (root, CAP_SYS_NICE or an rtprio limit), else
/// a higher nice level, else nothing (no error: a normal user may not). The
/// threads that ask never spin for more than a fraction of a millisecond.
pub fn raise_priority() {
    // SAFETY: sched_param is plain data; pthread_self is always valid; both
    // calls only change the calling thread's scheduling.
    unsafe {
        let param = libc::sched_param { sched_priority: 10 };
        if libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) != 0 {
            let _ = libc::setpriority(libc::PRIO_PROCESS, 0, -5);
        }
    }
}
