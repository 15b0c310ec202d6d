//! `cathnav rig ...`: the firmware emulator, a link check, and the
//! fault-injection run.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Subcommand;

use crate::rig::emulator::{self, Firmware, FirmwareConfig, Mechanism};
use crate::rig::link::{LinkEvent, RigGeometry, open_serial};
use crate::rig::lock::default_lock_dir;
use crate::rig::protocol::Message;
use crate::rig::{AxisLimits, AxisSpeeds, JoystickState};
use crate::sim::SimDrive;

#[derive(Subcommand, Debug)]
pub enum RigCommand {
    /// The firmware, emulated: serves the rig protocol on a new
    /// pseudo-terminal and prints its path as the first line of output.
    Emulator {
        /// Serve on this existing port instead (e.g. one end of a socat pair).
        #[arg(long, value_name = "PATH")]
        port: Option<PathBuf>,
        /// Drive the simulated rig with the motors' velocities.
        #[arg(long)]
        sim: bool,
        /// Seed of the simulated rig.
        #[arg(long, default_value_t = 1, value_parser = super::seed, allow_negative_numbers = true)]
        seed: u64,
        /// STATUS period in ms (the spec allows at most 20).
        #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..=20))]
        status_ms: u64,
        /// Stop after this many seconds (default: run until killed).
        #[arg(long)]
        seconds: Option<f64>,
        /// Watchdog in ms. The spec's is 100; longer only for slow, loaded
        /// test machines, never in front of a rig.
        #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(10..=2000))]
        watchdog_ms: u64,
    },
    /// Opens the rig, prints what it reports, and lets go.
    Status {
        /// The rig's serial port, e.g. /dev/ttyACM0 or the emulator's pty.
        #[arg(long)]
        port: String,
        /// Where lock files live (default: $CATHNAV_LOCK_DIR, /run/lock or /tmp).
        #[arg(long)]
        lock_dir: Option<PathBuf>,
    },
    /// Arms, moves briefly, and stops: a check of cable, firmware and motors.
    Jog {
        #[arg(long)]
        port: String,
        #[arg(long)]
        lock_dir: Option<PathBuf>,
        /// Translation stick deflection, -1..=1, for `--ms`.
        #[arg(long, default_value_t = 0.2, allow_negative_numbers = true)]
        translation: f32,
        #[arg(long, default_value_t = 500)]
        ms: u64,
    },
    /// The fault-injection run over a pty: byte errors, bursts, dropped,
    /// duplicated and reordered frames, the port closed mid-move.
    Faults {
        /// Runs of each injection.
        #[arg(long, default_value_t = 5)]
        runs: u32,
        /// Print every run as JSON lines.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(c: RigCommand) -> anyhow::Result<()> {
    match c {
        RigCommand::Faults { runs, json } => faults(runs, json),
        RigCommand::Emulator { port, sim, seed, status_ms, seconds, watchdog_ms } => {
            let cfg = FirmwareConfig { status_period: Duration::from_millis(status_ms), watchdog: Duration::from_millis(watchdog_ms), ..Default::default() };
            let mut fw = Firmware::new(cfg);
            let mut drive = if sim {
                let rig = crate::sim::SimRig::new(crate::sim::SimConfig::default(), Arc::new(crate::sim::Phantom::default()), seed)?;
                Some(SimDrive::new(rig))
            } else {
                None
            };
            let start = Instant::now();
            let until = seconds.map(Duration::from_secs_f64);
            let mut last_report = Instant::now();
            let stop = |fw: &Firmware| {
                if sim && last_report.elapsed() >= Duration::from_secs(1) {
                    last_report = Instant::now();
                    eprintln!("emulator: {:?} fault {} steps {:?}", fw.state(), fw.fault(), fw.positions());
                }
                until.is_some_and(|u| start.elapsed() >= u)
            };
            match port {
                None => {
                    let (mut master, slave) = serialport::TTYPort::pair().context("creating a pseudo-terminal")?;
                    let name = serialport::SerialPort::name(&slave).unwrap_or_default();
                    println!("{name}");
                    std::io::stdout().flush()?;
                    serialport::SerialPort::set_timeout(&mut master, Duration::from_millis(1))?;
                    // `slave` stays open so the pty lives while no console is attached.
                    emulator::serve(&mut master, &mut fw, drive.as_mut().map(|d| d as &mut dyn Mechanism), start, stop).context("serving the emulated firmware")?;
                    drop(slave);
                }
                Some(p) => {
                    let path = p.display().to_string();
                    let mut port = serialport::new(&path, 115_200).timeout(Duration::from_millis(1)).open().with_context(|| format!("opening {path} to serve the emulator on"))?;
                    println!("{path}");
                    std::io::stdout().flush()?;
                    emulator::serve(&mut port, &mut fw, drive.as_mut().map(|d| d as &mut dyn Mechanism), start, stop).context("serving the emulated firmware")?;
                }
            }
            if let Some(d) = &drive {
                let s = d.rig.state();
                eprintln!("emulator: simulated tip at ({:.1}, {:.1}) mm", s.tip.x, s.tip.y);
            }
            Ok(())
        }
        RigCommand::Status { port, lock_dir } => {
            let dir = lock_dir.unwrap_or_else(default_lock_dir);
            let mut s = open_serial(&port, &dir, Instant::now())?;
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_millis(300) {
                std::thread::sleep(Duration::from_millis(5));
                s.link.poll(Instant::now());
            }
            let g = RigGeometry::default();
            match s.link.status() {
                Some(st) => {
                    println!("state {:?}  fault {}", st.state, st.fault);
                    println!("steps {:?}  velocities {:?}", st.positions, st.velocities);
                    let p = g.positions(st.positions);
                    println!("positions {:.2} mm, {:.2} deg, {:.2} deg ({})", p.translation_mm, p.rotation_deg, p.knob_deg, if st.positions_valid() { "valid" } else { "not valid: home the axes" });
                    println!("limit switches {:03b}", st.flags & 7);
                }
                None => anyhow::bail!("no STATUS from {port} in 300 ms: is it the rig, and is the firmware running?"),
            }
            println!("link {:?}", s.link.counters());
            Ok(())
        }
        RigCommand::Jog { port, lock_dir, translation, ms } => {
            let dir = lock_dir.unwrap_or_else(default_lock_dir);
            // A signal mid-jog stops the axis (STOP, not the watchdog) and says so.
            let sig = crate::control::Signals::install()?;
            let mut s = open_serial(&port, &dir, Instant::now())?;
            let g = RigGeometry::default();
            let now = Instant::now();
            s.link.send(Message::Config(g.config(&AxisSpeeds::default(), &AxisLimits::default())), now)?;
            s.link.send(Message::Arm, now)?;
            let t0 = Instant::now();
            let mut tick = t0;
            let mut ended = None;
            while t0.elapsed() < Duration::from_millis(ms) {
                let now = Instant::now();
                ended = sig.take();
                if ended.is_some() {
                    s.link.motion(JoystickState::ZERO, now)?;
                    break;
                }
                s.link.motion(JoystickState::new(translation, 0.0, 0.0), now)?;
                for e in s.link.poll(now) {
                    match e {
                        LinkEvent::Fault(f) => println!("fault {f}"),
                        LinkEvent::Lost(c) => anyhow::bail!("link lost: {c}"),
                        _ => {}
                    }
                }
                tick += Duration::from_millis(33);
                std::thread::sleep(tick.saturating_duration_since(Instant::now()));
            }
            s.link.send(Message::Stop, Instant::now())?;
            std::thread::sleep(Duration::from_millis(50));
            s.link.poll(Instant::now());
            if let Some(st) = s.link.status() {
                println!("after jog: state {:?} fault {} steps {:?}", st.state, st.fault, st.positions);
            }
            println!("link {:?}", s.link.counters());
            match ended {
                // Ctrl-Z mid-jog: the axis stopped, then suspended; the jog is over.
                Some(e) if !e.ends() => {
                    println!("signal: {e}: the jog stopped; suspending");
                    crate::control::ending::suspend_now();
                    Ok(())
                }
                Some(e) => {
                    println!("signal: {e}: the jog stopped");
                    Err(super::exit::Ended(e).into())
                }
                None => Ok(()),
            }
        }
    }
}

fn faults(runs: u32, json: bool) -> anyhow::Result<()> {
    use crate::rig::faults::{Injection, run_one};
    println!("{:<34} {:>5} {:>15} {:>9} {:>7} {:>9} {:>7}  faults / console", "injection", "runs", "trip min..max", "stop max", "budget", "in budget", "drops");
    let mut all_ok = true;
    for inj in Injection::standard() {
        let mut worst: Option<f64> = None;
        let mut trips: Vec<f64> = Vec::new();
        let mut ok = 0;
        let mut drops = 0;
        let mut faults = std::collections::BTreeSet::new();
        let mut saw = std::collections::BTreeSet::new();
        let mut budget = 0.0;
        // Mild byte errors need longer to show anything.
        let watch = if matches!(inj, Injection::ByteErrors(_)) { Duration::from_secs(5) } else { Duration::from_millis(1500) };
        for r in 0..runs {
            let res = run_one(inj, Duration::from_millis(500), watch, u64::from(r) + 1)?;
            if json {
                println!("{}", serde_json::to_string(&res)?);
            }
            budget = res.budget_ms;
            trips.extend(res.trip_ms);
            worst = match (worst, res.stop_ms) {
                (Some(a), Some(b)) => Some(a.max(b)),
                (a, b) => a.or(b),
            };
            ok += u32::from(res.within_budget);
            drops += res.firmware_dropped;
            faults.extend(res.faults.iter().cloned());
            // The kind of message, not its varying figures.
            saw.extend(res.console_saw.iter().map(|s| s.split(" for ").next().unwrap_or(s).to_string()));
        }
        all_ok &= ok == runs;
        println!(
            "{:<34} {:>5} {:>15} {:>9} {:>7.0} {:>9} {:>7}  {} / {}",
            format!("{inj:?}"),
            runs,
            if trips.is_empty() {
                "-".to_string()
            } else {
                let lo = trips.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = trips.iter().copied().fold(0.0, f64::max);
                format!("{lo:.0}..{hi:.0} ms")
            },
            worst.map_or("-".into(), |w| format!("{w:.0} ms")),
            budget,
            format!("{ok}/{runs}"),
            drops,
            if faults.is_empty() { "none".to_string() } else { faults.into_iter().collect::<Vec<_>>().join(",") },
            if saw.is_empty() { "-".to_string() } else { saw.into_iter().collect::<Vec<_>>().join("; ") },
        );
    }
    if !all_ok {
        anyhow::bail!("some runs did not stop within budget (see above)");
    }
    Ok(())
}
