//! `cathnav inspect`, `cathnav export lerobot`, `cathnav sim generate` and
//! `cathnav record-bench`: the command-line side of recordings.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};

use crate::record::{self, EpisodeRecorder, ImageFormat, RecordError, reader::EpisodeReader};
use crate::rig::{Event, EventKind, Frame, Target, TickRecord, Timestamp, parse_targets};
use crate::sim::{ExpertEpisode, Phantom, SimConfig, sub_seed};

#[derive(clap::Args, Debug)]
pub struct InspectArgs {
    /// A recording (.mcap or .mcap.partial), with --splits a dataset folder,
    /// or a checkpoint folder (holding policy.toml).
    pub path: PathBuf,
    /// For a checkpoint: print it as JSON.
    #[arg(long)]
    pub json: bool,
    /// Print the paper's Table I (splits and their statistics) for a dataset folder.
    #[arg(long)]
    pub splits: bool,
    /// Write a repaired, properly closed copy of the recording to --out.
    #[arg(long, requires = "out")]
    pub repair: bool,
    /// With --repair: the new file for the copy, in another folder than the
    /// recording's (a copy beside it would count as a second episode there).
    #[arg(long, value_name = "FILE", requires = "repair")]
    pub out: Option<PathBuf>,
    /// With --repair: write over --out if it exists.
    #[arg(long, requires = "out")]
    pub force: bool,
}

#[derive(clap::Subcommand, Debug)]
pub enum ExportCommand {
    /// A LeRobotDataset v3.0 (meta/, data/; camera frames as images in the parquet).
    Lerobot {
        /// The dataset folder to create (new or empty).
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Write over a folder that already holds files.
        #[arg(long)]
        force: bool,
        /// Export only the episodes marked so (the console's `m` mark), e.g.
        /// `succeeded` or `succeeded,unmarked`; default: all of them.
        #[arg(long, value_delimiter = ',', value_parser = outcome_word)]
        outcome: Vec<record::EpisodeOutcome>,
        /// Recordings that are not whole: skip them, or export what of
        /// them can be read.
        #[arg(long, value_enum, default_value = "skip")]
        damaged: record::Damaged,
        /// Recordings, or folders of them.
        #[arg(required = true)]
        recordings: Vec<PathBuf>,
    },
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageKind {
    Jpeg,
    Png,
}

#[derive(clap::Args, Debug)]
pub struct ImageArgs {
    /// How frames are stored: jpeg (small) or png (lossless).
    #[arg(long, value_enum, default_value = "jpeg")]
    pub image_format: ImageKind,
    /// JPEG quality, 1 to 100.
    #[arg(long, default_value_t = 90, value_parser = clap::value_parser!(u8).range(1..=100))]
    pub jpeg_quality: u8,
}

impl ImageArgs {
    pub fn format(&self) -> ImageFormat {
        match self.image_format {
            ImageKind::Jpeg => ImageFormat::Jpeg { quality: self.jpeg_quality },
            ImageKind::Png => ImageFormat::Png,
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct GenerateArgs {
    /// Episodes per target (1 or more).
    #[arg(long, default_value_t = 5, value_parser = super::count::<u32>)]
    pub episodes: u32,
    #[arg(long, default_value_t = 1, value_parser = super::seed, allow_negative_numbers = true)]
    pub seed: u64,
    /// The dataset folder (created if missing; episodes already in it are kept).
    #[arg(long, default_value = "recordings/sim-paper")]
    pub out: PathBuf,
    /// Targets to record, e.g. P1..P9, P1,P3 or all.
    #[arg(long, default_value = "all", value_parser = super::targets)]
    pub targets: String,
    /// Anatomies to record in, e.g. 1..50 or 7 (default: the one --anatomy names, 0 without it).
    /// Episodes of anatomy N are named aNNNN-P3-ep000.mcap; anatomy 0's keep P3-ep000.mcap.
    #[arg(long, value_name = "A..B", value_parser = super::anatomy_range)]
    pub anatomies: Option<(u64, u64)>,
    /// Record only this shard's share, e.g. 2/8 (every 8th episode from the 2nd):
    /// shards run on separate machines into separate folders merge into the
    /// same dataset one run makes (the same names, seeds and bytes).
    #[arg(long, value_name = "I/N", value_parser = shard)]
    pub shard: Option<(u64, u64)>,
    #[command(flatten)]
    pub image: ImageArgs,
    /// Fsync every closed chunk (survives a power cut, not only a crash; slow on slow disks).
    #[arg(long)]
    pub fsync_chunks: bool,
    /// Print each tick as it is written (for crash tests).
    #[arg(long, hide = true)]
    pub log_ticks: bool,
}

#[derive(clap::Args, Debug)]
pub struct RecordBenchArgs {
    #[arg(long, default_value_t = 224)]
    pub width: u32,
    #[arg(long, default_value_t = 224)]
    pub height: u32,
    /// Frames to write (1 or more).
    #[arg(long, default_value_t = 600, value_parser = super::count::<u64>)]
    pub frames: u64,
    /// The rate the recorder must keep up with (1 to 240).
    #[arg(long, default_value_t = 60.0, value_parser = super::fps)]
    pub fps: f64,
    #[command(flatten)]
    pub image: ImageArgs,
    /// Write frames that arrive compressed (a camera's own MJPEG), as they are.
    #[arg(long)]
    pub passthrough: bool,
    /// Folder for the scratch recording (default: the system's temp folder).
    #[arg(long)]
    pub dir: Option<PathBuf>,
}

pub fn inspect(a: InspectArgs) -> anyhow::Result<()> {
    if a.splits {
        let ds = record::Dataset::open(&a.path)?;
        for kind in record::SplitKind::ALL {
            for name in record::SplitName::ALL {
                ds.split_checked(kind, name)?;
            }
        }
        println!("dataset {} ({} episodes)", a.path.display(), ds.episodes.len());
        print!("{}", record::dataset::splits_table(&ds)?);
        let anatomies = ds.anatomies();
        if anatomies.len() >= 3 {
            let list = |n: record::SplitName| ds.anatomies_in(n).iter().map(|a| a.to_string()).collect::<Vec<_>>().join(", ");
            println!("anatomy split: train {} · val {} · test {}", list(record::SplitName::Train), list(record::SplitName::Val), list(record::SplitName::Test));
        }
        return Ok(());
    }
    // clap gives --repair and --out together or not at all.
    let _out = match &a.out {
        Some(out) => Some(repair_target_ok(&a.path, out, a.force)?),
        None => None,
    };
    let s = EpisodeReader::open(&a.path)?.summarize()?;
    print_summary(&s);
    if let Some(out) = &a.out {
        if !s.recovered && !s.partial {
            super::exit::bad_input!("{}: is whole; there is nothing to repair (no copy was written)", a.path.display());
        }
        if s.ticks == 0 {
            super::exit::bad_input!("{}: no tick of it can be read; there is nothing to keep (no copy was written)", a.path.display());
        }
        let r = record::reader::repair(&a.path, out)?;
        println!("repaired copy {}: kept {} ticks and {} frames ({:.2} s); lost {} ticks and {} frames", out.display(), r.ticks, r.frames, r.duration_s, s.ticks_lost, s.frames_lost);
    }
    Ok(())
}

/// A repaired copy goes to a new file in another folder than the damaged
/// one: beside it, a dataset would hold the episode twice, in two splits.
fn repair_target_ok(path: &Path, out: &Path, force: bool) -> anyhow::Result<crate::output::Claim> {
    let dir = |p: &Path| std::fs::canonicalize(p.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."))).ok();
    if dir(path).is_some() && dir(path) == dir(out) {
        super::exit::bad_input!("--out {}: is in the recording's own folder, where a dataset would count the copy as a second episode; write it to another folder (then move it over {} if it should replace it)", out.display(), path.display());
    }
    let claim = super::claim_out_file(out, force, "repaired copy")?;
    if force && out.exists() {
        // The recorder writes only new files; the old copy goes first.
        std::fs::remove_file(out).with_context(|| format!("--out {}: cannot remove it to write the copy over it", out.display()))?;
    }
    Ok(claim)
}

fn print_summary(s: &record::RecordingSummary) {
    println!("recording  {} ({:.1} MB)", s.path.display(), s.bytes as f64 / 1e6);
    let state = if s.recovered {
        let mut parts = Vec::new();
        if !s.loss.is_empty() {
            parts.push(format!(
                "{} damaged chunks and {} undecodable messages dropped, {} ticks and {} frames lost{}",
                s.loss.chunks,
                s.loss.messages,
                s.ticks_lost,
                s.frames_lost,
                s.loss.first.as_deref().map(|w| format!(" (first: {w})")).unwrap_or_default()
            ));
        }
        match &s.damage {
            Some(d) => parts.push(format!("read up to its last whole chunk ({d})")),
            None if !s.loss.is_empty() => {}
            None => parts.push("read up to its last whole chunk".to_string()),
        }
        format!("recovered: {}; every readable tick kept", parts.join("; "))
    } else {
        "whole (closed properly)".to_string()
    };
    println!("state      {state}{}", if s.partial { "; never closed (still .partial): use --repair" } else { "" });
    if let Some(m) = &s.meta {
        println!("episode    {}  scenario {}", m.episode_id, m.scenario);
        println!("goal       {}", m.goal);
        println!("operator   {}  ({}, seed {})", m.operator, m.source, m.seed);
        if let Some(n) = m.anatomy() {
            println!("anatomy    {n}{}", if n == 0 { " (the default phantom)" } else { "" });
        }
        let img = match m.image_format {
            ImageFormat::Jpeg { quality } => format!("jpeg q{quality}"),
            ImageFormat::Png => "png".into(),
        };
        println!("camera     {}x{} {img}  at {} fps", m.camera_width, m.camera_height, m.fps);
        println!("software   cathnav {}  format {}", m.software_version, m.format_version);
    }
    println!("outcome    {}", s.outcome);
    println!("duration   {:.2} s", s.duration_s);
    println!("ticks      {}  frames {}  events {}  interventions {}", s.ticks, s.frames, s.events, s.interventions);
    println!("channels");
    for c in &s.channels {
        println!("  {:<12} {:<26} {:<5} {} messages", c.topic, c.schema, c.encoding, c.messages);
    }
}

fn outcome_word(s: &str) -> Result<record::EpisodeOutcome, String> {
    record::EpisodeOutcome::from_word(s).ok_or_else(|| format!("`{s}` is not an outcome: give succeeded, failed or unmarked"))
}

pub fn export(c: ExportCommand) -> anyhow::Result<()> {
    match c {
        ExportCommand::Lerobot { out, recordings, damaged, force, outcome } => {
            let _out = super::claim_out(&out, force, "LeRobot dataset")?;
            let mut ds = record::Dataset::from_files(&recordings)?;
            screened(&mut ds, damaged)?;
            if !outcome.is_empty() {
                let before = ds.episodes.len();
                let marks: Vec<_> = ds.episodes.iter().map(|e| record::outcome_of(&e.path)).collect();
                let mut keep = marks.iter().map(|m| outcome.contains(m));
                ds.episodes.retain(|_| keep.next().unwrap_or(false));
                let wanted = outcome.iter().map(|o| o.word()).collect::<Vec<_>>().join(",");
                if ds.episodes.is_empty() {
                    let count = |o: record::EpisodeOutcome| marks.iter().filter(|m| **m == o).count();
                    use record::EpisodeOutcome as O;
                    super::exit::bad_input!(
                        "--outcome {wanted}: none of the {before} episodes is marked so ({} succeeded, {} failed, {} unmarked); nothing was written. Mark episodes in the console, or choose another outcome",
                        count(O::Succeeded),
                        count(O::Failed),
                        count(O::Unmarked)
                    );
                }
                println!("--outcome {wanted}: {} of {before} episodes", ds.episodes.len());
            }
            let bar = bar(0, "exporting");
            let s = record::lerobot::export_dataset(&ds, &out, |done, total| {
                bar.set_length(total as u64);
                bar.set_position(done as u64);
            })?;
            bar.finish_and_clear();
            println!("wrote LeRobotDataset v3.0 {} ({} episodes, {} frames, {} tasks)", s.out.display(), s.episodes, s.frames, s.tasks.len());
            Ok(())
        }
    }
}

/// Screens a dataset for damaged recordings, naming each and what was done
/// with it; an error when none is left.
pub(crate) fn screened(ds: &mut record::Dataset, policy: record::Damaged) -> anyhow::Result<()> {
    let damaged = ds.screen(policy);
    if damaged.is_empty() {
        return Ok(());
    }
    let done = match policy {
        record::Damaged::Skip => "skipped (--damaged use reads what of them is readable)",
        record::Damaged::Use => "used for what of them is readable (--damaged use)",
    };
    eprintln!("cathnav: {} damaged recordings {done}; {} whole ones used:", damaged.len(), ds.episodes.len() - if policy == record::Damaged::Use { damaged.len() } else { 0 });
    for (p, why) in &damaged {
        eprintln!("  {}: {why}", p.display());
    }
    if ds.episodes.is_empty() {
        super::exit::bad_input!("every recording is damaged; nothing is left to use (repair them with `cathnav inspect FILE --repair --out NEW`, or add --damaged use)");
    }
    Ok(())
}

pub(crate) fn bar(len: u64, what: &str) -> ProgressBar {
    let b = ProgressBar::new(len);
    let style = ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} episodes, {elapsed} (eta {eta})").unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> ");
    b.set_style(style);
    b.set_message(what.to_string());
    b
}

/// `I/N`: shard I of N, 1 <= I <= N.
fn shard(s: &str) -> Result<(u64, u64), String> {
    let bad = || format!("'{s}' is not a shard: write I/N with 1 <= I <= N, e.g. 2/8");
    let (i, n) = s.split_once('/').ok_or_else(bad)?;
    let (i, n) = (i.trim().parse::<u64>().map_err(|_| bad())?, n.trim().parse::<u64>().map_err(|_| bad())?);
    if i == 0 || n == 0 || i > n {
        return Err(bad());
    }
    Ok((i, n))
}

/// One episode of a generated dataset: its name and seed depend only on
/// the anatomy, the target and its number (so shards agree with one run).
fn episode_name(cfg: &SimConfig, t: Target, e: u32, seed: u64) -> (String, u64) {
    let key = match cfg.anatomy {
        0 => format!("episode/{t}/{e}"),
        n => format!("episode/a{n}/{t}/{e}"),
    };
    (format!("{}{t}-ep{e:03}", cfg.episode_prefix()), sub_seed(seed, &key))
}

pub fn generate(a: GenerateArgs, cfg: SimConfig) -> anyhow::Result<()> {
    let targets = parse_targets(&a.targets)?;
    // Two generators into one dataset would record the same episodes.
    let _out = super::claim_library(&a.out, "--out", "dataset")?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating the dataset folder {}", a.out.display()))?;
    let (first, last) = a.anatomies.unwrap_or((cfg.anatomy, cfg.anatomy));
    // Every episode of the run, in one order; a shard takes every Nth.
    let mut jobs = Vec::new();
    for anatomy in first..=last {
        for &t in &targets {
            for e in 0..a.episodes {
                jobs.push((anatomy, t, e));
            }
        }
    }
    if let Some((i, n)) = a.shard {
        jobs = jobs.into_iter().enumerate().filter(|(k, _)| *k as u64 % n == i - 1).map(|(_, j)| j).collect();
    }
    let bar = bar(jobs.len() as u64, "recording");
    let started = Instant::now();
    let (mut written, mut kept, mut redone, mut reached, mut ticks) = (0u32, 0u32, 0u32, 0u32, 0u64);
    let mut stdout = std::io::stdout().lock();
    for (anatomy, t, e) in jobs {
        let cfg = SimConfig { anatomy, ..cfg };
        let (id, seed) = episode_name(&cfg, t, e, a.seed);
        let path = a.out.join(format!("{id}.mcap"));
        bar.set_message(format!("recording {id}"));
        if path.exists() {
            // Kept only if it reads whole: a damaged one is moved aside
            // (nothing is deleted) and recorded again.
            match EpisodeReader::open(&path).and_then(|r| r.summarize()) {
                Ok(s) if !s.recovered => {
                    kept += 1;
                    bar.inc(1);
                    continue;
                }
                found => {
                    let why = match found {
                        Ok(s) => s.damage.or(s.loss.first).unwrap_or_else(|| "cut short".into()),
                        Err(e) => e.to_string(),
                    };
                    let aside = path.with_extension("mcap.damaged");
                    std::fs::rename(&path, &aside).with_context(|| format!("moving the damaged {} aside", path.display()))?;
                    bar.suspend(|| eprintln!("{}: damaged ({why}); moved to {} and recorded again", path.display(), aside.display()));
                    redone += 1;
                }
            }
        }
        // Drawn here, not for an episode kept: a new anatomy is checked with the expert first.
        let mut ep = ExpertEpisode::new(cfg, cfg.phantom()?, t, seed, true)?;
        let mut rec = EpisodeRecorder::create_with(&path, crate::learn::sim_episode_meta(&cfg, t, id.clone(), seed, a.image.format()), a.fsync_chunks)?;
        let stop = |rec: &EpisodeRecorder, e: RecordError| -> anyhow::Error {
            if let Some(ev) = rec.stop_event() {
                tracing::error!("{}", ev.text);
            }
            anyhow::Error::new(e)
        };
        rec.write_event(&Event::new(Timestamp::default(), EventKind::Recording, format!("recording {id} started"))).map_err(|e| stop(&rec, e))?;
        let mut last_time = Timestamp::default();
        while let Some(tick) = ep.next_tick() {
            if let Some(f) = &tick.frame {
                rec.write_frame(f).map_err(|e| stop(&rec, e))?;
            }
            rec.write_tick(&tick.record()).map_err(|e| stop(&rec, e))?;
            last_time = tick.time;
            ticks += 1;
            if a.log_ticks {
                let _ = writeln!(stdout, "tick {id} {}", tick.index);
                let _ = stdout.flush();
            }
        }
        let o = ep.outcome();
        if o.reached {
            reached += 1;
            rec.write_event(&Event::new(last_time, EventKind::GoalReached, format!("{t} reached after {:.2} s", o.time_s))).map_err(|e| stop(&rec, e))?;
        }
        rec.write_event(&Event::new(last_time, EventKind::Recording, format!("recording {id} stopped: episode over"))).map_err(|e| stop(&rec, e))?;
        rec.close()?;
        written += 1;
        if a.log_ticks {
            let _ = writeln!(stdout, "closed {id}");
            let _ = stdout.flush();
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    println!("wrote {written} episodes to {} ({kept} already there kept, {redone} damaged ones recorded again); {ticks} ticks in {secs:.1} s; the expert reached its target in {reached} of {written}", a.out.display());
    Ok(())
}

/// Writes synthetic frames as fast as it can: the recorder keeps up with
/// `fps` when its frames per second exceed it.
pub fn bench(a: RecordBenchArgs) -> anyhow::Result<()> {
    let dir = a.dir.clone().unwrap_or_else(std::env::temp_dir);
    let path = dir.join(format!("cathnav-record-bench-{}.mcap", std::process::id()));
    let mut cfg = SimConfig::default();
    cfg.camera.width = a.width;
    cfg.camera.height = a.height;
    cfg.fps = a.fps;
    let target = Target::new(1).map_err(anyhow::Error::msg)?;
    let mut rec = EpisodeRecorder::create(&path, crate::learn::sim_episode_meta(&cfg, target, "bench".into(), 0, a.image.format()))?;
    // Real pictures of the simulated rig at this size, at a few moments of
    // an episode, so JPEG has the work it has when recording.
    let mut frames = Vec::new();
    let phantom = Arc::new(Phantom::default());
    let mut ep = ExpertEpisode::new(cfg, phantom, target, 1, false)?;
    let mut n = 0u64;
    while frames.len() < 4 {
        if n.is_multiple_of(60) {
            let mut f = Frame::default();
            ep.rig.render(&mut f);
            frames.push(f);
        }
        if ep.next_tick().is_none() {
            break;
        }
        n += 1;
    }
    if frames.is_empty() {
        anyhow::bail!("the simulator gave no frame to record");
    }
    let t_enc = Instant::now();
    let c_enc = cpu_seconds();
    let mut buf = Vec::new();
    let reps = 5;
    for _ in 0..reps {
        for f in &frames {
            record::writer::encode_frame(f, a.image.format(), &mut buf).map_err(anyhow::Error::msg)?;
        }
    }
    let n_enc = (reps * frames.len()) as f64;
    let enc_ms = t_enc.elapsed().as_secs_f64() * 1e3 / n_enc;
    let enc_cpu_ms = cpu_seconds().zip(c_enc).map(|(b, a)| (b - a) * 1e3 / n_enc).unwrap_or(f64::NAN);
    let mut encoded = Vec::new();
    for f in &frames {
        let mut b = Vec::new();
        record::writer::encode_frame(f, a.image.format(), &mut b).map_err(anyhow::Error::msg)?;
        encoded.push(b);
    }
    let dt = 1e9 / a.fps;
    let cpu0 = cpu_seconds();
    let t0 = Instant::now();
    let mut worst = 0f64;
    for i in 0..a.frames {
        let ts = Timestamp { monotonic_ns: (i as f64 * dt) as u64, wall_ns: (i as f64 * dt) as u64 };
        let s = Instant::now();
        if a.passthrough {
            let data = &encoded[i as usize % encoded.len()];
            rec.writer().write_encoded(ts, a.image.format().name(), data)?;
        } else {
            let mut f = frames[i as usize % frames.len()].clone();
            f.time = ts;
            rec.write_frame(&f)?;
        }
        rec.write_tick(&TickRecord { tick: i, time: ts, ..Default::default() })?;
        worst = worst.max(s.elapsed().as_secs_f64());
    }
    rec.close()?;
    let secs = t0.elapsed().as_secs_f64();
    let cpu = cpu_seconds().zip(cpu0).map(|(b, a)| b - a);
    let bytes = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    let _ = std::fs::remove_file(&path);
    let rate = a.frames as f64 / secs;
    println!(
        "{}x{} {}{}: {} frames in {secs:.2} s = {rate:.1} frames/s on one thread (needs {}); worst frame {:.1} ms (budget {:.1} ms); {:.1} KB/frame",
        a.width,
        a.height,
        a.image.format().name(),
        if a.passthrough { " (passed through)" } else { "" },
        a.frames,
        a.fps,
        worst * 1e3,
        1e3 / a.fps,
        bytes as f64 / a.frames as f64 / 1e3
    );
    println!("image compression alone: {enc_ms:.1} ms/frame wall, {enc_cpu_ms:.1} ms CPU");
    if let Some(cpu) = cpu {
        // CPU time does not count the time other programs had the core.
        let per = cpu / a.frames as f64;
        println!("CPU time {:.2} ms/frame: one core would record {:.0} frames/s (needs {})", per * 1e3, 1.0 / per.max(1e-9), a.fps);
    }
    println!("keeps up: {}", if rate >= a.fps { "yes" } else { "no" });
    Ok(())
}

/// This process's user + system CPU seconds (Linux), None elsewhere.
fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised name: utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}
