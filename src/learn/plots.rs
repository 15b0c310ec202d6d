//! PNG figures with plotters: true against predicted per axis with the error
//! histograms (the paper's Fig. 6), and trial trajectories over the phantom.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use super::eval::Predictions;
use super::{LearnError, Result};

/// A TrueType font from the system, registered once for plotters' text.
pub(crate) fn font_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| {
        let candidates = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/System/Library/Fonts/Supplemental/Arial.ttf",
            "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
        ];
        for c in candidates {
            if let Ok(bytes) = std::fs::read(c) {
                // plotters keeps the font for the whole run: leak it once.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

fn err(path: &Path, e: impl std::fmt::Display) -> LearnError {
    LearnError::file(path, format!("cannot draw the figure: {e}"))
}

const AXES: [&str; 3] = ["translation", "rotation", "knob"];

/// Fig. 6: per axis, the recorded and predicted states over the first
/// `max_points` predictions (top), and the histogram of errors (bottom).
pub fn fig6(p: &Predictions, title: &str, path: &Path, max_points: usize) -> Result<()> {
    let text = font_ready();
    let (w, h) = (1500u32, 800u32);
    {
        let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(path, e))?;
        let root = if text { root.titled(title, ("sans-serif", 22)).map_err(|e| err(path, e))? } else { root };
        let areas = root.split_evenly((2, 3));
        let n = p.pred.len().min(max_points);
        for a in 0..3 {
            // True against predicted over time.
            let lo = p.truth[..n].iter().chain(&p.pred[..n]).map(|v| v[a]).fold(f32::INFINITY, f32::min).min(-0.05);
            let hi = p.truth[..n].iter().chain(&p.pred[..n]).map(|v| v[a]).fold(f32::NEG_INFINITY, f32::max).max(0.05);
            let mut b = ChartBuilder::on(&areas[a]);
            b.margin(10).x_label_area_size(if text { 30 } else { 0 }).y_label_area_size(if text { 45 } else { 0 });
            if text {
                b.caption(format!("{}: true vs predicted", AXES[a]), ("sans-serif", 16));
            }
            let mut c = b.build_cartesian_2d(0..n.max(1), lo..hi).map_err(|e| err(path, e))?;
            if text {
                c.configure_mesh().x_desc("window").light_line_style(WHITE).draw().map_err(|e| err(path, e))?;
            }
            c.draw_series(LineSeries::new((0..n).map(|i| (i, p.truth[i][a])), BLUE.stroke_width(2))).map_err(|e| err(path, e))?.label("true").legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], BLUE));
            c.draw_series(LineSeries::new((0..n).map(|i| (i, p.pred[i][a])), RED.stroke_width(1))).map_err(|e| err(path, e))?.label("predicted").legend(|(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], RED));
            if text {
                c.configure_series_labels().border_style(BLACK).background_style(WHITE.mix(0.8)).draw().map_err(|e| err(path, e))?;
            }
            // Error histogram over every prediction.
            let errs: Vec<f32> = p.pred.iter().zip(&p.truth).map(|(x, y)| x[a] - y[a]).collect();
            let m = errs.iter().fold(0.0f32, |m, e| m.max(e.abs())).max(1e-3);
            let bins = 40usize;
            let mut counts = vec![0u32; bins];
            for e in &errs {
                let k = (((e + m) / (2.0 * m)) * bins as f32).floor().clamp(0.0, bins as f32 - 1.0) as usize;
                counts[k] += 1;
            }
            let top = counts.iter().copied().max().unwrap_or(1).max(1);
            let mut b = ChartBuilder::on(&areas[3 + a]);
            b.margin(10).x_label_area_size(if text { 30 } else { 0 }).y_label_area_size(if text { 45 } else { 0 });
            if text {
                b.caption(format!("{}: error histogram", AXES[a]), ("sans-serif", 16));
            }
            let mut c = b.build_cartesian_2d(-m..m, 0u32..top + top / 10 + 1).map_err(|e| err(path, e))?;
            if text {
                c.configure_mesh().x_desc("predicted - true").light_line_style(WHITE).draw().map_err(|e| err(path, e))?;
            }
            let bw = 2.0 * m / bins as f32;
            c.draw_series(counts.iter().enumerate().map(|(k, &v)| {
                let x0 = -m + k as f32 * bw;
                Rectangle::new([(x0, 0), (x0 + bw, v)], BLUE.mix(0.6).filled())
            }))
            .map_err(|e| err(path, e))?;
        }
        root.present().map_err(|e| err(path, e))?;
    }
    Ok(())
}

/// One trial's path in pixels, and whether it reached its target.
pub struct Track {
    pub points: Vec<(f64, f64)>,
    pub reached: bool,
}

/// Trajectories over a picture of the phantom (`rgb`, `w` x `h`): green
/// reached, red not; a title line above.
pub fn trajectories(background: &[u8], w: u32, h: u32, tracks: &[Track], title: &str, path: &Path) -> Result<()> {
    let text = font_ready();
    let mut buf = background.to_vec();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        for t in tracks {
            let colour = if t.reached { RGBColor(20, 160, 40) } else { RGBColor(220, 30, 30) };
            let pts: Vec<(i32, i32)> = t.points.iter().map(|&(x, y)| (x.round() as i32, y.round() as i32)).collect();
            root.draw(&PathElement::new(pts, colour.stroke_width(2))).map_err(|e| err(path, e))?;
        }
        if text {
            root.draw(&Text::new(title.to_string(), (8, 8), ("sans-serif", 18).into_font().color(&BLACK))).map_err(|e| err(path, e))?;
        }
        root.present().map_err(|e| err(path, e))?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).ok_or_else(|| err(path, "picture size"))?;
    crate::atomic::write_with(path, |tmp| img.save(tmp)).map_err(|e| err(path, e))
}

/// One point of a success curve: x, the success rate and its 95 % interval.
#[derive(Clone, Debug, PartialEq)]
pub struct CurvePoint {
    pub x: f64,
    pub rate: f64,
    pub lo: f64,
    pub hi: f64,
}

/// The Wilson score interval (95 %) of `k` successes in `n` runs: honest at
/// 0 and n, where the normal approximation gives a zero-width interval.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n, z) = (k as f64, n as f64, 1.96f64);
    let p = k / n;
    let d = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / d;
    let h = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / d;
    ((c - h).max(0.0), (c + h).min(1.0))
}

/// Success rate against x (log scale: the number of training anatomies),
/// one line per series, each point with its 95 % interval.
pub fn curve(series: &[(String, Vec<CurvePoint>)], title: &str, x_desc: &str, path: &Path) -> Result<()> {
    let text = font_ready();
    let (w, h) = (900u32, 560u32);
    let xs: Vec<f64> = series.iter().flat_map(|(_, p)| p.iter().map(|q| q.x)).collect();
    let (x0, x1) = (xs.iter().copied().fold(f64::INFINITY, f64::min).max(0.5), xs.iter().copied().fold(0.0f64, f64::max).max(1.0));
    {
        let root = BitMapBackend::new(path, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(path, e))?;
        let mut b = ChartBuilder::on(&root);
        b.margin(16).x_label_area_size(if text { 40 } else { 0 }).y_label_area_size(if text { 50 } else { 0 });
        if text {
            b.caption(title, ("sans-serif", 18));
        }
        let mut c = b.build_cartesian_2d((x0 / 1.3..x1 * 1.3).log_scale(), 0.0..108.0f64).map_err(|e| err(path, e))?;
        if text {
            c.configure_mesh().x_desc(x_desc).y_desc("runs reaching the target (%)").light_line_style(WHITE).x_labels(8).x_label_formatter(&|x| format!("{x:.0}")).y_label_formatter(&|y| format!("{y:.0}")).draw().map_err(|e| err(path, e))?;
        }
        let colours = [RGBColor(200, 40, 40), RGBColor(30, 90, 200), RGBColor(20, 140, 60), RGBColor(120, 60, 160)];
        for (i, (label, pts)) in series.iter().enumerate() {
            let colour = colours[i % colours.len()];
            let mut pts = pts.clone();
            pts.sort_by(|a, b| a.x.total_cmp(&b.x));
            c.draw_series(LineSeries::new(pts.iter().map(|p| (p.x, 100.0 * p.rate)), colour.stroke_width(2))).map_err(|e| err(path, e))?.label(label.clone()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 15, y)], colour.stroke_width(2)));
            c.draw_series(pts.iter().map(|p| Circle::new((p.x, 100.0 * p.rate), 4, colour.filled()))).map_err(|e| err(path, e))?;
            if text {
                // Each point's count and rate beside it: a log axis labels few counts.
                c.draw_series(pts.iter().map(|p| Text::new(format!("{:.0}: {:.0} %", p.x, 100.0 * p.rate), (p.x, 100.0 * p.hi + 2.0), ("sans-serif", 14).into_font().color(&colour)))).map_err(|e| err(path, e))?;
            }
            for p in &pts {
                c.draw_series(std::iter::once(PathElement::new(vec![(p.x, 100.0 * p.lo), (p.x, 100.0 * p.hi)], colour.stroke_width(1)))).map_err(|e| err(path, e))?;
            }
        }
        if text {
            c.configure_series_labels().position(SeriesLabelPosition::UpperRight).border_style(BLACK).background_style(WHITE.mix(0.8)).draw().map_err(|e| err(path, e))?;
        }
        root.present().map_err(|e| err(path, e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_are_written_as_png() {
        let dir = tempfile::tempdir().unwrap();
        let p = Predictions { pred: (0..100).map(|i| [i as f32 / 100.0, 0.1, -0.2]).collect(), truth: (0..100).map(|i| [i as f32 / 90.0, 0.0, -0.1]).collect(), episode: vec![0; 100], tick: (0..100).collect() };
        let f = dir.path().join("fig6.png");
        fig6(&p, "test", &f, 80).unwrap();
        let img = image::open(&f).unwrap();
        assert_eq!((img.width(), img.height()), (1500, 800));
        let bg = vec![255u8; 100 * 80 * 3];
        let t = dir.path().join("traj.png");
        trajectories(&bg, 100, 80, &[Track { points: vec![(1.0, 1.0), (50.0, 40.0)], reached: true }], "t", &t).unwrap();
        let img = image::open(&t).unwrap().into_rgb8();
        assert_eq!(img.get_pixel(25, 20).0, [20, 160, 40], "the path is drawn");
        let c = dir.path().join("curve.png");
        let pts = vec![CurvePoint { x: 1.0, rate: 0.05, lo: 0.01, hi: 0.2 }, CurvePoint { x: 30.0, rate: 0.9, lo: 0.8, hi: 0.95 }];
        curve(&[("held out".into(), pts)], "t", "anatomies", &c).unwrap();
        assert_eq!(image::open(&c).unwrap().width(), 900);
    }

    #[test]
    fn the_wilson_interval_holds_the_rate_and_is_not_empty_at_the_ends() {
        let (lo, hi) = wilson(0, 30);
        assert_eq!(lo, 0.0);
        assert!(hi > 0.1 && hi < 0.13, "{hi}");
        let (lo, hi) = wilson(27, 30);
        assert!(lo < 0.9 && hi > 0.9 && lo > 0.7 && hi < 0.98, "{lo} {hi}");
    }
}
