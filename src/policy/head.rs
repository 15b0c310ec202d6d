//! The DINO-CVA head (DESIGN.md section 5). Its variables live in a tch
//! `VarStore` under the names of the equivalent PyTorch module's
//! `state_dict()` (see scripts/reference/dino_cva_reference.py), so weights
//! move between the two unchanged.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn};

use super::error::{PolicyError, Result, bounded};

/// PyTorch's LayerNorm default, used by every LayerNorm of the head.
pub const HEAD_LN_EPS: f64 = 1e-5;

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadConfig {
    /// Token width (the encoder's; 384 for ViT-S).
    pub dim: i64,
    /// Window length N (frames and states).
    pub seq_len: i64,
    /// Tokens per frame P (257 for ViT-S/14 at 224).
    pub tokens: i64,
    /// Cross-attention heads.
    pub heads: i64,
    /// Temporal encoder layers and heads, and its feed-forward width.
    pub layers: i64,
    pub temporal_heads: i64,
    pub ffn: i64,
    /// Hidden widths of the action MLP (3 outputs follow).
    pub mlp: Vec<i64>,
    /// The state input also carries the rig's axis positions (telemetry:
    /// depth, rotation and knob angle), z-scored, through their own
    /// projection `axis_proj` added to `state_proj`'s. Beyond the paper,
    /// whose state is the command alone; absent in older checkpoints.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub positions: bool,
    /// Commands predicted per window: the next one (the proposal) and the
    /// K - 1 after it, trained as targets too (beyond the paper, whose
    /// head predicts the next alone: 1).
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub horizon: i64,
    /// The MLP also reads the goal embedding itself, beside the gated
    /// fusion's output (its first layer is twice as wide). Beyond the paper:
    /// the gate blends goal and temporal features into the same numbers,
    /// so the goal reaches the MLP only where the gate gives up history.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub goal_skip: bool,
    /// The goal embedding also enters every state query, through its own
    /// projection `goal_proj` added before `ln_s`, so the cross-attention
    /// and the temporal encoder read the frames knowing where to go.
    /// Beyond the paper, whose goal enters only at the gated fusion after
    /// them (so the temporal features are goal-blind); `goal_proj` starts
    /// at zero, so a head fine-tuned from one without it starts as it.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub goal_query: bool,
    /// The goal the head reads is the goal image's CLS tokens less the
    /// window's newest frame's (`relative_goal`), not the goal's alone.
    /// Beyond the paper: in a new anatomy the phantom moves every token of
    /// the goal image, far more than the catheter's tip does, and what is
    /// left of the difference is where the tip still has to go.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub goal_relative: bool,
    /// Every frame token also reads the goal image's token at the same
    /// patch, through its own projection `goal_patch_proj` added before
    /// `ln_f` (so into the keys and values). Beyond the paper, whose goal is
    /// the CLS token alone: in a new anatomy the CLS names the phantom more
    /// than the target, but the goal and the frame are the same phantom
    /// through the same camera, so their patches line up and the goal's
    /// catheter lies, patch by patch, along the route still to take.
    /// `goal_patch_proj` starts at zero, so a fine-tune starts as its init.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub goal_patches: bool,
    /// The goal also names its target (P1..P9): a learned vector per
    /// target, `goal_target.weight` [9, d], added to the goal embedding
    /// (in its z-units), so wherever the goal goes (the gate, the queries)
    /// the target's name goes too. Beyond the paper, whose goal is the image
    /// alone: in a new anatomy the image's CLS names the phantom more than
    /// the target, while every anatomy keeps the nine targets at the same
    /// anatomical sites, so the name says which branch to take at every
    /// bifurcation and the frames only where it is. Starts at zero.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub goal_target: bool,
    /// With `positions`: the z-scored depth also enters every state query
    /// as `depth_waves` sines and cosines (periods 2, 1, 1/2, .. of the
    /// depth's standard deviation), through `depth_wave_proj` added to
    /// `axis_proj`'s. Beyond the paper: where a side branch begins is a
    /// sharp function of the depth (the expert starts the turn within a
    /// millimetre or two of the same depth every time), which a linear
    /// projection of one number gives the network only slowly; Fourier
    /// features give it at once. Starts at zero, so a fine-tune starts as
    /// its --init. 0: none (older checkpoints).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub depth_waves: i64,
}

fn is_zero(v: &i64) -> bool {
    *v == 0
}

/// The periods of a `depth_waves` head's features, in the z-scored depth:
/// 2, 1, 1/2, ... (the paper preset's depth spreads 83 mm a unit: 165 mm
/// down to 1.3 mm for 8 waves).
pub fn depth_wave_periods(waves: i64) -> Vec<f64> {
    (0..waves.max(0)).map(|k| 2f64.powi(1 - k as i32)).collect()
}

fn one() -> i64 {
    1
}
fn is_one(v: &i64) -> bool {
    *v == 1
}

impl HeadConfig {
    /// The paper's configuration: 6,814,339 trainable parameters.
    pub fn paper() -> Self {
        HeadConfig {
            dim: 384,
            seq_len: 50,
            tokens: 257,
            heads: 8,
            layers: 4,
            temporal_heads: 8,
            ffn: 1024,
            mlp: vec![512, 256, 128],
            positions: false,
            horizon: 1,
            goal_skip: false,
            goal_query: false,
            goal_relative: false,
            goal_patches: false,
            goal_target: false,
            depth_waves: 0,
        }
    }
    /// For CPU tests and quick trials; pairs with `EncoderConfig::TINY`.
    pub fn small() -> Self {
        HeadConfig {
            dim: 32,
            seq_len: 8,
            tokens: 17,
            heads: 4,
            layers: 2,
            temporal_heads: 4,
            ffn: 64,
            mlp: vec![64, 32, 16],
            positions: false,
            horizon: 1,
            goal_skip: false,
            goal_query: false,
            goal_relative: false,
            goal_patches: false,
            goal_target: false,
            depth_waves: 0,
        }
    }
    /// The demo policy's (pairs with `EncoderConfig::DEMO`): the paper's
    /// window of 50, narrower and shallower so a CPU steps it at 30 Hz.
    pub fn demo() -> Self {
        HeadConfig {
            dim: 64,
            seq_len: 50,
            tokens: 65,
            heads: 4,
            layers: 2,
            temporal_heads: 4,
            ffn: 128,
            mlp: vec![128, 64, 32],
            positions: false,
            horizon: 1,
            goal_skip: false,
            goal_query: false,
            goal_relative: false,
            goal_patches: false,
            goal_target: false,
            depth_waves: 0,
        }
    }
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(Self::paper()),
            "small" => Ok(Self::small()),
            "demo" => Ok(Self::demo()),
            other => Err(PolicyError::UnknownPreset(other.to_string())),
        }
    }

    /// Numbers per tick in the state input: the command, and the axis
    /// positions where the head reads them.
    pub fn state_width(&self) -> i64 {
        if self.positions { 6 } else { 3 }
    }

    /// The head reads the depth as waves (`depth_waves`, which needs the positions).
    pub fn reads_depth_waves(&self) -> bool {
        self.positions && self.depth_waves > 0
    }

    /// The first thing wrong with these dimensions, checked before anything
    /// is allocated: each within the sizes a checkpoint of this project can
    /// have (the paper's head is dim 384, window 50, 257 tokens, 8 heads, 4
    /// layers, FFN 1024; a DINOv2 ViT-L/14 at 518 gives 1,370 tokens of
    /// 1,024), so a mistyped or corrupted number is an error, not a
    /// many-gigabyte allocation that aborts the process.
    pub fn check(&self) -> Result<()> {
        bounded("[head] dim", self.dim, 1, 1024)?;
        bounded("[head] seq_len", self.seq_len, 1, 256)?;
        bounded("[head] tokens", self.tokens, 1, 1370)?;
        bounded("[head] heads", self.heads, 1, 64)?;
        bounded("[head] layers", self.layers, 0, 16)?;
        bounded("[head] temporal_heads", self.temporal_heads, 1, 64)?;
        bounded("[head] ffn", self.ffn, 1, 8192)?;
        bounded("[head] horizon", self.horizon, 1, 60)?;
        bounded("[head] depth_waves", self.depth_waves, 0, 12)?;
        if self.depth_waves > 0 && !self.positions {
            return Err(PolicyError::Input(format!("[head] depth_waves = {} needs positions = true (the waves are of the depth the head reads)", self.depth_waves)));
        }
        if self.mlp.len() > 8 {
            return Err(PolicyError::Input(format!("[head] mlp has {} hidden layers; at most 8", self.mlp.len())));
        }
        for &m in &self.mlp {
            bounded("[head] mlp's width", m, 1, 4096)?;
        }
        for (key, h) in [("heads", self.heads), ("temporal_heads", self.temporal_heads)] {
            if self.dim % h != 0 {
                return Err(PolicyError::Input(format!("[head] dim = {} does not divide by {key} = {h}; give a head count that divides dim", self.dim)));
            }
        }
        Ok(())
    }

    /// Every tensor with its shape, in `state_dict()` order.
    pub fn expected(&self) -> Vec<(String, Vec<i64>)> {
        let d = self.dim;
        let mut v: Vec<(String, Vec<i64>)> = Vec::new();
        let mut add = |n: &str, s: Vec<i64>| v.push((n.to_string(), s));
        add("pos_f", vec![self.seq_len, d]);
        add("pos_s", vec![self.seq_len, d]);
        add("state_proj.weight", vec![d, 3]);
        add("state_proj.bias", vec![d]);
        if self.positions {
            add("axis_proj.weight", vec![d, 3]);
            add("axis_proj.bias", vec![d]);
        }
        if self.reads_depth_waves() {
            add("depth_wave_proj.weight", vec![d, 2 * self.depth_waves]);
            add("depth_wave_proj.bias", vec![d]);
        }
        if self.goal_query {
            add("goal_proj.weight", vec![d, d]);
            add("goal_proj.bias", vec![d]);
        }
        if self.goal_patches {
            add("goal_patch_proj.weight", vec![d, d]);
            add("goal_patch_proj.bias", vec![d]);
        }
        if self.goal_target {
            add("goal_target.weight", vec![crate::rig::Target::COUNT as i64, d]);
        }
        for ln in ["ln_f", "ln_s"] {
            add(&format!("{ln}.weight"), vec![d]);
            add(&format!("{ln}.bias"), vec![d]);
        }
        let mha = |p: &str, add: &mut dyn FnMut(&str, Vec<i64>)| {
            add(&format!("{p}.in_proj_weight"), vec![3 * d, d]);
            add(&format!("{p}.in_proj_bias"), vec![3 * d]);
            add(&format!("{p}.out_proj.weight"), vec![d, d]);
            add(&format!("{p}.out_proj.bias"), vec![d]);
        };
        mha("xattn", &mut add);
        add("ln_x.weight", vec![d]);
        add("ln_x.bias", vec![d]);
        for i in 0..self.layers {
            let p = format!("temporal.layers.{i}");
            mha(&format!("{p}.self_attn"), &mut add);
            add(&format!("{p}.linear1.weight"), vec![self.ffn, d]);
            add(&format!("{p}.linear1.bias"), vec![self.ffn]);
            add(&format!("{p}.linear2.weight"), vec![d, self.ffn]);
            add(&format!("{p}.linear2.bias"), vec![d]);
            for n in ["norm1", "norm2"] {
                add(&format!("{p}.{n}.weight"), vec![d]);
                add(&format!("{p}.{n}.bias"), vec![d]);
            }
        }
        add("ln_h.weight", vec![d]);
        add("ln_h.bias", vec![d]);
        add("gate.weight", vec![d, 2 * d]);
        add("gate.bias", vec![d]);
        let mut widths = vec![if self.goal_skip { 2 * d } else { d }];
        widths.extend(&self.mlp);
        widths.push(3 * self.horizon);
        for (k, w) in widths.windows(2).enumerate() {
            add(&format!("head.{}.weight", 2 * k), vec![w[1], w[0]]);
            add(&format!("head.{}.bias", 2 * k), vec![w[1]]);
        }
        v
    }

    pub fn parameter_count(&self) -> i64 {
        self.expected().iter().map(|(_, s)| s.iter().product::<i64>()).sum()
    }
}

/// One `nn.MultiheadAttention`'s tensors.
pub struct Mha {
    pub in_w: Tensor,
    pub in_b: Tensor,
    pub out_w: Tensor,
    pub out_b: Tensor,
    pub heads: i64,
}

impl Mha {
    /// q [B,Lq,d], k and v [B,Lk,d]; `allowed` [Lq,Lk] true where a query may look.
    pub fn forward(&self, q: &Tensor, k: &Tensor, v: &Tensor, allowed: Option<&Tensor>, dropout: f64) -> Tensor {
        let d = self.in_w.size()[1];
        let w = self.in_w.chunk(3, 0);
        let b = self.in_b.chunk(3, 0);
        let q = q.linear(&w[0], Some(&b[0]));
        let k = k.linear(&w[1], Some(&b[1]));
        let v = v.linear(&w[2], Some(&b[2]));
        self.attend(&q, &k, &v, allowed, dropout, d)
    }

    /// Attention on already projected q, k, v, then the output projection.
    pub fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor, allowed: Option<&Tensor>, dropout: f64, d: i64) -> Tensor {
        let split = |t: &Tensor| {
            let s = t.size();
            t.reshape([s[0], s[1], self.heads, d / self.heads]).transpose(1, 2)
        };
        let (bq, lq) = (q.size()[0], q.size()[1]);
        let a = Tensor::scaled_dot_product_attention(&split(q), &split(k), &split(v), allowed, dropout, false, None, false);
        a.transpose(1, 2).reshape([bq, lq, d]).linear(&self.out_w, Some(&self.out_b))
    }
}

pub struct TemporalLayer {
    pub attn: Mha,
    pub linear1: (Tensor, Tensor),
    pub linear2: (Tensor, Tensor),
    pub norm1: (Tensor, Tensor),
    pub norm2: (Tensor, Tensor),
}

/// The head's tensors, shared with its VarStore (so training updates show).
pub struct HeadParams {
    pub pos_f: Tensor,
    pub pos_s: Tensor,
    pub state_proj: (Tensor, Tensor),
    /// The axis positions' projection (`HeadConfig::positions`).
    pub axis_proj: Option<(Tensor, Tensor)>,
    /// The depth's Fourier features (`HeadConfig::depth_waves`).
    pub depth_waves: Option<DepthWaves>,
    /// The goal embedding's projection into the queries (`HeadConfig::goal_query`).
    pub goal_proj: Option<(Tensor, Tensor)>,
    /// The goal's patch tokens' projection into the frame tokens (`HeadConfig::goal_patches`).
    pub goal_patch_proj: Option<(Tensor, Tensor)>,
    /// Each target's vector [9, d] added to the goal embedding (`HeadConfig::goal_target`).
    pub goal_target: Option<Tensor>,
    pub ln_f: (Tensor, Tensor),
    pub ln_s: (Tensor, Tensor),
    pub xattn: Mha,
    pub ln_x: (Tensor, Tensor),
    pub temporal: Vec<TemporalLayer>,
    pub ln_h: (Tensor, Tensor),
    pub gate: (Tensor, Tensor),
    pub mlp: Vec<(Tensor, Tensor)>,
    /// The goal embedding's z-scoring: per-feature mean and 1/std of the
    /// training goals' CLS tokens (policy.toml `[goal_stats]`; none in older
    /// checkpoints). Not trained: a fixed input normalisation, as for states.
    pub goal_norm: Option<(Tensor, Tensor)>,
    /// The frame tokens' normalisation: per token position and feature, the
    /// mean and 1/std of the training frames' tokens [P, d]
    /// (`frame_stats.safetensors`; none in older checkpoints).
    pub frame_norm: Option<(Tensor, Tensor)>,
}

/// Per token position and feature statistics of frame tokens [P, d].
#[derive(Debug)]
pub struct FrameStats {
    pub mean: Tensor,
    pub std: Tensor,
}

impl FrameStats {
    /// From frames' tokens, given in chunks of [F, P, d]. A std is floored at
    /// a quarter of the mean std, so a patch the catheter never crosses (its
    /// tokens move only with the camera's noise) is not blown up to unit size.
    pub fn of(chunks: impl Iterator<Item = Tensor>) -> Option<FrameStats> {
        let (mut sum, mut sq, mut n): (Option<Tensor>, Option<Tensor>, i64) = (None, None, 0);
        for c in chunks {
            let c = c.to_kind(Kind::Double).to_device(tch::Device::Cpu);
            n += c.size()[0];
            let (s1, s2) = (c.sum_dim_intlist(0, false, Kind::Double), c.square().sum_dim_intlist(0, false, Kind::Double));
            sum = Some(match sum {
                Some(a) => a + s1,
                None => s1,
            });
            sq = Some(match sq {
                Some(a) => a + s2,
                None => s2,
            });
        }
        let (sum, sq) = (sum?, sq?);
        if n < 2 {
            return None;
        }
        let mean = sum / n as f64;
        let var = (sq / n as f64 - mean.square()).clamp_min(0.0);
        let std = var.sqrt();
        let floor = std.mean(Kind::Double).double_value(&[]) * 0.25;
        let std = std.clamp_min(floor.max(1e-6));
        Some(FrameStats { mean: mean.to_kind(Kind::Float), std: std.to_kind(Kind::Float) })
    }
}

/// Frame tokens [.., P, d] as the head sees them: normalised per token
/// position and feature where the checkpoint has the statistics. The camera
/// is fixed, so most of every token is the phantom, the same in every frame;
/// the catheter is a small change on top, which the normalisation brings to
/// unit scale (a linear probe finds the tip's depth in the normalised tokens
/// of the demo encoder with R² 0.998).
pub fn frame_tokens(p: &HeadParams, frames: &Tensor) -> Tensor {
    match &p.frame_norm {
        Some((mean, inv)) => (frames.to_kind(mean.kind()) - mean) * inv,
        None => frames.shallow_clone(),
    }
}

pub fn ln(x: &Tensor, p: &(Tensor, Tensor)) -> Tensor {
    let d = p.0.size()[0];
    x.layer_norm([d], Some(&p.0), Some(&p.1), HEAD_LN_EPS, false)
}

/// Per-feature statistics of the training goals' CLS tokens.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GoalStats {
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
}

impl GoalStats {
    /// From goal CLS tokens [G, d].
    pub fn of(goals: &Tensor) -> GoalStats {
        let g = goals.to_kind(Kind::Float).to_device(tch::Device::Cpu);
        let mean = g.mean_dim(0, false, Kind::Float);
        let std = if g.size()[0] > 1 { g.std_dim(0, false, false) } else { mean.ones_like() };
        // A feature the training goals do not move at all (equal in every
        // goal image, as 8-bit preprocessing can make a dead feature) would
        // divide by zero: floored at a hundredth of the mean spread.
        let floor = (std.mean(Kind::Double).double_value(&[]) * 0.01).max(1e-6);
        let std = std.clamp_min(floor);
        GoalStats { mean: Vec::<f32>::try_from(&mean).unwrap_or_default(), std: Vec::<f32>::try_from(&std).unwrap_or_default() }
    }

    /// As `of`, but every feature divided by one spread, the root mean
    /// square of the per-feature ones. With a handful of training goals a
    /// feature's own spread is a guess, and a feature the training goals
    /// hardly move would blow up an unseen goal's differences.
    pub fn pooled(goals: &Tensor) -> GoalStats {
        let mut s = GoalStats::of(goals);
        let n = s.std.len().max(1) as f64;
        let rms = (s.std.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>() / n).sqrt() as f32;
        let rms = if rms.is_finite() && rms > 0.0 { rms } else { 1.0 };
        s.std.iter_mut().for_each(|v| *v = rms);
        s
    }
}

pub struct Head {
    pub config: HeadConfig,
    pub vs: nn::VarStore,
    pub p: HeadParams,
}

/// `allowed[t, j]`: query t may see key j, whose frame is j / per_frame.
pub fn causal_frames_mask(n: i64, per_frame: i64, device: Device) -> Tensor {
    let key_frame = Tensor::arange(n * per_frame, (Kind::Int64, device)).divide_scalar_mode(per_frame, "floor");
    let t = Tensor::arange(n, (Kind::Int64, device));
    key_frame.unsqueeze(0).le_tensor(&t.unsqueeze(1))
}

impl Head {
    /// A freshly initialised head (PyTorch's default initialisation; libtorch's
    /// RNG: seed it with `tch::manual_seed` for repeatable training).
    pub fn new(config: HeadConfig, device: Device) -> Result<Head> {
        config.check()?;
        let vs = nn::VarStore::new(device);
        {
            let root = vs.root();
            for (name, shape) in config.expected() {
                let (path, leaf) = name.rsplit_once('.').map(|(a, b)| (Some(a), b)).unwrap_or((None, name.as_str()));
                let mut p = root.clone();
                for seg in path.into_iter().flat_map(|s| s.split('.')) {
                    p = p / seg;
                }
                let fan_in = *shape.last().unwrap_or(&1) as f64;
                let init = if starts_at_zero(&name) {
                    nn::Init::Const(0.0)
                } else if name.contains("ln_") || name.contains("norm") {
                    if leaf == "weight" { nn::Init::Const(1.0) } else { nn::Init::Const(0.0) }
                } else if leaf == "in_proj_weight" {
                    let a = (6.0 / (shape[0] + shape[1]) as f64).sqrt(); // xavier_uniform
                    nn::Init::Uniform { lo: -a, up: a }
                } else if leaf == "in_proj_bias" || name.ends_with("out_proj.bias") {
                    nn::Init::Const(0.0)
                } else if leaf == "pos_f" || leaf == "pos_s" {
                    nn::Init::Randn { mean: 0.0, stdev: 0.02 }
                } else {
                    // nn.Linear: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias
                    let fan = if leaf == "bias" { config_fan_in(&config, &name) } else { fan_in };
                    let a = 1.0 / fan.sqrt();
                    nn::Init::Uniform { lo: -a, up: a }
                };
                let _ = p.var(leaf, &shape, init);
            }
        }
        let p = params(&vs, &config, device)?;
        Ok(Head { config, vs, p })
    }

    /// Loads `policy.safetensors`: every tensor present, of the configured
    /// shape, and nothing else (as PyTorch's strict load). float32, or
    /// float16 / bfloat16 (a packed checkpoint, `cathnav pack-policy`),
    /// which load into float32: the head always computes in float32.
    pub fn load(path: &Path, config: HeadConfig, device: Device) -> Result<Head> {
        let mut head = Head::new(config, device)?;
        let raw = Tensor::read_safetensors(path).map_err(|e| PolicyError::Read { file: path.to_path_buf(), reason: e.to_string() })?;
        let mut file: BTreeMap<String, Tensor> = raw.into_iter().collect();
        let _g = tch::no_grad_guard();
        for (name, shape) in head.config.expected() {
            let Some(t) = file.remove(&name) else { return Err(PolicyError::Missing { file: path.to_path_buf(), name }) };
            let t = super::checkpoint::float32_or(path, &name, t)?;
            if t.size() != shape {
                return Err(PolicyError::Shape { file: path.to_path_buf(), name, found: t.size(), expected: shape });
            }
            super::checkpoint::finite_or(path, &name, &t)?;
            let vars = head.vs.variables();
            if let Some(mut v) = vars.get(&name).map(|v| v.shallow_clone()) {
                v.f_copy_(&t)?;
            }
        }
        if let Some(name) = file.keys().next() {
            return Err(PolicyError::Unexpected { file: path.to_path_buf(), name: name.clone() });
        }
        head.p = params(&head.vs, &head.config, device)?;
        Ok(head)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        self.save_as(path, Kind::Float)
    }

    /// Writes the weights in `kind` (float16 halves the file; they load
    /// back into float32).
    pub fn save_as(&self, path: &Path, kind: Kind) -> Result<()> {
        let vars = self.vs.variables();
        let v: Vec<(String, Tensor)> = self.config.expected().into_iter().filter_map(|(n, _)| vars.get(&n).map(|t| (n, t.to_device(Device::Cpu).to_kind(kind)))).collect();
        crate::atomic::write_with(path, |tmp| Tensor::write_safetensors(&v, tmp)).map_err(|e| PolicyError::Write { file: path.to_path_buf(), reason: e.to_string() })
    }

    /// Sets every weight to its mean over this head and `others` (heads of
    /// the same configuration), computed in double precision.
    pub fn average_with(&mut self, others: &[&Head]) -> Result<()> {
        let mine = self.vs.variables();
        let theirs: Vec<_> = others.iter().map(|h| h.vs.variables()).collect();
        let count = (1 + others.len()) as f64;
        let _g = tch::no_grad_guard();
        for (name, v) in &mine {
            let mut sum = v.to_kind(Kind::Double);
            for t in &theirs {
                let Some(o) = t.get(name).filter(|o| o.size() == v.size()) else { return Err(PolicyError::Input(format!("head variable {name}: missing or of another shape in a head to average"))) };
                sum += o.to_device(v.device()).to_kind(Kind::Double);
            }
            let mut v = v.shallow_clone();
            v.f_copy_(&(sum / count).to_kind(v.kind()))?;
        }
        Ok(())
    }

    /// The largest absolute difference between a weight of this head and
    /// the same weight of `other` (a head of the same configuration).
    pub fn max_weight_difference(&self, other: &Head) -> Result<f64> {
        let theirs = other.vs.variables();
        let mut most = 0f64;
        for (name, v) in self.vs.variables() {
            let Some(o) = theirs.get(&name).filter(|o| o.size() == v.size()) else { return Err(PolicyError::Input(format!("head variable {name}: missing or of another shape in the other head"))) };
            most = most.max((&v - o.to_device(v.device())).abs().max().double_value(&[]));
        }
        Ok(most)
    }

    pub fn parameter_count(&self) -> i64 {
        self.vs.trainable_variables().iter().map(|t| t.numel() as i64).sum()
    }

    /// Sets the goal embedding's z-scoring from per-feature mean and std
    /// (a std below 1e-6 counts as 1, as for states).
    pub fn set_goal_norm(&mut self, stats: Option<&GoalStats>) -> Result<()> {
        self.p.goal_norm = match stats {
            None => None,
            Some(s) => {
                let d = self.config.dim as usize;
                if s.mean.len() != d || s.std.len() != d {
                    return Err(PolicyError::Input(format!("[goal_stats] has {} means and {} stds; the head is {d} wide", s.mean.len(), s.std.len())));
                }
                let inv: Vec<f32> = s.std.iter().map(|&v| if v > 1e-6 { 1.0 / v } else { 1.0 }).collect();
                let dev = self.vs.device();
                Some((Tensor::from_slice(&s.mean).to_device(dev), Tensor::from_slice(&inv).to_device(dev)))
            }
        };
        Ok(())
    }

    /// Sets the frame tokens' normalisation (mean and std [P, d]).
    pub fn set_frame_norm(&mut self, stats: Option<&FrameStats>) -> Result<()> {
        self.p.frame_norm = match stats {
            None => None,
            Some(s) => {
                let want = vec![self.config.tokens, self.config.dim];
                if s.mean.size() != want || s.std.size() != want {
                    return Err(PolicyError::Input(format!("frame statistics of shape {:?} and {:?}; the head takes {want:?}", s.mean.size(), s.std.size())));
                }
                let dev = self.vs.device();
                Some((s.mean.to_kind(Kind::Float).to_device(dev), s.std.to_kind(Kind::Float).clamp_min(1e-6).reciprocal().to_device(dev)))
            }
        };
        Ok(())
    }

    /// The frame statistics, as set (std, not its inverse).
    pub fn frame_stats(&self) -> Option<FrameStats> {
        self.p.frame_norm.as_ref().map(|(m, inv)| FrameStats { mean: m.to_device(Device::Cpu), std: inv.reciprocal().to_device(Device::Cpu) })
    }

    /// A copy of the parameters in `kind` (for bf16 inference).
    pub fn params_as(&self, kind: Kind) -> Result<HeadParams> {
        let mut p = params(&self.vs, &self.config, self.vs.device())?;
        p.goal_norm = self.p.goal_norm.as_ref().map(|(m, i)| (m.shallow_clone(), i.shallow_clone()));
        p.frame_norm = self.p.frame_norm.as_ref().map(|(m, i)| (m.shallow_clone(), i.shallow_clone()));
        Ok(p.map(&|t| t.to_kind(kind)))
    }

    /// Cross-attention then `ln_x`: frames [B,N,P,d], z-scored states [B,N,3]
    /// (and the goal, for a `goal_query` head) -> [B,N,d].
    pub fn fused(&self, frames: &Tensor, states: &Tensor, goal: Option<&Tensor>, train: bool) -> Result<Tensor> {
        fused(&self.p, &self.config, frames, states, goal, train)
    }

    /// The prediction of the next raw state [B,3] from raw frame tokens
    /// [B,N,P,d] and the goal image's tokens [B,P,d], or its CLS tokens
    /// alone [B,d] (enough for every head but a `goal_patches` one).
    pub fn forward(&self, frames: &Tensor, states: &Tensor, goal: &Tensor, train: bool) -> Result<Tensor> {
        self.forward_for(frames, states, goal, None, train)
    }

    /// `forward` for goals of named targets (`targets` [B], int64
    /// `Target::index`), which a `goal_target` head reads beside the image.
    pub fn forward_for(&self, frames: &Tensor, states: &Tensor, goal: &Tensor, targets: Option<&Tensor>, train: bool) -> Result<Tensor> {
        let patches = match (self.config.goal_patches, goal.dim()) {
            (true, 3) => goal_patch_term(&self.p, goal).map(|t| t.unsqueeze(1)),
            (true, _) => return Err(PolicyError::Input(format!("a goal-patches head reads the goal image's every token [B, {}, {}]; given {:?}", self.config.tokens, self.config.dim, goal.size()))),
            (false, _) => None,
        };
        let goal = if goal.dim() == 3 { goal.select(1, 0) } else { goal.shallow_clone() };
        let goal = match targets {
            Some(t) => with_target(&self.p, &goal, t),
            None => goal,
        };
        let goal = match self.config.goal_relative {
            true => relative_goal(&goal, &frames.select(1, -1).select(1, 0)),
            false => goal,
        };
        let h = fused_with_patches(&self.p, &self.config, frames, states, Some(&goal), patches.as_ref())?;
        Ok(after_fusion(&self.p, &h, &goal, train))
    }
}

/// The projections beyond the paper that start at zero (`goal_proj`,
/// `goal_patch_proj`, `goal_target`, `depth_wave_proj`), so a head with them starts as the
/// paper's and a fine-tune from a head without them starts from that head's
/// answers.
pub fn starts_at_zero(name: &str) -> bool {
    name.starts_with("goal_proj.") || name.starts_with("goal_patch_proj.") || name.starts_with("goal_target.") || name.starts_with("depth_wave_proj.")
}

fn config_fan_in(c: &HeadConfig, name: &str) -> f64 {
    c.expected().iter().find(|(n, _)| n == &name.replace(".bias", ".weight")).map(|(_, s)| s[1] as f64).unwrap_or(1.0)
}

/// A `depth_waves` head's projection of the depth's Fourier features, and
/// their angular frequencies 2 pi / period [K]: built once (not every step)
/// and kept in float32 by `HeadParams::map`, so a bf16 copy of the head
/// does not round them.
pub struct DepthWaves {
    pub proj: (Tensor, Tensor),
    pub freqs: Tensor,
}

impl HeadParams {
    pub fn map(&self, f: &dyn Fn(&Tensor) -> Tensor) -> HeadParams {
        let p2 = |p: &(Tensor, Tensor)| (f(&p.0), f(&p.1));
        let m = |m: &Mha| Mha { in_w: f(&m.in_w), in_b: f(&m.in_b), out_w: f(&m.out_w), out_b: f(&m.out_b), heads: m.heads };
        let pos_f = f(&self.pos_f);
        HeadParams {
            depth_waves: self.depth_waves.as_ref().map(|w| DepthWaves { proj: p2(&w.proj), freqs: w.freqs.to_device(pos_f.device()) }),
            pos_f,
            pos_s: f(&self.pos_s),
            state_proj: p2(&self.state_proj),
            axis_proj: self.axis_proj.as_ref().map(p2),
            goal_proj: self.goal_proj.as_ref().map(p2),
            goal_patch_proj: self.goal_patch_proj.as_ref().map(p2),
            goal_target: self.goal_target.as_ref().map(f),
            ln_f: p2(&self.ln_f),
            ln_s: p2(&self.ln_s),
            xattn: m(&self.xattn),
            ln_x: p2(&self.ln_x),
            temporal: self.temporal.iter().map(|l| TemporalLayer { attn: m(&l.attn), linear1: p2(&l.linear1), linear2: p2(&l.linear2), norm1: p2(&l.norm1), norm2: p2(&l.norm2) }).collect(),
            ln_h: p2(&self.ln_h),
            gate: p2(&self.gate),
            mlp: self.mlp.iter().map(p2).collect(),
            goal_norm: self.goal_norm.as_ref().map(p2),
            frame_norm: self.frame_norm.as_ref().map(p2),
        }
    }
}

fn params(vs: &nn::VarStore, c: &HeadConfig, device: Device) -> Result<HeadParams> {
    let vars = vs.variables();
    let get = |n: &str| vars.get(n).map(|t| t.shallow_clone()).ok_or_else(|| PolicyError::Input(format!("head variable {n} missing")));
    let pair = |p: &str| -> Result<(Tensor, Tensor)> { Ok((get(&format!("{p}.weight"))?, get(&format!("{p}.bias"))?)) };
    let mha = |p: &str, heads: i64| -> Result<Mha> { Ok(Mha { in_w: get(&format!("{p}.in_proj_weight"))?, in_b: get(&format!("{p}.in_proj_bias"))?, out_w: get(&format!("{p}.out_proj.weight"))?, out_b: get(&format!("{p}.out_proj.bias"))?, heads }) };
    let temporal = (0..c.layers)
        .map(|i| {
            let p = format!("temporal.layers.{i}");
            Ok(TemporalLayer { attn: mha(&format!("{p}.self_attn"), c.temporal_heads)?, linear1: pair(&format!("{p}.linear1"))?, linear2: pair(&format!("{p}.linear2"))?, norm1: pair(&format!("{p}.norm1"))?, norm2: pair(&format!("{p}.norm2"))? })
        })
        .collect::<Result<Vec<_>>>()?;
    let mlp = (0..=c.mlp.len()).map(|k| pair(&format!("head.{}", 2 * k))).collect::<Result<Vec<_>>>()?;
    Ok(HeadParams {
        pos_f: get("pos_f")?,
        pos_s: get("pos_s")?,
        state_proj: pair("state_proj")?,
        axis_proj: if c.positions { Some(pair("axis_proj")?) } else { None },
        depth_waves: match c.reads_depth_waves() {
            true => {
                let freqs: Vec<f32> = depth_wave_periods(c.depth_waves).iter().map(|p| (2.0 * std::f64::consts::PI / p) as f32).collect();
                Some(DepthWaves { proj: pair("depth_wave_proj")?, freqs: Tensor::from_slice(&freqs).to_device(device) })
            }
            false => None,
        },
        goal_proj: if c.goal_query { Some(pair("goal_proj")?) } else { None },
        goal_patch_proj: if c.goal_patches { Some(pair("goal_patch_proj")?) } else { None },
        goal_target: if c.goal_target { Some(get("goal_target.weight")?) } else { None },
        ln_f: pair("ln_f")?,
        ln_s: pair("ln_s")?,
        xattn: mha("xattn", c.heads)?,
        ln_x: pair("ln_x")?,
        temporal,
        ln_h: pair("ln_h")?,
        gate: pair("gate")?,
        mlp,
        goal_norm: None,
        frame_norm: None,
    })
}

/// The queries: `ln_s(state_proj(s) + pos_s)` for z-scored states [B,N,3];
/// with axis positions, states are [B,N,6] (command, then positions) and
/// `axis_proj(positions)` is added; with `goal_query`, `goal_proj(g)` of the
/// goal's CLS tokens [B, d] (z-scored as the gate's) is added at every step.
/// `goal` None (the no-goal variant) leaves that term out.
pub fn queries(p: &HeadParams, states: &Tensor, goal: Option<&Tensor>) -> Tensor {
    queries_with(p, states, goal_query_term(p, goal).as_ref())
}

/// A `goal_query` head's goal term of the queries, `goal_proj(g)` [B, d];
/// None for other heads or no goal. It changes only with the goal, so the
/// engine computes it once per goal.
pub fn goal_query_term(p: &HeadParams, goal: Option<&Tensor>) -> Option<Tensor> {
    match (&p.goal_proj, goal) {
        (Some(gp), Some(g)) => Some(goal_embedding(p, g).to_kind(gp.0.kind()).linear(&gp.0, Some(&gp.1))),
        _ => None,
    }
}

/// `queries` with the goal term already computed (`goal_query_term`).
pub fn queries_with(p: &HeadParams, states: &Tensor, goal_term: Option<&Tensor>) -> Tensor {
    let n = states.size()[1];
    let command = states.narrow(-1, 0, 3);
    let e = command.linear(&p.state_proj.0, Some(&p.state_proj.1)) + p.pos_s.narrow(0, 0, n);
    let e = match &p.axis_proj {
        Some(a) => e + states.narrow(-1, 3, 3).linear(&a.0, Some(&a.1)),
        None => e,
    };
    let e = match &p.depth_waves {
        Some(w) => e + depth_waves(&states.narrow(-1, 3, 1), &w.freqs).to_kind(w.proj.0.kind()).linear(&w.proj.0, Some(&w.proj.1)),
        None => e,
    };
    let e = match goal_term {
        Some(g) => e + g.unsqueeze(1),
        None => e,
    };
    ln(&e, &p.ln_s)
}

/// The Fourier features of the z-scored depth [B, N, 1] at angular
/// frequencies `freqs` [K] (float32, on the depth's device): [B, N, 2K] in
/// float32, the sines then the cosines (computed in float32 whatever the
/// head's kind: the finest period is a hundredth of the depth's range).
pub fn depth_waves(depth: &Tensor, freqs: &Tensor) -> Tensor {
    let a = depth.to_kind(Kind::Float) * freqs;
    Tensor::cat(&[a.sin(), a.cos()], -1)
}

/// The plain form: every token of every frame normalised and projected.
/// `goal`: the goal's CLS tokens [B, d], read by a `goal_query` head's queries.
pub fn fused(p: &HeadParams, c: &HeadConfig, frames: &Tensor, states: &Tensor, goal: Option<&Tensor>, train: bool) -> Result<Tensor> {
    let _ = train; // nn.MultiheadAttention's dropout is 0 in DINO-CVA
    fused_with_patches(p, c, frames, states, goal, None)
}

/// A `goal_patches` head's goal term of the frame tokens [.., P, d]:
/// `goal_patch_proj` of the goal image's tokens [.., P, d] (raw, normalised
/// here as frames are), added to every frame's normalised tokens. None for
/// other heads. It changes only with the goal, so the engine computes it once.
pub fn goal_patch_term(p: &HeadParams, goal_tokens: &Tensor) -> Option<Tensor> {
    let (w, b) = p.goal_patch_proj.as_ref()?;
    Some(frame_tokens(p, &goal_tokens.to_kind(w.kind())).linear(w, Some(b)))
}

/// `fused` with a `goal_patches` head's goal term (`goal_patch_term`,
/// [B, 1, P, d]) added to the normalised frame tokens.
pub fn fused_with_patches(p: &HeadParams, c: &HeadConfig, frames: &Tensor, states: &Tensor, goal: Option<&Tensor>, patches: Option<&Tensor>) -> Result<Tensor> {
    let (fs, ss) = (frames.size(), states.size());
    if fs.len() != 4 || ss.len() != 3 || fs[0] != ss[0] || fs[1] != ss[1] || fs[1] > c.seq_len || fs[2] != c.tokens || fs[3] != c.dim || ss[2] != c.state_width() {
        return Err(PolicyError::Input(format!("head inputs: frames {fs:?} and states {ss:?}; expected [B, N<={}, {}, {}] and [B, N, {}]", c.seq_len, c.tokens, c.dim, c.state_width())));
    }
    let (b, n) = (fs[0], fs[1]);
    let kind = p.pos_f.kind();
    let (frames, states) = (frame_tokens(p, &frames.to_kind(kind)), states.to_kind(kind));
    let frames = match patches {
        Some(t) => frames + t.to_kind(kind),
        None => frames,
    };
    let q = queries(p, &states, goal);
    let kv = ln(&(frames + p.pos_f.narrow(0, 0, n).unsqueeze(1)), &p.ln_f).reshape([b, n * c.tokens, c.dim]);
    let allowed = causal_frames_mask(n, c.tokens, frames_device(p));
    let a = p.xattn.forward(&q, &kv, &kv, Some(&allowed), 0.0);
    Ok(ln(&a, &p.ln_x))
}

fn frames_device(p: &HeadParams) -> Device {
    p.pos_f.device()
}

/// The causal temporal encoder (`nn.TransformerEncoderLayer`, post-norm,
/// GELU) and `ln_h`, at the last step [B, d]: all the head reads. Every
/// layer but the last runs at every step (the last step attends to them
/// all); the last runs its query, feed-forward and norms at the last step
/// alone, the same numbers for a quarter of the paper encoder's work.
pub fn temporal(p: &HeadParams, h: &Tensor, train: bool) -> Tensor {
    let n = h.size()[1];
    let drop = if train { 0.1 } else { 0.0 };
    let layers = p.temporal.len();
    // Only the layers before the last read the causal mask.
    let allowed = (layers > 1).then(|| causal_frames_mask(n, 1, h.device()));
    let mut x = h.shallow_clone();
    for (i, l) in p.temporal.iter().enumerate() {
        let last = i + 1 == layers;
        // The last step's query sees every step: no mask.
        let (q, mask) = if last { (x.narrow(1, n - 1, 1), None) } else { (x.shallow_clone(), allowed.as_ref()) };
        let sa = l.attn.forward(&q, &x, &x, mask, drop).dropout(drop, train);
        x = ln(&(q + sa), &l.norm1);
        let ff = x.linear(&l.linear1.0, Some(&l.linear1.1)).gelu("none").dropout(drop, train).linear(&l.linear2.0, Some(&l.linear2.1)).dropout(drop, train);
        x = ln(&(x + ff), &l.norm2);
    }
    let x = if layers == 0 { x.narrow(1, n - 1, 1) } else { x };
    ln(&x.squeeze_dim(1), &p.ln_h)
}

/// The MLP head (ReLU between its layers) on one step's features.
pub fn mlp(p: &HeadParams, y: Tensor) -> Tensor {
    let mut y = y;
    for (k, (w, b)) in p.mlp.iter().enumerate() {
        y = y.linear(w, Some(b));
        if k + 1 < p.mlp.len() {
            y = y.relu();
        }
    }
    y
}

/// A `goal_relative` head's goal input [B, d]: the goal image's CLS tokens
/// less the newest frame's (both raw, as the encoder gives them).
pub fn relative_goal(goal: &Tensor, newest_cls: &Tensor) -> Tensor {
    goal.to_kind(newest_cls.kind()) - newest_cls
}

/// The goal's CLS tokens [B, d] as the gate sees them: z-scored with the
/// training goals' statistics where the checkpoint has them.
pub fn goal_embedding(p: &HeadParams, goal: &Tensor) -> Tensor {
    match &p.goal_norm {
        Some((mean, inv)) => (goal.to_kind(mean.kind()) - mean) * inv,
        None => goal.shallow_clone(),
    }
}

/// How much a `goal_target` vector moves the goal embedding per unit of its
/// weight. Adam moves every weight by about the learning rate a step, and at
/// the head's rate the vectors grew by 0.01 to 0.04 z-units in an epoch of
/// 30 anatomies, too little to name a target beside a goal embedding of
/// about one unit a feature; stored at 1/16 of their effect, they move 16
/// times as fast.
pub const TARGET_SCALE: f64 = 16.0;

/// A `goal_target` head's goal CLS tokens [B, d] with each window's
/// target's vector added (`targets` [B], int64 `Target::index`), scaled by
/// the goal statistics' spreads so that `goal_embedding` of the sum is the
/// image's embedding plus the target's vector: everything that reads the
/// goal reads its target's name too. Other heads' goals pass unchanged.
pub fn with_target(p: &HeadParams, goal: &Tensor, targets: &Tensor) -> Tensor {
    let Some(e) = &p.goal_target else { return goal.shallow_clone() };
    let t = e.index_select(0, &targets.to_device(e.device())) * TARGET_SCALE;
    let t = match &p.goal_norm {
        Some((_, inv)) => t / inv.to_kind(e.kind()),
        None => t,
    };
    goal.to_kind(e.kind()) + t
}

/// The temporal encoder and MLP without the goal fusion (the no-goal variant).
pub fn after_fusion_no_goal(p: &HeadParams, h: &Tensor, train: bool) -> Tensor {
    mlp(p, temporal(p, h, train)).to_kind(Kind::Float)
}

/// Temporal encoder, `ln_h`, gated goal fusion, the MLP on the last step.
pub fn after_fusion(p: &HeadParams, h: &Tensor, goal: &Tensor, train: bool) -> Tensor {
    let kind = p.pos_f.kind();
    let last = temporal(p, h, train);
    let g = goal_embedding(p, goal).to_kind(kind);
    let gate = Tensor::cat(&[&last, &g], -1).linear(&p.gate.0, Some(&p.gate.1)).sigmoid();
    let z = &gate * &last + (gate.ones_like() - &gate) * &g;
    // A goal-skip head (`HeadConfig::goal_skip`) has a first layer as wide as
    // the fused features and the goal together.
    let z = if p.mlp[0].0.size()[1] == 2 * last.size()[1] { Tensor::cat(&[&z, &g], -1) } else { z };
    mlp(p, z).to_kind(Kind::Float)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn fixture(name: &str) -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
    }
    fn fixture_config() -> HeadConfig {
        HeadConfig {
            dim: 32,
            seq_len: 6,
            tokens: 5,
            heads: 4,
            layers: 2,
            temporal_heads: 4,
            ffn: 64,
            mlp: vec![48, 24, 16],
            positions: false,
            horizon: 1,
            goal_skip: false,
            goal_query: false,
            goal_relative: false,
            goal_patches: false,
            goal_target: false,
            depth_waves: 0,
        }
    }
    fn io() -> BTreeMap<String, Tensor> {
        Tensor::read_safetensors(fixture("head_io.safetensors")).unwrap().into_iter().collect()
    }
    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        assert_eq!(a.size(), b.size());
        (a - b).abs().max().double_value(&[])
    }

    #[test]
    fn pooled_goal_stats_keep_the_means_and_share_one_spread() {
        // Feature 0 spreads a hundred times as far as feature 1: pooled, both by their RMS.
        let goals = Tensor::from_slice(&[1.0f32, 5.0, 3.0, 5.02, 5.0, 5.04]).reshape([3, 2]);
        let (own, pooled) = (GoalStats::of(&goals), GoalStats::pooled(&goals));
        assert_eq!(own.mean, pooled.mean);
        assert!((own.std[0] / own.std[1] - 100.0).abs() < 0.1, "{:?}", own.std);
        let rms = ((own.std[0].powi(2) + own.std[1].powi(2)) / 2.0).sqrt();
        assert!(pooled.std.iter().all(|&v| (v - rms).abs() < 1e-6), "{:?} against {rms}", pooled.std);
        // One goal alone has no spread: 1, as `of` gives.
        assert_eq!(GoalStats::pooled(&goals.narrow(0, 0, 1)).std, vec![1.0, 1.0]);
    }

    #[test]
    fn paper_head_has_exactly_the_papers_parameter_count() {
        assert_eq!(HeadConfig::paper().parameter_count(), 6_814_339);
        let h = Head::new(HeadConfig::paper(), Device::Cpu).unwrap();
        assert_eq!(h.parameter_count(), 6_814_339);
    }

    #[test]
    fn head_matches_pytorch_module() {
        let h = Head::load(&fixture("head_small.safetensors"), fixture_config(), Device::Cpu).unwrap();
        let io = io();
        let _g = tch::no_grad_guard();
        let fused = h.fused(&io["frames"], &io["states"], None, false).unwrap();
        assert!(max_diff(&fused, &io["fused"]) < 1e-5, "fused {}", max_diff(&fused, &io["fused"]));
        let pred = h.forward(&io["frames"], &io["states"], &io["goal"], false).unwrap();
        assert!(max_diff(&pred, &io["pred"]) < 1e-5, "pred {}", max_diff(&pred, &io["pred"]));
    }

    #[test]
    fn save_then_load_round_trips_names_and_values() {
        let h = Head::load(&fixture("head_small.safetensors"), fixture_config(), Device::Cpu).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("policy.safetensors");
        h.save(&p).unwrap();
        let mut a: Vec<(String, Tensor)> = Tensor::read_safetensors(&p).unwrap();
        let mut b: Vec<(String, Tensor)> = Tensor::read_safetensors(fixture("head_small.safetensors")).unwrap();
        a.sort_by(|x, y| x.0.cmp(&y.0));
        b.sort_by(|x, y| x.0.cmp(&y.0));
        assert_eq!(a.iter().map(|x| &x.0).collect::<Vec<_>>(), b.iter().map(|x| &x.0).collect::<Vec<_>>());
        for ((n, x), (_, y)) in a.iter().zip(&b) {
            assert_eq!(max_diff(x, y), 0.0, "{n}");
        }
    }

    #[test]
    fn causality_later_frames_do_not_change_earlier_fused_states() {
        let h = Head::load(&fixture("head_small.safetensors"), fixture_config(), Device::Cpu).unwrap();
        let io = io();
        let _g = tch::no_grad_guard();
        let a = h.fused(&io["frames"], &io["states"], None, false).unwrap();
        let f2 = io["frames"].copy();
        let _ = f2.narrow(1, 3, 3).fill_(5.0);
        let b = h.fused(&f2, &io["states"], None, false).unwrap();
        assert_eq!(max_diff(&a.narrow(1, 0, 3), &b.narrow(1, 0, 3)), 0.0);
        assert!(max_diff(&a.narrow(1, 3, 3), &b.narrow(1, 3, 3)) > 1e-3);
    }

    #[test]
    fn bad_head_files_give_one_error_naming_the_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let src: Vec<(String, Tensor)> = Tensor::read_safetensors(fixture("head_small.safetensors")).unwrap();
        let write = |f: &dyn Fn(&str, &Tensor) -> Option<Tensor>| {
            let v: Vec<(String, Tensor)> = src.iter().filter_map(|(k, t)| f(k, t).map(|t| (k.clone(), t))).collect();
            let p = dir.path().join("policy.safetensors");
            Tensor::write_safetensors(&v, &p).unwrap();
            Head::load(&p, fixture_config(), Device::Cpu).err().unwrap().to_string()
        };
        let e = write(&|k, t| (k != "gate.bias").then(|| t.shallow_clone()));
        assert!(e.contains("`gate.bias` is missing"), "{e}");
        let e = write(&|k, t| Some(if k == "head.6.weight" { Tensor::zeros([4, 16], (Kind::Float, Device::Cpu)) } else { t.shallow_clone() }));
        assert!(e.contains("head.6.weight") && e.contains("[4, 16]"), "{e}");
        let e = write(&|k, t| Some(if k == "pos_f" { t.to_kind(Kind::Double) } else { t.shallow_clone() }));
        assert!(e.contains("pos_f") && e.contains("float32"), "{e}");
        assert!(HeadConfig::preset("huge").err().unwrap().to_string().contains("huge"));
    }

    #[test]
    fn depth_waves_start_at_zero_then_read_the_depth_finely() {
        tch::manual_seed(3);
        let plain = HeadConfig { positions: true, ..fixture_config() };
        let waves = HeadConfig { depth_waves: 8, ..plain.clone() };
        assert_eq!(waves.parameter_count() - plain.parameter_count(), 32 * 16 + 32);
        assert_eq!(depth_wave_periods(8), vec![2.0, 1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625]);
        let a = Head::new(plain, Device::Cpu).unwrap();
        let b = Head::new(waves, Device::Cpu).unwrap();
        let _g = tch::no_grad_guard();
        let theirs = b.vs.variables();
        assert_eq!(theirs["depth_wave_proj.weight"].abs().sum(Kind::Float).double_value(&[]), 0.0, "starts at zero");
        for (name, t) in a.vs.variables() {
            theirs[&name].shallow_clone().copy_(&t);
        }
        let frames = Tensor::randn([2, 6, 5, 32], (Kind::Float, Device::Cpu));
        let goal = Tensor::randn([2, 32], (Kind::Float, Device::Cpu));
        let states = Tensor::randn([2, 6, 6], (Kind::Float, Device::Cpu));
        let answer = |h: &Head, s: &Tensor| h.forward(&frames, s, &goal, false).unwrap();
        assert_eq!(max_diff(&answer(&a, &states), &answer(&b, &states)), 0.0, "with its projection at zero, as the head without waves");
        theirs["depth_wave_proj.weight"].shallow_clone().copy_(&(Tensor::randn([32, 16], (Kind::Float, Device::Cpu)) * 0.1));
        // A fiftieth of the depth's spread (1.7 mm on the paper's dataset):
        // the waves move the answer far more than the linear projection alone.
        let nudged = states.copy();
        let _ = nudged.narrow(2, 3, 1).g_add_scalar_(0.02);
        let (da, db) = (max_diff(&answer(&a, &states), &answer(&a, &nudged)), max_diff(&answer(&b, &states), &answer(&b, &nudged)));
        assert!(db > 5.0 * da, "a 0.02 change of the depth moved the answer {da} without waves, {db} with");
        // The frequencies are built once, in float32, and a bf16 copy of the head keeps them so.
        let half = b.params_as(Kind::BFloat16).unwrap();
        let freqs = &half.depth_waves.as_ref().expect("a depth_waves head keeps its frequencies").freqs;
        assert_eq!((freqs.kind(), freqs.size()), (Kind::Float, vec![8]));
        assert!((freqs.double_value(&[7]) - 2.0 * std::f64::consts::PI / 0.015625).abs() < 1e-3, "the finest wave's frequency, unrounded");
        assert!(a.params_as(Kind::BFloat16).unwrap().depth_waves.is_none(), "a head without waves has none");
        // Waves need the depth.
        let e = HeadConfig { depth_waves: 4, ..fixture_config() }.check().err().unwrap().to_string();
        assert!(e.contains("depth_waves = 4") && e.contains("positions"), "{e}");
        let e = HeadConfig { depth_waves: 13, positions: true, ..fixture_config() }.check().err().unwrap().to_string();
        assert!(e.contains("depth_waves"), "{e}");
    }
}
