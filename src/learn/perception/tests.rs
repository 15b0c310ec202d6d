use super::*;

/// cathnav's perception is PyTorch's (`scripts/reference/perception_reference.py`):
/// the same weight names, the raw features and patch channels, and the
/// tokens a head reads (the ranges and snaps of `tokens_of`) to 1e-4.
#[test]
fn matches_the_pytorch_reference() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let mut p = Perception::new(PerceptionConfig { size: 32, channels: 4, grid: 4, hidden: 16 }, Device::Cpu).unwrap();
    p.vs.load(fixtures.join("perception_small.safetensors")).unwrap();
    let io: std::collections::BTreeMap<String, Tensor> = Tensor::read_safetensors(fixtures.join("perception_io.safetensors")).unwrap().into_iter().collect();
    let diff = |a: &Tensor, b: &Tensor| {
        assert_eq!(a.size(), b.size());
        (a - b).abs().max().double_value(&[])
    };
    let x = &io["input"];
    let (f, patches) = p.forward(&(x.to_kind(Kind::Float) / 255.0));
    assert!(diff(&f, &io["features"]) < 1e-4 && diff(&patches, &io["patches"]) < 1e-4);
    let t = p.tokens_of(x, MIN_DIM + 4);
    assert!(diff(&t, &io["tokens"]) < 1e-4, "{}", diff(&t, &io["tokens"]));
}

/// The tokens come out in the ceiling's layout (features on every row,
/// the patch channels after them on the patch rows), and a saved
/// perception loads to the same answer.
#[test]
fn tokens_have_the_truth_layout_and_a_saved_perception_answers_the_same() {
    tch::manual_seed(3);
    let cfg = PerceptionConfig { size: 32, channels: 4, grid: 4, hidden: 16 };
    let p = Perception::new(cfg, Device::Cpu).unwrap();
    let mut frame = Frame::new(40, 40);
    frame.rgb.iter_mut().enumerate().for_each(|(i, v)| *v = (i * 7 % 251) as u8);
    let goal = Frame::new(40, 40);
    let t = p.tokens(&frame, &goal, 17, 24).unwrap();
    assert_eq!(t.len(), 17 * 24);
    assert_eq!(&t[..FEATURES], &t[24..24 + FEATURES], "every row carries the features");
    assert!(t[FEATURES..24].iter().all(|v| *v == 0.0), "the first row has no patch channels");
    assert!(t[24 + MIN_DIM as usize..48].iter().all(|v| *v == 0.0), "padding past the channels");
    assert!(p.tokens(&frame, &goal, 65, 24).is_err());
    let dir = tempfile::tempdir().unwrap();
    p.save(dir.path()).unwrap();
    let q = Perception::load(dir.path(), Device::Cpu).unwrap();
    assert_eq!(q.tokens(&frame, &goal, 17, 24).unwrap(), t);
    assert_eq!(trained_among(&q.trained_on, &[1, 2]), None, "nothing recorded: nothing said");
    let mut r = q;
    r.trained_on = vec![0, 1, 2, 7, 8, 9];
    r.save(dir.path()).unwrap();
    let r = Perception::load(dir.path(), Device::Cpu).unwrap();
    assert_eq!(Perception::trained_on_of(dir.path()).unwrap(), r.trained_on);
    assert_eq!((trained_among(&r.trained_on, &[9, 3, 1, 9]), ranges(&r.trained_on)), (Some(vec![1, 9]), "0..2, 7..9".to_string()));
}

/// Trained on a few frames of simulated episodes, it learns: the loss
/// on them falls, and the table names every feature.
#[test]
fn it_learns_the_labels_of_simulated_frames() {
    let dir = tempfile::tempdir().unwrap();
    let ds = crate::learn::test_dataset(&dir.path().join("data"), 1, "P1,P4");
    let refs: Vec<&EpisodeInfo> = ds.episodes.iter().collect();
    let cfg = PerceptionConfig { size: 32, channels: 4, grid: 4, hidden: 16 };
    let set = samples(&refs, cfg, 10, &mut |_, _| {}).unwrap();
    assert!(set.len() > 10, "{}", set.len());
    let before = evaluate(&Perception::new(cfg, Device::Cpu).unwrap(), &set, 64).unwrap();
    let o = PerceptionTraining { epochs: 8, batch: 8, lr: 2e-3, seed: 1, shift: 1, patch_weight: 1.0, choose_by: ChooseBy::Features };
    let (p, seen) = train(&set, &set, cfg, o, Device::Cpu, &mut |_| {}).unwrap();
    assert!(seen.feature_mse < before.feature_mse, "{} -> {}", before.feature_mse, seen.feature_mse);
    assert!(p.metrics.contains_key("val_r2 next bifurcation (mm along the route)"));
    assert!(markdown("t", &seen).contains("branch turn sin"));
    // What it sees, drawn beside the truth: two frames of each episode.
    let img = sheet(&refs, &p, 2).unwrap();
    assert_eq!((img.width(), img.height()), (4 * (224 + 4), 224 + 4));
}
