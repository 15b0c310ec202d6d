//! The catheter's kinematics: translation integrates into insertion depth,
//! rotation rolls the whole catheter, the knob bends the distal tip. The body
//! follows the centreline of the vessels it is in; at a bifurcation the tip
//! enters the branch it points into; a tip pressed into a wall while
//! advancing is a wall contact, which slows the advance.

use super::SimConfig;
use super::geom::Vec2;
use super::phantom::Phantom;
use crate::rig::{Axis, AxisPositions, JoystickState};

/// What the catheter is doing after a step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CatheterState {
    pub positions: AxisPositions,
    /// The vessel the tip is in.
    pub vessel: usize,
    /// Tip position in the plane, mm.
    pub tip: Vec2,
    /// Tip direction in the plane (unit).
    pub tip_direction: Vec2,
    /// Distance of the tip from the centreline, mm.
    pub centreline_distance_mm: f64,
    /// The tip is pressed into a wall while advancing.
    pub in_contact: bool,
    /// Wall contacts so far (each start of a contact counts once).
    pub contacts: u32,
}

#[derive(Clone, Debug)]
pub struct Catheter {
    positions: AxisPositions,
    /// Vessels from the entry to the one holding the tip.
    path: Vec<usize>,
    in_contact: bool,
    contacts: u32,
}

impl Catheter {
    pub fn new() -> Self {
        Self { positions: AxisPositions::default(), path: vec![0], in_contact: false, contacts: 0 }
    }

    pub fn positions(&self) -> AxisPositions {
        self.positions
    }

    pub fn path(&self) -> &[usize] {
        &self.path
    }

    pub fn vessel(&self) -> usize {
        self.path[self.path.len() - 1]
    }

    /// Tip bend angle from the knob, radians (positive bends left when not rolled).
    pub fn bend(&self, cfg: &SimConfig) -> f64 {
        let k = cfg.limits.knob_deg;
        let frac = if self.positions.knob_deg >= 0.0 { self.positions.knob_deg / k.max.max(1e-9) } else { -self.positions.knob_deg / k.min.min(-1e-9) };
        frac * cfg.catheter.max_bend_deg.to_radians()
    }

    /// Tip direction in the local frame of the centreline at the tip:
    /// (along, left in the image plane, toward the camera).
    pub fn local_tip_direction(&self, cfg: &SimConfig) -> [f64; 3] {
        let b = self.bend(cfg);
        let roll = self.positions.rotation_deg.to_radians();
        [b.cos(), b.sin() * roll.cos(), b.sin() * roll.sin()]
    }

    /// Lateral offset of the bent tip from the centreline, before the wall
    /// stops it: (in the image plane, toward the camera), mm, at `u` mm into
    /// the bending section.
    fn free_offset(&self, cfg: &SimConfig, u: f64) -> (f64, f64) {
        let b = self.bend(cfg);
        let l = cfg.catheter.bend_length_mm;
        let m = if b.abs() < 1e-9 {
            0.0
        } else {
            let kappa = b / l;
            (1.0 - (kappa * u).cos()) / kappa
        };
        let roll = self.positions.rotation_deg.to_radians();
        (m * roll.cos(), m * roll.sin())
    }

    /// The wall limits the tip's lateral offset to this, mm.
    fn offset_limit(&self, cfg: &SimConfig, phantom: &Phantom, vessel: usize) -> f64 {
        (phantom.vessels[vessel].radius_mm - cfg.catheter.diameter_mm / 2.0).max(0.0)
    }

    /// In-plane offset at `u` mm into the bending section, clamped by the wall.
    fn offset(&self, cfg: &SimConfig, phantom: &Phantom, vessel: usize, u: f64) -> f64 {
        let (inplane, out) = self.free_offset(cfg, u);
        let m = inplane.hypot(out);
        let lim = self.offset_limit(cfg, phantom, vessel);
        if m > lim { inplane * lim / m } else { inplane }
    }

    /// Applies one joystick state for `dt` seconds.
    pub fn step(&mut self, cfg: &SimConfig, phantom: &Phantom, command: JoystickState, dt: f64) {
        let command = command.clamped();
        let speeds = cfg.speeds;
        for axis in [Axis::Rotation, Axis::Knob] {
            let range = cfg.limits.get(axis);
            let p = self.positions.get(axis) + command.get(axis) as f64 * speeds.get(axis) * dt;
            self.positions.set(axis, range.clamp(p));
        }

        let mut v = command.translation as f64 * speeds.translation_mm_s;
        let pressing = self.tip_pressed(cfg, phantom);
        if v > 0.0 && pressing {
            v *= cfg.catheter.contact_slowdown;
        }
        let travel = cfg.limits.translation_mm;
        let (depth, dead_end) = self.walk_to(cfg, phantom, travel.clamp(self.positions.translation_mm + v * dt));
        self.positions.translation_mm = depth;

        let contact = v > 0.0 && (dead_end || self.tip_pressed(cfg, phantom));
        if contact && !self.in_contact {
            self.contacts += 1;
        }
        self.in_contact = contact;
    }

    /// Puts the catheter at recorded positions, as the step that reached
    /// them did (rotation and knob first, then the depth through the
    /// junctions on the way): replaying a simulated recording's ticks in
    /// order rebuilds each tick's catheter, branches included.
    pub fn follow(&mut self, cfg: &SimConfig, phantom: &Phantom, p: AxisPositions) {
        self.positions.rotation_deg = p.rotation_deg;
        self.positions.knob_deg = p.knob_deg;
        let (depth, _) = self.walk_to(cfg, phantom, p.translation_mm);
        self.positions.translation_mm = depth;
    }

    /// Moves the tip to insertion depth `depth` along its path: into the
    /// branch it points into at each bifurcation, out of those it backs out
    /// of. Returns the depth reached and whether a vessel's end stopped it.
    fn walk_to(&mut self, cfg: &SimConfig, phantom: &Phantom, mut depth: f64) -> (f64, bool) {
        let mut dead_end = false;
        // Advance through bifurcations: the tip enters the branch it points into.
        loop {
            let cur = self.vessel();
            let end = phantom.vessels[cur].end_mm();
            if depth <= end {
                break;
            }
            if phantom.vessels[cur].is_leaf() {
                depth = end;
                dead_end = true;
                break;
            }
            let next = self.choose_branch(cfg, phantom, cur);
            self.path.push(next);
        }
        // Retraction: leave branches the tip has backed out of.
        while self.path.len() > 1 && depth < phantom.vessels[self.vessel()].start_mm {
            self.path.pop();
        }
        (depth, dead_end)
    }

    /// The free tip would sit outside the lumen: it presses on the wall.
    fn tip_pressed(&self, cfg: &SimConfig, phantom: &Phantom) -> bool {
        let (a, b) = self.free_offset(cfg, cfg.catheter.bend_length_mm);
        a.hypot(b) > self.offset_limit(cfg, phantom, self.vessel()) + 1e-9
    }

    /// The child of `vessel` whose direction is nearest the tip's, in 3D.
    pub fn choose_branch(&self, cfg: &SimConfig, phantom: &Phantom, vessel: usize) -> usize {
        let tip = self.local_tip_direction(cfg);
        let mut best = (f64::NEG_INFINITY, phantom.vessels[vessel].children[0]);
        for &c in &phantom.vessels[vessel].children {
            let d = phantom.vessels[c].local_direction();
            let cos = tip[0] * d[0] + tip[1] * d[1] + tip[2] * d[2];
            if cos > best.0 {
                best = (cos, c);
            }
        }
        best.1
    }

    /// Where the tip is and which way it points.
    pub fn state(&self, cfg: &SimConfig, phantom: &Phantom) -> CatheterState {
        let depth = self.positions.translation_mm;
        let vessel = self.vessel();
        let c = phantom.point_on_path(&self.path, depth);
        let t = phantom.tangent_on_path(&self.path, depth);
        let off = self.offset(cfg, phantom, vessel, cfg.catheter.bend_length_mm);
        let tip = c + t.perp() * off;
        let [along, left, _] = self.local_tip_direction(cfg);
        let tip_direction = t.rotated(left.atan2(along));
        CatheterState { positions: self.positions, vessel, tip, tip_direction, centreline_distance_mm: off.abs(), in_contact: self.in_contact, contacts: self.contacts }
    }

    /// The catheter's body in the plane, from outside the entry to the tip,
    /// one point every `step_mm`: what the camera sees.
    pub fn body(&self, cfg: &SimConfig, phantom: &Phantom, step_mm: f64, out: &mut Vec<Vec2>) {
        out.clear();
        out.push(phantom.sheath_start);
        let depth = self.positions.translation_mm;
        let l = cfg.catheter.bend_length_mm;
        let bend_start = depth - l;
        let n = (depth / step_mm).ceil() as usize;
        for i in 0..=n {
            let s = (i as f64 * step_mm).min(depth);
            let mut p = phantom.point_on_path(&self.path, s);
            if s > bend_start && s > 0.0 {
                let v = phantom.vessel_on_path(&self.path, s);
                let t = phantom.tangent_on_path(&self.path, s);
                p = p + t.perp() * self.offset(cfg, phantom, v, s - bend_start);
            }
            out.push(p);
        }
    }
}

impl Default for Catheter {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn advance(cfg: &SimConfig, ph: &Phantom, c: &mut Catheter, j: JoystickState, ticks: usize) {
        for _ in 0..ticks {
            c.step(cfg, ph, j, 1.0 / 30.0);
        }
    }

    #[test]
    fn position_limits_hold_under_random_commands() {
        use rand::{Rng, SeedableRng};
        let (cfg, ph) = (SimConfig::default(), Phantom::default());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut c = Catheter::new();
        for _ in 0..20_000 {
            let j = JoystickState::new(rng.random_range(-1.5..1.5), rng.random_range(-1.5..1.5), rng.random_range(-1.5..1.5));
            c.step(&cfg, &ph, j, 1.0 / 30.0);
            let p = c.positions();
            assert!(cfg.limits.contains(&p), "{p:?}");
            let s = c.state(&cfg, &ph);
            assert!(s.centreline_distance_mm <= ph.vessels[s.vessel].radius_mm);
        }
        // Full retraction and full rotation reach the limits and stop there.
        advance(&cfg, &ph, &mut c, JoystickState::new(-1.0, 1.0, -1.0), 900);
        let p = c.positions();
        assert_eq!(p.translation_mm, 0.0);
        assert_eq!(p.rotation_deg, 90.0);
        assert_eq!(p.knob_deg, cfg.limits.knob_deg.min);
        assert_eq!(c.path(), &[0]);
    }

    #[test]
    fn speeds_are_configuration() {
        let ph = Phantom::default();
        let mut cfg = SimConfig::default();
        cfg.speeds.translation_mm_s = 10.0;
        cfg.speeds.rotation_deg_s = 20.0;
        let mut c = Catheter::new();
        advance(&cfg, &ph, &mut c, JoystickState::new(1.0, 0.5, 0.0), 30);
        assert!((c.positions().translation_mm - 10.0).abs() < 1e-9);
        assert!((c.positions().rotation_deg - 10.0).abs() < 1e-9);
    }

    #[test]
    fn tip_enters_the_branch_it_points_into() {
        let (cfg, ph) = (SimConfig::default(), Phantom::default());
        let aorta = ph.vessel_index("infrarenal aorta").unwrap();
        let left_iliac = ph.vessel_index("left common iliac").unwrap();
        // Straight tip up the right iliac: it continues into the aorta.
        let mut straight = Catheter::new();
        advance(&cfg, &ph, &mut straight, JoystickState::new(1.0, 0.0, 0.0), 7 * 30);
        assert!(straight.path().contains(&aorta), "{:?}", straight.path());
        // Tip bent left (toward the contralateral iliac) at the aortic bifurcation.
        let mut bent = Catheter::new();
        advance(&cfg, &ph, &mut bent, JoystickState::new(0.0, 0.0, 1.0), 18); // knob +72 deg: bend +36 deg
        advance(&cfg, &ph, &mut bent, JoystickState::new(1.0, 0.0, 0.0), 7 * 30);
        assert!(bent.path().contains(&left_iliac), "{:?}", bent.path());
        assert!(!bent.path().contains(&aorta));
        // Rolled by 90 degrees, the same bend points at the camera and no longer
        // into the left iliac: the bend seen from above shrinks with rotation.
        let mut rolled = Catheter::new();
        advance(&cfg, &ph, &mut rolled, JoystickState::new(0.0, 1.0, 0.25), 60);
        assert!(rolled.positions().rotation_deg >= 89.9);
        advance(&cfg, &ph, &mut rolled, JoystickState::new(1.0, 0.0, 0.0), 7 * 30);
        assert!(!rolled.path().contains(&left_iliac), "{:?}", rolled.path());
        // Retraction backs the tip out of the branch again.
        advance(&cfg, &ph, &mut bent, JoystickState::new(-1.0, 0.0, 0.0), 10 * 30);
        assert_eq!(bent.path(), &[0]);
    }

    #[test]
    fn a_bent_tip_in_a_narrow_vessel_is_a_wall_contact_that_slows_the_advance() {
        let (cfg, ph) = (SimConfig::default(), Phantom::default());
        let mut free = Catheter::new();
        advance(&cfg, &ph, &mut free, JoystickState::new(1.0, 0.0, 0.0), 30);
        let mut bent = Catheter::new();
        advance(&cfg, &ph, &mut bent, JoystickState::new(0.0, 0.0, 1.0), 30);
        advance(&cfg, &ph, &mut bent, JoystickState::new(1.0, 0.0, 0.0), 30);
        let s = bent.state(&cfg, &ph);
        assert!(s.in_contact);
        assert_eq!(s.contacts, 1);
        assert!(bent.positions().translation_mm < 0.6 * free.positions().translation_mm);
        assert_eq!(free.state(&cfg, &ph).contacts, 0);
        // Standing still is not pressing.
        advance(&cfg, &ph, &mut bent, JoystickState::ZERO, 1);
        assert!(!bent.state(&cfg, &ph).in_contact);
    }

    #[test]
    fn a_dead_end_stops_the_tip_and_counts_a_contact() {
        let (cfg, ph) = (SimConfig::default(), Phantom::default());
        let mut c = Catheter::new();
        // Straight up the aorta ends in the left common carotid, a dead end.
        advance(&cfg, &ph, &mut c, JoystickState::new(1.0, 0.0, 0.0), 30 * 30);
        let carotid = ph.vessel_index("left common carotid").unwrap();
        assert_eq!(c.vessel(), carotid);
        assert!((c.positions().translation_mm - ph.vessels[carotid].end_mm()).abs() < 1e-9);
        assert!(c.state(&cfg, &ph).in_contact);
    }
}
