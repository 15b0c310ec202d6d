//! The reference firmware (`firmware/cathnav-rig.c`), built for the host and
//! driven by a script on its own clock, against the protocol as the console
//! speaks it (the crate's encoder and decoder). Needs a C compiler (`cc`);
//! without one the tests say so and pass.

#![allow(clippy::unwrap_used)] // tests: a panic is the failure

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};

use cathnav::rig::protocol::{AxisConfig, FaultCode, FrameReader, Message, Packet, RigState, Status, encode};

/// Built once per test run (tests run in parallel).
fn firmware() -> Option<PathBuf> {
    static BUILT: std::sync::OnceLock<Option<PathBuf>> = std::sync::OnceLock::new();
    BUILT.get_or_init(build).clone()
}

fn build() -> Option<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("firmware");
    let out = std::env::temp_dir().join(format!("cathnav-fw-host-{}", std::process::id()));
    let ok = Command::new("cc").args(["-DHOST", "-O1", "-Wall", "-Wextra", "-Werror", "-o"]).arg(&out).arg(root.join("host_test.c")).status().map(|s| s.success());
    match ok {
        Ok(true) => Some(out),
        Ok(false) => panic!("the firmware does not build for the host (see the compiler's output)"),
        Err(_) => {
            eprintln!("no C compiler (cc): firmware host tests skipped");
            None
        }
    }
}

/// A script for the host firmware.
#[derive(Default)]
struct Script {
    text: String,
    seq: u16,
}

impl Script {
    fn at(&mut self, ms: u64) -> &mut Self {
        self.text += &format!("T {ms}\n");
        self
    }
    fn raw(&mut self, bytes: &[u8]) -> &mut Self {
        self.text += "W ";
        for b in bytes {
            self.text += &format!("{b:02x}");
        }
        self.text += "\n";
        self
    }
    fn send(&mut self, m: Message) -> &mut Self {
        self.seq = self.seq.wrapping_add(1);
        let w = encode(&Packet { seq: self.seq, message: m });
        self.raw(&w)
    }
    fn switch(&mut self, axis: u8, closed: bool) -> &mut Self {
        self.text += &format!("S {axis} {}\n", u8::from(closed));
        self
    }
}

#[derive(Debug, Default)]
struct Run {
    statuses: Vec<(u64, Status)>,
    enables: Vec<(u64, bool)>,
}

fn run(fw: &PathBuf, script: &Script) -> Run {
    let mut child = Command::new(fw).stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().unwrap();
    child.stdin.take().unwrap().write_all(script.text.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    let mut r = Run::default();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let mut it = line.split_whitespace();
        let first = it.next().unwrap_or("");
        if first == "E" {
            let ms = it.next().and_then(|s| s.parse().ok()).unwrap();
            r.enables.push((ms, it.next() == Some("1")));
            continue;
        }
        let ms: u64 = first.parse().unwrap();
        let hex = it.next().unwrap();
        let bytes: Vec<u8> = (0..hex.len()).step_by(2).map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap()).collect();
        let mut got = Vec::new();
        FrameReader::new().push(&bytes, |f| got.push(f));
        match got.as_slice() {
            [Ok(Packet { message: Message::Status(s), .. })] => r.statuses.push((ms, *s)),
            other => panic!("the firmware sent something the console cannot read: {other:?} from {hex}"),
        }
    }
    r
}

fn armed_script() -> Script {
    let mut s = Script { seq: 500, ..Default::default() };
    s.at(2).send(Message::Ping).send(Message::Arm);
    s
}

#[test]
fn powers_up_in_reset_then_arms_and_moves() {
    let Some(fw) = firmware() else { return };
    let mut s = armed_script();
    for t in (10..=300).step_by(10) {
        s.at(t).send(Message::Motion([32767, 0, -16384]));
    }
    let r = run(&fw, &s);
    let (_, first) = r.statuses[0];
    assert_eq!((first.state, first.fault), (RigState::Fault, FaultCode::Reset));
    assert!(!first.positions_valid());
    let (_, last) = *r.statuses.last().unwrap();
    assert_eq!(last.state, RigState::Armed, "{last:?}");
    assert_eq!(last.echo_seq, s.seq, "STATUS echoes the last accepted frame");
    assert!(last.positions[0] > 0 && last.positions[2] < 0 && last.positions[1] == 0, "{last:?}");
    // 8000 steps/s^2: top speed (2000 steps/s) after 250 ms, not before.
    assert_eq!(last.velocities[0], 32767);
    let early = r.statuses.iter().find(|(ms, _)| *ms == 110).map(|(_, s)| s.velocities[0]);
    assert!(early.is_some_and(|v| v < 32767 / 2), "accelerates: {early:?}");
    // STATUS at least every 20 ms.
    assert!(r.statuses.windows(2).all(|w| w[1].0 - w[0].0 <= 20));
}

#[test]
fn the_watchdog_trips_100_ms_after_the_last_motion_and_the_drivers_go_off() {
    let Some(fw) = firmware() else { return };
    let mut s = armed_script();
    for t in (10..=200).step_by(10) {
        s.at(t).send(Message::Motion([32767, 0, 0]));
    }
    s.at(1000);
    let r = run(&fw, &s);
    let trip = r.statuses.iter().find(|(_, st)| st.fault == FaultCode::Watchdog).map(|(ms, _)| *ms);
    assert_eq!(trip, Some(300), "last MOTION at 200 ms, firmware clock");
    let off = r.enables.iter().rev().find(|(_, on)| !on).map(|(ms, _)| *ms).unwrap();
    assert!(off > 300 && off <= 300 + 260, "decelerates at 8000 steps/s^2, then disables: {off} ms");
    let (_, last) = *r.statuses.last().unwrap();
    assert_eq!(last.velocities, [0, 0, 0]);
    assert!(!last.positions_valid());
}

#[test]
fn stale_duplicate_and_corrupt_frames_are_dropped_and_four_are_a_link_fault() {
    let Some(fw) = firmware() else { return };
    let mut s = armed_script();
    s.at(10).send(Message::Motion([0, 0, 0]));
    let seq = s.seq;
    // A duplicate and an old frame at full speed: they must not act.
    s.raw(&encode(&Packet { seq, message: Message::Motion([32767, 0, 0]) }));
    s.raw(&encode(&Packet { seq: seq.wrapping_sub(2), message: Message::Motion([32767, 0, 0]) }));
    s.at(20).send(Message::Motion([0, 0, 0])).at(30).send(Message::Motion([0, 0, 0])).at(40);
    let r = run(&fw, &s);
    let (_, st) = *r.statuses.last().unwrap();
    assert_eq!((st.state, st.positions), (RigState::Armed, [0, 0, 0]), "two drops: no fault, no motion");

    // Two more bad frames (a CRC error, garbage) make four within 1 s: LINK.
    let mut bad = encode(&Packet { seq: s.seq + 1, message: Message::Motion([1, 0, 0]) });
    let n = bad.len();
    bad[n - 3] = bad[n - 3].wrapping_add(1).max(1);
    s.raw(&bad).raw(&[7, 7, 7, 0]).at(50);
    let r = run(&fw, &s);
    assert!(r.statuses.iter().any(|(_, st)| st.fault == FaultCode::Link), "{:?}", r.statuses.last());
}

#[test]
fn homing_stops_on_the_switches_and_makes_positions_valid() {
    let Some(fw) = firmware() else { return };
    let mut c = [AxisConfig::default(); 3];
    c[1].min_position = -50;
    let mut s = Script { seq: 7, ..Default::default() };
    s.at(2).send(Message::Ping).send(Message::Config(c)).send(Message::Arm).send(Message::Home(0b111));
    for t in (10..=200).step_by(10) {
        s.at(t).send(Message::Motion([0, 0, 0]));
    }
    s.switch(0, true).switch(1, true).switch(2, true);
    s.at(210).send(Message::Motion([0, 0, 0])).at(220);
    let r = run(&fw, &s);
    let (_, st) = *r.statuses.last().unwrap();
    assert!(st.positions_valid(), "{st:?}");
    assert_eq!(st.positions[1], -50, "CONFIG (while not armed) set the minimum");
    assert_eq!(st.flags & 7, 7);
    assert_eq!(st.state, RigState::Armed);
    // Then driving onto a closed switch is a LIMIT fault.
    s.send(Message::Motion([-32767, 0, 0])).at(230);
    let r = run(&fw, &s);
    assert!(r.statuses.iter().any(|(_, st)| st.fault == FaultCode::Limit));
}
