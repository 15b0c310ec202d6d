//! `cathnav replay`, `cathnav run` (headless sessions) and `cathnav bench-loop`:
//! the control loop without the console, through the same session.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::control::bench::{run_jitter_bench, run_override_bench, write_small_checkpoint};
use crate::control::ending::suspend_now;
use crate::control::runtime::POLICY_LOAD_FAILED;
use crate::control::session::{SessionCommand, TickUpdate};
use crate::control::{Ending, ReplayTarget, Request, Runtime, Session, SessionConfig, Signals};
use crate::rig::{EventKind, JoystickState, Mode, Target};

/// The devices, as on every command that drives a rig.
#[derive(clap::Args, Debug, Clone)]
pub struct DeviceArgs {
    /// sim | emulator | serial:/dev/ttyACM0
    #[arg(long, default_value = "sim")]
    pub rig: String,
    /// sim | v4l:0 | v4l:NAME | file:RECORDING
    #[arg(long, default_value = "sim")]
    pub camera: String,
    /// auto | none
    #[arg(long, default_value = "auto")]
    pub pad: String,
    /// Where the rig's lock file lives (default $CATHNAV_LOCK_DIR, /run/lock or the temp folder).
    #[arg(long, value_name = "DIR")]
    pub lock_dir: Option<PathBuf>,
    /// Seed of the simulated rig.
    #[arg(long, default_value_t = 1, value_parser = super::seed, allow_negative_numbers = true)]
    pub seed: u64,
    /// The simulated rig's phantom: 0 is the default one, others are drawn by the seeded anatomy generator.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub anatomy: u64,
}

impl DeviceArgs {
    fn config(&self) -> anyhow::Result<SessionConfig> {
        let mut c = SessionConfig::from_choices(&self.rig, &self.camera, &self.pad)?;
        c.seed = self.seed;
        c.sim.anatomy = self.anatomy;
        c.sim.phantom()?;
        if let Some(d) = &self.lock_dir {
            c.lock_dir = d.clone();
        }
        Ok(c)
    }
}

#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// The recording (.mcap) to play.
    pub recording: PathBuf,
    /// view: show the recorded frames, move nothing; rig: the recorded
    /// commands drive the rig through the safety gate.
    #[arg(long, default_value = "view")]
    pub to: ReplayTarget,
    /// Playback speed (0.1 to 10).
    #[arg(long, default_value_t = 1.0, value_parser = parse_speed)]
    pub speed: f32,
    #[command(flatten)]
    pub devices: DeviceArgs,
}

impl RunArgs {
    /// The run's length: `--seconds`, else 10 s, or with `--until-done` as
    /// long as a trial gives a run (60 s, the simulator's default episode
    /// timeout): a policy that pauses on its way is not done.
    pub fn run_seconds(&self) -> f64 {
        self.seconds.unwrap_or(if self.until_done { crate::sim::SimConfig::default().episode_timeout_s } else { 10.0 })
    }
}

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    #[command(flatten)]
    pub devices: DeviceArgs,
    /// The goal.
    #[arg(long, default_value = "P1")]
    pub target: Target,
    /// A policy checkpoint to load.
    #[arg(long, value_name = "DIR")]
    pub policy: Option<PathBuf>,
    /// Engage autonomy (confirmed) once the policy is loaded.
    #[arg(long)]
    pub autonomous: bool,
    /// A constant stick in manual mode: translation,rotation,knob.
    #[arg(long, value_name = "T,R,K", value_parser = parse_stick)]
    pub drive: Option<JoystickState>,
    /// How long to run (seconds of loop time) [default: 10, or 60 with --until-done].
    #[arg(long, value_parser = super::parse_seconds)]
    pub seconds: Option<f64>,
    /// Record the run as an episode into this folder.
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// The simulated rig waits for the policy every tick (as fast as it answers).
    #[arg(long)]
    pub lockstep: bool,
    /// End when autonomy hands back or the goal is reached (or after --seconds).
    #[arg(long)]
    pub until_done: bool,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Subcommand, Debug)]
pub enum BenchLoopCommand {
    /// Pad event to the zero MOTION on the wire, over the emulator, during autonomy.
    Override {
        /// 1 or more.
        #[arg(long, default_value_t = 1000, value_parser = super::count::<usize>)]
        n: usize,
        /// The checkpoint (default: a small untrained one written for the run).
        #[arg(long, value_name = "DIR")]
        policy: Option<PathBuf>,
        /// A scripted pilot (a constant proposal, at once) instead of a policy:
        /// the same path from pad to wire, without inference competing for the CPU.
        #[arg(long, conflicts_with = "policy")]
        scripted: bool,
        #[arg(long)]
        json: bool,
    },
    /// How late each tick starts behind its deadline.
    Jitter {
        #[arg(long, default_value_t = 30.0, value_parser = super::parse_seconds)]
        seconds: f64,
        /// 1 to 240.
        #[arg(long, default_value_t = 30.0, value_parser = super::fps)]
        fps: f64,
        #[command(flatten)]
        devices: DeviceArgs,
        /// Load this policy (its inference runs beside the loop).
        #[arg(long, value_name = "DIR")]
        policy: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

fn parse_stick(s: &str) -> Result<JoystickState, String> {
    let v: Vec<f32> = s.split(',').map(|x| x.trim().parse::<f32>()).collect::<Result<_, _>>().map_err(|e| format!("'{s}': {e}; give three numbers T,R,K in -1..1"))?;
    match v.as_slice() {
        [t, r, k] if v.iter().all(|x| x.is_finite() && x.abs() <= 1.0) => Ok(JoystickState::new(*t, *r, *k)),
        _ => Err(format!("'{s}': give three numbers T,R,K in -1..1, e.g. 0.5,0,0")),
    }
}

/// A replay speed: 0.1 to 10 (0 would never end, NaN never start).
fn parse_speed(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(v) if v.is_finite() && (0.1..=10.0).contains(&v) => Ok(v),
        _ => Err(format!("`{s}` is not a replay speed: give a number from 0.1 to 10 (1 is real time)")),
    }
}

/// INT, TERM, HUP (an SSH hang-up) and QUIT end a headless run through the
/// session's one ending (zero, stopped, the stopping tick recorded, the
/// recording closed naming the signal); TSTP stops the rig, then suspends.
fn signals() -> anyhow::Result<Signals> {
    Signals::install().context("installing signal handlers")
}

/// Between ticks: the ending signal that came, if one did. A suspension is
/// carried out here: the rig stopped first (`send`), then the process
/// stops until continued, and the run goes on stopped.
fn ending_signal(s: &Signals, send: &mut dyn FnMut(SessionCommand)) -> Option<Ending> {
    match s.take() {
        Some(Ending::Sigtstp) => {
            send(SessionCommand::End(Ending::Sigtstp));
            // The session stops the rig as the command arrives; a moment for the wire.
            std::thread::sleep(Duration::from_millis(50));
            println!("signal: {}: the rig is stopped; suspending", Ending::Sigtstp);
            suspend_now();
            None
        }
        other => other,
    }
}

fn describe(u: &TickUpdate) -> String {
    let c = u.record.commanded;
    let p = u.record.positions;
    let policy = u.policy.as_ref().map(|p| if p.latency_p50_ms.is_finite() { format!("  policy p50 {:.1} ms p99 {:.1} ms", p.latency_p50_ms, p.latency_p99_ms) } else { "  policy idle".to_string() }).unwrap_or_default();
    format!(
        "tick {:6}  {:10}  cmd {:+.2} {:+.2} {:+.2}  at {:7.1} mm {:+6.1} deg {:+6.1} deg  jitter p99 {:.2} ms{policy}",
        u.record.tick,
        u.record.mode.banner(),
        c.translation,
        c.rotation,
        c.knob,
        p.translation_mm,
        p.rotation_deg,
        p.knob_deg,
        u.health.jitter_p99_ms
    )
}

pub fn replay(a: ReplayArgs) -> anyhow::Result<()> {
    // Checked at the door: a missing or unreadable recording is the input's
    // fault (exit 2), named with the reader's own reason.
    crate::record::EpisodeReader::open(&a.recording)?;
    let sig = signals()?;
    let mut cfg = a.devices.config()?;
    cfg.replay_to = a.to;
    let (h, j) = Session::spawn(cfg)?;
    h.send(SessionCommand::LoadReplay(a.recording.clone()))?;
    h.send(SessionCommand::ReplaySpeed(a.speed))?;
    h.send(SessionCommand::Loop(Request::StartReplay))?;
    let mut started = false;
    let mut last_print = Instant::now();
    let mut last: Option<TickUpdate> = None;
    let mut ended = None;
    let t0 = Instant::now();
    loop {
        for e in h.drain_events() {
            println!("{:9.3}s  {}", e.time.seconds() - 0.0, e.text);
        }
        if let Some(e) = ending_signal(&sig, &mut |c| {
            let _ = h.send(c);
        }) {
            println!("signal: {e}: stopping the replay");
            ended = Some(e);
            break;
        }
        if let Some(u) = h.take_update() {
            if u.record.mode == Mode::Replay {
                started = true;
            }
            if last_print.elapsed() > Duration::from_secs(1) {
                last_print = Instant::now();
                let r = u.replay.as_ref().map(|r| format!("  replay {}/{}", r.tick, r.ticks)).unwrap_or_default();
                println!("{}{r}", describe(&u));
            }
            let done = (started && u.record.mode != Mode::Replay) || (!started && t0.elapsed() > Duration::from_secs(5));
            last = Some(u);
            if done {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    h.send(ended.map_or(SessionCommand::Shutdown, SessionCommand::End))?;
    let report = j.join().map_err(|_| anyhow::anyhow!("the loop thread panicked"))?;
    for e in h.drain_events() {
        println!("{:9.3}s  {}", e.time.seconds(), e.text);
    }
    if let Some(e) = ended {
        return Err(super::exit::Ended(e).into());
    }
    let Some(u) = last else { anyhow::bail!("the session published nothing") };
    if !started {
        anyhow::bail!("{}: the replay did not start (see the events above)", a.recording.display());
    }
    let why = match u.last_reason {
        Some(r) if u.record.intervention || r == crate::control::Fault::Override => format!("stopped by the operator ({r})"),
        Some(r) => format!("ended: {r}"),
        None => "the recording ended".into(),
    };
    println!("replay {} to the {}: {why}; {} ticks, jitter p50 {:.2} ms p99 {:.2} ms", a.recording.display(), if a.to == ReplayTarget::Rig { "rig" } else { "view" }, report.ticks, report.jitter_p50_ms, report.jitter_p99_ms);
    Ok(())
}

#[derive(serde::Serialize, Default)]
struct RunSummary {
    ticks: u64,
    autonomous_ticks: u64,
    manual_ticks: u64,
    stopped_ticks: u64,
    replay_ticks: u64,
    interventions: u64,
    last_reason: Option<String>,
    goal_reached: bool,
    final_positions: [f64; 3],
    recording: Option<PathBuf>,
    jitter_p50_ms: f64,
    jitter_p99_ms: f64,
    overruns: u64,
    events: Vec<String>,
}

pub fn run(a: RunArgs) -> anyhow::Result<()> {
    let sig = signals()?;
    let mut ended: Option<Ending> = None;
    let mut cfg = a.devices.config()?;
    cfg.goal = Some(a.target);
    cfg.lockstep = a.lockstep;
    cfg.policy = a.policy.clone();
    if let Some(d) = &a.record {
        cfg.recordings = d.clone();
    }
    let mut s = RunSummary::default();
    let count = |u: &TickUpdate, s: &mut RunSummary| {
        s.ticks += 1;
        match u.record.mode {
            Mode::Autonomous => s.autonomous_ticks += 1,
            Mode::Manual => s.manual_ticks += 1,
            Mode::Stopped => s.stopped_ticks += 1,
            Mode::Replay => s.replay_ticks += 1,
        }
        s.interventions += u.record.intervention as u64;
        s.last_reason = u.last_reason.map(|r| r.to_string());
        s.goal_reached |= u.goal_reached;
        let p = u.record.positions;
        s.final_positions = [p.translation_mm, p.rotation_deg, p.knob_deg];
        if let Some(p) = &u.recording.last {
            s.recording = Some(p.clone());
        }
    };
    let engage = SessionCommand::Loop(Request::EngageAutonomy { goal: a.target, confirmed: true });
    let drive = |h: &dyn Fn(SessionCommand)| {
        if let Some(d) = a.drive {
            use crate::rig::StickKey;
            h(SessionCommand::KeyReleases(true));
            for (axis, v) in crate::rig::Axis::ALL.iter().zip(d.to_array()) {
                if v != 0.0 {
                    h(SessionCommand::StickKey(StickKey::Press(*axis, v)));
                }
            }
        }
    };
    let done = |u: &TickUpdate, engaged: bool| a.until_done && (u.goal_reached || (engaged && u.record.mode != Mode::Autonomous));
    // Whether autonomy has been on. A hand-back in the first tick after the
    // engage (or, in real time, between two polls of the sampled updates)
    // shows only as its reason.
    let engaged_by = |u: &TickUpdate| u.record.mode == Mode::Autonomous || (a.autonomous && u.last_reason.is_some());
    let seconds = a.run_seconds();
    if a.lockstep {
        let mut rt = Runtime::new(cfg)?;
        if a.policy.is_some() && !rt.wait_policy(Duration::from_secs(120)) {
            let ev: Vec<String> = rt.take_events().into_iter().map(|e| e.text).collect();
            return policy_failed(ev.join("; "));
        }
        let n = (seconds * rt.loop_config().fps).ceil() as u64;
        rt.step();
        if a.record.is_some() {
            rt.handle(SessionCommand::StartRecording { operator: None });
        }
        if a.autonomous {
            rt.handle(engage.clone());
        }
        let cell = std::cell::RefCell::new(&mut rt);
        drive(&|c| cell.borrow_mut().handle(c));
        let rt = cell.into_inner();
        let mut engaged = false;
        for _ in 0..n {
            let u = rt.step();
            engaged |= engaged_by(&u);
            count(&u, &mut s);
            if !a.json && u.record.tick % 30 == 0 {
                println!("{}", describe(&u));
            }
            if done(&u, engaged) {
                break;
            }
            ended = ending_signal(&sig, &mut |c| rt.handle(c));
            if ended.is_some() {
                break;
            }
        }
        if let Some(e) = ended {
            println!("signal: {e}: bringing the rig to rest");
        }
        rt.handle(ended.map_or(SessionCommand::Shutdown, SessionCommand::End));
        let u = rt.step();
        count(&u, &mut s);
        s.events = rt.take_events().into_iter().map(|e| format!("{:.3}s {}", e.time.seconds(), e.text)).collect();
        s.recording = s.recording.or(u.recording.last.clone()).or(u.recording.open.clone());
    } else {
        let (h, j) = Session::spawn(cfg)?;
        let t0 = Instant::now();
        let mut events = Vec::new();
        if a.policy.is_some() {
            // Until the policy has loaded. An idle policy in manual is not
            // run (the bridge feeds it only while it may be needed), so
            // waiting here for its first answer waited the whole --seconds:
            // the engage below warms it, fills its window and engages on
            // its first fresh proposal. A policy that cannot load ends the
            // run at once; the wait is bounded by --seconds and by signals.
            let mut failed = None;
            while t0.elapsed().as_secs_f64() < seconds && sig.ending().is_none() {
                let new = h.drain_events();
                failed = new.iter().find(|e| e.kind == EventKind::Fault && e.text.starts_with(POLICY_LOAD_FAILED)).map(|e| e.text.clone());
                events.extend(new);
                if failed.is_some() || h.take_update().is_some_and(|u| u.policy.is_some()) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            if let Some(why) = failed {
                h.send(SessionCommand::Shutdown)?;
                let _ = j.join();
                return policy_failed(why);
            }
        }
        if a.record.is_some() {
            h.send(SessionCommand::StartRecording { operator: None })?;
        }
        if a.autonomous {
            h.send(engage.clone())?;
        }
        drive(&|c| {
            let _ = h.send(c);
        });
        let start = Instant::now();
        let mut engaged = false;
        let mut last_print = Instant::now();
        while start.elapsed().as_secs_f64() < seconds {
            ended = ending_signal(&sig, &mut |c| {
                let _ = h.send(c);
            });
            if ended.is_some() {
                break;
            }
            let new = h.drain_events();
            // An engage that gave up (the window stopped filling, no fresh
            // proposal) does not come back by itself: the run is over.
            let gave_up = a.autonomous && !engaged && new.iter().any(|e| crate::control::bridge::engage_gave_up(&e.text));
            events.extend(new);
            if gave_up {
                println!("autonomy did not engage: {}", events.iter().rev().find(|e| crate::control::bridge::engage_gave_up(&e.text)).map_or("", |e| e.text.as_str()));
                break;
            }
            if let Some(u) = h.take_update() {
                engaged |= engaged_by(&u);
                count(&u, &mut s);
                if !a.json && last_print.elapsed() > Duration::from_secs(1) {
                    last_print = Instant::now();
                    println!("{}", describe(&u));
                }
                if done(&u, engaged) {
                    break;
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        ended = ended.or_else(|| sig.ending());
        if let Some(e) = ended {
            println!("signal: {e}: bringing the rig to rest");
        }
        h.send(ended.map_or(SessionCommand::Shutdown, SessionCommand::End))?;
        let report = j.join().map_err(|_| anyhow::anyhow!("the loop thread panicked"))?;
        events.extend(h.drain_events());
        if let Some(u) = h.take_update() {
            s.recording = s.recording.or(u.recording.last.clone());
        }
        // Every tick, counted by the session (the updates above are samples).
        let m = report.mode_ticks;
        (s.ticks, s.autonomous_ticks, s.manual_ticks, s.stopped_ticks, s.replay_ticks, s.interventions) = (report.ticks, m.autonomous, m.manual, m.stopped, m.replay, m.interventions);
        s.jitter_p50_ms = report.jitter_p50_ms;
        s.jitter_p99_ms = report.jitter_p99_ms;
        s.overruns = report.overruns;
        s.events = events.into_iter().map(|e| format!("{:.3}s {}", e.time.seconds(), e.text)).collect();
    }
    // The recorder closes the episode as the session ends: find its name in the events.
    if s.recording.is_none() {
        s.recording = s.events.iter().rev().find_map(|e| e.split("recording closed: ").nth(1).map(PathBuf::from));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&s)?);
    } else {
        for e in &s.events {
            println!("{e}");
        }
        println!(
            "{} ticks: {} autonomous, {} manual, {} stopped; {} interventions; goal {}; last reason: {}",
            s.ticks,
            s.autonomous_ticks,
            s.manual_ticks,
            s.stopped_ticks,
            s.interventions,
            if s.goal_reached { "reached" } else { "not reached" },
            s.last_reason.as_deref().unwrap_or("none")
        );
        if let Some(p) = &s.recording {
            println!("recorded {}", p.display());
        }
    }
    if let Some(e) = ended {
        return Err(super::exit::Ended(e).into());
    }
    // An autonomous run is for its goal: missing it is the run failing (exit 1).
    if a.autonomous && !s.goal_reached {
        return Err(super::exit::RunFailed(format!("goal {} not reached (last reason: {})", a.target, s.last_reason.as_deref().unwrap_or("none"))).into());
    }
    Ok(())
}

/// A policy that did not load ends a headless run: its checkpoint is the
/// input at fault (exit code 2), the reason names the file.
fn policy_failed(why: String) -> anyhow::Result<()> {
    super::exit::bad_input!("the policy did not load, so the run did not start: {why}")
}

pub fn bench(c: BenchLoopCommand) -> anyhow::Result<()> {
    match c {
        BenchLoopCommand::Override { n, policy, scripted, json } => {
            let tmp = tempfile_dir()?;
            let ck = match policy {
                _ if scripted => None,
                Some(p) => Some(p),
                None => {
                    let p = tmp.join("policy");
                    write_small_checkpoint(&p, 3).map_err(anyhow::Error::msg)?;
                    Some(p)
                }
            };
            let t0 = Instant::now();
            let r = run_override_bench(n, ck.as_deref(), &tmp, |i| {
                if i % 50 == 0 {
                    eprintln!("{i}/{n} overrides ({:.0} s)", t0.elapsed().as_secs_f64());
                }
            })
            .map_err(anyhow::Error::msg)?;
            let _ = std::fs::remove_dir_all(&tmp);
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!("overrides: {} (autonomy lost before the pad moved and retried: {})", r.overrides, r.lost_autonomy);
                println!("pad event -> zero MOTION on the wire: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms", r.p50_ms, r.p99_ms, r.max_ms);
                println!("nonzero frames between the pad event and the zero: at most {}", r.max_nonzero_after_event);
                println!("hand-backs for the override seen by the loop: {}", r.interventions_seen);
                for (why, n) in &r.reasons {
                    println!("  autonomy lost before the pad moved ({n}x): {why}");
                }
            }
            Ok(())
        }
        BenchLoopCommand::Jitter { seconds, fps, devices, policy, json } => {
            let mut cfg = devices.config()?;
            cfg.loop_cfg.fps = fps;
            cfg.sim.fps = fps;
            cfg.policy = policy;
            let sig = signals()?;
            let (r, ended) = run_jitter_bench(cfg, seconds, || sig.ending()).map_err(anyhow::Error::msg)?;
            if let Some(e) = ended {
                return Err(super::exit::Ended(e).into());
            }
            if json {
                println!("{}", serde_json::json!({"ticks": r.ticks, "overruns": r.overruns, "jitter_p50_ms": r.jitter_p50_ms, "jitter_p99_ms": r.jitter_p99_ms, "jitter_max_ms": r.jitter_max_ms}));
            } else {
                println!("{} ticks at {fps} Hz over {seconds} s on rig {}: tick start late by p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms; {} overruns", r.ticks, devices.rig, r.jitter_p50_ms, r.jitter_p99_ms, r.jitter_max_ms, r.overruns);
            }
            Ok(())
        }
    }
}

fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let d = std::env::temp_dir().join(format!("cathnav-bench-{}", std::process::id()));
    std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    Ok(d)
}

#[cfg(test)]
mod tests {

    fn run_args(args: &[&str]) -> super::RunArgs {
        let cli = crate::cli::try_parse_from(["cathnav", "run"].iter().chain(args)).unwrap();
        match cli.command {
            Some(crate::cli::Command::Run(a)) => a,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn until_done_runs_as_long_as_a_trial_unless_told() {
        assert_eq!(run_args(&[]).run_seconds(), 10.0);
        assert_eq!(run_args(&["--until-done"]).run_seconds(), 60.0);
        assert_eq!(run_args(&["--until-done", "--seconds", "5"]).run_seconds(), 5.0);
        assert_eq!(run_args(&["--seconds", "2.5"]).run_seconds(), 2.5);
        for bad in ["-5", "0", "NaN", "inf", "soon"] {
            let e = crate::cli::try_parse_from(["cathnav".to_string(), "run".into(), format!("--seconds={bad}")]).expect_err(bad).to_string();
            assert!(e.contains("a number above 0"), "{bad}: {e}");
        }
    }
}
