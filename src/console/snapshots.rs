//! Whole screens (TestBackend, insta) in each mode at 80x24 and 160x48.
//! Deterministic: the simulated rig's seeded expert, no wall clock.

use ratatui::Terminal;
use ratatui::backend::TestBackend;
use ratatui::crossterm::event::{KeyCode, KeyEvent};

use super::app::{Msg, update};
use super::bench::fixture;
use super::view;
use crate::control::Fault;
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
    assert!(!s.contains(" camera ·"), "{s}");
    assert!(s.contains("camera hidden (c shows it)"), "c says what it did: {s}");
}

/// At 80x24 the camera shows on request, in place of the summary.
#[test]
fn the_camera_shows_at_80x24_on_request() {
    let mut small = fixture(Mode::Manual, 80, 24, 10);
    update(&mut small, Msg::Key(KeyEvent::from(KeyCode::Char('c'))));
    update(&mut small, Msg::Tick { now_s: 100.0 });
    let s = text(&screen(&small));
    assert!(s.contains(" camera ·") && s.contains('▀'), "{s}");
    assert!(s.contains("translation") && s.contains("camera shown in place of the summary"), "{s}");
    insta::assert_snapshot!("camera_on_request_80x24", s);
    update(&mut small, Msg::Key(KeyEvent::from(KeyCode::Char('c'))));
    let s = text(&screen(&small));
    assert!(!s.contains(" camera ·") && s.contains("goal · recording"), "{s}");
}

/// Without colour the camera is grey shades of characters (half blocks
/// without their colours are noise), and no cell carries a colour.
#[test]
fn without_colour_the_camera_is_legible_grey_shades() {
    let mut app = fixture(Mode::Manual, 160, 48, 10);
    app.theme = super::Theme::monochrome();
    update(&mut app, Msg::Tick { now_s: 200.0 });
    let t = screen(&app);
    let buf = t.backend().buffer();
    let cam = view::camera_area(&app).unwrap();
    let mut shades = std::collections::HashSet::new();
    for y in cam.y..cam.y + cam.height {
        for x in cam.x..cam.x + cam.width {
            let c = &buf[(x, y)];
            assert!(!c.symbol().contains('▀') && !c.symbol().contains('▄'), "a half block at {x},{y}");
            if super::camera::SHADES.iter().any(|s| c.symbol().starts_with(*s)) {
                shades.insert(c.symbol().to_string());
            }
        }
    }
    assert!(shades.len() >= 3, "a picture, not a blank: {shades:?}");
    for c in buf.content() {
        assert!(matches!(c.fg, ratatui::style::Color::Reset) && matches!(c.bg, ratatui::style::Color::Reset), "a colour under NO_COLOR: {c:?}");
    }
}

/// The tip and the selected target are marked on the camera.
#[test]
fn the_tip_and_the_target_are_marked_on_the_camera() {
    let mut app = fixture(Mode::Manual, 160, 48, 10);
    let mut u = app.latest.clone();
    u.marks = Some(crate::control::session::CameraMarks { tip: (0.25, 0.5), target: Some((0.75, 0.25)) });
    u.frame = u.frame.map(|f| {
        let mut f = (*f).clone();
        f.time.monotonic_ns += 1;
        std::sync::Arc::new(f)
    });
    update(&mut app, Msg::Update(Box::new(u)));
    update(&mut app, Msg::Tick { now_s: 300.0 });
    let s = text(&screen(&app));
    let cam = view::camera_area(&app).unwrap();
    let rows: Vec<&str> = s.lines().skip(cam.y as usize).take(cam.height as usize).collect();
    let row_of = |sym: char| rows.iter().position(|r| r.contains(sym));
    let (tip, target) = (row_of('✚'), row_of('◎'));
    assert!(tip.is_some() && target.is_some(), "{s}");
    assert!(target < tip, "the target (a quarter down) above the tip (half way): {target:?} {tip:?}");
}

/// Replaying to the view, the motors are the recording's (the live rig is still).
#[test]
fn a_replay_to_the_view_shows_the_recorded_motors() {
    let mut app = fixture(Mode::Replay, 160, 48, 45);
    let mut u = app.latest.clone();
    let mut recorded = u.record;
    recorded.commanded = crate::rig::JoystickState::new(-0.77, 0.0, 0.0);
    recorded.positions.translation_mm = 61.5;
    u.record.commanded = crate::rig::JoystickState::ZERO;
    if let Some(r) = &mut u.replay {
        r.recorded = Some(recorded);
        r.to_rig = false;
        r.paused = true;
    }
    update(&mut app, Msg::Update(Box::new(u)));
    let s = text(&screen(&app));
    assert!(s.contains("motors AS RECORDED") && s.contains("-0.77") && s.contains("61.5 mm"), "{s}");
    assert!(s.lines().next().unwrap().contains("PAUSED") && s.contains("view only"), "{s}");
}

/// Wall contact shows on the gauges.
#[test]
fn wall_contact_shows_on_the_gauges() {
    let mut app = fixture(Mode::Manual, 160, 48, 10);
    let mut u = app.latest.clone();
    u.contact = true;
    update(&mut app, Msg::Update(Box::new(u)));
    assert!(text(&screen(&app)).contains("WALL CONTACT"));
}

fn banner(app: &super::App) -> String {
    text(&screen(app)).lines().next().unwrap_or_default().to_string()
}

/// Issue 43 item 8: what holds the operator's stick at zero in a mode that
/// looks like driving is on the banner, not on a calm green MANUAL: a lost
/// rig link (it said `the rig reports a fault`), a camera that stopped,
/// and an engage that waits for the policy's window to fill.
#[test]
fn what_holds_the_stick_is_on_the_banner_in_the_stopped_colour() {
    let mut app = fixture(Mode::Manual, 160, 48, 10);
    let calm = screen(&app).backend().buffer()[(2, 0)].bg;
    assert_eq!(calm, app.theme.banner_manual.1);
    let base = app.latest.clone();

    let mut u = base.clone();
    u.health.rig_ok = false;
    u.health.rig = "lost: the port failed: end of file".into();
    update(&mut app, Msg::Update(Box::new(u)));
    let b = banner(&app);
    assert!(b.contains("RIG LINK LOST: THE PORT FAILED"), "{b}");
    assert_eq!(screen(&app).backend().buffer()[(2, 0)].bg, app.theme.banner_stopped.1);

    let mut u = base.clone();
    u.faults = vec![Fault::StaleFrame];
    update(&mut app, Msg::Update(Box::new(u)));
    let b = banner(&app);
    assert!(b.contains("NO CAMERA FRAMES: the stick is held at zero"), "{b}");
    assert_eq!(screen(&app).backend().buffer()[(2, 0)].bg, app.theme.banner_stopped.1);

    let mut u = base.clone();
    u.policy =
        Some(crate::control::session::PolicyStatus { window: 50, warm: 12, window_s: 20.0, engaging: crate::rig::Target::new(3).ok(), latency_p50_ms: f32::NAN, latency_p99_ms: f32::NAN, rate_hz: f32::NAN, age_ms: f32::NAN, ..Default::default() });
    update(&mut app, Msg::Update(Box::new(u)));
    let s = text(&screen(&app));
    let b = s.lines().next().unwrap();
    assert!(b.contains("ENGAGING P3: the policy's window is filling, 12/50 frames (about 15 s)"), "{b}");
    assert!(s.contains("window 12/50 · filling"), "{s}");
}

/// Issue 43 item 8: no text is cut at a pane's edge: a position of
/// -130.0 deg keeps its `(max 180)`, a long event wraps, and the
/// re-record question's answer line shows under a long file name.
#[test]
fn no_text_is_cut_at_a_pane_edge() {
    for (w, h) in [(80, 24), (160, 48)] {
        let mut app = fixture(Mode::Manual, w, h, 10);
        let mut u = app.latest.clone();
        u.record.positions.knob_deg = -130.0;
        u.recording.last = Some("recordings/P3/P3-2026-12-25-01-02-03-456-a-long-operator-name-and-more.mcap".into());
        update(&mut app, Msg::Update(Box::new(u)));
        let long = "policy: cannot set the goal: the goal image is 640 x 480 where the checkpoint was trained on 224 x 224; capture a new goal image with g, or give the goal library of the policy's own rig, and engage again: the end";
        let at = app.latest.record.time;
        update(&mut app, Msg::Event(crate::rig::Event::new(at, crate::rig::EventKind::Fault, long)));
        let s = text(&screen(&app));
        assert!(s.contains("-130.0 deg (max 180)"), "{w}x{h}:\n{s}");
        assert!(s.contains("again: the end"), "the event's end shows at {w}x{h}:\n{s}");
        update(&mut app, Msg::Key(KeyEvent::from(KeyCode::Char('R'))));
        let s = text(&screen(&app));
        assert!(s.contains("Enter: yes") && s.contains("a-long-operator") && s.contains("a new episode starts"), "{w}x{h}:\n{s}");
        // Every row is the screen's width: nothing drawn past an edge.
        assert!(s.lines().all(|l| l.chars().count() <= w as usize), "{s}");
    }
}

/// Issue 43 item 9: the events pane scrolls (it showed only the newest),
/// holds still while scrolled as new events come, and comes back with End.
#[test]
fn the_events_pane_scrolls_back_and_comes_back() {
    let mut app = fixture(Mode::Manual, 80, 24, 10);
    let at = app.latest.record.time;
    for i in 0..60 {
        update(&mut app, Msg::Event(crate::rig::Event::new(at, crate::rig::EventKind::Info, format!("numbered event {i:02}"))));
    }
    let s = text(&screen(&app));
    assert!(s.contains("numbered event 59") && !s.contains("numbered event 40"), "{s}");
    for _ in 0..4 {
        update(&mut app, Msg::Key(KeyEvent::from(KeyCode::PageUp)));
    }
    let s = text(&screen(&app));
    assert!(!s.contains("numbered event 59") && s.contains("newer below"), "{s}");
    let shown: Vec<String> = s.lines().filter(|l| l.contains("numbered event")).map(String::from).collect();
    update(&mut app, Msg::Event(crate::rig::Event::new(at, crate::rig::EventKind::Info, "numbered event 60")));
    let again: Vec<String> = text(&screen(&app)).lines().filter(|l| l.contains("numbered event")).map(String::from).collect();
    assert_eq!(shown, again, "scrolled back, the pane holds still");
    update(&mut app, Msg::Key(KeyEvent::from(KeyCode::End)));
    let s = text(&screen(&app));
    assert!(s.contains("numbered event 60") && s.contains("PageUp older"), "{s}");
}

/// Issue 42: a trial's live tally where the goals are, the attempt under
/// way on the banner, and `+` marking the attempt (not the last recording).
#[test]
fn a_trial_shows_its_tally_and_its_attempt_and_plus_marks_the_attempt() {
    use crate::control::trial_plan::{AttemptOutcome, AttemptRecord, CurrentStatus, TrialStatus, tally};
    let mut app = fixture(Mode::Autonomous, 160, 48, 10);
    let t = |n| crate::rig::Target::new(n).unwrap();
    let rec = |target, outcome, takeovers, time_s| AttemptRecord { index: 0, target, attempt: 1, outcome, reason: String::new(), takeovers, time_s, wall_contacts: 0, episode: None };
    let records = [rec(t(1), AttemptOutcome::Reached, 0, 14.0), rec(t(3), AttemptOutcome::ReachedAfterTakeover, 1, 22.0), rec(t(1), AttemptOutcome::Failed, 0, 60.0)];
    let mut u = app.latest.clone();
    u.trial = Some(TrialStatus {
        name: "demo P1 P3".into(),
        dir: "trials/demo".into(),
        done: 3,
        total: 4,
        current: Some(CurrentStatus { index: 3, target: t(3), attempt: 2, phase: "running".into(), elapsed_s: 12.4, takeovers: 0 }),
        tally: tally(&[t(1), t(3)], &records),
        time_limit_s: 60.0,
    });
    update(&mut app, Msg::Update(Box::new(u)));
    let s = text(&screen(&app));
    assert!(s.lines().next().unwrap().contains("TRIAL 4/4: P3 #2 running 12/60 s"), "{s}");
    assert!(s.contains("trial demo P1 P3 · 3 of 4 done"), "{s}");
    assert!(s.lines().any(|l| l.contains("P1") && l.contains("       2        1               0       1          0        14.0 s")), "{s}");
    assert!(s.lines().any(|l| l.contains("all") && l.contains("       3        2               1       1          1        18.0 s")), "{s}");
    insta::assert_snapshot!("trial_160x48", s);
    let fx = update(&mut app, Msg::Key(KeyEvent::from(KeyCode::Char('+'))));
    assert!(fx.iter().any(|e| matches!(e, super::app::Effect::Session(crate::control::session::SessionCommand::MarkAttempt(crate::control::session::EpisodeOutcome::Succeeded)))), "{fx:?}");
}
