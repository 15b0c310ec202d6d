//! `cathnav eval`: a checkpoint's per-axis metrics on a split's test episodes,
//! teacher-forced (every window of recorded states, as the paper) and free
//! running (after the first window, the model's own outputs are its states).

use std::collections::BTreeMap;

use serde::Serialize;
use tch::Tensor;

use super::cache::FeatureCache;
use super::metrics::{Metrics, metrics};
use super::model::Model;
use super::train::{Goals, WindowRef, goal_frames, held_out_windows, make_batch};
use super::{LearnError, Result};
use crate::rig::Target;

/// Predictions and truths of one evaluation, in window order.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Predictions {
    pub pred: Vec<[f32; 3]>,
    pub truth: Vec<[f32; 3]>,
    /// Episode (cache index) of each prediction.
    pub episode: Vec<usize>,
    /// The tick each prediction is of (its window's first target).
    pub tick: Vec<usize>,
}

impl Predictions {
    pub fn metrics(&self) -> Metrics {
        metrics(&self.pred, &self.truth)
    }
}

fn rows(t: &Tensor) -> Vec<[f32; 3]> {
    let v: Vec<f32> = Vec::try_from(t.reshape([-1])).unwrap_or_default();
    v.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// Teacher-forced: every window of the episodes (every `stride` ticks), its
/// frames `step` ticks apart (`window_step`).
pub fn teacher_forced(model: &Model, cache: &FeatureCache, episodes: &[usize], stride: usize, step: usize, goals: &Goals) -> Result<Predictions> {
    let _g = tch::no_grad_guard();
    let n = model.seq_len() as usize;
    let input = model.state_input();
    let g = goal_frames(cache);
    cache.check_step(step, &model.label())?;
    let mut ws = held_out_windows(cache, episodes, n, stride, step, true);
    // A policy's own commands are no truth to measure against.
    ws.retain(|w| cache.index.episodes[w.episode].labelled(w.next(n), 1));
    let mut out = Predictions::default();
    for chunk in ws.chunks(64) {
        let b = make_batch(cache, chunk, n, &input, &g, goals, model.frame_input(), None);
        let y = model.forward_next(&b, false)?;
        out.pred.extend(rows(&y));
        out.truth.extend(rows(&b.target));
        out.episode.extend(chunk.iter().map(|w| w.episode));
        out.tick.extend(chunk.iter().map(|w| w.next(n)));
    }
    Ok(out)
}

/// Where the goal decides, the knob's answers: over the predictions of ticks
/// in the spans (`train::bifurcation_spans`: 40 to 16 mm before a bifurcation
/// of the route) where the expert's knob is set (|knob| at least
/// `SET_KNOB`), how often the predicted knob bends the tip the same way.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AtBifurcations {
    /// Predictions whose tick lies in a span and whose expert knob is set.
    pub windows: usize,
    /// Of them, the share whose predicted knob has the expert's sign.
    pub same_way: f64,
    /// The knob's MSE over them.
    pub knob_mse: f64,
}

/// A knob command (a rate, of the stick's ±1) this far from zero is the
/// expert turning the knob toward its aim for the branch, not holding it.
pub const SET_KNOB: f32 = 0.2;

pub fn at_bifurcations(p: &Predictions, spans: &super::train::Spans) -> Option<AtBifurcations> {
    let (mut n, mut same, mut se) = (0usize, 0usize, 0f64);
    for i in 0..p.pred.len() {
        let (Some(&e), Some(&t)) = (p.episode.get(i), p.tick.get(i)) else { continue };
        let inside = super::train::covers(spans, e, t);
        let (want, got) = (p.truth[i][2], p.pred[i][2]);
        if !inside || want.abs() < SET_KNOB {
            continue;
        }
        n += 1;
        same += usize::from(want.signum() == got.signum());
        se += ((got - want) as f64).powi(2);
    }
    (n > 0).then(|| AtBifurcations { windows: n, same_way: same as f64 / n as f64, knob_mse: se / n as f64 })
}

/// Every how many ticks of recordings at `rec_fps` a model's window reads a frame.
pub fn window_step(model: &Model, rec_fps: f64) -> Result<usize> {
    match model {
        Model::Dino { policy, .. } => Ok(crate::policy::engine::frame_step(policy.toml.fps, rec_fps).map_err(|e| LearnError::Input(format!("{}: {e}", model.label())))? as usize),
        Model::Lstm { .. } => Ok(1),
    }
}

/// Free-running: the first window holds recorded states; from then on each
/// prediction becomes the state of its tick (frames stay the recorded ones).
/// All episodes step together, one batch per tick. A model whose window
/// reads every `step`-th frame (`window_step`) runs as it drives: one plan
/// per window frame, its chunk's first `step` commands the states of the
/// ticks up to the next (`free_running_chunks`).
pub fn free_running(model: &Model, cache: &FeatureCache, episodes: &[usize], step: usize, goals: &Goals) -> Result<Predictions> {
    if step > 1 {
        return free_running_chunks(model, cache, episodes, step, goals);
    }
    let _g = tch::no_grad_guard();
    let n = model.seq_len() as usize;
    let input = model.state_input();
    let g = goal_frames(cache);
    let eps: Vec<usize> = episodes.iter().copied().filter(|&e| cache.index.episodes[e].ticks() > n).collect();
    // The states each episode has seen so far (recorded, then predicted).
    let mut hist: Vec<Vec<[f32; 3]>> = eps.iter().map(|&e| cache.index.episodes[e].states[..n].to_vec()).collect();
    let longest = eps.iter().map(|&e| cache.index.episodes[e].ticks()).max().unwrap_or(0);
    let mut per_ep: BTreeMap<usize, Predictions> = BTreeMap::new();
    for start in 0..longest.saturating_sub(n) {
        let live: Vec<usize> = (0..eps.len()).filter(|&i| start + n < cache.index.episodes[eps[i]].ticks()).collect();
        if live.is_empty() {
            break;
        }
        let ws: Vec<WindowRef> = live.iter().map(|&i| WindowRef::at(eps[i], start, 0)).collect();
        let over: Vec<Vec<[f32; 3]>> = live.iter().map(|&i| hist[i][start..start + n].to_vec()).collect();
        let b = make_batch(cache, &ws, n, &input, &g, goals, model.frame_input(), Some(&over));
        let y = rows(&model.forward_next(&b, false)?);
        for (k, &i) in live.iter().enumerate() {
            // Predictions stay within the stick's range, as the gate keeps them.
            let p = y[k].map(|v| v.clamp(-1.0, 1.0));
            hist[i].push(p);
            let e = per_ep.entry(eps[i]).or_default();
            e.pred.push(y[k]);
            e.truth.push(cache.index.episodes[eps[i]].states[start + n]);
            e.tick.push(start + n);
        }
    }
    Ok(in_episode_order(per_ep))
}

/// Each episode's predictions (pred, truth, tick), one after another.
fn in_episode_order(per_ep: BTreeMap<usize, Predictions>) -> Predictions {
    let mut out = Predictions::default();
    for (e, p) in per_ep {
        out.episode.extend(std::iter::repeat_n(e, p.pred.len()));
        out.tick.extend(p.tick);
        out.pred.extend(p.pred);
        out.truth.extend(p.truth);
    }
    out
}

/// `free_running` for a window at its own rate (frames `step` ticks apart):
/// each episode starts at rest (the pre-roll window, its newest frame the
/// first tick's, that tick's state recorded); every `step` ticks the model
/// plans from a window of the states so far, and its chunk's first `step`
/// commands (clamped to the stick) become the states of the ticks after,
/// each a prediction of its tick, as `trial` drives with `--replan-every`
/// the window's step. A head whose chunk is shorter than `step` cannot fill
/// the ticks between and is refused.
fn free_running_chunks(model: &Model, cache: &FeatureCache, episodes: &[usize], step: usize, goals: &Goals) -> Result<Predictions> {
    let horizon = match model {
        Model::Dino { policy, .. } => policy.head.config.horizon.max(1) as usize,
        Model::Lstm { .. } => 1,
    };
    if horizon < step {
        return Err(LearnError::Input(format!(
            "the free-running evaluation of {} (a window at {} fps: frames {step} ticks apart) drives each tick between its frames with its plan, and it plans {horizon} command(s); train it with --horizon {step} or more, or leave out --free-running",
            model.label(),
            model.toml().fps
        )));
    }
    let _g = tch::no_grad_guard();
    let n = model.seq_len() as usize;
    let input = model.state_input();
    let g = goal_frames(cache);
    cache.check_step(step, &model.label())?;
    let eps: Vec<usize> = episodes.iter().copied().filter(|&e| cache.index.episodes[e].ticks() > 1).collect();
    // Each episode's states so far, tick by tick: the first recorded, then planned.
    let mut hist: Vec<Vec<[f32; 3]>> = eps.iter().map(|&e| cache.index.episodes[e].states[..1].to_vec()).collect();
    let mut per_ep: BTreeMap<usize, Predictions> = BTreeMap::new();
    for k in 0.. {
        let newest = k * step;
        let live: Vec<usize> = (0..eps.len()).filter(|&i| newest + 1 < cache.index.episodes[eps[i]].ticks()).collect();
        if live.is_empty() {
            break;
        }
        // Newest frame at `newest`: the pre-roll window until the episode fills one.
        let w = |e: usize| match k.checked_sub(n - 1) {
            None => WindowRef { episode: e, start: 0, pre: n - 1 - k, step },
            Some(j) => WindowRef { episode: e, start: j * step, pre: 0, step },
        };
        let ws: Vec<WindowRef> = live.iter().map(|&i| w(eps[i])).collect();
        let over: Vec<Vec<[f32; 3]>> = ws.iter().zip(&live).map(|(w, &i)| (0..n).map(|p| w.tick(p).map_or([0.0; 3], |t| hist[i][t])).collect()).collect();
        let b = make_batch(cache, &ws, n, &input, &g, goals, model.frame_input(), Some(&over));
        let y = rows(&model.forward(&b, false)?);
        for (r, &i) in live.iter().enumerate() {
            let ep = &cache.index.episodes[eps[i]];
            let e = per_ep.entry(eps[i]).or_default();
            for j in 0..step {
                let t = newest + 1 + j;
                if t >= ep.ticks() {
                    break;
                }
                let p = y[r * horizon + j];
                hist[i].push(p.map(|v| v.clamp(-1.0, 1.0)));
                e.pred.push(p);
                e.truth.push(ep.states[t]);
                e.tick.push(t);
            }
        }
    }
    Ok(in_episode_order(per_ep))
}

/// The targets of the episodes, for the report.
pub fn targets_of(cache: &FeatureCache, episodes: &[usize]) -> Vec<Target> {
    let mut t: Vec<Target> = episodes.iter().map(|&e| cache.index.episodes[e].scenario).collect();
    t.sort();
    t.dedup();
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn at_bifurcations_counts_set_knobs_inside_spans() {
        // Episode 0 spans ticks 10..20; episode 1 has none.
        let spans: super::super::train::Spans = [(0, vec![(10, 20)])].into_iter().collect();
        let row = |k: f32| [0.0, 0.0, k];
        let p = Predictions {
            //          inside, same   inside, other  inside, held   outside       other episode
            pred: vec![row(0.5), row(-0.1), row(0.9), row(0.8), row(0.7)],
            truth: vec![row(0.4), row(0.3), row(0.1), row(0.8), row(0.7)],
            episode: vec![0, 0, 0, 0, 1],
            tick: vec![10, 19, 15, 20, 12],
        };
        let b = at_bifurcations(&p, &spans).expect("two windows count");
        assert_eq!(b.windows, 2, "a held knob, a tick past the span and another episode do not count");
        assert!((b.same_way - 0.5).abs() < 1e-12);
        let mse = ((0.1f64).powi(2) + (0.4f64).powi(2)) / 2.0;
        assert!((b.knob_mse - mse).abs() < 1e-6, "{} against {mse}", b.knob_mse);
        // No span, no figure (rather than a share of nothing).
        assert_eq!(at_bifurcations(&p, &Default::default()), None);
    }
}
