//! Opening a session: the device words as parsed, the session's
//! configuration, and `Runtime::new`, which opens every device (errors name
//! the device and the fix) before the loop's first tick.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::mpsc::Sender;
use std::time::Instant;

use super::bridge::PilotBridge;
use super::camio::{CameraOpener, CameraThread, FreezeAfter, RecordingCamera, SimViewCamera};
use super::clock::{Clock, MockClock, SystemClock};
use super::core::{ControlLoop, LoopConfig};
use super::episodes::Episodes;
use super::padio::{PadFeed, PadThread};
use super::pilot::Pilot;
use super::replay::{ReplayTarget, Replayer};
use super::rigio::{RigOpenError, open_rig};
use super::runtime::{ModeTicks, Runtime};
use super::session::SessionCommand;
use crate::devices::camera::{CameraChoice, CameraError, CameraSource, CameraSpec, NokhwaCamera};
use crate::devices::keyboard::KeyboardStick;
use crate::devices::pad::{PadChoice, PadMapping};
use crate::rig::link::RigChoice;
use crate::rig::{EventKind, JoystickState, Target, Timestamp};
use crate::sim::{SimConfig, SimRig};
use crate::stats::Rolling;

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
    /// A supervised trial to walk (its episodes go to its own folder).
    pub trial: Option<super::trial_plan::TrialSetup>,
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
            trial: None,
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

pub(super) fn new_sim(cfg: &SimConfig, seed: u64) -> Result<SimRig, crate::sim::SimError> {
    SimRig::new(*cfg, cfg.phantom()?, seed)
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
        if cfg.devices.rig == RigChoice::Sim {
            // The simulated rig moves one tick per loop tick.
            cfg.loop_cfg.fps = cfg.sim.fps;
        }
        let sim = new_sim(&cfg.sim, cfg.seed)?;
        let rig = open_rig(&cfg.devices.rig, sim, cfg.devices.camera == CameraChoice::Sim, cfg.wire_tap.take(), &cfg.lock_dir, clock.clone())?;
        let freeze = cfg.inject.camera_freeze_after;
        let wrap = move |s: Box<dyn CameraSource>| -> Box<dyn CameraSource> {
            match freeze {
                Some(n) => Box::new(FreezeAfter::new(s, n)),
                None => s,
            }
        };
        // In lockstep the simulated rig draws its picture in the tick (the
        // frame is the tick's, every time). In real time the picture is
        // rendered on the camera's thread, off the loop's (it took
        // milliseconds of the tick: jitter p99 1.5 ms).
        let in_loop = cfg.lockstep && rig.render(&mut crate::rig::Frame::default());
        let opener: Option<CameraOpener> = match &cfg.devices.camera {
            CameraChoice::Sim if in_loop && freeze.is_none() => None,
            CameraChoice::Sim => {
                let s = rig.simulated().ok_or_else(|| SessionError::Choice("the simulated camera needs the simulated or emulated rig".into()))?;
                let fps = cfg.sim.fps;
                let what = if cfg.devices.rig == RigChoice::Sim { "simulated rig" } else { "emulated rig" };
                Some(Box::new(move || Ok(wrap(Box::new(SimViewCamera::new(s, fps, what))))))
            }
            CameraChoice::V4l(d) => {
                let spec = CameraSpec { device: d.clone(), ..cfg.camera_spec.clone() };
                let start = Instant::now();
                Some(Box::new(move || Ok(wrap(Box::new(NokhwaCamera::open(&spec, start)?)))))
            }
            CameraChoice::File(p) => {
                let p = p.clone();
                Some(Box::new(move || Ok(wrap(Box::new(RecordingCamera::open(&p)?)))))
            }
        };
        let camera = match opener {
            Some(o) => Some(CameraThread::spawn(o, cfg.model_input, clock.clone())?),
            None => None,
        };
        let feed = cfg.pad_feed.take().unwrap_or(match cfg.devices.pad {
            PadChoice::Auto => PadFeed::Auto,
            PadChoice::None => PadFeed::None,
        });
        let pad = PadThread::spawn(feed, cfg.pad_mapping.clone());
        let mut control = ControlLoop::new(cfg.loop_cfg, clock.clone());
        let _ = control.take_events();
        if let Some(t) = &cfg.trial {
            cfg.recordings = t.episodes_dir();
        }
        let episodes = Episodes::new(cfg.recordings, cfg.operator, cfg.goal_library, cfg.inject.recording_full_after);
        let mut rt = Self {
            mock,
            wall_start_ns,
            loop_cfg: cfg.loop_cfg,
            sim_cfg: cfg.sim,
            seed: cfg.seed,
            rig,
            camera,
            inline: None,
            pad,
            bridge: PilotBridge::new(cfg.lockstep),
            episodes,
            replay: Replayer::new(cfg.replay_to),
            stick: KeyboardStick::default(),
            goal: cfg.goal,
            goal_reached: false,
            contact: false,
            marks: None,
            last_sent: JoystickState::ZERO,
            last_frame: None,
            last_frame_at: None,
            jitter: Rolling::new(1000),
            overruns: 0,
            mode_ticks: ModeTicks::default(),
            events: Vec::new(),
            ended: false,
            log_file: cfg.log_file,
            trial: None,
            control,
            clock,
        };
        rt.render_inline();
        let text = format!("session ready: rig {}, camera {}, fps {}", rt.rig.describe(), rt.camera_name(), rt.loop_cfg.fps);
        rt.note(EventKind::Info, text);
        if let Some(p) = cfg.pilot.take() {
            rt.bridge.path = PathBuf::from(p.describe());
            let _ = rt.install_pilot(p);
        }
        if let Some(p) = cfg.policy {
            rt.handle(SessionCommand::LoadPolicy(p));
        }
        if let Some(t) = cfg.trial.take() {
            let (w, actions) = super::trial_plan::TrialWalker::new(t);
            rt.trial = Some(w);
            rt.trial_actions(actions);
        }
        Ok(rt)
    }
}
