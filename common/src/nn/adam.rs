use serde::{Deserialize, Deserializer, Serialize};

use crate::num::Real;
use crate::{Error, Result};

/// Adam's hyper-parameters. The defaults are the paper's: β1 = 0.5, β2 = 0.999.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Global L2 norm the gradient is scaled down to, if set (as `clip_grad_norm_`).
    pub max_grad_norm: Option<f64>,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self { lr: 5e-4, beta1: 0.5, beta2: 0.999, eps: 1e-8, max_grad_norm: None }
    }
}

impl AdamConfig {
    pub fn validate(&self) -> Result<()> {
        let check = |ok: bool, field: &str, why: &str| {
            if ok { Ok(()) } else { Err(Error::config(field, why)) }
        };
        check(self.lr.is_finite() && self.lr > 0.0, "adam.lr", "must be > 0")?;
        check((0.0..1.0).contains(&self.beta1), "adam.beta1", "must be in [0, 1)")?;
        check((0.0..1.0).contains(&self.beta2), "adam.beta2", "must be in [0, 1)")?;
        check(self.eps > 0.0, "adam.eps", "must be > 0")?;
        check(self.max_grad_norm.is_none_or(|m| m > 0.0), "adam.max_grad_norm", "must be > 0")
    }

    /// Reads an `[adam]` table over `base`: each key the table names replaces
    /// base's value, and the others keep it. The trainer and the intrinsic
    /// modules have their own defaults (`base`), so `[adam] beta1 = 0.9`
    /// must not also reset the learning rate and the clipping to this type's.
    pub fn deserialize_over<'de, D: Deserializer<'de>>(d: D, base: AdamConfig) -> Result<AdamConfig, D::Error> {
        let p = AdamPatch::deserialize(d)?;
        Ok(AdamConfig {
            lr: p.lr.unwrap_or(base.lr),
            beta1: p.beta1.unwrap_or(base.beta1),
            beta2: p.beta2.unwrap_or(base.beta2),
            eps: p.eps.unwrap_or(base.eps),
            max_grad_norm: p.max_grad_norm.or(base.max_grad_norm),
        })
    }
}

/// The keys of an `[adam]` table, each optional.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AdamPatch {
    lr: Option<f64>,
    beta1: Option<f64>,
    beta2: Option<f64>,
    eps: Option<f64>,
    max_grad_norm: Option<f64>,
}

/// What one step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamStats {
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Factor the gradient was multiplied by (1 when not clipped).
    pub clip_scale: f64,
    /// The gradient was not finite, so nothing changed: not the parameters,
    /// not the moments, not the step count.
    pub skipped: bool,
}

/// Adam (Kingma & Ba), in PyTorch's arithmetic. State is plain data so it
/// can be checkpointed with `serde`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Adam<T> {
    pub config: AdamConfig,
    pub step: u64,
    m: Vec<T>,
    v: Vec<T>,
}

impl<T: Real> Adam<T> {
    pub fn new(config: AdamConfig, len: usize) -> Self {
        Self { config, step: 0, m: vec![T::zero(); len], v: vec![T::zero(); len] }
    }

    /// The same moments and step count under other hyper-parameters (a
    /// resumed run's `--lr`, say).
    pub fn with_config(mut self, config: AdamConfig) -> Self {
        self.config = config;
        self
    }

    /// Number of parameters the state is for.
    pub fn len(&self) -> usize {
        self.m.len()
    }

    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    /// One update `params ← params − lr · m̂ / (√v̂ + eps)`.
    pub fn step(&mut self, params: &mut [T], grads: &[T]) -> AdamStats {
        assert_eq!(params.len(), self.m.len(), "Adam state length");
        assert_eq!(grads.len(), self.m.len(), "Adam gradient length");
        let grad_norm = grads.iter().map(|g| g.f64() * g.f64()).sum::<f64>().sqrt();
        // One check guards everything downstream: with a finite norm every
        // g², hence every moment, is finite, and a step is at most about lr,
        // so the parameters stay finite. (An infinite norm used to give a
        // clip scale of 0, and inf·0 = NaN in every parameter.)
        if !grad_norm.is_finite() {
            return AdamStats { grad_norm, clip_scale: 0.0, skipped: true };
        }
        let clip_scale = match self.config.max_grad_norm {
            Some(max) if grad_norm > max => max / (grad_norm + 1e-6),
            _ => 1.0,
        };
        self.step += 1;
        let c = &self.config;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        let (b1, b2) = (T::c(c.beta1), T::c(c.beta2));
        let (one_b1, one_b2) = (T::c(1.0 - c.beta1), T::c(1.0 - c.beta2));
        let step_size = T::c(c.lr / bc1);
        let inv_sqrt_bc2 = T::c(1.0 / bc2.sqrt());
        let eps = T::c(c.eps);
        let scale = T::c(clip_scale);
        for (((p, &g), m), v) in params.iter_mut().zip(grads).zip(&mut self.m).zip(&mut self.v) {
            let g = g * scale;
            *m = b1 * *m + one_b1 * g;
            *v = b2 * *v + one_b2 * g * g;
            *p -= step_size * *m / (v.sqrt() * inv_sqrt_bc2 + eps);
        }
        AdamStats { grad_norm, clip_scale, skipped: false }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_steps_match_hand_computation() {
        // lr = 0.1, β1 = 0.5, β2 = 0.999, eps = 1e-8; θ0 = 1, g1 = 2, g2 = −1.
        // Step 1: m = 1, v = 0.004, m̂ = 1/0.5 = 2, v̂ = 0.004/0.001 = 4,
        //         θ1 = 1 − 0.1 · 2/(2 + 1e-8) = 0.9 (to 1e-9).
        // Step 2: m = 0.5·1 + 0.5·(−1) = 0, so θ2 = θ1: the momentum cancels.
        // A second parameter with g = (1, 1): m = .5, .75; v = .001, .001999;
        //   m̂ = 1, 1; v̂ = 1, 1 → θ0 = 0, θ1 = −0.1, θ2 = −0.2.
        let cfg = AdamConfig { lr: 0.1, ..AdamConfig::default() };
        let mut adam = Adam::<f64>::new(cfg, 2);
        let mut p = vec![1.0, 0.0];
        adam.step(&mut p, &[2.0, 1.0]);
        assert!((p[0] - 0.9).abs() < 1e-8, "{p:?}");
        assert!((p[1] + 0.1).abs() < 1e-8, "{p:?}");
        adam.step(&mut p, &[-1.0, 1.0]);
        assert!((p[0] - 0.9).abs() < 1e-8, "{p:?}");
        assert!((p[1] + 0.2).abs() < 1e-8, "{p:?}");
    }

    #[test]
    fn clipping_scales_to_the_max_norm() {
        let cfg = AdamConfig { lr: 0.1, max_grad_norm: Some(1.0), ..AdamConfig::default() };
        let mut adam = Adam::<f64>::new(cfg, 2);
        let mut p = vec![0.0, 0.0];
        let s = adam.step(&mut p, &[3.0, 4.0]);
        assert!((s.grad_norm - 5.0).abs() < 1e-12);
        assert!((s.clip_scale - 1.0 / (5.0 + 1e-6)).abs() < 1e-12);
    }

    #[test]
    fn a_non_finite_gradient_changes_nothing() {
        let cfg = AdamConfig { lr: 0.1, max_grad_norm: Some(1.0), ..AdamConfig::default() };
        let mut adam = Adam::<f32>::new(cfg, 2);
        let mut p = vec![0.5f32, -0.5];
        adam.step(&mut p, &[0.3, 0.1]);
        let (before, state) = (p.clone(), adam.clone());
        for bad in [[f32::INFINITY, 0.0], [f32::NAN, 1.0], [f32::NEG_INFINITY, f32::INFINITY]] {
            let s = adam.step(&mut p, &bad);
            assert!(s.skipped, "{bad:?}");
            assert_eq!(p, before);
            assert_eq!((adam.step, &adam.m, &adam.v), (state.step, &state.m, &state.v));
        }
        // The norm is summed in f64, where 1e30² is finite: clipped, not skipped.
        assert!(!adam.step(&mut p, &[1e30, 1e30]).skipped, "a huge but finite norm is clipped, not skipped");
        assert!(p.iter().all(|v| v.is_finite()), "{p:?}");
    }

    #[test]
    fn bad_config_names_the_field() {
        let e = AdamConfig { beta1: 1.0, ..AdamConfig::default() }.validate().unwrap_err();
        assert!(e.to_string().contains("adam.beta1"), "{e}");
    }
}
