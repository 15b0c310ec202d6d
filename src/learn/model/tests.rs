use super::*;
use crate::policy::EncoderConfig;

/// A small DINO-CVA model, libtorch seeded with `seed` first, whose
/// variables named by a prefix in `moved` are set to noise * 0.5 +
/// `offset`, so LayerNorm, embeddings and zero-started projections matter.
fn small_dino(seed: i64, config: HeadConfig, moved: &[&str], offset: f64) -> Model {
    tch::manual_seed(seed);
    let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
    let model = Model::new(ModelKind::DinoCva, Variant::Full, "small", config, src, Device::Cpu).unwrap();
    {
        let _g = tch::no_grad_guard();
        for (n, mut v) in model.vs().variables() {
            if moved.iter().any(|m| n.starts_with(m)) {
                v.copy_(&(v.randn_like() * 0.5 + offset));
            }
        }
    }
    model
}

fn zero_grads(vs: &nn::VarStore) {
    for (_, v) in vs.variables() {
        let mut g = v.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
}

/// Every variable's gradient, by name (those that have one).
fn grads(vs: &nn::VarStore) -> BTreeMap<String, Tensor> {
    vs.variables().into_iter().filter(|(_, v)| v.grad().defined()).map(|(n, v)| (n, v.grad().copy())).collect()
}

#[test]
fn a_relative_goal_model_reads_each_windows_newest_frame_as_the_policy_does() {
    let model = small_dino(4, HeadConfig { goal_query: true, goal_relative: true, ..HeadConfig::small() }, &["goal_proj"], 0.0);
    let Model::Dino { policy, .. } = &model else { unreachable!() };
    let c = policy.head.config.clone();
    let frames = Tensor::randn([12, c.tokens, c.dim], (Kind::Float, Device::Cpu));
    let idx: Vec<i64> = [0i64, 3].iter().flat_map(|&s| (0..c.seq_len).map(move |p| s + p)).collect();
    let idx = Tensor::from_slice(&idx).reshape([2, c.seq_len]);
    let b = Batch {
        frames: frames.shallow_clone(),
        idx: idx.shallow_clone(),
        states: Tensor::randn([2, c.seq_len, 3], (Kind::Float, Device::Cpu)),
        goal: Tensor::randn([2, c.dim], (Kind::Float, Device::Cpu)),
        goal_target: Tensor::zeros([2], (Kind::Int64, Device::Cpu)),
        goal_patches: None,
        frame_window: Vec::new(),
        target: Tensor::zeros([2, 3], (Kind::Float, Device::Cpu)),
    };
    let _g = tch::no_grad_guard();
    let y = model.forward(&b, false).unwrap();
    let gathered = frames.index_select(0, &idx.reshape([-1])).reshape([2, c.seq_len, c.tokens, c.dim]);
    let plain = policy.head.forward(&gathered, &b.states, &b.goal, false).unwrap();
    let diff = (&y - &plain).abs().max().double_value(&[]);
    assert!(diff < 1e-4, "training and policy forms differ by {diff}");
}

#[test]
fn a_goal_target_model_reads_each_windows_target_as_the_policy_does_and_learns_its_vector() {
    let model = small_dino(7, HeadConfig { goal_query: true, goal_target: true, ..HeadConfig::small() }, &["goal_proj", "goal_target"], 0.0);
    let Model::Dino { policy, .. } = &model else { unreachable!() };
    let c = policy.head.config.clone();
    let frames = Tensor::randn([12, c.tokens, c.dim], (Kind::Float, Device::Cpu));
    let idx: Vec<i64> = [0i64, 3].iter().flat_map(|&s| (0..c.seq_len).map(move |p| s + p)).collect();
    let idx = Tensor::from_slice(&idx).reshape([2, c.seq_len]);
    let goal = Tensor::randn([2, c.dim], (Kind::Float, Device::Cpu));
    let batch = |targets: &[i64]| Batch {
        frames: frames.shallow_clone(),
        idx: idx.shallow_clone(),
        states: Tensor::randn([2, c.seq_len, 3], (Kind::Float, Device::Cpu)),
        goal: goal.shallow_clone(),
        goal_target: Tensor::from_slice(targets),
        goal_patches: None,
        frame_window: Vec::new(),
        target: Tensor::zeros([2, 3], (Kind::Float, Device::Cpu)),
    };
    let b = batch(&[2, 6]);
    let gathered = frames.index_select(0, &idx.reshape([-1])).reshape([2, c.seq_len, c.tokens, c.dim]);
    {
        let _g = tch::no_grad_guard();
        let y = model.forward(&b, false).unwrap();
        let plain = policy.head.forward_for(&gathered, &b.states, &b.goal, Some(&b.goal_target), false).unwrap();
        let diff = (&y - &plain).abs().max().double_value(&[]);
        assert!(diff < 1e-4, "training and policy forms differ by {diff}");
        // The same images under other names: other answers.
        let other = Batch { states: b.states.shallow_clone(), ..batch(&[0, 6]) };
        let y2 = model.forward(&other, false).unwrap();
        assert!((y.get(0) - y2.get(0)).abs().max().double_value(&[]) > 1e-6 && (y.get(1) - y2.get(1)).abs().max().double_value(&[]) == 0.0);
    }
    // The loss reaches the named targets' vectors only, through the
    // training kernel's deferred backward as through autograd's.
    zero_grads(&policy.head.vs);
    let (y, pass) = model.forward_train(&b).unwrap();
    pass.backward(&y.square().sum(Kind::Float)).unwrap();
    let g = grads(&policy.head.vs).remove("goal_target.weight").expect("a gradient for the target vectors");
    let per_target: Vec<f64> = (0..9).map(|t| g.get(t).abs().sum(Kind::Float).double_value(&[])).collect();
    assert!(per_target[2] > 0.0 && per_target[6] > 0.0, "{per_target:?}");
    assert!(per_target.iter().enumerate().all(|(t, &v)| t == 2 || t == 6 || v == 0.0), "{per_target:?}");
}

#[test]
fn shared_frames_equal_the_plain_form_with_gradients() {
    // With the goal in the queries too, so that term is checked as well.
    let model = small_dino(3, HeadConfig { goal_query: true, ..HeadConfig::small() }, &["ln_f", "pos_", "goal_proj"], 0.5);
    let Model::Dino { policy, .. } = &model else { unreachable!() };
    let c = policy.head.config.clone();
    let frames = Tensor::randn([12, c.tokens, c.dim], (Kind::Float, Device::Cpu)) * 2.0 + 0.3;
    // Three windows: two neighbours and one elsewhere.
    let idx: Vec<i64> = [0i64, 1, 4].iter().flat_map(|&s| (0..c.seq_len).map(move |p| s + p)).collect();
    let idx = Tensor::from_slice(&idx).reshape([3, c.seq_len]);
    let states = Tensor::randn([3, c.seq_len, 3], (Kind::Float, Device::Cpu));
    let goal = Tensor::randn([3, c.dim], (Kind::Float, Device::Cpu));
    let shared = fused_shared(&policy.head.p, &c, &frames, &idx, &states, Some(&goal)).unwrap();
    let gathered = frames.index_select(0, &idx.reshape([-1])).reshape([3, c.seq_len, c.tokens, c.dim]);
    let plain = policy.head.fused(&gathered, &states, Some(&goal), false).unwrap();
    let diff = (&shared - &plain).abs().max().double_value(&[]);
    assert!(diff < 1e-4, "shared vs plain differ by {diff}");
    // Gradients agree too.
    let grad = |y: &Tensor| {
        zero_grads(&policy.head.vs);
        y.sum(Kind::Float).backward();
        policy.head.p.pos_f.grad().copy()
    };
    let g1 = grad(&fused_shared(&policy.head.p, &c, &frames, &idx, &states, Some(&goal)).unwrap());
    let g2 = grad(&policy.head.fused(&gathered, &states, Some(&goal), false).unwrap());
    let gd = (&g1 - &g2).abs().max().double_value(&[]);
    assert!(gd < 1e-3, "gradients differ by {gd}");
}

#[test]
fn the_factored_kernel_equals_the_plain_form_with_every_gradient() {
    let config = HeadConfig { goal_query: true, positions: true, ..HeadConfig::small() };
    let model = small_dino(5, config, &["ln_f", "pos_", "goal_proj", "xattn.in_proj_bias"], 0.5);
    let Model::Dino { policy, .. } = &model else { unreachable!() };
    let c = policy.head.config.clone();
    let frames = Tensor::randn([14, c.tokens, c.dim], (Kind::Float, Device::Cpu)) * 2.0 + 0.3;
    // Four windows: neighbours, one elsewhere, one repeating its first frame (pre-roll).
    let mut idx: Vec<i64> = [0i64, 1, 5].iter().flat_map(|&s| (0..c.seq_len).map(move |p| s + p)).collect();
    idx.extend((0..c.seq_len).map(|p| (p - 3).max(0)));
    let idx = Tensor::from_slice(&idx).reshape([4, c.seq_len]);
    let states = Tensor::randn([4, c.seq_len, 6], (Kind::Float, Device::Cpu));
    let goal = Tensor::randn([4, c.dim], (Kind::Float, Device::Cpu));
    let weights = Tensor::randn([4, c.seq_len, c.dim], (Kind::Float, Device::Cpu));
    zero_grads(&policy.head.vs);
    let reference = fused_shared(&policy.head.p, &c, &frames, &idx, &states, Some(&goal)).unwrap();
    (&reference * &weights).sum(Kind::Float).backward();
    let want = grads(&policy.head.vs);
    zero_grads(&policy.head.vs);
    let (h, deferred) = fused_factored(&policy.head.p, &c, &frames, &idx, &states, Some(&goal), true).unwrap();
    let diff = (&h - &reference).abs().max().double_value(&[]);
    assert!(diff < 1e-4, "outputs differ by {diff}");
    Pass(deferred).backward(&(&h * &weights).sum(Kind::Float)).unwrap();
    let got = grads(&policy.head.vs);
    for name in ["pos_f", "pos_s", "xattn.in_proj_weight", "xattn.in_proj_bias", "xattn.out_proj.weight", "ln_f.weight", "ln_f.bias", "ln_s.weight", "state_proj.weight", "axis_proj.weight", "goal_proj.weight", "ln_x.weight"] {
        let (w, g) = (&want[name], got.get(name).unwrap_or_else(|| panic!("no gradient for {name}")));
        let scale = w.abs().max().double_value(&[]).max(1e-3);
        let d = (w - g).abs().max().double_value(&[]) / scale;
        assert!(d < 1e-3, "{name}: gradients differ by {d} of their largest");
    }
    // Without gradients (validation), no deferred pass, the same values.
    let _g = tch::no_grad_guard();
    let (h2, none) = fused_factored(&policy.head.p, &c, &frames, &idx, &states, Some(&goal), true).unwrap();
    assert!(none.is_none());
    assert!((&h2 - &reference).abs().max().double_value(&[]) < 1e-4);
}

#[test]
fn a_goal_patches_model_equals_the_plain_head_and_its_kernel_gradients_reach_the_goal_projection() {
    let config = HeadConfig { goal_patches: true, positions: true, ..HeadConfig::small() };
    let model = small_dino(6, config, &["ln_f", "pos_", "goal_patch_proj"], 0.0);
    let Model::Dino { policy, .. } = &model else { unreachable!() };
    let c = policy.head.config.clone();
    let (n, opts) = (c.seq_len, (Kind::Float, Device::Cpu));
    // Two episodes: frames 0..9 (two neighbouring windows, goal 0) and 9..17 (goal 1).
    let frames = Tensor::randn([17, c.tokens, c.dim], opts);
    let idx: Vec<i64> = [0i64, 1, 9].iter().flat_map(|&s| (0..n).map(move |p| s + p)).collect();
    let idx = Tensor::from_slice(&idx).reshape([3, n]);
    let goals = Tensor::randn([2, c.tokens, c.dim], opts);
    let window_goal = Tensor::from_slice(&[0i64, 0, 1]);
    let frame_goal: Vec<i64> = (0..17).map(|f| if f < 9 { 0 } else { 1 }).collect();
    let per_window = goals.index_select(0, &window_goal);
    let b = Batch {
        frames: frames.shallow_clone(),
        idx: idx.shallow_clone(),
        states: Tensor::randn([3, n, 6], opts),
        goal: per_window.select(1, 0),
        goal_target: Tensor::zeros([3], (Kind::Int64, Device::Cpu)),
        goal_patches: Some(goals.index_select(0, &Tensor::from_slice(&frame_goal))),
        frame_window: Vec::new(),
        target: Tensor::zeros([3, 3], opts),
    };
    {
        let _g = tch::no_grad_guard();
        let gathered = frames.index_select(0, &idx.reshape([-1])).reshape([3, n, c.tokens, c.dim]);
        let plain = policy.head.forward(&gathered, &b.states, &per_window, false).unwrap();
        let d = (model.forward(&b, false).unwrap() - &plain).abs().max().double_value(&[]);
        assert!(d < 1e-4, "the batch's answers and the plain head's differ by {d}");
        // Without its goal images the batch is refused, not read goal-blind.
        let blind = Batch {
            goal_patches: None,
            frames: b.frames.shallow_clone(),
            idx: b.idx.shallow_clone(),
            states: b.states.shallow_clone(),
            goal: b.goal.shallow_clone(),
            goal_target: b.goal_target.shallow_clone(),
            frame_window: Vec::new(),
            target: b.target.shallow_clone(),
        };
        assert!(model.forward(&blind, false).is_err());
    }
    // The cross-attention's gradients, through the kernel and through
    // autograd, on frames that carry the goal term's graph (the fused
    // states, before the temporal encoder's dropout).
    let weights = Tensor::randn([3, n, c.dim], opts);
    let p = &policy.head.p;
    let grads_through = |kernel: bool| -> BTreeMap<String, Tensor> {
        zero_grads(&policy.head.vs);
        let gp = b.goal_patches.as_ref().unwrap();
        let with_goal = head::frame_tokens(p, &b.frames) + head::goal_patch_term(p, gp).unwrap();
        if kernel {
            let (h, deferred) = fused_factored(p, &c, &with_goal, &b.idx, &b.states, None, true).unwrap();
            Pass(deferred).backward(&(&h * &weights).sum(Kind::Float)).unwrap();
        } else {
            (fused_shared(p, &c, &with_goal, &b.idx, &b.states, None).unwrap() * &weights).sum(Kind::Float).backward();
        }
        grads(&policy.head.vs)
    };
    let (want, got) = (grads_through(false), grads_through(true));
    for name in ["goal_patch_proj.weight", "goal_patch_proj.bias", "xattn.in_proj_weight", "ln_f.weight", "pos_f"] {
        let (w, g) = (&want[name], got.get(name).unwrap_or_else(|| panic!("no gradient for {name}")));
        let scale = w.abs().max().double_value(&[]);
        assert!(scale > 1e-6, "{name}: no gradient through autograd");
        let d = (w - g).abs().max().double_value(&[]) / scale;
        assert!(d < 1e-3, "{name}: the kernel's gradients differ from autograd's by {d} of their largest");
    }
}

#[test]
fn lstm_checkpoint_round_trips_with_pytorch_names() {
    let dir = tempfile::tempdir().unwrap();
    let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
    let m = Model::new(ModelKind::Lstm, Variant::Full, "small", HeadConfig::small(), src, Device::Cpu).unwrap();
    m.save(dir.path()).unwrap();
    let names: Vec<String> = Tensor::read_safetensors(dir.path().join(WEIGHTS_NAME)).unwrap().into_iter().map(|(n, _)| n).collect();
    for n in ["lstm.weight_ih_l0", "lstm.weight_hh_l1", "lstm.bias_ih_l0", "fc.weight", "fc.bias"] {
        assert!(names.iter().any(|x| x == n), "{n} missing from {names:?}");
    }
    let q = Model::load(dir.path(), Device::Cpu).unwrap();
    assert_eq!(q.kind(), ModelKind::Lstm);
    let s = Tensor::randn([2, 8, 3], (Kind::Float, Device::Cpu));
    let b = Batch {
        frames: Tensor::zeros([0], (Kind::Float, Device::Cpu)),
        idx: Tensor::zeros([2, 8], (Kind::Int64, Device::Cpu)),
        states: s,
        goal: Tensor::zeros([2, 1], (Kind::Float, Device::Cpu)),
        goal_target: Tensor::zeros([2], (Kind::Int64, Device::Cpu)),
        goal_patches: None,
        frame_window: Vec::new(),
        target: Tensor::zeros([2, 3], (Kind::Float, Device::Cpu)),
    };
    let _g = tch::no_grad_guard();
    let d = (m.forward(&b, false).unwrap() - q.forward(&b, false).unwrap()).abs().max().double_value(&[]);
    assert_eq!(d, 0.0);
}
