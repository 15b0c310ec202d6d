//! Building a cache: every frame of the dataset encoded once (resumable), its
//! episodes' states, positions and takeovers read beside them.

use super::*;

/// Encodes every episode not yet in the cache at `dir`, one whole episode at
/// a time: the index is rewritten after each, so an interruption loses at
/// most the episode being encoded.
pub(super) fn build(ds: &Dataset, contents: &[String], dir: &Path, key: &str, source: &EncoderSource, frame_step: u64, progress: &mut dyn Progress) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| LearnError::write(dir, format!("cannot create the cache folder: {e}")))?;
    let encoder = Encoder::from_source(source, Path::new("."), Device::Cpu)?;
    let (p, d) = (encoder.config.tokens(), encoder.config.dim);
    // Two stages: a trained perception's tokens of each frame and the episode's goal.
    let perception = source.seen_by().map(|dir| crate::learn::perception::Perception::load(dir, Device::Cpu)).transpose()?;
    let index_path = dir.join(INDEX_NAME);
    let mut index = match read_index(&index_path) {
        Ok(i) if i.key == key && i.tokens == p && i.dim == d && i.frame_step == frame_step => i,
        _ => CacheIndex { key: key.to_string(), encoder: source.clone(), tokens: p, dim: d, episodes: Vec::new(), frame_step },
    };
    // Resume: keep the episodes the index names, in dataset order, drop the rest.
    let keep = index.episodes.iter().zip(&ds.episodes).take_while(|(c, e)| c.episode_id == e.meta.episode_id && c.path.file_name() == e.path.file_name()).count();
    index.episodes.truncate(keep);
    let tokens_path = dir.join(TOKENS_NAME);
    let done_frames: u64 = index.episodes.iter().map(|e| e.frames).sum();
    let mut out = OpenOptions::new().create(true).write(true).truncate(false).open(&tokens_path).map_err(|e| LearnError::write(&tokens_path, format!("cannot open: {e}")))?;
    out.set_len(done_frames * frame_bytes(p, d)).map_err(|e| LearnError::file(&tokens_path, format!("cannot resize: {e}")))?;
    use std::io::Seek;
    out.seek(std::io::SeekFrom::End(0)).map_err(|e| LearnError::file(&tokens_path, format!("cannot seek: {e}")))?;
    let mut w = Tokens { encoder, perception, p, d, frame_step, out, path: tokens_path };
    // Ticks are a good estimate of frames (one each) and need no decoding.
    let total: u64 = done_frames + ds.episodes[keep..].len() as u64 * 500 / frame_step;
    progress.start(total.max(done_frames), done_frames);
    let mut first_frame = done_frames;
    let donors = dir.parent().map(|root| donors(root, dir, source, p, d, frame_step)).unwrap_or_default();
    for (info, content) in ds.episodes[keep..].iter().zip(&contents[keep..]) {
        let ep = match donors.get(content).filter(|(_, e)| e.episode_id == info.meta.episode_id) {
            Some((from, e)) => w.copy_from(from, e, info, first_frame, progress)?,
            None => w.encode_episode(info, content, first_frame, source, progress)?,
        };
        first_frame += ep.frames;
        index.episodes.push(ep);
        write_index(&index_path, &index)?;
    }
    progress.finish();
    crate::learn::write_file(&dir.join(COMPLETE_NAME), b"")
}

/// The tokens file being written, and what writes into it.
struct Tokens {
    encoder: Encoder,
    perception: Option<crate::learn::perception::Perception>,
    p: i64,
    d: i64,
    frame_step: u64,
    out: std::fs::File,
    path: PathBuf,
}

/// A frame's tokens in the file: float16.
fn frame_bytes(p: i64, d: i64) -> u64 {
    (p * d) as u64 * 2
}

impl Tokens {
    /// Tokens in float16, appended.
    fn write(&mut self, t: &Tensor) -> Result<()> {
        let t = t.to_kind(Kind::Half).contiguous();
        let n = t.numel();
        let mut buf = vec![0u8; n * 2];
        t.copy_data_u8(&mut buf, n);
        self.out.write_all(&buf).map_err(|e| LearnError::write(&self.path, format!("cannot write: {e} (free disk space)")))
    }

    /// The frames pending, encoded (by the perception with the goal, else by the encoder) and appended.
    fn encode(&mut self, pending: &mut Vec<Frame>, goal: Option<&Frame>) -> Result<u64> {
        if pending.is_empty() {
            return Ok(0);
        }
        let t = match (&self.perception, goal) {
            (Some(seer), Some(goal)) => {
                let xs: Vec<Tensor> = pending.iter().map(|f| seer.input(f, goal)).collect();
                let parts: Vec<Tensor> = xs.chunks(ENCODE_BATCH.max(1)).map(|chunk| seer.tokens_of(&Tensor::stack(chunk, 0), self.d)).collect();
                Tensor::cat(&parts, 0)
            }
            _ => {
                let xs: Vec<Tensor> = pending.iter().map(|f| preprocess(&f.to_image(), self.encoder.config.image)).collect();
                self.encoder.forward(&Tensor::stack(&xs, 0))?
            }
        };
        self.write(&t)?;
        let k = pending.len() as u64;
        pending.clear();
        Ok(k)
    }

    fn sync(&mut self) -> Result<()> {
        self.out.flush().map_err(|e| LearnError::write(&self.path, format!("cannot write: {e}")))?;
        self.out.sync_data().map_err(|e| LearnError::write(&self.path, format!("cannot sync: {e}")))
    }

    /// An episode encoded before (in another cache of the same encoder): its tokens copied.
    fn copy_from(&mut self, from: &Path, e: &CachedEpisode, info: &crate::record::dataset::EpisodeInfo, first_frame: u64, progress: &mut dyn Progress) -> Result<CachedEpisode> {
        use std::io::Seek;
        let frame_bytes = frame_bytes(self.p, self.d);
        let src_path = from.join(TOKENS_NAME);
        let mut src = std::fs::File::open(&src_path).map_err(|err| LearnError::file(&src_path, format!("cannot read: {err}")))?;
        src.seek(std::io::SeekFrom::Start(e.first_frame * frame_bytes)).map_err(|err| LearnError::file(&src_path, format!("cannot seek: {err}")))?;
        let want = e.frames * frame_bytes;
        let copied = std::io::copy(&mut Read::by_ref(&mut src).take(want), &mut self.out).map_err(|err| LearnError::write(&self.path, format!("cannot write: {err} (free disk space)")))?;
        if copied != want {
            return Err(LearnError::file(&src_path, "is shorter than its index says; delete that cache folder"));
        }
        self.out.sync_data().map_err(|err| LearnError::write(&self.path, format!("cannot sync: {err}")))?;
        let mut ep = CachedEpisode { path: info.path.clone(), first_frame, anatomy: info.meta.anatomy(), ..e.clone() };
        ep.settle_labels();
        if ep.positions.is_none() || ep.takeovers.is_none() {
            // A donor from before positions (or takeovers) were kept: read them (no frame is decoded).
            let (positions, takeovers) = tick_extras(&info.path)?;
            ep.positions = Some(positions);
            ep.takeovers = Some(takeovers);
        }
        progress.advance(ep.frames);
        Ok(ep)
    }

    /// An episode read through, its frames (every `frame_step`-th and the
    /// last, the goal image) encoded and its ticks kept.
    fn encode_episode(&mut self, info: &crate::record::dataset::EpisodeInfo, content: &str, first_frame: u64, source: &EncoderSource, progress: &mut dyn Progress) -> Result<CachedEpisode> {
        let mut r = EpisodeReader::open(&info.path)?;
        let mut b = EpisodeBuild::new(info, content, first_frame, source)?;
        while let Some(item) = r.next_item() {
            match item? {
                Item::Frame(f) => {
                    b.read += 1;
                    b.have_frame = true;
                    let keep = (b.read - 1).is_multiple_of(self.frame_step);
                    if b.truth.is_some() {
                        b.awaiting = Some(keep);
                        if keep {
                            b.skipped_truth = None;
                            b.ep.frames += 1;
                            progress.advance(1);
                        }
                        continue;
                    }
                    if !keep {
                        // Decoded only if it turns out to be the last (the goal image).
                        b.skipped = Some(f);
                        continue;
                    }
                    b.skipped = None;
                    b.pending.push(f.decode(r.path(), r.meta())?);
                    b.ep.frames += 1;
                    // A perception waits for the goal (the episode's last frame).
                    if b.pending.len() >= ENCODE_BATCH && self.perception.is_none() {
                        let k = self.encode(&mut b.pending, None)?;
                        progress.advance(k);
                    }
                }
                Item::Tick(t) if b.have_frame || b.truth.is_some() => b.tick(&t, (self.p, self.d))?,
                _ => {}
            }
        }
        if b.truth.is_some() {
            let t = b.finish_truth((self.p, self.d))?;
            self.write(&t)?;
        }
        if let Some(f) = b.skipped.take() {
            // The episode's last frame, its goal image: encoded, and its tick's frame.
            b.pending.push(f.decode(r.path(), r.meta())?);
            b.last_frame_is_the_ticks();
        }
        // A perception's pending frames end with the episode's last (kept or
        // added above): its goal image.
        let goal = if self.perception.is_some() { b.pending.last().cloned() } else { None };
        let k = self.encode(&mut b.pending, goal.as_ref())?;
        progress.advance(k);
        self.sync()?;
        Ok(b.finish())
    }
}

/// One episode as it is read: what the cache will keep of it, and what is pending.
struct EpisodeBuild {
    ep: CachedEpisode,
    relabelled: bool,
    /// An episode a policy drove in part (a console trial's, with the
    /// operator's takeovers): the operator's ticks are labels, the policy's
    /// own commands never (its ticks' targets are NaN and no window learns them).
    policy_spans: Vec<(u32, u32)>,
    unmanned: Vec<(u32, u32)>,
    labels: Vec<[f32; 3]>,
    /// The ceiling's cache: each frame's tokens are the simulator's truth
    /// of it, rebuilt from the ticks (no frame is decoded).
    truth: Option<crate::sim::truth::TruthReplay>,
    /// A frame's truth is its following tick's (the positions the frame shows).
    awaiting: Option<bool>,
    truth_tokens: Vec<f32>,
    skipped_truth: Option<Vec<f32>>,
    pending: Vec<Frame>,
    have_frame: bool,
    takeover: TakeoverStart,
    /// A sparse cache: the frames read so far, and the last one not encoded.
    read: u64,
    skipped: Option<crate::record::reader::EncodedFrame>,
}

impl EpisodeBuild {
    fn new(info: &crate::record::dataset::EpisodeInfo, content: &str, first_frame: u64, source: &EncoderSource) -> Result<EpisodeBuild> {
        let ep = CachedEpisode {
            path: info.path.clone(),
            episode_id: info.meta.episode_id.clone(),
            scenario: info.meta.scenario,
            first_frame,
            frames: 0,
            states: Vec::new(),
            frame_of_tick: Vec::new(),
            labels: None,
            content: Some(content.to_string()),
            positions: Some(Vec::new()),
            takeovers: Some(Vec::new()),
            anatomy: info.meta.anatomy(),
            policy_ticks: None,
        };
        let truth = match source {
            EncoderSource::Truth { seen_by: Some(_), .. } => None,
            EncoderSource::Truth { .. } if info.meta.source != "simulator" => {
                return Err(LearnError::file(&info.path, format!("was recorded on {}, not the simulated rig: ground-truth tokens (`--encoder truth`) need simulated recordings", info.meta.source)));
            }
            EncoderSource::Truth { .. } => Some(crate::sim::truth::TruthReplay::new(&info.meta.config_json, info.meta.seed, info.meta.scenario).map_err(|e| LearnError::file(&info.path, e))?),
            _ => None,
        };
        Ok(EpisodeBuild {
            ep,
            relabelled: info.meta.labels == crate::record::Labels::Stick,
            policy_spans: Vec::new(),
            unmanned: Vec::new(),
            labels: Vec::new(),
            truth,
            awaiting: None,
            truth_tokens: Vec::new(),
            skipped_truth: None,
            pending: Vec::new(),
            have_frame: false,
            takeover: TakeoverStart::default(),
            read: 0,
            skipped: None,
        })
    }

    /// The truth of the frame awaiting its tick (kept, or held as the possible last).
    fn truth_of_awaiting(&mut self, (p, d): (i64, i64)) -> Result<()> {
        if let (Some(tr), Some(keep)) = (&mut self.truth, self.awaiting.take()) {
            let tok = tr.tokens(p, d).map_err(|e| LearnError::file(&self.ep.path, e))?;
            if keep { self.truth_tokens.extend(tok) } else { self.skipped_truth = Some(tok) }
        }
        Ok(())
    }

    fn tick(&mut self, t: &crate::rig::TickRecord, pd: (i64, i64)) -> Result<()> {
        if let Some(tr) = &mut self.truth {
            tr.follow(t.positions);
            self.truth_of_awaiting(pd)?;
            if !self.have_frame {
                return Ok(());
            }
        }
        let ep = &mut self.ep;
        ep.states.push(t.commanded.to_array());
        if let Some(p) = &mut ep.positions {
            p.push(crate::policy::checkpoint::position_array(&t.positions));
        }
        if self.relabelled {
            self.labels.push(t.joystick.to_array());
        } else if t.source != crate::rig::CommandSource::Operator {
            // The policy's ticks, and those no one commanded (the
            // takeover's own tick is stopped) or another did.
            let spans = if t.source == crate::rig::CommandSource::Policy { &mut self.policy_spans } else { &mut self.unmanned };
            let k = ep.states.len() as u32 - 1;
            match spans.last_mut() {
                Some(last) if last.1 == k => last.1 = k + 1,
                _ => spans.push((k, k + 1)),
            }
        }
        if let (true, Some(k)) = (self.takeover.begins(t.intervention), &mut ep.takeovers) {
            k.push(ep.frame_of_tick.len() as u32);
        }
        ep.frame_of_tick.push((ep.frames - 1) as u32);
        Ok(())
    }

    /// One more frame, the episode's last: the last tick shows it.
    fn last_frame_is_the_ticks(&mut self) {
        self.ep.frames += 1;
        if let Some(last) = self.ep.frame_of_tick.last_mut() {
            *last = (self.ep.frames - 1) as u32;
        }
    }

    /// The ground truth's tokens of every kept frame (and the last).
    fn finish_truth(&mut self, (p, d): (i64, i64)) -> Result<Tensor> {
        // A last frame with no tick after it shows the catheter as it stands.
        self.truth_of_awaiting((p, d))?;
        if let Some(tok) = self.skipped_truth.take() {
            self.truth_tokens.extend(tok);
            self.last_frame_is_the_ticks();
        }
        if self.truth_tokens.len() != self.ep.frames as usize * (p * d) as usize {
            return Err(LearnError::file(&self.ep.path, format!("{} frames but {} frames of ground truth", self.ep.frames, self.truth_tokens.len() / (p * d).max(1) as usize)));
        }
        Ok(Tensor::from_slice(&self.truth_tokens))
    }

    fn finish(mut self) -> CachedEpisode {
        if self.relabelled {
            self.ep.labels = Some(std::mem::take(&mut self.labels));
        }
        if !self.policy_spans.is_empty() {
            // In such an episode only the operator's ticks may be labels.
            self.policy_spans.extend(std::mem::take(&mut self.unmanned));
            self.policy_spans.sort_unstable();
            self.ep.policy_ticks = Some(settle_labels(&self.ep.states, &self.policy_spans));
        }
        self.ep
    }
}

/// Finds the ticks where an expert takeover begins: the first tick of each
/// run of intervention ticks.
#[derive(Default)]
pub(super) struct TakeoverStart {
    intervening: bool,
}

impl TakeoverStart {
    fn begins(&mut self, intervention: bool) -> bool {
        let begins = intervention && !self.intervening;
        self.intervening = intervention;
        begins
    }
}

/// The axis positions of every tick that has a picture and the ticks where
/// an intervention began, as `build` keeps them.
pub(super) fn tick_extras(path: &Path) -> Result<(Vec<[f32; 3]>, Vec<u32>)> {
    let mut r = EpisodeReader::open(path)?;
    let (mut out, mut takeovers, mut have_frame, mut takeover) = (Vec::new(), Vec::new(), false, TakeoverStart::default());
    while let Some(item) = r.next_item() {
        match item? {
            Item::Frame(_) => have_frame = true,
            Item::Tick(t) if have_frame => {
                if takeover.begins(t.intervention) {
                    takeovers.push(out.len() as u32);
                }
                out.push(crate::policy::checkpoint::position_array(&t.positions));
            }
            _ => {}
        }
    }
    Ok((out, takeovers))
}
