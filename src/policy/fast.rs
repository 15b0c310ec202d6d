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
        let cfg = HeadConfig { dim: 48, seq_len: 7, tokens: 9, heads: 4, layers: 1, temporal_heads: 4, ffn: 32, mlp: vec![16], positions: false, horizon: 1, goal_skip: false, goal_query: false, goal_relative: false, goal_patches: false };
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
}
