//! Export to a LeRobotDataset v3.0, so Python tooling trains on the same
//! demonstrations. Camera frames are LeRobot `image` features stored in the
//! data parquet (the recorded JPEG/PNG bytes, not re-encoded): no video
//! encoder is needed here.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::basic::{Compression, ZstdLevel};
use parquet::data_type::{ByteArray, ByteArrayType, DataType, FloatType, Int64Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::{SerializedFileWriter, SerializedRowGroupWriter};
use parquet::schema::parser::parse_message_type;
use serde_json::{Value, json};

use super::RecordError;
use super::dataset::Dataset;
use super::reader::{EncodedFrame, EpisodeReader, Item};
use crate::rig::TickRecord;

pub const CODEBASE_VERSION: &str = "v3.0";
pub const IMAGE_KEY: &str = "observation.images.top";
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const CHUNKS_SIZE: u64 = 1000;
/// Every how many frames one is decoded for the image statistics.
const IMAGE_STATS_EVERY: usize = 5;

const DATA_SCHEMA: &str = "message lerobot_data {
  required float timestamp;
  required int64 frame_index;
  required int64 episode_index;
  required int64 index;
  required int64 task_index;
  required group observation.state (LIST) { repeated group list { required float element; } }
  required group action (LIST) { repeated group list { required float element; } }
  optional group observation.images.top { optional binary bytes; optional binary path (STRING); }
}";

const EPISODES_SCHEMA: &str = "message lerobot_episodes {
  required int64 episode_index;
  required group tasks (LIST) { repeated group list { required binary element (STRING); } }
  required int64 length;
  required int64 data/chunk_index;
  required int64 data/file_index;
  required int64 dataset_from_index;
  required int64 dataset_to_index;
  required int64 meta/episodes/chunk_index;
  required int64 meta/episodes/file_index;
  required int64 anatomy;
  required binary outcome (STRING);
}";

const TASKS_SCHEMA: &str = "message lerobot_tasks {
  required int64 task_index;
  required binary task (STRING);
}";

/// What an export wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportSummary {
    pub out: PathBuf,
    pub episodes: usize,
    pub frames: u64,
    pub tasks: Vec<String>,
}

struct Stats {
    n: u64,
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
}

impl Stats {
    fn new(dim: usize) -> Self {
        Self { n: 0, sum: vec![0.0; dim], sum_sq: vec![0.0; dim], min: vec![f64::INFINITY; dim], max: vec![f64::NEG_INFINITY; dim] }
    }
    fn add(&mut self, v: &[f64]) {
        self.n += 1;
        for (i, x) in v.iter().enumerate() {
            self.sum[i] += x;
            self.sum_sq[i] += x * x;
            self.min[i] = self.min[i].min(*x);
            self.max[i] = self.max[i].max(*x);
        }
    }
    fn json(&self, image: bool) -> Value {
        let n = self.n.max(1) as f64;
        let mean: Vec<f64> = self.sum.iter().map(|s| s / n).collect();
        let std: Vec<f64> = self.sum_sq.iter().zip(&mean).map(|(s, m)| (s / n - m * m).max(0.0).sqrt()).collect();
        let fix = |v: &[f64]| -> Vec<f64> { v.iter().map(|x| if x.is_finite() { *x } else { 0.0 }).collect() };
        // Images: per channel, shaped (3, 1, 1) as LeRobot stores them.
        let shape = |v: Vec<f64>| -> Value { if image { json!(v.into_iter().map(|x| vec![vec![x]]).collect::<Vec<_>>()) } else { json!(v) } };
        json!({
            "min": shape(fix(&self.min)),
            "max": shape(fix(&self.max)),
            "mean": shape(mean),
            "std": shape(std),
            "count": [self.n],
        })
    }
}

fn perr(path: &Path) -> impl Fn(parquet::errors::ParquetError) -> RecordError + '_ {
    move |e| RecordError::Export { path: path.to_path_buf(), message: e.to_string() }
}

fn ioerr(path: &Path) -> impl Fn(std::io::Error) -> RecordError + '_ {
    move |e| RecordError::Export { path: path.to_path_buf(), message: e.to_string() }
}

fn writer(path: &Path, schema: &str, kv: Vec<KeyValue>) -> Result<SerializedFileWriter<File>, RecordError> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(ioerr(d))?;
    }
    let schema = Arc::new(parse_message_type(schema).map_err(perr(path))?);
    let props = WriterProperties::builder().set_compression(Compression::ZSTD(ZstdLevel::default())).set_key_value_metadata(if kv.is_empty() { None } else { Some(kv) }).build();
    let f = File::create(path).map_err(ioerr(path))?;
    SerializedFileWriter::new(f, schema, Arc::new(props)).map_err(perr(path))
}

/// Writes the next column of a row group.
fn col<T: DataType>(rg: &mut SerializedRowGroupWriter<'_, File>, path: &Path, values: &[T::T], def: Option<&[i16]>, rep: Option<&[i16]>) -> Result<(), RecordError> {
    let mut c = rg.next_column().map_err(perr(path))?.ok_or_else(|| RecordError::Export { path: path.to_path_buf(), message: "schema has fewer columns than written".into() })?;
    c.typed::<T>().write_batch(values, def, rep).map_err(perr(path))?;
    c.close().map_err(perr(path))
}

/// A list column of fixed-length rows: levels for `rows` rows of `dim` values.
fn list_levels(rows: usize, dim: usize) -> (Vec<i16>, Vec<i16>) {
    let def = vec![1i16; rows * dim];
    let rep = (0..rows * dim).map(|i| if i % dim == 0 { 0 } else { 1 }).collect();
    (def, rep)
}

fn finish(w: SerializedFileWriter<File>, path: &Path) -> Result<(), RecordError> {
    let f = w.into_inner().map_err(perr(path))?;
    f.sync_all().map_err(ioerr(path))
}

/// A row of meta/episodes: index, task, length, first and one past the last
/// frame index, and the simulated anatomy (-1 for a real rig's episode).
/// index, task, length, from, to, anatomy, outcome (the operator's mark).
type EpisodeRow = (i64, String, i64, i64, i64, i64, &'static str);

/// Exports the recordings (files or folders of them) to `out`.
/// `progress(done, total)` is called after each episode.
pub fn export(recordings: &[PathBuf], out: &Path, progress: impl FnMut(usize, usize)) -> Result<ExportSummary, RecordError> {
    export_dataset(&Dataset::from_files(recordings)?, out, progress)
}

/// `export` of a dataset already opened (and screened).
pub fn export_dataset(ds: &Dataset, out: &Path, mut progress: impl FnMut(usize, usize)) -> Result<ExportSummary, RecordError> {
    let Some(first) = ds.episodes.first() else {
        return Err(RecordError::Dataset { path: out.to_path_buf(), message: "no recordings were given; name .mcap files or folders of them".into() });
    };
    let (fps, w, h) = (first.meta.fps, first.meta.camera_width, first.meta.camera_height);
    for e in &ds.episodes {
        if (e.meta.fps - fps).abs() > 1e-9 || e.meta.camera_width != w || e.meta.camera_height != h {
            return Err(RecordError::Dataset {
                path: e.path.clone(),
                message: format!("has {} fps and a {}x{} camera, but {} has {fps} fps and {w}x{h}; export episodes of one rate and camera size together", e.meta.fps, e.meta.camera_width, e.meta.camera_height, first.path.display()),
            });
        }
    }
    if out.join("meta").join("info.json").exists() {
        return Err(RecordError::Export { path: out.to_path_buf(), message: "already holds a LeRobot dataset; choose another --out or remove it".into() });
    }

    let data_path = out.join("data/chunk-000/file-000.parquet");
    let mut data = writer(&data_path, DATA_SCHEMA, Vec::new())?;
    let mut tasks: Vec<String> = Vec::new();
    let mut st_state = Stats::new(3);
    let mut st_action = Stats::new(3);
    let mut st_ts = Stats::new(1);
    let mut st_frame = Stats::new(1);
    let mut st_ep = Stats::new(1);
    let mut st_index = Stats::new(1);
    let mut st_task = Stats::new(1);
    let mut st_image = Stats::new(3);
    let mut episodes_rows: Vec<EpisodeRow> = Vec::new();
    let mut index: i64 = 0;
    let total = ds.episodes.len();

    for (ep_index, e) in ds.episodes.iter().enumerate() {
        let task = e.meta.goal.clone();
        let task_index = match tasks.iter().position(|t| *t == task) {
            Some(i) => i,
            None => {
                tasks.push(task.clone());
                tasks.len() - 1
            }
        } as i64;
        // One episode in memory at a time: its ticks with the frame before each.
        let mut r = EpisodeReader::open(&e.path)?;
        let mut rows: Vec<(TickRecord, EncodedFrame)> = Vec::new();
        let mut last: Option<EncodedFrame> = None;
        while let Some(item) = r.next_item() {
            match item? {
                Item::Frame(f) => {
                    f.check_size(&e.path, &e.meta)?;
                    last = Some(f);
                }
                Item::Tick(t) => {
                    if let Some(f) = &last {
                        rows.push((t, f.clone()));
                    }
                }
                Item::Event(_) => {}
            }
        }
        // The action is the next tick's state, so the last tick has none.
        let n = rows.len().saturating_sub(1);
        if n == 0 {
            progress(ep_index + 1, total);
            continue;
        }
        let mut rg = data.next_row_group().map_err(perr(&data_path))?;
        let ts: Vec<f32> = (0..n).map(|i| (i as f64 / fps) as f32).collect();
        let frame_index: Vec<i64> = (0..n as i64).collect();
        let ep_col = vec![ep_index as i64; n];
        let idx: Vec<i64> = (index..index + n as i64).collect();
        let task_col = vec![task_index; n];
        let state: Vec<f32> = rows[..n].iter().flat_map(|(t, _)| t.commanded.to_array()).collect();
        // A relabelled rollout's action is the supervising operator's stick (what trains), not what the policy sent.
        let relabelled = e.meta.labels == super::Labels::Stick;
        let action: Vec<f32> = rows[1..].iter().flat_map(|(t, _)| if relabelled { t.joystick.to_array() } else { t.commanded.to_array() }).collect();
        let images: Vec<ByteArray> = rows[..n].iter().map(|(_, f)| ByteArray::from(f.data.clone())).collect();
        let (ldef, lrep) = list_levels(n, 3);
        col::<FloatType>(&mut rg, &data_path, &ts, None, None)?;
        col::<Int64Type>(&mut rg, &data_path, &frame_index, None, None)?;
        col::<Int64Type>(&mut rg, &data_path, &ep_col, None, None)?;
        col::<Int64Type>(&mut rg, &data_path, &idx, None, None)?;
        col::<Int64Type>(&mut rg, &data_path, &task_col, None, None)?;
        col::<FloatType>(&mut rg, &data_path, &state, Some(&ldef), Some(&lrep))?;
        col::<FloatType>(&mut rg, &data_path, &action, Some(&ldef), Some(&lrep))?;
        // bytes present (def 2), path null (def 1).
        col::<ByteArrayType>(&mut rg, &data_path, &images, Some(&vec![2; n]), None)?;
        col::<ByteArrayType>(&mut rg, &data_path, &[], Some(&vec![1; n]), None)?;
        rg.close().map_err(perr(&data_path))?;

        for i in 0..n {
            st_state.add(&state[i * 3..i * 3 + 3].iter().map(|v| *v as f64).collect::<Vec<_>>());
            st_action.add(&action[i * 3..i * 3 + 3].iter().map(|v| *v as f64).collect::<Vec<_>>());
            st_ts.add(&[ts[i] as f64]);
            st_frame.add(&[i as f64]);
            st_ep.add(&[ep_index as f64]);
            st_index.add(&[idx[i] as f64]);
            st_task.add(&[task_index as f64]);
        }
        for (_, f) in rows[..n].iter().step_by(IMAGE_STATS_EVERY) {
            let fr = f.decode(&e.path, &e.meta)?;
            let mut s = [0f64; 3];
            let mut mn = [255u8; 3];
            let mut mx = [0u8; 3];
            let mut sq = [0f64; 3];
            for px in fr.rgb.chunks_exact(3) {
                for c in 0..3 {
                    let v = px[c] as f64 / 255.0;
                    s[c] += v;
                    sq[c] += v * v;
                    mn[c] = mn[c].min(px[c]);
                    mx[c] = mx[c].max(px[c]);
                }
            }
            let count = (fr.rgb.len() / 3).max(1) as f64;
            // Each sampled frame adds its per-channel mean; the spread uses
            // the pixel moments, so std is of pixels, as LeRobot computes it.
            st_image.n += 1;
            for c in 0..3 {
                st_image.sum[c] += s[c] / count;
                st_image.sum_sq[c] += sq[c] / count;
                st_image.min[c] = st_image.min[c].min(mn[c] as f64 / 255.0);
                st_image.max[c] = st_image.max[c].max(mx[c] as f64 / 255.0);
            }
        }
        episodes_rows.push((ep_index as i64, task, n as i64, index, index + n as i64, e.meta.anatomy().map_or(-1, |a| a as i64), super::outcome_of(&e.path).word()));
        index += n as i64;
        progress(ep_index + 1, total);
    }
    finish(data, &data_path)?;

    // meta/episodes
    let ep_path = out.join("meta/episodes/chunk-000/file-000.parquet");
    let mut epw = writer(&ep_path, EPISODES_SCHEMA, Vec::new())?;
    {
        let m = episodes_rows.len();
        let mut rg = epw.next_row_group().map_err(perr(&ep_path))?;
        let ints = |f: &dyn Fn(&EpisodeRow) -> i64| -> Vec<i64> { episodes_rows.iter().map(f).collect() };
        col::<Int64Type>(&mut rg, &ep_path, &ints(&|r| r.0), None, None)?;
        let names: Vec<ByteArray> = episodes_rows.iter().map(|r| ByteArray::from(r.1.as_str())).collect();
        col::<ByteArrayType>(&mut rg, &ep_path, &names, Some(&vec![1; m]), Some(&vec![0; m]))?;
        col::<Int64Type>(&mut rg, &ep_path, &ints(&|r| r.2), None, None)?;
        col::<Int64Type>(&mut rg, &ep_path, &vec![0; m], None, None)?;
        col::<Int64Type>(&mut rg, &ep_path, &vec![0; m], None, None)?;
        col::<Int64Type>(&mut rg, &ep_path, &ints(&|r| r.3), None, None)?;
        col::<Int64Type>(&mut rg, &ep_path, &ints(&|r| r.4), None, None)?;
        col::<Int64Type>(&mut rg, &ep_path, &vec![0; m], None, None)?;
        col::<Int64Type>(&mut rg, &ep_path, &vec![0; m], None, None)?;
        col::<Int64Type>(&mut rg, &ep_path, &ints(&|r| r.5), None, None)?;
        let outcomes: Vec<ByteArray> = episodes_rows.iter().map(|r| ByteArray::from(r.6)).collect();
        col::<ByteArrayType>(&mut rg, &ep_path, &outcomes, None, None)?;
        rg.close().map_err(perr(&ep_path))?;
    }
    finish(epw, &ep_path)?;

    // meta/tasks.parquet: pandas reads it with the task string as the index.
    let tasks_path = out.join("meta/tasks.parquet");
    let pandas = json!({
        "index_columns": ["task"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "cathnav", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"
    });
    let mut tw = writer(&tasks_path, TASKS_SCHEMA, vec![KeyValue::new("pandas".into(), pandas.to_string())])?;
    {
        let mut rg = tw.next_row_group().map_err(perr(&tasks_path))?;
        col::<Int64Type>(&mut rg, &tasks_path, &(0..tasks.len() as i64).collect::<Vec<_>>(), None, None)?;
        let names: Vec<ByteArray> = tasks.iter().map(|t| ByteArray::from(t.as_str())).collect();
        col::<ByteArrayType>(&mut rg, &tasks_path, &names, None, None)?;
        rg.close().map_err(perr(&tasks_path))?;
    }
    finish(tw, &tasks_path)?;

    let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
    let axes = json!(["translation", "rotation", "knob"]);
    let info = json!({
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "cathnav_three_axis_catheter",
        "total_episodes": episodes_rows.len(),
        "total_frames": index,
        "total_tasks": tasks.len(),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": fps,
        "splits": {"train": format!("0:{}", episodes_rows.len())},
        "data_path": DATA_PATH,
        "video_path": null,
        "features": {
            "observation.state": {"dtype": "float32", "shape": [3], "names": axes},
            "action": {"dtype": "float32", "shape": [3], "names": axes},
            IMAGE_KEY: {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channel"]},
            "timestamp": scalar("float32"),
            "frame_index": scalar("int64"),
            "episode_index": scalar("int64"),
            "index": scalar("int64"),
            "task_index": scalar("int64"),
        }
    });
    let stats = json!({
        "observation.state": st_state.json(false),
        "action": st_action.json(false),
        IMAGE_KEY: st_image.json(true),
        "timestamp": st_ts.json(false),
        "frame_index": st_frame.json(false),
        "episode_index": st_ep.json(false),
        "index": st_index.json(false),
        "task_index": st_task.json(false),
    });
    // info.json last: it marks a whole export (a rerun after a crash writes it again).
    for (name, v) in [("stats.json", stats), ("info.json", info)] {
        let p = out.join("meta").join(name);
        let text = serde_json::to_string_pretty(&v).map_err(|e| RecordError::Export { path: p.clone(), message: e.to_string() })?;
        crate::atomic::write(&p, text).map_err(ioerr(&p))?;
    }
    Ok(ExportSummary { out: out.to_path_buf(), episodes: episodes_rows.len(), frames: index as u64, tasks })
}
