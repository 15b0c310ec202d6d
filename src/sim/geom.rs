//! Plane geometry of the top view, in millimetres (x right, y up).

use std::ops::{Add, Mul, Sub};

#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Vec2 {
    pub x: f64,
    pub y: f64,
}

impl Vec2 {
    pub const fn new(x: f64, y: f64) -> Self {
        Self { x, y }
    }
    pub fn dot(self, o: Vec2) -> f64 {
        self.x * o.x + self.y * o.y
    }
    pub fn cross(self, o: Vec2) -> f64 {
        self.x * o.y - self.y * o.x
    }
    pub fn len(self) -> f64 {
        self.dot(self).sqrt()
    }
    pub fn dist(self, o: Vec2) -> f64 {
        (self - o).len()
    }
    pub fn normalized(self) -> Vec2 {
        let l = self.len();
        if l > 0.0 { self * (1.0 / l) } else { Vec2::new(1.0, 0.0) }
    }
    /// Rotated by `a` radians counter-clockwise.
    pub fn rotated(self, a: f64) -> Vec2 {
        let (s, c) = a.sin_cos();
        Vec2::new(c * self.x - s * self.y, s * self.x + c * self.y)
    }
    /// The left normal (rotated +90 degrees).
    pub fn perp(self) -> Vec2 {
        Vec2::new(-self.y, self.x)
    }
    pub fn angle(self) -> f64 {
        self.y.atan2(self.x)
    }
    pub fn lerp(self, o: Vec2, t: f64) -> Vec2 {
        self + (o - self) * t
    }
}

impl Add for Vec2 {
    type Output = Vec2;
    fn add(self, o: Vec2) -> Vec2 {
        Vec2::new(self.x + o.x, self.y + o.y)
    }
}
impl Sub for Vec2 {
    type Output = Vec2;
    fn sub(self, o: Vec2) -> Vec2 {
        Vec2::new(self.x - o.x, self.y - o.y)
    }
}
impl Mul<f64> for Vec2 {
    type Output = Vec2;
    fn mul(self, k: f64) -> Vec2 {
        Vec2::new(self.x * k, self.y * k)
    }
}

/// Signed angle from `a` to `b`, radians in (-pi, pi]; positive is counter-clockwise.
pub fn signed_angle(a: Vec2, b: Vec2) -> f64 {
    a.cross(b).atan2(a.dot(b))
}

/// A polyline resampled at equal arc-length steps, so a position along it is
/// an index computation, not a search.
#[derive(Clone, Debug)]
pub struct Centreline {
    pub points: Vec<Vec2>,
    pub step: f64,
    pub length: f64,
}

impl Centreline {
    /// Samples a cubic Bezier densely, then resamples it every `step` mm.
    pub fn from_bezier(p: [Vec2; 4], step: f64) -> Self {
        let bez = |t: f64| {
            let u = 1.0 - t;
            p[0] * (u * u * u) + p[1] * (3.0 * u * u * t) + p[2] * (3.0 * u * t * t) + p[3] * (t * t * t)
        };
        let dense: Vec<Vec2> = (0..=2000).map(|i| bez(i as f64 / 2000.0)).collect();
        Self::resample(&dense, step)
    }

    pub fn resample(dense: &[Vec2], step: f64) -> Self {
        let mut cum = vec![0.0];
        for w in dense.windows(2) {
            let last = cum[cum.len() - 1];
            cum.push(last + w[0].dist(w[1]));
        }
        let length = cum[cum.len() - 1];
        let n = (length / step).ceil().max(1.0) as usize;
        let step = length / n as f64;
        let mut points = Vec::with_capacity(n + 1);
        let mut j = 0;
        for i in 0..=n {
            let s = (i as f64 * step).min(length);
            while j + 1 < cum.len() - 1 && cum[j + 1] < s {
                j += 1;
            }
            let seg = cum[j + 1] - cum[j];
            let t = if seg > 0.0 { (s - cum[j]) / seg } else { 0.0 };
            points.push(dense[j].lerp(dense[j + 1], t.clamp(0.0, 1.0)));
        }
        Self { points, step, length }
    }

    /// The point at arc length `s` (clamped to the ends).
    pub fn at(&self, s: f64) -> Vec2 {
        let s = s.clamp(0.0, self.length);
        let f = s / self.step;
        let i = (f.floor() as usize).min(self.points.len() - 2);
        self.points[i].lerp(self.points[i + 1], f - i as f64)
    }

    /// The unit tangent at arc length `s`.
    pub fn tangent(&self, s: f64) -> Vec2 {
        let f = (s.clamp(0.0, self.length) / self.step).floor() as usize;
        let i = f.min(self.points.len() - 2);
        (self.points[i + 1] - self.points[i]).normalized()
    }

    pub fn start_tangent(&self) -> Vec2 {
        self.tangent(0.0)
    }

    pub fn end_tangent(&self) -> Vec2 {
        self.tangent(self.length)
    }

    /// Distance from `p` to the nearest sampled point, with its arc length.
    pub fn nearest(&self, p: Vec2) -> (f64, f64) {
        let mut best = (f64::INFINITY, 0.0);
        for (i, q) in self.points.iter().enumerate() {
            let d = q.dist(p);
            if d < best.0 {
                best = (d, i as f64 * self.step);
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampled_bezier_has_even_steps() {
        let c = Centreline::from_bezier([Vec2::new(0.0, 0.0), Vec2::new(0.0, 30.0), Vec2::new(40.0, 30.0), Vec2::new(40.0, 60.0)], 1.0);
        for w in c.points.windows(2) {
            assert!((w[0].dist(w[1]) - c.step).abs() < 0.02, "{}", w[0].dist(w[1]));
        }
        assert!((c.at(c.length).dist(Vec2::new(40.0, 60.0))) < 1e-6);
        assert!(c.tangent(0.0).dist(Vec2::new(0.0, 1.0)) < 0.05);
    }

    #[test]
    fn signed_angles() {
        let up = Vec2::new(0.0, 1.0);
        assert!((signed_angle(up, Vec2::new(-1.0, 0.0)) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert!((signed_angle(up, Vec2::new(1.0, 0.0)) + std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }
}
