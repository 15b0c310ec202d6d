//! The console process and its signals, over the emulator as its own
//! process on a pty: SIGKILL (the firmware's watchdog stops the motors),
//! SIGSTOP (the watchdog trips; after SIGCONT the session sees the rig's
//! fault and stops, latched), SIGHUP (an SSH hang-up: the session brings the
//! rig to rest itself and exits 129), and every terminating signal to a
//! recording run (the same one ending: zero, stopped, the stopping tick
//! recorded, the recording closed naming the signal, exit 128 + N).

#![allow(clippy::unwrap_used)] // tests: a panic is the failure

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_cathnav");

struct Emulator {
    child: Child,
    path: String,
    lines: mpsc::Receiver<String>,
}

impl Emulator {
    fn start() -> Self {
        let mut child = Command::new(BIN).args(["rig", "emulator", "--sim"]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut path = String::new();
        out.read_line(&mut path).unwrap();
        let (tx, lines) = mpsc::channel();
        let err = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for l in BufReader::new(err).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        Self { child, path: path.trim().to_string(), lines }
    }

    /// The firmware's state lines (one a second) until `f` holds.
    fn until(&self, secs: u64, f: impl Fn(&str) -> bool) -> Option<String> {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(secs) {
            if let Ok(l) = self.lines.recv_timeout(Duration::from_millis(100))
                && f(&l)
            {
                return Some(l);
            }
        }
        None
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn recording(dir: &std::path::Path) -> std::path::PathBuf {
    let out = Command::new(BIN).args(["run", "--pad", "none", "--drive", "0.3,0,0", "--seconds", "1", "--record"]).arg(dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    let line = text.lines().find_map(|l| l.strip_prefix("recorded ")).unwrap_or_else(|| panic!("{text}"));
    line.into()
}

/// A console-less session driving the emulated rig: the camera plays a recording.
fn session(emu: &Emulator, dir: &std::path::Path, rec: &std::path::Path) -> Child {
    Command::new(BIN)
        .args(["run", "--pad", "none", "--drive", "0.5,0,0", "--seconds", "30", "--rig"])
        .arg(format!("serial:{}", emu.path))
        .arg("--camera")
        .arg(format!("file:{}", rec.display()))
        .arg("--lock-dir")
        .arg(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The session armed the rig (the emulator says so once a second).
fn armed(emu: &Emulator, s: &mut Child) {
    if emu.until(30, |l| l.contains("Armed")).is_none() {
        let _ = s.kill();
        let mut out = String::new();
        let _ = std::io::Read::read_to_string(s.stdout.as_mut().unwrap(), &mut out);
        let _ = std::io::Read::read_to_string(s.stderr.as_mut().unwrap(), &mut out);
        panic!("the session did not arm the rig: {out}");
    }
}

fn signal(c: &Child, sig: i32) {
    // SAFETY: kill(2) on a child we started.
    assert_eq!(unsafe { libc::kill(c.id() as i32, sig) }, 0);
}

#[test]
fn console_signals_leave_the_motors_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let rec = recording(&dir.path().join("rec"));

    // SIGKILL: nothing of the console is left; the firmware's watchdog stops the motors.
    let emu = Emulator::start();
    let mut s = session(&emu, dir.path(), &rec);
    armed(&emu, &mut s);
    signal(&s, libc::SIGKILL);
    let _ = s.wait();
    let l = emu.until(5, |l| l.contains("WATCHDOG"));
    assert!(l.is_some(), "the firmware's watchdog tripped");
    drop(emu);

    // SIGHUP: the session brings the rig to rest itself (STOP, not the watchdog) and exits.
    let emu = Emulator::start();
    let mut s = session(&emu, dir.path(), &rec);
    armed(&emu, &mut s);
    signal(&s, libc::SIGHUP);
    let status = s.wait().unwrap();
    assert_eq!(status.code(), Some(128 + libc::SIGHUP), "ended by SIGHUP: {status:?}");
    let mut out = String::new();
    std::io::Read::read_to_string(s.stdout.as_mut().unwrap(), &mut out).unwrap();
    assert!(out.contains("signal: SIGHUP (the terminal hung up): bringing the rig to rest"), "{out}");
    assert!(emu.until(5, |l| l.contains("fault STOP")).is_some(), "the console sent STOP");
    drop(emu);

    // SIGSTOP for half a second: the watchdog trips; after SIGCONT the
    // session sees the rig's fault and stops (latched until re-armed).
    let emu = Emulator::start();
    let mut s = session(&emu, dir.path(), &rec);
    armed(&emu, &mut s);
    signal(&s, libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(500));
    assert!(emu.until(5, |l| l.contains("WATCHDOG")).is_some(), "the watchdog tripped while the console was stopped");
    signal(&s, libc::SIGCONT);
    std::thread::sleep(Duration::from_millis(1500));
    signal(&s, libc::SIGTERM);
    let _ = s.wait();
    let mut out = String::new();
    std::io::Read::read_to_string(s.stdout.as_mut().unwrap(), &mut out).unwrap();
    assert!(out.contains("-> STOPPED"), "the session stopped on the rig's fault: {out}");
    assert!(out.contains("WATCHDOG") || out.contains("rig reports a fault"), "{out}");

    // The cable pulled (the emulator killed): the session sees the port fail
    // or STATUS stop, commands zero and stops, latched.
    let mut emu = Emulator::start();
    let mut s = session(&emu, dir.path(), &rec);
    armed(&emu, &mut s);
    let _ = emu.child.kill();
    let _ = emu.child.wait();
    std::thread::sleep(Duration::from_millis(800));
    signal(&s, libc::SIGTERM);
    let _ = s.wait();
    let mut out = String::new();
    std::io::Read::read_to_string(s.stdout.as_mut().unwrap(), &mut out).unwrap();
    assert!(out.contains("rig link lost"), "{out}");
    assert!(out.contains("-> STOPPED"), "{out}");
}

/// The recordings in `dir`: (closed, still partial).
fn recordings_in(dir: &std::path::Path) -> (Vec<std::path::PathBuf>, Vec<std::path::PathBuf>) {
    let mut closed = Vec::new();
    let mut partial = Vec::new();
    for e in walk(dir) {
        let name = e.to_string_lossy().to_string();
        if name.ends_with(".mcap.partial") {
            partial.push(e);
        } else if name.ends_with(".mcap") {
            closed.push(e);
        }
    }
    (closed, partial)
}

fn walk(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let p = e.path();
        if p.is_dir() { out.extend(walk(&p)) } else { out.push(p) }
    }
    out
}

#[test]
fn every_ending_signal_stops_the_rig_closes_the_recording_and_names_itself() {
    use cathnav::record::reader::{Item, read_all};
    use cathnav::rig::{JoystickState, Mode};
    for (sig, name) in [(libc::SIGINT, "SIGINT"), (libc::SIGTERM, "SIGTERM"), (libc::SIGHUP, "SIGHUP"), (libc::SIGQUIT, "SIGQUIT")] {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("rec");
        let mut s = Command::new(BIN).args(["run", "--pad", "none", "--drive", "0.4,0,0", "--seconds", "60", "--record"]).arg(&rec).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        // Driving and recording: the episode's file is open.
        let t0 = Instant::now();
        while recordings_in(&rec).1.is_empty() && t0.elapsed() < Duration::from_secs(30) {
            std::thread::sleep(Duration::from_millis(50));
        }
        assert!(!recordings_in(&rec).1.is_empty(), "{name}: the run never started recording");
        std::thread::sleep(Duration::from_millis(700));
        signal(&s, sig);
        let status = s.wait().unwrap();
        let mut out = String::new();
        std::io::Read::read_to_string(s.stdout.as_mut().unwrap(), &mut out).unwrap();
        std::io::Read::read_to_string(s.stderr.as_mut().unwrap(), &mut out).unwrap();
        assert_eq!(status.code(), Some(128 + sig), "{name}: exit 128 + N: {status:?}\n{out}");
        assert!(out.contains(&format!("signal: {name}")), "{name}: named: {out}");
        let (closed, partial) = recordings_in(&rec);
        assert!(partial.is_empty(), "{name}: no .partial left: {partial:?}");
        assert_eq!(closed.len(), 1, "{name}: {closed:?}");
        let (_, items, recovered) = read_all(&closed[0]).unwrap();
        assert!(!recovered, "{name}: closed properly, not recovered");
        let ticks: Vec<_> = items.iter().filter_map(|i| if let Item::Tick(t) = i { Some(t) } else { None }).collect();
        assert!(ticks.iter().any(|t| t.commanded != JoystickState::ZERO), "{name}: it was driving");
        let last = ticks.last().unwrap();
        assert_eq!(last.mode, Mode::Stopped, "{name}: the last tick is the stopping one");
        assert_eq!(last.commanded, JoystickState::ZERO, "{name}");
        let events: Vec<_> = items.iter().filter_map(|i| if let Item::Event(e) = i { Some(e.text.clone()) } else { None }).collect();
        assert!(events.iter().any(|e| e.contains(name)), "{name}: the reason is the signal: {events:?}");
        assert!(!events.iter().any(|e| e.contains("stop key")), "{name}: {events:?}");
    }
}
