//! `cathnav train --recipe FILE --out DIR`: a recipe's steps run in order
//! into DIR (manual/recipes.md). Each step is the command it stands for,
//! parsed from the recipe's keys as its flags, so a key means what the flag
//! means and is checked as the flag is; every step's command is checked
//! before the first runs. A finished step is never run again: a killed
//! recipe resumes at the step it was in (a training inside it at its last
//! epoch).
//!
//! DIR holds `recipe.toml` (the recipe as resolved), `recipe-state.json`
//! (the finished steps, their times, the choices), `demos/` (every
//! recording the trainings read), `cache/`, a folder per trained or averaged
//! checkpoint (`base`, `r1`, `r1-avg`, ...), `trials/` (rollouts' and
//! choosing trials' tables), `policy/` (the policy chosen last, with its
//! recipe), `report/` (its trials on the reporting seeds) and `report.md`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;

use super::exit::bad_input;
use super::learn::TrainArgs;
use crate::learn::recipe::{self, Choice, RECIPE_NAME, Recipe, State, StepRecord, Table, Tally};

pub fn run(a: &TrainArgs) -> anyhow::Result<()> {
    let Some(file) = &a.recipe else { bad_input!("train --recipe: no recipe file given") };
    let mut r = Recipe::load(file)?;
    for (id, raw) in &a.given {
        match id.as_str() {
            "threads" => r.threads = raw.first().and_then(|v| v.parse().ok()).unwrap_or(r.threads),
            "restart" => bad_input!("--restart with --recipe: a recipe resumes in --out; to start it over, give a new --out (or move {} aside)", a.out.display()),
            "dry_run" => {}
            "data" | "cache" | "init" | "stop_after" => bad_input!("--{} with --recipe: the recipe sets it ({}); leave the flag out", id.replace('_', "-"), recipe_sets(id)),
            _ => r.set(id, value_of(id, raw), file)?,
        }
    }
    r.check(file)?;
    let text = r.to_toml();
    let dir = a.out.clone();
    let _claim = if a.dry_run { None } else { Some(claim_work(&dir, &text, file)?) };
    let mut w = Walk::dry(&dir, file, r, State::read(&dir)?);
    // Every step's command parsed first: a bad key is named now, not hours in.
    w.walk()?;
    if a.dry_run {
        let n = w.numbered().count();
        println!("{} ({}): {n} steps into {}", if w.recipe.name.is_empty() { "the recipe" } else { &w.recipe.name }, file.display(), dir.display());
        let mut i = 0;
        for (id, kind, argv) in &w.shown {
            if *kind == "copy" {
                println!("     then {argv}");
                continue;
            }
            i += 1;
            println!("{i:>3}. {id} ({kind}): {argv}");
        }
        return Ok(());
    }
    w.dry = false;
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    crate::atomic::write(&dir.join(RECIPE_NAME), &text).with_context(|| format!("writing {}", dir.join(RECIPE_NAME).display()))?;
    let policy = w.walk()?;
    let report = w.report(&policy)?;
    crate::atomic::write(&dir.join("report.md"), &report).with_context(|| format!("writing {}", dir.join("report.md").display()))?;
    println!("{report}");
    println!("the policy: {}; the report: {}", policy.display(), dir.join("report.md").display());
    Ok(())
}

/// `cathnav inspect DIR` on a recipe's work folder: where it stands.
pub fn inspect(dir: &Path) -> anyhow::Result<()> {
    let file = dir.join(RECIPE_NAME);
    let r = Recipe::load(&file)?;
    let mut w = Walk::dry(dir, &file, r, State::read(dir)?);
    w.walk()?;
    let st = &w.state;
    let total: f64 = st.steps.values().map(|s| s.secs).sum();
    let steps: Vec<&(String, &str)> = w.numbered().collect();
    let done = steps.iter().filter(|(id, _)| st.steps.contains_key(id)).count();
    println!("recipe {} ({}): {done} of {} steps done, {} of work", if w.recipe.name.is_empty() { "(unnamed)" } else { &w.recipe.name }, file.display(), steps.len(), human(total));
    match steps.iter().find(|(id, _)| !st.steps.contains_key(id)) {
        Some((id, kind)) => println!("next: {id} ({kind}); run the recipe's command again to go on"),
        None => println!("finished: the policy {}, the report {}", dir.join("policy").display(), dir.join("report.md").display()),
    }
    for c in &st.choices {
        let line: Vec<String> = c.candidates.iter().map(|(n, t)| format!("{n} {} of {}", t.reached(), t.runs())).collect();
        println!("round {} on seeds {}: {}; {} goes on", c.round, recipe::seed_list(&c.seeds), line.join(", "), c.chosen);
    }
    Ok(())
}

fn recipe_sets(id: &str) -> &'static str {
    match id {
        "data" => "[data]'s recordings, gathered in DIR/demos",
        "cache" => "DIR/cache",
        "init" => "each round starts from the policy chosen before it; a recipe that starts from a checkpoint says start = \"DIR\"",
        _ => "each step runs to its end; a killed recipe resumes",
    }
}

/// A flag's raw text as the TOML value it stands for (a switch is `true`).
fn value_of(id: &str, raw: &[String]) -> toml::Value {
    let switch = super::command().find_subcommand("train").and_then(|c| c.get_arguments().find(|a| a.get_id() == id)).is_some_and(|a| !a.get_action().takes_values());
    if switch {
        return toml::Value::Boolean(true);
    }
    let joined = raw.join(",");
    if let Ok(i) = joined.parse::<i64>() {
        toml::Value::Integer(i)
    } else if let Ok(f) = joined.parse::<f64>() {
        toml::Value::Float(f)
    } else {
        toml::Value::String(joined)
    }
}

/// The work folder, claimed: new, empty, or this recipe's own (resolved the same).
fn claim_work(dir: &Path, text: &str, file: &Path) -> anyhow::Result<crate::output::Claim> {
    let kept = dir.join(RECIPE_NAME);
    if kept.is_file() {
        let was = std::fs::read_to_string(&kept).with_context(|| format!("reading {}", kept.display()))?;
        if let Some((line, old, new)) = recipe::first_difference(&was, text) {
            bad_input!("--out {}: holds the work of another recipe (its {RECIPE_NAME}, line {line}: `{old}`; {} resolves to `{new}`); give a new --out, or run the recipe that made it", dir.display(), file.display());
        }
        return super::claim_library(dir, "--out", "recipe's work folder");
    }
    super::claim_out_unless(dir, false, "a new --out", "recipe's work folder")
}

/// The recipe's steps in order, once dry (each command parsed, the steps
/// counted) and once for real.
struct Walk {
    dir: PathBuf,
    file: PathBuf,
    recipe: Recipe,
    dry: bool,
    state: State,
    /// Every step's id and kind, in order (from the dry walk).
    planned: Vec<(String, &'static str)>,
    started: Instant,
    /// The round being run, and how many there are (for the progress line).
    round: Option<(usize, usize)>,
    /// Each step's id, kind and command, from the dry walk (for --dry-run).
    shown: Vec<(String, &'static str, String)>,
}

impl Walk {
    /// A walk that parses every step's command and runs none (`dry` off runs them).
    fn dry(dir: &Path, file: &Path, recipe: Recipe, state: State) -> Walk {
        Walk { dir: dir.to_path_buf(), file: file.to_path_buf(), recipe, dry: true, state, planned: Vec::new(), started: Instant::now(), round: None, shown: Vec::new() }
    }

    /// The planned steps that count: the policy's copy is no step of its
    /// own (it is redone each run, and the state does not keep it).
    fn numbered(&self) -> impl Iterator<Item = &(String, &'static str)> {
        self.planned.iter().filter(|(_, k)| *k != "copy")
    }

    fn demos(&self) -> PathBuf {
        self.dir.join("demos")
    }

    fn walk(&mut self) -> anyhow::Result<PathBuf> {
        let r = self.recipe.clone();
        if !self.dry {
            self.lay_out_data(&r)?;
        }
        for (i, g) in r.data.generate.iter().enumerate() {
            let out = self.demos().join(format!("gen-{}", i + 1));
            let argv = self.generate_argv(&out, g, &format!("[[data.generate]] {}", i + 1))?;
            self.step(&format!("gen-{}", i + 1), "generate", argv, &[out])?;
        }
        let (mut cur, mut name) = match &r.start {
            Some(s) => (s.clone(), "start".to_string()),
            None => {
                let out = self.dir.join("base");
                let argv = self.train_argv(&out, &r.train_keys(), None, "[model], [loss], [schedule]")?;
                self.train_step("base", argv, &out)?;
                (out, "base".to_string())
            }
        };
        let mut tally = match (&r.choose, r.rounds.is_empty()) {
            (Some(_), false) => Some(self.choose_trials(&name, &cur)?),
            _ => None,
        };
        for (ri, round) in r.rounds.iter().enumerate() {
            self.round = Some((ri + 1, r.rounds.len()));
            let rn = &round.name;
            for (j, g) in round.generate.iter().enumerate() {
                let out = self.demos().join(format!("{rn}-gen-{}", j + 1));
                let argv = self.generate_argv(&out, g, &format!("round {rn} generate {}", j + 1))?;
                self.step(&format!("{rn}-gen-{}", j + 1), "generate", argv, &[out])?;
            }
            for (j, t) in round.rollouts.iter().enumerate() {
                let id = format!("{rn}-rollouts-{}", j + 1);
                let (relabel, out) = (self.demos().join(&id), self.dir.join("trials").join(&id));
                let mut t = t.clone();
                let missed = t.get("targets").and_then(|v| v.as_str()) == Some("missed");
                if missed {
                    let missed = tally.as_ref().map(Tally::missed).unwrap_or_default();
                    let names = if missed.is_empty() { "all".to_string() } else { missed.iter().map(|t| t.to_string()).collect::<Vec<_>>().join(",") };
                    t.insert("targets".into(), names.into());
                }
                // The shipped rounds' settings: the expert takes over 2 s into a wrong branch; a run ends at 30 s.
                t.entry("takeover_after").or_insert(toml::Value::Float(2.0));
                t.entry("timeout_s").or_insert(toml::Value::Float(30.0));
                let mut argv = self.trial_argv(&cur, &out, &t, &format!("round {rn} rollouts {}", j + 1))?;
                argv.extend(["--relabel".to_string(), path(&relabel)]);
                self.step(&id, "rollouts", argv, &[relabel, out])?;
                if let (true, true, Some(last)) = (self.dry, missed, self.shown.last_mut()) {
                    last.2 = last.2.replace("--targets=all", "--targets=(those missed on the choosing seeds)");
                }
            }
            let out = self.dir.join(rn);
            let argv = self.train_argv(&out, &r.round_keys(round), Some(&cur), &format!("round {rn} train"))?;
            self.train_step(rn, argv, &out)?;
            let Some(choose) = &r.choose else {
                (cur, name) = (out, rn.clone());
                continue;
            };
            let mut candidates = vec![(name.clone(), cur.clone(), tally.clone().unwrap_or_default())];
            candidates.push((rn.clone(), out.clone(), self.choose_trials(rn, &out)?));
            if round.average {
                let avg = self.dir.join(format!("{rn}-avg"));
                let argv = vec!["cathnav".into(), "average-policy".into(), "--checkpoint".into(), path(&cur), path(&out), "--out".into(), path(&avg)];
                self.step(&format!("{rn}-avg"), "average", argv, std::slice::from_ref(&avg))?;
                candidates.push((format!("{rn}-avg"), avg.clone(), self.choose_trials(&format!("{rn}-avg"), &avg)?));
            }
            let tallies: Vec<(String, Tally)> = candidates.iter().map(|(n, _, t)| (n.clone(), t.clone())).collect();
            let i = recipe::choose(&tallies, choose.ties);
            let (n, p, t) = candidates.swap_remove(i);
            if !self.dry {
                let c = Choice { round: rn.clone(), seeds: choose.seeds.clone(), candidates: tallies, chosen: n.clone() };
                self.state.choices.retain(|x| x.round != *rn);
                self.state.choices.push(c);
                self.state.write(&self.dir).with_context(|| format!("writing {}", self.dir.join(recipe::STATE_NAME).display()))?;
                eprintln!("recipe {}: round {rn} chose {n} ({} of {} on seeds {})", self.recipe.name, t.reached(), t.runs(), recipe::seed_list(&choose.seeds));
            }
            (cur, name, tally) = (p, n, Some(t));
        }
        self.round = None;
        let policy = self.dir.join("policy");
        self.copy_policy(&cur, &name, &policy)?;
        if let Some(rep) = &r.report {
            for &s in &rep.seeds {
                let out = self.dir.join("report").join(format!("lockstep-s{s}"));
                let t = with_runs(&rep.trial, rep.runs, &rep.targets, s);
                let argv = self.trial_argv(&policy, &out, &t, "[report]")?;
                self.step(&format!("report-s{s}"), "trial", argv, &[out])?;
            }
            for &s in &rep.realtime_seeds {
                let out = self.dir.join("report").join(format!("realtime-s{s}"));
                let mut t = with_runs(&rep.trial, rep.realtime_runs, &rep.targets, s);
                t.insert("mode".into(), "realtime".into());
                let mut argv = self.trial_argv(&policy, &out, &t, "[report]")?;
                // One libtorch thread: the simulator runs beside it on the other core.
                let i = argv.iter().position(|a| a == "--threads").unwrap_or(argv.len());
                argv.splice(i..(i + 2).min(argv.len()), ["--threads".to_string(), "1".to_string()]);
                self.step(&format!("report-realtime-s{s}"), "realtime", argv, &[out])?;
            }
        }
        Ok(policy)
    }

    /// The recorded folders linked into `demos/`, and the anatomy split written there.
    fn lay_out_data(&self, r: &Recipe) -> anyhow::Result<()> {
        let demos = self.demos();
        std::fs::create_dir_all(&demos).with_context(|| format!("creating {}", demos.display()))?;
        if let Some(s) = &r.data.splits {
            let text = toml::to_string(&toml::Table::from_iter([("anatomy".to_string(), toml::Value::Table(s.clone()))])).unwrap_or_default();
            crate::atomic::write(&demos.join(crate::record::dataset::SPLITS_NAME), text)?;
        }
        let mut links: Vec<(String, &PathBuf)> = r.data.recorded.iter().enumerate().map(|(i, p)| (format!("rec-{}", i + 1), p)).collect();
        for round in &r.rounds {
            links.extend(round.recorded.iter().enumerate().map(|(i, p)| (format!("{}-rec-{}", round.name, i + 1), p)));
        }
        for (name, target) in links {
            let abs = std::fs::canonicalize(target).map_err(|e| anyhow::Error::new(recipe::RecipeError::bad(&self.file, format!("recorded = \"{}\": {e}; give a folder of recordings", target.display()))))?;
            let link = demos.join(name);
            if std::fs::read_link(&link).ok().as_deref() != Some(abs.as_path()) {
                let _ = std::fs::remove_file(&link);
                std::os::unix::fs::symlink(&abs, &link).with_context(|| format!("linking {} to {}", link.display(), abs.display()))?;
            }
        }
        Ok(())
    }

    fn choose_trials(&mut self, name: &str, checkpoint: &Path) -> anyhow::Result<Tally> {
        let Some(c) = self.recipe.choose.clone() else { return Ok(Tally::default()) };
        let mut tally = Tally::default();
        for &s in &c.seeds {
            let out = self.dir.join("trials").join(format!("choose-{name}-s{s}"));
            let t = with_runs(&c.trial, c.runs, &c.targets, s);
            let argv = self.trial_argv(checkpoint, &out, &t, "[choose]")?;
            self.step(&format!("choose-{name}-s{s}"), "trial", argv, std::slice::from_ref(&out))?;
            if !self.dry {
                let csv = out.join("trials.csv");
                let text = std::fs::read_to_string(&csv).with_context(|| format!("reading {} (a choosing trial's table; delete its step from {} to run it again)", csv.display(), recipe::STATE_NAME))?;
                tally.add(&recipe::tally_of_csv(&text).map_err(|e| anyhow::anyhow!("{}: {e}", csv.display()))?);
            }
        }
        Ok(tally)
    }

    fn copy_policy(&mut self, from: &Path, name: &str, to: &Path) -> anyhow::Result<()> {
        if self.dry {
            self.planned.push(("policy".into(), "copy"));
            self.shown.push(("policy".into(), "copy", format!("the policy chosen last copied to {} with its recipe", to.display())));
            return Ok(());
        }
        eprintln!("recipe {}: {name} goes on: copied to {} with its recipe", self.recipe.name, to.display());
        if to.exists() {
            std::fs::remove_dir_all(to).with_context(|| format!("removing {}", to.display()))?;
        }
        std::fs::create_dir_all(to).with_context(|| format!("creating {}", to.display()))?;
        for e in std::fs::read_dir(from).with_context(|| format!("reading {}", from.display()))? {
            let e = e?;
            if e.file_type()?.is_file() {
                std::fs::copy(e.path(), to.join(e.file_name())).with_context(|| format!("copying {} into {}", e.path().display(), to.display()))?;
            }
        }
        let mut text = format!("# The recipe that made this policy ({name}, chosen last), as resolved: `cathnav train --recipe THIS --out DIR` rebuilds it.\n");
        text.push_str(&self.recipe.to_toml());
        crate::atomic::write(&to.join(RECIPE_NAME), text)?;
        Ok(())
    }

    /// A training step: its folder is train's own to resume, unless a killed
    /// start left it with neither a run to resume nor a policy.
    fn train_step(&mut self, id: &str, argv: Vec<String>, out: &Path) -> anyhow::Result<()> {
        let resumable = out.join(crate::learn::train::RESUME_DIR).join("state.json").is_file();
        let redo = if resumable { vec![] } else { vec![out.to_path_buf()] };
        self.step(id, "train", argv, &redo)
    }

    /// Runs one step unless it finished before. `redo`: what a step cut
    /// short leaves that must go before it runs again.
    fn step(&mut self, id: &str, kind: &'static str, argv: Vec<String>, redo: &[PathBuf]) -> anyhow::Result<()> {
        if self.dry {
            self.parse_checked(&argv, &format!("step {id} (`{}`)", shown(&argv[1..])))?;
            self.planned.push((id.to_string(), kind));
            self.shown.push((id.to_string(), kind, shown(&argv)));
            return Ok(());
        }
        let n = self.numbered().count();
        let i = self.numbered().position(|(p, _)| p == id).map(|i| i + 1).unwrap_or(0);
        let name = self.recipe.name.clone();
        if let Some(s) = self.state.steps.get(id) {
            eprintln!("recipe {name}: step {i} of {n}, {id}: done ({})", human(s.secs));
            return Ok(());
        }
        for p in redo {
            if p.is_dir() {
                std::fs::remove_dir_all(p).with_context(|| format!("removing {} (a step cut short)", p.display()))?;
            }
        }
        let left: Vec<&str> = self.numbered().filter(|(p, _)| !self.state.steps.contains_key(p)).map(|(_, k)| *k).collect();
        let (secs, unknown) = self.state.left(&left);
        let eta = match (self.state.steps.is_empty(), unknown) {
            (true, _) => "time left not yet known".to_string(),
            (false, true) => format!("at least {} left (a kind of step not yet timed)", human(secs)),
            (false, false) => format!("about {} left", human(secs)),
        };
        let round = self.round.map(|(k, of)| format!(", round {k} of {of}")).unwrap_or_default();
        eprintln!("recipe {name}: step {i} of {n}{round}, {id} ({kind}): {}; {} so far, {eta}", shown(&argv), human(self.started.elapsed().as_secs_f64()));
        let t0 = Instant::now();
        let cli = super::try_parse_from(&argv).with_context(|| format!("recipe step {id}"))?;
        super::run(cli).with_context(|| format!("recipe step {id} (`{}`); run the recipe again to resume it", shown(&argv)))?;
        self.state.steps.insert(id.to_string(), StepRecord { kind: kind.to_string(), secs: t0.elapsed().as_secs_f64() });
        self.state.write(&self.dir).with_context(|| format!("writing {}", self.dir.join(recipe::STATE_NAME).display()))?;
        Ok(())
    }

    /// The command parsed as its flags are: an error names the recipe and the table.
    fn parse_checked(&self, argv: &[String], what: &str) -> anyhow::Result<()> {
        match super::try_parse_from(argv) {
            Ok(_) => Ok(()),
            Err(e) => Err(anyhow::Error::new(recipe::RecipeError::bad(&self.file, format!("{what}: {}", clap_line(&e))))),
        }
    }

    fn train_argv(&self, out: &Path, keys: &Table, init: Option<&Path>, what: &str) -> anyhow::Result<Vec<String>> {
        let mut argv: Vec<String> = ["cathnav", "train", "--data"].map(String::from).into();
        argv.extend([path(&self.demos()), "--cache".into(), path(&self.dir.join("cache")), "--out".into(), path(out), "--threads".into(), self.recipe.threads.to_string()]);
        if let Some(i) = init {
            argv.extend(["--init".into(), path(i)]);
        }
        argv.extend(self.flags(&["train"], keys, what)?);
        Ok(argv)
    }

    fn trial_argv(&self, checkpoint: &Path, out: &Path, keys: &Table, what: &str) -> anyhow::Result<Vec<String>> {
        let mut argv: Vec<String> = ["cathnav", "trial", "--checkpoint"].map(String::from).into();
        argv.extend([path(checkpoint), "--out".into(), path(out), "--threads".into(), self.recipe.threads.to_string()]);
        argv.extend(self.flags(&["trial"], keys, what)?);
        Ok(argv)
    }

    fn generate_argv(&self, out: &Path, keys: &Table, what: &str) -> anyhow::Result<Vec<String>> {
        let mut argv: Vec<String> = ["cathnav", "sim", "generate", "--out"].map(String::from).into();
        argv.push(path(out));
        argv.extend(self.flags(&["sim", "generate"], keys, what)?);
        Ok(argv)
    }

    /// A table's keys as the flags of the command at `names`.
    fn flags(&self, names: &[&str], keys: &Table, what: &str) -> anyhow::Result<Vec<String>> {
        let mut cmd = super::command();
        for n in names {
            cmd = cmd.find_subcommand(n).cloned().ok_or_else(|| anyhow::anyhow!("no `{n}` command"))?;
        }
        let bad = |m: String| anyhow::Error::new(recipe::RecipeError::bad(&self.file, format!("{what}: {m}")));
        let mut out = Vec::new();
        for (k, v) in keys {
            let Some(arg) = cmd.get_arguments().find(|a| a.get_id() == k.as_str()) else {
                return Err(bad(format!("`{k}` is not one of `cathnav {}`'s keys (its flags, as `--{}`; see its --help)", names.join(" "), k.replace('_', "-"))));
            };
            let flag = format!("--{}", arg.get_long().unwrap_or(k));
            if !arg.get_action().takes_values() {
                match v.as_bool() {
                    Some(true) => out.push(flag),
                    Some(false) => {}
                    None => return Err(bad(format!("{k} = {v}: a switch; give true or false"))),
                }
                continue;
            }
            let text = match v {
                toml::Value::String(s) => s.clone(),
                toml::Value::Integer(i) => i.to_string(),
                toml::Value::Float(f) => f.to_string(),
                toml::Value::Boolean(b) => b.to_string(),
                toml::Value::Array(a) => a.iter().map(|x| x.as_str().map(str::to_string).unwrap_or_else(|| x.to_string())).collect::<Vec<_>>().join(","),
                other => return Err(bad(format!("{k} = {other}: give a string, a number or a list"))),
            };
            out.push(format!("{flag}={text}"));
        }
        Ok(out)
    }

    /// The report: where the policy came from, every step's time, the
    /// choices on the choosing seeds, and the trials on the reporting ones.
    fn report(&self, policy: &Path) -> anyhow::Result<String> {
        use std::fmt::Write as _;
        let r = &self.recipe;
        let mut md = String::new();
        let total: f64 = self.state.steps.values().map(|s| s.secs).sum();
        let _ = writeln!(md, "# Recipe {}: report\n", if r.name.is_empty() { "(unnamed)" } else { &r.name });
        let _ = writeln!(md, "The policy: `{}` (its `recipe.toml` rebuilds it). Its {} steps took {} in all on {} libtorch threads ({}).\n", policy.display(), self.state.steps.len(), human(total), r.threads, crate::stats::cpu_description());
        let choosing: Vec<u64> = r.choose.as_ref().map(|c| c.seeds.clone()).unwrap_or_default();
        let _ = writeln!(
            md,
            "- Seeds that choose: {} ([choose]); the demonstrations' and rollouts' seeds: {}.\n- Seeds that report: {}; they chose nothing (the recipe refuses a reporting seed that is any of the above).\n",
            if choosing.is_empty() { "none (each round's fine-tune goes on)".into() } else { recipe::seed_list(&choosing) },
            recipe::seed_list(&r.choosing_seeds().into_iter().map(|(s, _)| s).filter(|s| !choosing.contains(s)).collect::<Vec<_>>()),
            if r.reporting_seeds().is_empty() { "none ([report] is not set)".into() } else { recipe::seed_list(&r.reporting_seeds()) }
        );
        let _ = writeln!(md, "## Steps\n\n| Step | Kind | Minutes |\n|---|---|---:|");
        for (id, kind) in &self.planned {
            if let Some(s) = self.state.steps.get(id) {
                let _ = writeln!(md, "| {id} | {kind} | {:.1} |", s.secs / 60.0);
            }
        }
        if !self.state.choices.is_empty() {
            let _ = writeln!(md, "\n## Choices, on the choosing seeds\n\n| Round | Seeds | Candidate | Reached | Hand-backs | Goes on |\n|---|---|---|---:|---:|---|");
            for c in &self.state.choices {
                for (n, t) in &c.candidates {
                    let _ = writeln!(md, "| {} | {} | {n} | {} of {} | {} | {} |", c.round, recipe::seed_list(&c.seeds), t.reached(), t.runs(), t.handbacks, if *n == c.chosen { "yes" } else { "" });
                }
            }
        }
        if let Some(rep) = &r.report {
            let _ = writeln!(md, "\n## Reported, on seeds that chose nothing\n");
            for (mode, list) in [("lockstep", &rep.seeds), ("realtime", &rep.realtime_seeds)] {
                let mut all = Tally::default();
                for s in list {
                    let out = self.dir.join("report").join(format!("{mode}-s{s}"));
                    let csv = std::fs::read_to_string(out.join("trials.csv")).with_context(|| format!("reading {}", out.join("trials.csv").display()))?;
                    all.add(&recipe::tally_of_csv(&csv).map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?);
                    md.push_str(&std::fs::read_to_string(out.join("trials.md")).unwrap_or_default());
                    md.push('\n');
                }
                if !list.is_empty() {
                    let _ =
                        writeln!(md, "**{mode}, seeds {}: {} of {} runs reached their target ({:.1} %), {} hand-backs**\n", recipe::seed_list(list), all.reached(), all.runs(), 100.0 * all.reached() as f64 / all.runs().max(1) as f64, all.handbacks);
                }
            }
        }
        Ok(md)
    }
}

/// A trial table with its runs, targets and seed.
fn with_runs(extra: &Table, runs: i64, targets: &str, seed: u64) -> Table {
    let mut t = extra.clone();
    t.insert("runs".into(), runs.into());
    t.insert("targets".into(), targets.into());
    t.insert("seed".into(), toml::Value::Integer(seed as i64));
    t
}

/// Seconds as a person reads them: 40 s, 12.5 min, 2.3 h.
fn human(secs: f64) -> String {
    match secs {
        s if s < 90.0 => format!("{s:.0} s"),
        s if s < 5400.0 => format!("{:.1} min", s / 60.0),
        s => format!("{:.1} h", s / 3600.0),
    }
}

fn path(p: &Path) -> String {
    p.display().to_string()
}

/// A command as the user would type it.
fn shown(argv: &[String]) -> String {
    argv.iter().map(|a| if a.contains(' ') { format!("'{a}'") } else { a.clone() }).collect::<Vec<_>>().join(" ")
}

/// clap's error as one line (its first, without the usage).
fn clap_line(e: &clap::Error) -> String {
    e.to_string().lines().find(|l| !l.trim().is_empty()).unwrap_or_default().trim_start_matches("error: ").to_string()
}
