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

mod batch;
mod checkpoint;
mod run;
#[cfg(test)]
mod tests;
mod weights;
mod windows;

pub use batch::*;
use checkpoint::*;
pub use run::*;
pub use weights::*;
pub use windows::*;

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
