//! The control loop and its safety (DESIGN.md sections 2 and 3): modes, the
//! safety gate, the joystick override, the fault table, on a clock tests can
//! mock. The loop owns the decisions; threads own the I/O.

pub mod bench;
pub mod bridge;
pub mod camio;
pub mod clock;
pub mod core;
pub mod ending;
mod episodes;
pub mod faults;
pub mod gate;
mod open;
pub mod padio;
pub mod pilot;
pub mod plan;
pub mod recorder;
mod replay;
pub mod rigio;
pub mod runtime;
pub mod session;
mod thread;
pub mod trial_plan;

pub use crate::rig::{CommandSource, Mode};
pub use clock::{Clock, MockClock, SystemClock};
pub use core::{ControlLoop, LoopConfig, LoopEvent, PadSample, PlanRules, Proposal, Refusal, Request, Telemetry, TickInputs, TickOutcome};
pub use ending::{Ending, Signals};
pub use faults::{Fault, FaultAction};
pub use gate::{Gate, GateConfig};
pub use runtime::{DeviceChoices, Injections, ModeTicks, ReplayTarget, Runtime, Session, SessionConfig, SessionError, SessionReport};

#[cfg(test)]
mod session_tests;
#[cfg(test)]
mod tests;
