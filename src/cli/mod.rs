//! The command line: `cathnav [console]`, `cathnav sim ...`, `cathnav doctor`.

mod bench;
mod console;
pub mod exit;
mod learn;
mod policy;
mod recipe;
pub mod record;
mod rig;
mod runtime;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::rig::Target;
use crate::sim::{self, ExpertEpisode, SimConfig};

#[derive(Parser, Debug)]
#[command(name = "cathnav", version, about = "Operator console for the robotic catheter rig and its DINO-CVA pilot")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// The operator console (the default).
    Console(ConsoleArgs),
    /// The simulated rig: headless expert runs, pictures, benchmarks.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Checks the installation: libtorch, its location, CUDA.
    Doctor,
    /// The real rig's link: the firmware emulator, status, jog.
    #[command(subcommand)]
    Rig(rig::RigCommand),
    /// A recording's summary (or a dataset's splits with --splits; --repair
    /// mends a crashed one), or a checkpoint's configuration and metrics.
    Inspect(record::InspectArgs),
    /// Converts recordings for other tools.
    #[command(subcommand)]
    Export(record::ExportCommand),
    /// The recorder's speed at a camera size: does it keep up?
    RecordBench(record::RecordBenchArgs),
    /// Encodes images with the frozen DINOv2 encoder into a tokens file.
    Encode(policy::EncodeArgs),
    /// One prediction of the next state from frames, states and a goal.
    Predict(policy::PredictArgs),
    /// Writes an untrained policy checkpoint (a starting point, and for trials).
    InitPolicy(policy::InitPolicyArgs),
    /// Averages the weights of checkpoints fine-tuned from one another (a model soup).
    AveragePolicy(policy::AveragePolicyArgs),
    /// Writes a checkpoint with its head's weights in float16: half the file, loading into float32.
    PackPolicy(policy::PackPolicyArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(policy::BenchCommand),
    /// Plays a recording through the control loop and its gate, to the view or to the rig.
    Replay(runtime::ReplayArgs),
    /// A headless session: the loop without the console (scripted runs, trials).
    Run(runtime::RunArgs),
    /// The control loop's benchmarks: the override latency, the tick jitter.
    #[command(subcommand)]
    BenchLoop(runtime::BenchLoopCommand),
    /// Learning: cache, train, eval, trial, train-bench, curve (manual/training.md).
    #[command(flatten)]
    Learn(learn::LearnCommand),
}

#[derive(clap::Args, Debug, Default)]
pub struct SimArgs {
    /// Simulator settings (TOML); keys left out keep their defaults.
    #[arg(long, value_name = "FILE")]
    pub sim_config: Option<PathBuf>,
    /// The simulated phantom: 0 is the default one, others are drawn by the
    /// seeded anatomy generator (`cathnav sim anatomies` shows them) [over the config's `anatomy`].
    #[arg(long, value_name = "N")]
    pub anatomy: Option<u64>,
}

impl SimArgs {
    fn load(&self) -> anyhow::Result<SimConfig> {
        let mut cfg = match &self.sim_config {
            Some(p) => SimConfig::load(p)?,
            None => SimConfig::default(),
        };
        if let Some(n) = self.anatomy {
            cfg.anatomy = n;
        }
        // Drawn (and checked) now: a number with no drivable anatomy is named at once.
        cfg.phantom()?;
        Ok(cfg)
    }
}

pub(crate) use crate::record::dataset::anatomy_range;

pub use console::ConsoleArgs;

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// One headless expert episode: prints frames, reached, time, contacts.
    Run {
        #[arg(long, value_parser = parse_target)]
        target: Target,
        #[arg(long, default_value_t = 1, value_parser = seed, allow_negative_numbers = true)]
        seed: u64,
        /// Render the camera too (slower; the outcome is the same).
        #[arg(long)]
        render: bool,
        /// Print the outcome as JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        sim: SimArgs,
    },
    /// Writes PNGs: the nine-target contact sheet, and one run's frames on request.
    Show {
        /// Folder for the pictures.
        #[arg(long, default_value = "out/sim")]
        out: PathBuf,
        #[arg(long, default_value_t = 1, value_parser = seed, allow_negative_numbers = true)]
        seed: u64,
        /// Also write the frames of a run to this target.
        #[arg(long, value_parser = parse_target)]
        frames: Option<Target>,
        /// With --frames: every how many ticks a frame is written (1 or more).
        #[arg(long, default_value_t = 10, value_parser = count::<u64>)]
        every: u64,
        /// Write over pictures already in --out.
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        sim: SimArgs,
    },
    /// A contact sheet of generated anatomies (`anatomies.png`), each with its nine targets, and what was drawn.
    Anatomies {
        /// Folder for the picture.
        #[arg(long, default_value = "out/sim")]
        out: PathBuf,
        /// The first anatomy (0 is the default phantom).
        #[arg(long, default_value_t = 0)]
        from: u64,
        /// How many (1 to 64).
        #[arg(long, default_value_t = 12, value_parser = clap::value_parser!(u64).range(1..=64))]
        count: u64,
        /// Write over a picture and table already in --out.
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        sim: SimArgs,
    },
    /// Records the expert to every target: a dataset of MCAP episodes.
    Generate {
        #[command(flatten)]
        args: record::GenerateArgs,
        #[command(flatten)]
        sim: SimArgs,
    },
    /// Render and expert-step speed on one core.
    Bench {
        /// Frames per measurement (1 or more).
        #[arg(long, default_value_t = 3000, value_parser = count::<u64>)]
        frames: u64,
        #[arg(long, default_value_t = 1, value_parser = seed, allow_negative_numbers = true)]
        seed: u64,
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        sim: SimArgs,
    },
}

pub(crate) fn parse_target(s: &str) -> Result<Target, String> {
    s.parse::<Target>().map_err(|e| e.to_string())
}

/// A length of time in seconds: finite and positive (0 or less would end a
/// run before its first tick).
pub(crate) fn parse_seconds(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("`{s}` is not a length of time; give a positive number of seconds, e.g. 30")),
    }
}

/// Claims an output folder (`crate::output`): no other writer holds it,
/// and one that already holds something is refused unless `--force` (then
/// the message says what it replaces). Held until the value is dropped.
pub(crate) fn claim_out(dir: &std::path::Path, force: bool, what: &str) -> anyhow::Result<crate::output::Claim> {
    claim_out_unless(dir, force, "--force", what)
}

/// `claim_out` where the flag that writes over it is `flag`.
pub(crate) fn claim_out_unless(dir: &std::path::Path, force: bool, flag: &str, what: &str) -> anyhow::Result<crate::output::Claim> {
    Ok(crate::output::folder(dir, "--out", what, crate::output::Existing::Refuse { force, flag })?)
}

/// Claims an output file (`--out FILE`): as `claim_out`.
pub(crate) fn claim_out_file(file: &std::path::Path, force: bool, what: &str) -> anyhow::Result<crate::output::Claim> {
    Ok(crate::output::file(file, "--out", what, force)?)
}

/// Claims a library a command adds to (a dataset, a folder of rollouts):
/// locked against a second writer, what is there kept.
pub(crate) fn claim_library(dir: &std::path::Path, flag: &str, what: &str) -> anyhow::Result<crate::output::Claim> {
    Ok(crate::output::folder(dir, flag, what, crate::output::Existing::Add)?)
}

/// A count: a whole number of 1 or more (0 runs, batches or threads would
/// do nothing, or divide by zero).
pub(crate) fn count<T: TryFrom<u64>>(s: &str) -> Result<T, String> {
    match s.trim().parse::<u64>() {
        Ok(v) if v >= 1 => T::try_from(v).map_err(|_| format!("`{s}` is too large")),
        _ => Err(format!("`{s}` is not a count: give a whole number of 1 or more")),
    }
}

/// libtorch threads: 1 to 256.
pub(crate) fn threads(s: &str) -> Result<i32, String> {
    match s.trim().parse::<i32>() {
        Ok(v) if (1..=256).contains(&v) => Ok(v),
        _ => Err(format!("`{s}` is not a thread count: give a whole number from 1 to 256 (the machine has {})", std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))),
    }
}

/// A seed: a whole number from 0 to 2^64 - 1 (the flag takes `-1` to this
/// parser, not as an unknown option, so the message says what a seed is).
pub(crate) fn seed(s: &str) -> Result<u64, String> {
    s.trim().parse::<u64>().map_err(|_| format!("`{s}` is not a seed: give a whole number from 0 to {}", u64::MAX))
}

/// A frame rate: 1 to 240 frames per second.
pub(crate) fn fps(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && (1.0..=240.0).contains(&v) => Ok(v),
        _ => Err(format!("`{s}` is not a frame rate: give a number from 1 to 240 (frames per second)")),
    }
}

/// A target list (`P1..P9`, `P1,P3`, `all`), checked as the flag is read.
pub(crate) fn targets(s: &str) -> Result<String, String> {
    crate::rig::parse_targets(s).map(|_| s.to_string()).map_err(|e| e.to_string())
}

pub fn main() -> ExitCode {
    // Like any Unix tool: output into a closed pipe (`cathnav ... | head`)
    // ends the program quietly instead of panicking in println!.
    // SAFETY: called first thing, before any thread exists; SIG_DFL is a valid disposition.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = match try_parse_from(std::env::args_os()) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    if runs_a_policy(cli.command.as_ref()) {
        short_openmp_spin();
        keep_freed_memory();
    }
    let console = matches!(cli.command, None | Some(Command::Console(_)));
    let code: u8 = match run(cli) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("cathnav: {}", exit::message(&e));
            exit::code(&e)
        }
    };
    if console {
        // The rig is at rest, the session joined, the terminal restored and
        // the log flushed. Leave now: libtorch's static destructors racing a
        // device thread that is still winding down (the pad's, the camera's)
        // crashed a console ending on SIGHUP about one time in eight.
        use std::io::Write as _;
        let _ = std::io::stdout().flush();
        let _ = std::io::stderr().flush();
        // SAFETY: _exit ends the process at once; nothing after it runs.
        unsafe { libc::_exit(i32::from(code)) }
    }
    ExitCode::from(code)
}

/// Commands whose policy's attention runs on cathnav's own threads beside
/// libtorch's (the engine's window kernel, training's cross-attention).
/// Running again costs a second start (about 0.3 s, libtorch's loading), so
/// only these do.
fn runs_a_policy(c: Option<&Command>) -> bool {
    use learn::LearnCommand as L;
    match c {
        None | Some(Command::Console(_) | Command::Bench(policy::BenchCommand::Policy(_))) => true,
        Some(Command::Run(a)) => a.policy.is_some(),
        Some(Command::Learn(l)) => matches!(l, L::Train(_) | L::Eval(_) | L::Trial(_) | L::TrainBench(_)),
        Some(_) => false,
    }
}

/// How long libtorch's OpenMP threads spin, waiting for work, once a
/// parallel product ends (libgomp's `GOMP_SPINCOUNT`; its default, 300,000,
/// spins for milliseconds). The engine's attention runs on threads of its
/// own right after libtorch's products, and on two cores a spinning OpenMP
/// thread took one of them from it: the paper preset's cached head took
/// 18 ms with a short spin, 26 to 27 without (`bench policy`). libgomp
/// reads the setting once, as the library loads, so the process runs
/// itself again with it; one set by the user is kept.
pub const OPENMP_SPIN: &str = "2000";

fn short_openmp_spin() {
    if std::env::var_os("GOMP_SPINCOUNT").is_some() || std::env::var_os("OMP_WAIT_POLICY").is_some() {
        return;
    }
    let Ok(exe) = std::env::current_exe() else { return };
    use std::os::unix::process::CommandExt as _;
    // exec returns only if it failed: then go on as we are, a little slower.
    let mut args = std::env::args_os();
    let mut again = std::process::Command::new(exe);
    if let Some(name) = args.next() {
        // The name it was run by, for clap's usage lines.
        again.arg0(name);
    }
    let err = again.args(args).env("GOMP_SPINCOUNT", OPENMP_SPIN).exec();
    tracing::debug!("could not run again with GOMP_SPINCOUNT={OPENMP_SPIN}: {err}");
}

/// glibc hands a large freed block back to the kernel (and maps a fresh one
/// for the next allocation: the encoder's temporaries faulted in 18 to 85
/// pages every engine step). Kept in the heap instead, a warm step touches
/// no new memory (0 pages, `bench policy`). The heap grows to the largest
/// step's working set and stays there.
fn keep_freed_memory() {
    // SAFETY: mallopt only sets the allocator's parameters; called before
    // any thread exists. 32 MiB is glibc's largest mmap threshold.
    let ok = unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20) == 1 && libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20) == 1 };
    if !ok {
        tracing::debug!("mallopt refused the engine's allocator settings");
    }
}

/// The command tree, every numeric flag with its range (`crate::ranges`).
pub fn command() -> clap::Command {
    let cmd = crate::ranges::apply(<Cli as clap::CommandFactory>::command());
    // `train --help` shows what a first training needs; the head's options
    // and the losses' weights are a recipe's keys (manual/recipes.md), and
    // flags still, left out of the help.
    cmd.mut_subcommand("train", |mut c| {
        for id in crate::learn::recipe::HIDDEN_FLAGS {
            c = c.mut_arg(*id, |a| a.hide(true));
        }
        c.after_help("More keys, each also a flag: the head's options (--goal-query, --depth-waves, --mlp, ...) and the losses' weights (--takeover-weight, --history-noise, ...): manual/recipes.md, *Keys*, and manual/training.md.")
    })
}

/// Parses a command line against `command()`: what `main` does.
pub fn try_parse_from<I, T>(args: I) -> Result<Cli, clap::Error>
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let cmd = command();
    let m = cmd.clone().try_get_matches_from(args)?;
    let mut cli = <Cli as clap::FromArgMatches>::from_arg_matches(&m)?;
    // A recipe's keys are overridden by the flags the user typed, not by every default.
    if let Some(Command::Learn(learn::LearnCommand::Train(a))) = &mut cli.command
        && a.recipe.is_some()
        && let (Some(("train", tm)), Some(tc)) = (m.subcommand(), cmd.find_subcommand("train"))
    {
        a.given = tc
            .get_arguments()
            .map(|arg| arg.get_id().as_str())
            .filter(|id| !["recipe", "out"].contains(id) && tm.value_source(id) == Some(clap::parser::ValueSource::CommandLine))
            .map(|id| (id.to_string(), tm.get_raw(id).map(|v| v.map(|s| s.to_string_lossy().into_owned()).collect()).unwrap_or_default()))
            .collect();
    }
    Ok(cli)
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command.unwrap_or(Command::Console(ConsoleArgs { seed: 1, ..Default::default() })) {
        Command::Console(a) => console::run(a),
        Command::Sim(c) => run_sim(c),
        Command::Rig(c) => rig::run(c),
        Command::Inspect(a) if a.path.join(crate::policy::checkpoint::TOML_NAME).is_file() => policy::inspect(policy::InspectArgs { path: a.path, json: a.json }),
        Command::Inspect(a) if a.path.join(crate::learn::recipe::STATE_NAME).is_file() && !a.splits => recipe::inspect(&a.path),
        Command::Inspect(a) if a.path.is_dir() && !a.splits => {
            exit::bad_input!("{}: a folder that is not a checkpoint (no {}); for a dataset folder add --splits, for a recording give its .mcap file", a.path.display(), crate::policy::checkpoint::TOML_NAME)
        }
        Command::Inspect(a) => record::inspect(a),
        Command::Export(c) => record::export(c),
        Command::RecordBench(a) => record::bench(a),
        Command::Encode(a) => policy::encode(a),
        Command::Predict(a) => policy::predict(a),
        Command::InitPolicy(a) => policy::init_policy(a),
        Command::AveragePolicy(a) => policy::average_policy(a),
        Command::PackPolicy(a) => policy::pack_policy(a),
        Command::Bench(policy::BenchCommand::Console(a)) => console::bench(a),
        Command::Bench(c) => policy::bench(c),
        Command::Replay(a) => runtime::replay(a),
        Command::Run(a) => runtime::run(a),
        Command::BenchLoop(c) => runtime::bench(c),
        Command::Learn(c) => learn::run(c),
        Command::Doctor => {
            let info = crate::policy::libtorch_info();
            println!("cathnav {}", env!("CARGO_PKG_VERSION"));
            println!("libtorch: {}", info.lib_dir.unwrap_or("(linked, location unknown)"));
            println!("libtorch check: {} (expect 54)", info.check);
            println!("libtorch threads: {}", info.threads);
            println!("cuda: {}", if info.cuda { "available" } else { "not available (CPU)" });
            println!("log folder: {}", crate::logging::log_dir().display());
            Ok(())
        }
    }
}

fn run_sim(c: SimCommand) -> anyhow::Result<()> {
    match c {
        SimCommand::Run { target, seed, render, json, sim } => {
            let cfg = sim.load()?;
            let phantom = cfg.phantom()?;
            let o = ExpertEpisode::new(cfg, phantom, target, seed, render)?.run(|_| {});
            if json {
                println!("{}", serde_json::to_string_pretty(&o)?);
            } else {
                println!("target {}  seed {}", o.target, o.seed);
                println!("frames {}", o.frames);
                println!("reached {}", if o.reached { "yes" } else { "no" });
                println!("time {:.2} s", o.time_s);
                println!("wall contacts {}", o.wall_contacts);
                println!("mean distance from centreline {:.2} mm", o.mean_centreline_distance_mm);
                println!("tip ended in {}", o.final_vessel);
            }
            Ok(())
        }
        SimCommand::Show { out, seed, frames, every, force, sim } => {
            let run = frames.map(|t| format!("run-{t}-seed{seed}"));
            let names: Vec<&str> = std::iter::once("targets.png").chain(run.as_deref()).collect();
            let _out = crate::output::files_in(&out, &names, "--out", "pictures", force)?;
            let cfg = sim.load()?;
            let phantom = cfg.phantom()?;
            let (img, outcomes) = sim::sheet::contact_sheet(&cfg, &phantom, seed)?;
            let path = out.join("targets.png");
            sim::sheet::save_png(&img, &path)?;
            let reached = outcomes.iter().filter(|o| o.reached).count();
            println!("wrote {} (nine targets, seed {seed}; expert reached {reached} of 9)", path.display());
            if let Some(t) = frames {
                let dir = out.join(format!("run-{t}-seed{seed}"));
                let (o, n) = sim::sheet::write_run_frames(&cfg, &phantom, t, seed, every, &dir).with_context(|| format!("writing the frames of the run to {t}"))?;
                println!("wrote {n} frames of the run to {t} to {} (reached {}, {:.1} s)", dir.display(), if o.reached { "yes" } else { "no" }, o.time_s);
            }
            Ok(())
        }
        SimCommand::Anatomies { out, from, count, force, sim } => {
            let _out = crate::output::files_in(&out, &["anatomies.png", "junctions.csv"], "--out", "picture and table", force)?;
            let cfg = sim.load()?;
            let (img, draws) = sim::sheet::anatomy_sheet(&cfg, from, count)?;
            let path = out.join("anatomies.png");
            sim::sheet::save_png(&img, &path)?;
            for d in &draws {
                println!("{d}");
            }
            println!("wrote {} ({} anatomies from {from}, four across; every one drivable: the expert reaches all nine targets)", path.display(), draws.len());
            let table = out.join("junctions.csv");
            let csv = sim::sheet::junction_table(&cfg, from, count)?;
            crate::atomic::write(&table, csv).with_context(|| format!("writing {}", table.display()))?;
            println!("wrote {} (the bifurcations of every target's route: depth, the expert's knob and rotation aim)", table.display());
            Ok(())
        }
        SimCommand::Generate { args, sim } => record::generate(args, sim.load()?),
        SimCommand::Bench { frames, seed, json, sim } => {
            let cfg = sim.load()?;
            bench::run(cfg, cfg.phantom()?, frames, seed, json)
        }
    }
}

#[cfg(test)]
mod tests {

    /// `trial --timeout-s` and `bench console --seconds` refuse what `run --seconds` refuses.
    #[test]
    fn lengths_of_time_are_positive_seconds_everywhere() {
        for bad in ["-5", "0", "NaN", "soon"] {
            for args in [vec!["trial", "--checkpoint", "c", "--timeout-s"], vec!["bench", "console", "--seconds"]] {
                let mut argv: Vec<String> = std::iter::once("cathnav").chain(args.iter().copied()).map(String::from).collect();
                let last = argv.pop().unwrap_or_default();
                argv.push(format!("{last}={bad}"));
                let e = super::try_parse_from(&argv).expect_err(bad).to_string();
                assert!(e.contains("a number above 0, at most 86400"), "{argv:?}: {e}");
            }
        }
        assert!(super::try_parse_from(["cathnav", "trial", "--checkpoint", "c", "--timeout-s", "20"]).is_ok());
        assert!(super::try_parse_from(["cathnav", "bench", "console", "--seconds", "2.5"]).is_ok());
    }

    /// Every (sub)command's path from the root, with its command.
    fn leaves(c: &clap::Command, path: Vec<String>, out: &mut Vec<(Vec<String>, clap::Command)>) {
        out.push((path.clone(), c.clone()));
        for s in c.get_subcommands() {
            let mut p = path.clone();
            p.push(s.get_name().to_string());
            leaves(s, p, out);
        }
    }

    /// Issue 43, class 7: every numeric flag of every command has a range in
    /// `crate::ranges`, its default lies in it, and NaN, infinities, 0,
    /// negatives and 2^64 are refused with the range in the message (or
    /// taken, where the range holds them); nothing panics.
    #[test]
    fn every_numeric_flag_of_every_command_takes_only_its_range() {
        let mut all = Vec::new();
        leaves(&super::command(), vec!["cathnav".into()], &mut all);
        let mut numeric = 0;
        let missing: Vec<String> = all
            .iter()
            .flat_map(|(p, c)| {
                c.get_arguments()
                    .filter(|a| crate::ranges::is_numeric(a) && crate::ranges::flag(c.get_name(), a.get_long().unwrap_or_default()).is_none())
                    .map(move |a| format!("{} --{} (default {:?})", p.join(" "), a.get_long().unwrap_or_default(), a.get_default_values()))
            })
            .collect();
        assert!(missing.is_empty(), "numeric flags with no range in ranges::FLAGS:\n{}", missing.join("\n"));
        for (path, c) in &all {
            // Defaults go through the same parser: one out of range would fail every run.
            if let Err(e) = super::try_parse_from(path) {
                assert_ne!(e.kind(), clap::error::ErrorKind::ValueValidation, "{path:?}: a default is out of range: {e}");
            }
            for arg in c.get_arguments().filter(|a| crate::ranges::is_numeric(a)) {
                let long = arg.get_long().unwrap_or_default();
                let range = crate::ranges::flag(c.get_name(), long).unwrap_or_else(|| panic!("{path:?} --{long} has no range in ranges::FLAGS"));
                numeric += 1;
                let help = arg.get_help().map(|h| h.to_string()).unwrap_or_default();
                assert!(help.contains(&range.words()), "--help of {path:?} --{long} shows no range: {help}");
                for v in ["NaN", "nan", "inf", "-inf", "infinity", "0", "-1", "-0.5", "18446744073709551616", "1e400", "2.5", "soon", ""] {
                    let mut argv = path.clone();
                    argv.push(format!("--{long}={v}"));
                    let took = match range {
                        crate::ranges::Range::Whole { .. } => range.parse_whole(v).is_ok(),
                        crate::ranges::Range::Real { .. } => range.parse_real(v).is_ok(),
                    };
                    match super::try_parse_from(&argv) {
                        Err(e) if e.kind() == clap::error::ErrorKind::ValueValidation => {
                            assert!(!took, "{argv:?} refused in range: {e}");
                            assert!(e.to_string().contains(&range.words()), "{argv:?}: {e}");
                        }
                        _ => assert!(took, "{argv:?} was taken, out of {}", range.words()),
                    }
                }
            }
        }
        assert!(numeric > 60, "only {numeric} numeric flags found");
        // The sweep's own cases.
        for (argv, words) in [
            (vec!["cathnav", "rig", "emulator", "--seconds", "NaN"], "above 0"),
            (vec!["cathnav", "train", "--data", "d", "--out", "o", "--lr", "NaN"], "above 0, at most 1"),
            (vec!["cathnav", "train", "--data", "d", "--out", "o", "--lr", "0"], "above 0, at most 1"),
            (vec!["cathnav", "train", "--data", "d", "--out", "o", "--history-noise", "NaN"], "from 0 to 10"),
            (vec!["cathnav", "trial", "--checkpoint", "c", "--runs", "-1"], "from 1 to"),
        ] {
            let e = super::try_parse_from(&argv).expect_err("out of range").to_string();
            assert!(e.contains(words) && !e.contains("unexpected argument"), "{argv:?}: {e}");
        }
    }

    /// Issue 43, class 5: one rule for every `--out`: each command that has
    /// one has the flag that writes over it, spelt `--force` (train's
    /// `--restart` answers to it too).
    #[test]
    fn every_command_with_an_out_takes_force() {
        let mut all = Vec::new();
        leaves(&super::command(), vec!["cathnav".into()], &mut all);
        let mut outs = 0;
        for (path, c) in &all {
            // `sim generate` adds to its dataset and writes over nothing.
            if c.get_name() != "generate" && c.get_arguments().any(|a| a.get_long() == Some("out")) {
                outs += 1;
                let force = c.get_arguments().any(|a| a.get_long() == Some("force") || a.get_visible_aliases().is_some_and(|v| v.contains(&"force")));
                assert!(force, "{path:?} has --out but no --force");
            }
        }
        assert!(outs >= 12, "only {outs} commands with --out");
    }
}
