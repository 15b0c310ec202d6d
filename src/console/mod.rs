//! The operator console: a terminal UI in the Elm style (state, messages, a
//! pure update, a draw that only reads).

pub mod app;
pub mod theme;
pub mod view;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use ratatui::crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use ratatui::crossterm::{
    event::{KeyboardEnhancementFlags, PopKeyboardEnhancementFlags, PushKeyboardEnhancementFlags},
    execute,
    terminal::supports_keyboard_enhancement,
};

use crate::devices::keyboard::StickKey;
use crate::rig::{Axis, Target};
use crate::sim::SimConfig;
pub use app::{Action, App, Msg};
pub use theme::Theme;

/// The key map: which action a key stands for.
pub fn map_key(key: &KeyEvent) -> Option<Action> {
    let release = key.kind == KeyEventKind::Release;
    let stick = |axis, v| Some(Action::Stick(if release { StickKey::Release(axis, v) } else { StickKey::Press(axis, v) }));
    if key.modifiers.contains(KeyModifiers::CONTROL) && matches!(key.code, KeyCode::Char('c')) {
        return Some(Action::Quit);
    }
    match key.code {
        KeyCode::Up | KeyCode::Char('w') | KeyCode::Char('W') => stick(Axis::Translation, 1.0),
        KeyCode::Down | KeyCode::Char('s') | KeyCode::Char('S') => stick(Axis::Translation, -1.0),
        KeyCode::Left | KeyCode::Char('a') | KeyCode::Char('A') => stick(Axis::Rotation, -1.0),
        KeyCode::Right | KeyCode::Char('d') | KeyCode::Char('D') => stick(Axis::Rotation, 1.0),
        KeyCode::Char('j') | KeyCode::Char('J') | KeyCode::Char('z') | KeyCode::Char('Z') => stick(Axis::Knob, -1.0),
        KeyCode::Char('l') | KeyCode::Char('L') | KeyCode::Char('x') | KeyCode::Char('X') => stick(Axis::Knob, 1.0),
        _ if release => None,
        KeyCode::Char(' ') => Some(Action::Stop),
        KeyCode::Enter => Some(Action::ReArm),
        KeyCode::Backspace | KeyCode::Char('0') => Some(Action::Centre),
        KeyCode::Char(c @ '1'..='9') => Target::new(c as u8 - b'0').ok().map(Action::SelectTarget),
        KeyCode::Char('n') | KeyCode::Char('N') => Some(Action::Reset),
        KeyCode::Char('c') | KeyCode::Char('C') => Some(Action::ToggleCamera),
        KeyCode::Char('?') | KeyCode::Char('h') | KeyCode::F(1) => Some(Action::ToggleHelp),
        KeyCode::Esc => Some(Action::Back),
        KeyCode::Char('q') | KeyCode::Char('Q') => Some(Action::Quit),
        _ => None,
    }
}

pub struct ConsoleOptions {
    pub sim: SimConfig,
    pub target: Target,
    pub seed: u64,
    pub log_file: Option<String>,
}

/// Runs the console until the operator quits. The terminal is restored on
/// return and on panic.
pub fn run(opts: ConsoleOptions) -> anyhow::Result<()> {
    let mut app = App::new(opts.sim, opts.target, opts.seed)?;
    app.log_file = opts.log_file;
    let theme = Theme::builtin_default();
    // SIGTERM, SIGHUP (an SSH hang-up) and SIGINT end the console the same
    // way as the quit key: the rig is brought to zero and the terminal restored.
    let signalled = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGHUP, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, signalled.clone())?;
    }
    let mut terminal = ratatui::init(); // installs a panic hook that restores the terminal
    let enhanced = supports_keyboard_enhancement().unwrap_or(false)
        && execute!(std::io::stdout(), PushKeyboardEnhancementFlags(KeyboardEnhancementFlags::REPORT_EVENT_TYPES)).is_ok();
    app.stick.releases_reported = enhanced;
    app.event(if enhanced { "keyboard stick: hold to move".into() } else { "keyboard stick: moves while a key repeats".into() });
    let result = event_loop(&mut terminal, &mut app, &theme, &signalled);
    if enhanced {
        let _ = execute!(std::io::stdout(), PopKeyboardEnhancementFlags);
    }
    ratatui::restore();
    result
}

fn event_loop(terminal: &mut ratatui::DefaultTerminal, app: &mut App, theme: &Theme, signalled: &AtomicBool) -> anyhow::Result<()> {
    let start = Instant::now();
    let dt = Duration::from_secs_f64(app.rig.config().dt());
    let mut next_tick = start;
    while !app.quit {
        if signalled.load(Ordering::Relaxed) {
            tracing::warn!("signal received: stopping the rig and leaving");
            app.update(Msg::Action { action: Action::Quit, now_s: start.elapsed().as_secs_f64() });
            break;
        }
        let now = Instant::now();
        if now >= next_tick {
            app.update(Msg::Tick { now_s: (now - start).as_secs_f64() });
            terminal.draw(|f| view::draw(app, theme, f))?;
            next_tick += dt;
            if next_tick < now {
                next_tick = now + dt; // fell behind (a slow terminal): skip, do not burst
            }
        }
        let wait = next_tick.saturating_duration_since(Instant::now());
        if event::poll(wait)? {
            match event::read()? {
                Event::Key(k) => {
                    if let Some(action) = map_key(&k) {
                        app.update(Msg::Action { action, now_s: start.elapsed().as_secs_f64() });
                    }
                }
                Event::Resize(..) => terminal.draw(|f| view::draw(app, theme, f)).map(|_| ())?,
                _ => {}
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::Terminal;
    use ratatui::backend::TestBackend;

    fn screen(app: &App, w: u16, h: u16) -> String {
        let mut t = Terminal::new(TestBackend::new(w, h)).unwrap();
        t.draw(|f| view::draw(app, &Theme::builtin_default(), f)).unwrap();
        let buf = t.backend().buffer().clone();
        (0..h).map(|y| (0..w).map(|x| buf[(x, y)].symbol().to_string()).collect::<String>() + "\n").collect()
    }

    fn app() -> App {
        App::new(SimConfig::default(), Target::new(3).unwrap(), 1).unwrap()
    }

    #[test]
    fn keys_drive_the_stick_and_the_rig() {
        let mut a = app();
        a.update(Msg::Action { action: map_key(&KeyEvent::from(KeyCode::Char('w'))).unwrap(), now_s: 0.0 });
        for i in 0..4 {
            a.update(Msg::Tick { now_s: 0.03 * i as f64 });
        }
        assert_eq!(a.command.translation, 1.0);
        assert!(a.rig.state().positions.translation_mm > 2.0);
        a.update(Msg::Tick { now_s: 1.0 }); // no repeat: the stick has let go
        assert_eq!(a.command.translation, 0.0);
        a.update(Msg::Action { action: map_key(&KeyEvent::from(KeyCode::Char('7'))).unwrap(), now_s: 1.0 });
        assert_eq!(a.target.number(), 7);
        // Esc closes the help first, then quits.
        a.update(Msg::Action { action: Action::ToggleHelp, now_s: 1.0 });
        a.update(Msg::Action { action: map_key(&KeyEvent::from(KeyCode::Esc)).unwrap(), now_s: 1.0 });
        assert!(!a.show_help && !a.quit);
        a.update(Msg::Action { action: map_key(&KeyEvent::from(KeyCode::Esc)).unwrap(), now_s: 1.0 });
        assert!(a.quit);
    }

    #[test]
    fn screen_shows_the_mode_the_goal_and_the_axes() {
        let mut a = app();
        a.update(Msg::Tick { now_s: 0.0 });
        let s = screen(&a, 100, 30);
        assert!(s.lines().next().unwrap().contains("MANUAL · simulated rig · goal P3"), "{s}");
        for word in ["translation", "rotation", "knob", "camera", "right femoral", "contacts"] {
            assert!(s.contains(word), "{word} missing:\n{s}");
        }
        // At 80x24 without room for the camera, the axes still show.
        let small = screen(&a, 60, 24);
        assert!(small.contains("translation") && !small.contains(" camera "), "{small}");
        a.update(Msg::Action { action: Action::ToggleHelp, now_s: 0.0 });
        assert!(screen(&a, 100, 30).contains("let go of the stick"));
    }

    #[test]
    fn the_stop_key_latches_until_enter_re_arms() {
        let mut a = app();
        let key = |c| map_key(&KeyEvent::from(c)).unwrap();
        a.update(Msg::Action { action: key(KeyCode::Char(' ')), now_s: 0.0 });
        a.update(Msg::Action { action: key(KeyCode::Char('w')), now_s: 0.0 });
        for i in 0..4 {
            a.update(Msg::Tick { now_s: 0.03 * i as f64 });
        }
        assert_eq!(a.mode(), crate::control::Mode::Stopped);
        assert_eq!(a.command, crate::rig::JoystickState::ZERO);
        assert_eq!(a.rig.state().positions.translation_mm, 0.0);
        let s = screen(&a, 100, 30);
        assert!(s.lines().next().unwrap().contains("STOPPED"), "{s}");
        assert!(s.contains("Enter re-arms"), "{s}");
        a.update(Msg::Action { action: key(KeyCode::Enter), now_s: 0.2 });
        a.update(Msg::Action { action: key(KeyCode::Char('w')), now_s: 0.2 });
        a.update(Msg::Tick { now_s: 0.2 });
        assert_eq!(a.mode(), crate::control::Mode::Manual);
        assert!(a.command.translation > 0.0);
    }
}
