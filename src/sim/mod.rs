//! The simulated rig (DESIGN.md section 6): phantom, catheter, camera and a
//! scripted expert. Seeded and deterministic: the same seed gives the same
//! frames and states, bit for bit.

pub mod anatomy;
pub mod catheter;
pub mod expert;
pub mod geom;
pub mod phantom;
pub mod render;
pub mod sheet;
pub mod truth;

use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::rig::{AxisLimits, AxisSpeeds, Frame, JoystickState, Target, Timestamp};
pub use catheter::{Catheter, CatheterState};
pub use expert::Expert;
pub use phantom::Phantom;
pub use render::Renderer;

/// The simulated rig behind the emulated firmware: each simulator tick
/// takes the motors' velocities as its joystick state, so console -> serial
/// -> firmware -> simulated catheter and camera is the whole real path.
pub struct SimDrive {
    pub rig: SimRig,
    next_at: std::time::Duration,
    /// When a control loop last moved the rig one tick (none when the
    /// emulator moves it): a camera on another thread renders just after
    /// the loop's tick, not at a moment of its own.
    pub moved_at: Option<std::time::Instant>,
    /// The catheter was put back at the entry: motors that count their own
    /// steps (the emulator's) are to count from there again.
    placed: bool,
}

impl SimDrive {
    pub fn new(rig: SimRig) -> Self {
        Self { rig, next_at: std::time::Duration::ZERO, moved_at: None, placed: false }
    }

    /// A new episode: this catheter, at its entry, in place of the old one.
    pub fn place(&mut self, rig: SimRig) {
        self.rig = rig;
        self.placed = true;
    }
}

impl crate::rig::emulator::Mechanism for SimDrive {
    fn take_placed(&mut self) -> bool {
        std::mem::take(&mut self.placed)
    }

    fn advance(&mut self, velocity: JoystickState, now: std::time::Duration) {
        let dt = std::time::Duration::from_secs_f64(self.rig.config().dt());
        while self.next_at <= now {
            self.rig.apply(velocity);
            self.next_at += dt;
        }
    }
}

#[derive(Debug, Error)]
pub enum SimError {
    #[error("simulator setting {field} = {value} is out of range: {fix}")]
    BadConfig { field: &'static str, value: String, fix: &'static str },
    #[error("simulator setting {field} = {value} is out of range: give {range}")]
    BadRange { field: &'static str, value: String, range: String },
    #[error("cannot read simulator config {path}: {source}")]
    ReadConfig { path: String, source: std::io::Error },
    #[error("simulator config {path} is not valid: {message}")]
    ParseConfig { path: String, message: String },
    #[error(transparent)]
    Anatomy(#[from] anatomy::AnatomyError),
}

impl SimError {
    /// A setting or file the user gave (all of them, today): exit code 2.
    pub fn is_bad_input(&self) -> bool {
        matches!(self, SimError::BadConfig { .. } | SimError::BadRange { .. } | SimError::ReadConfig { .. } | SimError::ParseConfig { .. } | SimError::Anatomy(_))
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CatheterConfig {
    /// Outer diameter, mm (the paper's Blazer XP: 2.5 mm).
    pub diameter_mm: f64,
    /// Length of the steerable distal section, mm.
    pub bend_length_mm: f64,
    /// Tip bend at the knob's stop, degrees.
    pub max_bend_deg: f64,
    /// Advance speed factor while the tip presses on a wall.
    pub contact_slowdown: f64,
}

impl Default for CatheterConfig {
    fn default() -> Self {
        Self { diameter_mm: 2.5, bend_length_mm: 10.0, max_bend_deg: 90.0, contact_slowdown: 0.35 }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    /// Sensor noise, grey levels (about one standard deviation).
    pub noise: f64,
    /// Strength of the lighting gradient and vignetting (0 = flat light).
    pub lighting: f64,
    /// Per-episode camera pose jitter: shift (mm), roll (deg), scale (fraction).
    /// None by default: the lab's camera is bolted above the bench. Jitter and
    /// colour jitter, or a random light, move the whole image and with it
    /// every token of the synthetic encoder by more than the catheter does.
    pub jitter_mm: f64,
    pub jitter_deg: f64,
    pub jitter_scale: f64,
    /// Per-episode colour jitter (fraction of each colour).
    pub colour_jitter: f64,
    /// The lighting gradient comes from a random side in each episode
    /// (false: always from the upper left, as a lamp fixed over the bench).
    pub random_light: bool,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self { width: 224, height: 224, noise: 3.0, lighting: 0.25, jitter_mm: 0.0, jitter_deg: 0.0, jitter_scale: 0.0, colour_jitter: 0.0, random_light: false }
    }
}

impl CameraConfig {
    /// A camera with no noise, jitter or lighting: exact pixels for tests.
    pub fn ideal() -> Self {
        Self { noise: 0.0, lighting: 0.0, jitter_mm: 0.0, jitter_deg: 0.0, jitter_scale: 0.0, colour_jitter: 0.0, ..Self::default() }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Tick rate, Hz (the recording rate).
    pub fps: f64,
    pub speeds: AxisSpeeds,
    pub limits: AxisLimits,
    pub catheter: CatheterConfig,
    pub camera: CameraConfig,
    /// A target is reached when the tip is this close to its dot, mm.
    pub reach_radius_mm: f64,
    /// An expert episode gives up after this long, s.
    pub episode_timeout_s: f64,
    /// The phantom: 0 is the default one, others are drawn by the seeded
    /// anatomy generator (`anatomy::anatomy`). Left out of the written
    /// config when 0, so recordings of the default phantom are unchanged.
    #[serde(skip_serializing_if = "is_zero")]
    pub anatomy: u64,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

impl Default for SimConfig {
    fn default() -> Self {
        Self { fps: 30.0, speeds: AxisSpeeds::default(), limits: AxisLimits::default(), catheter: CatheterConfig::default(), camera: CameraConfig::default(), reach_radius_mm: 5.0, episode_timeout_s: 60.0, anatomy: 0 }
    }
}

impl SimConfig {
    /// The simulated rig in words ("sim", or "sim, anatomy N"): the status
    /// line's rig and, in the console, the name of its goal library.
    pub fn rig_label(&self) -> String {
        match self.anatomy {
            0 => "sim".into(),
            n => format!("sim, anatomy {n}"),
        }
    }

    /// How the names of this anatomy's episodes begin: "a0007-" for anatomy
    /// 7, nothing for the default phantom (so its names stay as they were).
    pub fn episode_prefix(&self) -> String {
        match self.anatomy {
            0 => String::new(),
            n => format!("a{n:04}-"),
        }
    }
    /// This config's phantom (anatomy 0 is the default; others are drawn
    /// once per process and kept, since drawing checks them with the expert).
    pub fn phantom(&self) -> Result<Arc<Phantom>, SimError> {
        static MADE: std::sync::Mutex<Vec<(u64, Arc<Phantom>)>> = std::sync::Mutex::new(Vec::new());
        if self.anatomy == 0 {
            return Ok(Arc::new(Phantom::default()));
        }
        if let Some((_, p)) = MADE.lock().unwrap_or_else(|e| e.into_inner()).iter().find(|(n, _)| *n == self.anatomy) {
            return Ok(p.clone());
        }
        let p = Arc::new(anatomy::anatomy(self.anatomy)?.0);
        MADE.lock().unwrap_or_else(|e| e.into_inner()).push((self.anatomy, p.clone()));
        Ok(p)
    }

    /// Reads a TOML file of simulator settings (any left out keep their defaults).
    pub fn load(path: &Path) -> Result<Self, SimError> {
        let text = crate::files::read_to_string(path).map_err(|source| SimError::ReadConfig { path: path.display().to_string(), source })?;
        let cfg: SimConfig = toml::from_str(&text).map_err(|e| SimError::ParseConfig { path: path.display().to_string(), message: e.to_string() })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), SimError> {
        fn check(ok: bool, field: &'static str, value: impl ToString, fix: &'static str) -> Result<(), SimError> {
            if ok { Ok(()) } else { Err(SimError::BadConfig { field, value: value.to_string(), fix }) }
        }
        let c = &self.camera;
        let k = &self.catheter;
        // Every numeric key's range is in `crate::ranges::CONFIG`.
        for (key, v) in [
            ("fps", self.fps),
            ("camera.width", f64::from(c.width)),
            ("camera.height", f64::from(c.height)),
            ("camera.noise", c.noise),
            ("camera.lighting", c.lighting),
            ("camera.jitter_mm", c.jitter_mm),
            ("camera.jitter_deg", c.jitter_deg),
            ("camera.jitter_scale", c.jitter_scale),
            ("camera.colour_jitter", c.colour_jitter),
            ("speeds.translation_mm_s", self.speeds.translation_mm_s),
            ("speeds.rotation_deg_s", self.speeds.rotation_deg_s),
            ("speeds.knob_deg_s", self.speeds.knob_deg_s),
            ("catheter.diameter_mm", k.diameter_mm),
            ("catheter.bend_length_mm", k.bend_length_mm),
            ("catheter.max_bend_deg", k.max_bend_deg),
            ("catheter.contact_slowdown", k.contact_slowdown),
            ("reach_radius_mm", self.reach_radius_mm),
            ("episode_timeout_s", self.episode_timeout_s),
        ] {
            let r = crate::ranges::config(key);
            if !r.holds(v) {
                return Err(SimError::BadRange { field: key, value: v.to_string(), range: r.words() });
            }
        }
        let l = &self.limits;
        check(l.translation_mm.min == 0.0 && l.translation_mm.max > 0.0 && l.translation_mm.max.is_finite(), "limits.translation_mm", format!("{:?}", l.translation_mm), "travel starts at 0 mm (tip at the entry)")?;
        check(l.knob_deg.min < 0.0 && l.knob_deg.max > 0.0 && l.knob_deg.min.is_finite() && l.knob_deg.max.is_finite(), "limits.knob_deg", format!("{:?}", l.knob_deg), "the knob's stops lie either side of 0 (straight)")?;
        check(l.rotation_deg.min < 0.0 && l.rotation_deg.max > 0.0 && l.rotation_deg.min.is_finite() && l.rotation_deg.max.is_finite(), "limits.rotation_deg", format!("{:?}", l.rotation_deg), "rotation limits lie either side of 0")?;
        Ok(())
    }

    pub fn dt(&self) -> f64 {
        1.0 / self.fps
    }
}

/// Mixes a seed with a stream name, so each random part of an episode (camera,
/// expert, noise) has its own stream and adding one never shifts another.
pub fn sub_seed(seed: u64, stream: &str) -> u64 {
    let mut h = seed ^ 0x9e37_79b9_7f4a_7c15;
    for b in stream.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        h ^= h >> 29;
    }
    h
}

/// The simulated rig: the catheter in the phantom under a camera.
pub struct SimRig {
    cfg: SimConfig,
    phantom: Arc<Phantom>,
    catheter: Catheter,
    /// The rig's own camera (`SimRig::view` makes another for another thread).
    camera: SimView,
    tick: u64,
    wall_start_ns: u64,
    seed: u64,
}

/// The rig's camera on another thread: its own renderer (the same pose,
/// lighting and palette), fed a copy of the catheter, so that a render
/// (milliseconds) never holds the rig the loop moves.
pub struct SimView {
    cfg: SimConfig,
    phantom: Arc<Phantom>,
    renderer: Renderer,
    body: Vec<geom::Vec2>,
    /// The rig it was made for (a reset makes a new rig, with a new seed).
    pub seed: u64,
}

impl SimView {
    fn new(cfg: SimConfig, phantom: Arc<Phantom>, seed: u64) -> Self {
        let renderer = Renderer::new(&cfg.camera, cfg.catheter.diameter_mm, &phantom, sub_seed(seed, "camera"));
        Self { cfg, phantom, renderer, body: Vec::new(), seed }
    }

    /// Draws `catheter` as the camera sees it, stamped `time`.
    pub fn render(&mut self, catheter: &Catheter, time: Timestamp, frame: &mut Frame) {
        catheter.body(&self.cfg, &self.phantom, 2.0, &mut self.body);
        self.renderer.render(&self.body, frame);
        frame.time = time;
    }
}

impl SimRig {
    pub fn new(cfg: SimConfig, phantom: Arc<Phantom>, seed: u64) -> Result<Self, SimError> {
        cfg.validate()?;
        let camera = SimView::new(cfg, phantom.clone(), seed);
        Ok(Self { cfg, phantom, catheter: Catheter::new(), camera, tick: 0, wall_start_ns: 0, seed })
    }

    /// A renderer of this rig's camera for another thread (`SimView`).
    pub fn view(&self) -> SimView {
        SimView::new(self.cfg, self.phantom.clone(), self.seed)
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Stamps ticks with wall-clock time from `wall_start_ns` on (default 0,
    /// so that files made from the same seed are identical).
    pub fn set_wall_start(&mut self, wall_start_ns: u64) {
        self.wall_start_ns = wall_start_ns;
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }
    pub fn phantom(&self) -> &Arc<Phantom> {
        &self.phantom
    }
    pub fn renderer(&self) -> &Renderer {
        &self.camera.renderer
    }
    pub fn tick_index(&self) -> u64 {
        self.tick
    }
    pub fn time(&self) -> Timestamp {
        let ns = (self.tick as f64 * 1e9 / self.cfg.fps).round() as u64;
        Timestamp::simulated(ns, self.wall_start_ns)
    }
    pub fn state(&self) -> CatheterState {
        self.catheter.state(&self.cfg, &self.phantom)
    }
    pub fn catheter(&self) -> &Catheter {
        &self.catheter
    }

    /// The camera's frame of the rig as it is now.
    pub fn render(&mut self, frame: &mut Frame) {
        let time = self.time();
        self.camera.render(&self.catheter, time, frame);
    }

    /// Applies a joystick state for one tick.
    pub fn apply(&mut self, command: JoystickState) {
        self.catheter.step(&self.cfg, &self.phantom, command, self.cfg.dt());
        self.tick += 1;
    }

    /// Where the tip and `target`'s dot appear in the picture, as fractions
    /// of its width and height (the console marks them on the camera).
    /// `state` is the rig's `state()`, taken once by the caller.
    pub fn marks(&self, state: &CatheterState, target: Option<Target>) -> ((f32, f32), Option<(f32, f32)>) {
        let r = self.renderer();
        let (w, h) = (r.width().max(1) as f64, r.height().max(1) as f64);
        let frac = |p: geom::Vec2| {
            let (x, y) = r.project(p);
            ((x / w) as f32, (y / h) as f32)
        };
        (frac(state.tip), target.map(|t| frac(self.phantom.target(t).point)))
    }

    pub fn reached(&self, target: Target) -> bool {
        self.tip_on(&self.state(), target)
    }

    /// Whether the tip of `state` is within the reach radius of `target`.
    pub fn tip_on(&self, state: &CatheterState, target: Target) -> bool {
        state.tip.dist(self.phantom.target(target).point) <= self.cfg.reach_radius_mm
    }
}

/// One tick of the simulated rig: what the camera saw, the rig's telemetry at
/// that moment, and the joystick state sent in response.
#[derive(Clone, Debug)]
pub struct SimTick {
    pub index: u64,
    pub time: Timestamp,
    pub frame: Option<Frame>,
    pub state: CatheterState,
    pub command: JoystickState,
    pub reached: bool,
}

impl SimTick {
    /// The tick as the recorder stores it: the expert drives, in manual mode.
    pub fn record(&self) -> crate::rig::TickRecord {
        crate::rig::TickRecord {
            tick: self.index,
            time: self.time,
            joystick: self.command,
            commanded: self.command,
            mode: crate::rig::Mode::Manual,
            source: crate::rig::CommandSource::Expert,
            intervention: false,
            positions: self.state.positions,
            plan: None,
        }
    }
}

/// How an episode went.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Outcome {
    pub target: Target,
    pub seed: u64,
    pub reached: bool,
    /// Seconds until the target was first reached (or the episode's length).
    pub time_s: f64,
    pub frames: u64,
    pub wall_contacts: u32,
    pub mean_centreline_distance_mm: f64,
    /// The vessel the tip ended in.
    pub final_vessel: String,
}

/// An expert episode to one target, tick by tick.
pub struct ExpertEpisode {
    pub rig: SimRig,
    pub expert: Expert,
    target: Target,
    seed: u64,
    render: bool,
    frame: Frame,
    reached_at: Option<u64>,
    centreline_sum: f64,
    max_ticks: u64,
}

/// The camera's view with the tip on `target`, as the scripted expert gets
/// there: the goal image on the simulated rig (its camera of seed `seed`).
pub fn goal_view(cfg: &SimConfig, phantom: Arc<Phantom>, target: Target, seed: u64) -> Result<Frame, SimError> {
    let mut ep = ExpertEpisode::new(*cfg, phantom, target, seed, false)?;
    while ep.next_tick().is_some() {}
    let mut f = Frame::default();
    ep.rig.render(&mut f);
    Ok(f)
}

/// The catheter as the scripted expert leaves it at `target` (`goal_view`'s
/// state, without the picture): the goal's ground truth.
pub fn goal_state(cfg: &SimConfig, phantom: Arc<Phantom>, target: Target, seed: u64) -> Result<CatheterState, SimError> {
    let mut ep = ExpertEpisode::new(*cfg, phantom, target, seed, false)?;
    while ep.next_tick().is_some() {}
    Ok(ep.rig.state())
}

impl ExpertEpisode {
    /// `render`: whether ticks carry camera frames (kinematics alone is much faster).
    pub fn new(cfg: SimConfig, phantom: Arc<Phantom>, target: Target, seed: u64, render: bool) -> Result<Self, SimError> {
        let expert = Expert::new(&cfg, &phantom, target, sub_seed(seed, "expert"));
        let max_ticks = (cfg.episode_timeout_s * cfg.fps).ceil() as u64;
        let rig = SimRig::new(cfg, phantom, seed)?;
        Ok(Self { rig, expert, target, seed, render, frame: Frame::default(), reached_at: None, centreline_sum: 0.0, max_ticks })
    }

    /// The next tick, or None when the expert is done or time ran out.
    pub fn next_tick(&mut self) -> Option<SimTick> {
        if self.expert.done() || self.rig.tick_index() >= self.max_ticks {
            return None;
        }
        let frame = if self.render {
            self.rig.render(&mut self.frame);
            Some(self.frame.clone())
        } else {
            None
        };
        let state = self.rig.state();
        let time = self.rig.time();
        let index = self.rig.tick_index();
        let reached = self.rig.tip_on(&state, self.target);
        if reached && self.reached_at.is_none() {
            self.reached_at = Some(index);
        }
        self.centreline_sum += state.centreline_distance_mm;
        let command = self.expert.act(self.rig.config(), &state);
        self.rig.apply(command);
        Some(SimTick { index, time, frame, state, command, reached })
    }

    pub fn outcome(&self) -> Outcome {
        let frames = self.rig.tick_index();
        let state = self.rig.state();
        let fps = self.rig.config().fps;
        Outcome {
            target: self.target,
            seed: self.seed,
            reached: self.reached_at.is_some(),
            time_s: self.reached_at.unwrap_or(frames) as f64 / fps,
            frames,
            wall_contacts: state.contacts,
            mean_centreline_distance_mm: if frames > 0 { self.centreline_sum / frames as f64 } else { 0.0 },
            final_vessel: self.rig.phantom().vessels[state.vessel].name.to_string(),
        }
    }

    /// Runs the episode to its end, handing each tick to `on_tick`.
    pub fn run(mut self, mut on_tick: impl FnMut(&SimTick)) -> Outcome {
        while let Some(t) = self.next_tick() {
            on_tick(&t);
        }
        self.outcome()
    }
}

#[cfg(test)]
mod tests;
