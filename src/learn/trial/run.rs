//! One run of a trial: the rig, the pilot and the expert beside it, in
//! lockstep or in real time.

use super::*;

/// When the lockstep pilot sees a frame and when it plans.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Cadence {
    /// Every how many ticks a frame joins the engine's ring (the loop's fps
    /// over the policy's, over the plans per window frame).
    pub frame_step: u64,
    pub replan_every: u64,
}

impl Cadence {
    /// For a policy whose window runs at `policy_fps` in a loop at
    /// `loop_fps`, planning `spacing` times per window frame.
    pub fn of(policy_fps: f64, loop_fps: f64, replan_every: u64, spacing: usize) -> Result<Cadence> {
        let window_step = crate::policy::engine::frame_step(policy_fps, loop_fps).map_err(LearnError::Input)?;
        let spacing = spacing.max(1) as u64;
        if !window_step.is_multiple_of(spacing) {
            return Err(LearnError::Input(format!("{spacing} plans per window frame do not divide the window's step of {window_step} ticks")));
        }
        let frame_step = window_step / spacing;
        let replan_every = replan_every.max(frame_step);
        if !replan_every.is_multiple_of(frame_step) {
            return Err(LearnError::Input(format!("--replan-every {replan_every} should be a multiple of the policy's frame step {frame_step} (its window sees every {frame_step}th frame)")));
        }
        Ok(Cadence { frame_step, replan_every })
    }
}

pub(super) struct Run {
    target: Target,
    /// The run's number among the target's, and the rig's seed.
    run: usize,
    seed: u64,
    rig: SimRig,
    phantom: Arc<Phantom>,
    lp: ControlLoop,
    frame: Frame,
    track: Vec<Vec2>,
    centre_sum: f64,
    handed_back: Option<String>,
    /// The scripted expert in shadow, when the run keeps a trace or is recorded.
    shadow: Option<Expert>,
    keep_trace: bool,
    trace: Vec<TraceRow>,
    /// The relabelled rollout being written (the expert then takes over on a wrong branch).
    recorder: Option<EpisodeRecorder>,
    /// When the expert took over (s).
    taken_over: Option<f64>,
    /// How long after a wrong branch the expert takes over a recorded rollout (s).
    takeover_after_s: f64,
    /// The policy's translation proposals are multiplied by this (`TrialOptions`).
    translation_gain: f64,
    /// The vessels from the entry to the target's.
    way: Vec<usize>,
    wrong_branch: Option<(String, f64)>,
    /// The deepest vessel of the way the tip reached before any wrong branch (its index in `way`).
    deepest_on_way: usize,
    /// The chunk entry that drove each of the policy's ticks.
    entries: Vec<u16>,
}

impl Run {
    fn new(o: &TrialOptions, phantom: &Arc<Phantom>, target: Target, run: usize, seed: u64, clock: Arc<dyn Clock>, rules: PlanRules) -> Result<Run> {
        let rig = SimRig::new(o.sim, phantom.clone(), seed)?;
        let mut lp = ControlLoop::new(LoopConfig { fps: o.sim.fps, ..LoopConfig::default() }, clock);
        let _ = lp.request(Request::PolicyLoaded(true));
        lp.set_plan_rules(rules);
        let shadow = (o.traces || o.relabel.is_some()).then(|| Expert::new(&o.sim, phantom, target, sub_seed(seed, "expert")));
        let way = phantom.path_to(phantom.target(target).vessel);
        let recorder = match &o.relabel {
            Some(rl) => {
                std::fs::create_dir_all(&rl.dir).map_err(|e| LearnError::write(&rl.dir, format!("cannot create the rollouts' folder: {e}")))?;
                // Anatomy N's rollouts carry it in their names, as generated episodes do.
                let id = format!("{}{target}-relabel-s{}-r{run:03}", o.sim.episode_prefix(), o.seed);
                let mut meta = crate::learn::sim_episode_meta(&o.sim, target, id.clone(), seed, ImageFormat::default());
                meta.operator = format!("policy {} (stick: expert, scripted, in shadow)", rl.pilot);
                meta.labels = Labels::Stick;
                Some(EpisodeRecorder::create(&rl.dir.join(format!("{id}.mcap")), meta)?)
            }
            None => None,
        };
        Ok(Run {
            target,
            run,
            seed,
            rig,
            phantom: phantom.clone(),
            lp,
            frame: Frame::default(),
            track: Vec::new(),
            centre_sum: 0.0,
            handed_back: None,
            shadow,
            keep_trace: o.traces,
            trace: Vec::new(),
            recorder,
            taken_over: None,
            takeover_after_s: o.relabel.as_ref().map_or(0.0, |r| r.takeover_after_s),
            translation_gain: o.translation_gain,
            way,
            wrong_branch: None,
            deepest_on_way: 0,
            entries: Vec::new(),
        })
    }
    /// Whether the pilot's proposals are still asked for (not once the expert took over).
    fn pilot_drives(&self) -> bool {
        self.taken_over.is_none()
    }
    /// One loop tick with this proposal; the rig moves by its command.
    fn tick(&mut self, now: Duration, proposal: Option<Proposal>) -> Result<TickState> {
        let before = self.rig.state();
        // The expert looks at the rig as the policy does, before this tick's command.
        let expert = self.shadow.as_mut().map(|sh| sh.act(self.rig.config(), &before));
        let proposal = match (self.taken_over, expert, proposal) {
            // The expert drives: its command for this tick, as a plan of one.
            (Some(_), Some(e), Some(p)) => Some(Proposal::one(e, self.lp.next_index(), p.latency)),
            (None, _, Some(p)) if self.translation_gain != 1.0 => {
                let gain = self.translation_gain;
                Some(p.map(|s| JoystickState { translation: (s.translation as f64 * gain).clamp(-1.0, 1.0) as f32, ..s }))
            }
            (_, _, p) => p,
        };
        let inputs = TickInputs { frame_at: Some(now), telemetry: Some(Telemetry { positions: before.positions, at: now, rig_fault: false, link_lost: false }), proposal, ..Default::default() };
        let was = self.lp.mode();
        let out = self.lp.tick(&inputs);
        if let (Some(p), None) = (out.plan, self.taken_over) {
            self.entries.push(p.entry);
        }
        if let Some(sh) = &mut self.shadow {
            sh.hold(out.command);
        }
        if was == Mode::Autonomous && out.mode != Mode::Autonomous && self.handed_back.is_none() {
            let mut why = self.lp.last_reason().map(|f| format!("{f:?}")).unwrap_or_else(|| "left autonomy".into());
            if inputs.proposal.is_some() {
                // What the policy wanted for this tick, before the gate.
                let s = out.wanted;
                why.push_str(&format!(" after proposing translation {:.3}, rotation {:.3}, knob {:.3}", s.translation, s.rotation, s.knob));
            }
            self.handed_back = Some(why);
        }
        if let (Some(expert), Some(rec)) = (expert, &mut self.recorder) {
            rec.write_frame(&self.frame)?;
            let taken = self.taken_over.is_some();
            rec.write_tick(&TickRecord {
                tick: self.rig.tick_index(),
                time: self.rig.time(),
                joystick: expert,
                commanded: out.command,
                mode: out.mode,
                source: if taken { CommandSource::Expert } else { out.source },
                intervention: taken,
                positions: before.positions,
                plan: out.plan,
            })?;
        }
        if let (Some(expert), true) = (expert, self.keep_trace) {
            let p = before.positions;
            self.trace.push(TraceRow {
                tick: self.rig.tick_index(),
                translation_mm: p.translation_mm,
                rotation_deg: p.rotation_deg,
                knob_deg: p.knob_deg,
                vessel: self.phantom.vessels[before.vessel].name,
                tip: before.tip,
                in_contact: before.in_contact,
                sent: out.command,
                expert,
            });
        }
        self.rig.apply(out.command);
        let s = self.rig.state();
        if let (None, Some(i)) = (&self.wrong_branch, self.way.iter().position(|&v| v == s.vessel)) {
            self.deepest_on_way = self.deepest_on_way.max(i);
        }
        let (now_s, off_way) = (self.rig.tick_index() as f64 / self.rig.config().fps, !self.way.contains(&s.vessel));
        if self.wrong_branch.is_none() && off_way {
            self.wrong_branch = Some((self.phantom.vessels[s.vessel].name.to_string(), now_s));
        }
        // A recorded rollout: the expert takes over once the tip has been off the way long enough.
        if let (true, None, Some((vessel, at))) = (self.recorder.is_some(), self.taken_over, &self.wrong_branch) {
            let after = self.takeover_after_s;
            if now_s >= at + after && off_way {
                self.taken_over = Some(now_s);
                let when = if after > 0.0 { format!("{:.1} s after entering", now_s - at) } else { "on entering".to_string() };
                self.handed_back.get_or_insert_with(|| format!("the scripted expert took over {when} the {vessel} at {at:.1} s"));
            }
        }
        self.track.push(s.tip);
        self.centre_sum += s.centreline_distance_mm;
        Ok(TickState::new(out.command, before.positions))
    }
    fn result(mut self, reached: bool, ticks: u64, steps: &mut [f64], cpu: &mut [f64], plans_per_s: f64) -> Result<RunResult> {
        let t = self.target;
        if let Some(mut rec) = self.recorder.take() {
            let at = self.rig.time();
            let text = if reached { format!("{t} reached") } else { format!("{t} not reached") };
            rec.write_event(&Event::new(at, if reached { EventKind::GoalReached } else { EventKind::Info }, text))?;
            rec.write_event(&Event::new(at, EventKind::Recording, "recording stopped: trial run over".to_string()))?;
            rec.close()?;
        }
        // Reached by the policy only: a run the expert took over is the expert's.
        let reached = reached && self.taken_over.is_none();
        let p50 = median(steps);
        // Real time: the step runs on the policy worker, whose CPU clock this thread cannot read.
        let cpu50 = if cpu.is_empty() { f64::NAN } else { median(cpu) };
        let phantom = &self.phantom;
        let dot = phantom.target(t).point;
        let closest_mm = self.track.iter().map(|p| p.dist(dot)).fold(f64::INFINITY, f64::min);
        let ended_near = self.track.last().and_then(|tip| Target::all().min_by(|a, b| tip.dist(phantom.target(*a).point).total_cmp(&tip.dist(phantom.target(*b).point))));
        Ok(RunResult {
            closest_mm,
            ended_near,
            target: t,
            run: self.run,
            seed: self.seed,
            anatomy: self.rig.config().anatomy,
            reached,
            time_s: ticks as f64 / self.rig.config().fps,
            wall_contacts: self.rig.state().contacts,
            mean_centreline_mm: self.centre_sum / self.track.len().max(1) as f64,
            handed_back: self.handed_back,
            step_ms_p50: p50,
            step_cpu_ms_p50: cpu50,
            plans_per_s,
            mean_plan_entry: self.entries.iter().map(|&e| e as f64).sum::<f64>() / self.entries.len().max(1) as f64,
            plan_entry_p95: crate::stats::percentiles(self.entries.iter().map(|&e| e as f64).collect(), [95.0])[0],
            step_ms_p99: crate::stats::percentiles(steps.to_vec(), [99.0])[0],
            track: self.track,
            trace: self.trace,
            wrong_branch: self.wrong_branch,
            bifurcations: self.way.len().saturating_sub(1),
            // The tip in vessel i of the way has passed the i bifurcations before it.
            bifurcations_right: self.deepest_on_way,
        })
    }
}

impl RunResult {
    /// Bifurcations where the policy chose: those it passed rightly, and
    /// the one where it took the wrong branch.
    pub fn bifurcations_tried(&self) -> usize {
        self.bifurcations_right + usize::from(self.wrong_branch.is_some())
    }
}

pub(super) fn lockstep(model: &Model, o: &TrialOptions, phantom: &Arc<Phantom>, t: Target, (goal, goal_seed): (&Frame, u64), run: usize, seed: u64) -> Result<RunResult> {
    let spacing = lockstep_spacing(model, o)?;
    let core = |policy: &Policy, goal: &Tensor| -> Result<EngineCore> {
        let mut c = EngineCore::new(policy, goal, Some(t), o.device, crate::policy::engine::choose_precision(o.precision, o.device).0)?;
        c.set_spacing(spacing);
        Ok(c)
    };
    let mut pilot: Box<dyn StepPolicy> = match model {
        Model::Dino { policy, .. } if policy.encoder.is_truth() && (o.perception.is_some() || policy.toml.encoder.seen_by().is_some()) => {
            let shape = (policy.encoder.config.tokens(), policy.encoder.config.dim);
            let perception = match (&o.perception, policy.toml.encoder.seen_by()) {
                (Some(p), _) => p.clone(),
                (None, Some(dir)) => std::rc::Rc::new(Perception::load(dir, Device::Cpu)?),
                (None, None) => return Err(LearnError::Input("no perception".into())),
            };
            let goal = seen(goal, o.frames_as_recorded)?.into_owned();
            let tokens = perception.tokens(&goal, &goal, shape.0, shape.1)?;
            let core = core(policy, &as_cached(&tokens, shape))?;
            Box::new(PerceptionStepper { core, shape, perception, goal })
        }
        Model::Dino { .. } | Model::Lstm { .. } if o.perception.is_some() => {
            return Err(LearnError::Input("--perception feeds a head trained on ground-truth tokens (`train --encoder truth`); this checkpoint reads its own encoder's tokens".into()));
        }
        Model::Dino { policy, .. } if policy.encoder.is_truth() => {
            // The goal's truth: the catheter where the scripted expert leaves it, under the goal run's camera.
            let shape = (policy.encoder.config.tokens(), policy.encoder.config.dim);
            let at = crate::sim::goal_state(&o.sim, phantom.clone(), t, goal_seed)?;
            let tokens = TruthView::new(&o.sim, phantom.clone(), goal_seed, t).tokens(&at, shape.0, shape.1).map_err(LearnError::Input)?;
            let core = core(policy, &as_cached(&tokens, shape))?;
            Box::new(TruthStepper { core, shape })
        }
        Model::Dino { policy, .. } => Box::new(DinoStepper(core(policy, &goal_tokens(policy, goal)?)?)),
        Model::Lstm { lstm, toml } => Box::new(LstmStepper { lstm, stats: toml.stats, states: Vec::new() }),
    };
    drive(pilot.as_mut(), o, phantom, t, run, seed, plan_rules(model), cadence(model, o, spacing)?)
}

/// Plans per window frame in lockstep: `[runtime] plan_hz` (or `--plan-hz`), else the window's rate.
pub(super) fn lockstep_spacing(model: &Model, o: &TrialOptions) -> Result<usize> {
    match model {
        Model::Dino { policy, .. } => match policy.toml.runtime.plan_hz {
            Some(hz) => crate::policy::engine::spacing_for(hz, policy.toml.fps, o.sim.fps).map_err(LearnError::Input),
            None => Ok(1),
        },
        Model::Lstm { .. } => Ok(1),
    }
}

/// How often a frame joins the ring and how often the pilot plans, for a
/// pilot planning `spacing` times per window frame.
pub(super) fn cadence(model: &Model, o: &TrialOptions, spacing: usize) -> Result<Cadence> {
    match model {
        Model::Dino { policy, .. } => Cadence::of(policy.toml.fps, o.sim.fps, o.replan_every, spacing),
        Model::Lstm { .. } => Cadence::of(o.sim.fps, o.sim.fps, o.replan_every, 1),
    }
}

/// How the trials' loop uses the policy's chunks: its `[runtime]`, as the console's does.
pub(super) fn plan_rules(model: &Model) -> PlanRules {
    match model {
        Model::Dino { policy, .. } => PlanRules::of(&policy.toml.runtime),
        Model::Lstm { .. } => PlanRules::default(),
    }
}

/// One lockstep run of a pilot to target `t`.
// The run's pilot, target and seeds, and how the loop and the pilot meet.
#[allow(clippy::too_many_arguments)]
pub(super) fn drive(pilot: &mut dyn StepPolicy, o: &TrialOptions, phantom: &Arc<Phantom>, t: Target, run: usize, seed: u64, rules: PlanRules, cadence: Cadence) -> Result<RunResult> {
    let clock = MockClock::new();
    let mut r = Run::new(o, phantom, t, run, seed, Arc::new(clock.clone()), rules)?;
    let dt = Duration::from_secs_f64(1.0 / o.sim.fps);
    let max_ticks = (o.timeout_s * o.sim.fps).ceil() as u64;
    let mut steps = Vec::new();
    let mut cpu = Vec::new();
    // A ceiling pilot reads each frame's truth, taken as it is rendered (before the tick moves the rig).
    let shape = pilot.truth_shape();
    let mut view = shape.map(|_| TruthView::new(&o.sim, phantom.clone(), seed, t));
    let mut truth_now = |r: &Run| -> Result<Option<Tensor>> {
        match (&mut view, shape) {
            (Some(v), Some(sh)) => Ok(Some(as_cached(&v.tokens(&r.rig.state(), sh.0, sh.1).map_err(LearnError::Input)?, sh))),
            _ => Ok(None),
        }
    };
    // Tick 0 in manual mode with a zero stick: the camera is seen, then the operator engages.
    r.rig.render(&mut r.frame);
    let truth = truth_now(&r)?;
    let c0 = r.tick(clock.now(), None)?;
    match &truth {
        Some(tok) => pilot.push_truth(tok, c0)?,
        None => pilot.push(&*seen(&r.frame, o.frames_as_recorded)?, c0)?,
    }
    let mut next = Proposal::new(1, &pilot.plan()?, Duration::ZERO);
    let mut plans = 1u64;
    r.lp.request(Request::EngageAutonomy { goal: t, confirmed: true }).map_err(|e| LearnError::Input(format!("the control loop refused autonomy: {e}")))?;
    let mut reached = r.rig.reached(t);
    let mut k = 1u64;
    while !reached && k < max_ticks && r.lp.mode() == Mode::Autonomous {
        clock.advance(dt);
        r.rig.render(&mut r.frame);
        let truth = truth_now(&r)?;
        // The simulator waited for the policy: its answer is on time.
        let c = r.tick(clock.now(), Some(next))?;
        reached = r.rig.reached(t);
        let at = k;
        k += 1;
        if reached || !r.pilot_drives() {
            continue;
        }
        let (push, replan) = (at.is_multiple_of(cadence.frame_step), at.is_multiple_of(cadence.replan_every));
        if !push && !replan {
            continue;
        }
        let (s, c0) = (Instant::now(), thread_cpu_ms());
        if push {
            match &truth {
                Some(tok) => pilot.push_truth(tok, c)?,
                None => pilot.push(&*seen(&r.frame, o.frames_as_recorded)?, c)?,
            }
        }
        if replan {
            // Planned from tick `at`'s frame: its first command is for the next tick.
            next = Proposal::new(at + 1, &pilot.plan()?, Duration::ZERO);
        }
        steps.push(s.elapsed().as_secs_f64() * 1e3);
        cpu.push(thread_cpu_ms() - c0);
        plans += u64::from(replan);
    }
    let rate = plans as f64 / (k as f64 / o.sim.fps);
    r.result(reached, k, &mut steps, &mut cpu, rate)
}

/// The worker thread's own copy of the trials' policy, as in the console:
/// loaded again from its folder, with the trials' `[runtime]` (`--ensemble`
/// overrides the file's). The loop, not the engine, applies those rules
/// (`plan_rules`); the copy keeps the worker's policy the trials' own.
pub(super) fn worker_policy(policy: &Policy) -> Result<Policy> {
    let dir = policy.dir.clone().ok_or_else(|| LearnError::Input("the policy has no checkpoint folder".into()))?;
    let mut own = Policy::load(&dir, Device::Cpu)?;
    own.toml.runtime = policy.toml.runtime.clone();
    Ok(own)
}

pub(super) fn realtime(model: &Model, o: &TrialOptions, phantom: &Arc<Phantom>, t: Target, goal: &Frame, run: usize, seed: u64) -> Result<RunResult> {
    let Model::Dino { policy, .. } = model else {
        return Err(LearnError::Input("real-time trials run DINO-CVA checkpoints (the LSTM has no worker thread); use --mode lockstep".into()));
    };
    // A head on truth-shaped tokens sees in real time only through the
    // perception it was trained behind (`[encoder] seen_by`).
    if policy.encoder.is_truth() && policy.toml.encoder.seen_by().is_none() {
        return Err(LearnError::Input(crate::policy::encoder::TRUTH_ONLY.into()));
    }
    let seer = Perception::seer_for(policy)?;
    let settings = EngineSettings { device: o.device, precision: o.precision, plan: PlanRate::of(policy.toml.runtime.plan_hz, PlanRate::Budget), loop_fps: o.sim.fps };
    let engine = PolicyEngine::spawn_with(worker_policy(policy)?, seer, goal, Some(t), settings)?;
    let clock = Arc::new(SystemClock::new());
    let mut r = Run::new(o, phantom, t, run, seed, clock.clone(), plan_rules(model))?;
    // Real time: the pilot answers at the rate it reaches; it is fed every
    // frame_step-th frame (its window's, or more often where it plans between them).
    let step = cadence(model, o, engine.spacing)?.frame_step;
    let dt = Duration::from_secs_f64(1.0 / o.sim.fps);
    let max_ticks = (o.timeout_s * o.sim.fps).ceil() as u64;
    let mut steps = Vec::new();
    let mut latest: Option<Proposal> = None;
    r.rig.render(&mut r.frame);
    let c0 = r.tick(clock.now(), None)?;
    engine.submit(1, seen(&r.frame, o.frames_as_recorded)?.into_owned(), c0)?;
    // Wait for the first answer (the window's first frame) before engaging.
    if let Some(p) = engine.recv_timeout(Duration::from_secs(10)) {
        let p = p?;
        latest = Some(Proposal::new(p.tick, &p.plan, p.latency));
    }
    r.lp.request(Request::EngageAutonomy { goal: t, confirmed: true }).map_err(|e| LearnError::Input(format!("the control loop refused autonomy: {e}")))?;
    let mut reached = r.rig.reached(t);
    let mut k = 1u64;
    let start = Instant::now();
    while !reached && k < max_ticks && r.lp.mode() == Mode::Autonomous {
        let due = start + dt * k as u32;
        if let Some(w) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(w);
        }
        if let Some(p) = engine.latest() {
            let p = p?;
            steps.push(p.latency.as_secs_f64() * 1e3);
            // Submitted as tick k for the frame of tick k - 1: its plan starts at tick k.
            latest = Some(Proposal::new(p.tick, &p.plan, p.latency));
        }
        r.rig.render(&mut r.frame);
        let c = r.tick(clock.now(), latest)?;
        reached = r.rig.reached(t);
        k += 1;
        if (k - 1).is_multiple_of(step) {
            engine.submit(k, seen(&r.frame, o.frames_as_recorded)?.into_owned(), c)?;
        }
    }
    let rate = steps.len() as f64 / start.elapsed().as_secs_f64().max(1e-9);
    r.result(reached, k, &mut steps, &mut [], rate)
}
