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

/// Whether an event says a waiting engage was given up (headless runs end on it).
pub fn engage_gave_up(event: &str) -> bool {
    event.starts_with("engaging ") && event.contains(" cancelled: ")
}

/// How long an engage waits for a fresh proposal once the window is full.
pub const ENGAGE_WAIT_S: f64 = 5.0;

/// A window that gets no new frame for this long (or three of its frame
/// intervals, if longer) has stopped filling: the camera gives no frames.
const FILL_STALL_S: f64 = 1.0;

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
    /// When the last frame was fed, and when the window last became full (s).
    last_fed_s: Option<f64>,
    full_since_s: Option<f64>,
    lockstep: bool,
    /// The pilot's window sees every `frame_step`-th tick's frame (its fps over the loop's).
    frame_step: u64,
    /// The pilot is fed (and plans) `spacing` times per window frame:
    /// every `frame_step / spacing`-th tick.
    spacing: u64,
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
            last_fed_s: None,
            full_since_s: None,
            lockstep,
            frame_step: 1,
            spacing: 1,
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
        let (have, need) = self.fill();
        self.lockstep || (self.pilot.is_some() && have >= need)
    }

    /// The frames fed in a row, and how many fill the window: its N frames
    /// at `spacing` fed frames apart, the newest the last fed.
    fn fill(&self) -> (u64, u64) {
        let n = self.pilot.as_ref().map_or(1, |p| p.window() as u64);
        let need = (n - 1) * self.spacing + 1;
        (self.fed_in_a_row.min(need), need)
    }

    /// The window's frames it holds now, of its N (what the operator is shown).
    fn window_frames(&self) -> (u64, u64) {
        let n = self.pilot.as_ref().map_or(1, |p| p.window() as u64);
        let have = self.fill().0;
        (if have == 0 { 0 } else { ((have - 1) / self.spacing.max(1) + 1).min(n) }, n)
    }

    /// Ticks between two fed frames.
    fn feed_step(&self) -> u64 {
        (self.frame_step / self.spacing.max(1)).max(1)
    }

    /// Seconds between two fed frames (every `feed_step`-th tick).
    fn frame_interval_s(&self, loop_fps: f64) -> f64 {
        self.feed_step() as f64 / loop_fps.max(1e-9)
    }

    /// The window starts again from empty.
    fn empty_window(&mut self) {
        self.fed_in_a_row = 0;
        self.full_since_s = None;
    }

    /// Why a waiting engage gives up now, if it does: the window stopped
    /// filling (the camera), or it is full and no fresh proposal came in
    /// `ENGAGE_WAIT_S`. A window that is still filling is waited for, for
    /// as long as it takes at its own rate (the paper policy's 50 frames at
    /// 2.5 fps: 20 s).
    fn engage_gives_up(&self, since_s: f64, now_s: f64, loop_fps: f64) -> Option<EngageGiveUp> {
        let (have, need) = self.fill();
        let interval = self.frame_interval_s(loop_fps);
        if have < need {
            let last = self.last_fed_s.unwrap_or(since_s).max(since_s);
            let quiet = now_s - last;
            return (quiet > FILL_STALL_S.max(3.0 * interval)).then_some(EngageGiveUp::Stalled { quiet_s: quiet });
        }
        let full = self.full_since_s.unwrap_or(since_s).max(since_s);
        (now_s - full > ENGAGE_WAIT_S).then_some(EngageGiveUp::NoFreshProposal)
    }
}

/// Why an engage that waited was given up.
#[derive(Clone, Copy, Debug, PartialEq)]
enum EngageGiveUp {
    /// The window stopped filling: no new camera frame for `quiet_s`.
    Stalled { quiet_s: f64 },
    /// The window is full, yet no fresh proposal came.
    NoFreshProposal,
}

impl PilotBridge {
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
        let (warm, window) = self.window_frames();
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
            window,
            warm,
            rate_hz: if fresh { self.rate_hz(now_s) } else { f32::NAN },
            planned_ahead: if fresh { ahead } else { 0 },
            age_ms,
            engaging: self.engage_when_fresh.map(|(g, _)| g),
            window_s: (p.window() as f64 * self.frame_step as f64 * tick_s) as f32,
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
        let spacing = p.spacing().max(1) as u64;
        if !step.is_multiple_of(spacing) {
            let e = format!("it plans {spacing} times per window frame, which does not divide the loop's {step} ticks per window frame (set [runtime] plan_hz to a rate that divides the loop's)");
            self.policy_refused(&p.describe(), &e);
            return false;
        }
        (self.bridge.frame_step, self.bridge.spacing) = (step, spacing);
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
        self.bridge.empty_window();
        let _ = self.control.request(Request::PolicyLoaded(true));
        self.loop_events();
        true
    }

    pub(super) fn load_policy(&mut self, dir: PathBuf) {
        if self.control.mode() == Mode::Autonomous {
            self.request(Request::Disengage);
        }
        let goal = self.goal.map(|g| self.goal_image(g)).unwrap_or_else(|| Frame::new(224, 224));
        let (d, target, loop_fps) = (dir.clone(), self.goal, self.loop_cfg.fps);
        match Pending::spawn("policy-load", move || load_engine(&d, target, &goal, loop_fps).map(|p| Box::new(p) as Box<dyn Pilot>)) {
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
                // How often it plans, and why, on the same line (one event).
                let plans = p.plan_note().map(|n| format!("; {n}")).unwrap_or_default();
                if self.install_pilot(p) {
                    self.note(EventKind::Info, format!("policy loaded: {}{plans}", dir.display()));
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
        let (need, feed_step) = (self.bridge.fill().1, self.bridge.feed_step());
        let Some(p) = &mut self.bridge.pilot else { return };
        if !wanted {
            self.bridge.empty_window();
            return;
        }
        let Some(f) = frame.filter(|_| frame_is_new || lockstep) else { return };
        // A window slower than the loop sees every frame_step-th tick's
        // frame; a pilot planning between them is fed every feed_step-th.
        if !tick.is_multiple_of(feed_step) {
            return;
        }
        match p.submit(tick, f, sent, positions) {
            Ok(()) => {
                let b = &mut self.bridge;
                b.awaiting = Some(tick);
                b.fed_in_a_row += 1;
                b.last_fed_s = Some(now_s);
                if b.full_since_s.is_none() && b.fed_in_a_row >= need {
                    b.full_since_s = Some(now_s);
                }
            }
            Err(e) => {
                self.bridge.empty_window();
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
        if !self.bridge.lockstep && self.bridge.pilot.is_some() && self.control.mode() == Mode::Manual && self.control.frames_fresh() && !self.proposal_fresh(self.bridge.proposal) {
            self.bridge.engage_when_fresh = Some((goal, self.clock.now().as_secs_f64()));
            let (have, need) = self.bridge.fill();
            let what = if have < need && need > 1 {
                let left_s = (need - have) as f64 * self.bridge.frame_interval_s(self.loop_cfg.fps);
                let ((frames, n), fps) = (self.bridge.window_frames(), self.loop_cfg.fps / self.bridge.frame_step as f64);
                format!("once the policy's window has filled ({frames} of {n} frames at {fps:.1} fps: about {left_s:.1} s more) and it has a fresh proposal")
            } else {
                "as soon as the policy has a fresh proposal on its full window".to_string()
            };
            self.note(EventKind::Info, format!("engaging {goal} {what}; any stick key or pad input cancels"));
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
        let why_not = if operator {
            Some("the operator drove".to_string())
        } else if self.control.mode() != Mode::Manual || self.bridge.pilot.is_none() {
            Some("the mode changed".to_string())
        } else if self.proposal_fresh(inputs.proposal) {
            self.bridge.engage_when_fresh = None;
            self.request(Request::EngageAutonomy { goal, confirmed: true });
            return;
        } else {
            match self.bridge.engage_gives_up(since, now_s, self.loop_cfg.fps) {
                Some(EngageGiveUp::Stalled { quiet_s }) => {
                    let (have, n) = self.bridge.window_frames();
                    Some(format!("the policy's window stopped filling at {have} of {n} frames: no new camera frame for {quiet_s:.1} s (check the camera)"))
                }
                Some(EngageGiveUp::NoFreshProposal) => {
                    let [p50] = self.bridge.latency.percentiles([50.0]);
                    Some(format!(
                        "the policy's window is full but it gave no fresh proposal in {ENGAGE_WAIT_S:.0} s (latency p50 {p50:.0} ms, a tick is {:.0} ms): close other programs, or use a smaller policy or a GPU",
                        self.loop_cfg.tick().as_secs_f64() * 1e3
                    ))
                }
                None => None,
            }
        };
        if let Some(why) = why_not {
            self.bridge.engage_when_fresh = None;
            self.note(EventKind::Warning, format!("engaging {goal} cancelled: {why}; autonomy stays off"));
        }
    }
}
