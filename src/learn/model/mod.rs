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

mod fused;
#[cfg(test)]
mod tests;

pub use fused::*;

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
