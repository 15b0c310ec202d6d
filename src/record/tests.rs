use std::io::{Cursor, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use proptest::prelude::*;

use super::reader::{EpisodeReader, Item, read_all};
use super::writer::{EpisodeWriter, encode_frame};
use super::*;
use crate::rig::{AxisPositions, CommandSource, Event, EventKind, Frame, JoystickState, Mode, Target, TickRecord, Timestamp};

pub(crate) fn meta(target: u8, id: &str, w: u32, h: u32, format: ImageFormat) -> EpisodeMeta {
    EpisodeMeta {
        format_version: FORMAT_VERSION,
        scenario: Target::new(target).unwrap(),
        episode_id: id.into(),
        operator: "tester".into(),
        source: "simulator".into(),
        config_json: "{}".into(),
        seed: 7,
        fps: 10.0,
        software_version: "test".into(),
        goal: EpisodeMeta::goal_for(Target::new(target).unwrap()),
        camera_width: w,
        camera_height: h,
        image_format: format,
        labels: Default::default(),
    }
}

fn tick(i: u64, dt_ns: u64, s: [f32; 3]) -> TickRecord {
    TickRecord {
        tick: i,
        time: Timestamp { monotonic_ns: i * dt_ns, wall_ns: 1_700_000_000_000_000_000 + i * dt_ns },
        joystick: JoystickState::from_array(s),
        commanded: JoystickState::from_array(s),
        mode: Mode::Manual,
        source: CommandSource::Expert,
        intervention: i % 7 == 3,
        positions: AxisPositions { translation_mm: i as f64 * 0.5, rotation_deg: -1.25, knob_deg: 3.0 },
        plan: None,
    }
}

fn frame(w: u32, h: u32, seed: u64, t: Timestamp) -> Frame {
    let mut f = Frame::new(w, h);
    let mut s = seed | 1;
    for b in f.rgb.iter_mut() {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        *b = (s >> 24) as u8;
    }
    f.time = t;
    f
}

/// Writes a recording of `n` ticks (a frame before each) to `path`, closed.
pub(crate) fn write_episode(path: &Path, m: EpisodeMeta, n: u64, dt_ns: u64, frames: bool) -> Vec<Item> {
    let mut rec = EpisodeRecorder::create(path, m.clone()).unwrap();
    let mut items = Vec::new();
    for i in 0..n {
        let t = tick(i, dt_ns, [((i % 20) as f32 / 10.0 - 1.0), (i as f32 * 0.37).sin(), if i % 5 == 0 { 1.0 } else { -0.25 }]);
        if frames {
            let f = frame(m.camera_width, m.camera_height, i + 1, t.time);
            rec.write_frame(&f).unwrap();
            let mut data = Vec::new();
            encode_frame(&f, m.image_format, &mut data).unwrap();
            items.push(Item::Frame(EncodedFrame { time: t.time, format: m.image_format.name().into(), data }));
        }
        rec.write_tick(&t).unwrap();
        items.push(Item::Tick(t));
        if i % 10 == 9 {
            let e = Event::new(t.time, EventKind::Info, format!("note {i}"));
            rec.write_event(&e).unwrap();
            items.push(Item::Event(e));
        }
    }
    rec.close().unwrap();
    items
}

fn arb_state() -> impl Strategy<Value = [f32; 3]> {
    [-1.0f32..=1.0, -1.0f32..=1.0, -1.0f32..=1.0]
}

fn arb_tick() -> impl Strategy<Value = TickRecord> {
    (any::<u64>(), any::<u64>(), any::<u64>(), arb_state(), arb_state(), 0..4u8, 0..5u8, any::<bool>(), any::<(f64, f64, f64)>()).prop_filter("finite positions", |t| t.8.0.is_finite() && t.8.1.is_finite() && t.8.2.is_finite()).prop_map(
        |(tick, mono, wall, j, c, mode, src, intervention, p)| TickRecord {
            tick,
            time: Timestamp { monotonic_ns: mono % (1 << 50), wall_ns: wall },
            joystick: JoystickState::from_array(j),
            commanded: JoystickState::from_array(c),
            mode: [Mode::Manual, Mode::Autonomous, Mode::Replay, Mode::Stopped][mode as usize],
            source: [CommandSource::Operator, CommandSource::Expert, CommandSource::Policy, CommandSource::Replay, CommandSource::None][src as usize],
            intervention,
            positions: AxisPositions { translation_mm: p.0, rotation_deg: p.1, knob_deg: p.2 },
            // A policy's tick says which proposal and chunk entry drove it.
            plan: (tick % 3 == 0).then(|| crate::rig::PlanStep { proposal_tick: tick / 2, entry: (mono % 64) as u16, ensembled: 1 + (wall % 3) as u16 }),
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, .. ProptestConfig::default() })]

    /// Random ticks, events and (lossless) frames come back exactly.
    #[test]
    fn random_ticks_and_frames_read_back_equal(
        ticks in proptest::collection::vec(arb_tick(), 0..40),
        texts in proptest::collection::vec(".{0,40}", 0..5),
        w in 1u32..24, h in 1u32..24, seed in any::<u64>(),
    ) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ep.mcap");
        let m = meta(3, "prop", w, h, ImageFormat::Png);
        let mut rec = EpisodeRecorder::create(&path, m.clone()).unwrap();
        let mut frames = Vec::new();
        for (i, t) in ticks.iter().enumerate() {
            let f = frame(w, h, seed.wrapping_add(i as u64), t.time);
            rec.write_frame(&f).unwrap();
            rec.write_tick(t).unwrap();
            frames.push(f);
        }
        let events: Vec<Event> = texts.iter().enumerate().map(|(i, s)| Event::new(Timestamp { monotonic_ns: i as u64, wall_ns: 9 }, EventKind::Warning, s.clone())).collect();
        for e in &events { rec.write_event(e).unwrap(); }
        rec.close().unwrap();

        let (back_meta, items, recovered) = read_all(&path).unwrap();
        prop_assert_eq!(&back_meta, &m);
        prop_assert!(!recovered);
        let mut bt = Vec::new(); let mut bf = Vec::new(); let mut be = Vec::new();
        for i in items {
            match i {
                Item::Tick(t) => bt.push(t),
                Item::Frame(f) => bf.push(f.decode(&path, &m).unwrap()),
                Item::Event(e) => be.push(e),
            }
        }
        prop_assert_eq!(bt, ticks);
        prop_assert_eq!(bf, frames);
        prop_assert_eq!(be, events);
    }
}

#[test]
fn jpeg_frames_are_close_and_png_exact() {
    let dir = tempfile::tempdir().unwrap();
    let mut f = Frame::new(32, 16);
    for (i, b) in f.rgb.iter_mut().enumerate() {
        *b = ((i / 3) % 32 * 8) as u8;
    }
    for format in [ImageFormat::Jpeg { quality: 95 }, ImageFormat::Png] {
        let path = dir.path().join(format!("{}.mcap", format.name()));
        let mut rec = EpisodeRecorder::create(&path, meta(1, "f", 32, 16, format)).unwrap();
        rec.write_frame(&f).unwrap();
        rec.close().unwrap();
        let (m, items, _) = read_all(&path).unwrap();
        let Item::Frame(e) = &items[0] else { panic!("no frame") };
        assert_eq!(e.format, format.name());
        let back = e.decode(&path, &m).unwrap();
        let err = back.rgb.iter().zip(&f.rgb).map(|(a, b)| (*a as i32 - *b as i32).abs()).max().unwrap();
        if format == ImageFormat::Png { assert_eq!(err, 0) } else { assert!(err < 40, "jpeg error {err}") }
    }
}

#[test]
fn closing_renames_the_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    let mut rec = EpisodeRecorder::create(&path, meta(2, "a", 4, 4, ImageFormat::Png)).unwrap();
    rec.write_tick(&tick(0, 1, [0.0; 3])).unwrap();
    assert!(writer::partial_path(&path).exists());
    assert!(!path.exists());
    rec.close().unwrap();
    assert!(path.exists());
    assert!(!writer::partial_path(&path).exists());
    // A second recording of the same name is refused, the first kept.
    assert!(matches!(EpisodeRecorder::create(&path, meta(2, "a", 4, 4, ImageFormat::Png)), Err(RecordError::Exists { .. })));
}

#[test]
fn chunks_hold_at_most_about_a_second() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ep.mcap");
    // 100 ms ticks for 6 s: about six chunks.
    write_episode(&path, meta(1, "c", 8, 8, ImageFormat::Png), 60, 100_000_000, true);
    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert!(summary.chunk_indexes.len() >= 6, "{} chunks", summary.chunk_indexes.len());
    for c in &summary.chunk_indexes {
        assert!(c.message_end_time - c.message_start_time < CHUNK_NS, "{c:?}");
        assert_eq!(c.compression, "zstd");
    }
    assert!(summary.stats.is_some());
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, .. ProptestConfig::default() })]

    /// A file cut anywhere (a crash) reads as a prefix of what was written,
    /// and keeps every chunk that was whole before the cut.
    #[test]
    fn a_truncated_file_recovers_to_its_last_whole_chunk(cut_frac in 0.0f64..1.0) {
        let dir = tempfile::tempdir().unwrap();
        let full = dir.path().join("full.mcap");
        let items = write_episode(&full, meta(4, "t", 8, 8, ImageFormat::Png), 50, 100_000_000, true);
        let bytes = std::fs::read(&full).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
        let cut = (bytes.len() as f64 * cut_frac) as usize;
        let cut_path = dir.path().join("cut.mcap.partial");
        std::fs::write(&cut_path, &bytes[..cut]).unwrap();
        match EpisodeReader::open(&cut_path) {
            Err(e) => {
                // Only a cut before the metadata record may lose everything.
                prop_assert!(cut < 400, "cut at {cut} of {}: {e}", bytes.len());
                prop_assert!(e.is_bad_input());
            }
            Ok(mut r) => {
                let mut got = Vec::new();
                while let Some(i) = r.next_item() { got.push(i.unwrap()); }
                prop_assert!(r.recovered());
                prop_assert_eq!(&got[..], &items[..got.len()]);
                let whole_end = summary.chunk_indexes.iter()
                    .filter(|c| (c.chunk_start_offset + c.chunk_length) as usize <= cut)
                    .map(|c| c.message_end_time).max();
                if let Some(end) = whole_end {
                    let last = got.iter().filter_map(|i| match i { Item::Tick(t) => Some(t.time.wall_ns), _ => None }).max().unwrap_or(0);
                    prop_assert!(last >= end, "lost a whole chunk: last {last} < {end}");
                }
            }
        }
    }
}

/// A cut in the end magic, after the footer: every item is there, and the
/// file still counts as recovered (found once by the property test above).
#[test]
fn a_file_cut_in_its_end_magic_reads_whole_and_counts_as_recovered() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full.mcap");
    let items = write_episode(&full, meta(4, "m", 8, 8, ImageFormat::Png), 20, 100_000_000, true);
    let bytes = std::fs::read(&full).unwrap();
    for cut in [1, 3, 7] {
        let p = dir.path().join(format!("cut{cut}.mcap.partial"));
        std::fs::write(&p, &bytes[..bytes.len() - cut]).unwrap();
        let (_, got, recovered) = read_all(&p).unwrap();
        assert_eq!(got, items, "cut {cut}");
        assert!(recovered, "cut {cut} bytes off the end");
    }
    assert!(!read_all(&full).unwrap().2, "the whole file is not recovered");
}

/// A damaged chunk in the middle loses that chunk alone: every chunk after
/// it is read, and the loss is counted exactly (the file has its statistics).
#[test]
fn a_corrupt_chunk_loses_itself_and_nothing_after_it() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full.mcap");
    let items = write_episode(&full, meta(4, "c", 8, 8, ImageFormat::Png), 90, 100_000_000, true);
    let mut bytes = std::fs::read(&full).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert!(summary.chunk_indexes.len() >= 4, "{} chunks", summary.chunk_indexes.len());
    let bad = &summary.chunk_indexes[1];
    let at = (bad.chunk_start_offset + bad.chunk_length * 3 / 4) as usize;
    for b in &mut bytes[at..at + 8] {
        *b ^= 0x5a;
    }
    let p = dir.path().join("flipped.mcap");
    std::fs::write(&p, &bytes).unwrap();
    let mut r = EpisodeReader::open(&p).unwrap();
    let mut got = Vec::new();
    while let Some(i) = r.next_item() {
        got.push(i.unwrap());
    }
    let time = |i: &Item| match i {
        Item::Tick(t) => t.time.wall_ns,
        Item::Frame(f) => f.time.wall_ns,
        Item::Event(e) => e.time.wall_ns,
    };
    let kept: Vec<Item> = items.iter().filter(|i| !(bad.message_start_time..=bad.message_end_time).contains(&time(i))).cloned().collect();
    assert!(kept.len() < items.len());
    assert_eq!(got, kept, "everything outside the damaged chunk is read");
    assert!(r.recovered());
    assert_eq!(r.loss().chunks, 1);
    let s = EpisodeReader::open(&p).unwrap().summarize().unwrap();
    let ticks = |v: &[Item]| v.iter().filter(|i| matches!(i, Item::Tick(_))).count() as u64;
    assert_eq!(s.ticks, ticks(&kept));
    assert_eq!(s.ticks_lost, ticks(&items) - ticks(&kept), "counted from the file's statistics");
    let frames = |v: &[Item]| v.iter().filter(|i| matches!(i, Item::Frame(_))).count() as u64;
    assert!(frames(&items) > frames(&kept));
    assert_eq!((s.frames, s.frames_lost), (frames(&kept), frames(&items) - frames(&kept)));
}

/// Numbers are bounded when read: a tick commanding far past full
/// deflection (9999999) is damage, dropped and counted, not a tick to
/// replay at full speed or to train on.
#[test]
fn a_tick_past_full_deflection_is_dropped_as_damage() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("far.mcap");
    let mut rec = EpisodeRecorder::create(&p, meta(2, "far", 8, 8, ImageFormat::Png)).unwrap();
    for i in 0..20 {
        let mut t = tick(i, 33_333_333, [0.5, 0.0, 0.0]);
        if i == 4 {
            t.commanded.translation = 9_999_999.0;
        }
        if i == 5 {
            t.positions.knob_deg = f64::INFINITY;
        }
        rec.write_tick(&t).unwrap();
    }
    let p = rec.close().unwrap();
    let s = EpisodeReader::open(&p).unwrap().summarize().unwrap();
    assert_eq!((s.ticks, s.loss.ticks, s.ticks_lost), (18, 2, 2));
    assert!(s.loss.first.as_deref().unwrap_or("").contains("past full deflection"), "{:?}", s.loss);
}

/// A tick that does not decode (a NaN is written as JSON null) is dropped
/// alone; the ticks after it are kept.
#[test]
fn an_undecodable_tick_loses_itself_alone() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("nan.mcap");
    let mut rec = EpisodeRecorder::create(&p, meta(2, "n", 8, 8, ImageFormat::Png)).unwrap();
    let mut want = Vec::new();
    for i in 0..60 {
        let mut t = tick(i, 33_333_333, [0.5, 0.0, 0.0]);
        if i == 7 {
            t.commanded.translation = f32::NAN;
        } else {
            want.push(Item::Tick(t));
        }
        rec.write_tick(&t).unwrap();
    }
    let p = rec.close().unwrap();
    let mut r = EpisodeReader::open(&p).unwrap();
    let mut got = Vec::new();
    while let Some(i) = r.next_item() {
        got.push(i.unwrap());
    }
    assert_eq!(got, want, "59 of 60 ticks kept");
    assert_eq!((r.loss().messages, r.loss().ticks), (1, 1));
    assert!(r.loss().first.as_deref().unwrap_or("").contains("tick message cannot be decoded"), "{:?}", r.loss());
    let s = EpisodeReader::open(&p).unwrap().summarize().unwrap();
    assert_eq!((s.ticks, s.ticks_lost), (59, 1));
}

#[test]
fn repair_writes_a_whole_copy() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full.mcap");
    let items = write_episode(&full, meta(4, "r", 8, 8, ImageFormat::Png), 40, 100_000_000, true);
    let bytes = std::fs::read(&full).unwrap();
    let cut = dir.path().join("cut.mcap.partial");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let out = dir.path().join("fixed.mcap");
    let s = reader::repair(&cut, &out).unwrap();
    assert!(!s.recovered);
    let (_, got, recovered) = read_all(&out).unwrap();
    assert!(!recovered);
    assert!(got.len() > items.len() / 3);
    assert_eq!(&got[..], &items[..got.len()]);
}

/// A sink that fails after `left` bytes, like a full disk.
struct FullDisk {
    inner: Cursor<Vec<u8>>,
    left: usize,
}

impl Write for FullDisk {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.left == 0 {
            return Err(std::io::Error::new(std::io::ErrorKind::StorageFull, "no space left on device"));
        }
        let n = buf.len().min(self.left);
        self.left -= n;
        self.inner.write(&buf[..n])
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Seek for FullDisk {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.inner.seek(pos)
    }
}

/// The operator's mark lives in the recording: written at close, changed
/// later by a whole copy renamed over the file (nothing else changes), and
/// an old sidecar is still read.
#[test]
fn the_outcome_mark_is_kept_in_the_recording() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("ep.mcap");
    let m = meta(3, "ep", 16, 16, ImageFormat::Png);
    let mut rec = EpisodeRecorder::create(&p, m.clone()).unwrap();
    for i in 0..12 {
        rec.write_frame(&frame(16, 16, i, tick(i, 100_000_000, [0.1, 0.0, 0.0]).time)).unwrap();
        rec.write_tick(&tick(i, 100_000_000, [0.1, 0.0, 0.0])).unwrap();
    }
    rec.writer().write_outcome(EpisodeOutcome::Succeeded).unwrap();
    rec.close().unwrap();
    assert_eq!(outcome_of(&p), EpisodeOutcome::Succeeded, "from the summary's metadata index");
    let before = EpisodeReader::open(&p).unwrap().summarize().unwrap();
    assert_eq!(before.outcome, EpisodeOutcome::Succeeded);
    mark_outcome(&p, EpisodeOutcome::Failed).unwrap();
    assert_eq!(outcome_of(&p), EpisodeOutcome::Failed, "the newest mark wins");
    let after = EpisodeReader::open(&p).unwrap().summarize().unwrap();
    assert_eq!((after.outcome, after.ticks, after.frames, after.recovered), (EpisodeOutcome::Failed, before.ticks, before.frames, false));
    let (_, items_before, _) = read_all(&p).unwrap();
    assert_eq!(items_before.len(), 24);
    assert!(!d.path().join("ep.mcap.marking").exists(), "no copy left behind");
    // An older file: unmarked in itself, its sidecar read.
    let old = d.path().join("old.mcap");
    write_episode(&old, meta(3, "old", 16, 16, ImageFormat::Png), 5, 100_000_000, false);
    assert_eq!(outcome_of(&old), EpisodeOutcome::Unmarked);
    std::fs::write(outcome_sidecar(&old), "failed\n").unwrap();
    assert_eq!(outcome_of(&old), EpisodeOutcome::Failed);
    mark_outcome(&old, EpisodeOutcome::Succeeded).unwrap();
    assert_eq!(outcome_of(&old), EpisodeOutcome::Succeeded);
    assert!(!outcome_sidecar(&old).exists(), "the mark moved into the file");
}

#[test]
fn a_full_disk_stops_the_recording_with_an_event() {
    for room in [10usize, 300, 5_000, 40_000] {
        let path = PathBuf::from("full-disk.mcap");
        let sink = FullDisk { inner: Cursor::new(Vec::new()), left: room };
        let mut w = match EpisodeWriter::new(sink, &path, meta(1, "d", 16, 16, ImageFormat::Png)) {
            Ok(w) => w,
            Err(e) => {
                assert!(matches!(e, RecordError::Write { .. }), "{e}");
                continue;
            }
        };
        let mut failed = None;
        for i in 0..400 {
            let t = tick(i, 100_000_000, [0.5, 0.0, -0.5]);
            let r = w.write_frame(&frame(16, 16, i, t.time)).and_then(|()| w.write_tick(&t));
            if let Err(e) = r {
                failed = Some(e);
                break;
            }
        }
        let e = failed.expect("the disk filled up");
        assert!(matches!(e, RecordError::Write { .. }), "{e}");
        assert!(e.to_string().contains("free disk space"), "{e}");
        assert!(w.is_stopped());
        let ev = w.stop_event().expect("a stop event");
        assert_eq!(ev.kind, EventKind::Recording);
        assert!(ev.text.contains("no space left"), "{}", ev.text);
        // Later writes are refused, not panics.
        assert!(matches!(w.write_tick(&tick(999, 1, [0.0; 3])), Err(RecordError::Stopped { .. })));
        assert!(w.finish().is_err());
    }
}

#[test]
fn bad_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    // Foreign: not MCAP at all.
    let png = dir.path().join("picture.mcap");
    std::fs::write(&png, b"\x89PNG\r\n\x1a\nnot an mcap file at all").unwrap();
    let e = EpisodeReader::open(&png).err().unwrap();
    assert!(matches!(e, RecordError::Foreign { .. }), "{e}");
    assert!(e.to_string().contains("picture.mcap"));
    // Empty.
    let empty = dir.path().join("empty.mcap");
    std::fs::write(&empty, b"").unwrap();
    assert!(EpisodeReader::open(&empty).is_err());
    // An MCAP without our metadata.
    let other = dir.path().join("other.mcap");
    {
        let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&other).unwrap())).unwrap();
        let ch = w.add_channel(0, "/x", "json", &Default::default()).unwrap();
        w.write_to_known_channel(&mcap::records::MessageHeader { channel_id: ch, sequence: 0, log_time: 0, publish_time: 0 }, b"{}").unwrap();
        w.finish().unwrap();
    }
    let e = EpisodeReader::open(&other).err().unwrap();
    assert!(matches!(e, RecordError::MissingMetadata { .. }), "{e}");
    // Unknown format version, and a missing key.
    for (key, value, want) in [("format_version", Some("99"), "version 99"), ("scenario", None, "'scenario'")] {
        let p = dir.path().join(format!("{key}.mcap"));
        let mut map = meta(1, "v", 4, 4, ImageFormat::Png).to_map();
        match value {
            Some(v) => map.insert(key.into(), v.into()),
            None => map.remove(key),
        };
        let mut w = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&p).unwrap())).unwrap();
        w.write_metadata(&mcap::records::Metadata { name: METADATA_NAME.into(), metadata: map }).unwrap();
        w.finish().unwrap();
        drop(w);
        let e = EpisodeReader::open(&p).err().unwrap();
        assert!(e.to_string().contains(want), "{e}");
        assert!(e.is_bad_input());
    }
    // A frame of the wrong size.
    let p = dir.path().join("size.mcap");
    let mut rec = EpisodeRecorder::create(&p, meta(1, "s", 8, 8, ImageFormat::Png)).unwrap();
    let e = rec.write_frame(&Frame::new(9, 8)).err().unwrap();
    assert!(matches!(e, RecordError::FrameSize { got_w: 9, .. }), "{e}");
    // The recording goes on after a refused frame.
    rec.write_frame(&Frame::new(8, 8)).unwrap();
    rec.close().unwrap();
}

/// A dataset of `per` episodes for each of `targets`, ticks only.
pub(crate) fn small_dataset(dir: &Path, targets: &[u8], per: u32, ticks: u64, frames: bool) {
    for &t in targets {
        for e in 0..per {
            let id = format!("P{t}-ep{e:03}");
            write_episode(&dir.join(format!("{id}.mcap")), meta(t, &id, 8, 8, ImageFormat::Jpeg { quality: 80 }), ticks + e as u64, 33_333_333, frames);
        }
    }
}

#[test]
fn splits_follow_table_one() {
    let dir = tempfile::tempdir().unwrap();
    small_dataset(dir.path(), &[1, 2, 3, 4, 5, 6, 7, 8, 9], 5, 6, false);
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.episodes.len(), 45);
    let names = |v: Vec<&EpisodeInfo>| v.iter().map(|e| e.meta.episode_id.clone()).collect::<Vec<_>>();
    let train = ds.split(SplitKind::Scenario, SplitName::Train);
    assert_eq!(train.len(), 25);
    let mut pts: Vec<u8> = train.iter().map(|e| e.meta.scenario.number()).collect();
    pts.dedup();
    assert_eq!(pts, vec![1, 2, 3, 4, 7]);
    assert!(ds.split(SplitKind::Scenario, SplitName::Val).iter().all(|e| e.meta.scenario.number() == 5));
    assert_eq!(ds.split(SplitKind::Scenario, SplitName::Test).len(), 15);
    let etrain = names(ds.split(SplitKind::Episode, SplitName::Train));
    let eval = names(ds.split(SplitKind::Episode, SplitName::Val));
    let etest = names(ds.split(SplitKind::Episode, SplitName::Test));
    assert_eq!((etrain.len(), eval.len(), etest.len()), (27, 9, 9));
    assert!(etrain.contains(&"P6-ep002".to_string()) && eval.contains(&"P6-ep003".to_string()) && etest.contains(&"P6-ep004".to_string()));
    // Deterministic: the same again.
    assert_eq!(names(Dataset::open(dir.path()).unwrap().split(SplitKind::Episode, SplitName::Train)), etrain);
    let table = dataset::splits_table(&ds).unwrap();
    for want in ["Frames", "Eps", "Points", "P1-P4, P7", "P6, P8, P9", "P1-P9", "translation", "knob"] {
        assert!(table.contains(want), "{want} missing:\n{table}");
    }
    let st = ds.stats(SplitKind::Scenario, SplitName::Val).unwrap();
    assert_eq!(st.frames, 6 + 7 + 8 + 9 + 10);
    assert!(st.axes[0].min >= -1.0 && st.axes[0].max <= 1.0);
}

/// The anatomy protocol: whole anatomies held out, every target in each;
/// a relabelled rollout trains only if its anatomy does; a real rig's
/// episode trains.
#[test]
fn the_anatomy_split_holds_out_whole_anatomies() {
    let dir = tempfile::tempdir().unwrap();
    let ep = |name: &str, target: u8, anatomy: u64, source: &str, labels: Labels| {
        let mut m = meta(target, name, 8, 8, ImageFormat::Png);
        m.config_json = format!("{{\"anatomy\":{anatomy}}}");
        m.source = source.into();
        m.labels = labels;
        write_episode(&dir.path().join(format!("{name}.mcap")), m, 3, 100_000_000, false);
    };
    for a in 0..5 {
        for t in [2, 8] {
            ep(&format!("a{a}-P{t}"), t, a, "simulator", Labels::Commanded);
        }
    }
    ep("a4-rollout", 8, 4, "simulator", Labels::Stick);
    ep("rig-P3", 3, 0, "rig", Labels::Commanded);
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.anatomies(), [0, 1, 2, 3, 4]);
    assert_eq!((ds.anatomies_in(SplitName::Train), ds.anatomies_in(SplitName::Val), ds.anatomies_in(SplitName::Test)), (vec![0, 1, 2], vec![3], vec![4]));
    let ids = |n: SplitName| {
        let mut v: Vec<String> = ds.split(SplitKind::Anatomy, n).iter().map(|e| e.meta.episode_id.clone()).collect();
        v.sort();
        v
    };
    assert_eq!(ids(SplitName::Train), ["a0-P2", "a0-P8", "a1-P2", "a1-P8", "a2-P2", "a2-P8", "rig-P3"]);
    assert_eq!(ids(SplitName::Val), ["a3-P2", "a3-P8"]);
    assert_eq!(ids(SplitName::Test), ["a4-P2", "a4-P8"], "the rollout of a held-out anatomy is in no split");
    let table = dataset::splits_table(&ds).unwrap();
    assert!(table.contains("Anatomy"), "{table}");
    // The folder's splits.toml names the held-out anatomies: a dataset grown
    // by more training anatomies keeps its validation and test ones.
    let splits = dir.path().join(dataset::SPLITS_NAME);
    std::fs::write(&splits, "[anatomy]\nval = \"1\"\ntest = \"2..3\"\n").unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!((ds.anatomies_in(SplitName::Train), ds.anatomies_in(SplitName::Val), ds.anatomies_in(SplitName::Test)), (vec![0, 4], vec![1], vec![2, 3]));
    for (text, says) in [("[anatomy]\nval = \"1..2\"\ntest = \"2..3\"\n", "overlap"), ("[anatomy]\nval = \"9..1\"\ntest = \"2\"\n", "is not a range"), ("[anatomy]\nval = \"1\"\n", "is not a dataset's splits (missing field `test`)")] {
        std::fs::write(&splits, text).unwrap();
        let err = Dataset::open(dir.path()).err().unwrap().to_string();
        assert!(err.contains(says) && err.contains("splits.toml"), "{err}");
    }
}

#[test]
fn episode_split_is_three_one_one_of_five() {
    use dataset::episode_split as s;
    let v: Vec<SplitName> = (0..5).map(|i| s(i, 5)).collect();
    assert_eq!(v, [SplitName::Train, SplitName::Train, SplitName::Train, SplitName::Val, SplitName::Test]);
    assert_eq!(s(0, 1), SplitName::Train);
    assert_eq!((0..10).filter(|&i| s(i, 10) == SplitName::Test).count(), 2);
}

#[test]
fn an_empty_split_is_an_error_naming_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    small_dataset(dir.path(), &[1, 2], 2, 5, false);
    let ds = Dataset::open(dir.path()).unwrap();
    let e = ds.split_checked(SplitKind::Scenario, SplitName::Test).err().unwrap();
    assert!(e.to_string().contains("P6, P8 or P9"), "{e}");
    assert!(e.is_bad_input());
    let e = Dataset::open(&dir.path().join("nothing-here")).err().unwrap();
    assert!(e.is_bad_input());
}

#[test]
fn windows_stream_with_the_next_tick_as_target() {
    let dir = tempfile::tempdir().unwrap();
    small_dataset(dir.path(), &[1, 5], 2, 12, true);
    let ds = Dataset::open(dir.path()).unwrap();
    let norm = Normalizer::from_training(&ds, SplitKind::Scenario).unwrap();
    let train_stats = ds.stats(SplitKind::Scenario, SplitName::Train).unwrap();
    assert_eq!(norm.mean[0], train_stats.axes[0].mean as f32);
    // Validation statistics play no part.
    let all = Normalizer::from_stats(&ds.stats(SplitKind::Episode, SplitName::Train).unwrap());
    assert_ne!(norm, all);
    let eps = ds.split(SplitKind::Scenario, SplitName::Train);
    let len = 4;
    let windows: Vec<Window> = Windows::new(&eps, len, norm, true).map(|w| w.unwrap()).collect();
    // Episodes of 12 and 13 ticks.
    assert_eq!(windows.len() as u64, Windows::count_for(12, len) + Windows::count_for(13, len));
    let (_, items, _) = read_all(&eps[0].path).unwrap();
    let ticks: Vec<TickRecord> = items.iter().filter_map(|i| if let Item::Tick(t) = i { Some(*t) } else { None }).collect();
    let w = &windows[2];
    assert_eq!(w.first_tick, 2);
    assert_eq!(w.states.len(), len);
    assert_eq!(w.frames.len(), len);
    assert!(w.frames.iter().all(|f| f.as_ref().is_some_and(|f| f.width == 8)));
    assert_eq!(w.states[0], norm.normalize(ticks[2].commanded.to_array()));
    assert_eq!(w.target, norm.normalize(ticks[2 + len].commanded.to_array()));
    let back = norm.denormalize(w.target);
    for (a, b) in back.iter().zip(ticks[2 + len].commanded.to_array()) {
        assert!((a - b).abs() < 1e-5);
    }
}

#[test]
fn lerobot_export_reads_back() {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    std::fs::create_dir_all(&rec).unwrap();
    small_dataset(&rec, &[2, 6], 2, 10, true);
    let out = dir.path().join("lerobot");
    let s = lerobot::export(std::slice::from_ref(&rec), &out, |_, _| {}).unwrap();
    assert_eq!(s.episodes, 4);
    assert_eq!(s.frames, 9 + 10 + 9 + 10);
    assert_eq!(s.tasks.len(), 2);
    let info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_frames"], 38);
    assert_eq!(info["features"]["observation.images.top"]["dtype"], "image");
    assert_eq!(info["features"]["observation.state"]["shape"][0], 3);
    let stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("meta/stats.json")).unwrap()).unwrap();
    assert_eq!(stats["observation.state"]["mean"].as_array().unwrap().len(), 3);

    let f = std::fs::File::open(out.join("data/chunk-000/file-000.parquet")).unwrap();
    let r = SerializedFileReader::new(f).unwrap();
    assert_eq!(r.metadata().file_metadata().num_rows(), 38);
    let rows: Vec<parquet::record::Row> = r.get_row_iter(None).unwrap().map(|r| r.unwrap()).collect();
    let get = |row: &parquet::record::Row, name: &str| row.get_column_iter().find(|(n, _)| n.as_str() == name).map(|(_, f)| f.clone()).unwrap();
    use parquet::record::Field;
    let list = |f: Field| -> Vec<f32> {
        match f {
            Field::ListInternal(l) => l.elements().iter().map(|e| if let Field::Float(v) = e { *v } else { f32::NAN }).collect(),
            other => panic!("not a list: {other:?}"),
        }
    };
    // The action is the next row's state within an episode.
    for k in 0..8 {
        assert_eq!(list(get(&rows[k], "action")), list(get(&rows[k + 1], "observation.state")));
    }
    assert_eq!(get(&rows[9], "episode_index"), Field::Long(1));
    assert_eq!(get(&rows[9], "frame_index"), Field::Long(0));
    assert_eq!(get(&rows[37], "index"), Field::Long(37));
    match get(&rows[0], "observation.images.top") {
        Field::Group(g) => {
            let bytes = g.get_column_iter().find(|(n, _)| n.as_str() == "bytes").map(|(_, f)| f.clone()).unwrap();
            let Field::Bytes(b) = bytes else { panic!("no bytes") };
            let img = image::load_from_memory(b.data()).unwrap();
            assert_eq!((img.width(), img.height()), (8, 8));
        }
        other => panic!("image column {other:?}"),
    }
    let t = SerializedFileReader::new(std::fs::File::open(out.join("meta/tasks.parquet")).unwrap()).unwrap();
    assert_eq!(t.metadata().file_metadata().num_rows(), 2);
    assert!(t.metadata().file_metadata().key_value_metadata().unwrap().iter().any(|kv| kv.key == "pandas"));
    let e = SerializedFileReader::new(std::fs::File::open(out.join("meta/episodes/chunk-000/file-000.parquet")).unwrap()).unwrap();
    let erows: Vec<parquet::record::Row> = e.get_row_iter(None).unwrap().map(|r| r.unwrap()).collect();
    assert_eq!(erows.len(), 4);
    assert_eq!(get(&erows[1], "dataset_from_index"), Field::Long(9));
    assert_eq!(get(&erows[1], "length"), Field::Long(10));
    assert_eq!(get(&erows[1], "anatomy"), Field::Long(0), "the episode's simulated anatomy");
    assert_eq!(get(&erows[1], "outcome"), Field::Str("unmarked".into()), "the operator's mark");
    // Frames of the wrong size (metadata says 8x8, frames are 8x6) are refused.
    let odd = dir.path().join("odd");
    std::fs::create_dir_all(&odd).unwrap();
    let p = odd.join("P1-ep000.mcap");
    let mut w = EpisodeRecorder::create(&p, meta(1, "odd", 8, 8, ImageFormat::Png)).unwrap();
    let mut data = Vec::new();
    encode_frame(&Frame::new(8, 6), ImageFormat::Png, &mut data).unwrap();
    for i in 0..3 {
        w.writer().write_encoded(tick(i, 1, [0.0; 3]).time, "png", &data).unwrap();
        w.write_tick(&tick(i, 1, [0.0; 3])).unwrap();
    }
    w.close().unwrap();
    let e = lerobot::export(&[odd], &dir.path().join("odd-out"), |_, _| {}).err().unwrap();
    assert!(matches!(e, RecordError::FrameSize { got_h: 6, .. }), "{e}");
    assert!(e.is_bad_input());
    // A second export into the same folder is refused.
    assert!(lerobot::export(&[rec], &out, |_, _| {}).is_err());
}

#[test]
fn labels_are_absent_for_a_demonstration_and_read_back_for_a_relabelled_rollout() {
    let p = Path::new("x.mcap");
    let demo = meta(1, "d", 4, 4, ImageFormat::Png);
    assert!(!demo.to_map().contains_key("labels"), "a demonstration's metadata is as before");
    assert_eq!(EpisodeMeta::from_map(p, &demo.to_map()).unwrap().labels, Labels::Commanded);
    let rollout = EpisodeMeta { labels: Labels::Stick, ..demo };
    assert_eq!(rollout.to_map()["labels"], "stick");
    assert_eq!(EpisodeMeta::from_map(p, &rollout.to_map()).unwrap(), rollout);
    let mut bad = rollout.to_map();
    bad.insert("labels".into(), "joystick".into());
    let e = EpisodeMeta::from_map(p, &bad).unwrap_err().to_string();
    assert!(e.contains("x.mcap") && e.contains("'labels'") && e.contains("'joystick'"), "{e}");
}

#[test]
fn a_relabelled_rollout_only_ever_trains_and_leaves_the_demonstrations_split_as_they_were() {
    let info = |t: u8, id: &str, labels: Labels| EpisodeInfo { meta: EpisodeMeta { labels, ..meta(t, id, 4, 4, ImageFormat::Png) }, path: PathBuf::from(format!("{id}.mcap")) };
    let mut eps: Vec<EpisodeInfo> = (0..5).map(|i| info(1, &format!("P1-ep{i:03}"), Labels::Commanded)).collect();
    eps.push(info(1, "P1-relabel-s1-r000", Labels::Stick));
    eps.insert(2, info(1, "P1-ep001a-relabel", Labels::Stick));
    eps.push(info(6, "P6-relabel-s1-r000", Labels::Stick));
    eps.push(info(6, "P6-ep000", Labels::Commanded));
    let ds = Dataset { root: PathBuf::from("d"), episodes: eps, anatomy_split: None };
    let ids = |kind, name| ds.split(kind, name).iter().map(|e| e.meta.episode_id.clone()).collect::<Vec<_>>();
    // Episode split: the five demonstrations of P1 split 3/1/1 as without the rollouts; every rollout trains.
    assert_eq!(ids(SplitKind::Episode, SplitName::Train), ["P1-ep000", "P1-ep001", "P1-ep001a-relabel", "P1-ep002", "P1-relabel-s1-r000", "P6-relabel-s1-r000", "P6-ep000"]);
    assert_eq!(ids(SplitKind::Episode, SplitName::Val), ["P1-ep003"]);
    assert_eq!(ids(SplitKind::Episode, SplitName::Test), ["P1-ep004"]);
    // Scenario split: P6 is held out, and so is its rollout.
    assert!(ids(SplitKind::Scenario, SplitName::Train).contains(&"P1-relabel-s1-r000".to_string()));
    assert_eq!(ids(SplitKind::Scenario, SplitName::Test), ["P6-ep000"]);
}

#[test]
fn a_relabelled_rollout_exports_the_operators_stick_as_the_action() {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::record::Field;
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("rec");
    std::fs::create_dir_all(&rec).unwrap();
    let m = EpisodeMeta { labels: Labels::Stick, ..meta(2, "P2-relabel-s1-r000", 8, 8, ImageFormat::Png) };
    let mut w = EpisodeRecorder::create(&rec.join("P2-relabel-s1-r000.mcap"), m).unwrap();
    let mut data = Vec::new();
    encode_frame(&Frame::new(8, 8), ImageFormat::Png, &mut data).unwrap();
    for i in 0..4u64 {
        // The policy sent 0.1 i; the operator's stick said 0.5 + 0.1 i.
        let mut t = tick(i, 1, [0.1 * i as f32, 0.0, 0.0]);
        t.joystick = JoystickState::new(0.5 + 0.1 * i as f32, 0.0, 0.0);
        w.writer().write_encoded(t.time, "png", &data).unwrap();
        w.write_tick(&t).unwrap();
    }
    w.close().unwrap();
    let out = dir.path().join("lerobot");
    lerobot::export(&[rec], &out, |_, _| {}).unwrap();
    let r = SerializedFileReader::new(std::fs::File::open(out.join("data/chunk-000/file-000.parquet")).unwrap()).unwrap();
    let rows: Vec<parquet::record::Row> = r.get_row_iter(None).unwrap().map(|r| r.unwrap()).collect();
    let first = |row: &parquet::record::Row, name: &str| -> f32 {
        match row.get_column_iter().find(|(n, _)| n.as_str() == name).map(|(_, f)| f.clone()) {
            Some(Field::ListInternal(l)) => match l.elements()[0] {
                Field::Float(v) => v,
                ref other => panic!("{other:?}"),
            },
            other => panic!("{other:?}"),
        }
    };
    assert_eq!(rows.len(), 3);
    for (k, row) in rows.iter().enumerate() {
        assert!((first(row, "observation.state") - 0.1 * k as f32).abs() < 1e-6, "the state is what was sent");
        assert!((first(row, "action") - (0.5 + 0.1 * (k + 1) as f32)).abs() < 1e-6, "the action is the next tick's stick");
    }
}
