//! `cathnav eval` and `trial`: the test split's figures and closed-loop trials.

use std::path::PathBuf;

use anyhow::Context;
use tch::Device;

use super::{DataArgs, open_cache, open_dataset};
use crate::learn::eval::{free_running, targets_of, teacher_forced};
use crate::learn::metrics::{self, Row};
use crate::learn::model::{Model, Variant};
use crate::learn::plots;
use crate::learn::train::{self, Goals, split_episodes};
use crate::learn::trial::{self, TrialMode, TrialOptions};
use crate::record::dataset::{SplitKind, SplitName};
use crate::rig::parse_targets;

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Checkpoints to compare (DINO-CVA, the LSTM, ablation variants).
    #[arg(long, required = true, num_args = 1.., value_name = "DIR")]
    pub checkpoint: Vec<PathBuf>,
    #[arg(long, value_enum)]
    pub split: SplitKind,
    /// Table III: adds the false-goal condition for each full DINO-CVA
    /// checkpoint (give the no-goal, no-vision, no-states checkpoints too).
    #[arg(long)]
    pub ablations: bool,
    /// Also free-running rollouts (the model's outputs fed back as its states).
    #[arg(long)]
    pub free_running: bool,
    /// Every how many ticks a test window starts (1 or more).
    #[arg(long, default_value_t = 1, value_parser = crate::cli::count::<usize>)]
    pub stride: usize,
    /// Folder for table.md, table.csv and the PNG figures (new or empty).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Write over an --out folder that already holds files.
    #[arg(long, requires = "out")]
    pub force: bool,
}

#[derive(clap::Args, Debug)]
pub struct TrialArgs {
    #[arg(long, value_name = "DIR")]
    pub checkpoint: PathBuf,
    /// Targets, e.g. P1..P9, P1,P3 or all.
    #[arg(long, default_value = "all", value_parser = crate::cli::targets)]
    pub targets: String,
    /// Runs per target (1 or more).
    #[arg(long, default_value_t = 20, value_parser = crate::cli::count::<usize>)]
    pub runs: usize,
    #[arg(long, default_value_t = 1, value_parser = crate::cli::seed, allow_negative_numbers = true)]
    pub seed: u64,
    #[arg(long, value_enum, default_value = "lockstep")]
    pub mode: TrialMode,
    /// Give up a run after this long (s) [default: the simulator's episode timeout].
    #[arg(long, value_parser = crate::cli::parse_seconds)]
    pub timeout_s: Option<f64>,
    /// Folder for trials.md, trials.csv, trials.json and trajectories.png (new or empty).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Write over an --out folder that already holds files.
    #[arg(long, requires = "out")]
    pub force: bool,
    /// A trained perception (`train-perception --out`) whose tokens of each
    /// frame and the goal feed a head trained on ground truth (`--encoder truth`).
    #[arg(long, value_name = "DIR")]
    pub perception: Option<PathBuf>,
    /// Also write each run's tick-by-tick trace beside the scripted
    /// expert's answer (`--out`/traces/P4-run0.csv).
    #[arg(long, requires = "out")]
    pub traces: bool,
    /// Record every run into DIR as a relabelled rollout for DAgger: the
    /// scripted expert's stick in shadow is each tick's label, and it takes
    /// over when the tip enters a wrong branch. Put DIR inside the dataset
    /// (or train on both) and retrain.
    #[arg(long, value_name = "DIR")]
    pub relabel: Option<PathBuf>,
    /// With --relabel: the expert takes over S seconds after the tip entered
    /// a wrong branch (if it is still off the way), not at once. Meanwhile
    /// the policy drives on with the expert's stick as its label, pulling
    /// back to back out: the rollout teaches the way back from where the
    /// policy goes wrong.
    #[arg(long, value_name = "S", requires = "relabel", value_parser = crate::cli::parse_seconds)]
    pub takeover_after: Option<f64>,
    /// Multiply the policy's translation proposals by K (clamped to full
    /// stick). Above 1, the policy drives faster and misses more turns: for
    /// rollouts with more wrong branches to learn the way back from. The
    /// trials' table then says so: it is no longer the policy as trained.
    #[arg(long, value_name = "K", default_value_t = 1.0)]
    pub translation_gain: f64,
    /// A horizon policy's temporal ensembling for these trials (overrides
    /// policy.toml's `[runtime] ensemble`): each proposal is the weighted
    /// mean of the last K answers about that tick, weight exp(-M * age).
    #[arg(long, value_name = "M", allow_negative_numbers = true)]
    pub ensemble: Option<f64>,
    /// Lockstep: a new plan every R ticks, the policy's chunk driving the
    /// ticks between (a policy answering at 30 / R Hz, as a slow one does in
    /// real time). Default: every frame its window sees (every tick at 30 fps).
    #[arg(long, value_name = "R", default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub replan_every: u64,
    /// Plans a second (overrides policy.toml's `[runtime] plan_hz`): a
    /// whole multiple of the window's fps that divides the loop's (10 for a
    /// 2.5 fps window: a plan every third tick, the window anchored at the
    /// newest frame). Default: the policy's plan_hz, else in real time as
    /// often as the engine's step allows, in lockstep the window's rate.
    #[arg(long, value_name = "HZ")]
    pub plan_hz: Option<f64>,
    /// Where the policy runs: cpu, or cuda (a GPU; `cathnav doctor` says whether libtorch sees one).
    #[arg(long, default_value = "cpu", value_parser = crate::cli::policy::parse_device)]
    pub device: tch::Device,
    /// The engine's arithmetic: f32, or bf16 (the encoder in bf16 where the
    /// CPU computes it natively, about twice as fast; f32 where it does not, said once).
    /// Default: the policy's `[runtime] precision`, else f32.
    #[arg(long, value_enum)]
    pub precision: Option<crate::policy::Precision>,
    /// Show the policy each frame and the goal image as a recording holds
    /// them (JPEG q90, the recorder's default: what `train` read) instead of
    /// the raw render (what the console's policy sees on the simulated rig).
    #[arg(long)]
    pub frames_as_recorded: bool,
    /// libtorch threads (1 to 256).
    #[arg(long, default_value_t = 1, value_parser = crate::cli::threads)]
    pub threads: i32,
    /// Run every trial in each of these anatomies, e.g. 11..20 (over --anatomy);
    /// the table pools them, and a line per anatomy follows.
    #[arg(long, value_name = "A..B", value_parser = crate::cli::anatomy_range)]
    pub anatomies: Option<(u64, u64)>,
    #[command(flatten)]
    pub sim: crate::cli::SimArgs,
}

pub fn eval(a: EvalArgs) -> anyhow::Result<()> {
    tch::set_num_threads(a.data.with.threads.max(1));
    // Claimed first: an evaluation of an hour is not refused at its end.
    let _out = a.out.as_deref().map(|o| crate::cli::claim_out(o, a.force, "evaluation tables")).transpose()?;
    let ds = open_dataset(&a.data)?;
    let models: Vec<(PathBuf, Model)> = a.checkpoint.iter().map(|c| Ok((c.clone(), Model::load(c, Device::Cpu)?))).collect::<anyhow::Result<_>>()?;
    // Every model with frames must share one encoder: that is the cache.
    let src = models.iter().find(|(_, m)| m.uses_frames()).map(|(_, m)| m.toml().encoder.clone()).unwrap_or_else(|| models[0].1.toml().encoder.clone());
    for (c, m) in &models {
        if m.uses_frames() && m.toml().encoder != src {
            crate::cli::exit::bad_input!("{}: its encoder differs from the other checkpoints'; evaluate it on its own", c.display());
        }
    }
    // The frames every model's window reads: a sparse cache where all read a multiple of one step.
    let rec_fps = train::recordings_fps(&ds)?;
    let steps: Vec<u64> = models.iter().map(|(_, m)| crate::learn::eval::window_step(m, rec_fps).map(|s| s as u64)).collect::<Result<_, _>>()?;
    let cache_step = steps.iter().fold(0u64, |g, &s| gcd(g, s)).max(1);
    let cache = open_cache(&a.data, &ds, &src, cache_step)?;
    let test = split_episodes(&ds, &cache, a.split, SplitName::Test)?;
    let title = match a.split {
        SplitKind::Episode => "Episode-based",
        SplitKind::Scenario => "Scenario-based",
        SplitKind::Anatomy => "Anatomy-based",
    };
    let targets = targets_of(&cache, &test).iter().map(|t| t.to_string()).collect::<Vec<_>>().join(", ");
    let mut tf_rows = Vec::new();
    let mut fr_rows = Vec::new();
    let mut figs = Vec::new();
    // Where the goal decides (simulated episodes only): the knob's answers before each bifurcation.
    let spans = train::bifurcation_spans(&cache, &test)?;
    let mut junction_lines = Vec::new();
    let mut at_junctions = |label: &str, how: &str, p: &crate::learn::eval::Predictions| {
        if let Some(b) = crate::learn::eval::at_bifurcations(p, &spans) {
            junction_lines.push(format!("| {label} | {how} | {} | {:.1} % | {:.4} |", b.windows, 100.0 * b.same_way, b.knob_mse));
        }
    };
    // Two checkpoints of one kind are told apart by their folder names (and their figures do not overwrite each other).
    let labels: Vec<String> = models
        .iter()
        .map(|(c, m)| {
            let twins = models.iter().filter(|(_, o)| o.label() == m.label()).count();
            let name = c.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if twins > 1 { format!("{} ({name})", m.label()) } else { m.label() }
        })
        .collect();
    for (((c, m), label), &step) in models.iter().zip(&labels).zip(&steps) {
        let step = step as usize;
        let p = teacher_forced(m, &cache, &test, a.stride, step, &Goals::True)?;
        tf_rows.push(Row { label: label.clone(), metrics: p.metrics() });
        at_junctions(label, "teacher-forced", &p);
        figs.push((label.clone(), p));
        let ablated = a.ablations && matches!(m, Model::Dino { variant: Variant::Full, .. });
        let suffix = label.strip_prefix(&m.label()).unwrap_or("");
        if ablated {
            let p = teacher_forced(m, &cache, &test, a.stride, step, &Goals::False)?;
            tf_rows.push(Row { label: format!("False goal{suffix}"), metrics: p.metrics() });
            at_junctions(&format!("False goal{suffix}"), "teacher-forced", &p);
        }
        if a.free_running {
            let p = free_running(m, &cache, &test, step, &Goals::True)?;
            fr_rows.push(Row { label: label.clone(), metrics: p.metrics() });
            at_junctions(label, "free-running", &p);
            if ablated {
                let p = free_running(m, &cache, &test, step, &Goals::False)?;
                at_junctions(&format!("False goal{suffix}"), "free-running", &p);
            }
        }
        eprintln!("evaluated {}", c.display());
    }
    let first = if a.ablations { "Condition" } else { "Model" };
    let mut md = metrics::markdown(&format!("{title} test set ({targets}; {} episodes), teacher-forced windows of {}", test.len(), models[0].1.seq_len()), first, &tf_rows);
    let mut csv = String::from(metrics::CSV_HEADER);
    csv += &metrics::csv(&format!("{}-teacher-forced", a.split.name()), &tf_rows);
    if a.free_running {
        md += "\n";
        md += &metrics::markdown(&format!("{title} test set, free-running (outputs fed back as states)"), first, &fr_rows);
        csv += &metrics::csv(&format!("{}-free-running", a.split.name()), &fr_rows);
    }
    if !junction_lines.is_empty() {
        md += &format!(
            "\nAt the bifurcations: windows whose tick lies {:.0} to {:.0} mm before a bifurcation of the route, where the expert turns the knob (|knob| at least {}); how often the knob turns the expert's way\n\n| Condition | Prediction | Windows | Same way | Knob MSE |\n",
            train::BIFURCATION_FROM_MM,
            train::BIFURCATION_TO_MM,
            crate::learn::eval::SET_KNOB
        );
        md += "|---|---|---:|---:|---:|\n";
        md += &junction_lines.join("\n");
        md += "\n";
    }
    println!("{md}");
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        crate::atomic::write(&out.join("table.md"), &md).with_context(|| format!("writing {}", out.join("table.md").display()))?;
        crate::atomic::write(&out.join("table.csv"), &csv).with_context(|| format!("writing {}", out.join("table.csv").display()))?;
        for (label, p) in &figs {
            let slug: String = label.to_lowercase().chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '-' }).collect();
            let name = format!("fig6-{}-{}.png", a.split.name(), slug.split('-').filter(|p| !p.is_empty()).collect::<Vec<_>>().join("-"));
            plots::fig6(p, &format!("{label}, {title} test set: true vs predicted, error histograms"), &out.join(&name), 1500)?;
        }
        println!("wrote {}", out.display());
    }
    Ok(())
}

pub fn trial(a: TrialArgs) -> anyhow::Result<()> {
    tch::set_num_threads(a.threads.max(1));
    // Claimed first: trials of an hour are not refused at their end.
    let _out = a.out.as_deref().map(|o| crate::cli::claim_out(o, a.force, "trial tables")).transpose()?;
    let _relabel = a.relabel.as_deref().map(|d| crate::cli::claim_library(d, "--relabel", "relabelled rollouts")).transpose()?;
    if !(a.translation_gain.is_finite() && a.translation_gain > 0.0) {
        crate::cli::exit::bad_input!("--translation-gain {} should be a number above 0 (1: the policy as trained)", a.translation_gain);
    }
    let mut model = Model::load(&a.checkpoint, Device::Cpu)?;
    let sim = a.sim.load()?;
    if let Some(hz) = a.plan_hz {
        let Model::Dino { policy, .. } = &mut model else { crate::cli::exit::bad_input!("--plan-hz is for a DINO-CVA policy; {} is an LSTM", a.checkpoint.display()) };
        let r = crate::policy::checkpoint::RuntimeSection { plan_hz: Some(hz), ..policy.toml.runtime.clone() };
        if let Some(reason) = r.problem(policy.head.config.horizon) {
            crate::cli::exit::bad_input!("--plan-hz {hz}: {} ({})", reason.replace("[runtime] plan_hz", "the plan rate"), a.checkpoint.display());
        }
        if let Err(e) = crate::policy::engine::spacing_for(hz, policy.toml.fps, sim.fps) {
            crate::cli::exit::bad_input!("--plan-hz {hz}: {e}");
        }
        policy.toml.runtime = r;
    }
    if let Some(m) = a.ensemble {
        let Model::Dino { policy, .. } = &mut model else { crate::cli::exit::bad_input!("--ensemble is for a DINO-CVA policy with a horizon; {} is an LSTM", a.checkpoint.display()) };
        let r = crate::policy::checkpoint::RuntimeSection { ensemble: Some(m), ..policy.toml.runtime.clone() };
        if let Some(reason) = r.problem(policy.head.config.horizon) {
            crate::cli::exit::bad_input!("--ensemble {m}: {} ({})", reason.replace("[runtime] ensemble", "the ensembling"), a.checkpoint.display());
        }
        policy.toml.runtime = r;
    }
    let targets = parse_targets(&a.targets)?;
    let o = TrialOptions {
        targets,
        runs: a.runs,
        seed: a.seed,
        mode: a.mode,
        sim,
        timeout_s: a.timeout_s.unwrap_or(sim.episode_timeout_s),
        traces: a.traces,
        relabel: None,
        frames_as_recorded: a.frames_as_recorded.then(crate::record::ImageFormat::default),
        translation_gain: a.translation_gain,
        replan_every: a.replan_every,
        device: a.device,
        precision: a
            .precision
            .or(match &model {
                Model::Dino { policy, .. } => policy.toml.runtime.precision,
                Model::Lstm { .. } => None,
            })
            .unwrap_or(crate::policy::Precision::F32),
        perception: a.perception.as_deref().map(|d| crate::learn::perception::Perception::load(d, Device::Cpu).map(std::rc::Rc::new)).transpose()?,
    };
    let pilot = a.checkpoint.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| a.checkpoint.display().to_string());
    let o = TrialOptions { relabel: a.relabel.clone().map(|dir| trial::Relabel { dir, pilot, takeover_after_s: a.takeover_after.unwrap_or(0.0) }), ..o };
    let anatomies: Vec<u64> = match a.anatomies {
        Some((first, last)) => (first..=last).collect(),
        None => vec![sim.anatomy],
    };
    let bar = indicatif::ProgressBar::new((o.targets.len() * o.runs * anatomies.len()) as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("trials {bar:30} {pos}/{len} {msg} ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    let mut results = Vec::new();
    for &anatomy in &anatomies {
        let sim = crate::sim::SimConfig { anatomy, ..o.sim };
        let o = TrialOptions { sim, ..o.clone() };
        results.extend(trial::run_trials(&model, &o, |r| {
            bar.inc(1);
            let mut msg = format!("{}{} run {}: {} in {:.1} s", if anatomies.len() > 1 { format!("anatomy {anatomy} ") } else { String::new() }, r.target, r.run, if r.reached { "reached" } else { "missed" }, r.time_s);
            if !r.reached {
                msg.push_str(&format!(" (closest {:.1} mm", r.closest_mm));
                if let Some(t) = r.ended_near.filter(|t| *t != r.target) {
                    msg.push_str(&format!("; ended near {t}"));
                }
                if let Some((v, at)) = &r.wrong_branch {
                    msg.push_str(&format!("; into the {v} at {at:.1} s"));
                }
                if let Some(h) = &r.handed_back {
                    msg.push_str(&format!("; handed back: {h}"));
                }
                msg.push(')');
            }
            if bar.is_hidden() {
                eprintln!("{msg}");
            }
            bar.set_message(msg);
        })?);
    }
    bar.finish_and_clear();
    let s = trial::summarise(&results);
    let steps: Vec<f64> = results.iter().map(|r| r.step_ms_p50).collect();
    let cpu: Vec<f64> = results.iter().map(|r| r.step_cpu_ms_p50).filter(|v| v.is_finite()).collect();
    let cpu = if cpu.is_empty() { "CPU not measured (the step runs on the policy worker)".to_string() } else { format!("{:.1} ms CPU", trial::median(&cpu)) };
    let gain = if a.translation_gain != 1.0 { format!(", translation x {}", a.translation_gain) } else { String::new() };
    let title = format!("{} closed-loop trials ({:?}, seed {}{gain}), {}; policy step p50 {:.1} ms wall, {cpu}", model.label(), a.mode, a.seed, a.checkpoint.display(), trial::median(&steps));
    let title = if anatomies.len() > 1 {
        format!("{title}; anatomies {}..{}", anatomies[0], anatomies[anatomies.len() - 1])
    } else if sim.anatomy != 0 {
        format!("{title}; anatomy {}", sim.anatomy)
    } else {
        title
    };
    let mut md = trial::markdown(&title, &s);
    md.push_str(&format!("\n{}\n", trial::plan_line(&results)));
    if anatomies.len() > 1 {
        md.push_str(&format!("\n```\n{}```\n", trial::anatomy_lines(&results)));
    }
    println!("{md}");
    if let Some(out) = &a.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        crate::atomic::write(&out.join("trials.md"), &md)?;
        crate::atomic::write(&out.join("trials.csv"), trial::csv(&results))?;
        crate::atomic::write(&out.join("trials.json"), serde_json::to_string_pretty(&s)?)?;
        // Tracks are drawn over one phantom: one anatomy's.
        if anatomies.len() == 1 {
            let sim = crate::sim::SimConfig { anatomy: anatomies[0], ..sim };
            trial::plot(&results, &sim, &title, &out.join("trajectories.png"))?;
        }
        if a.traces {
            let dir = out.join("traces");
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            for r in &results {
                crate::atomic::write(&dir.join(format!("{}-run{}.csv", r.target, r.run)), trial::trace_csv(&r.trace))?;
            }
        }
        println!("wrote {}", out.display());
    }
    if let Some(dir) = &a.relabel {
        let taken = results.iter().filter(|r| r.wrong_branch.is_some()).count();
        println!("recorded {} relabelled rollouts in {} (the expert took over {taken} of them on a wrong branch)", results.len(), dir.display());
    }
    Ok(())
}

fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 { a } else { gcd(b, a % b) }
}
