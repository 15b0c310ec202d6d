//! `cathnav cache`, `train` and `train-bench`: the data flags, training, its throughput.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::bail;
use tch::{Device, Kind, Tensor};

use super::{encoder_of, open_cache, open_dataset};
use crate::learn::adam::Adam;
use crate::learn::cache::default_cache_root;
use crate::learn::model::{Batch, Model, ModelKind, Variant, fused_shared};
use crate::learn::train::{self, Batching, GoalNorm, TrainOptions};
use crate::policy::encoder::{EncoderConfig, EncoderSource};
use crate::policy::head::{self, HeadConfig};
use crate::record::dataset::{Damaged, SplitKind, SplitName};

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
    #[arg(long, default_value_t = 2, value_parser = crate::cli::threads)]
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
    #[arg(long, default_value_t = 50, value_parser = crate::cli::count::<usize>)]
    pub epochs: usize,
    /// Windows per batch (1 or more).
    #[arg(long, default_value_t = 16, value_parser = crate::cli::count::<usize>)]
    pub batch: usize,
    #[arg(long, default_value_t = 9e-5)]
    pub lr: f64,
    /// Early stopping: epochs without a better validation loss (1 or more).
    #[arg(long, default_value_t = 5, value_parser = crate::cli::count::<usize>)]
    pub patience: usize,
    #[arg(long, default_value_t = 1, value_parser = crate::cli::seed, allow_negative_numbers = true)]
    pub seed: u64,
    #[arg(long, value_enum, default_value = "neighbours")]
    pub batching: Batching,
    /// Every how many ticks a training window starts (1 or more; 1: all windows, as the paper).
    #[arg(long, default_value_t = 1, value_parser = crate::cli::count::<usize>)]
    pub window_stride: usize,
    /// Every how many ticks a validation window starts (1 or more).
    #[arg(long, default_value_t = 5, value_parser = crate::cli::count::<usize>)]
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
pub struct TrainBenchArgs {
    #[arg(long, default_value = "paper")]
    pub preset: String,
    #[arg(long, value_enum, num_args = 1.., default_values = ["neighbours", "random"])]
    pub batching: Vec<Batching>,
    /// Batches per measurement, 1 or more (after one warm-up batch).
    #[arg(long, default_value_t = 3, value_parser = crate::cli::count::<usize>)]
    pub batches: usize,
    /// Windows per batch (1 or more).
    #[arg(long, default_value_t = 16, value_parser = crate::cli::count::<usize>)]
    pub batch: usize,
    /// libtorch threads (1 to 256).
    #[arg(long, default_value_t = 2, value_parser = crate::cli::threads)]
    pub threads: i32,
    #[arg(long)]
    pub json: bool,
    /// Measure the factored kernel alone (skip the slower forms it is
    /// compared with).
    #[arg(long)]
    pub kernel_only: bool,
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
        return crate::cli::recipe::run(&a);
    }
    let (Some(data), Some(split)) = (a.data.data.clone(), a.split) else { crate::cli::exit::bad_input!("train needs --data DIR and --split (or --recipe FILE)") };
    let d = DataArgs { data, with: a.data.with.clone() };
    crate::learn::keep_freed_memory();
    tch::set_num_threads(d.with.threads.max(1));
    HeadConfig::preset(&a.preset)?;
    // A folder with a run to resume is train's own; anything else in it
    // (another checkpoint, recordings) is not written over without --restart.
    // A second `train` into the same folder is refused with the first's pid.
    let _out = if a.out.join(train::RESUME_DIR).join("state.json").is_file() { crate::cli::claim_library(&a.out, "--out", "trained checkpoint")? } else { crate::cli::claim_out_unless(&a.out, a.restart, "--restart", "trained checkpoint")? };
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
        crate::cli::exit::bad_input!("--cache-step {cache_step}: the window's frames are {} ticks apart ({} fps of {} fps recordings); give a divisor of {}", window.step, window.fps, window.rec_fps, window.step);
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
            // The reference figure is for the paper preset; measure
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
