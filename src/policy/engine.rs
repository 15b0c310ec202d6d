//! The real-time policy engine: a ring of the last N frames' cached parts
//! (see `fast`), each frame encoded once, the head run on the cached keys and
//! values. [`EngineCore`] is the synchronous part; [`PolicyEngine`] runs it
//! on its own thread, fed one frame and one commanded state per tick.

use std::sync::mpsc::{self, Receiver, Sender, TryRecvError};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::checkpoint::{Policy, StateInput, TickState, Variant};
use super::encoder::{Encoder, preprocess};
use super::error::{PolicyError, Result};
use super::fast::{AttendScratch, Decomposed};
use super::head::{self, HeadConfig, HeadParams, causal_frames_mask};
use crate::rig::{Frame, JoystickState, Target};

/// The arithmetic the engine runs in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    F32,
    Bf16,
}

impl Precision {
    /// Its name as flags and policy.toml write it (`f32`, `bf16`).
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// Whether this CPU computes bf16 natively (AVX512-BF16 or AMX on x86, BF16 on arm64).
pub fn cpu_has_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(target_arch = "aarch64")]
    {
        std::arch::is_aarch64_feature_detected!("bf16")
    }
    #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
    {
        false
    }
}

/// Picks the precision: bf16 only where it is fast (CUDA, or a CPU with
/// native bf16); otherwise f32, with the reason.
pub fn choose_precision(want: Precision, device: Device) -> (Precision, Option<String>) {
    match want {
        Precision::Bf16 if device == Device::Cpu && !cpu_has_bf16() => (Precision::F32, Some("this CPU has no native bf16; running f32".into())),
        p => (p, None),
    }
}

pub fn kind_of(p: Precision) -> Kind {
    match p {
        Precision::F32 => Kind::Float,
        Precision::Bf16 => Kind::BFloat16,
    }
}

/// The engine's state on its thread.
pub struct EngineCore {
    config: HeadConfig,
    input: StateInput,
    encoder: Encoder,
    params: HeadParams,
    dec: Decomposed,
    /// Cached frames, `seq_len * spacing` slots, each frame written once:
    /// the window, oldest first, is every `spacing`-th slot back from the
    /// newest (`window_slots`), so a plan can come at every pushed frame
    /// with the window's frames at their trained spacing behind it.
    ring: Ring,
    /// Pushed frames between two of the window's frames: 1 plans at the
    /// window's own rate; k plans k times as often, anchored at the newest.
    spacing: usize,
    /// The CPU attention's buffers and the window's slot index, kept
    /// between steps.
    scratch: std::sync::Mutex<(AttendScratch, Vec<usize>)>,
    /// z-scored state rows (`StateInput::width` numbers each, slot after slot).
    states: Vec<f32>,
    /// The newest frame's slot; frames pushed so far.
    newest: usize,
    pushed: u64,
    /// The goal image's CLS tokens [1, d] (with its target's vector, for a
    /// `goal_target` head given the target).
    goal_cls: Tensor,
    /// A `goal_patches` head's goal term of the frame tokens [P, d]
    /// (`head::goal_patch_term`), and the window's normalised frame tokens
    /// before it, slot for slot as the ring [S, P, d], to rebuild the ring
    /// when the goal changes.
    patch_term: Option<Tensor>,
    normed: Option<Tensor>,
    /// What the head reads as the goal: `goal_cls`, or for a
    /// `goal_relative` head that less the newest frame's CLS tokens.
    goal: Tensor,
    /// The newest frame's raw CLS tokens [1, d] (a `goal_relative` head's).
    newest_cls: Option<Tensor>,
    /// A goal-query head's goal term of the queries (`head::goal_query_term`),
    /// kept with the goal it was computed from.
    goal_term: Option<Tensor>,
    kind: Kind,
    device: Device,
    /// An ablation checkpoint's missing input (`[training] variant`): it
    /// was trained without it, so the engine leaves it out the same way.
    variant: Variant,
}

/// The window's cached frames (`policy::fast`'s parts), slot-major.
struct Ring {
    /// Each frame's centred tokens dotted with every window position's
    /// centred embedding, fc.ec_j [2N, N, P]: with |fc|^2, the LayerNorm's
    /// 1/sigma of a frame at any position, without reading its tokens again
    /// each step (the [N, P, d] pass this replaces read 20 MB a step for
    /// the paper preset). [S, N, P] for S slots.
    fe: Tensor,
    /// |fc|^2 per token [S, P].
    fc2: Tensor,
    /// A_f for keys and values, head-major [h, S, P, hd], so attention
    /// reads each head's frames without a copy.
    ak: Tensor,
    av: Tensor,
}

impl Ring {
    /// An empty ring of `seq_len * spacing` slots, with a goal-patches
    /// head's normalised tokens beside it and the state rows.
    fn empty(c: &HeadConfig, spacing: usize, width: usize, (kind, device): (Kind, Device)) -> (Ring, Option<Tensor>, Vec<f32>) {
        let slots = c.seq_len * spacing as i64;
        let hm = || Tensor::zeros([c.heads, slots, c.tokens, c.dim / c.heads], (kind, device));
        let ring = Ring { fe: Tensor::zeros([slots, c.seq_len, c.tokens], (kind, device)), fc2: Tensor::zeros([slots, c.tokens], (kind, device)), ak: hm(), av: hm() };
        let normed = c.goal_patches.then(|| Tensor::zeros([slots, c.tokens, c.dim], (kind, device)));
        (ring, normed, vec![0.0; slots as usize * width])
    }
}

/// Queries per causal block: block c attends only to the frames up to its
/// last query, so about 60 % of the full score matrix is computed.
pub const QUERY_BLOCK: i64 = 10;

impl EngineCore {
    /// `goal`: the goal image's tokens [P, d] (`Encoder::forward` of it), or
    /// its CLS tokens alone [d] for a head that reads no goal patches.
    /// `target`: the target the goal image shows, which a `goal_target`
    /// head reads by name (None: the image alone).
    pub fn new(policy: &Policy, goal: &Tensor, target: Option<Target>, device: Device, precision: Precision) -> Result<EngineCore> {
        let enc_kind = kind_of(precision);
        // On a CPU the head stays f32 whatever the encoder runs in: its
        // small, skinny products and softmax are no faster in bf16 there
        // (measured: 33 ms bf16 against 29 ms f32), and f32 is exact.
        let kind = if device == Device::Cpu { Kind::Float } else { enc_kind };
        let params = policy.head.params_as(kind)?.map(&|t| t.to_device(device));
        let dec = Decomposed::new(&params);
        let c = policy.head.config.clone();
        let input = policy.state_input();
        let (ring, normed, states) = Ring::empty(&c, 1, input.width(), (kind, device));
        let mut core = EngineCore {
            states,
            config: c,
            input,
            encoder: policy.encoder.to(device, enc_kind),
            params,
            dec,
            ring,
            spacing: 1,
            scratch: Default::default(),
            newest: 0,
            pushed: 0,
            goal_cls: Tensor::new(),
            patch_term: None,
            normed,
            goal: Tensor::new(),
            newest_cls: None,
            goal_term: None,
            kind,
            device,
            variant: Variant::of(&policy.toml).map_err(|reason| PolicyError::Input(format!("policy.toml {reason}")))?,
        };
        core.set_goal(goal, target)?;
        Ok(core)
    }

    pub fn encoder(&self) -> &Encoder {
        &self.encoder
    }

    /// Pushed frames between two of the window's frames (1: the window's own rate).
    pub fn spacing(&self) -> usize {
        self.spacing
    }

    /// Plans `spacing` times per window frame: the ring is made again for
    /// `seq_len * spacing` frames where that changes it, and the window
    /// starts empty (the next frame fills every slot).
    pub fn set_spacing(&mut self, spacing: usize) {
        let spacing = spacing.max(1);
        if spacing != self.spacing {
            let (ring, normed, states) = Ring::empty(&self.config, spacing, self.input.width(), (self.kind, self.device));
            (self.ring, self.normed, self.states, self.spacing) = (ring, normed, states, spacing);
        }
        (self.newest, self.pushed) = (0, 0);
    }

    /// Slots in the ring.
    fn slots(&self) -> usize {
        self.config.seq_len as usize * self.spacing
    }

    /// The window's slots, oldest first: every `spacing`-th slot back from
    /// the newest. Slots not yet written hold the first frame (a short
    /// window is padded at the front with its first frame and state).
    fn window_slots(&self) -> Vec<usize> {
        let (n, m) = (self.config.seq_len as usize, self.slots());
        (0..n).map(|j| (self.newest + m - (n - 1 - j) * self.spacing) % m).collect()
    }

    fn window_index(&self) -> Tensor {
        let v: Vec<i64> = self.window_slots().into_iter().map(|s| s as i64).collect();
        Tensor::from_slice(&v).to_device(self.device)
    }

    /// A new goal: the goal image's tokens [P, d], or its CLS tokens [d]
    /// alone (refused by a `goal_patches` head). A goal-patches head's window
    /// is rebuilt with the new goal's term: its frames stay. `target`: the
    /// target it shows, for a `goal_target` head (None: the image alone).
    pub fn set_goal(&mut self, goal: &Tensor, target: Option<Target>) -> Result<()> {
        let _g = tch::no_grad_guard();
        let c = &self.config;
        let all = goal.dim() == 2 && goal.size() == [c.tokens, c.dim];
        if c.goal_patches && !all {
            return Err(PolicyError::Input(format!("a goal-patches policy reads the goal image's every token [{}, {}]; given {:?}", c.tokens, c.dim, goal.size())));
        }
        let goal = goal.to_device(self.device).to_kind(self.kind);
        let cls = if all { goal.get(0).reshape([1, -1]) } else { goal.reshape([1, -1]) };
        self.goal_cls = match target {
            Some(t) => head::with_target(&self.params, &cls, &Tensor::from_slice(&[t.index() as i64])),
            None => cls,
        };
        if c.goal_patches {
            self.patch_term = head::goal_patch_term(&self.params, &goal);
            if self.pushed > 0 {
                self.rebuild_ring();
            }
        }
        self.refresh_goal();
        Ok(())
    }

    /// Every slot of the ring again from its normalised frame tokens and
    /// the goal's term (a goal-patches head's new goal).
    fn rebuild_ring(&mut self) {
        let (Some(normed), Some(term)) = (&self.normed, &self.patch_term) else { return };
        let c = self.dec.frame(&(normed + term.unsqueeze(0)));
        let (p, h) = (self.config.tokens, self.config.heads);
        let (slots, hd) = (self.slots() as i64, self.config.dim / h);
        self.ring.fe.copy_(&self.dec.ec.matmul(&c.fc.transpose(-1, -2)));
        self.ring.fc2.copy_(&c.fc2);
        self.ring.ak.copy_(&c.ak.reshape([slots, p, h, hd]).permute([2, 0, 1, 3]));
        self.ring.av.copy_(&c.av.reshape([slots, p, h, hd]).permute([2, 0, 1, 3]));
    }

    /// The goal the head reads, and its query term, from the goal image
    /// (and, for a `goal_relative` head, the newest frame).
    fn refresh_goal(&mut self) {
        let _g = tch::no_grad_guard();
        self.goal = match (&self.newest_cls, self.config.goal_relative) {
            (Some(now), true) => head::relative_goal(&self.goal_cls, now),
            _ => self.goal_cls.shallow_clone(),
        };
        self.goal_term = if self.variant == Variant::NoGoal { None } else { head::goal_query_term(&self.params, Some(&self.goal)) };
    }

    /// Adds one frame's tokens [P, d] and its tick's state. A positions
    /// policy given a tick without positions refuses it and keeps its window.
    pub fn push_tokens(&mut self, tokens: &Tensor, state: TickState) -> Result<()> {
        let z = self.input.row(&state).map_err(|e| PolicyError::Input(e.into()))?;
        let _g = tch::no_grad_guard();
        let tokens = tokens.to_device(self.device).to_kind(self.kind);
        // A relative-goal head's goal moves with the newest frame's raw CLS tokens.
        let newest_cls = self.config.goal_relative.then(|| tokens.get(0).reshape([1, -1]));
        let tokens = if self.variant == Variant::NoVision { tokens.zeros_like() } else { head::frame_tokens(&self.params, &tokens) };
        let with_goal = match &self.patch_term {
            Some(term) => &tokens + term,
            None => tokens.shallow_clone(),
        };
        let c = self.dec.frame(&with_goal);
        // The first frame fills every slot (a short window is padded at the
        // front with its first frame and state). Later frames go to the
        // slot after the newest, over the oldest.
        let m = self.slots();
        let slots: Vec<usize> = if self.pushed == 0 { (0..m).collect() } else { vec![(self.newest + 1) % m] };
        let (p, h) = (self.config.tokens, self.config.heads);
        let hd = self.config.dim / h;
        let (ak, av) = (c.ak.reshape([p, h, hd]).transpose(0, 1), c.av.reshape([p, h, hd]).transpose(0, 1));
        let fe = self.dec.ec.matmul(&c.fc.tr()); // [N, P]
        for &s in &slots {
            let s64 = s as i64;
            self.ring.fe.get(s64).copy_(&fe);
            self.ring.fc2.get(s64).copy_(&c.fc2);
            self.ring.ak.select(1, s64).copy_(&ak);
            self.ring.av.select(1, s64).copy_(&av);
            if let Some(normed) = &self.normed {
                normed.get(s64).copy_(&tokens);
            }
            self.states[s * z.len()..(s + 1) * z.len()].copy_from_slice(&z);
        }
        self.newest = if self.pushed == 0 { 0 } else { slots[0] };
        self.pushed += 1;
        if newest_cls.is_some() {
            self.newest_cls = newest_cls;
            self.refresh_goal();
        }
        Ok(())
    }

    /// Encodes frames (oldest first) and adds them with their states.
    pub fn push_frames(&mut self, frames: &[(&Frame, TickState)]) -> Result<()> {
        if frames.is_empty() {
            return Ok(());
        }
        let side = self.encoder.config.image;
        let xs: Vec<Tensor> = frames.iter().map(|(f, _)| preprocess(&f.to_image(), side)).collect();
        let tokens = self.encoder.forward(&Tensor::stack(&xs, 0))?;
        for (i, (_, s)) in frames.iter().enumerate() {
            self.push_tokens(&tokens.get(i as i64), *s)?;
        }
        Ok(())
    }

    /// The fused states [1, N, d] in window order, from the cached parts.
    ///
    /// Keys and values are never formed: with K_j = (A_j + B_pj) s_j + c and
    /// s_j the per-token factor, q.K_j = s_j (q.A_j + q.B_pj) + q.c, and
    /// sum_j a_j V_j = (a*s) A^v + (per-frame sums of a*s) B^v + c^v. The
    /// term q.c is the same for every key of a query, so softmax drops it.
    /// Queries go in causal blocks: block [t0, t1) reads frames 0..t1 only.
    ///
    /// On the CPU in f32 the attention is `fast::attend`'s kernel, which
    /// reads each frame once for all the queries that see it; elsewhere
    /// (CUDA, or the head in another precision), libtorch's causal blocks.
    pub fn fused(&self) -> Result<Tensor> {
        if self.device == Device::Cpu && self.kind == Kind::Float { self.fused_on_kernel() } else { self.fused_with_block(QUERY_BLOCK) }
    }

    /// The window's per-token LayerNorm factor 1/sigma [n, P], from the
    /// cached dots: the frame at position j against position j's embedding.
    fn window_inv(&self) -> Tensor {
        let c = &self.config;
        let idx = self.window_index();
        let fc2 = self.ring.fc2.index_select(0, &idx);
        // Frame idx[j]'s dots with position j's embedding, gathered alone.
        let positions = Tensor::arange(c.seq_len, (Kind::Int64, self.device));
        let dot = self.ring.fe.index(&[Some(idx), Some(positions)]); // [n, P]
        ((fc2 + dot * 2.0 + self.dec.ec2.unsqueeze(-1)) / c.dim as f64 + head::HEAD_LN_EPS).rsqrt()
    }

    /// The window's z-scored states [1, n, width] and its scaled queries [1, n, d].
    fn window_queries(&self) -> Tensor {
        let c = &self.config;
        let n = c.seq_len;
        let width = self.input.width();
        let window: Vec<f32> = self.window_slots().into_iter().flat_map(|s| self.states[s * width..(s + 1) * width].iter().copied()).collect();
        let st = Tensor::from_slice(&window).reshape([1, n, width as i64]).to_device(self.device).to_kind(self.kind);
        let w = self.params.xattn.in_w.chunk(3, 0);
        let b = self.params.xattn.in_b.chunk(3, 0);
        head::queries_with(&self.params, &st, self.goal_term.as_ref()).linear(&w[0], Some(&b[0])) * (1.0 / ((c.dim / c.heads) as f64).sqrt())
    }

    /// `fused` through the CPU kernel.
    fn fused_on_kernel(&self) -> Result<Tensor> {
        if self.pushed == 0 {
            return Err(PolicyError::Input("no frame yet".into()));
        }
        let _g = tch::no_grad_guard();
        let c = &self.config;
        let (n, d) = (c.seq_len, c.dim);
        let (inv, q) = (self.window_inv().contiguous(), self.window_queries().contiguous());
        fn slice(t: &Tensor) -> Result<&[f32]> {
            super::kernel::f32_slice(t).ok_or_else(|| PolicyError::Input("the engine's cache is not contiguous f32 on the CPU".into()))
        }
        let threads = tch::get_num_threads().max(1) as usize;
        let mut guard = self.scratch.lock().map_err(|_| PolicyError::Input("the engine's attention buffers were poisoned by a failed step".into()))?;
        let (scratch, idx) = &mut *guard;
        idx.clear();
        idx.extend(self.window_slots());
        let x = super::kernel::Inputs {
            b: 1,
            n: n as usize,
            p: c.tokens as usize,
            d: d as usize,
            heads: c.heads as usize,
            f: self.slots(),
            q: slice(&q)?,
            ak: slice(&self.ring.ak)?,
            av: slice(&self.ring.av)?,
            bk: slice(&self.dec.bk)?,
            bv: slice(&self.dec.bv)?,
            inv: slice(&inv)?,
            idx,
        };
        let out = super::fast::attend(&x, threads, scratch).map_err(PolicyError::Input)?;
        let o = Tensor::from_slice(out).reshape([1, n, d]) + &self.dec.cv;
        let o = o.linear(&self.params.xattn.out_w, Some(&self.params.xattn.out_b));
        Ok(head::ln(&o, &self.params.ln_x))
    }

    /// `fused` with queries in blocks of `block` (the window's length: one
    /// block, every score computed and the later half masked).
    pub fn fused_with_block(&self, block: i64) -> Result<Tensor> {
        let block = block.max(1);
        if self.pushed == 0 {
            return Err(PolicyError::Input("no frame yet".into()));
        }
        let _g = tch::no_grad_guard();
        let c = &self.config;
        let (n, p, d, h) = (c.seq_len, c.tokens, c.dim, c.heads);
        let hd = d / h;
        let idx = self.window_index();
        let dec = &self.dec;
        // The window, oldest first, gathered from the ring.
        let ak = self.ring.ak.index_select(1, &idx).reshape([h, n * p, hd]);
        let av = self.ring.av.index_select(1, &idx).reshape([h, n * p, hd]);
        // The per-token factor 1/sigma for every token at its position.
        let inv = self.window_inv(); // [n, P]
        // Scaled queries, per head [h, n, hd].
        let q = self.window_queries().reshape([n, h, hd]).transpose(0, 1);
        let per_head = |t: &Tensor| t.reshape([n, h, hd]).transpose(0, 1); // [h, n, hd]
        let (bk, bv) = (per_head(&dec.bk), per_head(&dec.bv));
        let s2 = q.matmul(&bk.transpose(1, 2)); // [h, n(queries), n(frames)]
        let mut outs = Vec::new();
        let mut t0 = 0;
        while t0 < n {
            let m = block.min(n - t0);
            let f = t0 + m; // frames this block may see
            let qb = q.narrow(1, t0, m);
            let inv_b = inv.narrow(0, 0, f).reshape([1, 1, f, p]);
            let mut scores = qb.matmul(&ak.narrow(1, 0, f * p).transpose(1, 2)).reshape([h, m, f, p]);
            let _ = scores.g_add_(&s2.narrow(1, t0, m).narrow(2, 0, f).unsqueeze(-1));
            let _ = scores.g_mul_(&inv_b);
            // Within the block's own frames, query t0+i sees frames <= t0+i.
            let later = Tensor::ones([m, m], (Kind::Bool, self.device)).triu(1).reshape([1, m, m, 1]);
            let _ = scores.narrow(2, t0, m).masked_fill_(&later, f64::NEG_INFINITY);
            let mut a = scores.reshape([h, m, f * p]).softmax(-1, scores.kind()).reshape([h, m, f, p]);
            let _ = a.g_mul_(&inv_b); // a * s
            let o1 = a.reshape([h, m, f * p]).matmul(&av.narrow(1, 0, f * p));
            let o2 = a.sum_dim_intlist(-1, false, a.kind()).matmul(&bv.narrow(1, 0, f));
            outs.push(o1 + o2);
            t0 = f;
        }
        let o = Tensor::cat(&outs, 1) + dec.cv.reshape([h, 1, hd]);
        let o = o.transpose(0, 1).reshape([1, n, d]).linear(&self.params.xattn.out_w, Some(&self.params.xattn.out_b));
        Ok(head::ln(&o, &self.params.ln_x))
    }

    /// The head's answer on the window: the next state (raw units), first.
    pub fn predict(&self) -> Result<JoystickState> {
        Self::first_of(self.plan_with(None)?)
    }

    /// `predict` with libtorch's causal blocks of `block` queries,
    /// whatever the device (`bench policy` sets them beside the kernel).
    pub fn predict_with_block(&self, block: i64) -> Result<JoystickState> {
        Self::first_of(self.plan_with(Some(block))?)
    }

    fn first_of(plan: Vec<JoystickState>) -> Result<JoystickState> {
        plan.first().copied().ok_or_else(|| PolicyError::Input("the head answered no command".into()))
    }

    /// The head's K commands (3 numbers each) on the window: through
    /// `fused`, or libtorch's blocks of `block` queries.
    fn answer(&self, block: Option<i64>) -> Result<Vec<f32>> {
        let _g = tch::no_grad_guard();
        let h = match block {
            None => self.fused()?,
            Some(b) => self.fused_with_block(b)?,
        };
        let y = if self.variant == Variant::NoGoal { head::after_fusion_no_goal(&self.params, &h, false) } else { head::after_fusion(&self.params, &h, &self.goal, false) };
        Ok(Vec::<f32>::try_from(y.reshape([-1]).to_device(Device::Cpu))?)
    }

    /// The head's plan on the window: its K commands for the K ticks after
    /// the newest frame (raw units), the first the next tick's. The loop
    /// takes the entry for each tick (`control::plan`).
    pub fn plan(&self) -> Result<Vec<JoystickState>> {
        self.plan_with(None)
    }

    fn plan_with(&self, block: Option<i64>) -> Result<Vec<JoystickState>> {
        let v = self.answer(block)?;
        Ok(v.chunks_exact(3).map(|c| JoystickState { translation: c[0], rotation: c[1], knob: c[2] }).collect())
    }
}

/// Every how many loop ticks a policy whose window runs at `policy_fps`
/// sees a frame (its `fps`: 30 sees every frame of a 30 Hz loop, 10 every third).
pub fn frame_step(policy_fps: f64, loop_fps: f64) -> std::result::Result<u64, String> {
    let ratio = loop_fps / policy_fps;
    let step = ratio.round();
    if !(ratio.is_finite() && step >= 1.0 && (ratio - step).abs() < 1e-6) {
        return Err(format!("the policy's window runs at {policy_fps} fps and the loop at {loop_fps} fps: the loop's rate must be a whole multiple of the window's (train with --window-fps of {loop_fps} divided by a whole number)"));
    }
    Ok(step as u64)
}

/// How often a policy plans.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PlanRate {
    /// At the window's own frames (every `frame_step`-th tick).
    Window,
    /// This many plans a second (`[runtime] plan_hz`, `--plan-hz`).
    Hz(f64),
    /// As often as the engine's step, measured at load, keeps up (`budget_spacing`).
    Budget,
}

impl PlanRate {
    /// A checkpoint's `[runtime] plan_hz`, else `absent`.
    pub fn of(plan_hz: Option<f64>, absent: PlanRate) -> PlanRate {
        plan_hz.map_or(absent, PlanRate::Hz)
    }
}

/// Plans per window frame (the engine's spacing) for plans at `hz` with a
/// window at `policy_fps` in a loop at `loop_fps`: a whole multiple of the
/// window's rate that divides the loop's, so that plans come at whole ticks.
pub fn spacing_for(hz: f64, policy_fps: f64, loop_fps: f64) -> std::result::Result<usize, String> {
    let step = frame_step(policy_fps, loop_fps)?;
    let k = hz / policy_fps;
    if k.is_finite() && k >= 1.0 - 1e-6 && (k - k.round()).abs() < 1e-6 && step.is_multiple_of(k.round() as u64) {
        return Ok(k.round() as usize);
    }
    let allowed: Vec<String> = (1..=step).filter(|d| step.is_multiple_of(*d)).map(|d| format!("{}", d as f64 * policy_fps)).collect();
    Err(format!("plans at {hz} Hz do not fit a window at {policy_fps} fps in a {loop_fps} Hz loop: plans a second must be one of {} (a whole multiple of the window's rate that divides the loop's)", allowed.join(", ")))
}

/// The most plans per window frame that a step of `step_ms` keeps up with
/// (a plan's interval at least `BUDGET_HEADROOM` steps), at least 1.
pub fn budget_spacing(step_ms: f64, frame_step: u64, loop_fps: f64) -> usize {
    let tick_ms = 1e3 / loop_fps.max(1e-9);
    (1..=frame_step.max(1)).rev().filter(|k| frame_step.is_multiple_of(*k)).find(|k| (frame_step / k) as f64 * tick_ms >= BUDGET_HEADROOM * step_ms).unwrap_or(1) as usize
}

/// A plan's interval over the step the budget allows: the margin for the
/// simulator, the camera and a step slower than the one measured at load.
pub const BUDGET_HEADROOM: f64 = 1.3;

/// The plain form's mask, re-exported for the benchmark.
pub fn plain_mask(n: i64, p: i64) -> Tensor {
    causal_frames_mask(n, p, Device::Cpu)
}

/// The worker's answer to a frame (the loop turns it into its `Proposal`
/// for the ticks after it).
#[derive(Clone, Debug, PartialEq)]
pub struct Answer {
    /// The tick of the newest frame it saw.
    pub tick: u64,
    /// The commands for the ticks after that frame (one for a horizon-1 head).
    pub plan: Vec<JoystickState>,
    /// From receiving that frame to the answer.
    pub latency: Duration,
    /// Frames encoded for this answer (more than 1 when the worker fell behind).
    pub frames_encoded: usize,
}

impl Answer {
    /// The command for the tick after the frame.
    pub fn first(&self) -> JoystickState {
        self.plan.first().copied().unwrap_or(JoystickState::ZERO)
    }
}

enum Input {
    Tick { tick: u64, frame: Frame, state: TickState, at: Instant },
    Goal(Frame, Option<Target>),
}

/// Sees a camera frame, with the goal image beside it, as the head's
/// frame tokens [P, d]: a trained perception (`learn::perception`) in front
/// of a head trained on its cached tokens (`[encoder] seen_by`). The engine
/// knows only this; the loader gives it one.
pub trait Seer: Send {
    fn see(&self, frame: &Frame, goal: &Frame, tokens: i64, dim: i64) -> std::result::Result<Vec<f32>, String>;
}

/// What turns a frame into the head's tokens in the worker: the policy's
/// own encoder, or a seer with the goal image it reads beside each frame.
enum Eyes {
    Own,
    Seer { seer: Box<dyn Seer>, goal: Frame, shape: (i64, i64) },
}

impl Eyes {
    /// The goal's tokens [P, d] as the head reads them (a new goal image is kept for the seer).
    fn goal_tokens(&mut self, core: &EngineCore, goal: &Frame) -> Result<Tensor> {
        match self {
            Eyes::Own => Ok(core.encoder().encode_images(&[goal.to_image()])?.get(0)),
            Eyes::Seer { seer, goal: kept, shape } => {
                *kept = goal.clone();
                seen_tensor(seer.as_ref(), goal, goal, *shape)
            }
        }
    }

    fn push(&self, core: &mut EngineCore, frames: &[(&Frame, TickState)]) -> Result<()> {
        match self {
            Eyes::Own => core.push_frames(frames),
            Eyes::Seer { seer, goal, shape } => {
                for (f, s) in frames {
                    core.push_tokens(&seen_tensor(seer.as_ref(), f, goal, *shape)?, *s)?;
                }
                Ok(())
            }
        }
    }
}

/// Tokens [P, d] as a feature cache keeps them (through f16), so a head
/// reads in a run what it was trained on.
pub fn as_cached(v: &[f32], (p, d): (i64, i64)) -> Tensor {
    Tensor::from_slice(v).reshape([p, d]).to_kind(Kind::Half).to_kind(Kind::Float)
}

/// A seer's tokens of `frame` as the cache kept them [P, d].
fn seen_tensor(seer: &dyn Seer, frame: &Frame, goal: &Frame, (p, d): (i64, i64)) -> Result<Tensor> {
    let v = seer.see(frame, goal, p, d).map_err(PolicyError::Input)?;
    Ok(as_cached(&v, (p, d)))
}

/// The policy worker thread.
pub struct PolicyEngine {
    // The channel closes before the worker is joined (fields drop in order).
    tx: Option<Sender<Input>>,
    rx: Receiver<Result<Answer>>,
    _worker: crate::worker::Worker,
    pub precision: Precision,
    pub note: Option<String>,
    /// Frames in the head's window (its `seq_len`).
    pub window: usize,
    /// The window's frame rate (policy.toml's `fps`).
    pub fps: f64,
    /// Plans per window frame: the loop submits `spacing` frames per
    /// window frame, and each is planned on (`EngineCore::spacing`).
    pub spacing: usize,
    /// The step measured at load, where the budget chose the spacing (ms).
    pub step_ms: Option<f64>,
}

/// Where the engine runs, in what arithmetic, and how often it plans in a
/// loop at `loop_fps`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EngineSettings {
    pub device: Device,
    pub precision: Precision,
    pub plan: PlanRate,
    pub loop_fps: f64,
}

impl EngineSettings {
    /// Plans at the window's own frames, in a loop at the window's rate.
    pub fn window_rate(device: Device, precision: Precision) -> EngineSettings {
        EngineSettings { device, precision, plan: PlanRate::Window, loop_fps: f64::NAN }
    }
}

/// The engine's step as the budget counts it (ms): one new frame seen and
/// one plan, the median of three after one to warm up. The window is left
/// dirty; `set_spacing` empties it.
fn measure_step(eyes: &Eyes, core: &mut EngineCore, frame: &Frame) -> Result<f64> {
    let state = TickState::new(JoystickState::ZERO, crate::rig::AxisPositions::default());
    let mut ms = Vec::new();
    for _ in 0..4 {
        let t = Instant::now();
        eyes.push(core, &[(frame, state)])?;
        core.plan()?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(crate::stats::median(&ms[1..]))
}

impl PolicyEngine {
    /// Starts the worker: `policy` moves to it; `goal` is the goal image,
    /// of `target` where that is known (a `goal_target` head reads it).
    pub fn spawn(policy: Policy, goal: &Frame, target: Option<Target>, device: Device, want: Precision) -> Result<PolicyEngine> {
        Self::spawn_with(policy, None, goal, target, EngineSettings::window_rate(device, want))
    }

    /// As `spawn`, with `seer` in front of the head (a policy whose frame
    /// tokens a trained perception gives; `[encoder] seen_by`), planning
    /// as `settings` say (the budget measures the step here, at load).
    pub fn spawn_with(policy: Policy, seer: Option<Box<dyn Seer>>, goal: &Frame, target: Option<Target>, settings: EngineSettings) -> Result<PolicyEngine> {
        let (device, want) = (settings.device, settings.precision);
        let (precision, note) = choose_precision(want, device);
        let window = policy.head.config.seq_len.max(1) as usize;
        let fps = policy.toml.fps;
        let shape = (policy.encoder.config.tokens(), policy.encoder.config.dim);
        let (mut eyes, goal_tokens) = match seer {
            None => (Eyes::Own, policy.encoder.encode_images(&[goal.to_image()])?.get(0)),
            Some(seer) => {
                let t = seen_tensor(seer.as_ref(), goal, goal, shape)?;
                (Eyes::Seer { seer, goal: goal.clone(), shape }, t)
            }
        };
        let mut core = EngineCore::new(&policy, &goal_tokens, target, device, precision)?;
        drop(policy);
        let (spacing, step_ms) = match settings.plan {
            PlanRate::Window => (1, None),
            PlanRate::Hz(hz) => (spacing_for(hz, fps, settings.loop_fps).map_err(PolicyError::Input)?, None),
            PlanRate::Budget => {
                let ms = measure_step(&eyes, &mut core, goal)?;
                let step = frame_step(fps, settings.loop_fps).map_err(PolicyError::Input)?;
                (budget_spacing(ms, step, settings.loop_fps), Some(ms))
            }
        };
        core.set_spacing(spacing);
        let (tx, in_rx) = mpsc::channel::<Input>();
        let (out_tx, rx) = mpsc::channel();
        let worker = crate::worker::Worker::spawn("policy", move |_| {
            while let Ok(first) = in_rx.recv() {
                // Take everything waiting: every frame is encoded (the ring
                // must hold consecutive frames), the head runs once.
                let mut batch = vec![first];
                loop {
                    match in_rx.try_recv() {
                        Ok(i) => batch.push(i),
                        Err(TryRecvError::Empty) => break,
                        Err(TryRecvError::Disconnected) => return,
                    }
                }
                let mut ticks = Vec::new();
                for i in batch {
                    match i {
                        Input::Goal(f, target) => {
                            if let Err(e) = eyes.goal_tokens(&core, &f).and_then(|t| core.set_goal(&t, target)) {
                                let _ = out_tx.send(Err(e));
                            }
                        }
                        Input::Tick { tick, frame, state, at } => ticks.push((tick, frame, state, at)),
                    }
                }
                let Some(&(tick, _, _, at)) = ticks.last() else { continue };
                let pairs: Vec<(&Frame, TickState)> = ticks.iter().map(|(_, f, s, _)| (f, *s)).collect();
                let r = eyes.push(&mut core, &pairs).and_then(|()| core.plan()).map(|plan| Answer { tick, plan, latency: at.elapsed(), frames_encoded: pairs.len() });
                if out_tx.send(r).is_err() {
                    return;
                }
            }
        })
        .map_err(|e| PolicyError::Input(format!("cannot start the policy thread: {e}")))?;
        Ok(PolicyEngine { tx: Some(tx), rx, _worker: worker, precision, note, window, fps, spacing, step_ms })
    }

    /// Feeds one tick (never blocks).
    pub fn submit(&self, tick: u64, frame: Frame, state: TickState) -> Result<()> {
        let tx = self.tx.as_ref().ok_or(PolicyError::WorkerGone)?;
        tx.send(Input::Tick { tick, frame, state, at: Instant::now() }).map_err(|_| PolicyError::WorkerGone)
    }

    /// A new goal image, of `target` where that is known.
    pub fn set_goal(&self, goal: Frame, target: Option<Target>) -> Result<()> {
        let tx = self.tx.as_ref().ok_or(PolicyError::WorkerGone)?;
        tx.send(Input::Goal(goal, target)).map_err(|_| PolicyError::WorkerGone)
    }

    /// The newest answer, if one came since the last call (never blocks).
    pub fn latest(&self) -> Option<Result<Answer>> {
        self.rx.try_iter().last()
    }

    /// Waits for the next answer.
    pub fn recv_timeout(&self, d: Duration) -> Option<Result<Answer>> {
        self.rx.recv_timeout(d).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::checkpoint::StateStats;
    use crate::policy::encoder::{EncoderConfig, EncoderSource};

    fn small() -> Policy {
        small_with(HeadConfig::small())
    }

    fn small_with(config: HeadConfig) -> Policy {
        tch::manual_seed(5);
        let p = Policy::new("small", config, EncoderSource::Synthetic { seed: 2, config: EncoderConfig::TINY }, Device::Cpu).unwrap();
        // Away from initial values so LayerNorm and embeddings matter.
        let _g = tch::no_grad_guard();
        for (n, v) in p.head.vs.variables() {
            if n.starts_with("ln_") || n.starts_with("pos_") || n.starts_with("goal_proj") || n.starts_with("depth_wave_proj") {
                let mut v = v;
                v.copy_(&(v.randn_like() * 0.5 + 0.5));
            }
        }
        p
    }

    #[test]
    fn the_plan_is_the_heads_k_commands_the_first_the_prediction() {
        let p = small_with(HeadConfig { horizon: 3, ..HeadConfig::small() });
        let goal = Tensor::randn([32], (Kind::Float, Device::Cpu));
        let mut core = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        core.push_tokens(&Tensor::randn([17, 32], (Kind::Float, Device::Cpu)), JoystickState::new(0.1, 0.0, 0.0).into()).unwrap();
        let plan = core.plan().unwrap();
        assert_eq!(plan.len(), 3);
        assert_eq!(plan[0], core.predict().unwrap());
        assert_ne!(plan[0], plan[2], "later ticks are planned, not copied");
    }

    #[test]
    fn engine_equals_the_plain_forward_on_the_same_window() {
        engine_equals_the_plain_forward(false);
    }

    #[test]
    fn a_positions_engine_equals_the_plain_forward_and_refuses_a_tick_without_positions() {
        engine_equals_the_plain_forward(true);
        let mut p = small_with(HeadConfig { positions: true, ..HeadConfig::small() });
        p.toml.position_stats = Some(StateStats { mean: [100.0, 0.0, 0.0], std: [50.0, 30.0, 40.0] });
        let goal = Tensor::randn([32], (Kind::Float, Device::Cpu));
        let mut core = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        let t = Tensor::randn([17, 32], (Kind::Float, Device::Cpu));
        let e = core.push_tokens(&t, JoystickState::new(0.5, 0.0, 0.0).into()).err().unwrap().to_string();
        assert!(e.contains("axis positions"), "{e}");
        assert!(core.predict().is_err(), "the refused tick left the window empty");
        // The positions move the answer: the head reads them.
        let at = |mm: f64| TickState::new(JoystickState::new(0.5, 0.0, 0.0), crate::rig::AxisPositions { translation_mm: mm, rotation_deg: 10.0, knob_deg: -5.0 });
        core.push_tokens(&t, at(50.0)).unwrap();
        let near = core.predict().unwrap();
        let mut far = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        far.push_tokens(&t, at(250.0)).unwrap();
        assert_ne!(near, far.predict().unwrap());
    }

    #[test]
    fn a_goal_skip_engine_equals_the_plain_forward_and_reads_the_goal() {
        engine_equals_the_plain_forward_with(HeadConfig { goal_skip: true, ..HeadConfig::small() });
        let p = small_with(HeadConfig { goal_skip: true, ..HeadConfig::small() });
        assert_eq!(p.head.vs.variables()["head.0.weight"].size(), vec![64, 64], "the first layer reads fusion and goal");
        let t = Tensor::randn([17, 32], (Kind::Float, Device::Cpu));
        let answer = |goal: &Tensor| {
            let mut core = EngineCore::new(&p, goal, None, Device::Cpu, Precision::F32).unwrap();
            core.push_tokens(&t, JoystickState::new(0.2, 0.0, 0.1).into()).unwrap();
            core.predict().unwrap()
        };
        assert_ne!(answer(&Tensor::randn([32], (Kind::Float, Device::Cpu))), answer(&Tensor::randn([32], (Kind::Float, Device::Cpu))));
    }

    #[test]
    fn a_goal_query_engine_equals_the_plain_forward_and_its_queries_read_the_goal() {
        let config = HeadConfig { goal_query: true, positions: true, ..HeadConfig::small() };
        engine_equals_the_plain_forward_with(config.clone());
        let p = small_with(config);
        assert_eq!(p.head.vs.variables()["goal_proj.weight"].size(), vec![32, 32]);
        // The fused states (before the gate) depend on the goal.
        let t = Tensor::randn([17, 32], (Kind::Float, Device::Cpu));
        let fused = |goal: &Tensor| {
            let mut core = EngineCore::new(&p, goal, None, Device::Cpu, Precision::F32).unwrap();
            let s = TickState::new(JoystickState::new(0.2, 0.0, 0.1), crate::rig::AxisPositions { translation_mm: 5.0, rotation_deg: 0.0, knob_deg: 0.0 });
            core.push_tokens(&t, s).unwrap();
            core.fused().unwrap()
        };
        let d = (fused(&Tensor::randn([32], (Kind::Float, Device::Cpu))) - fused(&Tensor::randn([32], (Kind::Float, Device::Cpu)))).abs().max().double_value(&[]);
        assert!(d > 1e-3, "the goal moved the fused states by {d}");
        // A fresh goal-query head starts with a zero projection: the paper's queries.
        let fresh = Policy::new("small", HeadConfig { goal_query: true, ..HeadConfig::small() }, EncoderSource::Synthetic { seed: 2, config: EncoderConfig::TINY }, Device::Cpu).unwrap();
        assert_eq!(fresh.head.vs.variables()["goal_proj.weight"].abs().sum(Kind::Float).double_value(&[]), 0.0);
    }

    #[test]
    fn a_depth_waves_engine_equals_the_plain_forward() {
        // The projection randomised (`small_with`), so the waves move the answer.
        engine_equals_the_plain_forward_with(HeadConfig { positions: true, depth_waves: 6, ..HeadConfig::small() });
    }

    fn engine_equals_the_plain_forward(positions: bool) {
        engine_equals_the_plain_forward_with(HeadConfig { positions, ..HeadConfig::small() });
    }

    #[test]
    fn a_relative_goal_engine_equals_the_plain_forward_and_reads_the_newest_frame() {
        let config = HeadConfig { goal_query: true, goal_relative: true, ..HeadConfig::small() };
        engine_equals_the_plain_forward_with(config.clone());
        // The same goal and history, a different newest frame: a relative
        // head's goal moved with it, so its answer does too.
        let p = small_with(config);
        let goal = Tensor::randn([32], (Kind::Float, Device::Cpu));
        let s = TickState::new(JoystickState::new(0.2, 0.0, 0.1), crate::rig::AxisPositions::default());
        let history = Tensor::randn([17, 32], (Kind::Float, Device::Cpu));
        let answer = |newest: &Tensor| {
            let mut core = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
            core.push_tokens(&history, s).unwrap();
            core.push_tokens(newest, s).unwrap();
            (core.goal.shallow_clone(), core.predict().unwrap())
        };
        let newest = Tensor::randn([17, 32], (Kind::Float, Device::Cpu));
        let (g, a) = answer(&newest);
        assert!(g.allclose(&(goal.reshape([1, -1]) - newest.get(0).reshape([1, -1])), 1e-6, 1e-6, false), "the goal less the newest frame's CLS");
        let (_, b) = answer(&(&newest + 1.0));
        assert_ne!(a, b);
    }

    #[test]
    fn a_goal_patches_engine_equals_the_plain_forward_and_rebuilds_its_window_for_a_new_goal() {
        let mut p = small_with(HeadConfig { goal_patches: true, goal_query: true, positions: true, ..HeadConfig::small() });
        {
            // A trained projection, not its zero start.
            let _g = tch::no_grad_guard();
            for (n, mut v) in p.head.vs.variables() {
                if n.starts_with("goal_patch_proj") {
                    v.copy_(&(v.randn_like() * 0.3));
                }
            }
        }
        let fs = head::FrameStats { mean: Tensor::randn([17, 32], (Kind::Float, Device::Cpu)) * 0.5, std: Tensor::rand([17, 32], (Kind::Float, Device::Cpu)) + 0.5 };
        p.set_frame_stats(Some(&fs)).unwrap();
        let (goal_a, goal_b) = (Tensor::randn([17, 32], (Kind::Float, Device::Cpu)), Tensor::randn([17, 32], (Kind::Float, Device::Cpu)));
        let mut core = EngineCore::new(&p, &goal_a, None, Device::Cpu, Precision::F32).unwrap();
        let n = p.head.config.seq_len as usize;
        let (mut all_t, mut all_s) = (Vec::new(), Vec::new());
        let close = |a: JoystickState, b: JoystickState| [(a.translation - b.translation).abs(), (a.rotation - b.rotation).abs(), (a.knob - b.knob).abs()].iter().all(|&x| x <= 1e-4);
        for step in 0..(n + 3) {
            let t = Tensor::randn([17, 32], (Kind::Float, Device::Cpu));
            let s = TickState::new(JoystickState::new(0.1, -0.02 * step as f32, 0.3), crate::rig::AxisPositions { translation_mm: 4.0 * step as f64, rotation_deg: 0.0, knob_deg: 10.0 });
            core.push_tokens(&t, s).unwrap();
            all_t.push(t);
            all_s.push(s);
            let lo = all_t.len().saturating_sub(n);
            let plain = p.predict_tokens(&Tensor::stack(&all_t[lo..], 0), &all_s[lo..], &goal_a).unwrap();
            assert!(close(plain, core.predict().unwrap()), "step {step}: plain {plain:?} engine {:?}", core.predict().unwrap());
        }
        // A new goal mid-window: the frames stay, each now read with the new goal's patches.
        let before = core.predict().unwrap();
        core.set_goal(&goal_b, None).unwrap();
        let lo = all_t.len() - n;
        let plain = p.predict_tokens(&Tensor::stack(&all_t[lo..], 0), &all_s[lo..], &goal_b).unwrap();
        let after = core.predict().unwrap();
        assert!(close(plain, after), "after the new goal: plain {plain:?} engine {after:?}");
        assert_ne!(before, after);
        // Its goal's CLS alone is not enough for it, and it says so.
        let e = EngineCore::new(&p, &goal_a.get(0), None, Device::Cpu, Precision::F32).err().unwrap().to_string();
        assert!(e.contains("every token"), "{e}");
        assert!(core.set_goal(&goal_b.get(0), None).is_err());
        // A fresh one starts at zero: the answers of the head without it.
        let fresh = small_with(HeadConfig { goal_patches: true, ..HeadConfig::small() });
        assert_eq!(fresh.head.vs.variables()["goal_patch_proj.weight"].abs().sum(Kind::Float).double_value(&[]), 0.0);
    }

    #[test]
    fn a_goal_target_engine_reads_its_goals_target_by_name_as_the_plain_forward_does() {
        let config = HeadConfig { goal_target: true, goal_query: true, positions: true, ..HeadConfig::small() };
        // A fresh head's target vectors start at zero: it answers as the image alone.
        let fresh = small_with(config.clone());
        assert_eq!(fresh.head.vs.variables()["goal_target.weight"].size(), vec![9, 32]);
        assert_eq!(fresh.head.vs.variables()["goal_target.weight"].abs().sum(Kind::Float).double_value(&[]), 0.0);
        let mut p = small_with(config);
        {
            let _g = tch::no_grad_guard();
            for (n, mut v) in p.head.vs.variables() {
                if n.starts_with("goal_target") || n.starts_with("goal_proj") {
                    v.copy_(&(v.randn_like() * 0.5));
                }
            }
        }
        // Goal statistics, so the vectors are added in their z-units.
        let stats = head::GoalStats { mean: (0..32).map(|i| i as f32 * 0.01).collect(), std: (0..32).map(|i| 0.5 + i as f32 * 0.02).collect() };
        p.set_goal_stats(Some(stats)).unwrap();
        let goal = Tensor::randn([17, 32], (Kind::Float, Device::Cpu));
        let (p3, p7) = (Target::new(3).unwrap(), Target::new(7).unwrap());
        let mut named = EngineCore::new(&p, &goal, Some(p3), Device::Cpu, Precision::F32).unwrap();
        let mut blind = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        let n = p.head.config.seq_len as usize;
        let (mut all_t, mut all_s) = (Vec::new(), Vec::new());
        let close = |a: JoystickState, b: JoystickState| [(a.translation - b.translation).abs(), (a.rotation - b.rotation).abs(), (a.knob - b.knob).abs()].iter().all(|&x| x <= 1e-4);
        for step in 0..(n + 2) {
            let t = Tensor::randn([17, 32], (Kind::Float, Device::Cpu));
            let s = TickState::new(JoystickState::new(0.2, 0.01 * step as f32, -0.1), crate::rig::AxisPositions { translation_mm: 3.0 * step as f64, rotation_deg: 5.0, knob_deg: 0.0 });
            named.push_tokens(&t, s).unwrap();
            blind.push_tokens(&t, s).unwrap();
            all_t.push(t);
            all_s.push(s);
            let lo = all_t.len().saturating_sub(n);
            let window = Tensor::stack(&all_t[lo..], 0);
            let plain = p.predict_tokens_for(&window, &all_s[lo..], &goal, Some(p3)).unwrap();
            assert!(close(plain, named.predict().unwrap()), "step {step}: plain {plain:?} engine {:?}", named.predict().unwrap());
            let image_only = p.predict_tokens(&window, &all_s[lo..], &goal).unwrap();
            assert!(close(image_only, blind.predict().unwrap()), "step {step}: without a target, the image alone");
        }
        // Another target's name, the same image: another answer, as the plain forward gives.
        let before = named.predict().unwrap();
        named.set_goal(&goal, Some(p7)).unwrap();
        let lo = all_t.len() - n;
        let plain = p.predict_tokens_for(&Tensor::stack(&all_t[lo..], 0), &all_s[lo..], &goal, Some(p7)).unwrap();
        let after = named.predict().unwrap();
        assert!(close(plain, after), "P7: plain {plain:?} engine {after:?}");
        assert_ne!(before, after, "the target's name changes the answer");
    }

    fn engine_equals_the_plain_forward_with(config: HeadConfig) {
        let positions = config.positions;
        let mut p = small_with(config);
        p.toml.stats = StateStats { mean: [0.3, 0.0, 0.1], std: [0.5, 0.2, 0.4] };
        if positions {
            p.toml.position_stats = Some(StateStats { mean: [100.0, 0.0, 0.0], std: [50.0, 30.0, 40.0] });
        }
        // With the frame tokens normalised, as a trained policy has them.
        let fs = head::FrameStats { mean: Tensor::randn([17, 32], (Kind::Float, Device::Cpu)) * 0.5, std: Tensor::rand([17, 32], (Kind::Float, Device::Cpu)) + 0.5 };
        p.set_frame_stats(Some(&fs)).unwrap();
        let goal = Tensor::randn([32], (Kind::Float, Device::Cpu));
        let mut core = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        let n = p.head.config.seq_len as usize;
        let mut all_t = Vec::new();
        let mut all_s = Vec::new();
        // Past one wrap of the ring, checking short windows on the way.
        for step in 0..(n + 5) {
            let t = Tensor::randn([17, 32], (Kind::Float, Device::Cpu)) * 2.0 + 0.5;
            let command = JoystickState::new(0.1 * step as f32 % 1.0, -0.05 * step as f32, 0.3);
            let s = TickState::new(command, crate::rig::AxisPositions { translation_mm: 3.0 * step as f64, rotation_deg: -2.0 * step as f64, knob_deg: 20.0 });
            core.push_tokens(&t, s).unwrap();
            all_t.push(t);
            all_s.push(s);
            let lo = all_t.len().saturating_sub(n);
            let win = Tensor::stack(&all_t[lo..], 0);
            let plain = p.predict_tokens(&win, &all_s[lo..], &goal).unwrap();
            let fast = core.predict().unwrap();
            let d = [(plain.translation - fast.translation).abs(), (plain.rotation - fast.rotation).abs(), (plain.knob - fast.knob).abs()];
            assert!(d.iter().all(|&x| x <= 1e-4), "step {step}: plain {plain:?} engine {fast:?}");
        }
        // The fused states themselves, on the last (wrapped) window.
        let lo = all_t.len() - n;
        let win = Tensor::stack(&all_t[lo..], 0).unsqueeze(0);
        let input = p.state_input();
        let z: Vec<f32> = all_s[lo..].iter().flat_map(|s| input.row(s).unwrap()).collect();
        let st = Tensor::from_slice(&z).reshape([1, n as i64, input.width() as i64]);
        let _g = tch::no_grad_guard();
        let goal_in = match p.head.config.goal_relative {
            true => head::relative_goal(&goal.reshape([1, -1]), &all_t[all_t.len() - 1].get(0).reshape([1, -1])),
            false => goal.reshape([1, -1]),
        };
        let plain = p.head.fused(&win, &st, Some(&goal_in), false).unwrap();
        let diff = (&plain - core.fused().unwrap()).abs().max().double_value(&[]);
        assert!(diff <= 1e-4, "fused states differ by {diff}");
        // Any causal block size gives the same states (uneven last blocks too).
        for block in [1, 3, n as i64 - 1, n as i64, 4 * n as i64] {
            let diff = (&plain - core.fused_with_block(block).unwrap()).abs().max().double_value(&[]);
            assert!(diff <= 1e-4, "blocks of {block}: fused states differ by {diff}");
        }
    }

    #[test]
    fn an_engine_planning_between_window_frames_equals_the_plain_forward_on_the_window_anchored_at_the_newest() {
        // Spacing 3: every pushed frame is planned on, the window its
        // newest frame and every third before it (a short one padded with the first).
        for config in [HeadConfig::small(), HeadConfig { goal_patches: true, ..HeadConfig::small() }] {
            let p = small_with(config.clone());
            let goal = if config.goal_patches { Tensor::randn([17, 32], (Kind::Float, Device::Cpu)) } else { Tensor::randn([32], (Kind::Float, Device::Cpu)) };
            let mut core = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
            core.set_spacing(3);
            assert_eq!(core.spacing(), 3);
            let n = p.head.config.seq_len as usize;
            let (mut all_t, mut all_s) = (Vec::new(), Vec::new());
            for step in 0..(3 * n + 4) {
                let t = Tensor::randn([17, 32], (Kind::Float, Device::Cpu));
                let s: TickState = JoystickState::new(0.05 * step as f32 % 1.0, 0.1, -0.2).into();
                core.push_tokens(&t, s).unwrap();
                all_t.push(t);
                all_s.push(s);
                let newest = all_t.len() - 1;
                let picks: Vec<usize> = (0..n).rev().map(|back| newest.saturating_sub(3 * back)).collect();
                // Before the ring has filled, the positions before the first frame hold the first frame.
                let win = Tensor::stack(&picks.iter().map(|&i| all_t[i].shallow_clone()).collect::<Vec<_>>(), 0);
                let states: Vec<TickState> = picks.iter().map(|&i| all_s[i]).collect();
                let plain = p.predict_tokens(&win, &states, &goal).unwrap();
                let fast = core.predict().unwrap();
                let d = [(plain.translation - fast.translation).abs(), (plain.rotation - fast.rotation).abs(), (plain.knob - fast.knob).abs()];
                assert!(d.iter().all(|&x| x <= 1e-4), "goal patches {}, push {step}: plain {plain:?} engine {fast:?}", config.goal_patches);
                if step == 3 * n + 3 {
                    // libtorch's blocks read the same gathered window.
                    let blocks = core.predict_with_block(QUERY_BLOCK).unwrap();
                    assert!((blocks.translation - fast.translation).abs() <= 1e-4, "{blocks:?} {fast:?}");
                }
            }
        }
    }

    #[test]
    fn plan_rates_fit_whole_ticks_and_the_budget_keeps_a_margin_over_the_step() {
        // A 2.5 fps window in a 30 Hz loop: 12 ticks per window frame.
        assert_eq!(spacing_for(10.0, 2.5, 30.0), Ok(4));
        assert_eq!(spacing_for(2.5, 2.5, 30.0), Ok(1));
        assert_eq!(spacing_for(30.0, 2.5, 30.0), Ok(12));
        let e = spacing_for(12.5, 2.5, 30.0).unwrap_err();
        assert!(e.contains("2.5, 5, 7.5, 10, 15, 30"), "{e}");
        assert!(spacing_for(1.0, 2.5, 30.0).is_err(), "slower than the window's frames");
        // 33.3 ms ticks: a 60 ms step plans every third tick (100 ms >= 78 ms), not every second (67 ms).
        assert_eq!(budget_spacing(60.0, 12, 30.0), 4);
        assert_eq!(budget_spacing(20.0, 12, 30.0), 12, "a fast step plans every tick");
        assert_eq!(budget_spacing(900.0, 12, 30.0), 1, "a step slower than the window still plans at its frames");
        assert_eq!(budget_spacing(100.0, 1, 30.0), 1);
    }

    #[test]
    fn the_engine_measures_its_step_at_load_and_plans_as_often_as_it_allows() {
        let mut p = small();
        p.toml.fps = 2.5;
        let goal = Frame::new(64, 48);
        let budget = EngineSettings { plan: PlanRate::Budget, loop_fps: 30.0, ..EngineSettings::window_rate(Device::Cpu, Precision::F32) };
        let eng = PolicyEngine::spawn_with(p, None, &goal, None, budget).unwrap();
        let ms = eng.step_ms.expect("measured at load");
        assert!(ms > 0.0 && ms.is_finite(), "{ms}");
        assert_eq!(eng.spacing, budget_spacing(ms, 12, 30.0), "the budget's rule on its own measurement");
        // The window starts empty after the measurement: the first tick fills it.
        eng.submit(1, Frame::new(64, 48), JoystickState::ZERO.into()).unwrap();
        assert!(eng.recv_timeout(Duration::from_secs(10)).unwrap().is_ok());
        let mut p = small();
        p.toml.fps = 2.5;
        let fixed = EngineSettings { plan: PlanRate::Hz(10.0), ..budget };
        let eng = PolicyEngine::spawn_with(p, None, &goal, None, fixed).unwrap();
        assert_eq!((eng.spacing, eng.step_ms), (4, None));
        let mut p = small();
        p.toml.fps = 2.5;
        let e = PolicyEngine::spawn_with(p, None, &goal, None, EngineSettings { plan: PlanRate::Hz(7.0), ..budget }).err().unwrap().to_string();
        assert!(e.contains("7") && e.contains("2.5, 5, 7.5, 10, 15, 30"), "{e}");
    }

    #[test]
    fn engine_thread_answers_every_tick_with_its_latency() {
        let p = small();
        let goal = Frame::new(64, 64);
        let eng = PolicyEngine::spawn(p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        let mut answered = 0;
        for tick in 0..3 {
            eng.submit(tick, Frame::new(80, 60), JoystickState::new(0.5, 0.0, 0.0).into()).unwrap();
            let r = eng.recv_timeout(Duration::from_secs(60)).unwrap().unwrap();
            assert_eq!(r.tick, tick);
            assert!(r.first().translation.is_finite() && r.plan.len() == 1);
            answered += 1;
        }
        assert_eq!(answered, 3);
    }

    #[test]
    fn ablation_checkpoints_leave_out_what_they_were_trained_without() {
        // One set of weights, read as the full model and as a no-states checkpoint.
        let mut p = small();
        let goal = Tensor::randn([32], (Kind::Float, Device::Cpu));
        let mut b = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        let mut c = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        p.toml.training.insert("variant".into(), "no-states".into());
        let mut a = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        for step in 0..5 {
            let t = Tensor::randn([17, 32], (Kind::Float, Device::Cpu));
            let s = JoystickState::new(0.9, -0.5 + 0.2 * step as f32, 0.7);
            a.push_tokens(&t, s.into()).unwrap();
            b.push_tokens(&t, JoystickState::ZERO.into()).unwrap(); // default statistics: zero z-scores
            c.push_tokens(&t, s.into()).unwrap();
        }
        let (pa, pb, pc) = (a.predict().unwrap(), b.predict().unwrap(), c.predict().unwrap());
        assert_eq!(pa, pb);
        assert_ne!(pa, pc);
        p.toml.training.insert("variant".into(), "no-eyes".into());
        let e = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).err().unwrap().to_string();
        assert!(e.contains("no-eyes"), "{e}");
    }

    #[test]
    fn bf16_engine_stays_close_to_fp32() {
        let (precision, note) = choose_precision(Precision::Bf16, Device::Cpu);
        if precision != Precision::Bf16 {
            eprintln!("skipped: {}", note.unwrap_or_default());
            return;
        }
        let mut p = small();
        p.toml.stats = StateStats { mean: [0.3, 0.0, 0.1], std: [0.5, 0.2, 0.4] };
        let goal = Tensor::randn([32], (Kind::Float, Device::Cpu));
        let mut f32_core = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        let mut bf16_core = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::Bf16).unwrap();
        let mut worst: f32 = 0.0;
        let mut scale: f32 = 0.0;
        // Whole frames: the bf16 engine encodes in bf16 (its head stays f32 on a CPU).
        let mut frame = Frame::new(96, 80);
        for step in 0..(p.head.config.seq_len as usize + 3) {
            for (i, b) in frame.rgb.iter_mut().enumerate() {
                *b = ((i * 31 + step * 57) % 253) as u8;
            }
            let s = JoystickState::new((0.07 * step as f32).sin(), -0.02 * step as f32 % 1.0, 0.2);
            f32_core.push_frames(&[(&frame, s.into())]).unwrap();
            bf16_core.push_frames(&[(&frame, s.into())]).unwrap();
            let (a, b) = (f32_core.predict().unwrap(), bf16_core.predict().unwrap());
            assert!(b.is_finite(), "step {step}: bf16 gave {b:?}");
            for (x, y) in a.to_array().iter().zip(b.to_array()) {
                worst = worst.max((x - y).abs());
                scale = scale.max(x.abs());
            }
        }
        // bf16 keeps 8 bits of mantissa: a few parts in a hundred of the output's size.
        assert!(worst <= 0.05 * scale.max(0.1), "bf16 differs from fp32 by {worst} (outputs up to {scale})");
    }

    #[test]
    fn a_window_at_a_divisor_of_the_loops_rate_steps_over_frames_and_another_is_refused() {
        assert_eq!(frame_step(30.0, 30.0), Ok(1));
        assert_eq!(frame_step(10.0, 30.0), Ok(3));
        assert_eq!(frame_step(5.0, 30.0), Ok(6));
        let e = frame_step(7.0, 30.0).unwrap_err();
        assert!(e.contains("7 fps") && e.contains("--window-fps"), "{e}");
        assert!(frame_step(60.0, 30.0).is_err(), "a window faster than the loop");
    }

    /// On a GPU (scripts/cuda-check.sh runs it there): the engine on CUDA
    /// gives the CPU engine's plans, f32 and bf16. Without one it says so and passes.
    #[test]
    fn the_engine_on_cuda_plans_as_on_the_cpu() {
        if !tch::Cuda::is_available() {
            eprintln!("skipped: no CUDA device (scripts/cuda-check.sh runs this on a GPU)");
            return;
        }
        let p = small_with(HeadConfig { horizon: 4, ..HeadConfig::small() });
        let goal = Tensor::randn([32], (Kind::Float, Device::Cpu));
        let mut cpu = EngineCore::new(&p, &goal, None, Device::Cpu, Precision::F32).unwrap();
        let mut gpu = EngineCore::new(&p, &goal, None, Device::Cuda(0), Precision::F32).unwrap();
        let mut half = EngineCore::new(&p, &goal, None, Device::Cuda(0), Precision::Bf16).unwrap();
        let mut frame = Frame::new(96, 80);
        for step in 0..(p.head.config.seq_len as usize + 3) {
            for (i, b) in frame.rgb.iter_mut().enumerate() {
                *b = ((i * 31 + step * 57) % 253) as u8;
            }
            let s: TickState = JoystickState::new((0.07 * step as f32).sin(), 0.1, 0.2).into();
            for core in [&mut cpu, &mut gpu, &mut half] {
                core.push_frames(&[(&frame, s)]).unwrap();
            }
            let (a, b, c) = (cpu.plan().unwrap(), gpu.plan().unwrap(), half.plan().unwrap());
            for ((x, y), z) in a.iter().zip(&b).zip(&c) {
                for ((u, v), w) in x.to_array().iter().zip(y.to_array()).zip(z.to_array()) {
                    assert!((u - v).abs() <= 1e-3, "step {step}: cpu {u} cuda {v}");
                    assert!((u - w).abs() <= 0.05 * u.abs().max(0.1), "step {step}: cpu {u} cuda bf16 {w}");
                }
            }
        }
    }

    #[test]
    fn bf16_falls_back_where_the_cpu_lacks_it() {
        let (p, note) = choose_precision(Precision::Bf16, Device::Cpu);
        assert_eq!(p == Precision::F32, note.is_some());
        assert_eq!(choose_precision(Precision::F32, Device::Cpu), (Precision::F32, None));
    }

    /// Times the paper head's paths on a full window (a benchmark to read,
    /// not a test: `cargo test --lib -- --ignored --nocapture paper_head_paths`).
    #[test]
    #[ignore = "a benchmark: prints timings, asserts none"]
    fn paper_head_paths() {
        let config = HeadConfig::paper();
        let policy = Policy::new("paper", config.clone(), EncoderSource::Synthetic { seed: 1, config: EncoderConfig::VITS14 }, Device::Cpu).unwrap();
        let goal = Tensor::randn([config.tokens, config.dim], (Kind::Float, Device::Cpu));
        let mut core = EngineCore::new(&policy, &goal, None, Device::Cpu, Precision::F32).unwrap();
        for i in 0..config.seq_len {
            let t = Tensor::randn([config.tokens, config.dim], (Kind::Float, Device::Cpu));
            core.push_tokens(&t, TickState::new(JoystickState::new(0.1 * i as f32 % 1.0, 0.0, 0.2), Default::default())).unwrap();
        }
        let steps = std::env::var("STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(30);
        // Taken in turn, step by step, so a slower minute of a shared
        // machine falls on every path alike.
        let paths: [(&str, &dyn Fn()); 5] = [
            ("head, kernel", &|| drop(core.answer(None).unwrap())),
            ("head, libtorch blocks", &|| drop(core.answer(Some(QUERY_BLOCK)).unwrap())),
            ("fused, kernel", &|| drop(core.fused().unwrap())),
            ("fused, libtorch blocks", &|| drop(core.fused_with_block(QUERY_BLOCK).unwrap())),
            ("inv and queries", &|| drop((core.window_inv().contiguous(), core.window_queries().contiguous()))),
        ];
        let mut ms = vec![Vec::new(); paths.len()];
        for _ in 0..steps {
            for (i, (_, f)) in paths.iter().enumerate() {
                let t = std::time::Instant::now();
                f();
                ms[i].push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
        for ((name, _), mut m) in paths.iter().zip(ms) {
            m.sort_by(f64::total_cmp);
            println!("{name}: p50 {:.2} ms, p10 {:.2} ms", m[m.len() / 2], m[m.len() / 10]);
        }
        for (name, f) in paths {
            let before = crate::stats::minor_page_faults();
            for _ in 0..10 {
                f();
            }
            println!("{name}: {:.1} page faults a call", (crate::stats::minor_page_faults() - before) as f64 / 10.0);
        }
    }
}
