//! The actor–critic loss and its gradient w.r.t. logits and values.

use serde::{Deserialize, Serialize};

use crate::distributions::Categorical;
use crate::num::Real;
use crate::{Error, Result};

/// Loss weights. Defaults are the paper's: value 0.5, entropy 0.001.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossConfig {
    pub vf_coef: f64,
    pub ent_coef: f64,
    /// A floor on the policy's mean entropy, in nats (0: none). Below it a
    /// second term, `w · CE(uniform, π)`, pulls the policy back towards
    /// uniform; its weight w grows while a batch's entropy is below the
    /// floor and falls to 0 above it. The entropy bonus cannot do this: once
    /// π is deterministic its gradient `p ⊙ (log p + H)` vanishes, whereas
    /// the cross-entropy's, `π − uniform`, stays of order 1. Under Adam even a
    /// small w then takes full-size steps, so one update puts π near uniform
    /// rather than at the floor (measured in the README; why it is off).
    pub ent_floor: f64,
    /// How fast w moves, per policy step: by
    /// `ent_floor_rate · (ent_floor − H) / ent_floor`, within [0, 1].
    pub ent_floor_rate: f64,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self { vf_coef: 0.5, ent_coef: 0.001, ent_floor: 0.0, ent_floor_rate: 0.05 }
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
        if !(self.ent_floor.is_finite() && self.ent_floor >= 0.0) {
            return Err(Error::config("loss.ent_floor", "must be finite and >= 0"));
        }
        if !(self.ent_floor_rate.is_finite() && self.ent_floor_rate > 0.0) {
            return Err(Error::config("loss.ent_floor_rate", "must be finite and > 0"));
        }
        Ok(())
    }
}

/// The weight of the floor term of [`LossConfig::ent_floor`], in [0, 1].
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EntropyFloor {
    pub weight: f64,
}

impl EntropyFloor {
    /// The floor as restored from a checkpoint, refused unless its weight is
    /// in [0, 1]: a damaged one must not scale the loss by NaN or 1e30.
    pub fn checked(self) -> Result<Self> {
        if (0.0..=1.0).contains(&self.weight) {
            Ok(self)
        } else {
            Err(Error::Layout(format!("entropy_floor: weight must be in [0, 1], not {}", self.weight)))
        }
    }

    /// Moves the weight after a policy step whose batch had mean entropy `h`.
    pub fn observe(&mut self, cfg: &LossConfig, h: f64) {
        if cfg.ent_floor > 0.0 && h.is_finite() {
            let step = cfg.ent_floor_rate * (cfg.ent_floor - h) / cfg.ent_floor;
            self.weight = (self.weight + step).clamp(0.0, 1.0);
        }
    }
}

/// The mask of row `k` of `masks` (`N × A`, `true`: valid), if any.
fn row_mask(masks: Option<&[bool]>, k: usize, a: usize) -> Option<&[bool]> {
    masks.map(|m| &m[k * a..(k + 1) * a])
}

/// Adds `weight · mean_rows CE(uniform, softmax(row))` to a loss: its value
/// is returned, and its gradient `weight · (p − 1/A) / N` added to `dlogits`.
/// With `masks`, uniform is over each row's valid actions.
pub fn uniform_cross_entropy<T: Real>(
    logits: &[T],
    n_actions: usize,
    masks: Option<&[bool]>,
    weight: T,
    dlogits: &mut [T],
) -> f64 {
    let n = logits.len() / n_actions;
    let s = weight / T::c(n as f64);
    let mut ce = 0.0;
    let mut c = Categorical::from_logits(&logits[..n_actions]);
    for (k, (row, drow)) in logits.chunks_exact(n_actions).zip(dlogits.chunks_exact_mut(n_actions)).enumerate() {
        let mask = row_mask(masks, k, n_actions);
        c.set_masked_logits(row, mask);
        let valid = |a: usize| mask.is_none_or(|m| m[a]);
        let count = (0..n_actions).filter(|&a| valid(a)).count();
        let u = T::c(1.0 / count as f64);
        ce -= (0..n_actions).filter(|&a| valid(a)).map(|a| c.log_prob(a).f64()).sum::<f64>() / count as f64;
        for (a, d) in drow.iter_mut().enumerate().filter(|(a, _)| valid(*a)) {
            *d += s * (c.prob(a) - u);
        }
    }
    weight.f64() * ce / n as f64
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
/// `logits` is `N × A` row-major, and `masks`, if given, says which of
/// them are valid (π is 0 elsewhere, see [`Categorical`]); advantages and
/// targets are constants (the caller computes them, e.g. by V-trace,
/// without gradient). Gradients are written into `dlogits` and `dvalues`.
#[allow(clippy::too_many_arguments)]
pub fn actor_critic_loss<T: Real>(
    logits: &[T],
    masks: Option<&[bool]>,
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
    assert!(masks.is_none_or(|m| m.len() == logits.len()));
    let inv_n = T::c(1.0 / n as f64);
    let ent = T::c(cfg.ent_coef);
    let (mut pg, mut h) = (0.0, 0.0);
    let mut c = Categorical::from_logits(&logits[..a]);
    for (k, (row, drow)) in logits.chunks_exact(a).zip(dlogits.chunks_exact_mut(a)).enumerate() {
        c.set_masked_logits(row, row_mask(masks, k, a));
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
    use crate::num::central_diff;
    use rand::{Rng, SeedableRng};

    #[test]
    fn a_restored_floor_weight_outside_0_1_is_refused() {
        assert!(EntropyFloor { weight: 0.4 }.checked().is_ok());
        for w in [f64::NAN, -0.1, 1.5, f64::INFINITY] {
            let e = EntropyFloor { weight: w }.checked().unwrap_err().to_string();
            assert!(e.contains("entropy_floor: weight"), "{e}");
        }
    }

    /// A mask per row of `n × a` that allows `keep` (if given) and about
    /// half the rest.
    fn random_masks(rng: &mut impl Rng, n: usize, a: usize, keep: Option<&[u32]>) -> Vec<bool> {
        let mut m: Vec<bool> = (0..n * a).map(|_| rng.random_bool(0.5)).collect();
        for k in 0..n {
            m[k * a + keep.map_or(0, |act| act[k] as usize)] = true;
        }
        m
    }

    /// The floor term's gradient against finite differences, with and
    /// without masks; its value is ln A, its least, at uniform, and its
    /// gradient stays of order 1 where the entropy's has vanished.
    #[test]
    fn uniform_cross_entropy_matches_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        let (n, a, w) = (5, 4, 0.7);
        let logits: Vec<f64> = (0..n * a).map(|_| rng.random_range(-3.0..3.0)).collect();
        let masks = random_masks(&mut rng, n, a, None);
        for masks in [None, Some(&masks[..])] {
            let mut d = vec![0.0; n * a];
            uniform_cross_entropy(&logits, a, masks, w, &mut d);
            let fd = central_diff(|l| uniform_cross_entropy(l, a, masks, w, &mut vec![0.0; n * a]), &logits);
            for (i, (fd, d)) in fd.iter().zip(&d).enumerate() {
                assert!((fd - d).abs() < 1e-8, "logit {i}: {fd} vs {d}");
            }
        }
        // Uniform rows: CE = ln A, the least it can be; gradient 0. Masked,
        // ln of the valid count.
        let mut d = vec![0.0f64; a];
        let v = uniform_cross_entropy(&[0.5; 4], a, None, 1.0, &mut d);
        assert!((v - (a as f64).ln()).abs() < 1e-12 && d.iter().all(|g| g.abs() < 1e-15));
        let v = uniform_cross_entropy(&[0.5, 9.0, 0.5, 0.5], a, Some(&[true, false, true, true]), 1.0, &mut d);
        assert!((v - 3f64.ln()).abs() < 1e-12 && d.iter().all(|g| g.abs() < 1e-15), "{v} {d:?}");
        // A saturated row keeps a gradient of order 1, unlike the entropy's.
        let mut d = vec![0.0f64; a];
        uniform_cross_entropy(&[40.0, 0.0, 0.0, 0.0], a, None, 1.0, &mut d);
        assert!((d[0] - 0.75).abs() < 1e-9 && (d[1] + 0.25).abs() < 1e-9, "{d:?}");
        let c = Categorical::from_logits(&[40.0f64, 0.0, 0.0, 0.0]);
        let mut dh = vec![0.0f64; a];
        c.grad_entropy(1.0, &mut dh);
        assert!(dh.iter().all(|g| g.abs() < 1e-15), "the entropy's gradient has vanished: {dh:?}");
    }

    /// The loss's gradients against finite differences, unmasked and
    /// masked: a masked logit changes nothing, so its gradient is 0.
    #[test]
    fn gradients_match_finite_differences() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (n, a) = (6, 3);
        let logits: Vec<f64> = (0..n * a).map(|_| rng.random_range(-2.0..2.0)).collect();
        let values: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let actions: Vec<u32> = (0..n).map(|_| rng.random_range(0..a as u32)).collect();
        let adv: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let tgt: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let masks = random_masks(&mut rng, n, a, Some(&actions));
        assert!(masks.contains(&false));
        // A large entropy weight so its gradient is visible in the check.
        let cfg = LossConfig { vf_coef: 0.5, ent_coef: 0.3, ..LossConfig::default() };
        let eps = 1e-6;
        for masks in [None, Some(&masks[..])] {
            let loss = |l: &[f64], v: &[f64]| {
                let (mut dl, mut dv) = (vec![0.0; n * a], vec![0.0; n]);
                actor_critic_loss(l, masks, v, &actions, &adv, &tgt, &cfg, &mut dl, &mut dv).total
            };
            let (mut dl, mut dv) = (vec![0.0; n * a], vec![0.0; n]);
            let stats = actor_critic_loss(&logits, masks, &values, &actions, &adv, &tgt, &cfg, &mut dl, &mut dv);
            assert!(stats.total.is_finite());
            let fd = central_diff(|l| loss(l, &values), &logits);
            for (i, (fd, d)) in fd.iter().zip(&dl).enumerate() {
                assert!((fd - d).abs() < 1e-8, "logit {i}: {fd} vs {d}");
                if masks.is_some_and(|m| !m[i]) {
                    assert_eq!(*d, 0.0, "masked logit {i}");
                }
            }
            let fd = central_diff(|v| loss(&logits, v), &values);
            for (i, (fd, d)) in fd.iter().zip(&dv).enumerate() {
                assert!((fd - d).abs() < 1e-8, "value {i}: {fd} vs {d}");
            }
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
