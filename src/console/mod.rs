//! The operator console: a terminal UI in the Elm style (state, messages, a
//! pure update, a draw that only reads), on tokio. It talks to the session
//! (the control loop and its devices) in messages only: it never touches a
//! device.

pub mod app;
pub mod bench;
pub mod camera;
pub mod keys;
pub mod theme;
pub mod view;

#[cfg(test)]
mod snapshots;

use std::io;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use ratatui::crossterm::event::{DisableBracketedPaste, EnableBracketedPaste, Event as TermEvent, KeyboardEnhancementFlags, PopKeyboardEnhancementFlags, PushKeyboardEnhancementFlags};
use ratatui::crossterm::execute;
use ratatui::crossterm::terminal::supports_keyboard_enhancement;

pub use app::{App, AppSetup, Effect, Msg, RecordingEntry, update};
pub use keys::{Action, KeyMap};
pub use theme::{ColourDepth, Theme};

use crate::config::Config;
use crate::control::ending::suspend_now;
use crate::control::session::{SessionCommand, SessionHandle};
use crate::control::{Ending, Signals};
use crate::rig::{EventKind, Frame, Mode, Target};

/// The console redraws at most this often (and only when something changed).
pub const REDRAW_HZ: f64 = 30.0;

pub struct ConsoleOptions {
    pub config: Config,
    /// The folder user themes are looked up in (`<config dir>/themes/`).
    pub config_dir: PathBuf,
    pub setup: AppSetup,
}

/// Builds the app as the terminal will show it: key map, theme (with
/// NO_COLOR and the terminal's colour depth), warnings as events.
pub fn build_app(opts: &ConsoleOptions, no_colour: bool, depth: ColourDepth) -> App {
    // The config was checked when it was read; a key map that fails here is the defaults.
    let keys = KeyMap::from_config(&opts.config.keys).unwrap_or_default();
    let mut app = App::new(opts.setup.clone(), keys);
    let (theme, warning) = Theme::load(&opts.config.theme, &opts.config_dir, no_colour, depth);
    app.theme = theme;
    app.depth = depth;
    if let Some(w) = warning {
        app.note(EventKind::Warning, w);
    }
    app
}

/// The recordings in `dir` (and one level of folders below), newest name first.
pub fn scan_recordings(dir: &Path) -> Vec<RecordingEntry> {
    fn mcaps(d: &Path, root: &Path, out: &mut Vec<RecordingEntry>, folders: &mut Vec<PathBuf>) {
        let Ok(rd) = std::fs::read_dir(d) else { return };
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                folders.push(p);
            } else if p.extension().is_some_and(|x| x == "mcap") {
                let bytes = e.metadata().map(|m| m.len()).unwrap_or(0);
                let name = p.strip_prefix(root).unwrap_or(&p).display().to_string();
                let outcome = crate::control::session::outcome_of(&p);
                out.push(RecordingEntry { name, path: p, bytes, outcome });
            }
        }
    }
    let mut out = Vec::new();
    let mut folders = Vec::new();
    mcaps(dir, dir, &mut out, &mut folders);
    for f in folders {
        mcaps(&f, dir, &mut out, &mut Vec::new());
    }
    out.sort_by(|a, b| b.name.cmp(&a.name));
    out
}

/// Goal images kept for the rig: `<dir>/P1.png` .. `P9.png`.
pub fn load_goal_images(dir: &Path) -> Vec<(Target, Arc<Frame>)> {
    let mut out = Vec::new();
    for t in Target::all() {
        if let Some(f) = Frame::open_image(&dir.join(format!("{t}.png"))) {
            out.push((t, Arc::new(f)));
        }
    }
    out
}

/// Runs the console on `handle` until the operator quits or a signal comes.
/// Whatever ends it (the quit key, INT, TERM, HUP, QUIT, the terminal
/// going, a panic) the rig is stopped and any recording closed before the
/// terminal is restored. The answer is what ended it, for the exit status.
pub fn run(handle: SessionHandle, opts: ConsoleOptions) -> io::Result<Ending> {
    let signals = Signals::install()?;
    let handle = Arc::new(Mutex::new(handle));
    // A panic stops the rig first (then ratatui's hook restores the terminal).
    // try_init: a terminal that cannot be set up is an error, not a panic.
    let mut terminal = ratatui::try_init()?;
    {
        let h = handle.clone();
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if let Ok(g) = h.try_lock() {
                let _ = g.send(SessionCommand::CentreStick);
                let _ = g.send(SessionCommand::End(Ending::ConsoleFailed));
            }
            prev(info);
        }));
    }
    let enhanced = supports_keyboard_enhancement().unwrap_or(false) && execute!(io::stdout(), PushKeyboardEnhancementFlags(KeyboardEnhancementFlags::REPORT_EVENT_TYPES)).is_ok();
    // A paste comes as one event, not as keystrokes (it is ignored).
    let _ = execute!(io::stdout(), EnableBracketedPaste);
    let mut opts = opts;
    opts.setup.key_releases = enhanced;
    let no_colour = std::env::var_os("NO_COLOR").is_some_and(|v| !v.is_empty());
    let mut app = build_app(&opts, no_colour, ColourDepth::from_env());
    if opts.config.camera.protocol != "halfblocks" {
        // Asks the terminal (before anything else reads its answers).
        match ratatui_image::picker::Picker::from_query_stdio() {
            Ok(mut p) => {
                match opts.config.camera.protocol.as_str() {
                    "sixel" => p.set_protocol_type(ratatui_image::picker::ProtocolType::Sixel),
                    "kitty" => p.set_protocol_type(ratatui_image::picker::ProtocolType::Kitty),
                    _ => {}
                }
                app.camera = camera::CameraState::with_picker(p, opts.config.camera.fps);
            }
            Err(e) => app.note(EventKind::Warning, format!("camera view: the terminal did not answer ({e}); using halfblocks")),
        }
    }
    if let Ok(size) = terminal.size() {
        update(&mut app, Msg::Resize { width: size.width, height: size.height });
    }
    app.note(EventKind::Info, if enhanced { "keyboard stick: hold to move" } else { "keyboard stick: moves while a key repeats" });
    let goal_dir = opts.config.goal_dir(&opts.setup.rig);
    for (t, f) in load_goal_images(&goal_dir) {
        update(&mut app, Msg::GoalImage(t, f));
    }
    let input = spawn_input_thread()?;
    let shell = Shell { handle: &handle, signals: &signals, recordings: &opts.config.recordings, enhanced };
    let result = tokio::runtime::Builder::new_current_thread().enable_time().build().and_then(|rt| rt.block_on(event_loop(&mut terminal, &mut app, &shell, input)));
    // Whatever ended the loop, the rig is at rest before the terminal is
    // given back: the ending is sent again (the session takes the first).
    let effects = if app.quit { vec![Effect::Session(SessionCommand::End(app.ending.unwrap_or(Ending::ConsoleFailed)))] } else { update(&mut app, Msg::End(Ending::ConsoleFailed)) };
    shell.perform(&mut app, effects);
    wait_for_session_end(&handle, Duration::from_millis(1500));
    leave_terminal(enhanced);
    result.map(|()| app.ending.unwrap_or(Ending::ConsoleFailed))
}

/// Gives the terminal back as it was (a suspension, or the end).
fn leave_terminal(enhanced: bool) {
    if enhanced {
        let _ = execute!(io::stdout(), PopKeyboardEnhancementFlags);
    }
    let _ = execute!(io::stdout(), DisableBracketedPaste);
    ratatui::restore();
}

/// Takes the terminal again after a suspension.
fn enter_terminal(terminal: &mut ratatui::DefaultTerminal, enhanced: bool) -> io::Result<()> {
    ratatui::crossterm::terminal::enable_raw_mode()?;
    execute!(io::stdout(), ratatui::crossterm::terminal::EnterAlternateScreen, EnableBracketedPaste)?;
    if enhanced {
        let _ = execute!(io::stdout(), PushKeyboardEnhancementFlags(KeyboardEnhancementFlags::REPORT_EVENT_TYPES));
    }
    terminal.clear()
}

/// Waits a little for the session to end after its ending (it records the
/// stopping tick, closes the recording and stops the rig).
fn wait_for_session_end(handle: &Mutex<SessionHandle>, within: Duration) {
    let start = Instant::now();
    while start.elapsed() < within {
        let gone = handle.lock().map(|h| h.send(SessionCommand::CentreStick).is_err()).unwrap_or(true);
        if gone {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Everything the terminal delivered in one read, as the loop takes it.
type InputBatch = io::Result<Vec<TermEvent>>;

/// The most events one batch holds (a paste of megabytes is many batches,
/// each a burst).
const BATCH_MAX: usize = 4096;

/// Reads the terminal on a thread of its own: each batch is all the input
/// that had arrived (a burst is read whole, never left queued until the
/// next key). crossterm's /dev/tty source (the `use-dev-tty` feature) polls
/// level-triggered: its default source read 1 KB at a time on an
/// edge-triggered poll and left the rest of a burst in the kernel until
/// another key came.
fn spawn_input_thread() -> io::Result<tokio::sync::mpsc::UnboundedReceiver<InputBatch>> {
    use ratatui::crossterm::event::{poll, read};
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    std::thread::Builder::new().name("console-input".into()).spawn(move || {
        loop {
            let batch = read().map(|first| {
                let mut batch = vec![first];
                // What is already there (a burst arrives within a millisecond).
                while batch.len() < BATCH_MAX && poll(Duration::from_millis(1)).unwrap_or(false) {
                    match read() {
                        Ok(e) => batch.push(e),
                        Err(_) => break,
                    }
                }
                batch
            });
            let failed = batch.is_err();
            if tx.send(batch).is_err() || failed {
                return;
            }
        }
    })?;
    Ok(rx)
}

/// What the console's shell holds to carry out effects.
struct Shell<'a> {
    handle: &'a Mutex<SessionHandle>,
    signals: &'a Signals,
    recordings: &'a Path,
    enhanced: bool,
}

impl Shell<'_> {
    /// Carries out the effects; says whether one asked to suspend.
    fn perform(&self, app: &mut App, effects: Vec<Effect>) -> bool {
        let mut queue = effects;
        let mut suspend = false;
        while !queue.is_empty() {
            let mut next = Vec::new();
            for e in queue {
                match e {
                    Effect::Session(c) => {
                        let ending = matches!(c, SessionCommand::Shutdown | SessionCommand::End(_));
                        let sent = self.handle.lock().map(|h| h.send(c).is_ok()).unwrap_or(false);
                        if !sent && !ending && !app.quit {
                            app.note(EventKind::Fault, "the session has ended: quit (q) and start the console again");
                        }
                    }
                    Effect::ScanRecordings => next.extend(update(app, Msg::Recordings(scan_recordings(self.recordings)))),
                    Effect::Suspend => suspend = true,
                }
            }
            queue = next;
        }
        suspend
    }

    /// The rig is stopped (the session confirms it, or 300 ms pass): the
    /// terminal goes back to the shell and the process stops until continued.
    fn suspend(&self, terminal: &mut ratatui::DefaultTerminal, app: &mut App) -> io::Result<()> {
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(300) {
            let u = self.handle.lock().ok().and_then(|h| h.take_update());
            if let Some(u) = u {
                let stopped = u.record.mode == Mode::Stopped;
                update(app, Msg::Update(Box::new(u)));
                if stopped {
                    break;
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        leave_terminal(self.enhanced);
        println!("cathnav: suspended with the rig stopped; `fg` brings the console back (re-arm to drive)");
        suspend_now();
        enter_terminal(terminal, self.enhanced)?;
        app.camera.invalidate();
        app.note(EventKind::Info, "back from the suspension: the rig is stopped; re-arm to drive");
        Ok(())
    }
}

/// Splits a turn's terminal events into the input message and resizes.
fn input_message(events: Vec<TermEvent>) -> (Msg, Option<(u16, u16)>) {
    let mut keys = Vec::new();
    let mut pasted = 0;
    let mut resize = None;
    for e in events {
        match e {
            TermEvent::Key(k) => keys.push(k),
            TermEvent::Paste(text) => pasted += text.chars().count(),
            TermEvent::Resize(w, h) => resize = Some((w, h)),
            _ => {}
        }
    }
    (Msg::Input { keys, pasted }, resize)
}

async fn event_loop(terminal: &mut ratatui::DefaultTerminal, app: &mut App, shell: &Shell<'_>, mut input: tokio::sync::mpsc::UnboundedReceiver<InputBatch>) -> io::Result<()> {
    let start = Instant::now();
    let effects = app.start();
    shell.perform(app, effects);
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / REDRAW_HZ));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut dirty = true;
    let mut input_open = true;
    while !app.quit {
        let mut effects = tokio::select! {
            batch = input.recv(), if input_open => {
                // Every batch already there: all the input of this turn at once.
                let mut events = Vec::new();
                let mut ended = None;
                let mut next = batch;
                loop {
                    match next {
                        Some(Ok(b)) => events.extend(b),
                        Some(Err(e)) => ended = Some(Err(e)),
                        None => ended = Some(Ok(())),
                    }
                    match input.try_recv() {
                        Ok(b) => next = Some(b),
                        Err(_) => break,
                    }
                }
                dirty = true;
                let (msg, resize) = input_message(events);
                let mut out = update(app, msg);
                if let Some((width, height)) = resize {
                    out.extend(update(app, Msg::Resize { width, height }));
                }
                match ended {
                    Some(Err(e)) if !app.quit => {
                        out.extend(update(app, Msg::End(Ending::ConsoleFailed)));
                        shell.perform(app, out);
                        return Err(e);
                    }
                    Some(_) => {
                        input_open = false;
                        out.extend(update(app, Msg::End(Ending::TerminalClosed)));
                    }
                    None => {}
                }
                out
            }
            _ = tick.tick() => {
                let mut out = Vec::new();
                if let Some(e) = shell.signals.take() {
                    out.extend(update(app, Msg::End(e)));
                }
                let (u, evs) = match shell.handle.lock() {
                    Ok(h) => (h.take_update(), h.drain_events()),
                    Err(_) => (None, Vec::new()),
                };
                if let Some(u) = u {
                    out.extend(update(app, Msg::Update(Box::new(u))));
                    dirty = true;
                }
                for e in evs {
                    out.extend(update(app, Msg::Event(e)));
                    dirty = true;
                }
                out.extend(update(app, Msg::Tick { now_s: start.elapsed().as_secs_f64() }));
                if std::mem::take(&mut dirty)
                    && let Err(e) = terminal.draw(|f| view::draw(app, f))
                {
                    // The terminal is gone (a hung-up SSH link, a killed
                    // tmux): what this turn asked (a signal's ending) is
                    // carried out before the error ends the loop. Returning
                    // first left the session driving, its recording open,
                    // and the process waiting on it for ever.
                    out.extend(update(app, Msg::End(app.ending.unwrap_or(Ending::ConsoleFailed))));
                    shell.perform(app, out);
                    return Err(e);
                }
                out
            }
        };
        // A signal that came while the input was handled acts this turn too.
        if !app.quit
            && let Some(e) = shell.signals.take()
        {
            effects.extend(update(app, Msg::End(e)));
        }
        if shell.perform(app, effects) {
            shell.suspend(terminal, app)?;
            dirty = true;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recordings_are_found_one_folder_deep_newest_name_first() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("P3")).unwrap();
        std::fs::write(d.path().join("P3/P3-2026-01-02.mcap"), b"12345").unwrap();
        std::fs::write(d.path().join("a-2026-01-01.mcap"), b"1").unwrap();
        std::fs::write(d.path().join("notes.txt"), b"x").unwrap();
        let list = scan_recordings(d.path());
        let names: Vec<&str> = list.iter().map(|r| r.name.as_str()).collect();
        // Sorted by name, descending: lower case after upper case in byte order.
        assert_eq!(names, ["a-2026-01-01.mcap", "P3/P3-2026-01-02.mcap"]);
        assert_eq!(list.iter().find(|r| r.name.starts_with("P3")).map(|r| r.bytes), Some(5));
        assert!(scan_recordings(&d.path().join("missing")).is_empty());
    }

    #[test]
    fn a_broken_theme_gives_the_default_and_a_warning_event() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("themes")).unwrap();
        std::fs::write(d.path().join("themes/mine.toml"), "not a theme").unwrap();
        let opts = ConsoleOptions { config: Config { theme: "mine".into(), ..Default::default() }, config_dir: d.path().to_path_buf(), setup: AppSetup::default() };
        let app = build_app(&opts, false, ColourDepth::Ansi256);
        assert_eq!(app.theme.name, "default");
        assert!(app.events.iter().any(|e| e.kind == EventKind::Warning && e.text.contains("mine.toml")));
        let app = build_app(&opts, true, ColourDepth::TrueColour);
        assert!(app.theme.monochrome, "NO_COLOR");
    }

    #[test]
    fn goal_images_are_read_from_the_library() {
        let d = tempfile::tempdir().unwrap();
        image::RgbImage::from_pixel(8, 6, image::Rgb([10, 20, 30])).save(d.path().join("P4.png")).unwrap();
        let got = load_goal_images(d.path());
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].0.number(), 4);
        assert_eq!((got[0].1.width, got[0].1.height, got[0].1.pixel(0, 0)), (8, 6, [10, 20, 30]));
    }
}
