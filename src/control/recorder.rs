//! The session's file thread: the recorder (one episode at a time, frames,
//! tick records and events as the loop publishes them), marking and
//! discarding closed episodes, saving captured goal images, and the free
//! space of the recordings' disk. A write error (a full disk) stops the
//! recording with an event; the loop never waits on a file.

use std::io::{self, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::record::writer::{EpisodeRecorder, EpisodeWriter};
use crate::record::{EpisodeMeta, EpisodeOutcome, RecordError};
use crate::rig::{Event, EventKind, Frame, TickRecord, Timestamp};
use crate::worker::Worker;

pub enum RecMsg {
    Open {
        path: PathBuf,
        meta: EpisodeMeta,
    },
    Frame(Arc<Frame>),
    Tick(TickRecord),
    Event(Event),
    /// Closes the open episode with a last event and the operator's mark.
    Close {
        note: Option<String>,
        outcome: EpisodeOutcome,
    },
    /// Marks the last closed episode after the fact.
    MarkLast(EpisodeOutcome),
    /// Deletes the last closed episode (to record it again).
    DiscardLast,
    /// Saves a captured goal image.
    SaveGoal {
        path: PathBuf,
        frame: Arc<Frame>,
        what: String,
    },
    /// Writes a small file whole (a trial's progress); a failure is an event naming `what`.
    WriteFile {
        path: PathBuf,
        bytes: Vec<u8>,
        what: String,
    },
}

/// What the loop shows of the recorder.
#[derive(Clone, Debug, Default)]
pub struct RecorderState {
    pub open: Option<PathBuf>,
    pub closed: u32,
    pub last: Option<PathBuf>,
    /// The last closed episode's mark.
    pub last_outcome: EpisodeOutcome,
    /// Free space on the recordings' disk, checked about once a second.
    pub free_disk_bytes: Option<u64>,
    /// Events for the loop to pass on (started, closed, stopped on an error).
    pub events: Vec<(EventKind, String)>,
    /// The recording stopped on a write error since the loop last looked.
    pub failed: bool,
}

/// A sink that fails once `budget` bytes are written, as a full disk does
/// (for fault runs; a small tmpfs needs root).
pub struct FullAfter {
    pub budget: u64,
    written: u64,
    pos: u64,
}

impl FullAfter {
    pub fn new(budget: u64) -> Self {
        Self { budget, written: 0, pos: 0 }
    }
}

impl Write for FullAfter {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        if self.written + buf.len() as u64 > self.budget {
            return Err(io::Error::from_raw_os_error(libc::ENOSPC));
        }
        self.written += buf.len() as u64;
        self.pos += buf.len() as u64;
        Ok(buf.len())
    }
    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

impl Seek for FullAfter {
    fn seek(&mut self, p: SeekFrom) -> io::Result<u64> {
        if let SeekFrom::Start(n) = p {
            self.pos = n;
        }
        Ok(self.pos)
    }
}

enum Open {
    File(EpisodeRecorder),
    Test(EpisodeWriter<FullAfter>, PathBuf),
}

impl Open {
    fn frame(&mut self, f: &Frame) -> Result<(), RecordError> {
        match self {
            Open::File(r) => r.write_frame(f),
            Open::Test(w, _) => w.write_frame(f),
        }
    }
    fn tick(&mut self, t: &TickRecord) -> Result<(), RecordError> {
        match self {
            Open::File(r) => r.write_tick(t),
            Open::Test(w, _) => w.write_tick(t),
        }
    }
    fn event(&mut self, e: &Event) -> Result<(), RecordError> {
        match self {
            Open::File(r) => r.write_event(e),
            Open::Test(w, _) => w.write_event(e),
        }
    }
    fn outcome(&mut self, o: EpisodeOutcome) -> Result<(), RecordError> {
        match self {
            Open::File(r) => r.writer().write_outcome(o),
            Open::Test(w, _) => w.write_outcome(o),
        }
    }
    fn path(&self) -> PathBuf {
        match self {
            Open::File(r) => r.path().to_path_buf(),
            Open::Test(_, p) => p.clone(),
        }
    }
    fn close(self) -> Result<PathBuf, RecordError> {
        match self {
            Open::File(r) => r.close(),
            Open::Test(w, p) => w.finish().map(|_| p),
        }
    }
}

pub struct RecorderThread {
    // The channel closes before the thread is joined (fields drop in order).
    tx: Sender<RecMsg>,
    _worker: Option<Worker>,
    pub shared: Arc<Mutex<RecorderState>>,
}

impl RecorderThread {
    /// `dir`: the recordings' folder (its disk's free space is reported);
    /// `full_after`: write into a sink that fails after that many bytes (fault runs).
    pub fn spawn(dir: PathBuf, full_after: Option<u64>) -> Self {
        let (tx, rx) = mpsc::channel();
        let shared = Arc::new(Mutex::new(RecorderState { free_disk_bytes: free_bytes(&dir), ..Default::default() }));
        let s2 = shared.clone();
        let worker = Worker::spawn("recorder", move |_| run(rx, &s2, &dir, full_after)).ok();
        Self { tx, _worker: worker, shared }
    }

    pub fn send(&self, m: RecMsg) {
        let _ = self.tx.send(m);
    }
}

impl Drop for RecorderThread {
    fn drop(&mut self) {
        let _ = self.tx.send(RecMsg::Close { note: Some("the session ended".into()), outcome: EpisodeOutcome::Unmarked });
    }
}

/// Free bytes on the disk holding `dir` (or the current folder's, before `dir` exists).
pub fn free_bytes(dir: &Path) -> Option<u64> {
    let probe = if dir.exists() { dir.to_path_buf() } else { PathBuf::from(".") };
    let c = std::ffi::CString::new(probe.as_os_str().as_encoded_bytes()).ok()?;
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a valid NUL-terminated path and a zeroed out-parameter.
    let r = unsafe { libc::statvfs(c.as_ptr(), &mut s) };
    (r == 0).then(|| s.f_bavail as u64 * s.f_frsize as u64)
}

fn lock(s: &Mutex<RecorderState>) -> std::sync::MutexGuard<'_, RecorderState> {
    s.lock().unwrap_or_else(|e| e.into_inner())
}

fn run(rx: Receiver<RecMsg>, shared: &Mutex<RecorderState>, dir: &Path, full_after: Option<u64>) {
    let mut open: Option<Open> = None;
    let mut last_time = Timestamp::default();
    let fail = |open: &mut Option<Open>, e: RecordError| {
        let path = open.take().map(|o| o.path());
        let mut st = lock(shared);
        st.open = None;
        st.failed = true;
        let name = path.map(|p| p.display().to_string()).unwrap_or_default();
        st.events.push((EventKind::Recording, format!("recording {name} stopped: {e}; driving goes on")));
    };
    let mut disk_checked = Instant::now();
    loop {
        if disk_checked.elapsed() >= Duration::from_secs(1) {
            disk_checked = Instant::now();
            let free = free_bytes(dir);
            lock(shared).free_disk_bytes = free;
        }
        let m = match rx.recv_timeout(Duration::from_millis(250)) {
            Ok(m) => m,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        match m {
            RecMsg::Open { path, meta } => {
                if let Some(o) = open.take() {
                    let _ = o.close();
                }
                let r = match full_after {
                    Some(b) => EpisodeWriter::new(FullAfter::new(b), &path, meta).map(|w| Open::Test(w, path.clone())),
                    None => create(&path, meta).map(Open::File),
                };
                match r {
                    Ok(o) => {
                        let mut st = lock(shared);
                        st.open = Some(path.clone());
                        st.events.push((EventKind::Recording, format!("recording {}", path.display())));
                        open = Some(o);
                    }
                    Err(e) => fail(&mut open, e),
                }
            }
            RecMsg::Frame(f) => {
                if let Some(o) = &mut open
                    && let Err(e) = o.frame(&f)
                {
                    fail(&mut open, e);
                }
            }
            RecMsg::Tick(t) => {
                last_time = t.time;
                if let Some(o) = &mut open
                    && let Err(e) = o.tick(&t)
                {
                    fail(&mut open, e);
                }
            }
            RecMsg::Event(e) => {
                if let Some(o) = &mut open
                    && let Err(err) = o.event(&e)
                {
                    fail(&mut open, err);
                }
            }
            RecMsg::Close { note, outcome } => {
                let Some(mut o) = open.take() else { continue };
                if let Some(n) = note {
                    let _ = o.event(&Event::new(last_time, EventKind::Recording, n));
                }
                if outcome != EpisodeOutcome::Unmarked {
                    let _ = o.outcome(outcome);
                }
                let r = o.close();
                let mut st = lock(shared);
                st.open = None;
                match r {
                    Ok(p) => {
                        st.closed += 1;
                        let mark = if outcome == EpisodeOutcome::Unmarked { String::new() } else { format!(", marked {outcome}") };
                        st.events.push((EventKind::Recording, format!("recording closed: {}{mark}", p.display())));
                        st.last = Some(p);
                        st.last_outcome = outcome;
                    }
                    Err(e) => {
                        st.failed = true;
                        st.events.push((EventKind::Recording, format!("recording could not be closed: {e}")));
                    }
                }
            }
            RecMsg::MarkLast(outcome) => {
                let last = lock(shared).last.clone();
                let text = match last {
                    Some(p) => match crate::record::mark_outcome(&p, outcome) {
                        Ok(_) => {
                            lock(shared).last_outcome = outcome;
                            format!("{} marked {outcome}", p.display())
                        }
                        Err(e) => format!("cannot mark {}: {e}", p.display()),
                    },
                    None => "no closed recording to mark".to_string(),
                };
                lock(shared).events.push((EventKind::Recording, text));
            }
            RecMsg::DiscardLast => {
                let last = lock(shared).last.clone();
                let text = match last {
                    Some(p) => match std::fs::remove_file(&p) {
                        Ok(()) => {
                            let _ = std::fs::remove_file(crate::record::outcome_sidecar(&p));
                            let mut st = lock(shared);
                            st.last = None;
                            st.last_outcome = EpisodeOutcome::Unmarked;
                            st.closed = st.closed.saturating_sub(1);
                            format!("discarded {}", p.display())
                        }
                        Err(e) => format!("cannot discard {}: {e}", p.display()),
                    },
                    None => "no closed recording to discard".to_string(),
                };
                lock(shared).events.push((EventKind::Recording, text));
            }
            RecMsg::SaveGoal { path, frame, what } => {
                let r =
                    path.parent().map_or(Ok(()), std::fs::create_dir_all).map_err(|e| e.to_string()).and_then(|()| crate::atomic::write_with(&path, |tmp| frame.to_image().save_with_format(tmp, image::ImageFormat::Png)).map_err(|e| e.to_string()));
                let text = match r {
                    Ok(()) => format!("{what} ({})", path.display()),
                    Err(e) => format!("{what} (not saved to {}: {e})", path.display()),
                };
                lock(shared).events.push((EventKind::Info, text));
            }
            RecMsg::WriteFile { path, bytes, what } => {
                let r = path.parent().map_or(Ok(()), std::fs::create_dir_all).and_then(|()| crate::atomic::write(&path, &bytes));
                if let Err(e) = r {
                    lock(shared).events.push((EventKind::Fault, format!("{what} not saved to {}: {e}", path.display())));
                }
            }
        }
    }
    if let Some(o) = open.take() {
        let _ = o.close();
    }
}

fn create(path: &Path, meta: EpisodeMeta) -> Result<EpisodeRecorder, RecordError> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|source| RecordError::Create { path: path.to_path_buf(), source })?;
    }
    EpisodeRecorder::create(path, meta)
}
