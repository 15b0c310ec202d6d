//! The policy's errors: each names the file or tensor at fault and the fix.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("{file}: cannot read the weights ({reason}); is it a complete safetensors file? Copy it again if it was truncated")]
    Read { file: PathBuf, reason: String },
    #[error("{file}: tensor `{name}` is missing; the file does not hold these weights (fix: point at the right file or preset)")]
    Missing { file: PathBuf, name: String },
    #[error("{file}: tensor `{name}` has shape {found:?}, expected {expected:?} (fix: the configuration in policy.toml must match the weights)")]
    Shape { file: PathBuf, name: String, found: Vec<i64>, expected: Vec<i64> },
    #[error("{file}: tensor `{name}` is {found}, expected float32, float16 or bfloat16 (fix: save the weights in one of them)")]
    Dtype { file: PathBuf, name: String, found: String },
    #[error("{file}: unexpected tensor `{name}`; the file holds a different model (fix: check the preset and the file)")]
    Unexpected { file: PathBuf, name: String },
    #[error("{file}: the names are neither official DINOv2 nor Hugging Face Dinov2Model (first: `{first}`)")]
    UnknownNames { file: PathBuf, first: String },
    #[error("unknown preset `{0}` (fix: use `paper`, `demo` or `small`)")]
    UnknownPreset(String),
    #[error("{file}: {reason}")]
    Config { file: PathBuf, reason: String },
    /// Writing a checkpoint failed (a full disk, a folder without write
    /// permission): not the input's fault.
    #[error("{file}: cannot write ({reason}); check the disk's free space (df -h) and the folder's permissions")]
    Write { file: PathBuf, reason: String },
    #[error("image {file}: {reason}")]
    Image { file: PathBuf, reason: String },
    #[error("{0}")]
    Input(String),
    #[error("the policy worker has stopped")]
    WorkerGone,
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

impl PolicyError {
    /// Whether the user's input is at fault (a file, a value), not the
    /// machine: the command line exits 2 for these.
    pub fn is_bad_input(&self) -> bool {
        !matches!(self, PolicyError::Write { .. } | PolicyError::WorkerGone | PolicyError::Torch(_))
    }
}

/// `name = v` within `lo..=hi`, or the error that says the range: every
/// dimension of a checkpoint is checked with it before anything is allocated.
pub(crate) fn bounded(name: &str, v: i64, lo: i64, hi: i64) -> Result<()> {
    if (lo..=hi).contains(&v) { Ok(()) } else { Err(PolicyError::Input(format!("{name} = {v} is out of range: a whole number from {lo} to {hi}"))) }
}

pub type Result<T> = std::result::Result<T, PolicyError>;
