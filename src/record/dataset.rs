//! A dataset is a folder of episode recordings. This module finds them,
//! splits them as the paper's Table I does, computes the statistics of each
//! split, and streams training windows from disk.

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::reader::{EpisodeReader, Item};
use super::{EpisodeMeta, Labels, RecordError};
use crate::rig::{Axis, Frame, Target};

/// One recording in a dataset.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeInfo {
    pub path: PathBuf,
    pub meta: EpisodeMeta,
}

/// How episodes are divided (the paper's two protocols).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum SplitKind {
    /// Unseen targets: train P1-P4, P7; val P5; test P6, P8, P9.
    Scenario,
    /// Every target in every split: of each target's episodes, the first
    /// three fifths train, the next fifth validates, the last fifth tests.
    Episode,
    /// Unseen anatomies: of the simulated anatomies in the dataset (by
    /// number), the first three fifths train, the next fifth validates, the
    /// last fifth tests (or as the folder's splits.toml names them); every
    /// target in each. Real-rig episodes train.
    Anatomy,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum SplitName {
    Train,
    Val,
    Test,
}

impl SplitKind {
    /// The paper's two protocols (its Table I).
    pub const ALL: [SplitKind; 2] = [SplitKind::Scenario, SplitKind::Episode];
    pub fn name(self) -> &'static str {
        match self {
            SplitKind::Scenario => "scenario",
            SplitKind::Episode => "episode",
            SplitKind::Anatomy => "anatomy",
        }
    }
}

impl SplitName {
    pub const ALL: [SplitName; 3] = [SplitName::Train, SplitName::Val, SplitName::Test];
    pub fn name(self) -> &'static str {
        match self {
            SplitName::Train => "train",
            SplitName::Val => "val",
            SplitName::Test => "test",
        }
    }
}

/// The split of target `t` in the scenario-based protocol (paper, Table I).
pub fn scenario_split(t: Target) -> SplitName {
    match t.number() {
        5 => SplitName::Val,
        6 | 8 | 9 => SplitName::Test,
        _ => SplitName::Train,
    }
}

/// The split of the `i`th of `n` episodes of a target in the episode-based
/// protocol: 3/1/1 of five; in general a fifth each for val and test
/// (rounded, at least one each from three episodes on), the rest train.
pub fn episode_split(i: usize, n: usize) -> SplitName {
    let (val, test) = match n {
        0 | 1 => (0, 0),
        2 => (1, 0),
        _ => {
            let k = ((n as f64 * 0.2).round() as usize).max(1);
            (k, k)
        }
    };
    let train = n - val - test;
    if i < train {
        SplitName::Train
    } else if i < train + val {
        SplitName::Val
    } else {
        SplitName::Test
    }
}

pub struct Dataset {
    pub root: PathBuf,
    /// Sorted by scenario, then episode id: the order every split uses.
    pub episodes: Vec<EpisodeInfo>,
    /// The anatomy split the folder's `splits.toml` names, if it has one.
    pub anatomy_split: Option<AnatomySplit>,
}

/// The file in a dataset folder that names which anatomies validate and
/// test with `--split anatomy` (every other anatomy trains), in place of the
/// three fifths, one and one by number: a dataset grown by more training
/// anatomies keeps its held-out ones.
pub const SPLITS_NAME: &str = "splits.toml";

/// `[anatomy] val = "A..B"`, `test = "C..D"` (inclusive ranges).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AnatomySplit {
    pub val: (u64, u64),
    pub test: (u64, u64),
}

impl AnatomySplit {
    pub fn of(&self, anatomy: u64) -> SplitName {
        let within = |(a, b): (u64, u64)| (a..=b).contains(&anatomy);
        if within(self.test) {
            SplitName::Test
        } else if within(self.val) {
            SplitName::Val
        } else {
            SplitName::Train
        }
    }

    /// Reads `dir/splits.toml`; None where there is none.
    pub fn read(dir: &Path) -> Result<Option<Self>, RecordError> {
        #[derive(serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        struct File {
            anatomy: Ranges,
        }
        #[derive(serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Ranges {
            val: String,
            test: String,
        }
        let path = dir.join(SPLITS_NAME);
        if !path.is_file() {
            return Ok(None);
        }
        let bad = |message: String| RecordError::Dataset { path: path.clone(), message };
        let text = crate::files::read_to_string(&path).map_err(|e| bad(format!("cannot be read: {e}")))?;
        let f: File = toml::from_str(&text).map_err(|e| bad(format!("is not a dataset's splits ({}); write [anatomy] val = \"30..39\" and test = \"40..49\"", e.message())))?;
        let (val, test) = (anatomy_range(&f.anatomy.val).map_err(&bad)?, anatomy_range(&f.anatomy.test).map_err(&bad)?);
        if val.0 <= test.1 && test.0 <= val.1 {
            return Err(bad(format!("names anatomies {}..{} to validate and {}..{} to test: they overlap; give each its own", val.0, val.1, test.0, test.1)));
        }
        Ok(Some(Self { val, test }))
    }
}

/// `A..B` (inclusive) or one number: the anatomies `sim generate` records in and `trial` runs in.
pub fn anatomy_range(s: &str) -> Result<(u64, u64), String> {
    let bad = || format!("'{s}' is not a range of anatomies: write A..B (inclusive, A <= B), e.g. 1..50, or one number");
    let (a, b) = match s.split_once("..") {
        Some((a, b)) => (a.trim().parse::<u64>().map_err(|_| bad())?, b.trim().parse::<u64>().map_err(|_| bad())?),
        None => {
            let n = s.trim().parse::<u64>().map_err(|_| bad())?;
            (n, n)
        }
    };
    if a > b || b - a >= 10_000 {
        return Err(bad());
    }
    Ok((a, b))
}

/// Every recording under `dir`, each once: links into a parent folder or to
/// a recording already found add nothing (`files::walk`). A FIFO or device
/// named `*.mcap` is refused by name, never opened.
fn find_recordings(dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), RecordError> {
    let (files, others) = crate::files::walk(dir, &|p| p.extension().is_some_and(|e| e == "mcap")).map_err(|source| RecordError::Open { path: dir.to_path_buf(), source })?;
    if let Some(p) = others.first() {
        let more = if others.len() > 1 { format!(" (and {} more like it)", others.len() - 1) } else { String::new() };
        return Err(RecordError::Dataset { path: p.clone(), message: format!("is not a regular file (a FIFO, a device or a socket named like a recording){more}; move it out of the dataset") });
    }
    out.extend(files);
    Ok(())
}

/// What a dataset command does with a recording that is not whole (cut
/// short, never closed, or failing its CRC): leave it out, or use what of it
/// can be read. Either way it is named and counted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Damaged {
    #[default]
    Skip,
    Use,
}

impl Dataset {
    /// Checks every recording whole (`reader::check_whole`) and leaves the
    /// damaged ones out or keeps them as `policy` says. Returns each damaged
    /// recording with what is wrong with it.
    pub fn screen(&mut self, policy: Damaged) -> Vec<(PathBuf, String)> {
        let mut damaged = Vec::new();
        self.episodes.retain(|e| match super::reader::check_whole(&e.path) {
            Ok(()) => true,
            Err(why) => {
                damaged.push((e.path.clone(), why));
                policy == Damaged::Use
            }
        });
        damaged
    }

    /// Finds every closed recording (`*.mcap`) under `root` and reads its
    /// metadata. A damaged or foreign file is an error naming it.
    pub fn open(root: &Path) -> Result<Self, RecordError> {
        let mut paths = Vec::new();
        if !root.is_dir() {
            // A file, or something that is not one: the reader says which.
            paths.push(root.to_path_buf());
        } else {
            find_recordings(root, &mut paths)?;
        }
        if paths.is_empty() {
            return Err(RecordError::Dataset { path: root.to_path_buf(), message: "holds no recordings (*.mcap); generate some with `cathnav sim generate --out DIR`".into() });
        }
        let mut episodes = Vec::with_capacity(paths.len());
        for p in paths {
            let r = EpisodeReader::open(&p)?;
            episodes.push(EpisodeInfo { meta: r.meta().clone(), path: p });
        }
        episodes.sort_by(|a, b| (a.meta.scenario, &a.meta.episode_id, &a.path).cmp(&(b.meta.scenario, &b.meta.episode_id, &b.path)));
        let anatomy_split = if root.is_dir() { AnatomySplit::read(root)? } else { None };
        Ok(Self { root: root.to_path_buf(), episodes, anatomy_split })
    }

    /// Builds a dataset from recordings given one by one.
    pub fn from_files(files: &[PathBuf]) -> Result<Self, RecordError> {
        let mut episodes = Vec::new();
        for f in files {
            if f.is_dir() {
                episodes.extend(Dataset::open(f)?.episodes);
            } else {
                let r = EpisodeReader::open(f)?;
                episodes.push(EpisodeInfo { meta: r.meta().clone(), path: f.clone() });
            }
        }
        // A file named twice (itself and its folder, or a path and a link
        // to it) would be one episode counted, trained and exported twice.
        let mut seen = std::collections::BTreeMap::new();
        for e in &episodes {
            let key = std::fs::canonicalize(&e.path).unwrap_or_else(|_| e.path.clone());
            if let Some(first) = seen.insert(key, e.path.clone()) {
                return Err(RecordError::Dataset { path: e.path.clone(), message: format!("is given twice (also as {}); name each recording once", first.display()) });
            }
        }
        episodes.sort_by(|a, b| (a.meta.scenario, &a.meta.episode_id, &a.path).cmp(&(b.meta.scenario, &b.meta.episode_id, &b.path)));
        // The first folder's splits, as its own dataset would take them.
        let anatomy_split = match files.first().filter(|f| f.is_dir()) {
            Some(d) => AnatomySplit::read(d)?,
            None => None,
        };
        Ok(Self { root: files.first().cloned().unwrap_or_default(), episodes, anatomy_split })
    }

    /// The episodes of one split, in dataset order. A relabelled rollout
    /// (`Labels::Stick`) only ever trains: with the scenario split, only if
    /// its target trains (else it would show a held-out target); with the
    /// episode split, always, and the demonstrations split among themselves
    /// as if it were not there.
    pub fn split(&self, kind: SplitKind, name: SplitName) -> Vec<&EpisodeInfo> {
        let relabelled = |e: &EpisodeInfo| e.meta.labels == Labels::Stick;
        match kind {
            SplitKind::Scenario => self.episodes.iter().filter(|e| scenario_split(e.meta.scenario) == name && (name == SplitName::Train || !relabelled(e))).collect(),
            SplitKind::Anatomy => {
                let held = self.anatomies_in(name);
                self.episodes
                    .iter()
                    .filter(|e| match e.meta.anatomy() {
                        Some(a) => held.contains(&a) && (name == SplitName::Train || !relabelled(e)),
                        // A real rig's episode trains.
                        None => name == SplitName::Train,
                    })
                    .collect()
            }
            SplitKind::Episode => {
                let mut out = Vec::new();
                for t in Target::all() {
                    let of_t: Vec<&EpisodeInfo> = self.episodes.iter().filter(|e| e.meta.scenario == t).collect();
                    let n = of_t.iter().filter(|e| !relabelled(e)).count();
                    let mut i = 0;
                    for e in of_t {
                        let split = if relabelled(e) {
                            SplitName::Train
                        } else {
                            i += 1;
                            episode_split(i - 1, n)
                        };
                        if split == name {
                            out.push(e);
                        }
                    }
                }
                out
            }
        }
    }

    /// The simulated anatomies of the dataset, by number.
    pub fn anatomies(&self) -> Vec<u64> {
        let mut v: Vec<u64> = self.episodes.iter().filter_map(|e| e.meta.anatomy()).collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// The anatomies of one split of the anatomy protocol (the episode
    /// split's fifths, over anatomies instead of episodes).
    /// The simulated anatomies of a split's episodes, sorted, each once.
    pub fn split_anatomies(&self, kind: SplitKind, name: SplitName) -> Vec<u64> {
        let mut out: Vec<u64> = self.split(kind, name).iter().filter_map(|e| e.meta.anatomy()).collect();
        out.sort_unstable();
        out.dedup();
        out
    }

    pub fn anatomies_in(&self, name: SplitName) -> Vec<u64> {
        let all = self.anatomies();
        if let Some(s) = &self.anatomy_split {
            return all.into_iter().filter(|a| s.of(*a) == name).collect();
        }
        all.iter().enumerate().filter(|(i, _)| episode_split(*i, all.len()) == name).map(|(_, a)| *a).collect()
    }

    /// Like `split`, but an empty split is an error that says what is missing.
    pub fn split_checked(&self, kind: SplitKind, name: SplitName) -> Result<Vec<&EpisodeInfo>, RecordError> {
        let v = self.split(kind, name);
        if v.is_empty() {
            let need = match (kind, name) {
                (SplitKind::Scenario, SplitName::Train) => "episodes of P1-P4 or P7",
                (SplitKind::Scenario, SplitName::Val) => "episodes of P5",
                (SplitKind::Scenario, SplitName::Test) => "episodes of P6, P8 or P9",
                (SplitKind::Episode, SplitName::Train) => "at least one episode of a target",
                (SplitKind::Episode, SplitName::Val) => "at least two episodes of a target",
                (SplitKind::Episode, SplitName::Test) => "at least three episodes of a target",
                (SplitKind::Anatomy, SplitName::Train) => "episodes of at least one simulated anatomy",
                (SplitKind::Anatomy, SplitName::Val) => "episodes of at least two anatomies (sim generate --anatomies A..B)",
                (SplitKind::Anatomy, SplitName::Test) => "episodes of at least three anatomies (sim generate --anatomies A..B)",
            };
            return Err(RecordError::Dataset { path: self.root.clone(), message: format!("has no episode for the {} {} split (it needs {need}); record more episodes", kind.name(), name.name()) });
        }
        Ok(v)
    }

    /// Statistics of the commanded states of a split, read from disk.
    pub fn stats(&self, kind: SplitKind, name: SplitName) -> Result<SplitStats, RecordError> {
        let eps = self.split(kind, name);
        let mut s = SplitStats { episodes: eps.len(), ..Default::default() };
        let mut acc = [Acc::default(); 3];
        for e in &eps {
            if !s.points.contains(&e.meta.scenario) {
                s.points.push(e.meta.scenario);
            }
            let mut r = EpisodeReader::open(&e.path)?;
            while let Some(item) = r.next_item() {
                if let Item::Tick(t) = item? {
                    s.frames += 1;
                    for (a, v) in acc.iter_mut().zip(t.commanded.to_array()) {
                        a.add(v as f64);
                    }
                }
            }
        }
        s.points.sort();
        s.axes = acc.map(|a| a.stats());
        Ok(s)
    }
}

#[derive(Clone, Copy, Debug, Default)]
struct Acc {
    n: u64,
    sum: f64,
    sum_sq: f64,
    min: f64,
    max: f64,
}

impl Acc {
    fn add(&mut self, v: f64) {
        if self.n == 0 {
            self.min = v;
            self.max = v;
        }
        self.n += 1;
        self.sum += v;
        self.sum_sq += v * v;
        self.min = self.min.min(v);
        self.max = self.max.max(v);
    }
    fn stats(&self) -> AxisStats {
        if self.n == 0 {
            return AxisStats::default();
        }
        let n = self.n as f64;
        let mean = self.sum / n;
        let var = (self.sum_sq / n - mean * mean).max(0.0);
        AxisStats { mean, std: var.sqrt(), min: self.min, max: self.max }
    }
}

/// Mean, standard deviation (population), min and max of one axis.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AxisStats {
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
}

/// One row group of the paper's Table I.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SplitStats {
    /// Ticks (each has one frame).
    pub frames: u64,
    pub episodes: usize,
    pub points: Vec<Target>,
    /// Translation, rotation, knob.
    pub axes: [AxisStats; 3],
}

/// `P1-P4, P7`: three or more consecutive targets as a range.
pub fn points_label(points: &[Target]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < points.len() {
        let mut j = i;
        while j + 1 < points.len() && points[j + 1].number() == points[j].number() + 1 {
            j += 1;
        }
        // Ranges from three on, as the paper writes them (P1-P4, P7; P6, P8, P9).
        if j >= i + 2 {
            out.push(format!("{}-{}", points[i], points[j]));
        } else {
            out.extend(points[i..=j].iter().map(|p| p.to_string()));
        }
        i = j + 1;
    }
    if out.is_empty() { "-".into() } else { out.join(", ") }
}

/// The paper's Table I for this dataset.
pub fn splits_table(ds: &Dataset) -> Result<String, RecordError> {
    let mut s = String::new();
    let _ = writeln!(s, "{:<9} {:>8} {:>4}  {:<11} {:<12} {:>6} {:>6} {:>6} {:>6}", "Type", "Frames", "Eps", "Points", "Var", "Mean", "Std", "Min", "Max");
    for name in SplitName::ALL {
        let _ = writeln!(
            s,
            "--- {} ---",
            match name {
                SplitName::Train => "Train",
                SplitName::Val => "Val",
                SplitName::Test => "Test",
            }
        );
        // The anatomy protocol too, where the dataset has three anatomies or more.
        let kinds: Vec<SplitKind> = if ds.anatomies().len() >= 3 { vec![SplitKind::Scenario, SplitKind::Episode, SplitKind::Anatomy] } else { SplitKind::ALL.to_vec() };
        for kind in kinds {
            let st = ds.stats(kind, name)?;
            for (i, axis) in Axis::ALL.iter().enumerate() {
                let a = st.axes[i];
                let label = match kind {
                    SplitKind::Scenario => "Scenario",
                    SplitKind::Episode => "Episode",
                    SplitKind::Anatomy => "Anatomy",
                };
                let (ty, fr, ep, pt) = if i == 0 { (label.to_string(), st.frames.to_string(), st.episodes.to_string(), points_label(&st.points)) } else { Default::default() };
                let r = table_value;
                let _ = writeln!(s, "{ty:<9} {fr:>8} {ep:>4}  {pt:<11} {:<12} {:>6.2} {:>6.2} {:>6.2} {:>6.2}", axis.name(), r(a.mean), r(a.std), r(a.min), r(a.max));
            }
        }
    }
    Ok(s)
}

/// Z-score normalisation of the state, from the training split only.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalizer {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Normalizer {
    /// A constant axis would divide by zero: its std counts as 1.
    pub fn from_stats(s: &SplitStats) -> Self {
        let std = s.axes.map(|a| if a.std > 1e-6 { a.std as f32 } else { 1.0 });
        Self { mean: s.axes.map(|a| a.mean as f32), std }
    }

    /// From the training split of `kind`; an empty training split is an error.
    pub fn from_training(ds: &Dataset, kind: SplitKind) -> Result<Self, RecordError> {
        ds.split_checked(kind, SplitName::Train)?;
        Ok(Self::from_stats(&ds.stats(kind, SplitName::Train)?))
    }

    pub fn normalize(&self, s: [f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|i| (s[i] - self.mean[i]) / self.std[i])
    }

    pub fn denormalize(&self, z: [f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|i| z[i] * self.std[i] + self.mean[i])
    }
}

/// N consecutive ticks of one episode and the state of the tick after them.
#[derive(Clone, Debug)]
pub struct Window {
    pub scenario: Target,
    /// Which file of the stream it came from.
    pub episode: usize,
    /// Tick index of the window's first tick.
    pub first_tick: u64,
    /// One frame per tick (None when frames are not decoded).
    pub frames: Vec<Option<Arc<Frame>>>,
    /// Normalised commanded states, oldest first.
    pub states: Vec<[f32; 3]>,
    /// The normalised commanded state of the next tick: what to predict.
    pub target: [f32; 3],
}

/// Sliding windows over a list of episodes, read one message at a time, so
/// memory holds one window and never the dataset.
pub struct Windows {
    files: Vec<PathBuf>,
    next_file: usize,
    reader: Option<EpisodeReader>,
    ring: VecDeque<(Option<Arc<Frame>>, [f32; 3], u64)>,
    last_frame: Option<Arc<Frame>>,
    len: usize,
    norm: Normalizer,
    decode: bool,
}

pub const WINDOW_LEN: usize = 50;

impl Windows {
    /// Windows of `len` ticks over `episodes`; `decode_frames: false` skips
    /// decompressing the camera (for state-only work).
    pub fn new(episodes: &[&EpisodeInfo], len: usize, norm: Normalizer, decode_frames: bool) -> Self {
        Self { files: episodes.iter().map(|e| e.path.clone()).collect(), next_file: 0, reader: None, ring: VecDeque::with_capacity(len + 1), last_frame: None, len: len.max(1), norm, decode: decode_frames }
    }

    /// Windows an episode of `ticks` ticks gives.
    pub fn count_for(ticks: u64, len: usize) -> u64 {
        ticks.saturating_sub(len as u64)
    }
}

impl Iterator for Windows {
    type Item = Result<Window, RecordError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if self.reader.is_none() {
                let path = self.files.get(self.next_file)?.clone();
                self.next_file += 1;
                self.ring.clear();
                self.last_frame = None;
                match EpisodeReader::open(&path) {
                    Ok(r) => self.reader = Some(r),
                    Err(e) => return Some(Err(e)),
                }
            }
            let r = self.reader.as_mut()?;
            let item = match r.next_item() {
                None => {
                    self.reader = None;
                    continue;
                }
                Some(Err(e)) => return Some(Err(e)),
                Some(Ok(i)) => i,
            };
            match item {
                Item::Frame(f) => {
                    if self.decode {
                        match f.decode(r.path(), r.meta()) {
                            Ok(fr) => self.last_frame = Some(Arc::new(fr)),
                            Err(e) => return Some(Err(e)),
                        }
                    }
                }
                Item::Tick(t) => {
                    if self.decode && self.last_frame.is_none() {
                        continue; // no picture yet for this tick
                    }
                    self.ring.push_back((self.last_frame.clone(), self.norm.normalize(t.commanded.to_array()), t.tick));
                    if self.ring.len() == self.len + 1 {
                        let scenario = r.meta().scenario;
                        let w = Window {
                            scenario,
                            episode: self.next_file - 1,
                            first_tick: self.ring[0].2,
                            frames: self.ring.iter().take(self.len).map(|x| x.0.clone()).collect(),
                            states: self.ring.iter().take(self.len).map(|x| x.1).collect(),
                            target: self.ring[self.len].1,
                        };
                        self.ring.pop_front();
                        return Some(Ok(w));
                    }
                }
                Item::Event(_) => {}
            }
        }
    }
}
/// A Table I figure rounded to two places first, so a tiny negative mean
/// prints `0.00`, not `-0.00` (adding 0.0 turns -0.0 into 0.0).
fn table_value(v: f64) -> f64 {
    (v * 100.0).round() / 100.0 + 0.0
}

#[cfg(test)]
mod table_value_tests {
    #[test]
    fn no_negative_zero_in_the_table() {
        assert_eq!(format!("{:.2}", super::table_value(-0.001)), "0.00");
        assert_eq!(format!("{:.2}", super::table_value(-0.006)), "-0.01");
        assert_eq!(format!("{:.2}", super::table_value(0.634)), "0.63");
    }
}
