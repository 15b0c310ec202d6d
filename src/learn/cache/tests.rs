use super::*;
use crate::policy::EncoderConfig;

fn dataset(dir: &Path, targets: &str) -> Dataset {
    crate::learn::test_dataset(dir, 1, targets)
}

/// A console trial's episode: the operator waits (still) 3 ticks, the
/// policy drives 4, the operator corrects 3 (moving, still, moving),
/// waits 2 for the engage, the policy drives 2, the operator corrects 2
/// and then stands 2. Only the corrections are labels, the still tick
/// inside one included; settling again changes nothing.
#[test]
fn only_the_operators_corrections_are_labels_in_a_console_trial() {
    let (z, m) = ([0.0f32; 3], [0.5f32, 0.0, 0.0]);
    let states = [z, z, z, m, m, m, m, m, z, m, z, z, m, m, m, m, z, z];
    let policy = [(3, 7), (12, 14)];
    let settled = settle_labels(&states, &policy);
    assert_eq!(settled, vec![(0, 7), (10, 14), (16, 18)]);
    assert_eq!(settle_labels(&states, &settled), settled, "idempotent");
    // A correction to the very end keeps its last tick; no policy, no spans.
    let moving = [m, m, m, m];
    assert_eq!(settle_labels(&moving, &[(1, 2)]), vec![(0, 2)]);
    assert!(settle_labels(&moving, &[]).is_empty());
    // The engage right after the takeover's still tick: nothing between is a label.
    assert_eq!(settle_labels(&[m, z, m], &[(0, 1), (2, 3)]), vec![(0, 3)]);
}

/// The ceiling's cache: each frame's tokens are the simulator's truth
/// of it, rebuilt from the recorded ticks, equal to a live run's of the
/// same seed frame for frame (what the lockstep trial feeds the head).
#[test]
fn a_truth_cache_holds_each_frame_s_ground_truth_as_a_live_run_has_it() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp.path().join("data"), "P4");
    let src = EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config: EncoderConfig::DEMO, seen_by: None };
    let root = tmp.path().join("cache");
    let c = FeatureCache::open_or_build(&ds, &root, &src, &mut Quiet).unwrap();
    let e = &c.index.episodes[0];
    let meta = &ds.episodes[0].meta;
    let cfg: crate::sim::SimConfig = serde_json::from_str(&meta.config_json).unwrap();
    let ph = cfg.phantom().unwrap();
    let mut live = crate::sim::ExpertEpisode::new(cfg, ph.clone(), meta.scenario, meta.seed, false).unwrap();
    let mut view = crate::sim::truth::TruthView::new(&cfg, ph, meta.seed, meta.scenario);
    let (p, d) = (EncoderConfig::DEMO.tokens(), EncoderConfig::DEMO.dim);
    let mut n = 0;
    while let Some(t) = live.next_tick() {
        let want = Tensor::from_slice(&view.tokens(&t.state, p, d).unwrap()).reshape([p, d]).to_kind(Kind::Half).to_kind(Kind::Float);
        let got = c.gather(&[e.frame(t.index as usize)]).get(0);
        assert!(got.equal(&want), "tick {}", t.index);
        n += 1;
    }
    assert_eq!(n, e.ticks());
    // Sparse: the same truth at every third tick and the last.
    let third = FeatureCache::open_or_build_every(&ds, &root, &src, 3, &mut Quiet).unwrap();
    let t3 = &third.index.episodes[0];
    for tick in (0..e.ticks()).step_by(3).chain([e.ticks() - 1]) {
        assert!(c.gather(&[e.frame(tick)]).equal(&third.gather(&[t3.frame(tick)])), "tick {tick}");
    }
    // A truth encoder refuses pictures.
    let enc = Encoder::from_source(&src, Path::new("."), Device::Cpu).unwrap();
    assert!(enc.is_truth() && enc.forward(&Tensor::zeros([1, 3, 112, 112], (Kind::Float, Device::Cpu))).is_err());
}

/// Two stages: a cache of a perception's tokens holds, for each frame,
/// what the perception sees in it beside the episode's goal image (its
/// last frame), as the trials feed it.
#[test]
fn a_perception_cache_holds_what_the_perception_sees_in_each_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp.path().join("data"), "P2");
    let seer = tmp.path().join("p");
    let cfg = crate::learn::perception::PerceptionConfig { size: 64, channels: 4, grid: 8, hidden: 16 };
    crate::learn::perception::Perception::new(cfg, Device::Cpu).unwrap().save(&seer).unwrap();
    let src = EncoderSource::Truth { version: crate::policy::encoder::TRUTH_VERSION, config: EncoderConfig::DEMO, seen_by: Some(seer.clone()) };
    let c = FeatureCache::open_or_build(&ds, &tmp.path().join("cache"), &src, &mut Quiet).unwrap();
    let e = &c.index.episodes[0];
    let mut r = EpisodeReader::open(&ds.episodes[0].path).unwrap();
    let mut frames = Vec::new();
    while let Some(item) = r.next_item() {
        if let Item::Frame(f) = item.unwrap() {
            frames.push(f.decode(r.path(), r.meta()).unwrap());
        }
    }
    let p = crate::learn::perception::Perception::load(&seer, Device::Cpu).unwrap();
    let (tp, d) = (EncoderConfig::DEMO.tokens(), EncoderConfig::DEMO.dim);
    let goal = frames.last().unwrap();
    for k in [0, frames.len() / 2] {
        let want = Tensor::from_slice(&p.tokens(&frames[k], goal, tp, d).unwrap()).reshape([tp, d]).to_kind(Kind::Half).to_kind(Kind::Float);
        assert!(c.gather(&[e.frame(k)]).get(0).allclose(&want, 1e-3, 1e-3, false), "frame {k}");
    }
}

/// Every third frame (and each episode's last) for a window at 10 fps
/// of 30 fps recordings: the same tokens as the full cache's at those ticks.
#[test]
fn a_sparse_cache_holds_every_nth_frame_and_the_last() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp.path().join("data"), "P1");
    let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
    let root = tmp.path().join("cache");
    let full = FeatureCache::open_or_build(&ds, &root, &src, &mut Quiet).unwrap();
    let third = FeatureCache::open_or_build_every(&ds, &root, &src, 3, &mut Quiet).unwrap();
    assert_ne!(full.dir, third.dir, "a cache of its own");
    assert_eq!(third.index.frame_step, 3);
    let (f, t) = (&full.index.episodes[0], &third.index.episodes[0]);
    assert_eq!(t.ticks(), f.ticks());
    let aligned = f.frames.div_ceil(3);
    assert_eq!(t.frames, aligned + u64::from(!(f.frames - 1).is_multiple_of(3)), "every third frame and the last");
    for tick in (0..f.ticks()).step_by(3).chain([f.ticks() - 1]) {
        let d = (full.gather(&[f.frame(tick)]) - third.gather(&[t.frame(tick)])).abs().max().double_value(&[]);
        assert_eq!(d, 0.0, "tick {tick}");
    }
    assert!(full.gather(&[f.last_frame()]).equal(&third.gather(&[t.last_frame()])), "the goal image is the last frame");
    // Windows on it start at its frames' ticks.
    let ws = crate::learn::train::windows(&third, &[0], 8, 4, 3);
    assert!(ws.iter().all(|w| w.start % 3 == 0) && ws.len() > 10);
    assert_eq!(ws[1].start - ws[0].start, 6, "a stride of 4 rounds up to the next multiple of 3");
}

#[test]
fn cache_is_reused_rebuilt_on_change_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let ds = dataset(&data, "P1,P2");
    let src = EncoderSource::Synthetic { seed: 1, config: EncoderConfig::TINY };
    let root = tmp.path().join("cache");
    let c = FeatureCache::open_or_build(&ds, &root, &src, &mut Quiet).unwrap();
    assert_eq!(c.index.episodes.len(), 2);
    let frames = c.frames();
    assert_eq!(frames as u64, c.index.episodes.iter().map(|e| e.frames).sum::<u64>());
    assert!(c.index.episodes.iter().all(|e| e.ticks() > 50 && e.ticks() == e.frame_of_tick.len()));
    // Tokens as the encoder gives them (to f16 precision).
    let enc = Encoder::from_source(&src, Path::new("."), Device::Cpu).unwrap();
    let mut r = EpisodeReader::open(&c.index.episodes[0].path).unwrap();
    let f = loop {
        if let Some(Ok(Item::Frame(f))) = r.next_item() {
            break f.decode(r.path(), r.meta()).unwrap();
        }
    };
    let want = enc.encode_images(&[f.to_image()]).unwrap().get(0);
    let got = c.gather(&[0]).get(0);
    assert!((want - got).abs().max().double_value(&[]) < 2e-2);
    let key = c.index.key.clone();
    drop(c);
    // Same recordings and encoder: the same folder, not rebuilt.
    let stamp = std::fs::metadata(root.join(&key).join(TOKENS_NAME)).unwrap().modified().unwrap();
    let c = FeatureCache::open_or_build(&ds, &root, &src, &mut Quiet).unwrap();
    assert_eq!(c.index.key, key);
    assert_eq!(std::fs::metadata(root.join(&key).join(TOKENS_NAME)).unwrap().modified().unwrap(), stamp);
    drop(c);
    // Another encoder seed: another key.
    let src2 = EncoderSource::Synthetic { seed: 2, config: EncoderConfig::TINY };
    assert_ne!(cache_key(&ds, &src2, 1).unwrap(), key);
    // A changed recording: another key.
    let mut bytes = std::fs::read(&ds.episodes[0].path).unwrap();
    let copy = tmp.path().join("data2");
    std::fs::create_dir_all(&copy).unwrap();
    for e in &ds.episodes {
        std::fs::copy(&e.path, copy.join(e.path.file_name().unwrap())).unwrap();
    }
    let ds2 = Dataset::open(&copy).unwrap();
    assert_eq!(cache_key(&ds2, &src, 1).unwrap(), key, "a copy of the same recordings keeps the key");
    let n = bytes.len();
    bytes[n / 2] ^= 1;
    std::fs::write(&ds2.episodes[0].path, &bytes).unwrap();
    assert_ne!(cache_key(&ds2, &src, 1).unwrap(), key);
    // Resume: drop the second episode and the completion mark, as if cut short.
    let dir = root.join(&key);
    let mut idx = read_index(&dir.join(INDEX_NAME)).unwrap();
    let full = std::fs::read(dir.join(TOKENS_NAME)).unwrap();
    idx.episodes.truncate(1);
    write_index(&dir.join(INDEX_NAME), &idx).unwrap();
    std::fs::remove_file(dir.join(COMPLETE_NAME)).unwrap();
    // A half-written tail beyond the last whole episode is cut off on resume.
    std::fs::OpenOptions::new().append(true).open(dir.join(TOKENS_NAME)).unwrap().write_all(&[7u8; 100]).unwrap();
    struct Count(u64, u64);
    impl Progress for Count {
        fn start(&mut self, _: u64, done: u64) {
            self.0 = done;
        }
        fn advance(&mut self, n: u64) {
            self.1 += n;
        }
        fn finish(&mut self) {}
    }
    let mut count = Count(0, 0);
    let c = FeatureCache::open_or_build(&ds, &root, &src, &mut count).unwrap();
    assert_eq!(count.0, idx.episodes[0].frames, "resumed after the first episode");
    assert_eq!(count.1, c.index.episodes[1].frames, "encoded only the second");
    assert_eq!(std::fs::read(dir.join(TOKENS_NAME)).unwrap(), full);
    drop(c);
    // A dataset that grew by an episode: a new cache, which copies the
    // episodes the old one holds instead of encoding them again. (The old
    // cache's first episode is blanked here, so a copy shows as zeros.)
    let frame_bytes = (idx.tokens * idx.dim) as usize * 2;
    // The old cache also predates the axis positions: the copy reads them from the recording.
    let mut old = read_index(&dir.join(INDEX_NAME)).unwrap();
    let positions = old.episodes[0].positions.take().expect("a new cache keeps positions");
    assert_eq!(positions.len(), old.episodes[0].ticks());
    old.episodes.iter_mut().for_each(|e| e.positions = None);
    write_index(&dir.join(INDEX_NAME), &old).unwrap();
    let mut blank = full.clone();
    blank[..idx.episodes[0].frames as usize * frame_bytes].fill(0);
    std::fs::write(dir.join(TOKENS_NAME), &blank).unwrap();
    let more = tmp.path().join("more");
    dataset(&more, "P3");
    let grown = Dataset::from_files(&[data.clone(), more]).unwrap();
    let g = FeatureCache::open_or_build(&grown, &root, &src, &mut Quiet).unwrap();
    assert_ne!(g.index.key, key);
    assert_eq!(g.index.episodes.len(), 3);
    assert_eq!(g.gather(&[0]).abs().max().double_value(&[]), 0.0, "the first episode's tokens were copied");
    assert_eq!(g.index.episodes[0].positions.as_ref(), Some(&positions), "and its positions read from the recording");
    let second = g.index.episodes[1].first_frame as i64;
    assert!((g.gather(&[second]) - c_second(&full, &idx, frame_bytes)).abs().max().double_value(&[]) < 1e-6, "the second's too");
    let third = &g.index.episodes[2];
    assert_eq!(third.scenario, Target::new(3).unwrap());
    assert!(g.gather(&[third.first_frame as i64]).abs().max().double_value(&[]) > 0.0, "the new episode was encoded");
}

/// The first frame of the second episode in a cache's raw tokens, as f32 [1, tokens, dim].
fn c_second(full: &[u8], idx: &CacheIndex, frame_bytes: usize) -> Tensor {
    let at = idx.episodes[0].frames as usize * frame_bytes;
    let t = Tensor::from_data_size(&full[at..at + frame_bytes], &[1, idx.tokens, idx.dim], Kind::Half);
    t.to_kind(Kind::Float)
}
