//! The pilot's bridge: loading a policy off the loop's thread, feeding the
//! pilot each tick's frame with what was sent, turning its answers into the
//! loop's proposals, and engaging only on a fresh one.
//!
//! The pilot is fed while it may be needed: in autonomy, while an engage
//! waits, for a while after the operator opens the engage question, and in
//! lockstep. An idle console in manual mode does not run the policy (it
//! cost 55 to 100 % of a core to keep a window nobody used warm); engaging
//! waits until the window holds that many consecutive fresh frames.

use std::path::PathBuf;
use std::time::Duration;

use super::core::{Proposal, Request, TickInputs};
use super::faults::Fault;
use super::pilot::{Pilot, load_engine};
use super::runtime::Runtime;
use super::session::PolicyStatus;
use crate::rig::{AxisPositions, EventKind, Frame, JoystickState, Mode, Target};
use crate::stats::Rolling;
use crate::worker::{Pending, Poll};

/// How the event that a policy failed to load begins (headless runs end on it).
pub const POLICY_LOAD_FAILED: &str = "cannot load the policy";

/// How long an engage waits for a fresh proposal on a full window.
pub const ENGAGE_WAIT_S: f64 = 5.0;

/// How long the pilot stays fed after the operator opens the engage question.
pub const WARM_FOR_S: f64 = 30.0;

/// A latency figure older than this is shown as idle, not as a number.
const LATENCY_FRESH_S: f64 = 2.0;

/// The policy's rate is counted over this many recent seconds.
const RATE_SPAN_S: f64 = 2.0;

type Loading = Pending<Result<Box<dyn Pilot>, String>>;

pub(super) struct PilotBridge {
    pub pilot: Option<Box<dyn Pilot>>,
    pub path: PathBuf,
    loading: Option<(PathBuf, Loading)>,
    /// The tick submitted in lockstep that the pilot has not answered.
    awaiting: Option<u64>,
    pub proposal: Option<Proposal>,
    /// Autonomy asked for before a fresh proposal on a full window was
    /// there: engaged at the first tick that has one. The goal and when it
    /// was asked (seconds of the session's clock).
    engage_when_fresh: Option<(Target, f64)>,
    latency: Rolling,
    last_answer_s: Option<f64>,
    /// When the recent answers came (s), for the policy's rate.
    answer_times: std::collections::VecDeque<f64>,
    kept_up: u64,
    /// Feed the pilot until then (the engage question is open).
    warm_until_s: f64,
    /// Consecutive new frames fed: the window is warm once it holds `window()` of them.
    fed_in_a_row: u64,
    lockstep: bool,
    /// The pilot's window sees every `frame_step`-th tick's frame (its fps over the loop's).
    frame_step: u64,
}

impl PilotBridge {
    pub fn new(lockstep: bool) -> Self {
        Self {
            pilot: None,
            path: PathBuf::new(),
            loading: None,
            awaiting: None,
            proposal: None,
            engage_when_fresh: None,
            latency: Rolling::new(300),
            last_answer_s: None,
            answer_times: std::collections::VecDeque::new(),
            kept_up: 0,
            warm_until_s: f64::NEG_INFINITY,
            fed_in_a_row: 0,
            lockstep,
            frame_step: 1,
        }
    }

    pub fn loading(&self) -> bool {
        self.loading.is_some()
    }

    /// Whether the pilot is to see this tick's frame.
    fn wanted(&self, mode: Mode, now_s: f64) -> bool {
        self.lockstep || mode == Mode::Autonomous || self.engage_when_fresh.is_some() || now_s < self.warm_until_s
    }

    fn window_warm(&self) -> bool {
        self.lockstep || self.pilot.as_ref().is_some_and(|p| self.fed_in_a_row >= p.window() as u64)
    }

    /// Answers per second over the last `RATE_SPAN_S` (NaN with fewer than two).
    fn rate_hz(&self, now_s: f64) -> f32 {
        let recent: Vec<f64> = self.answer_times.iter().copied().filter(|t| now_s - t <= RATE_SPAN_S).collect();
        match (recent.first(), recent.last()) {
            (Some(a), Some(b)) if recent.len() >= 2 && b > a => ((recent.len() - 1) as f64 / (b - a)) as f32,
            _ => f32::NAN,
        }
    }

    /// `tick` is the tick just run; `ahead` the ticks its newest chunk plans past it.
    pub fn status(&self, proposal: Option<Proposal>, now_s: f64, tick: u64, tick_s: f64, ahead: u64) -> Option<PolicyStatus> {
        let p = self.pilot.as_ref()?;
        let fresh = self.last_answer_s.is_some_and(|t| now_s - t <= LATENCY_FRESH_S);
        let [l50, l99] = if fresh { self.latency.percentiles([50.0, 99.0]).map(|v| v as f32) } else { [f32::NAN; 2] };
        let age_ms = match proposal {
            Some(q) if fresh => (tick.saturating_sub(q.frame_tick()) as f64 * tick_s * 1e3) as f32,
            _ => f32::NAN,
        };
        Some(PolicyStatus {
            checkpoint: self.path.clone(),
            proposal: proposal.map(|p| p.first()),
            latency_p50_ms: l50,
            latency_p99_ms: l99,
            kept_up_ticks: self.kept_up,
            window: p.window() as u64,
            warm: self.fed_in_a_row.min(p.window() as u64),
            rate_hz: if fresh { self.rate_hz(now_s) } else { f32::NAN },
            planned_ahead: if fresh { ahead } else { 0 },
            age_ms,
        })
    }
}

impl Runtime {
    /// Installs a pilot; false (and a fault event) where its window cannot run in this loop.
    pub(super) fn install_pilot(&mut self, mut p: Box<dyn Pilot>) -> bool {
        let step = match p.window_fps().map(|fps| crate::policy::engine::frame_step(fps, self.loop_cfg.fps)) {
            None => 1,
            Some(Ok(s)) => s,
            Some(Err(e)) => {
                self.policy_refused(&p.describe(), &e);
                return false;
            }
        };
        self.bridge.frame_step = step;
        if let Some(g) = self.goal {
            let img = self.goal_image(g);
            if let Err(e) = p.set_goal(g, &img) {
                self.note(EventKind::Fault, format!("policy: cannot set the goal: {e}"));
            }
        }
        self.control.set_plan_rules(p.plan_rules());
        self.control.forget_plans();
        self.bridge.pilot = Some(p);
        self.bridge.awaiting = None;
        self.bridge.proposal = None;
        self.bridge.fed_in_a_row = 0;
        let _ = self.control.request(Request::PolicyLoaded(true));
        self.loop_events();
        true
    }

    pub(super) fn load_policy(&mut self, dir: PathBuf) {
        if self.control.mode() == Mode::Autonomous {
            self.request(Request::Disengage);
        }
        let goal = self.goal.map(|g| self.goal_image(g)).unwrap_or_else(|| Frame::new(224, 224));
        let (d, target) = (dir.clone(), self.goal);
        match Pending::spawn("policy-load", move || load_engine(&d, target, &goal).map(|p| Box::new(p) as Box<dyn Pilot>)) {
            Ok(job) => {
                self.note(EventKind::Info, format!("loading policy {}", dir.display()));
                self.bridge.loading = Some((dir, job));
            }
            Err(e) => self.note(EventKind::Fault, format!("{POLICY_LOAD_FAILED}: cannot start its thread: {e}")),
        }
    }

    /// Waits until a policy that is loading has loaded (or failed).
    pub fn wait_policy(&mut self, timeout: Duration) -> bool {
        self.poll_policy_loading(Some(timeout));
        self.bridge.pilot.is_some()
    }

    /// A loading policy's answer, if it came (each tick, without waiting),
    /// or within `wait`.
    pub(super) fn poll_policy_loading(&mut self, wait: Option<Duration>) {
        if let Some((dir, job)) = self.bridge.loading.take() {
            match job.check(wait) {
                Poll::Ready(r) => self.policy_loaded(dir, r),
                Poll::Waiting => self.bridge.loading = Some((dir, job)),
                Poll::Gone => self.policy_loaded(dir, Err("the loader ended".into())),
            }
        }
    }

    fn policy_loaded(&mut self, dir: PathBuf, r: Result<Box<dyn Pilot>, String>) {
        match r {
            Ok(p) => {
                self.bridge.path = dir.clone();
                if self.install_pilot(p) {
                    self.note(EventKind::Info, format!("policy loaded: {}", dir.display()));
                }
            }
            Err(e) => self.policy_refused(&dir.display().to_string(), &e),
        }
    }

    /// No policy: `what` could not load or cannot run here, for this reason.
    fn policy_refused(&mut self, what: &str, why: &str) {
        self.bridge.pilot = None;
        let _ = self.control.request(Request::PolicyLoaded(false));
        self.loop_events();
        self.note(EventKind::Fault, format!("{POLICY_LOAD_FAILED} {what}: {why}; autonomy stays off"));
    }

    /// The engage question is open: feed the pilot so that engaging starts on a warm window.
    pub(super) fn warm_pilot(&mut self) {
        self.bridge.warm_until_s = self.clock.now().as_secs_f64() + WARM_FOR_S;
    }

    /// The pilot's newest answer (in lockstep: the answer to the last tick).
    pub(super) fn take_answer(&mut self) {
        let now_s = self.clock.now().as_secs_f64();
        let lockstep = self.bridge.lockstep;
        let waiting = self.bridge.awaiting.is_some();
        let Some(p) = &mut self.bridge.pilot else { return };
        let got = if lockstep && waiting { p.wait(Duration::from_secs(30)) } else { p.latest() };
        match got {
            Some(Ok(a)) => {
                let b = &mut self.bridge;
                b.awaiting = None;
                b.latency.push(a.latency.as_secs_f64() * 1e3);
                b.last_answer_s = Some(now_s);
                b.answer_times.push_back(now_s);
                while b.answer_times.front().is_some_and(|t| now_s - t > RATE_SPAN_S) {
                    b.answer_times.pop_front();
                }
                let latency = if lockstep { Duration::ZERO } else { a.latency };
                // Entry j of the plan is for the (j + 1)-th tick after the frame's.
                b.proposal = Some(Proposal::new(a.tick + 1, &a.plan, latency));
            }
            Some(Err(e)) => {
                self.bridge.awaiting = None;
                self.note(EventKind::Fault, format!("policy: {e}"));
            }
            None => {}
        }
    }

    /// The pilot sees this tick's frame and what was actually sent, while it may be needed.
    pub(super) fn feed_pilot(&mut self, tick: u64, frame: Option<&Frame>, frame_is_new: bool, sent: JoystickState, positions: Option<AxisPositions>) {
        let now_s = self.clock.now().as_secs_f64();
        let wanted = self.bridge.wanted(self.control.mode(), now_s);
        let lockstep = self.bridge.lockstep;
        let Some(p) = &mut self.bridge.pilot else { return };
        if !wanted {
            self.bridge.fed_in_a_row = 0;
            return;
        }
        let Some(f) = frame.filter(|_| frame_is_new || lockstep) else { return };
        // A window slower than the loop sees every frame_step-th tick's frame.
        if !tick.is_multiple_of(self.bridge.frame_step) {
            return;
        }
        match p.submit(tick, f, sent, positions) {
            Ok(()) => {
                self.bridge.awaiting = Some(tick);
                self.bridge.fed_in_a_row += 1;
            }
            Err(e) => {
                self.bridge.fed_in_a_row = 0;
                self.note(EventKind::Fault, format!("policy: {e}"));
            }
        }
    }

    /// Consecutive autonomous ticks with a fresh proposal, for the autonomy pane.
    pub(super) fn count_kept_up(&mut self, mode: Mode, faults: &[Fault]) {
        if mode == Mode::Autonomous && !faults.iter().any(|f| matches!(f, Fault::StaleProposal | Fault::PolicyTooSlow)) {
            self.bridge.kept_up += 1;
        } else if mode != Mode::Autonomous {
            self.bridge.kept_up = 0;
        }
    }

    /// A proposal the loop would drive on next tick (the loop's own rule), on a warm window.
    fn proposal_fresh(&self, p: Option<Proposal>) -> bool {
        self.bridge.window_warm() && p.is_some_and(|p| self.control.would_take(&p))
    }

    /// Engaging: at once on a fresh proposal; otherwise it waits for one.
    pub(super) fn engage(&mut self, r: Request, goal: Target) {
        if self.goal != Some(goal) {
            self.set_goal(goal);
        }
        if !self.bridge.lockstep && self.bridge.pilot.is_some() && self.control.mode() == Mode::Manual && !self.proposal_fresh(self.bridge.proposal) {
            self.bridge.engage_when_fresh = Some((goal, self.clock.now().as_secs_f64()));
            self.note(EventKind::Info, format!("engaging {goal} as soon as the policy has a fresh proposal on a full window; any stick key or pad input cancels"));
        } else {
            self.request(r);
        }
    }

    /// Disengage or stop cancels an engage that waits.
    pub(super) fn cancel_engage(&mut self) {
        if let Some((goal, _)) = self.bridge.engage_when_fresh.take() {
            self.note(EventKind::Info, format!("engaging {goal} cancelled; autonomy stays off"));
        }
    }

    /// A waiting engage: on now if this tick's proposal is fresh; given up
    /// on operator input, another mode, or after `ENGAGE_WAIT_S`.
    pub(super) fn engage_if_fresh(&mut self, inputs: &TickInputs, now_s: f64) {
        let Some((goal, since)) = self.bridge.engage_when_fresh else { return };
        let operator = !inputs.keyboard.is_zero() || !inputs.pad.stick.is_zero() || inputs.pad.button;
        let window_s = self.bridge.pilot.as_ref().map_or(0.0, |p| p.window() as f64 / self.loop_cfg.fps.max(1.0));
        let why_not = if operator {
            Some("the operator drove".to_string())
        } else if self.control.mode() != Mode::Manual || self.bridge.pilot.is_none() {
            Some("the mode changed".to_string())
        } else if self.proposal_fresh(inputs.proposal) {
            self.bridge.engage_when_fresh = None;
            self.request(Request::EngageAutonomy { goal, confirmed: true });
            return;
        } else if now_s - since > ENGAGE_WAIT_S + window_s {
            let [p50] = self.bridge.latency.percentiles([50.0]);
            Some(format!("the policy gave no fresh proposal in {:.0} s (latency p50 {p50:.0} ms, a tick is {:.0} ms): close other programs, or use a smaller policy or a GPU", ENGAGE_WAIT_S + window_s, self.loop_cfg.tick().as_secs_f64() * 1e3))
        } else {
            None
        };
        if let Some(why) = why_not {
            self.bridge.engage_when_fresh = None;
            self.note(EventKind::Warning, format!("engaging {goal} cancelled: {why}; autonomy stays off"));
        }
    }
}
