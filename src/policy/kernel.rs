//! The arithmetic under the CPU attention kernels (the engine's, in
//! `fast::attend`, and training's, in `learn::xattn`): GEMM through
//! matrixmultiply (or MKL when asked), and the row loops in eight lanes.
//!
//! The row loops run in AVX2 where the CPU has it, through intrinsics:
//! the compiler vectorises plain loops only from opt-level 2, and the test
//! profile builds this crate at 1, where they ran one float at a time. The
//! vector forms do the same operations in the same order as the scalar
//! ones (no fused multiply-add, sums in the same eight lanes), so both give
//! the same bits and a result does not depend on the CPU it ran on.

use std::ops::Range;

/// Sums and maxima in eight lanes: a float reduction in one accumulator is
/// a chain the compiler must keep in order, so it stays scalar.
pub const LANES: usize = 8;

/// The f32 values of a contiguous f32 CPU tensor, borrowed; None for any other.
pub fn f32_slice(t: &tch::Tensor) -> Option<&[f32]> {
    if t.kind() != tch::Kind::Float || t.device() != tch::Device::Cpu || !t.is_contiguous() {
        return None;
    }
    let n = t.numel();
    if n == 0 {
        return Some(&[]);
    }
    // SAFETY: the tensor is contiguous f32 on the CPU (checked), so its data
    // are n f32s; the slice borrows the tensor, which keeps them alive, and
    // the kernels' callers write to none of these tensors while they read.
    Some(unsafe { std::slice::from_raw_parts(t.data_ptr() as *const f32, n) })
}

#[cfg(test)]
thread_local! {
    /// Tests run the scalar forms on a CPU with AVX2 too.
    static SCALAR_ONLY: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

#[inline(always)]
fn avx2() -> bool {
    #[cfg(test)]
    if SCALAR_ONLY.with(|s| s.get()) {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Lane sums in lane order, plus the tail's: the scalar forms' last step.
#[inline(always)]
fn finish(acc: &[f32; LANES], tail: f32) -> f32 {
    acc.iter().sum::<f32>() + tail
}

#[inline(always)]
fn fold_max(acc: &[f32; LANES], tail: f32) -> f32 {
    acc.iter().fold(tail, |m, &x| if x > m { x } else { m })
}

#[inline(always)]
fn scalar_max(m: f32, x: f32) -> f32 {
    if x > m { x } else { m }
}

/// exp(x) for x <= 0, to about 2 ulp; a polynomial (libm's expf is a call
/// per element, and softmax's loop runs millions of times per step).
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    let x = x.max(-87.0);
    // x = k ln2 + r, |r| <= ln2 / 2
    // Adding 1.5 * 2^23 rounds to an integer, which then sits in the low
    // bits of the sum: k comes out as a float and as an integer with no
    // float-to-int conversion (a scalar instruction and a branch per element).
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let k = t - ROUND;
    let ki = t.to_bits().wrapping_sub(ROUND.to_bits());
    let r = x - k * LN2_HI - k * LN2_LO;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (EXP_C[0] + r * (EXP_C[1] + r * (EXP_C[2] + r * (EXP_C[3] + r * EXP_C[4]))))));
    p * f32::from_bits(ki.wrapping_add(127) << 23)
}

const ROUND: f32 = 12_582_912.0;
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
const EXP_C: [f32; 5] = [0.166_666_67, 0.041_666_41, 0.008_333_452, 0.001_394_796_2, 0.000_198_527_6];

#[cfg(target_arch = "x86_64")]
mod avx {
    //! The vector forms. Safety, for every function: the caller has
    //! checked that the CPU has AVX2, and every load and store is of eight
    //! floats at an index i with i + 8 <= the slice's length.
    use std::arch::x86_64::*;

    use super::{EXP_C, LANES, LN2_HI, LN2_LO, ROUND};

    #[inline(always)]
    unsafe fn load(v: &[f32], i: usize) -> __m256 {
        unsafe { _mm256_loadu_ps(v.as_ptr().add(i)) }
    }
    #[inline(always)]
    unsafe fn store(v: &mut [f32], i: usize, x: __m256) {
        unsafe { _mm256_storeu_ps(v.as_mut_ptr().add(i), x) }
    }
    #[inline(always)]
    unsafe fn lanes(x: __m256) -> [f32; LANES] {
        let mut a = [0f32; LANES];
        unsafe { _mm256_storeu_ps(a.as_mut_ptr(), x) };
        a
    }

    #[inline(always)]
    unsafe fn exp(x: __m256) -> __m256 {
        unsafe {
            let set = _mm256_set1_ps;
            let x = _mm256_max_ps(x, set(-87.0));
            let t = _mm256_add_ps(_mm256_mul_ps(x, set(std::f32::consts::LOG2_E)), set(ROUND));
            let k = _mm256_sub_ps(t, set(ROUND));
            let ki = _mm256_sub_epi32(_mm256_castps_si256(t), _mm256_set1_epi32(ROUND.to_bits() as i32));
            let r = _mm256_sub_ps(_mm256_sub_ps(x, _mm256_mul_ps(k, set(LN2_HI))), _mm256_mul_ps(k, set(LN2_LO)));
            let mut p = _mm256_add_ps(set(EXP_C[3]), _mm256_mul_ps(r, set(EXP_C[4])));
            p = _mm256_add_ps(set(EXP_C[2]), _mm256_mul_ps(r, p));
            p = _mm256_add_ps(set(EXP_C[1]), _mm256_mul_ps(r, p));
            p = _mm256_add_ps(set(EXP_C[0]), _mm256_mul_ps(r, p));
            p = _mm256_add_ps(set(0.5), _mm256_mul_ps(r, p));
            p = _mm256_add_ps(set(1.0), _mm256_mul_ps(r, p));
            p = _mm256_add_ps(set(1.0), _mm256_mul_ps(r, p));
            let scale = _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(ki, _mm256_set1_epi32(127)), 23));
            _mm256_mul_ps(p, scale)
        }
    }

    /// Runs `f` over every full chunk of eight, returning where the tail starts.
    macro_rules! chunks {
        ($n:expr, $i:ident, $body:block) => {{
            let mut $i = 0;
            while $i + LANES <= $n {
                $body
                $i += LANES;
            }
            $i
        }};
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn dot(a: &[f32], b: &[f32]) -> ([f32; LANES], usize) {
        let n = a.len().min(b.len());
        let mut acc = _mm256_setzero_ps();
        let end = chunks!(n, i, { acc = _mm256_add_ps(acc, _mm256_mul_ps(unsafe { load(a, i) }, unsafe { load(b, i) })) });
        (unsafe { lanes(acc) }, end)
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn sum(v: &[f32]) -> ([f32; LANES], usize) {
        let mut acc = _mm256_setzero_ps();
        let end = chunks!(v.len(), i, { acc = _mm256_add_ps(acc, unsafe { load(v, i) }) });
        (unsafe { lanes(acc) }, end)
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn max(v: &[f32]) -> ([f32; LANES], usize) {
        let mut acc = _mm256_set1_ps(f32::NEG_INFINITY);
        // max_ps(x, m) is x > m ? x : m, as the scalar form.
        let end = chunks!(v.len(), i, { acc = _mm256_max_ps(unsafe { load(v, i) }, acc) });
        (unsafe { lanes(acc) }, end)
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn add_then_scale(y: &mut [f32], c: f32, inv: &[f32], s: &mut [f32]) -> usize {
        let n = y.len().min(inv.len()).min(s.len());
        let c = _mm256_set1_ps(c);
        chunks!(n, i, {
            let yi = _mm256_add_ps(unsafe { load(y, i) }, c);
            unsafe { store(y, i, yi) };
            unsafe { store(s, i, _mm256_mul_ps(yi, load(inv, i))) };
        })
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn shift_scale_max(y: &mut [f32], c: f32, inv: &[f32]) -> ([f32; LANES], usize) {
        let n = y.len().min(inv.len());
        let c = _mm256_set1_ps(c);
        let mut acc = _mm256_set1_ps(f32::NEG_INFINITY);
        let end = chunks!(n, i, {
            let v = _mm256_mul_ps(_mm256_add_ps(unsafe { load(y, i) }, c), unsafe { load(inv, i) });
            unsafe { store(y, i, v) };
            acc = _mm256_max_ps(v, acc);
        });
        (unsafe { lanes(acc) }, end)
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn exp_shifted(v: &mut [f32], m: f32) -> ([f32; LANES], usize) {
        let m = _mm256_set1_ps(m);
        let mut acc = _mm256_setzero_ps();
        let end = chunks!(v.len(), i, {
            let e = unsafe { exp(_mm256_sub_ps(load(v, i), m)) };
            unsafe { store(v, i, e) };
            acc = _mm256_add_ps(acc, e);
        });
        (unsafe { lanes(acc) }, end)
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn exp_weigh(v: &mut [f32], m: f32, inv: &[f32]) -> ([f32; LANES], [f32; LANES], usize) {
        let n = v.len().min(inv.len());
        let m = _mm256_set1_ps(m);
        let (mut se, mut sw) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        let end = chunks!(n, i, {
            let e = unsafe { exp(_mm256_sub_ps(load(v, i), m)) };
            let w = _mm256_mul_ps(e, unsafe { load(inv, i) });
            unsafe { store(v, i, w) };
            se = _mm256_add_ps(se, e);
            sw = _mm256_add_ps(sw, w);
        });
        (unsafe { lanes(se) }, unsafe { lanes(sw) }, end)
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn scale_weigh(p: &mut [f32], l: f32, inv: &[f32], s: &mut [f32]) -> ([f32; LANES], usize) {
        let n = p.len().min(inv.len()).min(s.len());
        let l = _mm256_set1_ps(l);
        let mut acc = _mm256_setzero_ps();
        let end = chunks!(n, i, {
            let pi = _mm256_mul_ps(unsafe { load(p, i) }, l);
            unsafe { store(p, i, pi) };
            let si = _mm256_mul_ps(pi, unsafe { load(inv, i) });
            unsafe { store(s, i, si) };
            acc = _mm256_add_ps(acc, si);
        });
        (unsafe { lanes(acc) }, end)
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn product(a: &mut [f32], p: &[f32], inv: &[f32]) -> ([f32; LANES], usize) {
        let n = a.len().min(p.len()).min(inv.len());
        let mut acc = _mm256_setzero_ps();
        let end = chunks!(n, i, {
            let v = _mm256_mul_ps(unsafe { load(p, i) }, unsafe { load(inv, i) });
            unsafe { store(a, i, v) };
            acc = _mm256_add_ps(acc, v);
        });
        (unsafe { lanes(acc) }, end)
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn axpy(o: &mut [f32], a: f32, x: &[f32]) -> usize {
        let n = o.len().min(x.len());
        let a = _mm256_set1_ps(a);
        chunks!(n, i, { unsafe { store(o, i, _mm256_add_ps(load(o, i), _mm256_mul_ps(a, load(x, i)))) } })
    }

    #[target_feature(enable = "avx2")]
    pub unsafe fn softmax_back(dp: &mut [f32], pr: &[f32], inv: &[f32], y: &[f32], dinv: &mut [f32], e: f32, dt: f32) -> ([f32; LANES], usize) {
        let n = dp.len().min(pr.len()).min(inv.len()).min(y.len()).min(dinv.len());
        let (e, dt) = (_mm256_set1_ps(e), _mm256_set1_ps(dt));
        let mut acc = _mm256_setzero_ps();
        let end = chunks!(n, i, {
            let (pj, ij) = unsafe { (load(pr, i), load(inv, i)) };
            let dpp = _mm256_add_ps(unsafe { load(dp, i) }, e);
            let ds = _mm256_mul_ps(pj, _mm256_sub_ps(_mm256_mul_ps(dpp, ij), dt));
            let di = _mm256_add_ps(unsafe { load(dinv, i) }, _mm256_add_ps(_mm256_mul_ps(dpp, pj), _mm256_mul_ps(ds, unsafe { load(y, i) })));
            unsafe { store(dinv, i, di) };
            let out = _mm256_mul_ps(ds, ij);
            unsafe { store(dp, i, out) };
            acc = _mm256_add_ps(acc, out);
        });
        (unsafe { lanes(acc) }, end)
    }
}

/// The AVX2 form where the CPU has it, else the scalar one (which may
/// `return` the whole function's answer itself).
macro_rules! vector_or {
    ($vector:expr, $scalar:block) => {{
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: the CPU has AVX2 (checked), all the vector forms need.
            if avx2() { unsafe { $vector } } else { $scalar }
        }
        #[cfg(not(target_arch = "x86_64"))]
        $scalar
    }};
}

/// The dot product of two rows (of the shorter's length).
#[inline(always)]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let (acc, end) = vector_or!(avx::dot(a, b), {
        let mut acc = [0f32; LANES];
        let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
        for (x, y) in ca.zip(cb) {
            for l in 0..LANES {
                acc[l] += x[l] * y[l];
            }
        }
        (acc, n - n % LANES)
    });
    finish(&acc, a[end..].iter().zip(&b[end..]).map(|(x, y)| x * y).sum())
}

#[inline(always)]
pub fn sum(v: &[f32]) -> f32 {
    let (acc, end) = vector_or!(avx::sum(v), {
        let mut acc = [0f32; LANES];
        for x in v.chunks_exact(LANES) {
            for l in 0..LANES {
                acc[l] += x[l];
            }
        }
        (acc, v.len() - v.len() % LANES)
    });
    finish(&acc, v[end..].iter().sum())
}

#[inline(always)]
pub fn max(v: &[f32]) -> f32 {
    let (acc, end) = vector_or!(avx::max(v), {
        let mut acc = [f32::NEG_INFINITY; LANES];
        for x in v.chunks_exact(LANES) {
            for l in 0..LANES {
                acc[l] = scalar_max(acc[l], x[l]);
            }
        }
        (acc, v.len() - v.len() % LANES)
    });
    fold_max(&acc, v[end..].iter().fold(f32::NEG_INFINITY, |m, &x| scalar_max(m, x)))
}

/// y += c, then s = y * inv, element by element.
#[inline(always)]
pub fn add_then_scale(y: &mut [f32], c: f32, inv: &[f32], s: &mut [f32]) {
    let n = y.len().min(inv.len()).min(s.len());
    let end = vector_or!(avx::add_then_scale(y, c, inv, s), { 0 });
    for j in end..n {
        y[j] += c;
        s[j] = y[j] * inv[j];
    }
}

/// y = (y + c) * inv, element by element; the largest of the results.
#[inline(always)]
pub fn shift_scale_max(y: &mut [f32], c: f32, inv: &[f32]) -> f32 {
    let n = y.len().min(inv.len());
    let (acc, end) = vector_or!(avx::shift_scale_max(y, c, inv), { ([f32::NEG_INFINITY; LANES], 0) });
    let mut tail = f32::NEG_INFINITY;
    for j in end..n {
        y[j] = (y[j] + c) * inv[j];
        tail = scalar_max(tail, y[j]);
    }
    fold_max(&acc, tail)
}

/// v = exp(v - m) (every v <= m); their sum, as `sum` of the result.
#[inline(always)]
pub fn exp_shifted(v: &mut [f32], m: f32) -> f32 {
    let (acc, end) = vector_or!(avx::exp_shifted(v, m), {
        for x in v.iter_mut() {
            *x = exp_nonpositive(*x - m);
        }
        return sum(v);
    });
    for x in v[end..].iter_mut() {
        *x = exp_nonpositive(*x - m);
    }
    finish(&acc, v[end..].iter().sum())
}

/// e = exp(v - m), v = e * inv; the sums of e and of the new v.
#[inline(always)]
pub fn exp_weigh(v: &mut [f32], m: f32, inv: &[f32]) -> (f32, f32) {
    let n = v.len().min(inv.len());
    let (se, sw, end) = vector_or!(avx::exp_weigh(v, m, inv), {
        for x in &mut v[..n] {
            *x = exp_nonpositive(*x - m);
        }
        let se = sum(&v[..n]);
        for (x, i) in v[..n].iter_mut().zip(inv) {
            *x *= i;
        }
        return (se, sum(&v[..n]));
    });
    let (mut te, mut tw) = (0f32, 0f32);
    for j in end..n {
        let e = exp_nonpositive(v[j] - m);
        v[j] = e * inv[j];
        te += e;
        tw += v[j];
    }
    (finish(&se, te), finish(&sw, tw))
}

/// p *= l, then s = p * inv; the sum of s, as `sum` of it.
#[inline(always)]
pub fn scale_weigh(p: &mut [f32], l: f32, inv: &[f32], s: &mut [f32]) -> f32 {
    let n = p.len().min(inv.len()).min(s.len());
    let (acc, end) = vector_or!(avx::scale_weigh(p, l, inv, s), {
        for j in 0..n {
            p[j] *= l;
            s[j] = p[j] * inv[j];
        }
        return sum(&s[..n]);
    });
    for j in end..n {
        p[j] *= l;
        s[j] = p[j] * inv[j];
    }
    finish(&acc, s[end..n].iter().sum())
}

/// a = p * inv; the sum of a, as `sum` of it.
#[inline(always)]
pub fn product(a: &mut [f32], p: &[f32], inv: &[f32]) -> f32 {
    let n = a.len().min(p.len()).min(inv.len());
    let (acc, end) = vector_or!(avx::product(a, p, inv), {
        for j in 0..n {
            a[j] = p[j] * inv[j];
        }
        return sum(&a[..n]);
    });
    for j in end..n {
        a[j] = p[j] * inv[j];
    }
    finish(&acc, a[end..n].iter().sum())
}

/// o += a * x, element by element.
#[inline(always)]
pub fn axpy(o: &mut [f32], a: f32, x: &[f32]) {
    let n = o.len().min(x.len());
    let end = vector_or!(avx::axpy(o, a, x), { 0 });
    for j in end..n {
        o[j] += a * x[j];
    }
}

/// One row of softmax's backward through the scaled scores (training's
/// kernel): with dpp = dp + e and ds = p (dpp inv - dt), dinv += dpp p + ds y
/// and dp = ds inv; the sum of the new dp, as `sum` of it.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn softmax_back(dp: &mut [f32], pr: &[f32], inv: &[f32], y: &[f32], dinv: &mut [f32], e: f32, dt: f32) -> f32 {
    let n = dp.len().min(pr.len()).min(inv.len()).min(y.len()).min(dinv.len());
    let (acc, end) = vector_or!(avx::softmax_back(dp, pr, inv, y, dinv, e, dt), {
        for j in 0..n {
            let dpp = dp[j] + e;
            let ds = pr[j] * (dpp * inv[j] - dt);
            dinv[j] += dpp * pr[j] + ds * y[j];
            dp[j] = ds * inv[j];
        }
        return sum(&dp[..n]);
    });
    for j in end..n {
        let dpp = dp[j] + e;
        let ds = pr[j] * (dpp * inv[j] - dt);
        dinv[j] += dpp * pr[j] + ds * y[j];
        dp[j] = ds * inv[j];
    }
    finish(&acc, dp[end..n].iter().sum())
}

/// The factored inputs of a cross-attention kernel, f32, row-major:
/// training's batches (`learn::xattn`) and the engine's one window
/// (`fast::attend`, B = 1, its frames the ring's slots).
pub struct Inputs<'a> {
    /// Windows, positions per window, tokens per frame, width, heads.
    pub b: usize,
    pub n: usize,
    pub p: usize,
    pub d: usize,
    pub heads: usize,
    /// Distinct frames.
    pub f: usize,
    /// Queries [B, N, d], already multiplied by 1/sqrt(d / heads).
    pub q: &'a [f32],
    /// Frame projections for keys and values, head-major [heads, F, P, d/heads]
    /// (so each head's rows are contiguous, and so are their gradients).
    pub ak: &'a [f32],
    pub av: &'a [f32],
    /// Position projections [N, d].
    pub bk: &'a [f32],
    pub bv: &'a [f32],
    /// LayerNorm 1/sigma [B, N, P].
    pub inv: &'a [f32],
    /// Frame of each window position [B, N], each < F.
    pub idx: &'a [usize],
}

impl Inputs<'_> {
    /// Refuses inconsistent shapes or an index past the frames (a bug in
    /// the caller, but the kernel must not read out of bounds).
    pub fn check(&self) -> Result<(), String> {
        let (b, n, p, d, f) = (self.b, self.n, self.p, self.d, self.f);
        let ok = self.heads > 0
            && d % self.heads == 0
            && self.q.len() == b * n * d
            && self.ak.len() == f * p * d
            && self.av.len() == f * p * d
            && p > 0
            && self.bk.len() == n * d
            && self.bv.len() == n * d
            && self.inv.len() == b * n * p
            && self.idx.len() == b * n;
        if !ok {
            return Err(format!("cross-attention kernel: inconsistent shapes (B {b}, N {n}, P {p}, d {d}, F {f}, heads {})", self.heads));
        }
        match self.idx.iter().find(|&&i| i >= f) {
            Some(i) => Err(format!("cross-attention kernel: frame index {i} is past the batch's {f} frames")),
            None => Ok(()),
        }
    }
    pub fn hd(&self) -> usize {
        self.d / self.heads
    }
    /// Where frame f's rows for head h start in `ak` and `av`.
    pub fn frame(&self, h: usize, f: usize) -> usize {
        (h * self.f + f) * self.p * self.hd()
    }
}

/// MKL's sgemm, from the libtorch the binary already loads (PyTorch's
/// x86 wheels carry it): on these small operands its no-copy kernels beat
/// matrixmultiply's pack-then-multiply, by about a tenth of a paper step.
/// The engine's kernel uses it (`Gemm::Fast`); training only with
/// `CATHNAV_GEMM=mkl` (`Gemm::Reproducible`): MKL may pick its kernels by the
/// operands' memory alignment (short of its process-wide reproducibility
/// mode), which the pooled buffers do not fix, so two runs of one seed
/// could differ in the last bits; matrixmultiply packs into its own
/// buffers and always adds in the same order. Looked up at run time, so a
/// libtorch without MKL falls back to matrixmultiply.
type FortranSgemm =
    unsafe extern "C" fn(*const libc::c_char, *const libc::c_char, *const libc::c_int, *const libc::c_int, *const libc::c_int, *const f32, *const f32, *const libc::c_int, *const f32, *const libc::c_int, *const f32, *mut f32, *const libc::c_int);
// The exported name is the Fortran binding: its argument by reference.
type SetThreadsLocal = unsafe extern "C" fn(*const libc::c_int) -> libc::c_int;

pub(crate) struct Mkl {
    sgemm: FortranSgemm,
    threads_local: SetThreadsLocal,
}

pub(crate) fn mkl() -> Option<&'static Mkl> {
    static MKL: std::sync::OnceLock<Option<Mkl>> = std::sync::OnceLock::new();
    MKL.get_or_init(|| {
        // SAFETY: dlsym with RTLD_DEFAULT only looks a name up; the two
        // symbols are MKL's LP64 Fortran sgemm and its per-thread setting,
        // whose C signatures are the types above. A 2x2 product checks it.
        let mkl = unsafe {
            let g = libc::dlsym(libc::RTLD_DEFAULT, c"sgemm_".as_ptr());
            let t = libc::dlsym(libc::RTLD_DEFAULT, c"mkl_set_num_threads_local".as_ptr());
            if g.is_null() || t.is_null() {
                return None;
            }
            Mkl { sgemm: std::mem::transmute::<*mut libc::c_void, FortranSgemm>(g), threads_local: std::mem::transmute::<*mut libc::c_void, SetThreadsLocal>(t) }
        };
        let (a, b) = ([1f32, 2.0, 3.0, 4.0], [5f32, 6.0, 7.0, 8.0]);
        let mut c = [0f32; 4];
        mkl_gemm(&mkl, 2, 2, 2, &a, 2, 1, &b, 1, 2, 0.0, &mut c, 2);
        (c == [17.0, 23.0, 39.0, 53.0]).then_some(mkl)
    })
    .as_ref()
}

/// Which GEMM a kernel multiplies with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Gemm {
    /// matrixmultiply: the same bits on every run (training's).
    Reproducible,
    /// MKL where it is found (the engine's): on the engine's small
    /// operands matrixmultiply spends more time packing them than
    /// multiplying. libtorch's own products (the encoder, the temporal
    /// layers) are MKL's already, with the same last-bit freedom.
    Fast,
}

impl Gemm {
    /// `CATHNAV_GEMM=mkl` or `=matrixmultiply` sets both kinds; unset, each its own.
    pub(crate) fn mkl(self) -> Option<&'static Mkl> {
        static WANTED: std::sync::OnceLock<Option<bool>> = std::sync::OnceLock::new();
        let wanted = *WANTED.get_or_init(|| match std::env::var("CATHNAV_GEMM").as_deref() {
            Ok("mkl") => Some(true),
            Ok("matrixmultiply") => Some(false),
            _ => None,
        });
        if wanted.unwrap_or(self == Gemm::Fast) { mkl() } else { None }
    }
}

/// Each kernel thread multiplies on its own: MKL must not open a team of
/// its own inside it. Only for threads the kernel spawned: the setting
/// stays with the thread.
pub fn single_threaded_gemm() {
    if let Some(m) = mkl() {
        // SAFETY: sets a thread-local MKL setting; no memory is touched.
        unsafe {
            (m.threads_local)(&1);
        }
    }
}

pub const WORKER_FAILED: &str = "cross-attention kernel: a worker thread failed";

/// Runs `work` on every item (a group of heads, with what it owns), each
/// on its own thread; the results in item order, None if any panicked.
/// (Running the last on the calling thread instead measured no faster.)
pub fn on_threads<I: Send, T: Send>(items: Vec<I>, work: impl Fn(I) -> Vec<T> + Sync) -> Option<Vec<T>> {
    let work = &work;
    std::thread::scope(|s| {
        let handles: Vec<_> = items
            .into_iter()
            .map(|item| {
                s.spawn(move || {
                    single_threaded_gemm();
                    work(item)
                })
            })
            .collect();
        let mut all = Vec::new();
        for h in handles {
            all.extend(h.join().ok()?);
        }
        Some(all)
    })
}

/// Per-head column blocks [rows, hd], in head order, into one [rows, d].
pub fn interleave_into<'a>(parts: impl Iterator<Item = &'a [f32]>, d: usize, hd: usize, dst: &mut [f32]) {
    for (h, part) in parts.enumerate() {
        for (row, src) in part.chunks(hd).enumerate() {
            dst[row * d + h * hd..row * d + (h + 1) * hd].copy_from_slice(src);
        }
    }
}

/// Heads split among threads, as even as they go.
pub fn head_groups(heads: usize, threads: usize) -> Vec<Range<usize>> {
    let t = threads.clamp(1, heads.max(1));
    (0..t).map(|i| (i * heads / t)..((i + 1) * heads / t)).collect()
}

/// Row-major C [m, n] (unit column stride) = A B + beta C through MKL's
/// column-major sgemm: C^T = B^T A^T. Each operand has one unit stride.
#[allow(clippy::too_many_arguments)]
pub(crate) fn mkl_gemm(m_: &Mkl, m: usize, k: usize, n: usize, a: &[f32], rsa: usize, csa: usize, b: &[f32], rsb: usize, csb: usize, beta: f32, c: &mut [f32], rsc: usize) -> bool {
    let (ta, lda) = match (csb, rsb) {
        (1, r) => (b'N', r),
        (cs, 1) => (b'T', cs),
        _ => return false,
    };
    let (tb, ldb) = match (csa, rsa) {
        (1, r) => (b'N', r),
        (cs, 1) => (b'T', cs),
        _ => return false,
    };
    // MKL refuses (with a message, leaving C) a leading dimension shorter
    // than the stored matrix's rows: leave those to matrixmultiply.
    let first_rows = if ta == b'N' { n } else { k };
    let second_rows = if tb == b'N' { k } else { m };
    if lda < first_rows || ldb < second_rows || rsc < n {
        return false;
    }
    let int = |v: usize| libc::c_int::try_from(v.max(1)).ok();
    let (Some(mi), Some(ni), Some(ki), Some(lda), Some(ldb), Some(ldc)) = (int(n), int(m), int(k), int(lda), int(ldb), int(rsc)) else { return false };
    let (ta, tb) = (ta as libc::c_char, tb as libc::c_char);
    let alpha = 1f32;
    // SAFETY: the caller has checked every index against the slices; the
    // leading dimensions are the strides, so MKL reads and writes only those.
    unsafe {
        (m_.sgemm)(&ta, &tb, &mi, &ni, &ki, &alpha, b.as_ptr(), &lda, a.as_ptr(), &ldb, &beta, c.as_mut_ptr(), &ldc);
    }
    true
}

/// C = A B + beta C over strided matrices; the slices bound every access.
#[allow(clippy::too_many_arguments)]
pub fn gemm(m: usize, k: usize, n: usize, a: &[f32], rsa: usize, csa: usize, b: &[f32], rsb: usize, csb: usize, beta: f32, c: &mut [f32], rsc: usize, csc: usize) {
    gemm_with(Gemm::Reproducible, m, k, n, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc)
}

/// `gemm` through the chosen GEMM.
#[allow(clippy::too_many_arguments)]
pub fn gemm_with(how: Gemm, m: usize, k: usize, n: usize, a: &[f32], rsa: usize, csa: usize, b: &[f32], rsb: usize, csb: usize, beta: f32, c: &mut [f32], rsc: usize, csc: usize) {
    if m == 0 || n == 0 {
        return;
    }
    let last = |r: usize, rs: usize, cols: usize, cs: usize| (r - 1) * rs + (cols - 1) * cs;
    assert!(k == 0 || (last(m, rsa, k, csa) < a.len() && last(k, rsb, n, csb) < b.len()), "gemm operand out of bounds");
    assert!(last(m, rsc, n, csc) < c.len(), "gemm output out of bounds");
    if k > 0
        && csc == 1
        && let Some(mk) = how.mkl()
        && mkl_gemm(mk, m, k, n, a, rsa, csa, b, rsb, csb, beta, c, rsc)
    {
        return;
    }
    // SAFETY: every index touched is within the slices (checked above), and
    // C's strides are non-zero and C does not alias A or B (&mut borrow).
    unsafe {
        matrixmultiply::sgemm(m, k, n, 1.0, a.as_ptr(), rsa as isize, csa as isize, b.as_ptr(), rsb as isize, csb as isize, beta, c.as_mut_ptr(), rsc as isize, csc as isize);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rows of awkward lengths (a tail after the lanes, shorter than them).
    fn rows() -> Vec<Vec<f32>> {
        [0usize, 3, 8, 13, 64, 257].iter().map(|&n| (0..n).map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0).collect()).collect()
    }

    #[test]
    fn the_vector_loops_give_the_scalar_forms_bits() {
        for scalar in [false, true] {
            SCALAR_ONLY.with(|s| s.set(scalar));
            the_loops_give_the_scalar_forms_bits();
        }
        SCALAR_ONLY.with(|s| s.set(false));
    }

    fn the_loops_give_the_scalar_forms_bits() {
        for v in rows() {
            let n = v.len();
            let inv: Vec<f32> = (0..n).map(|i| 0.5 + (i % 7) as f32 / 9.0).collect();
            let m = v.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            // The scalar forms, written out as the training kernel had them.
            let lane_sum = |x: &[f32]| {
                let mut acc = [0f32; LANES];
                for c in x.chunks_exact(LANES) {
                    for l in 0..LANES {
                        acc[l] += c[l];
                    }
                }
                acc.iter().sum::<f32>() + x.chunks_exact(LANES).remainder().iter().sum::<f32>()
            };
            let lane_dot = |a: &[f32], b: &[f32]| {
                let prod: Vec<f32> = a.iter().zip(b).map(|(x, y)| x * y).collect();
                lane_sum(&prod)
            };
            assert_eq!(sum(&v).to_bits(), lane_sum(&v).to_bits(), "sum of {n}");
            assert_eq!(dot(&v, &inv).to_bits(), lane_dot(&v, &inv).to_bits(), "dot of {n}");
            if n > 0 {
                assert_eq!(max(&v), m, "max of {n}");
            }
            let mut e = v.clone();
            let s = exp_shifted(&mut e, m.max(0.0));
            for (a, b) in e.iter().zip(&v) {
                assert_eq!(a.to_bits(), exp_nonpositive(b - m.max(0.0)).to_bits(), "exp of {n}");
            }
            assert_eq!(s.to_bits(), lane_sum(&e).to_bits());
            let (mut y, mut s1) = (v.clone(), vec![0f32; n]);
            add_then_scale(&mut y, 0.25, &inv, &mut s1);
            for j in 0..n {
                assert_eq!(y[j].to_bits(), (v[j] + 0.25).to_bits());
                assert_eq!(s1[j].to_bits(), ((v[j] + 0.25) * inv[j]).to_bits());
            }
            let mut z = v.clone();
            let mx = shift_scale_max(&mut z, 0.25, &inv);
            assert_eq!(z, s1);
            if n > 0 {
                assert_eq!(mx, s1.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)));
            }
            let mut w = v.clone();
            let (se, sw) = exp_weigh(&mut w, m.max(0.0), &inv);
            let ev: Vec<f32> = v.iter().map(|x| exp_nonpositive(x - m.max(0.0))).collect();
            let wv: Vec<f32> = ev.iter().zip(&inv).map(|(a, b)| a * b).collect();
            assert_eq!(w, wv);
            assert_eq!((se.to_bits(), sw.to_bits()), (lane_sum(&ev).to_bits(), lane_sum(&wv).to_bits()));
            let (mut p, mut s2) = (v.clone(), vec![0f32; n]);
            let r = scale_weigh(&mut p, 0.3, &inv, &mut s2);
            let pv: Vec<f32> = v.iter().map(|x| x * 0.3).collect();
            assert_eq!(p, pv);
            assert_eq!(r.to_bits(), lane_sum(&s2).to_bits());
            let mut a = vec![0f32; n];
            assert_eq!(product(&mut a, &v, &inv).to_bits(), lane_sum(&a).to_bits());
            let mut o = inv.clone();
            axpy(&mut o, 0.7, &v);
            for j in 0..n {
                assert_eq!(o[j].to_bits(), (inv[j] + 0.7 * v[j]).to_bits());
            }
            let (mut dp, mut dinv) = (v.clone(), inv.clone());
            let r = softmax_back(&mut dp, &ev, &inv, &s1, &mut dinv, 0.1, 0.2);
            for j in 0..n {
                let dpp = v[j] + 0.1;
                let ds = ev[j] * (dpp * inv[j] - 0.2);
                assert_eq!(dinv[j].to_bits(), (inv[j] + (dpp * ev[j] + ds * s1[j])).to_bits());
                assert_eq!(dp[j].to_bits(), (ds * inv[j]).to_bits());
            }
            assert_eq!(r.to_bits(), lane_sum(&dp).to_bits());
        }
    }

    #[test]
    fn exp_matches_libm_where_softmax_reads_it() {
        let xs: Vec<f32> = (0..=86_900).map(|i| -(i as f32) * 0.001).collect();
        let mut v = xs.clone();
        exp_shifted(&mut v, 0.0);
        for (&x, &a) in xs.iter().zip(&v) {
            let b = x.exp();
            assert!((a - b).abs() <= 4.0 * f32::EPSILON * b, "exp({x}): {a} against {b}");
            assert_eq!(a.to_bits(), exp_nonpositive(x).to_bits(), "exp({x}) in lanes and alone");
        }
        // Below, a weight of 1e-38 against a row maximum's 1: nothing.
        let mut low = [-87.5f32, -100.0, -1e30, f32::NEG_INFINITY, -87.5, -100.0, -1e30, f32::NEG_INFINITY, -90.0];
        exp_shifted(&mut low, 0.0);
        for x in low {
            assert!(x <= 1.7e-38, "exp: {x}");
        }
    }

    #[test]
    fn mkl_is_found_and_agrees_with_matrixmultiply_on_every_layout_the_kernels_use() {
        // PyTorch's x86 wheels carry MKL (`CATHNAV_GEMM=mkl` uses it).
        let Some(mk) = mkl() else { panic!("MKL's sgemm_ was not found in the loaded libtorch") };
        let (m, k, n) = (7, 5, 9);
        let a: Vec<f32> = (0..m * k * 3).map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0).collect();
        let b: Vec<f32> = (0..k * n * 3).map(|i| ((i * 19 % 29) as f32 - 14.0) / 9.0).collect();
        // (rsa, csa) and (rsb, csb): row-major, transposed, and with a row stride past the width.
        let a_layouts = [(k, 1), (1, m), (2 * k, 1), (1, 2 * m)];
        let b_layouts = [(n, 1), (1, k), (3 * n, 1), (1, 2 * k)];
        // A row stride below the width (rows overlapping) is MKL's to refuse: matrixmultiply takes it.
        let mut c = vec![0f32; m * n];
        assert!(!mkl_gemm(mk, m, k, n, &a, k, 1, &b, n - 1, 1, 0.0, &mut c, n), "a short leading dimension reached MKL");
        for &(rsa, csa) in &a_layouts {
            for &(rsb, csb) in &b_layouts {
                for beta in [0.0, 1.0] {
                    let rsc = n + 2;
                    let c0: Vec<f32> = (0..m * rsc).map(|i| (i % 5) as f32).collect();
                    let (mut c1, mut c2) = (c0.clone(), c0.clone());
                    assert!(mkl_gemm(mk, m, k, n, &a, rsa, csa, &b, rsb, csb, beta, &mut c1, rsc));
                    unsafe {
                        matrixmultiply::sgemm(m, k, n, 1.0, a.as_ptr(), rsa as isize, csa as isize, b.as_ptr(), rsb as isize, csb as isize, beta, c2.as_mut_ptr(), rsc as isize, 1);
                    }
                    for (i, (x, y)) in c1.iter().zip(&c2).enumerate() {
                        assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "layout a ({rsa},{csa}) b ({rsb},{csb}) beta {beta}: element {i} {x} against {y}");
                    }
                }
            }
        }
    }

    #[test]
    fn head_groups_cover_every_head_once() {
        for heads in 1..8 {
            for threads in 1..5 {
                let g = head_groups(heads, threads);
                let all: Vec<usize> = g.iter().flat_map(|r| r.clone()).collect();
                assert_eq!(all, (0..heads).collect::<Vec<_>>());
            }
        }
    }
}
