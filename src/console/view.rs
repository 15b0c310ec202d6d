//! Drawing the console: reads the state, changes nothing. The layout is a
//! pure function of the terminal's size, so `update` can know where the
//! camera goes (it encodes the view) without drawing.

use ratatui::Frame as TermFrame;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Clear, Paragraph, Wrap};

use super::app::{App, Dialog, Question};
use super::camera;
use crate::control::session::EpisodeOutcome;
use crate::rig::{Axis, EventKind, Mode, Target};

/// Where each pane goes at a size.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Areas {
    pub banner: Rect,
    /// The camera pane, border included.
    pub camera: Option<Rect>,
    pub gauges: Rect,
    /// Lines of each axis in the gauges (2 or 3: the trend line folds away first).
    pub axis_lines: u16,
    pub goals: Option<Rect>,
    /// Recording, replay, autonomy panes (wide screens).
    pub panes: Option<[Rect; 3]>,
    /// The same three folded into a few lines (small screens).
    pub summary: Option<Rect>,
    pub events: Rect,
    pub status: Rect,
}

/// Wide enough for every pane side by side.
pub fn is_wide(size: Rect) -> bool {
    size.width >= 120 && size.height >= 36
}

/// Large enough for the camera beside the gauges; smaller screens show it
/// only on request, in place of the summary.
pub fn camera_fits_beside(size: Rect) -> bool {
    is_wide(size) || (size.width >= 100 && size.height >= 26)
}

pub fn layout(size: Rect, show_camera: bool) -> Areas {
    layout_with(size, show_camera, false)
}

/// The layout, with the small screen's camera when `camera_small`.
pub fn layout_with(size: Rect, show_camera: bool, camera_small: bool) -> Areas {
    let [banner, body, status] = Layout::vertical([Constraint::Length(1), Constraint::Min(0), Constraint::Length(1)]).areas(size);
    let mut a = Areas { banner, status, ..Default::default() };
    if is_wide(size) {
        let ev_h = (size.height / 5).max(6);
        let [top, events] = Layout::vertical([Constraint::Min(0), Constraint::Length(ev_h)]).areas(body);
        a.events = events;
        let right = if show_camera {
            let cam_w = (top.height * 2 + 2).min(top.width.saturating_sub(80));
            let [cam, right] = Layout::horizontal([Constraint::Length(cam_w), Constraint::Min(0)]).areas(top);
            a.camera = Some(cam);
            right
        } else {
            top
        };
        a.axis_lines = 3;
        // Two bands of goal thumbnails (P1-P5, P6-P9): twice the width of one row of nine.
        let goals_h = if top.height >= 36 { 15 } else { 11 };
        let [gauges, goals, panes] = Layout::vertical([Constraint::Length(11), Constraint::Length(goals_h), Constraint::Min(0)]).areas(right);
        a.gauges = gauges;
        a.goals = Some(goals);
        let [r, p, t] = Layout::horizontal([Constraint::Ratio(1, 3), Constraint::Ratio(1, 3), Constraint::Ratio(1, 3)]).areas(panes);
        a.panes = Some([r, p, t]);
    } else {
        let left = if show_camera && size.width >= 100 && size.height >= 26 {
            let cam_w = (body.height * 2 + 2).min(body.width.saturating_sub(62));
            let [cam, left] = Layout::horizontal([Constraint::Length(cam_w), Constraint::Min(0)]).areas(body);
            a.camera = Some(cam);
            left
        } else {
            body
        };
        a.axis_lines = if size.height >= 30 { 3 } else { 2 };
        if camera_small && a.camera.is_none() {
            // Gauges on top; the camera and the events below, side by side.
            let [gauges, rest] = Layout::vertical([Constraint::Length(a.axis_lines * 3 + 2), Constraint::Min(0)]).areas(left);
            let cam_w = (rest.height * 2 + 2).min(rest.width / 2);
            let [cam, events] = Layout::horizontal([Constraint::Length(cam_w), Constraint::Min(0)]).areas(rest);
            a.gauges = gauges;
            a.camera = Some(cam);
            a.events = events;
            return a;
        }
        let [gauges, summary, events] = Layout::vertical([Constraint::Length(a.axis_lines * 3 + 2), Constraint::Length(6), Constraint::Min(0)]).areas(left);
        a.gauges = gauges;
        a.summary = Some(summary);
        a.events = events;
    }
    a
}

fn inner(r: Rect) -> Rect {
    Block::default().borders(Borders::ALL).inner(r)
}

/// The rectangle the camera view is encoded for, if it shows.
pub fn camera_area(app: &App) -> Option<Rect> {
    layout_with(app.size, app.show_camera, app.camera_small).camera.map(inner)
}

fn block<'a>(app: &App, title: &'a str) -> Block<'a> {
    Block::default().borders(Borders::ALL).title(Span::styled(title, app.theme.fg(app.theme.title))).border_style(app.theme.fg(app.theme.border))
}

fn mmss(s: f64) -> String {
    let s = s.max(0.0) as u64;
    format!("{:02}:{:02}", s / 60, s % 60)
}

fn bytes(n: u64) -> String {
    let n = n as f64;
    if n >= 1e12 {
        format!("{:.1} TB", n / 1e12)
    } else if n >= 1e9 {
        format!("{:.1} GB", n / 1e9)
    } else if n >= 1e6 {
        format!("{:.1} MB", n / 1e6)
    } else {
        format!("{:.0} kB", n / 1e3)
    }
}

fn file_name(p: &std::path::Path) -> String {
    p.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| p.display().to_string())
}

/// A bar centred on zero for a value in [-1, 1].
fn centred_bar(v: f32, width: usize) -> (String, String) {
    let half = width / 2;
    let n = (v.abs().min(1.0) * half as f32).round() as usize;
    if v < 0.0 { (format!("{}{}", " ".repeat(half - n), "█".repeat(n)), " ".repeat(half)) } else { (" ".repeat(half), format!("{}{}", "█".repeat(n), " ".repeat(half - n))) }
}

fn position_bar(frac: f64, width: usize) -> String {
    let i = (frac.clamp(0.0, 1.0) * width.saturating_sub(1) as f64).round() as usize;
    (0..width).map(|k| if k == i { '●' } else { '─' }).collect()
}

fn sparkline(values: impl Iterator<Item = f32>) -> String {
    const LEVELS: [char; 8] = ['▁', '▂', '▃', '▄', '▅', '▆', '▇', '█'];
    values.map(|v| LEVELS[((v.clamp(-1.0, 1.0) + 1.0) / 2.0 * 7.0).round() as usize]).collect()
}

pub fn draw(app: &App, f: &mut TermFrame) {
    let area = f.area();
    let a = layout_with(area, app.show_camera, app.camera_small);
    let t = &app.theme;
    if !t.monochrome {
        f.render_widget(Block::default().style(Style::default().fg(t.text).bg(t.background)), area);
    }
    draw_banner(app, f, a.banner);
    if let Some(cam) = a.camera {
        let title = format!(" camera · {} ≤{:.0}/s · {} hides ", app.camera.protocol_name(), app.camera.fps_cap, app.keys.first_key("camera"));
        let b = block(app, &title);
        let inner = b.inner(cam);
        f.render_widget(b, cam);
        draw_camera(app, f, inner);
    }
    draw_gauges(app, f, a.gauges, a.axis_lines);
    if let Some(g) = a.goals {
        if app.latest.trial.is_some() {
            draw_trial(app, f, g);
        } else {
            draw_goals(app, f, g);
        }
    }
    if let Some([r, p, au]) = a.panes {
        let b = block(app, " recording ");
        f.render_widget(Paragraph::new(recording_lines(app, false)).block(b), r);
        let b = block(app, " replay ");
        f.render_widget(Paragraph::new(replay_lines(app, p.height.saturating_sub(2) as usize)).block(b), p);
        let b = block(app, " autonomy ");
        f.render_widget(Paragraph::new(autonomy_lines(app, false)).wrap(Wrap { trim: false }).block(b), au);
    }
    if let Some(s) = a.summary {
        f.render_widget(Paragraph::new(summary_lines(app)).block(block(app, " goal · recording · autonomy · replay ")), s);
    }
    draw_events(app, f, a.events);
    draw_status(app, f, a.status);
    match app.dialog {
        Some(Dialog::Ask(q)) => draw_question(app, f, q),
        Some(Dialog::ReplayList) => draw_replay_list(app, f),
        None => {}
    }
    if app.show_help {
        draw_help(app, f);
    }
}

/// The camera: the picture (in grey shades without colour), the tip and the
/// selected goal's target marked where the rig knows them.
fn draw_camera(app: &App, f: &mut TermFrame, inner: Rect) {
    let t = &app.theme;
    let Some((frame, marks)) = &app.camera.shown else {
        let text = if app.latest.frame.is_none() { "no camera frames" } else { "" };
        f.render_widget(Paragraph::new(text).style(t.fg(t.dim)), inner);
        return;
    };
    let drawn = if t.monochrome {
        Some(camera::shaded(frame, inner, f.buffer_mut()))
    } else {
        app.camera.render(inner, f.buffer_mut(), app.depth);
        app.camera.drawn(inner)
    };
    if let (Some(r), Some(m)) = (drawn, marks) {
        let strong = |c| if t.monochrome { Style::default().add_modifier(Modifier::BOLD | Modifier::REVERSED) } else { t.fg(c).bg(t.background).add_modifier(Modifier::BOLD) };
        if let Some(target) = m.target {
            camera::mark(f.buffer_mut(), r, target, "◎", strong(t.good));
        }
        camera::mark(f.buffer_mut(), r, m.tip, "✚", strong(t.warning));
    }
}

fn draw_banner(app: &App, f: &mut TermFrame, r: Rect) {
    let u = &app.latest;
    let mode = app.mode();
    let k = |n: &str| app.keys.first_key(n);
    let mut parts: Vec<String> = vec![mode.banner().to_string()];
    if !app.connected {
        parts.push("waiting for the session".into());
    }
    parts.push(format!("rig {}", app.setup.rig));
    if let Some(tr) = &u.trial {
        parts.push(attempt_text(tr));
    }
    let goal = u.goal.unwrap_or(app.goal);
    // What stops the operator's stick in a mode that looks like driving: said
    // first, on a banner that is not the mode's calm colour.
    let mut alarm = false;
    if !u.health.rig_ok && app.connected {
        alarm = true;
        parts.insert(1, format!("RIG LINK {}", u.health.rig.to_uppercase()));
    }
    let camera_stale = u.faults.contains(&crate::control::faults::Fault::StaleFrame);
    if camera_stale && mode == Mode::Manual {
        alarm = true;
        parts.insert(1, "NO CAMERA FRAMES: the stick is held at zero until they come again".into());
    }
    match mode {
        Mode::Manual => match u.policy.as_ref().and_then(|p| p.engaging.map(|g| (g, p))) {
            Some((g, p)) if p.warm < p.window => {
                let left = (p.window - p.warm) as f32 * p.window_s / p.window.max(1) as f32;
                parts.push(format!("ENGAGING {g}: the policy's window is filling, {}/{} frames (about {left:.0} s); any stick key cancels", p.warm, p.window));
            }
            Some((g, _)) => parts.push(format!("ENGAGING {g}: waiting for a fresh proposal; any stick key cancels")),
            None => parts.push(format!("goal {goal}{}", if u.goal_reached { " REACHED" } else { "" })),
        },
        Mode::Autonomous => {
            parts.push(format!("policy drives to {goal}{}", if u.goal_reached { " REACHED" } else { "" }));
            parts.push("any stick key takes over".into());
        }
        Mode::Replay => {
            if let Some(rp) = &u.replay {
                let state = if rp.paused { "❚❚ PAUSED".to_string() } else { format!("▶ PLAYING ×{}", rp.speed) };
                let to = if rp.to_rig { "driving the rig" } else { "view only, the rig stays still" };
                parts.push(format!("{state} {} {}/{} ({to})", file_name(&rp.path), rp.tick.min(rp.ticks), rp.ticks));
            }
            parts.push("any stick key takes over".into());
        }
        Mode::Stopped => parts.push(format!("{} re-arms", k("rearm"))),
    }
    if u.recording.open.is_some() {
        parts.push(format!("● REC {}", mmss(u.recording.elapsed_s)));
    }
    // Autonomy just began: an older hand-back is history, not news.
    if let Some(reason) = u.last_reason.filter(|_| mode != Mode::Autonomous) {
        parts.push(format!("last hand-back: {reason}"));
    }
    let text = format!(" {} ", parts.join(" · "));
    let style = if alarm && mode != Mode::Stopped { app.theme.banner(Mode::Stopped) } else { app.theme.banner(mode) };
    f.render_widget(Paragraph::new(text).style(style), r);
}

fn draw_gauges(app: &App, f: &mut TermFrame, r: Rect, lines_per_axis: u16) {
    let t = &app.theme;
    let u = &app.latest;
    // Replaying to the view: the motors as recorded (the live rig stands still).
    let recorded = u.replay.as_ref().filter(|rp| rp.playing && !rp.to_rig && app.mode() == Mode::Replay).and_then(|rp| rp.recorded);
    let shown = recorded.unwrap_or(u.record);
    let w = inner(r).width as usize;
    let label = 12;
    // The widest line is the position's: label, bar, " -130.0 deg" and
    // " (max 180)" (it was cut at the pane's edge: `-130.0 deg (max 18`).
    let bar_w = (w.saturating_sub(label + 23)).clamp(6, 60) & !1;
    let mut lines = Vec::new();
    for (i, axis) in Axis::ALL.iter().enumerate() {
        let v = shown.commanded.get(*axis);
        let (l, rr) = centred_bar(v, bar_w);
        let mut first = vec![Span::styled(format!("{:<label$}", axis.name()), t.fg(t.title)), Span::styled(l, t.fg(t.bar_negative)), Span::styled("│", t.fg(t.dim)), Span::styled(rr, t.fg(t.bar_positive)), Span::raw(format!(" {v:+.2}"))];
        if w > 70 {
            first.push(Span::styled(format!("  stick {:+.2}", shown.joystick.get(*axis)), t.fg(t.dim)));
        }
        lines.push(Line::from(first));
        let range = app.setup.limits.get(*axis);
        let pos = shown.positions.get(*axis);
        let frac = if range.span() > 0.0 { (pos - range.min) / range.span() } else { 0.5 };
        let near = !(range.min + 0.02 * range.span()..=range.max - 0.02 * range.span()).contains(&pos);
        let at = format!(" {pos:.1} {}", axis.unit());
        let max = format!(" (max {:.0})", range.max);
        let fits = label + bar_w + 1 + at.chars().count() + max.chars().count() <= w;
        lines.push(Line::from(vec![
            Span::styled(format!("{:>label$}", format!("{:.0} ", range.min)), t.fg(t.dim)),
            Span::styled(position_bar(frac, bar_w + 1), t.fg(if near { t.warning } else { t.position })),
            Span::raw(at),
            Span::styled(if fits { max } else { String::new() }, t.fg(t.dim)),
        ]));
        if lines_per_axis >= 3 {
            // The whole window (four seconds) in the bar's width, oldest left.
            let all: Vec<f32> = app.trend[i].iter().copied().collect();
            let cells = (bar_w + 1).min(all.len());
            let trend = (0..cells).map(|c| all[c * all.len() / cells.max(1)]);
            lines.push(Line::from(vec![Span::styled(format!("{:>label$}", format!("{:+.1}/s ", app.velocity[i])), t.fg(t.dim)), Span::styled(sparkline(trend), t.fg(t.dim))]));
        }
    }
    let title = if recorded.is_some() { " motors AS RECORDED (replay to the view): command, position " } else { " motors: command, position, velocity " };
    let mut b = block(app, title);
    if u.contact && recorded.is_none() {
        // The advance crawls at the wall: say why, where the operator looks.
        b = b.title(Span::styled(" WALL CONTACT: advance slowed ", t.fg(t.warning).add_modifier(Modifier::BOLD | Modifier::REVERSED)));
    }
    f.render_widget(Paragraph::new(lines).block(b), r);
}

/// The attempt under way, in a few words (the banner and the summary).
fn attempt_text(t: &crate::control::trial_plan::TrialStatus) -> String {
    match &t.current {
        Some(c) => {
            let clock = if c.elapsed_s > 0.0 { format!(" {:.0}/{:.0} s", c.elapsed_s, t.time_limit_s) } else { String::new() };
            format!("TRIAL {}/{}: {} #{} {}{clock}", c.index + 1, t.total, c.target, c.attempt, c.phase)
        }
        None => format!("TRIAL done: {} of {} attempts", t.done, t.total),
    }
}

/// A trial's live tally, per target, where the goals are otherwise.
fn draw_trial(app: &App, f: &mut TermFrame, r: Rect) {
    let t = &app.theme;
    let Some(tr) = &app.latest.trial else { return };
    let k = |n: &str| app.keys.first_key(n);
    let title = format!(" trial {} · {} of {} done · {} per attempt from the engage ", tr.name, tr.done, tr.total, mmss(tr.time_limit_s));
    let mut l = vec![Line::styled(format!("{:<7}{:>9}{:>9}{:>16}{:>8}{:>11}{:>14}", "target", "attempts", "reached", "after takeover", "failed", "takeovers", "time to goal"), t.fg(t.title))];
    for row in &tr.tally {
        let name = row.target.map_or_else(|| "all".to_string(), |g| g.to_string());
        let time = if row.mean_time_s.is_finite() { format!("{:.1} s", row.mean_time_s) } else { "-".into() };
        let style = if row.target.is_none() { t.fg(t.text).add_modifier(Modifier::BOLD) } else { t.fg(t.text) };
        l.push(Line::styled(format!("{name:<7}{:>9}{:>9}{:>16}{:>8}{:>11}{time:>14}", row.attempts, row.reached, row.after_takeover, row.failed, row.takeovers), style));
    }
    l.push(Line::raw(""));
    let now = match &tr.current {
        Some(c) => format!("now: attempt {} of {}: {} #{} · {} · takeovers {}", c.index + 1, tr.total, c.target, c.attempt, c.phase, c.takeovers),
        None => format!("all {} attempts done: `cathnav report {}` makes the table", tr.total, tr.dir.display()),
    };
    l.push(Line::styled(now, t.fg(t.good)));
    l.push(Line::styled(format!("{} engage · {} reached · {} failed · a takeover is counted, drive on or re-engage", k("engage"), k("mark-succeeded"), k("mark-failed")), t.fg(t.key)));
    f.render_widget(Paragraph::new(l).wrap(Wrap { trim: false }).block(block(app, &title)), r);
}

fn draw_goals(app: &App, f: &mut TermFrame, r: Rect) {
    let t = &app.theme;
    let b = block(app, " goals ");
    let inner = b.inner(r);
    f.render_widget(b, r);
    // The session's goal is named only while it differs (a goal key not yet taken).
    let session_goal = app.latest.goal.filter(|g| *g != app.goal).map(|g| format!(" (session still {g})")).unwrap_or_default();
    let have = app.goal_images.iter().filter(|g| g.is_some()).count();
    let head = Line::from(vec![
        Span::raw("goal "),
        Span::styled(app.goal.to_string(), t.fg(t.good).add_modifier(Modifier::BOLD)),
        Span::styled(format!("{session_goal} · images {have}/9 · "), t.fg(t.dim)),
        Span::styled(app.keys.first_key("capture-goal"), t.fg(t.key)),
        Span::styled(" sets this goal's image from the current frame", t.fg(t.dim)),
    ]);
    let [hr, body] = Layout::vertical([Constraint::Length(1), Constraint::Min(0)]).areas(inner);
    f.render_widget(Paragraph::new(head), hr);
    const PER_BAND: u16 = 5;
    let cell_w = (body.width / PER_BAND).max(4);
    let band_h = body.height / 2;
    for target in Target::all() {
        let (band, col) = (target.index() as u16 / PER_BAND, target.index() as u16 % PER_BAND);
        let x = body.x + cell_w * col;
        if x + cell_w > body.x + body.width || band_h < 2 {
            break;
        }
        let cell = Rect { x, y: body.y + band * band_h, width: cell_w - 1, height: band_h };
        // The label sits on the thumbnail's corner: every row is picture.
        let img = Rect { x: cell.x + 3, width: cell.width.saturating_sub(3), ..cell };
        let lab = Rect { width: 3.min(cell.width), height: 1, ..cell };
        match &app.goal_images[target.index()] {
            Some(frame) => camera::thumbnail(frame, img, f.buffer_mut(), app.depth, t.monochrome),
            None => f.render_widget(Paragraph::new("no image").style(t.fg(t.dim)).wrap(Wrap { trim: true }), img),
        }
        let chosen = target == app.goal;
        let style = if chosen { t.fg(t.good).add_modifier(Modifier::BOLD | Modifier::REVERSED) } else { t.fg(t.text) };
        f.render_widget(Paragraph::new(Span::styled(format!("{target}"), style)), lab);
    }
}

fn recording_lines(app: &App, _compact: bool) -> Vec<Line<'static>> {
    let t = &app.theme;
    let r = &app.latest.recording;
    let k = |n: &str| app.keys.first_key(n);
    let mut l = Vec::new();
    match &r.open {
        Some(p) => {
            l.push(Line::from(Span::styled(format!("● REC {}", mmss(r.elapsed_s)), t.fg(t.recording).add_modifier(Modifier::BOLD))));
            l.push(Line::raw(file_name(p)));
        }
        None => {
            l.push(Line::styled("not recording", t.fg(t.dim)));
            l.push(Line::raw(""));
        }
    }
    l.push(Line::raw(format!("episodes this session {}", r.closed)));
    match r.last.as_deref() {
        Some(p) => {
            l.push(Line::raw(format!("last {}", file_name(p))));
            l.push(Line::from(vec![Span::raw("     "), outcome_span(app, r.last_outcome)]));
        }
        None => l.push(Line::raw("last -")),
    }
    l.push(Line::raw(format!("free disk {}", r.free_disk_bytes.map(bytes).unwrap_or_else(|| "?".into()))));
    let folder = if r.folder.as_os_str().is_empty() { &app.setup.recordings } else { &r.folder };
    l.push(Line::styled(format!("in {}", folder.display()), t.fg(t.dim)));
    l.push(Line::styled(format!("{} start/stop · {} {} mark ok/failed", k("record"), k("mark-succeeded"), k("mark-failed")), t.fg(t.key)));
    l.push(Line::styled(format!("{} discard · {} re-record", k("discard"), k("rerecord")), t.fg(t.key)));
    l
}

/// An episode's mark in words, coloured as good or bad news.
fn outcome_span(app: &App, o: EpisodeOutcome) -> Span<'static> {
    let t = &app.theme;
    match o {
        EpisodeOutcome::Succeeded => Span::styled("✔ succeeded", t.fg(t.good)),
        EpisodeOutcome::Failed => Span::styled("✘ failed", t.fg(t.warning)),
        EpisodeOutcome::Unmarked => Span::styled("unmarked", t.fg(t.dim)),
    }
}

fn recordings_count(n: usize) -> String {
    if n == 1 { "1 recording".into() } else { format!("{n} recordings") }
}

/// A latency figure, or "idle" while the policy is not being run.
fn latency(ms: f32) -> String {
    if ms.is_finite() { format!("{ms:.1}") } else { "idle".into() }
}

fn replay_lines(app: &App, rows: usize) -> Vec<Line<'static>> {
    let t = &app.theme;
    let k = |n: &str| app.keys.first_key(n);
    let mut l = Vec::new();
    match &app.latest.replay {
        Some(rp) if app.mode() == Mode::Replay => {
            l.push(Line::styled(if rp.paused { "❚❚ paused".to_string() } else { format!("▶ playing ×{}", rp.speed) }, t.fg(t.good).add_modifier(Modifier::BOLD)));
            l.push(Line::raw(file_name(&rp.path)));
            l.push(Line::styled(if rp.to_rig { "drives the rig" } else { "view only (rig still)" }, t.fg(t.dim)));
            l.push(Line::raw(format!("tick {} / {} · speed ×{}", rp.tick, rp.ticks, rp.speed)));
            let frac = if rp.ticks > 0 { rp.tick as f64 / rp.ticks as f64 } else { 0.0 };
            l.push(Line::styled(position_bar(frac, 20), t.fg(t.position)));
            l.push(Line::styled(format!("{} pause · {} one tick", k("replay"), k("replay-step")), t.fg(t.key)));
            l.push(Line::styled(format!("{} {} slower / faster", k("replay-slower"), k("replay-faster")), t.fg(t.key)));
            l.push(Line::styled(format!("{} manual · stick takes over", k("disengage")), t.fg(t.key)));
        }
        _ => {
            l.push(Line::styled(format!("{} in {}", recordings_count(app.recordings.len()), app.setup.recordings.display()), t.fg(t.dim)));
            for r in app.recordings.iter().take(rows.saturating_sub(3)) {
                let mark = match r.outcome {
                    EpisodeOutcome::Succeeded => Span::styled("✔ ", t.fg(t.good)),
                    EpisodeOutcome::Failed => Span::styled("✘ ", t.fg(t.warning)),
                    EpisodeOutcome::Unmarked => Span::raw("  "),
                };
                l.push(Line::from(vec![mark, Span::raw(format!("{} ({})", r.name, bytes(r.bytes)))]));
            }
            while l.len() < rows.saturating_sub(1) {
                l.push(Line::raw(""));
            }
            l.push(Line::styled(format!("{} choose one and play", k("replay")), t.fg(t.key)));
        }
    }
    l
}

/// The policy's rate (Hz), the ticks its newest plan covers past this one,
/// and that plan's age (ms).
fn plan_text(p: &crate::control::session::PolicyStatus) -> String {
    if !p.rate_hz.is_finite() && !p.age_ms.is_finite() {
        return "- Hz · ahead - · - ms".into();
    }
    let rate = if p.rate_hz.is_finite() { format!("{:.1}", p.rate_hz) } else { "-".into() };
    let age = if p.age_ms.is_finite() { format!("{:.0}", p.age_ms) } else { "-".into() };
    format!("{rate} Hz · ahead {} · {age} ms", p.planned_ahead)
}

fn autonomy_lines(app: &App, _compact: bool) -> Vec<Line<'static>> {
    let t = &app.theme;
    let k = |n: &str| app.keys.first_key(n);
    let mut l = Vec::new();
    match &app.latest.policy {
        Some(p) => {
            l.push(Line::raw(format!("policy {}", p.checkpoint.display())));
            match p.proposal {
                Some(s) => l.push(Line::raw(format!("proposal {:+.2} {:+.2} {:+.2}", s.translation, s.rotation, s.knob))),
                None => l.push(Line::styled("proposal -", t.fg(t.dim))),
            }
            if p.latency_p50_ms.is_finite() {
                l.push(Line::raw(format!("p50 {} p99 {} ms", latency(p.latency_p50_ms), latency(p.latency_p99_ms))));
                // The rate, the ticks its newest plan covers past this one,
                // and that plan's age: a slow policy shows here before it hands back.
                let thin = p.planned_ahead < 2 && p.rate_hz.is_finite() && (p.rate_hz as f64) < 25.0;
                l.push(Line::styled(plan_text(p), if thin { t.fg(t.warning) } else { t.fg(t.text) }));
            } else {
                l.push(Line::styled(format!("idle in manual ({} warms it)", k("engage")), t.fg(t.dim)));
                l.push(Line::raw(""));
            }
            if p.engaging.is_some() && p.warm < p.window {
                l.push(Line::styled(format!("window {}/{} · filling", p.warm, p.window), t.fg(t.warning)));
            } else {
                l.push(Line::raw(format!("window {}/{} · kept up {}", p.warm, p.window, p.kept_up_ticks)));
            }
        }
        None => {
            l.push(Line::raw(format!("{} (not loaded)", app.setup.policy.display())));
            l.push(Line::styled("proposal -", t.fg(t.dim)));
            l.push(Line::raw(""));
            l.push(Line::raw(""));
            l.push(Line::raw(""));
        }
    }
    let goal = app.latest.goal.unwrap_or(app.goal);
    l.push(if app.latest.goal_reached { Line::styled(format!("goal {goal} reached"), t.fg(t.good).add_modifier(Modifier::BOLD)) } else { Line::raw(format!("goal {goal}")) });
    l.push(Line::raw(""));
    l.push(Line::styled(format!("{} engage (asks) · {} manual", k("engage"), k("disengage")), t.fg(t.key)));
    l.push(Line::styled("stick keys, pad take over", t.fg(t.key)));
    l
}

fn summary_lines(app: &App) -> Vec<Line<'static>> {
    let t = &app.theme;
    let u = &app.latest;
    let k = |n: &str| app.keys.first_key(n);
    let have = app.goal_images.iter().filter(|g| g.is_some()).count();
    let mut l = vec![Line::from(vec![
        Span::styled("goal   ", t.fg(t.title)),
        Span::styled(app.goal.to_string(), t.fg(t.good).add_modifier(Modifier::BOLD)),
        Span::raw(format!("{} · images {have}/9 · {} capture", if u.goal_reached { " REACHED" } else { "" }, k("capture-goal"))),
    ])];
    let r = &u.recording;
    let free = r.free_disk_bytes.map(bytes).unwrap_or_else(|| "?".into());
    l.push(Line::from(match &r.open {
        Some(p) => vec![Span::styled("rec    ", t.fg(t.title)), Span::styled(format!("● {} ", mmss(r.elapsed_s)), t.fg(t.recording).add_modifier(Modifier::BOLD)), Span::raw(format!("{} · {} done · {free} free", file_name(p), r.closed))],
        None => vec![
            Span::styled("rec    ", t.fg(t.title)),
            Span::raw(format!("{} start · {} done · last {} ", k("record"), r.closed, r.last.as_deref().map(file_name).unwrap_or_else(|| "-".into()))),
            outcome_span(app, r.last_outcome),
            Span::raw(format!(" · {free} free")),
        ],
    }));
    l.push(Line::from(match &u.policy {
        Some(p) => vec![Span::styled("auto   ", t.fg(t.title)), Span::raw(format!("p50 {} ms · {} · window {}/{} · kept up {}", latency(p.latency_p50_ms), plan_text(p), p.warm, p.window, p.kept_up_ticks,))],
        None => vec![Span::styled("auto   ", t.fg(t.title)), Span::raw(format!("{} engage (asks) · {}", k("engage"), app.setup.policy.display()))],
    }));
    l.push(Line::from(match (&u.replay, &u.trial) {
        (_, Some(tr)) => {
            let all = tr.tally.last().cloned().unwrap_or_default();
            vec![Span::styled("trial  ", t.fg(t.title)), Span::raw(format!("{} · reached {} of {} ({} after a takeover)", attempt_text(tr), all.reached, all.attempts, all.after_takeover))]
        }
        (Some(rp), _) if app.mode() == Mode::Replay => {
            vec![Span::styled("replay ", t.fg(t.title)), Span::raw(format!("{} {}/{} ×{} {}{}", file_name(&rp.path), rp.tick, rp.ticks, rp.speed, if rp.paused { "paused" } else { "playing" }, if rp.to_rig { " to the rig" } else { " (view only)" }))]
        }
        _ => vec![Span::styled("replay ", t.fg(t.title)), Span::raw(format!("{} choose · {}", k("replay"), recordings_count(app.recordings.len())))],
    }));
    l
}

/// Rows of events the events pane shows on this screen.
pub fn events_rows(app: &App) -> usize {
    layout_with(app.size, app.show_camera, app.camera_small).events.height.saturating_sub(2) as usize
}

/// `text` in rows of at most `width` characters, broken at spaces where it can be.
fn wrap_text(text: &str, width: usize) -> Vec<String> {
    let width = width.max(1);
    let mut rows = Vec::new();
    let mut row = String::new();
    for word in text.split(' ') {
        let (rn, wn) = (row.chars().count(), word.chars().count());
        if rn > 0 && rn + 1 + wn > width {
            rows.push(std::mem::take(&mut row));
        }
        if !row.is_empty() {
            row.push(' ');
        }
        row.push_str(word);
        // A word longer than a row (a path) is cut into rows of its own.
        while row.chars().count() > width {
            let head: String = row.chars().take(width).collect();
            row = row.chars().skip(width).collect();
            rows.push(head);
        }
    }
    if !row.is_empty() || rows.is_empty() {
        rows.push(row);
    }
    rows
}

/// The events, newest at the bottom, each wrapped to the pane's width (no
/// text cut at its edge); scrolled back with the events keys, which the
/// title then names.
fn draw_events(app: &App, f: &mut TermFrame, r: Rect) {
    let t = &app.theme;
    let shown = r.height.saturating_sub(2) as usize;
    const STAMP: usize = 10;
    let width = (r.width.saturating_sub(2) as usize).saturating_sub(STAMP).max(8);
    let newest = app.events.len().saturating_sub(app.events_back);
    let mut rows: Vec<Line> = Vec::new();
    for e in app.events.iter().take(newest).rev() {
        if rows.len() >= shown {
            break;
        }
        let style = match e.kind {
            EventKind::Warning | EventKind::Fault => t.fg(t.warning),
            EventKind::ModeChange | EventKind::Intervention => t.fg(t.title),
            EventKind::GoalReached => t.fg(t.good),
            EventKind::Recording => t.fg(t.recording),
            EventKind::Info => t.fg(t.text),
        };
        let mut lines: Vec<Line> = wrap_text(&e.text, width)
            .into_iter()
            .enumerate()
            .map(|(i, text)| {
                let stamp = if i == 0 { format!("{:8.2}s ", e.time.seconds()) } else { " ".repeat(STAMP) };
                Line::from(vec![Span::styled(stamp, t.fg(t.dim)), Span::styled(text, style)])
            })
            .collect();
        // The newest rows first, so an event taller than what is left shows its start.
        let room = shown - rows.len();
        lines.truncate(room);
        lines.reverse();
        rows.extend(lines);
    }
    rows.reverse();
    let title = if app.events_back > 0 {
        format!(" events · {} newer below · {} newer, {} newest ", app.events_back, app.keys.first_key("events-newer"), app.keys.first_key("events-newest"))
    } else {
        format!(" events · {} older ", app.keys.first_key("events-older"))
    };
    f.render_widget(Paragraph::new(rows).block(block(app, &title)), r);
}

fn draw_status(app: &App, f: &mut TermFrame, r: Rect) {
    let t = &app.theme;
    let h = &app.latest.health;
    let rig_style = if h.rig_ok { t.fg(t.good) } else { t.fg(t.warning) };
    let log = h.log_file.as_ref().map(|p| p.display().to_string()).or_else(|| app.setup.log_file.clone()).unwrap_or_else(|| "no log file".into());
    let line = Line::from(vec![
        Span::raw(" rig "),
        Span::styled(if h.rig.is_empty() { app.setup.rig.clone() } else { h.rig.clone() }, rig_style),
        Span::raw(format!(" · cam {:.1} fps", h.camera_fps)),
        Span::raw(format!(" · pad {}", h.pad.as_deref().unwrap_or("none"))),
        Span::raw(format!(" · jitter p50/p99 {:.2}/{:.2} ms", h.jitter_p50_ms, h.jitter_p99_ms)),
        Span::raw(if h.overruns > 0 { format!(" · {} overruns", h.overruns) } else { String::new() }),
        Span::raw(" · "),
        Span::styled(app.keys.first_key("help"), t.fg(t.key)),
        Span::raw(" help · log "),
        Span::raw(log),
    ]);
    f.render_widget(Paragraph::new(line).style(t.fg(t.dim)), r);
}

fn centred(area: Rect, w: u16, h: u16) -> Rect {
    let (w, h) = (w.min(area.width), h.min(area.height));
    Rect { x: area.x + (area.width - w) / 2, y: area.y + (area.height - h) / 2, width: w, height: h }
}

fn draw_question(app: &App, f: &mut TermFrame, q: Question) {
    let t = &app.theme;
    let last = app.latest.recording.last.as_deref().map(file_name).unwrap_or_else(|| "-".into());
    let (title, body): (&str, Vec<String>) = match q {
        Question::Engage(goal) => {
            (" engage autonomy? ", vec![format!("The policy {} drives to {goal}.", app.setup.policy.display()), "Any stick key or pad input takes over;".into(), format!("{} stops. The hardwired e-stop cuts motor power.", app.keys.first_key("stop"))])
        }
        Question::Discard => (" discard the last episode? ", vec![format!("{last} is deleted.")]),
        Question::ReRecord => (" record the last episode again? ", vec![format!("{last} is deleted and a new episode starts")]),
        Question::Quit => {
            let mut why = Vec::new();
            if app.recording_open() {
                why.push("The recording is closed (kept, not lost).".to_string());
            }
            if app.mode() == Mode::Autonomous {
                why.push("Autonomy ends and the rig is stopped.".to_string());
            }
            why.push(format!("{} again or Esc: leave at once.", app.keys.first_key("quit")));
            (" leave the console? ", why)
        }
    };
    // Wrapped here, so the box is as tall as its wrapped text: a long file
    // name pushed the answer line out of a box sized by unwrapped lines.
    let width = 60.min(f.area().width).saturating_sub(2) as usize;
    let mut lines: Vec<Line> = body.iter().flat_map(|b| wrap_text(b, width)).map(Line::raw).collect();
    lines.push(Line::raw(""));
    let answer = format!("{} / Enter: yes    any other key: no", app.keys.first_key("confirm"));
    lines.extend(wrap_text(&answer, width).into_iter().map(|a| Line::styled(a, t.fg(t.key).add_modifier(Modifier::BOLD))));
    let r = centred(f.area(), 60, lines.len() as u16 + 2);
    // Too little room for all of it: the answer line is what must show.
    let keep = r.height.saturating_sub(2) as usize;
    if lines.len() > keep {
        lines.drain(..lines.len() - keep);
    }
    f.render_widget(Clear, r);
    f.render_widget(Paragraph::new(lines).block(block(app, title)), r);
}

fn draw_replay_list(app: &App, f: &mut TermFrame) {
    let t = &app.theme;
    let area = f.area();
    let r = centred(area, 64, (app.recordings.len() as u16 + 4).clamp(6, area.height.saturating_sub(2)));
    let rows = r.height.saturating_sub(4) as usize;
    let first = app.list_index.saturating_sub(rows.saturating_sub(1));
    let mut lines: Vec<Line> = Vec::new();
    if app.recordings.is_empty() {
        lines.push(Line::raw(format!("no recordings in {}", app.setup.recordings.display())));
    }
    for (i, rec) in app.recordings.iter().enumerate().skip(first).take(rows) {
        let mark = match rec.outcome {
            EpisodeOutcome::Succeeded => "✔ ok",
            EpisodeOutcome::Failed => "✘ failed",
            EpisodeOutcome::Unmarked => "",
        };
        let text = format!("{:<38} {:>9} {mark:<8}", rec.name, bytes(rec.bytes));
        lines.push(if i == app.list_index { Line::styled(format!("▶ {text}"), Style::default().add_modifier(Modifier::REVERSED)) } else { Line::raw(format!("  {text}")) });
    }
    while lines.len() < rows {
        lines.push(Line::raw(""));
    }
    lines.push(Line::raw(""));
    lines.push(Line::styled("↑/↓ choose · Enter play · Esc close", t.fg(t.key)));
    f.render_widget(Clear, r);
    f.render_widget(Paragraph::new(lines).block(block(app, " replay a recording ")), r);
}

fn draw_help(app: &App, f: &mut TermFrame) {
    let t = &app.theme;
    let rows = app.keys.help_rows();
    let area = f.area();
    let two = area.width >= 100 || rows.len() + 2 > area.height as usize;
    let per_col = if two { rows.len().div_ceil(2) } else { rows.len() };
    let col_w: u16 = if two { (area.width.saturating_sub(4) / 2).min(58) } else { 58 };
    let r = centred(area, if two { col_w * 2 + 3 } else { col_w + 2 }, per_col as u16 + 3);
    f.render_widget(Clear, r);
    let b = block(app, " keys (remap them in config.toml [keys]) · Esc closes ");
    let inner = b.inner(r);
    f.render_widget(b, r);
    let cols = if two { Layout::horizontal([Constraint::Length(col_w), Constraint::Length(1), Constraint::Length(col_w)]).split(inner) } else { Layout::horizontal([Constraint::Min(0)]).split(inner) };
    for (c, chunk) in rows.chunks(per_col.max(1)).enumerate() {
        let lines: Vec<Line> = chunk.iter().map(|(k, w)| Line::from(vec![Span::styled(format!("{k:<12}"), t.fg(t.key)), Span::raw(*w)])).collect();
        let target = if two { cols[c * 2] } else { cols[0] };
        f.render_widget(Paragraph::new(lines), target);
    }
}
