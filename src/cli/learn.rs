//! `cathnav cache`, `train`, `eval`, `trial`, `train-bench`: learning from
//! demonstrations (manual/training.md).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use tch::{Device, Kind, Tensor};

use crate::learn::adam::Adam;
use crate::learn::cache::{Bar, FeatureCache, default_cache_root};
use crate::learn::eval::{free_running, targets_of, teacher_forced};
use crate::learn::metrics::{self, Row};
use crate::learn::model::{Batch, Model, ModelKind, Variant, fused_shared};
use crate::learn::plots;
use crate::learn::train::{self, Batching, GoalNorm, Goals, TrainOptions, split_episodes};
use crate::learn::trial::{self, TrialMode, TrialOptions};
use crate::policy::encoder::{Encoder, EncoderConfig, EncoderSource};
use crate::policy::head::{self, HeadConfig};
use crate::record::dataset::{Damaged, Dataset, SplitKind, SplitName};
use crate::rig::parse_targets;

#[derive(clap::Subcommand, Debug)]
pub enum LearnCommand {
    /// Encodes every frame of a dataset once into the feature cache (resumable).
    Cache(CacheArgs),
    /// Trains DINO-CVA (or the LSTM baseline, or an ablation) as the paper.
    Train(TrainArgs),
    /// Per-axis MSE, RMSE, MAE, R2 on a split's test set (Tables II and III).
    Eval(EvalArgs),
    /// Closed-loop trials: the policy steers the simulated rig to its goals.
    Trial(TrialArgs),
    /// Training throughput (windows/s) on synthetic cached tokens.
    TrainBench(TrainBenchArgs),
    /// Success against the number of training anatomies (or any count), a
    /// plot from the trials.csv of `trial --out` runs.
    Curve(CurveArgs),
    /// Trains a perception on the simulator's labels of every frame: a CNN
    /// that reads the frame and the goal and gives the ceiling's tokens.
    TrainPerception(TrainPerceptionArgs),
    /// Draws what a trained perception sees beside the truth, on frames of
    /// anatomies it never trained on (a PNG).
    ShowPerception(ShowPerceptionArgs),
    /// A trial's table from its files alone: a console trial's folder, a
    /// folder of recordings, or a `trial --out` folder; per target, with
    /// Wilson intervals, takeovers, time to goal and wall contacts; as CSV
    /// and a PNG (manual/trials.md).
    Report(ReportArgs),
}

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// The trial's folder (its episodes are counted), a folder of
    /// recordings, or a `cathnav trial --out` folder (its trials.csv).
    pub dir: PathBuf,
    /// A second trial's folder, set beside the first (two policies).
    #[arg(long, value_name = "DIR2")]
    pub against: Option<PathBuf>,
    /// Where report.md, report.csv and report.png go [default: DIR/report].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Write over a report already in --out.
    #[arg(long)]
    pub force: bool,
}

pub fn run(c: LearnCommand) -> anyhow::Result<()> {
    match c {
        LearnCommand::Cache(a) => cache(a),
        LearnCommand::Train(a) => train(a),
        LearnCommand::Eval(a) => eval(a),
        LearnCommand::Trial(a) => trial(a),
        LearnCommand::TrainBench(a) => train_bench(a),
        LearnCommand::Curve(a) => curve(a),
        LearnCommand::TrainPerception(a) => train_perception(a),
        LearnCommand::ShowPerception(a) => show_perception(a),
        LearnCommand::Report(a) => report(a),
    }
}

fn report(a: ReportArgs) -> anyhow::Result<()> {
    use crate::learn::report;
    let read = |d: &std::path::Path| -> anyhow::Result<(String, report::Attempts)> {
        let name = d.file_name().map_or_else(|| d.display().to_string(), |n| n.to_string_lossy().into_owned());
        match report::read(d) {
            Ok(at) => Ok((name, at)),
            Err(e) => super::exit::bad_input!("{e}"),
        }
    };
    let first = read(&a.dir)?;
    let second = a.against.as_deref().map(read).transpose()?;
    let out = a.out.clone().unwrap_or_else(|| a.dir.join("report"));
    let _claim = crate::output::files_in(&out, &["report.md", "report.csv", "report.png"], "--out", "trial report", a.force)?;
    let t1 = report::table(&first.1.rows);
    let t2 = second.as_ref().map(|(_, at)| report::table(&at.rows));
    let title = match &second {
        None => format!("Trial report: {} ({} attempts, from its {})", first.0, first.1.rows.len(), first.1.kind),
        Some((n, at)) => format!("Trial reports: {} ({} attempts) against {n} ({} attempts)", first.0, first.1.rows.len(), at.rows.len()),
    };
    let against = second.as_ref().zip(t2.as_deref()).map(|((n, _), t)| (n.as_str(), t));
    let mut md = report::markdown(&title, (&first.0, &t1), against);
    for (name, at) in std::iter::once(&first).chain(second.iter()) {
        for (f, why) in &at.skipped {
            md += &format!(
                "
- {name}: {} {why}",
                f.display()
            );
        }
    }
    let mut reports: Vec<(&str, &[report::ReportRow])> = vec![(&first.0, &t1)];
    if let (Some((n, _)), Some(t)) = (&second, &t2) {
        reports.push((n, t));
    }
    crate::learn::write_file(&out.join("report.md"), &md)?;
    crate::learn::write_file(&out.join("report.csv"), report::csv(&reports))?;
    let png = out.join("report.png");
    crate::atomic::write_with(&png, |tmp| report::plot(&reports, &title, tmp)).with_context(|| format!("writing {}", png.display()))?;
    println!("{md}");
    println!("\nwrote {}", out.display());
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct TrainPerceptionArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Which episodes train and which validate (anatomy: whole anatomies held out).
    #[arg(long, value_enum, default_value = "anatomy")]
    pub split: SplitKind,
    /// The folder for perception.safetensors, perception.toml and report.md.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Write over an --out folder that already holds files.
    #[arg(long)]
    pub force: bool,
    #[arg(long, default_value_t = 6, value_parser = super::count::<usize>)]
    pub epochs: usize,
    #[arg(long, default_value_t = 64, value_parser = super::count::<usize>)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 1, value_parser = super::seed, allow_negative_numbers = true)]
    pub seed: u64,
    /// Read a frame every N ticks (and each episode's last).
    #[arg(long, value_name = "N", default_value_t = 6, value_parser = clap::value_parser!(u64).range(1..=60))]
    pub frame_step: u64,
    /// The pictures' size, pixels (a multiple of 8).
    #[arg(long, default_value_t = 64)]
    pub size: i64,
    /// The first layer's channels.
    #[arg(long, default_value_t = 32)]
    pub channels: i64,
    /// Random shift augmentation, pixels either way (0: none).
    #[arg(long, default_value_t = 2)]
    pub shift: i64,
    /// The patch channels' weight in the loss.
    #[arg(long, default_value_t = 1.0)]
    pub patch_weight: f64,
    /// What chooses the epoch kept: `all` (features and patches, as the
    /// loss weighs them) or `features` (the features alone: the patches'
    /// error can rise while what the head needs most still improves).
    #[arg(long, value_enum, default_value_t = crate::learn::perception::ChooseBy::All)]
    pub choose_by: crate::learn::perception::ChooseBy,
}

#[derive(clap::Args, Debug)]
pub struct ShowPerceptionArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// The perception (`train-perception --out`).
    #[arg(long, value_name = "DIR")]
    pub perception: PathBuf,
    /// The split whose test part is drawn (anatomy: anatomies it never trained on).
    #[arg(long, value_enum, default_value = "anatomy")]
    pub split: SplitKind,
    /// The PNG to write.
    #[arg(long, value_name = "PNG")]
    pub out: PathBuf,
    /// Write over --out if it exists.
    #[arg(long)]
    pub force: bool,
}

/// Draws, on frames of anatomies the perception never saw, what it sees beside the truth.
pub fn show_perception(a: ShowPerceptionArgs) -> anyhow::Result<()> {
    tch::set_num_threads(a.data.with.threads.max(1));
    let _out = super::claim_out_file(&a.out, a.force, "picture")?;
    let p = crate::learn::perception::Perception::load(&a.perception, Device::Cpu)?;
    let ds = open_dataset(&a.data)?;
    // Three episodes of different test anatomies, four frames each.
    let mut picked: Vec<&crate::record::EpisodeInfo> = Vec::new();
    for e in ds.split_checked(a.split, SplitName::Test)? {
        if picked.len() < 3 && picked.iter().all(|p| p.meta.anatomy() != e.meta.anatomy()) {
            picked.push(e);
        }
    }
    // How well it sees the test anatomies, which chose nothing (the epoch was the validation part's).
    let test = ds.split_checked(a.split, SplitName::Test)?;
    let set = crate::learn::perception::samples(&test, p.config, 6, &mut |_, _| {})?;
    let seen = crate::learn::perception::evaluate(&p, &set, 256)?;
    let tested = ds.split_anatomies(a.split, SplitName::Test);
    let which = match crate::learn::perception::trained_among(&p.trained_on, &tested) {
        Some(both) if both.is_empty() => "anatomies it never trained on".to_string(),
        Some(both) => format!("anatomies {} of them trained it: seen in-sample", crate::learn::perception::ranges(&both)),
        None => "which anatomies trained it is not recorded".to_string(),
    };
    let title = format!("Perception {} on the {} split's test set ({} episodes, {} frames, every sixth; {which})", a.perception.display(), a.split.name(), test.len(), set.len());
    println!("{}", crate::learn::perception::markdown(&title, &seen));
    let img = crate::learn::perception::sheet(&picked, &p, 4)?;
    crate::sim::sheet::save_png(&img, &a.out)?;
    let names: Vec<String> = picked.iter().map(|e| format!("{} ({})", e.meta.episode_id, e.meta.anatomy().map_or("real".into(), |n| format!("anatomy {n}")))).collect();
    println!("wrote {} (four frames each of {}; the truth green, the perception's magenta: tip ring and heading, next bifurcation square, target cross, bars: the distance to the next bifurcation)", a.out.display(), names.join(", "));
    Ok(())
}

pub fn train_perception(a: TrainPerceptionArgs) -> anyhow::Result<()> {
    use crate::learn::perception::{self, PerceptionConfig, PerceptionTraining};
    tch::set_num_threads(a.data.with.threads.max(1));
    let _out = super::claim_out(&a.out, a.force, "perception")?;
    let ds = open_dataset(&a.data)?;
    let config = PerceptionConfig { size: a.size, channels: a.channels, ..Default::default() };
    let t0 = Instant::now();
    let read = |name: SplitName| -> anyhow::Result<perception::Samples> {
        let eps = ds.split_checked(a.split, name)?;
        let bar = super::record::bar(eps.len() as u64, &format!("reading the {} frames", name.name()));
        let s = perception::samples(&eps, config, a.frame_step, &mut |done, _| bar.set_position(done as u64))?;
        bar.finish_and_clear();
        Ok(s)
    };
    let train_set = read(SplitName::Train)?;
    let val_set = read(SplitName::Val)?;
    println!("{} training frames ({} anatomies), {} validation frames ({} anatomies), read in {:.0} s", train_set.len(), distinct(&train_set.anatomies), val_set.len(), distinct(&val_set.anatomies), t0.elapsed().as_secs_f64());
    let o = PerceptionTraining { epochs: a.epochs, batch: a.batch, lr: a.lr, seed: a.seed, shift: a.shift, patch_weight: a.patch_weight, choose_by: a.choose_by };
    let t1 = Instant::now();
    let (mut p, seen) = perception::train(&train_set, &val_set, config, o, Device::Cpu, &mut |line| println!("{line}"))?;
    // Which anatomies it has seen: a head trained on them, or a test on them, is in-sample.
    p.trained_on = ds.split_anatomies(a.split, SplitName::Train);
    p.save(&a.out)?;
    let title = format!("Perception on the {} split's validation set ({} frames, anatomies held out of training), trained {:.1} min", a.split.name(), val_set.len(), t1.elapsed().as_secs_f64() / 60.0);
    let md = perception::markdown(&title, &seen);
    crate::atomic::write(&a.out.join("report.md"), &md).with_context(|| format!("writing {}", a.out.join("report.md").display()))?;
    println!("{md}");
    println!("wrote {}", a.out.display());
    Ok(())
}

fn distinct(v: &[u64]) -> usize {
    v.iter().collect::<std::collections::BTreeSet<_>>().len()
}

#[derive(clap::Args, Debug)]
pub struct CurveArgs {
    /// A point of the held-out line: the count (training anatomies) and a
    /// `trial --out` folder (its trials.csv), e.g. 30=trials/k30-heldout
    #[arg(long = "point", value_name = "N=DIR", required = true, value_parser = curve_point)]
    pub points: Vec<(f64, PathBuf)>,
    /// A point of a second line (trials on the training anatomies)
    #[arg(long = "seen", value_name = "N=DIR", value_parser = curve_point)]
    pub seen: Vec<(f64, PathBuf)>,
    /// The first line's name
    #[arg(long, default_value = "held-out anatomies")]
    pub label: String,
    #[arg(long, default_value = "Closed-loop success against the number of training anatomies")]
    pub title: String,
    #[arg(long, default_value = "training anatomies")]
    pub x_label: String,
    /// The PNG to write
    #[arg(long, value_name = "PNG")]
    pub out: PathBuf,
    /// Write over --out if it exists.
    #[arg(long)]
    pub force: bool,
}

fn curve_point(s: &str) -> Result<(f64, PathBuf), String> {
    let (n, dir) = s.split_once('=').ok_or_else(|| format!("`{s}` is not N=DIR (e.g. 30=trials/k30)"))?;
    let n: f64 = n.trim().parse().map_err(|_| format!("`{n}` in `{s}` is not a number (N=DIR, e.g. 30=trials/k30)"))?;
    if !(n.is_finite() && n > 0.0) {
        return Err(format!("`{s}`: N must be above 0 (the axis is logarithmic)"));
    }
    Ok((n, PathBuf::from(dir)))
}

/// Each point's success with its 95 % interval, printed and plotted.
pub fn curve(a: CurveArgs) -> anyhow::Result<()> {
    use crate::learn::plots::{CurvePoint, wilson};
    let read = |(x, dir): &(f64, PathBuf)| -> anyhow::Result<CurvePoint> {
        let file = dir.join("trials.csv");
        let text = crate::files::read_to_string(&file).with_context(|| format!("cannot read {} (a folder `cathnav trial --out` wrote)", file.display()))?;
        let (k, n) = trial::reached_in_csv(&text).map_err(|e| anyhow::anyhow!("{} {e}", file.display()))?;
        if n == 0 {
            bail!("{} holds no run", file.display());
        }
        let (lo, hi) = wilson(k, n);
        println!("{x:>6}  {k:>4}/{n:<4} {:5.1} %  (95 % interval {:.1}-{:.1} %)  {}", 100.0 * k as f64 / n as f64, 100.0 * lo, 100.0 * hi, dir.display());
        Ok(CurvePoint { x: *x, rate: k as f64 / n as f64, lo, hi })
    };
    let mut series = vec![(a.label.clone(), a.points.iter().map(read).collect::<anyhow::Result<Vec<_>>>()?)];
    if !a.seen.is_empty() {
        series.push(("training anatomies".to_string(), a.seen.iter().map(read).collect::<anyhow::Result<Vec<_>>>()?));
    }
    // Claimed once the points are read (a second or two): a bad point is named first.
    let _out = super::claim_out_file(&a.out, a.force, "plot")?;
    crate::learn::plots::curve(&series, &a.title, &a.x_label, &a.out)?;
    println!("wrote {}", a.out.display());
    Ok(())
}

#[derive(clap::Args, Debug, Clone)]
pub struct DataArgs {
    /// The dataset: a folder of recordings (`cathnav sim generate --out DIR`).
    #[arg(long, value_name = "DIR")]
    pub data: PathBuf,
    #[command(flatten)]
    pub with: DataOptions,
}

/// What every dataset command takes beside its `--data`.
#[derive(clap::Args, Debug, Clone)]
pub struct DataOptions {
    /// Where feature caches live [default: DATA/.cathnav-cache].
    #[arg(long, value_name = "DIR")]
    pub cache: Option<PathBuf>,
    /// Recordings that are not whole (cut short, never closed, failing
    /// their CRC): skip them, or use what of them can be read. Either way
    /// each is named.
    #[arg(long, value_enum, default_value = "skip")]
    pub damaged: Damaged,
    /// libtorch threads, 1 to 256 (keep 1-2 on a shared machine).
    #[arg(long, default_value_t = 2, value_parser = super::threads)]
    pub threads: i32,
}

#[derive(clap::Args, Debug)]
pub struct CacheArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// The head preset the encoder pairs with: paper (ViT-S/14), demo, small.
    #[arg(long, default_value = "demo")]
    pub preset: String,
    /// Encoder: `synthetic:SEED` (the preset's shape), a DINOv2 weights
    /// file, or `truth` (the simulator's ground truth in place of frame
    /// tokens: the ceiling of perception, simulated recordings only).
    #[arg(long)]
    pub encoder: Option<String>,
    /// Encode a frame every N ticks (and each episode's last), for windows
    /// at the recordings' fps / N (`train --window-fps` builds its own).
    #[arg(long, value_name = "N", default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=60))]
    pub frame_step: u64,
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 { a } else { gcd(b, a % b) }
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// A training recipe (TOML; manual/recipes.md): the data, the model, the
    /// losses, the schedule, the DAgger rounds, the seeds that choose and
    /// those that report, run step by step into --out (a killed one resumes
    /// there). Flags beside it override its keys.
    #[arg(long, value_name = "FILE")]
    pub recipe: Option<PathBuf>,
    /// With --recipe: check it and print its steps' commands, run nothing.
    #[arg(long, requires = "recipe")]
    pub dry_run: bool,
    #[command(flatten)]
    pub data: TrainDataArgs,
    #[arg(long, value_enum, required_unless_present = "recipe")]
    pub split: Option<SplitKind>,
    /// paper (the paper's head, ViT-S/14 tokens), demo (CPU real-time), small (tests).
    #[arg(long, default_value = "demo")]
    pub preset: String,
    #[arg(long, value_enum, default_value = "dino-cva")]
    pub model: ModelKind,
    /// An ablation of Table III to train instead of the full model.
    #[arg(long, value_enum, default_value = "full")]
    pub variant: Variant,
    /// Encoder: `synthetic:SEED`, a DINOv2 weights file, or `truth` (the
    /// simulator's ground truth in place of frame tokens: the ceiling).
    #[arg(long)]
    pub encoder: Option<String>,
    /// The checkpoint folder to write (and resume from).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Epochs at most (1 or more).
    #[arg(long, default_value_t = 50, value_parser = super::count::<usize>)]
    pub epochs: usize,
    /// Windows per batch (1 or more).
    #[arg(long, default_value_t = 16, value_parser = super::count::<usize>)]
    pub batch: usize,
    #[arg(long, default_value_t = 9e-5)]
    pub lr: f64,
    /// Early stopping: epochs without a better validation loss (1 or more).
    #[arg(long, default_value_t = 5, value_parser = super::count::<usize>)]
    pub patience: usize,
    #[arg(long, default_value_t = 1, value_parser = super::seed, allow_negative_numbers = true)]
    pub seed: u64,
    #[arg(long, value_enum, default_value = "neighbours")]
    pub batching: Batching,
    /// Every how many ticks a training window starts (1 or more; 1: all windows, as the paper).
    #[arg(long, default_value_t = 1, value_parser = super::count::<usize>)]
    pub window_stride: usize,
    /// Every how many ticks a validation window starts (1 or more).
    #[arg(long, default_value_t = 5, value_parser = super::count::<usize>)]
    pub val_stride: usize,
    /// Ignore a resumable run in --out and start over (also `--force`, the
    /// flag every other `--out` takes).
    #[arg(long, visible_alias = "force")]
    pub restart: bool,
    /// Stop after this many epochs (resume later with the same command).
    #[arg(long)]
    pub stop_after: Option<usize>,
    /// Leave out the pre-roll windows (the rig at rest before the first
    /// command); a policy trained without them may never start from rest.
    #[arg(long)]
    pub no_preroll: bool,
    /// Shift the state history of half the training windows by this much
    /// (z-units, one offset per window and axis), so the policy cannot
    /// steer by copying its last command (0: the paper's training).
    #[arg(long, default_value_t = 0.0)]
    pub history_noise: f64,
    /// In about half the training windows, hold the newest K states
    /// (commands and axis positions) at the one before them, so that the
    /// start of a turn must come from the frames and the goal, not from
    /// copying it out of the history (0: off, the paper's training). K
    /// counts the window's frames: at 2.5 fps, 2 hides 0.8 s.
    #[arg(long, value_name = "K", default_value_t = 0)]
    pub history_hold: usize,
    /// Show each training window the goal image of a random training
    /// demonstration of its target (its last frame) instead of always the
    /// first one's, so the policy does not learn one rendering of the goal.
    #[arg(long)]
    pub goal_augment: bool,
    /// How the goal's CLS tokens are z-scored: each feature with its own
    /// spread over the training goals (feature), or all with one pooled
    /// spread (pooled), so an unseen goal is not magnified along features
    /// the few training goals happen to share.
    #[arg(long, value_enum, default_value = "feature")]
    pub goal_norm: GoalNorm,
    /// Add noise of this size (z-units, per window and feature) to each
    /// training window's goal, so the policy cannot steer by goal features
    /// an unseen target's goal does not share (0: none)
    #[arg(long, default_value_t = 0.0)]
    pub goal_noise: f64,
    /// Start from this checkpoint's weights and normalisation instead of
    /// fresh ones (the same preset, model and variant): fine-tune a policy on
    /// a grown dataset, e.g. another DAgger round.
    #[arg(long, value_name = "CHECKPOINT")]
    pub init: Option<PathBuf>,
    /// With --init: z-score the goal and frame tokens with this dataset's
    /// training statistics instead of the checkpoint's (for a dataset of
    /// many anatomies, whose tokens spread far wider than one phantom's)
    #[arg(long, requires = "init")]
    pub restat: bool,
    /// The head reads the goal image less the window's newest frame (their
    /// CLS tokens), not the goal alone: in a new anatomy the phantom moves
    /// every token of the goal far more than the tip does. Beyond the paper;
    /// see training.md, *Relative goal*. With --init, needs --restat
    #[arg(long)]
    pub goal_relative: bool,
    /// Every frame token also reads the goal image's token at the same
    /// patch (a projection that starts at zero, so a fine-tune starts as its
    /// --init): the goal named patch by patch, not by its CLS alone. Beyond
    /// the paper; see training.md, *Goal patches*
    #[arg(long)]
    pub goal_patches: bool,
    /// The goal also names its target (P1..P9): a learned vector per
    /// target added to the goal embedding (it starts at zero, so a
    /// fine-tune starts as its --init). Every anatomy keeps the nine targets
    /// at the same sites, so the name says which branch to take and the
    /// frames where the tip is. Beyond the paper; see training.md, *Goal target*
    #[arg(long)]
    pub goal_target: bool,
    /// The policy also reads the rig's axis positions (telemetry: depth,
    /// rotation, knob angle) beside its commands. Beyond the paper, whose
    /// state is the command alone; such a policy needs telemetry to drive.
    #[arg(long)]
    pub positions: bool,
    /// With --positions: the depth also as K sines and cosines (periods 2,
    /// 1, 1/2, .. of its standard deviation; 8 reach about a millimetre and
    /// a half on the paper's dataset), through a projection that starts at
    /// zero, so a fine-tune starts as its --init. Where a side branch begins
    /// is a sharp function of the depth. Beyond the paper; see training.md,
    /// *Depth waves*
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(i64).range(0..=12))]
    pub depth_waves: i64,
    /// With --init: the learning rate of what the fine-tune adds to the
    /// checkpoint (the projections that start at zero, such as
    /// --depth-waves'), instead of --lr, annealed as --lr is. At --lr a
    /// projection started at zero stays near it for a short fine-tune
    #[arg(long, requires = "init")]
    pub new_lr: Option<f64>,
    /// The head predicts this many commands per window, the next one and
    /// those after it, all trained; the proposal is the first. Beyond the
    /// paper (1): a turn's first ticks then show where it is going.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=60))]
    pub horizon: u16,
    /// The window's own frame rate: its frames are the recordings' fps / F
    /// ticks apart (10 of 30 fps recordings: every third), the horizon still
    /// one command per tick, so a policy that answers at F Hz reads a window
    /// as long in seconds and its chunk covers the ticks between answers.
    /// A whole divisor of the recordings' rate. Default: the --init
    /// checkpoint's, else the recordings' (every frame).
    #[arg(long, value_name = "F")]
    pub window_fps: Option<f64>,
    /// Encode every Nth frame of the recordings (a divisor of the window's
    /// step) instead of the window's own: training windows whose newest
    /// frame falls between the window's frames, as an engine planning
    /// between them sees (with a --window-stride that is no multiple of the
    /// step, e.g. 15 at a step of 12, every phase is trained). Default: the
    /// window's step.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..=60))]
    pub cache_step: Option<u64>,
    /// With --horizon: the first command's weight in the loss against each
    /// later command's 1, so the proposal stays accurate while the rest
    /// teaches the plan.
    #[arg(long, default_value_t = 1.0, value_name = "W")]
    pub first_weight: f64,
    /// The action MLP's hidden widths instead of the preset's, e.g. 256,256,128.
    #[arg(long, value_delimiter = ',', value_name = "W,W,..")]
    pub mlp: Option<Vec<i64>>,
    /// The MLP also reads the goal embedding itself beside the gated
    /// fusion's output. Beyond the paper; see training.md, *Goal skip*.
    #[arg(long)]
    pub goal_skip: bool,
    /// Every state query also reads the goal embedding, before the
    /// cross-attention (its projection starts at zero, so `--init` from a
    /// checkpoint without it works). Beyond the paper; see training.md, *Goal query*.
    #[arg(long)]
    pub goal_query: bool,
    /// The loss weight of a relabelled rollout's windows in the
    /// `--takeover-lead` seconds before the expert took over (where the
    /// policy was heading into the wrong branch), and of a console trial's
    /// windows in the seconds after the operator took over (their
    /// correction). 1: every window alike.
    #[arg(long, default_value_t = 1.0)]
    pub takeover_weight: f64,
    /// Seconds before each expert takeover (after each operator's) that `--takeover-weight` covers.
    #[arg(long, default_value_t = 2.0)]
    pub takeover_lead: f64,
    /// The loss weight of a simulated episode's windows whose target lies
    /// where the expert begins to set the tip for a bifurcation of its
    /// route (40 to 16 mm before it): where the goal alone says which way
    /// to turn. 1: every window alike. Beyond the paper; see training.md,
    /// *Bifurcation weighting*
    #[arg(long, default_value_t = 1.0)]
    pub bifurcation_weight: f64,
    /// With --recipe: the flags given on the command line (their ids and
    /// raw values), which override the recipe's keys.
    #[arg(skip)]
    pub given: Vec<(String, Vec<String>)>,
}

/// `train`'s data flags: as `DataArgs`, but `--data` comes from the recipe where one is given.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainDataArgs {
    /// The dataset: a folder of recordings (`cathnav sim generate --out DIR`).
    #[arg(long, value_name = "DIR", required_unless_present = "recipe")]
    pub data: Option<PathBuf>,
    #[command(flatten)]
    pub with: DataOptions,
}

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Checkpoints to compare (DINO-CVA, the LSTM, ablation variants).
    #[arg(long, required = true, num_args = 1.., value_name = "DIR")]
    pub checkpoint: Vec<PathBuf>,
    #[arg(long, value_enum)]
    pub split: SplitKind,
    /// Table III: adds the false-goal condition for each full DINO-CVA
    /// checkpoint (give the no-goal, no-vision, no-states checkpoints too).
    #[arg(long)]
    pub ablations: bool,
    /// Also free-running rollouts (the model's outputs fed back as its states).
    #[arg(long)]
    pub free_running: bool,
    /// Every how many ticks a test window starts (1 or more).
    #[arg(long, default_value_t = 1, value_parser = super::count::<usize>)]
    pub stride: usize,
    /// Folder for table.md, table.csv and the PNG figures (new or empty).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Write over an --out folder that already holds files.
    #[arg(long, requires = "out")]
    pub force: bool,
}

#[derive(clap::Args, Debug)]
pub struct TrialArgs {
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// Targets, e.g. P1..P9, P1,P3 or all.
    #[arg(long, default_value = "all", value_parser = super::targets)]
    pub targets: String,
    /// Runs per target (1 or more).
    #[arg(long, default_value_t = 20, value_parser = super::count::<usize>)]
    pub runs: usize,
    #[arg(long, default_value_t = 1, value_parser = super::seed, allow_negative_numbers = true)]
    pub seed: u64,
    #[arg(long, value_enum, default_value = "lockstep")]
    pub mode: TrialMode,
    /// Give up a run after this long (s) [default: the simulator's episode timeout].
    #[arg(long, value_parser = super::parse_seconds)]
    pub timeout_s: Option<f64>,
    /// Folder for trials.md, trials.csv, trials.json and trajectories.png (new or empty).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Write over an --out folder that already holds files.
    #[arg(long, requires = "out")]
    pub force: bool,
    /// A trained perception (`train-perception --out`) whose tokens of each
    /// frame and the goal feed a head trained on ground truth (`--encoder truth`).
    #[arg(long, value_name = "DIR")]
    pub perception: Option<PathBuf>,
    /// Also write each run's tick-by-tick trace beside the scripted
    /// expert's answer (`--out`/traces/P4-run0.csv).
    #[arg(long, requires = "out")]
    pub traces: bool,
    /// Record every run into DIR as a relabelled rollout for DAgger: the
    /// scripted expert's stick in shadow is each tick's label, and it takes
    /// over when the tip enters a wrong branch. Put DIR inside the dataset
    /// (or train on both) and retrain.
    #[arg(long, value_name = "DIR")]
    pub relabel: Option<PathBuf>,
    /// With --relabel: the expert takes over S seconds after the tip entered
    /// a wrong branch (if it is still off the way), not at once. Meanwhile
    /// the policy drives on with the expert's stick as its label, pulling
    /// back to back out: the rollout teaches the way back from where the
    /// policy goes wrong.
    #[arg(long, value_name = "S", requires = "relabel", value_parser = super::parse_seconds)]
    pub takeover_after: Option<f64>,
    /// Multiply the policy's translation proposals by K (clamped to full
    /// stick). Above 1, the policy drives faster and misses more turns: for
    /// rollouts with more wrong branches to learn the way back from. The
    /// trials' table then says so: it is no longer the policy as trained.
    #[arg(long, value_name = "K", default_value_t = 1.0)]
    pub translation_gain: f64,
    /// A horizon policy's temporal ensembling for these trials (overrides
    /// policy.toml's `[runtime] ensemble`): each proposal is the weighted
    /// mean of the last K answers about that tick, weight exp(-M * age).
    #[arg(long, value_name = "M", allow_negative_numbers = true)]
    pub ensemble: Option<f64>,
    /// Lockstep: a new plan every R ticks, the policy's chunk driving the
    /// ticks between (a policy answering at 30 / R Hz, as a slow one does in
    /// real time). Default: every frame its window sees (every tick at 30 fps).
    #[arg(long, value_name = "R", default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub replan_every: u64,
    /// Plans a second (overrides policy.toml's `[runtime] plan_hz`): a
    /// whole multiple of the window's fps that divides the loop's (10 for a
    /// 2.5 fps window: a plan every third tick, the window anchored at the
    /// newest frame). Default: the policy's plan_hz, else in real time as
    /// often as the engine's step allows, in lockstep the window's rate.
    #[arg(long, value_name = "HZ")]
    pub plan_hz: Option<f64>,
    /// Where the policy runs: cpu, or cuda (a GPU; `cathnav doctor` says whether libtorch sees one).
    #[arg(long, default_value = "cpu", value_parser = super::policy::parse_device)]
    pub device: tch::Device,
    /// The engine's arithmetic: f32, or bf16 (the encoder in bf16 where the
    /// CPU computes it natively, about twice as fast; f32 where it does not, said once).
    /// Default: the policy's `[runtime] precision`, else f32.
    #[arg(long, value_enum)]
    pub precision: Option<crate::policy::Precision>,
    /// Show the policy each frame and the goal image as a recording holds
    /// them (JPEG q90, the recorder's default: what `train` read) instead of
    /// the raw render (what the console's policy sees on the simulated rig).
    #[arg(long)]
    pub frames_as_recorded: bool,
    /// libtorch threads (1 to 256).
    #[arg(long, default_value_t = 1, value_parser = super::threads)]
    pub threads: i32,
    /// Run every trial in each of these anatomies, e.g. 11..20 (over --anatomy);
    /// the table pools them, and a line per anatomy follows.
    #[arg(long, value_name = "A..B", value_parser = super::anatomy_range)]
    pub anatomies: Option<(u64, u64)>,
    #[command(flatten)]
    pub sim: super::SimArgs,
}

#[derive(clap::Args, Debug)]
pub struct TrainBenchArgs {
    #[arg(long, default_value = "paper")]
    pub preset: String,
    #[arg(long, value_enum, num_args = 1.., default_values = ["neighbours", "random"])]
    pub batching: Vec<Batching>,
    /// Batches per measurement, 1 or more (after one warm-up batch).
    #[arg(long, default_value_t = 3, value_parser = super::count::<usize>)]
    pub batches: usize,
    /// Windows per batch (1 or more).
    #[arg(long, default_value_t = 16, value_parser = super::count::<usize>)]
    pub batch: usize,
    /// libtorch threads (1 to 256).
    #[arg(long, default_value_t = 2, value_parser = super::threads)]
    pub threads: i32,
    #[arg(long)]
    pub json: bool,
    /// Measure the factored kernel alone (skip the slower forms it is
    /// compared with).
    #[arg(long)]
    pub kernel_only: bool,
}

fn encoder_of(preset: &str, spec: Option<&str>) -> anyhow::Result<EncoderSource> {
    let config = EncoderConfig::for_preset(preset);
    match spec {
        None => Ok(EncoderSource::Synthetic { seed: 1, config }),
        // The ceiling: the simulator's ground truth in place of frame tokens.
        Some("truth") => Ok(EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config, seen_by: None }),
        // Two stages: the truth's layout as a trained perception sees it.
        Some(s) if s.starts_with("perception:") => {
            let dir = PathBuf::from(&s["perception:".len()..]);
            let dir = std::fs::canonicalize(&dir).unwrap_or(dir);
            crate::learn::perception::Perception::load(&dir, Device::Cpu)?;
            Ok(EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config, seen_by: Some(dir) })
        }
        Some(s) => match s.strip_prefix("synthetic:") {
            Some(seed) => Ok(EncoderSource::Synthetic { seed: seed.parse().with_context(|| format!("encoder `{s}`: the seed must be a whole number"))?, config }),
            None => {
                let path = std::fs::canonicalize(s).unwrap_or_else(|_| PathBuf::from(s));
                let e = Encoder::load(&path, None, Device::Cpu)?;
                Ok(EncoderSource::File { path, config: Some(e.config) })
            }
        },
    }
}

/// The dataset's cache, encoding a frame every `frame_step` ticks (1: every frame).
fn open_cache(d: &DataArgs, ds: &Dataset, src: &EncoderSource, frame_step: u64) -> anyhow::Result<FeatureCache> {
    let root = d.with.cache.clone().unwrap_or_else(|| default_cache_root(&d.data));
    let started = Instant::now();
    let c = FeatureCache::open_or_build_every(ds, &root, src, frame_step, &mut Bar(None))?;
    if frame_step > 1 {
        eprintln!("the cache encodes every {frame_step}th frame (and each episode's last), for a window at 1/{frame_step} of the recordings' rate");
    }
    eprintln!("feature cache {} ({} frames, {} tokens of {}; ready in {:.1} s)", c.dir.display(), c.frames(), c.index.tokens, c.index.dim, started.elapsed().as_secs_f64());
    Ok(c)
}

/// The dataset, screened for damaged recordings as `--damaged` says.
fn open_dataset(d: &DataArgs) -> anyhow::Result<Dataset> {
    let mut ds = Dataset::open(&d.data)?;
    super::record::screened(&mut ds, d.with.damaged)?;
    Ok(ds)
}

pub fn cache(a: CacheArgs) -> anyhow::Result<()> {
    tch::set_num_threads(a.data.with.threads.max(1));
    let ds = open_dataset(&a.data)?;
    let src = encoder_of(&a.preset, a.encoder.as_deref())?;
    let c = open_cache(&a.data, &ds, &src, a.frame_step)?;
    println!("{}", c.dir.display());
    Ok(())
}

pub fn train(a: TrainArgs) -> anyhow::Result<()> {
    if a.recipe.is_some() {
        return super::recipe::run(&a);
    }
    let (Some(data), Some(split)) = (a.data.data.clone(), a.split) else { super::exit::bad_input!("train needs --data DIR and --split (or --recipe FILE)") };
    let d = DataArgs { data, with: a.data.with.clone() };
    crate::learn::keep_freed_memory();
    tch::set_num_threads(d.with.threads.max(1));
    HeadConfig::preset(&a.preset)?;
    // A folder with a run to resume is train's own; anything else in it
    // (another checkpoint, recordings) is not written over without --restart.
    // A second `train` into the same folder is refused with the first's pid.
    let _out = if a.out.join(train::RESUME_DIR).join("state.json").is_file() { super::claim_library(&a.out, "--out", "trained checkpoint")? } else { super::claim_out_unless(&a.out, a.restart, "--restart", "trained checkpoint")? };
    let ds = open_dataset(&d)?;
    let src = encoder_of(&a.preset, a.encoder.as_deref())?;
    if let Some(dir) = src.seen_by() {
        // Two stages: the perception's own training anatomies give tokens
        // cleaner than any new one (manual/results.md, s100 and x100): figures
        // there are in-sample.
        let trained_on = crate::learn::perception::Perception::trained_on_of(dir)?;
        let heads = ds.split_anatomies(split, SplitName::Train);
        if let Some(both) = crate::learn::perception::trained_among(&trained_on, &heads).filter(|b| !b.is_empty()) {
            println!(
                "note: {} of the head's training anatomies ({}) also trained the perception {}: its tokens there are cleaner than in a new anatomy, so its validation and trials there are in-sample (manual/results.md, s100 and x100)",
                both.len(),
                crate::learn::perception::ranges(&both),
                dir.display()
            );
        }
    }
    // A window at a divisor of the recordings' rate needs only its frames encoded.
    let window = train::window_of(&ds, a.window_fps, a.init.as_deref(), a.model)?;
    let cache_step = a.cache_step.unwrap_or(window.step as u64);
    if !(window.step as u64).is_multiple_of(cache_step) {
        super::exit::bad_input!("--cache-step {cache_step}: the window's frames are {} ticks apart ({} fps of {} fps recordings); give a divisor of {}", window.step, window.fps, window.rec_fps, window.step);
    }
    let cache = open_cache(&d, &ds, &src, cache_step)?;
    let o = TrainOptions {
        data: d.data.clone(),
        cache_root: d.with.cache.clone().unwrap_or_else(|| default_cache_root(&d.data)),
        split,
        preset: a.preset.clone(),
        model: a.model,
        variant: a.variant,
        encoder: src,
        out: a.out.clone(),
        epochs: a.epochs,
        batch: a.batch,
        lr: a.lr,
        patience: a.patience,
        seed: a.seed,
        batching: a.batching,
        stride: a.window_stride,
        val_stride: a.val_stride,
        restart: a.restart,
        progress: true,
        stop_after: a.stop_after,
        preroll: !a.no_preroll,
        history_noise: a.history_noise,
        history_hold: a.history_hold,
        goal_augment: a.goal_augment,
        goal_norm: a.goal_norm,
        goal_noise: a.goal_noise,
        init: a.init.clone(),
        restat: a.restat,
        goal_relative: a.goal_relative,
        goal_patches: a.goal_patches,
        goal_target: a.goal_target,
        positions: a.positions,
        depth_waves: a.depth_waves,
        new_lr: a.new_lr,
        horizon: a.horizon as usize,
        window_fps: a.window_fps,
        first_weight: a.first_weight,
        mlp: a.mlp.clone(),
        goal_skip: a.goal_skip,
        goal_query: a.goal_query,
        takeover_weight: a.takeover_weight,
        bifurcation_weight: a.bifurcation_weight,
        takeover_lead_s: a.takeover_lead,
    };
    let r = train::train(&o, &ds, &cache)?;
    if r.resumed_from > 0 {
        println!("resumed after epoch {}", r.resumed_from);
    }
    println!("trained {} epochs{}; best validation MSE {:.5} at epoch {}; {:.1} windows/s", r.epochs_run, if r.stopped_early { " (early stop)" } else { "" }, r.best_val, r.best_epoch, r.windows_per_s);
    if let Some(k) = r.takeover_windows {
        println!("{k} training windows lie within {} s of a takeover (before an expert's, after an operator's) and weigh {}", a.takeover_lead, a.takeover_weight);
    }
    if let Some(t) = r.trial_labels {
        println!("{} episodes a policy drove in part (console trials): {} of their ticks are the operator's corrections and train; {} are no labels (the policy's own, and the operator's waits for an engage)", t.episodes, t.labels, t.no_labels);
    }
    if let Some(k) = r.bifurcation_windows {
        println!("{k} training windows lie where the expert begins to set the tip for a bifurcation and weigh {}", a.bifurcation_weight);
    }
    println!("train loss by epoch: {}", r.train_loss.iter().map(|v| format!("{v:.5}")).collect::<Vec<_>>().join(" "));
    println!("val loss by epoch:   {}", r.val_loss.iter().map(|v| format!("{v:.5}")).collect::<Vec<_>>().join(" "));
    println!("wrote {}", a.out.display());
    Ok(())
}

pub fn eval(a: EvalArgs) -> anyhow::Result<()> {
    tch::set_num_threads(a.data.with.threads.max(1));
    // Claimed first: an evaluation of an hour is not refused at its end.
    let _out = a.out.as_deref().map(|o| super::claim_out(o, a.force, "evaluation tables")).transpose()?;
    let ds = open_dataset(&a.data)?;
    let models: Vec<(PathBuf, Model)> = a.checkpoint.iter().map(|c| Ok((c.clone(), Model::load(c, Device::Cpu)?))).collect::<anyhow::Result<_>>()?;
    // Every model with frames must share one encoder: that is the cache.
    let src = models.iter().find(|(_, m)| m.uses_frames()).map(|(_, m)| m.toml().encoder.clone()).unwrap_or_else(|| models[0].1.toml().encoder.clone());
    for (c, m) in &models {
        if m.uses_frames() && m.toml().encoder != src {
            super::exit::bad_input!("{}: its encoder differs from the other checkpoints'; evaluate it on its own", c.display());
        }
    }
    // The frames every model's window reads: a sparse cache where all read a multiple of one step.
    let rec_fps = train::recordings_fps(&ds)?;
    let steps: Vec<u64> = models.iter().map(|(_, m)| crate::learn::eval::window_step(m, rec_fps).map(|s| s as u64)).collect::<Result<_, _>>()?;
    let cache_step = steps.iter().fold(0u64, |g, &s| gcd(g, s)).max(1);
    let cache = open_cache(&a.data, &ds, &src, cache_step)?;
    let test = split_episodes(&ds, &cache, a.split, SplitName::Test)?;
    let title = match a.split {
        SplitKind::Episode => "Episode-based",
        SplitKind::Scenario => "Scenario-based",
        SplitKind::Anatomy => "Anatomy-based",
    };
    let targets = targets_of(&cache, &test).iter().map(|t| t.to_string()).collect::<Vec<_>>().join(", ");
    let mut tf_rows = Vec::new();
    let mut fr_rows = Vec::new();
    let mut figs = Vec::new();
    // Where the goal decides (simulated episodes only): the knob's answers before each bifurcation.
    let spans = train::bifurcation_spans(&cache, &test)?;
    let mut junction_lines = Vec::new();
    let mut at_junctions = |label: &str, how: &str, p: &crate::learn::eval::Predictions| {
        if let Some(b) = crate::learn::eval::at_bifurcations(p, &spans) {
            junction_lines.push(format!("| {label} | {how} | {} | {:.1} % | {:.4} |", b.windows, 100.0 * b.same_way, b.knob_mse));
        }
    };
    // Two checkpoints of one kind are told apart by their folder names (and their figures do not overwrite each other).
    let labels: Vec<String> = models
        .iter()
        .map(|(c, m)| {
            let twins = models.iter().filter(|(_, o)| o.label() == m.label()).count();
            let name = c.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if twins > 1 { format!("{} ({name})", m.label()) } else { m.label() }
        })
        .collect();
    for (((c, m), label), &step) in models.iter().zip(&labels).zip(&steps) {
        let step = step as usize;
        let p = teacher_forced(m, &cache, &test, a.stride, step, &Goals::True)?;
        tf_rows.push(Row { label: label.clone(), metrics: p.metrics() });
        at_junctions(label, "teacher-forced", &p);
        figs.push((label.clone(), p));
        let ablated = a.ablations && matches!(m, Model::Dino { variant: Variant::Full, .. });
        let suffix = label.strip_prefix(&m.label()).unwrap_or("");
        if ablated {
            let p = teacher_forced(m, &cache, &test, a.stride, step, &Goals::False)?;
            tf_rows.push(Row { label: format!("False goal{suffix}"), metrics: p.metrics() });
            at_junctions(&format!("False goal{suffix}"), "teacher-forced", &p);
        }
        if a.free_running {
            let p = free_running(m, &cache, &test, step, &Goals::True)?;
            fr_rows.push(Row { label: label.clone(), metrics: p.metrics() });
            at_junctions(label, "free-running", &p);
            if ablated {
                let p = free_running(m, &cache, &test, step, &Goals::False)?;
                at_junctions(&format!("False goal{suffix}"), "free-running", &p);
            }
        }
        eprintln!("evaluated {}", c.display());
    }
    let first = if a.ablations { "Condition" } else { "Model" };
    let mut md = metrics::markdown(&format!("{title} test set ({targets}; {} episodes), teacher-forced windows of {}", test.len(), models[0].1.seq_len()), first, &tf_rows);
    let mut csv = String::from(metrics::CSV_HEADER);
    csv += &metrics::csv(&format!("{}-teacher-forced", a.split.name()), &tf_rows);
    if a.free_running {
        md += "\n";
        md += &metrics::markdown(&format!("{title} test set, free-running (outputs fed back as states)"), first, &fr_rows);
        csv += &metrics::csv(&format!("{}-free-running", a.split.name()), &fr_rows);
    }
    if !junction_lines.is_empty() {
        md += &format!(
            "\nAt the bifurcations: windows whose tick lies {:.0} to {:.0} mm before a bifurcation of the route, where the expert turns the knob (|knob| at least {}); how often the knob turns the expert's way\n\n| Condition | Prediction | Windows | Same way | Knob MSE |\n",
            train::BIFURCATION_FROM_MM,
            train::BIFURCATION_TO_MM,
            crate::learn::eval::SET_KNOB
        );
        md += "|---|---|---:|---:|---:|\n";
        md += &junction_lines.join("\n");
        md += "\n";
    }
    println!("{md}");
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        crate::atomic::write(&out.join("table.md"), &md).with_context(|| format!("writing {}", out.join("table.md").display()))?;
        crate::atomic::write(&out.join("table.csv"), &csv).with_context(|| format!("writing {}", out.join("table.csv").display()))?;
        for (label, p) in &figs {
            let slug: String = label.to_lowercase().chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '-' }).collect();
            let name = format!("fig6-{}-{}.png", a.split.name(), slug.split('-').filter(|p| !p.is_empty()).collect::<Vec<_>>().join("-"));
            plots::fig6(p, &format!("{label}, {title} test set: true vs predicted, error histograms"), &out.join(&name), 1500)?;
        }
        println!("wrote {}", out.display());
    }
    Ok(())
}

pub fn trial(a: TrialArgs) -> anyhow::Result<()> {
    tch::set_num_threads(a.threads.max(1));
    // Claimed first: trials of an hour are not refused at their end.
    let _out = a.out.as_deref().map(|o| super::claim_out(o, a.force, "trial tables")).transpose()?;
    let _relabel = a.relabel.as_deref().map(|d| super::claim_library(d, "--relabel", "relabelled rollouts")).transpose()?;
    if !(a.translation_gain.is_finite() && a.translation_gain > 0.0) {
        super::exit::bad_input!("--translation-gain {} should be a number above 0 (1: the policy as trained)", a.translation_gain);
    }
    let mut model = Model::load(&a.checkpoint, Device::Cpu)?;
    let sim = a.sim.load()?;
    if let Some(hz) = a.plan_hz {
        let Model::Dino { policy, .. } = &mut model else { super::exit::bad_input!("--plan-hz is for a DINO-CVA policy; {} is an LSTM", a.checkpoint.display()) };
        let r = crate::policy::checkpoint::RuntimeSection { plan_hz: Some(hz), ..policy.toml.runtime.clone() };
        if let Some(reason) = r.problem(policy.head.config.horizon) {
            super::exit::bad_input!("--plan-hz {hz}: {} ({})", reason.replace("[runtime] plan_hz", "the plan rate"), a.checkpoint.display());
        }
        if let Err(e) = crate::policy::engine::spacing_for(hz, policy.toml.fps, sim.fps) {
            super::exit::bad_input!("--plan-hz {hz}: {e}");
        }
        policy.toml.runtime = r;
    }
    if let Some(m) = a.ensemble {
        let Model::Dino { policy, .. } = &mut model else { super::exit::bad_input!("--ensemble is for a DINO-CVA policy with a horizon; {} is an LSTM", a.checkpoint.display()) };
        let r = crate::policy::checkpoint::RuntimeSection { ensemble: Some(m), ..policy.toml.runtime.clone() };
        if let Some(reason) = r.problem(policy.head.config.horizon) {
            super::exit::bad_input!("--ensemble {m}: {} ({})", reason.replace("[runtime] ensemble", "the ensembling"), a.checkpoint.display());
        }
        policy.toml.runtime = r;
    }
    let targets = parse_targets(&a.targets)?;
    let o = TrialOptions {
        targets,
        runs: a.runs,
        seed: a.seed,
        mode: a.mode,
        sim,
        timeout_s: a.timeout_s.unwrap_or(sim.episode_timeout_s),
        traces: a.traces,
        relabel: None,
        frames_as_recorded: a.frames_as_recorded.then(crate::record::ImageFormat::default),
        translation_gain: a.translation_gain,
        replan_every: a.replan_every,
        device: a.device,
        precision: a
            .precision
            .or(match &model {
                Model::Dino { policy, .. } => policy.toml.runtime.precision,
                Model::Lstm { .. } => None,
            })
            .unwrap_or(crate::policy::Precision::F32),
        perception: a.perception.as_deref().map(|d| crate::learn::perception::Perception::load(d, Device::Cpu).map(std::rc::Rc::new)).transpose()?,
    };
    let pilot = a.checkpoint.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| a.checkpoint.display().to_string());
    let o = TrialOptions { relabel: a.relabel.clone().map(|dir| trial::Relabel { dir, pilot, takeover_after_s: a.takeover_after.unwrap_or(0.0) }), ..o };
    let anatomies: Vec<u64> = match a.anatomies {
        Some((first, last)) => (first..=last).collect(),
        None => vec![sim.anatomy],
    };
    let bar = indicatif::ProgressBar::new((o.targets.len() * o.runs * anatomies.len()) as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("trials {bar:30} {pos}/{len} {msg} ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    let mut results = Vec::new();
    for &anatomy in &anatomies {
        let sim = crate::sim::SimConfig { anatomy, ..o.sim };
        let o = TrialOptions { sim, ..o.clone() };
        results.extend(trial::run_trials(&model, &o, |r| {
            bar.inc(1);
            let mut msg = format!("{}{} run {}: {} in {:.1} s", if anatomies.len() > 1 { format!("anatomy {anatomy} ") } else { String::new() }, r.target, r.run, if r.reached { "reached" } else { "missed" }, r.time_s);
            if !r.reached {
                msg.push_str(&format!(" (closest {:.1} mm", r.closest_mm));
                if let Some(t) = r.ended_near.filter(|t| *t != r.target) {
                    msg.push_str(&format!("; ended near {t}"));
                }
                if let Some((v, at)) = &r.wrong_branch {
                    msg.push_str(&format!("; into the {v} at {at:.1} s"));
                }
                if let Some(h) = &r.handed_back {
                    msg.push_str(&format!("; handed back: {h}"));
                }
                msg.push(')');
            }
            if bar.is_hidden() {
                eprintln!("{msg}");
            }
            bar.set_message(msg);
        })?);
    }
    bar.finish_and_clear();
    let s = trial::summarise(&results);
    let steps: Vec<f64> = results.iter().map(|r| r.step_ms_p50).collect();
    let cpu: Vec<f64> = results.iter().map(|r| r.step_cpu_ms_p50).filter(|v| v.is_finite()).collect();
    let cpu = if cpu.is_empty() { "CPU not measured (the step runs on the policy worker)".to_string() } else { format!("{:.1} ms CPU", trial::median(&cpu)) };
    let gain = if a.translation_gain != 1.0 { format!(", translation x {}", a.translation_gain) } else { String::new() };
    let title = format!("{} closed-loop trials ({:?}, seed {}{gain}), {}; policy step p50 {:.1} ms wall, {cpu}", model.label(), a.mode, a.seed, a.checkpoint.display(), trial::median(&steps));
    let title = if anatomies.len() > 1 {
        format!("{title}; anatomies {}..{}", anatomies[0], anatomies[anatomies.len() - 1])
    } else if sim.anatomy != 0 {
        format!("{title}; anatomy {}", sim.anatomy)
    } else {
        title
    };
    let mut md = trial::markdown(&title, &s);
    md.push_str(&format!("\n{}\n", trial::plan_line(&results)));
    if anatomies.len() > 1 {
        md.push_str(&format!("\n```\n{}```\n", trial::anatomy_lines(&results)));
    }
    println!("{md}");
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        crate::atomic::write(&out.join("trials.md"), &md)?;
        crate::atomic::write(&out.join("trials.csv"), trial::csv(&results))?;
        crate::atomic::write(&out.join("trials.json"), serde_json::to_string_pretty(&s)?)?;
        // Tracks are drawn over one phantom: one anatomy's.
        if anatomies.len() == 1 {
            let sim = crate::sim::SimConfig { anatomy: anatomies[0], ..sim };
            trial::plot(&results, &sim, &title, &out.join("trajectories.png"))?;
        }
        if a.traces {
            let dir = out.join("traces");
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            for r in &results {
                crate::atomic::write(&dir.join(format!("{}-run{}.csv", r.target, r.run)), trial::trace_csv(&r.trace))?;
            }
        }
        println!("wrote {}", out.display());
    }
    if let Some(dir) = &a.relabel {
        let taken = results.iter().filter(|r| r.wrong_branch.is_some()).count();
        println!("recorded {} relabelled rollouts in {} (the expert took over {taken} of them on a wrong branch)", results.len(), dir.display());
    }
    Ok(())
}

/// Training throughput on synthetic cached tokens: windows per second of
/// full training steps (forward, backward, Adam), batches of neighbouring
/// windows against random ones: the factored kernel (what `train` runs), the
/// shared-frame keys through autograd (the release before), and the plain
/// form (every window's keys projected on its own, as a straightforward
/// PyTorch model does).
pub fn train_bench(a: TrainBenchArgs) -> anyhow::Result<()> {
    crate::learn::keep_freed_memory();
    tch::set_num_threads(a.threads.max(1));
    let c = HeadConfig::preset(&a.preset)?;
    tch::manual_seed(1);
    let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::for_preset(&a.preset) };
    let model = Model::new(ModelKind::DinoCva, Variant::Full, &a.preset, c.clone(), src, Device::Cpu)?;
    let Model::Dino { policy, .. } = &model else { bail!("not a DINO-CVA model") };
    let vars: std::collections::BTreeMap<String, Tensor> = model.vs().variables().into_iter().collect();
    let mut adam = Adam::new(9e-5, &vars);
    let (n, b) = (c.seq_len, a.batch as i64);
    let mut rows = Vec::new();
    #[derive(Clone, Copy)]
    enum Form {
        Plain,
        Shared,
        Kernel,
    }
    let mut step = |label: &str, frames: &Tensor, idx: &Tensor, how: Form| -> anyhow::Result<f64> {
        let states = Tensor::randn([b, n, 3], (Kind::Float, Device::Cpu));
        let goal = Tensor::randn([b, c.dim], (Kind::Float, Device::Cpu));
        let target = Tensor::randn([b, 3], (Kind::Float, Device::Cpu));
        let mut run = || -> anyhow::Result<()> {
            let batch = Batch {
                frames: frames.shallow_clone(),
                idx: idx.shallow_clone(),
                states: states.shallow_clone(),
                goal: goal.shallow_clone(),
                goal_target: Tensor::zeros([b], (Kind::Int64, Device::Cpu)),
                goal_patches: None,
                frame_window: Vec::new(),
                target: target.shallow_clone(),
            };
            let (y, pass) = match how {
                Form::Plain => {
                    let g = frames.index_select(0, &idx.reshape([-1])).reshape([b, n, c.tokens, c.dim]);
                    let h = policy.head.fused(&g, &states, Some(&goal), true)?;
                    (head::after_fusion(&policy.head.p, &h, &goal, true), None)
                }
                Form::Shared => (model.forward(&batch, true)?, None),
                Form::Kernel => {
                    let (y, pass) = model.forward_train(&batch)?;
                    (y, Some(pass))
                }
            };
            let loss = (y - &target).square().mean(Kind::Float);
            match pass {
                Some(p) => p.backward(&loss)?,
                None => loss.backward(),
            }
            adam.step(&vars);
            Ok(())
        };
        run()?;
        let _ = crate::learn::xattn::take_timings();
        let t = Instant::now();
        for _ in 0..a.batches {
            run()?;
        }
        let secs = t.elapsed().as_secs_f64();
        let wps = (a.batches as f64 * b as f64) / secs;
        let (fwd, bwd) = crate::learn::xattn::take_timings();
        let per = |s: f64| s / a.batches.max(1) as f64;
        let step_s = per(secs);
        if matches!(how, Form::Kernel) {
            eprintln!("{label}: {wps:.2} windows/s, {step_s:.3} s a batch, of which the kernel {:.3} s forward and {:.3} s backward", per(fwd), per(bwd));
        } else {
            eprintln!("{label}: {wps:.2} windows/s, {step_s:.3} s a batch");
        }
        Ok(wps)
    };
    for how in &a.batching {
        // Neighbours: windows s..s+B over B+N-1 frames; random: B windows over B*N frames.
        let (nf, idx): (i64, Vec<i64>) = match how {
            Batching::Neighbours => (b + n - 1, (0..b).flat_map(|w| (0..n).map(move |p| w + p)).collect()),
            Batching::Random => (b * n, (0..b * n).collect()),
        };
        let frames = Tensor::randn([nf, c.tokens, c.dim], (Kind::Float, Device::Cpu));
        let idx = Tensor::from_slice(&idx).reshape([b, n]);
        let name = format!("{how:?}").to_lowercase();
        let forms: &[(&str, Form)] = match how {
            Batching::Neighbours => &[("factored kernel", Form::Kernel), ("shared-frame keys, autograd", Form::Shared)],
            Batching::Random => &[("factored kernel", Form::Kernel), ("plain form (per-window keys)", Form::Plain)],
        };
        for (what, form) in forms {
            if a.kernel_only && !matches!(form, Form::Kernel) {
                continue;
            }
            let label = format!("{name} batches, {what}");
            let w = step(&label, &frames, &idx, *form)?;
            rows.push((label, w));
        }
    }
    let _ = fused_shared;
    if a.json {
        let v: Vec<serde_json::Value> = rows.iter().map(|(l, w)| serde_json::json!({"what": l, "windows_per_s": w})).collect();
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("training throughput, preset {}, batch {}, {} libtorch threads, fp32, CPU:", a.preset, a.batch, tch::get_num_threads());
        for (l, w) in &rows {
            // The issue's reference figure is for the paper preset; measure
            // yours beside it (scripts/reference/train_reference.py).
            if a.preset == "paper" && a.batch == 16 {
                println!("  {l:<48} {w:8.2} windows/s  ({:.1}x the 2.7 windows/s PyTorch reference)", w / 2.7);
            } else {
                println!("  {l:<48} {w:8.2} windows/s");
            }
        }
    }
    Ok(())
}
