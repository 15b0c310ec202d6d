//! The head's cross-attention for training: frames shared between a batch's
//! windows are projected once, and the factored kernel's backward deferred.

use super::*;

/// `LN(f + e_p)` of every window's tokens, in parts: the centred frames
/// [F, P, d], the centred position embeddings [N, d] and 1/sigma per
/// (window, position, token) [B, N, P].
pub(super) fn layer_norm_parts(p: &HeadParams, frames: &Tensor, idx: &Tensor, d: i64) -> (Tensor, Tensor, Tensor) {
    let (b, n) = (idx.size()[0], idx.size()[1]);
    let pt = frames.size()[1];
    let fc = frames - frames.mean_dim(-1, true, Kind::Float); // [F, P, d]
    let fc2 = (&fc * &fc).sum_dim_intlist(-1, false, Kind::Float); // [F, P]
    let e = p.pos_f.narrow(0, 0, n).to_kind(Kind::Float);
    let ec = &e - e.mean_dim(-1, true, Kind::Float); // [N, d]
    let ec2 = (&ec * &ec).sum_dim_intlist(-1, false, Kind::Float); // [N]
    let flat = idx.reshape([-1]);
    // sigma per (window, position, token) needs fc.ec_p for the frame at
    // position p: all frames against all positions [F, N, P], then row
    // f N + p for each window position (not every window against every
    // position: that was a [B N, P, N] tensor, 41 MB for the paper preset).
    let all = fc.matmul(&ec.tr()).permute([0, 2, 1]).reshape([-1, pt]); // [F N, P]
    let at = &flat * n + Tensor::arange(n, (Kind::Int64, idx.device())).repeat([b]);
    let cross = all.index_select(0, &at).reshape([b, n, pt]); // [B, N, P]
    let var = (fc2.index_select(0, &flat).reshape([b, n, pt]) + cross * 2.0 + ec2.reshape([1, n, 1])) / d as f64 + HEAD_LN_EPS;
    (fc, ec, var.rsqrt())
}

/// Cross-attention and `ln_x` for windows over shared frames; equals
/// `head::fused` on the gathered windows `frames[idx]`.
pub fn fused_shared(p: &HeadParams, c: &HeadConfig, frames: &Tensor, idx: &Tensor, states: &Tensor, goal: Option<&Tensor>) -> Result<Tensor> {
    let (fs, is) = (frames.size(), idx.size());
    if fs.len() != 3 || fs[1] != c.tokens || fs[2] != c.dim || is.len() != 2 || is[1] > c.seq_len {
        return Err(LearnError::Input(format!("batch: frames {fs:?}, positions {is:?}; expected [F, {}, {}] and [B, N<={}]", c.tokens, c.dim, c.seq_len)));
    }
    let (b, n, pt, d) = (is[0], is[1], c.tokens, c.dim);
    let w = p.xattn.in_w.chunk(3, 0);
    let bias = p.xattn.in_b.chunk(3, 0);
    let (gamma, beta) = (&p.ln_f.0, &p.ln_f.1);
    let wk = &w[1] * gamma.unsqueeze(0);
    let wv = &w[2] * gamma.unsqueeze(0);
    let (fc, ec, inv) = layer_norm_parts(p, frames, idx, d);
    let inv = inv.unsqueeze(-1); // [B, N, P, 1]
    let flat = idx.reshape([-1]);
    let kv = |wg: &Tensor, wraw: &Tensor, bm: &Tensor| {
        let a = fc.matmul(&wg.tr()).index_select(0, &flat).reshape([b, n, pt, d]); // once per distinct frame
        let bp = ec.matmul(&wg.tr()).reshape([1, n, 1, d]); // once per position
        let cst = wraw.matmul(beta) + bm;
        ((a + bp) * &inv + cst).reshape([b, n * pt, d])
    };
    let k = kv(&wk, &w[1], &bias[1]);
    let v = kv(&wv, &w[2], &bias[2]);
    let q = head::queries(p, states, goal).linear(&w[0], Some(&bias[0]));
    let allowed = causal_frames_mask(n, pt, frames.device());
    let a = p.xattn.attend(&q, &k, &v, Some(&allowed), 0.0, d);
    Ok(head::ln(&a, &p.ln_x))
}

/// The factored cross-attention's inputs and its output, held from the
/// forward pass until the loss's backward has reached the output: libtorch
/// cannot call a custom backward, so the kernel's runs after it, and its
/// gradients are sent into the graph that made the inputs.
pub struct Deferred {
    /// Graph tensors: the queries, the position projections and 1/sigma.
    q: Tensor,
    bk: Tensor,
    bv: Tensor,
    inv: Tensor,
    /// The key and value weights with LayerNorm's gain folded in, and the
    /// centred frame tokens [F*P, d]: a frame projection's gradient becomes
    /// theirs at once, so the [F, P, d] projections need no graph. The
    /// surrogate sum(W * G^T fc) is bilinear, so where fc has a graph (a
    /// goal-patches head's) it passes G W to the frames as well.
    wk: Tensor,
    wv: Tensor,
    fc: Tensor,
    /// The kernel's inputs, contiguous f32 (the slices it reads).
    values: [Tensor; 6],
    dims: (usize, usize, usize, usize, usize, usize),
    idx: Vec<usize>,
    saved: xattn::Saved,
    /// The output as a leaf: the loss's backward stops here.
    out: Tensor,
    threads: usize,
}

/// A contiguous f32 CPU copy (or the tensor itself, where it is one already).
pub(super) fn contiguous_f32(t: &Tensor) -> Tensor {
    t.detach().to_kind(Kind::Float).to_device(Device::Cpu).contiguous()
}

/// The f32 values of a tensor made by `contiguous_f32`.
pub(super) fn as_slice(t: &Tensor) -> &[f32] {
    crate::policy::kernel::f32_slice(t).unwrap_or_else(|| panic!("as_slice needs a contiguous f32 CPU tensor"))
}

/// The kernel's view of its inputs: queries, head-major frame projections,
/// position projections and 1/sigma, as made by `fused_factored`.
pub(super) fn kernel_inputs<'a>(v: &'a [Tensor; 6], dims: (usize, usize, usize, usize, usize, usize), idx: &'a [usize]) -> xattn::Inputs<'a> {
    let (b, n, p, d, heads, f) = dims;
    xattn::Inputs { b, n, p, d, heads, f, q: as_slice(&v[0]), ak: as_slice(&v[1]), av: as_slice(&v[2]), bk: as_slice(&v[3]), bv: as_slice(&v[4]), inv: as_slice(&v[5]), idx }
}

impl Deferred {
    fn inputs(&self) -> xattn::Inputs<'_> {
        kernel_inputs(&self.values, self.dims, &self.idx)
    }

    /// After `loss.backward()`: the kernel's backward, then its gradients
    /// into the inputs' graph (so into the head's parameters).
    pub fn backward(self) -> Result<()> {
        let dout = self.out.grad();
        if !dout.defined() {
            return Ok(()); // the loss did not read the cross-attention
        }
        let dout = contiguous_f32(&dout);
        let g = xattn::backward(&self.inputs(), &self.saved, as_slice(&dout), self.threads).map_err(LearnError::Input)?;
        let (_, n, p, d, heads, f) = self.dims;
        let t = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).reshape(shape);
        // Head-major [H, F, P, hd] back to [F*P, d], then W's gradient.
        let frame_grad = |v: &[f32]| t(v, &[heads as i64, f as i64, p as i64, (d / heads) as i64]).permute([1, 2, 0, 3]).reshape([(f * p) as i64, d as i64]);
        let gk = frame_grad(&g.ak).tr().matmul(&self.fc);
        let gv = frame_grad(&g.av).tr().matmul(&self.fc);
        let terms = [(&self.q, t(&g.q, &self.q.size())), (&self.bk, t(&g.bk, &[n as i64, d as i64])), (&self.bv, t(&g.bv, &[n as i64, d as i64])), (&self.inv, t(&g.inv, &self.inv.size())), (&self.wk, gk), (&self.wv, gv)];
        let mut surrogate: Option<Tensor> = None;
        for (x, gx) in terms {
            if !x.requires_grad() {
                continue;
            }
            let term = (x * gx.to_kind(x.kind())).sum(Kind::Float);
            surrogate = Some(match surrogate {
                Some(s) => s + term,
                None => term,
            });
        }
        if let Some(s) = surrogate {
            s.backward();
        }
        Ok(())
    }
}

/// As `fused_shared`, through the factored kernel (`xattn`): the same
/// values, several times faster to train. With gradients wanted, it returns
/// the `Deferred` backward to run after the loss's; with `defer` false it
/// then takes `fused_shared`'s autograd path instead, so a caller that only
/// calls `loss.backward()` still gets every gradient.
pub fn fused_factored(p: &HeadParams, c: &HeadConfig, frames: &Tensor, idx: &Tensor, states: &Tensor, goal: Option<&Tensor>, defer: bool) -> Result<(Tensor, Option<Deferred>)> {
    let (fs, is) = (frames.size(), idx.size());
    if fs.len() != 3 || fs[1] != c.tokens || fs[2] != c.dim || is.len() != 2 || is[1] > c.seq_len {
        return Err(LearnError::Input(format!("batch: frames {fs:?}, positions {is:?}; expected [F, {}, {}] and [B, N<={}]", c.tokens, c.dim, c.seq_len)));
    }
    let (b, n, pt, d, heads) = (is[0], is[1], c.tokens, c.dim, c.heads);
    let w = p.xattn.in_w.chunk(3, 0);
    let bias = p.xattn.in_b.chunk(3, 0);
    let (gamma, beta) = (&p.ln_f.0, &p.ln_f.1);
    let wk = (&w[1] * gamma.unsqueeze(0)).to_kind(Kind::Float);
    let wv = (&w[2] * gamma.unsqueeze(0)).to_kind(Kind::Float);
    let needs_grad = wk.requires_grad();
    // Frames that carry a graph (a goal-patches head's goal term) keep it:
    // the kernel's gradients reach them through the centred tokens.
    let frames = frames.to_kind(Kind::Float);
    // The kernel runs on the CPU; elsewhere autograd does it all.
    if (needs_grad && !defer) || p.pos_f.device() != Device::Cpu {
        return Ok((fused_shared(p, c, &frames, idx, states, goal)?, None));
    }
    let (fc, ec, inv) = layer_norm_parts(p, &frames, idx, d);
    let flat = idx.reshape([-1]);
    let scale = 1.0 / ((d / heads) as f64).sqrt();
    let q = head::queries(p, states, goal).linear(&w[0], Some(&bias[0])).to_kind(Kind::Float) * scale;
    let (bk, bv) = (ec.matmul(&wk.tr()), ec.matmul(&wv.tr()));
    let fc = fc.reshape([-1, d]);
    let head_major = |wg: &Tensor| {
        let _g = tch::no_grad_guard();
        fc.matmul(&wg.tr()).reshape([fs[0], pt, heads, d / heads]).permute([2, 0, 1, 3]).contiguous()
    };
    let values = [contiguous_f32(&q), head_major(&wk), head_major(&wv), contiguous_f32(&bk), contiguous_f32(&bv), contiguous_f32(&inv)];
    let index: Vec<i64> = Vec::<i64>::try_from(flat.to_kind(Kind::Int64).contiguous()).map_err(|e| LearnError::Input(format!("window positions: {e}")))?;
    let index: Vec<usize> = index.into_iter().map(|i| usize::try_from(i).unwrap_or(usize::MAX)).collect();
    let dims = (b as usize, n as usize, pt as usize, d as usize, heads as usize, fs[0] as usize);
    let threads = tch::get_num_threads().max(1) as usize;
    let saved = xattn::forward(&kernel_inputs(&values, dims, &index), threads).map_err(LearnError::Input)?;
    let out = Tensor::from_slice(&saved.out).reshape([b, n, d]);
    let out = if needs_grad { out.set_requires_grad(true) } else { out };
    let cv = w[2].matmul(beta) + &bias[2];
    let kind = p.pos_f.kind();
    let a = (out.to_kind(kind) + cv).linear(&p.xattn.out_w, Some(&p.xattn.out_b));
    let h = head::ln(&a, &p.ln_x);
    let deferred = needs_grad.then(|| Deferred { q, bk, bv, inv, wk, wv, fc, values, dims, idx: index, saved, out, threads });
    Ok((h, deferred))
}

/// A forward pass's pending backward (`Model::forward_train`).
pub struct Pass(pub(super) Option<Deferred>);

impl Pass {
    /// `loss.backward()`, then the factored cross-attention's.
    pub fn backward(self, loss: &Tensor) -> Result<()> {
        loss.backward();
        match self.0 {
            Some(d) => d.backward(),
            None => Ok(()),
        }
    }
}

pub use crate::policy::head::after_fusion_no_goal;
