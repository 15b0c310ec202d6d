//! The rig's words: the joystick state, the three axes and their limits,
//! the targets P1..P9 and timestamps. Everything else in cathnav speaks these.

pub mod emulator;
pub mod faults;
mod frame;
pub mod link;
pub mod lock;
pub mod protocol;
pub mod tick;
pub use frame::Frame;
pub use tick::{CommandSource, Event, EventKind, Mode, PlanStep, TickRecord};

/// One press, repeat or release of a keyboard stick key: the axis and the
/// deflection it asks for. A word of the operator's stick, carried by the
/// session's messages from the console to the keyboard stick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum StickKey {
    Press(Axis, f32),
    Release(Axis, f32),
}

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// One of the rig's three actuated axes (DESIGN.md section 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    /// Linear rail: advance (+) and retract (-) the catheter.
    Translation,
    /// Base rotation of the whole catheter.
    Rotation,
    /// The steering knob, which bends the distal tip.
    Knob,
}

impl Axis {
    pub const ALL: [Axis; 3] = [Axis::Translation, Axis::Rotation, Axis::Knob];

    pub fn name(self) -> &'static str {
        match self {
            Axis::Translation => "translation",
            Axis::Rotation => "rotation",
            Axis::Knob => "knob",
        }
    }

    /// The unit of this axis's position.
    pub fn unit(self) -> &'static str {
        match self {
            Axis::Translation => "mm",
            Axis::Rotation | Axis::Knob => "deg",
        }
    }
}

impl fmt::Display for Axis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The joystick state: one velocity command per axis, each in [-1, 1] of that
/// axis's configured top speed. This is the state vector `s` of the paper.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct JoystickState {
    pub translation: f32,
    pub rotation: f32,
    pub knob: f32,
}

impl JoystickState {
    pub const ZERO: JoystickState = JoystickState { translation: 0.0, rotation: 0.0, knob: 0.0 };

    pub fn new(translation: f32, rotation: f32, knob: f32) -> Self {
        Self { translation, rotation, knob }
    }

    pub fn get(&self, axis: Axis) -> f32 {
        match axis {
            Axis::Translation => self.translation,
            Axis::Rotation => self.rotation,
            Axis::Knob => self.knob,
        }
    }

    pub fn set(&mut self, axis: Axis, value: f32) {
        match axis {
            Axis::Translation => self.translation = value,
            Axis::Rotation => self.rotation = value,
            Axis::Knob => self.knob = value,
        }
    }

    pub fn to_array(self) -> [f32; 3] {
        [self.translation, self.rotation, self.knob]
    }

    pub fn from_array(a: [f32; 3]) -> Self {
        Self::new(a[0], a[1], a[2])
    }

    pub fn is_finite(&self) -> bool {
        self.to_array().iter().all(|v| v.is_finite())
    }

    /// Each axis clamped to [-1, 1]; a NaN or infinite axis becomes 0, so a
    /// wrong number can never turn into motion.
    pub fn clamped(self) -> Self {
        let c = |v: f32| if v.is_finite() { v.clamp(-1.0, 1.0) } else { 0.0 };
        Self::new(c(self.translation), c(self.rotation), c(self.knob))
    }

    /// Two operator inputs (pad and keyboard) as one, clamped.
    pub fn clamped_sum(self, other: JoystickState) -> JoystickState {
        JoystickState::new(self.translation + other.translation, self.rotation + other.rotation, self.knob + other.knob).clamped()
    }

    pub fn is_zero(&self) -> bool {
        self.to_array().iter().all(|v| *v == 0.0)
    }
}

/// Where the axes are: telemetry, not state.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AxisPositions {
    /// Insertion depth along the rail, mm (0 = tip at the entry).
    pub translation_mm: f64,
    /// Base rotation, degrees.
    pub rotation_deg: f64,
    /// Knob angle, degrees (0 = straight tip).
    pub knob_deg: f64,
}

impl AxisPositions {
    pub fn get(&self, axis: Axis) -> f64 {
        match axis {
            Axis::Translation => self.translation_mm,
            Axis::Rotation => self.rotation_deg,
            Axis::Knob => self.knob_deg,
        }
    }

    pub fn set(&mut self, axis: Axis, value: f64) {
        match axis {
            Axis::Translation => self.translation_mm = value,
            Axis::Rotation => self.rotation_deg = value,
            Axis::Knob => self.knob_deg = value,
        }
    }
}

/// A closed range of positions for one axis.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AxisRange {
    pub min: f64,
    pub max: f64,
}

impl AxisRange {
    pub fn contains(&self, v: f64) -> bool {
        v >= self.min && v <= self.max
    }
    pub fn clamp(&self, v: f64) -> f64 {
        v.clamp(self.min, self.max)
    }
    pub fn span(&self) -> f64 {
        self.max - self.min
    }
}

/// Position limits of the three axes (DESIGN.md section 1).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AxisLimits {
    pub translation_mm: AxisRange,
    pub rotation_deg: AxisRange,
    pub knob_deg: AxisRange,
}

impl Default for AxisLimits {
    fn default() -> Self {
        Self { translation_mm: AxisRange { min: 0.0, max: 550.0 }, rotation_deg: AxisRange { min: -90.0, max: 90.0 }, knob_deg: AxisRange { min: -180.0, max: 180.0 } }
    }
}

impl AxisLimits {
    pub fn get(&self, axis: Axis) -> AxisRange {
        match axis {
            Axis::Translation => self.translation_mm,
            Axis::Rotation => self.rotation_deg,
            Axis::Knob => self.knob_deg,
        }
    }

    pub fn contains(&self, p: &AxisPositions) -> bool {
        Axis::ALL.iter().all(|&a| self.get(a).contains(p.get(a)))
    }
}

/// Top speed of each axis at a full stick: a joystick state is a velocity.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AxisSpeeds {
    pub translation_mm_s: f64,
    pub rotation_deg_s: f64,
    pub knob_deg_s: f64,
}

impl Default for AxisSpeeds {
    fn default() -> Self {
        Self { translation_mm_s: 25.0, rotation_deg_s: 45.0, knob_deg_s: 120.0 }
    }
}

impl AxisSpeeds {
    pub fn get(&self, axis: Axis) -> f64 {
        match axis {
            Axis::Translation => self.translation_mm_s,
            Axis::Rotation => self.rotation_deg_s,
            Axis::Knob => self.knob_deg_s,
        }
    }
}

/// One of the nine targets P1..P9 (a scenario is a target).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Target(u8);

#[derive(Debug, Error, PartialEq)]
#[error("'{0}' is not a target: use P1 to P9")]
pub struct BadTarget(pub String);

impl Target {
    pub const COUNT: usize = 9;

    /// Target `Pn` for n in 1..=9.
    pub fn new(n: u8) -> Result<Self, BadTarget> {
        if (1..=9).contains(&n) { Ok(Target(n)) } else { Err(BadTarget(format!("P{n}"))) }
    }

    pub fn all() -> impl Iterator<Item = Target> {
        (1..=9).map(Target)
    }

    /// 1..=9
    pub fn number(self) -> u8 {
        self.0
    }

    /// 0..=8
    pub fn index(self) -> usize {
        self.0 as usize - 1
    }
}

impl fmt::Display for Target {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "P{}", self.0)
    }
}

impl FromStr for Target {
    type Err = BadTarget;
    /// Accepts `P3`, `p3` or `3`.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim();
        let digits = t.strip_prefix(['P', 'p']).unwrap_or(t);
        digits.parse::<u8>().ok().and_then(|n| Target::new(n).ok()).ok_or_else(|| BadTarget(s.to_string()))
    }
}

impl TryFrom<String> for Target {
    type Error = BadTarget;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<Target> for String {
    fn from(t: Target) -> String {
        t.to_string()
    }
}

/// Parses a target list such as `P1..P9`, `P1,P3,P7` or `all`.
/// A list of targets that is not one: a name that is no target, a range
/// backwards, or a target named twice (a trial would run it twice as often).
#[derive(Debug, Error, PartialEq)]
pub enum BadTargets {
    #[error(transparent)]
    Target(#[from] BadTarget),
    #[error("{0} is named twice in '{1}'; name each target once (e.g. P1..P9, P1,P3 or all)")]
    Twice(Target, String),
}

pub fn parse_targets(s: &str) -> Result<Vec<Target>, BadTargets> {
    let s = s.trim();
    if s.eq_ignore_ascii_case("all") {
        return Ok(Target::all().collect());
    }
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if let Some((a, b)) = part.split_once("..").or_else(|| part.split_once('-')) {
            let (a, b): (Target, Target) = (a.parse()?, b.parse()?);
            if a > b {
                return Err(BadTarget(part.to_string()).into());
            }
            out.extend((a.0..=b.0).map(Target));
        } else {
            out.push(part.parse()?);
        }
    }
    if out.is_empty() {
        return Err(BadTarget(s.to_string()).into());
    }
    for (i, t) in out.iter().enumerate() {
        if out[..i].contains(t) {
            return Err(BadTargets::Twice(*t, s.to_string()));
        }
    }
    Ok(out)
}

/// A point in time: monotonic nanoseconds since the session's clock started,
/// and wall-clock nanoseconds since the Unix epoch (for humans and files).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Timestamp {
    pub monotonic_ns: u64,
    pub wall_ns: u64,
}

impl Timestamp {
    pub fn seconds(&self) -> f64 {
        self.monotonic_ns as f64 * 1e-9
    }

    /// A timestamp on a simulated clock that started at `wall_start_ns`.
    pub fn simulated(monotonic_ns: u64, wall_start_ns: u64) -> Self {
        Self { monotonic_ns, wall_ns: wall_start_ns.saturating_add(monotonic_ns) }
    }

    /// Wall-clock nanoseconds now (0 if the clock is before 1970).
    pub fn wall_now_ns() -> u64 {
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn targets_parse_and_print() {
        assert_eq!("P3".parse::<Target>().unwrap().to_string(), "P3");
        assert_eq!("p9".parse::<Target>().unwrap().number(), 9);
        assert_eq!("4".parse::<Target>().unwrap().index(), 3);
        assert!("P0".parse::<Target>().is_err());
        assert!("P10".parse::<Target>().is_err());
        assert!("X1".parse::<Target>().is_err());
        let e = "P12".parse::<Target>().unwrap_err();
        assert!(e.to_string().contains("P1 to P9"));
    }

    #[test]
    fn target_lists() {
        assert_eq!(parse_targets("P1..P9").unwrap().len(), 9);
        assert_eq!(parse_targets("all").unwrap().len(), 9);
        let v = parse_targets("P2, P5,P7").unwrap();
        assert_eq!(v.iter().map(|t| t.number()).collect::<Vec<_>>(), vec![2, 5, 7]);
        assert_eq!(parse_targets("P3-P5").unwrap().len(), 3);
        assert!(parse_targets("P5..P3").is_err());
        assert_eq!(parse_targets("P1,P1"), Err(BadTargets::Twice(Target(1), "P1,P1".into())));
        assert!(parse_targets("P1..P4,P3").unwrap_err().to_string().contains("P3 is named twice"));
        assert!(parse_targets("P0").unwrap_err().to_string().contains("'P0' is not a target"));
        assert!(parse_targets("").is_err());
    }

    #[test]
    fn clamping_removes_non_finite_values() {
        let s = JoystickState::new(f32::NAN, 3.0, f32::NEG_INFINITY).clamped();
        assert_eq!(s, JoystickState::new(0.0, 1.0, 0.0));
        assert!(JoystickState::new(0.5, -0.2, 1.0).is_finite());
        assert!(!JoystickState::new(0.5, f32::INFINITY, 1.0).is_finite());
    }

    #[test]
    fn limits_contain_the_rails_travel() {
        let l = AxisLimits::default();
        assert!(l.contains(&AxisPositions { translation_mm: 550.0, rotation_deg: -90.0, knob_deg: 0.0 }));
        assert!(!l.contains(&AxisPositions { translation_mm: 551.0, rotation_deg: 0.0, knob_deg: 0.0 }));
        assert!(!l.contains(&AxisPositions { translation_mm: 1.0, rotation_deg: 90.5, knob_deg: 0.0 }));
    }

    #[test]
    fn target_serde_round_trip() {
        let t = Target::new(7).unwrap();
        let s = serde_json::to_string(&t).unwrap();
        assert_eq!(s, "\"P7\"");
        let back: Target = serde_json::from_str(&s).unwrap();
        assert_eq!(back, t);
        assert!(serde_json::from_str::<Target>("\"P0\"").is_err());
    }
}
