//! Pictures of the simulated rig for people: the nine-target contact sheet
//! (like the paper's Fig. 4) and the frames of one run.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::{Rgb, RgbImage};

use super::{ExpertEpisode, Outcome, Phantom, SimConfig, SimError};
use crate::rig::{Frame, Target};

#[derive(Debug, thiserror::Error)]
pub enum SheetError {
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error("cannot write {path}: {source}")]
    Write { path: PathBuf, source: image::ImageError },
    #[error("cannot create folder {path}: {source}")]
    Folder { path: PathBuf, source: std::io::Error },
}

/// The last frame of an expert run to each target, in a 3 x 3 grid (P1 top
/// left, row by row), each with a yellow ring around its target dot.
pub fn contact_sheet(cfg: &SimConfig, phantom: &Arc<Phantom>, seed: u64) -> Result<(RgbImage, Vec<Outcome>), SimError> {
    let (w, h) = (cfg.camera.width, cfg.camera.height);
    let gap = 4;
    let mut sheet = RgbImage::from_pixel(3 * w + 4 * gap, 3 * h + 4 * gap, Rgb([24, 24, 28]));
    let mut outcomes = Vec::new();
    for t in Target::all() {
        let mut ep = ExpertEpisode::new(*cfg, phantom.clone(), t, seed, false)?;
        while ep.next_tick().is_some() {}
        let mut frame = Frame::default();
        ep.rig.render(&mut frame);
        let mut img = frame.to_image();
        let (cx, cy) = ep.rig.renderer().pose.project(phantom.target(t).point);
        let r = ep.rig.renderer().pose.scale() * cfg.reach_radius_mm * 1.6;
        ring(&mut img, cx, cy, r, Rgb([255, 214, 0]));
        let (col, row) = (t.index() as u32 % 3, t.index() as u32 / 3);
        image::imageops::replace(&mut sheet, &img, (gap + col * (w + gap)) as i64, (gap + row * (h + gap)) as i64);
        outcomes.push(ep.outcome());
    }
    Ok((sheet, outcomes))
}

fn ring(img: &mut RgbImage, cx: f64, cy: f64, r: f64, c: Rgb<u8>) {
    let (w, h) = img.dimensions();
    let steps = (r * 8.0).max(32.0) as usize;
    for i in 0..steps {
        let a = i as f64 / steps as f64 * std::f64::consts::TAU;
        for dr in [0.0, 0.7] {
            let (x, y) = (cx + (r + dr) * a.cos(), cy + (r + dr) * a.sin());
            if x >= 0.0 && y >= 0.0 && (x as u32) < w && (y as u32) < h {
                img.put_pixel(x as u32, y as u32, c);
            }
        }
    }
}

/// A contact sheet of anatomies `from` .. `from + count - 1`, four across:
/// each the camera's view with the nine targets ringed, and what was drawn.
pub fn anatomy_sheet(cfg: &SimConfig, from: u64, count: u64) -> Result<(RgbImage, Vec<super::anatomy::AnatomyDraw>), SimError> {
    let (w, h) = (cfg.camera.width, cfg.camera.height);
    let gap = 4;
    let cols = count.clamp(1, 4) as u32;
    let rows = count.div_ceil(4).max(1) as u32;
    let mut sheet = RgbImage::from_pixel(cols * w + (cols + 1) * gap, rows * h + (rows + 1) * gap, Rgb([24, 24, 28]));
    let mut draws = Vec::new();
    for (i, n) in (from..from + count).enumerate() {
        let (phantom, d) = super::anatomy::anatomy(n)?;
        let phantom = Arc::new(phantom);
        let mut rig = super::SimRig::new(*cfg, phantom.clone(), 1)?;
        let mut frame = Frame::default();
        rig.render(&mut frame);
        let mut img = frame.to_image();
        for t in Target::all() {
            let (cx, cy) = rig.renderer().pose.project(phantom.target(t).point);
            ring(&mut img, cx, cy, rig.renderer().pose.scale() * cfg.reach_radius_mm * 1.6, Rgb([255, 214, 0]));
        }
        let (col, row) = (i as u32 % 4, i as u32 / 4);
        image::imageops::replace(&mut sheet, &img, (gap + col * (w + gap)) as i64, (gap + row * (h + gap)) as i64);
        draws.push(d);
    }
    Ok((sheet, draws))
}

/// The bifurcations of every target's route in anatomies `from` ..
/// `from + count - 1`, as CSV: the depth of insertion where each lies (the
/// parent vessel's end) and the knob and rotation the expert aims the tip
/// with into the branch (`expert::aim`). What a probe of the frames or an
/// analysis of runs needs to know where the way divides and which way the
/// goal asks for.
pub fn junction_table(cfg: &SimConfig, from: u64, count: u64) -> Result<String, SimError> {
    let mut csv = String::from("anatomy,target,bifurcation,from,into,depth_mm,knob_deg,rotation_deg\n");
    for n in from..from + count {
        let (phantom, _) = super::anatomy::anatomy(n)?;
        for t in Target::all() {
            for (j, b) in phantom.bifurcations_to(t).iter().enumerate() {
                let (parent, child) = (&phantom.vessels[b.from], &phantom.vessels[b.into]);
                let (knob, rotation) = super::expert::aim(cfg, child.deviation, child.elevation);
                csv += &format!("{n},{t},{},{},{},{:.1},{:.1},{:.1}\n", j + 1, parent.name, child.name, b.depth_mm, knob, rotation);
            }
        }
    }
    Ok(csv)
}

pub fn save_png(img: &RgbImage, path: &Path) -> Result<(), SheetError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| SheetError::Folder { path: dir.to_path_buf(), source })?;
    }
    crate::atomic::write_with(path, |tmp| img.save(tmp)).map_err(|e| SheetError::Write { path: path.to_path_buf(), source: image::ImageError::IoError(e) })
}

/// Writes every `every`th frame of one expert run to `dir` as
/// `frame-NNNNN.png`; returns the run's outcome and the number of files.
pub fn write_run_frames(cfg: &SimConfig, phantom: &Arc<Phantom>, target: Target, seed: u64, every: u64, dir: &Path) -> Result<(Outcome, usize), SheetError> {
    std::fs::create_dir_all(dir).map_err(|source| SheetError::Folder { path: dir.to_path_buf(), source })?;
    let mut ep = ExpertEpisode::new(*cfg, phantom.clone(), target, seed, true)?;
    let mut written = 0;
    while let Some(t) = ep.next_tick() {
        if t.index % every.max(1) == 0
            && let Some(f) = &t.frame
        {
            save_png(&f.to_image(), &dir.join(format!("frame-{:05}.png", t.index)))?;
            written += 1;
        }
    }
    Ok((ep.outcome(), written))
}
