use super::*;
use crate::policy::EncoderConfig;
use crate::record::dataset::Normalizer;

#[test]
fn a_goal_is_its_targets_in_its_own_anatomy() {
    let t = |n| Target::new(n).unwrap();
    // Anatomy 3 has P1 and P2, anatomy 7 P1 only, the real rig (None) P2.
    let goals: BTreeMap<GoalKey, i64> = [((Some(3), t(1)), 10), ((Some(3), t(2)), 11), ((Some(7), t(1)), 20), ((None, t(2)), 30)].into_iter().collect();
    assert_eq!(goal_for(&goals, (Some(7), t(1)), &Goals::True), 20, "anatomy 7's P1, not anatomy 3's");
    assert_eq!(goal_for(&goals, (Some(3), t(1)), &Goals::True), 10);
    assert_eq!(goal_for(&goals, (None, t(2)), &Goals::True), 30);
    // No demonstration of P1 in anatomy 9: another anatomy's P1 stands in.
    assert_eq!(goal_for(&goals, (Some(9), t(1)), &Goals::True), 10);
    // The false goal stays in the anatomy: P1 of anatomy 3 is shown its P2.
    assert_eq!(goal_for(&goals, (Some(3), t(1)), &Goals::False), 11);
    assert_eq!(goal_for(&goals, (Some(3), t(2)), &Goals::False), 10);
    // And it is named as the target it shows (what a goal-target head reads).
    assert_eq!(goal_choice(&goals, (Some(3), t(1)), &Goals::False), (11, t(2)));
    assert_eq!(goal_choice(&goals, (Some(9), t(1)), &Goals::True), (10, t(1)));
}

#[test]
fn horizon_weights_put_the_first_command_at_its_weight_and_keep_the_mean() {
    let w: Vec<f32> = Vec::try_from(horizon_weights(4, 3.0)).unwrap();
    assert_eq!(w.len(), 12);
    assert!((w.iter().sum::<f32>() / 12.0 - 1.0).abs() < 1e-6);
    assert!((w[0] / w[3] - 3.0).abs() < 1e-6 && w[0] == w[2] && w[3] == w[11]);
    let plain: Vec<f32> = Vec::try_from(horizon_weights(4, 1.0)).unwrap();
    assert!(plain.iter().all(|&v| (v - 1.0).abs() < 1e-6));
}

#[test]
fn goal_noise_is_its_size_in_z_units_in_every_feature() {
    tch::manual_seed(2);
    let goal = Tensor::ones([4000, 2], (Kind::Float, Device::Cpu));
    let std = Tensor::from_slice(&[0.01f32, 2.0]);
    assert_eq!(noisy_goals(&goal, &std, 0.0), goal, "no noise: the goals as they are");
    let z = (noisy_goals(&goal, &std, 0.5) - &goal) / &std;
    let (m, s) = (z.mean_dim(0, false, Kind::Float), z.std_dim(0, false, false));
    for f in 0..2 {
        assert!(m.double_value(&[f]).abs() < 0.05 && (s.double_value(&[f]) - 0.5).abs() < 0.05, "feature {f}: mean {m}, std {s}");
    }
}

#[test]
fn history_noise_shifts_half_the_windows_by_one_offset_each() {
    tch::manual_seed(3);
    let clean = Tensor::zeros([400, 50, 3], (Kind::Float, Device::Cpu));
    let noisy = perturb_history(&clean, 0.5);
    let d = &noisy - &clean;
    // Per window: untouched, or shifted by an offset that dominates the per-tick noise.
    let mean = d.mean_dim(1, false, Kind::Float); // [400, 3]
    let spread = d.std_dim(1, false, false); // [400, 3]
    let moved: Vec<f32> = Vec::try_from(d.abs().amax(&[1i64, 2][..], false)).unwrap();
    let shifted = moved.iter().filter(|m| **m > 0.0).count();
    assert!((140..260).contains(&shifted), "{shifted} of 400 windows shifted");
    let offset_std = mean.square().sum(Kind::Float).double_value(&[]) / (shifted as f64 * 3.0);
    assert!((offset_std.sqrt() - 0.5).abs() < 0.06, "offset std {}", offset_std.sqrt());
    let tick_std = spread.square().sum(Kind::Float).double_value(&[]) / (shifted as f64 * 3.0);
    assert!((tick_std.sqrt() - 0.05).abs() < 0.01, "per-tick std {}", tick_std.sqrt());
    assert_eq!(perturb_history(&clean, 0.0).abs().sum(Kind::Float).double_value(&[]), 0.0);
    // With axis positions: the commands shifted, the positions as recorded.
    let six = Tensor::ones([400, 50, 6], (Kind::Float, Device::Cpu));
    let d = perturb_history(&six, 0.5) - &six;
    assert!(d.narrow(2, 0, 3).abs().max().double_value(&[]) > 0.1);
    assert_eq!(d.narrow(2, 3, 3).abs().max().double_value(&[]), 0.0);
}

#[test]
fn history_hold_freezes_the_newest_states_of_about_half_the_windows() {
    tch::manual_seed(5);
    // Window b, position t, feature f holds 1000 b + 10 t + f: every value tells where it came from.
    let (b, n, f) = (200i64, 50i64, 6i64);
    let states = (Tensor::arange(b, (Kind::Float, Device::Cpu)).view([b, 1, 1]) * 1000.0 + Tensor::arange(n, (Kind::Float, Device::Cpu)).view([1, n, 1]) * 10.0 + Tensor::arange(f, (Kind::Float, Device::Cpu)).view([1, 1, f])).contiguous();
    let held = hold_history(&states, 2);
    let changed: Vec<bool> = (0..b).map(|i| held.get(i).not_equal_tensor(&states.get(i)).any().int64_value(&[]) == 1).collect();
    let count = changed.iter().filter(|c| **c).count();
    assert!((70..130).contains(&count), "{count} of {b} windows held");
    for (i, &c) in changed.iter().enumerate() {
        let (h, s) = (held.get(i as i64), states.get(i as i64));
        // Positions 0..47 always as they were; 48 and 49 hold position 47's values when held.
        assert!(h.narrow(0, 0, n - 2).equal(&s.narrow(0, 0, n - 2)));
        let newest = h.narrow(0, n - 2, 2);
        let want = if c { s.narrow(0, n - 3, 1).expand([2, f], false) } else { s.narrow(0, n - 2, 2) };
        assert!(newest.equal(&want), "window {i}");
    }
    assert!(hold_history(&states, 0).equal(&states));
    // More than the window holds: all but its first position.
    let all = hold_history(&states, 99);
    assert_eq!(all.size(), states.size());
}

/// True in a process of this test alone (then run the test's body);
/// otherwise runs the test binary again for this test alone, checks that
/// it passed, and gives false. Dropout draws from libtorch's one global
/// generator, so a test that other tests run beside (the harness's
/// threads) draws other numbers, and two trainings of one seed differ.
fn in_a_process_alone(test: &str) -> bool {
    if std::env::var_os("CATHNAV_TEST_ALONE").is_some() {
        return true;
    }
    let exe = std::env::current_exe().expect("the test binary's path");
    let out = std::process::Command::new(exe).args([test, "--exact", "--test-threads=1"]).env("CATHNAV_TEST_ALONE", "1").output().expect("the test binary runs again");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && stdout.contains("1 passed"), "{test} alone:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    false
}

/// The small preset's options for a test run of `epochs` into `out`.
fn small_options(data: &Path, cache_root: &Path, src: &EncoderSource, out: &Path, epochs: usize) -> TrainOptions {
    TrainOptions {
        data: data.to_path_buf(),
        cache_root: cache_root.to_path_buf(),
        split: SplitKind::Episode,
        preset: "small".into(),
        model: ModelKind::DinoCva,
        variant: Variant::Full,
        encoder: src.clone(),
        out: out.to_path_buf(),
        epochs,
        batch: 16,
        lr: 1e-3,
        patience: 10,
        seed: 4,
        batching: Batching::Neighbours,
        stride: 8,
        val_stride: 8,
        restart: false,
        progress: false,
        stop_after: None,
        preroll: true,
        history_noise: 0.0,
        history_hold: 0,
        goal_augment: false,
        goal_norm: GoalNorm::Feature,
        goal_noise: 0.0,
        init: None,
        restat: false,
        goal_relative: false,
        goal_patches: false,
        goal_target: false,
        depth_waves: 0,
        new_lr: None,
        positions: false,
        horizon: 1,
        window_fps: None,
        first_weight: 1.0,
        mlp: None,
        goal_skip: false,
        goal_query: false,
        takeover_weight: 1.0,
        bifurcation_weight: 1.0,
        takeover_lead_s: 2.0,
    }
}

/// Issue 42 item 4: an episode a policy drove until the operator took
/// over (a console trial's) trains on the operator's ticks only: the
/// policy's own commands are no labels, no window's target is one, and
/// `--takeover-weight` weighs the operator's correction after the takeover.
#[test]
fn a_console_trial_episode_trains_on_the_operators_ticks_only() {
    use crate::record::reader::{EpisodeReader, Item};
    use crate::rig::{CommandSource, Mode};
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let ds = crate::learn::test_dataset(&data, 1, "P1");
    let file = ds.episodes[0].path.clone();
    let copy = tmp.path().join("policy-then-operator.mcap");
    let mut r = EpisodeReader::open(&file).unwrap();
    let mut rec = crate::record::EpisodeRecorder::create(&copy, r.meta().clone()).unwrap();
    let mut i = 0u64;
    let mut half = None;
    while let Some(item) = r.next_item() {
        match item.unwrap() {
            Item::Frame(f) => rec.writer().write_encoded(f.time, &f.format, &f.data).unwrap(),
            Item::Tick(mut t) => {
                let h = 60;
                (t.mode, t.source, t.intervention) = if i < h { (Mode::Autonomous, CommandSource::Policy, false) } else { (Mode::Manual, CommandSource::Operator, i == h) };
                if i == h {
                    half = Some(i as usize);
                }
                rec.write_tick(&t).unwrap();
                i += 1;
            }
            Item::Event(e) => rec.write_event(&e).unwrap(),
        }
    }
    rec.close().unwrap();
    std::fs::rename(&copy, &file).unwrap();
    let ds = crate::record::dataset::Dataset::open(&data).unwrap();
    let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
    let cache = FeatureCache::open_or_build(&ds, &tmp.path().join("cache"), &src, &mut crate::learn::cache::Quiet).unwrap();
    let ep = &cache.index.episodes[0];
    let h = half.unwrap();
    // The ticks the policy drove, and the still ones the expert ended on (the operator has stopped: no correction).
    let spans = ep.policy_ticks.clone().unwrap();
    assert_eq!(spans[0], (0, h as u32), "the ticks the policy drove");
    assert!(spans[1..].iter().all(|&(a, b)| a as usize > h && b as usize == ep.ticks() && (a as usize..b as usize).all(|t| ep.states[t] == [0.0; 3])), "{spans:?}");
    let (labels, none) = ep.label_ticks().unwrap();
    assert_eq!(labels + none, ep.ticks());
    assert_eq!(trial_labels(&cache, &[0]), Some(TrialLabels { episodes: 1, labels, no_labels: none }));
    assert!(!ep.labelled(h - 1, 1) && ep.labelled(h, 1) && ep.rollout(), "the policy's tick has no label, the operator's has");
    let mut ws = windows(&cache, &[0], 8, 1, 1);
    let before = ws.len();
    ws.retain(|w| ep.labelled(w.next(8), 3));
    assert!(ws.len() < before && !ws.is_empty(), "{} of {before} windows kept", ws.len());
    assert!(ws.iter().all(|w| w.next(8) >= h), "no window's target is a policy tick");
    let spans = takeover_spans(&cache, &[0], 10).unwrap();
    assert_eq!(spans[&0], vec![(h, h + 10)], "the operator's correction after the takeover is weighed");
}

/// A feature cache whose tokens are NaN (a damaged disk) is named as
/// damaged; it used to be blamed on the learning rate.
#[test]
fn a_damaged_feature_cache_is_named_not_blamed_on_the_learning_rate() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = crate::learn::test_dataset(&tmp.path().join("data"), 3, "P1");
    let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
    let root = tmp.path().join("cache");
    let cache = FeatureCache::open_or_build(&ds, &root, &src, &mut crate::learn::cache::Quiet).unwrap();
    let tokens = cache.dir.join(crate::learn::cache::TOKENS_NAME);
    let n = std::fs::metadata(&tokens).unwrap().len() as usize;
    drop(cache);
    std::fs::write(&tokens, vec![0xffu8; n]).unwrap(); // f16 0xffff is NaN
    let cache = FeatureCache::open_or_build(&ds, &root, &src, &mut crate::learn::cache::Quiet).unwrap();
    let o = small_options(&ds.root, &root, &src, &tmp.path().join("out"), 1);
    let e = train(&o, &ds, &cache).map(|_| ()).expect_err("training on NaN tokens fails").to_string();
    assert!(e.contains("feature cache") && e.contains("damaged") && !e.contains("lower --lr"), "{e}");
}

#[test]
fn splits_stats_windows_and_resume() {
    // Two trainings of one seed must match to the bit.
    if !in_a_process_alone("learn::train::tests::splits_stats_windows_and_resume") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let ds = crate::learn::test_dataset(&tmp.path().join("data"), 3, "P1,P2");
    let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
    let cache = FeatureCache::open_or_build(&ds, &tmp.path().join("cache"), &src, &mut crate::learn::cache::Quiet).unwrap();
    // Episode split: of three episodes per target, the first trains, the next validates, the last tests.
    let tr = split_episodes(&ds, &cache, SplitKind::Episode, SplitName::Train).unwrap();
    let va = split_episodes(&ds, &cache, SplitKind::Episode, SplitName::Val).unwrap();
    let te = split_episodes(&ds, &cache, SplitKind::Episode, SplitName::Test).unwrap();
    assert_eq!((tr.len(), va.len(), te.len()), (2, 2, 2));
    assert!(tr.iter().all(|e| !va.contains(e) && !te.contains(e)));
    // Statistics from the training split only, as the dataset's Normalizer.
    let s = state_stats(&cache, &tr);
    let nz = Normalizer::from_training(&ds, SplitKind::Episode).unwrap();
    for a in 0..3 {
        assert!((s.mean[a] - nz.mean[a]).abs() < 1e-4 && (s.std[a] - nz.std[a]).abs() < 1e-4, "axis {a}: {s:?} vs {nz:?}");
    }
    // The scenario split of P1, P2 has no validation target: a clear error.
    let e = split_episodes(&ds, &cache, SplitKind::Scenario, SplitName::Val).err().unwrap().to_string();
    assert!(e.contains("P5"), "{e}");
    // Windows: T - N per episode, the target the next tick's state.
    let ws = windows(&cache, &tr[..1], 8, 1, 1);
    assert_eq!(ws.len(), cache.index.episodes[tr[0]].ticks() - 8);
    let goals = goal_frames(&cache);
    // Goal augmentation: each window one of its target's demonstrations' last frames, not always the first's.
    let all: Vec<usize> = (0..cache.index.episodes.len()).collect();
    let pool = goal_pool(&cache, &all);
    let p1 = goal_key(&cache.index.episodes[tr[0]]);
    assert_eq!(pool[&p1].len(), 3);
    assert_eq!(pool[&p1][0], goals[&p1], "the fixed goal is the pool's first");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (g, drawn) = augmented_goals(&cache, &ws[..40], &pool, &goals, false, &mut rng);
    let picked: std::collections::BTreeSet<i64> = (0..40).map(|i| *pool[&p1].iter().find(|&&f| g.get(i).equal(&cache.cls(f))).expect("a goal from the pool")).collect();
    assert!(picked.len() >= 2, "one goal for every window: {picked:?}");
    assert_eq!(drawn.iter().copied().collect::<std::collections::BTreeSet<i64>>(), picked, "the frames drawn are the goals given");
    // Per episode (a goal-patches head's): one draw for all of an episode's windows.
    let (_, drawn) = augmented_goals(&cache, &ws[..40], &pool, &goals, true, &mut rng);
    assert!(drawn.iter().all(|&f| f == drawn[0]) && pool[&p1].contains(&drawn[0]), "{drawn:?}");
    // Such a batch carries each distinct frame's goal image whole.
    let b = make_batch(&cache, &ws[..4], 8, &StateInput { stats: s, positions: None, zero: false }, &goals, &Goals::True, FrameInput::WithGoalPatches, None);
    let gp = b.goal_patches.as_ref().expect("goal patches");
    assert_eq!(gp.size(), b.frames.size());
    assert!(gp.get(3).equal(&cache.gather(&[goals[&p1]]).get(0)), "each frame's goal is its window's");
    let plain = StateInput { stats: s, positions: None, zero: false };
    let b = make_batch(&cache, &ws[..4], 8, &plain, &goals, &Goals::True, FrameInput::Frames, None);
    assert_eq!(b.frames.size()[0], 11, "four neighbouring windows of 8 share frames: 11 distinct");
    let want = cache.index.episodes[tr[0]].states[8];
    let got: Vec<f32> = Vec::try_from(b.target.get(0)).unwrap();
    assert_eq!(got, want.to_vec());
    // A pre-roll window: the rig at rest on the first frame, then the episode's first ticks.
    let pre = preroll_windows(&cache, &tr[..1], 8, 1, 1);
    assert_eq!(pre.len(), 8);
    // The window seen when autonomy is engaged at rest: all positions at rest, target the first command.
    let b = make_batch(&cache, &[pre[0]], 8, &plain, &goals, &Goals::True, FrameInput::Frames, None);
    assert_eq!(pre[0].pre, 8);
    assert_eq!(b.frames.size()[0], 1, "only the first frame");
    let st: Vec<f32> = Vec::try_from(b.states.reshape([-1])).unwrap();
    let zero = s.normalise(crate::rig::JoystickState::ZERO);
    assert!(st.chunks(3).all(|c| c == &zero[..]));
    let got: Vec<f32> = Vec::try_from(b.target.get(0)).unwrap();
    assert_eq!(got, cache.index.episodes[tr[0]].states[0].to_vec());
    let w = WindowRef::at(tr[0], 0, 3);
    let b = make_batch(&cache, &[w], 8, &plain, &goals, &Goals::True, FrameInput::Frames, None);
    let st: Vec<f32> = Vec::try_from(b.states.reshape([-1])).unwrap();
    let zero = s.normalise(crate::rig::JoystickState::ZERO);
    assert_eq!(&st[..3], &zero[..]);
    assert_eq!(&st[6..9], &zero[..]);
    assert_eq!(&st[9..12], &s.normalise(crate::rig::JoystickState::new(cache.index.episodes[tr[0]].states[0][0], cache.index.episodes[tr[0]].states[0][1], cache.index.episodes[tr[0]].states[0][2]))[..]);
    assert_eq!(b.frames.size()[0], 5, "frame 0 (pre-roll and tick 0) and ticks 1..4");
    let got: Vec<f32> = Vec::try_from(b.target.get(0)).unwrap();
    assert_eq!(got, cache.index.episodes[tr[0]].states[5].to_vec());
    // A longer horizon: the next command first, then those after it; the last held at the end.
    let ep0 = &cache.index.episodes[tr[0]];
    let ahead: Vec<f32> = Vec::try_from(ahead_targets(&cache, &[w], 8, 3).reshape([-1])).unwrap();
    assert_eq!(ahead, [ep0.states[5], ep0.states[6], ep0.states[7]].concat());
    let end = WindowRef::at(tr[0], ep0.ticks() - 9, 0);
    let ahead: Vec<f32> = Vec::try_from(ahead_targets(&cache, &[end], 8, 3).reshape([-1])).unwrap();
    let last = ep0.states[ep0.ticks() - 1];
    assert_eq!(ahead, [last, last, last].concat());
    // A window at a third of the recordings' rate: frames three ticks
    // apart, its targets still every tick after its newest frame.
    let slow = windows(&cache, &tr[..1], 8, 1, 3);
    assert_eq!(slow.len(), ep0.ticks() - (7 * 3 + 1), "each window's newest frame has a tick after it");
    let w3 = slow[2];
    assert_eq!((0..8).map(|p| w3.tick(p).unwrap()).collect::<Vec<_>>(), vec![2, 5, 8, 11, 14, 17, 20, 23]);
    let b = make_batch(&cache, &[w3], 8, &plain, &goals, &Goals::True, FrameInput::Frames, None);
    assert_eq!(b.frames.size()[0], 8, "eight frames, none shared");
    assert!(b.frames.get(1).equal(&cache.gather(&[ep0.frame(5)]).get(0)), "position 1 is tick 5's frame");
    let st: Vec<f32> = Vec::try_from(b.states.reshape([-1])).unwrap();
    assert_eq!(&st[3..6], &s.normalise(crate::rig::JoystickState::from_array(ep0.states[5]))[..]);
    let ahead: Vec<f32> = Vec::try_from(ahead_targets(&cache, &[w3], 8, 3).reshape([-1])).unwrap();
    assert_eq!(ahead, [ep0.states[24], ep0.states[25], ep0.states[26]].concat());
    // Its pre-roll: at rest before the episode, three ticks a frame.
    // The cache holds every frame, so the newest frame falls at every tick,
    // between the window's frames too (as an engine planning at each sees it).
    let pre3 = preroll_windows(&cache, &tr[..1], 8, 1, 3);
    assert_eq!(pre3.iter().take(5).map(|w| w.next(8)).collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
    assert_eq!((pre3[4].tick(5), pre3[4].tick(6), pre3[4].tick(7)), (None, Some(0), Some(3)));
    assert_eq!((pre3[2].tick(6), pre3[2].tick(7)), (None, Some(1)), "between the window's frames: tick 1 newest, at rest before it");
    assert_eq!(pre3.len(), 1 + 7 * 3, "one a tick until the oldest position is recorded");
    // A window longer than its episode (8 frames a quarter of it apart)
    // has no recorded window: its ticks are all pre-roll, one window per
    // frame step up to the last frame with a tick after it.
    let q = ep0.ticks() / 4;
    assert!(windows(&cache, &tr[..1], 8, q, q).is_empty());
    let all_pre = preroll_windows(&cache, &tr[..1], 8, q, q);
    let next: Vec<usize> = all_pre.iter().map(|w| w.next(8)).collect();
    assert_eq!(&next[..3], &[0, 1, q + 1]);
    assert!(next.windows(2).skip(1).all(|p| p[1] == p[0] + q), "{next:?}");
    assert!(next.last().is_some_and(|&t| t < ep0.ticks() && t + q >= ep0.ticks()), "{next:?} of {}", ep0.ticks());
    // Every other one at a stride of two frame steps.
    assert_eq!(preroll_windows(&cache, &tr[..1], 8, 2 * q, q).len(), 1 + (all_pre.len() - 1).div_ceil(2));
    // With the axis positions: six numbers a tick, the last three the
    // recorded positions z-scored (the pre-roll at the first tick's).
    let ep = &cache.index.episodes[tr[0]];
    let recorded = ep.positions.as_ref().expect("the cache keeps positions");
    assert_eq!(recorded.len(), ep.ticks());
    assert!(recorded.iter().any(|p| p[0] > recorded[0][0] + 1.0), "the catheter advanced");
    let ps = position_stats(&cache, &tr).unwrap();
    assert!(ps.std[0] > 1.0, "{ps:?}");
    let with = StateInput { stats: s, positions: Some(ps), zero: false };
    let b = make_batch(&cache, &[w], 8, &with, &goals, &Goals::True, FrameInput::Frames, None);
    assert_eq!(b.states.size(), vec![1, 8, 6]);
    let st: Vec<f32> = Vec::try_from(b.states.reshape([-1])).unwrap();
    let z = |p: [f32; 3]| ps.z(p);
    assert_eq!(&st[..3], &zero[..]);
    assert_eq!(&st[3..6], &z(recorded[0])[..], "pre-roll: where the first tick began");
    assert_eq!(&st[6 * 7 + 3..6 * 8], &z(recorded[4])[..], "the window's last position is tick 4");
    // Neighbour batches stay within an episode; random ones cover every window once.
    let all = windows(&cache, &tr, 8, 1, 1);
    for bt in batches(&all, 16, Batching::Neighbours, 1) {
        assert!(bt.iter().all(|w| w.episode == bt[0].episode));
    }
    assert_eq!(batches(&all, 16, Batching::Random, 1).iter().map(|b| b.len()).sum::<usize>(), all.len());

    // Two epochs in one go equal one epoch, then a resumed second one.
    let opts = |out: &Path, epochs: usize| small_options(&ds.root, &tmp.path().join("cache"), &src, out, epochs);
    let a = tmp.path().join("a");
    let ra = train(&opts(&a, 2), &ds, &cache).unwrap();
    let b = tmp.path().join("b");
    let mut cut = opts(&b, 2);
    cut.stop_after = Some(1);
    let r1 = train(&cut, &ds, &cache).unwrap();
    assert_eq!(r1.epochs_run, 1);
    let r2 = train(&opts(&b, 2), &ds, &cache).unwrap();
    assert_eq!(r2.resumed_from, 1);
    assert_eq!(r2.val_loss, ra.val_loss, "resumed after epoch 1 = the uninterrupted run");
    assert!(ra.val_loss.iter().all(|v| v.is_finite()));
    // A resume with other settings is refused.
    let mut other = opts(&b, 3);
    other.seed = 5;
    assert!(train(&other, &ds, &cache).err().unwrap().to_string().contains("--restart"));
    // --init: a run that starts from `a` with a learning rate too small to
    // move it validates as `a`'s best epoch did, and keeps `a`'s normalisation.
    let c = tmp.path().join("c");
    let mut from_a = opts(&c, 1);
    from_a.init = Some(a.clone());
    from_a.lr = 1e-12;
    from_a.history_noise = 0.3;
    let mut pooled = from_a.clone();
    pooled.goal_norm = GoalNorm::Pooled;
    let e = train(&pooled, &ds, &cache).err().unwrap().to_string();
    assert!(e.contains("--goal-norm pooled") && e.contains("--init"), "{e}");
    let rc = train(&from_a, &ds, &cache).unwrap();
    let last_a = ra.val_loss.iter().copied().fold(f64::INFINITY, f64::min);
    assert!((rc.val_loss[0] - last_a).abs() < 1e-6 * last_a.max(1e-6), "{} vs {last_a}", rc.val_loss[0]);
    let (ma, mc) = (Model::load(&a, Device::Cpu).unwrap(), Model::load(&c, Device::Cpu).unwrap());
    assert_eq!(ma.stats(), mc.stats());
    assert_eq!(ma.toml().goal_stats, mc.toml().goal_stats);
    // --goal-query from `a` (which has no goal projection): it starts at
    // zero, so the run starts from `a`'s answers, and it is saved.
    let gq = tmp.path().join("gq");
    let mut from_a_gq = from_a.clone();
    from_a_gq.out = gq.clone();
    from_a_gq.goal_query = true;
    let rq = train(&from_a_gq, &ds, &cache).unwrap();
    assert!((rq.val_loss[0] - last_a).abs() < 1e-6 * last_a.max(1e-6), "goal query from a: {} vs {last_a}", rq.val_loss[0]);
    let mq = Model::load(&gq, Device::Cpu).unwrap();
    assert!(mq.vs().variables().contains_key("goal_proj.weight"), "the goal projection is saved");
    // And a goal-query checkpoint without --goal-query is refused, not cut down.
    let mut from_gq = opts(&tmp.path().join("f"), 1);
    from_gq.init = Some(gq.clone());
    let e = train(&from_gq, &ds, &cache).err().unwrap().to_string();
    assert!(e.contains("--goal-query") && e.contains("policy.toml"), "{e}");
    let mut no_goal_gq = opts(&tmp.path().join("e"), 1);
    no_goal_gq.goal_query = true;
    no_goal_gq.variant = Variant::NoGoal;
    assert!(train(&no_goal_gq, &ds, &cache).err().unwrap().to_string().contains("--goal-query"));
    // A checkpoint of another variant is refused, naming it.
    let mut wrong = opts(&tmp.path().join("d"), 1);
    wrong.variant = Variant::NoGoal;
    wrong.init = Some(a.clone());
    let e = train(&wrong, &ds, &cache).err().unwrap().to_string();
    assert!(e.contains("policy.toml") && e.contains("--init"), "{e}");
}
