//! A family of phantoms around the default one (issue "anatomies it has
//! never seen"): anatomy 0 is the default phantom bit for bit; anatomy N is
//! drawn from a seeded generator and keeps the nine targets at the same
//! anatomical sites, so goal selection stays P1..P9.
//!
//! What varies, and the ranges (the sources are named where there is one;
//! the rest are chosen to stay drivable by a 2.5 mm catheter bending 90°):
//! - the arch: type I, II or III, drawn 1/2, 3/10, 1/5 for coverage (not
//!   prevalence). In this top view a higher type is a supra-aortic take-off
//!   that turns back more sharply (+0°, +12°, +24° on each branch's
//!   deviation), which is what makes type III arches hard to catheterise;
//! - the bovine variant, drawn 3/10: the left common carotid shares a trunk
//!   with the brachiocephalic (a prevalence of 31 % in 817 CT scans, 15 %
//!   common origin and 16 % carotid from the innominate: Annals of Vascular
//!   Surgery 30 (2016) 132-137, doi 10.1016/j.avsg.2015.05.008; 15-35 % is
//!   the range usually quoted, Layton et al., AJNR 2006);
//! - each vessel's length (branches x0.85 to x1.15, the aorta and iliac
//!   trunks x0.9 to x1.05) and radius (x0.85 to x1.15, never
//!   under 1.25 catheter diameters), and its tortuosity (its middle control
//!   points moved up to 4 mm sideways);
//! - each branch's take-off angle (±10° in the image plane) and its
//!   elevation out of the plane (±10°);
//! - where each target sits along its vessel (5 to 11 mm before its end);
//! - the phantom's placement under the camera: rotation ±6°, zoom x0.9 to
//!   x1.0 (the default fills the plate), shifted up to 8 mm sideways with the
//!   entry kept at the plate's lower edge, where the sheath comes in.
//!
//! A drawn anatomy is kept only if it passes the geometry checks (`check`)
//! and the scripted expert reaches every target in it; otherwise the next
//! draw for the same number is tried (deterministic).

use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::geom::Vec2;
use super::phantom::{ENTRY, Phantom, Spec, TREE};
use super::{ExpertEpisode, SimConfig, sub_seed};
use crate::rig::Target;

/// Targets at least this far apart (mm): three reach radii, so reaching one
/// never counts as another (the default phantom's closest pair is 20.5 mm).
const MIN_TARGET_GAP_MM: f64 = 12.0;

/// No vessel narrower than 1.25 catheter diameters (radius, mm).
const MIN_RADIUS_MM: f64 = 2.5 * 1.25;

/// Draws tried for one anatomy before the generator gives up on it.
pub const MAX_DRAWS: u32 = 32;

/// The arch's shape (by how sharply the supra-aortic branches turn back).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum ArchType {
    I,
    II,
    III,
}

/// What was drawn for an anatomy, for its description and the contact sheet.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct AnatomyDraw {
    pub anatomy: u64,
    /// Which draw for this number passed (0 for the first).
    pub draw: u32,
    pub arch: ArchType,
    pub bovine: bool,
    pub rotation_deg: f64,
    pub zoom: f64,
    pub shift_mm: (f64, f64),
}

impl std::fmt::Display for AnatomyDraw {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "anatomy {}: arch type {:?}{}, rotated {:+.1}°, zoom ×{:.2}, shifted {:+.1},{:+.1} mm", self.anatomy, self.arch, if self.bovine { ", bovine" } else { "" }, self.rotation_deg, self.zoom, self.shift_mm.0, self.shift_mm.1)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AnatomyError {
    #[error("anatomy {anatomy}: no drivable draw in {MAX_DRAWS} tries (the last: {why}); choose another anatomy number")]
    NotDrivable { anatomy: u64, why: String },
}

/// The supra-aortic branches: their take-off turns back more with the arch type.
const ARCH_BRANCHES: [&str; 3] = ["brachiocephalic", "left common carotid", "left subclavian"];

/// Anatomy `n`: 0 is the default phantom; others are drawn and checked.
pub fn anatomy(n: u64) -> Result<(Phantom, AnatomyDraw), AnatomyError> {
    if n == 0 {
        let d = AnatomyDraw { anatomy: 0, draw: 0, arch: ArchType::I, bovine: false, rotation_deg: 0.0, zoom: 1.0, shift_mm: (0.0, 0.0) };
        return Ok((Phantom::default(), d));
    }
    let mut why = String::new();
    for draw in 0..MAX_DRAWS {
        let (p, d) = draw_one(n, draw);
        match check(&p).and_then(|()| drivable(&p)) {
            Ok(()) => return Ok((p, d)),
            Err(e) => why = e,
        }
    }
    Err(AnatomyError::NotDrivable { anatomy: n, why })
}

/// One draw: the default tree's vessels, each rebuilt from its shape
/// relative to its start, varied, then the whole placed under the camera.
pub fn draw_one(n: u64, draw: u32) -> (Phantom, AnatomyDraw) {
    let mut rng = ChaCha8Rng::seed_from_u64(sub_seed(sub_seed(n, "anatomy"), &draw.to_string()));
    let arch = match rng.random_range(0..10) {
        0..=4 => ArchType::I,
        5..=7 => ArchType::II,
        _ => ArchType::III,
    };
    let bovine = rng.random_range(0..10) < 3;
    let arch_turn = match arch {
        ArchType::I => 0.0,
        ArchType::II => 12.0,
        ArchType::III => 24.0,
    };
    // The default tree's ends, to take each vessel's shape relative to its start.
    let base = Phantom::default();
    let mut specs: Vec<Spec> = Vec::with_capacity(TREE.len() + 1);
    let mut ends: Vec<(&'static str, Vec2)> = Vec::new();
    let entry = Vec2::new(ENTRY.0, ENTRY.1);
    for s in TREE {
        let start_default = match s.parent {
            Some(p) => base.vessels[base.vessel_index(p).unwrap_or(0)].centreline.points.last().copied().unwrap_or(entry),
            None => entry,
        };
        let mut parent = s.parent;
        if bovine && s.name == "left common carotid" {
            // The carotid leaves the brachiocephalic's first part: a common trunk.
            parent = Some("bovine trunk");
        }
        let start = match parent {
            Some(p) => ends.iter().find(|(name, _)| *name == p).map(|(_, e)| *e).unwrap_or(entry),
            None => entry,
        };
        // Lengths: branches x0.85 to x1.15; the trunk vessels x0.9 to x1.05
        // (the default tree already spans the plate from the groin to the arch).
        let scale = if s.radius < 5.0 { rng.random_range(0.85..1.15) } else { rng.random_range(0.9..1.05) };
        // Take-off angles: branches ±10°, the trunk vessels ±5°.
        let mut turn = if s.radius < 5.0 { rng.random_range(-10.0f64..10.0) } else { rng.random_range(-5.0f64..5.0) };
        if ARCH_BRANCHES.contains(&s.name) && s.parent == Some("thoracic aorta") {
            // Away from straight ahead: right branches turn more right, left ones more left.
            let side = (s.ctrl[2].0 - start_default.x).signum();
            turn -= side * arch_turn;
        }
        if s.parent.is_none() {
            turn = 0.0; // the femoral entry stays where the sheath is
        }
        let (sn, cs) = turn.to_radians().sin_cos();
        let mut ctrl = [(0.0, 0.0); 3];
        for (i, c) in s.ctrl.iter().enumerate() {
            let rel = Vec2::new(c.0 - start_default.x, c.1 - start_default.y);
            let mut r = Vec2::new(rel.x * cs - rel.y * sn, rel.x * sn + rel.y * cs) * scale;
            if i < 2 {
                // Tortuosity: the middle control points sideways.
                let side = Vec2::new(-r.y, r.x) * (1.0 / r.len().max(1e-6));
                r = r + side * rng.random_range(-4.0..4.0);
            }
            ctrl[i] = (start.x + r.x, start.y + r.y);
        }
        let radius = (s.radius * rng.random_range(0.85..1.15)).max(MIN_RADIUS_MM);
        // Branches leave the plane a little more or less; the aorta and the
        // iliac trunks stay in it.
        let elevation = if s.radius < 5.0 { s.elevation_deg + rng.random_range(-10.0..10.0) } else { s.elevation_deg };
        let before_end = rng.random_range(5.0..11.0);
        if bovine && s.name == "brachiocephalic" {
            // A common trunk to the brachiocephalic's first control point,
            // then the brachiocephalic (and the carotid) from its end.
            let lerp = |f: f64| (start.x + (ctrl[0].0 - start.x) * f, start.y + (ctrl[0].1 - start.y) * f);
            let trunk_end = lerp(1.0);
            specs.push(Spec { name: "bovine trunk", parent: Some("thoracic aorta"), ctrl: [lerp(1.0 / 3.0), lerp(2.0 / 3.0), trunk_end], radius: radius.max(5.0), elevation_deg: 0.0, target: None, target_before_end_mm: 0.0 });
            ends.push(("bovine trunk", Vec2::new(trunk_end.0, trunk_end.1)));
            let rest = [ctrl[1], ((ctrl[1].0 + ctrl[2].0) / 2.0, (ctrl[1].1 + ctrl[2].1) / 2.0), ctrl[2]];
            specs.push(Spec { name: s.name, parent: Some("bovine trunk"), ctrl: rest, radius, elevation_deg: elevation, target: s.target, target_before_end_mm: before_end });
            ends.push((s.name, Vec2::new(rest[2].0, rest[2].1)));
            continue;
        }
        specs.push(Spec { name: s.name, parent, ctrl, radius, elevation_deg: elevation, target: s.target, target_before_end_mm: before_end });
        ends.push((s.name, Vec2::new(ctrl[2].0, ctrl[2].1)));
    }
    // Placement under the camera: about the plate's centre.
    let rotation_deg = rng.random_range(-6.0..6.0);
    let zoom = rng.random_range(0.9..1.0);
    let (sn, cs) = f64::to_radians(rotation_deg).sin_cos();
    let centre = Vec2::new(150.0, 150.0);
    let turned = |p: (f64, f64)| {
        let d = Vec2::new(p.0 - centre.x, p.1 - centre.y);
        (centre.x + (d.x * cs - d.y * sn) * zoom, centre.y + (d.x * sn + d.y * cs) * zoom)
    };
    // The entry stays at the plate's lower edge, where the sheath comes in;
    // sideways the phantom moves up to 8 mm.
    let shift_mm = (rng.random_range(-8.0..8.0), ENTRY.1 - turned(ENTRY).1);
    let place = |p: (f64, f64)| {
        let q = turned(p);
        (q.0 + shift_mm.0, q.1 + shift_mm.1)
    };
    for s in &mut specs {
        for c in &mut s.ctrl {
            *c = place(*c);
        }
        s.radius = (s.radius * zoom).max(MIN_RADIUS_MM);
    }
    let entry = place(ENTRY);
    let p = Phantom::build_at(&specs, entry);
    (p, AnatomyDraw { anatomy: n, draw, arch, bovine, rotation_deg, zoom, shift_mm })
}

/// The geometry a drivable anatomy needs: nine targets on leaves, apart from
/// each other (`MIN_TARGET_GAP_MM`) and from the entry, within the rail's travel; every vessel
/// wide enough for the catheter; branches at a junction distinguishable;
/// everything inside the plate.
pub fn check(p: &Phantom) -> Result<(), String> {
    if p.targets.len() != 9 {
        return Err(format!("{} targets", p.targets.len()));
    }
    for (i, a) in p.targets.iter().enumerate() {
        if a.target.index() != i || !p.vessels[a.vessel].is_leaf() {
            return Err(format!("{} is not on a leaf", a.target));
        }
        for b in &p.targets[i + 1..] {
            if a.point.dist(b.point) <= MIN_TARGET_GAP_MM {
                return Err(format!("{} and {} within {MIN_TARGET_GAP_MM} mm", a.target, b.target));
            }
        }
        if a.point.dist(p.entry) <= 50.0 || a.depth_mm >= 500.0 {
            return Err(format!("{} too near the entry or beyond the rail's travel", a.target));
        }
    }
    for v in &p.vessels {
        if v.radius_mm * 2.0 < 2.5 * 2.5 {
            return Err(format!("{} is narrower than 2.5 catheter diameters", v.name));
        }
        if v.centreline.length < 8.0 {
            return Err(format!("{} is shorter than 8 mm", v.name));
        }
        for q in &v.centreline.points {
            if !(q.x > 5.0 && q.x < p.field_mm.x - 5.0 && q.y > 5.0 && q.y < p.field_mm.y - 5.0) {
                return Err(format!("{} leaves the plate", v.name));
            }
        }
    }
    for v in p.vessels.iter().filter(|v| v.children.len() >= 2) {
        for (i, &a) in v.children.iter().enumerate() {
            for &b in &v.children[i + 1..] {
                let (da, db) = (p.vessels[a].local_direction(), p.vessels[b].local_direction());
                let cos = (da[0] * db[0] + da[1] * db[1] + da[2] * db[2]).clamp(-1.0, 1.0);
                if cos.acos().to_degrees() <= 30.0 {
                    return Err(format!("{} and {} leave {} within 30°", p.vessels[a].name, p.vessels[b].name, v.name));
                }
            }
        }
    }
    Ok(())
}

/// The scripted expert reaches every target (one run each, without the camera).
pub fn drivable(p: &Phantom) -> Result<(), String> {
    let phantom = Arc::new(p.clone());
    for t in Target::all() {
        let mut ep = ExpertEpisode::new(SimConfig::default(), phantom.clone(), t, 1, false).map_err(|e| e.to_string())?;
        while ep.next_tick().is_some() {}
        if !ep.outcome().reached {
            return Err(format!("the expert did not reach {t} (it ended in the {})", ep.outcome().final_vessel));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn anatomy_zero_is_the_default_phantom() {
        let (p, d) = anatomy(0).unwrap();
        let q = Phantom::default();
        assert_eq!(d.arch, ArchType::I);
        assert_eq!(p.vessels.len(), q.vessels.len());
        for (a, b) in p.vessels.iter().zip(&q.vessels) {
            assert_eq!((a.name, a.radius_mm, a.centreline.points.len()), (b.name, b.radius_mm, b.centreline.points.len()));
            assert!(a.centreline.points.iter().zip(&b.centreline.points).all(|(x, y)| x.x == y.x && x.y == y.y));
        }
    }

    #[test]
    fn a_draw_is_seeded_and_differs_from_its_neighbours() {
        let (a, da) = draw_one(7, 0);
        let (b, db) = draw_one(7, 0);
        assert_eq!(da, db);
        assert!(a.targets.iter().zip(&b.targets).all(|(x, y)| x.point.x == y.point.x && x.point.y == y.point.y));
        let (c, _) = draw_one(8, 0);
        let moved = a.targets.iter().zip(&c.targets).map(|(x, y)| x.point.dist(y.point)).fold(0.0, f64::max);
        assert!(moved > 2.0, "anatomies 7 and 8 look alike: {moved} mm");
        let d = Phantom::default();
        let moved = a.targets.iter().zip(&d.targets).map(|(x, y)| x.point.dist(y.point)).fold(0.0, f64::max);
        assert!(moved > 2.0, "anatomy 7 is the default: {moved} mm");
    }

    #[test]
    fn bovine_arches_share_a_trunk() {
        let n = (1..200).find(|&n| draw_one(n, 0).1.bovine).unwrap();
        let (p, _) = draw_one(n, 0);
        let trunk = p.vessel_index("bovine trunk").unwrap();
        let names: Vec<&str> = p.vessels[trunk].children.iter().map(|&c| p.vessels[c].name).collect();
        assert_eq!(names, ["brachiocephalic", "left common carotid"]);
        assert_eq!(p.vessels[trunk].parent, p.vessel_index("thoracic aorta"));
    }

    /// Every generated anatomy of the first 50 passes the geometry checks
    /// and the expert reaches every target in it.
    #[test]
    fn fifty_anatomies_are_drivable() {
        let mut arches = std::collections::HashSet::new();
        let mut bovine = 0;
        for n in 1..=50 {
            let (p, d) = anatomy(n).unwrap_or_else(|e| panic!("{e}"));
            check(&p).unwrap();
            drivable(&p).unwrap();
            arches.insert(format!("{:?}", d.arch));
            bovine += u32::from(d.bovine);
        }
        assert_eq!(arches.len(), 3, "all three arch types drawn: {arches:?}");
        assert!((5..=30).contains(&bovine), "{bovine} bovine arches in 50");
    }
}
