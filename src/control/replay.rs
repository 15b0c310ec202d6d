//! Replay: a recording loaded off the loop's thread, its recorded ticks fed
//! through the same loop (to the view, or to the rig through the gate), its
//! frames and recorded motors shown, played, paused and stepped.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::core::Request;
use super::runtime::Runtime;
use super::session::ReplayStatus;
use crate::record::reader::{EncodedFrame, Item, read_all};
use crate::record::{EpisodeMeta, RecordError};
use crate::rig::{EventKind, Frame, JoystickState, Mode, TickRecord};
use crate::worker::{Pending, Poll};

/// How a replay is played.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ReplayTarget {
    /// Only the view: the recorded frames are shown, nothing moves.
    #[default]
    View,
    /// The recorded commands drive the rig, through the gate.
    Rig,
}

impl std::str::FromStr for ReplayTarget {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "view" => Ok(ReplayTarget::View),
            "rig" => Ok(ReplayTarget::Rig),
            _ => Err(format!("'{s}' is not a replay target: use view or rig")),
        }
    }
}

pub(super) struct Recording {
    path: PathBuf,
    meta: EpisodeMeta,
    ticks: Vec<TickRecord>,
    /// The frame recorded with each tick (index into `frames`).
    frame_of: Vec<Option<usize>>,
    frames: Vec<EncodedFrame>,
    cursor: f64,
    speed: f32,
    paused: bool,
    step_once: bool,
}

pub(super) struct Replayer {
    pub to: ReplayTarget,
    recording: Option<Recording>,
    loading: Option<(PathBuf, Pending<Result<Recording, RecordError>>)>,
    /// Play as soon as the recording that is loading has loaded.
    start_when_loaded: bool,
    /// The speed asked for, kept for a recording still loading (`replay
    /// --speed` asks before the recording has loaded).
    speed: f32,
}

impl Replayer {
    pub fn new(to: ReplayTarget) -> Self {
        Self { to, recording: None, loading: None, start_when_loaded: false, speed: 1.0 }
    }

    /// This tick's recorded command (zero while paused); none past the end.
    pub fn input(&self) -> Option<JoystickState> {
        let r = self.recording.as_ref()?;
        let i = r.cursor.floor() as usize;
        r.ticks.get(i).map(|t| if r.paused && !r.step_once { JoystickState::ZERO } else { t.commanded })
    }

    pub fn advance(&mut self) {
        if let Some(r) = &mut self.recording {
            if r.paused && !r.step_once {
                return;
            }
            r.cursor += if r.step_once { 1.0 } else { r.speed as f64 };
            r.step_once = false;
        }
    }

    pub fn rewind(&mut self) {
        if let Some(r) = &mut self.recording {
            r.cursor = 0.0;
        }
    }

    fn shown(&self) -> Option<(&Recording, usize)> {
        let r = self.recording.as_ref()?;
        Some((r, (r.cursor.floor() as usize).min(r.ticks.len().saturating_sub(1))))
    }

    /// Where the cursor is, in words: "tick 123 of P3-….mcap".
    pub fn where_shown(&self) -> Option<String> {
        let (r, i) = self.shown()?;
        Some(format!("tick {i} of {}", r.path.file_name().map_or_else(|| r.path.display().to_string(), |n| n.to_string_lossy().into_owned())))
    }

    /// The frame recorded at the cursor.
    pub fn frame(&self) -> Option<Arc<Frame>> {
        let (r, i) = self.shown()?;
        let fi = r.frame_of.get(i).copied().flatten()?;
        r.frames.get(fi).and_then(|f| f.decode(&r.path, &r.meta).ok()).map(Arc::new)
    }

    /// Why the replay left for manual: the end, or the operator.
    pub fn end_reason(&self) -> String {
        match &self.recording {
            Some(r) if r.cursor.floor() as usize >= r.ticks.len() => format!("the recording ended ({} ticks, {:.1} s, played)", r.ticks.len(), r.ticks.len() as f64 / r.meta.fps.max(1.0)),
            Some(r) => format!("stopped by the operator at tick {} of {}", r.cursor.floor() as u64, r.ticks.len()),
            None => "no recording".into(),
        }
    }

    pub fn status(&self, mode: Mode) -> Option<ReplayStatus> {
        let (r, i) = self.shown()?;
        Some(ReplayStatus { path: r.path.clone(), tick: r.cursor.floor() as u64, ticks: r.ticks.len() as u64, speed: r.speed, paused: r.paused, playing: mode == Mode::Replay, to_rig: self.to == ReplayTarget::Rig, recorded: r.ticks.get(i).copied() })
    }
}

fn load(p: &Path) -> Result<Recording, RecordError> {
    let (meta, items, _recovered) = read_all(p)?;
    let mut ticks = Vec::new();
    let mut frames = Vec::new();
    let mut frame_of = Vec::new();
    let mut last = None;
    for i in items {
        match i {
            Item::Frame(f) => {
                frames.push(f);
                last = Some(frames.len() - 1);
            }
            Item::Tick(t) => {
                ticks.push(t);
                frame_of.push(last);
            }
            Item::Event(_) => {}
        }
    }
    Ok(Recording { path: p.to_path_buf(), meta, ticks, frame_of, frames, cursor: 0.0, speed: 1.0, paused: false, step_once: false })
}

impl Runtime {
    /// Reads the recording on a thread of its own; it plays when asked (or at once, if asked while loading).
    pub(super) fn load_replay(&mut self, p: PathBuf) {
        let q = p.clone();
        match Pending::spawn("replay-load", move || load(&q)) {
            Ok(job) => {
                self.replay.loading = Some((p, job));
                self.replay.start_when_loaded = false;
            }
            Err(e) => self.note(EventKind::Fault, format!("cannot replay {}: cannot start its thread: {e}", p.display())),
        }
    }

    /// Plays the loaded recording (or as soon as it has loaded).
    pub(super) fn start_replay(&mut self, r: Request) {
        if self.mock.is_some() {
            // Headless on the mocked clock: the recording is there before the next tick.
            self.poll_replay_loading(Some(std::time::Duration::from_secs(60)));
        }
        if self.replay.loading.is_some() {
            self.replay.start_when_loaded = true;
        } else if self.replay.recording.is_none() {
            self.note(EventKind::Warning, "refused: load a recording to replay first");
        } else {
            self.request(r);
        }
    }

    /// A loading recording's answer, if it came (each tick; headless runs wait for it).
    pub(super) fn poll_replay_loading(&mut self, wait: Option<std::time::Duration>) {
        let Some((p, job)) = self.replay.loading.take() else { return };
        let r = match job.check(wait) {
            Poll::Waiting => {
                self.replay.loading = Some((p, job));
                return;
            }
            Poll::Ready(r) => r.map_err(|e| e.to_string()),
            Poll::Gone => Err("the reader ended".to_string()),
        };
        match r {
            Ok(mut rec) => {
                rec.speed = self.replay.speed;
                let text = format!("replay loaded: {} ({} ticks)", p.display(), rec.ticks.len());
                self.replay.recording = Some(rec);
                self.note(EventKind::Info, text);
                if std::mem::take(&mut self.replay.start_when_loaded) {
                    self.request(Request::StartReplay);
                }
            }
            Err(e) => {
                self.replay.start_when_loaded = false;
                self.note(EventKind::Fault, format!("cannot replay {}: {e}", p.display()));
            }
        }
    }

    pub(super) fn replay_speed(&mut self, s: f32) {
        let s = if s.is_finite() { s.clamp(0.1, 10.0) } else { 1.0 };
        self.replay.speed = s;
        if let Some(r) = &mut self.replay.recording {
            r.speed = s;
        }
    }

    pub(super) fn replay_pause(&mut self, p: bool) {
        if let Some(r) = &mut self.replay.recording {
            r.paused = p;
        }
    }

    pub(super) fn replay_step(&mut self) {
        if let Some(r) = &mut self.replay.recording {
            r.step_once = true;
        }
    }
}
