//! The actor–critic loss and its gradient w.r.t. logits and values.

use serde::{Deserialize, Serialize};

use crate::dist::Categorical;
use crate::num::Real;
use crate::{Error, Result};

/// Loss weights. Defaults are the paper's: value 0.5, entropy 0.001.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossConfig {
    pub vf_coef: f64,
    pub ent_coef: f64,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self { vf_coef: 0.5, ent_coef: 0.001 }
    }
}

impl LossConfig {
    pub fn validate(&self) -> Result<()> {
        if self.vf_coef.is_nan() || self.vf_coef < 0.0 {
            return Err(Error::config("loss.vf_coef", "must be >= 0"));
        }
        if self.ent_coef.is_nan() || self.ent_coef < 0.0 {
            return Err(Error::config("loss.ent_coef", "must be >= 0"));
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossStats {
    pub total: f64,
    pub policy: f64,
    pub value: f64,
    pub entropy: f64,
}

/// `mean (V − target)²` and its gradient, written into `dv`.
pub fn value_loss<T: Real>(values: &[T], targets: &[T], dv: &mut [T]) -> T {
    let n = T::c(values.len() as f64);
    let mut l = T::zero();
    for ((d, &v), &t) in dv.iter_mut().zip(values).zip(targets) {
        let e = v - t;
        l += e * e;
        *d = T::c(2.0) * e / n;
    }
    l / n
}

/// `L = mean[−A log π(a)] + c_v · mean[(V − v_s)²] − c_e · mean[H(π)]`.
///
/// `logits` is `N × A` row-major; advantages and targets are constants (the
/// caller computes them, e.g. by V-trace, without gradient). Gradients are
/// written into `dlogits` and `dvalues`.
#[allow(clippy::too_many_arguments)]
pub fn actor_critic_loss<T: Real>(
    logits: &[T],
    values: &[T],
    actions: &[u32],
    advantages: &[T],
    targets: &[T],
    cfg: &LossConfig,
    dlogits: &mut [T],
    dvalues: &mut [T],
) -> LossStats {
    let n = values.len();
    let a = logits.len() / n;
    assert!(actions.len() == n && advantages.len() == n && targets.len() == n && dlogits.len() == logits.len());
    let inv_n = T::c(1.0 / n as f64);
    let ent = T::c(cfg.ent_coef);
    let (mut pg, mut h) = (0.0, 0.0);
    let mut c = Categorical::from_logits(&logits[..a]);
    for (k, (row, drow)) in logits.chunks_exact(a).zip(dlogits.chunks_exact_mut(a)).enumerate() {
        c.set_logits(row);
        let act = actions[k] as usize;
        pg -= (advantages[k] * c.log_prob(act)).f64();
        h += c.entropy().f64();
        drow.fill(T::zero());
        c.grad_log_prob(act, -advantages[k] * inv_n, drow);
        c.grad_entropy(-ent * inv_n, drow);
    }
    let v = value_loss(values, targets, dvalues);
    dvalues.iter_mut().for_each(|d| *d *= T::c(cfg.vf_coef));
    let (policy, entropy, value) = (pg / n as f64, h / n as f64, v.f64());
    LossStats { total: policy + cfg.vf_coef * value - cfg.ent_coef * entropy, policy, value, entropy }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn gradients_match_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (n, a) = (6, 3);
        let logits: Vec<f64> = (0..n * a).map(|_| rng.random_range(-2.0..2.0)).collect();
        let values: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let actions: Vec<u32> = (0..n).map(|_| rng.random_range(0..a as u32)).collect();
        let adv: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let tgt: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        // A large entropy weight so its gradient is visible in the check.
        let cfg = LossConfig { vf_coef: 0.5, ent_coef: 0.3 };
        let loss = |l: &[f64], v: &[f64]| {
            let (mut dl, mut dv) = (vec![0.0; n * a], vec![0.0; n]);
            actor_critic_loss(l, v, &actions, &adv, &tgt, &cfg, &mut dl, &mut dv).total
        };
        let (mut dl, mut dv) = (vec![0.0; n * a], vec![0.0; n]);
        actor_critic_loss(&logits, &values, &actions, &adv, &tgt, &cfg, &mut dl, &mut dv);
        let eps = 1e-6;
        for i in 0..n * a {
            let mut p = logits.clone();
            p[i] += eps;
            let up = loss(&p, &values);
            p[i] -= 2.0 * eps;
            let fd = (up - loss(&p, &values)) / (2.0 * eps);
            assert!((fd - dl[i]).abs() < 1e-8, "logit {i}: {fd} vs {}", dl[i]);
        }
        for i in 0..n {
            let mut p = values.clone();
            p[i] += eps;
            let up = loss(&logits, &p);
            p[i] -= 2.0 * eps;
            let fd = (up - loss(&logits, &p)) / (2.0 * eps);
            assert!((fd - dv[i]).abs() < 1e-8, "value {i}: {fd} vs {}", dv[i]);
        }
        // The value loss on its own.
        let mut g = vec![0.0; n];
        value_loss(&values, &tgt, &mut g);
        for i in 0..n {
            let mut p = values.clone();
            p[i] += eps;
            let up = value_loss(&p, &tgt, &mut vec![0.0; n]);
            p[i] -= 2.0 * eps;
            let fd = (up - value_loss(&p, &tgt, &mut vec![0.0; n])) / (2.0 * eps);
            assert!((fd - g[i]).abs() < 1e-8);
        }
    }
}
