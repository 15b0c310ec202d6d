//! Console and emulated firmware end to end, over a real pseudo-terminal:
//! `cathnav rig emulator` in its own process, the console's link here.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use cathnav::rig::JoystickState;
use cathnav::rig::link::{LinkError, LinkEvent, LossCause, SerialLink, open_serial};
use cathnav::rig::lock::LockError;
use cathnav::rig::protocol::{FaultCode, Message, Packet, RigState, encode};

struct Emulator {
    child: Child,
    path: String,
    _one_at_a_time: std::sync::MutexGuard<'static, ()>,
}

/// One emulator at a time: on a loaded two-core machine, parallel emulators
/// starve each other past the 100 ms watchdog.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

impl Emulator {
    /// With the spec's 100 ms watchdog.
    fn start() -> Self {
        Self::with_watchdog(100)
    }

    /// Tests that are not about the watchdog give it room, so a scheduling
    /// hiccup of the test machine does not trip it.
    fn relaxed() -> Self {
        Self::with_watchdog(400)
    }

    fn with_watchdog(ms: u64) -> Self {
        let guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let mut child = Command::new(env!("CARGO_BIN_EXE_cathnav")).args(["rig", "emulator", "--seconds", "30", "--watchdog-ms", &ms.to_string()]).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().expect("start the emulator");
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("stdout")).read_line(&mut line).expect("its first line");
        let path = line.trim().to_string();
        assert!(path.starts_with("/dev/pts/"), "first line is the pty path: {path:?}");
        Self { child, path, _one_at_a_time: guard }
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Runs the console's loop: MOTION every 10 ms while `send` says so, polling
/// in between; stops when `until` returns true or after `limit`.
fn drive(s: &mut SerialLink, limit: Duration, mut send: impl FnMut(Duration) -> Option<JoystickState>, mut until: impl FnMut(&LinkEvent, Duration) -> bool) -> Option<Duration> {
    let t0 = Instant::now();
    let mut next = t0;
    while t0.elapsed() < limit {
        let now = Instant::now();
        if now >= next {
            if let Some(j) = send(now - t0) {
                let _ = s.link.motion(j, now);
            }
            next += Duration::from_millis(10);
        }
        for e in s.link.poll(Instant::now()) {
            if until(&e, t0.elapsed()) {
                return Some(t0.elapsed());
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    None
}

fn connect(emu: &Emulator, dir: &std::path::Path) -> SerialLink {
    let mut s = open_serial(&emu.path, dir, Instant::now()).expect("open the emulator's pty");
    s.link.send(Message::Arm, Instant::now()).expect("ARM");
    s
}

#[test]
fn arm_move_then_the_watchdog_stops_it() {
    // A 100 ms deadline is real time: on a loaded test machine either
    // process may be descheduled that long. An attempt whose move phase saw
    // such a gap (in MOTION sent or STATUS received) says nothing about the
    // firmware and is run again, up to three times.
    for attempt in 1..=3 {
        let emu = Emulator::start();
        let dir = tempfile::tempdir().unwrap();
        let mut s = connect(&emu, dir.path());
        let mut sent_gap = (Duration::ZERO, Duration::ZERO);
        let mut status_gap = (Duration::ZERO, Duration::ZERO);
        drive(
            &mut s,
            Duration::from_millis(300),
            |t| {
                sent_gap.0 = sent_gap.0.max(t - sent_gap.1);
                sent_gap.1 = t;
                Some(JoystickState::new(1.0, 0.0, 0.5))
            },
            |e, t| {
                if let LinkEvent::Status(_) = e {
                    status_gap.0 = status_gap.0.max(t - status_gap.1);
                    status_gap.1 = t;
                }
                false
            },
        );
        let st = *s.link.status().expect("STATUS");
        let hiccup = sent_gap.0 > Duration::from_millis(50) || status_gap.0 > Duration::from_millis(50);
        if hiccup && attempt < 3 {
            eprintln!("attempt {attempt}: scheduling gaps {sent_gap:?} {status_gap:?}; again");
            continue;
        }
        assert_eq!(st.state, RigState::Armed, "{st:?}; gaps: MOTION {:?}, STATUS {:?}", sent_gap.0, status_gap.0);
        assert!(st.positions[0] > 0 && st.positions[2] > 0, "positions change: {st:?}");
        // Stop sending; keep listening. The watchdog must trip.
        let last = s.link.last_sent.map(|(_, t)| t).expect("sent");
        let tripped = drive(&mut s, Duration::from_millis(1000), |_| None, |e, _| matches!(e, LinkEvent::Fault(FaultCode::Watchdog)));
        assert!(tripped.is_some(), "the watchdog tripped");
        eprintln!("watchdog seen by the console {} ms after the last MOTION", last.elapsed().as_millis());
        return;
    }
}

#[test]
fn stale_and_duplicate_frames_are_dropped() {
    let emu = Emulator::relaxed();
    let dir = tempfile::tempdir().unwrap();
    let mut s = connect(&emu, dir.path());
    drive(&mut s, Duration::from_millis(50), |_| Some(JoystickState::ZERO), |_, _| false);
    let (seq, _) = s.link.last_sent.expect("sent");
    // An old frame and a duplicate, both at full speed: neither may act.
    let port = s.link.port_mut();
    port.write_all(&encode(&Packet { seq: seq.wrapping_sub(3), message: Message::Motion([32767, 0, 0]) })).unwrap();
    port.write_all(&encode(&Packet { seq, message: Message::Motion([32767, 0, 0]) })).unwrap();
    let mut echoes = Vec::new();
    drive(
        &mut s,
        Duration::from_millis(150),
        |_| Some(JoystickState::ZERO),
        |e, _| {
            if let LinkEvent::Status(st) = e {
                echoes.push(st.echo_seq);
            }
            false
        },
    );
    let st = *s.link.status().expect("STATUS");
    assert_eq!(st.positions, [0, 0, 0], "dropped frames never moved it");
    assert_eq!(st.state, RigState::Armed, "two drops are no LINK fault: {st:?}");
    // The echoed seq never goes back: the firmware never accepted the old frame.
    assert!(!echoes.is_empty());
    assert!(echoes.windows(2).all(|w| w[1].wrapping_sub(w[0]) < 32768), "{echoes:?} vs {seq}");
}

#[test]
fn corrupted_frames_lead_to_the_link_fault() {
    let emu = Emulator::relaxed();
    let dir = tempfile::tempdir().unwrap();
    let mut s = connect(&emu, dir.path());
    drive(&mut s, Duration::from_millis(50), |_| Some(JoystickState::new(0.5, 0.0, 0.0)), |_, _| false);
    let mut bad = encode(&Packet { seq: 1, message: Message::Motion([100, 0, 0]) });
    let n = bad.len();
    bad[n - 2] = bad[n - 2].wrapping_add(1).max(1); // the CRC
    for _ in 0..4 {
        s.link.port_mut().write_all(&bad).unwrap();
    }
    let link = drive(&mut s, Duration::from_millis(500), |_| Some(JoystickState::new(0.5, 0.0, 0.0)), |e, _| matches!(e, LinkEvent::Fault(FaultCode::Link)));
    assert!(link.is_some(), "LINK fault after four bad frames");
}

#[test]
fn a_killed_emulator_is_noticed_and_motion_becomes_zero() {
    let mut emu = Emulator::relaxed();
    let dir = tempfile::tempdir().unwrap();
    let mut s = connect(&emu, dir.path());
    drive(&mut s, Duration::from_millis(100), |_| Some(JoystickState::new(1.0, 0.0, 0.0)), |_, _| false);
    assert!(s.link.lost().is_none());
    emu.child.kill().unwrap();
    emu.child.wait().unwrap();
    let killed = Instant::now();
    let mut cause = None;
    let seen = drive(
        &mut s,
        Duration::from_millis(1000),
        |_| Some(JoystickState::new(1.0, 0.0, 0.0)),
        |e, _| match e {
            LinkEvent::Lost(c) => {
                cause = Some(c.clone());
                true
            }
            _ => false,
        },
    );
    assert!(seen.is_some(), "the loss is noticed");
    eprintln!("killed emulator noticed after {} ms: {:?}", killed.elapsed().as_millis(), cause);
    assert!(matches!(cause, Some(LossCause::PortFailed(_) | LossCause::Silent(_))));
}

#[test]
fn a_second_console_is_refused_and_told_who_holds_the_rig() {
    let emu = Emulator::relaxed();
    let dir = tempfile::tempdir().unwrap();
    let _first = connect(&emu, dir.path());
    match open_serial(&emu.path, dir.path(), Instant::now()) {
        Err(LinkError::Lock(LockError::Held { holder, .. })) => assert_eq!(holder.pid, std::process::id()),
        Err(e) => panic!("wrong refusal: {e}"),
        Ok(_) => panic!("a second console opened the rig"),
    }
    // Without the shared lock (another lock folder) the port itself refuses.
    let other = tempfile::tempdir().unwrap();
    match open_serial(&emu.path, other.path(), Instant::now()) {
        Err(e @ LinkError::Busy { .. }) => assert!(e.to_string().contains("fuser"), "{e}"),
        Err(e) => panic!("the port refused, but not as busy: {e}"),
        Ok(_) => panic!("the port is not exclusive"),
    }
    // The binary says who holds it.
    let out = Command::new(env!("CARGO_BIN_EXE_cathnav")).args(["rig", "status", "--port", &emu.path, "--lock-dir"]).arg(dir.path()).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("held by") && err.contains(&format!("pid {}", std::process::id())), "{err}");
}

#[test]
fn the_status_command_reads_the_emulator() {
    let emu = Emulator::relaxed();
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_cathnav")).args(["rig", "status", "--port", &emu.path, "--lock-dir"]).arg(dir.path()).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text} {}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("fault RESET"), "first STATUS after power-up: {text}");
    assert!(text.contains("not valid"), "{text}");
}

#[test]
fn the_emulator_serves_a_given_port_such_as_a_socat_pair() {
    if Command::new("socat").arg("-V").output().is_err() {
        eprintln!("socat not installed: skipped");
        return;
    }
    let _one_at_a_time = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("fw"), dir.path().join("console"));
    let mut socat = Command::new("socat").arg(format!("pty,raw,echo=0,link={}", a.display())).arg(format!("pty,raw,echo=0,link={}", b.display())).stderr(Stdio::null()).spawn().unwrap();
    let t0 = Instant::now();
    while !(a.exists() && b.exists()) && t0.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut emu = Command::new(env!("CARGO_BIN_EXE_cathnav")).args(["rig", "emulator", "--seconds", "10", "--watchdog-ms", "400", "--port"]).arg(&a).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap();
    let mut line = String::new();
    BufReader::new(emu.stdout.take().unwrap()).read_line(&mut line).unwrap();
    assert_eq!(line.trim(), a.display().to_string());
    let mut s = open_serial(&b.display().to_string(), dir.path(), Instant::now()).unwrap();
    s.link.send(Message::Arm, Instant::now()).unwrap();
    drive(&mut s, Duration::from_millis(200), |_| Some(JoystickState::new(0.0, 1.0, 0.0)), |_, _| false);
    let st = *s.link.status().expect("STATUS through socat");
    assert!(st.positions[1] > 0, "{st:?}");
    let _ = emu.kill();
    let _ = emu.wait();
    let _ = socat.kill();
    let _ = socat.wait();
}
