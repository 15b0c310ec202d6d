//! The exact decomposition of the cross-attention keys and values (DESIGN.md
//! section 7).
//!
//! For a frame token f at window position p with embedding e_p, write
//! fc = f - mean(f) and ec_p = e_p - mean(e_p). Then
//!
//!   LN(f + e_p) = gamma * (fc + ec_p) / sigma + beta,
//!   sigma^2     = (|fc|^2 + 2 fc.ec_p + |ec_p|^2) / d + eps,
//!
//! so the key  W_k LN(f + e_p) + b_k = (A_f + B_p) / sigma + c_k with
//! A_f = W_k (gamma * fc) computed once per frame, B_p = W_k (gamma * ec_p)
//! once per position, c_k = W_k beta + b_k once. Per step only the scalar
//! sigma (a dot product, O(d) per token) and a scaled add (O(d)) remain:
//! O(tokens x d) instead of O(tokens x d^2). Values alike.

use tch::{Kind, Tensor};

use super::head::{HEAD_LN_EPS, HeadParams};
use super::kernel::{self, Gemm, Inputs};

/// One frame's cached part: its centred tokens and their projections.
pub struct FrameCache {
    /// Centred tokens fc [P, d].
    pub fc: Tensor,
    /// |fc|^2 per token [P].
    pub fc2: Tensor,
    /// A_f for keys and values [P, d].
    pub ak: Tensor,
    pub av: Tensor,
}

/// The per-position and constant parts, computed once per head.
pub struct Decomposed {
    wk_g: Tensor,
    wv_g: Tensor,
    /// ec [N, d], |ec|^2 [N], B for keys and values [N, d], c [d].
    pub ec: Tensor,
    pub ec2: Tensor,
    pub bk: Tensor,
    pub bv: Tensor,
    pub ck: Tensor,
    pub cv: Tensor,
    d: i64,
}

impl Decomposed {
    pub fn new(p: &HeadParams) -> Decomposed {
        let _g = tch::no_grad_guard();
        let d = p.pos_f.size()[1];
        let w = p.xattn.in_w.chunk(3, 0);
        let b = p.xattn.in_b.chunk(3, 0);
        let (gamma, beta) = (&p.ln_f.0, &p.ln_f.1);
        let wk_g = &w[1] * gamma.unsqueeze(0);
        let wv_g = &w[2] * gamma.unsqueeze(0);
        let ec = &p.pos_f - p.pos_f.mean_dim(-1, true, p.pos_f.kind());
        let ec2 = (&ec * &ec).sum_dim_intlist(-1, false, ec.kind());
        Decomposed { bk: ec.matmul(&wk_g.tr()), bv: ec.matmul(&wv_g.tr()), ck: w[1].matmul(beta) + &b[1], cv: w[2].matmul(beta) + &b[2], ec, ec2, wk_g, wv_g, d }
    }

    /// The cached part of frames' tokens [..., P, d] (any leading dims).
    pub fn frame(&self, tokens: &Tensor) -> FrameCache {
        let _g = tch::no_grad_guard();
        let t = tokens.to_kind(self.ec.kind());
        let fc = &t - t.mean_dim(-1, true, t.kind());
        FrameCache { fc2: (&fc * &fc).sum_dim_intlist(-1, false, fc.kind()), ak: fc.matmul(&self.wk_g.tr()), av: fc.matmul(&self.wv_g.tr()), fc }
    }

    /// Projected keys and values [n, P, d] for cached frames [n, P, *] that
    /// sit at window positions `pos` [n] (int64).
    pub fn keys_values(&self, c: &FrameCache, pos: &Tensor) -> (Tensor, Tensor) {
        let ec = self.ec.index_select(0, pos); // [n, d]
        let dot = c.fc.matmul(&ec.unsqueeze(-1)).squeeze_dim(-1); // [n, P]
        let var = (&c.fc2 + dot * 2.0 + self.ec2.index_select(0, pos).unsqueeze(-1)) / self.d as f64 + HEAD_LN_EPS;
        let inv = var.rsqrt().unsqueeze(-1);
        let k = (&c.ak + self.bk.index_select(0, pos).unsqueeze(1)) * &inv + &self.ck;
        let v = (&c.av + self.bv.index_select(0, pos).unsqueeze(1)) * &inv + &self.cv;
        (k, v)
    }
}

/// Buffers `attend` keeps between steps, so a step allocates none of its
/// scores: one set per thread, and the output.
#[derive(Default)]
pub struct AttendScratch {
    threads: Vec<ThreadScratch>,
    out: Vec<f32>,
}

#[derive(Default)]
struct ThreadScratch {
    /// Every position's rows of scores, then weights: sum over j of (n - j) rows of P.
    scores: Vec<f32>,
    rowmax: Vec<f32>,
    rowsum: Vec<f32>,
    /// This thread's heads' outputs [heads, n, hd].
    out: Vec<f32>,
}

/// One window's causal cross-attention over the decomposed keys and values
/// (the engine's, on the CPU, in f32): query t reads the frames at window
/// positions 0..=t, read in place from the engine's cache.
///
/// The attention's output without the values' constant `c_v` [n, d]
/// (every row of weights sums to one, so the caller adds it), on
/// `threads` threads, each taking whole heads.
///
/// Per head, each window position's frame is read once, for every query
/// that sees it (rows t = j..n): two GEMMs, scores then values. Between
/// them, two passes over its scores: shift by q.B_j and scale by 1/sigma
/// (keeping each row's maximum), then exponentiate and weigh by 1/sigma.
/// Rows are normalised at the end, on the [n, hd] output, not the weights.
///
/// `x` is one window (B = 1): its frames are the engine's ring slots, and
/// `x.idx` names the slot at each window position.
pub fn attend<'s>(x: &Inputs, threads: usize, scratch: &'s mut AttendScratch) -> Result<&'s [f32], String> {
    x.check()?;
    if x.b != 1 || x.n == 0 {
        return Err(format!("window attention: one window of frames, not {} of {}", x.b, x.n));
    }
    let (n, d, heads) = (x.n, x.d, x.heads);
    let hd = d / heads;
    let groups = kernel::head_groups(heads, threads);
    scratch.threads.resize_with(groups.len(), ThreadScratch::default);
    let rows = n * (n + 1) / 2;
    for (ts, g) in scratch.threads.iter_mut().zip(&groups) {
        ts.scores.resize(rows * x.p, 0.0);
        ts.rowmax.resize(n, 0.0);
        ts.rowsum.resize(n, 0.0);
        ts.out.resize(g.len() * n * hd, 0.0);
    }
    // Every group on a thread of its own (MKL's one-thread setting stays
    // with a thread: on the caller's it would slow libtorch's products after).
    let items: Vec<_> = scratch.threads.iter_mut().zip(&groups).collect();
    kernel::on_threads(items, |(ts, g)| {
        for (k, h) in g.clone().enumerate() {
            attend_head(x, h, ts, k);
        }
        Vec::<()>::new()
    })
    .ok_or(kernel::WORKER_FAILED)?;
    scratch.out.resize(n * d, 0.0);
    // Each thread's heads in order, each head's rows [n, hd].
    kernel::interleave_into(scratch.threads.iter().flat_map(|ts| ts.out.chunks(n * hd)), d, hd, &mut scratch.out);
    Ok(&scratch.out)
}

/// Head h's output rows [n, hd] into the k-th block of `ts.out`.
fn attend_head(x: &Inputs, h: usize, ts: &mut ThreadScratch, k: usize) {
    let (n, pt, d) = (x.n, x.p, x.d);
    let hd = d / x.heads;
    let col = h * hd;
    let out = &mut ts.out[k * n * hd..(k + 1) * n * hd];
    out.fill(0.0);
    ts.rowmax.fill(f32::NEG_INFINITY);
    ts.rowsum.fill(0.0);
    let frame = |j: usize| x.frame(h, x.idx[j]);
    // Scores: Y = Q A_f^T (rows t = j..n of the queries, in place with stride d).
    let mut row = 0;
    for j in 0..n {
        let m = n - j;
        let y = &mut ts.scores[row * pt..(row + m) * pt];
        kernel::gemm_with(Gemm::Fast, m, hd, pt, &x.q[j * d + col..], d, 1, &x.ak[frame(j)..], 1, hd, 0.0, y, pt, 1);
        let (bk, inv) = (&x.bk[j * d + col..j * d + col + hd], &x.inv[j * pt..(j + 1) * pt]);
        for t in j..n {
            let c = kernel::dot(&x.q[t * d + col..t * d + col + hd], bk);
            let yr = &mut y[(t - j) * pt..(t - j + 1) * pt];
            let mx = kernel::shift_scale_max(yr, c, inv);
            ts.rowmax[t] = ts.rowmax[t].max(mx);
        }
        row += m;
    }
    // Weights e * inv, and O = sum over positions of W A_v + (row sums of W) B_v.
    let mut row = 0;
    for j in 0..n {
        let m = n - j;
        let w = &mut ts.scores[row * pt..(row + m) * pt];
        let (bv, inv) = (&x.bv[j * d + col..j * d + col + hd], &x.inv[j * pt..(j + 1) * pt]);
        for t in j..n {
            let (se, sw) = kernel::exp_weigh(&mut w[(t - j) * pt..(t - j + 1) * pt], ts.rowmax[t], inv);
            ts.rowsum[t] += se;
            kernel::axpy(&mut out[t * hd..(t + 1) * hd], sw, bv);
        }
        kernel::gemm_with(Gemm::Fast, m, pt, hd, w, pt, 1, &x.av[frame(j)..], hd, 1, 1.0, &mut out[j * hd..], hd, 1);
        row += m;
    }
    for t in 0..n {
        let l = 1.0 / ts.rowsum[t];
        for v in &mut out[t * hd..(t + 1) * hd] {
            *v *= l;
        }
    }
}

/// The plain keys and values of the same frames, for the proof.
pub fn plain_keys_values(p: &HeadParams, tokens: &Tensor, pos: &Tensor) -> (Tensor, Tensor) {
    let w = p.xattn.in_w.chunk(3, 0);
    let b = p.xattn.in_b.chunk(3, 0);
    let x = super::head::ln(&(tokens + p.pos_f.index_select(0, pos).unsqueeze(1)), &p.ln_f);
    (x.linear(&w[1], Some(&b[1])), x.linear(&w[2], Some(&b[2])))
}

pub fn kind_of(c: &FrameCache) -> Kind {
    c.fc.kind()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::head::{Head, HeadConfig};
    use tch::Device;

    #[test]
    fn decomposed_keys_and_values_equal_the_plain_form() {
        tch::manual_seed(11);
        let cfg = HeadConfig {
            dim: 48,
            seq_len: 7,
            tokens: 9,
            heads: 4,
            layers: 1,
            temporal_heads: 4,
            ffn: 32,
            mlp: vec![16],
            positions: false,
            horizon: 1,
            goal_skip: false,
            goal_query: false,
            goal_relative: false,
            goal_patches: false,
            goal_target: false,
            depth_waves: 0,
        };
        let h = Head::new(cfg, Device::Cpu).unwrap();
        let _g = tch::no_grad_guard();
        // Non-trivial LayerNorm and embeddings, tokens with an offset and spread.
        for (n, v) in h.vs.variables() {
            if n.starts_with("ln_f") || n == "pos_f" {
                let mut v = v;
                v.copy_(&(v.randn_like() * 0.7 + 0.3));
            }
        }
        let d = Decomposed::new(&h.p);
        let tokens = Tensor::randn([7, 9, 48], (Kind::Float, Device::Cpu)) * 3.0 + 1.5;
        let pos = Tensor::from_slice(&[3i64, 4, 5, 6, 0, 1, 2]);
        let (k, v) = d.keys_values(&d.frame(&tokens), &pos);
        let (k0, v0) = plain_keys_values(&h.p, &tokens, &pos);
        let dk = (&k - &k0).abs().max().double_value(&[]);
        let dv = (&v - &v0).abs().max().double_value(&[]);
        assert!(dk < 1e-4 && dv < 1e-4, "keys {dk}, values {dv}");
        assert!(k0.abs().max().double_value(&[]) > 0.1);
    }

    #[test]
    fn the_window_kernel_equals_softmax_written_out_on_any_thread_count() {
        let (n, p, d, heads, slots, start) = (5usize, 11usize, 12usize, 3usize, 10usize, 3usize);
        let hd = d / heads;
        let val = |i: usize, a: usize, b: usize| ((i * a % b) as f32 - (b / 2) as f32) / b as f32;
        let q: Vec<f32> = (0..n * d).map(|i| val(i, 37, 23)).collect();
        let ak: Vec<f32> = (0..slots * p * d).map(|i| val(i, 19, 29)).collect();
        let av: Vec<f32> = (0..slots * p * d).map(|i| val(i, 23, 31)).collect();
        let bk: Vec<f32> = (0..n * d).map(|i| val(i, 7, 13)).collect();
        let bv: Vec<f32> = (0..n * d).map(|i| val(i, 11, 17)).collect();
        let inv: Vec<f32> = (0..n * p).map(|i| 0.5 + val(i, 5, 19).abs()).collect();
        let idx: Vec<usize> = (start..start + n).collect();
        let x = Inputs { b: 1, n, p, d, heads, f: slots, q: &q, ak: &ak, av: &av, bk: &bk, bv: &bv, inv: &inv, idx: &idx };
        // Query t, head h: softmax over frames j <= t and tokens k of
        // inv[j,k] (q.(A[slot j, k] + B_j)), weighing inv[j,k] (A_v + B_v_j).
        let mut want = vec![0f32; n * d];
        for h in 0..heads {
            let a = |m: &[f32], j: usize, k: usize, e: usize| m[((h * slots + start + j) * p + k) * hd + e];
            for t in 0..n {
                let mut sc = Vec::new();
                for j in 0..=t {
                    for k in 0..p {
                        let s: f32 = (0..hd).map(|e| q[t * d + h * hd + e] * (a(&ak, j, k, e) + bk[j * d + h * hd + e])).sum();
                        sc.push((j, k, s * inv[j * p + k]));
                    }
                }
                let m = sc.iter().fold(f32::NEG_INFINITY, |m, x| m.max(x.2));
                let z: f32 = sc.iter().map(|x| (x.2 - m).exp()).sum();
                for &(j, k, s) in &sc {
                    let w = (s - m).exp() / z * inv[j * p + k];
                    for e in 0..hd {
                        want[t * d + h * hd + e] += w * (a(&av, j, k, e) + bv[j * d + h * hd + e]);
                    }
                }
            }
        }
        let mut scratch = AttendScratch::default();
        let one = attend(&x, 1, &mut scratch).unwrap().to_vec();
        for (i, (a, b)) in one.iter().zip(&want).enumerate() {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "element {i}: {a} against {b}");
        }
        // Heads are independent: any split of them gives the same bits, and
        // buffers kept from a step of another split change nothing.
        for threads in [3, 2, 1] {
            assert_eq!(attend(&x, threads, &mut scratch).unwrap(), &one[..], "{threads} threads");
        }
        let past: Vec<usize> = (6..6 + n).collect();
        let short = Inputs { idx: &past, ..x };
        assert!(attend(&short, 1, &mut scratch).is_err(), "a window past the ring's slots is refused");
    }
}
