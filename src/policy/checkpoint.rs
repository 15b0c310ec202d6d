//! Checkpoints (DESIGN.md section 4): a directory with `policy.toml` (the
//! configuration, statistics, encoder reference, metrics) and
//! `policy.safetensors` (the head, PyTorch `state_dict()` names).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::encoder::{Encoder, EncoderConfig, EncoderSource};
use super::error::{PolicyError, Result};
use super::head::{FrameStats, GoalStats, Head, HeadConfig};
use crate::rig::{AxisPositions, JoystickState};

pub const TOML_NAME: &str = "policy.toml";
pub const WEIGHTS_NAME: &str = "policy.safetensors";
/// The frame tokens' statistics (`mean`, `std`, each [P, d]) beside the
/// weights: kept out of `policy.safetensors` so that stays the head's
/// `state_dict()`.
pub const FRAME_STATS_NAME: &str = "frame_stats.safetensors";

/// Training-set mean and standard deviation per axis (translation, rotation, knob).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateStats {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Default for StateStats {
    fn default() -> Self {
        StateStats { mean: [0.0; 3], std: [1.0; 3] }
    }
}

impl StateStats {
    /// z-scores a raw joystick state as training does (a zero std counts as 1).
    pub fn normalise(&self, s: JoystickState) -> [f32; 3] {
        self.z(s.to_array())
    }
    /// z-scores three raw numbers (a command's axes, or the axis positions).
    pub fn z(&self, v: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| (v[i] - self.mean[i]) / if self.std[i] > 0.0 { self.std[i] } else { 1.0 })
    }
}

/// What the policy is told of one tick besides its frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TickState {
    /// The command the rig was sent.
    pub command: JoystickState,
    /// The axes' positions from telemetry when the tick began; none when
    /// the rig reported none. Only a head with `positions` reads them.
    pub positions: Option<AxisPositions>,
}

impl From<JoystickState> for TickState {
    fn from(command: JoystickState) -> Self {
        TickState { command, positions: None }
    }
}

impl TickState {
    pub fn new(command: JoystickState, positions: AxisPositions) -> Self {
        TickState { command, positions: Some(positions) }
    }
}

/// Axis positions as the state input holds them: depth mm, rotation and knob degrees.
pub fn position_array(p: &AxisPositions) -> [f32; 3] {
    [p.translation_mm as f32, p.rotation_deg as f32, p.knob_deg as f32]
}

/// How a tick becomes a row of the head's state input: the command
/// z-scored, then (for a head that reads them) the axis positions z-scored
/// with their own statistics; all zeros for the no-states ablation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StateInput {
    pub stats: StateStats,
    pub positions: Option<StateStats>,
    pub zero: bool,
}

/// A positions policy was given a tick without them.
pub const NO_POSITIONS: &str = "this policy reads the rig's axis positions and the rig reported none this tick (telemetry lost, or the axes not homed)";

impl StateInput {
    pub fn width(&self) -> usize {
        if self.positions.is_some() { 6 } else { 3 }
    }
    /// The row for one tick; an error (`NO_POSITIONS`) when the head reads
    /// positions and the tick has none.
    pub fn row(&self, s: &TickState) -> std::result::Result<Vec<f32>, &'static str> {
        self.row_of(s.command.to_array(), s.positions.as_ref().map(position_array))
    }
    /// `row` from raw numbers: the command's axes and the positions as
    /// `position_array` gives them (as the feature cache holds both).
    pub fn row_of(&self, command: [f32; 3], positions: Option<[f32; 3]>) -> std::result::Result<Vec<f32>, &'static str> {
        let mut v = self.stats.z(command).to_vec();
        if let Some(ps) = &self.positions {
            v.extend(ps.z(positions.ok_or(NO_POSITIONS)?));
        }
        if self.zero {
            v.iter_mut().for_each(|x| *x = 0.0);
        }
        Ok(v)
    }
}

/// DINO-CVA's ablation variants (the paper's Table III), trained as such.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    Full,
    /// Without the gated goal fusion: the temporal features go straight to the MLP.
    NoGoal,
    /// Frames replaced by zeros (the keys carry only their positions).
    NoVision,
    /// States replaced by zeros (the queries carry only their positions).
    NoStates,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::Full => "full",
            Variant::NoGoal => "no-goal",
            Variant::NoVision => "no-vision",
            Variant::NoStates => "no-states",
        }
    }
    /// The row label of the paper's Table III.
    pub fn label(self) -> &'static str {
        match self {
            Variant::Full => "DINO-CVA",
            Variant::NoGoal => "No goal",
            Variant::NoVision => "No vision",
            Variant::NoStates => "No states",
        }
    }
}

impl Variant {
    /// A checkpoint's variant: `policy.toml` `[training] variant` (absent:
    /// the full model). The error is the reason, for the caller to place.
    pub fn of(toml: &PolicyToml) -> std::result::Result<Variant, String> {
        match toml.training.get("variant").and_then(|v| v.as_str()).unwrap_or("full") {
            "full" => Ok(Variant::Full),
            "no-goal" => Ok(Variant::NoGoal),
            "no-vision" => Ok(Variant::NoVision),
            "no-states" => Ok(Variant::NoStates),
            other => Err(format!("[training] variant `{other}` is not known (full, no-goal, no-vision, no-states)")),
        }
    }
}

/// The head section as written: a preset name, and dimensions that override it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct HeadSection {
    /// `paper`, `small`, or `custom` (then every dimension must be given).
    pub preset: String,
    #[serde(flatten)]
    pub dims: BTreeMap<String, toml::Value>,
}

/// `[runtime]` of `policy.toml`: how the engine turns the head's answers
/// into proposals.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RuntimeSection {
    /// A horizon head's temporal ensembling (ACT's): each tick's command is
    /// the weighted mean of what every chunk covering it said about it, a
    /// chunk made `a` ticks before weighing exp(-ensemble * a). Absent: the
    /// newest chunk's entry alone.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ensemble: Option<f64>,
    /// A proposal whose frame is older than this (ms) is stale, however far
    /// its chunk plans (the loop config's budget applies too; the smaller wins).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_age_ms: Option<u64>,
    /// The engine's arithmetic in the console and trials: `bf16` runs the
    /// encoder in bf16 where the CPU computes it natively (about twice as
    /// fast: the paper preset keeps up at 5 fps on 2 cores) and f32 elsewhere.
    /// Absent: f32.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<super::engine::Precision>,
    /// Plans a second in real time, a whole multiple of the window's `fps`
    /// (10 for a 2.5 fps window: a plan at every third tick of a 30 Hz
    /// loop, the window's frames at their trained spacing behind the newest).
    /// Absent: the engine measures its step at load and plans as often as
    /// it keeps up (lockstep trials: at the window's rate).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plan_hz: Option<f64>,
}

impl RuntimeSection {
    fn is_default(&self) -> bool {
        *self == RuntimeSection::default()
    }

    /// What is wrong with these settings for a head of this horizon.
    pub fn problem(&self, horizon: i64) -> Option<String> {
        match self.ensemble {
            Some(m) if !m.is_finite() || m.abs() > 10.0 => Some(format!("[runtime] ensemble = {m} should be a number between -10 and 10 (0.1 is a usual choice)")),
            Some(_) if horizon < 2 => Some("[runtime] ensemble needs a head with a horizon of 2 or more (its [head] horizon is 1); remove the key".into()),
            _ => match (self.max_age_ms, self.plan_hz) {
                (Some(0), _) => Some("[runtime] max_age_ms = 0 would make every proposal stale; give the age in milliseconds (for example 300) or remove the key".into()),
                (_, Some(hz)) if !(hz.is_finite() && hz > 0.0 && hz <= 240.0) => {
                    Some(format!("[runtime] plan_hz = {hz} should be plans a second between the window's fps and the loop's (10 for a 2.5 fps window), or removed to let the engine choose"))
                }
                _ => None,
            },
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyToml {
    /// File format version (1).
    pub format: u32,
    pub fps: f64,
    /// The head was trained on normalised frame tokens: the checkpoint
    /// needs its `frame_stats.safetensors` (absent in checkpoints from
    /// before this key, which load with or without the file).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub frame_stats: bool,
    pub head: HeadSection,
    pub stats: StateStats,
    /// The training goals' CLS statistics (the goal embedding is z-scored
    /// with them); absent in checkpoints from before they existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub goal_stats: Option<GoalStats>,
    /// The training set's axis positions' statistics (depth mm, rotation
    /// and knob degrees): present exactly when the head reads positions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_stats: Option<StateStats>,
    pub encoder: EncoderSource,
    /// How the policy runs (not how it was trained); absent: the defaults.
    #[serde(default, skip_serializing_if = "RuntimeSection::is_default")]
    pub runtime: RuntimeSection,
    /// Free-form: split, epochs, optimiser, data sets.
    #[serde(default)]
    pub training: toml::Table,
    #[serde(default)]
    pub metrics: BTreeMap<String, f64>,
}

impl PolicyToml {
    pub fn new(preset: &str, config: &HeadConfig, encoder: EncoderSource) -> PolicyToml {
        let dims = toml::Value::try_from(config).ok().and_then(|v| v.as_table().cloned()).unwrap_or_default().into_iter().collect();
        PolicyToml {
            format: 1,
            fps: 30.0,
            frame_stats: false,
            head: HeadSection { preset: preset.to_string(), dims },
            stats: StateStats::default(),
            goal_stats: None,
            position_stats: None,
            encoder,
            runtime: RuntimeSection::default(),
            training: toml::Table::new(),
            metrics: BTreeMap::new(),
        }
    }

    /// The head configuration: the preset's, with the stated dimensions over it.
    pub fn head_config(&self, file: &Path) -> Result<HeadConfig> {
        let mut base = match self.head.preset.as_str() {
            "custom" => toml::Table::new(),
            p => {
                let preset = HeadConfig::preset(p).map_err(|e| PolicyError::Config { file: file.to_path_buf(), reason: format!("[head] {e}") })?;
                toml::Value::try_from(preset).ok().and_then(|v| v.as_table().cloned()).unwrap_or_default()
            }
        };
        for (k, v) in &self.head.dims {
            base.insert(k.clone(), v.clone());
        }
        let c: HeadConfig = toml::Value::Table(base).try_into().map_err(|e: toml::de::Error| PolicyError::Config { file: file.to_path_buf(), reason: format!("[head]: {}", e.message()) })?;
        c.check().map_err(|e| PolicyError::Config { file: file.to_path_buf(), reason: e.to_string() })?;
        Ok(c)
    }

    pub fn read(file: &Path) -> Result<PolicyToml> {
        let text = crate::files::read_to_string(file).map_err(|e| PolicyError::Config { file: file.to_path_buf(), reason: format!("cannot read: {e}") })?;
        // The whole error, not its message alone: it shows the line and the
        // table (a missing `std` says which statistics lack it).
        let t: PolicyToml = toml::from_str(&text).map_err(|e| PolicyError::Config { file: file.to_path_buf(), reason: e.to_string().trim_end().to_string() })?;
        if t.format != 1 {
            return Err(PolicyError::Config { file: file.to_path_buf(), reason: format!("format {} is not known to this cathnav (it reads format 1)", t.format) });
        }
        t.check().map_err(|reason| PolicyError::Config { file: file.to_path_buf(), reason })?;
        Ok(t)
    }

    /// Every number outside the head's dimensions (checked by
    /// `head_config`): the window's frame rate, and every statistic finite
    /// with a spread above zero (a zero spread would divide by zero, a NaN
    /// would reach the gate as the first autonomous command).
    pub fn check(&self) -> std::result::Result<(), String> {
        if !(self.fps.is_finite() && (1.0..=240.0).contains(&self.fps)) {
            // 1e300 as 1e300, not three hundred digits.
            let fps = if self.fps.abs() >= 1e6 { format!("{:e}", self.fps) } else { self.fps.to_string() };
            return Err(format!("fps = {fps} is out of range: the window's frame rate, from 1 to 240 (recordings are 30)"));
        }
        spread_ok("[stats]", &self.stats.mean, &self.stats.std)?;
        if let Some(p) = &self.position_stats {
            spread_ok("[position_stats]", &p.mean, &p.std)?;
        }
        if let Some(g) = &self.goal_stats {
            if g.mean.len() != g.std.len() {
                return Err(format!("[goal_stats] has {} means but {} spreads; retrain the policy", g.mean.len(), g.std.len()));
            }
            spread_ok("[goal_stats]", &g.mean, &g.std)?;
        }
        if let Some(config) = self.encoder.config() {
            config.check().map_err(|e| format!("[encoder]: {e}"))?;
        }
        Ok(())
    }
}

/// A loaded policy: encoder, head, statistics.
pub struct Policy {
    pub dir: Option<PathBuf>,
    pub toml: PolicyToml,
    pub encoder: Encoder,
    pub head: Head,
}

impl Policy {
    /// Reads a checkpoint directory.
    pub fn load(dir: &Path, device: Device) -> Result<Policy> {
        let file = dir.join(TOML_NAME);
        if !dir.is_dir() {
            return Err(PolicyError::Config { file: dir.to_path_buf(), reason: "not a checkpoint directory (it should hold policy.toml and policy.safetensors)".into() });
        }
        let toml = PolicyToml::read(&file)?;
        let config = toml.head_config(&file)?;
        if config.positions && toml.position_stats.is_none() {
            return Err(PolicyError::Config { file, reason: "the head reads axis positions but [position_stats] is missing; retrain the policy".into() });
        }
        if let Some(reason) = toml.runtime.problem(config.horizon) {
            return Err(PolicyError::Config { file, reason });
        }
        let encoder = Encoder::from_source(&toml.encoder, dir, device)?;
        check_fit(&file, &encoder.config, &config)?;
        let mut head = Head::load(&dir.join(WEIGHTS_NAME), config, device)?;
        head.set_goal_norm(toml.goal_stats.as_ref()).map_err(|e| PolicyError::Config { file: file.clone(), reason: e.to_string() })?;
        let fs = dir.join(FRAME_STATS_NAME);
        if toml.frame_stats && !fs.is_file() {
            return Err(PolicyError::Config { file: fs, reason: format!("is missing; this head was trained on normalised frame tokens ({TOML_NAME} says `frame_stats = true`) and steers wrong without them: copy the whole checkpoint folder again") });
        }
        if fs.is_file() {
            let bad = |reason: String| PolicyError::Config { file: fs.clone(), reason };
            let t: BTreeMap<String, Tensor> = Tensor::read_safetensors(&fs).map_err(|e| bad(format!("unreadable ({e}); copy the checkpoint again, or retrain")))?.into_iter().collect();
            let (Some(mean), Some(std)) = (t.get("mean"), t.get("std")) else { return Err(bad("should hold `mean` and `std`; retrain the policy".into())) };
            finite_or(&fs, "mean", mean)?;
            finite_or(&fs, "std", std)?;
            if std.le(0.0).any().int64_value(&[]) == 1 {
                return Err(bad("`std` holds a zero or negative spread; the file is damaged: copy it again or retrain".into()));
            }
            let stats = FrameStats { mean: mean.shallow_clone(), std: std.shallow_clone() };
            head.set_frame_norm(Some(&stats)).map_err(|e| bad(format!("{e}; it belongs to another checkpoint")))?;
        }
        Ok(Policy { dir: Some(dir.to_path_buf()), toml, encoder, head })
    }

    /// A fresh (untrained) policy.
    pub fn new(preset: &str, config: HeadConfig, source: EncoderSource, device: Device) -> Result<Policy> {
        let encoder = Encoder::from_source(&source, Path::new("."), device)?;
        check_fit(Path::new("(new policy)"), &encoder.config, &config)?;
        let head = Head::new(config.clone(), device)?;
        Ok(Policy { dir: None, toml: PolicyToml::new(preset, &config, source), encoder, head })
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        self.save_as(dir, Kind::Float)
    }

    /// `save`, with the head's weights in `kind` (`Kind::Half` for a packed
    /// checkpoint: half the file, loading back into float32).
    pub fn save_as(&self, dir: &Path, kind: Kind) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| PolicyError::Write { file: dir.to_path_buf(), reason: format!("cannot create the folder: {e}") })?;
        let fs = dir.join(FRAME_STATS_NAME);
        let mut toml = self.toml.clone();
        toml.frame_stats = self.head.frame_stats().is_some();
        let file = dir.join(TOML_NAME);
        let text = toml::to_string_pretty(&toml).map_err(|e| PolicyError::Write { file: file.clone(), reason: e.to_string() })?;
        // Each file whole or not at all (`atomic`); policy.toml, which says
        // what the folder holds, last.
        self.head.save_as(&dir.join(WEIGHTS_NAME), kind)?;
        match self.head.frame_stats() {
            Some(s) => crate::atomic::write_with(&fs, |tmp| Tensor::write_safetensors(&[("mean", s.mean), ("std", s.std)], tmp)).map_err(|e| PolicyError::Write { file: fs.clone(), reason: e.to_string() })?,
            None if fs.is_file() => std::fs::remove_file(&fs).map_err(|e| PolicyError::Write { file: fs.clone(), reason: format!("cannot remove the stale file: {e}") })?,
            None => {}
        }
        crate::atomic::write(&file, text).map_err(|e| PolicyError::Write { file: file.clone(), reason: e.to_string() })
    }

    /// The weight average of checkpoints fine-tuned from one another (a
    /// "model soup": DAgger rounds, or runs from one `--init`): one policy
    /// whose weights are each the mean of theirs. They must agree on
    /// everything but the weights (head options, encoder, variant and every
    /// normalisation), or the mean would be no policy any of them trained.
    /// The first's `policy.toml` is kept, its metrics dropped (they were
    /// the first's alone), and `[training] averaged` lists the checkpoints.
    pub fn average(dirs: &[PathBuf], device: Device) -> Result<Policy> {
        let [first_dir, rest @ ..] = dirs else { return Err(PolicyError::Input("give two or more checkpoints to average".into())) };
        if rest.is_empty() {
            return Err(PolicyError::Input(format!("only {} was given: give two or more checkpoints to average", first_dir.display())));
        }
        let mut first = Policy::load(first_dir, device)?;
        let mut others = Vec::with_capacity(rest.len());
        for dir in rest {
            let p = Policy::load(dir, device)?;
            let differs = |what: &str| PolicyError::Config {
                file: dir.join(TOML_NAME),
                reason: format!("its {what} differ from {}'s; only checkpoints fine-tuned from one another average into a policy (same preset, head options, encoder, variant and statistics)", first_dir.display()),
            };
            let frames_same = match (first.head.frame_stats(), p.head.frame_stats()) {
                (None, None) => true,
                (Some(a), Some(b)) => a.mean.equal(&b.mean) && a.std.equal(&b.std),
                _ => false,
            };
            if p.head.config != first.head.config || p.toml.head.preset != first.toml.head.preset {
                return Err(differs("head options"));
            }
            if p.toml.encoder != first.toml.encoder {
                return Err(differs("encoder settings"));
            }
            if Variant::of(&p.toml) != Variant::of(&first.toml) {
                return Err(differs("variant settings"));
            }
            if p.toml.stats != first.toml.stats || p.toml.position_stats != first.toml.position_stats || p.toml.goal_stats != first.toml.goal_stats || !frames_same {
                return Err(differs("state, position, goal or frame statistics"));
            }
            others.push(p);
        }
        first.head.average_with(&others.iter().map(|p| &p.head).collect::<Vec<_>>())?;
        let names: Vec<toml::Value> = dirs.iter().map(|d| toml::Value::String(d.display().to_string())).collect();
        first.toml.training.insert("averaged".into(), toml::Value::Array(names));
        first.toml.metrics.clear();
        first.dir = None;
        Ok(first)
    }

    pub fn stats(&self) -> StateStats {
        self.toml.stats
    }

    /// How ticks become the head's state input (its variant included).
    pub fn state_input(&self) -> StateInput {
        let zero = Variant::of(&self.toml) == Ok(Variant::NoStates);
        let positions = if self.head.config.positions { Some(self.toml.position_stats.unwrap_or_default()) } else { None };
        StateInput { stats: self.stats(), positions, zero }
    }

    /// Sets the goal statistics in both places that hold them: `policy.toml`
    /// (what is saved) and the head (what z-scores the goal).
    pub fn set_goal_stats(&mut self, stats: Option<GoalStats>) -> Result<()> {
        self.head.set_goal_norm(stats.as_ref())?;
        self.toml.goal_stats = stats;
        Ok(())
    }

    /// Sets the frame tokens' normalisation (`frame_stats.safetensors` on save).
    pub fn set_frame_stats(&mut self, stats: Option<&FrameStats>) -> Result<()> {
        self.head.set_frame_norm(stats)
    }

    /// One prediction from a window of frames' tokens [n, P, d], raw states
    /// and the goal image's tokens [P, d] (or its CLS [d] alone, for a head
    /// that reads no goal patches).
    pub fn predict_tokens(&self, tokens: &Tensor, states: &[TickState], goal: &Tensor) -> Result<JoystickState> {
        self.predict_tokens_for(tokens, states, goal, None)
    }

    /// `predict_tokens` for a goal of a named target (a `goal_target` head reads it).
    pub fn predict_tokens_for(&self, tokens: &Tensor, states: &[TickState], goal: &Tensor, target: Option<crate::rig::Target>) -> Result<JoystickState> {
        let n = tokens.size()[0] as usize;
        if n != states.len() || n == 0 {
            return Err(PolicyError::Input(format!("{n} frames but {} states; give one state per frame", states.len())));
        }
        let n_max = self.head.config.seq_len as usize;
        if n > n_max {
            return Err(PolicyError::Input(format!("{n} frames; this policy's window is {n_max}")));
        }
        // Short windows are padded at the front with the first frame and state.
        let pad = n_max - n;
        let idx: Vec<i64> = (0..n_max).map(|i| i.saturating_sub(pad) as i64).collect();
        let idx_t = Tensor::from_slice(&idx).to_device(tokens.device());
        let frames = tokens.index_select(0, &idx_t).unsqueeze(0);
        let input = self.state_input();
        let mut z: Vec<f32> = Vec::with_capacity(n_max * input.width());
        for &i in &idx {
            z.extend(input.row(&states[i as usize]).map_err(|e| PolicyError::Input(e.into()))?);
        }
        let st = Tensor::from_slice(&z).reshape([1, n_max as i64, input.width() as i64]).to_device(tokens.device());
        let _g = tch::no_grad_guard();
        let goal = if goal.dim() == 2 { goal.unsqueeze(0) } else { goal.reshape([1, -1]) };
        let targets = target.map(|t| Tensor::from_slice(&[t.index() as i64]));
        let y = self.head.forward_for(&frames, &st, &goal, targets.as_ref(), false)?;
        let v: Vec<f32> = Vec::<f32>::try_from(y.reshape([-1]).to_device(Device::Cpu))?;
        Ok(JoystickState { translation: v[0], rotation: v[1], knob: v[2] })
    }
}

/// Means finite, spreads finite and above zero.
fn spread_ok(table: &str, mean: &[f32], std: &[f32]) -> std::result::Result<(), String> {
    if let Some((i, v)) = mean.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(format!("{table} mean[{i}] = {v} is not a finite number; the checkpoint is damaged: copy it again or retrain"));
    }
    if let Some((i, v)) = std.iter().enumerate().find(|(_, v)| !(v.is_finite() && **v > 0.0)) {
        return Err(format!("{table} std[{i}] = {v} should be a finite number above 0; the checkpoint is damaged: copy it again or retrain"));
    }
    Ok(())
}

/// A weight read from a file, in float32: float16 and bfloat16 (a packed
/// checkpoint, or weights published so) convert; anything else (integers,
/// doubles) is refused, naming the file and the tensor.
pub(crate) fn float32_or(file: &Path, name: &str, t: Tensor) -> Result<Tensor> {
    match t.kind() {
        Kind::Float => Ok(t),
        Kind::Half | Kind::BFloat16 => Ok(t.to_kind(Kind::Float)),
        other => Err(PolicyError::Dtype { file: file.to_path_buf(), name: name.to_string(), found: format!("{other:?}") }),
    }
}

/// Every value of a tensor read from a file finite (NaN or infinite
/// weights would reach the gate as the first autonomous command).
pub(crate) fn finite_or(file: &Path, name: &str, t: &Tensor) -> Result<()> {
    if t.isfinite().all().int64_value(&[]) == 1 {
        return Ok(());
    }
    Err(PolicyError::Config { file: file.to_path_buf(), reason: format!("tensor `{name}` holds NaN or infinite values; the file is damaged: copy it again or retrain") })
}

fn check_fit(file: &Path, e: &EncoderConfig, h: &HeadConfig) -> Result<()> {
    if e.dim != h.dim || e.tokens() != h.tokens {
        return Err(PolicyError::Config {
            file: file.to_path_buf(),
            reason: format!("the encoder gives {} tokens of {} but the head expects {} of {} (fix: pair the paper preset with ViT-S/14, small with the tiny encoder)", e.tokens(), e.dim, h.tokens, h.dim),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> Policy {
        tch::manual_seed(1);
        Policy::new("small", HeadConfig::small(), EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY }, Device::Cpu).unwrap()
    }

    #[test]
    fn averaging_gives_each_weights_mean_and_refuses_checkpoints_that_differ() {
        let dir = tempfile::tempdir().unwrap();
        let dirs: Vec<PathBuf> = (0..3).map(|i| dir.path().join(format!("c{i}"))).collect();
        for (i, d) in dirs.iter().enumerate() {
            tch::manual_seed(i as i64 + 1);
            let mut p = Policy::new("small", HeadConfig::small(), EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY }, Device::Cpu).unwrap();
            p.toml.metrics.insert("val_mse".into(), 0.1);
            p.save(d).unwrap();
        }
        let all: Vec<Policy> = dirs.iter().map(|d| Policy::load(d, Device::Cpu).unwrap()).collect();
        let avg = Policy::average(&dirs, Device::Cpu).unwrap();
        let out = dir.path().join("avg");
        avg.save(&out).unwrap();
        let back = Policy::load(&out, Device::Cpu).unwrap();
        let vars = back.head.vs.variables();
        let inputs: Vec<_> = all.iter().map(|p| p.head.vs.variables()).collect();
        for (name, v) in &vars {
            let mean = (&inputs[0][name] + &inputs[1][name] + &inputs[2][name]) / 3.0;
            let diff = (v - &mean).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "{name}: {diff} from the mean");
        }
        // The weights moved (the inputs differ), the record says where from, and the first's metrics are gone.
        let w = "xattn.in_proj_weight";
        assert!(vars[w].not_equal_tensor(&inputs[0][w]).any().int64_value(&[]) == 1);
        assert_eq!(back.toml.training.get("averaged").and_then(|v| v.as_array()).map(|a| a.len()), Some(3));
        assert!(back.toml.metrics.is_empty());
        // One checkpoint is not an average.
        let Err(e) = Policy::average(&dirs[..1], Device::Cpu) else { panic!("one checkpoint was averaged") };
        assert!(e.to_string().contains("two or more"), "{e}");
        // Other statistics: refused, naming the file.
        let mut odd = Policy::load(&dirs[2], Device::Cpu).unwrap();
        odd.toml.stats = StateStats { mean: [0.5, 0.0, -0.1], std: [0.2, 0.3, 0.4] };
        odd.save(&dirs[2]).unwrap();
        let Err(e) = Policy::average(&dirs, Device::Cpu) else { panic!("checkpoints with other statistics were averaged") };
        let e = e.to_string();
        assert!(e.contains("c2") && e.contains("statistics differ from"), "{e}");
        // Another head: refused.
        let other = dir.path().join("wide");
        tch::manual_seed(4);
        Policy::new("small", HeadConfig { mlp: vec![40, 20], ..HeadConfig::small() }, EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY }, Device::Cpu).unwrap().save(&other).unwrap();
        let Err(e) = Policy::average(&[dirs[0].clone(), other], Device::Cpu) else { panic!("heads of other shapes were averaged") };
        assert!(e.to_string().contains("head options differ"), "{e}");
    }

    #[test]
    fn checkpoint_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = small();
        p.toml.stats = StateStats { mean: [0.5, 0.0, -0.1], std: [0.2, 0.3, 0.4] };
        p.toml.metrics.insert("val_mse".into(), 0.25);
        p.save(dir.path()).unwrap();
        let q = Policy::load(dir.path(), Device::Cpu).unwrap();
        assert_eq!(q.toml.stats, p.toml.stats);
        assert_eq!(q.head.config, HeadConfig::small());
        assert_eq!(q.toml.metrics["val_mse"], 0.25);
        let tokens = Tensor::randn([3, 17, 32], (tch::Kind::Float, Device::Cpu));
        let goal = Tensor::randn([32], (tch::Kind::Float, Device::Cpu));
        let s = vec![TickState::from(JoystickState::new(0.5, 0.1, 0.0)); 3];
        assert_eq!(p.predict_tokens(&tokens, &s, &goal).unwrap(), q.predict_tokens(&tokens, &s, &goal).unwrap());
    }

    #[test]
    fn a_packed_checkpoint_holds_float16_loads_into_float32_and_an_integer_weight_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = small();
        let (full, packed) = (dir.path().join("full"), dir.path().join("packed"));
        p.save(&full).unwrap();
        p.save_as(&packed, Kind::Half).unwrap();
        let file: BTreeMap<String, Tensor> = Tensor::read_safetensors(packed.join(WEIGHTS_NAME)).unwrap().into_iter().collect();
        assert!(file.values().all(|t| t.kind() == Kind::Half));
        let size = |d: &Path| std::fs::metadata(d.join(WEIGHTS_NAME)).unwrap().len() as f64;
        assert!(size(&packed) < 0.6 * size(&full), "{} against {}", size(&packed), size(&full));
        let q = Policy::load(&packed, Device::Cpu).unwrap();
        assert!(q.head.vs.variables().values().all(|t| t.kind() == Kind::Float));
        // float16 keeps 11 bits: each weight within its rounding, the answer close.
        let moved = p.head.max_weight_difference(&q.head).unwrap();
        assert!(moved > 0.0 && moved < 1e-3, "{moved}");
        let tokens = Tensor::randn([3, 17, 32], (Kind::Float, Device::Cpu));
        let goal = Tensor::randn([32], (Kind::Float, Device::Cpu));
        let s = vec![TickState::from(JoystickState::new(0.5, 0.1, 0.0)); 3];
        let (a, b) = (p.predict_tokens(&tokens, &s, &goal).unwrap(), q.predict_tokens(&tokens, &s, &goal).unwrap());
        assert!((a.translation - b.translation).abs() < 1e-2 && (a.rotation - b.rotation).abs() < 1e-2 && (a.knob - b.knob).abs() < 1e-2, "{a:?} against {b:?}");
        // A weight in integers is no packed checkpoint: refused, naming the file and the tensor.
        let mut ints: Vec<(String, Tensor)> = file.into_iter().collect();
        ints[0].1 = ints[0].1.to_kind(Kind::Int);
        Tensor::write_safetensors(&ints, packed.join(WEIGHTS_NAME)).unwrap();
        let Err(e) = Policy::load(&packed, Device::Cpu) else { panic!("integer weights loaded") };
        let e = e.to_string();
        assert!(e.contains(WEIGHTS_NAME) && e.contains(&ints[0].0) && e.contains("float16"), "{e}");
    }

    #[test]
    fn the_runtime_ensemble_round_trips_and_a_bad_one_is_refused_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = Policy::new("small", HeadConfig { horizon: 4, mlp: vec![40, 20], ..HeadConfig::small() }, EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY }, Device::Cpu).unwrap();
        p.toml.runtime.ensemble = Some(0.1);
        p.toml.runtime.max_age_ms = Some(300);
        p.toml.runtime.precision = Some(crate::policy::Precision::Bf16);
        p.save(dir.path()).unwrap();
        let text = std::fs::read_to_string(dir.path().join(TOML_NAME)).unwrap();
        assert!(text.contains("[runtime]") && text.contains("ensemble = 0.1") && text.contains("max_age_ms = 300") && text.contains("precision = \"bf16\""), "{text}");
        let q = Policy::load(dir.path(), Device::Cpu).unwrap();
        assert_eq!(q.toml.runtime.ensemble, Some(0.1));
        assert_eq!((q.toml.runtime.max_age_ms, q.toml.runtime.precision), (Some(300), Some(crate::policy::Precision::Bf16)));
        assert_eq!(q.head.config.mlp, vec![40, 20], "a head's own MLP widths load");
        std::fs::write(dir.path().join(TOML_NAME), text.replace("ensemble = 0.1", "ensemble = 1e9")).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("policy.toml") && e.contains("ensemble"), "{e}");
        // A plain head (horizon 1) has no answers to ensemble.
        let mut one = small();
        one.toml.runtime.ensemble = Some(0.1);
        one.save(dir.path()).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("horizon"), "{e}");
        // Without the key nothing is written.
        small().save(dir.path()).unwrap();
        assert!(!std::fs::read_to_string(dir.path().join(TOML_NAME)).unwrap().contains("[runtime]"));
    }

    #[test]
    fn frame_statistics_round_trip_normalise_the_frames_and_a_wrong_file_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = small();
        // Tokens that are mostly a fixed picture, with a small change on top.
        let base = Tensor::randn([1, 17, 32], (tch::Kind::Float, Device::Cpu));
        let frames = &base + Tensor::randn([40, 17, 32], (tch::Kind::Float, Device::Cpu)) * 0.01;
        let fs = FrameStats::of(frames.chunk(3, 0).into_iter()).unwrap();
        assert_eq!(fs.mean.size(), vec![17, 32]);
        let m = (&fs.mean - base.get(0)).abs().max().double_value(&[]);
        assert!(m < 0.01, "the mean is the fixed picture: off by {m}");
        let sd = fs.std.mean(tch::Kind::Float).double_value(&[]);
        assert!((0.007..0.013).contains(&sd), "std {sd}");
        let s = vec![TickState::from(JoystickState::new(0.5, 0.1, 0.0)); 2];
        let goal = Tensor::randn([32], (tch::Kind::Float, Device::Cpu));
        let (a, b) = (frames.narrow(0, 0, 2), frames.narrow(0, 2, 2));
        let raw = (p.predict_tokens(&a, &s, &goal).unwrap(), p.predict_tokens(&b, &s, &goal).unwrap());
        p.set_frame_stats(Some(&fs)).unwrap();
        let normed = (p.predict_tokens(&a, &s, &goal).unwrap(), p.predict_tokens(&b, &s, &goal).unwrap());
        let spread = |x: &(JoystickState, JoystickState)| (x.0.translation - x.1.translation).abs() + (x.0.rotation - x.1.rotation).abs() + (x.0.knob - x.1.knob).abs();
        assert!(spread(&normed) > 10.0 * spread(&raw), "frames a hundredth apart: raw {raw:?} normed {normed:?}");
        p.save(dir.path()).unwrap();
        assert!(dir.path().join(FRAME_STATS_NAME).is_file());
        let q = Policy::load(dir.path(), Device::Cpu).unwrap();
        assert_eq!(q.predict_tokens(&a, &s, &goal).unwrap(), normed.0);
        // Statistics of another head's shape: refused, naming the file.
        Tensor::write_safetensors(&[("mean", Tensor::zeros([5, 32], (tch::Kind::Float, Device::Cpu))), ("std", Tensor::ones([5, 32], (tch::Kind::Float, Device::Cpu)))], dir.path().join(FRAME_STATS_NAME)).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains(FRAME_STATS_NAME) && e.contains("another checkpoint"), "{e}");
        // Saving a policy without them removes a stale file.
        let mut r = small();
        r.set_frame_stats(None).unwrap();
        r.save(dir.path()).unwrap();
        assert!(!dir.path().join(FRAME_STATS_NAME).exists());
    }

    #[test]
    fn goal_statistics_round_trip_and_z_score_the_goal() {
        let dir = tempfile::tempdir().unwrap();
        let mut p = small();
        let goals = Tensor::randn([5, 32], (tch::Kind::Float, Device::Cpu)) * 0.01 + 1.0;
        let gs = GoalStats::of(&goals);
        assert!(gs.std.iter().all(|&v| v > 1e-4 && v < 0.05), "{:?}", gs.std);
        let tokens = Tensor::randn([3, 17, 32], (tch::Kind::Float, Device::Cpu));
        let s = vec![TickState::from(JoystickState::new(0.5, 0.1, 0.0)); 3];
        let (g0, g1) = (goals.get(0), goals.get(1));
        let raw = (p.predict_tokens(&tokens, &s, &g0).unwrap(), p.predict_tokens(&tokens, &s, &g1).unwrap());
        p.set_goal_stats(Some(gs.clone())).unwrap();
        let normed = (p.predict_tokens(&tokens, &s, &g0).unwrap(), p.predict_tokens(&tokens, &s, &g1).unwrap());
        // Two goals a hundredth apart barely move the raw head; z-scored, they do.
        let spread = |a: &(JoystickState, JoystickState)| (a.0.translation - a.1.translation).abs() + (a.0.rotation - a.1.rotation).abs() + (a.0.knob - a.1.knob).abs();
        assert!(spread(&normed) > 10.0 * spread(&raw), "raw {raw:?} normed {normed:?}");
        p.save(dir.path()).unwrap();
        let q = Policy::load(dir.path(), Device::Cpu).unwrap();
        assert_eq!(q.toml.goal_stats.as_ref(), Some(&gs));
        assert_eq!(q.predict_tokens(&tokens, &s, &g0).unwrap(), normed.0);
        // A width that does not fit the head is refused, naming the file.
        let f = dir.path().join(TOML_NAME);
        let mut t = PolicyToml::read(&f).unwrap();
        t.goal_stats.as_mut().unwrap().mean.pop();
        std::fs::write(&f, toml::to_string_pretty(&t).unwrap()).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("policy.toml") && e.contains("goal_stats"), "{e}");
    }

    #[test]
    fn a_positions_checkpoint_round_trips_reads_the_positions_and_needs_its_statistics() {
        let dir = tempfile::tempdir().unwrap();
        tch::manual_seed(1);
        let config = HeadConfig { positions: true, ..HeadConfig::small() };
        assert!(config.expected().iter().any(|(n, s)| n == "axis_proj.weight" && s == &vec![32, 3]));
        assert!(!HeadConfig::small().expected().iter().any(|(n, _)| n.starts_with("axis_proj")), "the paper's names are unchanged");
        let mut p = Policy::new("small", config, EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY }, Device::Cpu).unwrap();
        p.toml.position_stats = Some(StateStats { mean: [120.0, 0.0, 10.0], std: [60.0, 20.0, 30.0] });
        p.save(dir.path()).unwrap();
        let q = Policy::load(dir.path(), Device::Cpu).unwrap();
        assert!(q.head.config.positions);
        assert_eq!(q.toml.position_stats, p.toml.position_stats);
        let tokens = Tensor::randn([3, 17, 32], (tch::Kind::Float, Device::Cpu));
        let goal = Tensor::randn([32], (tch::Kind::Float, Device::Cpu));
        let at = |mm: f64| vec![TickState::new(JoystickState::new(0.5, 0.1, 0.0), AxisPositions { translation_mm: mm, rotation_deg: 5.0, knob_deg: 0.0 }); 3];
        let (near, far) = (q.predict_tokens(&tokens, &at(20.0), &goal).unwrap(), q.predict_tokens(&tokens, &at(220.0), &goal).unwrap());
        assert_ne!(near, far, "the positions move the answer");
        assert_eq!(p.predict_tokens(&tokens, &at(20.0), &goal).unwrap(), near);
        let e = q.predict_tokens(&tokens, &[JoystickState::ZERO.into(); 3], &goal).err().unwrap().to_string();
        assert!(e.contains("axis positions"), "{e}");
        // Its statistics gone from policy.toml: refused, naming the file.
        let f = dir.path().join(TOML_NAME);
        let mut t = PolicyToml::read(&f).unwrap();
        t.position_stats = None;
        std::fs::write(&f, toml::to_string_pretty(&t).unwrap()).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("policy.toml") && e.contains("[position_stats]"), "{e}");
        // A paper-form checkpoint read as a positions head: its weights lack `axis_proj`.
        let plain = tempfile::tempdir().unwrap();
        small().save(plain.path()).unwrap();
        let e = Head::load(&plain.path().join(WEIGHTS_NAME), HeadConfig { positions: true, ..HeadConfig::small() }, Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("axis_proj"), "{e}");
    }

    /// NaN or infinite numbers anywhere a checkpoint holds them are refused
    /// at load, naming the file and the tensor or key (they used to load and
    /// reach the gate as the first autonomous command).
    #[test]
    fn non_finite_weights_and_statistics_are_refused_at_load() {
        let dir = tempfile::tempdir().unwrap();
        let p = small();
        // A weight.
        {
            let vars = p.head.vs.variables();
            let mut w = vars["ln_x.weight"].shallow_clone();
            tch::no_grad(|| {
                let _ = w.fill_(f64::NAN);
            });
        }
        p.save(dir.path()).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains(WEIGHTS_NAME) && e.contains("`ln_x.weight`") && e.contains("NaN or infinite"), "{e}");
        // Frame statistics: infinite, then a zero spread.
        let mut p = small();
        let mean = Tensor::zeros([17, 32], (tch::Kind::Float, Device::Cpu));
        p.set_frame_stats(Some(&FrameStats { mean: mean.shallow_clone(), std: mean.ones_like() })).unwrap();
        p.save(dir.path()).unwrap();
        assert!(Policy::load(dir.path(), Device::Cpu).is_ok());
        let fs = dir.path().join(FRAME_STATS_NAME);
        Tensor::write_safetensors(&[("mean", mean.fill(f64::INFINITY)), ("std", mean.ones_like())], &fs).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains(FRAME_STATS_NAME) && e.contains("`mean`"), "{e}");
        Tensor::write_safetensors(&[("mean", mean.zeros_like()), ("std", mean.zeros_like())], &fs).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains(FRAME_STATS_NAME) && e.contains("zero or negative"), "{e}");
        // Goal and position statistics.
        let mut p = small();
        p.toml.goal_stats = Some(GoalStats {
            mean: vec![0.0; 32],
            std: {
                let mut v = vec![1.0; 32];
                v[5] = -1.0;
                v
            },
        });
        p.save(dir.path()).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("[goal_stats] std[5] = -1"), "{e}");
    }

    /// A save that cannot write (a full disk, a file where the folder
    /// should be) says so, and is the machine's failure, not bad input.
    #[test]
    fn a_failed_save_says_it_cannot_write() {
        let dir = tempfile::tempdir().unwrap();
        let blocker = dir.path().join("file");
        std::fs::write(&blocker, b"x").unwrap();
        let e = small().save(&blocker.join("ck")).err().unwrap();
        assert!(!e.is_bad_input());
        let e = e.to_string();
        assert!(e.contains("cannot") && !e.contains("cannot read"), "{e}");
        // The weights file alone: a folder in the way of the file.
        let ck = dir.path().join("ck");
        small().save(&ck).unwrap();
        std::fs::remove_file(ck.join(WEIGHTS_NAME)).unwrap();
        std::fs::create_dir_all(ck.join(WEIGHTS_NAME).join("x")).unwrap();
        let e = small().save(&ck).err().unwrap();
        assert!(matches!(e, PolicyError::Write { .. }), "{e}");
        assert!(e.to_string().contains("cannot write") && e.to_string().contains("free space"), "{e}");
    }

    #[test]
    fn bad_checkpoints_name_the_file_and_fix() {
        let dir = tempfile::tempdir().unwrap();
        small().save(dir.path()).unwrap();
        let f = dir.path().join(TOML_NAME);
        let text = std::fs::read_to_string(&f).unwrap();
        std::fs::write(&f, text.replace("preset = \"small\"", "preset = \"medium\"")).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("unknown preset `medium`"), "{e}");
        std::fs::write(&f, &text).unwrap();
        let w = dir.path().join(WEIGHTS_NAME);
        let bytes = std::fs::read(&w).unwrap();
        std::fs::write(&w, &bytes[..bytes.len() - 100]).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("policy.safetensors"), "{e}");
        std::fs::remove_file(&f).unwrap();
        let e = Policy::load(dir.path(), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("policy.toml") && e.contains("cannot read"), "{e}");
    }
}
