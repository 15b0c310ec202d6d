//! A batch of windows as the model reads it: frames, states, the goal, and the
//! augmentations of training (goals drawn, history perturbed or held).

use super::*;

/// Whose goal image a window is shown: its target in its anatomy (None on
/// the real rig). Every anatomy draws P3 somewhere else, so a goal image of
/// P3 from another anatomy would point the policy to the wrong place.
pub type GoalKey = (Option<u64>, Target);

/// The goal key of a cached episode.
pub fn goal_key(e: &crate::learn::cache::CachedEpisode) -> GoalKey {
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

pub(super) fn weighted_mse(pred: &Tensor, target: &Tensor, w: &Tensor) -> Tensor {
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
