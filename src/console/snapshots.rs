//! Whole screens (TestBackend, insta) in each mode at 80x24 and 160x48.
//! Deterministic: the simulated rig's seeded expert, no wall clock.

use ratatui::Terminal;
use ratatui::backend::TestBackend;
use ratatui::crossterm::event::{KeyCode, KeyEvent};

use super::app::{Msg, update};
use super::bench::fixture;
use super::view;
use crate::rig::Mode;

fn screen(app: &super::App) -> Terminal<TestBackend> {
    let mut t = Terminal::new(TestBackend::new(app.size.width, app.size.height)).unwrap();
    t.draw(|f| view::draw(app, f)).unwrap();
    t
}

fn text(t: &Terminal<TestBackend>) -> String {
    let buf = t.backend().buffer();
    let a = buf.area;
    (0..a.height).map(|y| (0..a.width).map(|x| buf[(x, y)].symbol().to_string()).collect::<String>().trim_end().to_string() + "\n").collect()
}

macro_rules! snap {
    ($name:ident, $mode:expr, $w:expr, $h:expr) => {
        #[test]
        fn $name() {
            let app = fixture($mode, $w, $h, 45);
            let t = screen(&app);
            let s = text(&t);
            assert!(s.lines().next().unwrap().contains($mode.banner()), "{s}");
            insta::assert_snapshot!(s);
        }
    };
}

snap!(manual_80x24, Mode::Manual, 80, 24);
snap!(manual_160x48, Mode::Manual, 160, 48);
snap!(autonomous_80x24, Mode::Autonomous, 80, 24);
snap!(autonomous_160x48, Mode::Autonomous, 160, 48);
snap!(replay_80x24, Mode::Replay, 80, 24);
snap!(replay_160x48, Mode::Replay, 160, 48);
snap!(stopped_80x24, Mode::Stopped, 80, 24);
snap!(stopped_160x48, Mode::Stopped, 160, 48);

#[test]
fn help_overlay_80x24_and_160x48() {
    for (w, h) in [(80, 24), (160, 48)] {
        let mut app = fixture(Mode::Manual, w, h, 10);
        update(&mut app, Msg::Key(KeyEvent::from(KeyCode::Char('?'))));
        let s = text(&screen(&app));
        for k in ["Space", "Enter", "1 .. 9", "Esc"] {
            assert!(s.contains(k), "{k} missing at {w}x{h}:\n{s}");
        }
        insta::assert_snapshot!(format!("help_{w}x{h}"), s);
    }
}

#[test]
fn engage_question_and_replay_list() {
    let mut app = fixture(Mode::Manual, 160, 48, 10);
    update(&mut app, Msg::Key(KeyEvent::from(KeyCode::Char('e'))));
    let s = text(&screen(&app));
    assert!(s.contains("engage autonomy?") && s.contains("drives to P3"), "{s}");
    insta::assert_snapshot!("engage_question_160x48", s);
    update(&mut app, Msg::Key(KeyEvent::from(KeyCode::Esc)));
    update(&mut app, Msg::Key(KeyEvent::from(KeyCode::Char('p'))));
    let s = text(&screen(&app));
    assert!(s.contains("replay a recording") && s.contains("▶ ep-0003.mcap"), "{s}");
    insta::assert_snapshot!("replay_list_80x24_in_160x48", s);
}

#[test]
fn the_banner_is_coloured_by_mode_and_reversed_without_colour() {
    let app = fixture(Mode::Stopped, 80, 24, 5);
    let t = screen(&app);
    let cell = &t.backend().buffer()[(2, 0)];
    assert_eq!(cell.bg, app.theme.banner_stopped.1);
    let mut mono = fixture(Mode::Autonomous, 80, 24, 5);
    mono.theme = super::Theme::monochrome();
    let t = screen(&mono);
    let cell = &t.backend().buffer()[(2, 0)];
    assert!(cell.modifier.contains(ratatui::style::Modifier::REVERSED));
}

#[test]
fn the_camera_shows_at_160x48_and_folds_away_at_80x24_or_when_hidden() {
    let mut app = fixture(Mode::Manual, 160, 48, 10);
    let s = text(&screen(&app));
    assert!(s.contains("camera") && s.contains('▀'), "{s}");
    let small = fixture(Mode::Manual, 80, 24, 10);
    let s = text(&screen(&small));
    assert!(!s.contains(" camera "), "{s}");
    assert!(s.contains("translation") && s.contains("events"), "{s}");
    update(&mut app, Msg::Key(KeyEvent::from(KeyCode::Char('c'))));
    update(&mut app, Msg::Tick { now_s: 100.0 });
    let s = text(&screen(&app));
    assert!(!s.contains(" camera "), "{s}");
}
