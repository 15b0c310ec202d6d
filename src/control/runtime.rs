//! The session: the control loop with its devices around it. `Runtime` is
//! the loop's thread's state and one tick of it (`step`), usable headless
//! (scripted runs, trials, tests); `Session::spawn` runs it on its own
//! thread at a fixed rate and talks to clients in `session`'s messages.
//!
//! Threads: the loop; the rig link (emulator or serial); the camera (unless
//! the simulated rig renders in the loop); the pad; the policy engine; the
//! recorder. The loop never blocks on any of them, except in lockstep, where
//! the simulated rig waits for the policy's answer for every tick.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::camio::{CameraOpener, CameraThread, FreezeAfter, RecordingCamera, SimViewCamera};
use super::clock::{Clock, MockClock, SystemClock};
use super::core::{ControlLoop, LoopConfig, LoopEvent, Proposal, Request, Telemetry, TickInputs, TickOutcome};
use super::faults::Fault;
use super::padio::{PadFeed, PadThread};
use super::pilot::{Pilot, load_engine};
use super::recorder::{RecMsg, RecorderThread};
use super::rigio::{LinkThread, RigCmd, RigOpenError, SharedSim};
use super::session::{EpisodeOutcome, Health, PolicyStatus, RecordingStatus, ReplayStatus, SessionCommand, SessionEnds, SessionHandle, TickUpdate, channels};
use super::stats::Rolling;
use crate::devices::camera::{CameraChoice, CameraError, CameraSpec, NokhwaCamera};
use crate::devices::keyboard::KeyboardStick;
use crate::devices::pad::{PadChoice, PadEvent, PadMapping};
use crate::record::reader::{EncodedFrame, Item, read_all};
use crate::record::{EpisodeMeta, ImageFormat};
use crate::rig::emulator::SimDrive;
use crate::rig::link::RigChoice;
use crate::rig::{Event, EventKind, Frame, JoystickState, Mode, Target, TickRecord, Timestamp};
use crate::sim::{Phantom, SimConfig, SimRig, goal_view};

/// `--rig`, `--camera`, `--pad` as parsed.
#[derive(Clone, Debug, PartialEq)]
pub struct DeviceChoices {
    pub rig: RigChoice,
    pub camera: CameraChoice,
    pub pad: PadChoice,
}

impl Default for DeviceChoices {
    fn default() -> Self {
        Self { rig: RigChoice::Sim, camera: CameraChoice::Sim, pad: PadChoice::Auto }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("{0}")]
    Choice(String),
    #[error(transparent)]
    Rig(#[from] RigOpenError),
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error(transparent)]
    Sim(#[from] crate::sim::SimError),
    #[error("cannot start the session thread: {0}")]
    Thread(std::io::Error),
}

impl DeviceChoices {
    /// Parses the three device words, each error naming the value and the choices.
    pub fn parse(rig: &str, camera: &str, pad: &str) -> Result<Self, SessionError> {
        let choices = Self {
            rig: rig.parse().map_err(|e: crate::rig::link::BadRigChoice| SessionError::Choice(e.to_string()))?,
            camera: camera.parse().map_err(|e: CameraError| SessionError::Choice(e.to_string()))?,
            pad: pad.parse().map_err(SessionError::Choice)?,
        };
        choices.check()?;
        Ok(choices)
    }

    /// Combinations that cannot work, refused before anything opens.
    pub fn check(&self) -> Result<(), SessionError> {
        // The rig first: a port that is not there is the first thing to fix.
        if let RigChoice::Serial(p) = &self.rig
            && !std::path::Path::new(p).exists()
        {
            return Err(SessionError::Choice(format!("--rig serial:{p}: there is no such port; is the rig plugged in and powered? (`ls /dev/ttyACM* /dev/ttyUSB*` lists the ports)")));
        }
        if self.camera == CameraChoice::Sim && matches!(self.rig, RigChoice::Serial(_)) {
            return Err(SessionError::Choice("--camera sim shows the simulated rig, which a real rig on serial does not move: use --camera v4l:0 (or --rig emulator)".into()));
        }
        Ok(())
    }
}

/// How a replay is played.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ReplayTarget {
    /// Only the view: the recorded frames are shown, nothing moves.
    #[default]
    View,
    /// The recorded commands drive the rig, through the gate.
    Rig,
}

impl std::str::FromStr for ReplayTarget {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "view" => Ok(ReplayTarget::View),
            "rig" => Ok(ReplayTarget::Rig),
            _ => Err(format!("'{s}' is not a replay target: use view or rig")),
        }
    }
}

/// Faults to inject, for fault runs and tests (all off by default).
#[derive(Clone, Copy, Debug, Default)]
pub struct Injections {
    /// The camera repeats its picture after this many frames.
    pub camera_freeze_after: Option<u64>,
    /// The recording's disk is full after this many bytes.
    pub recording_full_after: Option<u64>,
}

/// Everything a session needs. Build it with `SessionConfig::from_choices`
/// (or `Default`, the simulated rig with no pad) and adjust fields.
pub struct SessionConfig {
    pub loop_cfg: LoopConfig,
    pub sim: SimConfig,
    pub seed: u64,
    pub goal: Option<Target>,
    pub devices: DeviceChoices,
    /// Overrides `devices.pad` (scripted pads for tests).
    pub pad_feed: Option<PadFeed>,
    pub pad_mapping: PadMapping,
    /// The real camera's device request (index, resolution, fps) for `v4l:`.
    pub camera_spec: CameraSpec,
    /// Frames reach the loop, the policy and the recorder at this size (square).
    pub model_input: u32,
    /// A checkpoint to load at start.
    pub policy: Option<PathBuf>,
    /// A pilot instead of a checkpoint (scripted runs, fault runs).
    pub pilot: Option<Box<dyn Pilot>>,
    pub recordings: PathBuf,
    pub operator: String,
    pub lock_dir: PathBuf,
    /// A folder of goal images `P1.png` .. `P9.png` (captured goals are saved there).
    pub goal_library: Option<PathBuf>,
    /// The simulated rig waits for the policy every tick, on a mocked clock
    /// that moves one tick per step (trials). Needs `--rig sim`.
    pub lockstep: bool,
    pub replay_to: ReplayTarget,
    /// Every MOTION the emulator accepts, stamped (tests, the override benchmark).
    pub wire_tap: Option<Sender<(Instant, [i16; 3])>>,
    pub inject: Injections,
    pub log_file: Option<PathBuf>,
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            loop_cfg: LoopConfig::default(),
            sim: SimConfig::default(),
            seed: 1,
            goal: Target::new(1).ok(),
            devices: DeviceChoices { pad: PadChoice::None, ..Default::default() },
            pad_feed: None,
            pad_mapping: PadMapping::default(),
            camera_spec: CameraSpec::default(),
            model_input: 224,
            policy: None,
            pilot: None,
            recordings: crate::config::default_recordings(),
            operator: std::env::var("USER").unwrap_or_else(|_| "operator".into()),
            lock_dir: crate::rig::lock::default_lock_dir(),
            goal_library: None,
            lockstep: false,
            replay_to: ReplayTarget::View,
            wire_tap: None,
            inject: Injections::default(),
            log_file: None,
        }
    }
}

impl SessionConfig {
    /// A session on the named devices, everything else at its default:
    /// `rig` is `sim`, `emulator` or `serial:/dev/ttyACM0`; `camera` is
    /// `sim`, `v4l:0`, `v4l:NAME` or `file:RECORDING`; `pad` is `auto` or
    /// `none`. The console's config file and flags give these three words;
    /// set `sim`, `seed`, `goal`, `policy`, `recordings`, `camera_spec` etc.
    /// on the result. Errors name the bad value and the choices.
    pub fn from_choices(rig: &str, camera: &str, pad: &str) -> Result<Self, SessionError> {
        Ok(Self { devices: DeviceChoices::parse(rig, camera, pad)?, ..Default::default() })
    }
}

enum RigBackend {
    /// The simulated rig, moved by the loop itself.
    Sim(SharedSim),
    Link(LinkThread),
}

struct ReplayState {
    path: PathBuf,
    meta: EpisodeMeta,
    ticks: Vec<TickRecord>,
    /// The frame recorded with each tick (index into `frames`).
    frame_of: Vec<Option<usize>>,
    frames: Vec<EncodedFrame>,
    cursor: f64,
    speed: f32,
    paused: bool,
    step_once: bool,
}

/// What a finished session reports.
#[derive(Clone, Debug, Default)]
pub struct SessionReport {
    pub ticks: u64,
    /// Ticks per mode (manual, autonomous, replay, stopped) and the ticks
    /// that were interventions: every tick counted, not a sample.
    pub mode_ticks: ModeTicks,
    pub overruns: u64,
    /// Lateness of each tick's start behind its deadline (ms), p50 and p99.
    pub jitter_p50_ms: f64,
    pub jitter_p99_ms: f64,
    pub jitter_max_ms: f64,
}

/// Every tick of a session counted by its mode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ModeTicks {
    pub manual: u64,
    pub autonomous: u64,
    pub replay: u64,
    pub stopped: u64,
    pub interventions: u64,
}

impl ModeTicks {
    pub fn count(&mut self, record: &TickRecord) {
        match record.mode {
            Mode::Manual => self.manual += 1,
            Mode::Autonomous => self.autonomous += 1,
            Mode::Replay => self.replay += 1,
            Mode::Stopped => self.stopped += 1,
        }
        self.interventions += u64::from(record.intervention);
    }
}

/// How the event that a policy failed to load begins (headless runs end on it).
pub const POLICY_LOAD_FAILED: &str = "cannot load the policy";

/// The answer of a policy loading on its own thread: the pilot, or why not.
type PilotLoading = Receiver<Result<Box<dyn Pilot>, String>>;

/// The loop thread's state.
pub struct Runtime {
    clock: Arc<dyn Clock>,
    mock: Option<MockClock>,
    wall_start_ns: u64,
    control: ControlLoop,
    loop_cfg: LoopConfig,
    sim_cfg: SimConfig,
    seed: u64,
    rig: RigBackend,
    rig_name: String,
    camera: Option<CameraThread>,
    /// The simulated rig's picture when it renders in the loop.
    inline: Option<(Arc<Frame>, Duration)>,
    pad: Option<PadThread>,
    pilot: Option<Box<dyn Pilot>>,
    pilot_path: PathBuf,
    loading: Option<(PathBuf, PilotLoading)>,
    /// Ticks submitted to the pilot that it has not answered (lockstep).
    awaiting: Option<u64>,
    proposal: Option<Proposal>,
    /// Autonomy asked for while the policy's newest proposal was not fresh
    /// (warming up, or a busy machine): engaged at the first tick that has
    /// one, instead of engaging and handing back a tick later. The goal and
    /// when it was asked (seconds of the session's clock).
    engage_when_fresh: Option<(Target, f64)>,
    policy_latency: Rolling,
    kept_up: u64,
    lockstep: bool,
    recorder: RecorderThread,
    recordings: PathBuf,
    operator: String,
    recording_since: Option<Duration>,
    recording_goal: Option<Target>,
    last_recorded_frame: Option<u64>,
    stick: KeyboardStick,
    goal: Option<Target>,
    goal_reached: bool,
    goals: HashMap<Target, Frame>,
    goal_library: Option<PathBuf>,
    replay: Option<ReplayState>,
    replay_to: ReplayTarget,
    last_sent: JoystickState,
    last_frame: Option<Arc<Frame>>,
    last_frame_at: Option<Duration>,
    jitter: Rolling,
    overruns: u64,
    mode_ticks: ModeTicks,
    events: Vec<Event>,
    recording_failed: bool,
    ended: bool,
    log_file: Option<PathBuf>,
}

fn new_sim(cfg: &SimConfig, seed: u64) -> Result<SimRig, crate::sim::SimError> {
    SimRig::new(*cfg, Arc::new(Phantom::default()), seed)
}

impl Runtime {
    /// Opens every device; an error names the device and the fix.
    pub fn new(mut cfg: SessionConfig) -> Result<Self, SessionError> {
        cfg.devices.check()?;
        let (clock, mock): (Arc<dyn Clock>, Option<MockClock>) = if cfg.lockstep {
            if cfg.devices.rig != RigChoice::Sim {
                return Err(SessionError::Choice("lockstep needs --rig sim: a real or emulated rig does not wait".into()));
            }
            let m = MockClock::new();
            (Arc::new(m.clone()), Some(m))
        } else {
            (Arc::new(SystemClock::new()), None)
        };
        let wall_start_ns = if cfg.lockstep { 0 } else { Timestamp::wall_now_ns() };
        let sim = new_sim(&cfg.sim, cfg.seed)?;
        if cfg.devices.rig == RigChoice::Sim {
            // The simulated rig moves one tick per loop tick.
            cfg.loop_cfg.fps = cfg.sim.fps;
        }
        let (rig, rig_name) = match &cfg.devices.rig {
            RigChoice::Sim => (RigBackend::Sim(Arc::new(Mutex::new(SimDrive::new(sim)))), "sim".to_string()),
            RigChoice::Emulator => {
                let drive = (cfg.devices.camera == CameraChoice::Sim).then(|| SimDrive::new(sim));
                let t = LinkThread::emulator(drive, cfg.wire_tap.take(), &cfg.lock_dir, clock.clone())?;
                let name = format!("emulator {}", t.emulator.as_ref().map(|e| e.path.as_str()).unwrap_or("?"));
                (RigBackend::Link(t), name)
            }
            RigChoice::Serial(p) => (RigBackend::Link(LinkThread::serial(p, &cfg.lock_dir, clock.clone(), "serial")?), format!("serial {p}")),
        };
        let size = cfg.model_input;
        let freeze = cfg.inject.camera_freeze_after;
        let wrap = move |s: Box<dyn crate::devices::camera::CameraSource>| -> Box<dyn crate::devices::camera::CameraSource> {
            match freeze {
                Some(n) => Box::new(FreezeAfter::new(s, n)),
                None => s,
            }
        };
        let opener: Option<CameraOpener> = match (&cfg.devices.camera, &rig) {
            (CameraChoice::Sim, RigBackend::Sim(_)) if freeze.is_none() => None,
            (CameraChoice::Sim, RigBackend::Sim(s)) => {
                let (s, fps) = (s.clone(), cfg.sim.fps);
                Some(Box::new(move || Ok(wrap(Box::new(SimViewCamera::new(s, fps))))))
            }
            (CameraChoice::Sim, RigBackend::Link(l)) => {
                let s = l.sim().ok_or_else(|| SessionError::Choice("the simulated camera needs the simulated or emulated rig".into()))?;
                let fps = cfg.sim.fps;
                Some(Box::new(move || Ok(wrap(Box::new(SimViewCamera::new(s, fps))))))
            }
            (CameraChoice::V4l(d), _) => {
                let spec = CameraSpec { device: d.clone(), ..cfg.camera_spec.clone() };
                let start = Instant::now();
                Some(Box::new(move || Ok(wrap(Box::new(NokhwaCamera::open(&spec, start)?)))))
            }
            (CameraChoice::File(p), _) => {
                let p = p.clone();
                Some(Box::new(move || Ok(wrap(Box::new(RecordingCamera::open(&p)?)))))
            }
        };
        let camera = match opener {
            Some(o) => Some(CameraThread::spawn(o, size, clock.clone())?),
            None => None,
        };
        let feed = cfg.pad_feed.take().unwrap_or(match cfg.devices.pad {
            PadChoice::Auto => PadFeed::Auto,
            PadChoice::None => PadFeed::None,
        });
        let pad = PadThread::spawn(feed, cfg.pad_mapping.clone());
        let mut control = ControlLoop::new(cfg.loop_cfg, clock.clone());
        let mut rt = Self {
            mock,
            wall_start_ns,
            loop_cfg: cfg.loop_cfg,
            sim_cfg: cfg.sim,
            seed: cfg.seed,
            rig,
            rig_name,
            camera,
            inline: None,
            pad,
            pilot: None,
            pilot_path: PathBuf::new(),
            loading: None,
            awaiting: None,
            proposal: None,
            engage_when_fresh: None,
            policy_latency: Rolling::new(300),
            kept_up: 0,
            lockstep: cfg.lockstep,
            recorder: RecorderThread::spawn(cfg.inject.recording_full_after),
            recordings: cfg.recordings,
            operator: cfg.operator,
            recording_since: None,
            recording_goal: None,
            last_recorded_frame: None,
            stick: KeyboardStick::default(),
            goal: cfg.goal,
            goal_reached: false,
            goals: HashMap::new(),
            goal_library: cfg.goal_library,
            replay: None,
            replay_to: cfg.replay_to,
            last_sent: JoystickState::ZERO,
            last_frame: None,
            last_frame_at: None,
            jitter: Rolling::new(1000),
            overruns: 0,
            mode_ticks: ModeTicks::default(),
            events: Vec::new(),
            recording_failed: false,
            ended: false,
            log_file: cfg.log_file,
            control: {
                let _ = control.take_events();
                control
            },
            clock,
        };
        rt.render_inline();
        if let Some(p) = cfg.pilot.take() {
            rt.pilot_path = PathBuf::from(p.describe());
            rt.install_pilot(p);
        }
        if let Some(p) = cfg.policy {
            rt.handle(SessionCommand::LoadPolicy(p));
        }
        let text = format!("session ready: rig {}, camera {}, fps {}", rt.rig_name, rt.camera_name(), rt.loop_cfg.fps);
        rt.note(EventKind::Info, text);
        Ok(rt)
    }

    fn camera_name(&self) -> String {
        match &self.camera {
            Some(c) => c.shared.lock().map(|s| s.describe.clone()).unwrap_or_default(),
            None => "simulated".into(),
        }
    }

    pub fn clock(&self) -> Arc<dyn Clock> {
        self.clock.clone()
    }
    pub fn mode(&self) -> Mode {
        self.control.mode()
    }
    pub fn ended(&self) -> bool {
        self.ended
    }
    pub fn loop_config(&self) -> &LoopConfig {
        &self.loop_cfg
    }
    /// Whether a policy (or pilot) is loaded, and whether one is still loading.
    pub fn policy_state(&self) -> (bool, bool) {
        (self.pilot.is_some(), self.loading.is_some())
    }

    fn stamp(&self) -> Timestamp {
        Timestamp::simulated(self.clock.now().as_nanos() as u64, self.wall_start_ns)
    }

    fn note(&mut self, kind: EventKind, text: impl Into<String>) {
        let e = Event::new(self.stamp(), kind, text);
        tracing::info!(target: "session", "{}", e.text);
        self.recorder.send(RecMsg::Event(e.clone()));
        self.events.push(e);
    }

    /// Every event since the last call (the session thread passes them on).
    pub fn take_events(&mut self) -> Vec<Event> {
        std::mem::take(&mut self.events)
    }

    fn render_inline(&mut self) {
        if self.camera.is_some() {
            return;
        }
        if let RigBackend::Sim(s) = &self.rig {
            let mut f = Frame::default();
            s.lock().unwrap_or_else(|e| e.into_inner()).rig.render(&mut f);
            self.inline = Some((Arc::new(f), self.clock.now()));
        }
    }

    fn install_pilot(&mut self, mut p: Box<dyn Pilot>) {
        if let Some(g) = self.goal {
            let img = self.goal_image(g);
            if let Err(e) = p.set_goal(&img) {
                self.note(EventKind::Fault, format!("policy: cannot set the goal: {e}"));
            }
        }
        self.pilot = Some(p);
        self.awaiting = None;
        self.proposal = None;
        let _ = self.control.request(Request::PolicyLoaded(true));
        self.loop_events();
    }

    /// The goal image for `t`: captured, from the goal library, or (on the
    /// simulated rig) the camera's view with the tip at the target.
    pub fn goal_image(&mut self, t: Target) -> Frame {
        if let Some(f) = self.goals.get(&t) {
            return f.clone();
        }
        if let Some(dir) = &self.goal_library {
            let p = dir.join(format!("{t}.png"));
            if let Ok(img) = image::open(&p) {
                let img = img.to_rgb8();
                let f = Frame { width: img.width(), height: img.height(), rgb: img.into_raw(), time: Timestamp::default() };
                self.goals.insert(t, f.clone());
                return f;
            }
        }
        let simulated = matches!(self.rig, RigBackend::Sim(_)) || matches!(&self.rig, RigBackend::Link(l) if l.sim().is_some());
        if simulated && let Ok(f) = goal_view(&self.sim_cfg, Arc::new(Phantom::default()), t, self.seed) {
            self.goals.insert(t, f.clone());
            return f;
        }
        self.note(EventKind::Warning, format!("no goal image for {t}: capture one (the policy sees a blank goal)"));
        Frame::new(self.loop_cfg_size(), self.loop_cfg_size())
    }

    fn loop_cfg_size(&self) -> u32 {
        self.last_frame.as_ref().map_or(224, |f| f.width)
    }

    fn loop_events(&mut self) {
        let evs = self.control.take_events();
        self.loop_events_from(evs);
    }

    fn loop_events_from(&mut self, evs: Vec<LoopEvent>) {
        for e in evs {
            let (kind, text) = match e {
                LoopEvent::ModeChanged { from, to, reason } => {
                    self.on_mode_change(to);
                    let kind = if reason == Some(Fault::Override) { EventKind::Intervention } else { EventKind::ModeChange };
                    match reason {
                        Some(r) => (kind, format!("{} -> {}: {r}", from.banner(), to.banner())),
                        None => (kind, format!("{} -> {}", from.banner(), to.banner())),
                    }
                }
                // The operator taking over is no fault: the mode change
                // above already says it, in the operator's words.
                LoopEvent::Fault(Fault::Override) => continue,
                LoopEvent::Fault(f) => (EventKind::Fault, format!("fault: {f}: {}", f.action().describe())),
                LoopEvent::Refused(r) => (EventKind::Warning, format!("refused: {r}")),
            };
            self.note(kind, text);
        }
    }

    fn on_mode_change(&mut self, to: Mode) {
        if to == Mode::Stopped
            && let RigBackend::Link(l) = &self.rig
        {
            l.send(RigCmd::Motion(JoystickState::ZERO));
            l.send(RigCmd::Stop);
        }
        if to != Mode::Replay
            && let Some(r) = &mut self.replay
        {
            r.cursor = 0.0;
        }
    }

    fn request(&mut self, r: Request) -> bool {
        let ok = self.control.request(r).is_ok();
        self.loop_events();
        ok
    }

    /// One client command.
    pub fn handle(&mut self, c: SessionCommand) {
        let now_s = self.clock.now().as_secs_f64();
        match c {
            SessionCommand::Loop(r) => {
                if matches!(r, Request::Disengage | Request::Stop)
                    && let Some((goal, _)) = self.engage_when_fresh.take()
                {
                    self.note(EventKind::Info, format!("engaging {goal} cancelled; autonomy stays off"));
                }
                match r {
                    Request::EngageAutonomy { goal, .. } => {
                        if self.goal != Some(goal) {
                            self.handle(SessionCommand::SetGoal(goal));
                        }
                        // In real time the loop takes over only on a fresh
                        // proposal: asked before one is there, it waits.
                        if !self.lockstep && self.pilot.is_some() && self.control.mode() == Mode::Manual && !self.proposal_fresh(self.proposal) {
                            self.engage_when_fresh = Some((goal, now_s));
                            self.note(EventKind::Info, format!("engaging {goal} as soon as the policy's proposal is fresh (it is warming up or the machine is busy); any stick key or pad input cancels"));
                        } else {
                            self.request(r);
                        }
                    }
                    Request::StartReplay if self.replay.is_none() => {
                        self.note(EventKind::Warning, "refused: load a recording to replay first");
                    }
                    Request::ReArm => {
                        if self.request(r)
                            && let RigBackend::Link(l) = &self.rig
                        {
                            l.send(RigCmd::Arm);
                        }
                    }
                    Request::PolicyLoaded(_) => {
                        self.note(EventKind::Warning, "refused: the session loads policies itself (LoadPolicy)");
                    }
                    _ => {
                        self.request(r);
                    }
                }
            }
            SessionCommand::StickKey(k) => self.stick.key(k, now_s),
            SessionCommand::CentreStick => self.stick.centre(),
            SessionCommand::KeyReleases(b) => self.stick.releases_reported = b,
            SessionCommand::SetGoal(t) => {
                if self.goal != Some(t) {
                    if self.control.mode() == Mode::Autonomous {
                        self.request(Request::Disengage);
                    }
                    self.goal = Some(t);
                    self.goal_reached = false;
                    let img = self.goal_image(t);
                    if let Some(p) = &mut self.pilot
                        && let Err(e) = p.set_goal(&img)
                    {
                        let text = format!("policy: cannot set the goal: {e}");
                        self.note(EventKind::Fault, text);
                    }
                    self.note(EventKind::Info, format!("goal {t}"));
                }
            }
            SessionCommand::CaptureGoal(t) => match self.last_frame.clone() {
                Some(f) => {
                    self.goals.insert(t, (*f).clone());
                    let mut text = format!("goal image for {t} captured");
                    if let Some(dir) = &self.goal_library {
                        let p = dir.join(format!("{t}.png"));
                        let r = std::fs::create_dir_all(dir).map_err(|e| e.to_string()).and_then(|()| f.to_image().save(&p).map_err(|e| e.to_string()));
                        match r {
                            Ok(()) => text.push_str(&format!(" ({})", p.display())),
                            Err(e) => text.push_str(&format!(" (not saved to {}: {e})", p.display())),
                        }
                    }
                    if self.goal == Some(t)
                        && let Some(p) = &mut self.pilot
                    {
                        let _ = p.set_goal(&f);
                    }
                    self.note(EventKind::Info, text);
                }
                None => self.note(EventKind::Warning, "no camera frame to capture as a goal"),
            },
            SessionCommand::ResetEpisode => {
                self.seed = self.seed.wrapping_add(1);
                let sim = match &self.rig {
                    RigBackend::Sim(s) => Some(s.clone()),
                    RigBackend::Link(l) => l.sim(),
                };
                match (sim, new_sim(&self.sim_cfg, self.seed)) {
                    (Some(s), Ok(rig)) => {
                        *s.lock().unwrap_or_else(|e| e.into_inner()) = SimDrive::new(rig);
                        self.goal_reached = false;
                        self.stick.centre();
                        self.render_inline();
                        self.note(EventKind::Info, format!("new episode from the entry (seed {})", self.seed));
                    }
                    (None, _) => self.note(EventKind::Warning, "reset: only the simulated rig goes back to its entry by itself"),
                    (_, Err(e)) => self.note(EventKind::Fault, format!("cannot reset: {e}")),
                }
            }
            SessionCommand::StartRecording { operator } => self.start_recording(operator),
            SessionCommand::StopRecording { outcome } => {
                if self.recording_since.take().is_some() {
                    self.recorder.send(RecMsg::Close { note: Some(format!("outcome: {}", outcome_word(outcome))) });
                }
            }
            SessionCommand::DiscardLastRecording => {
                let last = self.recorder.shared.lock().ok().and_then(|s| s.last.clone());
                match last {
                    Some(p) => match std::fs::remove_file(&p) {
                        Ok(()) => {
                            if let Ok(mut s) = self.recorder.shared.lock() {
                                s.last = None;
                                s.closed = s.closed.saturating_sub(1);
                            }
                            self.note(EventKind::Recording, format!("discarded {}", p.display()));
                        }
                        Err(e) => self.note(EventKind::Warning, format!("cannot discard {}: {e}", p.display())),
                    },
                    None => self.note(EventKind::Warning, "no closed recording to discard"),
                }
            }
            SessionCommand::MarkLastRecording(o) => {
                let last = self.recorder.shared.lock().ok().and_then(|s| s.last.clone());
                match last {
                    Some(p) => {
                        let side = outcome_path(&p);
                        match std::fs::write(&side, format!("{}\n", outcome_word(o))) {
                            Ok(()) => self.note(EventKind::Recording, format!("{} marked {}", p.display(), outcome_word(o))),
                            Err(e) => self.note(EventKind::Warning, format!("cannot mark {}: {e}", side.display())),
                        }
                    }
                    None => self.note(EventKind::Warning, "no closed recording to mark"),
                }
            }
            SessionCommand::LoadReplay(p) => match load_replay(&p) {
                Ok(r) => {
                    let text = format!("replay loaded: {} ({} ticks)", p.display(), r.ticks.len());
                    self.replay = Some(r);
                    self.note(EventKind::Info, text);
                }
                Err(e) => self.note(EventKind::Fault, format!("cannot replay {}: {e}", p.display())),
            },
            SessionCommand::ReplaySpeed(s) => {
                if let Some(r) = &mut self.replay {
                    r.speed = if s.is_finite() { s.clamp(0.1, 10.0) } else { 1.0 };
                }
            }
            SessionCommand::ReplayPause(p) => {
                if let Some(r) = &mut self.replay {
                    r.paused = p;
                }
            }
            SessionCommand::ReplayStep => {
                if let Some(r) = &mut self.replay {
                    r.step_once = true;
                }
            }
            SessionCommand::LoadPolicy(dir) => self.load_policy(dir),
            SessionCommand::Shutdown => self.shutdown(),
        }
    }

    fn load_policy(&mut self, dir: PathBuf) {
        if self.control.mode() == Mode::Autonomous {
            self.request(Request::Disengage);
        }
        let goal = self.goal.map(|g| self.goal_image(g)).unwrap_or_else(|| Frame::new(224, 224));
        let (tx, rx) = std::sync::mpsc::channel();
        let d = dir.clone();
        let spawned = std::thread::Builder::new().name("policy-load".into()).spawn(move || {
            let r = load_engine(&d, &goal).map(|p| Box::new(p) as Box<dyn Pilot>);
            let _ = tx.send(r);
        });
        match spawned {
            Ok(_) => {
                self.note(EventKind::Info, format!("loading policy {}", dir.display()));
                self.loading = Some((dir, rx));
            }
            Err(e) => self.note(EventKind::Fault, format!("cannot load the policy: {e}")),
        }
    }

    /// Waits until a policy that is loading has loaded (or failed).
    pub fn wait_policy(&mut self, timeout: Duration) -> bool {
        if let Some((dir, rx)) = self.loading.take() {
            match rx.recv_timeout(timeout) {
                Ok(r) => self.policy_loaded(dir, r),
                Err(_) => self.loading = Some((dir, rx)),
            }
        }
        self.pilot.is_some()
    }

    fn policy_loaded(&mut self, dir: PathBuf, r: Result<Box<dyn Pilot>, String>) {
        match r {
            Ok(p) => {
                self.pilot_path = dir.clone();
                self.install_pilot(p);
                self.note(EventKind::Info, format!("policy loaded: {}", dir.display()));
            }
            Err(e) => {
                self.pilot = None;
                let _ = self.control.request(Request::PolicyLoaded(false));
                self.loop_events();
                self.note(EventKind::Fault, format!("{POLICY_LOAD_FAILED} {}: {e}; autonomy stays off", dir.display()));
            }
        }
    }

    fn start_recording(&mut self, operator: Option<String>) {
        if self.recording_since.is_some() {
            self.note(EventKind::Warning, "already recording");
            return;
        }
        let Some(target) = self.goal.or_else(|| Target::all().next()) else { return };
        let wall = Timestamp::wall_now_ns();
        let id = format!("{target}-{}-{:03}", crate::rig::lock::utc(wall / 1_000_000_000).replace([' ', ':'], "-"), (wall / 1_000_000) % 1000);
        let path = self.recordings.join(format!("{target}")).join(format!("{id}.mcap"));
        let size = self.last_frame.as_ref().map_or(224, |f| f.width);
        let simulated = matches!(self.rig, RigBackend::Sim(_));
        let meta = EpisodeMeta {
            format_version: crate::record::FORMAT_VERSION,
            scenario: target,
            episode_id: id,
            operator: operator.unwrap_or_else(|| self.operator.clone()),
            source: if simulated { "simulator".into() } else { "rig".into() },
            config_json: if simulated { serde_json::to_string(&self.sim_cfg).unwrap_or_default() } else { format!("{{\"rig\":{:?}}}", self.rig_name) },
            seed: if simulated { self.seed } else { 0 },
            fps: self.loop_cfg.fps,
            software_version: env!("CARGO_PKG_VERSION").into(),
            goal: EpisodeMeta::goal_for(target),
            camera_width: size,
            camera_height: size,
            image_format: ImageFormat::default(),
            labels: Default::default(),
        };
        self.recorder.send(RecMsg::Open { path, meta });
        self.recording_since = Some(self.clock.now());
        self.recording_goal = Some(target);
        self.last_recorded_frame = None;
    }

    fn shutdown(&mut self) {
        if self.ended {
            return;
        }
        self.stick.centre();
        self.send_command(JoystickState::ZERO);
        if let RigBackend::Link(l) = &self.rig {
            l.send(RigCmd::Stop);
        }
        if self.recording_since.take().is_some() {
            self.recorder.send(RecMsg::Close { note: Some("the session ended".into()) });
            // Wait (briefly) for the episode to be closed, so its event is the last word.
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(5) {
                let open = self.recorder.shared.lock().map(|s| s.open.is_some() || s.closed == 0 && !s.failed && s.events.is_empty()).unwrap_or(false);
                if !open {
                    break;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            self.collect_device_events();
        }
        self.note(EventKind::Info, "session ended: rig at rest");
        self.ended = true;
    }

    fn send_command(&mut self, c: JoystickState) {
        match &self.rig {
            RigBackend::Sim(s) => s.lock().unwrap_or_else(|e| e.into_inner()).rig.apply(c),
            RigBackend::Link(l) => l.send(RigCmd::Motion(c)),
        }
        self.last_sent = c;
    }

    fn collect_device_events(&mut self) -> (bool, Vec<PadEvent>) {
        let mut notes = Vec::new();
        if let RigBackend::Link(l) = &self.rig
            && let Ok(mut s) = l.shared.lock()
        {
            notes.append(&mut s.events);
        }
        if let Some(c) = &self.camera
            && let Ok(mut s) = c.shared.lock()
        {
            notes.append(&mut s.events);
        }
        let mut failed = false;
        if let Ok(mut s) = self.recorder.shared.lock() {
            notes.append(&mut s.events);
            failed = std::mem::take(&mut s.failed);
        }
        let pad_events = match &self.pad {
            Some(p) => p.shared.lock().map(|mut s| std::mem::take(&mut s.events)).unwrap_or_default(),
            None => Vec::new(),
        };
        for (k, t) in notes {
            self.note(k, t);
        }
        (failed, pad_events)
    }

    /// Lateness of the tick that is about to run, for the health line.
    pub fn record_jitter(&mut self, late: Duration, overrun: bool) {
        self.jitter.push(late.as_secs_f64() * 1e3);
        if overrun {
            self.overruns += 1;
        }
    }

    /// One control tick: inputs, the loop's decision, the rig, the pilot,
    /// the recorder; the snapshot for the clients.
    pub fn step(&mut self) -> TickUpdate {
        if let Some(m) = &self.mock {
            m.advance(self.loop_cfg.tick());
        }
        let now = self.clock.now();
        if let Some((dir, rx)) = self.loading.take() {
            match rx.try_recv() {
                Ok(r) => self.policy_loaded(dir, r),
                Err(std::sync::mpsc::TryRecvError::Empty) => self.loading = Some((dir, rx)),
                Err(std::sync::mpsc::TryRecvError::Disconnected) => self.policy_loaded(dir, Err("the loader ended".into())),
            }
        }
        let (recording_failed, pad_events) = self.collect_device_events();
        if recording_failed {
            self.recording_since = None;
            self.recording_failed = true;
        }

        // Pad buttons: the stop button stops, the arm button re-arms; any
        // press counts as operator input this tick (the override).
        let mut pressed = false;
        for e in pad_events {
            match e {
                PadEvent::Stop => {
                    pressed = true;
                    self.request(Request::Stop);
                }
                PadEvent::Arm => {
                    pressed = true;
                    self.handle(SessionCommand::Loop(Request::ReArm));
                }
                PadEvent::Home => {
                    pressed = true;
                    if let RigBackend::Link(l) = &self.rig {
                        l.send(RigCmd::Home(7));
                    }
                }
                PadEvent::Autonomy | PadEvent::Button(_) => pressed = true,
                PadEvent::Connected(n) => self.note(EventKind::Info, format!("pad connected: {n}")),
                PadEvent::Disconnected(n) => self.note(EventKind::Fault, format!("pad disconnected: {n}")),
            }
        }
        let mut pad = self.pad.as_ref().and_then(|p| p.shared.lock().ok().map(|s| s.sample)).unwrap_or_default();
        pad.button |= pressed;

        // The newest frame.
        let (frame, frame_at) = match (&self.camera, &self.inline) {
            (Some(c), _) => c.shared.lock().map(|s| (s.frame.clone(), s.at)).unwrap_or((None, None)),
            (None, Some((f, at))) => (Some(f.clone()), Some(*at)),
            (None, None) => (None, None),
        };
        let frame_is_new = frame_at != self.last_frame_at;
        if frame.is_some() {
            self.last_frame = frame.clone();
            self.last_frame_at = frame_at;
        }

        // The pilot's newest answer (in lockstep: the answer to the last tick).
        if let Some(p) = &mut self.pilot {
            let got = if self.lockstep && self.awaiting.is_some() { p.wait(Duration::from_secs(30)) } else { p.latest() };
            match got {
                Some(Ok(a)) => {
                    self.awaiting = None;
                    let latency = if self.lockstep { Duration::ZERO } else { a.latency };
                    self.policy_latency.push(a.latency.as_secs_f64() * 1e3);
                    self.proposal = Some(Proposal { state: a.state, for_tick: a.tick + 1, latency });
                }
                Some(Err(e)) => {
                    self.awaiting = None;
                    self.note(EventKind::Fault, format!("policy: {e}"));
                }
                None => {}
            }
        }

        let telemetry = match &self.rig {
            RigBackend::Sim(s) => {
                let pos = s.lock().unwrap_or_else(|e| e.into_inner()).rig.state().positions;
                Some(Telemetry { positions: pos, at: now, rig_fault: false })
            }
            RigBackend::Link(l) => l.shared.lock().ok().and_then(|s| s.telemetry),
        };

        let replay_state = self.replay_input();
        let inputs = TickInputs { pad, keyboard: self.stick.state(now.as_secs_f64()), frame_at, telemetry, proposal: self.proposal, replay: replay_state };
        self.engage_if_fresh(&inputs, now.as_secs_f64());
        let mode_before = self.control.mode();
        let outcome = self.control.tick(&inputs);
        let evs = outcome.events.clone();
        self.loop_events_from(evs);

        // To the rig: a replay to the view moves nothing.
        let to_rig = if outcome.mode == Mode::Replay && self.replay_to == ReplayTarget::View { JoystickState::ZERO } else { outcome.command };
        self.send_command(to_rig);
        if outcome.mode == Mode::Replay || mode_before == Mode::Replay {
            self.advance_replay();
        }

        // The pilot sees this tick's frame and what was actually sent.
        if let (Some(p), Some(f)) = (&mut self.pilot, &frame)
            && (frame_is_new || self.lockstep)
        {
            match p.submit(outcome.index, f, to_rig, telemetry.map(|t| t.positions)) {
                Ok(()) => self.awaiting = Some(outcome.index),
                Err(e) => {
                    let text = format!("policy: {e}");
                    self.note(EventKind::Fault, text);
                }
            }
        }
        if outcome.mode == Mode::Autonomous && !outcome.faults.iter().any(|f| matches!(f, Fault::StaleProposal | Fault::PolicyTooSlow)) {
            self.kept_up += 1;
        } else if outcome.mode != Mode::Autonomous {
            self.kept_up = 0;
        }

        let positions = telemetry.map(|t| t.positions).unwrap_or_default();
        let record = TickRecord {
            tick: outcome.index,
            time: Timestamp::simulated(now.as_nanos() as u64, self.wall_start_ns),
            joystick: inputs.pad.stick.clamped_sum(inputs.keyboard),
            commanded: to_rig,
            mode: outcome.mode,
            source: outcome.source,
            intervention: outcome.intervention,
            positions,
        };
        if self.recording_since.is_some() {
            if let Some(f) = &frame {
                let key = f.content_hash() ^ f.time.monotonic_ns;
                if self.last_recorded_frame != Some(key) {
                    self.last_recorded_frame = Some(key);
                    self.recorder.send(RecMsg::Frame(f.clone()));
                }
            }
            self.recorder.send(RecMsg::Tick(record));
        }

        // The goal, on the simulated rig.
        let reached = match (&self.rig, self.goal) {
            (RigBackend::Sim(s), Some(g)) => s.lock().unwrap_or_else(|e| e.into_inner()).rig.reached(g),
            (RigBackend::Link(l), Some(g)) => l.sim().is_some_and(|s| s.lock().unwrap_or_else(|e| e.into_inner()).rig.reached(g)),
            _ => false,
        };
        if reached && !self.goal_reached {
            self.goal_reached = true;
            let g = self.goal.map(|g| g.to_string()).unwrap_or_default();
            self.note(EventKind::GoalReached, format!("{g} reached"));
            // Autonomy ends at its goal: the operator has the catheter back
            // from the next tick (a policy left driving pushed against the
            // vessel's end until it handed back on its own).
            if self.control.mode() == Mode::Autonomous && self.request(Request::Disengage) {
                self.note(EventKind::Intervention, format!("goal {g} reached: autonomy handed back to the operator"));
            }
        }

        self.render_inline();
        self.update(outcome, record, inputs)
    }

    /// A proposal the loop would drive on next tick (the loop's own rule).
    fn proposal_fresh(&self, p: Option<Proposal>) -> bool {
        p.is_some_and(|p| self.control.would_take(&p))
    }

    /// A waiting engage: on now if this tick's proposal is fresh; given up
    /// on operator input, another mode, or after `ENGAGE_WAIT_S`.
    fn engage_if_fresh(&mut self, inputs: &TickInputs, now_s: f64) {
        const ENGAGE_WAIT_S: f64 = 5.0;
        let Some((goal, since)) = self.engage_when_fresh else { return };
        let operator = !inputs.keyboard.is_zero() || !inputs.pad.stick.is_zero() || inputs.pad.button;
        let why_not = if operator {
            Some("the operator drove".to_string())
        } else if self.control.mode() != Mode::Manual || self.pilot.is_none() {
            Some("the mode changed".to_string())
        } else if self.proposal_fresh(inputs.proposal) {
            self.engage_when_fresh = None;
            self.request(Request::EngageAutonomy { goal, confirmed: true });
            return;
        } else if now_s - since > ENGAGE_WAIT_S {
            let [p50] = self.policy_latency.percentiles([50.0]);
            Some(format!("the policy gave no fresh proposal in {ENGAGE_WAIT_S:.0} s (latency p50 {p50:.0} ms, a tick is {:.0} ms): close other programs, or use a smaller policy or a GPU", self.loop_cfg.tick().as_secs_f64() * 1e3))
        } else {
            None
        };
        if let Some(why) = why_not {
            self.engage_when_fresh = None;
            self.note(EventKind::Warning, format!("engaging {goal} cancelled: {why}; autonomy stays off"));
        }
    }

    fn replay_input(&mut self) -> Option<JoystickState> {
        let r = self.replay.as_ref()?;
        let i = r.cursor.floor() as usize;
        r.ticks.get(i).map(|t| if r.paused && !r.step_once { JoystickState::ZERO } else { t.commanded })
    }

    fn advance_replay(&mut self) {
        if let Some(r) = &mut self.replay {
            if r.paused && !r.step_once {
                return;
            }
            r.cursor += if r.step_once { 1.0 } else { r.speed as f64 };
            r.step_once = false;
        }
    }

    fn replay_frame(&self) -> Option<Arc<Frame>> {
        let r = self.replay.as_ref()?;
        let i = (r.cursor.floor() as usize).min(r.ticks.len().saturating_sub(1));
        let fi = r.frame_of.get(i).copied().flatten()?;
        r.frames.get(fi).and_then(|f| f.decode(&r.path, &r.meta).ok()).map(Arc::new)
    }

    fn update(&mut self, o: TickOutcome, record: TickRecord, inputs: TickInputs) -> TickUpdate {
        self.mode_ticks.count(&record);
        let [p50, p99] = self.jitter.percentiles([50.0, 99.0]);
        let [l50, l99] = self.policy_latency.percentiles([50.0, 99.0]);
        let (rig, rig_ok) = match &self.rig {
            RigBackend::Sim(_) => ("sim".to_string(), true),
            RigBackend::Link(l) => l.shared.lock().map(|s| (s.describe.clone(), s.ok)).unwrap_or_default(),
        };
        let camera_fps = match &self.camera {
            Some(c) => c.shared.lock().map(|s| s.fps).unwrap_or(0.0),
            None => self.loop_cfg.fps as f32,
        };
        let pad_name = self.pad.as_ref().and_then(|p| p.shared.lock().ok().and_then(|s| s.name.clone()));
        let rec = self.recorder.shared.lock().map(|s| s.clone()).unwrap_or_default();
        let mut faults = o.faults.clone();
        if std::mem::take(&mut self.recording_failed) {
            faults.push(Fault::RecordingFailed);
        }
        let replaying = o.mode == Mode::Replay;
        let frame = if replaying && self.replay_to == ReplayTarget::View { self.replay_frame().or(self.last_frame.clone()) } else { self.last_frame.clone() };
        TickUpdate {
            record,
            wanted: o.wanted,
            faults,
            last_reason: self.control.last_reason(),
            goal: self.goal,
            goal_reached: self.goal_reached,
            frame,
            health: Health { rig, rig_ok, camera_fps, pad: pad_name, jitter_p50_ms: p50 as f32, jitter_p99_ms: p99 as f32, overruns: self.overruns, log_file: self.log_file.clone() },
            recording: RecordingStatus {
                open: rec.open.clone(),
                elapsed_s: self.recording_since.map_or(0.0, |t| self.clock.now().saturating_sub(t).as_secs_f64()),
                closed: rec.closed,
                last: rec.last.clone(),
                free_disk_bytes: free_bytes(&self.recordings),
            },
            replay: self.replay.as_ref().map(|r| ReplayStatus { path: r.path.clone(), tick: r.cursor.floor() as u64, ticks: r.ticks.len() as u64, speed: r.speed, paused: r.paused }),
            policy: self.pilot.as_ref().map(|_| PolicyStatus { checkpoint: self.pilot_path.clone(), proposal: inputs.proposal.map(|p| p.state), latency_p50_ms: l50 as f32, latency_p99_ms: l99 as f32, kept_up_ticks: self.kept_up }),
        }
    }

    /// The report of the session so far.
    pub fn report(&self, ticks: u64) -> SessionReport {
        let [p50, p99, max] = self.jitter.percentiles([50.0, 99.0, 100.0]);
        SessionReport { ticks, mode_ticks: self.mode_ticks, overruns: self.overruns, jitter_p50_ms: p50, jitter_p99_ms: p99, jitter_max_ms: max }
    }
}

fn outcome_word(o: EpisodeOutcome) -> &'static str {
    match o {
        EpisodeOutcome::Succeeded => "succeeded",
        EpisodeOutcome::Failed => "failed",
        EpisodeOutcome::Unmarked => "unmarked",
    }
}

/// Where a closed episode's later mark is kept: `NAME.mcap.outcome`.
pub fn outcome_path(p: &Path) -> PathBuf {
    let mut s = p.as_os_str().to_owned();
    s.push(".outcome");
    PathBuf::from(s)
}

fn free_bytes(dir: &Path) -> Option<u64> {
    let probe = if dir.exists() { dir.to_path_buf() } else { PathBuf::from(".") };
    let c = std::ffi::CString::new(probe.as_os_str().as_encoded_bytes()).ok()?;
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a valid NUL-terminated path and a zeroed out-parameter.
    let r = unsafe { libc::statvfs(c.as_ptr(), &mut s) };
    (r == 0).then(|| s.f_bavail as u64 * s.f_frsize as u64)
}

fn load_replay(p: &Path) -> Result<ReplayState, crate::record::RecordError> {
    let (meta, items, _recovered) = read_all(p)?;
    let mut ticks = Vec::new();
    let mut frames = Vec::new();
    let mut frame_of = Vec::new();
    let mut last = None;
    for i in items {
        match i {
            Item::Frame(f) => {
                frames.push(f);
                last = Some(frames.len() - 1);
            }
            Item::Tick(t) => {
                ticks.push(t);
                frame_of.push(last);
            }
            Item::Event(_) => {}
        }
    }
    Ok(ReplayState { path: p.to_path_buf(), meta, ticks, frame_of, frames, cursor: 0.0, speed: 1.0, paused: false, step_once: false })
}

/// The session on its own thread.
pub struct Session;

impl Session {
    /// Opens the devices (errors come back here), then runs the loop on its
    /// own thread until `Shutdown` or until every client handle is dropped
    /// (the rig is brought to rest either way). The thread's result is the
    /// session's report (ticks, overruns, jitter).
    pub fn spawn(cfg: SessionConfig) -> Result<(SessionHandle, JoinHandle<SessionReport>), SessionError> {
        let (handle, ends) = channels();
        let rt = Runtime::new(cfg)?;
        let j = std::thread::Builder::new().name("control-loop".into()).spawn(move || run(rt, ends)).map_err(SessionError::Thread)?;
        Ok((handle, j))
    }
}

fn publish(rt: &mut Runtime, ends: &SessionEnds, u: TickUpdate) {
    for e in rt.take_events() {
        ends.event(e);
    }
    ends.publish(u);
}

fn run(mut rt: Runtime, ends: SessionEnds) -> SessionReport {
    raise_priority();
    let period = rt.loop_config().tick();
    let mut ticks = 0u64;
    let mut deadline = Instant::now() + period;
    loop {
        if rt.lockstep {
            loop {
                match ends.commands.try_recv() {
                    Ok(c) => rt.handle(c),
                    Err(std::sync::mpsc::TryRecvError::Empty) => break,
                    Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                        rt.handle(SessionCommand::Shutdown);
                        break;
                    }
                }
            }
        } else {
            // Commands are handled as they come; the tick starts on its deadline.
            loop {
                let now = Instant::now();
                if now >= deadline {
                    break;
                }
                let left = deadline - now;
                if left > Duration::from_millis(2) {
                    match ends.commands.recv_timeout(left - Duration::from_millis(1)) {
                        Ok(c) => rt.handle(c),
                        Err(RecvTimeoutError::Timeout) => {}
                        Err(RecvTimeoutError::Disconnected) => rt.handle(SessionCommand::Shutdown),
                    }
                    if rt.ended() {
                        break;
                    }
                } else if left > Duration::from_micros(300) {
                    std::thread::sleep(left - Duration::from_micros(200));
                } else {
                    std::thread::yield_now();
                }
            }
            let late = Instant::now().saturating_duration_since(deadline);
            let overrun = late > period;
            rt.record_jitter(late, overrun);
            deadline += period;
            if overrun {
                // Missed ticks are skipped, not run in a burst.
                deadline = Instant::now() + period;
            }
        }
        if rt.ended() {
            // The last tick (zero to the rig) is a tick too: counted as its mode is.
            let u = rt.step();
            ticks += 1;
            publish(&mut rt, &ends, u);
            break;
        }
        let u = rt.step();
        ticks += 1;
        publish(&mut rt, &ends, u);
    }
    rt.report(ticks)
}

/// A loop thread that shares its cores with a console, a policy and
/// whatever else runs wants to be first: a real-time priority (SCHED_FIFO)
/// where the system allows it (root, CAP_SYS_NICE or an rtprio limit), else
/// a higher nice level, else nothing (no error: a normal user may not). The
/// threads that ask never spin for more than a fraction of a millisecond.
pub(crate) fn raise_priority() {
    // SAFETY: sched_param is plain data; pthread_self is always valid; both
    // calls only change the calling thread's scheduling.
    unsafe {
        let param = libc::sched_param { sched_priority: 10 };
        if libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) != 0 {
            let _ = libc::setpriority(libc::PRIO_PROCESS, 0, -5);
        }
    }
}
