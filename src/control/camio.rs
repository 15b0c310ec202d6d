//! The camera behind the session, on its own thread: a real camera
//! (nokhwa), the simulated camera of a rig that runs elsewhere (the
//! emulator's), or a recording played back. Frames are cropped to the
//! model's input, stamped on the loop's clock, and checked for freezing.

use crate::worker::{StopFlag, Worker};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::clock::Clock;
use super::rigio::SharedSim;
use crate::devices::camera::{CameraError, CameraEvent, CameraSource, FreezeCheck, centre_crop_resize};
use crate::record::EpisodeMeta;
use crate::record::reader::{EncodedFrame, EpisodeReader, Item};
use crate::rig::{EventKind, Frame};

/// How long after the loop's tick the simulated camera renders.
const LOOP_OFFSET: Duration = Duration::from_millis(1);

/// The simulated camera on a thread of its own, of a rig moved by the
/// loop or by the emulator: it copies the catheter under the lock and
/// renders outside it, so the loop never waits for a render.
pub struct SimViewCamera {
    pub sim: SharedSim,
    pub period: Duration,
    next: Instant,
    view: Option<crate::sim::SimView>,
    what: &'static str,
}

impl SimViewCamera {
    pub fn new(sim: SharedSim, fps: f64, what: &'static str) -> Self {
        Self { sim, period: Duration::from_secs_f64(1.0 / fps.max(1.0)), next: Instant::now(), view: None, what }
    }
}

impl CameraSource for SimViewCamera {
    fn next_frame(&mut self, _timeout: Duration) -> Result<Option<Frame>, CameraError> {
        std::thread::sleep(self.next.saturating_duration_since(Instant::now()));
        self.next = (self.next + self.period).max(Instant::now());
        let (catheter, time, fresh_view, moved_at) = {
            let s = self.sim.lock().unwrap_or_else(|e| e.into_inner());
            // A reset made a new rig: a new view of it (made under the lock, once).
            let fresh = self.view.as_ref().is_none_or(|v| v.seed != s.rig.seed()).then(|| s.rig.view());
            (s.rig.catheter().clone(), s.rig.time(), fresh, s.moved_at)
        };
        // Moved by the loop: render just after its next tick, so that the
        // render is done long before the tick after (the loop wakes on a
        // quiet machine; a busy neighbour delays an RT wake-up by
        // milliseconds on a virtual machine).
        if let Some(t) = moved_at {
            let now = Instant::now();
            let mut next = t + self.period + LOOP_OFFSET;
            while next <= now {
                next += self.period;
            }
            self.next = next;
        }
        if let Some(v) = fresh_view {
            self.view = Some(v);
        }
        let mut f = Frame::default();
        if let Some(v) = &mut self.view {
            v.render(&catheter, time, &mut f);
        }
        Ok(Some(f))
    }
    fn describe(&self) -> String {
        format!("simulated camera ({})", self.what)
    }
}

/// A recording's frames, at the pace they were recorded; nothing after the end.
pub struct RecordingCamera {
    path: PathBuf,
    meta: EpisodeMeta,
    frames: Vec<EncodedFrame>,
    i: usize,
    period: Duration,
    next: Instant,
}

impl RecordingCamera {
    pub fn open(path: &Path) -> Result<Self, CameraError> {
        let bad = |e: crate::record::RecordError| CameraError::Device { device: path.display().to_string(), msg: e.to_string() };
        let mut r = EpisodeReader::open(path).map_err(bad)?;
        let meta = r.meta().clone();
        let mut frames = Vec::new();
        while let Some(item) = r.next_item() {
            if let Item::Frame(f) = item.map_err(bad)? {
                frames.push(f);
            }
        }
        if frames.is_empty() {
            return Err(CameraError::Device { device: path.display().to_string(), msg: "the recording holds no camera frames".into() });
        }
        let period = Duration::from_secs_f64(1.0 / meta.fps.max(1.0));
        Ok(Self { path: path.to_path_buf(), meta, frames, i: 0, period, next: Instant::now() })
    }
}

impl CameraSource for RecordingCamera {
    fn next_frame(&mut self, timeout: Duration) -> Result<Option<Frame>, CameraError> {
        if self.i >= self.frames.len() {
            std::thread::sleep(timeout);
            return Ok(None);
        }
        std::thread::sleep(self.next.saturating_duration_since(Instant::now()));
        self.next = (self.next + self.period).max(Instant::now());
        let f = self.frames[self.i].decode(&self.path, &self.meta).map_err(|e| CameraError::Device { device: self.path.display().to_string(), msg: e.to_string() })?;
        self.i += 1;
        Ok(Some(f))
    }
    fn describe(&self) -> String {
        format!("recording {} ({} frames)", self.path.display(), self.frames.len())
    }
}

/// Repeats its first `n` frames' last picture forever (a frozen camera, for fault runs).
pub struct FreezeAfter<S> {
    pub inner: S,
    pub n: u64,
    seen: u64,
    last: Option<Frame>,
}

impl<S> FreezeAfter<S> {
    pub fn new(inner: S, n: u64) -> Self {
        Self { inner, n, seen: 0, last: None }
    }
}

impl<S: CameraSource> CameraSource for FreezeAfter<S> {
    fn next_frame(&mut self, timeout: Duration) -> Result<Option<Frame>, CameraError> {
        let f = self.inner.next_frame(timeout)?;
        self.seen += 1;
        if self.seen > self.n {
            return Ok(self.last.clone());
        }
        self.last = f.clone();
        Ok(f)
    }
    fn describe(&self) -> String {
        format!("{} (freezes after {} frames)", self.inner.describe(), self.n)
    }
}

/// The newest picture and the camera's health.
#[derive(Clone, Debug, Default)]
pub struct CameraState {
    pub frame: Option<Arc<Frame>>,
    /// When the newest new picture arrived, on the loop's clock.
    pub at: Option<Duration>,
    pub fps: f32,
    pub frozen: bool,
    pub describe: String,
    pub events: Vec<(EventKind, String)>,
}

pub type CameraOpener = Box<dyn FnOnce() -> Result<Box<dyn CameraSource>, CameraError> + Send>;

pub struct CameraThread {
    pub shared: Arc<Mutex<CameraState>>,
    _worker: Worker,
}

impl CameraThread {
    /// Opens the source on the thread (some drivers must stay on the thread
    /// that opened them); an opening error is returned here.
    pub fn spawn(open: CameraOpener, size: u32, clock: Arc<dyn Clock>) -> Result<Self, CameraError> {
        let shared = Arc::new(Mutex::new(CameraState::default()));
        let (otx, orx) = std::sync::mpsc::channel();
        let s2 = shared.clone();
        let worker = Worker::spawn("camera", move |stop| {
            let mut src = match open() {
                Ok(s) => {
                    let _ = otx.send(Ok(s.describe()));
                    s
                }
                Err(e) => {
                    let _ = otx.send(Err(e));
                    return;
                }
            };
            run(&mut *src, size, &s2, &stop, &*clock)
        })
        .map_err(|e| CameraError::Device { device: "(thread)".into(), msg: e.to_string() })?;
        match orx.recv() {
            Ok(Ok(d)) => {
                shared.lock().unwrap_or_else(|e| e.into_inner()).describe = d;
                Ok(Self { shared, _worker: worker })
            }
            Ok(Err(e)) => Err(e),
            Err(_) => Err(CameraError::Device { device: "(thread)".into(), msg: "the camera thread ended".into() }),
        }
    }
}

fn run(src: &mut dyn CameraSource, size: u32, shared: &Mutex<CameraState>, stop: &StopFlag, clock: &dyn Clock) {
    let mut check = FreezeCheck::new(Instant::now());
    let mut window: std::collections::VecDeque<Instant> = Default::default();
    while !stop.requested() {
        let got = src.next_frame(Duration::from_millis(50));
        let now = Instant::now();
        let mut st = shared.lock().unwrap_or_else(|e| e.into_inner());
        match got {
            Ok(f) => {
                let ev = check.observe(f.as_ref(), now);
                match ev {
                    Some(CameraEvent::Frozen { since }) => {
                        st.frozen = true;
                        st.events.push((EventKind::Fault, format!("camera frozen: no new picture for {} ms", since.as_millis())));
                    }
                    Some(CameraEvent::Live) => {
                        st.frozen = false;
                        st.events.push((EventKind::Info, "camera live again".into()));
                    }
                    None => {}
                }
                if let Some(f) = f {
                    // Only a new picture is a fresh frame: a repeated one ages.
                    if !check.is_frozen() && st.frame.as_ref().is_none_or(|o| o.content_hash() != f.content_hash() || o.time != f.time) {
                        let f = if f.width == size && f.height == size { f } else { centre_crop_resize(&f, size) };
                        st.frame = Some(Arc::new(f));
                        st.at = Some(clock.now());
                        window.push_back(now);
                    }
                }
            }
            Err(e) => {
                st.events.push((EventKind::Fault, format!("camera: {e}")));
                drop(st);
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
        }
        while window.front().is_some_and(|t| now.duration_since(*t) > Duration::from_secs(1)) {
            window.pop_front();
        }
        st.fps = window.len() as f32;
    }
}
