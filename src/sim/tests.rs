//! Behaviour of the simulated rig as a whole.

use std::sync::Arc;

use super::*;
use crate::rig::Target;

fn phantom() -> Arc<Phantom> {
    Arc::new(Phantom::default())
}

fn run(target: Target, seed: u64) -> Outcome {
    ExpertEpisode::new(SimConfig::default(), phantom(), target, seed, false).unwrap().run(|_| {})
}

#[test]
fn same_seed_same_frames_and_states_bit_for_bit() {
    let ph = phantom();
    let hashes = |seed: u64| {
        let mut ep = ExpertEpisode::new(SimConfig::default(), ph.clone(), Target::new(8).unwrap(), seed, true).unwrap();
        let mut out = Vec::new();
        for _ in 0..120 {
            let Some(t) = ep.next_tick() else { break };
            let f = t.frame.as_ref().unwrap();
            let s = t.command.to_array().map(f32::to_bits);
            let p = t.state.positions;
            out.push((f.content_hash(), s, p.translation_mm.to_bits(), p.knob_deg.to_bits()));
        }
        out
    };
    let a = hashes(11);
    assert_eq!(a.len(), 120);
    assert_eq!(a, hashes(11));
    let b = hashes(12);
    assert_ne!(a[0].0, b[0].0, "another seed jitters the camera");
    assert_ne!(a, b);
}

#[test]
fn expert_reaches_every_target_in_at_least_19_of_20_runs() {
    let mut report = String::new();
    let mut failed = false;
    for t in Target::all() {
        let outcomes: Vec<Outcome> = (0..20).map(|seed| run(t, 1000 + seed)).collect();
        let reached = outcomes.iter().filter(|o| o.reached).count();
        let misses: Vec<_> = outcomes.iter().filter(|o| !o.reached).map(|o| (o.seed, o.final_vessel.clone())).collect();
        report += &format!("{t}: {reached}/20 {misses:?}\n");
        failed |= reached < 19;
    }
    assert!(!failed, "{report}");
}

#[test]
fn expert_states_stay_in_range_and_look_like_the_papers() {
    let mut all = Vec::new();
    for t in Target::all() {
        for seed in 0..3 {
            let ep = ExpertEpisode::new(SimConfig::default(), phantom(), t, seed, false).unwrap();
            ep.run(|tick| all.push(tick.command));
        }
    }
    let stat = |f: fn(&JoystickState) -> f32| {
        let v: Vec<f64> = all.iter().map(|s| f(s) as f64).collect();
        assert!(v.iter().all(|x| (-1.0..=1.0).contains(x)));
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64).sqrt();
        (m, sd)
    };
    let (tm, _) = stat(|s| s.translation);
    let (rm, rs) = stat(|s| s.rotation);
    let (_, ks) = stat(|s| s.knob);
    let msg = format!("translation mean {tm:.2}, rotation {rm:.2}±{rs:.2}, knob std {ks:.2}");
    eprintln!("expert states over 27 episodes: {msg}");
    assert!((0.55..=0.85).contains(&tm), "{msg}");
    assert!(rm.abs() < 0.1 && (0.08..=0.35).contains(&rs), "{msg}");
    assert!((0.25..=0.6).contains(&ks), "{msg}");
}

#[test]
fn a_tip_pointed_into_the_wrong_branch_ends_in_the_wrong_branch() {
    // Straight up to the arch, then the knob set for P9's branch while the
    // expert would take P8's: the catheter ends in the left subclavian.
    let (cfg, ph) = (SimConfig::default(), phantom());
    let sub = ph.vessel_index("left subclavian").unwrap();
    let brachio = ph.vessel_index("brachiocephalic").unwrap();
    let arch_depth = ph.vessels[ph.vessel_index("thoracic aorta").unwrap()].end_mm();
    for (knob_sign, expect) in [(1.0f32, sub), (-1.0, brachio)] {
        let mut rig = SimRig::new(cfg, ph.clone(), 1).unwrap();
        while rig.state().positions.translation_mm < arch_depth - 20.0 {
            rig.apply(JoystickState::new(1.0, 0.0, 0.0));
        }
        // About 50 degrees of bend: the knob at +/-100 degrees.
        for _ in 0..((100.0 / cfg.speeds.knob_deg_s * cfg.fps) as usize) {
            rig.apply(JoystickState::new(0.0, 0.0, knob_sign));
        }
        for _ in 0..90 {
            rig.apply(JoystickState::new(1.0, 0.0, 0.0));
        }
        assert_eq!(rig.state().vessel, expect, "knob sign {knob_sign}");
    }
}

#[test]
fn the_rendered_tip_is_where_the_kinematics_put_it() {
    let cfg = SimConfig { camera: CameraConfig::ideal(), ..SimConfig::default() };
    let ph = phantom();
    let mut ep = ExpertEpisode::new(cfg, ph.clone(), Target::new(6).unwrap(), 3, true).unwrap();
    let mut checked = 0;
    while let Some(t) = ep.next_tick() {
        if t.index % 40 != 20 {
            continue;
        }
        let f = t.frame.as_ref().unwrap();
        let pose = ep.rig.renderer().pose;
        let cath = ep.rig.renderer().catheter_colour();
        let dark = |x: f64, y: f64| {
            let p = f.pixel(x.floor() as u32, y.floor() as u32);
            (0..3).all(|c| (p[c] as i32 - cath[c] as i32).abs() < 40)
        };
        // Half a pixel behind the tip is catheter; 2.5 mm ahead of it is not.
        let back = t.state.tip - t.state.tip_direction * 0.7;
        let (bx, by) = pose.project(back);
        assert!(dark(bx, by), "tick {}: no catheter at the tip ({bx:.1}, {by:.1})", t.index);
        let ahead = t.state.tip + t.state.tip_direction * 3.5;
        let (ax, ay) = pose.project(ahead);
        assert!(!dark(ax, ay), "tick {}: catheter drawn beyond the tip", t.index);
        checked += 1;
    }
    assert!(checked >= 5, "checked {checked} frames");
}

#[test]
fn ticks_come_at_the_configured_rate() {
    let cfg = SimConfig { fps: 20.0, ..SimConfig::default() };
    let mut ep = ExpertEpisode::new(cfg, phantom(), Target::new(1).unwrap(), 1, false).unwrap();
    let t0 = ep.next_tick().unwrap();
    let t1 = ep.next_tick().unwrap();
    assert_eq!((t0.index, t1.index), (0, 1));
    assert_eq!(t1.time.monotonic_ns - t0.time.monotonic_ns, 50_000_000);
}

#[test]
fn camera_size_is_configuration() {
    let mut cfg = SimConfig::default();
    cfg.camera.width = 96;
    cfg.camera.height = 64;
    let mut rig = SimRig::new(cfg, phantom(), 1).unwrap();
    let mut f = crate::rig::Frame::default();
    rig.render(&mut f);
    assert_eq!((f.width, f.height, f.rgb.len()), (96, 64, 96 * 64 * 3));
}

#[test]
fn bad_settings_name_the_field_and_the_fix() {
    let mut cfg = SimConfig::default();
    cfg.camera.width = 3;
    let e = SimRig::new(cfg, phantom(), 1).err().unwrap().to_string();
    assert!(e.contains("camera.width") && e.contains("16 to 4096"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("sim.toml");
    std::fs::write(&p, "fps = 30\n[camera]\nwidht = 100\n").unwrap();
    let e = SimConfig::load(&p).unwrap_err().to_string();
    assert!(e.contains("sim.toml") && e.contains("widht"), "{e}");
    std::fs::write(&p, "fps = 60\n[camera]\nwidth = 128\n").unwrap();
    let c = SimConfig::load(&p).unwrap();
    assert_eq!((c.fps, c.camera.width, c.camera.height), (60.0, 128, 224));
}

#[test]
fn an_emulator_thread_serves_a_pty_and_drives_the_simulated_rig() {
    use crate::rig::emulator::{EmulatorThread, FirmwareConfig};
    use crate::rig::link::{LinkEvent, RigLink, open_serial};
    use std::time::{Duration, Instant};
    let cfg = crate::sim::SimConfig::default();
    let rig = crate::sim::SimRig::new(cfg, std::sync::Arc::new(crate::sim::Phantom::default()), 1).unwrap();
    let relaxed = FirmwareConfig { watchdog: Duration::from_millis(400), ..Default::default() };
    let sim = Arc::new(std::sync::Mutex::new(SimDrive::new(rig)));
    let emu = EmulatorThread::spawn(relaxed, Some(sim.clone())).unwrap();
    let before = sim.lock().unwrap().rig.state().positions.translation_mm;
    let dir = tempfile::tempdir().unwrap();
    let mut s = open_serial(&emu.path, dir.path(), Instant::now()).unwrap();
    s.arm(Instant::now()).unwrap();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_millis(300) {
        s.command(crate::rig::JoystickState::new(1.0, 0.0, 0.0), Instant::now()).unwrap();
        s.poll(Instant::now());
        std::thread::sleep(Duration::from_millis(10));
    }
    let after = sim.lock().unwrap().rig.state().positions.translation_mm;
    assert!(after > before, "console -> pty -> firmware -> simulated catheter: {before} -> {after}");
    assert!(s.status().is_some_and(|st| st.positions[0] > 0));
    emu.shutdown().unwrap();
    let t1 = Instant::now();
    let mut lost = false;
    while t1.elapsed() < Duration::from_millis(500) && !lost {
        let _ = s.command(crate::rig::JoystickState::ZERO, Instant::now());
        lost = s.poll(Instant::now()).iter().any(|e| matches!(e, LinkEvent::Lost(_)));
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(lost, "the console notices the emulator is gone");
}

#[test]
fn the_motors_drive_the_simulated_rig() {
    use crate::rig::emulator::{Firmware, FirmwareConfig, Mechanism};
    use crate::rig::protocol::{FULL_SCALE, Message, Packet, encode};
    use std::time::Duration;
    const MS: Duration = Duration::from_millis(1);
    let mut fw = Firmware::new(FirmwareConfig::default());
    let mut now = Duration::ZERO;
    let mut seq = 100u16;
    let mut send = |fw: &mut Firmware, m: Message, now: Duration| {
        seq = seq.wrapping_add(1);
        fw.receive(&encode(&Packet { seq, message: m }), now);
    };
    let cfg = crate::sim::SimConfig::default();
    let rig = crate::sim::SimRig::new(cfg, std::sync::Arc::new(crate::sim::Phantom::default()), 1).unwrap();
    let mut drive = SimDrive::new(rig);
    let before = drive.rig.state().positions.translation_mm;
    send(&mut fw, Message::Arm, now);
    for _ in 0..100 {
        send(&mut fw, Message::Motion([FULL_SCALE, 0, 0]), now);
        for _ in 0..10 {
            now += MS;
            fw.tick(now);
        }
        drive.advance(fw.velocity_fractions(), now);
    }
    let after = drive.rig.state().positions.translation_mm;
    assert!(after > before, "the simulated catheter advanced: {before} -> {after}");
    assert!(drive.rig.tick_index() >= 29, "about 30 sim ticks a second: {}", drive.rig.tick_index());
}
