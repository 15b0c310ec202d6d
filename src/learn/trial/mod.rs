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

mod pilots;
mod run;
mod tables;
#[cfg(test)]
mod tests;

use pilots::*;
pub use run::*;
pub use tables::*;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum TrialMode {
    Lockstep,
    Realtime,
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

/// The median by the project's one percentile rule (`stats`; 0 when empty).
pub fn median(v: &[f64]) -> f64 {
    crate::stats::median(v)
}
