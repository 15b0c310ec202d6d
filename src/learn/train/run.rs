//! The training loop: the run's checks, its windows, the model and its
//! statistics, the optimiser, the resume point and the epochs.

use super::*;

/// Trains a model on an opened cache; writes the best checkpoint to `o.out`.
pub fn train(o: &TrainOptions, ds: &Dataset, cache: &FeatureCache) -> Result<TrainReport> {
    let head = head_of(o, cache)?;
    check_options(o, cache, &head)?;
    let n = head.seq_len as usize;
    let sets = Sets::of(o, ds, cache, n)?;
    let goals = goal_frames(cache);
    tch::manual_seed(o.seed as i64);
    let mut model = Model::new(o.model, o.variant, &o.preset, head.clone(), o.encoder.clone(), Device::Cpu)?;
    model.toml_mut().stats = state_stats(cache, &sets.train_eps);
    model.toml_mut().position_stats = match o.positions {
        false => None,
        true => Some(position_stats(cache, &sets.train_eps).ok_or_else(|| LearnError::file(&cache.dir, "keeps no axis positions (it is older than them); delete it to rebuild"))?),
    };
    model.toml_mut().fps = sets.window.fps;
    set_statistics(o, cache, &sets.train_eps, &goals, &mut model)?;
    let mut input = model.state_input();
    let mut new_vars = Vec::new();
    if let Some(init) = &o.init {
        (input, new_vars) = start_from(&mut model, init, o.variant, !o.restat)?;
    }
    let vars: BTreeMap<String, Tensor> = model.vs().variables().into_iter().collect();
    let mut adam = optimiser(o, &vars, &new_vars)?;
    let weights = LossWeights::of(o, cache, &sets, n, &head)?;
    let resume = o.out.join(RESUME_DIR);
    let mut st = resume_point(o, &resume, fingerprint(o, cache, sets.window.step), &vars, &mut adam)?;
    let resumed_from = st.epochs_done;
    let bar = progress_bar(o, &sets.train_ws, st.epochs_done);
    let augment = o.goal_augment && model.uses_frames();
    let patches = model.frame_input() == FrameInput::WithGoalPatches;
    let epochs = Epochs {
        o,
        cache,
        n,
        horizon: head.horizon as usize,
        input: &input,
        goals: &goals,
        pool: goal_pool(cache, &sets.train_eps),
        augment,
        patches,
        // Augmented goals are drawn per batch, and their images gathered then, once.
        inputs: if augment && patches { FrameInput::Frames } else { model.frame_input() },
        // --goal-noise: the spreads the goal is z-scored with.
        goal_std: match (&model, o.goal_noise > 0.0) {
            (Model::Dino { policy, .. }, true) => policy.toml.goal_stats.as_ref().map(|g| Tensor::from_slice(&g.std)),
            _ => None,
        },
        weights: &weights,
    };
    let mut stopped_early = false;
    while st.epochs_done < o.epochs {
        let epoch = st.epochs_done;
        if o.stop_after.is_some_and(|k| epoch - resumed_from >= k) {
            break;
        }
        if st.since_best >= o.patience && epoch > 0 {
            stopped_early = true;
            break;
        }
        adam.lr = cosine_lr(o.lr, epoch, o.epochs);
        let started = Instant::now();
        let (sum, count) = epochs.run(&model, &sets.train_ws, &vars, &mut adam, epoch, bar.as_ref())?;
        st.train_seconds += started.elapsed().as_secs_f64();
        st.train_windows += count as u64;
        let train_loss = sum / count.max(1) as f64;
        let val = loss_over(&model, cache, &sets.val_ws, &input, &goals);
        end_epoch(o, &mut model, &mut st, &adam, train_loss, val, bar.as_ref())?;
        save_resume_point(&resume, &vars, &adam, &st)?;
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    // The checkpoint on disk holds the best epoch's weights; complete its record.
    let mut best = Model::load(&o.out, Device::Cpu)?;
    write_checkpoint(&mut best, o, &st, true)?;
    Ok(TrainReport {
        epochs_run: st.epochs_done,
        best_epoch: st.best_epoch,
        best_val: st.best_val,
        train_loss: st.train_loss.clone(),
        val_loss: st.val_loss.clone(),
        windows_per_s: st.train_windows as f64 / st.train_seconds.max(1e-9),
        stopped_early,
        resumed_from,
        takeover_windows: weights.weighted(weights.takeover_set),
        bifurcation_windows: weights.weighted(weights.bifurcation_set),
        trial_labels: trial_labels(cache, &[sets.train_eps.as_slice(), sets.val_eps.as_slice()].concat()),
    })
}

/// The head the run trains: the preset's, with the run's options and the cache's token shape.
fn head_of(o: &TrainOptions, cache: &FeatureCache) -> Result<HeadConfig> {
    let head = HeadConfig::preset(&o.preset)?;
    let mlp = o.mlp.clone().unwrap_or_else(|| head.mlp.clone());
    Ok(HeadConfig {
        tokens: cache.index.tokens,
        dim: cache.index.dim,
        positions: o.positions,
        horizon: o.horizon.max(1) as i64,
        mlp,
        goal_skip: o.goal_skip,
        goal_query: o.goal_query,
        goal_relative: o.goal_relative,
        goal_patches: o.goal_patches,
        goal_target: o.goal_target,
        depth_waves: o.depth_waves,
        ..head
    })
}

/// What no flag's parser can check alone: options that need each other, or exclude each other.
fn check_options(o: &TrainOptions, cache: &FeatureCache, head: &HeadConfig) -> Result<()> {
    if o.depth_waves > 0 && !o.positions {
        return Err(LearnError::Input(format!("--depth-waves {} gives the head the depth it reads as waves; add --positions", o.depth_waves)));
    }
    head.check().map_err(|e| LearnError::Input(format!("--mlp or --depth-waves: {e}")))?;
    if !(o.first_weight.is_finite() && o.first_weight > 0.0) {
        return Err(LearnError::Input(format!("--first-weight {} should be a number above 0", o.first_weight)));
    }
    if o.first_weight != 1.0 && o.horizon < 2 {
        return Err(LearnError::Input("--first-weight weighs the first of a horizon's commands; give --horizon 2 or more".into()));
    }
    if o.goal_skip && (o.model == crate::learn::model::ModelKind::Lstm || o.variant == Variant::NoGoal) {
        return Err(LearnError::Input("--goal-skip feeds the goal to a DINO-CVA head's MLP; the LSTM and the no-goal variant read no goal".into()));
    }
    for (flag, w) in [("--bifurcation-weight", o.bifurcation_weight), ("--takeover-weight", o.takeover_weight)] {
        if !(w.is_finite() && w > 0.0) {
            return Err(LearnError::Input(format!("{flag} {w} should be a number above 0 (1: every window alike)")));
        }
    }
    if !(o.goal_noise.is_finite() && o.goal_noise >= 0.0) {
        return Err(LearnError::Input(format!("--goal-noise {} should be 0 or more (z-units of the goal)", o.goal_noise)));
    }
    if o.goal_patches && (o.model == crate::learn::model::ModelKind::Lstm || o.variant == Variant::NoGoal) {
        return Err(LearnError::Input("--goal-patches feeds the goal image to a DINO-CVA head's frame tokens; the LSTM and the no-goal variant read no goal".into()));
    }
    if o.goal_target && (o.model == crate::learn::model::ModelKind::Lstm || o.variant == Variant::NoGoal) {
        return Err(LearnError::Input("--goal-target names the goal's target to a DINO-CVA head's goal embedding; the LSTM and the no-goal variant read no goal".into()));
    }
    if o.goal_relative && o.init.is_some() && !o.restat {
        return Err(LearnError::Input("--goal-relative z-scores the goal less the newest frame, but --init keeps the init checkpoint's statistics of the goal alone: add --restat".into()));
    }
    // --init keeps the init checkpoint's goal statistics (`start_from`), so
    // a pooled spread would be recorded but never used.
    if o.goal_norm == GoalNorm::Pooled && o.init.is_some() {
        return Err(LearnError::Input("--goal-norm pooled sets how a new head z-scores the goal, but --init keeps the init checkpoint's goal statistics: drop one of the two".into()));
    }
    if !(o.takeover_lead_s.is_finite() && o.takeover_lead_s > 0.0) {
        return Err(LearnError::Input(format!("--takeover-lead {} should be a positive number of seconds", o.takeover_lead_s)));
    }
    if o.goal_query && (o.model == crate::learn::model::ModelKind::Lstm || o.variant == Variant::NoGoal) {
        return Err(LearnError::Input("--goal-query feeds the goal to a DINO-CVA head's state queries; the LSTM and the no-goal variant read no goal".into()));
    }
    if o.mlp.is_some() && o.model == crate::learn::model::ModelKind::Lstm {
        return Err(LearnError::Input("--mlp sets a DINO-CVA head's widths; the LSTM baseline has none".into()));
    }
    if o.positions && o.model == crate::learn::model::ModelKind::Lstm {
        return Err(LearnError::Input("--positions is a DINO-CVA input; the LSTM baseline reads the commands alone, as the paper's".into()));
    }
    if o.horizon > 1 && o.model == crate::learn::model::ModelKind::Lstm {
        return Err(LearnError::Input("--horizon is a DINO-CVA head's; the LSTM baseline predicts the next command alone, as the paper's".into()));
    }
    if cache.index.encoder != o.encoder {
        return Err(LearnError::Input("the feature cache was built with another encoder than the run asks for".into()));
    }
    Ok(())
}

/// The run's episodes and windows, training and validation, at its window's rate.
struct Sets {
    train_eps: Vec<usize>,
    val_eps: Vec<usize>,
    train_ws: Vec<WindowRef>,
    val_ws: Vec<WindowRef>,
    window: Window,
}

impl Sets {
    fn of(o: &TrainOptions, ds: &Dataset, cache: &FeatureCache, n: usize) -> Result<Sets> {
        let train_eps = split_episodes(ds, cache, o.split, SplitName::Train)?;
        let val_eps = split_episodes(ds, cache, o.split, SplitName::Val)?;
        // The window's own rate: frames `step` ticks apart in the recordings.
        let window = window_of(ds, o.window_fps, o.init.as_deref(), o.model)?;
        let step = window.step;
        cache.check_step(step, &format!("a window at {} fps", window.fps))?;
        let mut train_ws = windows(cache, &train_eps, n, o.stride, step);
        if o.preroll {
            train_ws.extend(preroll_windows(cache, &train_eps, n, o.stride, step));
        }
        let mut val_ws = held_out_windows(cache, &val_eps, n, o.val_stride, step, o.preroll);
        // A policy's own commands are no one's labels (a console trial's ticks
        // before a takeover): their windows are left out of both sets.
        let k = o.horizon.max(1);
        train_ws.retain(|w| cache.index.episodes[w.episode].labelled(w.next(n), k));
        val_ws.retain(|w| cache.index.episodes[w.episode].labelled(w.next(n), k));
        if train_ws.is_empty() || val_ws.is_empty() {
            return Err(LearnError::file(&o.data, format!("gives {} training and {} validation windows of {n} ticks; record longer or more episodes", train_ws.len(), val_ws.len())));
        }
        Ok(Sets { train_eps, val_eps, train_ws, val_ws, window })
    }
}

/// The goal's and the frame tokens' statistics from the training episodes
/// (unless --init brings its checkpoint's and --restat is not given).
fn set_statistics(o: &TrainOptions, cache: &FeatureCache, train_eps: &[usize], goals: &BTreeMap<GoalKey, i64>, model: &mut Model) -> Result<()> {
    // The goal embedding is z-scored with the training targets' goals: the
    // CLS tokens of two goal images differ by a few hundredths per feature
    // (the phantom dominates them), too little for the gate to learn from.
    // --init brings its checkpoint's goal and frame statistics instead
    // (`start_from`), so they are not computed for it, unless --restat.
    if let (Model::Dino { policy, .. }, true) = (model, o.init.is_none() || o.restat) {
        if o.goal_relative {
            // What the head reads: each goal less the frames of its episodes
            // (every 16th), the spread a goal has along the way to it.
            let (mut g, mut f) = (Vec::new(), Vec::new());
            for &e in train_eps {
                let ep = &cache.index.episodes[e];
                let goal = goal_for(goals, goal_key(ep), &Goals::True);
                for k in (0..ep.frames).step_by(16) {
                    g.push(goal);
                    f.push((ep.first_frame + k) as i64);
                }
            }
            if !g.is_empty() {
                let diff = crate::policy::head::relative_goal(&cache.gather(&g).select(1, 0), &cache.gather(&f).select(1, 0));
                policy.set_goal_stats(Some(o.goal_norm.stats(&diff)))?;
            }
        } else {
            let seen: std::collections::BTreeSet<GoalKey> = train_eps.iter().map(|&e| goal_key(&cache.index.episodes[e])).collect();
            let list: Vec<i64> = goals.iter().filter(|(k, _)| seen.contains(k)).map(|(_, &f)| f).collect();
            if !list.is_empty() {
                let tokens = cache.gather(&list).select(1, 0);
                policy.set_goal_stats(Some(o.goal_norm.stats(&tokens)))?;
            }
        }
        // The frame tokens are normalised per position and feature with the
        // training frames' statistics (every 4th frame): with the camera
        // fixed, the catheter is a small change on a token the phantom fills.
        let frames: Vec<i64> = train_eps
            .iter()
            .flat_map(|&e| {
                let ep = &cache.index.episodes[e];
                (0..ep.frames).step_by(4).map(move |f| (ep.first_frame + f) as i64)
            })
            .collect();
        let stats = FrameStats::of(frames.chunks(256).map(|c| cache.gather(c)));
        policy.set_frame_stats(stats.as_ref())?;
    }
    Ok(())
}

/// Adam over every variable; with --new-lr, what the fine-tune adds at its own rate.
fn optimiser(o: &TrainOptions, vars: &BTreeMap<String, Tensor>, new_vars: &[String]) -> Result<Adam> {
    let mut adam = Adam::new(o.lr, vars);
    // --new-lr: what the fine-tune adds (at zero) learns at its own rate,
    // cosine-annealed as the rest (a ratio to --lr).
    if let Some(new_lr) = o.new_lr {
        if !(new_lr.is_finite() && new_lr > 0.0) {
            return Err(LearnError::Input(format!("--new-lr {new_lr} should be a learning rate above 0")));
        }
        if new_vars.is_empty() {
            return Err(LearnError::Input(format!("--new-lr {new_lr} is the learning rate of what the fine-tune adds to its --init, and it adds nothing; drop --new-lr or add a head option (e.g. --depth-waves)")));
        }
        for name in new_vars {
            adam.scale.insert(name.clone(), new_lr / o.lr);
        }
    }
    Ok(adam)
}

/// What the run is: a resume must be the same run.
fn fingerprint(o: &TrainOptions, cache: &FeatureCache, step: usize) -> String {
    format!(
        "goal-norm|frame-norm|{:?}|{}|{:?}|{:?}|{}|{}|{}|{:?}|{}|{}|{}|{}|{}{}{}{}{}{}",
        o.split,
        o.preset,
        o.model,
        o.variant,
        o.seed,
        cache.index.key,
        o.epochs,
        o.batching,
        o.stride,
        o.batch,
        o.lr,
        o.preroll,
        o.history_noise,
        if o.goal_augment { "|goal-augment" } else { "" },
        o.init.as_ref().map(|p| format!("|init {}{}", p.display(), if o.restat { "|restat" } else { "" })).unwrap_or_default(),
        if o.positions { "|positions" } else { "" },
        if o.goal_norm == GoalNorm::Pooled { "|goal-pooled" } else { "" },
        if o.goal_noise > 0.0 { format!("|goal-noise {}", o.goal_noise) } else { String::new() }
    ) + &if o.horizon > 1 { format!("|horizon {}", o.horizon) } else { String::new() }
        + &if o.history_hold > 0 { format!("|history-hold {}", o.history_hold) } else { String::new() }
        + &if o.first_weight != 1.0 { format!("|first-weight {}", o.first_weight) } else { String::new() }
        + &o.mlp.as_ref().map(|m| format!("|mlp {m:?}")).unwrap_or_default()
        + if o.goal_skip { "|goal-skip" } else { "" }
        + if o.goal_query { "|goal-query" } else { "" }
        + if o.goal_relative { "|goal-relative" } else { "" }
        + if o.goal_patches { "|goal-patches" } else { "" }
        + if o.goal_target { "|goal-target" } else { "" }
        + &if o.depth_waves > 0 { format!("|depth-waves {}", o.depth_waves) } else { String::new() }
        + &o.new_lr.map(|v| format!("|new-lr {v}")).unwrap_or_default()
        + &if step > 1 { format!("|window-step {step}") } else { String::new() }
        + &if o.takeover_weight != 1.0 { format!("|takeover {} {}", o.takeover_weight, o.takeover_lead_s) } else { String::new() }
        + &if o.bifurcation_weight != 1.0 { format!("|bifurcation {}", o.bifurcation_weight) } else { String::new() }
}

/// The windows that weigh more in the loss, and a horizon's per-command weights.
struct LossWeights {
    windows: Option<WindowWeights>,
    /// Each set's place in `windows.weighted`.
    takeover_set: Option<usize>,
    bifurcation_set: Option<usize>,
    ahead: Option<Tensor>,
}

impl LossWeights {
    fn of(o: &TrainOptions, cache: &FeatureCache, sets: &Sets, n: usize, head: &HeadConfig) -> Result<LossWeights> {
        let (mut list, mut takeover_set, mut bifurcation_set) = (Vec::new(), None, None);
        if o.takeover_weight != 1.0 {
            let lead = (o.takeover_lead_s * sets.window.rec_fps).round().max(1.0) as usize;
            takeover_set = Some(list.len());
            list.push((o.takeover_weight, takeover_spans(cache, &sets.train_eps, lead)?));
        }
        if o.bifurcation_weight != 1.0 {
            bifurcation_set = Some(list.len());
            list.push((o.bifurcation_weight, bifurcation_spans(cache, &sets.train_eps)?));
        }
        let windows = (!list.is_empty()).then(|| WindowWeights::new(list, &sets.train_ws, n));
        let ahead = (head.horizon > 1).then(|| horizon_weights(head.horizon as usize, o.first_weight));
        Ok(LossWeights { windows, takeover_set, bifurcation_set, ahead })
    }

    /// The training windows a set weighs more.
    fn weighted(&self, set: Option<usize>) -> Option<usize> {
        self.windows.as_ref().zip(set).map(|(w, i)| w.weighted[i])
    }
}

/// The run's state: a fresh one, or the resume point in `resume` (the same run's).
fn resume_point(o: &TrainOptions, resume: &Path, fingerprint: String, vars: &BTreeMap<String, Tensor>, adam: &mut Adam) -> Result<TrainState> {
    let fresh = TrainState { fingerprint: fingerprint.clone(), best_val: f64::INFINITY, ..Default::default() };
    if o.restart || !resume.join("state.json").is_file() {
        return Ok(fresh);
    }
    let text = crate::files::read_to_string(&resume.join("state.json")).map_err(|e| LearnError::file(resume.join("state.json"), e.to_string()))?;
    let saved: TrainState = serde_json::from_str(&text).map_err(|e| LearnError::file(resume.join("state.json"), format!("unreadable ({e}); start over with --restart")))?;
    if saved.fingerprint != fingerprint {
        return Err(LearnError::file(&o.out, "holds a run with other settings or data; choose another --out or start over with --restart"));
    }
    let t: BTreeMap<String, Tensor> = Tensor::read_safetensors(resume.join("state.safetensors"))
        .map_err(|e| LearnError::file(resume.join("state.safetensors"), format!("is not a whole resume point ({e}); --restart trains afresh (cathnav writes it whole since release 16: this one is from an older build or another program)")))?
        .into_iter()
        .collect();
    let _g = tch::no_grad_guard();
    for (k, v) in vars {
        if let Some(s) = t.get(&format!("p.{k}")) {
            let mut v = v.shallow_clone();
            v.copy_(s);
        }
    }
    adam.load_state(&t, saved.adam_step);
    Ok(saved)
}

/// The resume point: weights, moments and the state, after every epoch.
fn save_resume_point(resume: &Path, vars: &BTreeMap<String, Tensor>, adam: &Adam, st: &TrainState) -> Result<()> {
    let mut named: Vec<(String, Tensor)> = vars.iter().map(|(k, v)| (format!("p.{k}"), v.detach())).collect();
    named.extend(adam.state());
    std::fs::create_dir_all(resume).map_err(|e| LearnError::write(resume, e.to_string()))?;
    // Whole or not at all: a crash here leaves the last epoch's resume point.
    let state = resume.join("state.safetensors");
    crate::atomic::write_with(&state, |tmp| Tensor::write_safetensors(&named, tmp)).map_err(|e| LearnError::write(&state, e.to_string()))?;
    crate::learn::write_file(&resume.join("state.json"), serde_json::to_string_pretty(st).unwrap_or_default())
}

fn progress_bar(o: &TrainOptions, train_ws: &[WindowRef], done: usize) -> Option<indicatif::ProgressBar> {
    if !o.progress {
        return None;
    }
    let per_epoch = batches(train_ws, o.batch, o.batching, 0).len() as u64;
    let b = indicatif::ProgressBar::new(per_epoch * o.epochs as u64);
    b.set_style(indicatif::ProgressStyle::with_template("{msg} {bar:24} {pos}/{len} batches {per_sec} ETA {eta}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    b.set_position(per_epoch * done as u64);
    Some(b)
}

/// An epoch's losses recorded; the checkpoint written where validation is at its best; the line printed.
fn end_epoch(o: &TrainOptions, model: &mut Model, st: &mut TrainState, adam: &Adam, train_loss: f64, val: f64, bar: Option<&indicatif::ProgressBar>) -> Result<()> {
    st.train_loss.push(train_loss);
    st.val_loss.push(val);
    st.epochs_done += 1;
    st.adam_step = adam.step;
    let better = val < st.best_val;
    if better {
        st.best_val = val;
        st.best_epoch = st.epochs_done;
        st.since_best = 0;
        write_checkpoint(model, o, st, false)?;
    } else {
        st.since_best += 1;
    }
    let line = format!("epoch {}/{}  train {:.5}  val {:.5}{}  lr {:.2e}  {:.1} windows/s", st.epochs_done, o.epochs, train_loss, val, if better { " (best)" } else { "" }, adam.lr, st.train_windows as f64 / st.train_seconds.max(1e-9));
    match bar {
        Some(b) if !b.is_hidden() => b.println(&line),
        _ => eprintln!("{line}"),
    }
    Ok(())
}

/// What every epoch's batches share.
struct Epochs<'a> {
    o: &'a TrainOptions,
    cache: &'a FeatureCache,
    n: usize,
    horizon: usize,
    input: &'a StateInput,
    goals: &'a BTreeMap<GoalKey, i64>,
    pool: BTreeMap<GoalKey, Vec<i64>>,
    augment: bool,
    patches: bool,
    inputs: FrameInput,
    goal_std: Option<Tensor>,
    weights: &'a LossWeights,
}

impl Epochs<'_> {
    /// One epoch of training steps; the loss summed over its windows, and their count.
    fn run(&self, model: &Model, train_ws: &[WindowRef], vars: &BTreeMap<String, Tensor>, adam: &mut Adam, epoch: usize, bar: Option<&indicatif::ProgressBar>) -> Result<(f64, usize)> {
        let o = self.o;
        // Dropout and batch order depend only on the seed and the epoch, so a resumed run is the same run.
        tch::manual_seed((o.seed as i64).wrapping_mul(1000).wrapping_add(epoch as i64));
        let bs = batches(train_ws, o.batch, o.batching, o.seed.wrapping_mul(7919).wrapping_add(epoch as u64));
        let mut goal_rng = rand_chacha::ChaCha8Rng::seed_from_u64(o.seed.wrapping_mul(104_729).wrapping_add(epoch as u64));
        let (mut sum, mut count) = (0.0, 0usize);
        for (bi, bw) in bs.iter().enumerate() {
            let l = self.step(model, bw, vars, adam, epoch, &mut goal_rng)?;
            sum += l * bw.len() as f64;
            count += bw.len();
            if let Some(bar) = bar {
                bar.inc(1);
                if bi % 10 == 0 {
                    bar.set_message(format!("epoch {}/{} train {:.5}", epoch + 1, o.epochs, sum / count.max(1) as f64));
                }
            }
        }
        Ok((sum, count))
    }

    /// The batch of `bw` as training sees it (augmented as the options say).
    fn batch(&self, bw: &[WindowRef], goal_rng: &mut rand_chacha::ChaCha8Rng) -> Batch {
        let (o, cache) = (self.o, self.cache);
        let mut b = make_batch(cache, bw, self.n, self.input, self.goals, &Goals::True, self.inputs, None);
        if o.history_noise > 0.0 {
            b.states = perturb_history(&b.states, o.history_noise);
        }
        if o.history_hold > 0 {
            b.states = hold_history(&b.states, o.history_hold);
        }
        if self.augment {
            let (goal, drawn) = augmented_goals(cache, bw, &self.pool, self.goals, self.patches, goal_rng);
            b.goal = goal;
            if self.patches {
                b.goal_patches = Some(goal_patches_of(cache, &b.frame_window, &drawn));
            }
        }
        if let Some(std) = &self.goal_std {
            b.goal = noisy_goals(&b.goal, std, o.goal_noise);
        }
        b
    }

    /// One training step on the batch of `bw`: its loss.
    fn step(&self, model: &Model, bw: &[WindowRef], vars: &BTreeMap<String, Tensor>, adam: &mut Adam, epoch: usize, goal_rng: &mut rand_chacha::ChaCha8Rng) -> Result<f64> {
        let b = self.batch(bw, goal_rng);
        let (y, pass) = model.forward_train(&b)?;
        let targets = match &self.weights.ahead {
            Some(_) => ahead_targets(self.cache, bw, self.n, self.horizon),
            None => b.target.shallow_clone(),
        };
        let per_output = match &self.weights.ahead {
            Some(w) => w.shallow_clone(),
            None => Tensor::ones([y.size()[1]], (Kind::Float, Device::Cpu)),
        };
        let loss = match &self.weights.windows {
            Some(ww) => {
                // Each window at its weight, over the mean weight of all
                // training windows (so the loss keeps an MSE's scale).
                let wv: Vec<f32> = bw.iter().map(|w| ww.of(w)).collect();
                let wv = Tensor::from_slice(&wv).reshape([-1, 1]) * (1.0 / ww.mean);
                weighted_mse(&y, &targets, &(wv * per_output.reshape([1, -1])))
            }
            None => weighted_mse(&y, &targets, &per_output),
        };
        // Adam::step zeroed the last batch's gradients.
        pass.backward(&loss)?;
        adam.step(vars);
        let l = loss.double_value(&[]);
        if !l.is_finite() {
            return Err(self.not_finite(&b, l, epoch));
        }
        Ok(l)
    }

    /// Why the loss stopped being a number: damaged inputs, or a step too large.
    fn not_finite(&self, b: &Batch, l: f64, epoch: usize) -> LearnError {
        let finite = |t: &Tensor| t.numel() == 0 || t.isfinite().all().int64_value(&[]) == 1;
        if let Some((_, what)) = [(&b.frames, "frame tokens"), (&b.goal, "goal tokens")].into_iter().find(|(t, _)| !finite(t)) {
            return LearnError::Input(format!(
                "the training loss became {l} in epoch {}: the batch's {what} hold NaN or infinite values; the feature cache {} is damaged: delete it and run again (it is rebuilt from the recordings)",
                epoch + 1,
                self.cache.dir.display()
            ));
        }
        if !finite(&b.states) || !finite(&b.target) {
            return LearnError::Input(format!("the training loss became {l} in epoch {}: the batch's states or targets hold NaN or infinite values; a recording is damaged (check them with `cathnav inspect FILE`)", epoch + 1));
        }
        LearnError::Input(format!("the training loss became {l} in epoch {}; lower --lr", epoch + 1))
    }
}
