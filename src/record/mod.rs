//! Episode recordings (DESIGN.md section 4): one MCAP file per episode,
//! written crash-safely; the reader that recovers a file a crash cut short;
//! the dataset of episodes with the paper's splits and training windows; and
//! the LeRobotDataset v3.0 export.

pub mod dataset;
pub mod lerobot;
pub mod reader;
pub mod writer;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::rig::Target;
pub use dataset::{Damaged, Dataset, EpisodeInfo, Normalizer, SplitKind, SplitName, Window, Windows};
pub use reader::{EncodedFrame, EpisodeReader, Item, Loss, RecordingSummary};
pub use writer::{EpisodeRecorder, EpisodeWriter};

/// The version of our layout inside MCAP (channels, schemas, metadata keys).
pub const FORMAT_VERSION: u32 = 1;
/// MCAP profile string written in the header.
pub const PROFILE: &str = "cathnav";
pub const TOPIC_CAMERA: &str = "/camera/top";
pub const TOPIC_TICKS: &str = "/ticks";
pub const TOPIC_EVENTS: &str = "/events";
/// The name of the metadata record that describes the episode.
pub const METADATA_NAME: &str = "cathnav.episode";
/// The name of the metadata record that holds the operator's mark
/// (key `outcome`: `succeeded`, `failed` or `unmarked`).
pub const OUTCOME_METADATA: &str = "cathnav.outcome";
/// A chunk is closed once it holds this much recording time, so a crash loses
/// at most about this much.
pub const CHUNK_NS: u64 = 1_000_000_000;

#[derive(Debug, Error)]
pub enum RecordError {
    #[error("cannot create recording {path}: {source} (check the folder exists and is writable)")]
    Create { path: PathBuf, source: std::io::Error },
    #[error("{path} exists already; choose another name or move it away")]
    Exists { path: PathBuf },
    #[error("recording {path} stopped: write failed: {message} (free disk space or choose another folder with --out)")]
    Write { path: PathBuf, message: String },
    #[error("recording {path} was already stopped by an earlier error: {message}")]
    Stopped { path: PathBuf, message: String },
    #[error("cannot open {path}: {source}")]
    Open { path: PathBuf, source: std::io::Error },
    #[error("{path} is not an MCAP recording ({message}); give a .mcap file that cathnav wrote")]
    Foreign { path: PathBuf, message: String },
    #[error("{path} has no readable data: {message}; the file is too damaged to recover")]
    Damaged { path: PathBuf, message: String },
    #[error("{path} uses recording format version {found}, this cathnav reads version {FORMAT_VERSION}; update cathnav")]
    Version { path: PathBuf, found: String },
    #[error("{path} lacks episode metadata ({missing}); it was not written by cathnav's recorder")]
    MissingMetadata { path: PathBuf, missing: String },
    #[error("{path}: a frame is {got_w}x{got_h} but the episode's camera is {want_w}x{want_h}; record each episode with one camera size")]
    FrameSize { path: PathBuf, got_w: u32, got_h: u32, want_w: u32, want_h: u32 },
    #[error("{path}: message {what} cannot be decoded: {message}")]
    Decode { path: PathBuf, what: String, message: String },
    #[error("dataset {path}: {message}")]
    Dataset { path: PathBuf, message: String },
    #[error("cannot write {path}: {message}")]
    Export { path: PathBuf, message: String },
}

impl RecordError {
    /// Bad input (a file or folder the user gave), as opposed to a fault here.
    pub fn is_bad_input(&self) -> bool {
        !matches!(self, RecordError::Create { .. } | RecordError::Write { .. } | RecordError::Stopped { .. } | RecordError::Export { .. })
    }
}

/// How camera frames are compressed in the file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    /// Lossy; `quality` 1..=100.
    Jpeg { quality: u8 },
    /// Lossless.
    Png,
}

impl Default for ImageFormat {
    fn default() -> Self {
        ImageFormat::Jpeg { quality: 90 }
    }
}

impl ImageFormat {
    /// The foxglove `CompressedImage.format` string.
    pub fn name(&self) -> &'static str {
        match self {
            ImageFormat::Jpeg { .. } => "jpeg",
            ImageFormat::Png => "png",
        }
    }
}

/// What a policy learns to answer from an episode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Labels {
    /// What the rig was sent: a demonstration (the operator drove).
    #[default]
    Commanded,
    /// The operator's stick beside what was sent: a rollout relabelled by a
    /// supervising operator (the policy drove; the stick says what the
    /// operator would have done in each place it went, as in DAgger). Such an
    /// episode only ever trains, and never gives its target's goal image.
    Stick,
}

/// What a recording is: the episode metadata record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub format_version: u32,
    /// The scenario: the target the episode drives to.
    pub scenario: Target,
    /// Unique name of the episode (the file's stem by default).
    pub episode_id: String,
    pub operator: String,
    /// `simulator` or `rig`.
    pub source: String,
    /// The rig's or simulator's configuration, as JSON.
    pub config_json: String,
    /// The simulator's seed (0 on the real rig).
    pub seed: u64,
    pub fps: f64,
    pub software_version: String,
    /// The goal in words; it is also the LeRobot task string.
    pub goal: String,
    pub camera_width: u32,
    pub camera_height: u32,
    pub image_format: ImageFormat,
    /// The training target (key `labels`, absent for a demonstration).
    #[serde(default)]
    pub labels: Labels,
}

impl EpisodeMeta {
    /// The simulated phantom an episode was recorded in (its `config`'s
    /// `anatomy`, 0 when left out); none for a real rig's episode.
    pub fn anatomy(&self) -> Option<u64> {
        if self.source != "simulator" {
            return None;
        }
        let v: serde_json::Value = serde_json::from_str(&self.config_json).ok()?;
        Some(v.get("anatomy").and_then(|a| a.as_u64()).unwrap_or(0))
    }

    /// The goal phrase used for a target.
    pub fn goal_for(target: Target) -> String {
        format!("navigate the catheter tip to target {target}")
    }

    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("format_version".into(), self.format_version.to_string());
        m.insert("scenario".into(), self.scenario.to_string());
        m.insert("episode_id".into(), self.episode_id.clone());
        m.insert("operator".into(), self.operator.clone());
        m.insert("source".into(), self.source.clone());
        m.insert("config".into(), self.config_json.clone());
        m.insert("seed".into(), self.seed.to_string());
        m.insert("fps".into(), self.fps.to_string());
        m.insert("software_version".into(), self.software_version.clone());
        m.insert("goal".into(), self.goal.clone());
        m.insert("camera_width".into(), self.camera_width.to_string());
        m.insert("camera_height".into(), self.camera_height.to_string());
        let (fmt, q) = match self.image_format {
            ImageFormat::Jpeg { quality } => ("jpeg", quality.to_string()),
            ImageFormat::Png => ("png", String::new()),
        };
        m.insert("image_format".into(), fmt.into());
        if !q.is_empty() {
            m.insert("jpeg_quality".into(), q);
        }
        if self.labels == Labels::Stick {
            m.insert("labels".into(), "stick".into());
        }
        m
    }

    /// Reads the metadata map, naming the first key missing or wrong.
    pub fn from_map(path: &Path, m: &BTreeMap<String, String>) -> Result<Self, RecordError> {
        let missing = |k: &str| RecordError::MissingMetadata { path: path.to_path_buf(), missing: format!("key '{k}'") };
        let get = |k: &str| m.get(k).cloned().ok_or_else(|| missing(k));
        let bad = |k: &str, v: &str| RecordError::MissingMetadata { path: path.to_path_buf(), missing: format!("key '{k}' has the unreadable value '{v}'") };
        let version = get("format_version")?;
        if version != FORMAT_VERSION.to_string() {
            return Err(RecordError::Version { path: path.to_path_buf(), found: version });
        }
        let parse_u64 = |k: &str| -> Result<u64, RecordError> {
            let v = get(k)?;
            v.parse().map_err(|_| bad(k, &v))
        };
        let scenario_s = get("scenario")?;
        let scenario = scenario_s.parse::<Target>().map_err(|_| bad("scenario", &scenario_s))?;
        let fps_s = get("fps")?;
        let fps: f64 = fps_s.parse().ok().filter(|f: &f64| *f > 0.0 && f.is_finite()).ok_or_else(|| bad("fps", &fps_s))?;
        let fmt = get("image_format")?;
        let image_format = match fmt.as_str() {
            "png" => ImageFormat::Png,
            "jpeg" => {
                let q = m.get("jpeg_quality").and_then(|q| q.parse().ok()).unwrap_or(90);
                ImageFormat::Jpeg { quality: q }
            }
            other => return Err(bad("image_format", other)),
        };
        let labels = match m.get("labels").map(String::as_str) {
            None | Some("commanded") => Labels::Commanded,
            Some("stick") => Labels::Stick,
            Some(other) => return Err(bad("labels", other)),
        };
        Ok(Self {
            format_version: FORMAT_VERSION,
            scenario,
            episode_id: get("episode_id")?,
            operator: m.get("operator").cloned().unwrap_or_default(),
            source: get("source")?,
            config_json: m.get("config").cloned().unwrap_or_default(),
            seed: parse_u64("seed")?,
            fps,
            software_version: m.get("software_version").cloned().unwrap_or_default(),
            goal: get("goal")?,
            camera_width: parse_u64("camera_width")? as u32,
            camera_height: parse_u64("camera_height")? as u32,
            image_format,
            labels,
        })
    }
}

#[cfg(test)]
pub(crate) mod tests;

/// How an operator marked an episode: in the recording, as the
/// `cathnav.outcome` metadata record (older files: a `NAME.mcap.outcome`
/// sidecar beside them, still read).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EpisodeOutcome {
    Succeeded,
    Failed,
    #[default]
    Unmarked,
}

impl EpisodeOutcome {
    pub fn word(self) -> &'static str {
        match self {
            EpisodeOutcome::Succeeded => "succeeded",
            EpisodeOutcome::Failed => "failed",
            EpisodeOutcome::Unmarked => "unmarked",
        }
    }

    pub fn from_word(w: &str) -> Option<Self> {
        match w.trim() {
            "succeeded" => Some(EpisodeOutcome::Succeeded),
            "failed" => Some(EpisodeOutcome::Failed),
            "unmarked" => Some(EpisodeOutcome::Unmarked),
            _ => None,
        }
    }

    /// The outcome in a recording's metadata records, if it has one.
    pub fn from_metadata(m: &std::collections::BTreeMap<String, std::collections::BTreeMap<String, String>>) -> Option<Self> {
        m.get(OUTCOME_METADATA).and_then(|r| r.get("outcome")).and_then(|w| Self::from_word(w))
    }
}

impl std::fmt::Display for EpisodeOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.word())
    }
}

/// Where older versions kept a closed episode's later mark: `NAME.mcap.outcome`.
pub fn outcome_sidecar(p: &Path) -> PathBuf {
    let mut s = p.as_os_str().to_owned();
    s.push(".outcome");
    PathBuf::from(s)
}

/// A recording's mark: its outcome record (read from the summary's index,
/// without reading the data), else an old sidecar, else unmarked.
pub fn outcome_of(path: &Path) -> EpisodeOutcome {
    reader::indexed_outcome(path).or_else(|| crate::files::read_to_string(&outcome_sidecar(path)).ok().and_then(|w| EpisodeOutcome::from_word(&w))).unwrap_or_default()
}

/// Marks a closed recording: a copy with the outcome record is written
/// beside it and renamed over it (a crash leaves the old file whole), and
/// an old sidecar is removed. Returns the bytes rewritten.
pub fn mark_outcome(path: &Path, outcome: EpisodeOutcome) -> Result<u64, RecordError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".marking");
    let tmp = PathBuf::from(tmp);
    let _ = std::fs::remove_file(&tmp);
    let _ = std::fs::remove_file(writer::partial_path(&tmp));
    reader::copy_with(path, &tmp, |w| w.writer().write_outcome(outcome))?;
    let werr = |e: std::io::Error| RecordError::Write { path: path.to_path_buf(), message: e.to_string() };
    std::fs::rename(&tmp, path).map_err(werr)?;
    writer::sync_dir(path).map_err(werr)?;
    let _ = std::fs::remove_file(outcome_sidecar(path));
    Ok(std::fs::metadata(path).map(|m| m.len()).unwrap_or(0))
}
