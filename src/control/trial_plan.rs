//! A supervised trial on any rig (issue 42): a plan (targets, attempts per
//! target in a seeded order, a time limit per attempt, the policy) that the
//! session walks attempt by attempt, and the progress that lets a trial
//! survive a crash. The trial is a folder: `plan.toml` (the operator's),
//! `progress.toml` (the session's, rewritten whole after every attempt) and
//! `episodes/` (one recording per attempt, named by the plan).
//!
//! The walker is plain state: the runtime feeds it each tick's facts and
//! does what it answers (set the goal, put the catheter back, record, save),
//! so the rules are tested without a session.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::record::EpisodeOutcome;
use crate::rig::{Mode, Target};

pub const PLAN_FILE: &str = "plan.toml";
pub const PROGRESS_FILE: &str = "progress.toml";
pub const EPISODES_DIR: &str = "episodes";

#[derive(Debug, thiserror::Error)]
pub enum TrialError {
    #[error("{path}: {message}")]
    Plan { path: PathBuf, message: String },
    #[error("cannot read {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{path} is not a trial's progress ({message}); it is the session's own file: move it aside to start the trial again from its first attempt")]
    Progress { path: PathBuf, message: String },
}

/// The plan as the operator writes it (`plan.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlanFile {
    #[serde(default)]
    name: Option<String>,
    /// `all`, `P1..P9`, `P1,P3`.
    targets: String,
    attempts: u32,
    #[serde(default = "one")]
    seed: u64,
    time_limit_s: f64,
    #[serde(default)]
    policy: Option<PathBuf>,
    /// The rig words the trial is for (`sim`, `emulator`, `serial:/dev/ttyACM0`): checked against the session's.
    #[serde(default)]
    rig: Option<String>,
}

fn one() -> u64 {
    1
}

/// A checked plan.
#[derive(Clone, Debug, PartialEq)]
pub struct TrialPlan {
    pub name: String,
    pub targets: Vec<Target>,
    pub attempts: u32,
    pub seed: u64,
    pub time_limit_s: f64,
    pub policy: Option<PathBuf>,
    pub rig: Option<String>,
}

/// The attempts' order: every target `attempts` times, shuffled by the seed
/// (so the operator cannot learn the next goal from the last).
pub fn order(targets: &[Target], attempts: u32, seed: u64) -> Vec<(Target, u32)> {
    use rand::seq::SliceRandom;
    use rand::{SeedableRng, rngs::StdRng};
    let mut v: Vec<(Target, u32)> = targets.iter().flat_map(|t| (1..=attempts).map(move |a| (*t, a))).collect();
    v.shuffle(&mut StdRng::seed_from_u64(seed));
    v
}

impl TrialPlan {
    pub fn order(&self) -> Vec<(Target, u32)> {
        order(&self.targets, self.attempts, self.seed)
    }

    pub fn parse(path: &Path, text: &str) -> Result<Self, TrialError> {
        let bad = |message: String| TrialError::Plan { path: path.to_path_buf(), message };
        let f: PlanFile = toml::from_str(text).map_err(|e| bad(format!("not a trial plan: {}", e.message())))?;
        let targets = crate::rig::parse_targets(&f.targets).map_err(|e| bad(format!("targets: {e}")))?;
        if !(1..=100).contains(&f.attempts) {
            return Err(bad(format!("attempts = {}: give a whole number from 1 to 100 (attempts per target)", f.attempts)));
        }
        if !(f.time_limit_s.is_finite() && (1.0..=3600.0).contains(&f.time_limit_s)) {
            return Err(bad(format!("time_limit_s = {}: give a number from 1 to 3600 (seconds per attempt, from the engage)", f.time_limit_s)));
        }
        let name = f.name.unwrap_or_else(|| path.parent().and_then(|d| d.file_name()).map_or_else(|| "trial".to_string(), |n| n.to_string_lossy().into_owned()));
        let policy = f.policy.map(|p| if p.is_relative() { path.parent().map_or(p.clone(), |d| d.join(&p)) } else { p });
        Ok(Self { name, targets, attempts: f.attempts, seed: f.seed, time_limit_s: f.time_limit_s, policy, rig: f.rig })
    }
}

/// How an attempt ended, as the operator marked it (or the simulated rig,
/// for a reached goal).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttemptOutcome {
    Reached,
    /// Reached, but the operator took over on the way.
    ReachedAfterTakeover,
    Failed,
    /// Cut by a crash (or the console ending) before its mark: redone, not counted.
    Cut,
}

impl AttemptOutcome {
    pub fn word(self) -> &'static str {
        match self {
            AttemptOutcome::Reached => "reached",
            AttemptOutcome::ReachedAfterTakeover => "reached after a takeover",
            AttemptOutcome::Failed => "failed",
            AttemptOutcome::Cut => "cut (redone)",
        }
    }
    pub fn reached(self) -> bool {
        matches!(self, AttemptOutcome::Reached | AttemptOutcome::ReachedAfterTakeover)
    }
}

/// One attempt, done.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AttemptRecord {
    /// Its place in the plan's order (0-based).
    pub index: usize,
    pub target: Target,
    /// Which attempt at this target (1-based).
    pub attempt: u32,
    pub outcome: AttemptOutcome,
    /// Why it ended: `goal reached`, `time limit`, `stopped: ...`, `marked by the operator`.
    pub reason: String,
    pub takeovers: u32,
    /// From the first engage to the end (s); 0 if never engaged.
    pub time_s: f64,
    pub wall_contacts: u32,
    /// The recording, relative to the trial's folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode: Option<String>,
}

/// The attempt under way when the progress was last written.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurrentAttempt {
    pub index: usize,
    pub episode: String,
}

/// What `progress.toml` holds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Progress {
    /// The plan's order when the trial began (a changed plan is refused, not mixed).
    #[serde(default)]
    pub order: Vec<(Target, u32)>,
    #[serde(default)]
    pub current: Option<CurrentAttempt>,
    #[serde(default)]
    pub attempts: Vec<AttemptRecord>,
}

impl Progress {
    /// The next attempt to run: the first of the order without a counted record.
    pub fn next_index(&self, total: usize) -> Option<usize> {
        (0..total).find(|i| !self.attempts.iter().any(|a| a.index == *i && a.outcome != AttemptOutcome::Cut))
    }
}

/// A trial opened: its folder, plan and progress.
#[derive(Clone, Debug)]
pub struct TrialSetup {
    pub dir: PathBuf,
    pub plan: TrialPlan,
    pub progress: Progress,
}

impl TrialSetup {
    /// Opens a trial: `path` is its folder (holding `plan.toml`) or the plan
    /// file itself. A progress file there resumes it; an attempt it names as
    /// under way was cut by a crash and is recorded as such (and redone).
    pub fn open(path: &Path) -> Result<Self, TrialError> {
        let (dir, plan_path) = if path.is_dir() { (path.to_path_buf(), path.join(PLAN_FILE)) } else { (path.parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf), path.to_path_buf()) };
        let text = crate::files::read_to_string(&plan_path).map_err(|source| TrialError::Read { path: plan_path.clone(), source })?;
        let plan = TrialPlan::parse(&plan_path, &text)?;
        let progress_path = dir.join(PROGRESS_FILE);
        let mut progress = match crate::files::read_to_string(&progress_path) {
            Ok(t) => toml::from_str::<Progress>(&t).map_err(|e| TrialError::Progress { path: progress_path.clone(), message: e.message().to_string() })?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Progress::default(),
            Err(source) => return Err(TrialError::Read { path: progress_path, source }),
        };
        let order = plan.order();
        if progress.order.is_empty() {
            progress.order = order;
        } else if progress.order != order {
            return Err(TrialError::Plan {
                path: plan_path,
                message: format!(
                    "the plan changed since this trial began ({} attempts done): its targets, attempts or seed give another order. Put the changed plan in a new folder, or restore the old one",
                    progress.attempts.iter().filter(|a| a.outcome != AttemptOutcome::Cut).count()
                ),
            });
        }
        Ok(Self { dir, plan, progress })
    }

    pub fn episodes_dir(&self) -> PathBuf {
        self.dir.join(EPISODES_DIR)
    }
}

/// One row of the live tally.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TallyRow {
    pub target: Option<Target>,
    pub attempts: u32,
    pub reached: u32,
    pub after_takeover: u32,
    pub failed: u32,
    pub takeovers: u32,
    /// Mean time to the goal of the reached attempts (NaN: none).
    pub mean_time_s: f64,
}

/// Per target in the plan's target order, then `all` (target None).
pub fn tally(targets: &[Target], records: &[AttemptRecord]) -> Vec<TallyRow> {
    let row = |t: Option<Target>| {
        let rs: Vec<&AttemptRecord> = records.iter().filter(|r| r.outcome != AttemptOutcome::Cut && t.is_none_or(|t| r.target == t)).collect();
        let times: Vec<f64> = rs.iter().filter(|r| r.outcome.reached()).map(|r| r.time_s).collect();
        TallyRow {
            target: t,
            attempts: rs.len() as u32,
            reached: rs.iter().filter(|r| r.outcome.reached()).count() as u32,
            after_takeover: rs.iter().filter(|r| r.outcome == AttemptOutcome::ReachedAfterTakeover).count() as u32,
            failed: rs.iter().filter(|r| r.outcome == AttemptOutcome::Failed).count() as u32,
            takeovers: rs.iter().map(|r| r.takeovers).sum(),
            mean_time_s: if times.is_empty() { f64::NAN } else { times.iter().sum::<f64>() / times.len() as f64 },
        }
    };
    targets.iter().map(|t| row(Some(*t))).chain(std::iter::once(row(None))).collect()
}

/// What the trial shows the operator (on every tick's snapshot).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrialStatus {
    pub name: String,
    pub dir: PathBuf,
    /// Attempts counted, and the plan's total.
    pub done: usize,
    pub total: usize,
    pub current: Option<CurrentStatus>,
    pub tally: Vec<TallyRow>,
    pub time_limit_s: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct CurrentStatus {
    pub index: usize,
    pub target: Target,
    pub attempt: u32,
    /// `waiting for the engage`, `running`, `ended: time limit; mark it`.
    pub phase: String,
    /// Since the first engage (s); 0 before it.
    pub elapsed_s: f64,
    pub takeovers: u32,
}

/// What the walker asks the session to do.
#[derive(Clone, Debug, PartialEq)]
pub enum TrialAction {
    /// A new attempt: its goal, the catheter back at the start, a recording named `episode`.
    Begin {
        target: Target,
        episode: String,
    },
    /// Hand back (the time limit): zero command, manual.
    Disengage,
    /// Close the recording with this mark.
    CloseRecording(EpisodeOutcome, String),
    /// `progress.toml` to be written whole (the recorder's thread writes it).
    Save(String),
    Note(String),
}

/// One tick's facts, as the walker needs them.
#[derive(Clone, Copy, Debug, Default)]
pub struct TrialTick {
    pub now_s: f64,
    pub mode: Mode,
    pub intervention: bool,
    pub goal_reached: bool,
    /// Wall contact began this tick.
    pub contact_began: bool,
    /// The rig puts itself back at the start (the simulated rig): a reached goal marks itself.
    pub simulated: bool,
}

#[derive(Clone, Debug)]
struct Running {
    index: usize,
    target: Target,
    attempt: u32,
    episode: String,
    engaged_s: Option<f64>,
    takeovers: u32,
    contacts: u32,
    /// Why it ended and when (it waits for the operator's mark).
    ended: Option<(String, f64)>,
    last_mode: Mode,
}

/// Walks a plan: one attempt at a time, each from the start, recorded, ended
/// at the goal, the time limit or a stop, and counted at its mark.
pub struct TrialWalker {
    pub setup: TrialSetup,
    order: Vec<(Target, u32)>,
    running: Option<Running>,
    finished_said: bool,
}

impl TrialWalker {
    /// Starts (or resumes) a trial; the actions say what a crash left (an
    /// attempt cut, saved as such).
    pub fn new(mut setup: TrialSetup) -> (Self, Vec<TrialAction>) {
        let order = setup.progress.order.clone();
        let mut actions = Vec::new();
        if let Some(c) = setup.progress.current.take()
            && let Some((target, attempt)) = order.get(c.index).copied()
        {
            setup.progress.attempts.push(AttemptRecord {
                index: c.index,
                target,
                attempt,
                outcome: AttemptOutcome::Cut,
                reason: "cut: the console ended before its mark".into(),
                takeovers: 0,
                time_s: 0.0,
                wall_contacts: 0,
                episode: Some(c.episode.clone()),
            });
            actions.push(TrialAction::Note(format!("trial {}: attempt {} ({target} #{attempt}) was cut before its mark ({}); it is recorded as cut and done again", setup.plan.name, c.index + 1, c.episode)));
        }
        let w = Self { setup, order, running: None, finished_said: false };
        if !actions.is_empty() {
            actions.push(TrialAction::Save(w.progress_toml()));
        }
        let done = w.done();
        if done > 0 {
            actions.push(TrialAction::Note(format!("trial {} resumed: {done} of {} attempts done", w.setup.plan.name, w.order.len())));
        }
        (w, actions)
    }

    fn done(&self) -> usize {
        self.setup.progress.attempts.iter().filter(|a| a.outcome != AttemptOutcome::Cut).count()
    }

    fn progress_toml(&self) -> String {
        toml::to_string(&self.setup.progress).unwrap_or_default()
    }

    /// The goal of the attempt under way, if one is.
    pub fn current_target(&self) -> Option<Target> {
        self.running.as_ref().map(|r| r.target)
    }

    /// One tick: begins the next attempt when none is under way, counts
    /// takeovers and contacts, ends an attempt at the goal, the time limit or
    /// a stop. A reached goal on the simulated rig marks itself.
    pub fn tick(&mut self, t: TrialTick) -> Vec<TrialAction> {
        let mut out = Vec::new();
        let limit = self.setup.plan.time_limit_s;
        if self.running.is_none() {
            match self.setup.progress.next_index(self.order.len()) {
                Some(index) => {
                    let (target, attempt) = self.order[index];
                    // A redo of an attempt a crash cut gets a name of its own (the cut one's file stays).
                    let cut = self.setup.progress.attempts.iter().filter(|a| a.index == index && a.outcome == AttemptOutcome::Cut).count();
                    let episode = if cut == 0 { format!("a{:02}-{target}-{attempt}", index + 1) } else { format!("a{:02}-{target}-{attempt}-redo{cut}", index + 1) };
                    self.setup.progress.current = Some(CurrentAttempt { index, episode: format!("{EPISODES_DIR}/{target}/{episode}.mcap") });
                    self.running = Some(Running { index, target, attempt, episode: episode.clone(), engaged_s: None, takeovers: 0, contacts: 0, ended: None, last_mode: t.mode });
                    out.push(TrialAction::Begin { target, episode });
                    out.push(TrialAction::Save(self.progress_toml()));
                    out.push(TrialAction::Note(format!("trial {}: attempt {} of {}: {target} (#{attempt}); engage when ready (E); + reached, - failed", self.setup.plan.name, index + 1, self.order.len())));
                }
                None if !self.finished_said => {
                    self.finished_said = true;
                    let all = tally(&self.setup.plan.targets, &self.setup.progress.attempts).pop().unwrap_or_default();
                    out.push(TrialAction::Note(format!("trial {} done: {} of {} reached ({} after a takeover); `cathnav report {}` makes its table", self.setup.plan.name, all.reached, all.attempts, all.after_takeover, self.setup.dir.display())));
                }
                None => {}
            }
            return out;
        }
        let simulated = t.simulated;
        let Some(r) = self.running.as_mut() else { return out };
        if r.ended.is_some() {
            return out;
        }
        if t.mode == Mode::Autonomous && r.engaged_s.is_none() {
            r.engaged_s = Some(t.now_s);
        }
        if t.intervention {
            r.takeovers += 1;
        }
        if t.contact_began {
            r.contacts += 1;
        }
        let elapsed = r.engaged_s.map_or(0.0, |e| t.now_s - e);
        let why = if t.goal_reached && r.engaged_s.is_none() {
            // Driven there by hand: no attempt of the policy's to count by itself.
            Some("the goal was reached before any engage".to_string())
        } else if t.goal_reached {
            Some("goal reached".to_string())
        } else if r.engaged_s.is_some() && elapsed > limit {
            if t.mode == Mode::Autonomous {
                out.push(TrialAction::Disengage);
            }
            Some(format!("time limit ({limit:.0} s)"))
        } else if t.mode == Mode::Stopped && r.last_mode != Mode::Stopped {
            Some("stopped".to_string())
        } else {
            None
        };
        r.last_mode = t.mode;
        if let Some(why) = why {
            r.ended = Some((why.clone(), elapsed));
            if why == "goal reached" && simulated {
                out.extend(self.mark(EpisodeOutcome::Succeeded, t.now_s));
            } else {
                out.push(TrialAction::Note(format!("attempt ended: {why}; mark it: + reached, - failed")));
            }
        }
        out
    }

    /// The operator's mark (`+` reached, `-` failed): the attempt is counted
    /// and closed, and the next one begins on the next tick.
    pub fn mark(&mut self, outcome: EpisodeOutcome, now_s: f64) -> Vec<TrialAction> {
        let Some(r) = self.running.take() else {
            return vec![TrialAction::Note("no attempt under way to mark".into())];
        };
        let (reason, time_s) = r.ended.clone().unwrap_or_else(|| ("marked by the operator".into(), r.engaged_s.map_or(0.0, |e| now_s - e)));
        let outcome = match outcome {
            EpisodeOutcome::Succeeded if r.takeovers > 0 => AttemptOutcome::ReachedAfterTakeover,
            EpisodeOutcome::Succeeded => AttemptOutcome::Reached,
            _ => AttemptOutcome::Failed,
        };
        let episode = format!("{EPISODES_DIR}/{}/{}.mcap", r.target, r.episode);
        self.setup.progress.attempts.push(AttemptRecord { index: r.index, target: r.target, attempt: r.attempt, outcome, reason: reason.clone(), takeovers: r.takeovers, time_s, wall_contacts: r.contacts, episode: Some(episode) });
        self.setup.progress.current = None;
        let mark = if outcome.reached() { EpisodeOutcome::Succeeded } else { EpisodeOutcome::Failed };
        let row = tally(&[r.target], &self.setup.progress.attempts).remove(0);
        vec![
            TrialAction::CloseRecording(mark, format!("trial attempt {}: {}", r.index + 1, outcome.word())),
            TrialAction::Save(self.progress_toml()),
            TrialAction::Note(format!("attempt {} ({} #{}): {} ({reason}); {}: {} of {} reached", r.index + 1, r.target, r.attempt, outcome.word(), r.target, row.reached, row.attempts)),
        ]
    }

    pub fn status(&self, now_s: f64) -> TrialStatus {
        let current = self.running.as_ref().map(|r| CurrentStatus {
            index: r.index,
            target: r.target,
            attempt: r.attempt,
            phase: match (&r.ended, r.engaged_s) {
                (Some((why, _)), _) => format!("ended: {why}; mark it"),
                (None, None) => "waiting for the engage".into(),
                (None, Some(_)) => "running".into(),
            },
            elapsed_s: match (&r.ended, r.engaged_s) {
                (Some((_, t)), _) => *t,
                (None, Some(e)) => now_s - e,
                (None, None) => 0.0,
            },
            takeovers: r.takeovers,
        });
        TrialStatus {
            name: self.setup.plan.name.clone(),
            dir: self.setup.dir.clone(),
            done: self.done(),
            total: self.order.len(),
            current,
            tally: tally(&self.setup.plan.targets, &self.setup.progress.attempts),
            time_limit_s: self.setup.plan.time_limit_s,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup(dir: &Path, plan: &str) -> TrialSetup {
        std::fs::write(dir.join(PLAN_FILE), plan).unwrap();
        TrialSetup::open(dir).unwrap()
    }

    const PLAN: &str = "targets = \"P1,P3\"\nattempts = 2\nseed = 4\ntime_limit_s = 10\n";

    fn tick(now_s: f64, mode: Mode) -> TrialTick {
        TrialTick { now_s, mode, simulated: true, ..Default::default() }
    }

    #[test]
    fn a_plan_is_checked_and_its_order_is_seeded() {
        let dir = tempfile::tempdir().unwrap();
        let s = setup(dir.path(), PLAN);
        assert_eq!(s.plan.targets.len(), 2);
        let o = s.plan.order();
        assert_eq!(o.len(), 4);
        assert_eq!(o, order(&s.plan.targets, 2, 4), "the same seed, the same order");
        assert!((0..20).any(|seed| order(&s.plan.targets, 2, seed) != o), "the seed orders");
        for (bad, words) in [
            ("targets = \"P0\"\nattempts = 1\ntime_limit_s = 5\n", "targets"),
            ("targets = \"all\"\nattempts = 0\ntime_limit_s = 5\n", "attempts = 0"),
            ("targets = \"all\"\nattempts = 1\ntime_limit_s = -1\n", "time_limit_s = -1"),
            ("targets = \"all\"\nattempts = 1\ntime_limit_s = 5\nspeed = 2\n", "unknown field"),
        ] {
            std::fs::write(dir.path().join(PLAN_FILE), bad).unwrap();
            let e = TrialSetup::open(dir.path()).unwrap_err().to_string();
            assert!(e.contains(words) && e.contains("plan.toml"), "{e}");
        }
    }

    /// An attempt: begun, engaged, taken over, ended by the time limit,
    /// marked; the next begins; the goal on the simulated rig marks itself.
    #[test]
    fn attempts_end_at_the_goal_the_time_limit_or_a_stop_and_count_at_their_mark() {
        let dir = tempfile::tempdir().unwrap();
        let (mut w, a) = TrialWalker::new(setup(dir.path(), PLAN));
        assert!(a.is_empty());
        let a = w.tick(tick(0.0, Mode::Manual));
        let Some(TrialAction::Begin { target, episode }) = a.first().cloned() else { panic!("{a:?}") };
        assert!(episode.starts_with("a01-"), "{episode}");
        assert_eq!(w.status(0.0).current.unwrap().phase, "waiting for the engage");
        // No time limit before the engage.
        assert!(w.tick(tick(100.0, Mode::Manual)).is_empty());
        w.tick(tick(101.0, Mode::Autonomous));
        w.tick(TrialTick { intervention: true, ..tick(102.0, Mode::Manual) });
        let a = w.tick(tick(112.0, Mode::Autonomous));
        assert!(a.contains(&TrialAction::Disengage) && a.iter().any(|x| matches!(x, TrialAction::Note(n) if n.contains("time limit"))), "{a:?}");
        assert!(w.tick(tick(113.0, Mode::Manual)).is_empty(), "an ended attempt waits for its mark");
        let a = w.mark(EpisodeOutcome::Failed, 114.0);
        assert!(matches!(&a[0], TrialAction::CloseRecording(EpisodeOutcome::Failed, _)), "{a:?}");
        let r = &w.setup.progress.attempts[0];
        assert_eq!((r.target, r.outcome, r.takeovers, r.reason.as_str()), (target, AttemptOutcome::Failed, 1, "time limit (10 s)"));
        assert!((r.time_s - 11.0).abs() < 1e-9, "{r:?}");
        // The second: reached on the simulated rig, marked by itself.
        let a = w.tick(tick(120.0, Mode::Manual));
        assert!(matches!(a.first(), Some(TrialAction::Begin { .. })));
        w.tick(tick(121.0, Mode::Autonomous));
        let a = w.tick(TrialTick { goal_reached: true, ..tick(125.0, Mode::Autonomous) });
        assert!(a.iter().any(|x| matches!(x, TrialAction::CloseRecording(EpisodeOutcome::Succeeded, _))), "{a:?}");
        assert_eq!(w.setup.progress.attempts[1].outcome, AttemptOutcome::Reached);
        // The third: a stop ends it; reached after a takeover when marked +.
        w.tick(tick(130.0, Mode::Manual));
        w.tick(tick(131.0, Mode::Autonomous));
        w.tick(TrialTick { intervention: true, ..tick(132.0, Mode::Manual) });
        let a = w.tick(tick(133.0, Mode::Stopped));
        assert!(a.iter().any(|x| matches!(x, TrialAction::Note(n) if n.contains("ended: stopped"))), "{a:?}");
        w.mark(EpisodeOutcome::Succeeded, 134.0);
        assert_eq!(w.setup.progress.attempts[2].outcome, AttemptOutcome::ReachedAfterTakeover);
        w.tick(tick(140.0, Mode::Manual));
        // Driven to the goal by hand: ended, but not marked by itself.
        let a = w.tick(TrialTick { goal_reached: true, ..tick(140.5, Mode::Manual) });
        assert!(!a.iter().any(|x| matches!(x, TrialAction::CloseRecording(..))) && w.status(140.5).current.unwrap().phase.contains("before any engage"), "{a:?}");
        w.mark(EpisodeOutcome::Failed, 141.0);
        let a = w.tick(tick(150.0, Mode::Manual));
        assert!(a.iter().any(|x| matches!(x, TrialAction::Note(n) if n.contains("done: 2 of 4 reached (1 after a takeover)"))), "{a:?}");
        let all = w.status(150.0).tally.pop().unwrap();
        assert_eq!((all.attempts, all.reached, all.after_takeover, all.failed, all.takeovers), (4, 2, 1, 2, 2));
    }

    /// The progress file resumes a trial at its next attempt; the attempt a
    /// crash cut is recorded as cut and done again, never counted.
    #[test]
    fn a_trial_resumes_at_its_next_attempt_and_redoes_the_one_cut() {
        let dir = tempfile::tempdir().unwrap();
        let (mut w, _) = TrialWalker::new(setup(dir.path(), PLAN));
        let save = |acts: &[TrialAction]| {
            for a in acts {
                if let TrialAction::Save(t) = a {
                    std::fs::write(dir.path().join(PROGRESS_FILE), t).unwrap();
                }
            }
        };
        save(&w.tick(tick(0.0, Mode::Manual)));
        save(&w.mark(EpisodeOutcome::Failed, 1.0));
        save(&w.tick(tick(2.0, Mode::Manual))); // the second begins, then the crash
        drop(w);
        let (mut w, a) = TrialWalker::new(TrialSetup::open(dir.path()).unwrap());
        assert!(a.iter().any(|x| matches!(x, TrialAction::Note(n) if n.contains("attempt 2") && n.contains("cut"))), "{a:?}");
        assert!(a.iter().any(|x| matches!(x, TrialAction::Note(n) if n.contains("1 of 4 attempts done"))), "{a:?}");
        let a = w.tick(tick(0.0, Mode::Manual));
        assert!(matches!(&a[0], TrialAction::Begin { episode, .. } if episode.starts_with("a02-") && episode.ends_with("-redo1")), "the cut attempt is done again, under a name of its own: {a:?}");
        assert_eq!(w.status(0.0).done, 1);
        assert_eq!(w.setup.progress.attempts.iter().filter(|r| r.outcome == AttemptOutcome::Cut).count(), 1);
        // A changed plan is refused, not mixed with the old order.
        std::fs::write(dir.path().join(PLAN_FILE), PLAN.replace("seed = 4", "seed = 5")).unwrap();
        let e = TrialSetup::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("the plan changed"), "{e}");
    }
}
