//! What a perception sees, drawn beside the truth.

use super::*;

/// One frame's picture for the sheet: the frame with the truth (green) and
/// the perception's prediction (magenta) drawn over it: the tip (a ring)
/// and its heading (a line), the route's next bifurcation (a square), the
/// target (a cross); a bar along the bottom shows the distance to the next
/// bifurcation (true above, predicted below, 60 mm full width).
pub(super) fn drawn(frame: &Frame, truth: &[f32], seen: &[f32]) -> image::RgbImage {
    let mut img = frame.to_image();
    let (w, h) = (img.width() as f64, img.height() as f64);
    let put = |img: &mut image::RgbImage, x: f64, y: f64, c: [u8; 3]| {
        if x >= 0.0 && y >= 0.0 && x < w && y < h {
            img.put_pixel(x as u32, y as u32, image::Rgb(c));
        }
    };
    for (f, c) in [(truth, [40u8, 230, 60]), (seen, [240u8, 40, 220])] {
        let (tx, ty) = (f[0] as f64 * w, f[1] as f64 * h);
        for k in 0..48 {
            let a = k as f64 / 48.0 * std::f64::consts::TAU;
            for r in [5.0, 6.0] {
                put(&mut img, tx + r * a.cos(), ty + r * a.sin(), c);
            }
        }
        for k in 0..14 {
            put(&mut img, tx + f[2] as f64 * (6.0 + k as f64), ty + f[3] as f64 * (6.0 + k as f64), c);
        }
        if f[6] < 0.5 {
            let (bx, by) = (tx + f[7] as f64 * w / 4.0, ty + f[8] as f64 * h / 4.0);
            for k in -4..=4 {
                for (dx, dy) in [(k as f64, -4.0), (k as f64, 4.0), (-4.0, k as f64), (4.0, k as f64)] {
                    put(&mut img, bx + dx, by + dy, c);
                }
            }
        }
        let (gx, gy) = (tx + f[13] as f64 * w / 2.0, ty + f[14] as f64 * h / 2.0);
        for k in -5..=5 {
            put(&mut img, gx + k as f64, gy + k as f64, c);
            put(&mut img, gx + k as f64, gy - k as f64, c);
        }
    }
    for (row, f, c) in [(h - 8.0, truth, [40u8, 230, 60]), (h - 4.0, seen, [240u8, 40, 220])] {
        let len = ((f[5] as f64).clamp(0.0, 1.0) * w).round();
        for x in 0..len as i64 {
            for dy in 0..3 {
                put(&mut img, x as f64, row + dy as f64, c);
            }
        }
    }
    img
}

/// A sheet of `per_episode` frames (evenly through each episode) of the
/// given episodes: what the perception sees beside the truth (`drawn`),
/// four across.
pub fn sheet(episodes: &[&EpisodeInfo], p: &Perception, per_episode: usize) -> Result<image::RgbImage> {
    let g = p.config.grid;
    let (tokens, dim) = (1 + g * g, MIN_DIM);
    let mut tiles = Vec::new();
    for info in episodes {
        let mut truth = TruthReplay::new(&info.meta.config_json, info.meta.seed, info.meta.scenario).map_err(|e| LearnError::file(&info.path, e))?;
        let mut r = EpisodeReader::open(&info.path)?;
        // Two passes: the goal (the last frame) first, then the frames.
        let mut goal = None;
        let mut frames = 0usize;
        while let Some(item) = r.next_item() {
            if let Item::Frame(f) = item? {
                frames += 1;
                goal = Some(f);
            }
        }
        let Some(goal) = goal else { continue };
        let goal = goal.decode(r.path(), r.meta())?;
        let picks: Vec<usize> = (0..per_episode).map(|i| (i * 2 + 1) * frames / (per_episode * 2)).collect();
        let mut r = EpisodeReader::open(&info.path)?;
        let (mut read, mut awaiting) = (0usize, None::<Frame>);
        while let Some(item) = r.next_item() {
            match item? {
                Item::Frame(f) => {
                    read += 1;
                    if picks.contains(&(read - 1)) {
                        awaiting = Some(f.decode(r.path(), r.meta())?);
                    }
                }
                Item::Tick(t) => {
                    truth.follow(t.positions);
                    if let Some(frame) = awaiting.take() {
                        let want = truth.tokens(tokens, dim).map_err(|e| LearnError::file(&info.path, e))?;
                        let got = p.tokens(&frame, &goal, tokens, dim)?;
                        tiles.push(drawn(&frame, &want[..FEATURES], &got[..FEATURES]));
                    }
                }
                _ => {}
            }
        }
    }
    let Some(first) = tiles.first() else { return Err(LearnError::Input("no frame to draw".into())) };
    let (tw, th) = (first.width(), first.height());
    let across = tiles.len().min(4) as u32;
    let rows = tiles.len().div_ceil(4) as u32;
    let mut out = image::RgbImage::from_pixel(across * (tw + 4), rows * (th + 4), image::Rgb([255, 255, 255]));
    for (i, t) in tiles.iter().enumerate() {
        let (x, y) = ((i as u32 % 4) * (tw + 4), (i as u32 / 4) * (th + 4));
        image::imageops::overlay(&mut out, t, i64::from(x), i64::from(y));
    }
    Ok(out)
}
