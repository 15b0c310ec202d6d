//! Adam as PyTorch's `torch.optim.Adam` (betas 0.9/0.999, eps 1e-8, no weight
//! decay), written out so its moments can be saved and a run resumed exactly,
//! and the cosine annealing schedule of `CosineAnnealingLR`.

use std::collections::BTreeMap;

use tch::Tensor;

pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub step: i64,
    /// First and second moments, by variable name.
    pub m: BTreeMap<String, Tensor>,
    pub v: BTreeMap<String, Tensor>,
    /// Per-variable multipliers of `lr` (absent: 1): the projections a
    /// fine-tune adds learn at their own rate (`train --new-lr`).
    pub scale: BTreeMap<String, f64>,
}

impl Adam {
    pub fn new(lr: f64, vars: &BTreeMap<String, Tensor>) -> Adam {
        let z = |t: &Tensor| t.zeros_like();
        Adam { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, step: 0, m: vars.iter().map(|(k, t)| (k.clone(), z(t))).collect(), v: vars.iter().map(|(k, t)| (k.clone(), z(t))).collect(), scale: BTreeMap::new() }
    }

    /// One update of every variable that has a gradient; gradients are then zeroed.
    pub fn step(&mut self, vars: &BTreeMap<String, Tensor>) {
        let _g = tch::no_grad_guard();
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        for (name, p) in vars {
            let g = p.grad();
            if !g.defined() {
                continue;
            }
            if let (Some(m), Some(v)) = (self.m.get_mut(name), self.v.get_mut(name)) {
                let _ = m.g_mul_scalar_(self.beta1).g_add_(&(&g * (1.0 - self.beta1)));
                let _ = v.g_mul_scalar_(self.beta2).g_add_(&(&g * &g * (1.0 - self.beta2)));
                let denom = (&*v / bc2).sqrt() + self.eps;
                let mut p = p.shallow_clone();
                let lr = self.lr * self.scale.get(name).copied().unwrap_or(1.0);
                let _ = p.g_sub_(&(&*m / &denom * (lr / bc1)));
            }
            // Every gradient is zeroed here, so the next backward starts clean.
            let mut g = g;
            let _ = g.zero_();
        }
    }

    /// The moments as named tensors (`m.NAME`, `v.NAME`) for a resume file.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self.m.iter().map(|(k, t)| (format!("m.{k}"), t.shallow_clone())).collect();
        out.extend(self.v.iter().map(|(k, t)| (format!("v.{k}"), t.shallow_clone())));
        out
    }

    pub fn load_state(&mut self, named: &BTreeMap<String, Tensor>, step: i64) {
        let _g = tch::no_grad_guard();
        for (k, m) in self.m.iter_mut() {
            if let Some(t) = named.get(&format!("m.{k}")) {
                m.copy_(t);
            }
        }
        for (k, v) in self.v.iter_mut() {
            if let Some(t) = named.get(&format!("v.{k}")) {
                v.copy_(t);
            }
        }
        self.step = step;
    }
}

/// `CosineAnnealingLR(T_max = epochs, eta_min = 0)`, stepped once per epoch:
/// the learning rate of epoch `e` (0-based).
pub fn cosine_lr(base: f64, epoch: usize, epochs: usize) -> f64 {
    if epochs == 0 {
        return base;
    }
    base * 0.5 * (1.0 + (std::f64::consts::PI * epoch as f64 / epochs as f64).cos())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn cosine_schedule_as_pytorch() {
        // torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=4), lr 1.0:
        // [1.0, 0.853553, 0.5, 0.146447, 0.0]
        let want = [1.0, 0.8535533905932737, 0.5, 0.14644660940672627, 0.0];
        for (e, w) in want.iter().enumerate() {
            assert!((cosine_lr(1.0, e, 4) - w).abs() < 1e-12, "epoch {e}");
        }
        assert!((cosine_lr(9e-5, 0, 50) - 9e-5).abs() < 1e-15);
    }

    #[test]
    fn adam_matches_pytorch_on_a_quadratic() {
        // torch: p = tensor([1.0, -2.0]); opt = Adam([p], lr=0.1);
        // three steps of loss = (p**2).sum() -> p = [0.7015863, -1.7006234]
        let p = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let vars: BTreeMap<String, Tensor> = [("p".to_string(), p.shallow_clone())].into();
        let mut opt = Adam::new(0.1, &vars);
        for _ in 0..3 {
            let loss = (&p * &p).sum(Kind::Float);
            loss.backward();
            opt.step(&vars);
        }
        let v: Vec<f32> = Vec::try_from(p.detach().to_device(Device::Cpu)).unwrap();
        assert!((v[0] - 0.7015863).abs() < 1e-5 && (v[1] + 1.7006234).abs() < 1e-5, "{v:?}");
    }

    #[test]
    fn a_scaled_variable_takes_steps_that_much_larger() {
        // Adam's first step is lr * sign(gradient) whatever its size.
        let (a, b) = (Tensor::from_slice(&[1.0f32]).set_requires_grad(true), Tensor::from_slice(&[1.0f32]).set_requires_grad(true));
        let vars: BTreeMap<String, Tensor> = [("a".to_string(), a.shallow_clone()), ("b".to_string(), b.shallow_clone())].into();
        let mut opt = Adam::new(0.01, &vars);
        opt.scale.insert("b".into(), 20.0);
        (&a * &a + &b * &b).sum(Kind::Float).backward();
        opt.step(&vars);
        let (da, db) = (1.0 - a.double_value(&[0]), 1.0 - b.double_value(&[0]));
        assert!((da - 0.01).abs() < 1e-6 && (db - 0.2).abs() < 1e-5, "{da} {db}");
    }
}
