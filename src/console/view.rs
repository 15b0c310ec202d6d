//! Drawing the console: reads the state, changes nothing.

use ratatui::Frame as TermFrame;
use ratatui::buffer::Buffer;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::text::{Line, Span};
use ratatui::widgets::{Block, Borders, Clear, Paragraph, Widget, Wrap};

use super::app::App;
use super::theme::Theme;
use crate::rig::{Axis, Frame};

/// The camera frame in half-block cells: each cell shows two pixels, the top
/// one as the glyph's colour and the bottom one as its background.
pub struct CameraView<'a>(pub &'a Frame);

impl Widget for CameraView<'_> {
    fn render(self, area: Rect, buf: &mut Buffer) {
        let f = self.0;
        if f.width == 0 || f.height == 0 || area.width == 0 || area.height == 0 {
            return;
        }
        // Keep the frame's aspect: a cell is about twice as tall as wide.
        let rows_px = area.height as u32 * 2;
        let scale = (area.width as f64 / f.width as f64).min(rows_px as f64 / f.height as f64);
        let (w, h) = ((f.width as f64 * scale) as u16, ((f.height as f64 * scale) / 2.0) as u16);
        let x0 = area.x + (area.width - w.min(area.width)) / 2;
        for cy in 0..h.min(area.height) {
            for cx in 0..w.min(area.width) {
                let px = ((cx as f64 + 0.5) / scale) as u32;
                let top = ((cy as f64 * 2.0 + 0.5) / scale) as u32;
                let bottom = ((cy as f64 * 2.0 + 1.5) / scale) as u32;
                let c = |y: u32| {
                    let p = f.pixel(px.min(f.width - 1), y.min(f.height - 1));
                    Color::Rgb(p[0], p[1], p[2])
                };
                if let Some(cell) = buf.cell_mut((x0 + cx, area.y + cy)) {
                    cell.set_char('▀').set_fg(c(top)).set_bg(c(bottom));
                }
            }
        }
    }
}

/// A bar centred on zero for a value in [-1, 1].
fn centred_bar(v: f32, width: usize) -> (String, String) {
    let half = width / 2;
    let n = ((v.abs().min(1.0) * half as f32).round()) as usize;
    let mut left = " ".repeat(half);
    let mut right = " ".repeat(half);
    if v < 0.0 {
        left = format!("{}{}", " ".repeat(half - n), "█".repeat(n));
    } else {
        right = format!("{}{}", "█".repeat(n), " ".repeat(half - n));
    }
    (left, right)
}

fn position_bar(frac: f64, width: usize) -> String {
    let i = ((frac.clamp(0.0, 1.0)) * (width.saturating_sub(1)) as f64).round() as usize;
    (0..width).map(|k| if k == i { '●' } else { '─' }).collect()
}

fn sparkline(values: impl Iterator<Item = f32>) -> String {
    const LEVELS: [char; 8] = ['▁', '▂', '▃', '▄', '▅', '▆', '▇', '█'];
    values.map(|v| LEVELS[(((v.clamp(-1.0, 1.0) + 1.0) / 2.0 * 7.0).round()) as usize]).collect()
}

pub fn draw(app: &App, theme: &Theme, f: &mut TermFrame) {
    let area = f.area();
    let [banner, body, status] = Layout::vertical([Constraint::Length(1), Constraint::Min(0), Constraint::Length(1)]).areas(area);

    // The mode banner: cannot be missed.
    let mode = app.mode();
    let (fg, bg) = if mode == crate::control::Mode::Stopped { theme.banner_stopped } else { theme.banner_manual };
    let reached = match app.reached_at {
        Some(t) => format!("  {} REACHED in {t:.1} s", app.target),
        None => String::new(),
    };
    let why = match (mode, app.control.last_reason()) {
        (crate::control::Mode::Stopped, Some(r)) => format!(" · {r} · Enter re-arms"),
        (crate::control::Mode::Stopped, None) => " · Enter re-arms".to_string(),
        _ => String::new(),
    };
    let banner_text = format!(" {} · simulated rig · goal {}{reached}{why} ", mode.banner(), app.target);
    f.render_widget(
        Paragraph::new(banner_text).style(Style::default().fg(fg).bg(bg).add_modifier(Modifier::BOLD)),
        banner,
    );

    let wide = body.width >= 70 && app.show_camera;
    let [camera_area, side] = if wide {
        let cam_w = (body.height.saturating_mul(2)).min(body.width.saturating_sub(36));
        Layout::horizontal([Constraint::Length(cam_w), Constraint::Min(30)]).areas(body)
    } else {
        [Rect::default(), body]
    };
    if wide {
        let block = Block::default().borders(Borders::ALL).title(" camera ").border_style(Style::default().fg(theme.border));
        let inner = block.inner(camera_area);
        f.render_widget(block, camera_area);
        f.render_widget(CameraView(&app.frame), inner);
    }

    let [gauges, events] = Layout::vertical([Constraint::Length(16), Constraint::Min(0)]).areas(side);
    let state = app.rig.state();
    let cfg = app.rig.config();
    let mut lines = Vec::new();
    let bar_w = (gauges.width as usize).saturating_sub(28).clamp(6, 30) & !1; // label 12, value 12, borders
    for (i, axis) in Axis::ALL.iter().enumerate() {
        let v = app.command.get(*axis);
        let (l, r) = centred_bar(v, bar_w);
        lines.push(Line::from(vec![
            Span::styled(format!("{:<12}", axis.name()), Style::default().fg(theme.title)),
            Span::styled(l, Style::default().fg(theme.bar_negative)),
            Span::styled("│", Style::default().fg(theme.dim)),
            Span::styled(r, Style::default().fg(theme.bar_positive)),
            Span::raw(format!(" {v:+.2}")),
        ]));
        let range = cfg.limits.get(*axis);
        let pos = state.positions.get(*axis);
        lines.push(Line::from(vec![
            Span::raw(format!("{:<12}", "")),
            Span::styled(position_bar((pos - range.min) / range.span(), bar_w + 1), Style::default().fg(theme.position)),
            Span::raw(format!(" {pos:7.1} {}", axis.unit())),
        ]));
        lines.push(Line::from(vec![
            Span::raw(format!("{:<12}", "")),
            Span::styled(sparkline(app.trend[i].iter().copied().rev().take(bar_w + 1).collect::<Vec<_>>().into_iter().rev()), Style::default().fg(theme.dim)),
        ]));
    }
    let vessel = app.rig.phantom().vessels[state.vessel].name;
    let to_goal = state.tip.dist(app.rig.phantom().target(app.target).point);
    lines.push(Line::raw(""));
    lines.push(Line::from(vec![Span::styled("tip in      ", Style::default().fg(theme.title)), Span::raw(vessel)]));
    lines.push(Line::from(vec![
        Span::styled("to goal     ", Style::default().fg(theme.title)),
        Span::raw(format!("{to_goal:.0} mm   centreline {:.1} mm", state.centreline_distance_mm)),
    ]));
    let contact_style = if state.in_contact { Style::default().fg(theme.warning) } else { Style::default() };
    lines.push(Line::from(vec![
        Span::styled("contacts    ", Style::default().fg(theme.title)),
        Span::styled(format!("{}{}", state.contacts, if state.in_contact { "  (pressing on the wall)" } else { "" }), contact_style),
    ]));
    f.render_widget(
        Paragraph::new(lines).block(Block::default().borders(Borders::ALL).title(" axes ").border_style(Style::default().fg(theme.border))),
        gauges,
    );

    let shown = events.height.saturating_sub(2) as usize;
    let ev: Vec<Line> = app.events.iter().rev().take(shown).rev().map(|e| Line::raw(e.as_str())).collect();
    f.render_widget(
        Paragraph::new(ev).block(Block::default().borders(Borders::ALL).title(" events ").border_style(Style::default().fg(theme.border))),
        events,
    );

    let log = app.log_file.as_deref().unwrap_or("no log file");
    f.render_widget(
        Paragraph::new(Line::from(vec![
            Span::styled(" W/S", Style::default().fg(theme.key)),
            Span::raw(" advance/retract "),
            Span::styled("A/D", Style::default().fg(theme.key)),
            Span::raw(" rotate "),
            Span::styled("J/L", Style::default().fg(theme.key)),
            Span::raw(" knob "),
            Span::styled("1-9", Style::default().fg(theme.key)),
            Span::raw(" goal "),
            Span::styled("Space", Style::default().fg(theme.key)),
            Span::raw(" STOP "),
            Span::styled("?", Style::default().fg(theme.key)),
            Span::raw(" help "),
            Span::styled("Esc", Style::default().fg(theme.key)),
            Span::raw(format!(" quit · log {log}")),
        ]))
        .style(Style::default().fg(theme.dim)),
        status,
    );

    if app.show_help {
        let w = 56.min(area.width);
        let h = 16.min(area.height);
        let r = Rect { x: area.x + (area.width - w) / 2, y: area.y + (area.height - h) / 2, width: w, height: h };
        f.render_widget(Clear, r);
        f.render_widget(
            Paragraph::new(HELP).wrap(Wrap { trim: false }).block(Block::default().borders(Borders::ALL).title(" keys ")),
            r,
        );
    }
}

pub const HELP: &str = "\
W / Up      advance (translation +)
S / Down    retract (translation -)
A / Left    rotate -      D / Right  rotate +
J / Z       knob -        L / X      knob +
Space       STOP: zero command, latched
Enter       re-arm after a stop
0 / Bksp    let go of the stick
1 .. 9      choose the goal P1 .. P9
N           new episode from the entry
C           show or hide the camera
?           this help
Esc         close this help; quit
Q, Ctrl-C   quit";
