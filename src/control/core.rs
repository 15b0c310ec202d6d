//! The control loop's decisions, one tick at a time. Pure: everything it
//! needs arrives in `TickInputs`, the time comes from a `Clock`, and what it
//! decided leaves as a `TickOutcome`. Threads around it own the I/O.

use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::clock::Clock;
use super::faults::{Fault, FaultAction};
use super::gate::{Gate, GateConfig};
use crate::rig::{AxisPositions, CommandSource, JoystickState, Mode, PlanStep, Target};

/// The pad as read this tick (after its dead zone, applied once to the raw
/// deflection: any nonzero axis is the operator's input).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PadSample {
    pub stick: JoystickState,
    /// Any button held.
    pub button: bool,
    pub connected: bool,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Telemetry {
    pub positions: AxisPositions,
    /// When it arrived, on the loop's clock.
    pub at: Duration,
    /// The rig reports a latched fault of its own.
    pub rig_fault: bool,
    /// The link to the rig is lost (port failed, or no STATUS): this
    /// telemetry is the last that came, and stale however recent it looks.
    pub link_lost: bool,
}

use super::plan::Plans;
pub use super::plan::{PlanRules, Proposal};

/// Everything the loop looks at in one tick: the newest of each input.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TickInputs {
    pub pad: PadSample,
    pub keyboard: JoystickState,
    /// When the newest camera frame was taken, on the loop's clock.
    pub frame_at: Option<Duration>,
    pub telemetry: Option<Telemetry>,
    pub proposal: Option<Proposal>,
    /// The recorded state for this tick while replaying (None: the recording ended).
    pub replay: Option<JoystickState>,
}

/// What the operator (or a script) asks of the loop.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Request {
    /// Hand the catheter to the policy; `confirmed` is the operator's explicit yes.
    EngageAutonomy {
        goal: Target,
        confirmed: bool,
    },
    StartReplay,
    /// Back to manual from autonomy or replay, at the operator's wish.
    Disengage,
    Stop,
    /// The process is ending (or suspending): zero command and stopped, the
    /// ending as the reason (not the stop key's).
    End(super::ending::Ending),
    ReArm,
    PolicyLoaded(bool),
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("stopped: re-arm first")]
    Stopped,
    #[error("confirm first: autonomy needs an explicit yes")]
    NotConfirmed,
    #[error("load a policy first")]
    NoPolicy,
    #[error("no camera frames: the policy cannot see")]
    NoCamera,
    #[error("the camera gives no new frames: the policy cannot see (check the camera; the stick is held at zero until frames come again)")]
    CameraStale,
    #[error("only from manual mode (now {0:?})")]
    WrongMode(Mode),
    #[error("not stopped: nothing to re-arm")]
    NotStopped,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopConfig {
    pub fps: f64,
    pub frame_budget_ms: u64,
    pub telemetry_budget_ms: u64,
    /// A chunk covers its own ticks and, holding its last command, this
    /// many more; a tick nothing covers is stale.
    pub proposal_budget_ticks: u64,
    /// A proposal whose frame is older than this is stale however far it
    /// plans (a policy's `[runtime] max_age_ms` may set a smaller one).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub proposal_max_age_ms: Option<u64>,
    /// A proposal up to this far past full deflection is clamped by the gate
    /// (a regression head overshoots where the expert held the stick at full
    /// deflection: the horizon-1 demo proposed 1.06 to 1.10, the DAgger
    /// policies, whose labels back out at full stick, 1.25 to 1.30); beyond
    /// it is a fault: half a deflection past full means a broken policy (its
    /// statistics are wrong), not a keen one.
    pub range_margin: f32,
    pub gate: GateConfig,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self { fps: 30.0, frame_budget_ms: 100, telemetry_budget_ms: 100, proposal_budget_ticks: 2, proposal_max_age_ms: None, range_margin: 0.5, gate: GateConfig::default() }
    }
}

impl LoopConfig {
    pub fn tick(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.fps)
    }
}

/// Something the loop did that the operator should know and the recording keeps.
#[derive(Clone, Debug, PartialEq)]
pub enum LoopEvent {
    ModeChanged {
        from: Mode,
        to: Mode,
        reason: Option<Fault>,
    },
    /// A fault began (faults are reported when they start, not every tick).
    Fault(Fault),
    Refused(Refusal),
}

/// What the loop decided in one tick.
#[derive(Clone, Debug, PartialEq)]
pub struct TickOutcome {
    pub index: u64,
    pub at: Duration,
    pub mode: Mode,
    pub source: CommandSource,
    /// What the source wanted, before the gate.
    pub wanted: JoystickState,
    /// What goes to the rig.
    pub command: JoystickState,
    /// The operator took over in this tick.
    pub intervention: bool,
    /// Which proposal and entry of its chunk the policy's command came from.
    pub plan: Option<PlanStep>,
    /// Faults active this tick.
    pub faults: Vec<Fault>,
    pub events: Vec<LoopEvent>,
}

pub struct ControlLoop {
    cfg: LoopConfig,
    clock: Arc<dyn Clock>,
    mode: Mode,
    goal: Option<Target>,
    policy_loaded: bool,
    gate: Gate,
    tick: u64,
    /// Why the loop last left autonomy or replay, or stopped.
    last_reason: Option<Fault>,
    active: Vec<Fault>,
    pad_seen: bool,
    frames_seen: bool,
    last_telemetry: Duration,
    pending: Vec<LoopEvent>,
    /// The policy's chunks that still cover a tick, and how they are used.
    plans: Plans,
    rules: PlanRules,
}

impl ControlLoop {
    pub fn new(cfg: LoopConfig, clock: Arc<dyn Clock>) -> Self {
        let start = clock.now();
        Self {
            gate: Gate::new(cfg.gate),
            cfg,
            clock,
            mode: Mode::Manual,
            goal: None,
            policy_loaded: false,
            tick: 0,
            last_reason: None,
            active: Vec::new(),
            pad_seen: false,
            frames_seen: false,
            last_telemetry: start,
            pending: Vec::new(),
            plans: Plans::default(),
            rules: PlanRules::default(),
        }
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }
    pub fn goal(&self) -> Option<Target> {
        self.goal
    }
    pub fn last_reason(&self) -> Option<Fault> {
        self.last_reason
    }
    pub fn config(&self) -> &LoopConfig {
        &self.cfg
    }
    /// The index the next tick will have.
    pub fn next_index(&self) -> u64 {
        self.tick
    }

    /// Past full deflection by more than `range_margin` on any axis: a
    /// fault, whether a policy proposed it or a recording holds it.
    fn past_full_deflection(&self, s: JoystickState) -> bool {
        s.to_array().iter().any(|v| v.abs() > 1.0 + self.cfg.range_margin.max(0.0))
    }

    /// How the policy's chunks are used (its `[runtime]`): set when a policy is installed.
    pub fn set_plan_rules(&mut self, r: PlanRules) {
        self.rules = r;
    }

    /// The rules in force: the policy's, with the config's age budget where smaller.
    pub fn plan_rules(&self) -> PlanRules {
        let max_age_ms = match (self.rules.max_age_ms, self.cfg.proposal_max_age_ms) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        PlanRules { max_age_ms, ..self.rules }
    }

    /// Forgets the chunks held (a new goal: they steered for the old one).
    pub fn forget_plans(&mut self) {
        self.plans.clear();
    }

    /// Ticks the newest chunk plans past the last tick (for the console).
    pub fn planned_ahead(&self) -> u64 {
        self.plans.ahead(self.tick.saturating_sub(1))
    }

    /// Whether the last tick had a fresh camera frame (or there was never a camera).
    pub fn frames_fresh(&self) -> bool {
        !self.active.contains(&Fault::StaleFrame)
    }

    /// Whether the next tick would drive on `p` without handing back for a
    /// stale or slow proposal: what an engage waits for.
    pub fn would_take(&self, p: &Proposal) -> bool {
        let mut one = Plans::default();
        one.take(*p);
        let fresh = one.pick(self.tick, self.cfg.proposal_budget_ticks, self.cfg.tick(), self.plan_rules()).is_some_and(|k| !k.stale);
        fresh && !self.too_slow(p)
    }

    /// Slower than its chunk lasts: each answer comes after its plan ran out.
    fn too_slow(&self, p: &Proposal) -> bool {
        p.latency > self.cfg.tick().mul_f64(p.commands().len().max(1) as f64)
    }

    fn set_mode(&mut self, to: Mode, reason: Option<Fault>) {
        if to != self.mode {
            self.pending.push(LoopEvent::ModeChanged { from: self.mode, to, reason });
            if reason.is_some() {
                self.last_reason = reason;
            }
            self.mode = to;
        }
    }

    pub fn request(&mut self, r: Request) -> Result<(), Refusal> {
        let result = match r {
            Request::PolicyLoaded(yes) => {
                self.policy_loaded = yes;
                Ok(())
            }
            Request::EngageAutonomy { goal, confirmed } => {
                if self.mode == Mode::Stopped {
                    Err(Refusal::Stopped)
                } else if self.mode != Mode::Manual {
                    Err(Refusal::WrongMode(self.mode))
                } else if !confirmed {
                    Err(Refusal::NotConfirmed)
                } else if !self.policy_loaded {
                    Err(Refusal::NoPolicy)
                } else if !self.frames_seen {
                    Err(Refusal::NoCamera)
                } else if !self.frames_fresh() {
                    Err(Refusal::CameraStale)
                } else {
                    self.goal = Some(goal);
                    self.set_mode(Mode::Autonomous, None);
                    // Chunks from before the engage may be for another goal.
                    self.plans.clear();
                    Ok(())
                }
            }
            Request::StartReplay => match self.mode {
                Mode::Manual => {
                    self.set_mode(Mode::Replay, None);
                    Ok(())
                }
                Mode::Stopped => Err(Refusal::Stopped),
                m => Err(Refusal::WrongMode(m)),
            },
            Request::Disengage => {
                if matches!(self.mode, Mode::Autonomous | Mode::Replay) {
                    self.set_mode(Mode::Manual, None);
                }
                Ok(())
            }
            Request::Stop => {
                self.set_mode(Mode::Stopped, Some(Fault::OperatorStop));
                self.gate.reset();
                Ok(())
            }
            Request::End(e) => {
                // Already stopped (by the stop key, a fault): the ending is
                // still the last reason, so the record says why it ended.
                if self.mode == Mode::Stopped {
                    self.last_reason = Some(Fault::Ended(e));
                }
                self.set_mode(Mode::Stopped, Some(Fault::Ended(e)));
                self.gate.reset();
                Ok(())
            }
            Request::ReArm => {
                if self.mode == Mode::Stopped {
                    self.set_mode(Mode::Manual, None);
                    Ok(())
                } else {
                    Err(Refusal::NotStopped)
                }
            }
        };
        if let Err(e) = &result {
            self.pending.push(LoopEvent::Refused(e.clone()));
        }
        result
    }

    /// One control tick.
    pub fn tick(&mut self, input: &TickInputs) -> TickOutcome {
        let now = self.clock.now();
        let index = self.tick;
        self.tick += 1;
        let mut faults = Vec::new();
        let mut intervention = false;

        // The override comes first: any operator input during autonomy or
        // replay hands back in this very tick, with a zero command.
        // The pad applied its one dead zone to the raw deflection already
        // (devices/pad.rs): any stick it reports off zero is past it. A
        // second test here against a dead zone of the rescaled value made
        // the override need almost twice the configured deflection.
        let pad_moved = input.pad.stick.to_array().iter().any(|v| !v.is_finite() || *v != 0.0) || input.pad.button;
        let keys_moved = !input.keyboard.is_zero();
        if matches!(self.mode, Mode::Autonomous | Mode::Replay) && (pad_moved || keys_moved) {
            intervention = true;
            faults.push(Fault::Override);
        }

        if input.pad.connected {
            self.pad_seen = true;
        } else if self.pad_seen {
            self.pad_seen = false;
            faults.push(Fault::PadDisconnected);
        }

        let budget = |ms: u64| Duration::from_millis(ms);
        if let Some(t) = &input.telemetry {
            self.last_telemetry = self.last_telemetry.max(t.at);
            if t.rig_fault {
                faults.push(Fault::RigFault);
            }
        }
        // A lost link stops at once, as what it is (not as the rig's own fault).
        let lost = input.telemetry.is_some_and(|t| t.link_lost);
        if lost || now.saturating_sub(self.last_telemetry) > budget(self.cfg.telemetry_budget_ms) {
            faults.push(Fault::StaleTelemetry);
        }
        let frame_fresh = input.frame_at.is_some_and(|t| now.saturating_sub(t) <= budget(self.cfg.frame_budget_ms));
        if input.frame_at.is_some() {
            self.frames_seen = true;
        }
        // Without any camera the operator may still drive; a camera that
        // was there and went stale (or frozen) zeroes the command.
        if !frame_fresh && (self.frames_seen || self.mode == Mode::Autonomous) {
            faults.push(Fault::StaleFrame);
        }

        // The policy's newest chunk joins those held (in every mode, so an
        // engage starts on the chunks of the last ticks).
        if let Some(p) = input.proposal {
            self.plans.take(p);
        }
        let mut plan = None;
        // What the mode's source wants.
        let operator = (input.pad.stick.clamped_sum(input.keyboard), CommandSource::Operator);
        let (wanted, source) = match self.mode {
            Mode::Manual => operator,
            Mode::Stopped => (JoystickState::ZERO, CommandSource::None),
            Mode::Replay => match input.replay {
                // A recorded command is checked as a policy's proposal is:
                // read from a file, it may be damaged.
                Some(s) if !s.is_finite() || self.past_full_deflection(s) => {
                    faults.push(Fault::ReplayOutOfRange);
                    (JoystickState::ZERO, CommandSource::Replay)
                }
                Some(s) => (s, CommandSource::Replay),
                None => {
                    self.set_mode(Mode::Manual, None); // the recording ended
                    (JoystickState::ZERO, CommandSource::None)
                }
            },
            Mode::Autonomous => match self.plans.pick(index, self.cfg.proposal_budget_ticks, self.cfg.tick(), self.plan_rules()) {
                None => {
                    faults.push(Fault::StaleProposal);
                    (JoystickState::ZERO, CommandSource::Policy)
                }
                Some(k) => {
                    if k.stale {
                        faults.push(Fault::StaleProposal);
                    }
                    if !k.state.is_finite() {
                        faults.push(Fault::PolicyNonFinite);
                    } else if self.past_full_deflection(k.state) {
                        faults.push(Fault::PolicyOutOfRange);
                    }
                    if self.too_slow(&k.proposal) {
                        faults.push(Fault::PolicyTooSlow);
                    }
                    plan = Some(k.step);
                    (k.state, CommandSource::Policy)
                }
            },
        };

        // The fault table decides.
        let mut zero = false;
        for f in &faults {
            match f.action() {
                FaultAction::Ignore => {}
                FaultAction::HandBack => {
                    zero = true;
                    if matches!(self.mode, Mode::Autonomous | Mode::Replay) {
                        self.set_mode(Mode::Manual, Some(*f));
                    }
                }
                FaultAction::Stop => {
                    zero = true;
                    if self.mode != Mode::Stopped {
                        self.set_mode(Mode::Stopped, Some(*f));
                    }
                }
            }
        }
        let (command, source) = if zero || self.mode == Mode::Stopped {
            self.gate.reset();
            (JoystickState::ZERO, CommandSource::None)
        } else {
            let positions = input.telemetry.map(|t| t.positions);
            let (c, report) = self.gate.pass(wanted, positions.as_ref());
            if report.soft_limit.is_some() {
                faults.push(Fault::SoftLimit);
            }
            (c, source)
        };

        // Report faults as they begin.
        for f in &faults {
            if !self.active.contains(f) {
                self.pending.push(LoopEvent::Fault(*f));
            }
        }
        self.active = faults.clone();
        TickOutcome { index, at: now, mode: self.mode, source, wanted, command, intervention, plan: plan.filter(|_| source == CommandSource::Policy), faults, events: std::mem::take(&mut self.pending) }
    }

    /// Events from requests made since the last tick (they also ride on the next tick).
    pub fn take_events(&mut self) -> Vec<LoopEvent> {
        std::mem::take(&mut self.pending)
    }
}
