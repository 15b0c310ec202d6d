//! Reads an episode back, streaming from disk one chunk at a time. A file
//! that a crash cut short (no summary, no footer, a half-written chunk) is
//! read up to its last whole chunk; chunks are checked against their CRCs
//! before any of their messages is handed out.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use base64::Engine;
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use super::writer::CompressedImageJson;
use super::{EpisodeMeta, METADATA_NAME, RecordError, TOPIC_CAMERA, TOPIC_EVENTS, TOPIC_TICKS};
use crate::rig::{Event, Frame, TickRecord, Timestamp};

/// A camera frame as stored: compressed bytes and their format.
#[derive(Clone, Debug, PartialEq)]
pub struct EncodedFrame {
    pub time: Timestamp,
    /// `jpeg` or `png`.
    pub format: String,
    pub data: Vec<u8>,
}

impl EncodedFrame {
    /// Checks the frame's size from its header alone (cheap: no decoding).
    pub fn check_size(&self, path: &Path, meta: &EpisodeMeta) -> Result<(), RecordError> {
        let bad = |message: String| RecordError::Decode { path: path.to_path_buf(), what: "camera frame".into(), message };
        let (w, h) = image::ImageReader::new(std::io::Cursor::new(&self.data))
            .with_guessed_format()
            .map_err(|e| bad(e.to_string()))?
            .into_dimensions()
            .map_err(|e| bad(e.to_string()))?;
        if (w, h) != (meta.camera_width, meta.camera_height) {
            return Err(RecordError::FrameSize { path: path.to_path_buf(), got_w: w, got_h: h, want_w: meta.camera_width, want_h: meta.camera_height });
        }
        Ok(())
    }

    /// Decompresses the frame, checking it has the episode's camera size.
    pub fn decode(&self, path: &Path, meta: &EpisodeMeta) -> Result<Frame, RecordError> {
        let img = image::load_from_memory(&self.data)
            .map_err(|e| RecordError::Decode { path: path.to_path_buf(), what: "camera frame".into(), message: e.to_string() })?
            .into_rgb8();
        if img.width() != meta.camera_width || img.height() != meta.camera_height {
            return Err(RecordError::FrameSize {
                path: path.to_path_buf(),
                got_w: img.width(),
                got_h: img.height(),
                want_w: meta.camera_width,
                want_h: meta.camera_height,
            });
        }
        Ok(Frame { width: img.width(), height: img.height(), rgb: img.into_raw(), time: self.time })
    }
}

/// One message of an episode, in file order (a tick's frame comes before it).
#[derive(Clone, Debug, PartialEq)]
pub enum Item {
    Frame(EncodedFrame),
    Tick(TickRecord),
    Event(Event),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Topic {
    Camera,
    Ticks,
    Events,
    Other,
}

/// A channel as found in the file.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelInfo {
    pub topic: String,
    pub schema: String,
    pub encoding: String,
    pub messages: u64,
}

/// The MCAP records of a file, one at a time.
struct Raw {
    source: BufReader<File>,
    lin: LinearReader,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, (Topic, usize)>,
    channel_info: Vec<ChannelInfo>,
    footer: bool,
}

/// Streams the messages of one recording.
pub struct EpisodeReader {
    path: PathBuf,
    raw: Raw,
    meta: EpisodeMeta,
    done: bool,
    damage: Option<String>,
}

fn options() -> LinearReaderOptions {
    LinearReaderOptions::default()
        .with_prevalidate_chunk_crcs(true)
        .with_validate_chunk_crcs(true)
        // A foreign file's garbage "length" must not allocate gigabytes.
        .with_record_length_limit(1 << 30)
}

enum Step {
    Item(Item),
    Nothing,
    End,
}

impl EpisodeReader {
    /// Opens a recording and reads its metadata.
    pub fn open(path: &Path) -> Result<Self, RecordError> {
        let file = File::open(path).map_err(|source| RecordError::Open { path: path.to_path_buf(), source })?;
        let mut r = Raw {
            source: BufReader::with_capacity(1 << 20, file),
            lin: LinearReader::new_with_options(options()),
            metadata: BTreeMap::new(),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            channel_info: Vec::new(),
            footer: false,
        };
        let mut seen_header = false;
        loop {
            match r.step() {
                Ok(Step::Nothing) => {
                    if let Some(m) = r.metadata.get(METADATA_NAME) {
                        let meta = EpisodeMeta::from_map(path, m)?;
                        return Ok(Self { path: path.to_path_buf(), raw: r, meta, done: false, damage: None });
                    }
                    seen_header = true;
                }
                Ok(Step::Item(_)) | Ok(Step::End) => {
                    return Err(RecordError::MissingMetadata { path: path.to_path_buf(), missing: format!("no '{METADATA_NAME}' record before the data") });
                }
                Err(message) => {
                    return Err(if seen_header {
                        RecordError::Damaged { path: path.to_path_buf(), message }
                    } else {
                        RecordError::Foreign { path: path.to_path_buf(), message }
                    });
                }
            }
        }
    }

    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// True once the whole file was read and it lacked its summary and footer
    /// (a crash), or had a damaged chunk or end (a cut in its last bytes,
    /// after the footer, loses nothing but leaves a file others refuse).
    pub fn recovered(&self) -> bool {
        self.done && (!self.raw.footer || self.damage.is_some())
    }

    /// Every metadata record seen so far (name -> map).
    pub fn metadata(&self) -> &BTreeMap<String, BTreeMap<String, String>> {
        &self.raw.metadata
    }

    pub fn channels(&self) -> &[ChannelInfo] {
        &self.raw.channel_info
    }

    /// What ended the readable part of a damaged file.
    pub fn damage(&self) -> Option<&str> {
        self.damage.as_deref()
    }

    /// The next message, or None at the end of what can be read.
    pub fn next_item(&mut self) -> Option<Result<Item, RecordError>> {
        loop {
            if self.done {
                return None;
            }
            match self.raw.step() {
                Ok(Step::Item(i)) => return Some(Ok(i)),
                Ok(Step::Nothing) => {}
                Ok(Step::End) => self.done = true,
                Err(m) => {
                    // Everything before the first unreadable record is kept.
                    self.damage = Some(m);
                    self.done = true;
                }
            }
        }
    }

    /// Reads to the end, summing up.
    pub fn summarize(mut self) -> Result<RecordingSummary, RecordError> {
        let mut s = RecordingSummary { path: self.path.clone(), meta: Some(self.meta.clone()), ..Default::default() };
        let mut first: Option<u64> = None;
        while let Some(item) = self.next_item() {
            match item? {
                Item::Frame(_) => s.frames += 1,
                Item::Tick(t) => {
                    s.ticks += 1;
                    first.get_or_insert(t.time.monotonic_ns);
                    s.duration_s = (t.time.monotonic_ns - first.unwrap_or(0).min(t.time.monotonic_ns)) as f64 * 1e-9;
                    if t.intervention {
                        s.interventions += 1;
                    }
                }
                Item::Event(_) => s.events += 1,
            }
        }
        s.recovered = self.recovered();
        s.damage = self.damage.clone();
        s.partial = self.path.extension().is_some_and(|e| e == "partial");
        s.channels = self.raw.channel_info.clone();
        s.bytes = std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0);
        Ok(s)
    }
}

impl Raw {
    /// Reads one record. Decode errors of our own messages are errors of
    /// the file, reported as damage.
    fn step(&mut self) -> Result<Step, String> {
        loop {
            let ev = match self.lin.next_event() {
                None => return Ok(Step::End),
                Some(Err(e)) => return Err(e.to_string()),
                Some(Ok(ev)) => ev,
            };
            match ev {
                LinearReadEvent::ReadRequest(need) => {
                    let read = loop {
                        match self.source.read(self.lin.insert(need)) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(e) => return Err(e.to_string()),
                        }
                    };
                    self.lin.notify_read(read);
                }
                LinearReadEvent::Record { data, opcode } => {
                    let rec = mcap::parse_record(opcode, data).map_err(|e| e.to_string())?;
                    return Ok(match rec {
                        Record::Footer(_) => {
                            self.footer = true;
                            Step::Nothing
                        }
                        Record::Metadata(m) => {
                            self.metadata.insert(m.name, m.metadata);
                            Step::Nothing
                        }
                        Record::Schema { header, .. } => {
                            self.schemas.insert(header.id, header.name);
                            Step::Nothing
                        }
                        Record::Channel(c) => {
                            if !self.channels.contains_key(&c.id) {
                                let topic = match c.topic.as_str() {
                                    TOPIC_CAMERA => Topic::Camera,
                                    TOPIC_TICKS => Topic::Ticks,
                                    TOPIC_EVENTS => Topic::Events,
                                    _ => Topic::Other,
                                };
                                let schema = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                                self.channel_info.push(ChannelInfo { topic: c.topic, schema, encoding: c.message_encoding, messages: 0 });
                                self.channels.insert(c.id, (topic, self.channel_info.len() - 1));
                            }
                            Step::Nothing
                        }
                        Record::Message { header, data } => {
                            let Some(&(topic, idx)) = self.channels.get(&header.channel_id) else {
                                return Err(format!("a message on channel {} that was never defined", header.channel_id));
                            };
                            self.channel_info[idx].messages += 1;
                            let time = Timestamp { monotonic_ns: header.publish_time, wall_ns: header.log_time };
                            let bad = |what: &str, e: String| format!("a {what} message cannot be decoded: {e}");
                            match topic {
                                Topic::Camera => {
                                    let m: CompressedImageJson = serde_json::from_slice(&data).map_err(|e| bad("camera", e.to_string()))?;
                                    let bytes = base64::engine::general_purpose::STANDARD.decode(m.data.as_bytes()).map_err(|e| bad("camera", e.to_string()))?;
                                    Step::Item(Item::Frame(EncodedFrame { time, format: m.format.into_owned(), data: bytes }))
                                }
                                Topic::Ticks => Step::Item(Item::Tick(serde_json::from_slice(&data).map_err(|e| bad("tick", e.to_string()))?)),
                                Topic::Events => Step::Item(Item::Event(serde_json::from_slice(&data).map_err(|e| bad("event", e.to_string()))?)),
                                Topic::Other => Step::Nothing,
                            }
                        }
                        _ => Step::Nothing,
                    });
                }
            }
        }
    }

}

/// What `cathnav inspect` prints about one recording.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RecordingSummary {
    pub path: PathBuf,
    pub meta: Option<EpisodeMeta>,
    pub frames: u64,
    pub ticks: u64,
    pub events: u64,
    pub interventions: u64,
    /// From the first tick to the last.
    pub duration_s: f64,
    /// The file lacked its summary (a crash) or had a damaged chunk.
    pub recovered: bool,
    pub damage: Option<String>,
    /// The file still has its `.partial` name: it was never closed.
    pub partial: bool,
    pub channels: Vec<ChannelInfo>,
    pub bytes: u64,
}

/// Reads every message of a recording into memory (fine for one episode).
pub fn read_all(path: &Path) -> Result<(EpisodeMeta, Vec<Item>, bool), RecordError> {
    let mut r = EpisodeReader::open(path)?;
    let mut items = Vec::new();
    while let Some(i) = r.next_item() {
        items.push(i?);
    }
    Ok((r.meta.clone(), items, r.recovered()))
}

/// Writes a whole copy of what can be read from `path` to `out`, closing it
/// properly. Returns the summary of the copy.
pub fn repair(path: &Path, out: &Path) -> Result<RecordingSummary, RecordError> {
    let mut r = EpisodeReader::open(path)?;
    let mut rec = super::EpisodeRecorder::create(out, r.meta.clone())?;
    while let Some(i) = r.next_item() {
        match i? {
            Item::Frame(f) => rec.writer().write_encoded(f.time, &f.format, &f.data)?,
            Item::Tick(t) => rec.write_tick(&t)?,
            Item::Event(e) => rec.write_event(&e)?,
        }
    }
    let closed = rec.close()?;
    EpisodeReader::open(&closed)?.summarize()
}
