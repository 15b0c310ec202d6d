//! The rig behind the session, behind one trait (`SessionRig`): the
//! simulated rig in the loop's own thread (applied once per tick), or a
//! serial link (the emulator on a pty, or the real board) on a thread of its
//! own that sends each MOTION the moment the loop hands it over and turns
//! STATUS into telemetry. `open_rig` is the one place that knows which.

use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::clock::Clock;
use super::core::Telemetry;
use crate::rig::emulator::{EmulatorThread, FirmwareConfig, SharedMechanism};
use crate::rig::link::{LinkEvent, RigChoice, RigGeometry, RigLink, open_serial};
use crate::rig::protocol::{FaultCode as RigFaultCode, RigState};
use crate::rig::{AxisLimits, AxisSpeeds, EventKind, Frame, JoystickState};
use crate::sim::{SimDrive, SimRig};
use crate::worker::Worker;

/// A simulated rig shared by the loop (which moves it) and a camera (which
/// renders it): the emulator moves it through its firmware.
pub type SharedSim = Arc<Mutex<SimDrive>>;

/// The rig as the loop sees it. The loop never asks which rig it is; it
/// asks what the rig can do (a simulated catheter behind it, a picture it
/// renders in the loop).
pub trait SessionRig: Send {
    /// "sim", "emulator /dev/pts/3", "lost: no STATUS for 100 ms".
    fn describe(&self) -> String;
    /// The link is up (always, for the simulated rig).
    fn healthy(&self) -> bool;
    /// This tick's command: the simulated rig moves one tick, a link sends MOTION.
    fn command(&mut self, c: JoystickState);
    fn arm(&mut self);
    fn stop(&mut self);
    /// Homes the axes in `mask` (bit 0 translation); false where the rig has no homing.
    fn home(&mut self, mask: u8) -> bool;
    /// The newest telemetry, stamped on the session's clock (`now` for the simulated rig).
    fn telemetry(&self, now: Duration) -> Option<Telemetry>;
    /// What the rig's thread reported since the last call.
    fn take_events(&mut self) -> Vec<(EventKind, String)>;
    /// The simulated catheter behind the rig, if there is one: the camera
    /// renders it, goals are viewed and checked on it, a reset rebuilds it.
    fn simulated(&self) -> Option<SharedSim>;
    /// Tests: the rig loses power as a board would (an emulator stops and
    /// its port goes away); false where there is nothing to unplug.
    #[cfg(test)]
    fn pull_plug(&mut self) -> bool {
        false
    }
    /// Draws the rig's picture into `f` on the loop's thread; false where a
    /// camera thread must supply pictures instead.
    fn render(&self, _f: &mut Frame) -> bool {
        false
    }
}

fn lock_sim(s: &SharedSim) -> std::sync::MutexGuard<'_, SimDrive> {
    s.lock().unwrap_or_else(|e| e.into_inner())
}

/// The simulated rig moved by the loop itself, one simulator tick per loop tick.
pub struct LoopSim(SharedSim);

impl SessionRig for LoopSim {
    fn describe(&self) -> String {
        lock_sim(&self.0).rig.config().rig_label()
    }
    fn healthy(&self) -> bool {
        true
    }
    fn command(&mut self, c: JoystickState) {
        let mut s = lock_sim(&self.0);
        s.rig.apply(c);
        s.moved_at = Some(Instant::now());
    }
    fn arm(&mut self) {}
    fn stop(&mut self) {}
    fn home(&mut self, _mask: u8) -> bool {
        false
    }
    fn telemetry(&self, now: Duration) -> Option<Telemetry> {
        Some(Telemetry { positions: lock_sim(&self.0).rig.state().positions, at: now, rig_fault: false, link_lost: false })
    }
    fn take_events(&mut self) -> Vec<(EventKind, String)> {
        Vec::new()
    }
    fn simulated(&self) -> Option<SharedSim> {
        Some(self.0.clone())
    }
    fn render(&self, f: &mut Frame) -> bool {
        lock_sim(&self.0).rig.render(f);
        true
    }
}

/// Opens the rig `choice` names: the one match on which rig is in use.
/// `sim` is the simulated catheter for `sim`, and for `emulator` when the
/// simulated camera should see the emulator's motors move it.
pub fn open_rig(choice: &RigChoice, sim: SimRig, emulator_drives_sim: bool, tap: Option<Sender<(Instant, [i16; 3])>>, lock_dir: &std::path::Path, clock: Arc<dyn Clock>) -> Result<Box<dyn SessionRig>, RigOpenError> {
    Ok(match choice {
        RigChoice::Sim => Box::new(LoopSim(Arc::new(Mutex::new(SimDrive::new(sim))))),
        RigChoice::Emulator => Box::new(LinkThread::emulator(emulator_drives_sim.then(|| Arc::new(Mutex::new(SimDrive::new(sim)))), tap, lock_dir, clock)?),
        RigChoice::Serial(p) => Box::new(LinkThread::serial(p, lock_dir, clock, "serial")?),
    })
}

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
    // Fields drop in order: the channel closes (the thread commands zero
    // and STOP), the thread is joined, then the emulator stops.
    tx: Sender<RigCmd>,
    _worker: Worker,
    pub shared: Arc<Mutex<LinkState>>,
    /// The emulator, when the session started one.
    pub emulator: Option<EmulatorThread>,
    /// The simulated catheter the emulator's motors move, if any.
    sim: Option<SharedSim>,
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
    pub fn emulator(sim: Option<SharedSim>, tap: Option<Sender<(Instant, [i16; 3])>>, lock_dir: &std::path::Path, clock: Arc<dyn Clock>) -> Result<Self, RigOpenError> {
        let mechanism = sim.clone().map(|s| s as SharedMechanism);
        let emu = EmulatorThread::spawn_tapped(FirmwareConfig::default(), mechanism, tap).map_err(RigOpenError::Emulator)?;
        let mut t = Self::serial(&emu.path, lock_dir, clock, "emulator")?;
        t.emulator = Some(emu);
        t.sim = sim;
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
        let worker = Worker::spawn("rig-link", move |_| run(Box::new(link), rx, s2, clock, describe)).map_err(RigOpenError::Thread)?;
        Ok(Self { tx, _worker: worker, shared, emulator: None, sim: None })
    }

    pub fn send(&self, c: RigCmd) {
        let _ = self.tx.send(c);
    }
}

impl SessionRig for LinkThread {
    fn describe(&self) -> String {
        lock(&self.shared).describe.clone()
    }
    fn healthy(&self) -> bool {
        lock(&self.shared).ok
    }
    fn command(&mut self, c: JoystickState) {
        self.send(RigCmd::Motion(c));
    }
    fn arm(&mut self) {
        self.send(RigCmd::Arm);
    }
    fn stop(&mut self) {
        self.send(RigCmd::Motion(JoystickState::ZERO));
        self.send(RigCmd::Stop);
    }
    fn home(&mut self, mask: u8) -> bool {
        self.send(RigCmd::Home(mask));
        true
    }
    fn telemetry(&self, _now: Duration) -> Option<Telemetry> {
        lock(&self.shared).telemetry
    }
    fn take_events(&mut self) -> Vec<(EventKind, String)> {
        std::mem::take(&mut lock(&self.shared).events)
    }
    fn simulated(&self) -> Option<SharedSim> {
        self.sim.clone()
    }
    #[cfg(test)]
    fn pull_plug(&mut self) -> bool {
        self.emulator.take().is_some_and(|e| e.shutdown().is_ok())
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
                // A write to a lost link fails every tick: the loss is
                // reported once, as the link's event, not 30 times a second.
                if let Err(e) = r
                    && link.lost().is_none()
                {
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
                    st.telemetry = Some(Telemetry { positions: g.positions(s.positions), at: clock.now(), rig_fault, link_lost: !st.ok });
                }
                LinkEvent::Fault(f) => st.events.push((EventKind::Fault, format!("rig fault: {f}"))),
                LinkEvent::Lost(c) => {
                    st.ok = false;
                    st.describe = format!("lost: {c}");
                    st.events.push((EventKind::Fault, format!("rig link lost: {c}")));
                    // Stop at once, without waiting for the telemetry budget,
                    // and say it is the link (not the rig's own fault).
                    if let Some(t) = &mut st.telemetry {
                        t.link_lost = true;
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
