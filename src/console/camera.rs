//! The camera view: the newest frame through ratatui-image (halfblocks by
//! default; sixel or kitty where the terminal has them), refreshed at most
//! `fps` times a second so it stays light over SSH.

use image::{DynamicImage, RgbImage, imageops::FilterType};
use ratatui::buffer::Buffer;
use ratatui::layout::{Rect, Size};
use ratatui::style::Color;
use ratatui_image::picker::{Picker, ProtocolType};
use ratatui_image::protocol::Protocol;
use ratatui_image::protocol::halfblocks::Halfblocks;
use ratatui_image::{Image, Resize};

use super::theme::{ColourDepth, rgb_to_256};
use crate::rig::Frame;

/// Colour levels kept per channel in halfblocks: the camera's sensor noise
/// (a few grey levels) then no longer repaints every cell of a still scene,
/// which is most of the bytes over SSH.
pub const QUANTUM: u8 = 16;

pub struct CameraState {
    picker: Picker,
    pub fps_cap: f64,
    protocol: Option<Protocol>,
    area: Rect,
    last_refresh_s: f64,
    last_frame_ns: Option<u64>,
    /// How many times the view was re-encoded (the view's own frame count).
    pub refreshes: u64,
    /// The frame last encoded, with the marks of its tick.
    pub shown: Option<(std::sync::Arc<Frame>, Option<crate::control::session::CameraMarks>)>,
}

impl CameraState {
    pub fn new(fps_cap: f64) -> Self {
        Self::with_picker(Picker::halfblocks(), fps_cap)
    }

    pub fn with_picker(picker: Picker, fps_cap: f64) -> Self {
        Self { picker, fps_cap, protocol: None, area: Rect::default(), last_refresh_s: f64::NEG_INFINITY, last_frame_ns: None, refreshes: 0, shown: None }
    }

    /// Which protocol the view uses ("halfblocks", "sixel", "kitty", "iterm2").
    pub fn protocol_name(&self) -> &'static str {
        match self.picker.protocol_type() {
            ProtocolType::Halfblocks => "halfblocks",
            ProtocolType::Sixel => "sixel",
            ProtocolType::Kitty => "kitty",
            ProtocolType::Iterm2 => "iterm2",
        }
    }

    pub fn clear(&mut self) {
        self.protocol = None;
        self.last_frame_ns = None;
        self.shown = None;
    }

    /// The next refresh re-encodes whatever the frame (a resize, the view shown again).
    pub fn invalidate(&mut self) {
        self.protocol = None;
        self.last_refresh_s = f64::NEG_INFINITY;
    }

    /// Re-encodes `frame` for `area` if the cap allows and there is something new.
    pub fn refresh(&mut self, frame: &Frame, area: Rect, now_s: f64) {
        let new_frame = self.last_frame_ns != Some(frame.time.monotonic_ns);
        let moved = area != self.area || self.protocol.is_none();
        let due = now_s - self.last_refresh_s >= 1.0 / self.fps_cap.max(0.1) - 1e-9;
        if !(moved || (new_frame && due)) || frame.width == 0 || frame.height == 0 || area.width == 0 || area.height == 0 {
            return;
        }
        let Some(img) = RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone()) else { return };
        self.protocol = match self.picker.protocol_type() {
            ProtocolType::Halfblocks => halfblocks(&img, area),
            _ => self.picker.new_protocol(DynamicImage::ImageRgb8(img), Size::new(area.width, area.height), Resize::Scale(Some(FilterType::Triangle))).ok(),
        };
        self.area = area;
        self.last_refresh_s = now_s;
        self.last_frame_ns = Some(frame.time.monotonic_ns);
        self.refreshes += 1;
    }

    /// The cells the view covers in `area` (centred at the top), once encoded.
    pub fn drawn(&self, area: Rect) -> Option<Rect> {
        let size = self.protocol.as_ref()?.size();
        let x = area.x + area.width.saturating_sub(size.width) / 2;
        Some(Rect { x, y: area.y, width: size.width.min(area.width), height: size.height.min(area.height) })
    }

    /// Draws the view centred in `area` (which must be the area it was encoded for).
    pub fn render(&self, area: Rect, buf: &mut Buffer, depth: ColourDepth) {
        let (Some(p), Some(r)) = (&self.protocol, self.drawn(area)) else { return };
        ratatui::widgets::Widget::render(Image::new(p), r, buf);
        if depth == ColourDepth::Ansi256 && matches!(p, Protocol::Halfblocks(_)) {
            to_256(r, buf);
        }
    }
}

/// The frame in half-block cells that keep its aspect (a cell is about twice as tall as wide).
fn halfblocks(img: &RgbImage, area: Rect) -> Option<Protocol> {
    let cells = fit(img.width(), img.height(), area);
    let (w, rows) = (cells.width as u32, cells.height as u32);
    let mut small = image::imageops::resize(img, w, rows * 2, FilterType::Triangle);
    for p in small.pixels_mut() {
        for c in p.0.iter_mut() {
            // Round to the nearest level, keeping white white.
            *c = ((*c as u16 + QUANTUM as u16 / 2) / QUANTUM as u16 * QUANTUM as u16).min(255) as u8;
        }
    }
    Halfblocks::new(DynamicImage::ImageRgb8(small), Size::new(w as u16, rows as u16)).ok().map(Protocol::Halfblocks)
}

fn to_256(r: Rect, buf: &mut Buffer) {
    for y in r.y..r.y + r.height {
        for x in r.x..r.x + r.width {
            if let Some(cell) = buf.cell_mut((x, y)) {
                if let Color::Rgb(a, b, c) = cell.fg {
                    cell.fg = Color::Indexed(rgb_to_256(a, b, c));
                }
                if let Color::Rgb(a, b, c) = cell.bg {
                    cell.bg = Color::Indexed(rgb_to_256(a, b, c));
                }
            }
        }
    }
}

/// The cells a `w` x `h` picture takes in `area` at two pixels per cell's
/// height, centred at the top (as the half-block view draws it).
pub fn fit(w: u32, h: u32, area: Rect) -> Rect {
    if w == 0 || h == 0 || area.width == 0 || area.height == 0 {
        return Rect { x: area.x, y: area.y, width: 0, height: 0 };
    }
    let scale = (area.width as f64 / w as f64).min(area.height as f64 * 2.0 / h as f64);
    let cw = ((w as f64 * scale).floor() as u16).clamp(1, area.width);
    let ch = (((h as f64 * scale) / 2.0).floor() as u16).clamp(1, area.height);
    Rect { x: area.x + (area.width - cw) / 2, y: area.y, width: cw, height: ch }
}

/// Shades from dark to light, for a terminal without colour (`NO_COLOR`).
pub const SHADES: [char; 5] = [' ', '░', '▒', '▓', '█'];

/// The picture in shades made of characters, with no colour at all:
/// legible where colours are off (`NO_COLOR`), where half blocks in
/// colour would be noise. A cell's shade is how far its two pixels are
/// from the picture's background (the median brightness and colourfulness):
/// blank background, light vessels, a dense catheter. Brightness
/// alone showed no vessels: the phantom's pale pink and its grey
/// background are within 4 % of each other in luma.
pub fn shaded(f: &Frame, area: Rect, buf: &mut Buffer) -> Rect {
    let r = fit(f.width, f.height, area);
    if r.width == 0 || f.width == 0 || f.height == 0 {
        return r;
    }
    let (sx, sy) = (f.width as f64 / r.width as f64, f.height as f64 / (r.height as f64 * 2.0));
    let px = |x: u32, y: u32| f.pixel(x.min(f.width - 1), y.min(f.height - 1));
    let mut cells = Vec::with_capacity(r.width as usize * r.height as usize);
    for cy in 0..r.height {
        for cx in 0..r.width {
            let x = ((cx as f64 + 0.5) * sx) as u32;
            let (a, b) = (px(x, ((cy as f64 * 2.0 + 0.5) * sy) as u32), px(x, ((cy as f64 * 2.0 + 1.5) * sy) as u32));
            cells.push([0, 1, 2].map(|c| (a[c] as f32 + b[c] as f32) / 2.0));
        }
    }
    // Brightness and colourfulness (max - min channel) apart: a pale
    // vessel differs from grey in colour, the catheter in brightness, and
    // lighting's slow gradient moves brightness only a little.
    let feature = |p: &[f32; 3]| (0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2], p.iter().copied().fold(f32::MIN, f32::max) - p.iter().copied().fold(f32::MAX, f32::min));
    let (mut lumas, mut chromas): (Vec<f32>, Vec<f32>) = cells.iter().map(feature).unzip();
    lumas.sort_by(f32::total_cmp);
    chromas.sort_by(f32::total_cmp);
    let background = (lumas[lumas.len() / 2], chromas[chromas.len() / 2]);
    let distance: Vec<f32> = cells
        .iter()
        .map(|p| {
            let (l, c) = feature(p);
            ((0.5 * (l - background.0)).powi(2) + (2.0 * (c - background.1)).powi(2)).sqrt()
        })
        .collect();
    // Stretched to the picture's own range (its 98th percentile, so a few
    // bright marks do not flatten everything else into one shade).
    let mut sorted = distance.clone();
    sorted.sort_by(f32::total_cmp);
    let top = sorted[(sorted.len() * 98 / 100).min(sorted.len() - 1)].max(8.0);
    for (i, d) in distance.into_iter().enumerate() {
        let (cx, cy) = ((i % r.width as usize) as u16, (i / r.width as usize) as u16);
        // Within a few levels of the background is the background (noise).
        let level = if d < 0.2 * top { 0 } else { 1 + ((d / top).min(1.0) * (SHADES.len() - 2) as f32).round() as usize };
        if let Some(cell) = buf.cell_mut((r.x + cx, r.y + cy)) {
            cell.set_char(SHADES[level.min(SHADES.len() - 1)]);
        }
    }
    r
}

/// Marks a point given as fractions of the picture drawn in `r` with `symbol`.
pub fn mark(buf: &mut Buffer, r: Rect, at: (f32, f32), symbol: &str, style: ratatui::style::Style) {
    if r.width == 0 || r.height == 0 || !(0.0..1.0).contains(&at.0) || !(0.0..1.0).contains(&at.1) {
        return;
    }
    let x = r.x + ((at.0 * r.width as f32) as u16).min(r.width - 1);
    let y = r.y + ((at.1 * r.height as f32) as u16).min(r.height - 1);
    if let Some(cell) = buf.cell_mut((x, y)) {
        cell.set_symbol(symbol).set_style(style);
    }
}

/// A goal image as a small thumbnail in half-block cells (the same sampling,
/// without ratatui-image: nine of them are redrawn every frame); in grey
/// shades without colour.
pub fn thumbnail(f: &Frame, area: Rect, buf: &mut Buffer, depth: ColourDepth, monochrome: bool) {
    if f.width == 0 || f.height == 0 || area.width == 0 || area.height == 0 {
        return;
    }
    if monochrome {
        shaded(f, area, buf);
        return;
    }
    let scale = (area.width as f64 / f.width as f64).min(area.height as f64 * 2.0 / f.height as f64);
    let (w, h) = ((f.width as f64 * scale) as u16, ((f.height as f64 * scale) / 2.0) as u16);
    let x0 = area.x + (area.width - w.min(area.width)) / 2;
    for cy in 0..h.min(area.height) {
        for cx in 0..w.min(area.width) {
            let px = ((cx as f64 + 0.5) / scale) as u32;
            let c = |y: f64| {
                let p = f.pixel(px.min(f.width - 1), ((y / scale) as u32).min(f.height - 1));
                match depth {
                    ColourDepth::TrueColour => Color::Rgb(p[0], p[1], p[2]),
                    ColourDepth::Ansi256 => Color::Indexed(rgb_to_256(p[0], p[1], p[2])),
                }
            };
            let (top, bottom) = (c(cy as f64 * 2.0 + 0.5), c(cy as f64 * 2.0 + 1.5));
            if let Some(cell) = buf.cell_mut((x0 + cx, area.y + cy)) {
                cell.set_char('▀').set_fg(top).set_bg(bottom);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Issue 43 item 8: under NO_COLOR the simulated camera shows its
    /// vessels (it showed a blank picture with the catheter: the phantom's
    /// pink and its grey background have almost the same brightness).
    #[test]
    fn the_shaded_picture_shows_the_vessels_without_colour() {
        let cfg = crate::sim::SimConfig::default();
        let mut rig = crate::sim::SimRig::new(cfg, cfg.phantom().unwrap(), 1).unwrap();
        let mut frame = Frame::default();
        rig.render(&mut frame);
        let area = Rect::new(0, 0, 40, 20);
        let mut buf = Buffer::empty(area);
        let r = shaded(&frame, area, &mut buf);
        let cells: Vec<&str> = (r.y..r.y + r.height).flat_map(|y| (r.x..r.x + r.width).map(move |x| (x, y))).map(|(x, y)| buf[(x, y)].symbol()).collect();
        let drawn = cells.iter().filter(|c| **c != " ").count() as f64 / cells.len() as f64;
        // The vessel tree covers about a fifth of the picture.
        assert!((0.08..0.5).contains(&drawn), "{:.0} % of the cells drawn:\n{}", drawn * 100.0, cells.chunks(r.width as usize).map(|l| l.concat()).collect::<Vec<_>>().join("\n"));
    }

    fn frame(t: u64) -> Frame {
        let mut f = Frame::new(64, 48);
        for (i, b) in f.rgb.iter_mut().enumerate() {
            *b = (i % 251) as u8;
        }
        f.time.monotonic_ns = t;
        f
    }

    #[test]
    fn the_refresh_cap_holds_and_a_resize_redraws_at_once() {
        let mut c = CameraState::new(5.0);
        let area = Rect::new(0, 0, 40, 20);
        c.refresh(&frame(1), area, 0.0);
        assert_eq!(c.refreshes, 1);
        c.refresh(&frame(2), area, 0.1);
        assert_eq!(c.refreshes, 1, "within 200 ms: no re-encode");
        c.refresh(&frame(3), area, 0.2);
        assert_eq!(c.refreshes, 2);
        c.refresh(&frame(3), area, 0.5);
        assert_eq!(c.refreshes, 2, "the same frame is not encoded twice");
        c.refresh(&frame(3), Rect::new(0, 0, 30, 10), 0.51);
        assert_eq!(c.refreshes, 3, "a new size redraws now");
        let size = c.protocol.as_ref().unwrap().size();
        // 64x48 in 30x10 cells at two pixels per cell's height: 26x10.
        assert_eq!((size.width, size.height), (26, 10));
    }
}
