//! The keyboard stick: keys held down deflect one axis fully. Where the
//! terminal reports key releases the stick is hold-to-move; otherwise an axis
//! decays to zero within `decay` (about 150 ms) unless the key repeats.

use std::time::Duration;

pub use crate::rig::StickKey;
use crate::rig::{Axis, JoystickState};

#[derive(Clone, Debug)]
pub struct KeyboardStick {
    /// Per axis: the deflection and when its key was last seen (seconds).
    held: [(f32, f64); 3],
    /// The terminal reports releases: no decay needed.
    pub releases_reported: bool,
    pub decay: Duration,
}

impl Default for KeyboardStick {
    fn default() -> Self {
        Self { held: [(0.0, f64::NEG_INFINITY); 3], releases_reported: false, decay: Duration::from_millis(150) }
    }
}

fn slot(axis: Axis) -> usize {
    match axis {
        Axis::Translation => 0,
        Axis::Rotation => 1,
        Axis::Knob => 2,
    }
}

impl KeyboardStick {
    /// A key event at time `now_s` (seconds on any monotonic clock).
    pub fn key(&mut self, key: StickKey, now_s: f64) {
        match key {
            StickKey::Press(axis, v) => self.held[slot(axis)] = (v.clamp(-1.0, 1.0), now_s),
            StickKey::Release(axis, v) => {
                let h = &mut self.held[slot(axis)];
                // Only the key that holds the axis releases it.
                if h.0 == v.clamp(-1.0, 1.0) {
                    *h = (0.0, now_s);
                }
            }
        }
    }

    /// Lets go of every axis.
    pub fn centre(&mut self) {
        self.held = [(0.0, f64::NEG_INFINITY); 3];
    }

    /// The stick at time `now_s`.
    pub fn state(&self, now_s: f64) -> JoystickState {
        let mut s = JoystickState::ZERO;
        for axis in Axis::ALL {
            let (v, at) = self.held[slot(axis)];
            let live = self.releases_reported || now_s - at <= self.decay.as_secs_f64();
            s.set(axis, if live { v } else { 0.0 });
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn without_releases_a_key_decays_unless_it_repeats() {
        let mut k = KeyboardStick::default();
        k.key(StickKey::Press(Axis::Translation, 1.0), 0.0);
        assert_eq!(k.state(0.1).translation, 1.0);
        assert_eq!(k.state(0.16).translation, 0.0);
        k.key(StickKey::Press(Axis::Translation, 1.0), 0.14); // auto-repeat
        assert_eq!(k.state(0.25).translation, 1.0);
        assert_eq!(k.state(0.30).translation, 0.0);
    }

    #[test]
    fn with_releases_it_is_hold_to_move() {
        let mut k = KeyboardStick { releases_reported: true, ..Default::default() };
        k.key(StickKey::Press(Axis::Knob, -1.0), 0.0);
        assert_eq!(k.state(5.0).knob, -1.0);
        k.key(StickKey::Release(Axis::Knob, 1.0), 5.0); // the other direction's key
        assert_eq!(k.state(5.1).knob, -1.0);
        k.key(StickKey::Release(Axis::Knob, -1.0), 5.2);
        assert_eq!(k.state(5.3), JoystickState::ZERO);
    }
}
