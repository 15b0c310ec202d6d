//! The pad on its own thread: polled every millisecond, its stick (after
//! the dead zone), whether any button is held, and its button presses.

use crate::worker::Worker;
use std::collections::HashSet;
use std::sync::mpsc::Receiver;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::core::PadSample;
use crate::devices::pad::{GilrsPad, NoPad, Pad, PadButton, PadEvent, PadInput, PadMapping, PadSource, ScriptedPad};

/// Where the pad's inputs come from.
pub enum PadFeed {
    /// The real pad through gilrs (hot-plug; none connected is fine).
    Auto,
    /// No pad: the keyboard stick only (and no override by pad).
    None,
    Scripted(ScriptedPad),
    /// Inputs as a test sends them.
    Channel(Receiver<PadInput>),
}

impl std::fmt::Debug for PadFeed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PadFeed::Auto => "auto",
            PadFeed::None => "none",
            PadFeed::Scripted(_) => "scripted",
            PadFeed::Channel(_) => "channel",
        })
    }
}

struct ChannelPad(Receiver<PadInput>);

impl PadSource for ChannelPad {
    fn poll(&mut self) -> Vec<PadInput> {
        self.0.try_iter().collect()
    }
}

/// Tracks which buttons are held on the way to the `Pad`.
struct Held<S> {
    inner: S,
    held: Arc<Mutex<HashSet<PadButton>>>,
}

impl<S: PadSource> PadSource for Held<S> {
    fn poll(&mut self) -> Vec<PadInput> {
        let v = self.inner.poll();
        let mut h = self.held.lock().unwrap_or_else(|e| e.into_inner());
        for i in &v {
            match i {
                PadInput::Button(b, true) => {
                    h.insert(*b);
                }
                PadInput::Button(b, false) => {
                    h.remove(b);
                }
                PadInput::Disconnected { .. } => h.clear(),
                _ => {}
            }
        }
        v
    }
}

#[derive(Clone, Debug, Default)]
pub struct PadState {
    pub sample: PadSample,
    pub name: Option<String>,
    /// Presses and plugs since the loop last looked.
    pub events: Vec<PadEvent>,
}

pub struct PadThread {
    pub shared: Arc<Mutex<PadState>>,
    _worker: Worker,
}

impl PadThread {
    /// None for `PadFeed::None` (nothing to poll).
    pub fn spawn(feed: PadFeed, mapping: PadMapping) -> Option<Self> {
        let shared = Arc::new(Mutex::new(PadState::default()));
        let s2 = shared.clone();
        let make: Box<dyn FnOnce() -> Box<dyn PadSource> + Send> = match feed {
            PadFeed::None => return None,
            PadFeed::Auto => Box::new(|| match GilrsPad::open() {
                Ok(p) => Box::new(p) as Box<dyn PadSource>,
                Err(e) => {
                    tracing::warn!("{e}");
                    Box::new(NoPad)
                }
            }),
            PadFeed::Scripted(s) => Box::new(move || Box::new(s) as Box<dyn PadSource>),
            PadFeed::Channel(rx) => Box::new(move || Box::new(ChannelPad(rx)) as Box<dyn PadSource>),
        };
        let worker = Worker::spawn("pad", move |stop| {
            super::runtime::raise_priority();
            let held = Arc::new(Mutex::new(HashSet::new()));
            let mut pad = Pad::new(Held { inner: make(), held: held.clone() }, mapping);
            while !stop.requested() {
                let events = pad.update();
                let button = !held.lock().unwrap_or_else(|e| e.into_inner()).is_empty();
                let sample = PadSample { stick: pad.state(), button, connected: pad.connected().is_some() };
                {
                    let mut st = s2.lock().unwrap_or_else(|e| e.into_inner());
                    st.sample = sample;
                    st.name = pad.connected().map(str::to_string);
                    st.events.extend(events);
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        })
        .ok()?;
        Some(Self { shared, _worker: worker })
    }
}
