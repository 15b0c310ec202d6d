//! `cathnav encode`, `predict`, `inspect`, `init-policy`, `bench policy`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use tch::{Device, Kind, Tensor};

use crate::policy::checkpoint::{Policy, TOML_NAME, TickState};
use crate::policy::encoder::{Encoder, EncoderConfig, EncoderSource};
use crate::policy::engine::{EngineCore, Precision, choose_precision, kind_of};
use crate::policy::head::{self, HeadConfig};
use crate::rig::JoystickState;

#[derive(clap::Args, Debug)]
pub struct EncodeArgs {
    /// Encoder weights: a .safetensors file (official or Hugging Face names),
    /// a checkpoint directory, `synthetic:SEED` (ViT-S/14) or `synthetic-tiny:SEED`.
    #[arg(long, value_name = "WEIGHTS")]
    pub encoder: String,
    /// Output safetensors file; holds `tokens` [n, tokens, dim] (f32).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Write over --out if it exists.
    #[arg(long)]
    pub force: bool,
    #[arg(long, default_value = "auto", value_parser = parse_device)]
    pub device: Device,
    #[arg(required = true, value_name = "IMAGE")]
    pub images: Vec<PathBuf>,
}

#[derive(clap::Args, Debug)]
pub struct PredictArgs {
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// The window's frames, oldest first (at most the policy's window).
    #[arg(long, num_args = 1.., required = true, value_name = "PNG")]
    pub frames: Vec<PathBuf>,
    /// CSV with header `translation,rotation,knob` and one raw state per frame.
    #[arg(long, value_name = "CSV")]
    pub states: PathBuf,
    /// The goal image.
    #[arg(long, value_name = "PNG")]
    pub goal: PathBuf,
    #[arg(long, default_value = "auto", value_parser = parse_device)]
    pub device: Device,
}

#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// A checkpoint directory (holding policy.toml).
    pub path: PathBuf,
    #[arg(long)]
    pub json: bool,
}

#[derive(clap::Args, Debug)]
pub struct InitPolicyArgs {
    /// `paper` (ViT-S/14 encoder) or `small` (tiny encoder).
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Encoder: `synthetic:SEED`, `synthetic-tiny:SEED`, or a weights file
    /// (recorded by path, relative to the checkpoint).
    #[arg(long)]
    pub encoder: Option<String>,
    /// Seed of the head's initialisation.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true)]
    pub seed: i64,
    /// A new or empty folder.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Write over a folder that already holds files (a trained checkpoint's
    /// weights and statistics are replaced).
    #[arg(long)]
    pub force: bool,
}

#[derive(clap::Args, Debug)]
pub struct AveragePolicyArgs {
    /// The checkpoints (two or more, fine-tuned from one another: the same
    /// head options, encoder and statistics).
    #[arg(long, value_name = "DIR", num_args = 2.., required = true)]
    pub checkpoint: Vec<PathBuf>,
    /// Where the averaged checkpoint goes (a new or empty folder).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Write over a folder that already holds files.
    #[arg(long)]
    pub force: bool,
}

#[derive(clap::Args, Debug)]
pub struct PackPolicyArgs {
    /// The checkpoint to pack.
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// Where the packed checkpoint goes (a new or empty folder).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Write over a folder that already holds files.
    #[arg(long)]
    pub force: bool,
}

#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// Per-step latency of the policy: encoder, head (cached vs plain), engine, plain step.
    Policy(BenchPolicyArgs),
    /// The console: a full redraw's time and the bytes sent to the terminal per second.
    Console(super::console::BenchConsoleArgs),
}

#[derive(clap::Args, Debug)]
pub struct BenchPolicyArgs {
    #[arg(long, default_value = "paper")]
    pub preset: String,
    /// Steps per measurement, 1 or more (p50 and p99 over them).
    #[arg(long, default_value_t = 200, value_parser = super::count::<usize>)]
    pub steps: usize,
    /// Steps of the plain step, 1 or more (it re-encodes the whole window: slow).
    #[arg(long, default_value_t = 5, value_parser = super::count::<usize>)]
    pub plain_steps: usize,
    /// Precisions to measure.
    #[arg(long, value_enum, num_args = 1.., default_values = ["f32", "bf16"])]
    pub precision: Vec<Precision>,
    #[arg(long, default_value = "auto", value_parser = parse_device)]
    pub device: Device,
    /// libtorch threads, 1 to 256 (default: libtorch's choice, one per core).
    #[arg(long, value_parser = super::threads)]
    pub threads: Option<i32>,
    #[arg(long)]
    pub json: bool,
}

pub(super) fn parse_device(s: &str) -> Result<Device, String> {
    match s {
        "auto" => Ok(Device::cuda_if_available()),
        "cpu" => Ok(Device::Cpu),
        "cuda" if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
        "cuda" => Err("no CUDA device is available (use cpu)".into()),
        o => Err(format!("unknown device `{o}` (use auto, cpu or cuda)")),
    }
}

/// `synthetic:SEED`, `synthetic-tiny:SEED`, or a path.
fn encoder_source(spec: &str) -> anyhow::Result<EncoderSource> {
    for (prefix, config) in [("synthetic-tiny:", EncoderConfig::TINY), ("synthetic:", EncoderConfig::VITS14)] {
        if let Some(seed) = spec.strip_prefix(prefix) {
            let seed = seed.parse().with_context(|| format!("encoder `{spec}`: the seed must be a whole number, e.g. {prefix}1"))?;
            return Ok(EncoderSource::Synthetic { seed, config });
        }
    }
    // Absolute, since a checkpoint resolves relative paths against itself.
    let path = std::fs::canonicalize(spec).unwrap_or_else(|_| PathBuf::from(spec));
    let e = Encoder::load(&path, None, Device::Cpu)?;
    Ok(EncoderSource::File { path, config: Some(e.config) })
}

fn open_encoder(spec: &str, device: Device) -> anyhow::Result<Encoder> {
    let p = Path::new(spec);
    if p.is_dir() && p.join(TOML_NAME).is_file() {
        return Ok(Policy::load(p, device)?.encoder);
    }
    match encoder_source(spec)? {
        EncoderSource::File { path, .. } => Ok(Encoder::load(&path, None, device)?),
        s => Ok(Encoder::from_source(&s, Path::new("."), device)?),
    }
}

fn read_image(p: &Path) -> anyhow::Result<image::RgbImage> {
    // The image error's text once (its Display already holds its source).
    let img = image::open(p).map_err(|e| crate::policy::PolicyError::Image { file: p.to_path_buf(), reason: format!("cannot read it (PNG or JPEG expected): {e}") })?;
    Ok(img.to_rgb8())
}

pub fn encode(a: EncodeArgs) -> anyhow::Result<()> {
    let enc = open_encoder(&a.encoder, a.device)?;
    let _out = super::claim_out_file(&a.out, a.force, "tokens")?;
    let mut all = Vec::new();
    for chunk in a.images.chunks(8) {
        let imgs = chunk.iter().map(|p| read_image(p)).collect::<anyhow::Result<Vec<_>>>()?;
        all.push(enc.encode_images(&imgs)?.to_device(Device::Cpu));
    }
    let tokens = Tensor::cat(&all, 0);
    crate::atomic::write_with(&a.out, |tmp| Tensor::write_safetensors(&[("tokens", &tokens)], tmp)).with_context(|| format!("writing {}", a.out.display()))?;
    println!("wrote {} ({:?} float32 tokens)", a.out.display(), tokens.size());
    Ok(())
}

pub fn read_states(p: &Path) -> anyhow::Result<Vec<JoystickState>> {
    let text = crate::files::read_to_string(p).with_context(|| format!("states {}: cannot read it", p.display()))?;
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let header: Vec<String> = lines.next().map(|(_, l)| l.split(',').map(|s| s.trim().to_string()).collect()).unwrap_or_default();
    if header != ["translation", "rotation", "knob"] {
        super::exit::bad_input!("states {}: the first line must be `translation,rotation,knob`", p.display());
    }
    lines
        .map(|(i, l)| {
            let v: Vec<f32> = l
                .split(',')
                .map(|s| s.trim().parse::<f32>())
                .collect::<Result<_, _>>()
                .ok()
                .filter(|v: &Vec<f32>| v.len() == 3 && v.iter().all(|x| x.is_finite()))
                .with_context(|| format!("states {} line {}: expected three numbers, got `{l}`", p.display(), i + 1))?;
            Ok(JoystickState::new(v[0], v[1], v[2]))
        })
        .collect()
}

pub fn predict(a: PredictArgs) -> anyhow::Result<()> {
    let policy = Policy::load(&a.checkpoint, a.device)?;
    let states = read_states(&a.states)?;
    if states.len() != a.frames.len() {
        super::exit::bad_input!("{} frames but {} states in {}; give one state per frame", a.frames.len(), states.len(), a.states.display());
    }
    let n = policy.head.config.seq_len as usize;
    if a.frames.len() > n {
        super::exit::bad_input!("{} frames; this policy's window is {n} (give the last {n})", a.frames.len());
    }
    let imgs = a.frames.iter().map(|p| read_image(p)).collect::<anyhow::Result<Vec<_>>>()?;
    let tokens = policy.encoder.encode_images(&imgs)?;
    let goal = policy.encoder.encode_images(&[read_image(&a.goal)?])?.get(0);
    if policy.head.config.positions {
        super::exit::bad_input!("{}: this policy reads the rig's axis positions, which `policy predict` does not take; use `cathnav eval` or `cathnav trial`", a.checkpoint.display());
    }
    let states: Vec<TickState> = states.into_iter().map(TickState::from).collect();
    let s = policy.predict_tokens(&tokens, &states, &goal)?;
    println!("{}", serde_json::json!({"translation": s.translation, "rotation": s.rotation, "knob": s.knob}));
    Ok(())
}

pub fn inspect(a: InspectArgs) -> anyhow::Result<()> {
    if !a.path.join(TOML_NAME).is_file() {
        super::exit::bad_input!("{}: not a checkpoint (no {TOML_NAME} in it)", a.path.display());
    }
    let p = Policy::load(&a.path, Device::Cpu)?;
    let t = &p.toml;
    let (frozen, trainable) = (p.encoder.parameter_count(), p.head.parameter_count());
    if a.json {
        let v = serde_json::json!({
            "preset": t.head.preset, "head": p.head.config, "fps": t.fps, "encoder": t.encoder,
            "parameters": {"frozen": frozen, "trainable": trainable},
            "stats": t.stats, "training": t.training, "metrics": t.metrics,
            "goal_normalised": t.goal_stats.is_some(), "frames_normalised": p.head.p.frame_norm.is_some(),
            "position_stats": t.position_stats, "runtime": t.runtime,
            "recipe": recipe_of(&a.path).and_then(|r| r.ok()).and_then(|r| serde_json::to_value(&r).ok()),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let c = &p.head.config;
    println!("checkpoint {}", a.path.display());
    println!("preset {}  window {} frames at {} fps", t.head.preset, c.seq_len, t.fps);
    println!("head: dim {}, {} tokens/frame, cross-attention {} heads, temporal {} layers x {} heads, ffn {}, mlp {:?}", c.dim, c.tokens, c.heads, c.layers, c.temporal_heads, c.ffn, c.mlp);
    if c.goal_skip {
        println!("goal skip: the MLP also reads the goal embedding beside the gated fusion");
    }
    if c.goal_query {
        println!("goal query: every state query also reads the goal embedding (before the cross-attention)");
    }
    if c.goal_relative {
        println!("relative goal: the goal image's CLS tokens less the newest frame's");
    }
    if c.goal_patches {
        println!("goal patches: every frame token also reads the goal image's token at its patch");
    }
    if c.depth_waves > 0 {
        let periods = crate::policy::head::depth_wave_periods(c.depth_waves);
        println!("depth waves: the depth also as {} sines and cosines, periods {} down to {} of its standard deviation", c.depth_waves, periods.first().unwrap_or(&0.0), periods.last().unwrap_or(&0.0));
    }
    if c.goal_target {
        println!("goal target: the goal also names its target (P1..P9), a learned vector per target");
    }
    if c.horizon > 1 {
        println!("horizon: predicts the next {} commands per window (trained on all; the first is the proposal)", c.horizon);
    }
    match &t.encoder {
        EncoderSource::Synthetic { seed, config } => println!("encoder: synthetic, seed {seed}, dim {} depth {} ({} tokens)", config.dim, config.depth, config.tokens()),
        EncoderSource::File { path, .. } => println!("encoder: {} ({}, dim {} depth {})", path.display(), p.encoder.interpolation_name(), p.encoder.config.dim, p.encoder.config.depth),
        EncoderSource::Truth { seen_by: Some(p), version, config } => {
            println!("encoder: the ground truth's layout as the perception {} sees it (layout {version}, {} tokens of {}): lockstep trials on the simulated rig", p.display(), config.tokens(), config.dim)
        }
        EncoderSource::Truth { version, config, .. } => println!("encoder: the simulator's ground truth (layout {version}, {} tokens of {}): lockstep trials on the simulated rig only", config.tokens(), config.dim),
    }
    let r = &t.runtime;
    let plans = match r.plan_hz {
        Some(hz) => format!("plans {hz} a second ([runtime] plan_hz)"),
        None => "plans as often as its step allows in real time (measured at load), at the window's rate in lockstep".to_string(),
    };
    let precision = r.precision.unwrap_or(crate::policy::Precision::F32).name();
    println!("runtime: {plans}; {precision}{}", r.ensemble.map(|m| format!("; ensemble {m}")).unwrap_or_default());
    match recipe_of(&a.path) {
        Some(Ok(r)) => println!(
            "recipe: {} ({}): {} rounds; chosen on seeds {}; reported on seeds {}",
            if r.name.is_empty() { "unnamed" } else { &r.name },
            a.path.join(crate::learn::recipe::RECIPE_NAME).display(),
            r.rounds.len(),
            crate::learn::recipe::seed_list(&r.choose.as_ref().map(|c| c.seeds.clone()).unwrap_or_default()),
            crate::learn::recipe::seed_list(&r.reporting_seeds())
        ),
        Some(Err(e)) => println!("recipe: {e}"),
        None => {}
    }
    println!("parameters: frozen {frozen}, trainable {trainable}");
    println!("stats: mean {:?}  std {:?}", t.stats.mean, t.stats.std);
    match (&t.position_stats, c.positions) {
        (Some(ps), true) => println!("state input: commands and axis positions (needs telemetry); positions mean {:?}  std {:?} (mm, deg, deg)", ps.mean, ps.std),
        _ => println!("state input: commands (the paper's form)"),
    }
    let yes = |b: bool, how: &str| if b { how.to_string() } else { "raw (the paper's form)".to_string() };
    println!("goal embedding: {}", yes(t.goal_stats.is_some(), "z-scored ([goal_stats])"));
    println!("frame tokens: {}", yes(p.head.p.frame_norm.is_some(), "normalised (frame_stats.safetensors)"));
    if !t.training.is_empty() {
        println!("training: {}", t.training);
    }
    if t.metrics.is_empty() {
        println!("metrics: none");
    }
    for (k, v) in &t.metrics {
        println!("metric {k} = {v}");
    }
    Ok(())
}

/// The recipe that made a checkpoint (`train --recipe` copies it in), if it has one.
fn recipe_of(dir: &std::path::Path) -> Option<Result<crate::learn::recipe::Recipe, crate::learn::recipe::RecipeError>> {
    let p = dir.join(crate::learn::recipe::RECIPE_NAME);
    p.is_file().then(|| crate::learn::recipe::Recipe::load(&p))
}

pub fn init_policy(a: InitPolicyArgs) -> anyhow::Result<()> {
    let config = HeadConfig::preset(&a.preset)?;
    let _out = super::claim_out(&a.out, a.force, "untrained policy")?;
    let spec = a.encoder.unwrap_or_else(|| if a.preset == "paper" { "synthetic:1".into() } else { "synthetic-tiny:1".into() });
    tch::manual_seed(a.seed);
    let p = Policy::new(&a.preset, config, encoder_source(&spec)?, Device::Cpu)?;
    p.save(&a.out)?;
    println!("wrote an untrained {} policy to {}", a.preset, a.out.display());
    Ok(())
}

pub fn average_policy(a: AveragePolicyArgs) -> anyhow::Result<()> {
    let _out = super::claim_out(&a.out, a.force, "averaged policy")?;
    let p = Policy::average(&a.checkpoint, Device::Cpu)?;
    p.save(&a.out)?;
    println!("wrote the average of {} checkpoints to {}", a.checkpoint.len(), a.out.display());
    Ok(())
}

/// Writes a checkpoint with its head's weights in float16: half the file
/// (for the repository, or a copy over a slow link); they load back into
/// float32. Says how far the rounding moved the weights.
pub fn pack_policy(a: PackPolicyArgs) -> anyhow::Result<()> {
    let _out = super::claim_out(&a.out, a.force, "packed policy")?;
    let p = Policy::load(&a.checkpoint, Device::Cpu)?;
    p.save_as(&a.out, tch::Kind::Half)?;
    let packed = Policy::load(&a.out, Device::Cpu)?;
    let moved = p.head.max_weight_difference(&packed.head)?;
    println!("wrote {} with its head's weights in float16 (largest change of a weight {moved:.2e})", a.out.display());
    Ok(())
}

#[derive(serde::Serialize)]
struct Row {
    what: String,
    precision: String,
    steps: usize,
    p50_ms: f64,
    p99_ms: f64,
}

/// Several measurements taken in turn, step by step, so that a machine
/// whose speed drifts (a shared host) slows them all alike.
fn measure_alternately<const N: usize>(what: [&str; N], precision: Precision, steps: usize, mut f: impl FnMut(usize) -> anyhow::Result<()>) -> anyhow::Result<[Row; N]> {
    for i in 0..N {
        f(i)?; // warm up
    }
    let mut t: [Vec<f64>; N] = std::array::from_fn(|_| Vec::with_capacity(steps));
    for _ in 0..steps.max(1) {
        for (i, ti) in t.iter_mut().enumerate() {
            let s = Instant::now();
            f(i)?;
            ti.push(s.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(std::array::from_fn(|i| {
        let t = &mut t[i];
        let [p50_ms, p99_ms] = crate::stats::percentiles(t.clone(), [50.0, 99.0]);
        let r = Row { what: what[i].into(), precision: precision.name().into(), steps: t.len(), p50_ms, p99_ms };
        // Progress on stderr: a paper-size run takes minutes.
        eprintln!("  {} {}: p50 {:.2} ms, p99 {:.2} ms", r.what, r.precision, r.p50_ms, r.p99_ms);
        r
    }))
}

fn measure(what: &str, precision: Precision, steps: usize, mut f: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<Row> {
    let [r] = measure_alternately([what], precision, steps, |_| f())?;
    Ok(r)
}

pub fn bench(c: BenchCommand) -> anyhow::Result<()> {
    let BenchCommand::Policy(a) = c else { return super::console::bench_from(c) };
    if let Some(n) = a.threads {
        tch::set_num_threads(n.max(1));
    }
    let config = HeadConfig::preset(&a.preset)?;
    let enc_cfg = EncoderConfig::for_preset(&a.preset);
    tch::manual_seed(1);
    let policy = Policy::new(&a.preset, config.clone(), EncoderSource::Synthetic { seed: 1, config: enc_cfg }, Device::Cpu)?;
    let dev = a.device;
    eprintln!("bench policy: preset {}, device {dev:?}, {} libtorch threads, bf16 on this CPU: {}", a.preset, tch::get_num_threads(), crate::policy::engine::cpu_has_bf16());
    let cpu = crate::stats::cpu_description();
    eprintln!("cpu: {cpu}");
    let mut rows = Vec::new();
    let mut ratios = Vec::new();
    let mut frame = crate::rig::Frame::new(640, 480);
    for (i, b) in frame.rgb.iter_mut().enumerate() {
        *b = (i * 7 % 251) as u8;
    }
    let (n, p, d) = (config.seq_len, config.tokens, config.dim);
    for &want in &a.precision {
        let (prec, note) = choose_precision(want, dev);
        if let Some(note) = note {
            eprintln!("{want:?}: {note}");
            continue;
        }
        let kind = kind_of(prec);
        let _g = tch::no_grad_guard();
        let goal_tokens = Tensor::randn([p, d], (Kind::Float, dev));
        let goal = goal_tokens.get(0);
        let mut core = EngineCore::new(&policy, &goal_tokens, None, dev, prec)?;
        let enc = policy.encoder.to(dev, kind);
        let x = crate::policy::encoder::preprocess(&frame.to_image(), enc_cfg.image).unsqueeze(0);
        let sync = || {
            if let Device::Cuda(_) = dev {
                tch::Cuda::synchronize(0);
            }
        };
        let img = frame.to_image();
        rows.push(measure("preprocess a 640x480 frame (resize, crop, normalise)", prec, a.steps, || {
            let _ = crate::policy::encoder::preprocess(&img, enc_cfg.image);
            Ok(())
        })?);
        // What this machine's matrix products reach at the encoder's own
        // shapes (one frame: tokens x width against width x 4 width), and
        // so the fastest one frame could be encoded if nothing else cost.
        let (tok, wd) = (enc_cfg.tokens(), enc_cfg.dim);
        let (xa, wa) = (Tensor::randn([tok, wd], (kind, dev)), Tensor::randn([4 * wd, wd], (kind, dev)));
        let ba = Tensor::randn([4 * wd], (kind, dev));
        let gemm = measure("matrix product [tokens x width] x [width x 4 width]", prec, a.steps, || {
            let _ = xa.linear(&wa, Some(&ba));
            sync();
            Ok(())
        })?;
        let rate = 2.0 * (tok * wd * 4 * wd) as f64 / (gemm.p50_ms * 1e-3);
        let floor_ms = enc_cfg.flops() / rate * 1e3;
        eprintln!("  {prec:?}: {:.0} GFLOP/s at that shape; the encoder's {:.2} GFLOP take at least {floor_ms:.1} ms at that rate", rate / 1e9, enc_cfg.flops() / 1e9);
        rows.push(gemm);
        rows.push(Row { what: "encoder floor at that rate (its FLOPs / the product's rate)".into(), precision: prec.name().into(), steps: 0, p50_ms: floor_ms, p99_ms: floor_ms });
        // And at a large square product's rate (2048 cubed): the machine's
        // best, not only the encoder's shape.
        let big = 2048i64;
        let (ga, gb) = (Tensor::randn([big, big], (kind, dev)), Tensor::randn([big, big], (kind, dev)));
        let large = measure("matrix product 2048 x 2048 x 2048", prec, a.steps.clamp(3, 10), || {
            let _ = ga.matmul(&gb);
            sync();
            Ok(())
        })?;
        let large_rate = 2.0 * (big * big * big) as f64 / (large.p50_ms * 1e-3);
        let large_floor_ms = enc_cfg.flops() / large_rate * 1e3;
        eprintln!("  {prec:?}: {:.0} GFLOP/s at 2048 cubed; the encoder takes at least {large_floor_ms:.1} ms at that rate", large_rate / 1e9);
        rows.push(large);
        rows.push(Row { what: "encoder floor at the 2048-cubed rate".into(), precision: prec.name().into(), steps: 0, p50_ms: large_floor_ms, p99_ms: large_floor_ms });
        for _ in 0..n {
            core.push_frames(&[(&frame, TickState::new(JoystickState::new(0.5, 0.0, 0.1), Default::default()))])?;
        }
        // The encoder, the engine's cached head (on a CPU in f32, the
        // window kernel), the same head through libtorch in causal blocks
        // (CUDA's path) and in one block over the whole window, and the
        // engine's whole step, taken in turn.
        let block = crate::policy::engine::QUERY_BLOCK;
        let mut tick = 0u32;
        let names = ["encoder, one frame", "head, cached keys (engine)", "head, cached keys, libtorch causal blocks", "head, cached keys, libtorch one block", "engine step (encode new frame + cached head)"];
        let measured = measure_alternately(names, prec, a.steps, |i| {
            match i {
                0 => drop(enc.forward(&x)?),
                1 => drop(core.predict()?),
                2 => drop(core.predict_with_block(block)?),
                3 => drop(core.predict_with_block(n)?),
                _ => {
                    tick += 1;
                    core.push_frames(&[(&frame, TickState::new(JoystickState::new(0.5, 0.0, (tick % 10) as f32 / 10.0), Default::default()))])?;
                    core.predict()?;
                }
            }
            sync();
            Ok(())
        })?;
        let [encoder, engine_head, blocks, whole, step] = measured;
        ratios.push(format!(
            "{prec:?}: the encoder takes {:.2}x its floor at the encoder's own product shape ({floor_ms:.1} ms) and {:.2}x its floor at the 2048-cubed rate ({large_floor_ms:.1} ms); the cached head is {:.2} of the encoder's time",
            encoder.p50_ms / floor_ms,
            encoder.p50_ms / large_floor_ms,
            engine_head.p50_ms / encoder.p50_ms
        ));
        rows.extend([encoder, engine_head, blocks, whole]);
        let params = policy.head.params_as(kind)?.map(&|t| t.to_device(dev));
        let tokens = Tensor::randn([1, n, p, d], (Kind::Float, dev));
        let states = Tensor::randn([1, n, 3], (Kind::Float, dev));
        rows.push(measure("head, plain form", prec, a.steps, || {
            let h = head::fused(&params, &config, &tokens, &states, Some(&goal.unsqueeze(0)), false)?;
            let _ = head::after_fusion(&params, &h, &goal.unsqueeze(0), false);
            sync();
            Ok(())
        })?);
        rows.push(step);
        // Memory the step touches for the first time: a step that reuses
        // its buffers faults in no new pages once warm.
        let (before, k) = (crate::stats::minor_page_faults(), 20);
        for i in 0..k {
            core.push_frames(&[(&frame, TickState::new(JoystickState::new(0.5, 0.0, (i % 10) as f32 / 10.0), Default::default()))])?;
            core.predict()?;
        }
        let per_step = (crate::stats::minor_page_faults() - before) as f64 / k as f64;
        eprintln!("  {prec:?}: {per_step:.0} page faults per engine step (new memory touched), over {k} steps");
        rows.push(Row { what: "page faults per engine step (new memory touched)".into(), precision: prec.name().into(), steps: k, p50_ms: per_step, p99_ms: per_step });
        let window = x.repeat([n, 1, 1, 1]);
        rows.push(measure("plain step (encode whole window + plain head)", prec, a.plain_steps, || {
            let mut ts = Vec::new();
            for c in window.split(10, 0) {
                ts.push(enc.forward(&c)?);
            }
            let t = Tensor::cat(&ts, 0).unsqueeze(0);
            let h = head::fused(&params, &config, &t, &states, Some(&goal.unsqueeze(0)), false)?;
            let _ = head::after_fusion(&params, &h, &goal.unsqueeze(0), false);
            sync();
            Ok(())
        })?);
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "cpu": cpu, "device": format!("{dev:?}"), "threads": tch::get_num_threads(), "rows": rows, "ratios": ratios }))?);
    } else {
        println!("cpu: {cpu}");
        println!("{:<54} {:>6} {:>6} {:>10} {:>10}", "measurement", "prec", "steps", "p50 ms", "p99 ms");
        for r in &rows {
            println!("{:<54} {:>6} {:>6} {:>10.2} {:>10.2}", r.what, r.precision, r.steps, r.p50_ms, r.p99_ms);
        }
        for r in &ratios {
            println!("{r}");
        }
    }
    Ok(())
}
