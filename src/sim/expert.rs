//! The scripted expert: an operator who knows the way to the target and
//! drives like a person. It sees the rig a reaction time late, moves the stick
//! smoothly with a little tremor, bends the tip before each bifurcation and
//! straightens it after, pauses now and then, slows near the target and stops
//! on it. When the tip takes a wrong branch it backs out and tries again.

use std::collections::VecDeque;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::SimConfig;
use super::catheter::CatheterState;
use super::phantom::Phantom;
use crate::rig::{JoystickState, Target};

/// One bifurcation on the way: where it is and how to point the tip into the
/// right branch.
#[derive(Clone, Copy, Debug)]
struct Junction {
    depth_mm: f64,
    knob_deg: f64,
    rotation_deg: f64,
}

/// The knob and rotation that point the tip along a branch's first direction.
pub fn aim(cfg: &SimConfig, deviation: f64, elevation: f64) -> (f64, f64) {
    let left = deviation.sin() * elevation.cos();
    let up = elevation.sin();
    let angle = (deviation.cos() * elevation.cos()).clamp(-1.0, 1.0).acos();
    if angle < 1e-6 {
        return (0.0, 0.0);
    }
    let (bend, roll) = if left >= 0.0 { (angle, up.atan2(left)) } else { (-angle, (-up).atan2(-left)) };
    let max_bend = cfg.catheter.max_bend_deg.to_radians();
    let frac = (bend / max_bend).clamp(-1.0, 1.0);
    let k = cfg.limits.knob_deg;
    let knob = if frac >= 0.0 { frac * k.max } else { -frac * k.min };
    (knob, cfg.limits.rotation_deg.clamp(roll.to_degrees()))
}

pub struct Expert {
    target: Target,
    target_depth_mm: f64,
    target_point: super::geom::Vec2,
    path: Vec<usize>,
    phantom: std::sync::Arc<Phantom>,
    lookahead_mm: f64,
    curve_gain: f64,
    junctions: Vec<Junction>,
    rng: ChaCha8Rng,
    /// What the expert has seen, newest last; it acts on the oldest.
    seen: VecDeque<CatheterState>,
    lag_ticks: usize,
    stick: JoystickState,
    smoothing: f32,
    base_speed: f64,
    approach_mm: f64,
    speed_drift: f64,
    pause_ticks: u32,
    roll_wiggle: (u32, f64),
    knob_wiggle: (u32, f64),
    /// Backing out of a wrong branch to this depth.
    retreat_to: Option<f64>,
    hold_ticks: u32,
    hold_needed: u32,
    done: bool,
}

impl Expert {
    pub fn new(cfg: &SimConfig, phantom: &std::sync::Arc<Phantom>, target: Target, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let site = phantom.target(target);
        let path = phantom.path_to(site.vessel);
        let junctions = phantom
            .bifurcations_to(target)
            .into_iter()
            .map(|b| {
                let child = &phantom.vessels[b.into];
                let (knob_deg, rotation_deg) = aim(cfg, child.deviation, child.elevation);
                Junction { depth_mm: b.depth_mm, knob_deg, rotation_deg }
            })
            .collect();
        let dt = 1.0 / cfg.fps;
        let lag_ticks = ((rng.random_range(0.15..0.27)) / dt).round().max(1.0) as usize;
        Self {
            target,
            target_depth_mm: site.depth_mm,
            target_point: site.point,
            path,
            phantom: phantom.clone(),
            lookahead_mm: rng.random_range(10.0..20.0),
            curve_gain: rng.random_range(0.6..1.0),
            junctions,
            seen: VecDeque::with_capacity(lag_ticks + 1),
            lag_ticks,
            stick: JoystickState::ZERO,
            smoothing: rng.random_range(0.25..0.45),
            base_speed: rng.random_range(0.85..1.0),
            approach_mm: rng.random_range(22.0..34.0),
            speed_drift: 0.0,
            pause_ticks: 0,
            roll_wiggle: (0, 0.0),
            knob_wiggle: (0, 0.0),
            retreat_to: None,
            hold_ticks: 0,
            hold_needed: rng.random_range(6..15),
            done: false,
            rng,
        }
    }

    pub fn target(&self) -> Target {
        self.target
    }

    /// The expert has stopped on the target and is satisfied.
    pub fn done(&self) -> bool {
        self.done
    }

    /// The stick is where the rig's command put it: an expert riding in
    /// shadow beside another pilot takes the stick from there, not from
    /// where its own last answer would have left it (in a demonstration the
    /// two are the same), so its next answer continues what was sent.
    pub fn hold(&mut self, stick: JoystickState) {
        self.stick = stick;
    }

    /// Looks at the rig (now) and moves the stick (acting on what it saw a
    /// reaction time ago).
    pub fn act(&mut self, cfg: &SimConfig, now: &CatheterState) -> JoystickState {
        self.seen.push_back(*now);
        while self.seen.len() > self.lag_ticks + 1 {
            self.seen.pop_front();
        }
        let s = self.seen[0];
        let desired = self.decide(cfg, &s);
        let a = self.smoothing;
        let mut next = JoystickState::ZERO;
        for axis in crate::rig::Axis::ALL {
            let cur = self.stick.get(axis);
            let want = desired.get(axis);
            let mut v = cur + a * (want - cur);
            if want.abs() > 0.05 {
                v += self.gauss(0.025) as f32; // tremor while holding the stick
            }
            if v.abs() < 0.04 {
                v = 0.0; // inside the pad's dead zone
            }
            next.set(axis, v.clamp(-1.0, 1.0));
        }
        self.stick = next;
        next
    }

    fn gauss(&mut self, std: f64) -> f64 {
        let s: f64 = (0..3).map(|_| self.rng.random_range(-1.0..1.0)).sum();
        s * std
    }

    fn decide(&mut self, cfg: &SimConfig, s: &CatheterState) -> JoystickState {
        let depth = s.positions.translation_mm;
        let on_target = s.tip.dist(self.target_point) <= cfg.reach_radius_mm * 0.7;
        if self.done || on_target {
            self.hold_ticks += 1;
            if self.hold_ticks >= self.hold_needed {
                self.done = true;
            }
            return JoystickState::ZERO;
        }
        self.hold_ticks = 0;

        // A wrong branch: back out past the bifurcation, then try again.
        if !self.path.contains(&s.vessel) && self.retreat_to.is_none() {
            let j = self.junctions.iter().rev().find(|j| j.depth_mm < depth).map(|j| j.depth_mm).unwrap_or(0.0);
            self.retreat_to = Some((j - 12.0).max(0.0));
        }
        if let Some(to) = self.retreat_to {
            if depth > to {
                let (knob, roll) = self.aim_for(cfg, depth);
                return JoystickState::new(-0.8, Self::servo(roll, s.positions.rotation_deg, cfg.speeds.rotation_deg_s), Self::servo(knob, s.positions.knob_deg, cfg.speeds.knob_deg_s));
            }
            self.retreat_to = None;
        }

        if self.pause_ticks > 0 {
            self.pause_ticks -= 1;
            return JoystickState::ZERO;
        }
        let next_junction = self.junctions.iter().find(|j| j.depth_mm > depth).copied();
        let to_junction = next_junction.map(|j| j.depth_mm - depth).unwrap_or(f64::INFINITY);
        let to_target = (self.target_depth_mm - depth).max(0.0);
        let quiet = to_junction > 40.0 && to_target > 40.0;
        if quiet && self.rng.random_bool(0.003) {
            self.pause_ticks = self.rng.random_range(8..30);
        }

        let (knob_goal, roll_goal) = self.aim_for(cfg, depth);
        let mut knob = Self::servo(knob_goal, s.positions.knob_deg, cfg.speeds.knob_deg_s);
        let mut roll = Self::servo(roll_goal, s.positions.rotation_deg, cfg.speeds.rotation_deg_s);

        // Small corrections a person makes without a reason the plan knows of.
        if self.roll_wiggle.0 == 0 && self.rng.random_bool(0.012) {
            let v = self.rng.random_range(0.15..0.5) * if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
            self.roll_wiggle = (self.rng.random_range(4..12), v);
        }
        if self.roll_wiggle.0 > 0 {
            self.roll_wiggle.0 -= 1;
            roll += self.roll_wiggle.1 as f32;
        }
        if self.knob_wiggle.0 == 0 && quiet && self.rng.random_bool(0.015) {
            let v = self.rng.random_range(0.2..0.6) * if self.rng.random_bool(0.5) { 1.0 } else { -1.0 };
            self.knob_wiggle = (self.rng.random_range(3..8), v);
        }
        if self.knob_wiggle.0 > 0 {
            self.knob_wiggle.0 -= 1;
            knob += self.knob_wiggle.1 as f32;
        }

        // Translation: cruise, wait for the tip to be set before a bifurcation,
        // ease off a wall, slow down near the target.
        self.speed_drift = (self.speed_drift + self.gauss(0.02)).clamp(-0.15, 0.1);
        let mut v = self.base_speed + self.speed_drift;
        if let Some(j) = next_junction {
            let knob_err = (j.knob_deg - s.positions.knob_deg).abs();
            let roll_err = (j.rotation_deg - s.positions.rotation_deg).abs();
            if to_junction < 10.0 && (knob_err > 10.0 || roll_err > 8.0) {
                v = if to_junction < 3.0 { 0.0 } else { 0.15 };
            } else if to_junction < 15.0 {
                v *= 0.75;
            }
        }
        if s.in_contact {
            v *= 0.6;
        }
        v *= (to_target / 28.0).clamp(0.12, 1.0);
        JoystickState::new(v as f32, roll, knob)
    }

    /// The tip set wanted at this depth: aimed into the coming branch when
    /// close to it, kept a little past it, straight otherwise.
    fn aim_for(&self, cfg: &SimConfig, depth: f64) -> (f64, f64) {
        for j in &self.junctions {
            let ahead = j.depth_mm - depth;
            if ahead > 0.0 && ahead < self.approach_mm {
                return (j.knob_deg, j.rotation_deg);
            }
            if ahead <= 0.0 && ahead > -6.0 {
                return (j.knob_deg, j.rotation_deg);
            }
        }
        // Between bifurcations: lead the tip into the curve ahead, a little.
        let t0 = self.phantom.tangent_on_path(&self.path, depth);
        let t1 = self.phantom.tangent_on_path(&self.path, depth + self.lookahead_mm);
        let bend = (super::geom::signed_angle(t0, t1) * self.curve_gain).clamp(-0.45, 0.45);
        let (knob, _) = aim(cfg, bend, 0.0);
        (knob, 0.0)
    }

    /// A stick value that drives a position toward its goal, as a hand does:
    /// proportional, saturating, ignoring a small error.
    fn servo(goal: f64, at: f64, speed: f64) -> f32 {
        let err = goal - at;
        if err.abs() < 2.0 {
            return 0.0;
        }
        let tau = 0.4;
        (err / (speed * tau)).clamp(-1.0, 1.0) as f32
    }
}
