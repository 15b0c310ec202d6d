//! `cathnav console` (the default) and `cathnav bench console`.

use std::path::PathBuf;

use anyhow::Context;

use crate::config::{self, Config};
use crate::console::{self, AppSetup, ColourDepth, ConsoleOptions};
use crate::control::runtime::{Session, SessionConfig, SessionReport};
use crate::control::session::SessionHandle;
use crate::rig::Target;

#[derive(clap::Args, Debug, Default)]
pub struct ConsoleArgs {
    /// The goal at start (default P1).
    #[arg(long, value_parser = super::parse_target)]
    pub target: Option<Target>,
    /// Seed of the simulated rig's camera jitter and noise.
    #[arg(long, default_value_t = 1, value_parser = super::seed, allow_negative_numbers = true)]
    pub seed: u64,
    /// The config file (default ~/.config/cathnav/config.toml; a missing default file is the defaults).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// The rig: `sim`, `emulator` or `serial:/dev/ttyACM0` (overrides the config's devices.rig).
    #[arg(long)]
    pub rig: Option<String>,
    /// The camera: `sim`, `v4l:0`, `v4l:NAME` or `file:RECORDING` (overrides devices.camera).
    #[arg(long)]
    pub camera: Option<String>,
    /// The pad: `auto` or `none` (overrides devices.pad).
    #[arg(long)]
    pub pad: Option<String>,
    /// A theme (overrides the config's theme).
    #[arg(long)]
    pub theme: Option<String>,
    /// Where recordings go and replay looks (overrides the config's recordings).
    #[arg(long, value_name = "DIR")]
    pub recordings: Option<PathBuf>,
    /// The policy checkpoint autonomy loads (overrides the config's policy).
    #[arg(long, value_name = "DIR")]
    pub policy: Option<PathBuf>,
    /// Walk a supervised trial: a folder holding `plan.toml` (or the plan
    /// file). Its episodes and progress live in that folder; the same
    /// `--trial` again resumes at the next attempt (manual/trials.md).
    #[arg(long, value_name = "DIR")]
    pub trial: Option<PathBuf>,
    #[command(flatten)]
    pub sim: super::SimArgs,
}

/// The config file with the command line's flags over it.
pub fn load_config(a: &ConsoleArgs) -> anyhow::Result<(Config, PathBuf)> {
    let (path, must) = match &a.config {
        Some(p) => (p.clone(), true),
        None => (config::default_path(), false),
    };
    let mut cfg = Config::load(&path, must)?;
    check_keys(&cfg, &path)?;
    check_device_words(&cfg, a, &path)?;
    let dir = path.parent().map(PathBuf::from).unwrap_or_else(config::config_dir);
    if let Some(r) = &a.rig {
        cfg.devices.rig = r.clone();
    }
    if let Some(c) = &a.camera {
        cfg.devices.camera = c.clone();
    }
    if let Some(p) = &a.pad {
        cfg.devices.pad = p.clone();
    }
    if let Some(t) = &a.theme {
        cfg.theme = t.clone();
    }
    if let Some(r) = &a.recordings {
        cfg.recordings = r.clone();
    }
    if let Some(p) = &a.policy {
        cfg.policy = p.clone();
    }
    Ok((cfg, dir))
}

/// Each device word parsed where it was given, so a bad one names its
/// place: the config file and key, or the flag.
/// The `[keys]` table, checked by the console's key map (the config file
/// holds the words; the console knows what they mean).
fn check_keys(cfg: &Config, file: &std::path::Path) -> Result<(), config::ConfigError> {
    match crate::console::keys::KeyMap::from_config(&cfg.keys) {
        Ok(_) => Ok(()),
        Err(e) => Err(config::ConfigError::Value { file: file.to_path_buf(), key: format!("keys.{}", e.action), value: e.value, problem: e.problem, fix: e.fix }),
    }
}

fn check_device_words(cfg: &Config, a: &ConsoleArgs, file: &std::path::Path) -> anyhow::Result<()> {
    use crate::devices::camera::CameraChoice;
    use crate::devices::pad::PadChoice;
    use crate::rig::link::RigChoice;
    type Parse = fn(&str) -> Result<(), String>;
    let words: [(&str, &Option<String>, &str, Parse); 3] = [
        ("rig", &a.rig, &cfg.devices.rig, |w| w.parse::<RigChoice>().map(|_| ()).map_err(|e| e.to_string())),
        ("camera", &a.camera, &cfg.devices.camera, |w| w.parse::<CameraChoice>().map(|_| ()).map_err(|e| e.to_string())),
        ("pad", &a.pad, &cfg.devices.pad, |w| w.parse::<PadChoice>().map(|_| ()).map_err(|e| e.to_string())),
    ];
    for (key, flag, from_file, parse) in words {
        if let Some(w) = flag {
            parse(w).map_err(|e| super::exit::BadInput(format!("--{key} {w}: {e}")))?;
        } else if let Err(e) = parse(from_file) {
            return Err(config::ConfigError::Value {
                file: file.to_path_buf(),
                key: format!("devices.{key}"),
                value: format!("\"{from_file}\""),
                problem: e,
                fix: format!("give one of the words it names, or leave devices.{key} out for the default"),
            }
            .into());
        }
    }
    Ok(())
}

pub fn run(a: ConsoleArgs) -> anyhow::Result<()> {
    let (cfg, config_dir) = load_config(&a)?;
    // A policy named on the command line is checked at start, not at the
    // first engage (the config's default may be absent: driving needs none).
    if let Some(p) = &a.policy
        && !p.join(crate::policy::checkpoint::TOML_NAME).is_file()
    {
        super::exit::bad_input!("--policy {}: not a checkpoint (no {} in it); give a checkpoint folder, e.g. policies/demo", p.display(), crate::policy::checkpoint::TOML_NAME);
    }
    let (cfg, trial) = open_trial(&a, cfg)?;
    let sim = a.sim.load()?;
    // Checked before any device opens: without a terminal there is nothing
    // to draw on (it used to panic twice and exit 101).
    use std::io::IsTerminal as _;
    if !(std::io::stdin().is_terminal() && std::io::stdout().is_terminal()) {
        super::exit::bad_input!("the console needs a terminal, and its input or output is not one; run it in a terminal (over SSH: `ssh -t`), or use `cathnav run` for a session without one");
    }
    let log = crate::logging::init();
    let log_file = log.as_ref().map(|(_, d)| crate::logging::todays_file(d).display().to_string());
    tracing::info!("console starting: rig {} camera {} pad {}", cfg.devices.rig, cfg.devices.camera, cfg.devices.pad);
    let goal = a.target.unwrap_or(Target::new(1).map_err(anyhow::Error::msg)?);
    let goal = trial.as_ref().and_then(|(t, _)| t.progress.next_index(t.progress.order.len()).map(|i| t.progress.order[i].0)).unwrap_or(goal);
    let (trial, _claim) = trial.unzip();
    let (handle, join) = spawn_session(&cfg, sim, a.seed, goal, log_file.clone(), trial)?;
    let setup = AppSetup {
        rig: rig_label(&cfg, &sim),
        limits: sim.limits,
        goal,
        policy: cfg.policy.clone(),
        recordings: cfg.recordings.clone(),
        operator: cfg.operator.clone(),
        camera_fps: cfg.camera.fps,
        show_camera: cfg.camera.show,
        log_file,
        key_releases: false,
    };
    let result = console::run(handle, ConsoleOptions { config: cfg, config_dir, setup });
    if let Some(j) = join
        && let Ok(r) = j.join()
    {
        tracing::info!("session ended: {} ticks, {} overruns, jitter p50 {:.2} p99 {:.2} ms", r.ticks, r.overruns, r.jitter_p50_ms, r.jitter_p99_ms);
    }
    let ending = result.context("the console's terminal")?;
    // Ended by a signal or the terminal going: the status says so (the rig is at rest).
    if ending.exit_code() != 0 {
        return Err(super::exit::Ended(ending).into());
    }
    Ok(())
}

/// The rig in words for the banner, and the name of its goal library: on
/// the simulated rig, with its anatomy (the targets sit elsewhere in another
/// phantom, so its goal images are its own).
fn rig_label(cfg: &Config, sim: &crate::sim::SimConfig) -> String {
    if cfg.devices.rig == "sim" { sim.rig_label() } else { cfg.devices.rig.clone() }
}

/// The session on the configured devices (errors name the device and the fix).
/// `--trial`: the plan read and checked against the session (its policy
/// becomes the console's; its rig must be the session's), and the trial's
/// folder claimed (two consoles never walk one trial).
fn open_trial(a: &ConsoleArgs, mut cfg: Config) -> anyhow::Result<(Config, Option<(crate::control::trial_plan::TrialSetup, crate::output::Claim)>)> {
    let Some(path) = &a.trial else { return Ok((cfg, None)) };
    let t = match crate::control::trial_plan::TrialSetup::open(path) {
        Ok(t) => t,
        Err(e) => super::exit::bad_input!("--trial {}: {e}", path.display()),
    };
    if let Some(r) = &t.plan.rig
        && *r != cfg.devices.rig
    {
        super::exit::bad_input!("--trial {}: the plan is for rig `{r}` and this session's is `{}`; give --rig {r}, or change the plan's rig", path.display(), cfg.devices.rig);
    }
    if let Some(p) = &t.plan.policy {
        if a.policy.as_ref().is_some_and(|q| q != p) {
            super::exit::bad_input!("--trial {}: the plan names the policy {} and --policy another; leave --policy out (the plan's policy is the trial's)", path.display(), p.display());
        }
        if !p.join(crate::policy::checkpoint::TOML_NAME).is_file() {
            super::exit::bad_input!("--trial {}: the plan's policy {} is not a checkpoint (no {} in it)", path.display(), p.display(), crate::policy::checkpoint::TOML_NAME);
        }
        cfg.policy = p.clone();
    }
    let claim = super::claim_library(&t.dir, "--trial", "a trial")?;
    Ok((cfg, Some((t, claim))))
}

fn spawn_session(cfg: &Config, sim: crate::sim::SimConfig, seed: u64, goal: Target, log_file: Option<String>, trial: Option<crate::control::trial_plan::TrialSetup>) -> anyhow::Result<(SessionHandle, Option<std::thread::JoinHandle<SessionReport>>)> {
    let mut sc = SessionConfig::from_choices(&cfg.devices.rig, &cfg.devices.camera, &cfg.devices.pad)?;
    sc.trial = trial;
    sc.sim = sim;
    sc.seed = seed;
    sc.goal = Some(goal);
    // A checkpoint that is there is loaded at start; one that is not is named when engaging.
    sc.policy = cfg.policy.join(crate::policy::checkpoint::TOML_NAME).is_file().then(|| cfg.policy.clone());
    sc.recordings = cfg.recordings.clone();
    if let Some(op) = &cfg.operator {
        sc.operator = op.clone();
    }
    sc.pad_mapping = cfg.pad.clone();
    // Goal images are per rig, and on the simulated rig per anatomy (the
    // targets sit elsewhere in another phantom).
    let goals = cfg.goal_dir(&rig_label(cfg, &sim));
    let _ = std::fs::create_dir_all(&goals);
    sc.goal_library = Some(goals);
    sc.log_file = log_file.map(PathBuf::from);
    let (h, j) = Session::spawn(sc)?;
    Ok((h, Some(j)))
}

#[derive(clap::Args, Debug)]
pub struct BenchConsoleArgs {
    /// Redraws to time.
    #[arg(long, default_value_t = 300)]
    pub iterations: usize,
    /// Seconds of the simulated episode for the bytes figure.
    #[arg(long, default_value_t = 10.0, value_parser = super::parse_seconds)]
    pub seconds: f64,
    /// The camera view's refresh cap for the bytes figure.
    #[arg(long, default_value_t = 5.0)]
    pub camera_fps: f64,
    #[arg(long)]
    pub json: bool,
}

#[derive(serde::Serialize)]
struct BenchFigures {
    redraw_160x48_p50_us: f64,
    redraw_160x48_max_us: f64,
    redraw_80x24_p50_us: f64,
    bytes_per_s_160x48_truecolour: f64,
    bytes_per_s_160x48_256: f64,
    bytes_per_s_160x48_camera_off: f64,
    bytes_per_s_80x24: f64,
    camera_fps: f64,
}

pub fn bench(a: BenchConsoleArgs) -> anyhow::Result<()> {
    use console::bench::{bytes_per_second, redraw_us};
    let (p50, max) = redraw_us(160, 48, a.iterations.max(10));
    let (small, _) = redraw_us(80, 24, a.iterations.max(10));
    let f = BenchFigures {
        redraw_160x48_p50_us: p50,
        redraw_160x48_max_us: max,
        redraw_80x24_p50_us: small,
        bytes_per_s_160x48_truecolour: bytes_per_second(160, 48, a.seconds, a.camera_fps, true, ColourDepth::TrueColour),
        bytes_per_s_160x48_256: bytes_per_second(160, 48, a.seconds, a.camera_fps, true, ColourDepth::Ansi256),
        bytes_per_s_160x48_camera_off: bytes_per_second(160, 48, a.seconds, a.camera_fps, false, ColourDepth::TrueColour),
        bytes_per_s_80x24: bytes_per_second(80, 24, a.seconds, a.camera_fps, true, ColourDepth::TrueColour),
        camera_fps: a.camera_fps,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&f)?);
    } else {
        println!("console redraw (draw of every cell into a cleared buffer + diff, TestBackend):");
        println!("  160x48: p50 {:.0} us, worst {:.0} us (goal <= 2000 us)", f.redraw_160x48_p50_us, f.redraw_160x48_max_us);
        println!("  80x24:  p50 {:.0} us", f.redraw_80x24_p50_us);
        println!("bytes to the terminal per second, expert episode at 30 ticks/s, camera view capped at {} fps:", a.camera_fps);
        println!("  160x48 truecolour: {:>8.0} B/s (goal <= 300000)", f.bytes_per_s_160x48_truecolour);
        println!("  160x48 256 colours:{:>8.0} B/s", f.bytes_per_s_160x48_256);
        println!("  160x48 camera off: {:>8.0} B/s", f.bytes_per_s_160x48_camera_off);
        println!("  80x24 (no camera): {:>8.0} B/s", f.bytes_per_s_80x24);
    }
    Ok(())
}

/// `bench console` reached through the policy bench's dispatch.
pub fn bench_from(c: super::policy::BenchCommand) -> anyhow::Result<()> {
    match c {
        super::policy::BenchCommand::Console(a) => bench(a),
        other => super::policy::bench(other),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_simulated_rig_is_named_with_its_anatomy_and_keeps_its_own_goals() {
        let cfg = Config::default();
        let mut sim = crate::sim::SimConfig::default();
        assert_eq!(rig_label(&cfg, &sim), "sim");
        sim.anatomy = 3;
        assert_eq!(rig_label(&cfg, &sim), "sim, anatomy 3");
        assert_ne!(cfg.goal_dir(&rig_label(&cfg, &sim)), cfg.goal_dir("sim"), "anatomy 3's goal images are its own");
    }

    #[test]
    fn a_bad_key_names_the_file_the_key_and_the_fix() {
        let file = std::path::Path::new("/home/op/.config/cathnav/config.toml");
        let check = |t: &str| check_keys(&Config::parse(t, file).unwrap(), file).map_err(|e| e.to_string());
        assert!(check("[keys]\nadvance = [\"i\"]\n").is_ok());
        let e = check("[keys]\nadvance = [\"Hyper-q\"]\n").unwrap_err();
        assert!(e.contains("config.toml") && e.contains("keys.advance") && e.contains("Hyper-q") && e.contains("fix:"), "{e}");
        let e = check("[keys]\nfly = [\"f\"]\n").unwrap_err();
        assert!(e.contains("keys.fly") && e.contains("fix:"), "{e}");
    }
}
