//! Every fault the loop knows, and the one table that says what each does.

use std::fmt;

use serde::{Deserialize, Serialize};

pub use super::ending::Ending;

/// Something went wrong (or the operator took over).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Fault {
    /// The pad or keyboard moved during autonomy or replay: the operator takes over.
    Override,
    /// The operator pressed the stop key.
    OperatorStop,
    /// The newest camera frame is older than its budget (100 ms).
    StaleFrame,
    /// The newest policy proposal is older than two ticks.
    StaleProposal,
    /// No telemetry from the rig within its budget (100 ms): the link is lost.
    StaleTelemetry,
    /// The policy proposed NaN or infinity.
    PolicyNonFinite,
    /// The policy proposed a value past full deflection (beyond 1 + `range_margin`).
    PolicyOutOfRange,
    /// The policy cannot keep up with the tick.
    PolicyTooSlow,
    /// A command pushed an axis past its soft limit (that axis is zeroed).
    SoftLimit,
    /// The pad went away.
    PadDisconnected,
    /// The rig reports a latched fault of its own.
    RigFault,
    /// The recording stopped on a write error; driving goes on.
    RecordingFailed,
    /// A replayed tick's command is NaN, infinite or past full deflection
    /// (beyond 1 + `range_margin`): the recording is damaged, and a damaged
    /// recording must not drive the rig at full speed.
    ReplayOutOfRange,
    /// The process is ending (a signal, the terminal gone, the operator
    /// leaving) or suspending: zero command and stopped, with the reason.
    Ended(Ending),
}

/// What a fault does.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaultAction {
    /// Logged and recorded as an event; the mode stays.
    Ignore,
    /// Zero command and manual mode, in the same tick.
    HandBack,
    /// Zero command and the latched stopped mode; leaving it takes a re-arm.
    Stop,
}

impl Fault {
    pub const ALL: [Fault; 14] = [
        Fault::Override,
        Fault::OperatorStop,
        Fault::StaleFrame,
        Fault::StaleProposal,
        Fault::StaleTelemetry,
        Fault::PolicyNonFinite,
        Fault::PolicyOutOfRange,
        Fault::PolicyTooSlow,
        Fault::SoftLimit,
        Fault::PadDisconnected,
        Fault::RigFault,
        Fault::RecordingFailed,
        Fault::ReplayOutOfRange,
        Fault::Ended(Ending::Sighup),
    ];

    /// The fault table: the one place that decides what a fault does.
    pub fn action(self) -> FaultAction {
        use FaultAction::*;
        match self {
            Fault::Override => HandBack,
            Fault::OperatorStop => Stop,
            Fault::StaleFrame => HandBack,
            Fault::StaleProposal => HandBack,
            // The spec: on link loss command zero, leave autonomy, never re-arm by itself.
            Fault::StaleTelemetry => Stop,
            Fault::PolicyNonFinite => HandBack,
            Fault::PolicyOutOfRange => HandBack,
            Fault::PolicyTooSlow => HandBack,
            Fault::SoftLimit => Ignore,
            // Without a pad there is no override: autonomy must not go on.
            Fault::PadDisconnected => Stop,
            Fault::RigFault => Stop,
            Fault::RecordingFailed => Ignore,
            Fault::ReplayOutOfRange => HandBack,
            Fault::Ended(_) => Stop,
        }
    }

    pub fn describe(self) -> &'static str {
        match self {
            Fault::Override => "operator took over",
            Fault::OperatorStop => "stop key",
            Fault::StaleFrame => "camera frame too old",
            Fault::StaleProposal => "policy proposal too old",
            Fault::StaleTelemetry => "no telemetry from the rig (link lost)",
            Fault::PolicyNonFinite => "policy proposed NaN or infinity",
            Fault::PolicyOutOfRange => "policy proposed a value past full deflection (beyond 1.5)",
            Fault::PolicyTooSlow => "policy cannot keep up with the tick",
            Fault::SoftLimit => "soft position limit",
            Fault::PadDisconnected => "pad disconnected",
            Fault::RigFault => "the rig reports a fault",
            Fault::RecordingFailed => "recording stopped on a write error",
            Fault::ReplayOutOfRange => "the recording holds a command that is not a number or past full deflection (damaged); replay ended",
            Fault::Ended(e) => e.describe(),
        }
    }
}

impl FaultAction {
    /// What the action does, in the operator's words.
    pub fn describe(self) -> &'static str {
        match self {
            FaultAction::Ignore => "noted; driving goes on",
            FaultAction::HandBack => "the command is zero and the operator drives",
            FaultAction::Stop => "stopped; re-arm when it is safe",
        }
    }
}

impl fmt::Display for Fault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.describe())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_fault_that_can_leave_motion_running_stops_or_hands_back() {
        for f in Fault::ALL {
            let a = f.action();
            if !matches!(f, Fault::SoftLimit | Fault::RecordingFailed) {
                assert_ne!(a, FaultAction::Ignore, "{f:?}");
            }
        }
        assert_eq!(Fault::OperatorStop.action(), FaultAction::Stop);
        assert_eq!(Fault::Override.action(), FaultAction::HandBack);
    }
}
