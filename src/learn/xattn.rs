//! The training cross-attention as one CPU kernel over factored keys,
//! forward and backward, with no per-window keys or values in memory.
//!
//! In a batch of windows over shared frames, the key of token j of the frame
//! at window position p is `LN(f + e_p) W_k` = `inv[w,p,j] (A_k[f,j] + B_k[p]) + c_k`
//! (policy::fast's decomposition): `A` is each distinct frame's projection,
//! `B` each position's, `inv` the LayerNorm's 1/sigma per (window, position,
//! token). The constant `c_k` adds the same to every score of a query, which
//! softmax ignores, so it is left out; `c_v` is added after (every row of
//! weights sums to one). So the kernel reads only `A` [F, P, d], `B` [N, d]
//! and `inv` [B, N, P], and never writes the [B, N*P, d] keys and values
//! that libtorch's attention needs (two 316 MB tensors per batch of the paper
//! preset, and their gradients): those passes over memory, not the
//! arithmetic, were most of a training step.
//!
//! Per head and window, query t sees frames 0..=t (block-causal), so each
//! frame position p is one block of rows t = p..N. The blocks that read one
//! frame (in up to B windows of neighbouring windows) are stacked, so each
//! frame is six GEMMs (two forward, four backward, on the forward's saved
//! weights and scores) of all its blocks' rows together (through MKL with
//! `CATHNAV_GEMM=mkl`). Heads run on their own threads; each owns its
//! columns of every output.

use std::ops::Range;
use std::sync::Mutex;

pub use crate::policy::kernel::Inputs;
use crate::policy::kernel::{self, WORKER_FAILED, dot, gemm, head_groups, max, on_threads};

/// Buffers kept between batches. A fresh allocation of hundreds of MB is
/// paged in on first write, and two threads faulting pages at once contend
/// for the process's memory map: that doubled a backward pass. Reused ones
/// are only overwritten.
static POOL: Mutex<Vec<Vec<f32>>> = Mutex::new(Vec::new());
const POOL_KEEP: usize = 48;

/// A buffer of n floats, its contents unspecified (callers write or zero it).
fn take(n: usize) -> Vec<f32> {
    let pooled = POOL.lock().ok().and_then(|mut pool| {
        let best = pool.iter().enumerate().filter(|(_, v)| v.capacity() >= n).min_by_key(|(_, v)| v.capacity()).map(|(i, _)| i)?;
        Some(pool.swap_remove(best))
    });
    match pooled {
        Some(mut v) => {
            // Within the capacity: no allocation, and only the elements past
            // the old length are written.
            v.resize(n, 0.0);
            v
        }
        None => vec![0f32; n],
    }
}

fn give(v: Vec<f32>) {
    if v.capacity() < 4096 {
        return;
    }
    if let Ok(mut pool) = POOL.lock()
        && pool.len() < POOL_KEEP
    {
        pool.push(v);
    }
}

/// What the backward pass needs from the forward: per head, every block's
/// attention weights and unscaled scores.
pub struct Saved {
    /// The output without `c_v` [B, N, d].
    pub out: Vec<f32>,
    weights: Vec<Vec<f32>>,
    scores: Vec<Vec<f32>>,
    /// The layout of both.
    plan: Plan,
}

impl Drop for Saved {
    fn drop(&mut self) {
        for v in self.weights.drain(..).chain(self.scores.drain(..)) {
            give(v);
        }
    }
}

/// Gradients of a scalar with respect to each input, given its gradient
/// with respect to the output.
pub struct Grads {
    pub q: Vec<f32>,
    /// Head-major, as the inputs.
    pub ak: Vec<f32>,
    pub av: Vec<f32>,
    pub bk: Vec<f32>,
    pub bv: Vec<f32>,
    pub inv: Vec<f32>,
}

impl Drop for Grads {
    fn drop(&mut self) {
        give(std::mem::take(&mut self.ak));
        give(std::mem::take(&mut self.av));
    }
}

/// Per-head column blocks [rows, hd], in head order, as one [rows, d].
fn interleave<'a>(parts: impl Iterator<Item = &'a [f32]>, rows: usize, d: usize, hd: usize) -> Vec<f32> {
    let mut full = vec![0f32; rows * d];
    kernel::interleave_into(parts, d, hd, &mut full);
    full
}

/// One block: window w's queries t = p..N against the frame at its position p.
struct Block {
    w: usize,
    p: usize,
    /// First row in the stacked layout (of weights and scores).
    row: usize,
}

/// Every block that reads one frame, stacked: their rows are consecutive.
struct Group {
    f: usize,
    blocks: Range<usize>,
    row: usize,
    rows: usize,
}

/// The batch's blocks grouped by the frame they read, so each frame's
/// operand is multiplied once for all its blocks (one GEMM of up to B*N
/// rows, not up to B of N - p): in a batch of neighbouring windows a frame
/// sits in up to B windows. Frames in first-seen order.
struct Plan {
    blocks: Vec<Block>,
    groups: Vec<Group>,
    max_rows: usize,
}

impl Plan {
    fn of(x: &Inputs) -> Plan {
        let n = x.n;
        let mut by_frame: Vec<Vec<(usize, usize)>> = vec![Vec::new(); x.f];
        let mut order = Vec::new();
        for w in 0..x.b {
            for p in 0..n {
                let f = x.idx[w * n + p];
                if by_frame[f].is_empty() {
                    order.push(f);
                }
                by_frame[f].push((w, p));
            }
        }
        let (mut blocks, mut groups, mut row, mut max_rows) = (Vec::with_capacity(x.b * n), Vec::with_capacity(order.len()), 0, 0);
        for f in order {
            let (first, row0) = (blocks.len(), row);
            for &(w, p) in &by_frame[f] {
                blocks.push(Block { w, p, row });
                row += n - p;
            }
            groups.push(Group { f, blocks: first..blocks.len(), row: row0, rows: row - row0 });
            max_rows = max_rows.max(row - row0);
        }
        Plan { blocks, groups, max_rows }
    }
    /// Every block's rows: B * (N + (N-1) + ... + 1).
    fn rows(&self) -> usize {
        self.groups.last().map_or(0, |g| g.row + g.rows)
    }
}

/// Per head: output columns [B, N, hd], weights and scores of every block.
struct HeadForward {
    out: Vec<f32>,
    weights: Vec<f32>,
    scores: Vec<f32>,
}

/// Copies query rows t = p..N of each block in `g` (columns col..col+hd of
/// a [B, N, d] matrix) into `dst` as consecutive [rows, hd].
#[allow(clippy::too_many_arguments)]
fn gather(src: &[f32], plan: &Plan, g: &Group, n: usize, d: usize, col: usize, hd: usize, dst: &mut [f32]) {
    let mut r = 0;
    for blk in &plan.blocks[g.blocks.clone()] {
        for t in blk.p..n {
            let s = (blk.w * n + t) * d + col;
            dst[r * hd..(r + 1) * hd].copy_from_slice(&src[s..s + hd]);
            r += 1;
        }
    }
}

/// Adds consecutive [rows, hd] rows of `src` back onto the rows `gather` took them from ([B, N, hd]).
fn scatter_add(src: &[f32], plan: &Plan, g: &Group, n: usize, hd: usize, dst: &mut [f32]) {
    let mut r = 0;
    for blk in &plan.blocks[g.blocks.clone()] {
        for t in blk.p..n {
            let o = (blk.w * n + t) * hd;
            for (a, b) in dst[o..o + hd].iter_mut().zip(&src[r * hd..(r + 1) * hd]) {
                *a += b;
            }
            r += 1;
        }
    }
}

fn forward_head(x: &Inputs, plan: &Plan, h: usize) -> HeadForward {
    let (n, pt, d, hd) = (x.n, x.p, x.d, x.hd());
    let col = h * hd;
    let total = plan.rows();
    let mut out = vec![0f32; x.b * n * hd];
    // Every row of both is written before it is read.
    let mut weights = take(total * pt);
    let mut scores = take(total * pt);
    let mut rowmax = vec![f32::NEG_INFINITY; x.b * n];
    let mut rowsum = vec![0f32; x.b * n];
    let mut qs = vec![0f32; plan.max_rows * hd];
    let mut os = vec![0f32; plan.max_rows * hd];
    let mut scratch = vec![0f32; plan.max_rows * pt];
    // Scores, a frame at a time: Y = Q A^T + q.B_p, S = Y inv.
    for g in &plan.groups {
        gather(x.q, plan, g, n, d, col, hd, &mut qs);
        let y = &mut scores[g.row * pt..(g.row + g.rows) * pt];
        gemm(g.rows, hd, pt, &qs, hd, 1, &x.ak[x.frame(h, g.f)..], 1, hd, 0.0, y, pt, 1);
        for blk in &plan.blocks[g.blocks.clone()] {
            let (w, p) = (blk.w, blk.p);
            let inv = &x.inv[(w * n + p) * pt..(w * n + p + 1) * pt];
            let bk = &x.bk[p * d + col..p * d + col + hd];
            for t in p..n {
                let (row, local) = (blk.row + t - p, blk.row - g.row + t - p);
                let c = dot(&qs[local * hd..(local + 1) * hd], bk);
                let (yr, sr) = (&mut scores[row * pt..(row + 1) * pt], &mut weights[row * pt..(row + 1) * pt]);
                kernel::add_then_scale(yr, c, inv, sr);
                rowmax[w * n + t] = rowmax[w * n + t].max(max(sr));
            }
        }
    }
    for blk in &plan.blocks {
        for t in blk.p..x.n {
            let row = blk.row + t - blk.p;
            let m = rowmax[blk.w * n + t];
            let sr = &mut weights[row * pt..(row + 1) * pt];
            rowsum[blk.w * n + t] += kernel::exp_shifted(sr, m);
        }
    }
    // Weights, then O = sum over blocks of (P inv) A_v + r B_v.
    for g in &plan.groups {
        for blk in &plan.blocks[g.blocks.clone()] {
            let (w, p) = (blk.w, blk.p);
            let inv = &x.inv[(w * n + p) * pt..(w * n + p + 1) * pt];
            let bv = &x.bv[p * d + col..p * d + col + hd];
            for t in p..n {
                let (row, local) = (blk.row + t - p, blk.row - g.row + t - p);
                let l = 1.0 / rowsum[w * n + t];
                let pr = &mut weights[row * pt..(row + 1) * pt];
                let sc = &mut scratch[local * pt..(local + 1) * pt];
                let rs = kernel::scale_weigh(pr, l, inv, sc);
                kernel::axpy(&mut out[(w * n + t) * hd..(w * n + t + 1) * hd], rs, bv);
            }
        }
        gemm(g.rows, pt, hd, &scratch, pt, 1, &x.av[x.frame(h, g.f)..], hd, 1, 0.0, &mut os, hd, 1);
        scatter_add(&os, plan, g, n, hd, &mut out);
    }
    HeadForward { out, weights, scores }
}

/// Microseconds spent in `forward` and `backward` since the last `take_timings`.
static SPENT: [std::sync::atomic::AtomicU64; 2] = [std::sync::atomic::AtomicU64::new(0), std::sync::atomic::AtomicU64::new(0)];

fn spent(which: usize, since: std::time::Instant) {
    SPENT[which].fetch_add(since.elapsed().as_micros() as u64, std::sync::atomic::Ordering::Relaxed);
}

/// Seconds spent in the kernel's forward and backward passes since the
/// last call (for `train-bench`'s breakdown of a step).
pub fn take_timings() -> (f64, f64) {
    let take = |i: usize| SPENT[i].swap(0, std::sync::atomic::Ordering::Relaxed) as f64 / 1e6;
    (take(0), take(1))
}

/// The attention's output (without `c_v`) and what its backward needs;
/// `threads` threads, each taking whole heads.
pub fn forward(x: &Inputs, threads: usize) -> Result<Saved, String> {
    let started = std::time::Instant::now();
    let r = forward_heads(x, threads);
    spent(0, started);
    r
}

fn forward_heads(x: &Inputs, threads: usize) -> Result<Saved, String> {
    x.check()?;
    let (hd, d) = (x.hd(), x.d);
    let groups = head_groups(x.heads, threads);
    let plan = Plan::of(x);
    let per_head: Vec<HeadForward> = on_threads(groups, |g| g.map(|h| forward_head(x, &plan, h)).collect()).ok_or(WORKER_FAILED)?;
    let out = interleave(per_head.iter().map(|hf| &hf.out[..]), x.b * x.n, d, hd);
    let (weights, scores) = per_head.into_iter().map(|hf| (hf.weights, hf.scores)).unzip();
    Ok(Saved { out, weights, scores, plan })
}

/// Per head: the gradients' columns, and this head's part of d inv (its
/// frame gradients go straight into its chunk of the head-major output).
struct HeadGrads {
    q: Vec<f32>,
    bk: Vec<f32>,
    bv: Vec<f32>,
    inv: Vec<f32>,
}

fn backward_head(x: &Inputs, plan: &Plan, saved: &Saved, dout: &[f32], h: usize, gak: &mut [f32], gav: &mut [f32]) -> HeadGrads {
    let (n, pt, d, hd) = (x.n, x.p, x.d, x.hd());
    let col = h * hd;
    let mut g = HeadGrads { q: vec![0f32; x.b * n * hd], bk: vec![0f32; n * hd], bv: vec![0f32; n * hd], inv: vec![0f32; x.b * n * pt] };
    let (weights, scores) = (&saved.weights[h], &saved.scores[h]);
    let rows = plan.max_rows;
    let (mut pinv, mut dp) = (vec![0f32; rows * pt], vec![0f32; rows * pt]);
    let (mut qs, mut dos, mut dqs) = (vec![0f32; rows * hd], vec![0f32; rows * hd], vec![0f32; rows * hd]);
    let mut dsum = vec![0f32; rows];
    // D_t = dO_t . O_t: softmax's row term.
    let drow: Vec<f32> = (0..x.b * n).map(|r| dot(&dout[r * d + col..r * d + col + hd], &saved.out[r * d + col..r * d + col + hd])).collect();
    for grp in &plan.groups {
        let (f, m) = (grp.f, grp.rows);
        gather(dout, plan, grp, n, d, col, hd, &mut dos);
        gather(x.q, plan, grp, n, d, col, hd, &mut qs);
        // dP' = dO (A_v + B_v)^T
        gemm(m, hd, pt, &dos, hd, 1, &x.av[x.frame(h, f)..], 1, hd, 0.0, &mut dp, pt, 1);
        for blk in &plan.blocks[grp.blocks.clone()] {
            let (w, p) = (blk.w, blk.p);
            let inv = &x.inv[(w * n + p) * pt..(w * n + p + 1) * pt];
            let bv = &x.bv[p * d + col..p * d + col + hd];
            for t in p..n {
                let (row, local) = (blk.row + t - p, blk.row - grp.row + t - p);
                let dot_o = &dos[local * hd..(local + 1) * hd];
                let e = dot(dot_o, bv);
                let pr = &weights[row * pt..(row + 1) * pt];
                let rs = kernel::product(&mut pinv[local * pt..(local + 1) * pt], pr, inv);
                kernel::axpy(&mut g.bv[p * hd..(p + 1) * hd], rs, dot_o);
                let dpr = &mut dp[local * pt..(local + 1) * pt];
                let (yr, dinv) = (&scores[row * pt..(row + 1) * pt], &mut g.inv[(w * n + p) * pt..(w * n + p + 1) * pt]);
                dsum[local] = kernel::softmax_back(dpr, pr, inv, yr, dinv, e, drow[w * n + t]);
            }
        }
        // dA_v[f] += (P inv)^T dO
        gemm(pt, m, hd, &pinv, 1, pt, &dos, hd, 1, 1.0, &mut gav[f * pt * hd..], hd, 1);
        // dQ += E (A_k + B_k); dA_k[f] += E^T Q; dB_k += sum_j E q
        gemm(m, pt, hd, &dp, pt, 1, &x.ak[x.frame(h, f)..], hd, 1, 0.0, &mut dqs, hd, 1);
        scatter_add(&dqs, plan, grp, n, hd, &mut g.q);
        gemm(pt, m, hd, &dp, 1, pt, &qs, hd, 1, 1.0, &mut gak[f * pt * hd..], hd, 1);
        for blk in &plan.blocks[grp.blocks.clone()] {
            let (w, p) = (blk.w, blk.p);
            let bk = &x.bk[p * d + col..p * d + col + hd];
            for t in p..n {
                let local = blk.row - grp.row + t - p;
                let qt = &qs[local * hd..(local + 1) * hd];
                kernel::axpy(&mut g.q[(w * n + t) * hd..(w * n + t + 1) * hd], dsum[local], bk);
                kernel::axpy(&mut g.bk[p * hd..(p + 1) * hd], dsum[local], qt);
            }
        }
    }
    g
}

/// Gradients of the inputs given the output's gradient `dout` [B, N, d].
pub fn backward(x: &Inputs, saved: &Saved, dout: &[f32], threads: usize) -> Result<Grads, String> {
    let started = std::time::Instant::now();
    let r = backward_heads(x, saved, dout, threads);
    spent(1, started);
    r
}

fn backward_heads(x: &Inputs, saved: &Saved, dout: &[f32], threads: usize) -> Result<Grads, String> {
    x.check()?;
    if dout.len() != x.b * x.n * x.d || saved.weights.len() != x.heads || saved.plan.blocks.len() != x.b * x.n || saved.weights.iter().any(|w| w.len() != saved.plan.rows() * x.p) {
        return Err("cross-attention kernel: the output gradient does not match the forward".into());
    }
    let (hd, d) = (x.hd(), x.d);
    let groups = head_groups(x.heads, threads);
    let plan = &saved.plan;
    let chunk = x.f * x.p * hd;
    let (mut ak, mut av) = (take(x.heads * chunk), take(x.heads * chunk));
    let mut items = Vec::with_capacity(groups.len());
    let (mut rest_k, mut rest_v) = (&mut ak[..], &mut av[..]);
    for g in &groups {
        let (mine_k, k) = std::mem::take(&mut rest_k).split_at_mut(g.len() * chunk);
        let (mine_v, v) = std::mem::take(&mut rest_v).split_at_mut(g.len() * chunk);
        (rest_k, rest_v) = (k, v);
        items.push((g.clone(), mine_k, mine_v));
    }
    let per_head: Vec<HeadGrads> = on_threads(items, |(g, mine_k, mine_v)| {
        // Each thread zeroes its own heads' chunks (they accumulate).
        mine_k.fill(0.0);
        mine_v.fill(0.0);
        g.zip(mine_k.chunks_mut(chunk).zip(mine_v.chunks_mut(chunk))).map(|(h, (gk, gv))| backward_head(x, plan, saved, dout, h, gk, gv)).collect()
    })
    .ok_or(WORKER_FAILED)?;
    let mut inv = vec![0f32; x.inv.len()];
    for hg in &per_head {
        for (a, b) in inv.iter_mut().zip(&hg.inv) {
            *a += b;
        }
    }
    Ok(Grads { q: interleave(per_head.iter().map(|g| &g.q[..]), x.b * x.n, d, hd), ak, av, bk: interleave(per_head.iter().map(|g| &g.bk[..]), x.n, d, hd), bv: interleave(per_head.iter().map(|g| &g.bv[..]), x.n, d, hd), inv })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_stacks_every_block_of_a_frame_once_in_consecutive_rows() {
        // Two windows of four over five frames, the second repeating a frame (a pre-roll).
        let idx = [0, 1, 2, 3, 1, 1, 3, 4];
        let x = Inputs { b: 2, n: 4, p: 1, d: 1, heads: 1, f: 5, q: &[], ak: &[], av: &[], bk: &[], bv: &[], inv: &[], idx: &idx };
        let plan = Plan::of(&x);
        assert_eq!(plan.blocks.len(), 8);
        assert_eq!(plan.rows(), 2 * (4 + 3 + 2 + 1));
        let frames: Vec<usize> = plan.groups.iter().map(|g| g.f).collect();
        assert_eq!(frames, [0, 1, 2, 3, 4]);
        let mut row = 0;
        for g in &plan.groups {
            assert_eq!(g.row, row, "frame {} starts where the previous one ends", g.f);
            for blk in &plan.blocks[g.blocks.clone()] {
                assert_eq!(idx[blk.w * 4 + blk.p], g.f, "block ({}, {}) reads frame {}", blk.w, blk.p, g.f);
                assert_eq!(blk.row, row);
                row += 4 - blk.p;
            }
            assert_eq!(row - g.row, g.rows);
            assert!(g.rows <= plan.max_rows);
        }
        // Frame 1: window 0 at 1 (3 rows), window 1 at 0 and 1 (4 + 3).
        assert_eq!(plan.groups[1].rows, 10);
        assert_eq!(plan.max_rows, 10);
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let (b, n, p, d, heads, f) = (3, 5, 7, 12, 4, 6);
        let mut seed = 7u64;
        let mut rnd = |len: usize| -> Vec<f32> {
            (0..len)
                .map(|_| {
                    seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    ((seed >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
                })
                .collect()
        };
        let (q, ak, av, bk, bv) = (rnd(b * n * d), rnd(f * p * d), rnd(f * p * d), rnd(n * d), rnd(n * d));
        let inv: Vec<f32> = rnd(b * n * p).into_iter().map(|v| v.abs() + 0.5).collect();
        let idx: Vec<usize> = (0..b * n).map(|i| (i / n + i % n) % f).collect();
        let dout = rnd(b * n * d);
        let x = Inputs { b, n, p, d, heads, f, q: &q, ak: &ak, av: &av, bk: &bk, bv: &bv, inv: &inv, idx: &idx };
        let run = |threads| {
            let s = forward(&x, threads).unwrap();
            let g = backward(&x, &s, &dout, threads).unwrap();
            (s.out.clone(), g.q.clone(), g.ak.clone(), g.inv.clone())
        };
        let one = run(1);
        assert!(one.0.iter().chain(&one.1).chain(&one.2).chain(&one.3).all(|v| v.is_finite()));
        assert!(one.2.iter().any(|&v| v != 0.0), "no frame gradient");
        for threads in [2, 3, 8] {
            assert!(run(threads) == one, "{threads} threads differ from one");
        }
    }

    #[test]
    fn a_bad_index_is_refused() {
        let z = [0f32; 4];
        let x = Inputs { b: 1, n: 1, p: 1, d: 4, heads: 2, f: 1, q: &z, ak: &z, av: &z, bk: &z, bv: &z, inv: &[1.0], idx: &[1] };
        let Err(e) = forward(&x, 1) else { panic!("a frame index past the frames was taken") };
        assert!(e.contains("past the batch's 1 frames"), "{e}");
    }
}
