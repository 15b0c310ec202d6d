//! The console's state, its messages and the one `update` that changes it.
//! `update` is pure: what should happen outside (a command to the session, a
//! look at the recordings folder) comes back as `Effect`s for the shell to do.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;

use ratatui::crossterm::event::KeyEvent;
use ratatui::layout::Rect;

use super::camera::CameraState;
use super::keys::{Action, KeyMap};
use super::theme::{ColourDepth, Theme};
use crate::control::session::{EpisodeOutcome, SessionCommand, TickUpdate};
use crate::control::{Ending, Request};
use crate::rig::{Axis, AxisLimits, AxisPositions, Event, EventKind, Frame, Mode, Target, Timestamp};

/// How many ticks of each axis the trend lines keep.
pub const TREND_LEN: usize = 120;
/// How many events the log keeps.
pub const EVENTS_KEPT: usize = 200;
/// Replay speeds the slower/faster keys step through.
pub const REPLAY_SPEEDS: [f32; 6] = [0.25, 0.5, 1.0, 2.0, 4.0, 8.0];

/// A recording the replay list offers.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordingEntry {
    pub name: String,
    pub path: PathBuf,
    pub bytes: u64,
    /// The operator's mark, read from the recording.
    pub outcome: EpisodeOutcome,
}

/// A question the operator must answer before something happens.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Question {
    Engage(Target),
    Discard,
    ReRecord,
    /// Leaving while recording or in autonomy: one more key to be sure.
    Quit,
}

/// What is open over the screen.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Dialog {
    Ask(Question),
    /// The list of recordings to replay.
    ReplayList,
}

/// Everything that happens to the console is one of these.
#[derive(Clone, Debug)]
pub enum Msg {
    Key(KeyEvent),
    /// The console's own clock (seconds since it started): camera refresh.
    Tick {
        now_s: f64,
    },
    Update(Box<TickUpdate>),
    Event(Event),
    Resize {
        width: u16,
        height: u16,
    },
    Recordings(Vec<RecordingEntry>),
    GoalImage(Target, Arc<Frame>),
    /// What the terminal delivered in one turn, in order: every key read
    /// (the stop key and Ctrl-C act first), and how many characters came
    /// as a bracketed paste (ignored: the console takes keys, not text).
    Input {
        keys: Vec<KeyEvent>,
        pasted: usize,
    },
    /// A signal, the terminal gone or failed: stop the rig and leave (or,
    /// for SIGTSTP, stop and suspend).
    End(Ending),
}

/// More keys than this in one turn are a burst (a paste into a terminal
/// without bracketed paste, or a stalled SSH link delivering held keys at
/// once): keys pressed that long ago must not move the catheter now, so
/// only the stop key and Ctrl-C act. A person types a few keys a turn.
pub const BURST_KEYS: usize = 24;

/// What `update` asks the shell to do.
#[derive(Clone, Debug, PartialEq)]
pub enum Effect {
    Session(SessionCommand),
    /// Read the recordings folder and answer with `Msg::Recordings`.
    ScanRecordings,
    /// The rig is stopped: give the terminal back and suspend the process
    /// (SIGTSTP's default); take the terminal again when continued.
    Suspend,
}

/// What the console knows about the rig at start (the session's words).
#[derive(Clone, Debug)]
pub struct AppSetup {
    pub rig: String,
    pub limits: AxisLimits,
    pub goal: Target,
    pub policy: PathBuf,
    pub recordings: PathBuf,
    pub operator: Option<String>,
    pub camera_fps: f64,
    pub show_camera: bool,
    pub log_file: Option<String>,
    pub key_releases: bool,
}

impl Default for AppSetup {
    fn default() -> Self {
        Self {
            rig: "sim".into(),
            limits: AxisLimits::default(),
            goal: Target::new(1).unwrap_or_else(|_| unreachable!()),
            policy: PathBuf::from("policies/demo"),
            recordings: PathBuf::from("recordings"),
            operator: None,
            camera_fps: 5.0,
            show_camera: true,
            log_file: None,
            key_releases: false,
        }
    }
}

pub struct App {
    pub setup: AppSetup,
    pub keys: KeyMap,
    pub size: Rect,
    pub now_s: f64,
    /// The newest snapshot from the session (default until the first arrives).
    pub latest: TickUpdate,
    pub connected: bool,
    prev: Option<(Timestamp, AxisPositions)>,
    /// Axis speeds from the last two snapshots, in the axis's unit per second.
    pub velocity: [f64; 3],
    /// The commanded state of each axis, newest last.
    pub trend: [VecDeque<f32>; 3],
    pub events: VecDeque<Event>,
    /// How many events the events pane is scrolled back from the newest
    /// (0: it follows the newest).
    pub events_back: usize,
    pub goal: Target,
    pub goal_images: [Option<Arc<Frame>>; 9],
    pub show_camera: bool,
    /// On a screen too small for the camera beside the gauges (80x24), the
    /// operator asked for it in place of the summary.
    pub camera_small: bool,
    /// Keys without an action the operator has pressed (each said once).
    pub unmapped_seen: std::collections::HashSet<String>,
    pub show_help: bool,
    pub dialog: Option<Dialog>,
    pub recordings: Vec<RecordingEntry>,
    pub list_index: usize,
    pub replay_speed: f32,
    pub camera: CameraState,
    pub theme: Theme,
    pub depth: ColourDepth,
    pub quit: bool,
    /// Why the console ended (its exit status follows from it).
    pub ending: Option<Ending>,
}

fn note(kind: EventKind, text: impl Into<String>) -> Event {
    Event::new(Timestamp::default(), kind, text)
}

impl App {
    pub fn new(setup: AppSetup, keys: KeyMap) -> Self {
        let goal = setup.goal;
        let show_camera = setup.show_camera;
        let camera = CameraState::new(setup.camera_fps);
        Self {
            setup,
            keys,
            size: Rect::new(0, 0, 80, 24),
            now_s: 0.0,
            latest: TickUpdate::default(),
            connected: false,
            prev: None,
            velocity: [0.0; 3],
            trend: Default::default(),
            events: VecDeque::new(),
            events_back: 0,
            goal,
            goal_images: Default::default(),
            show_camera,
            camera_small: false,
            unmapped_seen: Default::default(),
            show_help: false,
            dialog: None,
            recordings: Vec::new(),
            list_index: 0,
            replay_speed: 1.0,
            camera,
            theme: Theme::builtin_default(),
            depth: ColourDepth::TrueColour,
            quit: false,
            ending: None,
        }
    }

    /// What the shell does once, at start.
    pub fn start(&self) -> Vec<Effect> {
        vec![Effect::Session(SessionCommand::KeyReleases(self.setup.key_releases)), Effect::Session(SessionCommand::SetGoal(self.goal)), Effect::ScanRecordings]
    }

    pub fn mode(&self) -> Mode {
        self.latest.record.mode
    }

    pub fn recording_open(&self) -> bool {
        self.latest.recording.open.is_some()
    }

    /// A note of the console's own in the event log (stamped with the session's latest time).
    pub fn note(&mut self, kind: EventKind, text: impl Into<String>) {
        let mut e = note(kind, text);
        e.time = self.latest.record.time;
        self.push_event(e);
    }

    fn push_event(&mut self, e: Event) {
        tracing::info!(target: "console", kind = ?e.kind, "{}", e.text);
        // In time order: the session's start-up events can reach the console
        // after its own first note, though they happened before it.
        let at = self.events.iter().rposition(|x| x.time.monotonic_ns <= e.time.monotonic_ns).map_or(0, |i| i + 1);
        self.events.insert(at, e);
        // Scrolled back, the pane holds still while new events come.
        if self.events_back > 0 {
            self.events_back += 1;
        }
        while self.events.len() > EVENTS_KEPT {
            self.events.pop_front();
        }
        self.events_back = self.events_back.min(self.events.len().saturating_sub(1));
    }
}

fn send(c: SessionCommand) -> Effect {
    Effect::Session(c)
}

/// The one place the console's state changes.
pub fn update(app: &mut App, msg: Msg) -> Vec<Effect> {
    match msg {
        Msg::Input { keys, pasted } => on_input(app, keys, pasted),
        Msg::Key(k) => on_key(app, &k),
        Msg::End(e) => end(app, e),
        Msg::Tick { now_s } => {
            app.now_s = now_s;
            let area = super::view::camera_area(app);
            match (app.show_camera, area, app.latest.frame.clone()) {
                (true, Some(area), Some(frame)) => {
                    let n = app.camera.refreshes;
                    app.camera.refresh(&frame, area, now_s);
                    if app.camera.refreshes != n {
                        // The marks go with the picture they were taken with.
                        app.camera.shown = Some((frame, app.latest.marks));
                    }
                }
                _ => app.camera.clear(),
            }
            Vec::new()
        }
        Msg::Update(u) => {
            on_update(app, *u);
            Vec::new()
        }
        Msg::Event(e) => {
            let rescan = e.kind == EventKind::Recording;
            app.push_event(e);
            if rescan { vec![Effect::ScanRecordings] } else { Vec::new() }
        }
        Msg::Resize { width, height } => {
            app.size = Rect::new(0, 0, width, height);
            app.camera.invalidate();
            Vec::new()
        }
        Msg::Recordings(list) => {
            app.recordings = list;
            app.list_index = app.list_index.min(app.recordings.len().saturating_sub(1));
            Vec::new()
        }
        Msg::GoalImage(t, f) => {
            app.goal_images[t.index()] = Some(f);
            Vec::new()
        }
    }
}

/// One key, through the key map (the terminal's own signal keys first).
fn on_key(app: &mut App, k: &KeyEvent) -> Vec<Effect> {
    if let Some(e) = signal_key(k) {
        return end(app, e);
    }
    match app.keys.action(k) {
        Some((action, release)) => on_action(app, action, release),
        None => {
            // A key that does nothing says so, once: not silently ignored.
            let name = super::keys::KeySpec::from_event(k).map(|s| s.name()).unwrap_or_default();
            if k.kind == ratatui::crossterm::event::KeyEventKind::Press && !name.is_empty() && app.unmapped_seen.insert(name.clone()) {
                let help = app.keys.first_key("help");
                app.note(EventKind::Info, format!("{name} does nothing here ({help} lists the keys)"));
            }
            Vec::new()
        }
    }
}

/// In raw mode the terminal sends Ctrl-\ and Ctrl-Z as keys, not as
/// SIGQUIT and SIGTSTP: the console acts on them as on the signals.
fn signal_key(k: &KeyEvent) -> Option<Ending> {
    use ratatui::crossterm::event::{KeyCode, KeyEventKind, KeyModifiers};
    if k.kind == KeyEventKind::Release || !k.modifiers.contains(KeyModifiers::CONTROL) {
        return None;
    }
    match k.code {
        // 0x1C arrives as Ctrl-4; a terminal reporting keys in full says Ctrl-\.
        KeyCode::Char('\\' | '4') => Some(Ending::Sigquit),
        KeyCode::Char('z' | 'Z') => Some(Ending::Sigtstp),
        _ => None,
    }
}

/// Whether the key stops first: the stop key, Ctrl-C and the signal keys.
fn acts_first(app: &App, k: &KeyEvent) -> bool {
    use ratatui::crossterm::event::{KeyCode, KeyModifiers};
    let ctrl_c = k.modifiers.contains(KeyModifiers::CONTROL) && matches!(k.code, KeyCode::Char('c' | 'C'));
    ctrl_c || signal_key(k).is_some() || matches!(app.keys.action(k), Some((Action::Stop, false)))
}

/// All the input of one turn. The stop key, Ctrl-C and the signal keys act
/// before anything else in it; a paste is ignored; a burst of keys is
/// ignored but for those; the rest act in order, a run of one held stick
/// key as one press (it sets the stick, it does not add up).
fn on_input(app: &mut App, keys: Vec<KeyEvent>, pasted: usize) -> Vec<Effect> {
    let mut out = Vec::new();
    let (first, rest): (Vec<KeyEvent>, Vec<KeyEvent>) = keys.into_iter().partition(|k| acts_first(app, k));
    for k in &first {
        out.extend(on_key(app, k));
        if app.quit {
            return out;
        }
    }
    if pasted > 0 {
        app.note(EventKind::Warning, format!("pasted text ignored ({pasted} characters): the console takes keys, not text"));
    }
    if rest.len() > BURST_KEYS {
        // Keys held in a stalled link or pasted: moving on them now would be moving on the past.
        out.push(send(SessionCommand::CentreStick));
        app.note(EventKind::Warning, format!("{} keys arrived at once (a paste or a stalled link) and were ignored; only the stop key and Ctrl-C act in a burst", rest.len()));
        return out;
    }
    let mut last: Option<&KeyEvent> = None;
    for k in &rest {
        let repeat = last.is_some_and(|p| p.code == k.code && p.modifiers == k.modifiers && p.kind == k.kind) && matches!(app.keys.action(k), Some((Action::Stick(..), _)));
        last = Some(k);
        if !repeat {
            out.extend(on_key(app, k));
        }
        if app.quit {
            break;
        }
    }
    out
}

/// The operator left: the rig comes to rest (the stopping tick recorded)
/// before the terminal is given back.
fn quit(app: &mut App) -> Vec<Effect> {
    end(app, Ending::OperatorQuit)
}

/// Every ending of the console, through the session's one ending path.
fn end(app: &mut App, e: Ending) -> Vec<Effect> {
    app.dialog = None;
    if !e.ends() {
        app.note(EventKind::Warning, format!("{e}: the rig is stopped before the console is suspended; re-arm when back"));
        return vec![send(SessionCommand::CentreStick), send(SessionCommand::End(e)), Effect::Suspend];
    }
    if e != Ending::OperatorQuit {
        app.note(EventKind::Warning, format!("{e}: stopping the rig and leaving"));
    }
    app.quit = true;
    app.ending = Some(e);
    vec![send(SessionCommand::CentreStick), send(SessionCommand::End(e))]
}

/// Opens a question. Asked while the pilot or a replay drives, the
/// operator has the catheter back first: nothing moves while they read.
fn ask(app: &mut App, q: Question) -> Vec<Effect> {
    app.dialog = Some(Dialog::Ask(q));
    if matches!(app.mode(), Mode::Autonomous | Mode::Replay) {
        app.note(EventKind::Intervention, "handed back to the operator while the question is open");
        return vec![send(SessionCommand::CentreStick), send(SessionCommand::Loop(Request::Disengage))];
    }
    Vec::new()
}

fn on_update(app: &mut App, u: TickUpdate) {
    let first = !app.connected;
    app.connected = true;
    // In a trial the attempt sets the goal: the engage question and the
    // goal pane follow it.
    if let Some(c) = u.trial.as_ref().and_then(|t| t.current.as_ref()) {
        app.goal = c.target;
    }
    let now = (u.record.time, u.record.positions);
    if let Some((t0, p0)) = app.prev {
        let dt = now.0.monotonic_ns.saturating_sub(t0.monotonic_ns) as f64 * 1e-9;
        if dt > 0.0 {
            for (i, axis) in Axis::ALL.iter().enumerate() {
                app.velocity[i] = (now.1.get(*axis) - p0.get(*axis)) / dt;
            }
        }
    }
    app.prev = Some(now);
    for (i, axis) in Axis::ALL.iter().enumerate() {
        app.trend[i].push_back(u.record.commanded.get(*axis));
        while app.trend[i].len() > TREND_LEN {
            app.trend[i].pop_front();
        }
    }
    if let Some(r) = &u.replay {
        app.replay_speed = r.speed;
    }
    // A question about engaging only makes sense from manual.
    if matches!(app.dialog, Some(Dialog::Ask(Question::Engage(_))) | Some(Dialog::ReplayList)) && u.record.mode != Mode::Manual {
        app.dialog = None;
    }
    app.latest = u;
    if first {
        let rig = app.setup.rig.clone();
        app.note(EventKind::Info, format!("session up: rig {rig}"));
    }
}

fn on_action(app: &mut App, action: Action, release: bool) -> Vec<Effect> {
    // The stop key always acts, whatever is open.
    if action == Action::Stop {
        app.dialog = None;
        return vec![send(SessionCommand::CentreStick), send(SessionCommand::Loop(Request::Stop))];
    }
    if let Some(d) = app.dialog {
        match d {
            Dialog::Ask(q) => match action {
                Action::Confirm | Action::ReArm => {
                    app.dialog = None;
                    return answer_yes(app, q);
                }
                // Asked to leave, a second quit (q, Ctrl-C) or Esc leaves at once.
                Action::Quit | Action::Back if q == Question::Quit => {
                    app.dialog = None;
                    return quit(app);
                }
                Action::Stick(..) => {
                    // Never swallowed: the question goes, the stick key goes on.
                    app.dialog = None;
                    app.note(EventKind::Info, "question cancelled");
                }
                _ => {
                    app.dialog = None;
                    app.note(EventKind::Info, "question cancelled");
                    return Vec::new();
                }
            },
            Dialog::ReplayList => match action {
                Action::Stick(Axis::Translation, v) if app.mode() == Mode::Manual => {
                    if !release {
                        let n = app.recordings.len();
                        if n > 0 {
                            app.list_index = if v > 0.0 { app.list_index.saturating_sub(1) } else { (app.list_index + 1).min(n - 1) };
                        }
                    }
                    return Vec::new();
                }
                Action::ReArm | Action::Confirm | Action::Replay => {
                    app.dialog = None;
                    return match app.recordings.get(app.list_index).cloned() {
                        Some(r) => {
                            app.note(EventKind::Info, format!("replay {}", r.name));
                            vec![send(SessionCommand::LoadReplay(r.path)), send(SessionCommand::ReplaySpeed(app.replay_speed)), send(SessionCommand::Loop(Request::StartReplay))]
                        }
                        None => Vec::new(),
                    };
                }
                Action::Back => {
                    app.dialog = None;
                    return Vec::new();
                }
                Action::Stick(..) => {}
                Action::Quit => {}
                _ => return Vec::new(),
            },
        }
    }
    let mode = app.mode();
    match action {
        Action::Stick(..) => KeyMap::stick_key(action, release).map(|k| vec![send(SessionCommand::StickKey(k))]).unwrap_or_default(),
        Action::Centre => vec![send(SessionCommand::CentreStick)],
        Action::Stop => Vec::new(), // handled above
        Action::ReArm => {
            if mode == Mode::Stopped {
                vec![send(SessionCommand::Loop(Request::ReArm))]
            } else {
                Vec::new()
            }
        }
        Action::Goal(t) if app.latest.trial.is_some() => {
            app.note(EventKind::Warning, format!("{t}: in a trial each attempt's goal is the plan's"));
            Vec::new()
        }
        Action::Goal(t) => {
            app.goal = t;
            vec![send(SessionCommand::SetGoal(t))]
        }
        Action::CaptureGoal => match app.latest.frame.clone() {
            Some(f) => {
                app.goal_images[app.goal.index()] = Some(f);
                app.note(EventKind::Info, format!("{}: goal image set from the current frame", app.goal));
                vec![send(SessionCommand::CaptureGoal(app.goal))]
            }
            None => {
                app.note(EventKind::Warning, "no camera frame yet: no goal image taken");
                Vec::new()
            }
        },
        Action::Reset => vec![send(SessionCommand::ResetEpisode)],
        Action::Home => vec![send(SessionCommand::Home)],
        Action::Record => {
            if app.recording_open() {
                vec![send(SessionCommand::StopRecording { outcome: EpisodeOutcome::Unmarked })]
            } else {
                vec![send(SessionCommand::StartRecording { operator: app.setup.operator.clone() })]
            }
        }
        Action::MarkSucceeded => mark(app, EpisodeOutcome::Succeeded),
        Action::MarkFailed => mark(app, EpisodeOutcome::Failed),
        Action::Discard | Action::ReRecord => {
            if app.latest.recording.last.is_none() {
                app.note(EventKind::Info, "no closed episode to discard");
                Vec::new()
            } else {
                ask(app, if action == Action::Discard { Question::Discard } else { Question::ReRecord })
            }
        }
        Action::Replay => match mode {
            Mode::Replay => {
                let paused = app.latest.replay.as_ref().is_some_and(|r| r.paused);
                vec![send(SessionCommand::ReplayPause(!paused))]
            }
            Mode::Manual => {
                app.dialog = Some(Dialog::ReplayList);
                vec![Effect::ScanRecordings]
            }
            _ => Vec::new(),
        },
        Action::ReplayStep => vec![send(SessionCommand::ReplayStep)],
        Action::ReplaySlower | Action::ReplayFaster => {
            let i = REPLAY_SPEEDS.iter().position(|s| *s >= app.replay_speed).unwrap_or(2);
            let j = if action == Action::ReplayFaster { (i + 1).min(REPLAY_SPEEDS.len() - 1) } else { i.saturating_sub(1) };
            app.replay_speed = REPLAY_SPEEDS[j];
            vec![send(SessionCommand::ReplaySpeed(app.replay_speed))]
        }
        Action::Engage => match mode {
            Mode::Manual => {
                app.dialog = Some(Dialog::Ask(Question::Engage(app.goal)));
                // The policy idles in manual; it warms its window while the operator reads.
                vec![send(SessionCommand::WarmPolicy)]
            }
            Mode::Stopped => {
                app.note(EventKind::Info, "stopped: re-arm first (Enter)");
                Vec::new()
            }
            _ => Vec::new(),
        },
        Action::Disengage => vec![send(SessionCommand::Loop(Request::Disengage))],
        Action::Confirm => Vec::new(),
        Action::ToggleCamera => {
            let small = !super::view::camera_fits_beside(app.size);
            let shown = if small {
                app.camera_small = !app.camera_small;
                app.camera_small
            } else {
                app.show_camera = !app.show_camera;
                app.show_camera
            };
            app.camera.invalidate();
            let k = app.keys.first_key("camera");
            let text = match (shown, small) {
                (true, true) => format!("camera shown in place of the summary ({k} hides it)"),
                (true, false) => format!("camera shown ({k} hides it)"),
                (false, _) => format!("camera hidden ({k} shows it)"),
            };
            app.note(EventKind::Info, text);
            Vec::new()
        }
        Action::EventsOlder | Action::EventsNewer => {
            // A page is the pane's height less one line kept for context.
            let page = super::view::events_rows(app).saturating_sub(1).max(1);
            app.events_back = if action == Action::EventsOlder { app.events_back + page } else { app.events_back.saturating_sub(page) };
            app.events_back = app.events_back.min(app.events.len().saturating_sub(1));
            Vec::new()
        }
        Action::EventsNewest => {
            app.events_back = 0;
            Vec::new()
        }
        Action::ToggleHelp => {
            app.show_help = !app.show_help;
            Vec::new()
        }
        Action::Back if app.show_help => {
            app.show_help = false;
            Vec::new()
        }
        // Leaving would close a recording or end autonomy: asked first.
        Action::Back | Action::Quit if app.recording_open() || mode == Mode::Autonomous => ask(app, Question::Quit),
        Action::Back | Action::Quit => quit(app),
    }
}

fn mark(app: &mut App, outcome: EpisodeOutcome) -> Vec<Effect> {
    // In a trial the mark is the attempt's: it is counted and the next begins.
    if app.latest.trial.is_some() {
        return vec![send(SessionCommand::MarkAttempt(outcome))];
    }
    if app.latest.recording.last.is_none() && !app.recording_open() {
        app.note(EventKind::Info, "no episode to mark");
        return Vec::new();
    }
    if app.recording_open() {
        // Marking the open episode closes it with that outcome.
        vec![send(SessionCommand::StopRecording { outcome })]
    } else {
        vec![send(SessionCommand::MarkLastRecording(outcome))]
    }
}

fn answer_yes(app: &mut App, q: Question) -> Vec<Effect> {
    match q {
        Question::Engage(goal) => {
            let mut out = Vec::new();
            let loaded = app.latest.policy.as_ref().is_some_and(|p| p.checkpoint == app.setup.policy);
            if !loaded {
                out.push(send(SessionCommand::LoadPolicy(app.setup.policy.clone())));
            }
            out.push(send(SessionCommand::SetGoal(goal)));
            out.push(send(SessionCommand::Loop(Request::EngageAutonomy { goal, confirmed: true })));
            out
        }
        Question::Quit => quit(app),
        Question::Discard => vec![send(SessionCommand::DiscardLastRecording)],
        Question::ReRecord => vec![send(SessionCommand::DiscardLastRecording), send(SessionCommand::ResetEpisode), send(SessionCommand::StartRecording { operator: app.setup.operator.clone() })],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::session::{PolicyStatus, RecordingStatus, ReplayStatus};
    use crate::rig::StickKey;
    use crate::rig::{JoystickState, TickRecord};
    use ratatui::crossterm::event::{KeyCode, KeyEventKind};

    fn app() -> App {
        App::new(AppSetup { goal: Target::new(3).unwrap(), ..Default::default() }, KeyMap::default())
    }
    fn key(a: &mut App, c: KeyCode) -> Vec<Effect> {
        update(a, Msg::Key(KeyEvent::from(c)))
    }
    fn ch(a: &mut App, c: char) -> Vec<Effect> {
        key(a, KeyCode::Char(c))
    }
    fn in_mode(a: &mut App, mode: Mode) {
        let mut u = a.latest.clone();
        u.record.mode = mode;
        update(a, Msg::Update(Box::new(u)));
    }
    fn s(c: SessionCommand) -> Effect {
        Effect::Session(c)
    }

    #[test]
    fn start_sends_the_goal_and_how_keys_behave() {
        let a = app();
        let e = a.start();
        assert!(e.contains(&s(SessionCommand::SetGoal(Target::new(3).unwrap()))));
        assert!(e.contains(&s(SessionCommand::KeyReleases(false))));
        assert!(e.contains(&Effect::ScanRecordings));
    }

    #[test]
    fn stick_keys_go_to_the_session_in_every_mode() {
        for mode in [Mode::Manual, Mode::Autonomous, Mode::Replay, Mode::Stopped] {
            let mut a = app();
            in_mode(&mut a, mode);
            assert_eq!(ch(&mut a, 'w'), vec![s(SessionCommand::StickKey(StickKey::Press(Axis::Translation, 1.0)))], "{mode:?}");
            let mut r = KeyEvent::from(KeyCode::Left);
            r.kind = KeyEventKind::Release;
            assert_eq!(update(&mut a, Msg::Key(r)), vec![s(SessionCommand::StickKey(StickKey::Release(Axis::Rotation, -1.0)))]);
        }
    }

    #[test]
    fn a_key_that_does_nothing_says_so_once() {
        let mut a = app();
        assert!(ch(&mut a, 'k').is_empty());
        assert!(ch(&mut a, 'k').is_empty());
        let said: Vec<&Event> = a.events.iter().filter(|e| e.text.contains("does nothing")).collect();
        assert_eq!(said.len(), 1, "{said:?}");
        assert!(said[0].text.starts_with("k does nothing here (? lists the keys)"), "{}", said[0].text);
    }

    #[test]
    fn events_are_kept_in_time_order_whenever_they_arrive() {
        let mut a = app();
        let at = |s: u64, text: &str| Event::new(Timestamp { monotonic_ns: s * 1_000_000, wall_ns: 0 }, EventKind::Info, text);
        update(&mut a, Msg::Event(at(50, "session up")));
        update(&mut a, Msg::Event(at(10, "session ready")));
        update(&mut a, Msg::Event(at(60, "later")));
        let order: Vec<&str> = a.events.iter().map(|e| e.text.as_str()).collect();
        assert_eq!(order, ["session ready", "session up", "later"]);
    }

    #[test]
    fn a_stick_key_during_a_question_cancels_it_and_still_goes_on() {
        let mut a = app();
        assert_eq!(ch(&mut a, 'e'), vec![s(SessionCommand::WarmPolicy)], "the question warms the policy");
        assert_eq!(a.dialog, Some(Dialog::Ask(Question::Engage(Target::new(3).unwrap()))));
        assert_eq!(ch(&mut a, 'd'), vec![s(SessionCommand::StickKey(StickKey::Press(Axis::Rotation, 1.0)))]);
        assert_eq!(a.dialog, None);
    }

    #[test]
    fn goal_keys_select_and_capture() {
        let mut a = app();
        assert_eq!(ch(&mut a, '7'), vec![s(SessionCommand::SetGoal(Target::new(7).unwrap()))]);
        assert_eq!(a.goal.number(), 7);
        assert!(ch(&mut a, 'g').is_empty(), "no frame yet: nothing captured");
        let u = TickUpdate { frame: Some(Arc::new(Frame::new(4, 4))), ..Default::default() };
        update(&mut a, Msg::Update(Box::new(u)));
        assert_eq!(ch(&mut a, 'g'), vec![s(SessionCommand::CaptureGoal(Target::new(7).unwrap()))]);
        assert!(a.goal_images[6].is_some());
    }

    #[test]
    fn engaging_asks_first_then_loads_the_policy_and_engages() {
        let mut a = app();
        ch(&mut a, 'e');
        let e = ch(&mut a, 'y');
        let goal = Target::new(3).unwrap();
        assert_eq!(e, vec![s(SessionCommand::LoadPolicy(PathBuf::from("policies/demo"))), s(SessionCommand::SetGoal(goal)), s(SessionCommand::Loop(Request::EngageAutonomy { goal, confirmed: true })),]);
        // With the policy already loaded, Enter says yes too and nothing is reloaded.
        let mut u = a.latest.clone();
        u.policy = Some(PolicyStatus { checkpoint: PathBuf::from("policies/demo"), ..Default::default() });
        update(&mut a, Msg::Update(Box::new(u)));
        ch(&mut a, 'e');
        let e = key(&mut a, KeyCode::Enter);
        assert_eq!(e.len(), 2);
        // Any other key says no.
        ch(&mut a, 'e');
        assert!(ch(&mut a, 'c').is_empty());
        assert_eq!(a.dialog, None);
        // Not from stopped.
        in_mode(&mut a, Mode::Stopped);
        ch(&mut a, 'e');
        assert_eq!(a.dialog, None);
    }

    #[test]
    fn stop_always_acts_and_rearm_only_when_stopped() {
        let mut a = app();
        ch(&mut a, 'e');
        assert_eq!(ch(&mut a, ' '), vec![s(SessionCommand::CentreStick), s(SessionCommand::Loop(Request::Stop))]);
        assert_eq!(a.dialog, None);
        assert!(key(&mut a, KeyCode::Enter).is_empty(), "manual: nothing to re-arm");
        in_mode(&mut a, Mode::Stopped);
        assert_eq!(key(&mut a, KeyCode::Enter), vec![s(SessionCommand::Loop(Request::ReArm))]);
        in_mode(&mut a, Mode::Autonomous);
        assert_eq!(ch(&mut a, 'm'), vec![s(SessionCommand::Loop(Request::Disengage))]);
    }

    #[test]
    fn recording_keys() {
        let mut a = app();
        assert_eq!(ch(&mut a, 'r'), vec![s(SessionCommand::StartRecording { operator: None })]);
        assert!(ch(&mut a, '+').is_empty(), "nothing to mark yet");
        let mut u = a.latest.clone();
        u.recording = RecordingStatus { open: Some("recordings/ep-0001.mcap".into()), ..Default::default() };
        update(&mut a, Msg::Update(Box::new(u.clone())));
        assert_eq!(ch(&mut a, 'r'), vec![s(SessionCommand::StopRecording { outcome: EpisodeOutcome::Unmarked })]);
        assert_eq!(ch(&mut a, '+'), vec![s(SessionCommand::StopRecording { outcome: EpisodeOutcome::Succeeded })]);
        u.recording = RecordingStatus { open: None, closed: 1, last: Some("recordings/ep-0001.mcap".into()), ..Default::default() };
        update(&mut a, Msg::Update(Box::new(u)));
        assert_eq!(ch(&mut a, '-'), vec![s(SessionCommand::MarkLastRecording(EpisodeOutcome::Failed))]);
        assert!(ch(&mut a, 'u').is_empty());
        assert_eq!(a.dialog, Some(Dialog::Ask(Question::Discard)));
        assert_eq!(ch(&mut a, 'y'), vec![s(SessionCommand::DiscardLastRecording)]);
        ch(&mut a, 'R');
        assert_eq!(ch(&mut a, 'y'), vec![s(SessionCommand::DiscardLastRecording), s(SessionCommand::ResetEpisode), s(SessionCommand::StartRecording { operator: None })]);
        // A recording event makes the console look at the folder again.
        let e = update(&mut a, Msg::Event(Event::new(Timestamp::default(), EventKind::Recording, "closed")));
        assert_eq!(e, vec![Effect::ScanRecordings]);
    }

    #[test]
    fn replay_list_choose_play_pause_speed_step() {
        let mut a = app();
        assert_eq!(ch(&mut a, 'p'), vec![Effect::ScanRecordings]);
        assert_eq!(a.dialog, Some(Dialog::ReplayList));
        let list: Vec<RecordingEntry> = (1..=3).map(|i| RecordingEntry { name: format!("ep-{i}.mcap"), path: format!("recordings/ep-{i}.mcap").into(), bytes: 1000, outcome: EpisodeOutcome::Unmarked }).collect();
        update(&mut a, Msg::Recordings(list));
        assert!(key(&mut a, KeyCode::Down).is_empty(), "in the list, arrows move the choice");
        assert_eq!(a.list_index, 1);
        assert_eq!(key(&mut a, KeyCode::Enter), vec![s(SessionCommand::LoadReplay("recordings/ep-2.mcap".into())), s(SessionCommand::ReplaySpeed(1.0)), s(SessionCommand::Loop(Request::StartReplay)),]);
        let mut u = a.latest.clone();
        u.record.mode = Mode::Replay;
        u.replay = Some(ReplayStatus { path: "recordings/ep-2.mcap".into(), tick: 5, ticks: 90, speed: 1.0, paused: false, playing: true, to_rig: false, recorded: None });
        update(&mut a, Msg::Update(Box::new(u)));
        assert_eq!(ch(&mut a, 'p'), vec![s(SessionCommand::ReplayPause(true))]);
        assert_eq!(ch(&mut a, ']'), vec![s(SessionCommand::ReplaySpeed(2.0))]);
        assert_eq!(ch(&mut a, '['), vec![s(SessionCommand::ReplaySpeed(1.0))]);
        assert_eq!(ch(&mut a, '.'), vec![s(SessionCommand::ReplayStep)]);
        // In replay the arrows are the operator's override, not the list.
        assert_eq!(key(&mut a, KeyCode::Down), vec![s(SessionCommand::StickKey(StickKey::Press(Axis::Translation, -1.0)))]);
    }

    #[test]
    fn updates_feed_trends_velocity_and_events() {
        let mut a = app();
        for i in 0..3u64 {
            let record = TickRecord {
                tick: i,
                time: Timestamp { monotonic_ns: i * 100_000_000, wall_ns: 0 },
                commanded: JoystickState::new(0.5, 0.0, 0.0),
                positions: AxisPositions { translation_mm: i as f64 * 2.0, rotation_deg: 0.0, knob_deg: 0.0 },
                ..Default::default()
            };
            let u = TickUpdate { record, ..Default::default() };
            update(&mut a, Msg::Update(Box::new(u)));
        }
        assert!((a.velocity[0] - 20.0).abs() < 1e-9, "{:?}", a.velocity);
        assert_eq!(a.trend[0].len(), 3);
        assert!(a.connected);
        assert!(a.events.iter().any(|e| e.text.contains("session up")));
    }

    #[test]
    fn esc_closes_help_first_then_quits_bringing_the_rig_to_rest() {
        let mut a = app();
        ch(&mut a, '?');
        assert!(a.show_help);
        assert!(key(&mut a, KeyCode::Esc).is_empty());
        assert!(!a.show_help && !a.quit);
        let e = key(&mut a, KeyCode::Esc);
        assert!(a.quit);
        assert_eq!(e, vec![s(SessionCommand::CentreStick), s(SessionCommand::End(Ending::OperatorQuit))]);
        assert_eq!(a.ending.map(Ending::exit_code), Some(0));
        let mut b = app();
        let e = update(&mut b, Msg::End(Ending::Sighup));
        assert!(b.quit && e.contains(&s(SessionCommand::End(Ending::Sighup))));
        assert_eq!(b.ending, Some(Ending::Sighup), "the exit status names the signal");
    }

    /// Recording or in autonomy, one Esc or q does not end the session: a
    /// question does; a second quit key, Esc or yes leaves; anything else
    /// stays. A signal still leaves at once.
    #[test]
    fn leaving_while_recording_or_autonomous_is_asked_first() {
        let recording = |a: &mut App| {
            let mut u = a.latest.clone();
            u.recording = RecordingStatus { open: Some("recordings/ep-0001.mcap".into()), ..Default::default() };
            update(a, Msg::Update(Box::new(u)));
        };
        let quits = |e: &[Effect]| e.iter().any(|e| matches!(e, Effect::Session(SessionCommand::End(_))));
        for first in [KeyCode::Esc, KeyCode::Char('q')] {
            for (second, leaves) in [(KeyCode::Esc, true), (KeyCode::Char('q'), true), (KeyCode::Char('y'), true), (KeyCode::Enter, true), (KeyCode::Char('n'), false)] {
                for autonomous in [false, true] {
                    let mut a = app();
                    if autonomous {
                        in_mode(&mut a, Mode::Autonomous);
                    } else {
                        recording(&mut a);
                    }
                    let e = key(&mut a, first);
                    assert!(!a.quit && !quits(&e) && a.dialog == Some(Dialog::Ask(Question::Quit)), "{first:?} left at once");
                    let e = key(&mut a, second);
                    assert_eq!((a.quit, quits(&e)), (leaves, leaves), "{first:?} then {second:?}");
                    assert!(a.dialog.is_none());
                }
            }
        }
        // Ctrl-C twice leaves.
        let mut a = app();
        recording(&mut a);
        let ctrl_c = || Msg::Key(KeyEvent::new(KeyCode::Char('c'), ratatui::crossterm::event::KeyModifiers::CONTROL));
        update(&mut a, ctrl_c());
        assert!(!a.quit);
        assert!(quits(&update(&mut a, ctrl_c())) && a.quit);
        // A signal does not ask.
        let mut a = app();
        recording(&mut a);
        assert!(quits(&update(&mut a, Msg::End(Ending::Sigterm))) && a.quit);
        // Neither recording nor autonomous: q leaves at once, as before.
        let mut a = app();
        assert!(quits(&ch(&mut a, 'q')) && a.quit);
    }

    fn keys(text: &str) -> Vec<KeyEvent> {
        text.chars().map(|c| KeyEvent::from(KeyCode::Char(c))).collect()
    }
    fn input(a: &mut App, keys: Vec<KeyEvent>, pasted: usize) -> Vec<Effect> {
        update(a, Msg::Input { keys, pasted })
    }
    fn ctrl(c: char) -> KeyEvent {
        KeyEvent::new(KeyCode::Char(c), ratatui::crossterm::event::KeyModifiers::CONTROL)
    }
    fn stick_presses(e: &[Effect]) -> usize {
        e.iter().filter(|e| matches!(e, Effect::Session(SessionCommand::StickKey(StickKey::Press(..))))).count()
    }

    /// The second sweep's class 1: the stop is never queued behind anything.
    #[test]
    fn the_stop_key_acts_first_in_a_turn_s_input_and_a_burst_moves_nothing() {
        // Held keys delivered at once by a stalled link, the stop among them:
        // the stop is the first thing done, and the stale keys move nothing.
        let mut a = app();
        let mut burst = keys(&"w".repeat(600));
        burst.push(KeyEvent::from(KeyCode::Char(' ')));
        burst.extend(keys(&"w".repeat(400)));
        let e = input(&mut a, burst, 0);
        assert_eq!(e[..2], [s(SessionCommand::CentreStick), s(SessionCommand::Loop(Request::Stop))]);
        assert_eq!(stick_presses(&e), 0, "a burst does not drive");
        assert!(a.events.iter().any(|e| e.text.contains("1000 keys arrived at once")), "said once, with the count");
        // A pasted 10,000 characters of text start nothing (no recording, no reset, no goal image).
        let mut a = app();
        let e = input(&mut a, keys(&"rng1w".repeat(2000)), 0);
        assert!(e.iter().all(|e| *e == s(SessionCommand::CentreStick)), "{:?}", &e[..e.len().min(4)]);
        let e = input(&mut a, Vec::new(), 10_000);
        assert!(e.is_empty());
        assert!(a.events.iter().any(|e| e.text.contains("pasted text ignored (10000 characters)")));
        // A person's few keys act in order; one held stick key repeating is one press.
        let mut a = app();
        let e = input(&mut a, keys("wwwwd"), 0);
        assert_eq!(stick_presses(&e), 2, "{e:?}");
        // Ctrl-C in a burst still acts: it asks to leave (recording), and a second leaves.
        let mut a = app();
        let mut u = a.latest.clone();
        u.recording = RecordingStatus { open: Some("recordings/ep.mcap".into()), ..Default::default() };
        update(&mut a, Msg::Update(Box::new(u)));
        let mut burst = keys(&"x".repeat(100));
        burst.push(ctrl('c'));
        input(&mut a, burst, 0);
        assert_eq!(a.dialog, Some(Dialog::Ask(Question::Quit)));
    }

    /// A question opened while the pilot drives hands back first.
    #[test]
    fn a_question_opened_in_autonomy_hands_back_first() {
        for k in [ctrl('c'), KeyEvent::from(KeyCode::Char('q')), KeyEvent::from(KeyCode::Esc)] {
            let mut a = app();
            in_mode(&mut a, Mode::Autonomous);
            let e = update(&mut a, Msg::Key(k));
            assert_eq!(e, vec![s(SessionCommand::CentreStick), s(SessionCommand::Loop(Request::Disengage))], "{k:?}");
            assert_eq!(a.dialog, Some(Dialog::Ask(Question::Quit)));
            assert!(!a.quit);
        }
        // Discarding in autonomy: the same.
        let mut a = app();
        let mut u = a.latest.clone();
        u.recording = RecordingStatus { last: Some("recordings/ep.mcap".into()), ..Default::default() };
        u.record.mode = Mode::Autonomous;
        update(&mut a, Msg::Update(Box::new(u)));
        assert!(ch(&mut a, 'u').contains(&s(SessionCommand::Loop(Request::Disengage))));
        // In manual nothing is sent.
        let mut a = app();
        let mut u = a.latest.clone();
        u.recording = RecordingStatus { open: Some("recordings/ep.mcap".into()), ..Default::default() };
        update(&mut a, Msg::Update(Box::new(u)));
        assert!(ch(&mut a, 'q').is_empty());
    }

    /// Ctrl-\ and Ctrl-Z in raw mode are the terminal's SIGQUIT and SIGTSTP.
    #[test]
    fn the_terminal_s_signal_keys_end_or_suspend_through_the_one_ending() {
        let mut a = app();
        in_mode(&mut a, Mode::Autonomous);
        let e = update(&mut a, Msg::Key(ctrl('4')));
        assert_eq!(e, vec![s(SessionCommand::CentreStick), s(SessionCommand::End(Ending::Sigquit))]);
        assert!(a.quit && a.ending == Some(Ending::Sigquit));
        let mut a = app();
        let e = update(&mut a, Msg::Key(ctrl('\\')));
        assert!(e.contains(&s(SessionCommand::End(Ending::Sigquit))));
        let mut a = app();
        in_mode(&mut a, Mode::Autonomous);
        let e = update(&mut a, Msg::Key(ctrl('z')));
        assert_eq!(e, vec![s(SessionCommand::CentreStick), s(SessionCommand::End(Ending::Sigtstp)), Effect::Suspend], "stopped before suspended");
        assert!(!a.quit);
    }
}
