//! Training windows: which episodes train, which ticks a window covers, batches of them.

use super::*;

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
///
/// A cache finer than the window (`train --cache-step`) gives pre-roll
/// windows whose newest frame lies between the window's frames too, every
/// `stride` ticks (rounded up to the cache's), as an engine planning between
/// the window's frames sees the rig's first seconds.
pub fn preroll_windows(cache: &FeatureCache, episodes: &[usize], n: usize, stride: usize, step: usize) -> Vec<WindowRef> {
    let mut out = Vec::new();
    let step = step.max(1);
    let align = (cache.index.frame_step.max(1) as usize).min(step);
    if align < step {
        let every = stride.max(1).div_ceil(align) * align;
        for &e in episodes {
            let ticks = cache.index.episodes[e].ticks();
            if ticks < 2 {
                continue;
            }
            // Every position at rest, then the newest frame at tick t (with a
            // tick after it) while older positions are still before the episode.
            out.push(WindowRef { episode: e, start: 0, pre: n, step });
            let last = (ticks - 2).min((n.saturating_sub(1) * step).saturating_sub(1));
            out.extend((0..=last).step_by(every).map(|t| WindowRef { episode: e, start: t % step, pre: n - 1 - t / step, step }));
        }
        return out;
    }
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
