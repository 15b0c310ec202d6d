//! Recording and goals: opening and closing episodes, marking and
//! discarding them, goal images (captured, from the goal library, or the
//! simulated view of the target). Every file is written or removed on the
//! recorder's thread; the goal library is read once, when the session opens.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use super::recorder::{RecMsg, RecorderThread};
use super::runtime::Runtime;
use super::session::RecordingStatus;
use crate::record::{EpisodeMeta, EpisodeOutcome, ImageFormat};
use crate::rig::{EventKind, Frame, Target, TickRecord, Timestamp};
use crate::sim::goal_view;

pub(super) struct Episodes {
    pub recorder: RecorderThread,
    pub recordings: PathBuf,
    operator: String,
    /// When the open episode began (the session's clock), and its scenario.
    pub since: Option<Duration>,
    last_recorded_frame: Option<u64>,
    /// The recording stopped on a write error since the loop last looked.
    pub failed: bool,
    goals: HashMap<Target, Frame>,
    goal_library: Option<PathBuf>,
}

impl Episodes {
    pub fn new(recordings: PathBuf, operator: String, goal_library: Option<PathBuf>, full_after: Option<u64>) -> Self {
        let mut goals = HashMap::new();
        // Read once, at opening: the loop never reads a file.
        if let Some(dir) = &goal_library {
            for t in Target::all() {
                if let Some(f) = Frame::open_image(&dir.join(format!("{t}.png"))) {
                    goals.insert(t, f);
                }
            }
        }
        Self { recorder: RecorderThread::spawn(recordings.clone(), full_after), recordings, operator, since: None, last_recorded_frame: None, failed: false, goals, goal_library }
    }

    /// The open episode's frame (when new) and tick, to the recorder.
    pub fn record(&mut self, frame: Option<&Arc<Frame>>, record: TickRecord) {
        if self.since.is_none() {
            return;
        }
        if let Some(f) = frame {
            let key = f.content_hash() ^ f.time.monotonic_ns;
            if self.last_recorded_frame != Some(key) {
                self.last_recorded_frame = Some(key);
                self.recorder.send(RecMsg::Frame(f.clone()));
            }
        }
        self.recorder.send(RecMsg::Tick(record));
    }

    pub fn status(&self, now: Duration) -> RecordingStatus {
        let rec = self.recorder.shared.lock().map(|s| s.clone()).unwrap_or_default();
        RecordingStatus {
            open: rec.open,
            elapsed_s: self.since.map_or(0.0, |t| now.saturating_sub(t).as_secs_f64()),
            closed: rec.closed,
            last: rec.last,
            last_outcome: rec.last_outcome,
            folder: self.recordings.clone(),
            free_disk_bytes: rec.free_disk_bytes,
        }
    }
}

impl Runtime {
    pub(super) fn start_recording(&mut self, operator: Option<String>) {
        self.start_recording_as(operator, None);
    }

    /// Opens an episode named `name` (a trial's attempt), or by the time.
    pub(super) fn start_recording_as(&mut self, operator: Option<String>, name: Option<String>) {
        if self.episodes.since.is_some() {
            self.note(EventKind::Warning, "already recording");
            return;
        }
        let Some(target) = self.goal.or_else(|| Target::all().next()) else { return };
        let wall = Timestamp::wall_now_ns();
        let id = name.unwrap_or_else(|| format!("{target}-{}-{:03}", crate::rig::lock::utc(wall / 1_000_000_000).replace([' ', ':'], "-"), (wall / 1_000_000) % 1000));
        let path = self.episodes.recordings.join(format!("{target}")).join(format!("{id}.mcap"));
        let size = self.last_frame.as_ref().map_or(224, |f| f.width);
        let simulated = self.rig.simulated().is_some();
        let meta = EpisodeMeta {
            format_version: crate::record::FORMAT_VERSION,
            scenario: target,
            episode_id: id,
            operator: operator.unwrap_or_else(|| self.episodes.operator.clone()),
            source: if simulated { "simulator".into() } else { "rig".into() },
            config_json: if simulated { serde_json::to_string(&self.sim_cfg).unwrap_or_default() } else { format!("{{\"rig\":{:?}}}", self.rig.describe()) },
            seed: if simulated { self.seed } else { 0 },
            fps: self.loop_cfg.fps,
            software_version: env!("CARGO_PKG_VERSION").into(),
            goal: EpisodeMeta::goal_for(target),
            camera_width: size,
            camera_height: size,
            image_format: ImageFormat::default(),
            labels: Default::default(),
        };
        self.episodes.recorder.send(RecMsg::Open { path, meta });
        self.episodes.since = Some(self.clock.now());
        self.episodes.last_recorded_frame = None;
    }

    /// Closes the open episode with the operator's mark (and a last event saying why).
    pub(super) fn stop_recording(&mut self, note: &str, outcome: EpisodeOutcome) -> bool {
        if self.episodes.since.take().is_none() {
            return false;
        }
        let note = if outcome == EpisodeOutcome::Unmarked { note.to_string() } else { format!("{note}; outcome: {outcome}") };
        self.episodes.recorder.send(RecMsg::Close { note: Some(note), outcome });
        true
    }

    pub(super) fn mark_last_recording(&mut self, o: EpisodeOutcome) {
        self.episodes.recorder.send(RecMsg::MarkLast(o));
    }

    pub(super) fn discard_last_recording(&mut self) {
        self.episodes.recorder.send(RecMsg::DiscardLast);
    }

    /// The frame on the screen becomes `t`'s goal image (saved to the goal
    /// library on the recorder's thread): the camera's newest, or, in a
    /// replay to the view, the recording's frame at the cursor (pause and
    /// step to the frame that shows the goal, then capture it).
    pub(super) fn capture_goal(&mut self, t: Target) {
        let replayed = (self.control.mode() == crate::rig::Mode::Replay && self.replay.to == super::replay::ReplayTarget::View).then(|| self.replay.frame().zip(self.replay.where_shown())).flatten();
        let (f, from) = match replayed {
            Some((f, at)) => (f, format!(" from the recording's {at}")),
            None => match self.last_frame.clone() {
                Some(f) => (f, String::new()),
                None => {
                    self.note(EventKind::Warning, "no camera frame to capture as a goal");
                    return;
                }
            },
        };
        self.episodes.goals.insert(t, (*f).clone());
        let what = format!("goal image for {t} captured{from}");
        match &self.episodes.goal_library {
            Some(dir) => self.episodes.recorder.send(RecMsg::SaveGoal { path: dir.join(format!("{t}.png")), frame: f.clone(), what }),
            None => self.note(EventKind::Info, what),
        }
        if self.goal == Some(t)
            && let Some(p) = &mut self.bridge.pilot
        {
            let _ = p.set_goal(t, &f);
        }
    }

    pub(super) fn set_goal(&mut self, t: Target) {
        if self.goal == Some(t) {
            return;
        }
        if self.control.mode() == crate::rig::Mode::Autonomous {
            self.request(super::core::Request::Disengage);
        }
        self.goal = Some(t);
        self.goal_reached = false;
        // The chunks held steered for the old goal.
        self.control.forget_plans();
        self.goal_to_pilot(t);
        self.note(EventKind::Info, format!("goal {t}"));
    }

    /// The pilot hears goal `t` with its image (a fault event if it cannot take it).
    pub(super) fn goal_to_pilot(&mut self, t: Target) {
        let img = self.goal_image(t);
        if let Some(p) = &mut self.bridge.pilot
            && let Err(e) = p.set_goal(t, &img)
        {
            let text = format!("policy: cannot set the goal: {e}");
            self.note(EventKind::Fault, text);
        }
    }

    /// The goal image for `t`: captured, from the goal library, or (on the
    /// simulated rig) the camera's view with the tip at the target.
    pub fn goal_image(&mut self, t: Target) -> Frame {
        if let Some(f) = self.episodes.goals.get(&t) {
            return f.clone();
        }
        if self.rig.simulated().is_some()
            && let Ok(f) = self.sim_cfg.phantom().and_then(|p| goal_view(&self.sim_cfg, p, t, self.seed))
        {
            self.episodes.goals.insert(t, f.clone());
            return f;
        }
        self.note(EventKind::Warning, format!("no goal image for {t}: capture one (the policy sees a blank goal)"));
        let side = self.last_frame.as_ref().map_or(224, |f| f.width);
        Frame::new(side, side)
    }
}
