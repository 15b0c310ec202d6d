//! The command line: `cathnav [console]`, `cathnav sim ...`, `cathnav doctor`.

mod bench;
mod policy;

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};

use crate::rig::Target;
use crate::sim::{self, ExpertEpisode, Phantom, SimConfig};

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
    /// Encodes images with the frozen DINOv2 encoder into a tokens file.
    Encode(policy::EncodeArgs),
    /// One prediction of the next state from frames, states and a goal.
    Predict(policy::PredictArgs),
    /// Prints a checkpoint: configuration, parameter counts, statistics, metrics.
    Inspect(policy::InspectArgs),
    /// Writes an untrained policy checkpoint (a starting point, and for trials).
    InitPolicy(policy::InitPolicyArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(policy::BenchCommand),
}

#[derive(clap::Args, Debug, Default)]
pub struct SimArgs {
    /// Simulator settings (TOML); keys left out keep their defaults.
    #[arg(long, value_name = "FILE")]
    pub sim_config: Option<PathBuf>,
}

impl SimArgs {
    fn load(&self) -> anyhow::Result<SimConfig> {
        match &self.sim_config {
            Some(p) => Ok(SimConfig::load(p)?),
            None => Ok(SimConfig::default()),
        }
    }
}

#[derive(clap::Args, Debug, Default)]
pub struct ConsoleArgs {
    /// The goal at start.
    #[arg(long, default_value = "P1", value_parser = parse_target)]
    pub target: Option<Target>,
    /// Seed of the simulated rig's camera jitter and noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[command(flatten)]
    pub sim: SimArgs,
}

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// One headless expert episode: prints frames, reached, time, contacts.
    Run {
        #[arg(long, value_parser = parse_target)]
        target: Target,
        #[arg(long, default_value_t = 1)]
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
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Also write the frames of a run to this target.
        #[arg(long, value_parser = parse_target)]
        frames: Option<Target>,
        /// With --frames: every how many ticks a frame is written.
        #[arg(long, default_value_t = 10)]
        every: u64,
        #[command(flatten)]
        sim: SimArgs,
    },
    /// Render and expert-step speed on one core.
    Bench {
        /// Frames per measurement.
        #[arg(long, default_value_t = 3000)]
        frames: u64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Print the figures as JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        sim: SimArgs,
    },
}

fn parse_target(s: &str) -> Result<Target, String> {
    s.parse::<Target>().map_err(|e| e.to_string())
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cathnav: {e:#}");
            ExitCode::FAILURE
        }
    }
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command.unwrap_or(Command::Console(ConsoleArgs { target: Target::new(1).ok(), seed: 1, ..Default::default() })) {
        Command::Console(a) => {
            let log = crate::logging::init();
            let log_file = log.as_ref().map(|(_, d)| d.join("cathnav.log.*").display().to_string());
            tracing::info!("console starting");
            crate::console::run(crate::console::ConsoleOptions {
                sim: a.sim.load()?,
                target: a.target.unwrap_or(Target::new(1).map_err(anyhow::Error::msg)?),
                seed: a.seed,
                log_file,
            })
        }
        Command::Sim(c) => run_sim(c),
        Command::Encode(a) => policy::encode(a),
        Command::Predict(a) => policy::predict(a),
        Command::Inspect(a) => policy::inspect(a),
        Command::InitPolicy(a) => policy::init_policy(a),
        Command::Bench(c) => policy::bench(c),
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
    let phantom = Arc::new(Phantom::default());
    match c {
        SimCommand::Run { target, seed, render, json, sim } => {
            let cfg = sim.load()?;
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
        SimCommand::Show { out, seed, frames, every, sim } => {
            let cfg = sim.load()?;
            let (img, outcomes) = sim::sheet::contact_sheet(&cfg, &phantom, seed)?;
            let path = out.join("targets.png");
            sim::sheet::save_png(&img, &path)?;
            let reached = outcomes.iter().filter(|o| o.reached).count();
            println!("wrote {} (nine targets, seed {seed}; expert reached {reached} of 9)", path.display());
            if let Some(t) = frames {
                let dir = out.join(format!("run-{t}-seed{seed}"));
                let (o, n) = sim::sheet::write_run_frames(&cfg, &phantom, t, seed, every, &dir)
                    .with_context(|| format!("writing the frames of the run to {t}"))?;
                println!(
                    "wrote {n} frames of the run to {t} to {} (reached {}, {:.1} s)",
                    dir.display(),
                    if o.reached { "yes" } else { "no" },
                    o.time_s
                );
            }
            Ok(())
        }
        SimCommand::Bench { frames, seed, json, sim } => bench::run(sim.load()?, phantom, frames, seed, json),
    }
}
