//! What the simulator knows about every frame, in the picture's terms: the
//! tip's pixel and heading, the route's next bifurcation (how far along the
//! route, where in the picture, which way the branch to the goal turns), the
//! target's pixel, and the lumen (vessel mask as a distance to the wall).
//!
//! Two uses: per-frame labels for a perception that learns (derived, not
//! recorded: a simulated recording's seed and configuration give the camera,
//! and replaying its ticks' positions through `Catheter::follow` gives every
//! frame's catheter, bit for bit), and the ceiling policy, whose "frame
//! tokens" are these features in place of an encoder's (`EncoderSource::Truth`):
//! how well a head drives with perfect perception splits the gap between
//! perception and control.

use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::geom::{Vec2, signed_angle};
use super::phantom::Phantom;
use super::render::CameraPose;
use super::{CatheterState, SimConfig, sub_seed};
use crate::rig::Target;

/// Distances along the route are clipped here, mm (the bifurcation probe's 60 mm).
pub const CLIP_MM: f64 = 60.0;
/// The features of one frame, in token order (`FrameTruth::features`).
pub const FEATURES: usize = 16;
/// Per-patch channels after the features: tip, bifurcation and target heat, lumen.
pub const PATCH_CHANNELS: usize = 4;
/// The smallest token width that holds the features and the patch channels.
pub const MIN_DIM: i64 = (FEATURES + PATCH_CHANNELS) as i64;

/// What the simulator knows of one frame, in the picture's pixels (x right, y down).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameTruth {
    pub tip_px: (f64, f64),
    /// The tip's heading on screen (unit).
    pub heading_px: (f64, f64),
    /// The tip is in a vessel of the route to the target.
    pub on_route: bool,
    /// Along the catheter to the route's next bifurcation, mm: ahead on the
    /// route; negative off it (back out this far to the junction where the
    /// route was left); `CLIP_MM` past the last one.
    pub next_bifurcation_mm: f64,
    /// No bifurcation left on the route ahead.
    pub past_last: bool,
    /// Where that bifurcation is in the picture.
    pub bifurcation_px: (f64, f64),
    /// The turn on screen from the way in to the branch that leads to the
    /// goal, radians (positive: clockwise as seen on screen).
    pub branch_turn: f64,
    /// The same turn from the tip's heading.
    pub branch_from_heading: f64,
    /// The branch's own in-plane deviation and out-of-plane elevation (radians).
    pub branch_deviation: f64,
    pub branch_elevation: f64,
    pub target_px: (f64, f64),
    /// Straight-line distance from the tip to the target's dot, mm.
    pub to_target_mm: f64,
    /// Insertion depth, mm.
    pub depth_mm: f64,
}

impl FrameTruth {
    /// The features as the ceiling's tokens carry them, each about -1 to 1
    /// (pixels as fractions of the picture; mm over `CLIP_MM`).
    pub fn features(&self, width: f64, height: f64) -> [f32; FEATURES] {
        let (w, h) = (width.max(1.0), height.max(1.0));
        let clip = |v: f64| v.clamp(-1.0, 1.0) as f32;
        [
            (self.tip_px.0 / w) as f32,
            (self.tip_px.1 / h) as f32,
            self.heading_px.0 as f32,
            self.heading_px.1 as f32,
            if self.on_route { 1.0 } else { -1.0 },
            clip(self.next_bifurcation_mm / CLIP_MM),
            if self.past_last { 1.0 } else { 0.0 },
            clip((self.bifurcation_px.0 - self.tip_px.0) / w * 4.0),
            clip((self.bifurcation_px.1 - self.tip_px.1) / h * 4.0),
            self.branch_turn.cos() as f32,
            self.branch_turn.sin() as f32,
            self.branch_from_heading.sin() as f32,
            (self.branch_elevation / std::f64::consts::FRAC_PI_2) as f32,
            clip((self.target_px.0 - self.tip_px.0) / w * 2.0),
            clip((self.target_px.1 - self.tip_px.1) / h * 2.0),
            clip(self.to_target_mm / 300.0),
        ]
    }
}

/// One episode's camera and route: the truth of each of its frames.
pub struct TruthView {
    phantom: Arc<Phantom>,
    pose: CameraPose,
    width: f64,
    height: f64,
    target: Target,
    /// The vessels from the entry to the target's.
    way: Vec<usize>,
    /// The lumen at each patch centre, for the last grid asked (distance
    /// inside the wall, mm; negative outside): the camera does not move in
    /// an episode.
    lumen: Option<(i64, Vec<f32>)>,
}

impl TruthView {
    /// The view of the rig of seed `seed` (its camera is the one its
    /// renderer draws: the same first draw of the same stream).
    pub fn new(cfg: &SimConfig, phantom: Arc<Phantom>, seed: u64, target: Target) -> Self {
        let pose = CameraPose::new(&cfg.camera, &phantom, &mut ChaCha8Rng::seed_from_u64(sub_seed(seed, "camera")));
        let way = phantom.path_to(phantom.target(target).vessel);
        Self { phantom, pose, width: cfg.camera.width as f64, height: cfg.camera.height as f64, target, way, lumen: None }
    }

    pub fn pose(&self) -> &CameraPose {
        &self.pose
    }

    /// A direction in the world as a unit direction on screen.
    fn on_screen(&self, at: Vec2, d: Vec2) -> Vec2 {
        let (x0, y0) = self.pose.project(at);
        let (x1, y1) = self.pose.project(at + d);
        Vec2::new(x1 - x0, y1 - y0).normalized()
    }

    /// The truth of the frame showing the catheter in state `s`.
    pub fn frame(&self, s: &CatheterState) -> FrameTruth {
        let ph = &self.phantom;
        let depth = s.positions.translation_mm;
        let on_route = self.way.contains(&s.vessel);
        // The junction that matters: the route's next one ahead, or, off the
        // route, the one where the tip's path left it.
        let junction = if on_route {
            self.way.windows(2).map(|w| (w[0], w[1])).find(|&(from, _)| ph.vessels[from].end_mm() > depth)
        } else {
            let path = ph.path_to(s.vessel);
            let common = path.iter().zip(&self.way).take_while(|(a, b)| a == b).count();
            (common > 0 && common < self.way.len()).then(|| (self.way[common - 1], self.way[common]))
        };
        let tip_px = self.pose.project(s.tip);
        let heading = self.on_screen(s.tip, s.tip_direction);
        let target = ph.target(self.target).point;
        let mut t = FrameTruth {
            tip_px,
            heading_px: (heading.x, heading.y),
            on_route,
            next_bifurcation_mm: CLIP_MM,
            past_last: true,
            bifurcation_px: tip_px,
            branch_turn: 0.0,
            branch_from_heading: 0.0,
            branch_deviation: 0.0,
            branch_elevation: 0.0,
            target_px: self.pose.project(target),
            to_target_mm: s.tip.dist(target),
            depth_mm: depth,
        };
        if let Some((from, into)) = junction {
            let (parent, child) = (&ph.vessels[from], &ph.vessels[into]);
            let at = parent.centreline.at(parent.centreline.length);
            let way_in = self.on_screen(at, parent.centreline.end_tangent());
            let branch = self.on_screen(at, child.centreline.start_tangent());
            t.next_bifurcation_mm = parent.end_mm() - depth;
            t.past_last = false;
            t.bifurcation_px = self.pose.project(at);
            // Pixel y is down: the screen's signed angle is clockwise-positive.
            t.branch_turn = signed_angle(way_in, branch);
            t.branch_from_heading = signed_angle(heading, branch);
            t.branch_deviation = child.deviation;
            t.branch_elevation = child.elevation;
        }
        t
    }

    /// The lumen at pixel `(x, y)`: how far inside the nearest vessel's wall, mm (negative: outside every vessel).
    pub fn lumen_at(&self, x: f64, y: f64) -> f64 {
        let p = self.pose.unproject((x, y));
        let mut best = f64::NEG_INFINITY;
        for v in &self.phantom.vessels {
            let (d, _) = v.centreline.nearest(p);
            best = best.max(v.radius_mm - d);
        }
        best
    }

    /// The ceiling's tokens of the frame showing state `s`: [tokens, dim]
    /// row-major, `tokens` = 1 + g * g. Row 0 holds the features; each patch
    /// row the same features, then the tip's, the bifurcation's and the
    /// target's heat at that patch (a Gaussian of half a patch) and the
    /// lumen at its centre, so a head that attends by patch finds them
    /// where the picture has them.
    pub fn tokens(&mut self, s: &CatheterState, tokens: i64, dim: i64) -> Result<Vec<f32>, String> {
        let g = ((tokens - 1).max(0) as f64).sqrt().round() as i64;
        if g * g + 1 != tokens || dim < MIN_DIM {
            return Err(format!("ground-truth tokens need 1 + g*g tokens of at least {MIN_DIM} (asked {tokens} of {dim})"));
        }
        let truth = self.frame(s);
        let f = truth.features(self.width, self.height);
        if self.lumen.as_ref().is_none_or(|(lg, _)| *lg != g) {
            let (pw, ph) = (self.width / g as f64, self.height / g as f64);
            let cells = (0..g * g).map(|i| (self.lumen_at(((i % g) as f64 + 0.5) * pw, ((i / g) as f64 + 0.5) * ph) / 5.0).clamp(-1.0, 1.0) as f32).collect();
            self.lumen = Some((g, cells));
        }
        let lumen = self.lumen.as_ref().map(|(_, l)| l.as_slice()).unwrap_or(&[]);
        let (d, pw, ph) = (dim as usize, self.width / g as f64, self.height / g as f64);
        let sigma2 = 2.0 * 0.25 * pw.min(ph).powi(2);
        let heat = |c: (f64, f64), i: i64| {
            let (cx, cy) = (((i % g) as f64 + 0.5) * pw, ((i / g) as f64 + 0.5) * ph);
            (-((c.0 - cx).powi(2) + (c.1 - cy).powi(2)) / sigma2).exp() as f32
        };
        let mut out = vec![0f32; tokens as usize * d];
        out[..FEATURES].copy_from_slice(&f);
        for i in 0..g * g {
            let row = &mut out[(i as usize + 1) * d..(i as usize + 2) * d];
            row[..FEATURES].copy_from_slice(&f);
            row[FEATURES] = heat(truth.tip_px, i);
            row[FEATURES + 1] = if truth.past_last { 0.0 } else { heat(truth.bifurcation_px, i) };
            row[FEATURES + 2] = heat(truth.target_px, i);
            row[FEATURES + 3] = lumen.get(i as usize).copied().unwrap_or(0.0);
        }
        Ok(out)
    }
}

/// A simulated recording's frames, rebuilt from its ticks: its camera
/// from its seed, its catheter by following each tick's positions in order.
pub struct TruthReplay {
    cfg: SimConfig,
    phantom: Arc<Phantom>,
    catheter: super::Catheter,
    view: TruthView,
}

impl TruthReplay {
    /// From a simulated recording's configuration (its `config_json`), rig seed and target.
    pub fn new(config_json: &str, seed: u64, target: Target) -> Result<Self, String> {
        let cfg: SimConfig = serde_json::from_str(config_json).map_err(|e| format!("its simulator configuration does not read ({e})"))?;
        let phantom = cfg.phantom().map_err(|e| e.to_string())?;
        let view = TruthView::new(&cfg, phantom.clone(), seed, target);
        Ok(Self { cfg, phantom, catheter: super::Catheter::new(), view })
    }

    /// The next tick's positions (every tick, in order).
    pub fn follow(&mut self, p: crate::rig::AxisPositions) {
        self.catheter.follow(&self.cfg, &self.phantom, p);
    }

    pub fn state(&self) -> CatheterState {
        self.catheter.state(&self.cfg, &self.phantom)
    }

    /// The frame's truth as it stands.
    pub fn frame(&self) -> FrameTruth {
        self.view.frame(&self.state())
    }

    /// The ceiling's tokens of the frame as it stands.
    pub fn tokens(&mut self, tokens: i64, dim: i64) -> Result<Vec<f32>, String> {
        let s = self.state();
        self.view.tokens(&s, tokens, dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::JoystickState;
    use crate::sim::{Catheter, ExpertEpisode, SimRig};

    fn anatomy(n: u64) -> (SimConfig, Arc<Phantom>) {
        let cfg = SimConfig { anatomy: n, ..SimConfig::default() };
        let ph = cfg.phantom().unwrap();
        (cfg, ph)
    }

    /// Replaying the recorded positions rebuilds every tick's catheter
    /// exactly (branches included): labels can be derived from any
    /// simulated recording.
    #[test]
    fn replayed_positions_rebuild_the_live_catheter_tick_for_tick() {
        for n in [0, 3, 41] {
            let (cfg, ph) = anatomy(n);
            for t in [3, 6, 9] {
                let mut ep = ExpertEpisode::new(cfg, ph.clone(), Target::new(t).unwrap(), 5, false).unwrap();
                let mut replay = Catheter::new();
                let mut ticks = 0;
                while let Some(tick) = ep.next_tick() {
                    replay.follow(&cfg, &ph, tick.state.positions);
                    let s = replay.state(&cfg, &ph);
                    assert_eq!((s.vessel, s.tip, s.tip_direction), (tick.state.vessel, tick.state.tip, tick.state.tip_direction), "anatomy {n} P{t} tick {}", tick.index);
                    ticks += 1;
                }
                assert!(ticks > 50);
            }
        }
        // Random commands, backing out and in again across junctions.
        let (cfg, ph) = anatomy(0);
        let mut rig = SimRig::new(cfg, ph.clone(), 1).unwrap();
        let mut replay = Catheter::new();
        let mut x = 12345u64;
        for i in 0..2000 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let r = |k: u32| (((x >> k) & 0xff) as f32 / 127.5 - 1.0).clamp(-1.0, 1.0);
            let advance = if (i / 300) % 2 == 0 { 0.8 } else { -0.6 };
            rig.apply(JoystickState::new(advance + 0.2 * r(8), r(16), r(24)));
            replay.follow(&cfg, &ph, rig.state().positions);
            assert_eq!(replay.state(&cfg, &ph).vessel, rig.state().vessel, "tick {i}");
        }
    }

    /// The tip label lands on the drawn tip: the catheter's colour at the
    /// labelled pixel (just behind it along the labelled heading), none
    /// ahead of it.
    #[test]
    fn the_tip_label_lands_on_the_drawn_tip() {
        let cfg = SimConfig { camera: crate::sim::CameraConfig::ideal(), ..SimConfig::default() };
        let ph = cfg.phantom().unwrap();
        let target = Target::new(4).unwrap();
        let mut ep = ExpertEpisode::new(cfg, ph.clone(), target, 9, true).unwrap();
        let view = TruthView::new(&cfg, ph.clone(), 9, target);
        let mut checked = 0;
        while let Some(tick) = ep.next_tick() {
            // Pressed into a wall the drawn body bends away from the kinematic
            // tip (the renderer's, not the label's: the state's own tip is off too).
            if tick.index % 40 != 20 || tick.state.in_contact {
                continue;
            }
            let frame = tick.frame.unwrap();
            let t = view.frame(&tick.state);
            let scale = view.pose.scale();
            let cath = ep.rig.renderer().catheter_colour();
            // Along the labelled heading from the labelled pixel, `mm` on.
            let dark = |mm: f64| {
                let (x, y) = (t.tip_px.0 + t.heading_px.0 * mm * scale, t.tip_px.1 + t.heading_px.1 * mm * scale);
                let p = frame.pixel(x.floor() as u32, y.floor() as u32);
                (0..3).all(|c| (p[c] as i32 - cath[c] as i32).abs() < 40)
            };
            assert!(dark(-0.7), "tick {}: the catheter is not drawn at the labelled tip", tick.index);
            assert!(!dark(3.5), "tick {}: the catheter goes on past the labelled tip", tick.index);
            checked += 1;
        }
        assert!(checked >= 3);
    }

    /// The route's bifurcations: the distance counts down to each junction
    /// (the junction table's depth), the goal's branch is told by which way
    /// it turns, and off the route the distance is how far to back out.
    #[test]
    fn the_way_ahead_counts_down_to_each_junction_and_turns_the_goal_s_way() {
        let (cfg, ph) = anatomy(0);
        let p3 = Target::new(3).unwrap();
        let p1 = Target::new(1).unwrap();
        let view3 = TruthView::new(&cfg, ph.clone(), 2, p3);
        let view1 = TruthView::new(&cfg, ph.clone(), 2, p1);
        let entry = Catheter::new().state(&cfg, &ph);
        let (a, b) = (view3.frame(&entry), view1.frame(&entry));
        // Both routes leave the right femoral at its end: the same distance.
        let first = ph.bifurcations_to(p3)[0].depth_mm;
        assert!((a.next_bifurcation_mm - first).abs() < 1e-9 && (b.next_bifurcation_mm - first).abs() < 1e-9);
        assert!(a.on_route && !a.past_last);
        // P3 takes the internal iliac (right on screen), P1 the common iliac (left): opposite turns.
        assert!(a.branch_turn * b.branch_turn < 0.0, "{} {}", a.branch_turn, b.branch_turn);
        // An expert run to P3 counts down, then ends past the last junction.
        let mut ep = ExpertEpisode::new(cfg, ph.clone(), p3, 2, false).unwrap();
        let mut last = f64::INFINITY;
        let mut end = None;
        while let Some(t) = ep.next_tick() {
            let f = view3.frame(&t.state);
            assert!(f.on_route, "the expert keeps to the route");
            if !f.past_last {
                assert!(f.next_bifurcation_mm <= last + 0.5, "counts down");
                last = f.next_bifurcation_mm;
            }
            end = Some(f);
        }
        let end = end.unwrap();
        assert!(end.past_last && end.to_target_mm < cfg.reach_radius_mm + 1.0);
        // The P3 run's end is off P1's route: back out to the first junction.
        let off = view1.frame(&ep.rig.state());
        assert!(!off.on_route && off.next_bifurcation_mm < 0.0, "{off:?}");
        // The lumen: the tip's pixel is inside a vessel, the plate's corner is not.
        assert!(view3.lumen_at(end.tip_px.0, end.tip_px.1) > 0.0);
        assert!(view3.lumen_at(1.0, 1.0) < 0.0);
    }

    #[test]
    fn tokens_hold_the_features_and_the_tip_s_patch_is_hottest() {
        let (cfg, ph) = anatomy(0);
        let mut view = TruthView::new(&cfg, ph.clone(), 2, Target::new(5).unwrap());
        let mut c = Catheter::new();
        c.follow(&cfg, &ph, crate::rig::AxisPositions { translation_mm: 120.0, ..Default::default() });
        let s = c.state(&cfg, &ph);
        let tok = view.tokens(&s, 65, 64).unwrap();
        assert_eq!(tok.len(), 65 * 64);
        assert!(tok.iter().all(|v| v.is_finite()));
        let f = view.frame(&s).features(cfg.camera.width as f64, cfg.camera.height as f64);
        assert_eq!(&tok[..FEATURES], &f);
        let hottest = (0..64).max_by(|&a, &b| tok[(a + 1) * 64 + FEATURES].total_cmp(&tok[(b + 1) * 64 + FEATURES])).unwrap();
        let t = view.frame(&s).tip_px;
        let (pw, phh) = (cfg.camera.width as f64 / 8.0, cfg.camera.height as f64 / 8.0);
        assert_eq!(hottest, (t.1 / phh) as usize * 8 + (t.0 / pw) as usize);
        assert!(view.tokens(&s, 64, 64).is_err() && view.tokens(&s, 65, 8).is_err());
    }

    /// The view's camera is the rig's own (the renderer's pose).
    #[test]
    fn the_view_s_camera_is_the_rig_s() {
        let mut cfg = SimConfig::default();
        cfg.camera.jitter_mm = 4.0;
        cfg.camera.jitter_deg = 3.0;
        let ph = cfg.phantom().unwrap();
        let rig = SimRig::new(cfg, ph.clone(), 77).unwrap();
        let view = TruthView::new(&cfg, ph.clone(), 77, Target::new(2).unwrap());
        let p = Vec2::new(120.0, 80.0);
        assert_eq!(rig.renderer().project(p), view.pose.project(p));
        let (x, y) = view.pose.project(p);
        assert!(view.pose.unproject((x, y)).dist(p) < 1e-3);
    }
}
