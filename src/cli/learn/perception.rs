//! `cathnav train-perception`, `show-perception` and `curve`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, bail};
use tch::Device;

use super::{DataArgs, open_dataset};
use crate::learn::trial;
use crate::record::dataset::{SplitKind, SplitName};

#[derive(clap::Args, Debug)]
pub struct TrainPerceptionArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Which episodes train and which validate (anatomy: whole anatomies held out).
    #[arg(long, value_enum, default_value = "anatomy")]
    pub split: SplitKind,
    /// The folder for perception.safetensors, perception.toml and report.md.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Write over an --out folder that already holds files.
    #[arg(long)]
    pub force: bool,
    #[arg(long, default_value_t = 6, value_parser = crate::cli::count::<usize>)]
    pub epochs: usize,
    #[arg(long, default_value_t = 64, value_parser = crate::cli::count::<usize>)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 1, value_parser = crate::cli::seed, allow_negative_numbers = true)]
    pub seed: u64,
    /// Read a frame every N ticks (and each episode's last).
    #[arg(long, value_name = "N", default_value_t = 6, value_parser = clap::value_parser!(u64).range(1..=60))]
    pub frame_step: u64,
    /// The pictures' size, pixels (a multiple of 8).
    #[arg(long, default_value_t = 64)]
    pub size: i64,
    /// The first layer's channels.
    #[arg(long, default_value_t = 32)]
    pub channels: i64,
    /// Random shift augmentation, pixels either way (0: none).
    #[arg(long, default_value_t = 2)]
    pub shift: i64,
    /// The patch channels' weight in the loss.
    #[arg(long, default_value_t = 1.0)]
    pub patch_weight: f64,
    /// What chooses the epoch kept: `all` (features and patches, as the
    /// loss weighs them) or `features` (the features alone: the patches'
    /// error can rise while what the head needs most still improves).
    #[arg(long, value_enum, default_value_t = crate::learn::perception::ChooseBy::All)]
    pub choose_by: crate::learn::perception::ChooseBy,
}

#[derive(clap::Args, Debug)]
pub struct ShowPerceptionArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// The perception (`train-perception --out`).
    #[arg(long, value_name = "DIR")]
    pub perception: PathBuf,
    /// The split whose test part is drawn (anatomy: anatomies it never trained on).
    #[arg(long, value_enum, default_value = "anatomy")]
    pub split: SplitKind,
    /// The PNG to write.
    #[arg(long, value_name = "PNG")]
    pub out: PathBuf,
    /// Write over --out if it exists.
    #[arg(long)]
    pub force: bool,
}

/// Draws, on frames of anatomies the perception never saw, what it sees beside the truth.
pub fn show_perception(a: ShowPerceptionArgs) -> anyhow::Result<()> {
    tch::set_num_threads(a.data.with.threads.max(1));
    let _out = crate::cli::claim_out_file(&a.out, a.force, "picture")?;
    let p = crate::learn::perception::Perception::load(&a.perception, Device::Cpu)?;
    let ds = open_dataset(&a.data)?;
    // Three episodes of different test anatomies, four frames each.
    let mut picked: Vec<&crate::record::EpisodeInfo> = Vec::new();
    for e in ds.split_checked(a.split, SplitName::Test)? {
        if picked.len() < 3 && picked.iter().all(|p| p.meta.anatomy() != e.meta.anatomy()) {
            picked.push(e);
        }
    }
    // How well it sees the test anatomies, which chose nothing (the epoch was the validation part's).
    let test = ds.split_checked(a.split, SplitName::Test)?;
    let set = crate::learn::perception::samples(&test, p.config, 6, &mut |_, _| {})?;
    let seen = crate::learn::perception::evaluate(&p, &set, 256)?;
    let tested = ds.split_anatomies(a.split, SplitName::Test);
    let which = match crate::learn::perception::trained_among(&p.trained_on, &tested) {
        Some(both) if both.is_empty() => "anatomies it never trained on".to_string(),
        Some(both) => format!("anatomies {} of them trained it: seen in-sample", crate::learn::perception::ranges(&both)),
        None => "which anatomies trained it is not recorded".to_string(),
    };
    let title = format!("Perception {} on the {} split's test set ({} episodes, {} frames, every sixth; {which})", a.perception.display(), a.split.name(), test.len(), set.len());
    println!("{}", crate::learn::perception::markdown(&title, &seen));
    let img = crate::learn::perception::sheet(&picked, &p, 4)?;
    crate::sim::sheet::save_png(&img, &a.out)?;
    let names: Vec<String> = picked.iter().map(|e| format!("{} ({})", e.meta.episode_id, e.meta.anatomy().map_or("real".into(), |n| format!("anatomy {n}")))).collect();
    println!("wrote {} (four frames each of {}; the truth green, the perception's magenta: tip ring and heading, next bifurcation square, target cross, bars: the distance to the next bifurcation)", a.out.display(), names.join(", "));
    Ok(())
}

pub fn train_perception(a: TrainPerceptionArgs) -> anyhow::Result<()> {
    use crate::learn::perception::{self, PerceptionConfig, PerceptionTraining};
    tch::set_num_threads(a.data.with.threads.max(1));
    let _out = crate::cli::claim_out(&a.out, a.force, "perception")?;
    let ds = open_dataset(&a.data)?;
    let config = PerceptionConfig { size: a.size, channels: a.channels, ..Default::default() };
    let t0 = Instant::now();
    let read = |name: SplitName| -> anyhow::Result<perception::Samples> {
        let eps = ds.split_checked(a.split, name)?;
        let bar = crate::cli::record::bar(eps.len() as u64, &format!("reading the {} frames", name.name()));
        let s = perception::samples(&eps, config, a.frame_step, &mut |done, _| bar.set_position(done as u64))?;
        bar.finish_and_clear();
        Ok(s)
    };
    let train_set = read(SplitName::Train)?;
    let val_set = read(SplitName::Val)?;
    println!("{} training frames ({} anatomies), {} validation frames ({} anatomies), read in {:.0} s", train_set.len(), distinct(&train_set.anatomies), val_set.len(), distinct(&val_set.anatomies), t0.elapsed().as_secs_f64());
    let o = PerceptionTraining { epochs: a.epochs, batch: a.batch, lr: a.lr, seed: a.seed, shift: a.shift, patch_weight: a.patch_weight, choose_by: a.choose_by };
    let t1 = Instant::now();
    let (mut p, seen) = perception::train(&train_set, &val_set, config, o, Device::Cpu, &mut |line| println!("{line}"))?;
    // Which anatomies it has seen: a head trained on them, or a test on them, is in-sample.
    p.trained_on = ds.split_anatomies(a.split, SplitName::Train);
    p.save(&a.out)?;
    let title = format!("Perception on the {} split's validation set ({} frames, anatomies held out of training), trained {:.1} min", a.split.name(), val_set.len(), t1.elapsed().as_secs_f64() / 60.0);
    let md = perception::markdown(&title, &seen);
    crate::atomic::write(&a.out.join("report.md"), &md).with_context(|| format!("writing {}", a.out.join("report.md").display()))?;
    println!("{md}");
    println!("wrote {}", a.out.display());
    Ok(())
}

fn distinct(v: &[u64]) -> usize {
    v.iter().collect::<std::collections::BTreeSet<_>>().len()
}

#[derive(clap::Args, Debug)]
pub struct CurveArgs {
    /// A point of the held-out line: the count (training anatomies) and a
    /// `trial --out` folder (its trials.csv), e.g. 30=trials/k30-heldout
    #[arg(long = "point", value_name = "N=DIR", required = true, value_parser = curve_point)]
    pub points: Vec<(f64, PathBuf)>,
    /// A point of a second line (trials on the training anatomies)
    #[arg(long = "seen", value_name = "N=DIR", value_parser = curve_point)]
    pub seen: Vec<(f64, PathBuf)>,
    /// The first line's name
    #[arg(long, default_value = "held-out anatomies")]
    pub label: String,
    #[arg(long, default_value = "Closed-loop success against the number of training anatomies")]
    pub title: String,
    #[arg(long, default_value = "training anatomies")]
    pub x_label: String,
    /// The PNG to write
    #[arg(long, value_name = "PNG")]
    pub out: PathBuf,
    /// Write over --out if it exists.
    #[arg(long)]
    pub force: bool,
}

fn curve_point(s: &str) -> Result<(f64, PathBuf), String> {
    let (n, dir) = s.split_once('=').ok_or_else(|| format!("`{s}` is not N=DIR (e.g. 30=trials/k30)"))?;
    let n: f64 = n.trim().parse().map_err(|_| format!("`{n}` in `{s}` is not a number (N=DIR, e.g. 30=trials/k30)"))?;
    if !(n.is_finite() && n > 0.0) {
        return Err(format!("`{s}`: N must be above 0 (the axis is logarithmic)"));
    }
    Ok((n, PathBuf::from(dir)))
}

/// Each point's success with its 95 % interval, printed and plotted.
pub fn curve(a: CurveArgs) -> anyhow::Result<()> {
    use crate::learn::plots::{CurvePoint, wilson};
    let read = |(x, dir): &(f64, PathBuf)| -> anyhow::Result<CurvePoint> {
        let file = dir.join("trials.csv");
        let text = crate::files::read_to_string(&file).with_context(|| format!("cannot read {} (a folder `cathnav trial --out` wrote)", file.display()))?;
        let (k, n) = trial::reached_in_csv(&text).map_err(|e| anyhow::anyhow!("{} {e}", file.display()))?;
        if n == 0 {
            bail!("{} holds no run", file.display());
        }
        let (lo, hi) = wilson(k, n);
        println!("{x:>6}  {k:>4}/{n:<4} {:5.1} %  (95 % interval {:.1}-{:.1} %)  {}", 100.0 * k as f64 / n as f64, 100.0 * lo, 100.0 * hi, dir.display());
        Ok(CurvePoint { x: *x, rate: k as f64 / n as f64, lo, hi })
    };
    let mut series = vec![(a.label.clone(), a.points.iter().map(read).collect::<anyhow::Result<Vec<_>>>()?)];
    if !a.seen.is_empty() {
        series.push(("training anatomies".to_string(), a.seen.iter().map(read).collect::<anyhow::Result<Vec<_>>>()?));
    }
    // Claimed once the points are read (a second or two): a bad point is named first.
    let _out = crate::cli::claim_out_file(&a.out, a.force, "plot")?;
    crate::learn::plots::curve(&series, &a.title, &a.x_label, &a.out)?;
    println!("wrote {}", a.out.display());
    Ok(())
}
