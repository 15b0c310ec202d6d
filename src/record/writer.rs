//! Writes one episode to MCAP: chunks of at most about a second, zstd, CRCs.
//! A file being written has the suffix `.partial`; closing it finishes the
//! summary, fsyncs, renames it into place and fsyncs the folder, so a closed
//! episode is never lost and an open one loses at most its open chunk.

use std::borrow::Cow;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::{Path, PathBuf};

use base64::Engine;
use serde::{Deserialize, Serialize};

use super::{CHUNK_NS, EpisodeMeta, ImageFormat, METADATA_NAME, PROFILE, RecordError, TOPIC_CAMERA, TOPIC_EVENTS, TOPIC_TICKS};
use crate::rig::{Event, EventKind, Frame, TickRecord, Timestamp};

/// Where the bytes go: any `Write + Seek`. The MCAP writer flushes its sink
/// after each finished chunk, so a sink whose `flush` fsyncs makes every
/// closed chunk durable.
pub trait Sink: Write + Seek {}
impl<T: Write + Seek> Sink for T {}

/// A buffered file whose `flush` hands the bytes to the operating system
/// (which keeps them through a crash of this process) and, with `fsync`,
/// also to the disk (which keeps them through a power cut).
pub struct DurableFile(BufWriter<File>, bool);

impl DurableFile {
    pub fn new(file: File, fsync: bool) -> Self {
        Self(BufWriter::with_capacity(1 << 20, file), fsync)
    }
    pub fn into_file(self) -> std::io::Result<File> {
        self.0.into_inner().map_err(|e| e.into_error())
    }
}

impl Write for DurableFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.write(buf)
    }
    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        self.0.write_all(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.0.flush()?;
        if self.1 { self.0.get_ref().sync_data() } else { Ok(()) }
    }
}

impl Seek for DurableFile {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.0.seek(pos)
    }
    fn stream_position(&mut self) -> std::io::Result<u64> {
        self.0.stream_position()
    }
}

/// foxglove.CompressedImage's JSON schema (from the foxglove SDK).
pub const COMPRESSED_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","description":"A compressed image","type":"object","properties":{"timestamp":{"type":"object","title":"time","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}},"description":"Timestamp of image"},"frame_id":{"type":"string","description":"Frame of reference for the image."},"data":{"type":"string","contentEncoding":"base64","description":"Compressed image data"},"format":{"type":"string","description":"Image format: jpeg or png"}}}"#;

pub const TICK_SCHEMA: &str = r##"{"title":"cathnav.TickRecord","type":"object","properties":{"tick":{"type":"integer"},"time":{"type":"object","properties":{"monotonic_ns":{"type":"integer"},"wall_ns":{"type":"integer"}}},"joystick":{"$ref":"#/$defs/state"},"commanded":{"$ref":"#/$defs/state"},"mode":{"enum":["manual","autonomous","replay","stopped"]},"source":{"enum":["operator","expert","policy","replay","none"]},"intervention":{"type":"boolean"},"positions":{"type":"object","properties":{"translation_mm":{"type":"number"},"rotation_deg":{"type":"number"},"knob_deg":{"type":"number"}}},"plan":{"type":"object","properties":{"proposal_tick":{"type":"integer"},"entry":{"type":"integer"},"ensembled":{"type":"integer"}}}},"$defs":{"state":{"type":"object","properties":{"translation":{"type":"number"},"rotation":{"type":"number"},"knob":{"type":"number"}}}}}"##;

pub const EVENT_SCHEMA: &str = r#"{"title":"cathnav.Event","type":"object","properties":{"time":{"type":"object","properties":{"monotonic_ns":{"type":"integer"},"wall_ns":{"type":"integer"}}},"kind":{"enum":["info","warning","fault","mode_change","intervention","goal_reached","recording"]},"text":{"type":"string"}}}"#;

#[derive(Serialize, Deserialize)]
pub(crate) struct FoxgloveTime {
    pub sec: u64,
    pub nsec: u32,
}

#[derive(Serialize, Deserialize)]
pub(crate) struct CompressedImageJson<'a> {
    pub timestamp: FoxgloveTime,
    pub frame_id: Cow<'a, str>,
    pub data: Cow<'a, str>,
    pub format: Cow<'a, str>,
}

thread_local! {
    // One TurboJPEG compressor per recording thread: creating one per frame
    // costs more than encoding a small frame.
    static JPEG: std::cell::RefCell<Option<turbojpeg::Compressor>> = const { std::cell::RefCell::new(None) };
}

/// Compresses a frame as the recording stores it. JPEG uses libjpeg-turbo
/// (SIMD, 4:2:0 as cameras send it): it keeps up with 1080p at 30 fps on one
/// core, where the pure-Rust encoders manage about 20.
pub fn encode_frame(frame: &Frame, format: ImageFormat, out: &mut Vec<u8>) -> Result<(), String> {
    out.clear();
    match format {
        ImageFormat::Jpeg { quality } => {
            let (w, h) = (frame.width as usize, frame.height as usize);
            if frame.rgb.len() != w * h * 3 || w == 0 || h == 0 || w > 65_500 || h > 65_500 {
                return Err(format!("a {}x{} frame cannot be stored as JPEG; use --image-format png", frame.width, frame.height));
            }
            let image = turbojpeg::Image { pixels: frame.rgb.as_slice(), width: w, pitch: w * 3, height: h, format: turbojpeg::PixelFormat::RGB };
            JPEG.with(|cell| {
                let mut slot = cell.borrow_mut();
                if slot.is_none() {
                    let mut c = turbojpeg::Compressor::new().map_err(|e| format!("cannot start the JPEG encoder: {e}"))?;
                    c.set_subsamp(turbojpeg::Subsamp::Sub2x2);
                    *slot = Some(c);
                }
                let Some(c) = slot.as_mut() else { return Err("no JPEG encoder".to_string()) };
                c.set_quality(i32::from(quality.clamp(1, 100)));
                let len = c.buf_len(w, h).map_err(|e| e.to_string())?;
                out.resize(len, 0);
                let n = c.compress_to_slice(image, out).map_err(|e| e.to_string())?;
                out.truncate(n);
                Ok(())
            })
        }
        ImageFormat::Png => {
            use image::ImageEncoder;
            image::codecs::png::PngEncoder::new_with_quality(&mut *out, image::codecs::png::CompressionType::Fast, image::codecs::png::FilterType::Adaptive)
                .write_image(&frame.rgb, frame.width, frame.height, image::ExtendedColorType::Rgb8)
                .map_err(|e| e.to_string())
        }
    }
}

/// Writes one episode into any sink. On the first write error it stops: the
/// error is returned, every later call returns `Stopped`, nothing panics.
pub struct EpisodeWriter<W: Sink> {
    mcap: Option<mcap::Writer<W>>,
    path: PathBuf,
    meta: EpisodeMeta,
    camera: u16,
    ticks: u16,
    events: u16,
    chunk_start_ns: Option<u64>,
    failed: Option<(Timestamp, String)>,
    last_time: Timestamp,
    image: Vec<u8>,
    json: Vec<u8>,
    b64: String,
    seq: u32,
    pub frames_written: u64,
    pub ticks_written: u64,
}

impl<W: Sink> EpisodeWriter<W> {
    /// Starts a recording: header, metadata and channels, flushed at once so
    /// even an episode killed in its first second says what it was.
    /// `path` only names the recording in errors.
    pub fn new(sink: W, path: &Path, meta: EpisodeMeta) -> Result<Self, RecordError> {
        let err = |e: mcap::McapError| RecordError::Write { path: path.to_path_buf(), message: err_text(&e) };
        let opts = mcap::WriteOptions::new()
            .profile(PROFILE)
            .library(format!("cathnav {}", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            // The one-second rule closes chunks; this is only a ceiling.
            .chunk_size(Some(256 * 1024 * 1024))
            .calculate_chunk_crcs(true)
            // One thread: the recorder must keep up on one core, beside the rest.
            .compression_threads(0);
        let mut w = opts.create(sink).map_err(err)?;
        let metadata = mcap::records::Metadata { name: METADATA_NAME.into(), metadata: meta.to_map() };
        w.write_metadata(&metadata).map_err(err)?;
        let img = w.add_schema("foxglove.CompressedImage", "jsonschema", COMPRESSED_IMAGE_SCHEMA.as_bytes()).map_err(err)?;
        let tick = w.add_schema("cathnav.TickRecord", "jsonschema", TICK_SCHEMA.as_bytes()).map_err(err)?;
        let ev = w.add_schema("cathnav.Event", "jsonschema", EVENT_SCHEMA.as_bytes()).map_err(err)?;
        let none = Default::default();
        let camera = w.add_channel(img, TOPIC_CAMERA, "json", &none).map_err(err)?;
        let ticks = w.add_channel(tick, TOPIC_TICKS, "json", &none).map_err(err)?;
        let events = w.add_channel(ev, TOPIC_EVENTS, "json", &none).map_err(err)?;
        w.flush().map_err(err)?;
        Ok(Self {
            mcap: Some(w),
            path: path.to_path_buf(),
            meta,
            camera,
            ticks,
            events,
            chunk_start_ns: None,
            failed: None,
            last_time: Timestamp::default(),
            image: Vec::new(),
            json: Vec::new(),
            b64: String::new(),
            seq: 0,
            frames_written: 0,
            ticks_written: 0,
        })
    }

    pub fn meta(&self) -> &EpisodeMeta {
        &self.meta
    }

    /// The event to log when the recording stopped on an error.
    pub fn stop_event(&self) -> Option<Event> {
        self.failed.as_ref().map(|(t, m)| Event::new(*t, EventKind::Recording, format!("recording {} stopped: {m}", self.path.display())))
    }

    pub fn is_stopped(&self) -> bool {
        self.failed.is_some()
    }

    fn fail(&mut self, message: String) -> RecordError {
        self.failed = Some((self.last_time, message.clone()));
        // Dropping the writer tries to finish the file; its errors are moot.
        self.mcap = None;
        RecordError::Write { path: self.path.clone(), message }
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<W>, RecordError> {
        if let Some((_, m)) = &self.failed {
            return Err(RecordError::Stopped { path: self.path.clone(), message: m.clone() });
        }
        match self.mcap.as_mut() {
            Some(w) => Ok(w),
            None => Err(RecordError::Stopped { path: self.path.clone(), message: "the recording is closed".into() }),
        }
    }

    /// Closes the open chunk once it holds a second, and makes it durable.
    fn rotate(&mut self, t: Timestamp) -> Result<(), RecordError> {
        self.last_time = t;
        let start = *self.chunk_start_ns.get_or_insert(t.monotonic_ns);
        if t.monotonic_ns.saturating_sub(start) >= CHUNK_NS {
            self.chunk_start_ns = Some(t.monotonic_ns);
            if let Err(e) = self.writer()?.flush() {
                return Err(self.fail(err_text(&e)));
            }
        }
        Ok(())
    }

    fn put(&mut self, channel: u16, t: Timestamp) -> Result<(), RecordError> {
        self.seq = self.seq.wrapping_add(1);
        let header = mcap::records::MessageHeader { channel_id: channel, sequence: self.seq, log_time: t.wall_ns, publish_time: t.monotonic_ns };
        let json = std::mem::take(&mut self.json);
        let r = self.writer()?.write_to_known_channel(&header, &json);
        self.json = json;
        r.map_err(|e| self.fail(err_text(&e)))
    }

    /// Compresses and writes a camera frame (its time is `frame.time`).
    pub fn write_frame(&mut self, frame: &Frame) -> Result<(), RecordError> {
        self.writer()?;
        if frame.width != self.meta.camera_width || frame.height != self.meta.camera_height || frame.rgb.len() != frame.width as usize * frame.height as usize * 3 {
            return Err(RecordError::FrameSize { path: self.path.clone(), got_w: frame.width, got_h: frame.height, want_w: self.meta.camera_width, want_h: self.meta.camera_height });
        }
        let mut image = std::mem::take(&mut self.image);
        let r = encode_frame(frame, self.meta.image_format, &mut image);
        let r = match r {
            Ok(()) => self.write_encoded(frame.time, self.meta.image_format.name(), &image),
            Err(message) => Err(RecordError::Decode { path: self.path.clone(), what: "camera frame".into(), message }),
        };
        self.image = image;
        r
    }

    /// Writes an already compressed frame (used when repairing a file).
    pub fn write_encoded(&mut self, t: Timestamp, format: &str, data: &[u8]) -> Result<(), RecordError> {
        self.rotate(t)?;
        self.b64.clear();
        base64::engine::general_purpose::STANDARD.encode_string(data, &mut self.b64);
        let msg = CompressedImageJson { timestamp: FoxgloveTime { sec: t.wall_ns / 1_000_000_000, nsec: (t.wall_ns % 1_000_000_000) as u32 }, frame_id: Cow::Borrowed("camera_top"), data: Cow::Borrowed(&self.b64), format: Cow::Borrowed(format) };
        self.json.clear();
        serde_json::to_writer(&mut self.json, &msg).map_err(|e| RecordError::Decode { path: self.path.clone(), what: "camera frame".into(), message: e.to_string() })?;
        self.put(self.camera, t)?;
        self.frames_written += 1;
        Ok(())
    }

    pub fn write_tick(&mut self, tick: &TickRecord) -> Result<(), RecordError> {
        self.writer()?;
        self.rotate(tick.time)?;
        self.json.clear();
        serde_json::to_writer(&mut self.json, tick).map_err(|e| RecordError::Decode { path: self.path.clone(), what: "tick".into(), message: e.to_string() })?;
        self.put(self.ticks, tick.time)?;
        self.ticks_written += 1;
        Ok(())
    }

    pub fn write_event(&mut self, event: &Event) -> Result<(), RecordError> {
        self.writer()?;
        self.rotate(event.time)?;
        self.json.clear();
        serde_json::to_writer(&mut self.json, event).map_err(|e| RecordError::Decode { path: self.path.clone(), what: "event".into(), message: e.to_string() })?;
        self.put(self.events, event.time)
    }

    /// Writes the operator's mark as the `cathnav.outcome` metadata record.
    pub fn write_outcome(&mut self, outcome: super::EpisodeOutcome) -> Result<(), RecordError> {
        self.writer()?;
        let m = mcap::records::Metadata { name: super::OUTCOME_METADATA.into(), metadata: [("outcome".to_string(), outcome.word().to_string())].into_iter().collect() };
        let r = match self.mcap.as_mut() {
            Some(w) => w.write_metadata(&m),
            None => return Err(RecordError::Stopped { path: self.path.clone(), message: "the recording is closed".into() }),
        };
        r.map_err(|e| self.fail(err_text(&e)))
    }

    /// Writes the summary and footer, makes them durable and returns the sink.
    pub fn finish(mut self) -> Result<W, RecordError> {
        self.writer()?;
        let Some(mut w) = self.mcap.take() else {
            return Err(RecordError::Stopped { path: self.path.clone(), message: "the recording is closed".into() });
        };
        if let Err(e) = w.finish() {
            return Err(self.fail(err_text(&e)));
        }
        let mut sink = w.into_inner();
        if let Err(e) = sink.flush() {
            return Err(self.fail(err_text(&e)));
        }
        Ok(sink)
    }
}

/// An error and its causes, so "no space left on device" is not hidden
/// behind "I/O error".
pub fn err_text(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(c) = src {
        let t = c.to_string();
        if !s.contains(&t) {
            s.push_str(": ");
            s.push_str(&t);
        }
        src = c.source();
    }
    s
}

/// An episode being recorded to `NAME.mcap.partial`, renamed to `NAME.mcap`
/// when closed.
pub struct EpisodeRecorder {
    inner: EpisodeWriter<DurableFile>,
    partial: PathBuf,
    path: PathBuf,
}

/// The partial name of a recording being written.
pub fn partial_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

impl EpisodeRecorder {
    /// Starts recording to `path` (which must not exist yet); every closed
    /// chunk is fsynced.
    pub fn create(path: &Path, meta: EpisodeMeta) -> Result<Self, RecordError> {
        Self::create_with(path, meta, true)
    }

    /// `fsync_chunks: false` fsyncs only on close: a crash of the process
    /// still loses at most the open chunk, a power cut may lose more. For
    /// episodes that can be made again (the simulator's), on slow disks.
    pub fn create_with(path: &Path, meta: EpisodeMeta, fsync_chunks: bool) -> Result<Self, RecordError> {
        let create = |source| RecordError::Create { path: path.to_path_buf(), source };
        if path.exists() {
            return Err(RecordError::Exists { path: path.to_path_buf() });
        }
        let partial = partial_path(path);
        let file = File::create(&partial).map_err(create)?;
        let inner = EpisodeWriter::new(DurableFile::new(file, fsync_chunks), path, meta)?;
        Ok(Self { inner, partial, path: path.to_path_buf() })
    }

    pub fn writer(&mut self) -> &mut EpisodeWriter<DurableFile> {
        &mut self.inner
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn write_frame(&mut self, f: &Frame) -> Result<(), RecordError> {
        self.inner.write_frame(f)
    }
    pub fn write_tick(&mut self, t: &TickRecord) -> Result<(), RecordError> {
        self.inner.write_tick(t)
    }
    pub fn write_event(&mut self, e: &Event) -> Result<(), RecordError> {
        self.inner.write_event(e)
    }
    pub fn stop_event(&self) -> Option<Event> {
        self.inner.stop_event()
    }

    /// Finishes the file, fsyncs it, renames it into place, fsyncs the folder.
    pub fn close(self) -> Result<PathBuf, RecordError> {
        let path = self.path.clone();
        let werr = |e: std::io::Error| RecordError::Write { path: path.clone(), message: e.to_string() };
        let sink = self.inner.finish()?;
        let file = sink.into_file().map_err(werr)?;
        file.sync_all().map_err(werr)?;
        drop(file);
        std::fs::rename(&self.partial, &self.path).map_err(werr)?;
        sync_dir(&self.path).map_err(werr)?;
        Ok(self.path)
    }
}

/// Fsyncs the folder holding `path`, so a rename in it survives a power cut.
pub fn sync_dir(path: &Path) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    File::open(dir)?.sync_all()
}
