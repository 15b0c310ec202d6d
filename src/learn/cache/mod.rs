//! The feature cache: every frame of a dataset encoded once by the frozen
//! encoder, stored as f16 and memory-mapped, with each episode's commanded
//! states beside it (so training never decodes a recording again).
//!
//! Layout: `<cache>/<key>/` holding `tokens.f16` ([frames, tokens, dim],
//! little-endian f16, episode after episode), `index.json` (the episodes done
//! so far) and `complete` once every episode is in. The key is a hash of the
//! encoder source and of every recording's name, size and content, so a
//! changed recording or encoder gets a fresh cache and an unchanged one is
//! reused. An interrupted build resumes after its last whole episode.

use std::fs::OpenOptions;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::{LearnError, Result};
use crate::policy::encoder::{Encoder, EncoderSource, preprocess};
use crate::record::dataset::Dataset;
use crate::record::reader::{EpisodeReader, Item};
use crate::rig::{Frame, Target};

mod build;
mod episode;
#[cfg(test)]
mod tests;

use build::*;
pub use episode::*;

pub const TOKENS_NAME: &str = "tokens.f16";

pub const INDEX_NAME: &str = "index.json";

pub const COMPLETE_NAME: &str = "complete";

/// Frames encoded per forward pass while building.
const ENCODE_BATCH: usize = 32;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CacheIndex {
    pub key: String,
    pub encoder: EncoderSource,
    pub tokens: i64,
    pub dim: i64,
    pub episodes: Vec<CachedEpisode>,
    /// Every how many ticks a frame is encoded (1: every frame). A sparse
    /// cache serves windows whose frames are a multiple of it apart, at
    /// ticks that are multiples of it; each episode's last frame (its goal
    /// image) is encoded too.
    #[serde(default = "one", skip_serializing_if = "is_one")]
    pub frame_step: u64,
}

fn one() -> u64 {
    1
}

fn is_one(v: &u64) -> bool {
    *v == 1
}

/// A built cache, its tokens memory-mapped.
pub struct FeatureCache {
    pub dir: PathBuf,
    pub index: CacheIndex,
    /// All tokens [frames, tokens, dim], f16, viewing `_map` (no copy).
    tokens: Tensor,
    _map: Option<memmap2::Mmap>,
}

/// How frames become encoder input (`encoder::preprocess`): a cached
/// episode's tokens are reused by another cache only under the same one.
const PREPROCESS: &str = "u8aa";

/// The cache key: encoder source and every recording's name, size and content.
pub fn cache_key(ds: &Dataset, encoder: &EncoderSource, frame_step: u64) -> Result<String> {
    Ok(cache_key_and_contents(ds, encoder, frame_step)?.0)
}

/// The cache key, and each recording's content (`CachedEpisode::content`).
fn cache_key_and_contents(ds: &Dataset, encoder: &EncoderSource, frame_step: u64) -> Result<(String, Vec<String>)> {
    // The layout's version: a cache that lacks what this one keeps (the axis
    // positions since v2, the expert takeovers since v3, the anatomy since
    // v4) is built afresh, copying its tokens; v5 preprocesses frames in 8
    // bits (`encoder::preprocess`), so its tokens are encoded again.
    let sparse = if frame_step > 1 { format!("|every {frame_step}") } else { String::new() };
    let mut crc = crc32c::crc32c(format!("v5{}{sparse}", serde_json::to_string(encoder).unwrap_or_default()).as_bytes());
    let mut total = 0u64;
    let mut contents = Vec::with_capacity(ds.episodes.len());
    let mut buf = vec![0u8; 1 << 20];
    for e in &ds.episodes {
        let name = e.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        crc = crc32c::crc32c_append(crc, name.as_bytes());
        let mut f = crate::files::open(&e.path).map_err(|err| LearnError::file(&e.path, format!("cannot read: {err}")))?;
        let (mut own, mut len) = (0u32, 0u64);
        loop {
            let n = f.read(&mut buf).map_err(|err| LearnError::file(&e.path, format!("cannot read: {err}")))?;
            if n == 0 {
                break;
            }
            total += n as u64;
            len += n as u64;
            crc = crc32c::crc32c_append(crc, &buf[..n]);
            own = crc32c::crc32c_append(own, &buf[..n]);
        }
        crc = crc32c::crc32c_append(crc, &total.to_le_bytes());
        // With the preprocessing's version: tokens of another one are not reused.
        contents.push(format!("{PREPROCESS}-{own:08x}-{len:x}"));
    }
    Ok((format!("{crc:08x}-{:x}-{}", total, ds.episodes.len()), contents))
}

/// Episodes already encoded in the other complete caches under `root` for
/// the same encoder, by content: (their cache folder, the episode).
fn donors(root: &Path, own: &Path, source: &EncoderSource, tokens: i64, dim: i64, frame_step: u64) -> std::collections::HashMap<String, (PathBuf, CachedEpisode)> {
    let mut out = std::collections::HashMap::new();
    let Ok(rd) = std::fs::read_dir(root) else { return out };
    for d in rd.flatten().map(|e| e.path()).filter(|d| d != own && d.join(COMPLETE_NAME).is_file()) {
        let Ok(index) = read_index(&d.join(INDEX_NAME)) else { continue };
        if &index.encoder != source || index.tokens != tokens || index.dim != dim || index.frame_step != frame_step {
            continue;
        }
        for e in index.episodes {
            if let Some(c) = e.content.clone() {
                out.entry(c).or_insert_with(|| (d.clone(), e));
            }
        }
    }
    out
}

/// Where a dataset's caches live unless told otherwise.
pub fn default_cache_root(data: &Path) -> PathBuf {
    if data.is_dir() { data.join(".cathnav-cache") } else { data.with_extension("cathnav-cache") }
}

/// What `build` reports as it goes.
pub trait Progress {
    fn start(&mut self, total_frames: u64, done_frames: u64);
    fn advance(&mut self, frames: u64);
    fn finish(&mut self);
}

/// No progress shown.
pub struct Quiet;

impl Progress for Quiet {
    fn start(&mut self, _: u64, _: u64) {}
    fn advance(&mut self, _: u64) {}
    fn finish(&mut self) {}
}

/// An indicatif bar on stderr (hidden when stderr is not a terminal).
pub struct Bar(pub Option<indicatif::ProgressBar>);

impl Progress for Bar {
    fn start(&mut self, total: u64, done: u64) {
        let b = indicatif::ProgressBar::new(total);
        b.set_style(indicatif::ProgressStyle::with_template("caching {bar:30} {pos}/{len} frames {per_sec} ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
        b.set_position(done);
        self.0 = Some(b);
    }
    fn advance(&mut self, n: u64) {
        if let Some(b) = &self.0 {
            b.inc(n);
        }
    }
    fn finish(&mut self) {
        if let Some(b) = self.0.take() {
            b.finish_and_clear();
        }
    }
}

impl FeatureCache {
    /// Opens the cache of `ds` under `root` for `encoder`, building (or
    /// finishing) it first if needed.
    pub fn open_or_build(ds: &Dataset, root: &Path, source: &EncoderSource, progress: &mut dyn Progress) -> Result<FeatureCache> {
        Self::open_or_build_every(ds, root, source, 1, progress)
    }

    /// The same, encoding a frame every `frame_step` ticks (and each
    /// episode's last): for windows at a divisor of the recordings' rate.
    pub fn open_or_build_every(ds: &Dataset, root: &Path, source: &EncoderSource, frame_step: u64, progress: &mut dyn Progress) -> Result<FeatureCache> {
        let frame_step = frame_step.max(1);
        let (key, contents) = cache_key_and_contents(ds, source, frame_step)?;
        let dir = root.join(&key);
        if !dir.join(COMPLETE_NAME).is_file() {
            // One builder per cache folder: a second run building the same
            // cache at once is refused with the first's pid.
            std::fs::create_dir_all(root).map_err(|e| LearnError::write(root, format!("cannot create the cache folder: {e}")))?;
            let _building = crate::output::lock(&dir, "the feature cache", "dataset or --cache folder")?;
            if !dir.join(COMPLETE_NAME).is_file() {
                build(ds, &contents, &dir, &key, source, frame_step, progress)?;
            }
        }
        Self::open(&dir)
    }

    /// Opens a complete cache folder.
    pub fn open(dir: &Path) -> Result<FeatureCache> {
        if !dir.join(COMPLETE_NAME).is_file() {
            return Err(LearnError::file(dir, "is not a complete feature cache (build it with `cathnav cache --data DATASET`)"));
        }
        let index = read_index(&dir.join(INDEX_NAME))?;
        let frames: u64 = index.episodes.iter().map(|e| e.frames).sum();
        let path = dir.join(TOKENS_NAME);
        let want = frames * (index.tokens * index.dim) as u64 * 2;
        let file = std::fs::File::open(&path).map_err(|e| LearnError::file(&path, format!("cannot open: {e}")))?;
        let len = file.metadata().map(|m| m.len()).unwrap_or(0);
        if len != want {
            return Err(LearnError::file(&path, format!("holds {len} bytes, the index needs {want}; delete the cache folder to rebuild it")));
        }
        let shape = [frames as i64, index.tokens, index.dim];
        if frames == 0 {
            return Ok(FeatureCache { dir: dir.to_path_buf(), index, tokens: Tensor::zeros(shape, (Kind::Half, Device::Cpu)), _map: None });
        }
        // SAFETY: the map is read-only and lives as long as `tokens`, which
        // views it (both are fields of the cache and dropped together); the
        // file is ours and is not written while a cache is open.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| LearnError::file(&path, format!("cannot map: {e}")))?;
        let strides = [index.tokens * index.dim, index.dim, 1];
        // SAFETY: the map holds exactly frames * tokens * dim f16 values
        // (checked above) and outlives the tensor; the tensor is only read.
        let tokens = unsafe { Tensor::from_blob(map.as_ptr(), &shape, &strides, Kind::Half, Device::Cpu) };
        Ok(FeatureCache { dir: dir.to_path_buf(), index, tokens, _map: Some(map) })
    }

    pub fn frames(&self) -> i64 {
        self.tokens.size()[0]
    }

    /// Refuses windows whose frames are `step` ticks apart where this cache
    /// does not hold them (a sparse cache of another step); `who` reads them.
    pub fn check_step(&self, step: usize, who: &str) -> Result<()> {
        let align = self.index.frame_step.max(1) as usize;
        if step.is_multiple_of(align) {
            return Ok(());
        }
        Err(LearnError::file(&self.dir, format!("holds every {align}th frame; {who} reads every {step}th: build the cache for it (`cathnav train` does, by --window-fps)")))
    }

    /// Tokens of the given global frames, float32 [n, tokens, dim].
    pub fn gather(&self, frames: &[i64]) -> Tensor {
        let idx = Tensor::from_slice(frames);
        self.tokens.index_select(0, &idx).to_kind(Kind::Float)
    }

    /// The CLS token of one frame [dim].
    pub fn cls(&self, frame: i64) -> Tensor {
        self.tokens.get(frame).get(0).to_kind(Kind::Float)
    }
}

fn read_index(path: &Path) -> Result<CacheIndex> {
    let text = crate::files::read_to_string(path).map_err(|e| LearnError::file(path, format!("cannot read: {e}")))?;
    let mut index: CacheIndex = serde_json::from_str(&text).map_err(|e| LearnError::file(path, format!("is not a cache index ({e}); delete the cache folder to rebuild it")))?;
    // An index from before the waits were widened reads as a new one does.
    index.episodes.iter_mut().for_each(CachedEpisode::settle_labels);
    Ok(index)
}

fn write_index(path: &Path, index: &CacheIndex) -> Result<()> {
    let tmp = path.with_extension("json.tmp");
    super::write_file(&tmp, serde_json::to_string(index).unwrap_or_default())?;
    std::fs::rename(&tmp, path).map_err(|e| LearnError::write(path, format!("cannot write: {e}")))
}
