//! A perception that learns the way (issue 41, item 3), trained on the
//! simulator's labels of every frame (`sim::truth`).
//!
//! A small CNN reads the camera frame and the goal image together, stacked
//! channel on channel (so the goal joins the frame pixel by pixel, patch by
//! patch), and predicts what the ceiling's tokens carry: the 16 features of
//! `FrameTruth::features` (the tip's pixel and heading, the route's next
//! bifurcation: how far, where, which way the branch to the goal turns; the
//! target's pixel) and, per patch of a g x g grid, the tip's, the
//! bifurcation's and the target's heat and the lumen. Its output is laid out
//! as the ground-truth tokens are (`TruthView::tokens`), so a head trained on
//! the truth (the ceiling) drives on it unchanged, and a head can be trained
//! on its cached predictions (two stages: perception on the labels first,
//! then frozen under the head, as the paper trains on DINOv2).
//!
//! Weight names are module paths (`c1.weight`, `patch.bias`, `fc2.weight`).

use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};

use super::{LearnError, Result};
use crate::record::{EpisodeInfo, EpisodeReader, Item};
use crate::rig::Frame;
use crate::sim::truth::{FEATURES, MIN_DIM, PATCH_CHANNELS, TruthReplay};

mod sheet;
#[cfg(test)]
mod tests;
mod training;

pub use sheet::*;
pub use training::*;

pub const WEIGHTS_NAME: &str = "perception.safetensors";

pub const TOML_NAME: &str = "perception.toml";

/// The layout of the tokens it predicts: `EncoderSource::Truth`'s.
pub const VERSION: u32 = crate::policy::encoder::TRUTH_VERSION;

/// The network's shape.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerceptionConfig {
    /// Frames and goals are resized to size x size pixels (a multiple of 8).
    pub size: i64,
    /// The first layer's channels (later layers have 2x and 3x).
    pub channels: i64,
    /// The patch grid (the tokens' g: 1 + g*g tokens).
    pub grid: i64,
    /// The feature head's hidden width.
    pub hidden: i64,
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        Self { size: 64, channels: 32, grid: 8, hidden: 256 }
    }
}

impl PerceptionConfig {
    fn check(&self) -> std::result::Result<(), String> {
        if !(16..=256).contains(&self.size) || self.size % 8 != 0 {
            return Err(format!("size {} should be a multiple of 8 from 16 to 256", self.size));
        }
        if !(4..=128).contains(&self.channels) || !(1..=32).contains(&self.grid) || !(8..=4096).contains(&self.hidden) {
            return Err("channels 4-128, grid 1-32 and hidden 8-4096".into());
        }
        if (self.size / 8) % self.grid != 0 && self.grid % (self.size / 8) != 0 {
            return Err(format!("grid {} should divide the last map's {} (size / 8)", self.grid, self.size / 8));
        }
        Ok(())
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PerceptionToml {
    format: u32,
    version: u32,
    config: PerceptionConfig,
    /// What it was trained on, and how well it did (for `inspect` and the notes).
    #[serde(default)]
    metrics: std::collections::BTreeMap<String, f64>,
    /// The simulated anatomies whose frames trained it (empty: not recorded).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    trained_on: Vec<u64>,
}

pub struct Perception {
    pub config: PerceptionConfig,
    pub metrics: std::collections::BTreeMap<String, f64>,
    /// The simulated anatomies whose frames trained it (empty: not recorded,
    /// or a real rig's frames only). Its tokens of these are cleaner than of
    /// any other, so what is measured on them is in-sample (manual/results.md,
    /// s100 and x100).
    pub trained_on: Vec<u64>,
    vs: nn::VarStore,
    c1: nn::Conv2D,
    c2: nn::Conv2D,
    c3: nn::Conv2D,
    c4: nn::Conv2D,
    c5: nn::Conv2D,
    patch: nn::Conv2D,
    fc1: nn::Linear,
    fc2: nn::Linear,
}

impl std::fmt::Debug for Perception {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Perception({:?})", self.config)
    }
}

/// A picture at the network's size, packed RGB (HWC): training and seeing resize alike.
fn resized(f: &Frame, size: i64) -> Vec<u8> {
    let s = size as u32;
    image::imageops::resize(&f.to_image(), s, s, image::imageops::FilterType::Triangle).into_raw()
}

fn conv(p: nn::Path, i: i64, o: i64, stride: i64) -> nn::Conv2D {
    nn::conv2d(p, i, o, 3, nn::ConvConfig { stride, padding: 1, ..Default::default() })
}

impl Perception {
    pub fn new(config: PerceptionConfig, device: Device) -> Result<Self> {
        config.check().map_err(LearnError::Input)?;
        let vs = nn::VarStore::new(device);
        let r = vs.root();
        let (a, b, c) = (config.channels, config.channels * 2, config.channels * 3);
        let m = config.size / 8;
        Ok(Self {
            config,
            metrics: Default::default(),
            trained_on: Vec::new(),
            c1: conv(&r / "c1", 6, a, 2),
            c2: conv(&r / "c2", a, b, 2),
            c3: conv(&r / "c3", b, b, 1),
            c4: conv(&r / "c4", b, c, 2),
            c5: conv(&r / "c5", c, c, 1),
            patch: nn::conv2d(&r / "patch", c, PATCH_CHANNELS as i64, 1, Default::default()),
            fc1: nn::linear(&r / "fc1", c * m * m, config.hidden, Default::default()),
            fc2: nn::linear(&r / "fc2", config.hidden, FEATURES as i64, Default::default()),
            vs,
        })
    }

    /// The features [B, 16] and the patch channels [B, 4, g, g] of a batch
    /// of stacked frame and goal [B, 6, S, S] (0..1).
    fn forward(&self, x: &Tensor) -> (Tensor, Tensor) {
        let x = x - 0.5;
        let h = self.c1.forward(&x).relu();
        let h = self.c2.forward(&h).relu();
        let h = self.c3.forward(&h).relu();
        let h = self.c4.forward(&h).relu();
        let h = self.c5.forward(&h).relu();
        let g = self.config.grid;
        let p = self.patch.forward(&h).adaptive_avg_pool2d([g, g]);
        let f = self.fc2.forward(&self.fc1.forward(&h.flatten(1, -1)).relu());
        (f, p)
    }

    /// A frame and its goal as the network's input [6, S, S], uint8.
    pub fn input(&self, frame: &Frame, goal: &Frame) -> Tensor {
        let s = self.config.size;
        let small = |f: &Frame| Tensor::from_slice(&resized(f, s)).view([s, s, 3]).permute([2, 0, 1]);
        Tensor::cat(&[small(frame), small(goal)], 0)
    }

    /// The tokens [1 + g*g, dim] in the ground truth's layout for a batch
    /// of inputs [B, 6, S, S] (uint8): [B, 1 + g*g, dim].
    pub fn tokens_of(&self, x: &Tensor, dim: i64) -> Tensor {
        let _g = tch::no_grad_guard();
        let x = x.to_device(self.vs.device()).to_kind(Kind::Float) / 255.0;
        let (f, p) = self.forward(&x);
        let f = Self::as_truth_takes(&f);
        // The heats lie in 0..1 and the lumen in -1..1, as the truth's; far
        // from the tip a heat is 0 and outside every vessel the lumen -1,
        // exactly, as the head saw them (a patch's spread can be the floor's).
        let heat = p.narrow(1, 0, 3).clamp(0.0, 1.0);
        let heat = heat.where_self(&heat.ge(0.05), &Tensor::zeros_like(&heat));
        let lumen = p.narrow(1, 3, 1).clamp(-1.0, 1.0);
        let lumen = lumen.where_self(&lumen.gt(-0.9), &Tensor::full_like(&lumen, -1.0));
        let p = Tensor::cat(&[heat, lumen], 1);
        let b = f.size()[0];
        let g = self.config.grid;
        let feats = f.unsqueeze(1).expand([b, 1 + g * g, FEATURES as i64], false);
        let patches = Tensor::cat(&[Tensor::zeros([b, PATCH_CHANNELS as i64, 1], (Kind::Float, f.device())), p.flatten(2, -1)], 2).transpose(1, 2);
        let pad = Tensor::zeros([b, 1 + g * g, dim - MIN_DIM], (Kind::Float, f.device()));
        Tensor::cat(&[feats, patches, pad], 2).to_device(Device::Cpu)
    }

    /// The predicted features as the truth takes them: each in its range,
    /// and the two yes-or-no ones (on the route: -1 or 1; past the last
    /// bifurcation: 0 or 1) decided. A head trained on the truth saw only
    /// those values: "on the route" was 1 in every demonstration, so its
    /// normalisation has the floor's spread (0.02), and a prediction of 0.9
    /// read as five spreads off: the head proposed 44 mm/s and handed back.
    fn as_truth_takes(f: &Tensor) -> Tensor {
        let f = f.clamp(-1.0, 1.0);
        let on_route = f.narrow(1, 4, 1).sign();
        let on_route = on_route.where_self(&on_route.ne(0.0), &Tensor::ones_like(&on_route));
        let past_last = f.narrow(1, 6, 1).gt(0.5).to_kind(Kind::Float);
        let to_target = f.narrow(1, 15, 1).clamp(0.0, 1.0);
        Tensor::cat(&[f.narrow(1, 0, 4), on_route, f.narrow(1, 5, 1), past_last, f.narrow(1, 7, 8), to_target], 1)
    }

    /// One frame's tokens, as `TruthView::tokens` gives them (flat, [P * dim]).
    pub fn tokens(&self, frame: &Frame, goal: &Frame, tokens: i64, dim: i64) -> Result<Vec<f32>> {
        let g = self.config.grid;
        if tokens != 1 + g * g || dim < MIN_DIM {
            return Err(LearnError::Input(format!("this perception gives 1 + {g}x{g} tokens of at least {MIN_DIM}; the policy asks {tokens} of {dim}")));
        }
        let t = self.tokens_of(&self.input(frame, goal).unsqueeze(0), dim).contiguous().view([-1]);
        Vec::<f32>::try_from(&t).map_err(LearnError::from)
    }

    /// The seer a policy with `[encoder] seen_by` needs in the real-time
    /// engine (None for a policy that reads its own encoder's tokens).
    pub fn seer_for(policy: &crate::policy::Policy) -> Result<Option<Box<dyn crate::policy::engine::Seer>>> {
        match policy.toml.encoder.seen_by() {
            Some(dir) => Ok(Some(Box::new(Perception::load(dir, Device::Cpu)?))),
            None => Ok(None),
        }
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| LearnError::write(dir, format!("cannot create the folder: {e}")))?;
        let weights = dir.join(WEIGHTS_NAME);
        let vars: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        crate::atomic::write_with(&weights, |tmp| Tensor::write_safetensors(&vars, tmp)).map_err(|e| LearnError::write(&weights, e.to_string()))?;
        let toml = PerceptionToml { format: 1, version: VERSION, config: self.config, metrics: self.metrics.clone(), trained_on: self.trained_on.clone() };
        let text = toml::to_string_pretty(&toml).map_err(|e| LearnError::file(dir.join(TOML_NAME), e.to_string()))?;
        super::write_file(&dir.join(TOML_NAME), text)
    }

    /// `perception.toml`, checked: its layout this build's, its shape one it builds.
    fn read_toml(dir: &Path) -> Result<PerceptionToml> {
        let toml_path = dir.join(TOML_NAME);
        let text = crate::files::read_to_string(&toml_path).map_err(|e| LearnError::file(&toml_path, format!("cannot read it ({e}); give a folder `cathnav train-perception --out` wrote")))?;
        let t: PerceptionToml = toml::from_str(&text).map_err(|e| LearnError::file(&toml_path, e.to_string()))?;
        if t.version != VERSION {
            return Err(LearnError::file(&toml_path, format!("its tokens are layout {}, this build reads {VERSION}; train it again", t.version)));
        }
        t.config.check().map_err(|e| LearnError::file(&toml_path, e))?;
        Ok(t)
    }

    /// The anatomies that trained the perception in `dir` (`trained_on`),
    /// read without its weights.
    pub fn trained_on_of(dir: &Path) -> Result<Vec<u64>> {
        Ok(Self::read_toml(dir)?.trained_on)
    }

    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        let t = Self::read_toml(dir)?;
        let mut p = Self::new(t.config, device)?;
        p.metrics = t.metrics;
        p.trained_on = t.trained_on;
        let weights = dir.join(WEIGHTS_NAME);
        p.vs.load(&weights).map_err(|e| LearnError::file(&weights, format!("does not load: {e}")))?;
        for (name, v) in p.vs.variables() {
            if !bool::try_from(v.isfinite().all()).unwrap_or(false) {
                return Err(LearnError::file(&weights, format!("{name} holds a value that is not finite")));
            }
        }
        Ok(p)
    }
}

/// Of `anatomies`, those in `trained_on` (a perception's, sorted), sorted
/// and each once. None where it does not record what trained it.
pub fn trained_among(trained_on: &[u64], anatomies: &[u64]) -> Option<Vec<u64>> {
    if trained_on.is_empty() {
        return None;
    }
    let mut both: Vec<u64> = anatomies.iter().copied().filter(|a| trained_on.binary_search(a).is_ok()).collect();
    both.sort_unstable();
    both.dedup();
    Some(both)
}

/// Anatomies as ranges: `0..29, 100..169`.
pub fn ranges(anatomies: &[u64]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut it = anatomies.iter().copied().peekable();
    while let Some(a) = it.next() {
        let mut b = a;
        while it.peek() == Some(&(b + 1)) {
            b += 1;
            it.next();
        }
        out.push(if a == b { a.to_string() } else { format!("{a}..{b}") });
    }
    out.join(", ")
}

impl crate::policy::engine::Seer for Perception {
    fn see(&self, frame: &Frame, goal: &Frame, tokens: i64, dim: i64) -> std::result::Result<Vec<f32>, String> {
        self.tokens(frame, goal, tokens, dim).map_err(|e| e.to_string())
    }
}
