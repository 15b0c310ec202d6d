//! A run's start (from an --init checkpoint), its resume point and the checkpoint it writes.

use super::*;

/// Loads `init`'s weights and normalisation into the fresh `model` (the
/// same kind, variant and head); returns the state input to train with and
/// the names of the variables new to it (the projections that start at zero).
/// `token_stats`: bring its goal and frame statistics too (not with
/// `--restat`, which keeps those the model was given from the dataset).
pub(super) fn start_from(model: &mut Model, init: &Path, variant: Variant, token_stats: bool) -> Result<(StateInput, Vec<String>)> {
    let from = Model::load(init, Device::Cpu)?;
    let file = init.join(crate::policy::checkpoint::TOML_NAME);
    let from_variant = match &from {
        Model::Dino { variant, .. } => Some(*variant),
        Model::Lstm { .. } => None,
    };
    let want_variant = matches!(model, Model::Dino { .. }).then_some(variant);
    if from.kind() != model.kind() || from_variant != want_variant {
        return Err(LearnError::file(&file, format!("is a {} checkpoint; --init needs one of the model and variant being trained ({})", from.label(), model.label())));
    }
    // The other way round would drop the checkpoint's goal projection
    // unseen (every other change of head shows as a missing or misshapen tensor).
    if let (Model::Dino { policy: f, .. }, Model::Dino { policy: m, .. }) = (&from, &*model) {
        let (f, m) = (&f.head.config, &m.head.config);
        for (had, has, what) in [
            (f.goal_query, m.goal_query, "has its goal in the state queries; add --goal-query"),
            (f.goal_patches, m.goal_patches, "reads the goal image patch by patch; add --goal-patches"),
            (f.goal_target, m.goal_target, "reads its goal's target by name; add --goal-target"),
        ] {
            if had && !has {
                return Err(LearnError::file(&file, format!("{what} to fine-tune it")));
            }
        }
        // A head with depth waves may start from one without them (their
        // projection starts at zero), not from one with another count.
        if f.depth_waves > 0 && f.depth_waves != m.depth_waves {
            return Err(LearnError::file(&file, format!("reads the depth as {} waves; give --depth-waves {} to fine-tune it", f.depth_waves, f.depth_waves)));
        }
    }
    // A goal-query (or goal-patches) head may start from one without it:
    // its projection stays at its zero start, so the fine-tune begins from
    // the same answers.
    let new = crate::learn::model::load_vars_except(model.vs(), &init.join(crate::policy::checkpoint::WEIGHTS_NAME), &crate::policy::head::starts_at_zero)
        .map_err(|e| LearnError::Input(format!("{e} (--init needs a checkpoint of the same preset, encoder and head options)")))?;
    model.toml_mut().stats = from.stats();
    model.toml_mut().position_stats = from.toml().position_stats;
    if let (Model::Dino { policy, .. }, Model::Dino { policy: f, .. }, true) = (&mut *model, &from, token_stats) {
        policy.set_goal_stats(f.toml.goal_stats.clone())?;
        policy.set_frame_stats(f.head.frame_stats().as_ref())?;
    }
    Ok((model.state_input(), new))
}

pub(super) fn write_checkpoint(model: &mut Model, o: &TrainOptions, st: &TrainState, final_: bool) -> Result<()> {
    let t = &mut model.toml_mut().training;
    let mut set = |k: &str, v: toml::Value| {
        t.insert(k.to_string(), v);
    };
    set("split", o.split.name().into());
    set("data", o.data.display().to_string().into());
    set("optimiser", "adam".into());
    set("lr", o.lr.into());
    set("schedule", "cosine annealing per epoch".into());
    set("batch", (o.batch as i64).into());
    set("batching", format!("{:?}", o.batching).to_lowercase().into());
    set("window_stride", (o.stride as i64).into());
    if let Some(f) = o.window_fps {
        set("window_fps", f.into());
    }
    set("preroll", o.preroll.into());
    set("history_noise", o.history_noise.into());
    if o.history_hold > 0 {
        set("history_hold", (o.history_hold as i64).into());
    }
    set("goal_augment", o.goal_augment.into());
    if o.goal_norm == GoalNorm::Pooled {
        set("goal_norm", "pooled".into());
    }
    if o.goal_noise > 0.0 {
        set("goal_noise", o.goal_noise.into());
    }
    if o.first_weight != 1.0 {
        set("first_weight", o.first_weight.into());
    }
    if let Some(init) = &o.init {
        set("init", init.display().to_string().into());
        if o.restat {
            set("restat", true.into());
        }
    }
    if o.takeover_weight != 1.0 {
        set("takeover_weight", o.takeover_weight.into());
        set("takeover_lead_s", o.takeover_lead_s.into());
    }
    if o.bifurcation_weight != 1.0 {
        set("bifurcation_weight", o.bifurcation_weight.into());
    }
    if let Some(v) = o.new_lr {
        set("new_lr", v.into());
    }
    set("epochs_max", (o.epochs as i64).into());
    set("patience", (o.patience as i64).into());
    set("seed", (o.seed as i64).into());
    set("epochs_run", (st.epochs_done as i64).into());
    set("best_epoch", (st.best_epoch as i64).into());
    set("finished", final_.into());
    let m = &mut model.toml_mut().metrics;
    m.insert("val_mse".into(), st.best_val);
    if let Some(l) = st.train_loss.get(st.best_epoch.saturating_sub(1)) {
        m.insert("train_mse".into(), *l);
    }
    m.insert("train_windows_per_s".into(), st.train_windows as f64 / st.train_seconds.max(1e-9));
    model.save(&o.out)
}
