//! One episode as the cache keeps it: where its frames lie, its states and labels.

use super::*;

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
    pub(super) fn settle_labels(&mut self) {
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
