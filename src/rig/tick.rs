//! What one control tick was, as recorded: the record type the recorder, the
//! control loop and the dataset share, and the timestamped events beside it.

use serde::{Deserialize, Serialize};

use super::{AxisPositions, JoystickState, Timestamp};

/// Who was driving during a tick.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// The operator drives with the pad or the keyboard stick.
    #[default]
    Manual,
    /// The learned pilot drives; the operator supervises.
    Autonomous,
    /// A recorded episode's commands are played back.
    Replay,
    /// Nothing moves (stop key, fault, or between episodes).
    Stopped,
}

impl Mode {
    /// The word on the console's mode banner.
    pub fn banner(self) -> &'static str {
        match self {
            Mode::Manual => "MANUAL",
            Mode::Autonomous => "AUTONOMOUS",
            Mode::Replay => "REPLAY",
            Mode::Stopped => "STOPPED",
        }
    }
}

/// Where the commanded state came from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CommandSource {
    /// A person's pad or keyboard stick.
    #[default]
    Operator,
    /// The simulator's scripted expert.
    Expert,
    /// The learned pilot (DINO-CVA).
    Policy,
    /// A recording being replayed.
    Replay,
    /// No command (stopped): the commanded state is zero.
    None,
}

/// One tick: what the stick said, what was sent to the rig, who sent it, and
/// where the axes were. `commanded` is the paper's state `s` (the training target).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TickRecord {
    /// Tick index from the start of the episode (0, 1, 2, ...).
    pub tick: u64,
    pub time: Timestamp,
    /// The operator's stick, even when it does not drive (autonomous mode).
    pub joystick: JoystickState,
    /// The state sent to the rig this tick.
    pub commanded: JoystickState,
    pub mode: Mode,
    pub source: CommandSource,
    /// The operator overrode the pilot during this tick.
    pub intervention: bool,
    /// Telemetry: the axes' positions when the tick began.
    pub positions: AxisPositions,
    /// Which proposal and which entry of its chunk drove the tick (the
    /// policy's ticks only; absent in recordings from before chunks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plan: Option<PlanStep>,
}

/// Which proposal, and which of its planned commands, drove a tick.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PlanStep {
    /// The tick of the frame the proposal was computed from.
    pub proposal_tick: u64,
    /// The entry of its chunk (0: the tick after that frame).
    pub entry: u16,
    /// Chunks averaged into the tick's command (temporal ensembling; 1 without).
    pub ensembled: u16,
}

/// What an event is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    Info,
    Warning,
    /// Something failed (a device, the link, the disk).
    Fault,
    /// The mode changed (text says from and to).
    ModeChange,
    /// The operator took over from the pilot, or handed back.
    Intervention,
    /// The goal was reached.
    GoalReached,
    /// The recording started or stopped (text says why).
    Recording,
}

/// A timestamped note on the events channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Event {
    pub time: Timestamp,
    pub kind: EventKind,
    pub text: String,
}

impl Event {
    pub fn new(time: Timestamp, kind: EventKind, text: impl Into<String>) -> Self {
        Self { time, kind, text: text.into() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_records_are_readable_json() {
        let t = TickRecord { tick: 3, mode: Mode::Autonomous, source: CommandSource::Policy, intervention: true, ..Default::default() };
        let s = serde_json::to_string(&t).unwrap();
        assert!(s.contains("\"mode\":\"autonomous\""), "{s}");
        assert!(s.contains("\"source\":\"policy\""), "{s}");
        let back: TickRecord = serde_json::from_str(&s).unwrap();
        assert_eq!(back, t);
        let e = Event::new(Timestamp::default(), EventKind::GoalReached, "P3");
        assert!(serde_json::to_string(&e).unwrap().contains("goal_reached"));
    }
}
