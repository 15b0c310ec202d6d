//! The recorder on its own thread: one episode at a time, frames, tick
//! records and events as the loop publishes them. A write error (a full
//! disk) stops the recording with an event; the loop is never held up.

use std::io::{self, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use crate::record::writer::{EpisodeRecorder, EpisodeWriter};
use crate::record::{EpisodeMeta, RecordError};
use crate::rig::{Event, EventKind, Frame, TickRecord, Timestamp};

pub enum RecMsg {
    Open { path: PathBuf, meta: EpisodeMeta },
    Frame(Arc<Frame>),
    Tick(TickRecord),
    Event(Event),
    Close { note: Option<String> },
}

/// What the loop shows of the recorder.
#[derive(Clone, Debug, Default)]
pub struct RecorderState {
    pub open: Option<PathBuf>,
    pub closed: u32,
    pub last: Option<PathBuf>,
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
    tx: Sender<RecMsg>,
    pub shared: Arc<Mutex<RecorderState>>,
    handle: Option<JoinHandle<()>>,
}

impl RecorderThread {
    /// `full_after`: write into a sink that fails after that many bytes (fault runs).
    pub fn spawn(full_after: Option<u64>) -> Self {
        let (tx, rx) = mpsc::channel();
        let shared = Arc::new(Mutex::new(RecorderState::default()));
        let s2 = shared.clone();
        let handle = std::thread::Builder::new().name("recorder".into()).spawn(move || run(rx, &s2, full_after)).ok();
        Self { tx, shared, handle }
    }

    pub fn send(&self, m: RecMsg) {
        let _ = self.tx.send(m);
    }
}

impl Drop for RecorderThread {
    fn drop(&mut self) {
        let _ = self.tx.send(RecMsg::Close { note: Some("the session ended".into()) });
        let (tx, _) = mpsc::channel();
        drop(std::mem::replace(&mut self.tx, tx));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn lock(s: &Mutex<RecorderState>) -> std::sync::MutexGuard<'_, RecorderState> {
    s.lock().unwrap_or_else(|e| e.into_inner())
}

fn run(rx: Receiver<RecMsg>, shared: &Mutex<RecorderState>, full_after: Option<u64>) {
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
    while let Ok(m) = rx.recv() {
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
            RecMsg::Close { note } => {
                let Some(mut o) = open.take() else { continue };
                if let Some(n) = note {
                    let _ = o.event(&Event::new(last_time, EventKind::Recording, n));
                }
                let r = o.close();
                let mut st = lock(shared);
                st.open = None;
                match r {
                    Ok(p) => {
                        st.closed += 1;
                        st.events.push((EventKind::Recording, format!("recording closed: {}", p.display())));
                        st.last = Some(p);
                    }
                    Err(e) => {
                        st.failed = true;
                        st.events.push((EventKind::Recording, format!("recording could not be closed: {e}")));
                    }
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
