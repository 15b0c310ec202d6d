//! The session: the control loop with its devices on threads around it.
//! The console, `cathnav replay`, headless runs and the end-to-end tests talk
//! to a session in these messages only; none of them touches a device.
//!
//! A client holds a `SessionHandle`: it sends `SessionCommand`s, reads the
//! newest `TickUpdate` (a client that falls behind skips snapshots, never the
//! loop), and drains every `Event` (events are never dropped). The session's
//! side of the same channels is `SessionEnds`; tests of a client can drive a
//! fake session through it.

use std::path::PathBuf;
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};

use super::core::Request;
use super::faults::Fault;
/// How an operator marks a finished episode (kept in the recording).
pub use crate::record::{EpisodeOutcome, outcome_of};
pub use crate::rig::StickKey;
use crate::rig::{Event, Frame, JoystickState, Target, TickRecord};

/// What a client asks of the session.
#[derive(Clone, Debug, PartialEq)]
pub enum SessionCommand {
    /// A request to the loop: engage autonomy, disengage, stop, re-arm, start replay.
    Loop(Request),
    /// A keyboard stick key; the session stamps it on the loop's clock.
    StickKey(StickKey),
    /// Let go of the keyboard stick at once.
    CentreStick,
    /// The terminal reports key releases, so the keyboard stick is hold-to-move.
    KeyReleases(bool),
    /// The goal for autonomy and for the next recording.
    SetGoal(Target),
    /// The newest frame becomes `target`'s goal image (kept in the rig's goal library).
    CaptureGoal(Target),
    /// A fresh episode: the simulated rig back at its entry.
    ResetEpisode,
    /// Home every axis (a rig with homing, in manual mode).
    Home,
    /// The operator is about to engage: feed the policy so its window is
    /// warm (it is not run while nobody may need it).
    WarmPolicy,
    StartRecording {
        operator: Option<String>,
    },
    StopRecording {
        outcome: EpisodeOutcome,
    },
    /// Delete the last closed episode (to re-record it).
    DiscardLastRecording,
    /// Mark the last closed episode after the fact.
    MarkLastRecording(EpisodeOutcome),
    /// In a trial: mark the attempt under way (it is counted and closed).
    MarkAttempt(EpisodeOutcome),
    /// Open a recording for replay; `Loop(Request::StartReplay)` plays it.
    LoadReplay(PathBuf),
    ReplaySpeed(f32),
    ReplayPause(bool),
    /// One recorded tick forward while paused.
    ReplayStep,
    LoadPolicy(PathBuf),
    /// Bring the rig to rest, close any recording, and end the session.
    Shutdown,
    /// A signal, the terminal gone or the operator leaving: stop with that
    /// reason (the stopping tick recorded), close any recording naming it,
    /// and end the session; SIGTSTP's stops and leaves the session open.
    End(super::ending::Ending),
}

/// The loop's health, as the status line shows it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Health {
    /// The rig in words: "sim", "emulator /dev/pts/3", "lost: no STATUS for 100 ms".
    pub rig: String,
    pub rig_ok: bool,
    pub camera_fps: f32,
    /// The pad's name while one is connected.
    pub pad: Option<String>,
    pub jitter_p50_ms: f32,
    pub jitter_p99_ms: f32,
    pub overruns: u64,
    pub log_file: Option<PathBuf>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecordingStatus {
    /// The episode being written, if one is open.
    pub open: Option<PathBuf>,
    pub elapsed_s: f64,
    /// Episodes closed in this session.
    pub closed: u32,
    pub last: Option<PathBuf>,
    /// The last closed episode's mark.
    pub last_outcome: EpisodeOutcome,
    /// Where episodes are written.
    pub folder: PathBuf,
    pub free_disk_bytes: Option<u64>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct ReplayStatus {
    pub path: PathBuf,
    pub tick: u64,
    pub ticks: u64,
    pub speed: f32,
    pub paused: bool,
    /// The loop is in replay (else the recording is loaded, waiting to play).
    pub playing: bool,
    /// The recorded commands drive the rig (else only the view plays).
    pub to_rig: bool,
    /// The recorded tick at the cursor: what the motors did then.
    pub recorded: Option<TickRecord>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct PolicyStatus {
    pub checkpoint: PathBuf,
    /// The newest proposal, before the gate.
    pub proposal: Option<JoystickState>,
    /// NaN when the policy has not answered lately (it is idle in manual).
    pub latency_p50_ms: f32,
    pub latency_p99_ms: f32,
    /// Consecutive autonomous ticks with a fresh proposal.
    pub kept_up_ticks: u64,
    /// Frames the policy's window holds, and how many consecutive fresh ones it has now.
    pub window: u64,
    pub warm: u64,
    /// Answers per second lately (NaN when idle).
    pub rate_hz: f32,
    /// Ticks the newest chunk plans past this one (0 when idle or a plan of one).
    pub planned_ahead: u64,
    /// Age of the newest proposal's frame, ms (NaN when idle).
    pub age_ms: f32,
    /// An engage waits for this goal (the window filling, or a fresh proposal).
    pub engaging: Option<Target>,
    /// Seconds a full window spans (its frames at its own rate).
    pub window_s: f32,
}

/// What the session publishes after every tick (the newest one only).
#[derive(Clone, Debug, Default)]
pub struct TickUpdate {
    pub record: TickRecord,
    /// What the mode's source wanted, before the gate.
    pub wanted: JoystickState,
    pub faults: Vec<Fault>,
    /// Why the loop last handed back or stopped.
    pub last_reason: Option<Fault>,
    pub goal: Option<Target>,
    pub goal_reached: bool,
    pub frame: Option<Arc<Frame>>,
    pub health: Health,
    pub recording: RecordingStatus,
    pub replay: Option<ReplayStatus>,
    pub policy: Option<PolicyStatus>,
    /// The catheter touches the vessel wall (the simulated rig knows; a real one does not say).
    pub contact: bool,
    /// Where the tip and the goal's target are in `frame` (the simulated rig knows).
    pub marks: Option<CameraMarks>,
    /// The supervised trial being walked, if any.
    pub trial: Option<super::trial_plan::TrialStatus>,
}

/// Points to mark on the camera, as fractions of the frame's width and height.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CameraMarks {
    pub tip: (f32, f32),
    pub target: Option<(f32, f32)>,
}

/// A client's side.
pub struct SessionHandle {
    commands: Sender<SessionCommand>,
    latest: Arc<Mutex<Option<TickUpdate>>>,
    events: Receiver<Event>,
}

/// The session's side of the same channels.
pub struct SessionEnds {
    pub commands: Receiver<SessionCommand>,
    latest: Arc<Mutex<Option<TickUpdate>>>,
    pub events: Sender<Event>,
}

/// The session has ended (its thread is gone).
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("the session has ended")]
pub struct SessionGone;

pub fn channels() -> (SessionHandle, SessionEnds) {
    let (ctx, crx) = mpsc::channel();
    let (etx, erx) = mpsc::channel();
    let latest = Arc::new(Mutex::new(None));
    (SessionHandle { commands: ctx, latest: latest.clone(), events: erx }, SessionEnds { commands: crx, latest, events: etx })
}

impl SessionHandle {
    pub fn send(&self, c: SessionCommand) -> Result<(), SessionGone> {
        self.commands.send(c).map_err(|_| SessionGone)
    }
    /// The newest snapshot since the last call, if any.
    pub fn take_update(&self) -> Option<TickUpdate> {
        self.latest.lock().ok().and_then(|mut g| g.take())
    }
    /// Every event since the last call, in order.
    pub fn drain_events(&self) -> Vec<Event> {
        self.events.try_iter().collect()
    }
}

impl SessionEnds {
    /// Replaces the snapshot (an unread one is dropped: the view wants the newest).
    pub fn publish(&self, u: TickUpdate) {
        if let Ok(mut g) = self.latest.lock() {
            *g = Some(u);
        }
    }
    pub fn event(&self, e: Event) {
        let _ = self.events.send(e);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::{EventKind, Timestamp};

    #[test]
    fn the_view_gets_the_newest_snapshot_and_every_event() {
        let (h, ends) = channels();
        for i in 0..3 {
            ends.publish(TickUpdate { record: TickRecord { tick: i, ..Default::default() }, ..Default::default() });
            ends.event(Event::new(Timestamp::default(), EventKind::Info, format!("e{i}")));
        }
        assert_eq!(h.take_update().map(|u| u.record.tick), Some(2));
        assert!(h.take_update().is_none());
        let texts: Vec<String> = h.drain_events().into_iter().map(|e| e.text).collect();
        assert_eq!(texts, ["e0", "e1", "e2"]);
        h.send(SessionCommand::ResetEpisode).unwrap();
        assert_eq!(ends.commands.try_recv().ok(), Some(SessionCommand::ResetEpisode));
        drop(ends);
        assert_eq!(h.send(SessionCommand::Shutdown), Err(SessionGone));
    }
}
