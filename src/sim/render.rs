//! The simulated top camera: the phantom drawn and lit once per episode (with
//! that episode's camera pose and colours); per frame, one copy of that, one
//! pass adding sensor noise, and the catheter blended in through a coverage
//! mask, touching only the pixels it covers. Drawing is tiny-skia's.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tiny_skia::{Color, FillRule, LineCap, LineJoin, Mask, Paint, PathBuilder, Pixmap, Stroke, Transform};

use super::CameraConfig;
use super::geom::Vec2;
use super::phantom::Phantom;
use crate::rig::Frame;

/// Extra noise samples beyond one frame, so each frame reads the noise tile
/// from a different offset.
const NOISE_SLACK: usize = 8191;

/// World (mm, y up) to pixels (y down), with the episode's pose jitter.
#[derive(Clone, Copy, Debug)]
pub struct CameraPose {
    transform: Transform,
}

impl CameraPose {
    pub fn new(cfg: &CameraConfig, phantom: &Phantom, rng: &mut ChaCha8Rng) -> Self {
        let (w, h) = (cfg.width as f64, cfg.height as f64);
        let mut jitter = |amp: f64| if amp > 0.0 { rng.random_range(-amp..=amp) } else { 0.0 };
        let s = (w.min(h) / phantom.field_mm.x.max(phantom.field_mm.y)) * (1.0 + jitter(cfg.jitter_scale));
        let phi = jitter(cfg.jitter_deg).to_radians();
        let cx = phantom.field_mm.x / 2.0 + jitter(cfg.jitter_mm);
        let cy = phantom.field_mm.y / 2.0 + jitter(cfg.jitter_mm);
        let (sn, c) = phi.sin_cos();
        let transform = Transform::from_row((s * c) as f32, (-s * sn) as f32, (-s * sn) as f32, (-s * c) as f32, (w / 2.0 - s * c * cx + s * sn * cy) as f32, (h / 2.0 + s * sn * cx + s * c * cy) as f32);
        Self { transform }
    }

    /// Pixel coordinates (x right, y down; pixel centres at +0.5) of a world point.
    pub fn project(&self, p: Vec2) -> (f64, f64) {
        let t = self.transform;
        let (x, y) = (p.x as f32, p.y as f32);
        ((t.sx * x + t.kx * y + t.tx) as f64, (t.ky * x + t.sy * y + t.ty) as f64)
    }

    /// The world point (mm) at pixel coordinates `(x, y)`: `project`'s inverse.
    pub fn unproject(&self, (x, y): (f64, f64)) -> Vec2 {
        let t = self.transform;
        let (a, b, c, d) = (t.sx as f64, t.kx as f64, t.ky as f64, t.sy as f64);
        let (u, v) = (x - t.tx as f64, y - t.ty as f64);
        let det = a * d - b * c;
        if det.abs() < 1e-12 {
            return Vec2::new(0.0, 0.0);
        }
        Vec2::new((d * u - b * v) / det, (a * v - c * u) / det)
    }

    /// Pixels per millimetre.
    pub fn scale(&self) -> f64 {
        (self.transform.sx as f64).hypot(self.transform.ky as f64)
    }
}

#[derive(Clone, Copy, Debug)]
struct Palette {
    table: [u8; 3],
    wall: [u8; 3],
    lumen: [u8; 3],
    dot: [u8; 3],
    catheter: [u8; 3],
}

impl Palette {
    fn new(jitter: f64, rng: &mut ChaCha8Rng) -> Self {
        let mut j = |c: [u8; 3]| {
            let k = if jitter > 0.0 { 1.0 + rng.random_range(-jitter..=jitter) } else { 1.0 };
            c.map(|v| (v as f64 * k).round().clamp(0.0, 255.0) as u8)
        };
        Self { table: j([196, 201, 207]), wall: j([150, 102, 104]), lumen: j([232, 190, 186]), dot: j([214, 30, 34]), catheter: j([36, 40, 50]) }
    }
}

fn paint(c: [u8; 3]) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c[0], c[1], c[2], 255);
    p.anti_alias = true;
    p
}

fn polyline(points: &[Vec2]) -> Option<tiny_skia::Path> {
    let mut pb = PathBuilder::new();
    let first = points.first()?;
    pb.move_to(first.x as f32, first.y as f32);
    for p in &points[1..] {
        pb.line_to(p.x as f32, p.y as f32);
    }
    pb.finish()
}

fn round_stroke(width: f64) -> Stroke {
    Stroke { width: width as f32, line_cap: LineCap::Round, line_join: LineJoin::Round, ..Stroke::default() }
}

/// Renders frames of one episode.
pub struct Renderer {
    pub pose: CameraPose,
    width: u32,
    height: u32,
    palette: Palette,
    catheter_width_mm: f64,
    /// The phantom as drawn, unlit (RGBA).
    background: Pixmap,
    /// The phantom lit, RGB: every frame starts as a copy of it.
    lit: Vec<u8>,
    /// The catheter's coverage in this frame.
    mask: Mask,
    /// Lighting gain per pixel, 256 = 1.0.
    gain: Vec<u16>,
    noise: Vec<i8>,
    rng: ChaCha8Rng,
}

impl Renderer {
    pub fn new(cfg: &CameraConfig, catheter_diameter_mm: f64, phantom: &Phantom, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pose = CameraPose::new(cfg, phantom, &mut rng);
        let palette = Palette::new(cfg.colour_jitter, &mut rng);
        let (w, h) = (cfg.width.max(1), cfg.height.max(1));
        // Pixmap::new fails only on a zero or absurd size; CameraConfig validates both.
        let mut background = Pixmap::new(w, h).unwrap_or_else(|| Pixmap::new(1, 1).expect("1x1 pixmap"));
        draw_phantom(&mut background, phantom, &pose, &palette);

        // Lighting: a gradient across the plate from a random side, and vignetting.
        let random_dir = rng.random_range(0.0..std::f64::consts::TAU);
        let dir = if cfg.random_light { random_dir } else { 1.25 * std::f64::consts::PI };
        let (dx, dy) = (dir.cos(), dir.sin());
        let mut gain = Vec::with_capacity((w * h) as usize);
        for y in 0..h {
            for x in 0..w {
                let u = (x as f64 + 0.5) / w as f64 * 2.0 - 1.0;
                let v = (y as f64 + 0.5) / h as f64 * 2.0 - 1.0;
                let g = 1.0 + cfg.lighting * 0.5 * (u * dx + v * dy) - cfg.lighting * 0.35 * (u * u + v * v);
                gain.push((g.clamp(0.0, 2.0) * 256.0).round() as u16);
            }
        }
        // Sensor noise: a tile of roughly Gaussian values (sum of three uniforms).
        let n = (w * h * 3) as usize + NOISE_SLACK;
        let amp = cfg.noise;
        let noise = (0..n)
            .map(|_| {
                if amp <= 0.0 {
                    return 0;
                }
                let s: f64 = (0..3).map(|_| rng.random_range(-1.0..1.0)).sum();
                (s * amp).round().clamp(-127.0, 127.0) as i8
            })
            .collect();
        let lit = background.data().chunks_exact(4).zip(&gain).flat_map(|(px, g)| [0, 1, 2].map(|c| ((px[c] as u32 * *g as u32) >> 8).min(255) as u8)).collect();
        // Same size as the background pixmap, which exists.
        let mask = Mask::new(w, h).unwrap_or_else(|| Mask::new(1, 1).expect("1x1 mask"));
        Self { pose, width: w, height: h, palette, catheter_width_mm: catheter_diameter_mm, background, lit, mask, gain, noise, rng }
    }

    pub fn width(&self) -> u32 {
        self.width
    }
    /// Where a world point (mm) appears in the picture, in pixels.
    pub fn project(&self, p: Vec2) -> (f64, f64) {
        self.pose.project(p)
    }
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Draws one frame with the catheter's body (entry to tip) into `frame`.
    pub fn render(&mut self, body: &[Vec2], frame: &mut Frame) {
        let (w, h) = (self.width as usize, self.height as usize);
        frame.width = self.width;
        frame.height = self.height;
        frame.rgb.resize(w * h * 3, 0);
        frame.rgb.copy_from_slice(&self.lit);
        let offset = self.rng.random_range(0..=NOISE_SLACK);
        let noise = &self.noise[offset..offset + w * h * 3];
        for (o, n) in frame.rgb.iter_mut().zip(noise) {
            *o = o.saturating_add_signed(*n);
        }

        let Some(path) = polyline(body) else { return };
        let stroke = round_stroke(self.catheter_width_mm);
        let Some(outline) = path.stroke(&stroke, self.pose.scale() as f32) else { return };
        self.mask.data_mut().fill(0);
        self.mask.fill_path(&outline, FillRule::Winding, true, self.pose.transform);

        // Only the catheter's bounding box can have coverage.
        let pad = self.catheter_width_mm * self.pose.scale() + 2.0;
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for p in body {
            let (x, y) = self.pose.project(*p);
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
        }
        let clamp = |v: f64, hi: usize| (v.max(0.0) as usize).min(hi);
        let (x0, x1) = (clamp(x0 - pad, w), clamp(x1 + pad + 1.0, w));
        let (y0, y1) = (clamp(y0 - pad, h), clamp(y1 + pad + 1.0, h));
        let cath = self.palette.catheter;
        let mask = self.mask.data();
        for y in y0..y1 {
            for x in x0..x1 {
                let i = y * w + x;
                let a = mask[i] as u32;
                if a == 0 {
                    continue;
                }
                let g = self.gain[i] as u32;
                for c in 0..3 {
                    let under = self.lit[i * 3 + c] as u32;
                    let over = ((cath[c] as u32 * g) >> 8).min(255);
                    let v = (under * (255 - a) + over * a + 127) / 255;
                    frame.rgb[i * 3 + c] = (v as u8).saturating_add_signed(noise[i * 3 + c]);
                }
            }
        }
    }

    /// The phantom without catheter, lighting or noise (for the manual).
    pub fn background_rgb(&self) -> Vec<u8> {
        self.background.data().chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect()
    }

    pub fn catheter_colour(&self) -> [u8; 3] {
        self.palette.catheter
    }
}

fn draw_phantom(pm: &mut Pixmap, phantom: &Phantom, pose: &CameraPose, pal: &Palette) {
    pm.fill(Color::from_rgba8(pal.table[0], pal.table[1], pal.table[2], 255));
    let t = pose.transform;
    let sheath = [phantom.sheath_start, phantom.entry];
    let vessel_paths: Vec<(tiny_skia::Path, f64)> = phantom.vessels.iter().filter_map(|v| polyline(&v.centreline.points).map(|p| (p, v.radius_mm))).chain(polyline(&sheath).map(|p| (p, phantom.vessels[0].radius_mm))).collect();
    // Walls first, then every lumen over them, so bifurcations merge cleanly.
    for (path, r) in &vessel_paths {
        pm.stroke_path(path, &paint(pal.wall), &round_stroke(2.0 * r + 1.6), t, None);
    }
    for (path, r) in &vessel_paths {
        pm.stroke_path(path, &paint(pal.lumen), &round_stroke(2.0 * r), t, None);
    }
    let dot = paint(pal.dot);
    for p in phantom.targets.iter().map(|t| t.point).chain(std::iter::once(phantom.entry)) {
        if let Some(c) = PathBuilder::from_circle(p.x as f32, p.y as f32, 2.2) {
            pm.fill_path(&c, &dot, FillRule::Winding, t, None);
        }
    }
}
