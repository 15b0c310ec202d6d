//! The rig behind the session: the simulated rig in the loop's own thread
//! (applied once per tick), or a serial link (the emulator on a pty, or the
//! real board) on a thread of its own that sends each MOTION the moment the
//! loop hands it over and turns STATUS into telemetry.

use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::clock::Clock;
use super::core::Telemetry;
use crate::rig::emulator::{EmulatorThread, FirmwareConfig, SimDrive};
use crate::rig::link::{LinkEvent, RigGeometry, RigLink, open_serial};
use crate::rig::protocol::{Fault as RigFaultCode, RigState};
use crate::rig::{AxisLimits, AxisSpeeds, EventKind, JoystickState};

/// A simulated rig shared by the loop (which moves it) and a camera (which
/// renders it): the emulator moves it through its firmware.
pub type SharedSim = Arc<Mutex<SimDrive>>;

/// What the loop asks of a linked rig.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RigCmd {
    Motion(JoystickState),
    Arm,
    Stop,
    Home(u8),
}

/// What the link thread shares with the loop.
#[derive(Clone, Debug, Default)]
pub struct LinkState {
    pub telemetry: Option<Telemetry>,
    /// "emulator /dev/pts/3", "lost: ...".
    pub describe: String,
    pub ok: bool,
    pub events: Vec<(EventKind, String)>,
    /// Dropped frames so far (all causes, console side).
    pub dropped: u64,
}

pub struct LinkThread {
    tx: Sender<RigCmd>,
    pub shared: Arc<Mutex<LinkState>>,
    handle: Option<JoinHandle<()>>,
    /// The emulator, when the session started one (dropped last).
    pub emulator: Option<EmulatorThread>,
}

#[derive(Debug, thiserror::Error)]
pub enum RigOpenError {
    #[error(transparent)]
    Link(#[from] crate::rig::link::LinkError),
    #[error("cannot start the rig emulator: {0}")]
    Emulator(std::io::Error),
    #[error("cannot start the rig thread: {0}")]
    Thread(std::io::Error),
}

impl LinkThread {
    /// Starts the emulator on a fresh pty (driving `sim`, if given) and links to it.
    pub fn emulator(sim: Option<SimDrive>, tap: Option<Sender<(Instant, [i16; 3])>>, lock_dir: &std::path::Path, clock: Arc<dyn Clock>) -> Result<Self, RigOpenError> {
        let emu = EmulatorThread::spawn_tapped(FirmwareConfig::default(), sim, tap).map_err(RigOpenError::Emulator)?;
        let mut t = Self::serial(&emu.path, lock_dir, clock, "emulator")?;
        t.emulator = Some(emu);
        Ok(t)
    }

    /// Opens the rig on `port` (exclusively, with its lock), configures and arms it.
    pub fn serial(port: &str, lock_dir: &std::path::Path, clock: Arc<dyn Clock>, what: &str) -> Result<Self, RigOpenError> {
        let now = Instant::now();
        let mut link = open_serial(port, lock_dir, now)?;
        let g = RigGeometry::default();
        link.configure(g.config(&AxisSpeeds::default(), &AxisLimits::default()), now)?;
        link.arm(now)?;
        let describe = format!("{what} {port}");
        let shared = Arc::new(Mutex::new(LinkState { describe: describe.clone(), ok: true, ..Default::default() }));
        let (tx, rx) = mpsc::channel();
        let s2 = shared.clone();
        let handle = std::thread::Builder::new().name("rig-link".into()).spawn(move || run(Box::new(link), rx, s2, clock, describe)).map_err(RigOpenError::Thread)?;
        Ok(Self { tx, shared, handle: Some(handle), emulator: None })
    }

    pub fn send(&self, c: RigCmd) {
        let _ = self.tx.send(c);
    }

    /// The simulated rig the emulator drives, for the camera.
    pub fn sim(&self) -> Option<SharedSim> {
        self.emulator.as_ref().and_then(|e| e.sim.clone())
    }
}

impl Drop for LinkThread {
    fn drop(&mut self) {
        // Closing the channel ends the thread; it commands zero and STOP first.
        let (tx, _) = mpsc::channel();
        drop(std::mem::replace(&mut self.tx, tx));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn lock(s: &Mutex<LinkState>) -> std::sync::MutexGuard<'_, LinkState> {
    s.lock().unwrap_or_else(|e| e.into_inner())
}

/// The link thread: commands go out as they come; between them, STATUS is
/// read every millisecond.
fn run(mut link: Box<dyn RigLink + Send>, rx: Receiver<RigCmd>, shared: Arc<Mutex<LinkState>>, clock: Arc<dyn Clock>, describe: String) {
    super::runtime::raise_priority();
    let g = RigGeometry::default();
    // After ARM the rig still reports its old fault until the ARM is read:
    // that is not a new fault.
    let mut arm_sent: Option<Instant> = Some(Instant::now());
    loop {
        match rx.recv_timeout(Duration::from_millis(1)) {
            Ok(c) => {
                let now = Instant::now();
                let r = match c {
                    RigCmd::Motion(s) => link.command(s, now),
                    RigCmd::Arm => {
                        link.acknowledge_loss(now);
                        arm_sent = Some(now);
                        link.arm(now)
                    }
                    RigCmd::Stop => link.stop(now),
                    RigCmd::Home(a) => link.home(a, now),
                };
                if let Err(e) = r {
                    lock(&shared).events.push((EventKind::Fault, format!("rig: {e}")));
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => {
                let now = Instant::now();
                let _ = link.command(JoystickState::ZERO, now);
                let _ = link.stop(now);
                return;
            }
        }
        let now = Instant::now();
        let events = link.poll(now);
        if events.is_empty() {
            continue;
        }
        let mut st = lock(&shared);
        for e in events {
            match e {
                LinkEvent::Status(s) => {
                    if s.state == RigState::Armed {
                        arm_sent = None;
                    }
                    if arm_sent.is_some_and(|t| now.duration_since(t) > Duration::from_millis(300)) {
                        arm_sent = None;
                    }
                    // STOP is ours and RESET is power-up: neither is news.
                    let rig_fault = s.state == RigState::Fault && !matches!(s.fault, RigFaultCode::Stop | RigFaultCode::Reset) && arm_sent.is_none();
                    st.telemetry = Some(Telemetry { positions: g.positions(s.positions), at: clock.now(), rig_fault });
                }
                LinkEvent::Fault(f) => st.events.push((EventKind::Fault, format!("rig fault: {f}"))),
                LinkEvent::Lost(c) => {
                    st.ok = false;
                    st.describe = format!("lost: {c}");
                    st.events.push((EventKind::Fault, format!("rig link lost: {c}")));
                    // Stop at once, without waiting for the telemetry budget.
                    if let Some(t) = &mut st.telemetry {
                        t.rig_fault = true;
                    }
                }
                LinkEvent::Resumed => {
                    st.ok = true;
                    st.describe = describe.clone();
                    st.events.push((EventKind::Info, "rig link: STATUS again (re-arm to drive)".into()));
                }
            }
        }
        st.dropped = link.counters().dropped();
    }
}
