//! The phantom: a top view of a vascular tree from the right femoral entry up
//! through the iliacs, the abdominal aorta and its side branches to the arch,
//! with nine targets P1..P9 (as the paper's Fig. 4) and the entry.
//!
//! Each vessel starts where its parent ends, so every branch point is a
//! bifurcation (or trifurcation) at a vessel's end. Arc length from the entry
//! to any point is unique in a tree, which is what insertion depth measures.

use super::geom::{Centreline, Vec2, signed_angle};
use crate::rig::Target;

/// One vessel segment of the tree.
#[derive(Clone, Debug)]
pub struct Vessel {
    pub name: &'static str,
    pub parent: Option<usize>,
    pub children: Vec<usize>,
    pub centreline: Centreline,
    /// Lumen radius, mm.
    pub radius_mm: f64,
    /// Arc length from the entry to this vessel's start, mm.
    pub start_mm: f64,
    /// Out-of-plane angle of the vessel's first direction (toward the camera
    /// is positive), radians: a branch that leaves the aorta anteriorly
    /// needs the catheter rolled to enter it.
    pub elevation: f64,
    /// In-plane angle between the parent's end tangent and this vessel's
    /// start tangent, radians (counter-clockwise positive).
    pub deviation: f64,
    pub target: Option<Target>,
}

impl Vessel {
    pub fn end_mm(&self) -> f64 {
        self.start_mm + self.centreline.length
    }
    pub fn is_leaf(&self) -> bool {
        self.children.is_empty()
    }
    /// Direction of this vessel's start in the parent's end frame:
    /// (along, left in the image plane, toward the camera).
    pub fn local_direction(&self) -> [f64; 3] {
        let (a, e) = (self.deviation, self.elevation);
        [a.cos() * e.cos(), a.sin() * e.cos(), e.sin()]
    }
}

/// Where a target sits: a vessel and an arc length within it.
#[derive(Clone, Copy, Debug)]
pub struct TargetSite {
    pub target: Target,
    pub vessel: usize,
    /// Arc length from the entry, mm.
    pub depth_mm: f64,
    pub point: Vec2,
}

#[derive(Clone, Debug)]
pub struct Phantom {
    pub vessels: Vec<Vessel>,
    pub targets: Vec<TargetSite>,
    pub entry: Vec2,
    /// The sheath outside the phantom, drawn from the table's edge to the entry.
    pub sheath_start: Vec2,
    /// Size of the phantom plate in view, mm (origin bottom left).
    pub field_mm: Vec2,
}

/// How far before a leaf's end its target dot sits, mm.
const TARGET_BEFORE_END_MM: f64 = 7.0;

pub(super) struct Spec {
    pub name: &'static str,
    pub parent: Option<&'static str>,
    /// Bezier control points 1..3 (point 0 is the parent's end, or the entry).
    pub ctrl: [(f64, f64); 3],
    pub radius: f64,
    pub elevation_deg: f64,
    pub target: Option<u8>,
    /// How far before the vessel's end its target dot sits, mm.
    pub target_before_end_mm: f64,
}

const fn v(name: &'static str, parent: Option<&'static str>, ctrl: [(f64, f64); 3], radius: f64, elevation_deg: f64, target: Option<u8>) -> Spec {
    Spec { name, parent, ctrl, radius, elevation_deg, target, target_before_end_mm: TARGET_BEFORE_END_MM }
}

pub(super) const ENTRY: (f64, f64) = (205.0, 14.0);

/// The default phantom. Widths are several times the 2.5 mm catheter.
pub(super) const TREE: &[Spec] = &[
    v("right femoral", None, [(205.0, 40.0), (200.0, 60.0), (196.0, 78.0)], 5.0, 0.0, None),
    v("right internal iliac", Some("right femoral"), [(204.0, 92.0), (232.0, 104.0), (246.0, 128.0)], 3.5, -15.0, Some(3)),
    v("right common iliac", Some("right femoral"), [(192.0, 95.0), (170.0, 108.0), (160.0, 124.0)], 6.0, 0.0, None),
    v("left common iliac", Some("right common iliac"), [(142.0, 132.0), (120.0, 124.0), (108.0, 104.0)], 6.0, 0.0, None),
    v("left external iliac", Some("left common iliac"), [(98.0, 88.0), (90.0, 62.0), (92.0, 30.0)], 5.0, 0.0, Some(1)),
    v("left internal iliac", Some("left common iliac"), [(110.0, 86.0), (122.0, 72.0), (130.0, 52.0)], 3.5, -15.0, Some(2)),
    v("infrarenal aorta", Some("right common iliac"), [(157.0, 142.0), (150.0, 150.0), (150.0, 165.0)], 9.0, 0.0, None),
    v("right renal", Some("infrarenal aorta"), [(162.0, 172.0), (180.0, 180.0), (202.0, 178.0)], 3.5, -10.0, Some(4)),
    v("pararenal aorta", Some("infrarenal aorta"), [(150.0, 170.0), (150.0, 175.0), (150.0, 180.0)], 9.0, 0.0, None),
    v("left renal", Some("pararenal aorta"), [(138.0, 187.0), (120.0, 194.0), (98.0, 192.0)], 3.5, -10.0, Some(5)),
    v("suprarenal aorta", Some("pararenal aorta"), [(150.0, 190.0), (150.0, 198.0), (150.0, 205.0)], 9.0, 0.0, None),
    v("superior mesenteric", Some("suprarenal aorta"), [(155.0, 215.0), (162.0, 226.0), (172.0, 234.0)], 3.5, 55.0, None),
    v("coeliac aorta", Some("suprarenal aorta"), [(150.0, 211.0), (150.0, 218.0), (150.0, 224.0)], 9.0, 0.0, None),
    v("coeliac trunk", Some("coeliac aorta"), [(142.0, 232.0), (136.0, 238.0), (130.0, 242.0)], 4.0, 40.0, None),
    v("splenic", Some("coeliac trunk"), [(118.0, 246.0), (100.0, 250.0), (78.0, 245.0)], 3.5, 0.0, Some(6)),
    v("common hepatic", Some("coeliac trunk"), [(122.0, 254.0), (112.0, 264.0), (98.0, 272.0)], 3.5, 0.0, Some(7)),
    v("thoracic aorta", Some("coeliac aorta"), [(150.0, 236.0), (150.0, 250.0), (150.0, 262.0)], 9.0, 0.0, None),
    v("brachiocephalic", Some("thoracic aorta"), [(160.0, 270.0), (172.0, 280.0), (182.0, 293.0)], 4.5, 0.0, Some(8)),
    v("left common carotid", Some("thoracic aorta"), [(150.0, 272.0), (150.0, 282.0), (150.0, 294.0)], 3.5, 0.0, None),
    v("left subclavian", Some("thoracic aorta"), [(140.0, 270.0), (126.0, 279.0), (112.0, 287.0)], 4.0, 0.0, Some(9)),
];

impl Default for Phantom {
    fn default() -> Self {
        Self::build(TREE)
    }
}

/// One bifurcation on a target's route (`Phantom::bifurcations_to`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bifurcation {
    /// The vessel the route leaves (an index into `vessels`).
    pub from: usize,
    /// The branch it goes into.
    pub into: usize,
    /// Insertion depth where the way divides.
    pub depth_mm: f64,
}

impl Phantom {
    fn build(specs: &[Spec]) -> Self {
        Self::build_at(specs, ENTRY)
    }

    /// The tree of `specs` (parents first) from the entry at `entry`.
    pub(super) fn build_at(specs: &[Spec], entry: (f64, f64)) -> Self {
        let entry = Vec2::new(entry.0, entry.1);
        let mut vessels: Vec<Vessel> = Vec::with_capacity(specs.len());
        for spec in specs {
            // The table is ordered parents first; a wrong order is a programming error in TREE.
            let parent = spec.parent.map(|p| vessels.iter().position(|v| v.name == p).expect("phantom TREE lists parents before children"));
            let (p0, start_mm, parent_tangent) = match parent {
                Some(pi) => {
                    let pv = &vessels[pi];
                    (pv.centreline.at(pv.centreline.length), pv.end_mm(), pv.centreline.end_tangent())
                }
                None => (entry, 0.0, Vec2::new(0.0, 1.0)),
            };
            let pts = [p0, spec.ctrl[0].into(), spec.ctrl[1].into(), spec.ctrl[2].into()];
            let centreline = Centreline::from_bezier(pts, 0.5);
            let deviation = signed_angle(parent_tangent, centreline.start_tangent());
            let idx = vessels.len();
            if let Some(pi) = parent {
                vessels[pi].children.push(idx);
            }
            vessels.push(Vessel { name: spec.name, parent, children: Vec::new(), centreline, radius_mm: spec.radius, start_mm, elevation: spec.elevation_deg.to_radians(), deviation, target: spec.target.and_then(|n| Target::new(n).ok()) });
        }
        let before_end: Vec<f64> = specs.iter().map(|s| s.target_before_end_mm).collect();
        let mut targets: Vec<TargetSite> = vessels
            .iter()
            .enumerate()
            .filter_map(|(i, v)| {
                v.target.map(|t| {
                    let s = (v.centreline.length - before_end[i]).max(0.0);
                    TargetSite { target: t, vessel: i, depth_mm: v.start_mm + s, point: v.centreline.at(s) }
                })
            })
            .collect();
        targets.sort_by_key(|t| t.target);
        Self { vessels, targets, entry, sheath_start: Vec2::new(entry.x, -5.0), field_mm: Vec2::new(300.0, 300.0) }
    }

    pub fn target(&self, t: Target) -> &TargetSite {
        // Every phantom has all nine (the anatomy generator checks it); `targets` is sorted P1..P9.
        &self.targets[t.index()]
    }

    /// The vessels from the entry to `vessel`, entry first.
    pub fn path_to(&self, vessel: usize) -> Vec<usize> {
        let mut path = vec![vessel];
        let mut v = vessel;
        while let Some(p) = self.vessels[v].parent {
            path.push(p);
            v = p;
        }
        path.reverse();
        path
    }

    /// The bifurcations on the route to target `t`, entry first: the vessel
    /// the route leaves, the branch it takes, and the insertion depth where
    /// the way divides (the end of the vessel it leaves).
    pub fn bifurcations_to(&self, t: Target) -> Vec<Bifurcation> {
        self.path_to(self.target(t).vessel).windows(2).map(|w| Bifurcation { from: w[0], into: w[1], depth_mm: self.vessels[w[0]].end_mm() }).collect()
    }

    /// Centreline point at insertion depth `depth_mm` along a path of vessels.
    pub fn point_on_path(&self, path: &[usize], depth_mm: f64) -> Vec2 {
        let v = self.vessel_on_path(path, depth_mm);
        let vessel = &self.vessels[v];
        vessel.centreline.at(depth_mm - vessel.start_mm)
    }

    pub fn tangent_on_path(&self, path: &[usize], depth_mm: f64) -> Vec2 {
        let v = self.vessel_on_path(path, depth_mm);
        let vessel = &self.vessels[v];
        vessel.centreline.tangent(depth_mm - vessel.start_mm)
    }

    /// Which vessel of `path` holds depth `depth_mm`.
    pub fn vessel_on_path(&self, path: &[usize], depth_mm: f64) -> usize {
        path.iter().copied().find(|&v| depth_mm <= self.vessels[v].end_mm()).unwrap_or(path[path.len() - 1])
    }

    /// The nearest centreline point of any vessel: (distance mm, vessel).
    pub fn nearest_vessel(&self, p: Vec2) -> (f64, usize) {
        let mut best = (f64::INFINITY, 0);
        for (i, v) in self.vessels.iter().enumerate() {
            let (d, _) = v.centreline.nearest(p);
            if d < best.0 {
                best = (d, i);
            }
        }
        best
    }

    pub fn vessel_index(&self, name: &str) -> Option<usize> {
        self.vessels.iter().position(|v| v.name == name)
    }
}

impl From<(f64, f64)> for Vec2 {
    fn from((x, y): (f64, f64)) -> Self {
        Vec2::new(x, y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nine_targets_at_distinct_places() {
        let p = Phantom::default();
        assert_eq!(p.targets.len(), 9);
        for (i, a) in p.targets.iter().enumerate() {
            assert_eq!(a.target.index(), i);
            assert!(p.vessels[a.vessel].is_leaf(), "{} is on a leaf", a.target);
            for b in &p.targets[i + 1..] {
                assert!(a.point.dist(b.point) > 20.0, "{} and {} too close", a.target, b.target);
            }
            assert!(a.point.dist(p.entry) > 50.0);
            assert!(a.depth_mm < 500.0, "{} reachable within the rail's travel", a.target);
        }
    }

    #[test]
    fn enough_bifurcations_and_wide_vessels() {
        let p = Phantom::default();
        let junctions = p.vessels.iter().filter(|v| v.children.len() >= 2).count();
        assert!(junctions >= 4, "{junctions} bifurcations");
        for v in &p.vessels {
            assert!(v.radius_mm * 2.0 >= 2.5 * 2.5, "{} is wide enough", v.name);
        }
        // At every junction the children point in distinguishable directions.
        for v in p.vessels.iter().filter(|v| v.children.len() >= 2) {
            for (i, &a) in v.children.iter().enumerate() {
                for &b in &v.children[i + 1..] {
                    let (da, db) = (p.vessels[a].local_direction(), p.vessels[b].local_direction());
                    let cos = da[0] * db[0] + da[1] * db[1] + da[2] * db[2];
                    assert!(cos.acos().to_degrees() > 30.0, "{} and {} too alike", p.vessels[a].name, p.vessels[b].name);
                }
            }
        }
    }

    #[test]
    fn the_plate_holds_the_tree() {
        let p = Phantom::default();
        for v in &p.vessels {
            for q in &v.centreline.points {
                assert!(q.x > 5.0 && q.x < p.field_mm.x - 5.0 && q.y > 5.0 && q.y < p.field_mm.y - 5.0, "{}", v.name);
            }
        }
    }
}
