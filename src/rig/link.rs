//! The console's end of the rig link: sends frames with a growing seq, reads
//! STATUS, counts every dropped frame by cause, and declares the link lost
//! when no STATUS came for 100 ms (or the port failed). It sends only when
//! the control loop asks; no side thread keeps the link alive.

use std::io::{self, Read, Write};
use std::time::{Duration, Instant};

use thiserror::Error;

use crate::rig::lock::{LockError, RigLock};
use crate::rig::protocol::{AxisConfig, DecodeError, FULL_SCALE, FaultCode, FrameReader, Message, Packet, RigState, SeqWindow, Status, encode};
use crate::rig::{Axis, AxisLimits, AxisPositions, AxisSpeeds, JoystickState};

/// MOTION from a joystick state (clamped; NaN becomes zero).
pub fn motion_message(s: JoystickState) -> Message {
    let q = |v: f32| (v * FULL_SCALE as f32).round() as i16;
    let s = s.clamped();
    Message::Motion([q(s.translation), q(s.rotation), q(s.knob)])
}

/// No STATUS for this long: the link is lost (spec, "The console side").
pub const LOSS_AFTER: Duration = Duration::from_millis(100);

#[derive(Debug, Error)]
pub enum LinkError {
    #[error(transparent)]
    Lock(#[from] LockError),
    #[error("cannot open the rig's port {port}: {source}; check the cable, the path, and that you are in the dialout group")]
    Open { port: String, source: serialport::Error },
    #[error("the rig's port {port} is open in {holders}; find it with `fuser -v {port}`")]
    Busy { port: String, holders: String },
    #[error("the rig's port failed: {0}")]
    Io(#[from] io::Error),
}

/// Why the link was declared lost.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LossCause {
    /// No STATUS for longer than `LOSS_AFTER`.
    Silent(Duration),
    /// The port reported an error or end of file (cable out, emulator gone).
    PortFailed(String),
}

impl std::fmt::Display for LossCause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LossCause::Silent(d) => write!(f, "no STATUS from the rig for {} ms", d.as_millis()),
            LossCause::PortFailed(e) => write!(f, "the port failed: {e}"),
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub enum LinkEvent {
    /// A fresh STATUS.
    Status(Status),
    /// The firmware latched a fault (reported once per change).
    Fault(FaultCode),
    /// The link is lost: the console commands zero, leaves autonomy, and
    /// does not re-arm by itself.
    Lost(LossCause),
    /// STATUS came back after a loss (the loss stays until acknowledged).
    Resumed,
}

/// Counters of the console's end, every drop by cause.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LinkCounters {
    pub sent: u64,
    pub received: u64,
    pub dropped_crc: u64,
    pub dropped_framing: u64,
    pub dropped_malformed: u64,
    pub dropped_stale: u64,
    pub losses: u64,
}

impl LinkCounters {
    pub fn dropped(&self) -> u64 {
        self.dropped_crc + self.dropped_framing + self.dropped_malformed + self.dropped_stale
    }

    fn count(&mut self, e: DecodeError) {
        match e {
            DecodeError::Crc => self.dropped_crc += 1,
            DecodeError::Framing | DecodeError::Short | DecodeError::Overlong => self.dropped_framing += 1,
            DecodeError::Version(_) | DecodeError::Type(_) | DecodeError::Length(_) | DecodeError::Range => self.dropped_malformed += 1,
        }
    }
}

/// Steps per unit of each axis, and how speeds and limits become CONFIG.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigGeometry {
    /// Steps per mm of translation, per degree of rotation and of knob.
    pub steps_per_unit: [f64; 3],
    /// Acceleration as top speeds per second (reach top speed in 1/x s).
    pub accel_per_s: f64,
}

impl Default for RigGeometry {
    fn default() -> Self {
        // TB6600 at 1/8 microstep (1600 steps/rev): an 8 mm lead screw gives
        // 200 steps/mm; rotation and knob via 4:1 belts give 17.8 steps/deg.
        Self { steps_per_unit: [200.0, 1600.0 * 4.0 / 360.0, 1600.0 * 4.0 / 360.0], accel_per_s: 4.0 }
    }
}

impl RigGeometry {
    pub fn config(&self, speeds: &AxisSpeeds, limits: &AxisLimits) -> [AxisConfig; 3] {
        Axis::ALL.map(|a| {
            let k = self.steps_per_unit[a as usize];
            let speed = (speeds.get(a) * k).round().clamp(1.0, u16::MAX as f64);
            let r = limits.get(a);
            AxisConfig { max_speed: speed as u16, acceleration: (speed * self.accel_per_s).round().clamp(1.0, u16::MAX as f64) as u16, min_position: (r.min * k).round() as i32, max_position: (r.max * k).round() as i32 }
        })
    }

    pub fn positions(&self, steps: [i32; 3]) -> AxisPositions {
        let mut p = AxisPositions::default();
        for a in Axis::ALL {
            p.set(a, steps[a as usize] as f64 / self.steps_per_unit[a as usize]);
        }
        p
    }
}

pub struct Link<P> {
    port: P,
    seq: u16,
    reader: FrameReader,
    window: SeqWindow,
    status: Option<Status>,
    last_status_at: Instant,
    lost: Option<LossCause>,
    /// Lost, and STATUS has come back since.
    resumed: bool,
    /// A loss not yet reported by `poll`.
    unannounced: bool,
    last_fault: Option<FaultCode>,
    counters: LinkCounters,
    /// The seq of the last MOTION sent, for the echo check.
    pub last_sent: Option<(u16, Instant)>,
}

impl<P: Read + Write> Link<P> {
    /// A link over an open port; the loss clock starts at `now`. Sends a
    /// PING so the firmware (if not armed) adopts this console's seq.
    pub fn new(port: P, now: Instant) -> Self {
        let mut l = Self {
            port,
            seq: rand::random(),
            reader: FrameReader::new(),
            window: SeqWindow::new(),
            status: None,
            last_status_at: now,
            lost: None,
            resumed: false,
            unannounced: false,
            last_fault: None,
            counters: LinkCounters::default(),
            last_sent: None,
        };
        // A leading delimiter ends whatever half frame the port held.
        let _ = l.port.write_all(&[0]);
        let _ = l.send(Message::Ping, now);
        l
    }

    /// Sends one frame; its seq.
    pub fn send(&mut self, m: Message, now: Instant) -> Result<u16, LinkError> {
        self.seq = self.seq.wrapping_add(1);
        let bytes = encode(&Packet { seq: self.seq, message: m });
        // No flush: on a tty that is tcdrain, which would block the control
        // loop until the USB transfer is done; write hands the bytes to the
        // kernel already.
        if let Err(e) = self.port.write_all(&bytes) {
            self.lose(LossCause::PortFailed(e.to_string()));
            return Err(e.into());
        }
        self.counters.sent += 1;
        self.last_sent = Some((self.seq, now));
        Ok(self.seq)
    }

    /// The control tick's MOTION: zero whenever the link is lost.
    pub fn motion(&mut self, s: JoystickState, now: Instant) -> Result<u16, LinkError> {
        let s = if self.lost.is_some() { JoystickState::ZERO } else { s };
        self.send(motion_message(s), now)
    }

    /// Reads what has arrived and checks the loss timer.
    pub fn poll(&mut self, now: Instant) -> Vec<LinkEvent> {
        let mut events = Vec::new();
        let mut buf = [0u8; 1024];
        let mut frames = Vec::new();
        loop {
            match self.port.read(&mut buf) {
                Ok(0) => {
                    self.lose_into(LossCause::PortFailed("end of file".into()), &mut events);
                    break;
                }
                Ok(n) => {
                    self.reader.push(&buf[..n], |r| frames.push(r));
                    if n < buf.len() {
                        break;
                    }
                }
                Err(e) if matches!(e.kind(), io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock) => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => {
                    self.lose_into(LossCause::PortFailed(e.to_string()), &mut events);
                    break;
                }
            }
        }
        for f in frames {
            match f {
                Err(e) => self.counters.count(e),
                Ok(Packet { seq, message: Message::Status(s) }) => {
                    // The firmware restarted: its counter starts again.
                    if s.fault == FaultCode::Reset && !self.window.is_fresh(seq) {
                        self.window.reset();
                    }
                    if !self.window.accept(seq) {
                        self.counters.dropped_stale += 1;
                        continue;
                    }
                    self.counters.received += 1;
                    self.last_status_at = now;
                    self.status = Some(s);
                    let fault = (s.state == RigState::Fault).then_some(s.fault);
                    if fault != self.last_fault {
                        if let Some(f) = fault {
                            tracing::warn!("rig fault {f}");
                            events.push(LinkEvent::Fault(f));
                        }
                        self.last_fault = fault;
                    }
                    if self.lost.is_some() && !self.resumed {
                        self.resumed = true;
                        events.push(LinkEvent::Resumed);
                    }
                    events.push(LinkEvent::Status(s));
                }
                // Console frames coming back (an echoing cable): not ours.
                Ok(_) => self.counters.dropped_malformed += 1,
            }
        }
        let silent = now.saturating_duration_since(self.last_status_at);
        if silent > LOSS_AFTER {
            self.lose(LossCause::Silent(silent));
        }
        self.announce(&mut events);
        events
    }

    fn lose_into(&mut self, cause: LossCause, events: &mut Vec<LinkEvent>) {
        self.lose(cause);
        self.announce(events);
    }

    fn announce(&mut self, events: &mut Vec<LinkEvent>) {
        if self.unannounced {
            self.unannounced = false;
            if let Some(c) = &self.lost {
                events.push(LinkEvent::Lost(c.clone()));
            }
        }
    }

    fn lose(&mut self, cause: LossCause) {
        if self.lost.is_none() {
            tracing::error!("rig link lost: {cause}");
            self.counters.losses += 1;
            self.lost = Some(cause);
            self.resumed = false;
            self.unannounced = true;
        }
    }

    /// The operator saw the loss; the link may be used again (the rig still
    /// needs ARM: the console never re-arms by itself).
    pub fn acknowledge_loss(&mut self, now: Instant) {
        self.lost = None;
        self.resumed = false;
        self.unannounced = false;
        self.last_status_at = now;
    }

    pub fn lost(&self) -> Option<&LossCause> {
        self.lost.as_ref()
    }
    pub fn status(&self) -> Option<&Status> {
        self.status.as_ref()
    }
    pub fn counters(&self) -> LinkCounters {
        self.counters
    }
    pub fn port_mut(&mut self) -> &mut P {
        &mut self.port
    }
}

/// The rig as the control loop sees it: one MOTION per tick, the few
/// commands, and what came back. `Link` over any port, and `SerialLink`
/// (a held port and its lock), are rigs.
pub trait RigLink {
    /// This tick's MOTION (zero while the link is lost).
    fn command(&mut self, s: JoystickState, now: Instant) -> Result<(), LinkError>;
    fn arm(&mut self, now: Instant) -> Result<(), LinkError>;
    fn stop(&mut self, now: Instant) -> Result<(), LinkError>;
    /// Bit 0 translation, 1 rotation, 2 knob.
    fn home(&mut self, axes: u8, now: Instant) -> Result<(), LinkError>;
    fn configure(&mut self, axes: [AxisConfig; 3], now: Instant) -> Result<(), LinkError>;
    fn poll(&mut self, now: Instant) -> Vec<LinkEvent>;
    fn status(&self) -> Option<Status>;
    fn lost(&self) -> Option<LossCause>;
    fn counters(&self) -> LinkCounters;
    /// The operator saw the loss; the link may be used again (the rig still needs ARM).
    fn acknowledge_loss(&mut self, now: Instant);
}

impl<P: Read + Write> RigLink for Link<P> {
    fn command(&mut self, s: JoystickState, now: Instant) -> Result<(), LinkError> {
        self.motion(s, now).map(|_| ())
    }
    fn arm(&mut self, now: Instant) -> Result<(), LinkError> {
        self.send(Message::Arm, now).map(|_| ())
    }
    fn stop(&mut self, now: Instant) -> Result<(), LinkError> {
        self.send(Message::Stop, now).map(|_| ())
    }
    fn home(&mut self, axes: u8, now: Instant) -> Result<(), LinkError> {
        self.send(Message::Home(axes & 7), now).map(|_| ())
    }
    fn configure(&mut self, axes: [AxisConfig; 3], now: Instant) -> Result<(), LinkError> {
        self.send(Message::Config(axes), now).map(|_| ())
    }
    fn poll(&mut self, now: Instant) -> Vec<LinkEvent> {
        Link::poll(self, now)
    }
    fn status(&self) -> Option<Status> {
        Link::status(self).copied()
    }
    fn lost(&self) -> Option<LossCause> {
        Link::lost(self).cloned()
    }
    fn counters(&self) -> LinkCounters {
        Link::counters(self)
    }
    fn acknowledge_loss(&mut self, now: Instant) {
        Link::acknowledge_loss(self, now)
    }
}

impl RigLink for SerialLink {
    fn command(&mut self, s: JoystickState, now: Instant) -> Result<(), LinkError> {
        self.link.command(s, now)
    }
    fn arm(&mut self, now: Instant) -> Result<(), LinkError> {
        RigLink::arm(&mut self.link, now)
    }
    fn stop(&mut self, now: Instant) -> Result<(), LinkError> {
        RigLink::stop(&mut self.link, now)
    }
    fn home(&mut self, axes: u8, now: Instant) -> Result<(), LinkError> {
        RigLink::home(&mut self.link, axes, now)
    }
    fn configure(&mut self, axes: [AxisConfig; 3], now: Instant) -> Result<(), LinkError> {
        RigLink::configure(&mut self.link, axes, now)
    }
    fn poll(&mut self, now: Instant) -> Vec<LinkEvent> {
        self.link.poll(now)
    }
    fn status(&self) -> Option<Status> {
        self.link.status().copied()
    }
    fn lost(&self) -> Option<LossCause> {
        self.link.lost().cloned()
    }
    fn counters(&self) -> LinkCounters {
        self.link.counters()
    }
    fn acknowledge_loss(&mut self, now: Instant) {
        self.link.acknowledge_loss(now)
    }
}

/// `--rig sim | emulator | serial:/dev/ttyACM0`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum RigChoice {
    Sim,
    Emulator,
    Serial(String),
}

#[derive(Debug, Error, PartialEq)]
#[error("'{0}' is not a rig: use sim, emulator or serial:/dev/ttyACM0")]
pub struct BadRigChoice(pub String);

impl std::str::FromStr for RigChoice {
    type Err = BadRigChoice;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "sim" => Ok(RigChoice::Sim),
            "emulator" => Ok(RigChoice::Emulator),
            t => match t.strip_prefix("serial:").filter(|p| !p.is_empty()) {
                Some(p) => Ok(RigChoice::Serial(p.to_string())),
                None => Err(BadRigChoice(s.to_string())),
            },
        }
    }
}

/// A serial port held exclusively, with the rig lock that names its holder.
pub struct SerialLink {
    pub link: Link<Box<dyn serialport::SerialPort>>,
    pub lock: RigLock,
}

/// Opens the rig on `port`: takes the lock (refused if another console
/// holds it), then the port exclusively (TIOCEXCL and flock).
pub fn open_serial(port: &str, lock_dir: &std::path::Path, now: Instant) -> Result<SerialLink, LinkError> {
    let lock = RigLock::acquire(lock_dir, port)?;
    let p = serialport::new(port, 115_200).timeout(Duration::ZERO).open().map_err(|e| {
        // TIOCEXCL gives EBUSY; serialport's flock failure says "exclusive lock".
        let d = e.description.to_lowercase();
        let busy = matches!(e.kind, serialport::ErrorKind::Io(io::ErrorKind::WouldBlock | io::ErrorKind::ResourceBusy)) || d.contains("busy") || d.contains("exclusive lock");
        if busy { LinkError::Busy { port: port.to_string(), holders: port_holders(port) } } else { LinkError::Open { port: port.to_string(), source: e } }
    })?;
    Ok(SerialLink { link: Link::new(p, now), lock })
}

/// Who has `port` open, in words, from /proc: a cathnav that holds it
/// without the rig lock here (another lock folder, or the emulator serving
/// on it) is named as such, not as "another program".
fn port_holders(port: &str) -> String {
    let Ok(want) = std::fs::canonicalize(port) else { return "another program".into() };
    let mut found = Vec::new();
    for proc_dir in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = proc_dir.file_name().to_str().and_then(|n| n.parse::<u32>().ok()) else { continue };
        if pid == std::process::id() {
            continue;
        }
        let holds = std::fs::read_dir(proc_dir.path().join("fd")).into_iter().flatten().flatten().any(|fd| std::fs::read_link(fd.path()).is_ok_and(|t| t == want));
        if holds {
            let cmd = std::fs::read(proc_dir.path().join("cmdline")).map(|b| b.split(|&c| c == 0).filter(|a| !a.is_empty()).map(|a| String::from_utf8_lossy(a).into_owned()).collect::<Vec<_>>().join(" ")).unwrap_or_default();
            found.push((pid, cmd));
        }
    }
    if found.is_empty() {
        return "another program".into();
    }
    let is_cathnav = |cmd: &str| cmd.split_whitespace().next().is_some_and(|c| c.ends_with("cathnav"));
    let named: Vec<String> = found.iter().map(|(pid, cmd)| format!("{} (pid {pid}: `{cmd}`)", if is_cathnav(cmd) { "a cathnav" } else { "another program" })).collect();
    let why = if found.iter().any(|(_, c)| is_cathnav(c)) { ", holding it without the rig lock in this lock folder (another CATHNAV_LOCK_DIR, or the emulator serving on it)" } else { "" };
    format!("{}{why}", named.join(" and "))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::emulator::{Firmware, FirmwareConfig};
    use std::collections::VecDeque;

    /// An in-memory cable to an emulated firmware on the same mock clock.
    #[derive(Default)]
    struct Cable {
        to_fw: Vec<u8>,
        from_fw: VecDeque<u8>,
        broken: bool,
    }

    impl Read for Cable {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            if self.broken {
                return Err(io::Error::other("EIO"));
            }
            if self.from_fw.is_empty() {
                return Err(io::ErrorKind::TimedOut.into());
            }
            let n = buf.len().min(self.from_fw.len());
            for b in buf.iter_mut().take(n) {
                *b = self.from_fw.pop_front().unwrap_or(0);
            }
            Ok(n)
        }
    }
    impl Write for Cable {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            self.to_fw.extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    fn shuttle(link: &mut Link<Cable>, fw: &mut Firmware, t: Duration) {
        let c = link.port_mut();
        let bytes = std::mem::take(&mut c.to_fw);
        fw.receive(&bytes, t);
        fw.tick(t);
        c.from_fw.extend(fw.take_output());
    }

    #[test]
    fn arm_move_and_see_positions_change() {
        let t0 = Instant::now();
        let mut fw = Firmware::new(FirmwareConfig::default());
        let mut link = Link::new(Cable::default(), t0);
        link.send(Message::Arm, t0).unwrap();
        let mut faults = Vec::new();
        for i in 0..50u64 {
            let t = Duration::from_millis(i * 10);
            link.motion(JoystickState::new(1.0, 0.0, -0.5), t0 + t).unwrap();
            shuttle(&mut link, &mut fw, t);
            for e in link.poll(t0 + t) {
                if let LinkEvent::Fault(f) = e {
                    faults.push(f)
                }
            }
        }
        let s = link.status().copied().unwrap();
        assert_eq!(s.state, RigState::Armed);
        assert!(s.positions[0] > 0 && s.positions[2] < 0, "{s:?}");
        assert_eq!(faults, vec![FaultCode::Reset], "RESET at power-up, then none");
        assert!(link.lost().is_none());
        assert_eq!(link.counters().dropped(), 0);
    }

    #[test]
    fn silence_over_100_ms_is_a_loss_and_motion_becomes_zero() {
        let t0 = Instant::now();
        let mut fw = Firmware::new(FirmwareConfig::default());
        let mut link = Link::new(Cable::default(), t0);
        shuttle(&mut link, &mut fw, Duration::ZERO);
        link.poll(t0);
        assert!(link.poll(t0 + Duration::from_millis(100)).is_empty());
        let ev = link.poll(t0 + Duration::from_millis(101));
        assert!(matches!(ev.as_slice(), [LinkEvent::Lost(LossCause::Silent(_))]), "{ev:?}");
        assert!(link.poll(t0 + Duration::from_millis(150)).is_empty(), "reported once");
        link.port_mut().to_fw.clear();
        link.motion(JoystickState::new(1.0, 1.0, 1.0), t0).unwrap();
        let mut out = Vec::new();
        FrameReader::new().push(&link.port_mut().to_fw, |r| out.push(r));
        assert!(matches!(out.as_slice(), [Ok(Packet { message: Message::Motion([0, 0, 0]), .. })]), "{out:?}");
        // STATUS again: Resumed, but the loss stays until acknowledged.
        shuttle(&mut link, &mut fw, Duration::from_millis(160));
        let ev = link.poll(t0 + Duration::from_millis(160));
        assert!(ev.contains(&LinkEvent::Resumed));
        assert!(link.lost().is_some());
    }

    #[test]
    fn a_port_error_is_a_loss_at_once() {
        let t0 = Instant::now();
        let mut link = Link::new(Cable { broken: true, ..Default::default() }, t0);
        let ev = link.poll(t0);
        assert!(matches!(ev.as_slice(), [LinkEvent::Lost(LossCause::PortFailed(_))]), "{ev:?}");
    }

    #[test]
    fn corrupt_and_stale_status_are_counted_not_used() {
        let t0 = Instant::now();
        let mut link = Link::new(Cable::default(), t0);
        let st = Status { echo_seq: 0, state: RigState::Disarmed, fault: FaultCode::None, positions: [1, 2, 3], velocities: [0; 3], flags: 0 };
        let good = encode(&Packet { seq: 10, message: Message::Status(st) });
        let mut bad = good.clone();
        bad[5] = bad[5].wrapping_add(1).max(1);
        let c = link.port_mut();
        c.from_fw.extend(&good);
        c.from_fw.extend(&good); // duplicate
        c.from_fw.extend(&bad);
        c.from_fw.extend(encode(&Packet { seq: 9, message: Message::Status(st) })); // older
        link.poll(t0);
        let n = link.counters();
        assert_eq!((n.received, n.dropped_stale, n.dropped_crc + n.dropped_framing), (1, 2, 1), "{n:?}");
    }

    #[test]
    fn rig_choices_parse() {
        assert_eq!("sim".parse::<RigChoice>(), Ok(RigChoice::Sim));
        assert_eq!("emulator".parse::<RigChoice>(), Ok(RigChoice::Emulator));
        assert_eq!("serial:/dev/ttyACM0".parse::<RigChoice>(), Ok(RigChoice::Serial("/dev/ttyACM0".into())));
        let e = "serial:".parse::<RigChoice>().unwrap_err();
        assert!(e.to_string().contains("serial:/dev/ttyACM0"), "{e}");
    }

    #[test]
    fn motion_quantises_the_joystick_state() {
        let m = motion_message(JoystickState::new(1.0, -1.0, f32::NAN));
        assert_eq!(m, Message::Motion([32767, -32767, 0]));
        assert_eq!(motion_message(JoystickState::new(9.0, 0.5, 0.0)), Message::Motion([32767, 16384, 0]));
    }

    #[test]
    fn geometry_gives_a_valid_config() {
        let g = RigGeometry::default();
        let c = g.config(&AxisSpeeds::default(), &AxisLimits::default());
        assert_eq!(c[0].max_speed, 5000);
        assert_eq!(c[0].max_position, 110_000);
        assert!(c.iter().all(|a| a.min_position <= a.max_position && a.acceleration > 0));
        let p = g.positions([2000, 0, 0]);
        assert!((p.translation_mm - 10.0).abs() < 1e-9);
    }
}
