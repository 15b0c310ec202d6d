//! The console's state, its messages and the one `update` that changes it.
//! (This first console drives the simulated rig directly; the control loop
//! takes that job when it lands, and the console then talks to it in messages.)

use std::collections::VecDeque;
use std::sync::Arc;

use crate::control::{ControlLoop, LoopConfig, LoopEvent, MockClock, Mode, PadSample, Request, Telemetry, TickInputs};
use crate::devices::keyboard::{KeyboardStick, StickKey};
use crate::rig::{Axis, Frame, JoystickState, Target};
use crate::sim::{Phantom, SimConfig, SimError, SimRig};

/// What the operator asked for, from a key.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Action {
    Stick(StickKey),
    /// Let go of the stick at once.
    Centre,
    SelectTarget(Target),
    /// A fresh episode from the entry (new camera jitter).
    Reset,
    ToggleCamera,
    ToggleHelp,
    /// The stop key: zero command, latched until re-armed.
    Stop,
    /// Leave the stopped mode (a deliberate act).
    ReArm,
    /// Close the help if it is open, else quit.
    Back,
    Quit,
}

/// Everything that happens to the console is one of these.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Msg {
    /// The control tick; `now_s` on the console's monotonic clock.
    Tick { now_s: f64 },
    Action { action: Action, now_s: f64 },
}

/// How many ticks of each axis the trend lines show.
pub const TREND_LEN: usize = 90;

pub struct App {
    pub rig: SimRig,
    /// The control loop decides every command; its clock follows the ticks.
    pub control: ControlLoop,
    clock: MockClock,
    pub frame: Frame,
    pub stick: KeyboardStick,
    pub command: JoystickState,
    pub target: Target,
    pub seed: u64,
    /// Seconds into the episode when the target was first reached.
    pub reached_at: Option<f64>,
    pub show_camera: bool,
    pub show_help: bool,
    pub quit: bool,
    pub events: VecDeque<String>,
    pub trend: [VecDeque<f32>; 3],
    pub log_file: Option<String>,
}

impl App {
    pub fn new(cfg: SimConfig, target: Target, seed: u64) -> Result<Self, SimError> {
        let mut rig = SimRig::new(cfg, Arc::new(Phantom::default()), seed)?;
        let mut frame = Frame::default();
        rig.render(&mut frame);
        let clock = MockClock::new();
        let loop_cfg = LoopConfig { fps: cfg.fps, ..LoopConfig::default() };
        let control = ControlLoop::new(loop_cfg, std::sync::Arc::new(clock.clone()));
        let mut app = Self {
            rig,
            control,
            clock,
            frame,
            stick: KeyboardStick::default(),
            command: JoystickState::ZERO,
            target,
            seed,
            reached_at: None,
            show_camera: true,
            show_help: false,
            quit: false,
            events: VecDeque::new(),
            trend: Default::default(),
            log_file: None,
        };
        app.event(format!("simulated rig ready (seed {seed}); goal {target}"));
        Ok(app)
    }

    pub fn event(&mut self, text: String) {
        tracing::info!(target: "console", "{text}");
        let t = self.rig.time().seconds();
        self.events.push_back(format!("{t:7.2}s {text}"));
        while self.events.len() > 50 {
            self.events.pop_front();
        }
    }

    pub fn update(&mut self, msg: Msg) {
        match msg {
            Msg::Tick { now_s } => self.tick(now_s),
            Msg::Action { action, now_s } => match action {
                Action::Stick(k) => self.stick.key(k, now_s),
                Action::Centre => self.stick.centre(),
                Action::SelectTarget(t) => {
                    if t != self.target {
                        self.target = t;
                        self.reached_at = None;
                        self.event(format!("goal set to {t}"));
                    }
                }
                Action::Reset => self.reset(),
                Action::ToggleCamera => self.show_camera = !self.show_camera,
                Action::ToggleHelp => self.show_help = !self.show_help,
                Action::Stop => {
                    let _ = self.control.request(Request::Stop);
                    self.loop_events();
                }
                Action::ReArm => {
                    let _ = self.control.request(Request::ReArm);
                    self.loop_events();
                }
                Action::Back if self.show_help => self.show_help = false,
                Action::Back | Action::Quit => {
                    // Leave the rig at rest.
                    self.stick.centre();
                    self.command = JoystickState::ZERO;
                    self.rig.apply(JoystickState::ZERO);
                    self.quit = true;
                }
            },
        }
    }

    fn tick(&mut self, now_s: f64) {
        let before = self.rig.state().contacts;
        self.clock.set(std::time::Duration::from_secs_f64(now_s.max(0.0)));
        let now = self.clock_now();
        let inputs = TickInputs {
            pad: PadSample::default(),
            keyboard: self.stick.state(now_s),
            frame_at: Some(now),
            telemetry: Some(Telemetry { positions: self.rig.state().positions, at: now, rig_fault: false }),
            proposal: None,
            replay: None,
        };
        let outcome = self.control.tick(&inputs);
        self.command = outcome.command;
        for e in outcome.events {
            self.loop_event(e);
        }
        self.rig.apply(self.command);
        self.rig.render(&mut self.frame);
        for (i, axis) in Axis::ALL.iter().enumerate() {
            self.trend[i].push_back(self.command.get(*axis));
            if self.trend[i].len() > TREND_LEN {
                self.trend[i].pop_front();
            }
        }
        let state = self.rig.state();
        if state.contacts > before {
            self.event("wall contact".into());
        }
        if self.reached_at.is_none() && self.rig.reached(self.target) {
            let t = self.rig.time().seconds();
            self.reached_at = Some(t);
            self.event(format!("{} reached in {t:.1} s", self.target));
        }
    }

    fn clock_now(&self) -> std::time::Duration {
        use crate::control::Clock;
        self.clock.now()
    }

    pub fn mode(&self) -> Mode {
        self.control.mode()
    }

    fn loop_events(&mut self) {
        for e in self.control.take_events() {
            self.loop_event(e);
        }
    }

    fn loop_event(&mut self, e: LoopEvent) {
        let text = match e {
            LoopEvent::ModeChanged { from, to, reason } => match reason {
                Some(r) => format!("{} -> {}: {r}", from.banner(), to.banner()),
                None => format!("{} -> {}", from.banner(), to.banner()),
            },
            LoopEvent::Fault(f) => format!("fault: {f}"),
            LoopEvent::Refused(r) => format!("refused: {r}"),
        };
        self.event(text);
    }

    fn reset(&mut self) {
        self.seed = self.seed.wrapping_add(1);
        match SimRig::new(*self.rig.config(), self.rig.phantom().clone(), self.seed) {
            Ok(rig) => {
                self.rig = rig;
                self.rig.render(&mut self.frame);
                self.reached_at = None;
                self.stick.centre();
                self.event(format!("new episode from the entry (seed {})", self.seed));
            }
            Err(e) => self.event(format!("cannot reset: {e}")),
        }
    }
}
