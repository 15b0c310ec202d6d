use super::*;

#[test]
fn demo_policy_is_in_the_repository_small_and_steps() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/demo");
    let size: u64 = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().metadata().unwrap().len()).sum();
    assert!(size <= 30 * 1024 * 1024, "the demo policy is {size} bytes");
    let model = Model::load(&dir, Device::Cpu).unwrap();
    let Model::Dino { policy, .. } = &model else { panic!("the demo is DINO-CVA") };
    let mut f = Frame::new(224, 224);
    f.rgb.iter_mut().enumerate().for_each(|(i, b)| *b = (i % 251) as u8);
    let mut core = EngineCore::new(policy, &goal_tokens(policy, &f).unwrap(), None, Device::Cpu, Precision::F32).unwrap();
    core.push_frames(&[(&f, TickState::new(JoystickState::ZERO, Default::default()))]).unwrap();
    let s = core.predict().unwrap();
    assert!(s.is_finite(), "{s:?}");
}

#[test]
fn the_trials_loop_and_worker_run_the_trials_ensembling_not_only_the_files() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("policies/demo");
    let mut model = Model::load(&dir, Device::Cpu).unwrap();
    let Model::Dino { policy, .. } = &mut model else { panic!("DINO-CVA") };
    assert_eq!(policy.toml.runtime.ensemble, None, "the file sets none");
    policy.toml.runtime.ensemble = Some(0.3); // what `trial --ensemble 0.3` does
    let own = worker_policy(policy).unwrap();
    assert_eq!(own.toml.runtime.ensemble, Some(0.3));
    assert_eq!(own.head.config.horizon, 15);
    // The loop ensembles the chunks (control::plan); it takes the trials' rules.
    assert_eq!(plan_rules(&model), PlanRules { ensemble: Some(0.3), max_age_ms: None });
}

#[test]
fn the_policy_sees_a_frame_as_the_recordings_hold_it() {
    let cfg = SimConfig::default();
    let raw = goal_view(&cfg, Arc::new(Phantom::default()), Target::new(4).unwrap(), 3).unwrap();
    assert!(matches!(seen(&raw, None).unwrap(), std::borrow::Cow::Borrowed(f) if f == &raw));
    let format = ImageFormat::default();
    let shown = seen(&raw, Some(format)).unwrap().into_owned();
    // What the dataset reader decodes from a recording of this frame.
    let mut bytes = Vec::new();
    crate::record::writer::encode_frame(&raw, format, &mut bytes).unwrap();
    let meta = crate::learn::sim_episode_meta(&cfg, Target::new(4).unwrap(), "t".into(), 3, format);
    let recorded = crate::record::reader::EncodedFrame { time: raw.time, format: "jpeg".into(), data: bytes }.decode(Path::new("t.mcap"), &meta).unwrap();
    assert_eq!(shown, recorded);
    let diff: f64 = raw.rgb.iter().zip(&shown.rgb).map(|(a, b)| (*a as f64 - *b as f64).abs()).sum::<f64>() / raw.rgb.len() as f64;
    assert!(diff > 0.0 && diff < 8.0, "JPEG q90 changes the render a little: {diff}");
}

/// A pilot that only advances, the tip straight: it takes whatever branch is straight ahead.
struct Straight;
impl StepPolicy for Straight {
    fn push(&mut self, _: &Frame, _: TickState) -> Result<()> {
        Ok(())
    }
    fn plan(&mut self) -> Result<Vec<JoystickState>> {
        Ok(vec![JoystickState::new(1.0, 0.0, 0.0)])
    }
}

/// Counts what the trial asks of it; plans 15 ticks straight ahead.
#[derive(Default)]
struct Counting {
    pushes: u64,
    plans: u64,
}
impl StepPolicy for Counting {
    fn push(&mut self, _: &Frame, _: TickState) -> Result<()> {
        self.pushes += 1;
        Ok(())
    }
    fn plan(&mut self) -> Result<Vec<JoystickState>> {
        self.plans += 1;
        Ok(vec![JoystickState::new(1.0, 0.0, 0.0); 15])
    }
}

#[test]
fn lockstep_replans_every_r_ticks_and_the_chunk_drives_the_ticks_between() {
    let o = TrialOptions { traces: false, ..one_run(2.0) };
    let ph = Arc::new(Phantom::default());
    let t = Target::new(3).unwrap();
    let mut every = Counting::default();
    let a = drive(&mut every, &o, &ph, t, 0, 1, PlanRules::default(), Cadence::of(30.0, 30.0, 1, 1).unwrap()).unwrap();
    assert_eq!((a.mean_plan_entry, a.plans_per_s.round()), (0.0, 30.0), "every tick its own plan's first command");
    let mut slow = Counting::default();
    let b = drive(&mut slow, &o, &ph, t, 0, 1, PlanRules::default(), Cadence::of(30.0, 30.0, 5, 1).unwrap()).unwrap();
    assert!((b.mean_plan_entry - 2.0).abs() < 0.2, "entries 0..4 of each chunk: {}", b.mean_plan_entry);
    assert_eq!((a.plan_entry_p95, b.plan_entry_p95), (0.0, 4.0), "the oldest entries: the chunk's fifth");
    assert!(plan_line(&[a.clone(), b.clone()]).contains("p95 at most 4"), "{}", plan_line(&[a.clone(), b.clone()]));
    assert!((b.plans_per_s - 6.0).abs() < 0.5, "{}", b.plans_per_s);
    assert_eq!(slow.pushes, every.pushes, "the window still sees every frame");
    assert!(slow.plans * 4 < every.plans, "{} plans against {}", slow.plans, every.plans);
    // A window at 10 fps sees every third frame and plans there.
    let mut third = Counting::default();
    let c = drive(&mut third, &o, &ph, t, 0, 1, PlanRules::default(), Cadence::of(10.0, 30.0, 1, 1).unwrap()).unwrap();
    assert!((c.plans_per_s - 10.0).abs() < 0.6 && third.pushes == third.plans, "{} plans/s, {} pushes, {} plans", c.plans_per_s, third.pushes, third.plans);
    let e = Cadence::of(10.0, 30.0, 4, 1).unwrap_err().to_string();
    assert!(e.contains("multiple of") && e.contains('3'), "{e}");
    assert!(Cadence::of(7.0, 30.0, 1, 1).is_err());
}

/// The ceiling: a head on ground-truth tokens runs in lockstep, fed the
/// truth of each frame; real time (a camera) refuses it by name.
#[test]
fn a_ground_truth_policy_drives_in_lockstep_and_real_time_refuses_it() {
    let tmp = tempfile::tempdir().unwrap();
    let src = crate::policy::encoder::EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config: crate::policy::EncoderConfig::TINY, seen_by: None };
    Policy::new("small", crate::policy::HeadConfig::small(), src, Device::Cpu).unwrap().save(tmp.path()).unwrap();
    let model = Model::load(tmp.path(), Device::Cpu).unwrap();
    let Model::Dino { policy, .. } = &model else { panic!("DINO-CVA") };
    assert!(policy.encoder.is_truth());
    let o = TrialOptions { targets: vec![Target::new(3).unwrap()], traces: false, ..one_run(1.0) };
    let runs = run_trials(&model, &o, |_| {}).unwrap();
    assert_eq!(runs.len(), 1);
    assert!(runs[0].time_s > 0.5, "it drove to the timeout: {:?}", runs[0]);
    let e = run_trials(&model, &TrialOptions { mode: TrialMode::Realtime, ..o.clone() }, |_| {}).unwrap_err().to_string();
    assert!(e.contains("ground truth"), "{e}");
    // A trained perception sees in the truth's place: the same head drives on its tokens of each frame.
    let cfg = crate::learn::perception::PerceptionConfig { size: 32, channels: 4, grid: 4, hidden: 16 };
    let p = std::rc::Rc::new(Perception::new(cfg, Device::Cpu).unwrap());
    let seeing = TrialOptions { perception: Some(p.clone()), ..o.clone() };
    let runs = run_trials(&model, &seeing, |_| {}).unwrap();
    assert!(runs[0].time_s > 0.5, "{:?}", runs[0]);
    // A head trained behind that perception (`[encoder] seen_by`) runs in
    // real time too: the engine sees each camera frame through it.
    let seer_dir = tmp.path().join("seer");
    p.save(&seer_dir).unwrap();
    let behind = tmp.path().join("behind");
    let src = crate::policy::encoder::EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config: crate::policy::EncoderConfig::TINY, seen_by: Some(seer_dir) };
    Policy::new("small", crate::policy::HeadConfig::small(), src, Device::Cpu).unwrap().save(&behind).unwrap();
    let seen_model = Model::load(&behind, Device::Cpu).unwrap();
    let runs = run_trials(&seen_model, &TrialOptions { mode: TrialMode::Realtime, ..o.clone() }, |_| {}).unwrap();
    // (It may hand back on a busy machine, too slow for the tick: that is timing, not seeing.)
    assert!(runs[0].plans_per_s > 0.0 && runs[0].handed_back.as_deref().is_none_or(|h| h.starts_with("PolicyTooSlow") || h.starts_with("StaleProposal")), "{:?}", runs[0]);
    // A head that reads its own encoder's tokens has no use for it: refused by name.
    let frames = tempfile::tempdir().unwrap();
    let src = crate::policy::encoder::EncoderSource::Synthetic { seed: 1, config: crate::policy::EncoderConfig::TINY };
    Policy::new("small", crate::policy::HeadConfig::small(), src, Device::Cpu).unwrap().save(frames.path()).unwrap();
    let e = run_trials(&Model::load(frames.path(), Device::Cpu).unwrap(), &seeing, |_| {}).unwrap_err().to_string();
    assert!(e.contains("--perception") && e.contains("--encoder truth"), "{e}");
}

/// One lockstep run on the default simulator; tests change what they test.
fn one_run(timeout_s: f64) -> TrialOptions {
    TrialOptions {
        targets: vec![],
        runs: 1,
        seed: 1,
        mode: TrialMode::Lockstep,
        sim: SimConfig::default(),
        timeout_s,
        traces: true,
        relabel: None,
        frames_as_recorded: None,
        translation_gain: 1.0,
        replan_every: 1,
        device: Device::Cpu,
        precision: Precision::F32,
        perception: None,
    }
}

#[test]
fn a_trace_rides_the_expert_in_shadow_and_names_a_wrong_branch() {
    let o = one_run(20.0);
    let sim = o.sim;
    let ph = Arc::new(Phantom::default());
    // P3 (right internal iliac) is off to the side of the first bifurcation.
    let t = Target::new(3).unwrap();
    let r = drive(&mut Straight, &o, &ph, t, 0, 1, PlanRules::default(), Cadence { frame_step: 1, replan_every: 1 }).unwrap();
    assert!(!r.reached);
    assert_eq!(r.trace.len() as f64, (r.time_s * sim.fps).round(), "one row a tick");
    let (v, at) = r.wrong_branch.clone().expect("went straight past the turn");
    assert_eq!(v, "right common iliac");
    assert!(at > 1.0 && at < 20.0, "{at}");
    // P3's way has one bifurcation, and the pilot chose wrongly there.
    assert_eq!((r.bifurcations, r.bifurcations_right, r.bifurcations_tried()), (1, 0, 1));
    // The expert in shadow steers the knob toward the side branch while the pilot goes straight.
    let sent: Vec<f32> = r.trace.iter().take(8).map(|row| row.sent.translation).collect();
    assert!(r.trace[0].sent == JoystickState::ZERO && r.trace[4..].iter().all(|row| row.sent.translation > 0.9), "manual at rest on tick 0, then the pilot through the gate's ramp: {sent:?}");
    assert!(r.trace.iter().any(|row| row.expert.knob.abs() > 0.3), "the expert never bent the tip");
    let csv_text = trace_csv(&r.trace);
    assert_eq!(csv_text.lines().count(), r.trace.len() + 1);
    let line = csv(&[r]);
    assert!(line.contains(",\"right common iliac\","), "{line}");
}

#[test]
fn a_relabelled_rollout_records_the_expert_as_label_and_its_takeover() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("rollouts");
    let sim = SimConfig::default();
    let o = TrialOptions { seed: 5, traces: false, relabel: Some(Relabel { dir: dir.clone(), pilot: "straight".into(), takeover_after_s: 0.0 }), ..one_run(60.0) };
    let ph = Arc::new(Phantom::default());
    let t = Target::new(3).unwrap();
    let r = drive(&mut Straight, &o, &ph, t, 0, 1, PlanRules::default(), Cadence { frame_step: 1, replan_every: 1 }).unwrap();
    // The pilot went straight into the right common iliac; the expert took over there and drove to P3.
    let (v, at) = r.wrong_branch.clone().unwrap();
    assert_eq!(v, "right common iliac");
    assert!(!r.reached, "the expert's arrival is not the pilot's");
    assert!(r.handed_back.as_deref().unwrap_or("").contains("took over"), "{:?}", r.handed_back);
    assert!(r.closest_mm <= sim.reach_radius_mm, "the expert did not reach P3 after taking over: {r:?}");
    // One recording, marked as relabelled, its ticks the sent command beside the expert's stick.
    let ds = crate::record::Dataset::open(&dir).unwrap();
    assert_eq!(ds.episodes.len(), 1);
    let e = &ds.episodes[0];
    assert_eq!((e.meta.labels, e.meta.scenario, e.meta.episode_id.as_str()), (Labels::Stick, t, "P3-relabel-s5-r000"));
    let (_, items, _) = crate::record::reader::read_all(&e.path).unwrap();
    let ticks: Vec<TickRecord> = items.iter().filter_map(|i| if let crate::record::Item::Tick(t) = i { Some(*t) } else { None }).collect();
    let frames = items.iter().filter(|i| matches!(i, crate::record::Item::Frame(_))).count();
    assert_eq!((ticks.len(), frames), ((r.time_s * sim.fps).round() as usize, ticks.len()), "a frame and a tick every tick");
    let cut = (at * sim.fps).round() as usize;
    let before = &ticks[5..cut - 1];
    assert!(before.iter().all(|k| k.commanded.translation > 0.9 && !k.intervention && k.source == CommandSource::Policy), "the pilot drove before the wrong branch");
    assert!(before.iter().any(|k| (k.joystick.knob - k.commanded.knob).abs() > 0.3), "the label is the expert's stick, not the command");
    let after = &ticks[cut + 1..];
    assert!(after.iter().all(|k| k.intervention && k.source == CommandSource::Expert), "the expert drove after");
    assert!(after.iter().any(|k| k.commanded.translation < -0.5), "the expert backed out");
    // The cache keeps the labels; a window's target is the label, its state input what was sent.
    let src = crate::policy::encoder::EncoderSource::Synthetic { seed: 1, config: crate::policy::EncoderConfig::TINY };
    let cache = crate::learn::cache::FeatureCache::open_or_build(&ds, &tmp.path().join("cache"), &src, &mut crate::learn::cache::Quiet).unwrap();
    let c = &cache.index.episodes[0];
    let labels = c.labels.as_ref().expect("labels cached");
    assert_eq!(labels.len(), c.states.len());
    assert!((0..c.ticks()).all(|k| labels[k] == ticks[k].joystick.to_array() && c.states[k] == ticks[k].commanded.to_array() && c.target(k) == Some(labels[k])));
    // A relabelled rollout gives no goal image: it may end anywhere.
    assert!(crate::learn::train::goal_frames(&cache).is_empty());
    // The cache keeps where the expert took over: the first intervening tick.
    let first = ticks.iter().position(|k| k.intervention).unwrap();
    assert_eq!(c.takeovers.as_deref(), Some(&[first as u32][..]));
    // --takeover-weight: the windows whose target lies in the lead before it weigh more.
    use crate::learn::train::{BIFURCATION_FROM_MM, BIFURCATION_TO_MM, WindowRef, WindowWeights, bifurcation_spans, covers, takeover_spans};
    let n = 8;
    let ws: Vec<WindowRef> = (0..c.ticks() - n).map(|start| WindowRef::at(0, start, 0)).collect();
    let tw = WindowWeights::new(vec![(4.0, takeover_spans(&cache, &[0], 30).unwrap())], &ws, n);
    for w in &ws {
        let target = w.start + n;
        let want = if target + 30 >= first && target < first { 4.0 } else { 1.0 };
        assert_eq!(tw.of(w), want, "window at {}", w.start);
    }
    assert_eq!(tw.weighted, vec![30.min(first - n)]);
    assert!(tw.mean > 1.0);
    // Demonstrations alone have no takeover to weigh: one clear error.
    let e = takeover_spans(&cache, &[], 30).err().unwrap().to_string();
    assert!(e.contains("--takeover-weight") && e.contains("takeovers"), "{e}");
    // --bifurcation-weight: the ticks where the depth lies 40 to 16 mm
    // before a bifurcation of the target's route in its anatomy,
    // and no others; a window in both sets takes the larger weight.
    let spans = bifurcation_spans(&cache, &[0]).unwrap();
    let junctions: Vec<f64> = crate::sim::Phantom::default().bifurcations_to(c.scenario).iter().map(|b| b.depth_mm).collect();
    let depths = c.positions.as_ref().expect("positions cached");
    let covered = |t: usize| covers(&spans, 0, t);
    let mut inside = 0;
    for (t, at) in depths.iter().enumerate() {
        let near = junctions.iter().any(|&j| (at[0] as f64) > j - BIFURCATION_FROM_MM && (at[0] as f64) < j - BIFURCATION_TO_MM);
        assert_eq!(covered(t), near, "tick {t} at {} mm (bifurcations at {junctions:?})", at[0]);
        inside += usize::from(near);
    }
    assert!(inside > 0, "the run came near a bifurcation");
    let both = WindowWeights::new(vec![(4.0, takeover_spans(&cache, &[0], 30).unwrap()), (2.0, spans.clone())], &ws, n);
    for w in &ws {
        let want = [(tw.of(w) == 4.0, 4.0), (covered(w.start + n), 2.0)].iter().filter(|x| x.0).map(|x| x.1).fold(1.0, f32::max);
        assert_eq!(both.of(w), want, "window at {}", w.start);
    }
}

#[test]
fn a_delayed_takeover_lets_the_pilot_drive_on_labelled_with_the_way_back() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("rollouts");
    let sim = SimConfig::default();
    let after = 1.5;
    let o = TrialOptions { seed: 5, traces: false, relabel: Some(Relabel { dir: dir.clone(), pilot: "straight".into(), takeover_after_s: after }), ..one_run(60.0) };
    let ph = Arc::new(Phantom::default());
    let r = drive(&mut Straight, &o, &ph, Target::new(3).unwrap(), 0, 1, PlanRules::default(), Cadence { frame_step: 1, replan_every: 1 }).unwrap();
    let (v, at) = r.wrong_branch.clone().unwrap();
    assert_eq!(v, "right common iliac");
    assert!(r.handed_back.as_deref().unwrap_or("").contains("took over 1.5 s after entering"), "{:?}", r.handed_back);
    assert!(r.closest_mm <= sim.reach_radius_mm, "the expert did not reach P3 after taking over: {r:?}");
    let ds = crate::record::Dataset::open(&dir).unwrap();
    let (_, items, _) = crate::record::reader::read_all(&ds.episodes[0].path).unwrap();
    let ticks: Vec<TickRecord> = items.iter().filter_map(|i| if let crate::record::Item::Tick(t) = i { Some(*t) } else { None }).collect();
    let entry = (at * sim.fps).round() as usize;
    let first = ticks.iter().position(|k| k.intervention).unwrap();
    assert!(first.abs_diff(((at + after) * sim.fps).round() as usize) <= 1, "took over at tick {first}, entered at {entry}");
    let between = &ticks[entry + 1..first];
    assert!(between.iter().all(|k| !k.intervention && k.source == CommandSource::Policy && k.commanded.translation > 0.9), "the pilot drove on in the wrong branch");
    assert!(between.iter().any(|k| k.joystick.translation < 0.3), "the expert's stick, the label, pulls back meanwhile (from where the pilot's stick is, toward backing out)");
}

#[test]
fn the_translation_gain_scales_the_pilots_proposals() {
    let o = TrialOptions { translation_gain: 0.5, ..one_run(3.0) };
    let r = drive(&mut Straight, &o, &Arc::new(Phantom::default()), Target::new(3).unwrap(), 0, 1, PlanRules::default(), Cadence { frame_step: 1, replan_every: 1 }).unwrap();
    let sent: Vec<f32> = r.trace.iter().map(|row| row.sent.translation).collect();
    assert!(sent[10..].iter().all(|&t| (t - 0.5).abs() < 1e-6), "{sent:?}");
    // Above 1 it is clamped to full stick, as the gate would.
    let o = TrialOptions { translation_gain: 1.5, ..o };
    let r = drive(&mut Straight, &o, &Arc::new(Phantom::default()), Target::new(3).unwrap(), 0, 1, PlanRules::default(), Cadence { frame_step: 1, replan_every: 1 }).unwrap();
    assert!(r.handed_back.is_none() && r.trace[10..].iter().all(|row| row.sent.translation == 1.0));
}

#[test]
fn summary_counts_successes_per_target() {
    let r = |t: u8, reached: bool, time_s: f64| RunResult {
        target: Target::new(t).unwrap(),
        run: 0,
        seed: 0,
        anatomy: 0,
        reached,
        time_s,
        wall_contacts: 2,
        mean_centreline_mm: 1.0,
        closest_mm: 1.0,
        ended_near: None,
        wrong_branch: (!reached).then(|| ("left renal".to_string(), 9.0)),
        bifurcations: 3,
        bifurcations_right: if reached { 3 } else { 1 },
        handed_back: None,
        step_ms_p50: 1.0,
        step_cpu_ms_p50: 1.0,
        plans_per_s: 30.0,
        mean_plan_entry: 0.0,
        plan_entry_p95: 0.0,
        step_ms_p99: 1.0,
        track: vec![],
        trace: vec![],
    };
    let s = summarise(&[r(1, true, 10.0), r(1, false, 30.0), r(1, true, 12.0), r(2, false, 30.0)]);
    assert_eq!(s.len(), 2);
    assert_eq!((s[0].runs, s[0].reached), (3, 2));
    assert!((s[0].success - 2.0 / 3.0).abs() < 1e-12);
    assert_eq!(s[0].mean_time_s, Some(11.0));
    assert_eq!(s[1].mean_time_s, None);
    let md = markdown("t", &s);
    assert!(md.contains("| P1 | 3 | 2 | 67 % | 11.0 |") && md.contains("| all | 4 | 2 | 50.0 % |"), "{md}");
    // Bifurcations: a miss chose rightly at 1 and wrongly at the next.
    assert!(md.contains("| 7 of 8 |") && md.contains("| 1 of 2 |") && md.contains("| 8 of 10 (80 %) |"), "{md}");
}

#[test]
fn a_trials_csv_counts_its_reached_runs_and_names_a_bad_line() {
    let head = csv(&[]);
    assert_eq!(reached_in_csv(&head), Ok((0, 0)));
    let two = format!("{head}P1,0,5,true,3.0,0,1.0,0.5,P1,,,2,2,,5.0,4.0,3\nP2,0,6,false,30.0,1,2.0,9.0,P3,\"left, renal\",4.0,2,1,\"stale, 3 ticks\",5.0,,3\n");
    assert_eq!(reached_in_csv(&two), Ok((1, 2)));
    assert!(reached_in_csv(&format!("{head}P1,0,5\n")).unwrap_err().contains("line 2"));
    assert!(reached_in_csv("a,b\n").is_err());
}
