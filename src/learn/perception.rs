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

/// Frames with their labels, for training and validation.
pub struct Samples {
    /// [N, 3, S, S] uint8.
    frames: Tensor,
    /// [E, 3, S, S] uint8: each episode's goal image (its last frame).
    goals: Tensor,
    /// The episode of each frame.
    episode: Vec<i64>,
    /// [N, 16].
    features: Tensor,
    /// [N, 4, g, g].
    patches: Tensor,
    pub anatomies: Vec<u64>,
}

impl Samples {
    pub fn len(&self) -> usize {
        self.episode.len()
    }
    pub fn is_empty(&self) -> bool {
        self.episode.is_empty()
    }
    fn batch(&self, idx: &[i64]) -> (Tensor, Tensor, Tensor) {
        let i = Tensor::from_slice(idx);
        let e = Tensor::from_slice(&idx.iter().map(|&k| self.episode[k as usize]).collect::<Vec<_>>());
        let x = Tensor::cat(&[self.frames.index_select(0, &i), self.goals.index_select(0, &e)], 1);
        (x, self.features.index_select(0, &i), self.patches.index_select(0, &i))
    }
}

/// Reads every `frame_step`-th frame of simulated episodes, its goal image
/// and the simulator's truth of it (derived from the recorded ticks).
pub fn samples(episodes: &[&EpisodeInfo], config: PerceptionConfig, frame_step: u64, progress: &mut dyn FnMut(usize, usize)) -> Result<Samples> {
    let (s, g) = (config.size as u32, config.grid);
    let small = |f: &Frame| resized(f, config.size);
    let (mut frames, mut goals, mut episode, mut feats, mut patches, mut anatomies) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let p = 1 + g * g;
    let d = MIN_DIM;
    let take = |tok: &[f32], feats: &mut Vec<f32>, patches: &mut Vec<f32>| {
        feats.extend_from_slice(&tok[..FEATURES]);
        for c in 0..PATCH_CHANNELS {
            for k in 0..(g * g) as usize {
                patches.push(tok[(k + 1) * d as usize + FEATURES + c]);
            }
        }
    };
    for (n, info) in episodes.iter().enumerate() {
        progress(n, episodes.len());
        if info.meta.source != "simulator" {
            return Err(LearnError::file(&info.path, format!("was recorded on {}, not the simulated rig: a perception learns from the simulator's labels", info.meta.source)));
        }
        let mut truth = TruthReplay::new(&info.meta.config_json, info.meta.seed, info.meta.scenario).map_err(|e| LearnError::file(&info.path, e))?;
        let mut r = EpisodeReader::open(&info.path)?;
        let (mut read, mut awaiting, mut last): (u64, Option<Vec<u8>>, Option<crate::record::EncodedFrame>) = (0, None, None);
        let ep = goals.len() as i64 / (3 * s as i64 * s as i64);
        while let Some(item) = r.next_item() {
            match item? {
                Item::Frame(f) => {
                    read += 1;
                    // Decoded only if kept, or (at the end) the last: the goal image.
                    if (read - 1).is_multiple_of(frame_step) {
                        awaiting = Some(small(&f.decode(r.path(), r.meta())?));
                    }
                    last = Some(f);
                }
                Item::Tick(t) => {
                    // A frame's truth is its following tick's (the positions it shows).
                    truth.follow(t.positions);
                    if let Some(px) = awaiting.take() {
                        let tok = truth.tokens(p, d).map_err(|e| LearnError::file(&info.path, e))?;
                        take(&tok, &mut feats, &mut patches);
                        frames.extend(px);
                        episode.push(ep);
                    }
                }
                _ => {}
            }
        }
        let Some(goal) = last else { continue };
        let goal = goal.decode(r.path(), r.meta())?;
        if let Some(px) = awaiting.take() {
            let tok = truth.tokens(p, d).map_err(|e| LearnError::file(&info.path, e))?;
            take(&tok, &mut feats, &mut patches);
            frames.extend(px);
            episode.push(ep);
        }
        // The goal image in the HWC order the frames have; permuted below.
        goals.extend(small(&goal));
        anatomies.push(info.meta.anatomy().unwrap_or(0));
    }
    progress(episodes.len(), episodes.len());
    let (n, e, s) = (episode.len() as i64, anatomies.len() as i64, s as i64);
    let hwc = |v: Vec<u8>, k: i64| Tensor::from_slice(&v).view([k, s, s, 3]).permute([0, 3, 1, 2]).contiguous();
    Ok(Samples { frames: hwc(frames, n), goals: hwc(goals, e), episode, features: Tensor::from_slice(&feats).view([n, FEATURES as i64]), patches: Tensor::from_slice(&patches).view([n, PATCH_CHANNELS as i64, g, g]), anatomies })
}

/// How to train it.
#[derive(Clone, Copy, Debug)]
pub struct PerceptionTraining {
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    /// Random shift augmentation, pixels either way (0: none); the pixel
    /// labels shift with the picture.
    pub shift: i64,
    /// The patch channels' weight in the loss beside the features'.
    pub patch_weight: f64,
    pub choose_by: ChooseBy,
}

/// What chooses the epoch a training keeps, on the validation set.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum ChooseBy {
    /// Features and patches, weighed as in the loss.
    #[default]
    All,
    /// The features alone.
    Features,
}

/// How well it sees, on a set it did not train on.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Seen {
    /// R2 of each of the 16 features.
    pub r2: Vec<f64>,
    pub feature_mse: f64,
    pub patch_mse: f64,
}

/// Names of the 16 features, for tables (`FrameTruth::features`' order).
pub const FEATURE_NAMES: [&str; FEATURES] = [
    "tip x",
    "tip y",
    "heading x",
    "heading y",
    "on route",
    "next bifurcation (mm along the route)",
    "past the last bifurcation",
    "bifurcation dx",
    "bifurcation dy",
    "branch turn cos",
    "branch turn sin",
    "branch from heading sin",
    "branch elevation",
    "target dx",
    "target dy",
    "to target (mm)",
];

pub fn evaluate(p: &Perception, set: &Samples, batch: usize) -> Result<Seen> {
    let _g = tch::no_grad_guard();
    let n = set.len();
    let (mut fs, mut ps, mut ts, mut tp) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let idx: Vec<i64> = (0..n as i64).collect();
    for chunk in idx.chunks(batch.max(1)) {
        let (x, f, pt) = set.batch(chunk);
        let (pf, pp) = p.forward(&(x.to_device(p.vs.device()).to_kind(Kind::Float) / 255.0));
        fs.push(pf.to_device(Device::Cpu));
        ps.push(pp.to_device(Device::Cpu));
        ts.push(f);
        tp.push(pt);
    }
    if fs.is_empty() {
        return Ok(Seen::default());
    }
    let (pf, pp, tf, tpp) = (Tensor::cat(&fs, 0), Tensor::cat(&ps, 0), Tensor::cat(&ts, 0), Tensor::cat(&tp, 0));
    let sse = (&pf - &tf).square().sum_dim_intlist([0i64].as_slice(), false, Kind::Double);
    let sst = (&tf - tf.mean_dim([0i64].as_slice(), true, Kind::Float)).square().sum_dim_intlist([0i64].as_slice(), false, Kind::Double);
    let sse: Vec<f64> = Vec::try_from(&sse)?;
    let sst: Vec<f64> = Vec::try_from(&sst)?;
    let r2 = sse.iter().zip(&sst).map(|(e, t)| if *t > 1e-9 { 1.0 - e / t } else { f64::NAN }).collect();
    Ok(Seen { r2, feature_mse: f64::try_from((&pf - &tf).square().mean(Kind::Float))?, patch_mse: f64::try_from((&pp - &tpp).square().mean(Kind::Float))? })
}

/// Shifts a batch's pictures by up to `shift` pixels (the same for the
/// frame and its goal, so where the goal lies from the tip is unchanged),
/// and the labels that are pixels with them.
fn shifted(x: &Tensor, f: &Tensor, shift: i64, size: i64, rng: &mut impl rand::Rng) -> (Tensor, Tensor) {
    if shift == 0 {
        return (x.shallow_clone(), f.shallow_clone());
    }
    let (dx, dy) = (rng.random_range(-shift..=shift), rng.random_range(-shift..=shift));
    let padded = x.pad([shift, shift, shift, shift], "replicate", None);
    let x = padded.narrow(3, shift - dx, size).narrow(2, shift - dy, size);
    let f = f.copy();
    // Features 0 and 1 are the tip's pixel over the picture's size.
    let _ = f.narrow(1, 0, 1).g_add_scalar_(dx as f64 / size as f64);
    let _ = f.narrow(1, 1, 1).g_add_scalar_(dy as f64 / size as f64);
    (x, f)
}

/// Trains a perception on `train`, keeping the epoch that sees `val` best.
pub fn train(train: &Samples, val: &Samples, config: PerceptionConfig, o: PerceptionTraining, device: Device, log: &mut dyn FnMut(String)) -> Result<(Perception, Seen)> {
    use rand::seq::SliceRandom;
    use rand::{SeedableRng, rngs::StdRng};
    if train.is_empty() || val.is_empty() {
        return Err(LearnError::Input("a perception needs frames to train on and to validate on".into()));
    }
    tch::manual_seed(o.seed as i64);
    let mut rng = StdRng::seed_from_u64(o.seed);
    let p = Perception::new(config, device)?;
    let mut opt = nn::Adam::default().build(&p.vs, o.lr)?;
    // The best epoch: its score, what it saw, a copy of its weights.
    type Best = (f64, Seen, Vec<(String, Tensor)>);
    let mut best: Option<Best> = None;
    let mut order: Vec<i64> = (0..train.len() as i64).collect();
    for epoch in 0..o.epochs {
        let t0 = std::time::Instant::now();
        order.shuffle(&mut rng);
        let lr = super::adam::cosine_lr(o.lr, epoch, o.epochs);
        opt.set_lr(lr);
        let (mut sum, mut count) = (0.0, 0usize);
        for chunk in order.chunks(o.batch.max(1)) {
            let (x, f, pt) = train.batch(chunk);
            let (x, f) = shifted(&x, &f, o.shift, config.size, &mut rng);
            let x = x.to_device(device).to_kind(Kind::Float) / 255.0;
            let (pf, pp) = p.forward(&x);
            let loss = (pf - f.to_device(device)).square().mean(Kind::Float) + (pp - pt.to_device(device)).square().mean(Kind::Float) * o.patch_weight;
            opt.backward_step(&loss);
            sum += f64::try_from(&loss)? * chunk.len() as f64;
            count += chunk.len();
        }
        let seen = evaluate(&p, val, 256)?;
        let score = match o.choose_by {
            ChooseBy::All => seen.feature_mse + o.patch_weight * seen.patch_mse,
            ChooseBy::Features => seen.feature_mse,
        };
        let secs = t0.elapsed().as_secs_f64();
        log(format!(
            "epoch {:>2}/{}  train loss {:.5}  val features MSE {:.5}  patches MSE {:.5}  R2 next bifurcation {:.3}  branch turn sin {:.3}  tip x {:.3}  ({:.0} frames/s)",
            epoch + 1,
            o.epochs,
            sum / count.max(1) as f64,
            seen.feature_mse,
            seen.patch_mse,
            seen.r2.get(5).copied().unwrap_or(f64::NAN),
            seen.r2.get(10).copied().unwrap_or(f64::NAN),
            seen.r2.first().copied().unwrap_or(f64::NAN),
            count as f64 / secs.max(1e-9)
        ));
        if !score.is_finite() {
            return Err(LearnError::Input(format!("the validation loss is {score} after epoch {}: lower --lr", epoch + 1)));
        }
        if best.as_ref().is_none_or(|(b, _, _)| score < *b) {
            let copy = p.vs.variables().into_iter().map(|(k, v)| (k, v.copy())).collect();
            best = Some((score, seen, copy));
        }
    }
    let (mut p, seen) = match best {
        Some((_, seen, vars)) => {
            let mut p = p;
            tch::no_grad(|| {
                for (k, v) in p.vs.variables() {
                    if let Some((_, b)) = vars.iter().find(|(n, _)| *n == k) {
                        let mut v = v;
                        v.copy_(b);
                    }
                }
            });
            p.metrics.clear();
            (p, seen)
        }
        None => return Err(LearnError::Input("no epoch ran".into())),
    };
    for (name, r2) in FEATURE_NAMES.iter().zip(&seen.r2) {
        p.metrics.insert(format!("val_r2 {name}"), *r2);
    }
    p.metrics.insert("val_feature_mse".into(), seen.feature_mse);
    p.metrics.insert("val_patch_mse".into(), seen.patch_mse);
    Ok((p, seen))
}

/// The report's table of R2 per feature.
pub fn markdown(title: &str, seen: &Seen) -> String {
    let mut md = format!("{title}\n\n| Feature | R2 |\n|---|---:|\n");
    for (name, r2) in FEATURE_NAMES.iter().zip(&seen.r2) {
        md += &format!("| {name} | {r2:.3} |\n");
    }
    md += &format!("\nFeatures MSE {:.5}; patch channels (tip, bifurcation, target heat; lumen) MSE {:.5}\n", seen.feature_mse, seen.patch_mse);
    md
}

/// One frame's picture for the sheet: the frame with the truth (green) and
/// the perception's prediction (magenta) drawn over it: the tip (a ring)
/// and its heading (a line), the route's next bifurcation (a square), the
/// target (a cross); a bar along the bottom shows the distance to the next
/// bifurcation (true above, predicted below, 60 mm full width).
fn drawn(frame: &Frame, truth: &[f32], seen: &[f32]) -> image::RgbImage {
    let mut img = frame.to_image();
    let (w, h) = (img.width() as f64, img.height() as f64);
    let put = |img: &mut image::RgbImage, x: f64, y: f64, c: [u8; 3]| {
        if x >= 0.0 && y >= 0.0 && x < w && y < h {
            img.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    };
    for (f, c) in [(truth, [40u8, 230, 60]), (seen, [240u8, 40, 220])] {
        let (tx, ty) = (f[0] as f64 * w, f[1] as f64 * h);
        for k in 0..48 {
            let a = k as f64 / 48.0 * std::f64::consts::TAU;
            for r in [5.0, 6.0] {
                put(&mut img, tx + r * a.cos(), ty + r * a.sin(), c);
            }
        }
        for k in 0..14 {
            put(&mut img, tx + f[2] as f64 * (6.0 + k as f64), ty + f[3] as f64 * (6.0 + k as f64), c);
        }
        if f[6] < 0.5 {
            let (bx, by) = (tx + f[7] as f64 * w / 4.0, ty + f[8] as f64 * h / 4.0);
            for k in -4..=4 {
                for (dx, dy) in [(k as f64, -4.0), (k as f64, 4.0), (-4.0, k as f64), (4.0, k as f64)] {
                    put(&mut img, bx + dx, by + dy, c);
                }
            }
        }
        let (gx, gy) = (tx + f[13] as f64 * w / 2.0, ty + f[14] as f64 * h / 2.0);
        for k in -5..=5 {
            put(&mut img, gx + k as f64, gy + k as f64, c);
            put(&mut img, gx + k as f64, gy - k as f64, c);
        }
    }
    for (row, f, c) in [(h - 8.0, truth, [40u8, 230, 60]), (h - 4.0, seen, [240u8, 40, 220])] {
        let len = ((f[5] as f64).clamp(0.0, 1.0) * w).round();
        for x in 0..len as i64 {
            for dy in 0..3 {
                put(&mut img, x as f64, row + dy as f64, c);
            }
        }
    }
    img
}

/// A sheet of `per_episode` frames (evenly through each episode) of the
/// given episodes: what the perception sees beside the truth (`drawn`),
/// four across.
pub fn sheet(episodes: &[&EpisodeInfo], p: &Perception, per_episode: usize) -> Result<image::RgbImage> {
    let g = p.config.grid;
    let (tokens, dim) = (1 + g * g, MIN_DIM);
    let mut tiles = Vec::new();
    for info in episodes {
        let mut truth = TruthReplay::new(&info.meta.config_json, info.meta.seed, info.meta.scenario).map_err(|e| LearnError::file(&info.path, e))?;
        let mut r = EpisodeReader::open(&info.path)?;
        // Two passes: the goal (the last frame) first, then the frames.
        let mut goal = None;
        let mut frames = 0usize;
        while let Some(item) = r.next_item() {
            if let Item::Frame(f) = item? {
                frames += 1;
                goal = Some(f);
            }
        }
        let Some(goal) = goal else { continue };
        let goal = goal.decode(r.path(), r.meta())?;
        let picks: Vec<usize> = (0..per_episode).map(|i| (i * 2 + 1) * frames / (per_episode * 2)).collect();
        let mut r = EpisodeReader::open(&info.path)?;
        let (mut read, mut awaiting) = (0usize, None::<Frame>);
        while let Some(item) = r.next_item() {
            match item? {
                Item::Frame(f) => {
                    read += 1;
                    if picks.contains(&(read - 1)) {
                        awaiting = Some(f.decode(r.path(), r.meta())?);
                    }
                }
                Item::Tick(t) => {
                    truth.follow(t.positions);
                    if let Some(frame) = awaiting.take() {
                        let want = truth.tokens(tokens, dim).map_err(|e| LearnError::file(&info.path, e))?;
                        let got = p.tokens(&frame, &goal, tokens, dim)?;
                        tiles.push(drawn(&frame, &want[..FEATURES], &got[..FEATURES]));
                    }
                }
                _ => {}
            }
        }
    }
    let Some(first) = tiles.first() else { return Err(LearnError::Input("no frame to draw".into())) };
    let (tw, th) = (first.width(), first.height());
    let across = tiles.len().min(4) as u32;
    let rows = tiles.len().div_ceil(4) as u32;
    let mut out = image::RgbImage::from_pixel(across * (tw + 4), rows * (th + 4), image::Rgb([255, 255, 255]));
    for (i, t) in tiles.iter().enumerate() {
        let (x, y) = ((i as u32 % 4) * (tw + 4), (i as u32 / 4) * (th + 4));
        image::imageops::overlay(&mut out, t, i64::from(x), i64::from(y));
    }
    Ok(out)
}

impl crate::policy::engine::Seer for Perception {
    fn see(&self, frame: &Frame, goal: &Frame, tokens: i64, dim: i64) -> std::result::Result<Vec<f32>, String> {
        self.tokens(frame, goal, tokens, dim).map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// cathnav's perception is PyTorch's (`scripts/reference/perception_reference.py`):
    /// the same weight names, the raw features and patch channels, and the
    /// tokens a head reads (the ranges and snaps of `tokens_of`) to 1e-4.
    #[test]
    fn matches_the_pytorch_reference() {
        let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
        let mut p = Perception::new(PerceptionConfig { size: 32, channels: 4, grid: 4, hidden: 16 }, Device::Cpu).unwrap();
        p.vs.load(fixtures.join("perception_small.safetensors")).unwrap();
        let io: std::collections::BTreeMap<String, Tensor> = Tensor::read_safetensors(fixtures.join("perception_io.safetensors")).unwrap().into_iter().collect();
        let diff = |a: &Tensor, b: &Tensor| {
            assert_eq!(a.size(), b.size());
            (a - b).abs().max().double_value(&[])
        };
        let x = &io["input"];
        let (f, patches) = p.forward(&(x.to_kind(Kind::Float) / 255.0));
        assert!(diff(&f, &io["features"]) < 1e-4 && diff(&patches, &io["patches"]) < 1e-4);
        let t = p.tokens_of(x, MIN_DIM + 4);
        assert!(diff(&t, &io["tokens"]) < 1e-4, "{}", diff(&t, &io["tokens"]));
    }

    /// The tokens come out in the ceiling's layout (features on every row,
    /// the patch channels after them on the patch rows), and a saved
    /// perception loads to the same answer.
    #[test]
    fn tokens_have_the_truth_layout_and_a_saved_perception_answers_the_same() {
        tch::manual_seed(3);
        let cfg = PerceptionConfig { size: 32, channels: 4, grid: 4, hidden: 16 };
        let p = Perception::new(cfg, Device::Cpu).unwrap();
        let mut frame = Frame::new(40, 40);
        frame.rgb.iter_mut().enumerate().for_each(|(i, v)| *v = (i * 7 % 251) as u8);
        let goal = Frame::new(40, 40);
        let t = p.tokens(&frame, &goal, 17, 24).unwrap();
        assert_eq!(t.len(), 17 * 24);
        assert_eq!(&t[..FEATURES], &t[24..24 + FEATURES], "every row carries the features");
        assert!(t[FEATURES..24].iter().all(|v| *v == 0.0), "the first row has no patch channels");
        assert!(t[24 + MIN_DIM as usize..48].iter().all(|v| *v == 0.0), "padding past the channels");
        assert!(p.tokens(&frame, &goal, 65, 24).is_err());
        let dir = tempfile::tempdir().unwrap();
        p.save(dir.path()).unwrap();
        let q = Perception::load(dir.path(), Device::Cpu).unwrap();
        assert_eq!(q.tokens(&frame, &goal, 17, 24).unwrap(), t);
        assert_eq!(trained_among(&q.trained_on, &[1, 2]), None, "nothing recorded: nothing said");
        let mut r = q;
        r.trained_on = vec![0, 1, 2, 7, 8, 9];
        r.save(dir.path()).unwrap();
        let r = Perception::load(dir.path(), Device::Cpu).unwrap();
        assert_eq!(Perception::trained_on_of(dir.path()).unwrap(), r.trained_on);
        assert_eq!((trained_among(&r.trained_on, &[9, 3, 1, 9]), ranges(&r.trained_on)), (Some(vec![1, 9]), "0..2, 7..9".to_string()));
    }

    /// Trained on a few frames of simulated episodes, it learns: the loss
    /// on them falls, and the table names every feature.
    #[test]
    fn it_learns_the_labels_of_simulated_frames() {
        let dir = tempfile::tempdir().unwrap();
        let ds = super::super::test_dataset(&dir.path().join("data"), 1, "P1,P4");
        let refs: Vec<&EpisodeInfo> = ds.episodes.iter().collect();
        let cfg = PerceptionConfig { size: 32, channels: 4, grid: 4, hidden: 16 };
        let set = samples(&refs, cfg, 10, &mut |_, _| {}).unwrap();
        assert!(set.len() > 10, "{}", set.len());
        let before = evaluate(&Perception::new(cfg, Device::Cpu).unwrap(), &set, 64).unwrap();
        let o = PerceptionTraining { epochs: 8, batch: 8, lr: 2e-3, seed: 1, shift: 1, patch_weight: 1.0, choose_by: ChooseBy::Features };
        let (p, seen) = train(&set, &set, cfg, o, Device::Cpu, &mut |_| {}).unwrap();
        assert!(seen.feature_mse < before.feature_mse, "{} -> {}", before.feature_mse, seen.feature_mse);
        assert!(p.metrics.contains_key("val_r2 next bifurcation (mm along the route)"));
        assert!(markdown("t", &seen).contains("branch turn sin"));
        // What it sees, drawn beside the truth: two frames of each episode.
        let img = sheet(&refs, &p, 2).unwrap();
        assert_eq!((img.width(), img.height()), (4 * (224 + 4), 224 + 4));
    }
}
