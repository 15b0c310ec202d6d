//! A policy's proposals as chunks: the commands it plans for the ticks after
//! the frame it saw (a horizon-1 head plans one). The loop keeps the chunks
//! that still cover a tick and takes, each tick, the entry for that tick
//! from the newest (or the weighted mean of every chunk covering it, ACT's
//! temporal ensembling). A policy is stale only when nothing covers the
//! tick, or the newest chunk is older than its age budget: a slow policy
//! (the paper's model on a CPU, about 5 Hz) still drives a 30 Hz loop.

use std::collections::VecDeque;
use std::time::Duration;

use crate::rig::{JoystickState, PlanStep};

/// Most commands one proposal carries (a longer horizon is cut to this).
pub const MAX_CHUNK: usize = 64;

/// One answer of the policy: its commands for consecutive ticks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Proposal {
    /// The tick of its first command: the tick after the frame it was computed from.
    pub first_tick: u64,
    commands: [JoystickState; MAX_CHUNK],
    len: usize,
    /// How long inference took, from the frame to the answer.
    pub latency: Duration,
}

impl Proposal {
    /// A chunk whose first command is for tick `first_tick` (at most `MAX_CHUNK` kept).
    pub fn new(first_tick: u64, commands: &[JoystickState], latency: Duration) -> Proposal {
        let len = commands.len().min(MAX_CHUNK);
        let mut c = [JoystickState::ZERO; MAX_CHUNK];
        c[..len].copy_from_slice(&commands[..len]);
        Proposal { first_tick, commands: c, len, latency }
    }

    /// A single command, for tick `for_tick`.
    pub fn one(state: JoystickState, for_tick: u64, latency: Duration) -> Proposal {
        Proposal::new(for_tick, &[state], latency)
    }

    pub fn commands(&self) -> &[JoystickState] {
        &self.commands[..self.len]
    }

    /// The first command (what a plan of one would be).
    pub fn first(&self) -> JoystickState {
        self.commands().first().copied().unwrap_or(JoystickState::ZERO)
    }

    /// The tick of the frame it answers.
    pub fn frame_tick(&self) -> u64 {
        self.first_tick.saturating_sub(1)
    }

    /// The last tick it plans (its first one for an empty plan, which covers none).
    pub fn last_tick(&self) -> u64 {
        self.first_tick + (self.len as u64).saturating_sub(1)
    }

    /// The entry for tick `t`, within its own commands.
    pub fn entry(&self, t: u64) -> Option<usize> {
        let e = t.checked_sub(self.first_tick)? as usize;
        (e < self.len).then_some(e)
    }

    /// Every command changed by `f` (the trials' translation gain, the expert taking over).
    pub fn map(mut self, f: impl Fn(JoystickState) -> JoystickState) -> Proposal {
        for c in &mut self.commands[..self.len] {
            *c = f(*c);
        }
        self
    }
}

/// How the loop uses chunks (from the policy's `[runtime]`; the loop config's
/// age budget applies where both set one, the smaller wins).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlanRules {
    /// Temporal ensembling: the weighted mean of every chunk covering a tick,
    /// a chunk whose entry for it is `a` ticks into it weighing exp(-ensemble * a).
    pub ensemble: Option<f64>,
    /// A chunk whose frame is older than this is stale, however far it plans.
    pub max_age_ms: Option<u64>,
}

impl PlanRules {
    /// A checkpoint's `[runtime]` rules (the console's and the trials' loops read them alike).
    pub fn of(r: &crate::policy::checkpoint::RuntimeSection) -> PlanRules {
        PlanRules { ensemble: r.ensemble, max_age_ms: r.max_age_ms }
    }
}

/// The command for one tick, and where it came from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pick {
    pub state: JoystickState,
    pub step: PlanStep,
    /// The proposal it came from (the newest covering the tick).
    pub proposal: Proposal,
    /// Nothing covers the tick within the rules, or the newest chunk is too old.
    pub stale: bool,
}

/// The chunks the loop holds, newest last.
#[derive(Clone, Debug, Default)]
pub struct Plans {
    held: VecDeque<Proposal>,
}

impl Plans {
    /// Takes a proposal: a new one (a later frame) joins; the same again is ignored.
    pub fn take(&mut self, p: Proposal) {
        match self.held.back() {
            Some(b) if p.first_tick <= b.first_tick => {
                if p.first_tick == b.first_tick && p != *b {
                    // The same frame answered again (an edit such as the
                    // expert's takeover): the newest word counts.
                    if let Some(last) = self.held.back_mut() {
                        *last = p;
                    }
                }
            }
            _ => self.held.push_back(p),
        }
    }

    pub fn clear(&mut self) {
        self.held.clear();
    }

    /// The command for tick `t`. A chunk covers its own ticks and, holding
    /// its last command, `grace_ticks` more (a horizon-1 policy answering a
    /// tick or two late still drives). Chunks that no longer cover `t` or
    /// any later tick are dropped.
    pub fn pick(&mut self, t: u64, grace_ticks: u64, tick: Duration, rules: PlanRules) -> Option<Pick> {
        self.held.retain(|p| p.len > 0 && t <= p.last_tick() + grace_ticks);
        let newest = *self.held.back()?;
        let too_old = rules.max_age_ms.is_some_and(|ms| tick.mul_f64((t.saturating_sub(newest.frame_tick())) as f64) > Duration::from_millis(ms));
        // The newest chunk that covers t, in its own span or in its grace.
        let Some(cover) = self.held.iter().rev().find(|p| t >= p.first_tick).copied() else {
            return Some(Pick { state: newest.first(), step: PlanStep { proposal_tick: newest.frame_tick(), entry: 0, ensembled: 1 }, proposal: newest, stale: true });
        };
        let entry = cover.entry(t).unwrap_or(cover.len - 1);
        let (state, ensembled) = match rules.ensemble {
            Some(decay) if cover.entry(t).is_some() => {
                let (mut sum, mut weight, mut n) = ([0.0f64; 3], 0.0f64, 0u16);
                for (p, e) in self.held.iter().filter_map(|p| p.entry(t).map(|e| (p, e))) {
                    let w = (-decay * e as f64).exp();
                    let c = p.commands[e].to_array();
                    for (s, v) in sum.iter_mut().zip(c) {
                        *s += w * v as f64;
                    }
                    weight += w;
                    n += 1;
                }
                let m = |i: usize| (sum[i] / weight) as f32;
                (JoystickState::new(m(0), m(1), m(2)), n)
            }
            _ => (cover.commands[entry], 1),
        };
        Some(Pick { state, step: PlanStep { proposal_tick: cover.frame_tick(), entry: entry as u16, ensembled }, proposal: cover, stale: too_old })
    }

    /// Ticks planned past `t` by the newest chunk (0: it plans nothing after this tick).
    pub fn ahead(&self, t: u64) -> u64 {
        self.held.back().map_or(0, |p| p.last_tick().saturating_sub(t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TICK: Duration = Duration::from_nanos(33_333_333);

    fn s(v: f32) -> JoystickState {
        JoystickState::new(v, 0.0, 0.0)
    }

    fn chunk(first: u64, vals: &[f32]) -> Proposal {
        Proposal::new(first, &vals.iter().map(|&v| s(v)).collect::<Vec<_>>(), Duration::ZERO)
    }

    #[test]
    fn each_tick_takes_its_own_entry_then_holds_the_last_for_the_grace_then_is_stale() {
        let mut p = Plans::default();
        p.take(chunk(10, &[0.1, 0.2, 0.3]));
        let r = PlanRules::default();
        let got: Vec<(f32, u16)> = (10..15).map(|t| p.pick(t, 2, TICK, r).map(|k| (k.state.translation, k.step.entry)).unwrap()).collect();
        assert_eq!(got, vec![(0.1, 0), (0.2, 1), (0.3, 2), (0.3, 2), (0.3, 2)]);
        assert!(p.pick(15, 2, TICK, r).is_none(), "past the chunk and its grace nothing covers the tick");
    }

    #[test]
    fn a_newer_chunk_takes_over_and_the_same_frame_again_is_ignored() {
        let mut p = Plans::default();
        p.take(chunk(10, &[0.1, 0.2, 0.3, 0.4]));
        p.take(chunk(12, &[0.9, 0.8]));
        p.take(chunk(11, &[0.5; 4])); // late: an older frame than the newest
        let k = p.pick(12, 0, TICK, PlanRules::default()).unwrap();
        assert_eq!((k.state.translation, k.step.proposal_tick, k.step.entry), (0.9, 11, 0));
        assert_eq!(p.ahead(12), 1);
        // Before the newer chunk's first tick the older one still covers.
        let mut q = Plans::default();
        q.take(chunk(10, &[0.1, 0.2, 0.3, 0.4]));
        q.take(chunk(13, &[0.9]));
        assert_eq!(q.pick(11, 0, TICK, PlanRules::default()).unwrap().state.translation, 0.2);
    }

    #[test]
    fn the_ensemble_is_the_weighted_mean_of_every_chunk_covering_the_tick() {
        let mut p = Plans::default();
        p.take(chunk(10, &[0.0, 1.0, 1.0]));
        p.take(chunk(11, &[0.0, 0.0, 0.0]));
        let decay = 0.5;
        let k = p.pick(11, 0, TICK, PlanRules { ensemble: Some(decay), max_age_ms: None }).unwrap();
        // Tick 11: entry 1 of the first chunk (1.0, weight e^-0.5), entry 0 of the second (0.0, weight 1).
        let w = (-decay).exp();
        let want = (w / (1.0 + w)) as f32;
        assert!((k.state.translation - want).abs() < 1e-6, "{} vs {want}", k.state.translation);
        assert_eq!(k.step.ensembled, 2);
        assert_eq!(p.pick(11, 0, TICK, PlanRules::default()).unwrap().state.translation, 0.0, "off: the newest chunk alone");
    }

    #[test]
    fn a_chunk_older_than_its_age_budget_is_stale_however_far_it_plans() {
        let mut p = Plans::default();
        p.take(chunk(1, &[0.5; 30])); // frame at tick 0
        let r = PlanRules { ensemble: None, max_age_ms: Some(200) };
        assert!(!p.pick(6, 0, TICK, r).unwrap().stale, "6 ticks: 200 ms");
        assert!(p.pick(7, 0, TICK, r).unwrap().stale, "7 ticks: 233 ms");
        assert!(!p.pick(7, 0, TICK, PlanRules::default()).unwrap().stale);
    }

    #[test]
    fn a_chunk_for_later_ticks_covers_nothing_yet_and_an_empty_one_never() {
        let mut p = Plans::default();
        p.take(chunk(20, &[0.5]));
        assert!(p.pick(19, 2, TICK, PlanRules::default()).unwrap().stale);
        let mut e = Plans::default();
        e.take(chunk(3, &[]));
        assert!(e.pick(3, 2, TICK, PlanRules::default()).is_none());
    }
}
