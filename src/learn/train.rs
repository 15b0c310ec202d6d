//! `cathnav train`: the paper's protocol (Adam 9e-5, cosine annealing per
//! epoch, batch 16, up to 50 epochs, early stopping on the validation loss,
//! MSE on the next raw state, windows of 50) on the feature cache; seeded,
//! resumable after any whole epoch, with progress.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::adam::{Adam, cosine_lr};
use super::cache::FeatureCache;
use super::model::{Batch, Model, ModelKind, Variant};
use super::{LearnError, Result};
use crate::policy::checkpoint::{StateInput, StateStats};
use crate::policy::encoder::EncoderSource;
use crate::policy::head::{FrameStats, GoalStats, HeadConfig};
use crate::record::dataset::{Dataset, SplitKind, SplitName};
use crate::rig::Target;

/// How the goal's CLS tokens are z-scored with the training goals (`--goal-norm`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum GoalNorm {
    /// Each feature with its own spread over the training goals.
    Feature,
    /// Every feature with one spread, the root mean square of theirs.
    Pooled,
}

impl GoalNorm {
    /// The statistics of goal CLS tokens [G, d] this way.
    pub fn stats(self, goals: &Tensor) -> GoalStats {
        match self {
            GoalNorm::Feature => GoalStats::of(goals),
            GoalNorm::Pooled => GoalStats::pooled(goals),
        }
    }
}

/// How windows are grouped into batches.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Batching {
    /// Consecutive windows of one episode (they share all but one frame), batches shuffled.
    Neighbours,
    /// Windows drawn at random from the whole split (the paper's DataLoader).
    Random,
}

/// One window: an episode of the cache and the tick it starts at. A
/// pre-roll window begins `pre` frames before the episode: those positions
/// show the rig at rest at the entry (the first frame, a zero state), as
/// when autonomy is engaged. Its frames are `step` ticks apart (1: every
/// tick; a window at 10 fps of 30 fps recordings: 3); its first target is
/// the tick after its newest frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WindowRef {
    pub episode: usize,
    pub start: usize,
    pub pre: usize,
    pub step: usize,
}

impl WindowRef {
    /// A window of every tick (`step` 1).
    pub fn at(episode: usize, start: usize, pre: usize) -> WindowRef {
        WindowRef { episode, start, pre, step: 1 }
    }

    /// The tick of position `p` (None: before the episode, the rig at rest).
    pub fn tick(&self, p: usize) -> Option<usize> {
        (self.start + p * self.step).checked_sub(self.pre * self.step)
    }

    /// The tick of its first target: the one after its newest frame (of an `n`-frame window).
    pub fn next(&self, n: usize) -> usize {
        (self.start + n.saturating_sub(1) * self.step + 1).saturating_sub(self.pre * self.step)
    }
}

/// The pre-roll windows of the episodes (`pre` = N down to 1, every
/// `stride` ticks of their newest frame): without them no window shows the
/// rig at rest before the first command, and a policy started from rest
/// stays at rest (all-zero states occur only at the end of a demonstration,
/// on the target). `pre` = N is the window a policy sees when autonomy is
/// engaged at the entry (every position at rest) and its target is the
/// demonstration's first command. A window at its own rate (`step` > 1)
/// can be longer than an episode (50 frames 12 ticks apart: 20 s): such an
/// episode is all pre-roll, so every episode gives the pre-roll windows
/// whose newest frame has a tick after it, not only those longer than a
/// window.
pub fn preroll_windows(cache: &FeatureCache, episodes: &[usize], n: usize, stride: usize, step: usize) -> Vec<WindowRef> {
    let mut out = Vec::new();
    let step = step.max(1);
    // `stride` counts ticks, as for the recorded windows; one frame of
    // pre-roll is `step` ticks.
    let every = stride.max(1).div_ceil(step);
    for &e in episodes {
        let ticks = cache.index.episodes[e].ticks();
        if ticks < 2 {
            continue;
        }
        // The newest frame, at tick (n - 1 - pre) * step, needs a target after it.
        let fewest = n.saturating_sub(1).saturating_sub((ticks - 2) / step).max(1);
        out.extend((fewest..=n).rev().step_by(every).map(|pre| WindowRef { episode: e, start: 0, pre, step }));
    }
    out
}

/// The windows validation and teacher-forced evaluation read: every
/// recorded one, and for a window at its own rate (`step` > 1, often longer
/// than an episode, whose ticks are then only in pre-roll windows) the
/// pre-roll ones too, where training has them; at every frame the demo's
/// figures stay as they were.
pub fn held_out_windows(cache: &FeatureCache, episodes: &[usize], n: usize, stride: usize, step: usize, preroll: bool) -> Vec<WindowRef> {
    let mut ws = windows(cache, episodes, n, stride, step);
    if preroll && step > 1 {
        ws.extend(preroll_windows(cache, episodes, n, stride, step));
    }
    ws
}

/// The episodes of a split, as indices into the cache.
pub fn split_episodes(ds: &Dataset, cache: &FeatureCache, kind: SplitKind, name: SplitName) -> Result<Vec<usize>> {
    let eps = ds.split_checked(kind, name)?;
    eps.iter()
        .map(|e| cache.index.episodes.iter().position(|c| c.episode_id == e.meta.episode_id && c.path.file_name() == e.path.file_name()).ok_or_else(|| LearnError::file(&e.path, "is not in the feature cache; rebuild it (the dataset changed)")))
        .collect()
}

/// Every window of length `n` of the episodes, every `stride` ticks, its
/// frames `step` ticks apart.
pub fn windows(cache: &FeatureCache, episodes: &[usize], n: usize, stride: usize, step: usize) -> Vec<WindowRef> {
    let mut out = Vec::new();
    let step = step.max(1);
    // A sparse cache holds the frames of every `align`-th tick: windows start there.
    let align = cache.index.frame_step.max(1) as usize;
    for &e in episodes {
        let ticks = cache.index.episodes[e].ticks();
        // As record::Windows: an episode of T ticks gives T - N windows
        // (step 1); each window's newest frame has a tick after it.
        let count = ticks.saturating_sub(n.saturating_sub(1) * step + 1);
        out.extend((0..count).step_by(align).step_by(stride.max(1).div_ceil(align)).map(|start| WindowRef { episode: e, start, pre: 0, step }));
    }
    out
}

/// Statistics of the commanded states of the episodes (population std; a
/// constant axis gets std 1), as `record::dataset::Normalizer`.
pub fn state_stats(cache: &FeatureCache, episodes: &[usize]) -> StateStats {
    stats_of(episodes.iter().flat_map(|&e| cache.index.episodes[e].states.iter()))
}

/// Statistics of the axis positions of the episodes (depth mm, rotation and
/// knob degrees), the same way; none where an episode has no positions.
pub fn position_stats(cache: &FeatureCache, episodes: &[usize]) -> Option<StateStats> {
    let eps: Vec<&Vec<[f32; 3]>> = episodes.iter().map(|&e| cache.index.episodes[e].positions.as_ref()).collect::<Option<_>>()?;
    Some(stats_of(eps.into_iter().flatten()))
}

fn stats_of<'a>(rows: impl Iterator<Item = &'a [f32; 3]>) -> StateStats {
    let mut sum = [0f64; 3];
    let mut sq = [0f64; 3];
    let mut n = 0f64;
    for s in rows {
        for a in 0..3 {
            sum[a] += s[a] as f64;
            sq[a] += (s[a] as f64).powi(2);
        }
        n += 1.0;
    }
    let n = n.max(1.0);
    let mean = sum.map(|v| v / n);
    let std: [f64; 3] = std::array::from_fn(|a| (sq[a] / n - mean[a] * mean[a]).max(0.0).sqrt());
    StateStats { mean: mean.map(|v| v as f32), std: std.map(|v| if v > 1e-6 { v as f32 } else { 1.0 }) }
}

/// Whose goal image a window is shown: its target in its anatomy (None on
/// the real rig). Every anatomy draws P3 somewhere else, so a goal image of
/// P3 from another anatomy would point the policy to the wrong place.
pub type GoalKey = (Option<u64>, Target);

/// The goal key of a cached episode.
pub fn goal_key(e: &super::cache::CachedEpisode) -> GoalKey {
    (e.anatomy, e.scenario)
}

/// Each target's goal image in each anatomy: the last frame of its first
/// demonstration there (the tip on the target), as a frame of the cache. A
/// relabelled rollout may end anywhere, so it gives none.
pub fn goal_frames(cache: &FeatureCache) -> BTreeMap<GoalKey, i64> {
    let mut g = BTreeMap::new();
    for e in cache.index.episodes.iter().filter(|e| !e.rollout()) {
        g.entry(goal_key(e)).or_insert_with(|| e.last_frame());
    }
    g
}

/// Which goal each scenario is shown.
#[derive(Clone, Debug)]
pub enum Goals {
    True,
    /// Another scenario's goal (the false-goal ablation): the next target of
    /// the same anatomy that has one.
    False,
}

/// The goal frame of `key`: its own (or, where its anatomy has no
/// demonstration of the target, the target's first in another anatomy);
/// for the false-goal ablation the next target's in the same anatomy.
pub fn goal_for(goals: &BTreeMap<GoalKey, i64>, key: GoalKey, which: &Goals) -> i64 {
    goal_choice(goals, key, which).0
}

/// `goal_for`'s frame and the target it shows (the window's own, or for the
/// false-goal ablation the other target's, whose name a `goal_target` head
/// is then given too).
pub fn goal_choice(goals: &BTreeMap<GoalKey, i64>, key: GoalKey, which: &Goals) -> (i64, Target) {
    let any_of = |t: Target| goals.iter().find(|(k, _)| k.1 == t).map(|(_, f)| *f);
    match which {
        Goals::True => (goals.get(&key).copied().or_else(|| any_of(key.1)).unwrap_or(0), key.1),
        Goals::False => {
            let same: Vec<(GoalKey, i64)> = goals.iter().filter(|(k, _)| k.0 == key.0).map(|(k, f)| (*k, *f)).collect();
            if same.is_empty() {
                return goal_choice(goals, key, &Goals::True);
            }
            let i = same.iter().position(|(k, _)| *k == key).unwrap_or(0);
            let (k, f) = same[(i + 1) % same.len()];
            (f, k.1)
        }
    }
}

/// Builds a batch: distinct frames once, positions into them.
/// The state input of each position is the command (`states_override`'s
/// where given) and, for a head that reads them, the recorded positions.
// Each argument is its own choice of the callers (training, validation, eval, free running).
#[allow(clippy::too_many_arguments)]
pub fn make_batch(cache: &FeatureCache, ws: &[WindowRef], n: usize, input: &StateInput, goals: &BTreeMap<GoalKey, i64>, which: &Goals, inputs: FrameInput, states_override: Option<&[Vec<[f32; 3]>]>) -> Batch {
    let frames = inputs != FrameInput::None;
    let mut unique: BTreeMap<i64, i64> = BTreeMap::new();
    let mut frame_window: Vec<usize> = Vec::new();
    let mut idx = Vec::with_capacity(ws.len() * n);
    let width = input.width();
    let mut st = Vec::with_capacity(ws.len() * n * width);
    let mut target = Vec::with_capacity(ws.len() * 3);
    let mut goal_frames = Vec::with_capacity(ws.len());
    let mut goal_targets = Vec::with_capacity(ws.len());
    for (wi, w) in ws.iter().enumerate() {
        let ep = &cache.index.episodes[w.episode];
        for p in 0..n {
            // Positions before the episode: the rig at rest on the first frame.
            let tick = w.tick(p);
            if frames {
                let f = ep.frame(tick.unwrap_or(0));
                let next = unique.len() as i64;
                idx.push(*unique.entry(f).or_insert_with(|| {
                    frame_window.push(wi);
                    next
                }));
            } else {
                idx.push(0);
            }
            let s = match (states_override, tick) {
                (Some(o), _) => o[wi][p],
                (None, Some(t)) => ep.states[t],
                (None, None) => [0.0; 3],
            };
            // Before the episode the rig rests where the first tick began.
            let at = ep.positions.as_ref().and_then(|p| p.get(tick.unwrap_or(0))).copied().unwrap_or([0.0; 3]);
            st.extend(input.row_of(s, Some(at)).unwrap_or_else(|_| vec![0.0; width]));
        }
        target.extend(ep.target(w.next(n)).unwrap_or([0.0; 3]));
        let (goal_frame, goal_target) = goal_choice(goals, goal_key(ep), which);
        goal_frames.push(goal_frame);
        goal_targets.push(goal_target.index() as i64);
    }
    let b = ws.len() as i64;
    let (frames_t, goal) = if frames {
        // Frames in first-seen order: `unique` maps frame -> position.
        let mut order: Vec<(i64, i64)> = unique.into_iter().collect();
        order.sort_by_key(|x| x.1);
        let list: Vec<i64> = order.into_iter().map(|x| x.0).collect();
        (cache.gather(&list), cache.gather(&goal_frames).select(1, 0))
    } else {
        (Tensor::zeros([0], (Kind::Float, Device::Cpu)), Tensor::zeros([b, 1], (Kind::Float, Device::Cpu)))
    };
    let goal_patches = (inputs == FrameInput::WithGoalPatches).then(|| goal_patches_of(cache, &frame_window, &goal_frames));
    Batch {
        frames: frames_t,
        idx: Tensor::from_slice(&idx).reshape([b, n as i64]),
        states: Tensor::from_slice(&st).reshape([b, n as i64, width as i64]),
        goal,
        goal_target: Tensor::from_slice(&goal_targets),
        goal_patches,
        frame_window,
        target: Tensor::from_slice(&target).reshape([b, 3]),
    }
}

/// What of the cache a batch carries for its model.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameInput {
    /// States alone (the LSTM).
    None,
    /// Frames' tokens, and the goals' CLS tokens.
    Frames,
    /// Frames, and each frame's goal image whole (a goal-patches head).
    WithGoalPatches,
}

/// Each distinct frame's goal image's tokens [F, P, d]: the goal of the
/// window that first showed it (`frame_window`; every window over a frame
/// is of its episode, and a batch gives an episode's windows one goal).
pub fn goal_patches_of(cache: &FeatureCache, frame_window: &[usize], window_goals: &[i64]) -> Tensor {
    let list: Vec<i64> = frame_window.iter().map(|&w| window_goals.get(w).copied().unwrap_or(0)).collect();
    cache.gather(&list)
}

/// The training targets of a head that predicts `k` commands per window
/// [B, 3k]: the next tick's target and the k - 1 after it, the episode's
/// last held where it ends (the rig at rest on the target).
pub fn ahead_targets(cache: &FeatureCache, ws: &[WindowRef], n: usize, k: usize) -> Tensor {
    let mut v = Vec::with_capacity(ws.len() * 3 * k);
    for w in ws {
        let ep = &cache.index.episodes[w.episode];
        let next = w.next(n);
        let last = ep.ticks().saturating_sub(1);
        for j in 0..k {
            v.extend(ep.target((next + j).min(last)).unwrap_or([0.0; 3]));
        }
    }
    Tensor::from_slice(&v).reshape([ws.len() as i64, 3 * k as i64])
}

/// Groups windows into batches.
pub fn batches(ws: &[WindowRef], size: usize, how: Batching, seed: u64) -> Vec<Vec<WindowRef>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let size = size.max(1);
    let mut out: Vec<Vec<WindowRef>> = match how {
        Batching::Random => {
            let mut all = ws.to_vec();
            all.shuffle(&mut rng);
            all.chunks(size).map(|c| c.to_vec()).collect()
        }
        Batching::Neighbours => {
            let mut out = Vec::new();
            let mut cur: Vec<WindowRef> = Vec::new();
            for w in ws {
                if cur.len() == size || cur.last().is_some_and(|l| l.episode != w.episode) {
                    out.push(std::mem::take(&mut cur));
                }
                cur.push(*w);
            }
            if !cur.is_empty() {
                out.push(cur);
            }
            out
        }
    };
    out.shuffle(&mut rng);
    out
}

#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub data: PathBuf,
    pub cache_root: PathBuf,
    pub split: SplitKind,
    pub preset: String,
    pub model: ModelKind,
    pub variant: Variant,
    pub encoder: EncoderSource,
    pub out: PathBuf,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    /// Epochs without a better validation loss before stopping.
    pub patience: usize,
    pub seed: u64,
    pub batching: Batching,
    /// Every how many ticks a training window starts (1 = every window).
    pub stride: usize,
    pub val_stride: usize,
    /// Start over even if a resumable run is in `out`.
    pub restart: bool,
    pub progress: bool,
    /// Stop (resumably) after this many epochs of this invocation.
    pub stop_after: Option<usize>,
    /// Add the pre-roll windows (the rig at rest before the first command).
    pub preroll: bool,
    /// Perturb the state history of half the training windows by this much
    /// (z-units): one offset per window and axis, and a tenth of it per tick.
    /// The target stays clean. 0: the paper's training.
    pub history_noise: f64,
    /// Hold the newest this many states of about half the training windows
    /// at the one before them (`hold_history`; 0: off, the paper's training).
    pub history_hold: usize,
    /// Each training window's goal is the last frame of a random training
    /// demonstration of its target (else always the first one's).
    pub goal_augment: bool,
    /// Noise added to each training window's goal, in z-units (0: none).
    pub goal_noise: f64,
    /// How the goal is z-scored.
    pub goal_norm: GoalNorm,
    /// The head also reads the rig's axis positions (beyond the paper).
    pub positions: bool,
    /// Commands predicted per window, all trained (1: the paper's).
    pub horizon: usize,
    /// The window's frame rate (policy.toml's `fps`): its frames are the
    /// recordings' fps / this ticks apart, its horizon still every tick.
    /// None: the --init checkpoint's, else the recordings'.
    pub window_fps: Option<f64>,
    /// With a horizon: the first command's weight in the loss against each
    /// later one's 1 (1: all alike).
    pub first_weight: f64,
    /// The action MLP's hidden widths instead of the preset's.
    pub mlp: Option<Vec<i64>>,
    /// The MLP also reads the goal embedding beside the fusion (beyond the paper).
    pub goal_skip: bool,
    /// Every state query also reads the goal embedding (beyond the paper).
    pub goal_query: bool,
    /// The loss weight of a rollout's windows whose target lies in the
    /// `takeover_lead_s` seconds before an expert takeover (1: all alike).
    pub takeover_weight: f64,
    pub takeover_lead_s: f64,
    /// The loss weight of a simulated episode's windows whose target lies
    /// where the expert begins to set the tip for a bifurcation (1: none).
    pub bifurcation_weight: f64,
    /// Start from this checkpoint's weights and normalisation (its state,
    /// goal and frame statistics) instead of fresh ones: another DAgger
    /// round fine-tunes the last policy on the grown dataset.
    pub init: Option<PathBuf>,
    /// With `init`: z-score the goal and frame tokens with this dataset's
    /// training statistics, not the checkpoint's (a dataset of many
    /// anatomies spreads them far wider than one phantom did).
    pub restat: bool,
    /// The head reads the goal less the newest frame (`HeadConfig::goal_relative`).
    pub goal_relative: bool,
    /// The frame tokens read the goal's patch by patch (`HeadConfig::goal_patches`).
    pub goal_patches: bool,
    /// The goal names its target too (`HeadConfig::goal_target`).
    pub goal_target: bool,
    /// The depth also as this many Fourier features (`HeadConfig::depth_waves`; 0: none).
    pub depth_waves: i64,
    /// With `init`: the learning rate of the variables new to the fine-tune
    /// (the projections that start at zero) instead of `lr`.
    pub new_lr: Option<f64>,
}

/// Loads `init`'s weights and normalisation into the fresh `model` (the
/// same kind, variant and head); returns the state input to train with and
/// the names of the variables new to it (the projections that start at zero).
/// `token_stats`: bring its goal and frame statistics too (not with
/// `--restat`, which keeps those the model was given from the dataset).
fn start_from(model: &mut Model, init: &Path, variant: Variant, token_stats: bool) -> Result<(StateInput, Vec<String>)> {
    let from = Model::load(init, Device::Cpu)?;
    let file = init.join(crate::policy::checkpoint::TOML_NAME);
    let from_variant = match &from {
        Model::Dino { variant, .. } => Some(*variant),
        Model::Lstm { .. } => None,
    };
    let want_variant = matches!(model, Model::Dino { .. }).then_some(variant);
    if from.kind() != model.kind() || from_variant != want_variant {
        return Err(LearnError::file(&file, format!("is a {} checkpoint; --init needs one of the model and variant being trained ({})", from.label(), model.label())));
    }
    // The other way round would drop the checkpoint's goal projection
    // unseen (every other change of head shows as a missing or misshapen tensor).
    if let (Model::Dino { policy: f, .. }, Model::Dino { policy: m, .. }) = (&from, &*model) {
        let (f, m) = (&f.head.config, &m.head.config);
        for (had, has, what) in [
            (f.goal_query, m.goal_query, "has its goal in the state queries; add --goal-query"),
            (f.goal_patches, m.goal_patches, "reads the goal image patch by patch; add --goal-patches"),
            (f.goal_target, m.goal_target, "reads its goal's target by name; add --goal-target"),
        ] {
            if had && !has {
                return Err(LearnError::file(&file, format!("{what} to fine-tune it")));
            }
        }
        // A head with depth waves may start from one without them (their
        // projection starts at zero), not from one with another count.
        if f.depth_waves > 0 && f.depth_waves != m.depth_waves {
            return Err(LearnError::file(&file, format!("reads the depth as {} waves; give --depth-waves {} to fine-tune it", f.depth_waves, f.depth_waves)));
        }
    }
    // A goal-query (or goal-patches) head may start from one without it:
    // its projection stays at its zero start, so the fine-tune begins from
    // the same answers.
    let new = super::model::load_vars_except(model.vs(), &init.join(crate::policy::checkpoint::WEIGHTS_NAME), &crate::policy::head::starts_at_zero)
        .map_err(|e| LearnError::Input(format!("{e} (--init needs a checkpoint of the same preset, encoder and head options)")))?;
    model.toml_mut().stats = from.stats();
    model.toml_mut().position_stats = from.toml().position_stats;
    if let (Model::Dino { policy, .. }, Model::Dino { policy: f, .. }, true) = (&mut *model, &from, token_stats) {
        policy.set_goal_stats(f.toml.goal_stats.clone())?;
        policy.set_frame_stats(f.head.frame_stats().as_ref())?;
    }
    Ok((model.state_input(), new))
}

/// Every training demonstration's goal image (its last frame), by target
/// and anatomy.
pub fn goal_pool(cache: &FeatureCache, episodes: &[usize]) -> BTreeMap<GoalKey, Vec<i64>> {
    let mut pool: BTreeMap<GoalKey, Vec<i64>> = BTreeMap::new();
    for &e in episodes {
        let ep = &cache.index.episodes[e];
        if !ep.rollout() {
            pool.entry(goal_key(ep)).or_default().push(ep.last_frame());
        }
    }
    pool
}

/// One goal frame per window, drawn from its target's pool in its anatomy
/// (the fixed goal where the pool has none), as the batch's goal CLS tokens
/// [B, dim], and the frames drawn. `per_episode`: one draw for all of an
/// episode's windows in the batch, so each frame has one goal (a
/// goal-patches head adds its goal to the frame itself).
pub fn augmented_goals(cache: &FeatureCache, ws: &[WindowRef], pool: &BTreeMap<GoalKey, Vec<i64>>, goals: &BTreeMap<GoalKey, i64>, per_episode: bool, rng: &mut impl rand::Rng) -> (Tensor, Vec<i64>) {
    let mut drawn: BTreeMap<usize, i64> = BTreeMap::new();
    let frames: Vec<i64> = ws
        .iter()
        .map(|w| {
            if let Some(&f) = drawn.get(&w.episode).filter(|_| per_episode) {
                return f;
            }
            let key = goal_key(&cache.index.episodes[w.episode]);
            let f = match pool.get(&key) {
                Some(p) if !p.is_empty() => p[rng.random_range(0..p.len())],
                _ => goal_for(goals, key, &Goals::True),
            };
            drawn.insert(w.episode, f);
            f
        })
        .collect();
    (cache.gather(&frames).select(1, 0), frames)
}

/// The perturbed state history of a training batch [B, N, 3] (z-units): in
/// half the windows every state is shifted by one offset per axis drawn with
/// std `sigma`, plus independent noise a tenth as large. A model trained on
/// clean histories learns to copy its last state (the next command is the
/// last one plus a little), and in closed loop, where the history is its own
/// output, that copy is a fixed point it never leaves. Shifted histories make
/// the last state an unreliable guide to the next, so the frames and the goal
/// must carry the prediction. The offset cannot be averaged away over the
/// window, unlike noise per tick.
///
/// Only the commands are shifted: axis positions (a head's last three
/// numbers, where it reads them) are measured, not the policy's own output,
/// and stay as recorded.
pub fn perturb_history(states: &Tensor, sigma: f64) -> Tensor {
    if sigma <= 0.0 {
        return states.shallow_clone();
    }
    let s = states.size();
    let opts = (Kind::Float, states.device());
    let offset = Tensor::randn([s[0], 1, 3], opts) * sigma;
    let tick = Tensor::randn([s[0], s[1], 3], opts) * (sigma * 0.1);
    let which = Tensor::rand([s[0], 1, 1], opts).lt(0.5).to_kind(Kind::Float);
    let mut noise = (offset + tick) * which;
    if s[2] > 3 {
        noise = Tensor::cat(&[noise, Tensor::zeros([s[0], s[1], s[2] - 3], opts)], 2);
    }
    states + noise
}

/// States [B, n, F] whose newest `k` positions, in about half the windows,
/// hold the value of the position before them (every feature: commands
/// and axis positions). Where the expert begins a turn, such a window's
/// history shows none yet, so the turn's start must come from the frames
/// and the goal; copying it from the history is no longer enough.
pub fn hold_history(states: &Tensor, k: usize) -> Tensor {
    let s = states.size();
    let n = s[1];
    let k = (k as i64).min(n - 1);
    if k <= 0 {
        return states.shallow_clone();
    }
    let before = states.narrow(1, n - 1 - k, 1).expand([s[0], k, s[2]], false);
    let held = Tensor::cat(&[states.narrow(1, 0, n - k), before], 1);
    let which = Tensor::rand([s[0], 1, 1], (Kind::Float, states.device())).lt(0.5);
    held.where_self(&which, states)
}

/// Goal CLS tokens [B, d] with noise of `sigma` z-units added, per window
/// and feature (`std`: the goal statistics' spreads, so the noise is the
/// same size in every feature as the gate sees it). A policy trained on
/// them cannot steer by the exact goal features, which an unseen target's
/// goal does not share.
pub fn noisy_goals(goal: &Tensor, std: &Tensor, sigma: f64) -> Tensor {
    if sigma <= 0.0 {
        return goal.shallow_clone();
    }
    goal + goal.randn_like() * std.to_kind(goal.kind()) * sigma
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct TrainState {
    /// What the run is (a resume must match it).
    pub fingerprint: String,
    pub epochs_done: usize,
    pub adam_step: i64,
    pub best_val: f64,
    pub best_epoch: usize,
    pub since_best: usize,
    pub train_loss: Vec<f64>,
    pub val_loss: Vec<f64>,
    pub train_seconds: f64,
    pub train_windows: u64,
}

#[derive(Clone, Debug, Serialize)]
pub struct TrainReport {
    pub epochs_run: usize,
    pub best_epoch: usize,
    pub best_val: f64,
    pub train_loss: Vec<f64>,
    pub val_loss: Vec<f64>,
    pub windows_per_s: f64,
    pub stopped_early: bool,
    pub resumed_from: usize,
    /// With `--takeover-weight`: the training windows that weigh more.
    pub takeover_windows: Option<usize>,
    /// With `--bifurcation-weight`: the training windows where the expert begins to set the tip.
    pub bifurcation_windows: Option<usize>,
    /// The episodes a policy drove in part (a console trial's), in the
    /// training and validation splits: how many, their ticks that are labels
    /// (the operator's corrections) and those that are not.
    pub trial_labels: Option<TrialLabels>,
}

/// What a console trial's episodes give training (`CachedEpisode::label_ticks`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct TrialLabels {
    pub episodes: usize,
    pub labels: usize,
    pub no_labels: usize,
}

/// The console trials' episodes among `eps`: None where there is none.
pub fn trial_labels(cache: &FeatureCache, eps: &[usize]) -> Option<TrialLabels> {
    let mut out = TrialLabels::default();
    for (l, n) in eps.iter().filter_map(|&e| cache.index.episodes[e].label_ticks()) {
        out.episodes += 1;
        out.labels += l;
        out.no_labels += n;
    }
    (out.episodes > 0).then_some(out)
}

pub const RESUME_DIR: &str = "resume";

/// A horizon's per-output loss weights [3K]: the first command's three at
/// `first`, the rest at 1, scaled to mean 1 (so the loss stays an MSE).
pub fn horizon_weights(k: usize, first: f64) -> Tensor {
    let mut w: Vec<f32> = (0..3 * k).map(|i| if i < 3 { first as f32 } else { 1.0 }).collect();
    let mean = w.iter().sum::<f32>() / w.len() as f32;
    w.iter_mut().for_each(|v| *v /= mean);
    Tensor::from_slice(&w)
}

/// Per episode, the target ticks [from, to) of the windows a weight covers.
pub type Spans = BTreeMap<usize, Vec<(usize, usize)>>;

/// Whether `spans` cover `tick` of `episode`.
pub fn covers(spans: &Spans, episode: usize, tick: usize) -> bool {
    spans.get(&episode).is_some_and(|s| s.iter().any(|&(a, b)| tick >= a && tick < b))
}

/// Which training windows weigh more, and how much: those whose target tick
/// lies in one of the spans of a set (a window in several takes the largest
/// weight). The sets: a relabelled rollout's ticks before each expert
/// takeover (`takeover_spans`), and each episode's ticks where the expert
/// begins to set the tip for a bifurcation (`bifurcation_spans`): the few
/// ticks where the goal decides.
pub struct WindowWeights {
    sets: Vec<(f32, Spans)>,
    /// The mean weight over the training windows.
    pub mean: f64,
    /// Training windows in each set's spans, in the order the sets were given.
    pub weighted: Vec<usize>,
    /// The window length (a window's target is the tick after it).
    n: usize,
}

impl WindowWeights {
    /// The weights of `sets` (weight, spans) over the training windows `ws`.
    pub fn new(sets: Vec<(f64, Spans)>, ws: &[WindowRef], n: usize) -> WindowWeights {
        let mut ww = WindowWeights { sets: sets.into_iter().map(|(w, s)| (w as f32, s)).collect(), mean: 1.0, weighted: Vec::new(), n };
        ww.weighted = (0..ww.sets.len()).map(|i| ws.iter().filter(|w| ww.in_set(i, w)).count()).collect();
        ww.mean = ws.iter().map(|w| ww.of(w) as f64).sum::<f64>() / ws.len().max(1) as f64;
        ww
    }

    fn in_set(&self, i: usize, w: &WindowRef) -> bool {
        covers(&self.sets[i].1, w.episode, w.next(self.n))
    }

    pub fn of(&self, w: &WindowRef) -> f32 {
        (0..self.sets.len()).filter(|&i| self.in_set(i, w)).map(|i| self.sets[i].0).fold(1.0, f32::max)
    }
}

/// Each relabelled rollout's `lead` ticks before each of its expert takeovers.
/// There the policy was heading into the wrong branch and the expert's
/// answers say how to turn.
pub fn takeover_spans(cache: &FeatureCache, episodes: &[usize], lead: usize) -> Result<Spans> {
    let mut spans = BTreeMap::new();
    let mut known = false;
    for &e in episodes {
        let ep = &cache.index.episodes[e];
        if !ep.rollout() {
            continue;
        }
        let Some(k) = &ep.takeovers else { continue };
        known = true;
        // An expert's rollout: the ticks leading to its takeover (where it
        // says what the policy should have done). An operator's takeover of
        // a policy (a console trial): the operator's correction after it.
        let span = |t: usize| if t > 0 && !ep.labelled(t - 1, 1) { (t, t + lead) } else { (t.saturating_sub(lead), t) };
        spans.insert(e, k.iter().map(|&t| span(t as usize)).collect::<Vec<_>>());
    }
    if !known {
        return Err(LearnError::file(&cache.dir, "keeps no expert takeovers for --takeover-weight (no relabelled rollout in the training split, or the cache is older than them: delete that cache folder and it is rebuilt)"));
    }
    Ok(spans)
}

/// Where the expert begins to set the tip for a bifurcation: from this far
/// before it (mm of insertion depth; the expert starts 22 to 34 mm before)...
pub const BIFURCATION_FROM_MM: f64 = 40.0;
/// ...to this far before it, where the window's own history and the axis
/// positions already show which way the tip is set.
pub const BIFURCATION_TO_MM: f64 = 16.0;

/// Each simulated episode's ticks where its depth lies between
/// `BIFURCATION_FROM_MM` and `BIFURCATION_TO_MM` before a bifurcation of
/// its target's route in its anatomy: there the goal alone says which way
/// to set the tip (before, the way is straight; after, the history says
/// it). A real rig's episodes (no anatomy) and episodes without axis
/// positions have none.
pub fn bifurcation_spans(cache: &FeatureCache, episodes: &[usize]) -> Result<Spans> {
    let mut spans = BTreeMap::new();
    for &e in episodes {
        let ep = &cache.index.episodes[e];
        let (Some(anatomy), Some(positions)) = (ep.anatomy, &ep.positions) else { continue };
        // The simulator keeps each anatomy it has drawn, so an episode's costs nothing after its anatomy's first.
        let sim = crate::sim::SimConfig { anatomy, ..Default::default() };
        let p = sim.phantom().map_err(|err| LearnError::file(&cache.dir, format!("names simulated anatomy {anatomy}, which cannot be drawn ({err})")))?;
        let junctions: Vec<f64> = p.bifurcations_to(ep.scenario).iter().map(|b| b.depth_mm).collect();
        let near = |depth: f64| junctions.iter().any(|&j| depth > j - BIFURCATION_FROM_MM && depth < j - BIFURCATION_TO_MM);
        let mut list = Vec::new();
        let mut open: Option<usize> = None;
        for (t, at) in positions.iter().enumerate() {
            match (near(at[0] as f64), open) {
                (true, None) => open = Some(t),
                (false, Some(a)) => {
                    list.push((a, t));
                    open = None;
                }
                _ => {}
            }
        }
        if let Some(a) = open {
            list.push((a, positions.len()));
        }
        if !list.is_empty() {
            spans.insert(e, list);
        }
    }
    Ok(spans)
}

fn weighted_mse(pred: &Tensor, target: &Tensor, w: &Tensor) -> Tensor {
    ((pred - target).square() * w).mean(Kind::Float)
}

/// Mean squared error over windows (no gradients), in batches of 64.
pub fn loss_over(model: &Model, cache: &FeatureCache, ws: &[WindowRef], input: &StateInput, goals: &BTreeMap<GoalKey, i64>) -> f64 {
    let _g = tch::no_grad_guard();
    let n = model.seq_len() as usize;
    let (mut sum, mut count) = (0.0, 0usize);
    for chunk in ws.chunks(64) {
        let b = make_batch(cache, chunk, n, input, goals, &Goals::True, model.frame_input(), None);
        if let Ok(y) = model.forward_next(&b, false) {
            sum += (y - &b.target).square().sum(Kind::Double).double_value(&[]);
            count += chunk.len() * 3;
        }
    }
    if count == 0 { f64::NAN } else { sum / count as f64 }
}

/// A training run's window rate, its recordings' and the ticks between its frames.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Window {
    pub fps: f64,
    pub rec_fps: f64,
    pub step: usize,
}

/// The window of a run: `--window-fps`, else the --init checkpoint's, else
/// the recordings' rate (the LSTM: always the recordings'), checked.
pub fn window_of(ds: &Dataset, window_fps: Option<f64>, init: Option<&Path>, model: super::model::ModelKind) -> Result<Window> {
    let rec_fps = recordings_fps(ds)?;
    let lstm = model == super::model::ModelKind::Lstm;
    if window_fps.is_some() && lstm {
        return Err(LearnError::Input("--window-fps sets a DINO-CVA window's frame rate; the LSTM baseline reads the commands of every tick".into()));
    }
    let init_fps = match init {
        Some(dir) if !lstm => Some(crate::policy::checkpoint::PolicyToml::read(&dir.join(crate::policy::checkpoint::TOML_NAME))?.fps),
        _ => None,
    };
    if let (Some(f), Some(i)) = (window_fps, init_fps)
        && (f - i).abs() > 1e-9
    {
        return Err(LearnError::Input(format!("--window-fps {f}: the --init checkpoint's window runs at {i} fps, and its weights learned that spacing; give --window-fps {i} or train without --init")));
    }
    let fps = window_fps.or(init_fps).unwrap_or(rec_fps);
    let step = crate::policy::engine::frame_step(fps, rec_fps).map_err(|e| LearnError::Input(format!("--window-fps {fps}: {e}")))? as usize;
    Ok(Window { fps, rec_fps, step })
}

/// The recordings' frame rate: every episode's, which must agree.
pub fn recordings_fps(ds: &Dataset) -> Result<f64> {
    let mut fps = ds.episodes.iter().map(|e| (e.meta.fps, &e.path));
    let Some((first, _)) = fps.next() else { return Ok(30.0) };
    if let Some((other, path)) = fps.find(|(f, _)| (f - first).abs() > 1e-6) {
        return Err(LearnError::file(path, format!("is recorded at {other} fps and others at {first} fps; train on recordings of one rate")));
    }
    Ok(first)
}

/// Trains a model on an opened cache; writes the best checkpoint to `o.out`.
pub fn train(o: &TrainOptions, ds: &Dataset, cache: &FeatureCache) -> Result<TrainReport> {
    let head = HeadConfig::preset(&o.preset)?;
    let mlp = o.mlp.clone().unwrap_or_else(|| head.mlp.clone());
    let head = HeadConfig {
        tokens: cache.index.tokens,
        dim: cache.index.dim,
        positions: o.positions,
        horizon: o.horizon.max(1) as i64,
        mlp,
        goal_skip: o.goal_skip,
        goal_query: o.goal_query,
        goal_relative: o.goal_relative,
        goal_patches: o.goal_patches,
        goal_target: o.goal_target,
        depth_waves: o.depth_waves,
        ..head
    };
    if o.depth_waves > 0 && !o.positions {
        return Err(LearnError::Input(format!("--depth-waves {} gives the head the depth it reads as waves; add --positions", o.depth_waves)));
    }
    head.check().map_err(|e| LearnError::Input(format!("--mlp or --depth-waves: {e}")))?;
    if !(o.first_weight.is_finite() && o.first_weight > 0.0) {
        return Err(LearnError::Input(format!("--first-weight {} should be a number above 0", o.first_weight)));
    }
    if o.first_weight != 1.0 && o.horizon < 2 {
        return Err(LearnError::Input("--first-weight weighs the first of a horizon's commands; give --horizon 2 or more".into()));
    }
    if o.goal_skip && (o.model == super::model::ModelKind::Lstm || o.variant == Variant::NoGoal) {
        return Err(LearnError::Input("--goal-skip feeds the goal to a DINO-CVA head's MLP; the LSTM and the no-goal variant read no goal".into()));
    }
    for (flag, w) in [("--bifurcation-weight", o.bifurcation_weight), ("--takeover-weight", o.takeover_weight)] {
        if !(w.is_finite() && w > 0.0) {
            return Err(LearnError::Input(format!("{flag} {w} should be a number above 0 (1: every window alike)")));
        }
    }
    if !(o.goal_noise.is_finite() && o.goal_noise >= 0.0) {
        return Err(LearnError::Input(format!("--goal-noise {} should be 0 or more (z-units of the goal)", o.goal_noise)));
    }
    if o.goal_patches && (o.model == super::model::ModelKind::Lstm || o.variant == Variant::NoGoal) {
        return Err(LearnError::Input("--goal-patches feeds the goal image to a DINO-CVA head's frame tokens; the LSTM and the no-goal variant read no goal".into()));
    }
    if o.goal_target && (o.model == super::model::ModelKind::Lstm || o.variant == Variant::NoGoal) {
        return Err(LearnError::Input("--goal-target names the goal's target to a DINO-CVA head's goal embedding; the LSTM and the no-goal variant read no goal".into()));
    }
    if o.goal_relative && o.init.is_some() && !o.restat {
        return Err(LearnError::Input("--goal-relative z-scores the goal less the newest frame, but --init keeps the init checkpoint's statistics of the goal alone: add --restat".into()));
    }
    // --init keeps the init checkpoint's goal statistics (`start_from`), so
    // a pooled spread would be recorded but never used.
    if o.goal_norm == GoalNorm::Pooled && o.init.is_some() {
        return Err(LearnError::Input("--goal-norm pooled sets how a new head z-scores the goal, but --init keeps the init checkpoint's goal statistics: drop one of the two".into()));
    }
    if !(o.takeover_lead_s.is_finite() && o.takeover_lead_s > 0.0) {
        return Err(LearnError::Input(format!("--takeover-lead {} should be a positive number of seconds", o.takeover_lead_s)));
    }
    if o.goal_query && (o.model == super::model::ModelKind::Lstm || o.variant == Variant::NoGoal) {
        return Err(LearnError::Input("--goal-query feeds the goal to a DINO-CVA head's state queries; the LSTM and the no-goal variant read no goal".into()));
    }
    if o.mlp.is_some() && o.model == super::model::ModelKind::Lstm {
        return Err(LearnError::Input("--mlp sets a DINO-CVA head's widths; the LSTM baseline has none".into()));
    }
    if o.positions && o.model == super::model::ModelKind::Lstm {
        return Err(LearnError::Input("--positions is a DINO-CVA input; the LSTM baseline reads the commands alone, as the paper's".into()));
    }
    if o.horizon > 1 && o.model == super::model::ModelKind::Lstm {
        return Err(LearnError::Input("--horizon is a DINO-CVA head's; the LSTM baseline predicts the next command alone, as the paper's".into()));
    }
    if cache.index.encoder != o.encoder {
        return Err(LearnError::Input("the feature cache was built with another encoder than the run asks for".into()));
    }
    let n = head.seq_len as usize;
    let train_eps = split_episodes(ds, cache, o.split, SplitName::Train)?;
    let val_eps = split_episodes(ds, cache, o.split, SplitName::Val)?;
    // The window's own rate: frames `step` ticks apart in the recordings.
    let Window { fps: window_fps, rec_fps, step } = window_of(ds, o.window_fps, o.init.as_deref(), o.model)?;
    cache.check_step(step, &format!("a window at {window_fps} fps"))?;
    let stats = state_stats(cache, &train_eps);
    let positions = match o.positions {
        false => None,
        true => Some(position_stats(cache, &train_eps).ok_or_else(|| LearnError::file(&cache.dir, "keeps no axis positions (it is older than them); delete it to rebuild"))?),
    };
    let goals = goal_frames(cache);
    let pool = goal_pool(cache, &train_eps);
    let mut train_ws = windows(cache, &train_eps, n, o.stride, step);
    if o.preroll {
        train_ws.extend(preroll_windows(cache, &train_eps, n, o.stride, step));
    }
    let mut val_ws = held_out_windows(cache, &val_eps, n, o.val_stride, step, o.preroll);
    // A policy's own commands are no one's labels (a console trial's ticks
    // before a takeover): their windows are left out of both sets.
    let k = o.horizon.max(1);
    train_ws.retain(|w| cache.index.episodes[w.episode].labelled(w.next(n), k));
    val_ws.retain(|w| cache.index.episodes[w.episode].labelled(w.next(n), k));
    if train_ws.is_empty() || val_ws.is_empty() {
        return Err(LearnError::file(&o.data, format!("gives {} training and {} validation windows of {n} ticks; record longer or more episodes", train_ws.len(), val_ws.len())));
    }
    tch::manual_seed(o.seed as i64);
    let mut model = Model::new(o.model, o.variant, &o.preset, head.clone(), o.encoder.clone(), Device::Cpu)?;
    model.toml_mut().stats = stats;
    model.toml_mut().position_stats = positions;
    model.toml_mut().fps = window_fps;
    // The goal embedding is z-scored with the training targets' goals: the
    // CLS tokens of two goal images differ by a few hundredths per feature
    // (the phantom dominates them), too little for the gate to learn from.
    // --init brings its checkpoint's goal and frame statistics instead
    // (`start_from`), so they are not computed for it, unless --restat.
    if let (Model::Dino { policy, .. }, true) = (&mut model, o.init.is_none() || o.restat) {
        if o.goal_relative {
            // What the head reads: each goal less the frames of its episodes
            // (every 16th), the spread a goal has along the way to it.
            let (mut g, mut f) = (Vec::new(), Vec::new());
            for &e in &train_eps {
                let ep = &cache.index.episodes[e];
                let goal = goal_for(&goals, goal_key(ep), &Goals::True);
                for k in (0..ep.frames).step_by(16) {
                    g.push(goal);
                    f.push((ep.first_frame + k) as i64);
                }
            }
            if !g.is_empty() {
                let diff = crate::policy::head::relative_goal(&cache.gather(&g).select(1, 0), &cache.gather(&f).select(1, 0));
                policy.set_goal_stats(Some(o.goal_norm.stats(&diff)))?;
            }
        } else {
            let seen: std::collections::BTreeSet<GoalKey> = train_eps.iter().map(|&e| goal_key(&cache.index.episodes[e])).collect();
            let list: Vec<i64> = goals.iter().filter(|(k, _)| seen.contains(k)).map(|(_, &f)| f).collect();
            if !list.is_empty() {
                let tokens = cache.gather(&list).select(1, 0);
                policy.set_goal_stats(Some(o.goal_norm.stats(&tokens)))?;
            }
        }
        // The frame tokens are normalised per position and feature with the
        // training frames' statistics (every 4th frame): with the camera
        // fixed, the catheter is a small change on a token the phantom fills.
        let frames: Vec<i64> = train_eps
            .iter()
            .flat_map(|&e| {
                let ep = &cache.index.episodes[e];
                (0..ep.frames).step_by(4).map(move |f| (ep.first_frame + f) as i64)
            })
            .collect();
        let stats = FrameStats::of(frames.chunks(256).map(|c| cache.gather(c)));
        policy.set_frame_stats(stats.as_ref())?;
    }
    let mut input = model.state_input();
    let mut new_vars = Vec::new();
    if let Some(init) = &o.init {
        (input, new_vars) = start_from(&mut model, init, o.variant, !o.restat)?;
    }
    let vars: BTreeMap<String, Tensor> = model.vs().variables().into_iter().collect();
    let mut adam = Adam::new(o.lr, &vars);
    // --new-lr: what the fine-tune adds (at zero) learns at its own rate,
    // cosine-annealed as the rest (a ratio to --lr).
    if let Some(new_lr) = o.new_lr {
        if !(new_lr.is_finite() && new_lr > 0.0) {
            return Err(LearnError::Input(format!("--new-lr {new_lr} should be a learning rate above 0")));
        }
        if new_vars.is_empty() {
            return Err(LearnError::Input(format!("--new-lr {new_lr} is the learning rate of what the fine-tune adds to its --init, and it adds nothing; drop --new-lr or add a head option (e.g. --depth-waves)")));
        }
        for name in &new_vars {
            adam.scale.insert(name.clone(), new_lr / o.lr);
        }
    }
    // --goal-noise: the spreads the goal is z-scored with.
    let goal_std = match (&model, o.goal_noise > 0.0) {
        (Model::Dino { policy, .. }, true) => policy.toml.goal_stats.as_ref().map(|g| Tensor::from_slice(&g.std)),
        _ => None,
    };
    let fingerprint = format!(
        "goal-norm|frame-norm|{:?}|{}|{:?}|{:?}|{}|{}|{}|{:?}|{}|{}|{}|{}|{}{}{}{}{}{}",
        o.split,
        o.preset,
        o.model,
        o.variant,
        o.seed,
        cache.index.key,
        o.epochs,
        o.batching,
        o.stride,
        o.batch,
        o.lr,
        o.preroll,
        o.history_noise,
        if o.goal_augment { "|goal-augment" } else { "" },
        o.init.as_ref().map(|p| format!("|init {}{}", p.display(), if o.restat { "|restat" } else { "" })).unwrap_or_default(),
        if o.positions { "|positions" } else { "" },
        if o.goal_norm == GoalNorm::Pooled { "|goal-pooled" } else { "" },
        if o.goal_noise > 0.0 { format!("|goal-noise {}", o.goal_noise) } else { String::new() }
    ) + &if o.horizon > 1 { format!("|horizon {}", o.horizon) } else { String::new() }
        + &if o.history_hold > 0 { format!("|history-hold {}", o.history_hold) } else { String::new() }
        + &if o.first_weight != 1.0 { format!("|first-weight {}", o.first_weight) } else { String::new() }
        + &o.mlp.as_ref().map(|m| format!("|mlp {m:?}")).unwrap_or_default()
        + if o.goal_skip { "|goal-skip" } else { "" }
        + if o.goal_query { "|goal-query" } else { "" }
        + if o.goal_relative { "|goal-relative" } else { "" }
        + if o.goal_patches { "|goal-patches" } else { "" }
        + if o.goal_target { "|goal-target" } else { "" }
        + &if o.depth_waves > 0 { format!("|depth-waves {}", o.depth_waves) } else { String::new() }
        + &o.new_lr.map(|v| format!("|new-lr {v}")).unwrap_or_default()
        + &if step > 1 { format!("|window-step {step}") } else { String::new() }
        + &if o.takeover_weight != 1.0 { format!("|takeover {} {}", o.takeover_weight, o.takeover_lead_s) } else { String::new() }
        + &if o.bifurcation_weight != 1.0 { format!("|bifurcation {}", o.bifurcation_weight) } else { String::new() };
    // Each set's place in `sets`, which is its count's in `weights.weighted`.
    let (mut sets, mut takeover_set, mut bifurcation_set) = (Vec::new(), None, None);
    if o.takeover_weight != 1.0 {
        let lead = (o.takeover_lead_s * rec_fps).round().max(1.0) as usize;
        takeover_set = Some(sets.len());
        sets.push((o.takeover_weight, takeover_spans(cache, &train_eps, lead)?));
    }
    if o.bifurcation_weight != 1.0 {
        bifurcation_set = Some(sets.len());
        sets.push((o.bifurcation_weight, bifurcation_spans(cache, &train_eps)?));
    }
    let weights = (!sets.is_empty()).then(|| WindowWeights::new(sets, &train_ws, n));
    let ahead_weights = (head.horizon > 1).then(|| horizon_weights(head.horizon as usize, o.first_weight));
    let resume = o.out.join(RESUME_DIR);
    let mut st = TrainState { fingerprint: fingerprint.clone(), best_val: f64::INFINITY, ..Default::default() };
    if !o.restart && resume.join("state.json").is_file() {
        let text = crate::files::read_to_string(&resume.join("state.json")).map_err(|e| LearnError::file(resume.join("state.json"), e.to_string()))?;
        let saved: TrainState = serde_json::from_str(&text).map_err(|e| LearnError::file(resume.join("state.json"), format!("unreadable ({e}); start over with --restart")))?;
        if saved.fingerprint != fingerprint {
            return Err(LearnError::file(&o.out, "holds a run with other settings or data; choose another --out or start over with --restart"));
        }
        let t: BTreeMap<String, Tensor> = Tensor::read_safetensors(resume.join("state.safetensors"))
            .map_err(|e| LearnError::file(resume.join("state.safetensors"), format!("is not a whole resume point ({e}); --restart trains afresh (cathnav writes it whole since release 16: this one is from an older build or another program)")))?
            .into_iter()
            .collect();
        let _g = tch::no_grad_guard();
        for (k, v) in &vars {
            if let Some(s) = t.get(&format!("p.{k}")) {
                let mut v = v.shallow_clone();
                v.copy_(s);
            }
        }
        adam.load_state(&t, saved.adam_step);
        st = saved;
    }
    let resumed_from = st.epochs_done;
    let per_epoch = batches(&train_ws, o.batch, o.batching, 0).len() as u64;
    let bar = if o.progress {
        let b = indicatif::ProgressBar::new(per_epoch * o.epochs as u64);
        b.set_style(indicatif::ProgressStyle::with_template("{msg} {bar:24} {pos}/{len} batches {per_sec} ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
        b.set_position(per_epoch * st.epochs_done as u64);
        Some(b)
    } else {
        None
    };
    let augment = o.goal_augment && model.uses_frames();
    let patches = model.frame_input() == FrameInput::WithGoalPatches;
    // Augmented goals are drawn per batch, and their images gathered then, once.
    let inputs = if augment && patches { FrameInput::Frames } else { model.frame_input() };
    let mut stopped_early = false;
    while st.epochs_done < o.epochs {
        let epoch = st.epochs_done;
        if o.stop_after.is_some_and(|k| epoch - resumed_from >= k) {
            break;
        }
        if st.since_best >= o.patience && epoch > 0 {
            stopped_early = true;
            break;
        }
        adam.lr = cosine_lr(o.lr, epoch, o.epochs);
        // Dropout and batch order depend only on the seed and the epoch, so a resumed run is the same run.
        tch::manual_seed((o.seed as i64).wrapping_mul(1000).wrapping_add(epoch as i64));
        let bs = batches(&train_ws, o.batch, o.batching, o.seed.wrapping_mul(7919).wrapping_add(epoch as u64));
        let mut goal_rng = rand_chacha::ChaCha8Rng::seed_from_u64(o.seed.wrapping_mul(104_729).wrapping_add(epoch as u64));
        let started = Instant::now();
        let (mut sum, mut count) = (0.0, 0usize);
        for (bi, bw) in bs.iter().enumerate() {
            let mut b = make_batch(cache, bw, n, &input, &goals, &Goals::True, inputs, None);
            if o.history_noise > 0.0 {
                b.states = perturb_history(&b.states, o.history_noise);
            }
            if o.history_hold > 0 {
                b.states = hold_history(&b.states, o.history_hold);
            }
            if augment {
                let (goal, drawn) = augmented_goals(cache, bw, &pool, &goals, patches, &mut goal_rng);
                b.goal = goal;
                if patches {
                    b.goal_patches = Some(goal_patches_of(cache, &b.frame_window, &drawn));
                }
            }
            if let Some(std) = &goal_std {
                b.goal = noisy_goals(&b.goal, std, o.goal_noise);
            }
            let (y, pass) = model.forward_train(&b)?;
            let targets = match &ahead_weights {
                Some(_) => ahead_targets(cache, bw, n, head.horizon as usize),
                None => b.target.shallow_clone(),
            };
            let per_output = match &ahead_weights {
                Some(w) => w.shallow_clone(),
                None => Tensor::ones([y.size()[1]], (Kind::Float, Device::Cpu)),
            };
            let loss = match &weights {
                Some(ww) => {
                    // Each window at its weight, over the mean weight of all
                    // training windows (so the loss keeps an MSE's scale).
                    let wv: Vec<f32> = bw.iter().map(|w| ww.of(w)).collect();
                    let wv = Tensor::from_slice(&wv).reshape([-1, 1]) * (1.0 / ww.mean);
                    weighted_mse(&y, &targets, &(wv * per_output.reshape([1, -1])))
                }
                None => weighted_mse(&y, &targets, &per_output),
            };
            // Adam::step zeroed the last batch's gradients.
            pass.backward(&loss)?;
            adam.step(&vars);
            let l = loss.double_value(&[]);
            if !l.is_finite() {
                // Inputs that are not finite are damaged data, not a step too large.
                let finite = |t: &Tensor| t.numel() == 0 || t.isfinite().all().int64_value(&[]) == 1;
                if let Some((what, fix)) = [(&b.frames, "frame tokens"), (&b.goal, "goal tokens")]
                    .into_iter()
                    .find(|(t, _)| !finite(t))
                    .map(|(_, w)| (w, format!("the feature cache {} is damaged: delete it and run again (it is rebuilt from the recordings)", cache.dir.display())))
                {
                    return Err(LearnError::Input(format!("the training loss became {l} in epoch {}: the batch's {what} hold NaN or infinite values; {fix}", epoch + 1)));
                }
                if !finite(&b.states) || !finite(&b.target) {
                    return Err(LearnError::Input(format!("the training loss became {l} in epoch {}: the batch's states or targets hold NaN or infinite values; a recording is damaged (check them with `cathnav inspect FILE`)", epoch + 1)));
                }
                return Err(LearnError::Input(format!("the training loss became {l} in epoch {}; lower --lr", epoch + 1)));
            }
            sum += l * bw.len() as f64;
            count += bw.len();
            if let Some(bar) = &bar {
                bar.inc(1);
                if bi % 10 == 0 {
                    bar.set_message(format!("epoch {}/{} train {:.5}", epoch + 1, o.epochs, sum / count.max(1) as f64));
                }
            }
        }
        st.train_seconds += started.elapsed().as_secs_f64();
        st.train_windows += count as u64;
        let train_loss = sum / count.max(1) as f64;
        let val = loss_over(&model, cache, &val_ws, &input, &goals);
        st.train_loss.push(train_loss);
        st.val_loss.push(val);
        st.epochs_done += 1;
        st.adam_step = adam.step;
        let better = val < st.best_val;
        if better {
            st.best_val = val;
            st.best_epoch = st.epochs_done;
            st.since_best = 0;
            write_checkpoint(&mut model, o, &st, false)?;
        } else {
            st.since_best += 1;
        }
        let line = format!("epoch {}/{}  train {:.5}  val {:.5}{}  lr {:.2e}  {:.1} windows/s", st.epochs_done, o.epochs, train_loss, val, if better { " (best)" } else { "" }, adam.lr, st.train_windows as f64 / st.train_seconds.max(1e-9));
        match &bar {
            Some(b) if !b.is_hidden() => b.println(&line),
            _ => eprintln!("{line}"),
        }
        // The resume point: weights, moments and the state, after every epoch.
        let mut named: Vec<(String, Tensor)> = vars.iter().map(|(k, v)| (format!("p.{k}"), v.detach())).collect();
        named.extend(adam.state());
        std::fs::create_dir_all(&resume).map_err(|e| LearnError::write(&resume, e.to_string()))?;
        // Whole or not at all: a crash here leaves the last epoch's resume point.
        let state = resume.join("state.safetensors");
        crate::atomic::write_with(&state, |tmp| Tensor::write_safetensors(&named, tmp)).map_err(|e| LearnError::write(&state, e.to_string()))?;
        super::write_file(&resume.join("state.json"), serde_json::to_string_pretty(&st).unwrap_or_default())?;
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    // The checkpoint on disk holds the best epoch's weights; complete its record.
    let best = Model::load(&o.out, Device::Cpu)?;
    let mut best = best;
    write_checkpoint(&mut best, o, &st, true)?;
    Ok(TrainReport {
        epochs_run: st.epochs_done,
        best_epoch: st.best_epoch,
        best_val: st.best_val,
        train_loss: st.train_loss.clone(),
        val_loss: st.val_loss.clone(),
        windows_per_s: st.train_windows as f64 / st.train_seconds.max(1e-9),
        stopped_early,
        resumed_from,
        takeover_windows: weights.as_ref().zip(takeover_set).map(|(w, i)| w.weighted[i]),
        bifurcation_windows: weights.as_ref().zip(bifurcation_set).map(|(w, i)| w.weighted[i]),
        trial_labels: trial_labels(cache, &[train_eps.as_slice(), val_eps.as_slice()].concat()),
    })
}

fn write_checkpoint(model: &mut Model, o: &TrainOptions, st: &TrainState, final_: bool) -> Result<()> {
    let t = &mut model.toml_mut().training;
    let mut set = |k: &str, v: toml::Value| {
        t.insert(k.to_string(), v);
    };
    set("split", o.split.name().into());
    set("data", o.data.display().to_string().into());
    set("optimiser", "adam".into());
    set("lr", o.lr.into());
    set("schedule", "cosine annealing per epoch".into());
    set("batch", (o.batch as i64).into());
    set("batching", format!("{:?}", o.batching).to_lowercase().into());
    set("window_stride", (o.stride as i64).into());
    if let Some(f) = o.window_fps {
        set("window_fps", f.into());
    }
    set("preroll", o.preroll.into());
    set("history_noise", o.history_noise.into());
    if o.history_hold > 0 {
        set("history_hold", (o.history_hold as i64).into());
    }
    set("goal_augment", o.goal_augment.into());
    if o.goal_norm == GoalNorm::Pooled {
        set("goal_norm", "pooled".into());
    }
    if o.goal_noise > 0.0 {
        set("goal_noise", o.goal_noise.into());
    }
    if o.first_weight != 1.0 {
        set("first_weight", o.first_weight.into());
    }
    if let Some(init) = &o.init {
        set("init", init.display().to_string().into());
        if o.restat {
            set("restat", true.into());
        }
    }
    if o.takeover_weight != 1.0 {
        set("takeover_weight", o.takeover_weight.into());
        set("takeover_lead_s", o.takeover_lead_s.into());
    }
    if o.bifurcation_weight != 1.0 {
        set("bifurcation_weight", o.bifurcation_weight.into());
    }
    if let Some(v) = o.new_lr {
        set("new_lr", v.into());
    }
    set("epochs_max", (o.epochs as i64).into());
    set("patience", (o.patience as i64).into());
    set("seed", (o.seed as i64).into());
    set("epochs_run", (st.epochs_done as i64).into());
    set("best_epoch", (st.best_epoch as i64).into());
    set("finished", final_.into());
    let m = &mut model.toml_mut().metrics;
    m.insert("val_mse".into(), st.best_val);
    if let Some(l) = st.train_loss.get(st.best_epoch.saturating_sub(1)) {
        m.insert("train_mse".into(), *l);
    }
    m.insert("train_windows_per_s".into(), st.train_windows as f64 / st.train_seconds.max(1e-9));
    model.save(&o.out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::EncoderConfig;
    use crate::record::dataset::Normalizer;

    #[test]
    fn a_goal_is_its_targets_in_its_own_anatomy() {
        let t = |n| Target::new(n).unwrap();
        // Anatomy 3 has P1 and P2, anatomy 7 P1 only, the real rig (None) P2.
        let goals: BTreeMap<GoalKey, i64> = [((Some(3), t(1)), 10), ((Some(3), t(2)), 11), ((Some(7), t(1)), 20), ((None, t(2)), 30)].into_iter().collect();
        assert_eq!(goal_for(&goals, (Some(7), t(1)), &Goals::True), 20, "anatomy 7's P1, not anatomy 3's");
        assert_eq!(goal_for(&goals, (Some(3), t(1)), &Goals::True), 10);
        assert_eq!(goal_for(&goals, (None, t(2)), &Goals::True), 30);
        // No demonstration of P1 in anatomy 9: another anatomy's P1 stands in.
        assert_eq!(goal_for(&goals, (Some(9), t(1)), &Goals::True), 10);
        // The false goal stays in the anatomy: P1 of anatomy 3 is shown its P2.
        assert_eq!(goal_for(&goals, (Some(3), t(1)), &Goals::False), 11);
        assert_eq!(goal_for(&goals, (Some(3), t(2)), &Goals::False), 10);
        // And it is named as the target it shows (what a goal-target head reads).
        assert_eq!(goal_choice(&goals, (Some(3), t(1)), &Goals::False), (11, t(2)));
        assert_eq!(goal_choice(&goals, (Some(9), t(1)), &Goals::True), (10, t(1)));
    }

    #[test]
    fn horizon_weights_put_the_first_command_at_its_weight_and_keep_the_mean() {
        let w: Vec<f32> = Vec::try_from(horizon_weights(4, 3.0)).unwrap();
        assert_eq!(w.len(), 12);
        assert!((w.iter().sum::<f32>() / 12.0 - 1.0).abs() < 1e-6);
        assert!((w[0] / w[3] - 3.0).abs() < 1e-6 && w[0] == w[2] && w[3] == w[11]);
        let plain: Vec<f32> = Vec::try_from(horizon_weights(4, 1.0)).unwrap();
        assert!(plain.iter().all(|&v| (v - 1.0).abs() < 1e-6));
    }

    #[test]
    fn goal_noise_is_its_size_in_z_units_in_every_feature() {
        tch::manual_seed(2);
        let goal = Tensor::ones([4000, 2], (Kind::Float, Device::Cpu));
        let std = Tensor::from_slice(&[0.01f32, 2.0]);
        assert_eq!(noisy_goals(&goal, &std, 0.0), goal, "no noise: the goals as they are");
        let z = (noisy_goals(&goal, &std, 0.5) - &goal) / &std;
        let (m, s) = (z.mean_dim(0, false, Kind::Float), z.std_dim(0, false, false));
        for f in 0..2 {
            assert!(m.double_value(&[f]).abs() < 0.05 && (s.double_value(&[f]) - 0.5).abs() < 0.05, "feature {f}: mean {m}, std {s}");
        }
    }

    #[test]
    fn history_noise_shifts_half_the_windows_by_one_offset_each() {
        tch::manual_seed(3);
        let clean = Tensor::zeros([400, 50, 3], (Kind::Float, Device::Cpu));
        let noisy = perturb_history(&clean, 0.5);
        let d = &noisy - &clean;
        // Per window: untouched, or shifted by an offset that dominates the per-tick noise.
        let mean = d.mean_dim(1, false, Kind::Float); // [400, 3]
        let spread = d.std_dim(1, false, false); // [400, 3]
        let moved: Vec<f32> = Vec::try_from(d.abs().amax(&[1i64, 2][..], false)).unwrap();
        let shifted = moved.iter().filter(|m| **m > 0.0).count();
        assert!((140..260).contains(&shifted), "{shifted} of 400 windows shifted");
        let offset_std = mean.square().sum(Kind::Float).double_value(&[]) / (shifted as f64 * 3.0);
        assert!((offset_std.sqrt() - 0.5).abs() < 0.06, "offset std {}", offset_std.sqrt());
        let tick_std = spread.square().sum(Kind::Float).double_value(&[]) / (shifted as f64 * 3.0);
        assert!((tick_std.sqrt() - 0.05).abs() < 0.01, "per-tick std {}", tick_std.sqrt());
        assert_eq!(perturb_history(&clean, 0.0).abs().sum(Kind::Float).double_value(&[]), 0.0);
        // With axis positions: the commands shifted, the positions as recorded.
        let six = Tensor::ones([400, 50, 6], (Kind::Float, Device::Cpu));
        let d = perturb_history(&six, 0.5) - &six;
        assert!(d.narrow(2, 0, 3).abs().max().double_value(&[]) > 0.1);
        assert_eq!(d.narrow(2, 3, 3).abs().max().double_value(&[]), 0.0);
    }

    #[test]
    fn history_hold_freezes_the_newest_states_of_about_half_the_windows() {
        tch::manual_seed(5);
        // Window b, position t, feature f holds 1000 b + 10 t + f: every value tells where it came from.
        let (b, n, f) = (200i64, 50i64, 6i64);
        let states = (Tensor::arange(b, (Kind::Float, Device::Cpu)).view([b, 1, 1]) * 1000.0 + Tensor::arange(n, (Kind::Float, Device::Cpu)).view([1, n, 1]) * 10.0 + Tensor::arange(f, (Kind::Float, Device::Cpu)).view([1, 1, f])).contiguous();
        let held = hold_history(&states, 2);
        let changed: Vec<bool> = (0..b).map(|i| held.get(i).not_equal_tensor(&states.get(i)).any().int64_value(&[]) == 1).collect();
        let count = changed.iter().filter(|c| **c).count();
        assert!((70..130).contains(&count), "{count} of {b} windows held");
        for (i, &c) in changed.iter().enumerate() {
            let (h, s) = (held.get(i as i64), states.get(i as i64));
            // Positions 0..47 always as they were; 48 and 49 hold position 47's values when held.
            assert!(h.narrow(0, 0, n - 2).equal(&s.narrow(0, 0, n - 2)));
            let newest = h.narrow(0, n - 2, 2);
            let want = if c { s.narrow(0, n - 3, 1).expand([2, f], false) } else { s.narrow(0, n - 2, 2) };
            assert!(newest.equal(&want), "window {i}");
        }
        assert!(hold_history(&states, 0).equal(&states));
        // More than the window holds: all but its first position.
        let all = hold_history(&states, 99);
        assert_eq!(all.size(), states.size());
    }

    /// True in a process of this test alone (then run the test's body);
    /// otherwise runs the test binary again for this test alone, checks that
    /// it passed, and gives false. Dropout draws from libtorch's one global
    /// generator, so a test that other tests run beside (the harness's
    /// threads) draws other numbers, and two trainings of one seed differ.
    fn in_a_process_alone(test: &str) -> bool {
        if std::env::var_os("CATHNAV_TEST_ALONE").is_some() {
            return true;
        }
        let exe = std::env::current_exe().expect("the test binary's path");
        let out = std::process::Command::new(exe).args([test, "--exact", "--test-threads=1"]).env("CATHNAV_TEST_ALONE", "1").output().expect("the test binary runs again");
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success() && stdout.contains("1 passed"), "{test} alone:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
        false
    }

    /// The small preset's options for a test run of `epochs` into `out`.
    fn small_options(data: &Path, cache_root: &Path, src: &EncoderSource, out: &Path, epochs: usize) -> TrainOptions {
        TrainOptions {
            data: data.to_path_buf(),
            cache_root: cache_root.to_path_buf(),
            split: SplitKind::Episode,
            preset: "small".into(),
            model: ModelKind::DinoCva,
            variant: Variant::Full,
            encoder: src.clone(),
            out: out.to_path_buf(),
            epochs,
            batch: 16,
            lr: 1e-3,
            patience: 10,
            seed: 4,
            batching: Batching::Neighbours,
            stride: 8,
            val_stride: 8,
            restart: false,
            progress: false,
            stop_after: None,
            preroll: true,
            history_noise: 0.0,
            history_hold: 0,
            goal_augment: false,
            goal_norm: GoalNorm::Feature,
            goal_noise: 0.0,
            init: None,
            restat: false,
            goal_relative: false,
            goal_patches: false,
            goal_target: false,
            depth_waves: 0,
            new_lr: None,
            positions: false,
            horizon: 1,
            window_fps: None,
            first_weight: 1.0,
            mlp: None,
            goal_skip: false,
            goal_query: false,
            takeover_weight: 1.0,
            bifurcation_weight: 1.0,
            takeover_lead_s: 2.0,
        }
    }

    /// Issue 42 item 4: an episode a policy drove until the operator took
    /// over (a console trial's) trains on the operator's ticks only: the
    /// policy's own commands are no labels, no window's target is one, and
    /// `--takeover-weight` weighs the operator's correction after the takeover.
    #[test]
    fn a_console_trial_episode_trains_on_the_operators_ticks_only() {
        use crate::record::reader::{EpisodeReader, Item};
        use crate::rig::{CommandSource, Mode};
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        let ds = super::super::test_dataset(&data, 1, "P1");
        let file = ds.episodes[0].path.clone();
        let copy = tmp.path().join("policy-then-operator.mcap");
        let mut r = EpisodeReader::open(&file).unwrap();
        let mut rec = crate::record::EpisodeRecorder::create(&copy, r.meta().clone()).unwrap();
        let mut i = 0u64;
        let mut half = None;
        while let Some(item) = r.next_item() {
            match item.unwrap() {
                Item::Frame(f) => rec.writer().write_encoded(f.time, &f.format, &f.data).unwrap(),
                Item::Tick(mut t) => {
                    let h = 60;
                    (t.mode, t.source, t.intervention) = if i < h { (Mode::Autonomous, CommandSource::Policy, false) } else { (Mode::Manual, CommandSource::Operator, i == h) };
                    if i == h {
                        half = Some(i as usize);
                    }
                    rec.write_tick(&t).unwrap();
                    i += 1;
                }
                Item::Event(e) => rec.write_event(&e).unwrap(),
            }
        }
        rec.close().unwrap();
        std::fs::rename(&copy, &file).unwrap();
        let ds = crate::record::dataset::Dataset::open(&data).unwrap();
        let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
        let cache = FeatureCache::open_or_build(&ds, &tmp.path().join("cache"), &src, &mut super::super::cache::Quiet).unwrap();
        let ep = &cache.index.episodes[0];
        let h = half.unwrap();
        // The ticks the policy drove, and the still ones the expert ended on (the operator has stopped: no correction).
        let spans = ep.policy_ticks.clone().unwrap();
        assert_eq!(spans[0], (0, h as u32), "the ticks the policy drove");
        assert!(spans[1..].iter().all(|&(a, b)| a as usize > h && b as usize == ep.ticks() && (a as usize..b as usize).all(|t| ep.states[t] == [0.0; 3])), "{spans:?}");
        let (labels, none) = ep.label_ticks().unwrap();
        assert_eq!(labels + none, ep.ticks());
        assert_eq!(trial_labels(&cache, &[0]), Some(TrialLabels { episodes: 1, labels, no_labels: none }));
        assert!(!ep.labelled(h - 1, 1) && ep.labelled(h, 1) && ep.rollout(), "the policy's tick has no label, the operator's has");
        let mut ws = windows(&cache, &[0], 8, 1, 1);
        let before = ws.len();
        ws.retain(|w| ep.labelled(w.next(8), 3));
        assert!(ws.len() < before && !ws.is_empty(), "{} of {before} windows kept", ws.len());
        assert!(ws.iter().all(|w| w.next(8) >= h), "no window's target is a policy tick");
        let spans = takeover_spans(&cache, &[0], 10).unwrap();
        assert_eq!(spans[&0], vec![(h, h + 10)], "the operator's correction after the takeover is weighed");
    }

    /// A feature cache whose tokens are NaN (a damaged disk) is named as
    /// damaged; it used to be blamed on the learning rate.
    #[test]
    fn a_damaged_feature_cache_is_named_not_blamed_on_the_learning_rate() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = super::super::test_dataset(&tmp.path().join("data"), 3, "P1");
        let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
        let root = tmp.path().join("cache");
        let cache = FeatureCache::open_or_build(&ds, &root, &src, &mut super::super::cache::Quiet).unwrap();
        let tokens = cache.dir.join(super::super::cache::TOKENS_NAME);
        let n = std::fs::metadata(&tokens).unwrap().len() as usize;
        drop(cache);
        std::fs::write(&tokens, vec![0xffu8; n]).unwrap(); // f16 0xffff is NaN
        let cache = FeatureCache::open_or_build(&ds, &root, &src, &mut super::super::cache::Quiet).unwrap();
        let o = small_options(&ds.root, &root, &src, &tmp.path().join("out"), 1);
        let e = train(&o, &ds, &cache).map(|_| ()).expect_err("training on NaN tokens fails").to_string();
        assert!(e.contains("feature cache") && e.contains("damaged") && !e.contains("lower --lr"), "{e}");
    }

    #[test]
    fn splits_stats_windows_and_resume() {
        // Two trainings of one seed must match to the bit.
        if !in_a_process_alone("learn::train::tests::splits_stats_windows_and_resume") {
            return;
        }
        let tmp = tempfile::tempdir().unwrap();
        let ds = super::super::test_dataset(&tmp.path().join("data"), 3, "P1,P2");
        let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
        let cache = FeatureCache::open_or_build(&ds, &tmp.path().join("cache"), &src, &mut super::super::cache::Quiet).unwrap();
        // Episode split: of three episodes per target, the first trains, the next validates, the last tests.
        let tr = split_episodes(&ds, &cache, SplitKind::Episode, SplitName::Train).unwrap();
        let va = split_episodes(&ds, &cache, SplitKind::Episode, SplitName::Val).unwrap();
        let te = split_episodes(&ds, &cache, SplitKind::Episode, SplitName::Test).unwrap();
        assert_eq!((tr.len(), va.len(), te.len()), (2, 2, 2));
        assert!(tr.iter().all(|e| !va.contains(e) && !te.contains(e)));
        // Statistics from the training split only, as the dataset's Normalizer.
        let s = state_stats(&cache, &tr);
        let nz = Normalizer::from_training(&ds, SplitKind::Episode).unwrap();
        for a in 0..3 {
            assert!((s.mean[a] - nz.mean[a]).abs() < 1e-4 && (s.std[a] - nz.std[a]).abs() < 1e-4, "axis {a}: {s:?} vs {nz:?}");
        }
        // The scenario split of P1, P2 has no validation target: a clear error.
        let e = split_episodes(&ds, &cache, SplitKind::Scenario, SplitName::Val).err().unwrap().to_string();
        assert!(e.contains("P5"), "{e}");
        // Windows: T - N per episode, the target the next tick's state.
        let ws = windows(&cache, &tr[..1], 8, 1, 1);
        assert_eq!(ws.len(), cache.index.episodes[tr[0]].ticks() - 8);
        let goals = goal_frames(&cache);
        // Goal augmentation: each window one of its target's demonstrations' last frames, not always the first's.
        let all: Vec<usize> = (0..cache.index.episodes.len()).collect();
        let pool = goal_pool(&cache, &all);
        let p1 = goal_key(&cache.index.episodes[tr[0]]);
        assert_eq!(pool[&p1].len(), 3);
        assert_eq!(pool[&p1][0], goals[&p1], "the fixed goal is the pool's first");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (g, drawn) = augmented_goals(&cache, &ws[..40], &pool, &goals, false, &mut rng);
        let picked: std::collections::BTreeSet<i64> = (0..40).map(|i| *pool[&p1].iter().find(|&&f| g.get(i).equal(&cache.cls(f))).expect("a goal from the pool")).collect();
        assert!(picked.len() >= 2, "one goal for every window: {picked:?}");
        assert_eq!(drawn.iter().copied().collect::<std::collections::BTreeSet<i64>>(), picked, "the frames drawn are the goals given");
        // Per episode (a goal-patches head's): one draw for all of an episode's windows.
        let (_, drawn) = augmented_goals(&cache, &ws[..40], &pool, &goals, true, &mut rng);
        assert!(drawn.iter().all(|&f| f == drawn[0]) && pool[&p1].contains(&drawn[0]), "{drawn:?}");
        // Such a batch carries each distinct frame's goal image whole.
        let b = make_batch(&cache, &ws[..4], 8, &StateInput { stats: s, positions: None, zero: false }, &goals, &Goals::True, FrameInput::WithGoalPatches, None);
        let gp = b.goal_patches.as_ref().expect("goal patches");
        assert_eq!(gp.size(), b.frames.size());
        assert!(gp.get(3).equal(&cache.gather(&[goals[&p1]]).get(0)), "each frame's goal is its window's");
        let plain = StateInput { stats: s, positions: None, zero: false };
        let b = make_batch(&cache, &ws[..4], 8, &plain, &goals, &Goals::True, FrameInput::Frames, None);
        assert_eq!(b.frames.size()[0], 11, "four neighbouring windows of 8 share frames: 11 distinct");
        let want = cache.index.episodes[tr[0]].states[8];
        let got: Vec<f32> = Vec::try_from(b.target.get(0)).unwrap();
        assert_eq!(got, want.to_vec());
        // A pre-roll window: the rig at rest on the first frame, then the episode's first ticks.
        let pre = preroll_windows(&cache, &tr[..1], 8, 1, 1);
        assert_eq!(pre.len(), 8);
        // The window seen when autonomy is engaged at rest: all positions at rest, target the first command.
        let b = make_batch(&cache, &[pre[0]], 8, &plain, &goals, &Goals::True, FrameInput::Frames, None);
        assert_eq!(pre[0].pre, 8);
        assert_eq!(b.frames.size()[0], 1, "only the first frame");
        let st: Vec<f32> = Vec::try_from(b.states.reshape([-1])).unwrap();
        let zero = s.normalise(crate::rig::JoystickState::ZERO);
        assert!(st.chunks(3).all(|c| c == &zero[..]));
        let got: Vec<f32> = Vec::try_from(b.target.get(0)).unwrap();
        assert_eq!(got, cache.index.episodes[tr[0]].states[0].to_vec());
        let w = WindowRef::at(tr[0], 0, 3);
        let b = make_batch(&cache, &[w], 8, &plain, &goals, &Goals::True, FrameInput::Frames, None);
        let st: Vec<f32> = Vec::try_from(b.states.reshape([-1])).unwrap();
        let zero = s.normalise(crate::rig::JoystickState::ZERO);
        assert_eq!(&st[..3], &zero[..]);
        assert_eq!(&st[6..9], &zero[..]);
        assert_eq!(&st[9..12], &s.normalise(crate::rig::JoystickState::new(cache.index.episodes[tr[0]].states[0][0], cache.index.episodes[tr[0]].states[0][1], cache.index.episodes[tr[0]].states[0][2]))[..]);
        assert_eq!(b.frames.size()[0], 5, "frame 0 (pre-roll and tick 0) and ticks 1..4");
        let got: Vec<f32> = Vec::try_from(b.target.get(0)).unwrap();
        assert_eq!(got, cache.index.episodes[tr[0]].states[5].to_vec());
        // A longer horizon: the next command first, then those after it; the last held at the end.
        let ep0 = &cache.index.episodes[tr[0]];
        let ahead: Vec<f32> = Vec::try_from(ahead_targets(&cache, &[w], 8, 3).reshape([-1])).unwrap();
        assert_eq!(ahead, [ep0.states[5], ep0.states[6], ep0.states[7]].concat());
        let end = WindowRef::at(tr[0], ep0.ticks() - 9, 0);
        let ahead: Vec<f32> = Vec::try_from(ahead_targets(&cache, &[end], 8, 3).reshape([-1])).unwrap();
        let last = ep0.states[ep0.ticks() - 1];
        assert_eq!(ahead, [last, last, last].concat());
        // A window at a third of the recordings' rate: frames three ticks
        // apart, its targets still every tick after its newest frame.
        let slow = windows(&cache, &tr[..1], 8, 1, 3);
        assert_eq!(slow.len(), ep0.ticks() - (7 * 3 + 1), "each window's newest frame has a tick after it");
        let w3 = slow[2];
        assert_eq!((0..8).map(|p| w3.tick(p).unwrap()).collect::<Vec<_>>(), vec![2, 5, 8, 11, 14, 17, 20, 23]);
        let b = make_batch(&cache, &[w3], 8, &plain, &goals, &Goals::True, FrameInput::Frames, None);
        assert_eq!(b.frames.size()[0], 8, "eight frames, none shared");
        assert!(b.frames.get(1).equal(&cache.gather(&[ep0.frame(5)]).get(0)), "position 1 is tick 5's frame");
        let st: Vec<f32> = Vec::try_from(b.states.reshape([-1])).unwrap();
        assert_eq!(&st[3..6], &s.normalise(crate::rig::JoystickState::from_array(ep0.states[5]))[..]);
        let ahead: Vec<f32> = Vec::try_from(ahead_targets(&cache, &[w3], 8, 3).reshape([-1])).unwrap();
        assert_eq!(ahead, [ep0.states[24], ep0.states[25], ep0.states[26]].concat());
        // Its pre-roll: at rest before the episode, three ticks a frame.
        let pre3 = preroll_windows(&cache, &tr[..1], 8, 1, 3);
        assert_eq!((pre3[0].next(8), pre3[1].next(8), pre3[2].next(8)), (0, 1, 4));
        assert_eq!((pre3[2].tick(5), pre3[2].tick(6), pre3[2].tick(7)), (None, Some(0), Some(3)));
        // A window longer than its episode (8 frames a quarter of it apart)
        // has no recorded window: its ticks are all pre-roll, one window per
        // frame step up to the last frame with a tick after it.
        let q = ep0.ticks() / 4;
        assert!(windows(&cache, &tr[..1], 8, q, q).is_empty());
        let all_pre = preroll_windows(&cache, &tr[..1], 8, q, q);
        let next: Vec<usize> = all_pre.iter().map(|w| w.next(8)).collect();
        assert_eq!(&next[..3], &[0, 1, q + 1]);
        assert!(next.windows(2).skip(1).all(|p| p[1] == p[0] + q), "{next:?}");
        assert!(next.last().is_some_and(|&t| t < ep0.ticks() && t + q >= ep0.ticks()), "{next:?} of {}", ep0.ticks());
        // Every other one at a stride of two frame steps.
        assert_eq!(preroll_windows(&cache, &tr[..1], 8, 2 * q, q).len(), all_pre.len().div_ceil(2));
        // With the axis positions: six numbers a tick, the last three the
        // recorded positions z-scored (the pre-roll at the first tick's).
        let ep = &cache.index.episodes[tr[0]];
        let recorded = ep.positions.as_ref().expect("the cache keeps positions");
        assert_eq!(recorded.len(), ep.ticks());
        assert!(recorded.iter().any(|p| p[0] > recorded[0][0] + 1.0), "the catheter advanced");
        let ps = position_stats(&cache, &tr).unwrap();
        assert!(ps.std[0] > 1.0, "{ps:?}");
        let with = StateInput { stats: s, positions: Some(ps), zero: false };
        let b = make_batch(&cache, &[w], 8, &with, &goals, &Goals::True, FrameInput::Frames, None);
        assert_eq!(b.states.size(), vec![1, 8, 6]);
        let st: Vec<f32> = Vec::try_from(b.states.reshape([-1])).unwrap();
        let z = |p: [f32; 3]| ps.z(p);
        assert_eq!(&st[..3], &zero[..]);
        assert_eq!(&st[3..6], &z(recorded[0])[..], "pre-roll: where the first tick began");
        assert_eq!(&st[6 * 7 + 3..6 * 8], &z(recorded[4])[..], "the window's last position is tick 4");
        // Neighbour batches stay within an episode; random ones cover every window once.
        let all = windows(&cache, &tr, 8, 1, 1);
        for bt in batches(&all, 16, Batching::Neighbours, 1) {
            assert!(bt.iter().all(|w| w.episode == bt[0].episode));
        }
        assert_eq!(batches(&all, 16, Batching::Random, 1).iter().map(|b| b.len()).sum::<usize>(), all.len());

        // Two epochs in one go equal one epoch, then a resumed second one.
        let opts = |out: &Path, epochs: usize| small_options(&ds.root, &tmp.path().join("cache"), &src, out, epochs);
        let a = tmp.path().join("a");
        let ra = train(&opts(&a, 2), &ds, &cache).unwrap();
        let b = tmp.path().join("b");
        let mut cut = opts(&b, 2);
        cut.stop_after = Some(1);
        let r1 = train(&cut, &ds, &cache).unwrap();
        assert_eq!(r1.epochs_run, 1);
        let r2 = train(&opts(&b, 2), &ds, &cache).unwrap();
        assert_eq!(r2.resumed_from, 1);
        assert_eq!(r2.val_loss, ra.val_loss, "resumed after epoch 1 = the uninterrupted run");
        assert!(ra.val_loss.iter().all(|v| v.is_finite()));
        // A resume with other settings is refused.
        let mut other = opts(&b, 3);
        other.seed = 5;
        assert!(train(&other, &ds, &cache).err().unwrap().to_string().contains("--restart"));
        // --init: a run that starts from `a` with a learning rate too small to
        // move it validates as `a`'s best epoch did, and keeps `a`'s normalisation.
        let c = tmp.path().join("c");
        let mut from_a = opts(&c, 1);
        from_a.init = Some(a.clone());
        from_a.lr = 1e-12;
        from_a.history_noise = 0.3;
        let mut pooled = from_a.clone();
        pooled.goal_norm = GoalNorm::Pooled;
        let e = train(&pooled, &ds, &cache).err().unwrap().to_string();
        assert!(e.contains("--goal-norm pooled") && e.contains("--init"), "{e}");
        let rc = train(&from_a, &ds, &cache).unwrap();
        let last_a = ra.val_loss.iter().copied().fold(f64::INFINITY, f64::min);
        assert!((rc.val_loss[0] - last_a).abs() < 1e-6 * last_a.max(1e-6), "{} vs {last_a}", rc.val_loss[0]);
        let (ma, mc) = (Model::load(&a, Device::Cpu).unwrap(), Model::load(&c, Device::Cpu).unwrap());
        assert_eq!(ma.stats(), mc.stats());
        assert_eq!(ma.toml().goal_stats, mc.toml().goal_stats);
        // --goal-query from `a` (which has no goal projection): it starts at
        // zero, so the run starts from `a`'s answers, and it is saved.
        let gq = tmp.path().join("gq");
        let mut from_a_gq = from_a.clone();
        from_a_gq.out = gq.clone();
        from_a_gq.goal_query = true;
        let rq = train(&from_a_gq, &ds, &cache).unwrap();
        assert!((rq.val_loss[0] - last_a).abs() < 1e-6 * last_a.max(1e-6), "goal query from a: {} vs {last_a}", rq.val_loss[0]);
        let mq = Model::load(&gq, Device::Cpu).unwrap();
        assert!(mq.vs().variables().contains_key("goal_proj.weight"), "the goal projection is saved");
        // And a goal-query checkpoint without --goal-query is refused, not cut down.
        let mut from_gq = opts(&tmp.path().join("f"), 1);
        from_gq.init = Some(gq.clone());
        let e = train(&from_gq, &ds, &cache).err().unwrap().to_string();
        assert!(e.contains("--goal-query") && e.contains("policy.toml"), "{e}");
        let mut no_goal_gq = opts(&tmp.path().join("e"), 1);
        no_goal_gq.goal_query = true;
        no_goal_gq.variant = Variant::NoGoal;
        assert!(train(&no_goal_gq, &ds, &cache).err().unwrap().to_string().contains("--goal-query"));
        // A checkpoint of another variant is refused, naming it.
        let mut wrong = opts(&tmp.path().join("d"), 1);
        wrong.variant = Variant::NoGoal;
        wrong.init = Some(a.clone());
        let e = train(&wrong, &ds, &cache).err().unwrap().to_string();
        assert!(e.contains("policy.toml") && e.contains("--init"), "{e}");
    }
}
