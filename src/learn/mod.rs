//! Learning from demonstrations (DESIGN.md section 5): the feature cache,
//! training DINO-CVA and the LSTM baseline, evaluation in the paper's table
//! layout, closed-loop trials on the simulated rig.

pub mod adam;
pub mod cache;
pub mod eval;
pub mod metrics;
pub mod model;
pub mod perception;
pub mod plots;
pub mod recipe;
pub mod report;
pub mod train;
pub mod trial;
pub mod xattn;

use std::path::PathBuf;

/// The metadata of a simulated episode (the simulator writes no recordings:
/// `sim generate` and the trials do, with this).
pub fn sim_episode_meta(cfg: &crate::sim::SimConfig, target: crate::rig::Target, episode_id: String, seed: u64, image_format: crate::record::ImageFormat) -> crate::record::EpisodeMeta {
    crate::record::EpisodeMeta {
        format_version: crate::record::FORMAT_VERSION,
        scenario: target,
        episode_id,
        operator: "expert (scripted)".into(),
        source: "simulator".into(),
        config_json: serde_json::to_string(cfg).unwrap_or_default(),
        seed,
        fps: cfg.fps,
        software_version: env!("CARGO_PKG_VERSION").into(),
        goal: crate::record::EpisodeMeta::goal_for(target),
        camera_width: cfg.camera.width,
        camera_height: cfg.camera.height,
        image_format,
        labels: Default::default(),
    }
}

/// The learning room's errors: each names the file or value and the fix.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    #[error(transparent)]
    Record(#[from] crate::record::RecordError),
    #[error(transparent)]
    Policy(#[from] crate::policy::PolicyError),
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    /// Writing failed (a full disk, no permission): the machine, not the input.
    #[error("{path}: {message}; check the disk's free space (df -h) and the folder's permissions")]
    Write { path: PathBuf, message: String },
    #[error("{0}")]
    Input(String),
    /// Another run writes the same output (a feature cache being built).
    #[error(transparent)]
    Output(#[from] crate::output::OutputError),
}

impl LearnError {
    pub fn file(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        LearnError::File { path: path.into(), message: message.into() }
    }
    pub fn write(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        LearnError::Write { path: path.into(), message: message.into() }
    }
    /// A mistake in what the user gave (exit code 2), not a failure of ours.
    pub fn is_bad_input(&self) -> bool {
        match self {
            LearnError::Record(e) => e.is_bad_input(),
            LearnError::Policy(e) => e.is_bad_input(),
            LearnError::Sim(e) => e.is_bad_input(),
            LearnError::File { .. } | LearnError::Input(_) => true,
            LearnError::Output(e) => e.is_bad_input(),
            _ => false,
        }
    }
}

pub type Result<T> = std::result::Result<T, LearnError>;

/// Writes a file, naming it on failure.
pub(crate) fn write_file(path: &std::path::Path, bytes: impl AsRef<[u8]>) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|e| LearnError::write(d, format!("cannot create the folder: {e}")))?;
    }
    crate::atomic::write(path, bytes).map_err(|e| LearnError::write(path, format!("cannot write: {e}")))
}

/// A small simulated dataset for tests: `episodes` per target of `targets`.
#[cfg(test)]
pub(crate) fn test_dataset(dir: &std::path::Path, episodes: u32, targets: &str) -> crate::record::dataset::Dataset {
    use crate::cli::record::{GenerateArgs, ImageArgs, ImageKind, generate};
    let image = ImageArgs { image_format: ImageKind::Jpeg, jpeg_quality: 90 };
    let args = GenerateArgs { episodes, seed: 1, out: dir.to_path_buf(), targets: targets.into(), image, fsync_chunks: false, log_ticks: false, anatomies: None, shard: None };
    generate(args, crate::sim::SimConfig::default()).unwrap();
    crate::record::dataset::Dataset::open(dir).unwrap()
}

/// Keeps freed memory in the process for the next batch. glibc hands large
/// blocks back to the system as they are freed, so every batch's tensors were
/// paged in (and zeroed by the kernel) again: a tenth of a training step.
/// Allocations up to 32 MiB (glibc's largest threshold) now come from the
/// heap, and the heap is not trimmed below 1 GiB.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator tunables; it is safe to call at
    // any time (glibc serialises it with allocation).
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}
