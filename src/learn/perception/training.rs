//! Training a perception on the simulator's labels: its samples, the loop, what it sees.

use super::*;

/// Frames with their labels, for training and validation.
pub struct Samples {
    /// [N, 3, S, S] uint8.
    frames: Tensor,
    /// [E, 3, S, S] uint8: each episode's goal image (its last frame).
    goals: Tensor,
    /// The episode of each frame.
    episode: Vec<i64>,
    /// [N, 16].
    features: Tensor,
    /// [N, 4, g, g].
    patches: Tensor,
    pub anatomies: Vec<u64>,
}

impl Samples {
    pub fn len(&self) -> usize {
        self.episode.len()
    }
    pub fn is_empty(&self) -> bool {
        self.episode.is_empty()
    }
    fn batch(&self, idx: &[i64]) -> (Tensor, Tensor, Tensor) {
        let i = Tensor::from_slice(idx);
        let e = Tensor::from_slice(&idx.iter().map(|&k| self.episode[k as usize]).collect::<Vec<_>>());
        let x = Tensor::cat(&[self.frames.index_select(0, &i), self.goals.index_select(0, &e)], 1);
        (x, self.features.index_select(0, &i), self.patches.index_select(0, &i))
    }
}

/// Reads every `frame_step`-th frame of simulated episodes, its goal image
/// and the simulator's truth of it (derived from the recorded ticks).
pub fn samples(episodes: &[&EpisodeInfo], config: PerceptionConfig, frame_step: u64, progress: &mut dyn FnMut(usize, usize)) -> Result<Samples> {
    let (s, g) = (config.size as u32, config.grid);
    let small = |f: &Frame| resized(f, config.size);
    let (mut frames, mut goals, mut episode, mut feats, mut patches, mut anatomies) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let p = 1 + g * g;
    let d = MIN_DIM;
    let take = |tok: &[f32], feats: &mut Vec<f32>, patches: &mut Vec<f32>| {
        feats.extend_from_slice(&tok[..FEATURES]);
        for c in 0..PATCH_CHANNELS {
            for k in 0..(g * g) as usize {
                patches.push(tok[(k + 1) * d as usize + FEATURES + c]);
            }
        }
    };
    for (n, info) in episodes.iter().enumerate() {
        progress(n, episodes.len());
        if info.meta.source != "simulator" {
            return Err(LearnError::file(&info.path, format!("was recorded on {}, not the simulated rig: a perception learns from the simulator's labels", info.meta.source)));
        }
        let mut truth = TruthReplay::new(&info.meta.config_json, info.meta.seed, info.meta.scenario).map_err(|e| LearnError::file(&info.path, e))?;
        let mut r = EpisodeReader::open(&info.path)?;
        let (mut read, mut awaiting, mut last): (u64, Option<Vec<u8>>, Option<crate::record::EncodedFrame>) = (0, None, None);
        let ep = goals.len() as i64 / (3 * s as i64 * s as i64);
        while let Some(item) = r.next_item() {
            match item? {
                Item::Frame(f) => {
                    read += 1;
                    // Decoded only if kept, or (at the end) the last: the goal image.
                    if (read - 1).is_multiple_of(frame_step) {
                        awaiting = Some(small(&f.decode(r.path(), r.meta())?));
                    }
                    last = Some(f);
                }
                Item::Tick(t) => {
                    // A frame's truth is its following tick's (the positions it shows).
                    truth.follow(t.positions);
                    if let Some(px) = awaiting.take() {
                        let tok = truth.tokens(p, d).map_err(|e| LearnError::file(&info.path, e))?;
                        take(&tok, &mut feats, &mut patches);
                        frames.extend(px);
                        episode.push(ep);
                    }
                }
                _ => {}
            }
        }
        let Some(goal) = last else { continue };
        let goal = goal.decode(r.path(), r.meta())?;
        if let Some(px) = awaiting.take() {
            let tok = truth.tokens(p, d).map_err(|e| LearnError::file(&info.path, e))?;
            take(&tok, &mut feats, &mut patches);
            frames.extend(px);
            episode.push(ep);
        }
        // The goal image in the HWC order the frames have; permuted below.
        goals.extend(small(&goal));
        anatomies.push(info.meta.anatomy().unwrap_or(0));
    }
    progress(episodes.len(), episodes.len());
    let (n, e, s) = (episode.len() as i64, anatomies.len() as i64, s as i64);
    let hwc = |v: Vec<u8>, k: i64| Tensor::from_slice(&v).view([k, s, s, 3]).permute([0, 3, 1, 2]).contiguous();
    Ok(Samples { frames: hwc(frames, n), goals: hwc(goals, e), episode, features: Tensor::from_slice(&feats).view([n, FEATURES as i64]), patches: Tensor::from_slice(&patches).view([n, PATCH_CHANNELS as i64, g, g]), anatomies })
}

/// How to train it.
#[derive(Clone, Copy, Debug)]
pub struct PerceptionTraining {
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    /// Random shift augmentation, pixels either way (0: none); the pixel
    /// labels shift with the picture.
    pub shift: i64,
    /// The patch channels' weight in the loss beside the features'.
    pub patch_weight: f64,
    pub choose_by: ChooseBy,
}

/// What chooses the epoch a training keeps, on the validation set.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum ChooseBy {
    /// Features and patches, weighed as in the loss.
    #[default]
    All,
    /// The features alone.
    Features,
}

/// How well it sees, on a set it did not train on.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Seen {
    /// R2 of each of the 16 features.
    pub r2: Vec<f64>,
    pub feature_mse: f64,
    pub patch_mse: f64,
}

/// Names of the 16 features, for tables (`FrameTruth::features`' order).
pub const FEATURE_NAMES: [&str; FEATURES] = [
    "tip x",
    "tip y",
    "heading x",
    "heading y",
    "on route",
    "next bifurcation (mm along the route)",
    "past the last bifurcation",
    "bifurcation dx",
    "bifurcation dy",
    "branch turn cos",
    "branch turn sin",
    "branch from heading sin",
    "branch elevation",
    "target dx",
    "target dy",
    "to target (mm)",
];

pub fn evaluate(p: &Perception, set: &Samples, batch: usize) -> Result<Seen> {
    let _g = tch::no_grad_guard();
    let n = set.len();
    let (mut fs, mut ps, mut ts, mut tp) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let idx: Vec<i64> = (0..n as i64).collect();
    for chunk in idx.chunks(batch.max(1)) {
        let (x, f, pt) = set.batch(chunk);
        let (pf, pp) = p.forward(&(x.to_device(p.vs.device()).to_kind(Kind::Float) / 255.0));
        fs.push(pf.to_device(Device::Cpu));
        ps.push(pp.to_device(Device::Cpu));
        ts.push(f);
        tp.push(pt);
    }
    if fs.is_empty() {
        return Ok(Seen::default());
    }
    let (pf, pp, tf, tpp) = (Tensor::cat(&fs, 0), Tensor::cat(&ps, 0), Tensor::cat(&ts, 0), Tensor::cat(&tp, 0));
    let sse = (&pf - &tf).square().sum_dim_intlist([0i64].as_slice(), false, Kind::Double);
    let sst = (&tf - tf.mean_dim([0i64].as_slice(), true, Kind::Float)).square().sum_dim_intlist([0i64].as_slice(), false, Kind::Double);
    let sse: Vec<f64> = Vec::try_from(&sse)?;
    let sst: Vec<f64> = Vec::try_from(&sst)?;
    let r2 = sse.iter().zip(&sst).map(|(e, t)| if *t > 1e-9 { 1.0 - e / t } else { f64::NAN }).collect();
    Ok(Seen { r2, feature_mse: f64::try_from((&pf - &tf).square().mean(Kind::Float))?, patch_mse: f64::try_from((&pp - &tpp).square().mean(Kind::Float))? })
}

/// Shifts a batch's pictures by up to `shift` pixels (the same for the
/// frame and its goal, so where the goal lies from the tip is unchanged),
/// and the labels that are pixels with them.
pub(super) fn shifted(x: &Tensor, f: &Tensor, shift: i64, size: i64, rng: &mut impl rand::Rng) -> (Tensor, Tensor) {
    if shift == 0 {
        return (x.shallow_clone(), f.shallow_clone());
    }
    let (dx, dy) = (rng.random_range(-shift..=shift), rng.random_range(-shift..=shift));
    let padded = x.pad([shift, shift, shift, shift], "replicate", None);
    let x = padded.narrow(3, shift - dx, size).narrow(2, shift - dy, size);
    let f = f.copy();
    // Features 0 and 1 are the tip's pixel over the picture's size.
    let _ = f.narrow(1, 0, 1).g_add_scalar_(dx as f64 / size as f64);
    let _ = f.narrow(1, 1, 1).g_add_scalar_(dy as f64 / size as f64);
    (x, f)
}

/// Trains a perception on `train`, keeping the epoch that sees `val` best.
pub fn train(train: &Samples, val: &Samples, config: PerceptionConfig, o: PerceptionTraining, device: Device, log: &mut dyn FnMut(String)) -> Result<(Perception, Seen)> {
    use rand::seq::SliceRandom;
    use rand::{SeedableRng, rngs::StdRng};
    if train.is_empty() || val.is_empty() {
        return Err(LearnError::Input("a perception needs frames to train on and to validate on".into()));
    }
    tch::manual_seed(o.seed as i64);
    let mut rng = StdRng::seed_from_u64(o.seed);
    let p = Perception::new(config, device)?;
    let mut opt = nn::Adam::default().build(&p.vs, o.lr)?;
    // The best epoch: its score, what it saw, a copy of its weights.
    type Best = (f64, Seen, Vec<(String, Tensor)>);
    let mut best: Option<Best> = None;
    let mut order: Vec<i64> = (0..train.len() as i64).collect();
    for epoch in 0..o.epochs {
        let t0 = std::time::Instant::now();
        order.shuffle(&mut rng);
        let lr = crate::learn::adam::cosine_lr(o.lr, epoch, o.epochs);
        opt.set_lr(lr);
        let (mut sum, mut count) = (0.0, 0usize);
        for chunk in order.chunks(o.batch.max(1)) {
            let (x, f, pt) = train.batch(chunk);
            let (x, f) = shifted(&x, &f, o.shift, config.size, &mut rng);
            let x = x.to_device(device).to_kind(Kind::Float) / 255.0;
            let (pf, pp) = p.forward(&x);
            let loss = (pf - f.to_device(device)).square().mean(Kind::Float) + (pp - pt.to_device(device)).square().mean(Kind::Float) * o.patch_weight;
            opt.backward_step(&loss);
            sum += f64::try_from(&loss)? * chunk.len() as f64;
            count += chunk.len();
        }
        let seen = evaluate(&p, val, 256)?;
        let score = match o.choose_by {
            ChooseBy::All => seen.feature_mse + o.patch_weight * seen.patch_mse,
            ChooseBy::Features => seen.feature_mse,
        };
        let secs = t0.elapsed().as_secs_f64();
        log(format!(
            "epoch {:>2}/{}  train loss {:.5}  val features MSE {:.5}  patches MSE {:.5}  R2 next bifurcation {:.3}  branch turn sin {:.3}  tip x {:.3}  ({:.0} frames/s)",
            epoch + 1,
            o.epochs,
            sum / count.max(1) as f64,
            seen.feature_mse,
            seen.patch_mse,
            seen.r2.get(5).copied().unwrap_or(f64::NAN),
            seen.r2.get(10).copied().unwrap_or(f64::NAN),
            seen.r2.first().copied().unwrap_or(f64::NAN),
            count as f64 / secs.max(1e-9)
        ));
        if !score.is_finite() {
            return Err(LearnError::Input(format!("the validation loss is {score} after epoch {}: lower --lr", epoch + 1)));
        }
        if best.as_ref().is_none_or(|(b, _, _)| score < *b) {
            let copy = p.vs.variables().into_iter().map(|(k, v)| (k, v.copy())).collect();
            best = Some((score, seen, copy));
        }
    }
    let (mut p, seen) = match best {
        Some((_, seen, vars)) => {
            let mut p = p;
            tch::no_grad(|| {
                for (k, v) in p.vs.variables() {
                    if let Some((_, b)) = vars.iter().find(|(n, _)| *n == k) {
                        let mut v = v;
                        v.copy_(b);
                    }
                }
            });
            p.metrics.clear();
            (p, seen)
        }
        None => return Err(LearnError::Input("no epoch ran".into())),
    };
    for (name, r2) in FEATURE_NAMES.iter().zip(&seen.r2) {
        p.metrics.insert(format!("val_r2 {name}"), *r2);
    }
    p.metrics.insert("val_feature_mse".into(), seen.feature_mse);
    p.metrics.insert("val_patch_mse".into(), seen.patch_mse);
    Ok((p, seen))
}

/// The report's table of R2 per feature.
pub fn markdown(title: &str, seen: &Seen) -> String {
    let mut md = format!("{title}\n\n| Feature | R2 |\n|---|---:|\n");
    for (name, r2) in FEATURE_NAMES.iter().zip(&seen.r2) {
        md += &format!("| {name} | {r2:.3} |\n");
    }
    md += &format!("\nFeatures MSE {:.5}; patch channels (tip, bifurcation, target heat; lumen) MSE {:.5}\n", seen.feature_mse, seen.patch_mse);
    md
}
