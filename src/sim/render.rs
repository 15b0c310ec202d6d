//! The simulated top camera: the phantom drawn once per episode (with that
//! episode's camera pose and colours), then per frame the catheter, the
//! lighting gradient and sensor noise. Drawing is tiny-skia's; the per-frame
//! work is one copy, one stroke and one pass over the pixels.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tiny_skia::{Color, FillRule, LineCap, LineJoin, Paint, PathBuilder, Pixmap, Stroke, Transform};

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
        let transform = Transform::from_row(
            (s * c) as f32,
            (-s * sn) as f32,
            (-s * sn) as f32,
            (-s * c) as f32,
            (w / 2.0 - s * c * cx + s * sn * cy) as f32,
            (h / 2.0 + s * sn * cx + s * c * cy) as f32,
        );
        Self { transform }
    }

    /// Pixel coordinates (x right, y down; pixel centres at +0.5) of a world point.
    pub fn project(&self, p: Vec2) -> (f64, f64) {
        let t = self.transform;
        let (x, y) = (p.x as f32, p.y as f32);
        ((t.sx * x + t.kx * y + t.tx) as f64, (t.ky * x + t.sy * y + t.ty) as f64)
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
        Self {
            table: j([196, 201, 207]),
            wall: j([150, 102, 104]),
            lumen: j([232, 190, 186]),
            dot: j([214, 30, 34]),
            catheter: j([36, 40, 50]),
        }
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
    background: Pixmap,
    canvas: Pixmap,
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
        let dir = rng.random_range(0.0..std::f64::consts::TAU);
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
        let canvas = background.clone();
        Self { pose, width: w, height: h, palette, catheter_width_mm: catheter_diameter_mm, background, canvas, gain, noise, rng }
    }

    pub fn width(&self) -> u32 {
        self.width
    }
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Draws one frame with the catheter's body (entry to tip) into `frame`.
    pub fn render(&mut self, body: &[Vec2], frame: &mut Frame) {
        self.canvas.data_mut().copy_from_slice(self.background.data());
        if let Some(path) = polyline(body) {
            self.canvas.stroke_path(
                &path,
                &paint(self.palette.catheter),
                &round_stroke(self.catheter_width_mm),
                self.pose.transform,
                None,
            );
        }
        frame.width = self.width;
        frame.height = self.height;
        let n = (self.width * self.height) as usize;
        frame.rgb.resize(n * 3, 0);
        let offset = self.rng.random_range(0..=NOISE_SLACK);
        let noise = &self.noise[offset..offset + n * 3];
        let src = self.canvas.data();
        for (i, ((out, px), g)) in frame.rgb.chunks_exact_mut(3).zip(src.chunks_exact(4)).zip(&self.gain).enumerate() {
            let nz = &noise[i * 3..i * 3 + 3];
            for c in 0..3 {
                let v = ((px[c] as u32 * *g as u32) >> 8) as i32 + nz[c] as i32;
                out[c] = v.clamp(0, 255) as u8;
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
    let vessel_paths: Vec<(tiny_skia::Path, f64)> = phantom
        .vessels
        .iter()
        .filter_map(|v| polyline(&v.centreline.points).map(|p| (p, v.radius_mm)))
        .chain(polyline(&sheath).map(|p| (p, phantom.vessels[0].radius_mm)))
        .collect();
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
