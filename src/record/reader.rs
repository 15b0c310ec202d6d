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
        let (w, h) = image::ImageReader::new(std::io::Cursor::new(&self.data)).with_guessed_format().map_err(|e| bad(e.to_string()))?.into_dimensions().map_err(|e| bad(e.to_string()))?;
        if (w, h) != (meta.camera_width, meta.camera_height) {
            return Err(RecordError::FrameSize { path: path.to_path_buf(), got_w: w, got_h: h, want_w: meta.camera_width, want_h: meta.camera_height });
        }
        Ok(())
    }

    /// Decompresses the frame, checking it has the episode's camera size.
    pub fn decode(&self, path: &Path, meta: &EpisodeMeta) -> Result<Frame, RecordError> {
        let img = image::load_from_memory(&self.data).map_err(|e| RecordError::Decode { path: path.to_path_buf(), what: "camera frame".into(), message: e.to_string() })?.into_rgb8();
        if img.width() != meta.camera_width || img.height() != meta.camera_height {
            return Err(RecordError::FrameSize { path: path.to_path_buf(), got_w: img.width(), got_h: img.height(), want_w: meta.camera_width, want_h: meta.camera_height });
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

/// What a damaged file lost while the rest of it was read: whole chunks
/// that failed their CRC or would not decompress, and single messages that
/// would not decode. Everything else is kept.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Loss {
    /// Chunks dropped whole.
    pub chunks: u64,
    /// The dropped chunks' spans of log time (ns), for an estimate of the
    /// ticks in them when the file has no statistics to count them.
    pub chunk_span_ns: u64,
    /// Messages dropped one at a time (undecodable, or on no channel).
    pub messages: u64,
    /// Of those, ticks and camera frames.
    pub ticks: u64,
    pub frames: u64,
    /// Why the first thing was dropped.
    pub first: Option<String>,
}

impl Loss {
    pub fn is_empty(&self) -> bool {
        self.chunks == 0 && self.messages == 0
    }
    fn note(&mut self, why: String) {
        self.first.get_or_insert(why);
    }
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
    /// The records of the chunk being read (a chunk is checked whole, CRC
    /// included, before any of its records is handed out).
    pending: std::collections::VecDeque<Record<'static>>,
    loss: Loss,
    /// Messages per channel id, from the file's statistics (a whole file's).
    counted: Option<BTreeMap<u16, u64>>,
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
        // Chunks come whole, to be checked (CRC included) and read one by
        // one in `chunk_records`: a damaged chunk is skipped, not the end of
        // what can be read.
        .with_emit_chunks(true)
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
        let file = crate::files::open(path).map_err(|source| RecordError::Open { path: path.to_path_buf(), source })?;
        let summary = Raw::summary(path, &file);
        let mut r = Raw {
            source: BufReader::with_capacity(1 << 20, file),
            lin: LinearReader::new_with_options(options()),
            metadata: BTreeMap::new(),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            channel_info: Vec::new(),
            footer: false,
            pending: Default::default(),
            loss: Loss::default(),
            counted: None,
        };
        if let Some(s) = summary {
            r.use_summary(s);
        }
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
                    return Err(if seen_header { RecordError::Damaged { path: path.to_path_buf(), message } } else { RecordError::Foreign { path: path.to_path_buf(), message } });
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
        self.done && (!self.raw.footer || self.damage.is_some() || !self.raw.loss.is_empty())
    }

    /// What was dropped so far (damaged chunks, undecodable messages).
    pub fn loss(&self) -> &Loss {
        &self.raw.loss
    }

    /// The messages the file's statistics count on one kind of channel.
    fn counted(&self, topic: Topic) -> Option<u64> {
        let counted = self.raw.counted.as_ref()?;
        Some(self.raw.channels.iter().filter(|(_, (t, _))| *t == topic).filter_map(|(id, _)| counted.get(id)).sum())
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
        s.loss = self.raw.loss.clone();
        // Exact from the file's statistics; without them (a crash), the
        // dropped chunks' spans at the episode's rate (a frame a tick).
        let in_chunks = (s.loss.chunk_span_ns as f64 * 1e-9 * self.meta.fps).round() as u64 + s.loss.chunks;
        s.ticks_lost = self.counted(Topic::Ticks).map_or(s.loss.ticks + in_chunks, |n| n.saturating_sub(s.ticks));
        s.frames_lost = self.counted(Topic::Camera).map_or(s.loss.frames + in_chunks, |n| n.saturating_sub(s.frames));
        s.partial = self.path.extension().is_some_and(|e| e == "partial");
        s.channels = self.raw.channel_info.clone();
        s.bytes = std::fs::metadata(&self.path).map(|m| m.len()).unwrap_or(0);
        s.outcome = super::EpisodeOutcome::from_metadata(&self.raw.metadata).unwrap_or_else(|| super::outcome_of(&self.path));
        Ok(s)
    }
}

impl Raw {
    /// Reads one record. A chunk is read whole and dropped whole if it is
    /// damaged; a message that does not decode is dropped alone; both are
    /// counted in `loss`. A damaged record outside the chunks (its length,
    /// a cut) ends what can be read: the error.
    fn step(&mut self) -> Result<Step, String> {
        loop {
            if let Some(rec) = self.pending.pop_front() {
                return Ok(self.handle(rec));
            }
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
                    if let Record::Chunk { header, data } = &rec {
                        match chunk_records(header, data) {
                            Ok(records) => self.pending.extend(records),
                            Err(e) => {
                                self.loss.chunks += 1;
                                self.loss.chunk_span_ns += header.message_end_time.saturating_sub(header.message_start_time);
                                self.loss.note(format!("a chunk was dropped: {e}"));
                            }
                        }
                        continue;
                    }
                    // One record at a time, as `open` reads the metadata.
                    let rec = rec.into_owned();
                    return Ok(self.handle(rec));
                }
            }
        }
    }

    /// Registers a channel (once: the summary and the chunks both define it).
    fn channel(&mut self, id: u16, topic: String, schema: String, encoding: String) {
        if self.channels.contains_key(&id) {
            return;
        }
        let kind = match topic.as_str() {
            TOPIC_CAMERA => Topic::Camera,
            TOPIC_TICKS => Topic::Ticks,
            TOPIC_EVENTS => Topic::Events,
            _ => Topic::Other,
        };
        self.channel_info.push(ChannelInfo { topic, schema, encoding, messages: 0 });
        self.channels.insert(id, (kind, self.channel_info.len() - 1));
    }

    /// A closed file's summary, read before its data: every channel is then
    /// known even if the chunk that first defined it is damaged, and the
    /// statistics count what should be there. A file still being written
    /// (`.partial`) has none and is not mapped.
    fn summary(path: &Path, file: &File) -> Option<mcap::Summary> {
        if path.extension().is_some_and(|e| e == "partial") {
            return None;
        }
        // SAFETY: a closed recording is not written again; were it changed
        // under the map, what is read is bytes of a file, checked by the
        // parser like any others.
        let map = unsafe { memmap2::Mmap::map(file) }.ok()?;
        mcap::Summary::read(&map).ok().flatten()
    }

    fn use_summary(&mut self, summary: mcap::Summary) {
        let mut channels: Vec<_> = summary.channels.values().collect();
        channels.sort_by_key(|c| c.id);
        for c in channels {
            let schema = c.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
            self.channel(c.id, c.topic.clone(), schema, c.message_encoding.clone());
        }
        self.counted = summary.stats.map(|st| st.channel_message_counts);
    }

    /// One record's meaning. Our own messages that do not decode are
    /// dropped and counted.
    fn handle(&mut self, rec: Record<'static>) -> Step {
        match rec {
            Record::Footer(_) => {
                self.footer = true;
                Step::Nothing
            }
            Record::Metadata(m) => {
                self.metadata.insert(m.name, m.metadata);
                Step::Nothing
            }
            Record::Statistics(st) => {
                self.counted = Some(st.channel_message_counts);
                Step::Nothing
            }
            Record::Schema { header, .. } => {
                self.schemas.insert(header.id, header.name);
                Step::Nothing
            }
            Record::Channel(c) => {
                let schema = self.schemas.get(&c.schema_id).cloned().unwrap_or_default();
                self.channel(c.id, c.topic, schema, c.message_encoding);
                Step::Nothing
            }
            Record::Message { header, data } => {
                let Some(&(topic, idx)) = self.channels.get(&header.channel_id) else {
                    self.loss.messages += 1;
                    self.loss.note(format!("a message on channel {} that was never defined was dropped", header.channel_id));
                    return Step::Nothing;
                };
                self.channel_info[idx].messages += 1;
                let time = Timestamp { monotonic_ns: header.publish_time, wall_ns: header.log_time };
                match decode(topic, time, &data) {
                    Ok(s) => s,
                    Err(e) => {
                        self.loss.messages += 1;
                        match topic {
                            Topic::Ticks => self.loss.ticks += 1,
                            Topic::Camera => self.loss.frames += 1,
                            _ => {}
                        }
                        self.loss.note(e);
                        Step::Nothing
                    }
                }
            }
            _ => Step::Nothing,
        }
    }
}

/// The records of one chunk, checked whole before any is handed out: its
/// sizes bounded, decompressed, its CRC matched, each record's length
/// bounded. (mcap's own chunk reader trusts a chunk's sizes and reserves
/// them whole: a damaged size aborted the process.)
fn chunk_records(header: &mcap::records::ChunkHeader, data: &[u8]) -> Result<Vec<Record<'static>>, String> {
    // No real chunk compresses 256-fold; none is over a GiB.
    let plausible = (data.len() as u64).saturating_mul(256).saturating_add(1 << 20).min(1 << 30);
    if header.uncompressed_size > plausible {
        return Err(format!("its header claims {} bytes uncompressed from {} (damaged)", header.uncompressed_size, data.len()));
    }
    let size = header.uncompressed_size as usize;
    let bytes = match header.compression.as_str() {
        "" => data.to_vec(),
        "zstd" => zstd::bulk::decompress(data, size).map_err(|e| format!("it does not decompress: {e}"))?,
        other => return Err(format!("its compression `{other}` is not one cathnav writes")),
    };
    if bytes.len() != size {
        return Err(format!("it holds {} bytes where its header says {size}", bytes.len()));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&bytes) != header.uncompressed_crc {
        return Err("it fails its CRC".into());
    }
    let opts = LinearReaderOptions::default().with_skip_start_magic(true).with_skip_end_magic(true).with_record_length_limit(1 << 30);
    let mut lin = LinearReader::new_with_options(opts);
    let mut rest = &bytes[..];
    let mut out = Vec::new();
    while let Some(ev) = lin.next_event() {
        match ev.map_err(|e| e.to_string())? {
            LinearReadEvent::ReadRequest(need) => {
                let n = need.min(rest.len());
                lin.insert(n).copy_from_slice(&rest[..n]);
                lin.notify_read(n);
                rest = &rest[n..];
            }
            LinearReadEvent::Record { data, opcode } => out.push(mcap::parse_record(opcode, data).map_err(|e| e.to_string())?.into_owned()),
        }
    }
    Ok(out)
}

/// One of our messages, decoded; the error says which kind failed.
fn decode(topic: Topic, time: Timestamp, data: &[u8]) -> Result<Step, String> {
    let bad = |what: &str, e: String| format!("a {what} message cannot be decoded and was dropped: {e}");
    Ok(match topic {
        Topic::Camera => {
            let m: CompressedImageJson = serde_json::from_slice(data).map_err(|e| bad("camera", e.to_string()))?;
            let bytes = base64::engine::general_purpose::STANDARD.decode(m.data.as_bytes()).map_err(|e| bad("camera", e.to_string()))?;
            Step::Item(Item::Frame(EncodedFrame { time, format: m.format.into_owned(), data: bytes }))
        }
        Topic::Ticks => {
            let t: TickRecord = serde_json::from_slice(data).map_err(|e| bad("tick", e.to_string()))?;
            // Bounded when read: a stick or command past 1.5 (the loop's own
            // limit for a policy) or a position that is not a number is a
            // damaged tick, not one to train on or replay at full speed.
            let sticks = t.joystick.to_array().into_iter().chain(t.commanded.to_array());
            let positions = [t.positions.translation_mm, t.positions.rotation_deg, t.positions.knob_deg];
            if !sticks.into_iter().all(|v| v.is_finite() && v.abs() <= 1.5) || !positions.iter().all(|v| v.is_finite()) {
                return Err(bad("tick", format!("tick {} holds a stick or command past full deflection, or a position that is not a number", t.tick)));
            }
            Step::Item(Item::Tick(t))
        }
        Topic::Events => Step::Item(Item::Event(serde_json::from_slice(data).map_err(|e| bad("event", e.to_string()))?)),
        Topic::Other => Step::Nothing,
    })
}

/// Checks that a recording is whole without decoding it: closed (not
/// `.partial`, its footer there) and its data section matching the CRC
/// written at its end, so no chunk was cut or changed. One pass over the
/// bytes with no decompression: cheap enough to screen a dataset before it
/// is used. The error says what is wrong.
pub fn check_whole(path: &Path) -> Result<(), String> {
    if path.extension().is_some_and(|e| e == "partial") {
        return Err("never closed (still .partial): a crash or a recording in progress".into());
    }
    let file = crate::files::open(path).map_err(|e| e.to_string())?;
    let mut source = BufReader::with_capacity(1 << 20, file);
    let opts = LinearReaderOptions::default().with_emit_chunks(true).with_validate_data_section_crc(true).with_record_length_limit(1 << 30);
    let mut lin = LinearReader::new_with_options(opts);
    let mut footer = false;
    while let Some(ev) = lin.next_event() {
        match ev {
            Ok(LinearReadEvent::ReadRequest(need)) => {
                let n = loop {
                    match source.read(lin.insert(need)) {
                        Ok(n) => break n,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                        Err(e) => return Err(e.to_string()),
                    }
                };
                lin.notify_read(n);
            }
            Ok(LinearReadEvent::Record { opcode, .. }) => footer |= opcode == mcap::records::op::FOOTER,
            Err(mcap::McapError::BadDataCrc { .. }) => return Err("its data fails the CRC written at its end (a chunk was changed on disk)".into()),
            Err(mcap::McapError::UnexpectedEof | mcap::McapError::UnexpectedEoc) => return Err("cut short: it ends in the middle of a record (a crash, or a copy that stopped)".into()),
            Err(e) => return Err(format!("damaged: {e}")),
        }
    }
    if !footer {
        return Err("cut short (no footer): the recording was not closed".into());
    }
    Ok(())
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
    /// What was dropped, and the ticks lost with it (exact where the file
    /// has its statistics, else estimated from the dropped chunks' spans).
    pub loss: Loss,
    pub ticks_lost: u64,
    pub frames_lost: u64,
    pub channels: Vec<ChannelInfo>,
    pub bytes: u64,
    /// The operator's mark (the outcome record, or an old sidecar).
    pub outcome: super::EpisodeOutcome,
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
    let closed = copy_with(path, out, |_| Ok(()))?;
    EpisodeReader::open(&closed)?.summarize()
}

/// Copies what can be read from `path` to a new, closed `out`, its outcome
/// record kept; `last` writes more before the copy is closed.
pub fn copy_with(path: &Path, out: &Path, last: impl FnOnce(&mut super::EpisodeRecorder) -> Result<(), RecordError>) -> Result<PathBuf, RecordError> {
    let mut r = EpisodeReader::open(path)?;
    let mut rec = super::EpisodeRecorder::create(out, r.meta.clone())?;
    while let Some(i) = r.next_item() {
        match i? {
            Item::Frame(f) => rec.writer().write_encoded(f.time, &f.format, &f.data)?,
            Item::Tick(t) => rec.write_tick(&t)?,
            Item::Event(e) => rec.write_event(&e)?,
        }
    }
    if let Some(o) = super::EpisodeOutcome::from_metadata(r.metadata()) {
        rec.writer().write_outcome(o)?;
    }
    last(&mut rec)?;
    rec.close()
}

/// The outcome record of a closed recording, found through its summary's
/// metadata index (none for a file without a summary).
pub fn indexed_outcome(path: &Path) -> Option<super::EpisodeOutcome> {
    let file = crate::files::open(path).ok()?;
    if path.extension().is_some_and(|e| e == "partial") {
        return None;
    }
    // SAFETY: as in `EpisodeReader::summary`: a closed recording read as bytes.
    let map = unsafe { memmap2::Mmap::map(&file) }.ok()?;
    let summary = mcap::Summary::read(&map).ok().flatten()?;
    // The last record wins: a file marked twice keeps its newest mark.
    let index = summary.metadata_indexes.iter().rev().find(|m| m.name == super::OUTCOME_METADATA)?;
    let m = mcap::read::metadata(&map, index).ok()?;
    m.metadata.get("outcome").and_then(|w| super::EpisodeOutcome::from_word(w))
}
