//! The firmware side of the rig protocol, in software: what the reference
//! firmware (`firmware/`) does on the board, so the console can be tested end
//! to end without one. Time is passed in (`now`, since power-up), so every
//! rule here is testable on a mock clock; `serve` runs it on a real port.

use std::collections::VecDeque;
use std::io::{self, Read, Write};
use std::time::{Duration, Instant};

use crate::rig::protocol::{AxisConfig, FLAG_POSITIONS_VALID, FULL_SCALE, FaultCode, FrameReader, Message, Packet, RigState, SeqWindow, Status, encode};
use crate::rig::{Axis, JoystickState};

/// The firmware's timing rules (spec values by default).
#[derive(Clone, Debug)]
pub struct FirmwareConfig {
    /// Armed and no accepted MOTION for this long: WATCHDOG.
    pub watchdog: Duration,
    /// STATUS at least this often (the spec's ceiling is 20 ms).
    pub status_period: Duration,
    /// More than `link_max_drops` dropped frames within `link_window`: LINK.
    pub link_max_drops: usize,
    pub link_window: Duration,
    /// Homing speed as a fraction of the axis's top speed.
    pub homing_fraction: f64,
    /// Where each axis really is at power-up, in steps above its limit
    /// switch (the firmware itself does not know; that is why it homes).
    pub start_above_switch: [i32; 3],
    /// The firmware's step counter at power-up (arbitrary until homed).
    pub axes: [AxisConfig; 3],
}

impl Default for FirmwareConfig {
    fn default() -> Self {
        Self { watchdog: Duration::from_millis(100), status_period: Duration::from_millis(10), link_max_drops: 3, link_window: Duration::from_secs(1), homing_fraction: 0.5, start_above_switch: [4000, 4000, 4000], axes: [AxisConfig::default(); 3] }
    }
}

/// One stepper: position counted in steps, velocity limited by acceleration.
#[derive(Clone, Debug, Default)]
struct Stepper {
    /// The firmware's counter, steps (fractional between step pulses).
    position: f64,
    /// Where the axis really is relative to its limit switch, steps.
    above_switch: f64,
    /// Steps/s.
    velocity: f64,
    homing: bool,
    homed: bool,
}

impl Stepper {
    fn switch_closed(&self) -> bool {
        self.above_switch <= 0.0
    }
}

/// What the emulator counts, for tests and the operator.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FirmwareCounters {
    pub accepted: u64,
    pub dropped_corrupt: u64,
    pub dropped_stale: u64,
    pub status_sent: u64,
}

pub struct Firmware {
    cfg: FirmwareConfig,
    axes: [AxisConfig; 3],
    state: RigState,
    fault: FaultCode,
    window: SeqWindow,
    echo_seq: u16,
    tx_seq: u16,
    steppers: [Stepper; 3],
    /// Setpoint from the last accepted MOTION, -1..=1 per axis.
    setpoint: [f64; 3],
    /// Drivers enabled (the motors hold or move).
    enabled: bool,
    /// When the watchdog was last fed (ARM or accepted MOTION).
    fed_at: Duration,
    drops: VecDeque<Duration>,
    last_tick: Duration,
    last_status: Option<Duration>,
    reader: FrameReader,
    out: Vec<u8>,
    pub counters: FirmwareCounters,
    /// A tap on the wire: every accepted MOTION, stamped when it was taken
    /// (tests and the override benchmark watch what reaches the motors).
    pub tap: Option<std::sync::mpsc::Sender<(Instant, [i16; 3])>>,
}

impl Firmware {
    /// Powers up: fault RESET, drivers off, positions not valid.
    pub fn new(cfg: FirmwareConfig) -> Self {
        let mut steppers: [Stepper; 3] = Default::default();
        for (s, start) in steppers.iter_mut().zip(cfg.start_above_switch) {
            s.above_switch = start as f64;
        }
        Self {
            axes: cfg.axes,
            cfg,
            state: RigState::Fault,
            fault: FaultCode::Reset,
            window: SeqWindow::new(),
            echo_seq: 0,
            tx_seq: 0,
            steppers,
            setpoint: [0.0; 3],
            enabled: false,
            fed_at: Duration::ZERO,
            drops: VecDeque::new(),
            last_tick: Duration::ZERO,
            last_status: None,
            reader: FrameReader::new(),
            out: Vec::new(),
            counters: FirmwareCounters::default(),
            tap: None,
        }
    }

    pub fn state(&self) -> RigState {
        self.state
    }
    pub fn fault(&self) -> FaultCode {
        self.fault
    }
    pub fn enabled(&self) -> bool {
        self.enabled
    }
    pub fn axis_config(&self) -> [AxisConfig; 3] {
        self.axes
    }

    /// Velocities as fractions of each axis's top speed (for driving the
    /// simulated rig).
    pub fn velocity_fractions(&self) -> JoystickState {
        let mut s = JoystickState::ZERO;
        for (i, axis) in Axis::ALL.iter().enumerate() {
            let top = self.axes[i].max_speed.max(1) as f64;
            s.set(*axis, (self.steppers[i].velocity / top) as f32);
        }
        s
    }

    /// When the watchdog was last fed (ARM or accepted MOTION), since power-up.
    pub fn last_fed(&self) -> Duration {
        self.fed_at
    }

    /// Every axis at standstill.
    pub fn standstill(&self) -> bool {
        self.steppers.iter().all(|s| s.velocity == 0.0)
    }

    /// The mechanism was put back where the firmware powered up (the
    /// simulated rig's new episode): counters at zero, the motors still.
    pub fn place_at_start(&mut self) {
        for (s, start) in self.steppers.iter_mut().zip(self.cfg.start_above_switch) {
            s.position = 0.0;
            s.above_switch = start as f64;
            s.velocity = 0.0;
        }
        self.setpoint = [0.0; 3];
    }

    pub fn positions(&self) -> [i32; 3] {
        self.steppers.each_ref().map(|s| s.position.round() as i32)
    }

    /// Bytes received from the console, at time `now`.
    pub fn receive(&mut self, bytes: &[u8], now: Duration) {
        // Motors up to now, but the watchdog only after these frames: they
        // were waiting in the receive buffer (an emulator that was not
        // scheduled for a while must not trip on frames it has not read).
        self.advance(now);
        let mut frames = Vec::new();
        self.reader.push(bytes, |r| frames.push(r));
        for f in frames {
            match f {
                Ok(p) => self.handle(p, now),
                Err(_) => {
                    self.counters.dropped_corrupt += 1;
                    self.dropped(now);
                }
            }
        }
    }

    /// Advances the motors to `now`, checks watchdog and limits, and queues
    /// the periodic STATUS.
    pub fn tick(&mut self, now: Duration) {
        if self.state == RigState::Armed && now.saturating_sub(self.fed_at) >= self.cfg.watchdog {
            self.trip(FaultCode::Watchdog);
        }
        self.advance(now);
        let due = self.last_status.is_none_or(|t| now.saturating_sub(t) >= self.cfg.status_period);
        if due {
            self.send_status(now);
        }
    }

    fn advance(&mut self, now: Duration) {
        let dt = now.saturating_sub(self.last_tick).as_secs_f64();
        self.last_tick = self.last_tick.max(now);
        if dt > 0.0 {
            self.step_motors(dt);
        }
    }

    /// Everything queued for the console since the last call.
    pub fn take_output(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.out)
    }

    fn dropped(&mut self, now: Duration) {
        self.drops.push_back(now);
        while self.drops.front().is_some_and(|t| now.saturating_sub(*t) > self.cfg.link_window) {
            self.drops.pop_front();
        }
        if self.drops.len() > self.cfg.link_max_drops && self.fault != FaultCode::Link {
            self.trip(FaultCode::Link);
        }
    }

    fn handle(&mut self, p: Packet, now: Duration) {
        // A PING while not armed starts a new history, so that a console
        // that restarted (its seq from anywhere) can take over a disarmed
        // rig; while armed, the window holds and stale frames never act.
        let resync = matches!(p.message, Message::Ping) && self.state != RigState::Armed;
        if resync {
            self.window.reset();
        }
        if !self.window.accept(p.seq) {
            self.counters.dropped_stale += 1;
            self.dropped(now);
            return;
        }
        self.counters.accepted += 1;
        self.echo_seq = p.seq;
        match p.message {
            Message::Arm => {
                self.fault = FaultCode::None;
                self.state = RigState::Armed;
                self.enabled = true;
                self.setpoint = [0.0; 3];
                self.fed_at = now;
                self.drops.clear();
            }
            Message::Motion(v) => {
                if let Some(t) = &self.tap {
                    let _ = t.send((Instant::now(), v));
                }
                if self.state == RigState::Armed {
                    self.setpoint = v.map(|x| x as f64 / FULL_SCALE as f64);
                    self.fed_at = now;
                }
                self.send_status(now);
            }
            Message::Stop => self.trip(FaultCode::Stop),
            Message::Home(mask) => {
                if self.state == RigState::Armed {
                    for (i, s) in self.steppers.iter_mut().enumerate() {
                        if mask & (1 << i) != 0 {
                            s.homing = true;
                            s.homed = false;
                        }
                    }
                }
            }
            Message::Config(c) => {
                if self.state != RigState::Armed {
                    self.axes = c;
                }
            }
            Message::Ping => self.send_status(now),
            // Firmware frames from the console side are nonsense: ignore.
            Message::Status(_) => {}
        }
    }

    /// Latches a fault: every axis decelerates to standstill, then the
    /// drivers are disabled; MOTION is answered with STATUS only.
    fn trip(&mut self, fault: FaultCode) {
        self.state = RigState::Fault;
        self.fault = fault;
        self.setpoint = [0.0; 3];
        // Tell the console at once, not at the next period.
        self.last_status = None;
        for s in &mut self.steppers {
            s.homing = false;
        }
        if matches!(fault, FaultCode::Watchdog | FaultCode::Limit | FaultCode::Reset) {
            for s in &mut self.steppers {
                s.homed = false;
            }
        }
    }

    fn step_motors(&mut self, dt: f64) {
        let moving = self.state == RigState::Armed;
        let mut hit_limit = false;
        let valid = self.positions_valid();
        for (i, s) in self.steppers.iter_mut().enumerate() {
            let c = self.axes[i];
            let top = c.max_speed as f64;
            let target = if !moving {
                0.0
            } else if s.homing {
                -top * self.cfg.homing_fraction
            } else {
                self.setpoint[i] * top
            };
            let accel = c.acceleration as f64;
            let dv = target - s.velocity;
            // An axis configured with no acceleration limit changes at once.
            let step = if accel > 0.0 { dv.clamp(-accel * dt, accel * dt) } else { dv };
            let v0 = s.velocity;
            s.velocity += step;
            let dx = 0.5 * (v0 + s.velocity) * dt;
            s.position += dx;
            s.above_switch += dx;
            if s.switch_closed() && s.velocity < 0.0 {
                s.velocity = 0.0;
                s.above_switch = 0.0;
                if s.homing {
                    s.homing = false;
                    s.homed = true;
                    s.position = c.min_position as f64;
                } else if moving {
                    hit_limit = true;
                }
            }
            if moving && valid && !s.homing {
                let over_max = s.position >= c.max_position as f64 && s.velocity > 0.0;
                let under_min = s.position <= c.min_position as f64 && s.velocity < 0.0;
                if over_max || under_min {
                    // The axis that hits its soft limit stops on it.
                    s.position = s.position.clamp(c.min_position as f64, c.max_position as f64);
                    s.velocity = 0.0;
                    hit_limit = true;
                }
            }
        }
        if hit_limit {
            self.trip(FaultCode::Limit);
        }
        if self.state != RigState::Armed && self.steppers.iter().all(|s| s.velocity == 0.0) {
            self.enabled = false;
        }
    }

    fn positions_valid(&self) -> bool {
        self.steppers.iter().all(|s| s.homed)
    }

    pub fn status(&self) -> Status {
        let mut flags = 0u8;
        for (i, s) in self.steppers.iter().enumerate() {
            if s.switch_closed() {
                flags |= 1 << i;
            }
        }
        if self.positions_valid() {
            flags |= FLAG_POSITIONS_VALID;
        }
        let vel = |i: usize| {
            let top = self.axes[i].max_speed.max(1) as f64;
            (self.steppers[i].velocity / top * FULL_SCALE as f64).round().clamp(-(FULL_SCALE as f64), FULL_SCALE as f64) as i16
        };
        Status { echo_seq: self.echo_seq, state: self.state, fault: self.fault, positions: self.positions(), velocities: [vel(0), vel(1), vel(2)], flags }
    }

    fn send_status(&mut self, now: Duration) {
        let p = Packet { seq: self.tx_seq, message: Message::Status(self.status()) };
        self.tx_seq = self.tx_seq.wrapping_add(1);
        self.out.extend(encode(&p));
        self.last_status = Some(now);
        self.counters.status_sent += 1;
    }
}

/// What the motors move behind the emulated firmware (the simulated
/// catheter, `sim::SimDrive`): the emulator only knows it is moved.
pub trait Mechanism: Send {
    /// Moves the mechanism up to `now` (the firmware's clock) with the
    /// motors at `velocity`, in fractions of their full speed.
    fn advance(&mut self, velocity: JoystickState, now: Duration);
    /// Whether the mechanism was put back at its start since the last call
    /// (the simulated rig's new episode): the firmware's step counters then
    /// start again from zero, or telemetry and the picture disagree.
    fn take_placed(&mut self) -> bool {
        false
    }
}

/// A mechanism the emulator moves and others watch (a camera renders it).
pub type SharedMechanism = std::sync::Arc<std::sync::Mutex<dyn Mechanism>>;

/// Serves the firmware on an open port until `stop` returns true or the
/// port fails. Reads in 1 ms slices so the watchdog is exact to about 1 ms.
/// `start` is the firmware's power-up: its clock reads `start.elapsed()`.
pub fn serve<P: Read + Write>(port: &mut P, fw: &mut Firmware, mut mechanism: Option<&mut dyn Mechanism>, start: Instant, stop: impl FnMut(&Firmware) -> bool) -> io::Result<()> {
    let advance = |fw: &mut Firmware, now: Duration| {
        if let Some(m) = mechanism.as_deref_mut() {
            if m.take_placed() {
                fw.place_at_start();
            }
            m.advance(fw.velocity_fractions(), now);
        }
    };
    serve_loop(port, fw, start, stop, advance, true)
}

/// The firmware's main loop, shared by `serve` and `EmulatorThread`: read
/// what came, run the firmware's clock, move the simulated rig, answer.
fn serve_loop<P: Read + Write>(port: &mut P, fw: &mut Firmware, start: Instant, mut stop: impl FnMut(&Firmware) -> bool, mut advance: impl FnMut(&mut Firmware, Duration), flush_each: bool) -> io::Result<()> {
    let mut buf = [0u8; 512];
    while !stop(fw) {
        let n = match port.read(&mut buf) {
            Ok(n) => n,
            Err(e) if matches!(e.kind(), io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted) => 0,
            Err(e) => return Err(e),
        };
        let now = start.elapsed();
        if n > 0 {
            fw.receive(&buf[..n], now);
        }
        fw.tick(now);
        advance(fw, now);
        let out = fw.take_output();
        if !out.is_empty() && write_or_drop(port, &out)? == 0 && flush_each {
            port.flush()?;
        }
    }
    Ok(())
}

/// Writes what the port takes now and drops the rest, as a UART does when
/// nobody reads the line: a client that is gone or stops reading fills
/// the pty's buffer, and the firmware must keep its clock (the watchdog)
/// rather than wait or give up. The framing's zero delimiters let a reader
/// that comes back resynchronise at the next packet. Returns the bytes dropped.
fn write_or_drop<P: Write>(port: &mut P, mut out: &[u8]) -> io::Result<usize> {
    while !out.is_empty() {
        match port.write(out) {
            Ok(0) => break,
            Ok(n) => out = &out[n..],
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) if matches!(e.kind(), io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock) => break,
            Err(e) => return Err(e),
        }
    }
    Ok(out.len())
}

/// An emulator running on its own thread behind a new pty, as `--rig
/// emulator` needs: the console opens `path` like a real port, so the whole
/// path (pty, framing, watchdog on its own clock) is the real one. With a
/// mechanism attached, the firmware's motors move it.
pub struct EmulatorThread {
    pub path: String,
    worker: Option<crate::worker::Worker<io::Result<()>>>,
}

impl EmulatorThread {
    pub fn spawn(cfg: FirmwareConfig, mechanism: Option<SharedMechanism>) -> io::Result<Self> {
        Self::spawn_tapped(cfg, mechanism, None)
    }

    /// As `spawn`, with every accepted MOTION also sent to `tap`.
    pub fn spawn_tapped(cfg: FirmwareConfig, mechanism: Option<SharedMechanism>, tap: Option<std::sync::mpsc::Sender<(Instant, [i16; 3])>>) -> io::Result<Self> {
        let (mut master, slave) = serialport::TTYPort::pair().map_err(io::Error::other)?;
        serialport::SerialPort::set_timeout(&mut master, Duration::from_millis(1)).map_err(io::Error::other)?;
        let path = serialport::SerialPort::name(&slave).unwrap_or_default();
        let worker = {
            crate::worker::Worker::spawn("rig-emulator", move |stop| {
                let _keep_pty_open = slave;
                // The emulator stands in for a board of its own: ask to be
                // scheduled first (refused quietly without the privilege).
                // SAFETY: sched_param is plain data; these change only the calling thread's scheduling.
                unsafe {
                    let param = libc::sched_param { sched_priority: 10 };
                    if libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) != 0 {
                        let _ = libc::setpriority(libc::PRIO_PROCESS, 0, -5);
                    }
                }
                let mut fw = Firmware::new(cfg);
                fw.tap = tap;
                let advance = |fw: &mut Firmware, now: Duration| {
                    if let Some(m) = &mechanism {
                        // A poisoned lock means a renderer panicked: keep
                        // serving the firmware regardless.
                        let mut m = m.lock().unwrap_or_else(|e| e.into_inner());
                        if m.take_placed() {
                            fw.place_at_start();
                        }
                        m.advance(fw.velocity_fractions(), now);
                    }
                };
                serve_loop(&mut master, &mut fw, Instant::now(), |_| stop.requested(), advance, false)
            })?
        };
        Ok(Self { path, worker: Some(worker) })
    }

    /// Stops the emulator (as if the board lost power) and reports how it ended.
    pub fn shutdown(mut self) -> io::Result<()> {
        match self.worker.take().map(|w| w.join()) {
            Some(Some(r)) => r,
            Some(None) => Err(io::Error::other("the emulator thread panicked")),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::protocol::FrameReader;

    const MS: Duration = Duration::from_millis(1);

    /// A line whose reader has stopped: it takes `room` bytes, then times out.
    struct FullLine {
        room: usize,
        taken: Vec<u8>,
    }

    impl Write for FullLine {
        fn write(&mut self, b: &[u8]) -> io::Result<usize> {
            if self.room == 0 {
                return Err(io::Error::new(io::ErrorKind::TimedOut, "Operation timed out"));
            }
            let n = b.len().min(self.room).min(7);
            self.room -= n;
            self.taken.extend_from_slice(&b[..n]);
            Ok(n)
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_line_nobody_reads_drops_what_it_cannot_take_instead_of_failing() {
        let mut line = FullLine { room: 20, taken: Vec::new() };
        // Partial writes are carried on until the line is full...
        assert_eq!(write_or_drop(&mut line, &[1; 12]).unwrap(), 0);
        // ...then the rest is dropped, with no error, as a UART drops it.
        assert_eq!(write_or_drop(&mut line, &[2; 12]).unwrap(), 4);
        assert_eq!(write_or_drop(&mut line, &[3; 5]).unwrap(), 5);
        assert_eq!(line.taken.len(), 20);
        // A real failure (the port gone) is still an error.
        struct Gone;
        impl Write for Gone {
            fn write(&mut self, _: &[u8]) -> io::Result<usize> {
                Err(io::Error::new(io::ErrorKind::BrokenPipe, "gone"))
            }
            fn flush(&mut self) -> io::Result<()> {
                Ok(())
            }
        }
        assert!(write_or_drop(&mut Gone, &[1]).is_err());
    }

    /// A console on a mock clock: frames in, STATUS out.
    struct Bench {
        fw: Firmware,
        seq: u16,
        now: Duration,
    }

    impl Bench {
        fn new() -> Self {
            Self { fw: Firmware::new(FirmwareConfig::default()), seq: 100, now: Duration::ZERO }
        }
        fn send(&mut self, m: Message) {
            self.seq = self.seq.wrapping_add(1);
            let w = encode(&Packet { seq: self.seq, message: m });
            self.fw.receive(&w, self.now);
        }
        fn run(&mut self, d: Duration) {
            let end = self.now + d;
            while self.now < end {
                self.now += MS;
                self.fw.tick(self.now);
            }
        }
        /// Runs while sending MOTION every 10 ms.
        fn drive(&mut self, v: [i16; 3], d: Duration) {
            let end = self.now + d;
            while self.now < end {
                self.send(Message::Motion(v));
                self.run(10 * MS);
            }
        }
        fn statuses(&mut self) -> Vec<Status> {
            let out = self.fw.take_output();
            let mut v = Vec::new();
            FrameReader::new().push(&out, |r| {
                if let Ok(Packet { message: Message::Status(s), .. }) = r {
                    v.push(s)
                }
            });
            v
        }
    }

    #[test]
    fn powers_up_in_reset_and_arms() {
        let mut b = Bench::new();
        b.run(MS);
        let s = b.statuses();
        assert_eq!(s[0].fault, FaultCode::Reset);
        assert_eq!(s[0].state, RigState::Fault);
        assert!(!s[0].positions_valid());
        b.send(Message::Arm);
        assert_eq!(b.fw.state(), RigState::Armed);
        assert_eq!(b.fw.fault(), FaultCode::None);
    }

    #[test]
    fn motion_moves_within_acceleration_and_answers_status() {
        let mut b = Bench::new();
        b.send(Message::Arm);
        b.statuses();
        b.send(Message::Motion([FULL_SCALE, 0, -FULL_SCALE]));
        let s = b.statuses();
        assert_eq!(s.len(), 1, "one STATUS per accepted MOTION");
        assert_eq!(s[0].echo_seq, b.seq);
        b.drive([FULL_SCALE, 0, -FULL_SCALE], 50 * MS);
        let p = b.fw.positions();
        // 8000 steps/s^2 for ~50 ms: v <= 400 steps/s, x <= ~10 steps.
        assert!(p[0] > 0 && p[0] <= 12, "{p:?}");
        assert!(p[2] < 0 && p[1] == 0, "{p:?}");
        b.drive([FULL_SCALE, 0, 0], 500 * MS);
        assert_eq!(b.fw.status().velocities[0], FULL_SCALE, "reaches top speed");
    }

    #[test]
    fn watchdog_trips_100_ms_after_the_last_motion() {
        let mut b = Bench::new();
        b.send(Message::Arm);
        b.drive([FULL_SCALE, 0, 0], 300 * MS);
        let last = b.now - 10 * MS; // the last MOTION
        let mut tripped = None;
        for _ in 0..200 {
            b.run(MS);
            if b.fw.fault() == FaultCode::Watchdog {
                tripped = Some(b.now - last);
                break;
            }
        }
        assert_eq!(tripped, Some(100 * MS));
        // It decelerates, then disables; positions no longer valid.
        b.run(500 * MS);
        assert!(!b.fw.enabled());
        assert_eq!(b.fw.status().velocities, [0, 0, 0]);
        // Latched: MOTION does not move it until ARM.
        let p = b.fw.positions();
        b.drive([FULL_SCALE, 0, 0], 50 * MS);
        assert_eq!(b.fw.positions(), p);
        assert_eq!(b.fw.fault(), FaultCode::Watchdog);
    }

    #[test]
    fn stale_and_duplicate_frames_are_dropped() {
        let mut b = Bench::new();
        b.send(Message::Arm);
        let w = encode(&Packet { seq: b.seq, message: Message::Motion([FULL_SCALE, 0, 0]) });
        b.fw.receive(&w, b.now); // duplicate of ARM's seq
        let old = encode(&Packet { seq: b.seq.wrapping_sub(5), message: Message::Motion([FULL_SCALE, 0, 0]) });
        b.fw.receive(&old, b.now);
        assert_eq!(b.fw.counters.dropped_stale, 2);
        b.run(20 * MS);
        assert_eq!(b.fw.positions(), [0, 0, 0], "dropped frames never act");
        assert_eq!(b.fw.state(), RigState::Armed, "two drops are not a LINK fault");
    }

    #[test]
    fn more_than_three_bad_frames_in_a_second_is_a_link_fault() {
        let mut b = Bench::new();
        b.send(Message::Arm);
        for i in 0..3 {
            b.fw.receive(&[1, 2, 3, 0], b.now);
            b.drive([0, 0, 0], 200 * MS);
            assert_eq!(b.fw.state(), RigState::Armed, "after {} drops", i + 1);
        }
        b.fw.receive(&[1, 2, 3, 0], b.now);
        assert_eq!(b.fw.fault(), FaultCode::Link);
        // Spread over more than a second, four drops are fine.
        let mut b = Bench::new();
        b.send(Message::Arm);
        for _ in 0..4 {
            b.fw.receive(&[1, 2, 3, 0], b.now);
            b.drive([0, 0, 0], 400 * MS);
        }
        assert_eq!(b.fw.state(), RigState::Armed);
    }

    #[test]
    fn homing_finds_the_switch_and_makes_positions_valid() {
        let mut b = Bench::new();
        b.send(Message::Arm);
        b.send(Message::Home(0b111));
        b.drive([0, 0, 0], 6000 * MS);
        let s = b.fw.status();
        assert!(s.positions_valid(), "{s:?}");
        assert_eq!(s.positions, [AxisConfig::default().min_position; 3]);
        assert!(s.limit_switch(0) && s.limit_switch(1) && s.limit_switch(2));
        assert_eq!(s.state, RigState::Armed);
    }

    #[test]
    fn limit_switch_and_soft_limits_fault() {
        // Driving onto the switch without homing: LIMIT.
        let mut b = Bench::new();
        b.send(Message::Arm);
        b.drive([-FULL_SCALE, 0, 0], 4000 * MS);
        assert_eq!(b.fw.fault(), FaultCode::Limit);
        assert!(b.fw.status().limit_switch(0));

        // After homing, the soft maximum stops the axis on it.
        let mut cfg = FirmwareConfig::default();
        cfg.axes[1].max_position = cfg.axes[1].min_position + 300;
        let mut b = Bench { fw: Firmware::new(cfg), seq: 0, now: Duration::ZERO };
        b.send(Message::Arm);
        b.send(Message::Home(0b111));
        b.drive([0, 0, 0], 6000 * MS);
        assert!(b.fw.status().positions_valid());
        b.drive([0, FULL_SCALE, 0], 1000 * MS);
        assert_eq!(b.fw.fault(), FaultCode::Limit);
        assert_eq!(b.fw.positions()[1], b.fw.axis_config()[1].max_position);
        assert!(!b.fw.status().positions_valid(), "after LIMIT the axes must be homed again");
    }

    #[test]
    fn stop_decelerates_then_disables_and_latches() {
        let mut b = Bench::new();
        b.send(Message::Arm);
        b.drive([FULL_SCALE, 0, 0], 400 * MS);
        b.send(Message::Stop);
        assert_eq!(b.fw.fault(), FaultCode::Stop);
        assert!(b.fw.enabled(), "still decelerating");
        b.drive([FULL_SCALE, 0, 0], 400 * MS);
        assert!(!b.fw.enabled());
        assert_eq!(b.fw.status().velocities, [0, 0, 0]);
    }

    #[test]
    fn config_only_while_disarmed() {
        let mut b = Bench::new();
        let mut c = [AxisConfig::default(); 3];
        c[0].max_speed = 123;
        b.send(Message::Config(c));
        assert_eq!(b.fw.axis_config()[0].max_speed, 123);
        b.send(Message::Arm);
        c[0].max_speed = 456;
        b.send(Message::Config(c));
        assert_eq!(b.fw.axis_config()[0].max_speed, 123);
    }

    #[test]
    fn status_at_least_every_20_ms() {
        let mut b = Bench::new();
        b.run(MS);
        b.statuses();
        b.run(200 * MS);
        let n = b.statuses().len();
        assert!(n >= 10, "{n} STATUS in 200 ms");
    }

    #[test]
    fn ping_resyncs_only_while_not_armed() {
        let mut b = Bench::new();
        b.send(Message::Arm);
        // A frame far in the past is stale while armed, even a PING.
        let w = encode(&Packet { seq: b.seq.wrapping_sub(1000), message: Message::Ping });
        b.fw.receive(&w, b.now);
        assert_eq!(b.fw.counters.dropped_stale, 1);
        b.send(Message::Stop);
        let w = encode(&Packet { seq: b.seq.wrapping_sub(1000), message: Message::Ping });
        b.fw.receive(&w, b.now);
        assert_eq!(b.fw.counters.dropped_stale, 1, "a new console takes over a disarmed rig");
    }
}
