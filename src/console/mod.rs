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
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use ratatui::crossterm::event::{Event as TermEvent, EventStream, KeyboardEnhancementFlags, PopKeyboardEnhancementFlags, PushKeyboardEnhancementFlags};
use ratatui::crossterm::execute;
use ratatui::crossterm::terminal::supports_keyboard_enhancement;

pub use app::{App, AppSetup, Effect, Msg, RecordingEntry, update};
pub use keys::{Action, KeyMap};
pub use theme::{ColourDepth, Theme};

use crate::config::Config;
use crate::control::Request;
use crate::control::session::{SessionCommand, SessionHandle};
use crate::rig::{EventKind, Frame, Target};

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
/// The terminal is restored on return, on panic, SIGTERM and SIGHUP, and the
/// rig is told to stop before.
pub fn run(handle: SessionHandle, opts: ConsoleOptions) -> io::Result<()> {
    let signalled = Arc::new(AtomicUsize::new(0));
    for (i, sig) in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGHUP, signal_hook::consts::SIGINT].into_iter().enumerate() {
        signal_hook::flag::register_usize(sig, signalled.clone(), i + 1)?;
    }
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
                let _ = g.send(SessionCommand::Loop(Request::Stop));
                let _ = g.send(SessionCommand::Shutdown);
            }
            prev(info);
        }));
    }
    let enhanced = supports_keyboard_enhancement().unwrap_or(false) && execute!(io::stdout(), PushKeyboardEnhancementFlags(KeyboardEnhancementFlags::REPORT_EVENT_TYPES)).is_ok();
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
    let result = tokio::runtime::Builder::new_current_thread().enable_time().build().and_then(|rt| rt.block_on(event_loop(&mut terminal, &mut app, &handle, &signalled, &opts.config.recordings)));
    // Whatever ended the loop, the rig is at rest before the terminal is given back.
    if !app.quit {
        let effects = update(&mut app, Msg::Signal("console error"));
        perform(&mut app, &handle, effects, &opts.config.recordings);
    }
    wait_for_session_end(&handle, Duration::from_millis(500));
    if enhanced {
        let _ = execute!(io::stdout(), PopKeyboardEnhancementFlags);
    }
    ratatui::restore();
    result
}

/// Waits a little for the session to end after Shutdown (it closes the recording and stops the rig).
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

fn perform(app: &mut App, handle: &Mutex<SessionHandle>, effects: Vec<Effect>, recordings: &Path) {
    let mut queue = effects;
    while !queue.is_empty() {
        let mut next = Vec::new();
        for e in queue {
            match e {
                Effect::Session(c) => {
                    let shutdown = c == SessionCommand::Shutdown;
                    let sent = handle.lock().map(|h| h.send(c).is_ok()).unwrap_or(false);
                    if !sent && !shutdown && !app.quit {
                        app.note(EventKind::Fault, "the session has ended: quit (q) and start the console again");
                    }
                }
                Effect::ScanRecordings => next.extend(update(app, Msg::Recordings(scan_recordings(recordings)))),
            }
        }
        queue = next;
    }
}

async fn event_loop(terminal: &mut ratatui::DefaultTerminal, app: &mut App, handle: &Mutex<SessionHandle>, signalled: &AtomicUsize, recordings: &Path) -> io::Result<()> {
    let start = Instant::now();
    let effects = app.start();
    perform(app, handle, effects, recordings);
    let mut events = EventStream::new();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / REDRAW_HZ));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let dirty = AtomicBool::new(true);
    while !app.quit {
        let effects = tokio::select! {
            ev = events.next() => match ev {
                Some(Ok(TermEvent::Key(k))) => { dirty.store(true, Ordering::Relaxed); update(app, Msg::Key(k)) }
                Some(Ok(TermEvent::Resize(w, h))) => { dirty.store(true, Ordering::Relaxed); update(app, Msg::Resize { width: w, height: h }) }
                Some(Ok(_)) => Vec::new(),
                Some(Err(e)) => return Err(e),
                None => update(app, Msg::Signal("the terminal closed")),
            },
            _ = tick.tick() => {
                let mut out = Vec::new();
                match signalled.swap(0, Ordering::Relaxed) {
                    0 => {}
                    1 => out.extend(update(app, Msg::Signal("SIGTERM"))),
                    2 => out.extend(update(app, Msg::Signal("SIGHUP"))),
                    _ => out.extend(update(app, Msg::Signal("SIGINT"))),
                }
                let (u, evs) = match handle.lock() {
                    Ok(h) => (h.take_update(), h.drain_events()),
                    Err(_) => (None, Vec::new()),
                };
                if let Some(u) = u {
                    out.extend(update(app, Msg::Update(Box::new(u))));
                    dirty.store(true, Ordering::Relaxed);
                }
                for e in evs {
                    out.extend(update(app, Msg::Event(e)));
                    dirty.store(true, Ordering::Relaxed);
                }
                out.extend(update(app, Msg::Tick { now_s: start.elapsed().as_secs_f64() }));
                if dirty.swap(false, Ordering::Relaxed) {
                    terminal.draw(|f| view::draw(app, f))?;
                }
                out
            }
        };
        perform(app, handle, effects, recordings);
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
