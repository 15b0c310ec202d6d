//! The session: the control loop with its devices around it. `Runtime` is
//! the loop's thread's state and one tick of it (`step`), usable headless
//! (scripted runs, trials, tests); `Session::spawn` runs it on its own
//! thread at a fixed rate and talks to clients in `session`'s messages.
//!
//! The runtime is split by job: opening the devices (`open`), the pilot's
//! bridge (`bridge`), recording and goals (`episodes`), replay (`replay`),
//! the thread (`thread`); this file holds the tick. Threads: the loop; the
//! rig link (emulator or serial); the camera (unless the simulated rig
//! renders in the loop); the pad; the policy engine; the recorder, which
//! also does every file write. The loop never blocks on any of them, except
//! in lockstep, where the simulated rig waits for the policy every tick.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

pub use super::bridge::POLICY_LOAD_FAILED;
use super::bridge::PilotBridge;
use super::camio::CameraThread;
use super::clock::{Clock, MockClock};
use super::core::{ControlLoop, LoopConfig, LoopEvent, Request, TickInputs, TickOutcome};
use super::ending::Ending;
use super::episodes::Episodes;
use super::faults::Fault;
use super::open::new_sim;
pub use super::open::{DeviceChoices, Injections, SessionConfig, SessionError};
use super::padio::PadThread;
pub use super::replay::ReplayTarget;
use super::replay::Replayer;
use super::rigio::SessionRig;
use super::session::{Health, SessionCommand, TickUpdate};
pub use super::thread::{Session, raise_priority};
use crate::devices::keyboard::KeyboardStick;
use crate::devices::pad::PadEvent;
use crate::record::EpisodeOutcome;
use crate::rig::{Event, EventKind, Frame, JoystickState, Mode, Target, TickRecord, Timestamp};
use crate::stats::Rolling;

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

/// The loop thread's state. Fields are grouped by the job that owns them.
pub struct Runtime {
    pub(super) clock: Arc<dyn Clock>,
    pub(super) mock: Option<MockClock>,
    pub(super) wall_start_ns: u64,
    pub(super) control: ControlLoop,
    pub(super) loop_cfg: LoopConfig,
    pub(super) sim_cfg: crate::sim::SimConfig,
    pub(super) seed: u64,
    pub(super) rig: Box<dyn SessionRig>,
    pub(super) camera: Option<CameraThread>,
    /// The rig's picture when it renders in the loop.
    pub(super) inline: Option<(Arc<Frame>, Duration)>,
    pub(super) pad: Option<PadThread>,
    pub(super) bridge: PilotBridge,
    pub(super) episodes: Episodes,
    pub(super) replay: Replayer,
    pub(super) stick: KeyboardStick,
    pub(super) goal: Option<Target>,
    pub(super) goal_reached: bool,
    /// The simulated catheter touched the wall at the last tick.
    pub(super) contact: bool,
    /// The tip and the goal's target in the picture, this tick.
    pub(super) marks: Option<super::session::CameraMarks>,
    pub(super) last_sent: JoystickState,
    pub(super) last_frame: Option<Arc<Frame>>,
    pub(super) last_frame_at: Option<Duration>,
    pub(super) jitter: Rolling,
    pub(super) overruns: u64,
    pub(super) mode_ticks: ModeTicks,
    pub(super) events: Vec<Event>,
    pub(super) ended: bool,
    pub(super) log_file: Option<PathBuf>,
    pub(super) trial: Option<super::trial_plan::TrialWalker>,
}

impl Runtime {
    pub(super) fn camera_name(&self) -> String {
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
    pub fn lockstep(&self) -> bool {
        self.mock.is_some()
    }
    pub fn loop_config(&self) -> &LoopConfig {
        &self.loop_cfg
    }
    /// Whether a policy (or pilot) is loaded, and whether one is still loading.
    pub fn policy_state(&self) -> (bool, bool) {
        (self.bridge.pilot.is_some(), self.bridge.loading())
    }

    fn stamp(&self) -> Timestamp {
        Timestamp::simulated(self.clock.now().as_nanos() as u64, self.wall_start_ns)
    }

    pub(super) fn note(&mut self, kind: EventKind, text: impl Into<String>) {
        let e = Event::new(self.stamp(), kind, text);
        tracing::info!(target: "session", "{}", e.text);
        self.episodes.recorder.send(super::recorder::RecMsg::Event(e.clone()));
        self.events.push(e);
    }

    /// Every event since the last call (the session thread passes them on).
    pub fn take_events(&mut self) -> Vec<Event> {
        std::mem::take(&mut self.events)
    }

    pub(super) fn render_inline(&mut self) {
        if self.camera.is_some() {
            return;
        }
        let mut f = Frame::default();
        if self.rig.render(&mut f) {
            self.inline = Some((Arc::new(f), self.clock.now()));
        }
    }

    pub(super) fn loop_events(&mut self) {
        let evs = self.control.take_events();
        self.loop_events_from(evs);
    }

    fn loop_events_from(&mut self, evs: Vec<LoopEvent>) {
        for e in evs {
            let (kind, text) = match e {
                LoopEvent::ModeChanged { from, to, reason } => {
                    let ended_replay = (from == Mode::Replay && reason.is_none()).then(|| self.replay.end_reason());
                    self.on_mode_change(to);
                    let kind = if reason == Some(Fault::Override) { EventKind::Intervention } else { EventKind::ModeChange };
                    match (reason, ended_replay) {
                        (Some(r), _) => (kind, format!("{} -> {}: {r}", from.banner(), to.banner())),
                        (None, Some(why)) => (kind, format!("{} -> {}: {why}", from.banner(), to.banner())),
                        (None, None) => (kind, format!("{} -> {}", from.banner(), to.banner())),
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
        if to == Mode::Stopped {
            self.rig.stop();
        }
        // A recording holds one episode of driving, not a replay of another.
        if to == Mode::Replay && self.stop_recording("recording stopped: a replay began", EpisodeOutcome::Unmarked) {
            self.note(EventKind::Info, "recording stopped: a replay began (a recording holds one episode of driving; start a new one after the replay)");
        }
        if to != Mode::Replay {
            self.replay.rewind();
        }
    }

    pub(super) fn request(&mut self, r: Request) -> bool {
        let ok = self.control.request(r).is_ok();
        self.loop_events();
        ok
    }

    /// One client command. None of them waits on a file.
    pub fn handle(&mut self, c: SessionCommand) {
        let now_s = self.clock.now().as_secs_f64();
        match c {
            SessionCommand::Loop(r) => {
                if matches!(r, Request::Disengage | Request::Stop | Request::End(_)) {
                    self.cancel_engage();
                }
                // In a trial the attempt's goal is the only one to engage for.
                let attempt = self.trial.as_ref().and_then(|w| w.current_target());
                match r {
                    Request::EngageAutonomy { goal, .. } if attempt.is_some_and(|t| t != goal) => {
                        let t = attempt.map(|t| t.to_string()).unwrap_or_default();
                        self.note(EventKind::Warning, format!("refused: this attempt's goal is {t} (the trial's plan sets it), not {goal}"));
                    }
                    Request::EngageAutonomy { goal, .. } => self.engage(r, goal),
                    Request::StartReplay => self.start_replay(r),
                    // A lost link is not re-armed: the loop would drive for
                    // a tick on telemetry that is not coming, then stop again.
                    Request::ReArm if !self.rig.healthy() => {
                        let why = self.rig.describe();
                        self.note(EventKind::Warning, format!("refused: the rig link is {why}; re-arm once the rig answers again (check its cable and power; `cathnav rig status` names the port's holder)"));
                    }
                    Request::ReArm => {
                        if self.request(r) {
                            self.rig.arm();
                        }
                    }
                    Request::PolicyLoaded(_) => self.note(EventKind::Warning, "refused: the session loads policies itself (LoadPolicy)"),
                    _ => {
                        self.request(r);
                    }
                }
            }
            SessionCommand::StickKey(k) => self.stick.key(k, now_s),
            SessionCommand::CentreStick => self.stick.centre(),
            SessionCommand::KeyReleases(b) => self.stick.releases_reported = b,
            SessionCommand::SetGoal(t) if self.trial.as_ref().and_then(|w| w.current_target()).is_some_and(|a| a != t) => {
                self.note(EventKind::Warning, format!("refused: goal {t}: in a trial each attempt's goal is the plan's"));
            }
            SessionCommand::SetGoal(t) => self.set_goal(t),
            SessionCommand::CaptureGoal(t) => self.capture_goal(t),
            SessionCommand::ResetEpisode => self.reset_episode(),
            SessionCommand::Home => self.home(),
            SessionCommand::WarmPolicy => self.warm_pilot(),
            SessionCommand::StartRecording { .. } | SessionCommand::StopRecording { .. } if self.trial.is_some() => {
                self.note(EventKind::Warning, "refused: the trial records each attempt itself (+ marks it reached, - failed)");
            }
            SessionCommand::StartRecording { operator } => self.start_recording(operator),
            SessionCommand::StopRecording { outcome } => {
                self.stop_recording("recording stopped by the operator", outcome);
            }
            SessionCommand::MarkAttempt(o) => match &mut self.trial {
                Some(w) => {
                    let a = w.mark(o, now_s);
                    self.trial_actions(a);
                }
                None => self.mark_last_recording(o),
            },
            SessionCommand::DiscardLastRecording => self.discard_last_recording(),
            SessionCommand::MarkLastRecording(o) => self.mark_last_recording(o),
            SessionCommand::LoadReplay(p) => self.load_replay(p),
            SessionCommand::ReplaySpeed(s) => self.replay_speed(s),
            SessionCommand::ReplayPause(p) => self.replay_pause(p),
            SessionCommand::ReplayStep => self.replay_step(),
            SessionCommand::LoadPolicy(dir) => self.load_policy(dir),
            SessionCommand::Shutdown => self.shutdown(),
            SessionCommand::End(e) => self.end(e),
        }
    }

    pub(super) fn reset_episode(&mut self) {
        let Some(s) = self.rig.simulated() else {
            self.note(EventKind::Warning, "reset: only the simulated rig goes back to its entry by itself");
            return;
        };
        self.seed = self.seed.wrapping_add(1);
        match new_sim(&self.sim_cfg, self.seed) {
            Ok(rig) => {
                // The open episode ended where the catheter was taken out.
                if self.stop_recording("recording stopped: a new episode began (reset)", EpisodeOutcome::Unmarked) {
                    self.note(EventKind::Info, "recording stopped: a new episode began from the entry (start a new recording for it)");
                }
                s.lock().unwrap_or_else(|e| e.into_inner()).place(rig);
                self.goal_reached = false;
                self.stick.centre();
                self.render_inline();
                self.note(EventKind::Info, format!("new episode from the entry (seed {})", self.seed));
            }
            Err(e) => self.note(EventKind::Fault, format!("cannot reset: {e}")),
        }
    }

    fn home(&mut self) {
        if self.control.mode() != Mode::Manual {
            self.note(EventKind::Warning, "refused: homing is for manual mode (disengage first)");
        } else if self.rig.home(7) {
            self.note(EventKind::Info, "homing every axis");
        } else {
            self.note(EventKind::Warning, "this rig has no homing (the simulated rig starts at its entry: reset with the reset key)");
        }
    }

    /// The one way a session ends (or suspends) for a reason: the stick let
    /// go, zero command and stopped with the reason, that stopping tick run
    /// (so a recording's last tick is it), then, for an ending, the
    /// recording closed naming the reason and the session over. A
    /// suspension stops and records but leaves the session (and its
    /// recording) open: re-arming takes the operator.
    fn end(&mut self, e: Ending) {
        if self.ended {
            return;
        }
        self.stick.centre();
        self.cancel_engage();
        self.request(Request::End(e));
        let u = self.step();
        debug_assert_eq!(u.record.mode, Mode::Stopped);
        if e.ends() {
            self.note(EventKind::ModeChange, format!("{e}: the rig is stopped and the session ends"));
            self.shutdown_because(&format!("the session ended: {e}"));
        } else {
            self.note(EventKind::ModeChange, format!("{e}: the rig is stopped; re-arm to drive on"));
        }
    }

    fn shutdown(&mut self) {
        self.shutdown_because("the session ended");
    }

    fn shutdown_because(&mut self, why: &str) {
        if self.ended {
            return;
        }
        self.stick.centre();
        self.send_command(JoystickState::ZERO);
        self.rig.stop();
        if self.stop_recording(why, EpisodeOutcome::Unmarked) {
            // Wait (briefly) for the episode to be closed, so its event is the last word.
            let t0 = std::time::Instant::now();
            while t0.elapsed() < Duration::from_secs(5) {
                let open = self.episodes.recorder.shared.lock().map(|s| s.open.is_some() || s.closed == 0 && !s.failed && s.events.is_empty()).unwrap_or(false);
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
        self.rig.command(c);
        self.last_sent = c;
    }

    fn collect_device_events(&mut self) -> (bool, Vec<PadEvent>) {
        let mut notes = self.rig.take_events();
        if let Some(c) = &self.camera
            && let Ok(mut s) = c.shared.lock()
        {
            notes.append(&mut s.events);
        }
        let mut failed = false;
        if let Ok(mut s) = self.episodes.recorder.shared.lock() {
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

    /// Pad buttons: the stop button stops, the arm button re-arms; any
    /// press counts as operator input this tick (the override).
    fn pad_buttons(&mut self, events: Vec<PadEvent>) -> bool {
        let mut pressed = false;
        for e in events {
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
                    self.home();
                }
                PadEvent::Autonomy | PadEvent::Button(_) => pressed = true,
                PadEvent::Connected(n) => self.note(EventKind::Info, format!("pad connected: {n}")),
                PadEvent::Disconnected(n) => self.note(EventKind::Fault, format!("pad disconnected: {n}")),
            }
        }
        pressed
    }

    /// One control tick: inputs, the loop's decision, the rig, the pilot,
    /// the recorder; the snapshot for the clients.
    pub fn step(&mut self) -> TickUpdate {
        if let Some(m) = &self.mock {
            m.advance(self.loop_cfg.tick());
        }
        let now = self.clock.now();
        self.poll_policy_loading(None);
        self.poll_replay_loading(None);
        let (recording_failed, pad_events) = self.collect_device_events();
        if recording_failed {
            self.episodes.since = None;
            self.episodes.failed = true;
        }
        let pressed = self.pad_buttons(pad_events);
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

        self.take_answer();
        let telemetry = self.rig.telemetry(now);
        let inputs = TickInputs { pad, keyboard: self.stick.state(now.as_secs_f64()), frame_at, telemetry, proposal: self.bridge.proposal, replay: self.replay.input() };
        self.engage_if_fresh(&inputs, now.as_secs_f64());
        let mode_before = self.control.mode();
        let outcome = self.control.tick(&inputs);
        self.loop_events_from(outcome.events.clone());

        // To the rig: a replay to the view moves nothing.
        let to_rig = if outcome.mode == Mode::Replay && self.replay.to == ReplayTarget::View { JoystickState::ZERO } else { outcome.command };
        self.send_command(to_rig);
        if outcome.mode == Mode::Replay || mode_before == Mode::Replay {
            self.replay.advance();
        }
        self.feed_pilot(outcome.index, frame.as_deref(), frame_is_new, to_rig, telemetry.map(|t| t.positions));
        self.count_kept_up(outcome.mode, &outcome.faults);

        let record = TickRecord {
            tick: outcome.index,
            time: Timestamp::simulated(now.as_nanos() as u64, self.wall_start_ns),
            joystick: inputs.pad.stick.clamped_sum(inputs.keyboard),
            commanded: to_rig,
            mode: outcome.mode,
            source: outcome.source,
            intervention: outcome.intervention,
            positions: telemetry.map(|t| t.positions).unwrap_or_default(),
            plan: outcome.plan,
        };
        self.episodes.record(frame.as_ref(), record);
        let contact_before = self.contact;
        self.watch_catheter();
        self.walk_trial(super::trial_plan::TrialTick {
            now_s: now.as_secs_f64(),
            mode: self.control.mode(),
            intervention: record.intervention,
            goal_reached: self.goal_reached,
            contact_began: self.contact && !contact_before,
            simulated: self.rig.simulated().is_some(),
        });
        self.render_inline();
        self.update(outcome, record, inputs)
    }

    /// The trial's walker sees this tick; what it asks for is done.
    fn walk_trial(&mut self, t: super::trial_plan::TrialTick) {
        if let Some(w) = &mut self.trial {
            let a = w.tick(t);
            self.trial_actions(a);
        }
    }

    pub(super) fn trial_actions(&mut self, actions: Vec<super::trial_plan::TrialAction>) {
        use super::trial_plan::TrialAction as A;
        for a in actions {
            match a {
                A::Begin { target, episode } => {
                    if self.control.mode() == Mode::Autonomous {
                        self.request(super::core::Request::Disengage);
                    }
                    self.set_goal(target);
                    if self.rig.simulated().is_some() {
                        self.reset_episode();
                        // The same goal as the last attempt's is still a new
                        // start: the pilot hears it again (its episode begins).
                        self.goal_to_pilot(target);
                    } else {
                        let home = "the home key (o)";
                        self.note(EventKind::Info, format!("put the catheter back at the start: {home} retracts every axis to home (manual mode), then engage"));
                    }
                    self.start_recording_as(None, Some(episode));
                }
                A::Disengage => {
                    self.request(super::core::Request::Disengage);
                }
                A::CloseRecording(outcome, note) => {
                    self.stop_recording(&note, outcome);
                }
                A::Save(text) => {
                    if let Some(w) = &self.trial {
                        let path = w.setup.dir.join(super::trial_plan::PROGRESS_FILE);
                        self.episodes.recorder.send(super::recorder::RecMsg::WriteFile { path, bytes: text.into_bytes(), what: "the trial's progress".into() });
                    }
                }
                A::Note(text) => self.note(EventKind::Info, text),
            }
        }
    }

    /// On a rig with a simulated catheter: wall contact (an event when it
    /// begins: the advance crawls), and the goal (autonomy ends there).
    fn watch_catheter(&mut self) {
        let Some(sim) = self.rig.simulated() else { return };
        let (contact, reached) = {
            let s = sim.lock().unwrap_or_else(|e| e.into_inner());
            // One catheter state for the marks, the contact and the goal.
            let state = s.rig.state();
            let (tip, target) = s.rig.marks(&state, self.goal);
            self.marks = Some(super::session::CameraMarks { tip, target });
            (state.in_contact, self.goal.is_some_and(|g| s.rig.tip_on(&state, g)))
        };
        if contact && !self.contact {
            let slow = self.sim_cfg.catheter.contact_slowdown * 100.0;
            self.note(EventKind::Warning, format!("wall contact: the catheter touches the vessel wall (advance slowed to {slow:.0} % of the stick); rotate or pull back to free it"));
        }
        self.contact = contact;
        let Some(g) = self.goal else { return };
        if !reached || self.goal_reached {
            return;
        }
        self.goal_reached = true;
        self.note(EventKind::GoalReached, format!("{g} reached"));
        // The operator has the catheter back from the next tick (a policy
        // left driving pushed against the vessel's end until it handed back
        // on its own); a recording of the run is marked as a success.
        if self.control.mode() == Mode::Autonomous && self.request(Request::Disengage) {
            self.note(EventKind::Intervention, format!("goal {g} reached: autonomy handed back to the operator"));
            self.stop_recording(&format!("goal {g} reached"), EpisodeOutcome::Succeeded);
        }
    }

    fn update(&mut self, o: TickOutcome, record: TickRecord, inputs: TickInputs) -> TickUpdate {
        self.mode_ticks.count(&record);
        let [p50, p99] = self.jitter.percentiles([50.0, 99.0]);
        let camera_fps = match &self.camera {
            Some(c) => c.shared.lock().map(|s| s.fps).unwrap_or(0.0),
            None => self.loop_cfg.fps as f32,
        };
        let pad_name = self.pad.as_ref().and_then(|p| p.shared.lock().ok().and_then(|s| s.name.clone()));
        let mut faults = o.faults.clone();
        if std::mem::take(&mut self.episodes.failed) {
            faults.push(Fault::RecordingFailed);
        }
        let replaying = o.mode == Mode::Replay;
        let frame = if replaying && self.replay.to == ReplayTarget::View { self.replay.frame().or(self.last_frame.clone()) } else { self.last_frame.clone() };
        let now = self.clock.now();
        TickUpdate {
            record,
            wanted: o.wanted,
            faults,
            last_reason: self.control.last_reason(),
            goal: self.goal,
            goal_reached: self.goal_reached,
            frame,
            health: Health { rig: self.rig.describe(), rig_ok: self.rig.healthy(), camera_fps, pad: pad_name, jitter_p50_ms: p50 as f32, jitter_p99_ms: p99 as f32, overruns: self.overruns, log_file: self.log_file.clone() },
            recording: self.episodes.status(now),
            replay: self.replay.status(o.mode),
            policy: self.bridge.status(inputs.proposal, now.as_secs_f64(), o.index, self.loop_cfg.tick().as_secs_f64(), self.control.planned_ahead()),
            contact: self.contact,
            // Marks belong to the live picture, not a recorded one.
            marks: self.marks.filter(|_| !(replaying && self.replay.to == ReplayTarget::View)),
            trial: self.trial.as_ref().map(|w| w.status(now.as_secs_f64())),
        }
    }

    /// The report of the session so far.
    pub fn report(&self, ticks: u64) -> SessionReport {
        let [p50, p99, max] = self.jitter.percentiles([50.0, 99.0, 100.0]);
        SessionReport { ticks, mode_ticks: self.mode_ticks, overruns: self.overruns, jitter_p50_ms: p50, jitter_p99_ms: p99, jitter_max_ms: max }
    }
}
