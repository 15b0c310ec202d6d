//! The models training and evaluation work with: DINO-CVA (and its ablation
//! variants) on cached tokens, and the kinematics-only LSTM baseline.
//!
//! Training batches hold each frame once: `frames` [F, P, d] are the distinct
//! frames of the batch and `idx` [B, N] says which frame sits at each window
//! position. The cross-attention keys and values come from the exact
//! decomposition of `LN(f + e_p)` (policy::fast): the d x d projections run
//! once per distinct frame, not once per window position, so a batch of
//! neighbouring windows (which share 49 of 50 frames) projects 65 frames
//! instead of 800. Autograd runs through it; it equals the plain form.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor, nn, nn::Module, nn::RNN};

use super::{LearnError, Result, xattn};
use crate::policy::checkpoint::{Policy, PolicyToml, StateInput, StateStats, TOML_NAME, WEIGHTS_NAME};
use crate::policy::encoder::EncoderSource;
use crate::policy::head::{self, HEAD_LN_EPS, HeadConfig, HeadParams, causal_frames_mask};

/// Which model: the paper's or the baseline.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// DINO-CVA: frames, states and the goal.
    DinoCva,
    /// Kinematics-only behaviour cloning: an LSTM over the states.
    Lstm,
}

pub use crate::policy::checkpoint::Variant;

/// A batch of windows.
pub struct Batch {
    /// Distinct frames' tokens [F, P, d] (float32; empty for the LSTM).
    pub frames: Tensor,
    /// Frame of each window position [B, N] (int64 into `frames`).
    pub idx: Tensor,
    /// z-scored states [B, N, 3], or [B, N, 6] with the axis positions.
    pub states: Tensor,
    /// Goal CLS tokens [B, d].
    pub goal: Tensor,
    /// The target each goal shows [B] (int64 `Target::index`), which a
    /// `goal_target` head reads by name.
    pub goal_target: Tensor,
    /// A `goal_patches` head's goal: for each distinct frame, the tokens of
    /// its window's goal image [F, P, d] (`train::goal_patches_of`).
    pub goal_patches: Option<Tensor>,
    /// The window that first showed each distinct frame [F].
    pub frame_window: Vec<usize>,
    /// The next raw state [B, 3].
    pub target: Tensor,
}

/// `LN(f + e_p)` of every window's tokens, in parts: the centred frames
/// [F, P, d], the centred position embeddings [N, d] and 1/sigma per
/// (window, position, token) [B, N, P].
fn layer_norm_parts(p: &HeadParams, frames: &Tensor, idx: &Tensor, d: i64) -> (Tensor, Tensor, Tensor) {
    let (b, n) = (idx.size()[0], idx.size()[1]);
    let pt = frames.size()[1];
    let fc = frames - frames.mean_dim(-1, true, Kind::Float); // [F, P, d]
    let fc2 = (&fc * &fc).sum_dim_intlist(-1, false, Kind::Float); // [F, P]
    let e = p.pos_f.narrow(0, 0, n).to_kind(Kind::Float);
    let ec = &e - e.mean_dim(-1, true, Kind::Float); // [N, d]
    let ec2 = (&ec * &ec).sum_dim_intlist(-1, false, Kind::Float); // [N]
    let flat = idx.reshape([-1]);
    // sigma per (window, position, token) needs fc.ec_p for the frame at
    // position p: all frames against all positions [F, N, P], then row
    // f N + p for each window position (not every window against every
    // position: that was a [B N, P, N] tensor, 41 MB for the paper preset).
    let all = fc.matmul(&ec.tr()).permute([0, 2, 1]).reshape([-1, pt]); // [F N, P]
    let at = &flat * n + Tensor::arange(n, (Kind::Int64, idx.device())).repeat([b]);
    let cross = all.index_select(0, &at).reshape([b, n, pt]); // [B, N, P]
    let var = (fc2.index_select(0, &flat).reshape([b, n, pt]) + cross * 2.0 + ec2.reshape([1, n, 1])) / d as f64 + HEAD_LN_EPS;
    (fc, ec, var.rsqrt())
}

/// Cross-attention and `ln_x` for windows over shared frames; equals
/// `head::fused` on the gathered windows `frames[idx]`.
pub fn fused_shared(p: &HeadParams, c: &HeadConfig, frames: &Tensor, idx: &Tensor, states: &Tensor, goal: Option<&Tensor>) -> Result<Tensor> {
    let (fs, is) = (frames.size(), idx.size());
    if fs.len() != 3 || fs[1] != c.tokens || fs[2] != c.dim || is.len() != 2 || is[1] > c.seq_len {
        return Err(LearnError::Input(format!("batch: frames {fs:?}, positions {is:?}; expected [F, {}, {}] and [B, N<={}]", c.tokens, c.dim, c.seq_len)));
    }
    let (b, n, pt, d) = (is[0], is[1], c.tokens, c.dim);
    let w = p.xattn.in_w.chunk(3, 0);
    let bias = p.xattn.in_b.chunk(3, 0);
    let (gamma, beta) = (&p.ln_f.0, &p.ln_f.1);
    let wk = &w[1] * gamma.unsqueeze(0);
    let wv = &w[2] * gamma.unsqueeze(0);
    let (fc, ec, inv) = layer_norm_parts(p, frames, idx, d);
    let inv = inv.unsqueeze(-1); // [B, N, P, 1]
    let flat = idx.reshape([-1]);
    let kv = |wg: &Tensor, wraw: &Tensor, bm: &Tensor| {
        let a = fc.matmul(&wg.tr()).index_select(0, &flat).reshape([b, n, pt, d]); // once per distinct frame
        let bp = ec.matmul(&wg.tr()).reshape([1, n, 1, d]); // once per position
        let cst = wraw.matmul(beta) + bm;
        ((a + bp) * &inv + cst).reshape([b, n * pt, d])
    };
    let k = kv(&wk, &w[1], &bias[1]);
    let v = kv(&wv, &w[2], &bias[2]);
    let q = head::queries(p, states, goal).linear(&w[0], Some(&bias[0]));
    let allowed = causal_frames_mask(n, pt, frames.device());
    let a = p.xattn.attend(&q, &k, &v, Some(&allowed), 0.0, d);
    Ok(head::ln(&a, &p.ln_x))
}

/// The factored cross-attention's inputs and its output, held from the
/// forward pass until the loss's backward has reached the output: libtorch
/// cannot call a custom backward, so the kernel's runs after it, and its
/// gradients are sent into the graph that made the inputs.
pub struct Deferred {
    /// Graph tensors: the queries, the position projections and 1/sigma.
    q: Tensor,
    bk: Tensor,
    bv: Tensor,
    inv: Tensor,
    /// The key and value weights with LayerNorm's gain folded in, and the
    /// centred frame tokens [F*P, d]: a frame projection's gradient becomes
    /// theirs at once, so the [F, P, d] projections need no graph. The
    /// surrogate sum(W * G^T fc) is bilinear, so where fc has a graph (a
    /// goal-patches head's) it passes G W to the frames as well.
    wk: Tensor,
    wv: Tensor,
    fc: Tensor,
    /// The kernel's inputs, contiguous f32 (the slices it reads).
    values: [Tensor; 6],
    dims: (usize, usize, usize, usize, usize, usize),
    idx: Vec<usize>,
    saved: xattn::Saved,
    /// The output as a leaf: the loss's backward stops here.
    out: Tensor,
    threads: usize,
}

/// A contiguous f32 CPU copy (or the tensor itself, where it is one already).
fn contiguous_f32(t: &Tensor) -> Tensor {
    t.detach().to_kind(Kind::Float).to_device(Device::Cpu).contiguous()
}

/// The f32 values of a tensor made by `contiguous_f32`.
fn as_slice(t: &Tensor) -> &[f32] {
    crate::policy::kernel::f32_slice(t).unwrap_or_else(|| panic!("as_slice needs a contiguous f32 CPU tensor"))
}

/// The kernel's view of its inputs: queries, head-major frame projections,
/// position projections and 1/sigma, as made by `fused_factored`.
fn kernel_inputs<'a>(v: &'a [Tensor; 6], dims: (usize, usize, usize, usize, usize, usize), idx: &'a [usize]) -> xattn::Inputs<'a> {
    let (b, n, p, d, heads, f) = dims;
    xattn::Inputs { b, n, p, d, heads, f, q: as_slice(&v[0]), ak: as_slice(&v[1]), av: as_slice(&v[2]), bk: as_slice(&v[3]), bv: as_slice(&v[4]), inv: as_slice(&v[5]), idx }
}

impl Deferred {
    fn inputs(&self) -> xattn::Inputs<'_> {
        kernel_inputs(&self.values, self.dims, &self.idx)
    }

    /// After `loss.backward()`: the kernel's backward, then its gradients
    /// into the inputs' graph (so into the head's parameters).
    pub fn backward(self) -> Result<()> {
        let dout = self.out.grad();
        if !dout.defined() {
            return Ok(()); // the loss did not read the cross-attention
        }
        let dout = contiguous_f32(&dout);
        let g = xattn::backward(&self.inputs(), &self.saved, as_slice(&dout), self.threads).map_err(LearnError::Input)?;
        let (_, n, p, d, heads, f) = self.dims;
        let t = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).reshape(shape);
        // Head-major [H, F, P, hd] back to [F*P, d], then W's gradient.
        let frame_grad = |v: &[f32]| t(v, &[heads as i64, f as i64, p as i64, (d / heads) as i64]).permute([1, 2, 0, 3]).reshape([(f * p) as i64, d as i64]);
        let gk = frame_grad(&g.ak).tr().matmul(&self.fc);
        let gv = frame_grad(&g.av).tr().matmul(&self.fc);
        let terms = [(&self.q, t(&g.q, &self.q.size())), (&self.bk, t(&g.bk, &[n as i64, d as i64])), (&self.bv, t(&g.bv, &[n as i64, d as i64])), (&self.inv, t(&g.inv, &self.inv.size())), (&self.wk, gk), (&self.wv, gv)];
        let mut surrogate: Option<Tensor> = None;
        for (x, gx) in terms {
            if !x.requires_grad() {
                continue;
            }
            let term = (x * gx.to_kind(x.kind())).sum(Kind::Float);
            surrogate = Some(match surrogate {
                Some(s) => s + term,
                None => term,
            });
        }
        if let Some(s) = surrogate {
            s.backward();
        }
        Ok(())
    }
}

/// As `fused_shared`, through the factored kernel (`xattn`): the same
/// values, several times faster to train. With gradients wanted, it returns
/// the `Deferred` backward to run after the loss's; with `defer` false it
/// then takes `fused_shared`'s autograd path instead, so a caller that only
/// calls `loss.backward()` still gets every gradient.
pub fn fused_factored(p: &HeadParams, c: &HeadConfig, frames: &Tensor, idx: &Tensor, states: &Tensor, goal: Option<&Tensor>, defer: bool) -> Result<(Tensor, Option<Deferred>)> {
    let (fs, is) = (frames.size(), idx.size());
    if fs.len() != 3 || fs[1] != c.tokens || fs[2] != c.dim || is.len() != 2 || is[1] > c.seq_len {
        return Err(LearnError::Input(format!("batch: frames {fs:?}, positions {is:?}; expected [F, {}, {}] and [B, N<={}]", c.tokens, c.dim, c.seq_len)));
    }
    let (b, n, pt, d, heads) = (is[0], is[1], c.tokens, c.dim, c.heads);
    let w = p.xattn.in_w.chunk(3, 0);
    let bias = p.xattn.in_b.chunk(3, 0);
    let (gamma, beta) = (&p.ln_f.0, &p.ln_f.1);
    let wk = (&w[1] * gamma.unsqueeze(0)).to_kind(Kind::Float);
    let wv = (&w[2] * gamma.unsqueeze(0)).to_kind(Kind::Float);
    let needs_grad = wk.requires_grad();
    // Frames that carry a graph (a goal-patches head's goal term) keep it:
    // the kernel's gradients reach them through the centred tokens.
    let frames = frames.to_kind(Kind::Float);
    // The kernel runs on the CPU; elsewhere autograd does it all.
    if (needs_grad && !defer) || p.pos_f.device() != Device::Cpu {
        return Ok((fused_shared(p, c, &frames, idx, states, goal)?, None));
    }
    let (fc, ec, inv) = layer_norm_parts(p, &frames, idx, d);
    let flat = idx.reshape([-1]);
    let scale = 1.0 / ((d / heads) as f64).sqrt();
    let q = head::queries(p, states, goal).linear(&w[0], Some(&bias[0])).to_kind(Kind::Float) * scale;
    let (bk, bv) = (ec.matmul(&wk.tr()), ec.matmul(&wv.tr()));
    let fc = fc.reshape([-1, d]);
    let head_major = |wg: &Tensor| {
        let _g = tch::no_grad_guard();
        fc.matmul(&wg.tr()).reshape([fs[0], pt, heads, d / heads]).permute([2, 0, 1, 3]).contiguous()
    };
    let values = [contiguous_f32(&q), head_major(&wk), head_major(&wv), contiguous_f32(&bk), contiguous_f32(&bv), contiguous_f32(&inv)];
    let index: Vec<i64> = Vec::<i64>::try_from(flat.to_kind(Kind::Int64).contiguous()).map_err(|e| LearnError::Input(format!("window positions: {e}")))?;
    let index: Vec<usize> = index.into_iter().map(|i| usize::try_from(i).unwrap_or(usize::MAX)).collect();
    let dims = (b as usize, n as usize, pt as usize, d as usize, heads as usize, fs[0] as usize);
    let threads = tch::get_num_threads().max(1) as usize;
    let saved = xattn::forward(&kernel_inputs(&values, dims, &index), threads).map_err(LearnError::Input)?;
    let out = Tensor::from_slice(&saved.out).reshape([b, n, d]);
    let out = if needs_grad { out.set_requires_grad(true) } else { out };
    let cv = w[2].matmul(beta) + &bias[2];
    let kind = p.pos_f.kind();
    let a = (out.to_kind(kind) + cv).linear(&p.xattn.out_w, Some(&p.xattn.out_b));
    let h = head::ln(&a, &p.ln_x);
    let deferred = needs_grad.then(|| Deferred { q, bk, bv, inv, wk, wv, fc, values, dims, idx: index, saved, out, threads });
    Ok((h, deferred))
}

/// A forward pass's pending backward (`Model::forward_train`).
pub struct Pass(Option<Deferred>);

impl Pass {
    /// `loss.backward()`, then the factored cross-attention's.
    pub fn backward(self, loss: &Tensor) -> Result<()> {
        loss.backward();
        match self.0 {
            Some(d) => d.backward(),
            None => Ok(()),
        }
    }
}

pub use crate::policy::head::after_fusion_no_goal;

/// The LSTM baseline's shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LstmConfig {
    pub hidden: i64,
    pub layers: i64,
    pub seq_len: i64,
}

impl LstmConfig {
    pub fn new(seq_len: i64) -> Self {
        LstmConfig { hidden: 128, layers: 2, seq_len }
    }
}

/// `nn.LSTM(3, hidden, layers, batch_first=True)` then `nn.Linear(hidden, 3)`
/// on the last step; names as PyTorch (`lstm.weight_ih_l0`, `fc.weight`).
pub struct Lstm {
    pub config: LstmConfig,
    pub vs: nn::VarStore,
    lstm: nn::LSTM,
    fc: nn::Linear,
}

impl Lstm {
    pub fn new(config: LstmConfig, device: Device) -> Lstm {
        let vs = nn::VarStore::new(device);
        let cfg = nn::RNNConfig { num_layers: config.layers, batch_first: true, ..Default::default() };
        let lstm = nn::lstm(vs.root() / "lstm", 3, config.hidden, cfg);
        let fc = nn::linear(vs.root() / "fc", config.hidden, 3, Default::default());
        Lstm { config, vs, lstm, fc }
    }
    /// z-scored states [B, N, 3] -> next raw state [B, 3].
    pub fn forward(&self, states: &Tensor) -> Tensor {
        let (out, _) = self.lstm.seq(states);
        let n = out.size()[1];
        self.fc.forward(&out.select(1, n - 1))
    }
}

/// A trained (or training) model of either kind.
// One or two live at a time, so the Dino variant's size is not worth a Box
// (and the deref at every match on it).
#[allow(clippy::large_enum_variant)]
pub enum Model {
    Dino { policy: Policy, variant: Variant },
    Lstm { lstm: Lstm, toml: PolicyToml },
}

impl Model {
    pub fn kind(&self) -> ModelKind {
        match self {
            Model::Dino { .. } => ModelKind::DinoCva,
            Model::Lstm { .. } => ModelKind::Lstm,
        }
    }
    pub fn toml(&self) -> &PolicyToml {
        match self {
            Model::Dino { policy, .. } => &policy.toml,
            Model::Lstm { toml, .. } => toml,
        }
    }
    pub fn toml_mut(&mut self) -> &mut PolicyToml {
        match self {
            Model::Dino { policy, .. } => &mut policy.toml,
            Model::Lstm { toml, .. } => toml,
        }
    }
    pub fn seq_len(&self) -> i64 {
        match self {
            Model::Dino { policy, .. } => policy.head.config.seq_len,
            Model::Lstm { lstm, .. } => lstm.config.seq_len,
        }
    }
    pub fn stats(&self) -> StateStats {
        self.toml().stats
    }
    /// How ticks become this model's state input.
    pub fn state_input(&self) -> StateInput {
        match self {
            Model::Dino { policy, .. } => policy.state_input(),
            Model::Lstm { toml, .. } => StateInput { stats: toml.stats, positions: None, zero: false },
        }
    }
    /// A row label for tables.
    pub fn label(&self) -> String {
        match self {
            Model::Dino { variant: Variant::Full, .. } => "DINO-CVA".into(),
            Model::Dino { variant, .. } => variant.label().into(),
            Model::Lstm { .. } => "LSTM-based".into(),
        }
    }
    pub fn vs(&self) -> &nn::VarStore {
        match self {
            Model::Dino { policy, .. } => &policy.head.vs,
            Model::Lstm { lstm, .. } => &lstm.vs,
        }
    }
    pub fn uses_frames(&self) -> bool {
        matches!(self, Model::Dino { .. })
    }

    /// What of the cache its batches carry.
    pub fn frame_input(&self) -> super::train::FrameInput {
        use super::train::FrameInput;
        match self {
            Model::Dino { policy, .. } if policy.head.config.goal_patches => FrameInput::WithGoalPatches,
            Model::Dino { .. } => FrameInput::Frames,
            Model::Lstm { .. } => FrameInput::None,
        }
    }

    /// The prediction of the next raw state [B, 3] for a batch ([B, 3K]
    /// for a head with horizon K: the next K commands).
    /// With gradients wanted, this takes the autograd path (slower); a
    /// training step uses `forward_train`.
    pub fn forward(&self, b: &Batch, train: bool) -> Result<Tensor> {
        Ok(self.forward_with(b, train, false)?.0)
    }

    /// As `forward`, through the factored cross-attention kernel; the
    /// returned pass's `backward(&loss)` does the whole backward.
    /// `CATHNAV_XATTN=autograd` in the environment takes the autograd path
    /// instead (the same values, slower): to check the kernel on your data.
    pub fn forward_train(&self, b: &Batch) -> Result<(Tensor, Pass)> {
        // Read once: this runs every batch.
        static KERNEL: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        let defer = *KERNEL.get_or_init(|| std::env::var_os("CATHNAV_XATTN").is_none_or(|v| v != "autograd"));
        let (y, d) = self.forward_with(b, true, defer)?;
        Ok((y, Pass(d)))
    }

    fn forward_with(&self, b: &Batch, train: bool, defer: bool) -> Result<(Tensor, Option<Deferred>)> {
        match self {
            Model::Lstm { lstm, .. } => Ok((lstm.forward(&b.states), None)),
            Model::Dino { policy, variant } => {
                let p = &policy.head.p;
                let c = &policy.head.config;
                let frames = if *variant == Variant::NoVision { b.frames.zeros_like() } else { head::frame_tokens(p, &b.frames) };
                // A goal-patches head's frames read their goal image's tokens patch by patch.
                let frames = match (c.goal_patches, &b.goal_patches) {
                    (false, _) => frames,
                    (true, Some(g)) => match head::goal_patch_term(p, g) {
                        Some(term) => frames + term,
                        None => frames,
                    },
                    (true, None) => return Err(LearnError::Input("a goal-patches head needs each frame's goal image in the batch (train::goal_patches_of)".into())),
                };
                let states = if *variant == Variant::NoStates { b.states.zeros_like() } else { b.states.shallow_clone() };
                // A goal-relative head reads the goal less each window's newest frame (raw CLS tokens).
                let goal_of = || {
                    let named = head::with_target(p, &b.goal, &b.goal_target);
                    match c.goal_relative {
                        true => head::relative_goal(&named, &b.frames.select(1, 0).index_select(0, &b.idx.select(1, -1))),
                        false => named,
                    }
                };
                // The queries' goal is its own graph: the factored kernel's
                // deferred backward runs after the loss's has freed the
                // loss's graph, so the two may not share a node (a goal-target
                // head's vectors reach both).
                let (goal_in, goal_q) = (goal_of(), goal_of());
                let goal = (*variant != Variant::NoGoal).then_some(&goal_q);
                let (h, deferred) = fused_factored(p, c, &frames, &b.idx, &states, goal, defer)?;
                let y = if *variant == Variant::NoGoal { after_fusion_no_goal(p, &h, train) } else { head::after_fusion(p, &h, &goal_in, train) };
                Ok((y, deferred))
            }
        }
    }

    /// The prediction of the next raw state [B, 3] alone (a head with a
    /// longer horizon predicts more; the first is the proposal).
    pub fn forward_next(&self, b: &Batch, train: bool) -> Result<Tensor> {
        Ok(self.forward(b, train)?.narrow(1, 0, 3))
    }

    /// Writes `policy.toml` and `policy.safetensors` into `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        match self {
            Model::Dino { policy, .. } => Ok(policy.save(dir)?),
            Model::Lstm { lstm, toml } => {
                let text = toml::to_string_pretty(toml).map_err(|e| LearnError::file(dir.join(TOML_NAME), e.to_string()))?;
                let vars: Vec<(String, Tensor)> = lstm.vs.variables().into_iter().collect();
                std::fs::create_dir_all(dir).map_err(|e| LearnError::write(dir, format!("cannot create the folder: {e}")))?;
                let weights = dir.join(WEIGHTS_NAME);
                crate::atomic::write_with(&weights, |tmp| Tensor::write_safetensors(&vars, tmp)).map_err(|e| LearnError::write(&weights, e.to_string()))?;
                super::write_file(&dir.join(TOML_NAME), text)
            }
        }
    }

    /// Reads a checkpoint written by `cathnav train` (either kind).
    pub fn load(dir: &Path, device: Device) -> Result<Model> {
        let file = dir.join(TOML_NAME);
        let toml = PolicyToml::read(&file)?;
        match model_of(&toml) {
            ModelKind::DinoCva => {
                let policy = Policy::load(dir, device)?;
                let variant = Variant::of(&toml).map_err(|reason| LearnError::file(&file, reason))?;
                Ok(Model::Dino { policy, variant })
            }
            ModelKind::Lstm => {
                // Bounded before the LSTM is allocated, as a DINO-CVA head's dimensions are.
                let get = |k: &str, hi: i64| {
                    let v = toml.head.dims.get(k).and_then(|v| v.as_integer()).ok_or_else(|| LearnError::file(&file, format!("[head] lacks `{k}` (an LSTM checkpoint names hidden, layers and seq_len)")))?;
                    crate::policy::error::bounded(&format!("[head] {k}"), v, 1, hi).map_err(|e| LearnError::file(&file, e.to_string()))?;
                    Ok::<i64, LearnError>(v)
                };
                if let Some(k) = toml.head.dims.keys().find(|k| !["hidden", "layers", "seq_len"].contains(&k.as_str())) {
                    return Err(LearnError::file(&file, format!("[head] has an unknown key `{k}` (an LSTM checkpoint names hidden, layers and seq_len)")));
                }
                let config = LstmConfig { hidden: get("hidden", 4096)?, layers: get("layers", 16)?, seq_len: get("seq_len", 256)? };
                let lstm = Lstm::new(config, device);
                load_vars(&lstm.vs, &dir.join(WEIGHTS_NAME))?;
                Ok(Model::Lstm { lstm, toml })
            }
        }
    }

    /// A fresh model for training.
    pub fn new(kind: ModelKind, variant: Variant, preset: &str, head: HeadConfig, encoder: EncoderSource, device: Device) -> Result<Model> {
        match kind {
            ModelKind::DinoCva => {
                let mut policy = Policy::new(preset, head, encoder, device)?;
                policy.toml.training.insert("model".into(), "dino-cva".into());
                policy.toml.training.insert("variant".into(), variant.name().into());
                Ok(Model::Dino { policy, variant })
            }
            ModelKind::Lstm => {
                let config = LstmConfig::new(head.seq_len);
                let lstm = Lstm::new(config, device);
                let mut toml = PolicyToml::new("lstm", &head, encoder);
                toml.head.dims = [("hidden", config.hidden), ("layers", config.layers), ("seq_len", config.seq_len)].into_iter().map(|(k, v)| (k.to_string(), toml::Value::Integer(v))).collect();
                toml.training.insert("model".into(), "lstm".into());
                Ok(Model::Lstm { lstm, toml })
            }
        }
    }
}

pub fn model_of(toml: &PolicyToml) -> ModelKind {
    match toml.training.get("model").and_then(|v| v.as_str()) {
        Some("lstm") => ModelKind::Lstm,
        _ if toml.head.preset == "lstm" => ModelKind::Lstm,
        _ => ModelKind::DinoCva,
    }
}

/// Copies every variable of `vs` from a safetensors file (all must be there).
pub fn load_vars(vs: &nn::VarStore, path: &PathBuf) -> Result<()> {
    load_vars_except(vs, path, &|_| false).map(drop)
}

/// `load_vars`, where a variable that `may_lack` names may be missing from
/// the file (it keeps its value). A tensor of the file that `vs` lacks is
/// refused, as PyTorch's strict load: it would be dropped unseen.
/// Returns the names `may_lack` let it leave out (at their start).
pub fn load_vars_except(vs: &nn::VarStore, path: &PathBuf, may_lack: &dyn Fn(&str) -> bool) -> Result<Vec<String>> {
    let raw = Tensor::read_safetensors(path).map_err(|e| LearnError::file(path, format!("cannot read the weights: {e}")))?;
    let file: BTreeMap<String, Tensor> = raw.into_iter().collect();
    let vars = vs.variables();
    if let Some(name) = file.keys().find(|n| !vars.contains_key(*n)) {
        return Err(LearnError::file(path, format!("holds tensor `{name}`, which this model has not")));
    }
    let _g = tch::no_grad_guard();
    let mut left = Vec::new();
    for (name, mut v) in vars {
        let Some(t) = file.get(&name) else {
            if may_lack(&name) {
                left.push(name);
                continue;
            }
            return Err(LearnError::file(path, format!("tensor `{name}` is missing")));
        };
        if t.size() != v.size() {
            return Err(LearnError::file(path, format!("tensor `{name}` has shape {:?}, expected {:?}", t.size(), v.size())));
        }
        crate::policy::checkpoint::finite_or(path, &name, t)?;
        v.copy_(&t.to_kind(v.kind()));
    }
    Ok(left)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::EncoderConfig;

    /// A small DINO-CVA model, libtorch seeded with `seed` first, whose
    /// variables named by a prefix in `moved` are set to noise * 0.5 +
    /// `offset`, so LayerNorm, embeddings and zero-started projections matter.
    fn small_dino(seed: i64, config: HeadConfig, moved: &[&str], offset: f64) -> Model {
        tch::manual_seed(seed);
        let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
        let model = Model::new(ModelKind::DinoCva, Variant::Full, "small", config, src, Device::Cpu).unwrap();
        {
            let _g = tch::no_grad_guard();
            for (n, mut v) in model.vs().variables() {
                if moved.iter().any(|m| n.starts_with(m)) {
                    v.copy_(&(v.randn_like() * 0.5 + offset));
                }
            }
        }
        model
    }

    fn zero_grads(vs: &nn::VarStore) {
        for (_, v) in vs.variables() {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// Every variable's gradient, by name (those that have one).
    fn grads(vs: &nn::VarStore) -> BTreeMap<String, Tensor> {
        vs.variables().into_iter().filter(|(_, v)| v.grad().defined()).map(|(n, v)| (n, v.grad().copy())).collect()
    }

    #[test]
    fn a_relative_goal_model_reads_each_windows_newest_frame_as_the_policy_does() {
        let model = small_dino(4, HeadConfig { goal_query: true, goal_relative: true, ..HeadConfig::small() }, &["goal_proj"], 0.0);
        let Model::Dino { policy, .. } = &model else { unreachable!() };
        let c = policy.head.config.clone();
        let frames = Tensor::randn([12, c.tokens, c.dim], (Kind::Float, Device::Cpu));
        let idx: Vec<i64> = [0i64, 3].iter().flat_map(|&s| (0..c.seq_len).map(move |p| s + p)).collect();
        let idx = Tensor::from_slice(&idx).reshape([2, c.seq_len]);
        let b = Batch {
            frames: frames.shallow_clone(),
            idx: idx.shallow_clone(),
            states: Tensor::randn([2, c.seq_len, 3], (Kind::Float, Device::Cpu)),
            goal: Tensor::randn([2, c.dim], (Kind::Float, Device::Cpu)),
            goal_target: Tensor::zeros([2], (Kind::Int64, Device::Cpu)),
            goal_patches: None,
            frame_window: Vec::new(),
            target: Tensor::zeros([2, 3], (Kind::Float, Device::Cpu)),
        };
        let _g = tch::no_grad_guard();
        let y = model.forward(&b, false).unwrap();
        let gathered = frames.index_select(0, &idx.reshape([-1])).reshape([2, c.seq_len, c.tokens, c.dim]);
        let plain = policy.head.forward(&gathered, &b.states, &b.goal, false).unwrap();
        let diff = (&y - &plain).abs().max().double_value(&[]);
        assert!(diff < 1e-4, "training and policy forms differ by {diff}");
    }

    #[test]
    fn a_goal_target_model_reads_each_windows_target_as_the_policy_does_and_learns_its_vector() {
        let model = small_dino(7, HeadConfig { goal_query: true, goal_target: true, ..HeadConfig::small() }, &["goal_proj", "goal_target"], 0.0);
        let Model::Dino { policy, .. } = &model else { unreachable!() };
        let c = policy.head.config.clone();
        let frames = Tensor::randn([12, c.tokens, c.dim], (Kind::Float, Device::Cpu));
        let idx: Vec<i64> = [0i64, 3].iter().flat_map(|&s| (0..c.seq_len).map(move |p| s + p)).collect();
        let idx = Tensor::from_slice(&idx).reshape([2, c.seq_len]);
        let goal = Tensor::randn([2, c.dim], (Kind::Float, Device::Cpu));
        let batch = |targets: &[i64]| Batch {
            frames: frames.shallow_clone(),
            idx: idx.shallow_clone(),
            states: Tensor::randn([2, c.seq_len, 3], (Kind::Float, Device::Cpu)),
            goal: goal.shallow_clone(),
            goal_target: Tensor::from_slice(targets),
            goal_patches: None,
            frame_window: Vec::new(),
            target: Tensor::zeros([2, 3], (Kind::Float, Device::Cpu)),
        };
        let b = batch(&[2, 6]);
        let gathered = frames.index_select(0, &idx.reshape([-1])).reshape([2, c.seq_len, c.tokens, c.dim]);
        {
            let _g = tch::no_grad_guard();
            let y = model.forward(&b, false).unwrap();
            let plain = policy.head.forward_for(&gathered, &b.states, &b.goal, Some(&b.goal_target), false).unwrap();
            let diff = (&y - &plain).abs().max().double_value(&[]);
            assert!(diff < 1e-4, "training and policy forms differ by {diff}");
            // The same images under other names: other answers.
            let other = Batch { states: b.states.shallow_clone(), ..batch(&[0, 6]) };
            let y2 = model.forward(&other, false).unwrap();
            assert!((y.get(0) - y2.get(0)).abs().max().double_value(&[]) > 1e-6 && (y.get(1) - y2.get(1)).abs().max().double_value(&[]) == 0.0);
        }
        // The loss reaches the named targets' vectors only, through the
        // training kernel's deferred backward as through autograd's.
        zero_grads(&policy.head.vs);
        let (y, pass) = model.forward_train(&b).unwrap();
        pass.backward(&y.square().sum(Kind::Float)).unwrap();
        let g = grads(&policy.head.vs).remove("goal_target.weight").expect("a gradient for the target vectors");
        let per_target: Vec<f64> = (0..9).map(|t| g.get(t).abs().sum(Kind::Float).double_value(&[])).collect();
        assert!(per_target[2] > 0.0 && per_target[6] > 0.0, "{per_target:?}");
        assert!(per_target.iter().enumerate().all(|(t, &v)| t == 2 || t == 6 || v == 0.0), "{per_target:?}");
    }

    #[test]
    fn shared_frames_equal_the_plain_form_with_gradients() {
        // With the goal in the queries too, so that term is checked as well.
        let model = small_dino(3, HeadConfig { goal_query: true, ..HeadConfig::small() }, &["ln_f", "pos_", "goal_proj"], 0.5);
        let Model::Dino { policy, .. } = &model else { unreachable!() };
        let c = policy.head.config.clone();
        let frames = Tensor::randn([12, c.tokens, c.dim], (Kind::Float, Device::Cpu)) * 2.0 + 0.3;
        // Three windows: two neighbours and one elsewhere.
        let idx: Vec<i64> = [0i64, 1, 4].iter().flat_map(|&s| (0..c.seq_len).map(move |p| s + p)).collect();
        let idx = Tensor::from_slice(&idx).reshape([3, c.seq_len]);
        let states = Tensor::randn([3, c.seq_len, 3], (Kind::Float, Device::Cpu));
        let goal = Tensor::randn([3, c.dim], (Kind::Float, Device::Cpu));
        let shared = fused_shared(&policy.head.p, &c, &frames, &idx, &states, Some(&goal)).unwrap();
        let gathered = frames.index_select(0, &idx.reshape([-1])).reshape([3, c.seq_len, c.tokens, c.dim]);
        let plain = policy.head.fused(&gathered, &states, Some(&goal), false).unwrap();
        let diff = (&shared - &plain).abs().max().double_value(&[]);
        assert!(diff < 1e-4, "shared vs plain differ by {diff}");
        // Gradients agree too.
        let grad = |y: &Tensor| {
            zero_grads(&policy.head.vs);
            y.sum(Kind::Float).backward();
            policy.head.p.pos_f.grad().copy()
        };
        let g1 = grad(&fused_shared(&policy.head.p, &c, &frames, &idx, &states, Some(&goal)).unwrap());
        let g2 = grad(&policy.head.fused(&gathered, &states, Some(&goal), false).unwrap());
        let gd = (&g1 - &g2).abs().max().double_value(&[]);
        assert!(gd < 1e-3, "gradients differ by {gd}");
    }

    #[test]
    fn the_factored_kernel_equals_the_plain_form_with_every_gradient() {
        let config = HeadConfig { goal_query: true, positions: true, ..HeadConfig::small() };
        let model = small_dino(5, config, &["ln_f", "pos_", "goal_proj", "xattn.in_proj_bias"], 0.5);
        let Model::Dino { policy, .. } = &model else { unreachable!() };
        let c = policy.head.config.clone();
        let frames = Tensor::randn([14, c.tokens, c.dim], (Kind::Float, Device::Cpu)) * 2.0 + 0.3;
        // Four windows: neighbours, one elsewhere, one repeating its first frame (pre-roll).
        let mut idx: Vec<i64> = [0i64, 1, 5].iter().flat_map(|&s| (0..c.seq_len).map(move |p| s + p)).collect();
        idx.extend((0..c.seq_len).map(|p| (p - 3).max(0)));
        let idx = Tensor::from_slice(&idx).reshape([4, c.seq_len]);
        let states = Tensor::randn([4, c.seq_len, 6], (Kind::Float, Device::Cpu));
        let goal = Tensor::randn([4, c.dim], (Kind::Float, Device::Cpu));
        let weights = Tensor::randn([4, c.seq_len, c.dim], (Kind::Float, Device::Cpu));
        zero_grads(&policy.head.vs);
        let reference = fused_shared(&policy.head.p, &c, &frames, &idx, &states, Some(&goal)).unwrap();
        (&reference * &weights).sum(Kind::Float).backward();
        let want = grads(&policy.head.vs);
        zero_grads(&policy.head.vs);
        let (h, deferred) = fused_factored(&policy.head.p, &c, &frames, &idx, &states, Some(&goal), true).unwrap();
        let diff = (&h - &reference).abs().max().double_value(&[]);
        assert!(diff < 1e-4, "outputs differ by {diff}");
        Pass(deferred).backward(&(&h * &weights).sum(Kind::Float)).unwrap();
        let got = grads(&policy.head.vs);
        for name in ["pos_f", "pos_s", "xattn.in_proj_weight", "xattn.in_proj_bias", "xattn.out_proj.weight", "ln_f.weight", "ln_f.bias", "ln_s.weight", "state_proj.weight", "axis_proj.weight", "goal_proj.weight", "ln_x.weight"] {
            let (w, g) = (&want[name], got.get(name).unwrap_or_else(|| panic!("no gradient for {name}")));
            let scale = w.abs().max().double_value(&[]).max(1e-3);
            let d = (w - g).abs().max().double_value(&[]) / scale;
            assert!(d < 1e-3, "{name}: gradients differ by {d} of their largest");
        }
        // Without gradients (validation), no deferred pass, the same values.
        let _g = tch::no_grad_guard();
        let (h2, none) = fused_factored(&policy.head.p, &c, &frames, &idx, &states, Some(&goal), true).unwrap();
        assert!(none.is_none());
        assert!((&h2 - &reference).abs().max().double_value(&[]) < 1e-4);
    }

    #[test]
    fn a_goal_patches_model_equals_the_plain_head_and_its_kernel_gradients_reach_the_goal_projection() {
        let config = HeadConfig { goal_patches: true, positions: true, ..HeadConfig::small() };
        let model = small_dino(6, config, &["ln_f", "pos_", "goal_patch_proj"], 0.0);
        let Model::Dino { policy, .. } = &model else { unreachable!() };
        let c = policy.head.config.clone();
        let (n, opts) = (c.seq_len, (Kind::Float, Device::Cpu));
        // Two episodes: frames 0..9 (two neighbouring windows, goal 0) and 9..17 (goal 1).
        let frames = Tensor::randn([17, c.tokens, c.dim], opts);
        let idx: Vec<i64> = [0i64, 1, 9].iter().flat_map(|&s| (0..n).map(move |p| s + p)).collect();
        let idx = Tensor::from_slice(&idx).reshape([3, n]);
        let goals = Tensor::randn([2, c.tokens, c.dim], opts);
        let window_goal = Tensor::from_slice(&[0i64, 0, 1]);
        let frame_goal: Vec<i64> = (0..17).map(|f| if f < 9 { 0 } else { 1 }).collect();
        let per_window = goals.index_select(0, &window_goal);
        let b = Batch {
            frames: frames.shallow_clone(),
            idx: idx.shallow_clone(),
            states: Tensor::randn([3, n, 6], opts),
            goal: per_window.select(1, 0),
            goal_target: Tensor::zeros([3], (Kind::Int64, Device::Cpu)),
            goal_patches: Some(goals.index_select(0, &Tensor::from_slice(&frame_goal))),
            frame_window: Vec::new(),
            target: Tensor::zeros([3, 3], opts),
        };
        {
            let _g = tch::no_grad_guard();
            let gathered = frames.index_select(0, &idx.reshape([-1])).reshape([3, n, c.tokens, c.dim]);
            let plain = policy.head.forward(&gathered, &b.states, &per_window, false).unwrap();
            let d = (model.forward(&b, false).unwrap() - &plain).abs().max().double_value(&[]);
            assert!(d < 1e-4, "the batch's answers and the plain head's differ by {d}");
            // Without its goal images the batch is refused, not read goal-blind.
            let blind = Batch {
                goal_patches: None,
                frames: b.frames.shallow_clone(),
                idx: b.idx.shallow_clone(),
                states: b.states.shallow_clone(),
                goal: b.goal.shallow_clone(),
                goal_target: b.goal_target.shallow_clone(),
                frame_window: Vec::new(),
                target: b.target.shallow_clone(),
            };
            assert!(model.forward(&blind, false).is_err());
        }
        // The cross-attention's gradients, through the kernel and through
        // autograd, on frames that carry the goal term's graph (the fused
        // states, before the temporal encoder's dropout).
        let weights = Tensor::randn([3, n, c.dim], opts);
        let p = &policy.head.p;
        let grads_through = |kernel: bool| -> BTreeMap<String, Tensor> {
            zero_grads(&policy.head.vs);
            let gp = b.goal_patches.as_ref().unwrap();
            let with_goal = head::frame_tokens(p, &b.frames) + head::goal_patch_term(p, gp).unwrap();
            if kernel {
                let (h, deferred) = fused_factored(p, &c, &with_goal, &b.idx, &b.states, None, true).unwrap();
                Pass(deferred).backward(&(&h * &weights).sum(Kind::Float)).unwrap();
            } else {
                (fused_shared(p, &c, &with_goal, &b.idx, &b.states, None).unwrap() * &weights).sum(Kind::Float).backward();
            }
            grads(&policy.head.vs)
        };
        let (want, got) = (grads_through(false), grads_through(true));
        for name in ["goal_patch_proj.weight", "goal_patch_proj.bias", "xattn.in_proj_weight", "ln_f.weight", "pos_f"] {
            let (w, g) = (&want[name], got.get(name).unwrap_or_else(|| panic!("no gradient for {name}")));
            let scale = w.abs().max().double_value(&[]);
            assert!(scale > 1e-6, "{name}: no gradient through autograd");
            let d = (w - g).abs().max().double_value(&[]) / scale;
            assert!(d < 1e-3, "{name}: the kernel's gradients differ from autograd's by {d} of their largest");
        }
    }

    #[test]
    fn lstm_checkpoint_round_trips_with_pytorch_names() {
        let dir = tempfile::tempdir().unwrap();
        let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
        let m = Model::new(ModelKind::Lstm, Variant::Full, "small", HeadConfig::small(), src, Device::Cpu).unwrap();
        m.save(dir.path()).unwrap();
        let names: Vec<String> = Tensor::read_safetensors(dir.path().join(WEIGHTS_NAME)).unwrap().into_iter().map(|(n, _)| n).collect();
        for n in ["lstm.weight_ih_l0", "lstm.weight_hh_l1", "lstm.bias_ih_l0", "fc.weight", "fc.bias"] {
            assert!(names.iter().any(|x| x == n), "{n} missing from {names:?}");
        }
        let q = Model::load(dir.path(), Device::Cpu).unwrap();
        assert_eq!(q.kind(), ModelKind::Lstm);
        let s = Tensor::randn([2, 8, 3], (Kind::Float, Device::Cpu));
        let b = Batch {
            frames: Tensor::zeros([0], (Kind::Float, Device::Cpu)),
            idx: Tensor::zeros([2, 8], (Kind::Int64, Device::Cpu)),
            states: s,
            goal: Tensor::zeros([2, 1], (Kind::Float, Device::Cpu)),
            goal_target: Tensor::zeros([2], (Kind::Int64, Device::Cpu)),
            goal_patches: None,
            frame_window: Vec::new(),
            target: Tensor::zeros([2, 3], (Kind::Float, Device::Cpu)),
        };
        let _g = tch::no_grad_guard();
        let d = (m.forward(&b, false).unwrap() - q.forward(&b, false).unwrap()).abs().max().double_value(&[]);
        assert_eq!(d, 0.0);
    }
}
