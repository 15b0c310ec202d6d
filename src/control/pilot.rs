//! The pilot behind the loop: the policy engine (its own worker thread), or
//! a scripted one for tests and fault runs (NaN, out of range, a stall).
//! The loop only submits frames with the state it actually sent and takes
//! the newest answer; it never waits, except in lockstep.

use std::path::Path;
use std::sync::mpsc::{self, Receiver, Sender};
use std::time::{Duration, Instant};

use super::plan::PlanRules;
use crate::policy::checkpoint::TickState;
use crate::policy::{Answer, EngineSettings, PlanRate, Policy, PolicyEngine, Precision};
use crate::rig::{AxisPositions, Frame, JoystickState, Target};

/// Anything that proposes commands from frames.
pub trait Pilot: Send {
    /// Feeds one tick (never blocks): the frame, the state sent and the axis
    /// positions from telemetry when the tick began (none without telemetry).
    fn submit(&mut self, tick: u64, frame: &Frame, sent: JoystickState, positions: Option<AxisPositions>) -> Result<(), String>;
    /// The newest answer since the last call.
    fn latest(&mut self) -> Option<Result<Answer, String>>;
    /// Waits for the next answer (lockstep).
    fn wait(&mut self, timeout: Duration) -> Option<Result<Answer, String>>;
    /// A new goal image, and the target it shows (a policy may read its name).
    fn set_goal(&mut self, target: Target, goal: &Frame) -> Result<(), String>;
    fn describe(&self) -> String;
    /// Consecutive frames the pilot's answers depend on (its window).
    fn window(&self) -> usize {
        1
    }
    /// How the loop uses its chunks (the policy's `[runtime]`).
    fn plan_rules(&self) -> PlanRules {
        PlanRules::default()
    }
    /// The frame rate its window runs at (None: every frame the loop has).
    fn window_fps(&self) -> Option<f64> {
        None
    }
    /// Plans per window frame: it is fed `spacing` frames per window frame
    /// and plans on each, its window anchored at the newest.
    fn spacing(&self) -> usize {
        1
    }
    /// How often it plans and why (the engine's budget), for the events.
    fn plan_note(&self) -> Option<String> {
        None
    }
}

/// The DINO-CVA engine as a pilot.
pub struct EnginePilot {
    pub engine: PolicyEngine,
    pub name: String,
    pub rules: PlanRules,
}

fn answer(r: crate::policy::error::Result<Answer>) -> Result<Answer, String> {
    r.map_err(|e| e.to_string())
}

impl Pilot for EnginePilot {
    fn submit(&mut self, tick: u64, frame: &Frame, sent: JoystickState, positions: Option<AxisPositions>) -> Result<(), String> {
        self.engine.submit(tick, frame.clone(), TickState { command: sent, positions }).map_err(|e| e.to_string())
    }
    fn latest(&mut self) -> Option<Result<Answer, String>> {
        self.engine.latest().map(answer)
    }
    fn wait(&mut self, timeout: Duration) -> Option<Result<Answer, String>> {
        self.engine.recv_timeout(timeout).map(answer)
    }
    fn set_goal(&mut self, target: Target, goal: &Frame) -> Result<(), String> {
        self.engine.set_goal(goal.clone(), Some(target)).map_err(|e| e.to_string())
    }
    fn describe(&self) -> String {
        self.name.clone()
    }
    fn window(&self) -> usize {
        self.engine.window
    }
    fn plan_rules(&self) -> PlanRules {
        self.rules
    }
    fn window_fps(&self) -> Option<f64> {
        Some(self.engine.fps)
    }
    fn spacing(&self) -> usize {
        self.engine.spacing
    }
    fn plan_note(&self) -> Option<String> {
        let e = &self.engine;
        let hz = e.fps * e.spacing as f64;
        let why = match e.step_ms {
            Some(ms) => format!("its step {ms:.0} ms at load, {}; [runtime] plan_hz fixes it", e.precision.name()),
            None => "[runtime] plan_hz".to_string(),
        };
        Some(format!("plans {hz:.1} a second ({why})"))
    }
}

/// Loads a checkpoint and starts its engine with `goal` as the goal image
/// (of `target`, where one is chosen), for a loop at `loop_fps`: it plans
/// at `[runtime] plan_hz`, or as often as its step measured here allows.
pub fn load_engine(dir: &Path, target: Option<Target>, goal: &Frame, loop_fps: f64) -> Result<EnginePilot, String> {
    let device = tch::Device::Cpu;
    let policy = Policy::load(dir, device).map_err(|e| e.to_string())?;
    let rules = PlanRules::of(&policy.toml.runtime);
    let precision = policy.toml.runtime.precision.unwrap_or(Precision::F32);
    let plan = PlanRate::of(policy.toml.runtime.plan_hz, PlanRate::Budget);
    // A head trained behind a perception (`[encoder] seen_by`) sees through it.
    let seer = crate::learn::perception::Perception::seer_for(&policy).map_err(|e| e.to_string())?;
    let settings = EngineSettings { device, precision, plan, loop_fps };
    let engine = PolicyEngine::spawn_with(policy, seer, goal, target, settings).map_err(|e| e.to_string())?;
    Ok(EnginePilot { engine, name: dir.display().to_string(), rules })
}

/// A pilot whose answer for each tick is `script(tick)`, given after `delay(tick)`
/// on its own thread, as the engine would.
pub struct ScriptedPilot {
    tx: Sender<(u64, Instant)>,
    rx: Receiver<Answer>,
    name: String,
    fps: Option<f64>,
    window: usize,
    spacing: usize,
}

impl ScriptedPilot {
    pub fn new(name: &str, script: impl Fn(u64) -> JoystickState + Send + 'static, delay: impl Fn(u64) -> Duration + Send + 'static) -> Self {
        Self::planning(name, move |t| vec![script(t)], delay)
    }

    /// A pilot that plans a chunk for the ticks after each frame (`plan(tick)`).
    pub fn planning(name: &str, plan: impl Fn(u64) -> Vec<JoystickState> + Send + 'static, delay: impl Fn(u64) -> Duration + Send + 'static) -> Self {
        let (tx, in_rx) = mpsc::channel::<(u64, Instant)>();
        let (out_tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            while let Ok(mut job) = in_rx.recv() {
                // Like the engine: a pilot that fell behind answers the newest tick.
                while let Ok(j) = in_rx.try_recv() {
                    job = j;
                }
                let (tick, at) = job;
                std::thread::sleep(delay(tick));
                let a = Answer { tick, plan: plan(tick), latency: at.elapsed(), frames_encoded: 1 };
                if out_tx.send(a).is_err() {
                    return;
                }
            }
        });
        Self { tx, rx, name: name.into(), fps: None, window: 1, spacing: 1 }
    }

    /// The same pilot fed `k` frames per window frame (an engine planning between them).
    pub fn with_spacing(self, k: usize) -> Self {
        Self { spacing: k.max(1), ..self }
    }

    /// The same pilot, its window at `fps` (a policy.toml's `fps`).
    pub fn with_window_fps(self, fps: f64) -> Self {
        Self { fps: Some(fps), ..self }
    }

    /// The same pilot with a window of `frames` frames (a policy.toml's `window`).
    pub fn with_window(self, frames: usize) -> Self {
        Self { window: frames.max(1), ..self }
    }

    /// A pilot that always proposes `s` at once.
    pub fn constant(s: JoystickState) -> Self {
        Self::new("constant", move |_| s, |_| Duration::ZERO)
    }
}

impl Pilot for ScriptedPilot {
    fn submit(&mut self, tick: u64, _frame: &Frame, _sent: JoystickState, _positions: Option<AxisPositions>) -> Result<(), String> {
        self.tx.send((tick, Instant::now())).map_err(|_| "the scripted pilot is gone".to_string())
    }
    fn latest(&mut self) -> Option<Result<Answer, String>> {
        self.rx.try_iter().last().map(Ok)
    }
    fn wait(&mut self, timeout: Duration) -> Option<Result<Answer, String>> {
        self.rx.recv_timeout(timeout).ok().map(Ok)
    }
    fn set_goal(&mut self, _target: Target, _goal: &Frame) -> Result<(), String> {
        Ok(())
    }
    fn describe(&self) -> String {
        format!("scripted pilot ({})", self.name)
    }
    fn window_fps(&self) -> Option<f64> {
        self.fps
    }
    fn window(&self) -> usize {
        self.window
    }
    fn spacing(&self) -> usize {
        self.spacing
    }
}
