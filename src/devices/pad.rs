//! The Xbox 360 pad: a small source trait (gilrs on a real machine, a script
//! in tests), a remappable axis map with a dead zone, hot-plug, and a zero
//! stick plus an event when the pad goes away.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::rig::{Axis, JoystickState};

/// The pad's analogue inputs, by their Xbox 360 names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PadAxis {
    LeftStickX,
    LeftStickY,
    RightStickX,
    RightStickY,
    LeftTrigger,
    RightTrigger,
}

/// The pad's buttons, by their Xbox 360 names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PadButton {
    A,
    B,
    X,
    Y,
    LeftBumper,
    RightBumper,
    Back,
    Start,
    Guide,
    LeftStick,
    RightStick,
    DpadUp,
    DpadDown,
    DpadLeft,
    DpadRight,
}

/// What a pad source reports.
#[derive(Clone, Debug, PartialEq)]
pub enum PadInput {
    Connected {
        name: String,
    },
    Disconnected {
        name: String,
    },
    /// -1..=1 (sticks: up and right positive; triggers 0..=1).
    Axis(PadAxis, f32),
    Button(PadButton, bool),
}

/// Anything that delivers pad inputs without blocking.
pub trait PadSource {
    /// Inputs since the last call.
    fn poll(&mut self) -> Vec<PadInput>;
}

impl<S: PadSource + ?Sized> PadSource for Box<S> {
    fn poll(&mut self) -> Vec<PadInput> {
        (**self).poll()
    }
}

/// A pad input mapped to one axis of the stick.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisBinding {
    pub input: PadAxis,
    /// Flip the direction.
    #[serde(default)]
    pub invert: bool,
}

/// The pad map: which input drives which axis, which buttons do what.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PadMapping {
    pub translation: AxisBinding,
    pub rotation: AxisBinding,
    pub knob: AxisBinding,
    /// Below this deflection an input reads zero; above, it is rescaled so
    /// the command still starts at zero and reaches 1.
    pub dead_zone: f32,
    pub stop: PadButton,
    pub arm: PadButton,
    pub home: PadButton,
    pub autonomy: PadButton,
}

impl Default for PadMapping {
    fn default() -> Self {
        Self {
            translation: AxisBinding { input: PadAxis::LeftStickY, invert: false },
            rotation: AxisBinding { input: PadAxis::LeftStickX, invert: false },
            knob: AxisBinding { input: PadAxis::RightStickX, invert: false },
            dead_zone: 0.1,
            stop: PadButton::B,
            arm: PadButton::Start,
            home: PadButton::Back,
            autonomy: PadButton::A,
        }
    }
}

#[derive(Debug, Error)]
pub enum PadMapError {
    #[error("pad map {file}: {msg}; see manual/real-rig.md for the keys")]
    Parse { file: String, msg: String },
    #[error("pad map: dead_zone {0} is out of range: give {1} (a deflection; default 0.1)")]
    DeadZone(f32, String),
    #[error("pad map: {0:?} drives two axes; give each axis its own input")]
    Shared(PadAxis),
}

impl PadMapping {
    /// Reads a TOML pad map; keys left out keep their defaults.
    pub fn from_toml(text: &str, file: &str) -> Result<Self, PadMapError> {
        let m: PadMapping = toml::from_str(text).map_err(|e| PadMapError::Parse { file: file.into(), msg: e.message().into() })?;
        m.validate()?;
        Ok(m)
    }

    pub fn validate(&self) -> Result<(), PadMapError> {
        let range = crate::ranges::config("console.pad.dead_zone");
        if !range.holds(f64::from(self.dead_zone)) {
            return Err(PadMapError::DeadZone(self.dead_zone, range.words()));
        }
        let b = [self.translation.input, self.rotation.input, self.knob.input];
        for i in 0..3 {
            if b[i + 1..].contains(&b[i]) {
                return Err(PadMapError::Shared(b[i]));
            }
        }
        Ok(())
    }

    fn binding(&self, axis: Axis) -> AxisBinding {
        match axis {
            Axis::Translation => self.translation,
            Axis::Rotation => self.rotation,
            Axis::Knob => self.knob,
        }
    }
}

/// The largest dead zone a pad map or the config may set (exclusive): the
/// one bound everywhere. Past it the override would need most of the stick.
pub const MAX_DEAD_ZONE: f32 = 0.9;

/// Zero inside the dead zone, rescaled outside it.
pub fn apply_dead_zone(v: f32, dz: f32) -> f32 {
    if !v.is_finite() {
        return 0.0;
    }
    let a = v.abs().min(1.0);
    if a <= dz { 0.0 } else { v.signum() * (a - dz) / (1.0 - dz) }
}

/// What the pad tells the control loop.
#[derive(Clone, Debug, PartialEq)]
pub enum PadEvent {
    Connected(String),
    /// The pad went away: the stick is zero from now on.
    Disconnected(String),
    Stop,
    Arm,
    Home,
    Autonomy,
    /// Any other button (counts as operator input, e.g. for the override).
    Button(PadButton),
}

/// The pad as the control loop sees it.
pub struct Pad<S> {
    source: S,
    pub mapping: PadMapping,
    raw: [(PadAxis, f32); 6],
    connected: Option<String>,
}

const ALL_AXES: [PadAxis; 6] = [PadAxis::LeftStickX, PadAxis::LeftStickY, PadAxis::RightStickX, PadAxis::RightStickY, PadAxis::LeftTrigger, PadAxis::RightTrigger];

impl<S: PadSource> Pad<S> {
    pub fn new(source: S, mapping: PadMapping) -> Self {
        Self { source, mapping, raw: ALL_AXES.map(|a| (a, 0.0)), connected: None }
    }

    /// Takes the source's inputs; returns the events for this tick.
    pub fn update(&mut self) -> Vec<PadEvent> {
        let mut ev = Vec::new();
        for input in self.source.poll() {
            match input {
                PadInput::Connected { name } => {
                    self.connected = Some(name.clone());
                    ev.push(PadEvent::Connected(name));
                }
                PadInput::Disconnected { name } => {
                    self.raw.iter_mut().for_each(|r| r.1 = 0.0);
                    self.connected = None;
                    tracing::warn!("pad {name} disconnected: stick zero");
                    ev.push(PadEvent::Disconnected(name));
                }
                PadInput::Axis(a, v) => {
                    if let Some(r) = self.raw.iter_mut().find(|r| r.0 == a) {
                        r.1 = if v.is_finite() { v.clamp(-1.0, 1.0) } else { 0.0 };
                    }
                }
                PadInput::Button(b, true) => {
                    let m = &self.mapping;
                    ev.push(if b == m.stop {
                        PadEvent::Stop
                    } else if b == m.arm {
                        PadEvent::Arm
                    } else if b == m.home {
                        PadEvent::Home
                    } else if b == m.autonomy {
                        PadEvent::Autonomy
                    } else {
                        PadEvent::Button(b)
                    });
                }
                PadInput::Button(_, false) => {}
            }
        }
        ev
    }

    pub fn connected(&self) -> Option<&str> {
        self.connected.as_deref()
    }

    fn raw(&self, a: PadAxis) -> f32 {
        self.raw.iter().find(|r| r.0 == a).map_or(0.0, |r| r.1)
    }

    /// The stick now (zero while no pad is connected).
    pub fn state(&self) -> JoystickState {
        let mut s = JoystickState::ZERO;
        if self.connected.is_none() {
            return s;
        }
        for axis in Axis::ALL {
            let b = self.mapping.binding(axis);
            let v = apply_dead_zone(self.raw(b.input), self.mapping.dead_zone);
            s.set(axis, if b.invert { -v } else { v });
        }
        s
    }

    /// Deflected past the dead zone on any mapped axis (the override).
    pub fn deflected(&self) -> bool {
        !self.state().is_zero()
    }
}

/// A scripted pad for tests and demos: inputs are handed out one batch per
/// poll.
#[derive(Default)]
pub struct ScriptedPad {
    pub batches: VecDeque<Vec<PadInput>>,
}

impl ScriptedPad {
    pub fn new(batches: impl IntoIterator<Item = Vec<PadInput>>) -> Self {
        Self { batches: batches.into_iter().collect() }
    }
}

impl PadSource for ScriptedPad {
    fn poll(&mut self) -> Vec<PadInput> {
        self.batches.pop_front().unwrap_or_default()
    }
}

/// `--pad auto | none`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PadChoice {
    Auto,
    None,
}

impl std::str::FromStr for PadChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "auto" => Ok(PadChoice::Auto),
            "none" => Ok(PadChoice::None),
            _ => Err(format!("'{s}' is not a pad choice: use auto or none")),
        }
    }
}

/// A pad that is never there (`--pad none`).
pub struct NoPad;

impl PadSource for NoPad {
    fn poll(&mut self) -> Vec<PadInput> {
        Vec::new()
    }
}

/// Real pads through gilrs (evdev on Linux). Pads plugged in later are
/// reported as they come.
pub struct GilrsPad {
    gilrs: gilrs::Gilrs,
    /// Pads already connected at start, reported on the first poll.
    initial: Vec<String>,
}

#[derive(Debug, Error)]
#[error("cannot read game pads: {0}; use --pad none and the keyboard stick")]
pub struct PadOpenError(String);

impl GilrsPad {
    pub fn open() -> Result<Self, PadOpenError> {
        // On a machine without pads (or without udev) gilrs still returns
        // Ok, with none connected; only a broken backend is an error.
        let gilrs = match gilrs::Gilrs::new() {
            Ok(g) => g,
            Err(gilrs::Error::NotImplemented(g)) => g,
            Err(e) => return Err(PadOpenError(e.to_string())),
        };
        let initial = gilrs.gamepads().map(|(_, g)| g.name().to_string()).collect();
        Ok(Self { gilrs, initial })
    }
}

fn map_axis(a: gilrs::Axis) -> Option<PadAxis> {
    use gilrs::Axis as G;
    Some(match a {
        G::LeftStickX => PadAxis::LeftStickX,
        G::LeftStickY => PadAxis::LeftStickY,
        G::RightStickX => PadAxis::RightStickX,
        G::RightStickY => PadAxis::RightStickY,
        G::LeftZ => PadAxis::LeftTrigger,
        G::RightZ => PadAxis::RightTrigger,
        _ => return None,
    })
}

fn map_button(b: gilrs::Button) -> Option<PadButton> {
    use gilrs::Button as G;
    Some(match b {
        G::South => PadButton::A,
        G::East => PadButton::B,
        G::West => PadButton::X,
        G::North => PadButton::Y,
        G::LeftTrigger => PadButton::LeftBumper,
        G::RightTrigger => PadButton::RightBumper,
        G::Select => PadButton::Back,
        G::Start => PadButton::Start,
        G::Mode => PadButton::Guide,
        G::LeftThumb => PadButton::LeftStick,
        G::RightThumb => PadButton::RightStick,
        G::DPadUp => PadButton::DpadUp,
        G::DPadDown => PadButton::DpadDown,
        G::DPadLeft => PadButton::DpadLeft,
        G::DPadRight => PadButton::DpadRight,
        _ => return None,
    })
}

impl PadSource for GilrsPad {
    fn poll(&mut self) -> Vec<PadInput> {
        let mut out: Vec<PadInput> = self.initial.drain(..).map(|name| PadInput::Connected { name }).collect();
        while let Some(gilrs::Event { id, event, .. }) = self.gilrs.next_event() {
            let name = || self.gilrs.gamepad(id).name().to_string();
            match event {
                gilrs::EventType::Connected => out.push(PadInput::Connected { name: name() }),
                gilrs::EventType::Disconnected => out.push(PadInput::Disconnected { name: name() }),
                gilrs::EventType::AxisChanged(a, v, _) => {
                    if let Some(a) = map_axis(a) {
                        out.push(PadInput::Axis(a, v));
                    }
                }
                gilrs::EventType::ButtonChanged(gilrs::Button::LeftTrigger2, v, _) => out.push(PadInput::Axis(PadAxis::LeftTrigger, v)),
                gilrs::EventType::ButtonChanged(gilrs::Button::RightTrigger2, v, _) => out.push(PadInput::Axis(PadAxis::RightTrigger, v)),
                gilrs::EventType::ButtonPressed(b, _) => {
                    if let Some(b) = map_button(b) {
                        out.push(PadInput::Button(b, true));
                    }
                }
                gilrs::EventType::ButtonReleased(b, _) => {
                    if let Some(b) = map_button(b) {
                        out.push(PadInput::Button(b, false));
                    }
                }
                _ => {}
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plugged(more: Vec<PadInput>) -> Vec<PadInput> {
        let mut v = vec![PadInput::Connected { name: "Xbox 360 Controller".into() }];
        v.extend(more);
        v
    }

    #[test]
    fn default_map_and_dead_zone() {
        let mut pad = Pad::new(ScriptedPad::new([plugged(vec![PadInput::Axis(PadAxis::LeftStickY, 1.0), PadInput::Axis(PadAxis::LeftStickX, 0.05), PadInput::Axis(PadAxis::RightStickX, -0.55)])]), PadMapping::default());
        assert_eq!(pad.update(), vec![PadEvent::Connected("Xbox 360 Controller".into())]);
        let s = pad.state();
        assert_eq!(s.translation, 1.0);
        assert_eq!(s.rotation, 0.0, "inside the dead zone");
        assert!((s.knob + 0.5).abs() < 1e-6, "rescaled past the dead zone: {}", s.knob);
        assert!(pad.deflected());
    }

    #[test]
    fn disconnect_zeroes_the_stick_and_says_so() {
        let mut pad = Pad::new(
            ScriptedPad::new([plugged(vec![PadInput::Axis(PadAxis::LeftStickY, 0.8)]), vec![PadInput::Disconnected { name: "Xbox 360 Controller".into() }], vec![PadInput::Connected { name: "Xbox 360 Controller".into() }]]),
            PadMapping::default(),
        );
        pad.update();
        assert!(pad.state().translation > 0.7);
        assert_eq!(pad.update(), vec![PadEvent::Disconnected("Xbox 360 Controller".into())]);
        assert_eq!(pad.state(), JoystickState::ZERO);
        // Plugged in again: still zero until the stick moves (hot-plug).
        assert_eq!(pad.update(), vec![PadEvent::Connected("Xbox 360 Controller".into())]);
        assert_eq!(pad.state(), JoystickState::ZERO);
    }

    #[test]
    fn remapped_and_inverted() {
        let text = "dead_zone = 0.2\nstop = \"y\"\n[knob]\ninput = \"right_stick_y\"\ninvert = true\n";
        let m = PadMapping::from_toml(text, "pad.toml").unwrap();
        let mut pad = Pad::new(ScriptedPad::new([plugged(vec![PadInput::Axis(PadAxis::RightStickY, 0.6), PadInput::Axis(PadAxis::RightStickX, 1.0), PadInput::Button(PadButton::Y, true), PadInput::Button(PadButton::B, true)])]), m);
        let ev = pad.update();
        assert_eq!(ev[1..], [PadEvent::Stop, PadEvent::Button(PadButton::B)]);
        assert!((pad.state().knob + 0.5).abs() < 1e-6);
    }

    #[test]
    fn bad_maps_are_refused_with_the_fix() {
        // One bound for the dead zone everywhere: the pad map's is the config's.
        for dz in ["1.5", "0.95", "0.9"] {
            let e = PadMapping::from_toml(&format!("dead_zone = {dz}"), "p.toml").unwrap_err();
            assert!(e.to_string().contains("a number from 0, below 0.9"), "{e}");
            let c = crate::config::Config::parse(&format!("[pad]\ndead_zone = {dz}\n"), std::path::Path::new("c.toml")).unwrap_err();
            assert!(c.to_string().contains("a number from 0, below 0.9"), "{c}");
        }
        assert!(PadMapping::from_toml("dead_zone = 0.85", "p.toml").is_ok());
        let e = PadMapping::from_toml("[knob]\ninput = \"left_stick_y\"", "p.toml").unwrap_err();
        assert!(e.to_string().contains("two axes"), "{e}");
        let e = PadMapping::from_toml("[knob]\ninput = \"nose\"", "p.toml").unwrap_err();
        assert!(e.to_string().contains("p.toml"), "{e}");
    }

    #[test]
    fn pad_choices_parse() {
        assert_eq!("auto".parse::<PadChoice>(), Ok(PadChoice::Auto));
        assert_eq!("none".parse::<PadChoice>(), Ok(PadChoice::None));
        assert!("xbox".parse::<PadChoice>().unwrap_err().contains("auto or none"));
    }

    #[test]
    fn dead_zone_rejects_nan() {
        assert_eq!(apply_dead_zone(f32::NAN, 0.1), 0.0);
        assert_eq!(apply_dead_zone(-1.0, 0.1), -1.0);
        assert_eq!(apply_dead_zone(0.1, 0.1), 0.0);
    }

    #[test]
    fn gilrs_opens_on_a_machine_without_pads() {
        // Headless CI: Ok with no pads (or a clear error), never a panic.
        if let Ok(mut p) = GilrsPad::open() {
            let _ = p.poll();
        }
    }

    #[test]
    #[ignore = "needs a real Xbox 360 pad plugged in; run with --ignored and push the left stick up"]
    fn real_pad_reports_left_stick() {
        let mut pad = Pad::new(GilrsPad::open().unwrap(), PadMapping::default());
        let t0 = std::time::Instant::now();
        while t0.elapsed() < std::time::Duration::from_secs(10) {
            pad.update();
            if pad.state().translation > 0.5 {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        panic!("no left-stick-up seen in 10 s");
    }
}
