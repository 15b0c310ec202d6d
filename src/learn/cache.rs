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

pub const TOKENS_NAME: &str = "tokens.f16";
pub const INDEX_NAME: &str = "index.json";
pub const COMPLETE_NAME: &str = "complete";
/// Frames encoded per forward pass while building.
const ENCODE_BATCH: usize = 32;

/// One episode in the cache.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CachedEpisode {
    /// The recording's path when the cache was built (episodes are matched
    /// by file name and episode id, so a moved dataset keeps its cache).
    pub path: PathBuf,
    pub episode_id: String,
    pub scenario: Target,
    /// Its first frame in `tokens.f16`.
    pub first_frame: u64,
    pub frames: u64,
    /// Raw commanded state of every tick that has a picture (translation, rotation, knob).
    pub states: Vec<[f32; 3]>,
    /// For each such tick, its frame (episode-local: 0 .. frames).
    pub frame_of_tick: Vec<u32>,
    /// A relabelled rollout's training targets: the supervising operator's
    /// stick of every such tick (the state input stays `states`, what the
    /// rig was sent). None for a demonstration, whose target is the next
    /// commanded state.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<Vec<[f32; 3]>>,
    /// The recording's content (CRC-32C and length, hex): another cache of
    /// the same encoder copies this episode's tokens instead of encoding it
    /// again (a dataset that grew by a few rollouts re-encodes only those).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub content: Option<String>,
    /// The axes' positions when each such tick began (telemetry: depth mm,
    /// rotation and knob degrees), for a policy that reads them. None in a
    /// cache from before they were kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub positions: Option<Vec<[f32; 3]>>,
    /// The ticks (of those with a picture) where an intervention began: a
    /// relabelled rollout's expert took over there. Empty for a
    /// demonstration; None in a cache from before they were kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub takeovers: Option<Vec<u32>>,
    /// The simulated phantom it was recorded in (None on the real rig):
    /// its goal image is the same target's in the same anatomy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anatomy: Option<u64>,
    /// The ticks that are no one's labels, as spans [from, to), in an
    /// episode a policy drove in part (a console trial's): those the policy
    /// drove, and the operator's waits around them (`settle_labels`). None
    /// for an episode the operator or an expert drove throughout.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_ticks: Option<Vec<(u32, u32)>>,
}

/// Widens the spans a policy drove (sorted, [from, to) over `states`, the
/// commands sent) to every tick of the episode that is no correction: the
/// ticks before its first engage (the operator waits at the start: the
/// policy's episode, not a correction of it), and the still ticks (nothing
/// commanded) just before each later engage and at the episode's end (the
/// operator waits for the engage's window, or has handed back). What is
/// left are the operator's ticks from each takeover to the last one that
/// moved the rig: HG-DAgger's intervention segments (Kelly et al. 2019).
/// Idempotent, so it serves a fresh build, a donor's copy and an older index.
/// `policy` may also hold ticks no operator commanded: they join the spans.
pub fn settle_labels(states: &[[f32; 3]], policy: &[(u32, u32)]) -> Vec<(u32, u32)> {
    let still = |t: u32| states.get(t as usize).is_some_and(|s| s.iter().all(|v| *v == 0.0));
    let n = states.len() as u32;
    let mut out: Vec<(u32, u32)> = Vec::with_capacity(policy.len() + 1);
    for (i, &(mut a, b)) in policy.iter().enumerate() {
        if i == 0 {
            a = 0;
        }
        while a > 0 && still(a - 1) && out.last().is_none_or(|l| l.1 < a) {
            a -= 1;
        }
        match out.last_mut() {
            Some(l) if l.1 >= a => l.1 = l.1.max(b),
            _ => out.push((a, b)),
        }
    }
    if let Some(last) = out.last().map(|l| l.1) {
        let mut end = n;
        while end > last && still(end - 1) {
            end -= 1;
        }
        if end < n {
            match out.last_mut() {
                Some(l) if l.1 >= end => l.1 = n,
                _ => out.push((end, n)),
            }
        }
    }
    out
}

impl CachedEpisode {
    /// `policy_ticks` widened to every tick that is no correction (`settle_labels`).
    fn settle_labels(&mut self) {
        if let Some(spans) = &self.policy_ticks {
            self.policy_ticks = Some(settle_labels(&self.states, spans));
        }
    }
    /// The ticks that are labels in an episode a policy drove in part (the
    /// operator's corrections), and those that are not: None for any other.
    pub fn label_ticks(&self) -> Option<(usize, usize)> {
        let spans = self.policy_ticks.as_ref()?;
        let none: usize = spans.iter().map(|(a, b)| (b - a) as usize).sum();
        Some((self.ticks().saturating_sub(none), none))
    }
    pub fn ticks(&self) -> usize {
        self.states.len()
    }
    /// The global frame index of tick `t`.
    pub fn frame(&self, t: usize) -> i64 {
        (self.first_frame + self.frame_of_tick[t] as u64) as i64
    }
    /// Whether the ticks `from..from + k` (clamped to the episode) all have
    /// a label: not a policy's own command (a console trial's ticks before
    /// a takeover). A window whose targets include one is not trained on.
    pub fn labelled(&self, from: usize, k: usize) -> bool {
        let Some(spans) = &self.policy_ticks else { return true };
        let last = self.ticks().saturating_sub(1);
        (0..k.max(1)).all(|j| {
            let t = (from + j).min(last) as u32;
            !spans.iter().any(|(a, b)| (*a..*b).contains(&t))
        })
    }
    /// An episode that only ever trains (no goal image of its target): a
    /// relabelled rollout, or one a policy drove in part.
    pub fn rollout(&self) -> bool {
        self.labels.is_some() || self.policy_ticks.is_some()
    }
    /// The training target of the window whose next tick is `t`: the
    /// operator's stick there in a relabelled rollout, else the state sent.
    pub fn target(&self, t: usize) -> Option<[f32; 3]> {
        match &self.labels {
            Some(l) => l.get(t).copied(),
            None => self.states.get(t).copied(),
        }
    }
    /// The last frame: the tip at the target, used as the scenario's goal image.
    pub fn last_frame(&self) -> i64 {
        (self.first_frame + self.frames.saturating_sub(1)) as i64
    }
}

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

/// Encodes every episode not yet in the cache at `dir`, one whole episode at
/// a time: the index is rewritten after each, so an interruption loses at
/// most the episode being encoded.
fn build(ds: &Dataset, contents: &[String], dir: &Path, key: &str, source: &EncoderSource, frame_step: u64, progress: &mut dyn Progress) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| LearnError::write(dir, format!("cannot create the cache folder: {e}")))?;
    let encoder = Encoder::from_source(source, Path::new("."), Device::Cpu)?;
    let (p, d) = (encoder.config.tokens(), encoder.config.dim);
    // Two stages: a trained perception's tokens of each frame and the episode's goal.
    let perception = source.seen_by().map(|dir| super::perception::Perception::load(dir, Device::Cpu)).transpose()?;
    let index_path = dir.join(INDEX_NAME);
    let mut index = match read_index(&index_path) {
        Ok(i) if i.key == key && i.tokens == p && i.dim == d && i.frame_step == frame_step => i,
        _ => CacheIndex { key: key.to_string(), encoder: source.clone(), tokens: p, dim: d, episodes: Vec::new(), frame_step },
    };
    // Resume: keep the episodes the index names, in dataset order, drop the rest.
    let keep = index.episodes.iter().zip(&ds.episodes).take_while(|(c, e)| c.episode_id == e.meta.episode_id && c.path.file_name() == e.path.file_name()).count();
    index.episodes.truncate(keep);
    let frame_bytes = (p * d) as u64 * 2;
    let done_frames: u64 = index.episodes.iter().map(|e| e.frames).sum();
    let tokens_path = dir.join(TOKENS_NAME);
    let mut out = OpenOptions::new().create(true).write(true).truncate(false).open(&tokens_path).map_err(|e| LearnError::write(&tokens_path, format!("cannot open: {e}")))?;
    out.set_len(done_frames * frame_bytes).map_err(|e| LearnError::file(&tokens_path, format!("cannot resize: {e}")))?;
    use std::io::Seek;
    out.seek(std::io::SeekFrom::End(0)).map_err(|e| LearnError::file(&tokens_path, format!("cannot seek: {e}")))?;
    // Ticks are a good estimate of frames (one each) and need no decoding.
    let total: u64 = done_frames + ds.episodes[keep..].len() as u64 * 500 / frame_step;
    progress.start(total.max(done_frames), done_frames);
    let mut first_frame = done_frames;
    let donors = dir.parent().map(|root| donors(root, dir, source, p, d, frame_step)).unwrap_or_default();
    for (info, content) in ds.episodes[keep..].iter().zip(&contents[keep..]) {
        if let Some((from, e)) = donors.get(content).filter(|(_, e)| e.episode_id == info.meta.episode_id) {
            // Encoded before: copy its tokens.
            let src_path = from.join(TOKENS_NAME);
            let mut src = std::fs::File::open(&src_path).map_err(|err| LearnError::file(&src_path, format!("cannot read: {err}")))?;
            src.seek(std::io::SeekFrom::Start(e.first_frame * frame_bytes)).map_err(|err| LearnError::file(&src_path, format!("cannot seek: {err}")))?;
            let want = e.frames * frame_bytes;
            let copied = std::io::copy(&mut Read::by_ref(&mut src).take(want), &mut out).map_err(|err| LearnError::write(&tokens_path, format!("cannot write: {err} (free disk space)")))?;
            if copied != want {
                return Err(LearnError::file(&src_path, "is shorter than its index says; delete that cache folder"));
            }
            out.sync_data().map_err(|err| LearnError::write(&tokens_path, format!("cannot sync: {err}")))?;
            let mut ep = CachedEpisode { path: info.path.clone(), first_frame, anatomy: info.meta.anatomy(), ..e.clone() };
            ep.settle_labels();
            if ep.positions.is_none() || ep.takeovers.is_none() {
                // A donor from before positions (or takeovers) were kept: read them (no frame is decoded).
                let (positions, takeovers) = tick_extras(&info.path)?;
                ep.positions = Some(positions);
                ep.takeovers = Some(takeovers);
            }
            progress.advance(ep.frames);
            first_frame += ep.frames;
            index.episodes.push(ep);
            write_index(&index_path, &index)?;
            continue;
        }
        let mut r = EpisodeReader::open(&info.path)?;
        let mut ep = CachedEpisode {
            path: info.path.clone(),
            episode_id: info.meta.episode_id.clone(),
            scenario: info.meta.scenario,
            first_frame,
            frames: 0,
            states: Vec::new(),
            frame_of_tick: Vec::new(),
            labels: None,
            content: Some(content.clone()),
            positions: Some(Vec::new()),
            takeovers: Some(Vec::new()),
            anatomy: info.meta.anatomy(),
            policy_ticks: None,
        };
        let relabelled = info.meta.labels == crate::record::Labels::Stick;
        // An episode a policy drove in part (a console trial's, with the
        // operator's takeovers): the operator's ticks are labels, the
        // policy's own commands never (its ticks' targets are NaN and no
        // window learns them).
        let mut policy_spans: Vec<(u32, u32)> = Vec::new();
        let mut unmanned: Vec<(u32, u32)> = Vec::new();
        // The ceiling's cache: each frame's tokens are the simulator's truth
        // of it, rebuilt from the ticks (no frame is decoded).
        let mut truth = match source {
            EncoderSource::Truth { seen_by: Some(_), .. } => None,
            EncoderSource::Truth { .. } if info.meta.source != "simulator" => {
                return Err(LearnError::file(&info.path, format!("was recorded on {}, not the simulated rig: ground-truth tokens (`--encoder truth`) need simulated recordings", info.meta.source)));
            }
            EncoderSource::Truth { .. } => Some(crate::sim::truth::TruthReplay::new(&info.meta.config_json, info.meta.seed, info.meta.scenario).map_err(|e| LearnError::file(&info.path, e))?),
            _ => None,
        };
        // A frame's truth is its following tick's (the positions the frame shows).
        let (mut awaiting, mut truth_tokens, mut skipped_truth): (Option<bool>, Vec<f32>, Option<Vec<f32>>) = (None, Vec::new(), None);
        let mut labels = Vec::new();
        let mut pending: Vec<Frame> = Vec::new();
        let encode = |pending: &mut Vec<Frame>, out: &mut std::fs::File, goal: Option<&Frame>| -> Result<u64> {
            if pending.is_empty() {
                return Ok(0);
            }
            let t = match (&perception, goal) {
                (Some(seer), Some(goal)) => {
                    let xs: Vec<Tensor> = pending.iter().map(|f| seer.input(f, goal)).collect();
                    let mut parts = Vec::new();
                    for chunk in xs.chunks(ENCODE_BATCH.max(1)) {
                        parts.push(seer.tokens_of(&Tensor::stack(chunk, 0), d));
                    }
                    Tensor::cat(&parts, 0).to_kind(Kind::Half).contiguous()
                }
                _ => {
                    let xs: Vec<Tensor> = pending.iter().map(|f| preprocess(&f.to_image(), encoder.config.image)).collect();
                    encoder.forward(&Tensor::stack(&xs, 0))?.to_kind(Kind::Half).contiguous()
                }
            };
            let n = t.numel();
            let mut buf = vec![0u8; n * 2];
            t.copy_data_u8(&mut buf, n);
            out.write_all(&buf).map_err(|e| LearnError::write(&tokens_path, format!("cannot write: {e} (free disk space)")))?;
            let k = pending.len() as u64;
            pending.clear();
            Ok(k)
        };
        let (mut have_frame, mut takeover) = (false, TakeoverStart::default());
        // A sparse cache: the frames read so far, and the last one not encoded.
        let (mut read, mut skipped): (u64, Option<crate::record::reader::EncodedFrame>) = (0, None);
        while let Some(item) = r.next_item() {
            match item? {
                Item::Frame(f) => {
                    read += 1;
                    have_frame = true;
                    let keep = (read - 1).is_multiple_of(frame_step);
                    if truth.is_some() {
                        awaiting = Some(keep);
                        if keep {
                            skipped_truth = None;
                            ep.frames += 1;
                            progress.advance(1);
                        }
                        continue;
                    }
                    if !keep {
                        // Decoded only if it turns out to be the last (the goal image).
                        skipped = Some(f);
                        continue;
                    }
                    skipped = None;
                    pending.push(f.decode(r.path(), r.meta())?);
                    ep.frames += 1;
                    // A perception waits for the goal (the episode's last frame).
                    if pending.len() >= ENCODE_BATCH && perception.is_none() {
                        let k = encode(&mut pending, &mut out, None)?;
                        progress.advance(k);
                    }
                }
                Item::Tick(t) if have_frame || truth.is_some() => {
                    if let Some(tr) = &mut truth {
                        tr.follow(t.positions);
                        if let Some(keep) = awaiting.take() {
                            let tok = tr.tokens(p, d).map_err(|e| LearnError::file(&info.path, e))?;
                            if keep { truth_tokens.extend(tok) } else { skipped_truth = Some(tok) }
                        }
                        if !have_frame {
                            continue;
                        }
                    }
                    ep.states.push(t.commanded.to_array());
                    if let Some(p) = &mut ep.positions {
                        p.push(crate::policy::checkpoint::position_array(&t.positions));
                    }
                    if relabelled {
                        labels.push(t.joystick.to_array());
                    } else if t.source != crate::rig::CommandSource::Operator {
                        // The policy's ticks, and those no one commanded (the
                        // takeover's own tick is stopped) or another did.
                        let spans = if t.source == crate::rig::CommandSource::Policy { &mut policy_spans } else { &mut unmanned };
                        let k = ep.states.len() as u32 - 1;
                        match spans.last_mut() {
                            Some(last) if last.1 == k => last.1 = k + 1,
                            _ => spans.push((k, k + 1)),
                        }
                    }
                    if let (true, Some(k)) = (takeover.begins(t.intervention), &mut ep.takeovers) {
                        k.push(ep.frame_of_tick.len() as u32);
                    }
                    ep.frame_of_tick.push((ep.frames - 1) as u32);
                }
                _ => {}
            }
        }
        if let Some(tr) = &mut truth {
            // A last frame with no tick after it shows the catheter as it stands.
            if let Some(keep) = awaiting.take() {
                let tok = tr.tokens(p, d).map_err(|e| LearnError::file(&info.path, e))?;
                if keep { truth_tokens.extend(tok) } else { skipped_truth = Some(tok) }
            }
            if let Some(tok) = skipped_truth.take() {
                truth_tokens.extend(tok);
                ep.frames += 1;
                if let Some(last) = ep.frame_of_tick.last_mut() {
                    *last = (ep.frames - 1) as u32;
                }
            }
            if truth_tokens.len() != ep.frames as usize * (p * d) as usize {
                return Err(LearnError::file(&info.path, format!("{} frames but {} frames of ground truth", ep.frames, truth_tokens.len() / (p * d).max(1) as usize)));
            }
            let t = Tensor::from_slice(&truth_tokens).to_kind(Kind::Half).contiguous();
            let n = t.numel();
            let mut buf = vec![0u8; n * 2];
            t.copy_data_u8(&mut buf, n);
            out.write_all(&buf).map_err(|e| LearnError::write(&tokens_path, format!("cannot write: {e} (free disk space)")))?;
        }
        if let Some(f) = skipped {
            // The episode's last frame, its goal image: encoded, and its tick's frame.
            pending.push(f.decode(r.path(), r.meta())?);
            ep.frames += 1;
            if let Some(last) = ep.frame_of_tick.last_mut() {
                *last = (ep.frames - 1) as u32;
            }
        }
        // A perception's pending frames end with the episode's last (kept or
        // added above): its goal image.
        let goal = if perception.is_some() { pending.last().cloned() } else { None };
        let k = encode(&mut pending, &mut out, goal.as_ref())?;
        progress.advance(k);
        out.flush().map_err(|e| LearnError::write(&tokens_path, format!("cannot write: {e}")))?;
        out.sync_data().map_err(|e| LearnError::write(&tokens_path, format!("cannot sync: {e}")))?;
        if relabelled {
            ep.labels = Some(labels);
        }
        if !policy_spans.is_empty() {
            // In such an episode only the operator's ticks may be labels.
            policy_spans.extend(unmanned);
            policy_spans.sort_unstable();
            ep.policy_ticks = Some(settle_labels(&ep.states, &policy_spans));
        }
        first_frame += ep.frames;
        index.episodes.push(ep);
        write_index(&index_path, &index)?;
    }
    progress.finish();
    super::write_file(&dir.join(COMPLETE_NAME), b"")
}

/// Finds the ticks where an expert takeover begins: the first tick of each
/// run of intervention ticks.
#[derive(Default)]
struct TakeoverStart {
    intervening: bool,
}

impl TakeoverStart {
    fn begins(&mut self, intervention: bool) -> bool {
        let begins = intervention && !self.intervening;
        self.intervening = intervention;
        begins
    }
}

/// The axis positions of every tick that has a picture and the ticks where
/// an intervention began, as `build` keeps them.
fn tick_extras(path: &Path) -> Result<(Vec<[f32; 3]>, Vec<u32>)> {
    let mut r = EpisodeReader::open(path)?;
    let (mut out, mut takeovers, mut have_frame, mut takeover) = (Vec::new(), Vec::new(), false, TakeoverStart::default());
    while let Some(item) = r.next_item() {
        match item? {
            Item::Frame(_) => have_frame = true,
            Item::Tick(t) if have_frame => {
                if takeover.begins(t.intervention) {
                    takeovers.push(out.len() as u32);
                }
                out.push(crate::policy::checkpoint::position_array(&t.positions));
            }
            _ => {}
        }
    }
    Ok((out, takeovers))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::EncoderConfig;

    fn dataset(dir: &Path, targets: &str) -> Dataset {
        super::super::test_dataset(dir, 1, targets)
    }

    /// A console trial's episode: the operator waits (still) 3 ticks, the
    /// policy drives 4, the operator corrects 3 (moving, still, moving),
    /// waits 2 for the engage, the policy drives 2, the operator corrects 2
    /// and then stands 2. Only the corrections are labels, the still tick
    /// inside one included; settling again changes nothing.
    #[test]
    fn only_the_operators_corrections_are_labels_in_a_console_trial() {
        let (z, m) = ([0.0f32; 3], [0.5f32, 0.0, 0.0]);
        let states = [z, z, z, m, m, m, m, m, z, m, z, z, m, m, m, m, z, z];
        let policy = [(3, 7), (12, 14)];
        let settled = settle_labels(&states, &policy);
        assert_eq!(settled, vec![(0, 7), (10, 14), (16, 18)]);
        assert_eq!(settle_labels(&states, &settled), settled, "idempotent");
        // A correction to the very end keeps its last tick; no policy, no spans.
        let moving = [m, m, m, m];
        assert_eq!(settle_labels(&moving, &[(1, 2)]), vec![(0, 2)]);
        assert!(settle_labels(&moving, &[]).is_empty());
        // The engage right after the takeover's still tick: nothing between is a label.
        assert_eq!(settle_labels(&[m, z, m], &[(0, 1), (2, 3)]), vec![(0, 3)]);
    }

    /// The ceiling's cache: each frame's tokens are the simulator's truth
    /// of it, rebuilt from the recorded ticks, equal to a live run's of the
    /// same seed frame for frame (what the lockstep trial feeds the head).
    #[test]
    fn a_truth_cache_holds_each_frame_s_ground_truth_as_a_live_run_has_it() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = dataset(&tmp.path().join("data"), "P4");
        let src = EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config: EncoderConfig::DEMO, seen_by: None };
        let root = tmp.path().join("cache");
        let c = FeatureCache::open_or_build(&ds, &root, &src, &mut Quiet).unwrap();
        let e = &c.index.episodes[0];
        let meta = &ds.episodes[0].meta;
        let cfg: crate::sim::SimConfig = serde_json::from_str(&meta.config_json).unwrap();
        let ph = cfg.phantom().unwrap();
        let mut live = crate::sim::ExpertEpisode::new(cfg, ph.clone(), meta.scenario, meta.seed, false).unwrap();
        let mut view = crate::sim::truth::TruthView::new(&cfg, ph, meta.seed, meta.scenario);
        let (p, d) = (EncoderConfig::DEMO.tokens(), EncoderConfig::DEMO.dim);
        let mut n = 0;
        while let Some(t) = live.next_tick() {
            let want = Tensor::from_slice(&view.tokens(&t.state, p, d).unwrap()).reshape([p, d]).to_kind(Kind::Half).to_kind(Kind::Float);
            let got = c.gather(&[e.frame(t.index as usize)]).get(0);
            assert!(got.equal(&want), "tick {}", t.index);
            n += 1;
        }
        assert_eq!(n, e.ticks());
        // Sparse: the same truth at every third tick and the last.
        let third = FeatureCache::open_or_build_every(&ds, &root, &src, 3, &mut Quiet).unwrap();
        let t3 = &third.index.episodes[0];
        for tick in (0..e.ticks()).step_by(3).chain([e.ticks() - 1]) {
            assert!(c.gather(&[e.frame(tick)]).equal(&third.gather(&[t3.frame(tick)])), "tick {tick}");
        }
        // A truth encoder refuses pictures.
        let enc = Encoder::from_source(&src, Path::new("."), Device::Cpu).unwrap();
        assert!(enc.is_truth() && enc.forward(&Tensor::zeros([1, 3, 112, 112], (Kind::Float, Device::Cpu))).is_err());
    }

    /// Two stages: a cache of a perception's tokens holds, for each frame,
    /// what the perception sees in it beside the episode's goal image (its
    /// last frame), as the trials feed it.
    #[test]
    fn a_perception_cache_holds_what_the_perception_sees_in_each_frame() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = dataset(&tmp.path().join("data"), "P2");
        let seer = tmp.path().join("p");
        let cfg = crate::learn::perception::PerceptionConfig { size: 64, channels: 4, grid: 8, hidden: 16 };
        crate::learn::perception::Perception::new(cfg, Device::Cpu).unwrap().save(&seer).unwrap();
        let src = EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config: EncoderConfig::DEMO, seen_by: Some(seer.clone()) };
        let c = FeatureCache::open_or_build(&ds, &tmp.path().join("cache"), &src, &mut Quiet).unwrap();
        let e = &c.index.episodes[0];
        let mut r = EpisodeReader::open(&ds.episodes[0].path).unwrap();
        let mut frames = Vec::new();
        while let Some(item) = r.next_item() {
            if let Item::Frame(f) = item.unwrap() {
                frames.push(f.decode(r.path(), r.meta()).unwrap());
            }
        }
        let p = crate::learn::perception::Perception::load(&seer, Device::Cpu).unwrap();
        let (tp, d) = (EncoderConfig::DEMO.tokens(), EncoderConfig::DEMO.dim);
        let goal = frames.last().unwrap();
        for k in [0, frames.len() / 2] {
            let want = Tensor::from_slice(&p.tokens(&frames[k], goal, tp, d).unwrap()).reshape([tp, d]).to_kind(Kind::Half).to_kind(Kind::Float);
            assert!(c.gather(&[e.frame(k)]).get(0).allclose(&want, 1e-3, 1e-3, false), "frame {k}");
        }
    }

    /// Every third frame (and each episode's last) for a window at 10 fps
    /// of 30 fps recordings: the same tokens as the full cache's at those ticks.
    #[test]
    fn a_sparse_cache_holds_every_nth_frame_and_the_last() {
        let tmp = tempfile::tempdir().unwrap();
        let ds = dataset(&tmp.path().join("data"), "P1");
        let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
        let root = tmp.path().join("cache");
        let full = FeatureCache::open_or_build(&ds, &root, &src, &mut Quiet).unwrap();
        let third = FeatureCache::open_or_build_every(&ds, &root, &src, 3, &mut Quiet).unwrap();
        assert_ne!(full.dir, third.dir, "a cache of its own");
        assert_eq!(third.index.frame_step, 3);
        let (f, t) = (&full.index.episodes[0], &third.index.episodes[0]);
        assert_eq!(t.ticks(), f.ticks());
        let aligned = f.frames.div_ceil(3);
        assert_eq!(t.frames, aligned + u64::from(!(f.frames - 1).is_multiple_of(3)), "every third frame and the last");
        for tick in (0..f.ticks()).step_by(3).chain([f.ticks() - 1]) {
            let d = (full.gather(&[f.frame(tick)]) - third.gather(&[t.frame(tick)])).abs().max().double_value(&[]);
            assert_eq!(d, 0.0, "tick {tick}");
        }
        assert!(full.gather(&[f.last_frame()]).equal(&third.gather(&[t.last_frame()])), "the goal image is the last frame");
        // Windows on it start at its frames' ticks.
        let ws = crate::learn::train::windows(&third, &[0], 8, 4, 3);
        assert!(ws.iter().all(|w| w.start % 3 == 0) && ws.len() > 10);
        assert_eq!(ws[1].start - ws[0].start, 6, "a stride of 4 rounds up to the next multiple of 3");
    }

    #[test]
    fn cache_is_reused_rebuilt_on_change_and_resumes() {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        let ds = dataset(&data, "P1,P2");
        let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
        let root = tmp.path().join("cache");
        let c = FeatureCache::open_or_build(&ds, &root, &src, &mut Quiet).unwrap();
        assert_eq!(c.index.episodes.len(), 2);
        let frames = c.frames();
        assert_eq!(frames as u64, c.index.episodes.iter().map(|e| e.frames).sum::<u64>());
        assert!(c.index.episodes.iter().all(|e| e.ticks() > 50 && e.ticks() == e.frame_of_tick.len()));
        // Tokens as the encoder gives them (to f16 precision).
        let enc = Encoder::from_source(&src, Path::new("."), Device::Cpu).unwrap();
        let mut r = EpisodeReader::open(&c.index.episodes[0].path).unwrap();
        let f = loop {
            if let Some(Ok(Item::Frame(f))) = r.next_item() {
                break f.decode(r.path(), r.meta()).unwrap();
            }
        };
        let want = enc.encode_images(&[f.to_image()]).unwrap().get(0);
        let got = c.gather(&[0]).get(0);
        assert!((want - got).abs().max().double_value(&[]) < 2e-2);
        let key = c.index.key.clone();
        drop(c);
        // Same recordings and encoder: the same folder, not rebuilt.
        let stamp = std::fs::metadata(root.join(&key).join(TOKENS_NAME)).unwrap().modified().unwrap();
        let c = FeatureCache::open_or_build(&ds, &root, &src, &mut Quiet).unwrap();
        assert_eq!(c.index.key, key);
        assert_eq!(std::fs::metadata(root.join(&key).join(TOKENS_NAME)).unwrap().modified().unwrap(), stamp);
        drop(c);
        // Another encoder seed: another key.
        let src2 = EncoderSource::Synthetic { seed: 2, config: EncoderConfig::TINY };
        assert_ne!(cache_key(&ds, &src2, 1).unwrap(), key);
        // A changed recording: another key.
        let mut bytes = std::fs::read(&ds.episodes[0].path).unwrap();
        let copy = tmp.path().join("data2");
        std::fs::create_dir_all(&copy).unwrap();
        for e in &ds.episodes {
            std::fs::copy(&e.path, copy.join(e.path.file_name().unwrap())).unwrap();
        }
        let ds2 = Dataset::open(&copy).unwrap();
        assert_eq!(cache_key(&ds2, &src, 1).unwrap(), key, "a copy of the same recordings keeps the key");
        let n = bytes.len();
        bytes[n / 2] ^= 1;
        std::fs::write(&ds2.episodes[0].path, &bytes).unwrap();
        assert_ne!(cache_key(&ds2, &src, 1).unwrap(), key);
        // Resume: drop the second episode and the completion mark, as if cut short.
        let dir = root.join(&key);
        let mut idx = read_index(&dir.join(INDEX_NAME)).unwrap();
        let full = std::fs::read(dir.join(TOKENS_NAME)).unwrap();
        idx.episodes.truncate(1);
        write_index(&dir.join(INDEX_NAME), &idx).unwrap();
        std::fs::remove_file(dir.join(COMPLETE_NAME)).unwrap();
        // A half-written tail beyond the last whole episode is cut off on resume.
        std::fs::OpenOptions::new().append(true).open(dir.join(TOKENS_NAME)).unwrap().write_all(&[7u8; 100]).unwrap();
        struct Count(u64, u64);
        impl Progress for Count {
            fn start(&mut self, _: u64, done: u64) {
                self.0 = done;
            }
            fn advance(&mut self, n: u64) {
                self.1 += n;
            }
            fn finish(&mut self) {}
        }
        let mut count = Count(0, 0);
        let c = FeatureCache::open_or_build(&ds, &root, &src, &mut count).unwrap();
        assert_eq!(count.0, idx.episodes[0].frames, "resumed after the first episode");
        assert_eq!(count.1, c.index.episodes[1].frames, "encoded only the second");
        assert_eq!(std::fs::read(dir.join(TOKENS_NAME)).unwrap(), full);
        drop(c);
        // A dataset that grew by an episode: a new cache, which copies the
        // episodes the old one holds instead of encoding them again. (The old
        // cache's first episode is blanked here, so a copy shows as zeros.)
        let frame_bytes = (idx.tokens * idx.dim) as usize * 2;
        // The old cache also predates the axis positions: the copy reads them from the recording.
        let mut old = read_index(&dir.join(INDEX_NAME)).unwrap();
        let positions = old.episodes[0].positions.take().expect("a new cache keeps positions");
        assert_eq!(positions.len(), old.episodes[0].ticks());
        old.episodes.iter_mut().for_each(|e| e.positions = None);
        write_index(&dir.join(INDEX_NAME), &old).unwrap();
        let mut blank = full.clone();
        blank[..idx.episodes[0].frames as usize * frame_bytes].fill(0);
        std::fs::write(dir.join(TOKENS_NAME), &blank).unwrap();
        let more = tmp.path().join("more");
        dataset(&more, "P3");
        let grown = Dataset::from_files(&[data.clone(), more]).unwrap();
        let g = FeatureCache::open_or_build(&grown, &root, &src, &mut Quiet).unwrap();
        assert_ne!(g.index.key, key);
        assert_eq!(g.index.episodes.len(), 3);
        assert_eq!(g.gather(&[0]).abs().max().double_value(&[]), 0.0, "the first episode's tokens were copied");
        assert_eq!(g.index.episodes[0].positions.as_ref(), Some(&positions), "and its positions read from the recording");
        let second = g.index.episodes[1].first_frame as i64;
        assert!((g.gather(&[second]) - c_second(&full, &idx, frame_bytes)).abs().max().double_value(&[]) < 1e-6, "the second's too");
        let third = &g.index.episodes[2];
        assert_eq!(third.scenario, Target::new(3).unwrap());
        assert!(g.gather(&[third.first_frame as i64]).abs().max().double_value(&[]) > 0.0, "the new episode was encoded");
    }

    /// The first frame of the second episode in a cache's raw tokens, as f32 [1, tokens, dim].
    fn c_second(full: &[u8], idx: &CacheIndex, frame_bytes: usize) -> Tensor {
        let at = idx.episodes[0].frames as usize * frame_bytes;
        let t = Tensor::from_data_size(&full[at..at + frame_bytes], &[1, idx.tokens, idx.dim], Kind::Half);
        t.to_kind(Kind::Float)
    }
}
