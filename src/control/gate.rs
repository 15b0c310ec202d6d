//! The safety gate, always on, between whatever chose a command and the rig:
//! no NaN or infinity, nothing outside [-1, 1], no jump larger than the rate
//! limit (slowing down is never limited), and no push past a soft limit.

use serde::{Deserialize, Serialize};

use crate::rig::{Axis, AxisLimits, AxisPositions, JoystickState};

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GateConfig {
    /// Largest growth of one axis's command in one tick.
    pub max_step_per_tick: f32,
    /// Soft position limits; commands toward a limit stop this far before it.
    pub soft_limits: AxisLimits,
    pub soft_margin_mm: f64,
    pub soft_margin_deg: f64,
}

impl Default for GateConfig {
    fn default() -> Self {
        Self { max_step_per_tick: 0.25, soft_limits: AxisLimits::default(), soft_margin_mm: 1.0, soft_margin_deg: 1.0 }
    }
}

#[derive(Clone, Debug, Default)]
pub struct Gate {
    pub cfg: GateConfig,
    last: JoystickState,
}

/// What the gate did to a command.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GateReport {
    pub non_finite: bool,
    pub clamped: bool,
    pub rate_limited: bool,
    /// An axis pushed toward a soft limit it is at.
    pub soft_limit: Option<Axis>,
}

impl Gate {
    pub fn new(cfg: GateConfig) -> Self {
        Self { cfg, last: JoystickState::ZERO }
    }

    /// The last command that passed.
    pub fn last(&self) -> JoystickState {
        self.last
    }

    /// Passes `wanted` through the gate, given the rig's positions (if known).
    pub fn pass(&mut self, wanted: JoystickState, positions: Option<&AxisPositions>) -> (JoystickState, GateReport) {
        let mut report = GateReport::default();
        let mut out = JoystickState::ZERO;
        for axis in Axis::ALL {
            let mut v = wanted.get(axis);
            if !v.is_finite() {
                report.non_finite = true;
                v = 0.0;
            }
            if v.abs() > 1.0 {
                report.clamped = true;
                v = v.clamp(-1.0, 1.0);
            }
            let last = self.last.get(axis);
            let slowing = v == 0.0 || (v.signum() == last.signum() && v.abs() <= last.abs());
            if !slowing {
                let from = if v.signum() == last.signum() { last } else { 0.0 };
                let step = self.cfg.max_step_per_tick;
                let limited = from + (v - from).clamp(-step, step);
                if limited != v {
                    report.rate_limited = true;
                    v = limited;
                }
            }
            if let Some(p) = positions {
                let range = self.cfg.soft_limits.get(axis);
                let margin = if axis == Axis::Translation { self.cfg.soft_margin_mm } else { self.cfg.soft_margin_deg };
                let at = p.get(axis);
                if (v > 0.0 && at >= range.max - margin) || (v < 0.0 && at <= range.min + margin) {
                    report.soft_limit = Some(axis);
                    v = 0.0;
                }
            }
            out.set(axis, v);
        }
        self.last = out;
        (out, report)
    }

    /// Forgets the last command (after a stop: the next motion starts from zero).
    pub fn reset(&mut self) {
        self.last = JoystickState::ZERO;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nothing_wrong_gets_through() {
        let mut g = Gate::new(GateConfig { max_step_per_tick: 1.0, ..Default::default() });
        let (c, r) = g.pass(JoystickState::new(f32::NAN, f32::INFINITY, -7.0), None);
        assert_eq!(c, JoystickState::new(0.0, 0.0, -1.0));
        assert!(r.non_finite && r.clamped);
    }

    #[test]
    fn growth_is_rate_limited_and_slowing_is_not() {
        let mut g = Gate::new(GateConfig::default());
        let full = JoystickState::new(1.0, 0.0, 0.0);
        let seq: Vec<f32> = (0..5).map(|_| g.pass(full, None).0.translation).collect();
        assert_eq!(seq, vec![0.25, 0.5, 0.75, 1.0, 1.0]);
        assert_eq!(g.pass(JoystickState::ZERO, None).0, JoystickState::ZERO, "zero at once");
        g.pass(full, None);
        let (c, r) = g.pass(JoystickState::new(-1.0, 0.0, 0.0), None);
        assert_eq!(c.translation, -0.25, "a reversal passes zero, then grows at the limit");
        assert!(r.rate_limited);
    }

    #[test]
    fn soft_limits_hold() {
        let mut g = Gate::new(GateConfig { max_step_per_tick: 1.0, ..Default::default() });
        let at_end = AxisPositions { translation_mm: 549.5, rotation_deg: -89.5, knob_deg: 0.0 };
        let (c, r) = g.pass(JoystickState::new(1.0, -1.0, 1.0), Some(&at_end));
        assert_eq!(c, JoystickState::new(0.0, 0.0, 1.0));
        assert!(r.soft_limit.is_some());
        // Away from the limit is allowed.
        let (c, _) = g.pass(JoystickState::new(-1.0, 1.0, 0.0), Some(&at_end));
        assert_eq!(c, JoystickState::new(-1.0, 1.0, 0.0));
    }
}
