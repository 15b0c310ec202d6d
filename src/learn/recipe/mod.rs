//! Training recipes as files (manual/recipes.md): the data, the model, the
//! losses, the schedule and the DAgger rounds of one policy in one TOML, and
//! the seeds that choose between candidates kept apart from the seeds that
//! report, by construction.
//!
//! This room reads, checks and resolves a recipe and keeps its state; the
//! command line's runner (`cli::recipe`) turns each step into the command it
//! stands for (`sim generate`, `train`, `trial`, `average-policy`), so a
//! recipe's key means exactly what the flag of that name means.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use crate::learn::trial::{Tally, tally_of_csv};

/// A recipe that cannot be used: the file, where in it, and the fix.
#[derive(Debug, thiserror::Error)]
pub enum RecipeError {
    #[error("{}: {message}", path.display())]
    Bad { path: PathBuf, message: String },
    #[error("{}: cannot be read: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
}

impl RecipeError {
    pub fn bad(path: &Path, message: impl Into<String>) -> Self {
        RecipeError::Bad { path: path.to_path_buf(), message: message.into() }
    }
}

pub type Table = toml::Table;

/// A recipe as its file says it.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    /// What it builds (the report's title).
    #[serde(default)]
    pub name: String,
    /// What it reached and how long it took, as its author measured.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub about: String,
    /// libtorch threads of every step but the real-time reporting trials (1).
    #[serde(default = "two")]
    pub threads: i64,
    /// A checkpoint to start from instead of training one: the rounds fine-tune it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start: Option<PathBuf>,
    #[serde(default)]
    pub data: DataSection,
    /// `train`'s keys: what the policy is (preset, head options).
    #[serde(default)]
    pub model: Table,
    /// `train`'s keys: the losses and their weights.
    #[serde(default)]
    pub loss: Table,
    /// `train`'s keys: epochs, learning rate, batches, windows, seed.
    #[serde(default)]
    pub schedule: Table,
    #[serde(default, rename = "round", skip_serializing_if = "Vec::is_empty")]
    pub rounds: Vec<Round>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub choose: Option<Choose>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub report: Option<Report>,
}

fn two() -> i64 {
    2
}

fn one() -> i64 {
    1
}

fn three() -> i64 {
    3
}

fn all() -> String {
    "all".into()
}

/// The recordings the first training reads.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// `train --split`: episode, scenario or anatomy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split: Option<String>,
    /// `train --damaged`: skip or use.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub damaged: Option<String>,
    /// Expert demonstrations on the simulated rig: each table is `sim generate`'s keys.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub generate: Vec<Table>,
    /// Folders of recordings (a real rig's, the console's trials).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub recorded: Vec<PathBuf>,
    /// The anatomy split (`val`, `test`: ranges such as "21..25"), written as the dataset's splits.toml.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub splits: Option<Table>,
}

/// One DAgger round: rollouts of the policy so far with the expert's
/// corrections (and any more demonstrations), then a fine-tune on everything.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Round {
    /// Folder names (default r1, r2, ...).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub name: String,
    /// Relabelled rollouts: each table is `trial`'s keys (`targets`, `runs`,
    /// `seed`, `translation_gain`, ...); `targets = "missed"` are the
    /// targets the policy missed on the choosing seeds.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub rollouts: Vec<Table>,
    /// More expert demonstrations: `sim generate`'s keys.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub generate: Vec<Table>,
    /// Folders of recorded takeovers (console trials on a real rig) in place of, or beside, the simulated expert's.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub recorded: Vec<PathBuf>,
    /// `train`'s keys of this round's fine-tune, over the recipe's.
    #[serde(default, skip_serializing_if = "Table::is_empty")]
    pub train: Table,
    /// Also the average of the fine-tune and the policy it started from (a soup): a third candidate.
    #[serde(default, skip_serializing_if = "is_false")]
    pub average: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

/// How the candidates of each round are chosen between: trials on seeds that never report.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Choose {
    pub seeds: Vec<u64>,
    #[serde(default = "one")]
    pub runs: i64,
    #[serde(default = "all")]
    pub targets: String,
    /// Who wins a tie: the newest candidate (default) or the policy the round started from.
    #[serde(default)]
    pub ties: Ties,
    /// More `trial` keys (`timeout_s`, ...).
    #[serde(flatten)]
    pub trial: Table,
}

#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum Ties {
    #[default]
    Newest,
    Incumbent,
}

/// The figures the recipe reports: trials of the final policy on seeds that chose nothing.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Report {
    pub seeds: Vec<u64>,
    #[serde(default = "three")]
    pub runs: i64,
    #[serde(default = "all")]
    pub targets: String,
    /// Real-time trials too (one libtorch thread, the simulator on the other core).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub realtime_seeds: Vec<u64>,
    #[serde(default = "two")]
    pub realtime_runs: i64,
    /// More `trial` keys.
    #[serde(flatten)]
    pub trial: Table,
}

/// Where each of `train`'s keys lives in a recipe. A test keeps this in
/// step with `train`'s flags: a new flag must be placed.
pub const MODEL_KEYS: &[&str] = &["preset", "model", "variant", "encoder", "horizon", "window_fps", "mlp", "goal_relative", "goal_patches", "goal_target", "goal_norm", "positions", "depth_waves", "goal_skip", "goal_query", "restat"];
pub const LOSS_KEYS: &[&str] = &["history_noise", "history_hold", "goal_augment", "goal_noise", "first_weight", "takeover_weight", "takeover_lead", "bifurcation_weight"];
pub const SCHEDULE_KEYS: &[&str] = &["epochs", "batch", "lr", "new_lr", "patience", "seed", "batching", "window_stride", "val_stride", "no_preroll", "cache_step"];
pub const DATA_KEYS: &[&str] = &["split", "damaged"];
/// `train`'s keys the recipe sets itself (its folders, its chain of checkpoints, its threads).
pub const RECIPE_SETS: &[&str] = &["data", "cache", "out", "init", "restart", "stop_after", "threads", "recipe", "dry_run"];
/// `trial`'s and `sim generate`'s keys the recipe sets itself.
pub const STEP_SETS: &[&str] = &["checkpoint", "out", "relabel", "force", "threads", "traces"];

/// `train`'s flags left out of its `--help` (a recipe's keys, and flags still).
pub const HIDDEN_FLAGS: &[&str] = &[
    "batching",
    "no_preroll",
    "history_noise",
    "history_hold",
    "goal_augment",
    "goal_norm",
    "goal_noise",
    "restat",
    "goal_relative",
    "goal_patches",
    "goal_target",
    "depth_waves",
    "new_lr",
    "first_weight",
    "mlp",
    "goal_skip",
    "goal_query",
    "takeover_weight",
    "takeover_lead",
    "bifurcation_weight",
];

/// Which section a `train` key belongs in.
pub fn section_of(key: &str) -> Option<&'static str> {
    [("model", MODEL_KEYS), ("loss", LOSS_KEYS), ("schedule", SCHEDULE_KEYS), ("data", DATA_KEYS)].into_iter().find(|(_, keys)| keys.contains(&key)).map(|(s, _)| s)
}

/// A key as `train` spells its flag: `window_stride` and `window-stride` are one key.
pub fn key_name(k: &str) -> String {
    k.replace('-', "_")
}

impl Recipe {
    /// Reads and checks a recipe file.
    pub fn load(path: &Path) -> Result<Self, RecipeError> {
        let text = std::fs::read_to_string(path).map_err(|source| RecipeError::Read { path: path.to_path_buf(), source })?;
        Self::parse(&text, path)
    }

    /// Parses and checks recipe text (`path` names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, RecipeError> {
        let mut r: Recipe = toml::from_str(text).map_err(|e| RecipeError::bad(path, format!("not a recipe: {}", e.to_string().trim_end())))?;
        r.normalise();
        r.check(path)?;
        Ok(r)
    }

    fn normalise(&mut self) {
        let fix = |t: &mut Table| *t = std::mem::take(t).into_iter().map(|(k, v)| (key_name(&k), v)).collect();
        for t in [&mut self.model, &mut self.loss, &mut self.schedule] {
            fix(t);
        }
        for t in self.data.generate.iter_mut() {
            fix(t);
        }
        for (i, r) in self.rounds.iter_mut().enumerate() {
            if r.name.is_empty() {
                r.name = format!("r{}", i + 1);
            }
            fix(&mut r.train);
            for t in r.rollouts.iter_mut().chain(r.generate.iter_mut()) {
                fix(t);
            }
        }
        if let Some(c) = &mut self.choose {
            fix(&mut c.trial);
        }
        if let Some(c) = &mut self.report {
            fix(&mut c.trial);
        }
    }

    /// What no command's flags can check: where each key lives, the rounds'
    /// names, and above all that no seed that reports ever chooses.
    pub fn check(&self, path: &Path) -> Result<(), RecipeError> {
        let bad = |m: String| Err(RecipeError::bad(path, m));
        if !(1..=256).contains(&self.threads) {
            return bad(format!("threads = {}: give a whole number from 1 to 256", self.threads));
        }
        for (section, table) in [("model", &self.model), ("loss", &self.loss), ("schedule", &self.schedule)] {
            for k in table.keys() {
                if RECIPE_SETS.contains(&k.as_str()) {
                    return bad(format!("[{section}] {k}: the recipe sets it itself (its folders, its chain of checkpoints; `threads` at the top); leave it out"));
                }
                match section_of(k) {
                    Some(s) if s == section => {}
                    Some(s) => return bad(format!("[{section}] {k}: it belongs in [{s}]")),
                    None => return bad(format!("[{section}] {k}: not one of train's keys (`cathnav train --help` lists them, as flags: --{})", k.replace('_', "-"))),
                }
            }
        }
        if self.start.is_none() && self.data.generate.is_empty() && self.data.recorded.is_empty() {
            return bad("[data] names no recordings: add [[data.generate]] (sim generate's keys) or recorded = [\"DIR\"], or start = \"CHECKPOINT\"".into());
        }
        if self.data.split.is_none() && (self.start.is_none() || !self.rounds.is_empty()) {
            return bad("[data] split: give episode, scenario or anatomy (train's --split)".into());
        }
        let mut names = BTreeSet::new();
        for r in &self.rounds {
            if !r.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') || !names.insert(r.name.as_str()) || ["base", "policy", "report", "demos", "cache", "trials"].contains(&r.name.as_str()) {
                return bad(format!("[[round]] name = \"{}\": give each round its own name of letters, digits, - and _ (not base, policy, report, demos, cache or trials)", r.name));
            }
            if r.rollouts.is_empty() && r.generate.is_empty() && r.recorded.is_empty() {
                return bad(format!("round {}: gathers nothing: give rollouts, generate or recorded", r.name));
            }
            for k in r.train.keys() {
                if RECIPE_SETS.contains(&k.as_str()) {
                    return bad(format!("round {}: train.{k}: the recipe sets it itself; leave it out", r.name));
                }
                if section_of(k).is_none() {
                    return bad(format!("round {}: train.{k}: not one of train's keys", r.name));
                }
            }
            if r.average && self.choose.is_none() {
                return bad(format!("round {}: average = true needs [choose] (which of the fine-tune and the average goes on)", r.name));
            }
            for t in &r.rollouts {
                if t.get("mode").and_then(|v| v.as_str()).is_some_and(|m| m != "lockstep") {
                    return bad(format!("round {}: rollouts run in lockstep (deterministic, so a resumed recipe gathers the same data); leave mode out", r.name));
                }
            }
        }
        if self.rounds.iter().any(|r| r.rollouts.iter().any(|t| t.get("targets").and_then(|v| v.as_str()) == Some("missed"))) && self.choose.is_none() {
            return bad("targets = \"missed\" needs [choose]: the targets missed are those missed on its seeds".into());
        }
        for (what, t) in self.step_tables() {
            for k in t.keys() {
                if STEP_SETS.contains(&k.as_str()) {
                    return bad(format!("{what}: {k}: the recipe sets it itself; leave it out"));
                }
            }
        }
        if let Some(c) = &self.choose
            && (c.seeds.is_empty() || c.runs < 1)
        {
            return bad("[choose]: give seeds = [..] (one or more) and runs of 1 or more".into());
        }
        if let Some(r) = &self.report
            && ((r.seeds.is_empty() && r.realtime_seeds.is_empty()) || r.runs < 1 || r.realtime_runs < 1)
        {
            return bad("[report]: give seeds = [..] (or realtime_seeds) and runs of 1 or more".into());
        }
        if let Some((seed, role)) = self.reporting_seed_that_chooses() {
            return bad(format!("[report] seed {seed} is also {role}: a seed that reports must choose nothing (else the figure is picked on the seeds it is reported on); give the report other seeds"));
        }
        Ok(())
    }

    /// The tables of steps other than training, named as the file names them.
    fn step_tables(&self) -> Vec<(String, &Table)> {
        let mut v: Vec<(String, &Table)> = self.data.generate.iter().enumerate().map(|(i, t)| (format!("[[data.generate]] {}", i + 1), t)).collect();
        for r in &self.rounds {
            v.extend(r.rollouts.iter().enumerate().map(|(i, t)| (format!("round {} rollouts {}", r.name, i + 1), t)));
            v.extend(r.generate.iter().enumerate().map(|(i, t)| (format!("round {} generate {}", r.name, i + 1), t)));
        }
        if let Some(c) = &self.choose {
            v.push(("[choose]".into(), &c.trial));
        }
        if let Some(c) = &self.report {
            v.push(("[report]".into(), &c.trial));
        }
        v
    }

    /// Every seed that draws a scenario the policy trains or is chosen on,
    /// with what it does there.
    pub fn choosing_seeds(&self) -> Vec<(u64, String)> {
        let seed_of = |t: &Table| t.get("seed").and_then(|v| v.as_integer()).map(|s| s as u64).unwrap_or(1);
        let mut v: Vec<(u64, String)> = self.data.generate.iter().map(|t| (seed_of(t), "a demonstrations seed ([[data.generate]])".to_string())).collect();
        for r in &self.rounds {
            v.extend(r.rollouts.iter().map(|t| (seed_of(t), format!("a rollouts seed of round {}", r.name))));
            v.extend(r.generate.iter().map(|t| (seed_of(t), format!("a demonstrations seed of round {}", r.name))));
        }
        if let Some(c) = &self.choose {
            v.extend(c.seeds.iter().map(|s| (*s, "a choosing seed ([choose])".to_string())));
        }
        v
    }

    /// All the seeds that report, lockstep and real time.
    pub fn reporting_seeds(&self) -> Vec<u64> {
        self.report.as_ref().map(|r| r.seeds.iter().chain(&r.realtime_seeds).copied().collect()).unwrap_or_default()
    }

    /// A reporting seed that also chooses, if any (with the role it plays there).
    pub fn reporting_seed_that_chooses(&self) -> Option<(u64, String)> {
        let report = self.reporting_seeds();
        self.choosing_seeds().into_iter().find(|(s, _)| report.contains(s))
    }

    /// The first training's keys: `[data]`'s, `[model]`'s, `[loss]`'s and `[schedule]`'s.
    pub fn train_keys(&self) -> Table {
        let mut t = Table::new();
        if let Some(s) = &self.data.split {
            t.insert("split".into(), s.clone().into());
        }
        if let Some(s) = &self.data.damaged {
            t.insert("damaged".into(), s.clone().into());
        }
        for s in [&self.model, &self.loss, &self.schedule] {
            t.extend(s.clone());
        }
        t
    }

    /// A round's fine-tune keys: the recipe's, then the round's over them.
    pub fn round_keys(&self, round: &Round) -> Table {
        let mut t = self.train_keys();
        t.extend(round.train.clone());
        t
    }

    /// Puts an override of a `train` key (a flag given beside `--recipe`)
    /// into the section it belongs to; the rounds inherit it unless they set it.
    pub fn set(&mut self, key: &str, value: toml::Value, path: &Path) -> Result<(), RecipeError> {
        let key = key_name(key);
        let table = match section_of(&key) {
            Some("model") => &mut self.model,
            Some("loss") => &mut self.loss,
            Some("schedule") => &mut self.schedule,
            Some(_) => {
                let s = value.as_str().map(str::to_string).unwrap_or_else(|| value.to_string());
                if key == "split" {
                    self.data.split = Some(s);
                } else {
                    self.data.damaged = Some(s);
                }
                return Ok(());
            }
            None => return Err(RecipeError::bad(path, format!("--{}: a recipe's training has no such key; only train's own flags override its keys", key.replace('_', "-")))),
        };
        table.insert(key, value);
        Ok(())
    }

    /// The recipe as resolved (overrides in place): what the work folder and the policy keep.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }
}

/// One round's choice: each candidate's tally on the choosing seeds, and the one that goes on.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Choice {
    pub round: String,
    pub seeds: Vec<u64>,
    pub candidates: Vec<(String, Tally)>,
    pub chosen: String,
}

/// Which candidate goes on: the most runs reached, then the fewest
/// hand-backs, then as `ties` says (candidates in order, the incumbent first).
pub fn choose(candidates: &[(String, Tally)], ties: Ties) -> usize {
    let key = |t: &Tally| (t.reached(), std::cmp::Reverse(t.handbacks));
    let best = candidates.iter().map(|(_, t)| key(t)).max();
    let tied = candidates.iter().enumerate().filter(|(_, (_, t))| Some(key(t)) == best).map(|(i, _)| i);
    match ties {
        Ties::Newest => tied.max().unwrap_or(0),
        Ties::Incumbent => tied.min().unwrap_or(0),
    }
}

/// What a recipe's work folder remembers between runs: each finished step
/// and how long it took, and each round's choice.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct State {
    pub steps: BTreeMap<String, StepRecord>,
    #[serde(default)]
    pub choices: Vec<Choice>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StepRecord {
    pub kind: String,
    pub secs: f64,
}

pub const STATE_NAME: &str = "recipe-state.json";
pub const RECIPE_NAME: &str = "recipe.toml";

impl State {
    pub fn read(dir: &Path) -> Result<Self, RecipeError> {
        let path = dir.join(STATE_NAME);
        if !path.is_file() {
            return Ok(Self::default());
        }
        let text = std::fs::read_to_string(&path).map_err(|source| RecipeError::Read { path: path.clone(), source })?;
        serde_json::from_str(&text).map_err(|e| RecipeError::bad(&path, format!("not a recipe's state ({e}); move the folder aside and run the recipe into a new --out")))
    }

    pub fn write(&self, dir: &Path) -> std::io::Result<()> {
        crate::atomic::write(&dir.join(STATE_NAME), serde_json::to_string_pretty(self).unwrap_or_default())
    }

    /// The seconds left, by the mean of the finished steps of each kind;
    /// and whether some kind has no finished step yet (then it is at least that).
    pub fn left(&self, kinds: &[&str]) -> (f64, bool) {
        let mut mean: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
        for s in self.steps.values() {
            let e = mean.entry(s.kind.as_str()).or_default();
            e.0 += s.secs;
            e.1 += 1;
        }
        let mut unknown = false;
        let secs = kinds
            .iter()
            .map(|k| match mean.get(k) {
                Some((s, n)) => s / *n as f64,
                None => {
                    unknown = true;
                    0.0
                }
            })
            .sum();
        (secs, unknown)
    }
}

/// Seeds as a report lists them: "7, 8", or "none".
pub fn seed_list(s: &[u64]) -> String {
    if s.is_empty() { "none".into() } else { s.iter().map(u64::to_string).collect::<Vec<_>>().join(", ") }
}

/// The first line at which two resolved recipes differ (to say why a work folder is refused).
pub fn first_difference(a: &str, b: &str) -> Option<(usize, String, String)> {
    let (mut la, mut lb) = (a.lines(), b.lines());
    for i in 1.. {
        match (la.next(), lb.next()) {
            (None, None) => return None,
            (x, y) if x == y => {}
            (x, y) => return Some((i, x.unwrap_or("(nothing)").to_string(), y.unwrap_or("(nothing)").to_string())),
        }
    }
    None
}

#[cfg(test)]
mod tests;
