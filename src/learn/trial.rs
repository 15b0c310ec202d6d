//! `cathnav trial`: the policy steers the simulated rig from the entry to a
//! goal through the real control loop and its safety gate, in autonomous
//! mode. Lockstep: the simulator waits for the policy (the loop's clock is a
//! mock that moves one tick per step, so the CPU's speed does not matter).
//! Real time: the policy runs on its worker thread and the loop ticks on the
//! wall clock at the simulator's rate; a late policy is handed back as on the
//! rig.
//!
//! Tick k: the camera frame k is rendered; the command of tick k is the
//! policy's proposal from the window ending at (frame k-1, command k-1), as
//! in training (a window's last frame shows the rig before its command);
//! then frame k and command k join the window.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde::Serialize;
use tch::{Device, Kind, Tensor};

use super::model::{Lstm, Model};
use super::perception::Perception;
use super::plots::{Track, trajectories};
use super::{LearnError, Result};
use crate::control::{Clock, ControlLoop, LoopConfig, MockClock, Mode, PlanRules, Proposal, Request, SystemClock, Telemetry, TickInputs};
use crate::policy::checkpoint::{Policy, StateStats, TickState};
use crate::policy::engine::{EngineCore, EngineSettings, PlanRate, PolicyEngine, Precision, as_cached};
use crate::record::{EpisodeRecorder, ImageFormat, Labels};
use crate::rig::{CommandSource, Event, EventKind, Frame, JoystickState, Target, TickRecord};
use crate::sim::geom::Vec2;
use crate::sim::truth::TruthView;
use crate::sim::{CameraConfig, Expert, Phantom, SimConfig, SimRig, goal_view, sub_seed};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum TrialMode {
    Lockstep,
    Realtime,
}

/// A policy stepped one tick at a time, in the trial's own thread (the
/// session's `control::pilot::Pilot` runs on a worker and is polled).
trait StepPolicy {
    /// Adds frame k and tick k's state (its command, the positions it began at).
    fn push(&mut self, frame: &Frame, state: TickState) -> Result<()>;
    /// The plan for the ticks after the newest frame (one command, or a horizon head's K).
    fn plan(&mut self) -> Result<Vec<JoystickState>>;
    /// The ground-truth tokens' shape (tokens, dim) for a pilot that reads
    /// the simulator's truth in place of frames (`EncoderSource::Truth`).
    fn truth_shape(&self) -> Option<(i64, i64)> {
        None
    }
    /// Adds frame k as its ground-truth tokens [P, d], and tick k's state.
    fn push_truth(&mut self, _tokens: &Tensor, _state: TickState) -> Result<()> {
        Err(LearnError::Input("this pilot reads camera frames, not ground truth".into()))
    }
}

/// The ceiling: the head reading the simulator's truth of each frame.
struct TruthStepper {
    core: EngineCore,
    shape: (i64, i64),
}
impl StepPolicy for TruthStepper {
    fn push(&mut self, _frame: &Frame, _state: TickState) -> Result<()> {
        Err(LearnError::Input(crate::policy::encoder::TRUTH_ONLY.into()))
    }
    fn plan(&mut self) -> Result<Vec<JoystickState>> {
        Ok(self.core.plan()?)
    }
    fn truth_shape(&self) -> Option<(i64, i64)> {
        Some(self.shape)
    }
    fn push_truth(&mut self, tokens: &Tensor, state: TickState) -> Result<()> {
        Ok(self.core.push_tokens(tokens, state)?)
    }
}

/// A head on truth-shaped tokens fed a trained perception's tokens of each
/// camera frame and the goal image (`learn::perception`): what the ceiling
/// becomes when the truth must be seen.
struct PerceptionStepper {
    core: EngineCore,
    shape: (i64, i64),
    perception: std::rc::Rc<Perception>,
    goal: Frame,
}
impl StepPolicy for PerceptionStepper {
    fn push(&mut self, frame: &Frame, state: TickState) -> Result<()> {
        let v = self.perception.tokens(frame, &self.goal, self.shape.0, self.shape.1)?;
        Ok(self.core.push_tokens(&as_cached(&v, self.shape), state)?)
    }
    fn plan(&mut self) -> Result<Vec<JoystickState>> {
        Ok(self.core.plan()?)
    }
}

struct DinoStepper(EngineCore);
impl StepPolicy for DinoStepper {
    fn push(&mut self, frame: &Frame, state: TickState) -> Result<()> {
        Ok(self.0.push_frames(&[(frame, state)])?)
    }
    fn plan(&mut self) -> Result<Vec<JoystickState>> {
        Ok(self.0.plan()?)
    }
}

/// The LSTM over the last N commands (a short start padded with the first, as the engine does).
struct LstmStepper<'a> {
    lstm: &'a Lstm,
    stats: StateStats,
    states: Vec<[f32; 3]>,
}
impl StepPolicy for LstmStepper<'_> {
    fn push(&mut self, _frame: &Frame, state: TickState) -> Result<()> {
        self.states.push(self.stats.normalise(state.command));
        Ok(())
    }
    fn plan(&mut self) -> Result<Vec<JoystickState>> {
        let _g = tch::no_grad_guard();
        let n = self.lstm.config.seq_len as usize;
        let len = self.states.len();
        let w: Vec<f32> = (0..n).flat_map(|i| self.states[(len + i).saturating_sub(n).min(len - 1)]).collect();
        let y = self.lstm.forward(&Tensor::from_slice(&w).reshape([1, n as i64, 3]));
        let v: Vec<f32> = Vec::try_from(y.reshape([-1]).to_kind(Kind::Float))?;
        Ok(vec![JoystickState::new(v[0], v[1], v[2])])
    }
}

/// CPU time of this thread, ms: the policy's cost without the other
/// programs sharing the cores (wall time includes their share).
pub fn thread_cpu_ms() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into the valid pointer given.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0.0;
    }
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 / 1e6
}

#[derive(Clone, Debug, Serialize)]
pub struct RunResult {
    pub target: Target,
    pub run: usize,
    pub seed: u64,
    /// The simulated phantom of the run (0: the default one).
    pub anatomy: u64,
    pub reached: bool,
    /// Seconds from the entry to the target (or to the end of the run).
    pub time_s: f64,
    pub wall_contacts: u32,
    pub mean_centreline_mm: f64,
    /// The tip's closest approach to the target's dot, mm.
    pub closest_mm: f64,
    /// The target whose dot was nearest the tip when the run ended (another
    /// target than asked: the policy took the wrong branch).
    pub ended_near: Option<Target>,
    /// The first vessel off the way to the target that the tip entered, and
    /// when (s): where the run went wrong.
    pub wrong_branch: Option<(String, f64)>,
    /// Bifurcations on the way to the target, and how many of them the tip
    /// passed into the right branch before it first took a wrong one (a run
    /// that never took one and reached the target: all of them). A run that
    /// backs out of a wrong branch and goes on is counted at its first choice.
    pub bifurcations: usize,
    pub bifurcations_right: usize,
    /// Why the loop left autonomy, if it did.
    pub handed_back: Option<String>,
    /// Policy step (push + propose) per tick, milliseconds: median of wall time.
    pub step_ms_p50: f64,
    /// The same in CPU time of the stepping thread (lockstep only).
    pub step_cpu_ms_p50: f64,
    /// Plans the policy made per second of the run (lockstep: of simulated
    /// time; real time: of the wall clock), and the mean entry of their
    /// chunks that drove a tick (0: every tick its newest plan's first command).
    pub plans_per_s: f64,
    pub mean_plan_entry: f64,
    /// The 95th percentile of those entries: how old the command driving a
    /// tick gets (entry k: k ticks after the tick its plan was made for).
    pub plan_entry_p95: f64,
    /// The policy step's 99th percentile, milliseconds (wall time).
    pub step_ms_p99: f64,
    #[serde(skip)]
    pub track: Vec<Vec2>,
    /// Tick by tick: where the catheter was, what the loop sent and what the
    /// scripted expert would have done there (`trace_csv`); empty unless
    /// the trials keep traces.
    #[serde(skip)]
    pub trace: Vec<TraceRow>,
}

/// One tick of a run beside the scripted expert's answer in the same place:
/// the expert rides along in shadow (it sees the rig the policy drives and
/// its stick moves nothing), so the first tick where the two part is where
/// the policy left the demonstrations' way.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TraceRow {
    pub tick: u64,
    pub translation_mm: f64,
    pub rotation_deg: f64,
    pub knob_deg: f64,
    /// The vessel the tip is in, by name.
    pub vessel: &'static str,
    pub tip: Vec2,
    pub in_contact: bool,
    /// What the loop sent to the rig this tick (the policy's proposal through the gate).
    pub sent: JoystickState,
    /// The expert's stick in this situation, taken from where the last command left it.
    pub expert: JoystickState,
}

/// A run's trace as CSV, one row per tick.
pub fn trace_csv(rows: &[TraceRow]) -> String {
    let mut s = String::from("tick,translation_mm,rotation_deg,knob_deg,vessel,tip_x_mm,tip_y_mm,in_contact,sent_translation,sent_rotation,sent_knob,expert_translation,expert_rotation,expert_knob\n");
    for r in rows {
        let _ = writeln!(
            s,
            "{},{:.2},{:.2},{:.2},{},{:.2},{:.2},{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3}",
            r.tick, r.translation_mm, r.rotation_deg, r.knob_deg, r.vessel, r.tip.x, r.tip.y, r.in_contact, r.sent.translation, r.sent.rotation, r.sent.knob, r.expert.translation, r.expert.rotation, r.expert.knob
        );
    }
    s
}

#[derive(Clone, Debug)]
pub struct TrialOptions {
    pub targets: Vec<Target>,
    pub runs: usize,
    pub seed: u64,
    pub mode: TrialMode,
    pub sim: SimConfig,
    /// Give up after this long, s (the expert's timeout by default).
    pub timeout_s: f64,
    /// Keep each run's trace beside the scripted expert in shadow.
    pub traces: bool,
    /// Record each run as a relabelled rollout (DAgger).
    pub relabel: Option<Relabel>,
    /// Show the policy each frame (and the goal image) compressed and
    /// decompressed as a recording holds it, instead of the raw render.
    pub frames_as_recorded: Option<ImageFormat>,
    /// The policy's translation proposals are multiplied by this (then
    /// clamped to full stick): 1 for trials of the policy as it is; above 1,
    /// rollouts that miss more turns, for DAgger data of the way back.
    pub translation_gain: f64,
    /// Lockstep: ask the policy for a new plan every R ticks (1: every
    /// tick), its chunk driving the ticks between: a policy that answers at
    /// fps / R, as a slow one does in real time. A multiple of the window's
    /// frame step.
    pub replan_every: u64,
    /// Where a DINO-CVA policy runs (the LSTM stays on the CPU).
    pub device: Device,
    /// The engine's arithmetic (bf16: the encoder in bf16 where the CPU has it natively).
    pub precision: Precision,
    /// A trained perception that sees, for a head trained on ground-truth
    /// tokens: its tokens of each frame and the goal stand in for the truth.
    pub perception: Option<std::rc::Rc<Perception>>,
}

/// When the lockstep pilot sees a frame and when it plans.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Cadence {
    /// Every how many ticks a frame joins the engine's ring (the loop's fps
    /// over the policy's, over the plans per window frame).
    pub frame_step: u64,
    pub replan_every: u64,
}

impl Cadence {
    /// For a policy whose window runs at `policy_fps` in a loop at
    /// `loop_fps`, planning `spacing` times per window frame.
    pub fn of(policy_fps: f64, loop_fps: f64, replan_every: u64, spacing: usize) -> Result<Cadence> {
        let window_step = crate::policy::engine::frame_step(policy_fps, loop_fps).map_err(LearnError::Input)?;
        let spacing = spacing.max(1) as u64;
        if !window_step.is_multiple_of(spacing) {
            return Err(LearnError::Input(format!("{spacing} plans per window frame do not divide the window's step of {window_step} ticks")));
        }
        let frame_step = window_step / spacing;
        let replan_every = replan_every.max(frame_step);
        if !replan_every.is_multiple_of(frame_step) {
            return Err(LearnError::Input(format!("--replan-every {replan_every} should be a multiple of the policy's frame step {frame_step} (its window sees every {frame_step}th frame)")));
        }
        Ok(Cadence { frame_step, replan_every })
    }
}

/// The frame as the policy sees it: the render, or the render as a
/// recording of `format` holds it (what a policy trained on recordings saw).
fn seen(frame: &Frame, format: Option<ImageFormat>) -> Result<std::borrow::Cow<'_, Frame>> {
    let Some(format) = format else { return Ok(std::borrow::Cow::Borrowed(frame)) };
    let mut bytes = Vec::new();
    crate::record::writer::encode_frame(frame, format, &mut bytes).map_err(LearnError::Input)?;
    let img = image::load_from_memory(&bytes).map_err(|e| LearnError::Input(format!("the camera frame does not decode again: {e}")))?.into_rgb8();
    Ok(std::borrow::Cow::Owned(Frame { width: img.width(), height: img.height(), rgb: img.into_raw(), time: frame.time }))
}

/// Where and how the trials record their runs as relabelled rollouts: the
/// scripted expert rides in shadow and its stick is each tick's label
/// (`Labels::Stick`); when the tip first enters a wrong branch, the expert
/// takes over (an intervention) and drives back out and on to the target, so
/// the rollout also shows the way back. Such a run does not count as reached.
#[derive(Clone, Debug)]
pub struct Relabel {
    pub dir: std::path::PathBuf,
    /// The policy's name, for the episode's `operator`.
    pub pilot: String,
    /// The expert takes over this long (s) after the tip entered a wrong
    /// branch, if it is still off the way then: 0 at once. Meanwhile the
    /// policy drives on, labelled with the expert's stick pulling back to
    /// back out: what the policy should do where it goes wrong, from where it does.
    pub takeover_after_s: f64,
}

/// Runs every trial of every target.
pub fn run_trials(model: &Model, o: &TrialOptions, mut on_run: impl FnMut(&RunResult)) -> Result<Vec<RunResult>> {
    let phantom = o.sim.phantom()?;
    let mut out = Vec::new();
    for &t in &o.targets {
        for r in 0..o.runs {
            // Each run its own goal image (an expert run of its own to the
            // target): a policy that reaches the target from one render of
            // it and not from another is fragile, and one goal for every run
            // would hide that (the rig's seed alone changes only the camera's noise).
            let goal_seed = sub_seed(o.seed, &format!("goal/{t}/{r}"));
            let goal = goal_view(&o.sim, phantom.clone(), t, goal_seed)?;
            let goal = seen(&goal, o.frames_as_recorded)?.into_owned();
            let seed = sub_seed(o.seed, &format!("trial/{t}/{r}"));
            let res = match o.mode {
                TrialMode::Lockstep => lockstep(model, o, &phantom, t, (&goal, goal_seed), r, seed)?,
                TrialMode::Realtime => realtime(model, o, &phantom, t, &goal, r, seed)?,
            };
            on_run(&res);
            out.push(res);
        }
    }
    Ok(out)
}

/// The goal image's tokens [P, d], as the engine takes them.
fn goal_tokens(policy: &Policy, goal: &Frame) -> Result<Tensor> {
    Ok(policy.encoder.encode_images(&[goal.to_image()])?.get(0))
}

struct Run {
    target: Target,
    /// The run's number among the target's, and the rig's seed.
    run: usize,
    seed: u64,
    rig: SimRig,
    phantom: Arc<Phantom>,
    lp: ControlLoop,
    frame: Frame,
    track: Vec<Vec2>,
    centre_sum: f64,
    handed_back: Option<String>,
    /// The scripted expert in shadow, when the run keeps a trace or is recorded.
    shadow: Option<Expert>,
    keep_trace: bool,
    trace: Vec<TraceRow>,
    /// The relabelled rollout being written (the expert then takes over on a wrong branch).
    recorder: Option<EpisodeRecorder>,
    /// When the expert took over (s).
    taken_over: Option<f64>,
    /// How long after a wrong branch the expert takes over a recorded rollout (s).
    takeover_after_s: f64,
    /// The policy's translation proposals are multiplied by this (`TrialOptions`).
    translation_gain: f64,
    /// The vessels from the entry to the target's.
    way: Vec<usize>,
    wrong_branch: Option<(String, f64)>,
    /// The deepest vessel of the way the tip reached before any wrong branch (its index in `way`).
    deepest_on_way: usize,
    /// The chunk entry that drove each of the policy's ticks.
    entries: Vec<u16>,
}

impl Run {
    fn new(o: &TrialOptions, phantom: &Arc<Phantom>, target: Target, run: usize, seed: u64, clock: Arc<dyn Clock>, rules: PlanRules) -> Result<Run> {
        let rig = SimRig::new(o.sim, phantom.clone(), seed)?;
        let mut lp = ControlLoop::new(LoopConfig { fps: o.sim.fps, ..LoopConfig::default() }, clock);
        let _ = lp.request(Request::PolicyLoaded(true));
        lp.set_plan_rules(rules);
        let shadow = (o.traces || o.relabel.is_some()).then(|| Expert::new(&o.sim, phantom, target, sub_seed(seed, "expert")));
        let way = phantom.path_to(phantom.target(target).vessel);
        let recorder = match &o.relabel {
            Some(rl) => {
                std::fs::create_dir_all(&rl.dir).map_err(|e| LearnError::write(&rl.dir, format!("cannot create the rollouts' folder: {e}")))?;
                // Anatomy N's rollouts carry it in their names, as generated episodes do.
                let id = format!("{}{target}-relabel-s{}-r{run:03}", o.sim.episode_prefix(), o.seed);
                let mut meta = crate::learn::sim_episode_meta(&o.sim, target, id.clone(), seed, ImageFormat::default());
                meta.operator = format!("policy {} (stick: expert, scripted, in shadow)", rl.pilot);
                meta.labels = Labels::Stick;
                Some(EpisodeRecorder::create(&rl.dir.join(format!("{id}.mcap")), meta)?)
            }
            None => None,
        };
        Ok(Run {
            target,
            run,
            seed,
            rig,
            phantom: phantom.clone(),
            lp,
            frame: Frame::default(),
            track: Vec::new(),
            centre_sum: 0.0,
            handed_back: None,
            shadow,
            keep_trace: o.traces,
            trace: Vec::new(),
            recorder,
            taken_over: None,
            takeover_after_s: o.relabel.as_ref().map_or(0.0, |r| r.takeover_after_s),
            translation_gain: o.translation_gain,
            way,
            wrong_branch: None,
            deepest_on_way: 0,
            entries: Vec::new(),
        })
    }
    /// Whether the pilot's proposals are still asked for (not once the expert took over).
    fn pilot_drives(&self) -> bool {
        self.taken_over.is_none()
    }
    /// One loop tick with this proposal; the rig moves by its command.
    fn tick(&mut self, now: Duration, proposal: Option<Proposal>) -> Result<TickState> {
        let before = self.rig.state();
        // The expert looks at the rig as the policy does, before this tick's command.
        let expert = self.shadow.as_mut().map(|sh| sh.act(self.rig.config(), &before));
        let proposal = match (self.taken_over, expert, proposal) {
            // The expert drives: its command for this tick, as a plan of one.
            (Some(_), Some(e), Some(p)) => Some(Proposal::one(e, self.lp.next_index(), p.latency)),
            (None, _, Some(p)) if self.translation_gain != 1.0 => {
                let gain = self.translation_gain;
                Some(p.map(|s| JoystickState { translation: (s.translation as f64 * gain).clamp(-1.0, 1.0) as f32, ..s }))
            }
            (_, _, p) => p,
        };
        let inputs = TickInputs { frame_at: Some(now), telemetry: Some(Telemetry { positions: before.positions, at: now, rig_fault: false, link_lost: false }), proposal, ..Default::default() };
        let was = self.lp.mode();
        let out = self.lp.tick(&inputs);
        if let (Some(p), None) = (out.plan, self.taken_over) {
            self.entries.push(p.entry);
        }
        if let Some(sh) = &mut self.shadow {
            sh.hold(out.command);
        }
        if was == Mode::Autonomous && out.mode != Mode::Autonomous && self.handed_back.is_none() {
            let mut why = self.lp.last_reason().map(|f| format!("{f:?}")).unwrap_or_else(|| "left autonomy".into());
            if inputs.proposal.is_some() {
                // What the policy wanted for this tick, before the gate.
                let s = out.wanted;
                why.push_str(&format!(" after proposing translation {:.3}, rotation {:.3}, knob {:.3}", s.translation, s.rotation, s.knob));
            }
            self.handed_back = Some(why);
        }
        if let (Some(expert), Some(rec)) = (expert, &mut self.recorder) {
            rec.write_frame(&self.frame)?;
            let taken = self.taken_over.is_some();
            rec.write_tick(&TickRecord {
                tick: self.rig.tick_index(),
                time: self.rig.time(),
                joystick: expert,
                commanded: out.command,
                mode: out.mode,
                source: if taken { CommandSource::Expert } else { out.source },
                intervention: taken,
                positions: before.positions,
                plan: out.plan,
            })?;
        }
        if let (Some(expert), true) = (expert, self.keep_trace) {
            let p = before.positions;
            self.trace.push(TraceRow {
                tick: self.rig.tick_index(),
                translation_mm: p.translation_mm,
                rotation_deg: p.rotation_deg,
                knob_deg: p.knob_deg,
                vessel: self.phantom.vessels[before.vessel].name,
                tip: before.tip,
                in_contact: before.in_contact,
                sent: out.command,
                expert,
            });
        }
        self.rig.apply(out.command);
        let s = self.rig.state();
        if let (None, Some(i)) = (&self.wrong_branch, self.way.iter().position(|&v| v == s.vessel)) {
            self.deepest_on_way = self.deepest_on_way.max(i);
        }
        let (now_s, off_way) = (self.rig.tick_index() as f64 / self.rig.config().fps, !self.way.contains(&s.vessel));
        if self.wrong_branch.is_none() && off_way {
            self.wrong_branch = Some((self.phantom.vessels[s.vessel].name.to_string(), now_s));
        }
        // A recorded rollout: the expert takes over once the tip has been off the way long enough.
        if let (true, None, Some((vessel, at))) = (self.recorder.is_some(), self.taken_over, &self.wrong_branch) {
            let after = self.takeover_after_s;
            if now_s >= at + after && off_way {
                self.taken_over = Some(now_s);
                let when = if after > 0.0 { format!("{:.1} s after entering", now_s - at) } else { "on entering".to_string() };
                self.handed_back.get_or_insert_with(|| format!("the scripted expert took over {when} the {vessel} at {at:.1} s"));
            }
        }
        self.track.push(s.tip);
        self.centre_sum += s.centreline_distance_mm;
        Ok(TickState::new(out.command, before.positions))
    }
    fn result(mut self, reached: bool, ticks: u64, steps: &mut [f64], cpu: &mut [f64], plans_per_s: f64) -> Result<RunResult> {
        let t = self.target;
        if let Some(mut rec) = self.recorder.take() {
            let at = self.rig.time();
            let text = if reached { format!("{t} reached") } else { format!("{t} not reached") };
            rec.write_event(&Event::new(at, if reached { EventKind::GoalReached } else { EventKind::Info }, text))?;
            rec.write_event(&Event::new(at, EventKind::Recording, "recording stopped: trial run over".to_string()))?;
            rec.close()?;
        }
        // Reached by the policy only: a run the expert took over is the expert's.
        let reached = reached && self.taken_over.is_none();
        let p50 = median(steps);
        // Real time: the step runs on the policy worker, whose CPU clock this thread cannot read.
        let cpu50 = if cpu.is_empty() { f64::NAN } else { median(cpu) };
        let phantom = &self.phantom;
        let dot = phantom.target(t).point;
        let closest_mm = self.track.iter().map(|p| p.dist(dot)).fold(f64::INFINITY, f64::min);
        let ended_near = self.track.last().and_then(|tip| Target::all().min_by(|a, b| tip.dist(phantom.target(*a).point).total_cmp(&tip.dist(phantom.target(*b).point))));
        Ok(RunResult {
            closest_mm,
            ended_near,
            target: t,
            run: self.run,
            seed: self.seed,
            anatomy: self.rig.config().anatomy,
            reached,
            time_s: ticks as f64 / self.rig.config().fps,
            wall_contacts: self.rig.state().contacts,
            mean_centreline_mm: self.centre_sum / self.track.len().max(1) as f64,
            handed_back: self.handed_back,
            step_ms_p50: p50,
            step_cpu_ms_p50: cpu50,
            plans_per_s,
            mean_plan_entry: self.entries.iter().map(|&e| e as f64).sum::<f64>() / self.entries.len().max(1) as f64,
            plan_entry_p95: crate::stats::percentiles(self.entries.iter().map(|&e| e as f64).collect(), [95.0])[0],
            step_ms_p99: crate::stats::percentiles(steps.to_vec(), [99.0])[0],
            track: self.track,
            trace: self.trace,
            wrong_branch: self.wrong_branch,
            bifurcations: self.way.len().saturating_sub(1),
            // The tip in vessel i of the way has passed the i bifurcations before it.
            bifurcations_right: self.deepest_on_way,
        })
    }
}

impl RunResult {
    /// Bifurcations where the policy chose: those it passed rightly, and
    /// the one where it took the wrong branch.
    pub fn bifurcations_tried(&self) -> usize {
        self.bifurcations_right + usize::from(self.wrong_branch.is_some())
    }
}

fn lockstep(model: &Model, o: &TrialOptions, phantom: &Arc<Phantom>, t: Target, (goal, goal_seed): (&Frame, u64), run: usize, seed: u64) -> Result<RunResult> {
    let spacing = lockstep_spacing(model, o)?;
    let core = |policy: &Policy, goal: &Tensor| -> Result<EngineCore> {
        let mut c = EngineCore::new(policy, goal, Some(t), o.device, crate::policy::engine::choose_precision(o.precision, o.device).0)?;
        c.set_spacing(spacing);
        Ok(c)
    };
    let mut pilot: Box<dyn StepPolicy> = match model {
        Model::Dino { policy, .. } if policy.encoder.is_truth() && (o.perception.is_some() || policy.toml.encoder.seen_by().is_some()) => {
            let shape = (policy.encoder.config.tokens(), policy.encoder.config.dim);
            let perception = match (&o.perception, policy.toml.encoder.seen_by()) {
                (Some(p), _) => p.clone(),
                (None, Some(dir)) => std::rc::Rc::new(Perception::load(dir, Device::Cpu)?),
                (None, None) => return Err(LearnError::Input("no perception".into())),
            };
            let goal = seen(goal, o.frames_as_recorded)?.into_owned();
            let tokens = perception.tokens(&goal, &goal, shape.0, shape.1)?;
            let core = core(policy, &as_cached(&tokens, shape))?;
            Box::new(PerceptionStepper { core, shape, perception, goal })
        }
        Model::Dino { .. } | Model::Lstm { .. } if o.perception.is_some() => {
            return Err(LearnError::Input("--perception feeds a head trained on ground-truth tokens (`train --encoder truth`); this checkpoint reads its own encoder's tokens".into()));
        }
        Model::Dino { policy, .. } if policy.encoder.is_truth() => {
            // The goal's truth: the catheter where the scripted expert leaves it, under the goal run's camera.
            let shape = (policy.encoder.config.tokens(), policy.encoder.config.dim);
            let at = crate::sim::goal_state(&o.sim, phantom.clone(), t, goal_seed)?;
            let tokens = TruthView::new(&o.sim, phantom.clone(), goal_seed, t).tokens(&at, shape.0, shape.1).map_err(LearnError::Input)?;
            let core = core(policy, &as_cached(&tokens, shape))?;
            Box::new(TruthStepper { core, shape })
        }
        Model::Dino { policy, .. } => Box::new(DinoStepper(core(policy, &goal_tokens(policy, goal)?)?)),
        Model::Lstm { lstm, toml } => Box::new(LstmStepper { lstm, stats: toml.stats, states: Vec::new() }),
    };
    drive(pilot.as_mut(), o, phantom, t, run, seed, plan_rules(model), cadence(model, o, spacing)?)
}

/// Plans per window frame in lockstep: `[runtime] plan_hz` (or `--plan-hz`), else the window's rate.
fn lockstep_spacing(model: &Model, o: &TrialOptions) -> Result<usize> {
    match model {
        Model::Dino { policy, .. } => match policy.toml.runtime.plan_hz {
            Some(hz) => crate::policy::engine::spacing_for(hz, policy.toml.fps, o.sim.fps).map_err(LearnError::Input),
            None => Ok(1),
        },
        Model::Lstm { .. } => Ok(1),
    }
}

/// How often a frame joins the ring and how often the pilot plans, for a
/// pilot planning `spacing` times per window frame.
fn cadence(model: &Model, o: &TrialOptions, spacing: usize) -> Result<Cadence> {
    match model {
        Model::Dino { policy, .. } => Cadence::of(policy.toml.fps, o.sim.fps, o.replan_every, spacing),
        Model::Lstm { .. } => Cadence::of(o.sim.fps, o.sim.fps, o.replan_every, 1),
    }
}

/// How the trials' loop uses the policy's chunks: its `[runtime]`, as the console's does.
fn plan_rules(model: &Model) -> PlanRules {
    match model {
        Model::Dino { policy, .. } => PlanRules::of(&policy.toml.runtime),
        Model::Lstm { .. } => PlanRules::default(),
    }
}

/// One lockstep run of a pilot to target `t`.
// The run's pilot, target and seeds, and how the loop and the pilot meet.
#[allow(clippy::too_many_arguments)]
fn drive(pilot: &mut dyn StepPolicy, o: &TrialOptions, phantom: &Arc<Phantom>, t: Target, run: usize, seed: u64, rules: PlanRules, cadence: Cadence) -> Result<RunResult> {
    let clock = MockClock::new();
    let mut r = Run::new(o, phantom, t, run, seed, Arc::new(clock.clone()), rules)?;
    let dt = Duration::from_secs_f64(1.0 / o.sim.fps);
    let max_ticks = (o.timeout_s * o.sim.fps).ceil() as u64;
    let mut steps = Vec::new();
    let mut cpu = Vec::new();
    // A ceiling pilot reads each frame's truth, taken as it is rendered (before the tick moves the rig).
    let shape = pilot.truth_shape();
    let mut view = shape.map(|_| TruthView::new(&o.sim, phantom.clone(), seed, t));
    let mut truth_now = |r: &Run| -> Result<Option<Tensor>> {
        match (&mut view, shape) {
            (Some(v), Some(sh)) => Ok(Some(as_cached(&v.tokens(&r.rig.state(), sh.0, sh.1).map_err(LearnError::Input)?, sh))),
            _ => Ok(None),
        }
    };
    // Tick 0 in manual mode with a zero stick: the camera is seen, then the operator engages.
    r.rig.render(&mut r.frame);
    let truth = truth_now(&r)?;
    let c0 = r.tick(clock.now(), None)?;
    match &truth {
        Some(tok) => pilot.push_truth(tok, c0)?,
        None => pilot.push(&*seen(&r.frame, o.frames_as_recorded)?, c0)?,
    }
    let mut next = Proposal::new(1, &pilot.plan()?, Duration::ZERO);
    let mut plans = 1u64;
    r.lp.request(Request::EngageAutonomy { goal: t, confirmed: true }).map_err(|e| LearnError::Input(format!("the control loop refused autonomy: {e}")))?;
    let mut reached = r.rig.reached(t);
    let mut k = 1u64;
    while !reached && k < max_ticks && r.lp.mode() == Mode::Autonomous {
        clock.advance(dt);
        r.rig.render(&mut r.frame);
        let truth = truth_now(&r)?;
        // The simulator waited for the policy: its answer is on time.
        let c = r.tick(clock.now(), Some(next))?;
        reached = r.rig.reached(t);
        let at = k;
        k += 1;
        if reached || !r.pilot_drives() {
            continue;
        }
        let (push, replan) = (at.is_multiple_of(cadence.frame_step), at.is_multiple_of(cadence.replan_every));
        if !push && !replan {
            continue;
        }
        let (s, c0) = (Instant::now(), thread_cpu_ms());
        if push {
            match &truth {
                Some(tok) => pilot.push_truth(tok, c)?,
                None => pilot.push(&*seen(&r.frame, o.frames_as_recorded)?, c)?,
            }
        }
        if replan {
            // Planned from tick `at`'s frame: its first command is for the next tick.
            next = Proposal::new(at + 1, &pilot.plan()?, Duration::ZERO);
        }
        steps.push(s.elapsed().as_secs_f64() * 1e3);
        cpu.push(thread_cpu_ms() - c0);
        plans += u64::from(replan);
    }
    let rate = plans as f64 / (k as f64 / o.sim.fps);
    r.result(reached, k, &mut steps, &mut cpu, rate)
}

/// The worker thread's own copy of the trials' policy, as in the console:
/// loaded again from its folder, with the trials' `[runtime]` (`--ensemble`
/// overrides the file's). The loop, not the engine, applies those rules
/// (`plan_rules`); the copy keeps the worker's policy the trials' own.
fn worker_policy(policy: &Policy) -> Result<Policy> {
    let dir = policy.dir.clone().ok_or_else(|| LearnError::Input("the policy has no checkpoint folder".into()))?;
    let mut own = Policy::load(&dir, Device::Cpu)?;
    own.toml.runtime = policy.toml.runtime.clone();
    Ok(own)
}

fn realtime(model: &Model, o: &TrialOptions, phantom: &Arc<Phantom>, t: Target, goal: &Frame, run: usize, seed: u64) -> Result<RunResult> {
    let Model::Dino { policy, .. } = model else {
        return Err(LearnError::Input("real-time trials run DINO-CVA checkpoints (the LSTM has no worker thread); use --mode lockstep".into()));
    };
    // A head on truth-shaped tokens sees in real time only through the
    // perception it was trained behind (`[encoder] seen_by`).
    if policy.encoder.is_truth() && policy.toml.encoder.seen_by().is_none() {
        return Err(LearnError::Input(crate::policy::encoder::TRUTH_ONLY.into()));
    }
    let seer = Perception::seer_for(policy)?;
    let settings = EngineSettings { device: o.device, precision: o.precision, plan: PlanRate::of(policy.toml.runtime.plan_hz, PlanRate::Budget), loop_fps: o.sim.fps };
    let engine = PolicyEngine::spawn_with(worker_policy(policy)?, seer, goal, Some(t), settings)?;
    let clock = Arc::new(SystemClock::new());
    let mut r = Run::new(o, phantom, t, run, seed, clock.clone(), plan_rules(model))?;
    // Real time: the pilot answers at the rate it reaches; it is fed every
    // frame_step-th frame (its window's, or more often where it plans between them).
    let step = cadence(model, o, engine.spacing)?.frame_step;
    let dt = Duration::from_secs_f64(1.0 / o.sim.fps);
    let max_ticks = (o.timeout_s * o.sim.fps).ceil() as u64;
    let mut steps = Vec::new();
    let mut latest: Option<Proposal> = None;
    r.rig.render(&mut r.frame);
    let c0 = r.tick(clock.now(), None)?;
    engine.submit(1, seen(&r.frame, o.frames_as_recorded)?.into_owned(), c0)?;
    // Wait for the first answer (the window's first frame) before engaging.
    if let Some(p) = engine.recv_timeout(Duration::from_secs(10)) {
        let p = p?;
        latest = Some(Proposal::new(p.tick, &p.plan, p.latency));
    }
    r.lp.request(Request::EngageAutonomy { goal: t, confirmed: true }).map_err(|e| LearnError::Input(format!("the control loop refused autonomy: {e}")))?;
    let mut reached = r.rig.reached(t);
    let mut k = 1u64;
    let start = Instant::now();
    while !reached && k < max_ticks && r.lp.mode() == Mode::Autonomous {
        let due = start + dt * k as u32;
        if let Some(w) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
        if let Some(p) = engine.latest() {
            let p = p?;
            steps.push(p.latency.as_secs_f64() * 1e3);
            // Submitted as tick k for the frame of tick k - 1: its plan starts at tick k.
            latest = Some(Proposal::new(p.tick, &p.plan, p.latency));
        }
        r.rig.render(&mut r.frame);
        let c = r.tick(clock.now(), latest)?;
        reached = r.rig.reached(t);
        k += 1;
        if (k - 1).is_multiple_of(step) {
            engine.submit(k, seen(&r.frame, o.frames_as_recorded)?.into_owned(), c)?;
        }
    }
    let rate = steps.len() as f64 / start.elapsed().as_secs_f64().max(1e-9);
    r.result(reached, k, &mut steps, &mut [], rate)
}

/// The median by the project's one percentile rule (`stats`; 0 when empty).
pub fn median(v: &[f64]) -> f64 {
    crate::stats::median(v)
}

/// Per target: runs, successes, mean time to target of the successful runs,
/// mean wall contacts and centreline distance.
#[derive(Clone, Debug, Serialize)]
pub struct TargetSummary {
    pub target: Target,
    pub runs: usize,
    pub reached: usize,
    pub success: f64,
    pub mean_time_s: Option<f64>,
    pub mean_contacts: f64,
    pub mean_centreline_mm: f64,
    pub handbacks: usize,
    /// Bifurcations passed into the right branch, of those the runs chose at.
    pub bifurcations_right: usize,
    pub bifurcations_tried: usize,
}

pub fn summarise(results: &[RunResult]) -> Vec<TargetSummary> {
    let mut by: BTreeMap<Target, Vec<&RunResult>> = BTreeMap::new();
    for r in results {
        by.entry(r.target).or_default().push(r);
    }
    by.into_iter()
        .map(|(target, rs)| {
            let ok: Vec<&&RunResult> = rs.iter().filter(|r| r.reached).collect();
            let n = rs.len().max(1) as f64;
            TargetSummary {
                target,
                runs: rs.len(),
                reached: ok.len(),
                success: ok.len() as f64 / n,
                mean_time_s: (!ok.is_empty()).then(|| ok.iter().map(|r| r.time_s).sum::<f64>() / ok.len() as f64),
                mean_contacts: rs.iter().map(|r| r.wall_contacts as f64).sum::<f64>() / n,
                mean_centreline_mm: rs.iter().map(|r| r.mean_centreline_mm).sum::<f64>() / n,
                handbacks: rs.iter().filter(|r| r.handed_back.is_some()).count(),
                bifurcations_right: rs.iter().map(|r| r.bifurcations_right).sum(),
                bifurcations_tried: rs.iter().map(|r| r.bifurcations_tried()).sum(),
            }
        })
        .collect()
}

/// The summary as a markdown table with a total row.
pub fn markdown(title: &str, s: &[TargetSummary]) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "**{title}**\n");
    let _ = writeln!(out, "| Target | Runs | Reached | Success | Time to target (s) | Wall contacts | Centreline (mm) | Hand-backs | Bifurcations right |");
    let _ = writeln!(out, "|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    let right = |r: usize, tried: usize| if tried == 0 { "-".to_string() } else { format!("{r} of {tried}") };
    for t in s {
        let time = t.mean_time_s.map(|v| format!("{v:.1}")).unwrap_or_else(|| "-".into());
        let _ = writeln!(out, "| {} | {} | {} | {:.0} % | {time} | {:.2} | {:.2} | {} | {} |", t.target, t.runs, t.reached, t.success * 100.0, t.mean_contacts, t.mean_centreline_mm, t.handbacks, right(t.bifurcations_right, t.bifurcations_tried));
    }
    let runs: usize = s.iter().map(|t| t.runs).sum();
    let reached: usize = s.iter().map(|t| t.reached).sum();
    let (br, bt): (usize, usize) = (s.iter().map(|t| t.bifurcations_right).sum(), s.iter().map(|t| t.bifurcations_tried).sum());
    let share = if bt == 0 { String::new() } else { format!(" ({:.0} %)", 100.0 * br as f64 / bt as f64) };
    let _ = writeln!(out, "| all | {runs} | {reached} | {:.1} % | | | | {} | {}{share} |", 100.0 * reached as f64 / runs.max(1) as f64, s.iter().map(|t| t.handbacks).sum::<usize>(), right(br, bt));
    out
}

/// The policy's plans over all runs: how many it made per second and
/// which entry of their chunks drove a tick, on average.
pub fn plan_line(results: &[RunResult]) -> String {
    let n = results.len().max(1) as f64;
    let rate = results.iter().map(|r| r.plans_per_s).sum::<f64>() / n;
    let entry = results.iter().map(|r| r.mean_plan_entry).sum::<f64>() / n;
    // Over runs: the median run's step and the worst run's tails.
    let p50 = crate::stats::median(&results.iter().map(|r| r.step_ms_p50).collect::<Vec<_>>());
    let worst = |f: fn(&RunResult) -> f64| results.iter().map(f).filter(|v| v.is_finite()).fold(0.0, f64::max);
    let stale = results.iter().filter(|r| r.handed_back.as_deref().is_some_and(|h| h.starts_with("StaleProposal") || h.starts_with("PolicyTooSlow"))).count();
    format!(
        "plans {rate:.1} per second on average; chunk entry driving a tick {entry:.2} on average, p95 at most {:.0} (0: each tick its newest plan's first command); policy step p50 {p50:.1} ms, p99 at most {:.1} ms; {stale} of {} runs handed back for a stale or slow plan",
        worst(|r| r.plan_entry_p95),
        worst(|r| r.step_ms_p99),
        results.len()
    )
}

/// Success per anatomy, a line each, and the spread over anatomies (for
/// trials over a range of them).
pub fn anatomy_lines(results: &[RunResult]) -> String {
    let mut anatomies: Vec<u64> = results.iter().map(|r| r.anatomy).collect();
    anatomies.sort_unstable();
    anatomies.dedup();
    let mut s = String::new();
    let mut rates = Vec::new();
    for a in &anatomies {
        let of: Vec<&RunResult> = results.iter().filter(|r| r.anatomy == *a).collect();
        let ok = of.iter().filter(|r| r.reached).count();
        let missed: Vec<String> = of.iter().filter(|r| !r.reached).map(|r| r.target.to_string()).collect();
        rates.push(ok as f64 / of.len().max(1) as f64 * 100.0);
        let _ = writeln!(s, "anatomy {a:>4}: {ok}/{} reached{}", of.len(), if missed.is_empty() { String::new() } else { format!(" (missed {})", missed.join(", ")) });
    }
    let [lo, mid] = crate::stats::percentiles(rates.clone(), [0.0, 50.0]);
    let all = results.iter().filter(|r| r.reached).count();
    let _ = writeln!(s, "over {} anatomies: {all}/{} reached ({:.1} %); per anatomy median {mid:.0} %, worst {lo:.0} %", anatomies.len(), results.len(), all as f64 / results.len().max(1) as f64 * 100.0);
    s
}

pub fn csv(results: &[RunResult]) -> String {
    // Text fields are quoted: a hand-back's reason holds commas.
    let quote = |t: &str| if t.is_empty() { String::new() } else { format!("\"{}\"", t.replace('"', "\"\"")) };
    let mut s = String::from(
        "target,run,seed,reached,time_s,wall_contacts,mean_centreline_mm,closest_mm,ended_near,wrong_branch,wrong_branch_s,bifurcations,bifurcations_right,handed_back,step_ms_p50,step_cpu_ms_p50,anatomy,plans_per_s,mean_plan_entry,plan_entry_p95,step_ms_p99\n",
    );
    for r in results {
        let near = r.ended_near.map(|t| t.to_string()).unwrap_or_default();
        let (wb, wb_s) = r.wrong_branch.as_ref().map(|(v, t)| (quote(v), format!("{t:.2}"))).unwrap_or_default();
        let hb = quote(r.handed_back.as_deref().unwrap_or(""));
        let cpu = if r.step_cpu_ms_p50.is_finite() { format!("{:.3}", r.step_cpu_ms_p50) } else { String::new() };
        let _ = writeln!(
            s,
            "{},{},{},{},{:.3},{},{:.3},{:.2},{near},{wb},{wb_s},{},{},{hb},{:.3},{cpu},{},{:.2},{:.2},{:.0},{:.3}",
            r.target, r.run, r.seed, r.reached, r.time_s, r.wall_contacts, r.mean_centreline_mm, r.closest_mm, r.bifurcations, r.bifurcations_right, r.step_ms_p50, r.anatomy, r.plans_per_s, r.mean_plan_entry, r.plan_entry_p95, r.step_ms_p99
        );
    }
    s
}

/// A `trials.csv` line's fields, as `csv` writes them (a quoted text may
/// hold commas and doubled quotes).
pub fn csv_fields(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut quoted) = (Vec::new(), String::new(), false);
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '"' if quoted && chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            '"' => quoted = !quoted,
            ',' if !quoted => out.push(std::mem::take(&mut cur)),
            c => cur.push(c),
        }
    }
    out.push(cur);
    out
}

/// How many runs of a `trials.csv` (as `csv` writes it) reached their
/// target, of how many; an error names the line that is not one.
pub fn reached_in_csv(text: &str) -> std::result::Result<(usize, usize), String> {
    let mut lines = text.lines();
    if !lines.next().is_some_and(|h| h.starts_with("target,run,seed,reached,")) {
        return Err("does not start with trials.csv's header (target,run,seed,reached,...)".into());
    }
    let (mut k, mut n) = (0, 0);
    for (i, l) in lines.enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        match csv_fields(l).get(3).map(String::as_str) {
            Some("true") => k += 1,
            Some("false") => {}
            _ => return Err(format!("line {} has no reached field (true or false)", i + 2)),
        }
        n += 1;
    }
    Ok((k, n))
}

/// Every trial's tip path over an ideal picture of the phantom.
pub fn plot(results: &[RunResult], sim: &SimConfig, title: &str, path: &Path) -> Result<()> {
    let cam = CameraConfig { width: 600, height: 600, ..CameraConfig::ideal() };
    let phantom = sim.phantom()?;
    let renderer = crate::sim::render::Renderer::new(&cam, sim.catheter.diameter_mm, &phantom, 0);
    let bg = renderer.background_rgb();
    let tracks: Vec<Track> = results.iter().map(|r| Track { points: r.track.iter().map(|p| renderer.pose.project(*p)).collect(), reached: r.reached }).collect();
    trajectories(&bg, cam.width, cam.height, &tracks, title, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demo_policy_is_in_the_repository_small_and_steps() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/demo");
        let size: u64 = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().metadata().unwrap().len()).sum();
        assert!(size <= 30 * 1024 * 1024, "the demo policy is {size} bytes");
        let model = Model::load(&dir, Device::Cpu).unwrap();
        let Model::Dino { policy, .. } = &model else { panic!("the demo is DINO-CVA") };
        let mut f = Frame::new(224, 224);
        f.rgb.iter_mut().enumerate().for_each(|(i, b)| *b = (i % 251) as u8);
        let mut core = EngineCore::new(policy, &goal_tokens(policy, &f).unwrap(), None, Device::Cpu, Precision::F32).unwrap();
        core.push_frames(&[(&f, TickState::new(JoystickState::ZERO, Default::default()))]).unwrap();
        let s = core.predict().unwrap();
        assert!(s.is_finite(), "{s:?}");
    }

    #[test]
    fn the_trials_loop_and_worker_run_the_trials_ensembling_not_only_the_files() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/demo");
        let mut model = Model::load(&dir, Device::Cpu).unwrap();
        let Model::Dino { policy, .. } = &mut model else { panic!("DINO-CVA") };
        assert_eq!(policy.toml.runtime.ensemble, None, "the file sets none");
        policy.toml.runtime.ensemble = Some(0.3); // what `trial --ensemble 0.3` does
        let own = worker_policy(policy).unwrap();
        assert_eq!(own.toml.runtime.ensemble, Some(0.3));
        assert_eq!(own.head.config.horizon, 15);
        // The loop ensembles the chunks (control::plan); it takes the trials' rules.
        assert_eq!(plan_rules(&model), PlanRules { ensemble: Some(0.3), max_age_ms: None });
    }

    #[test]
    fn the_policy_sees_a_frame_as_the_recordings_hold_it() {
        let cfg = SimConfig::default();
        let raw = goal_view(&cfg, Arc::new(Phantom::default()), Target::new(4).unwrap(), 3).unwrap();
        assert!(matches!(seen(&raw, None).unwrap(), std::borrow::Cow::Borrowed(f) if f == &raw));
        let format = ImageFormat::default();
        let shown = seen(&raw, Some(format)).unwrap().into_owned();
        // What the dataset reader decodes from a recording of this frame.
        let mut bytes = Vec::new();
        crate::record::writer::encode_frame(&raw, format, &mut bytes).unwrap();
        let meta = crate::learn::sim_episode_meta(&cfg, Target::new(4).unwrap(), "t".into(), 3, format);
        let recorded = crate::record::reader::EncodedFrame { time: raw.time, format: "jpeg".into(), data: bytes }.decode(Path::new("t.mcap"), &meta).unwrap();
        assert_eq!(shown, recorded);
        let diff: f64 = raw.rgb.iter().zip(&shown.rgb).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>() / raw.rgb.len() as f64;
        assert!(diff > 0.0 && diff < 8.0, "JPEG q90 changes the render a little: {diff}");
    }

    /// A pilot that only advances, the tip straight: it takes whatever branch is straight ahead.
    struct Straight;
    impl StepPolicy for Straight {
        fn push(&mut self, _: &Frame, _: TickState) -> Result<()> {
            Ok(())
        }
        fn plan(&mut self) -> Result<Vec<JoystickState>> {
            Ok(vec![JoystickState::new(1.0, 0.0, 0.0)])
        }
    }

    /// Counts what the trial asks of it; plans 15 ticks straight ahead.
    #[derive(Default)]
    struct Counting {
        pushes: u64,
        plans: u64,
    }
    impl StepPolicy for Counting {
        fn push(&mut self, _: &Frame, _: TickState) -> Result<()> {
            self.pushes += 1;
            Ok(())
        }
        fn plan(&mut self) -> Result<Vec<JoystickState>> {
            self.plans += 1;
            Ok(vec![JoystickState::new(1.0, 0.0, 0.0); 15])
        }
    }

    #[test]
    fn lockstep_replans_every_r_ticks_and_the_chunk_drives_the_ticks_between() {
        let o = TrialOptions { traces: false, ..one_run(2.0) };
        let ph = Arc::new(Phantom::default());
        let t = Target::new(3).unwrap();
        let mut every = Counting::default();
        let a = drive(&mut every, &o, &ph, t, 0, 1, PlanRules::default(), Cadence::of(30.0, 30.0, 1, 1).unwrap()).unwrap();
        assert_eq!((a.mean_plan_entry, a.plans_per_s.round()), (0.0, 30.0), "every tick its own plan's first command");
        let mut slow = Counting::default();
        let b = drive(&mut slow, &o, &ph, t, 0, 1, PlanRules::default(), Cadence::of(30.0, 30.0, 5, 1).unwrap()).unwrap();
        assert!((b.mean_plan_entry - 2.0).abs() < 0.2, "entries 0..4 of each chunk: {}", b.mean_plan_entry);
        assert_eq!((a.plan_entry_p95, b.plan_entry_p95), (0.0, 4.0), "the oldest entries: the chunk's fifth");
        assert!(plan_line(&[a.clone(), b.clone()]).contains("p95 at most 4"), "{}", plan_line(&[a.clone(), b.clone()]));
        assert!((b.plans_per_s - 6.0).abs() < 0.5, "{}", b.plans_per_s);
        assert_eq!(slow.pushes, every.pushes, "the window still sees every frame");
        assert!(slow.plans * 4 < every.plans, "{} plans against {}", slow.plans, every.plans);
        // A window at 10 fps sees every third frame and plans there.
        let mut third = Counting::default();
        let c = drive(&mut third, &o, &ph, t, 0, 1, PlanRules::default(), Cadence::of(10.0, 30.0, 1, 1).unwrap()).unwrap();
        assert!((c.plans_per_s - 10.0).abs() < 0.6 && third.pushes == third.plans, "{} plans/s, {} pushes, {} plans", c.plans_per_s, third.pushes, third.plans);
        let e = Cadence::of(10.0, 30.0, 4, 1).unwrap_err().to_string();
        assert!(e.contains("multiple of") && e.contains('3'), "{e}");
        assert!(Cadence::of(7.0, 30.0, 1, 1).is_err());
    }

    /// The ceiling: a head on ground-truth tokens runs in lockstep, fed the
    /// truth of each frame; real time (a camera) refuses it by name.
    #[test]
    fn a_ground_truth_policy_drives_in_lockstep_and_real_time_refuses_it() {
        let tmp = tempfile::tempdir().unwrap();
        let src = crate::policy::encoder::EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config: crate::policy::EncoderConfig::TINY, seen_by: None };
        Policy::new("small", crate::policy::HeadConfig::small(), src, Device::Cpu).unwrap().save(tmp.path()).unwrap();
        let model = Model::load(tmp.path(), Device::Cpu).unwrap();
        let Model::Dino { policy, .. } = &model else { panic!("DINO-CVA") };
        assert!(policy.encoder.is_truth());
        let o = TrialOptions { targets: vec![Target::new(3).unwrap()], traces: false, ..one_run(1.0) };
        let runs = run_trials(&model, &o, |_| {}).unwrap();
        assert_eq!(runs.len(), 1);
        assert!(runs[0].time_s > 0.5, "it drove to the timeout: {:?}", runs[0]);
        let e = run_trials(&model, &TrialOptions { mode: TrialMode::Realtime, ..o.clone() }, |_| {}).unwrap_err().to_string();
        assert!(e.contains("ground truth"), "{e}");
        // A trained perception sees in the truth's place: the same head drives on its tokens of each frame.
        let cfg = crate::learn::perception::PerceptionConfig { size: 32, channels: 4, grid: 4, hidden: 16 };
        let p = std::rc::Rc::new(Perception::new(cfg, Device::Cpu).unwrap());
        let seeing = TrialOptions { perception: Some(p.clone()), ..o.clone() };
        let runs = run_trials(&model, &seeing, |_| {}).unwrap();
        assert!(runs[0].time_s > 0.5, "{:?}", runs[0]);
        // A head trained behind that perception (`[encoder] seen_by`) runs in
        // real time too: the engine sees each camera frame through it.
        let seer_dir = tmp.path().join("seer");
        p.save(&seer_dir).unwrap();
        let behind = tmp.path().join("behind");
        let src = crate::policy::encoder::EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config: crate::policy::EncoderConfig::TINY, seen_by: Some(seer_dir) };
        Policy::new("small", crate::policy::HeadConfig::small(), src, Device::Cpu).unwrap().save(&behind).unwrap();
        let seen_model = Model::load(&behind, Device::Cpu).unwrap();
        let runs = run_trials(&seen_model, &TrialOptions { mode: TrialMode::Realtime, ..o.clone() }, |_| {}).unwrap();
        // (It may hand back on a busy machine, too slow for the tick: that is timing, not seeing.)
        assert!(runs[0].plans_per_s > 0.0 && runs[0].handed_back.as_deref().is_none_or(|h| h.starts_with("PolicyTooSlow") || h.starts_with("StaleProposal")), "{:?}", runs[0]);
        // A head that reads its own encoder's tokens has no use for it: refused by name.
        let frames = tempfile::tempdir().unwrap();
        let src = crate::policy::encoder::EncoderSource::Synthetic { seed: 1, config: crate::policy::EncoderConfig::TINY };
        Policy::new("small", crate::policy::HeadConfig::small(), src, Device::Cpu).unwrap().save(frames.path()).unwrap();
        let e = run_trials(&Model::load(frames.path(), Device::Cpu).unwrap(), &seeing, |_| {}).unwrap_err().to_string();
        assert!(e.contains("--perception") && e.contains("--encoder truth"), "{e}");
    }

    /// One lockstep run on the default simulator; tests change what they test.
    fn one_run(timeout_s: f64) -> TrialOptions {
        TrialOptions {
            targets: vec![],
            runs: 1,
            seed: 1,
            mode: TrialMode::Lockstep,
            sim: SimConfig::default(),
            timeout_s,
            traces: true,
            relabel: None,
            frames_as_recorded: None,
            translation_gain: 1.0,
            replan_every: 1,
            device: Device::Cpu,
            precision: Precision::F32,
            perception: None,
        }
    }

    #[test]
    fn a_trace_rides_the_expert_in_shadow_and_names_a_wrong_branch() {
        let o = one_run(20.0);
        let sim = o.sim;
        let ph = Arc::new(Phantom::default());
        // P3 (right internal iliac) is off to the side of the first bifurcation.
        let t = Target::new(3).unwrap();
        let r = drive(&mut Straight, &o, &ph, t, 0, 1, PlanRules::default(), Cadence { frame_step: 1, replan_every: 1 }).unwrap();
        assert!(!r.reached);
        assert_eq!(r.trace.len() as f64, (r.time_s * sim.fps).round(), "one row a tick");
        let (v, at) = r.wrong_branch.clone().expect("went straight past the turn");
        assert_eq!(v, "right common iliac");
        assert!(at > 1.0 && at < 20.0, "{at}");
        // P3's way has one bifurcation, and the pilot chose wrongly there.
        assert_eq!((r.bifurcations, r.bifurcations_right, r.bifurcations_tried()), (1, 0, 1));
        // The expert in shadow steers the knob toward the side branch while the pilot goes straight.
        let sent: Vec<f32> = r.trace.iter().take(8).map(|row| row.sent.translation).collect();
        assert!(r.trace[0].sent == JoystickState::ZERO && r.trace[4..].iter().all(|row| row.sent.translation > 0.9), "manual at rest on tick 0, then the pilot through the gate's ramp: {sent:?}");
        assert!(r.trace.iter().any(|row| row.expert.knob.abs() > 0.3), "the expert never bent the tip");
        let csv_text = trace_csv(&r.trace);
        assert_eq!(csv_text.lines().count(), r.trace.len() + 1);
        let line = csv(&[r]);
        assert!(line.contains(",\"right common iliac\","), "{line}");
    }

    #[test]
    fn a_relabelled_rollout_records_the_expert_as_label_and_its_takeover() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("rollouts");
        let sim = SimConfig::default();
        let o = TrialOptions { seed: 5, traces: false, relabel: Some(Relabel { dir: dir.clone(), pilot: "straight".into(), takeover_after_s: 0.0 }), ..one_run(60.0) };
        let ph = Arc::new(Phantom::default());
        let t = Target::new(3).unwrap();
        let r = drive(&mut Straight, &o, &ph, t, 0, 1, PlanRules::default(), Cadence { frame_step: 1, replan_every: 1 }).unwrap();
        // The pilot went straight into the right common iliac; the expert took over there and drove to P3.
        let (v, at) = r.wrong_branch.clone().unwrap();
        assert_eq!(v, "right common iliac");
        assert!(!r.reached, "the expert's arrival is not the pilot's");
        assert!(r.handed_back.as_deref().unwrap_or("").contains("took over"), "{:?}", r.handed_back);
        assert!(r.closest_mm <= sim.reach_radius_mm, "the expert did not reach P3 after taking over: {r:?}");
        // One recording, marked as relabelled, its ticks the sent command beside the expert's stick.
        let ds = crate::record::Dataset::open(&dir).unwrap();
        assert_eq!(ds.episodes.len(), 1);
        let e = &ds.episodes[0];
        assert_eq!((e.meta.labels, e.meta.scenario, e.meta.episode_id.as_str()), (Labels::Stick, t, "P3-relabel-s5-r000"));
        let (_, items, _) = crate::record::reader::read_all(&e.path).unwrap();
        let ticks: Vec<TickRecord> = items.iter().filter_map(|i| if let crate::record::Item::Tick(t) = i { Some(*t) } else { None }).collect();
        let frames = items.iter().filter(|i| matches!(i, crate::record::Item::Frame(_))).count();
        assert_eq!((ticks.len(), frames), ((r.time_s * sim.fps).round() as usize, ticks.len()), "a frame and a tick every tick");
        let cut = (at * sim.fps).round() as usize;
        let before = &ticks[5..cut - 1];
        assert!(before.iter().all(|k| k.commanded.translation > 0.9 && !k.intervention && k.source == CommandSource::Policy), "the pilot drove before the wrong branch");
        assert!(before.iter().any(|k| (k.joystick.knob - k.commanded.knob).abs() > 0.3), "the label is the expert's stick, not the command");
        let after = &ticks[cut + 1..];
        assert!(after.iter().all(|k| k.intervention && k.source == CommandSource::Expert), "the expert drove after");
        assert!(after.iter().any(|k| k.commanded.translation < -0.5), "the expert backed out");
        // The cache keeps the labels; a window's target is the label, its state input what was sent.
        let src = crate::policy::encoder::EncoderSource::Synthetic { seed: 1, config: crate::policy::EncoderConfig::TINY };
        let cache = super::super::cache::FeatureCache::open_or_build(&ds, &tmp.path().join("cache"), &src, &mut super::super::cache::Quiet).unwrap();
        let c = &cache.index.episodes[0];
        let labels = c.labels.as_ref().expect("labels cached");
        assert_eq!(labels.len(), c.states.len());
        assert!((0..c.ticks()).all(|k| labels[k] == ticks[k].joystick.to_array() && c.states[k] == ticks[k].commanded.to_array() && c.target(k) == Some(labels[k])));
        // A relabelled rollout gives no goal image: it may end anywhere.
        assert!(super::super::train::goal_frames(&cache).is_empty());
        // The cache keeps where the expert took over: the first intervening tick.
        let first = ticks.iter().position(|k| k.intervention).unwrap();
        assert_eq!(c.takeovers.as_deref(), Some(&[first as u32][..]));
        // --takeover-weight: the windows whose target lies in the lead before it weigh more.
        use super::super::train::{BIFURCATION_FROM_MM, BIFURCATION_TO_MM, WindowRef, WindowWeights, bifurcation_spans, covers, takeover_spans};
        let n = 8;
        let ws: Vec<WindowRef> = (0..c.ticks() - n).map(|start| WindowRef::at(0, start, 0)).collect();
        let tw = WindowWeights::new(vec![(4.0, takeover_spans(&cache, &[0], 30).unwrap())], &ws, n);
        for w in &ws {
            let target = w.start + n;
            let want = if target + 30 >= first && target < first { 4.0 } else { 1.0 };
            assert_eq!(tw.of(w), want, "window at {}", w.start);
        }
        assert_eq!(tw.weighted, vec![30.min(first - n)]);
        assert!(tw.mean > 1.0);
        // Demonstrations alone have no takeover to weigh: one clear error.
        let e = takeover_spans(&cache, &[], 30).err().unwrap().to_string();
        assert!(e.contains("--takeover-weight") && e.contains("takeovers"), "{e}");
        // --bifurcation-weight: the ticks where the depth lies 40 to 16 mm
        // before a bifurcation of the target's route in its anatomy,
        // and no others; a window in both sets takes the larger weight.
        let spans = bifurcation_spans(&cache, &[0]).unwrap();
        let junctions: Vec<f64> = crate::sim::Phantom::default().bifurcations_to(c.scenario).iter().map(|b| b.depth_mm).collect();
        let depths = c.positions.as_ref().expect("positions cached");
        let covered = |t: usize| covers(&spans, 0, t);
        let mut inside = 0;
        for (t, at) in depths.iter().enumerate() {
            let near = junctions.iter().any(|&j| (at[0] as f64) > j - BIFURCATION_FROM_MM && (at[0] as f64) < j - BIFURCATION_TO_MM);
            assert_eq!(covered(t), near, "tick {t} at {} mm (bifurcations at {junctions:?})", at[0]);
            inside += usize::from(near);
        }
        assert!(inside > 0, "the run came near a bifurcation");
        let both = WindowWeights::new(vec![(4.0, takeover_spans(&cache, &[0], 30).unwrap()), (2.0, spans.clone())], &ws, n);
        for w in &ws {
            let want = [(tw.of(w) == 4.0, 4.0), (covered(w.start + n), 2.0)].iter().filter(|x| x.0).map(|x| x.1).fold(1.0, f32::max);
            assert_eq!(both.of(w), want, "window at {}", w.start);
        }
    }

    #[test]
    fn a_delayed_takeover_lets_the_pilot_drive_on_labelled_with_the_way_back() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("rollouts");
        let sim = SimConfig::default();
        let after = 1.5;
        let o = TrialOptions { seed: 5, traces: false, relabel: Some(Relabel { dir: dir.clone(), pilot: "straight".into(), takeover_after_s: after }), ..one_run(60.0) };
        let ph = Arc::new(Phantom::default());
        let r = drive(&mut Straight, &o, &ph, Target::new(3).unwrap(), 0, 1, PlanRules::default(), Cadence { frame_step: 1, replan_every: 1 }).unwrap();
        let (v, at) = r.wrong_branch.clone().unwrap();
        assert_eq!(v, "right common iliac");
        assert!(r.handed_back.as_deref().unwrap_or("").contains("took over 1.5 s after entering"), "{:?}", r.handed_back);
        assert!(r.closest_mm <= sim.reach_radius_mm, "the expert did not reach P3 after taking over: {r:?}");
        let ds = crate::record::Dataset::open(&dir).unwrap();
        let (_, items, _) = crate::record::reader::read_all(&ds.episodes[0].path).unwrap();
        let ticks: Vec<TickRecord> = items.iter().filter_map(|i| if let crate::record::Item::Tick(t) = i { Some(*t) } else { None }).collect();
        let entry = (at * sim.fps).round() as usize;
        let first = ticks.iter().position(|k| k.intervention).unwrap();
        assert!(first.abs_diff(((at + after) * sim.fps).round() as usize) <= 1, "took over at tick {first}, entered at {entry}");
        let between = &ticks[entry + 1..first];
        assert!(between.iter().all(|k| !k.intervention && k.source == CommandSource::Policy && k.commanded.translation > 0.9), "the pilot drove on in the wrong branch");
        assert!(between.iter().any(|k| k.joystick.translation < 0.3), "the expert's stick, the label, pulls back meanwhile (from where the pilot's stick is, toward backing out)");
    }

    #[test]
    fn the_translation_gain_scales_the_pilots_proposals() {
        let o = TrialOptions { translation_gain: 0.5, ..one_run(3.0) };
        let r = drive(&mut Straight, &o, &Arc::new(Phantom::default()), Target::new(3).unwrap(), 0, 1, PlanRules::default(), Cadence { frame_step: 1, replan_every: 1 }).unwrap();
        let sent: Vec<f32> = r.trace.iter().map(|row| row.sent.translation).collect();
        assert!(sent[10..].iter().all(|&t| (t - 0.5).abs() < 1e-6), "{sent:?}");
        // Above 1 it is clamped to full stick, as the gate would.
        let o = TrialOptions { translation_gain: 1.5, ..o };
        let r = drive(&mut Straight, &o, &Arc::new(Phantom::default()), Target::new(3).unwrap(), 0, 1, PlanRules::default(), Cadence { frame_step: 1, replan_every: 1 }).unwrap();
        assert!(r.handed_back.is_none() && r.trace[10..].iter().all(|row| row.sent.translation == 1.0));
    }

    #[test]
    fn summary_counts_successes_per_target() {
        let r = |t: u8, reached: bool, time_s: f64| RunResult {
            target: Target::new(t).unwrap(),
            run: 0,
            seed: 0,
            anatomy: 0,
            reached,
            time_s,
            wall_contacts: 2,
            mean_centreline_mm: 1.0,
            closest_mm: 1.0,
            ended_near: None,
            wrong_branch: (!reached).then(|| ("left renal".to_string(), 9.0)),
            bifurcations: 3,
            bifurcations_right: if reached { 3 } else { 1 },
            handed_back: None,
            step_ms_p50: 1.0,
            step_cpu_ms_p50: 1.0,
            plans_per_s: 30.0,
            mean_plan_entry: 0.0,
            plan_entry_p95: 0.0,
            step_ms_p99: 1.0,
            track: vec![],
            trace: vec![],
        };
        let s = summarise(&[r(1, true, 10.0), r(1, false, 30.0), r(1, true, 12.0), r(2, false, 30.0)]);
        assert_eq!(s.len(), 2);
        assert_eq!((s[0].runs, s[0].reached), (3, 2));
        assert!((s[0].success - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(s[0].mean_time_s, Some(11.0));
        assert_eq!(s[1].mean_time_s, None);
        let md = markdown("t", &s);
        assert!(md.contains("| P1 | 3 | 2 | 67 % | 11.0 |") && md.contains("| all | 4 | 2 | 50.0 % |"), "{md}");
        // Bifurcations: a miss chose rightly at 1 and wrongly at the next.
        assert!(md.contains("| 7 of 8 |") && md.contains("| 1 of 2 |") && md.contains("| 8 of 10 (80 %) |"), "{md}");
    }

    #[test]
    fn a_trials_csv_counts_its_reached_runs_and_names_a_bad_line() {
        let head = csv(&[]);
        assert_eq!(reached_in_csv(&head), Ok((0, 0)));
        let two = format!("{head}P1,0,5,true,3.0,0,1.0,0.5,P1,,,2,2,,5.0,4.0,3\nP2,0,6,false,30.0,1,2.0,9.0,P3,\"left, renal\",4.0,2,1,\"stale, 3 ticks\",5.0,,3\n");
        assert_eq!(reached_in_csv(&two), Ok((1, 2)));
        assert!(reached_in_csv(&format!("{head}P1,0,5\n")).unwrap_err().contains("line 2"));
        assert!(reached_in_csv("a,b\n").is_err());
    }
}
