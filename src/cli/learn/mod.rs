//! `cathnav cache`, `train`, `eval`, `trial`, `train-bench`, `curve`,
//! `train-perception`, `show-perception`, `report`: learning from
//! demonstrations (manual/training.md). One file per job: training and
//! its data (training.rs), evaluation and closed-loop trials (trials.rs), the
//! trained perception and the curve (perception.rs).

mod perception;
mod training;
mod trials;

pub use perception::{CurveArgs, ShowPerceptionArgs, TrainPerceptionArgs, curve, show_perception, train_perception};
pub use training::{CacheArgs, DataArgs, TrainArgs, TrainBenchArgs, cache, train, train_bench};
pub use trials::{EvalArgs, TrialArgs, eval, trial};

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use tch::Device;

use crate::learn::cache::{Bar, FeatureCache, default_cache_root};
use crate::policy::encoder::{Encoder, EncoderConfig, EncoderSource};
use crate::record::dataset::Dataset;

#[derive(clap::Subcommand, Debug)]
pub enum LearnCommand {
    /// Encodes every frame of a dataset once into the feature cache (resumable).
    Cache(CacheArgs),
    /// Trains DINO-CVA (or the LSTM baseline, or an ablation) as the paper.
    Train(TrainArgs),
    /// Per-axis MSE, RMSE, MAE, R2 on a split's test set (Tables II and III).
    Eval(EvalArgs),
    /// Closed-loop trials: the policy steers the simulated rig to its goals.
    Trial(TrialArgs),
    /// Training throughput (windows/s) on synthetic cached tokens.
    TrainBench(TrainBenchArgs),
    /// Success against the number of training anatomies (or any count), a
    /// plot from the trials.csv of `trial --out` runs.
    Curve(CurveArgs),
    /// Trains a perception on the simulator's labels of every frame: a CNN
    /// that reads the frame and the goal and gives the ceiling's tokens.
    TrainPerception(TrainPerceptionArgs),
    /// Draws what a trained perception sees beside the truth, on frames of
    /// anatomies it never trained on (a PNG).
    ShowPerception(ShowPerceptionArgs),
    /// A trial's table from its files alone: a console trial's folder, a
    /// folder of recordings, or a `trial --out` folder; per target, with
    /// Wilson intervals, takeovers, time to goal and wall contacts; as CSV
    /// and a PNG (manual/trials.md).
    Report(ReportArgs),
}

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// The trial's folder (its episodes are counted), a folder of
    /// recordings, or a `cathnav trial --out` folder (its trials.csv).
    pub dir: PathBuf,
    /// A second trial's folder, set beside the first (two policies).
    #[arg(long, value_name = "DIR2")]
    pub against: Option<PathBuf>,
    /// Where report.md, report.csv and report.png go [default: DIR/report].
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Write over a report already in --out.
    #[arg(long)]
    pub force: bool,
}

pub fn run(c: LearnCommand) -> anyhow::Result<()> {
    match c {
        LearnCommand::Cache(a) => cache(a),
        LearnCommand::Train(a) => train(a),
        LearnCommand::Eval(a) => eval(a),
        LearnCommand::Trial(a) => trial(a),
        LearnCommand::TrainBench(a) => train_bench(a),
        LearnCommand::Curve(a) => curve(a),
        LearnCommand::TrainPerception(a) => train_perception(a),
        LearnCommand::ShowPerception(a) => show_perception(a),
        LearnCommand::Report(a) => report(a),
    }
}

fn report(a: ReportArgs) -> anyhow::Result<()> {
    use crate::learn::report;
    let read = |d: &std::path::Path| -> anyhow::Result<(String, report::Attempts)> {
        let name = d.file_name().map_or_else(|| d.display().to_string(), |n| n.to_string_lossy().into_owned());
        match report::read(d) {
            Ok(at) => Ok((name, at)),
            Err(e) => super::exit::bad_input!("{e}"),
        }
    };
    let first = read(&a.dir)?;
    let second = a.against.as_deref().map(read).transpose()?;
    let out = a.out.clone().unwrap_or_else(|| a.dir.join("report"));
    let _claim = crate::output::files_in(&out, &["report.md", "report.csv", "report.png"], "--out", "trial report", a.force)?;
    let t1 = report::table(&first.1.rows);
    let t2 = second.as_ref().map(|(_, at)| report::table(&at.rows));
    let title = match &second {
        None => format!("Trial report: {} ({} attempts, from its {})", first.0, first.1.rows.len(), first.1.kind),
        Some((n, at)) => format!("Trial reports: {} ({} attempts) against {n} ({} attempts)", first.0, first.1.rows.len(), at.rows.len()),
    };
    let against = second.as_ref().zip(t2.as_deref()).map(|((n, _), t)| (n.as_str(), t));
    let mut md = report::markdown(&title, (&first.0, &t1), against);
    for (name, at) in std::iter::once(&first).chain(second.iter()) {
        for (f, why) in &at.skipped {
            md += &format!(
                "
- {name}: {} {why}",
                f.display()
            );
        }
    }
    let mut reports: Vec<(&str, &[report::ReportRow])> = vec![(&first.0, &t1)];
    if let (Some((n, _)), Some(t)) = (&second, &t2) {
        reports.push((n, t));
    }
    crate::learn::write_file(&out.join("report.md"), &md)?;
    crate::learn::write_file(&out.join("report.csv"), report::csv(&reports))?;
    let png = out.join("report.png");
    crate::atomic::write_with(&png, |tmp| report::plot(&reports, &title, tmp)).with_context(|| format!("writing {}", png.display()))?;
    println!("{md}");
    println!("\nwrote {}", out.display());
    Ok(())
}

fn encoder_of(preset: &str, spec: Option<&str>) -> anyhow::Result<EncoderSource> {
    let config = EncoderConfig::for_preset(preset);
    match spec {
        None => Ok(EncoderSource::Synthetic { seed: 1, config }),
        // The ceiling: the simulator's ground truth in place of frame tokens.
        Some("truth") => Ok(EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config, seen_by: None }),
        // Two stages: the truth's layout as a trained perception sees it.
        Some(s) if s.starts_with("perception:") => {
            let dir = PathBuf::from(&s["perception:".len()..]);
            let dir = std::fs::canonicalize(&dir).unwrap_or(dir);
            crate::learn::perception::Perception::load(&dir, Device::Cpu)?;
            Ok(EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config, seen_by: Some(dir) })
        }
        Some(s) => match s.strip_prefix("synthetic:") {
            Some(seed) => Ok(EncoderSource::Synthetic { seed: seed.parse().with_context(|| format!("encoder `{s}`: the seed must be a whole number"))?, config }),
            None => {
                let path = std::fs::canonicalize(s).unwrap_or_else(|_| PathBuf::from(s));
                let e = Encoder::load(&path, None, Device::Cpu)?;
                Ok(EncoderSource::File { path, config: Some(e.config) })
            }
        },
    }
}

/// The dataset's cache, encoding a frame every `frame_step` ticks (1: every frame).
fn open_cache(d: &DataArgs, ds: &Dataset, src: &EncoderSource, frame_step: u64) -> anyhow::Result<FeatureCache> {
    let root = d.with.cache.clone().unwrap_or_else(|| default_cache_root(&d.data));
    let started = Instant::now();
    let c = FeatureCache::open_or_build_every(ds, &root, src, frame_step, &mut Bar(None))?;
    if frame_step > 1 {
        eprintln!("the cache encodes every {frame_step}th frame (and each episode's last), for a window at 1/{frame_step} of the recordings' rate");
    }
    eprintln!("feature cache {} ({} frames, {} tokens of {}; ready in {:.1} s)", c.dir.display(), c.frames(), c.index.tokens, c.index.dim, started.elapsed().as_secs_f64());
    Ok(c)
}

/// The dataset, screened for damaged recordings as `--damaged` says.
fn open_dataset(d: &DataArgs) -> anyhow::Result<Dataset> {
    let mut ds = Dataset::open(&d.data)?;
    super::record::screened(&mut ds, d.with.damaged)?;
    Ok(ds)
}
