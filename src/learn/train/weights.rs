//! Loss weights: a horizon's commands, and the windows that weigh more (before a
//! takeover, where the expert sets the tip for a bifurcation).

use super::*;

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
