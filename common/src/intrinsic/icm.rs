//! ICM, the intrinsic curiosity module (Pathak et al. 2017). An encoder f
//! maps observations to features; an inverse model predicts a from
//! (f(o), f(o')) and trains f (cross-entropy); a forward model predicts
//! f(o') from (f(o), a) (squared error, not back-propagated into f, so the
//! features are the inverse model's). Loss (1−β)·L_inv + β·L_fwd, β = 0.2;
//! reward η/2·‖f̂(o') − f(o')‖².

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{IntrinsicConfig, IntrinsicModule, Transitions};
use crate::nn::Blob;
use crate::nn::{Activation, Adam, Mlp, MlpCache, Params};
use crate::num::Real;
use crate::rl::Rollout;
use crate::{Error, Result};

#[derive(Clone, Debug)]
pub struct Icm<T = f32> {
    pub params: Params<T>,
    encoder: Mlp,
    inverse: Mlp,
    forward: Mlp,
    feat: usize,
    n_actions: usize,
    beta: f64,
    eta: f64,
    adam: Adam<T>,
    caches: [MlpCache<T>; 3],
}

/// The parts of one loss evaluation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct IcmStats {
    pub loss: f64,
    pub inverse: f64,
    pub forward: f64,
}

impl<T: Real> Icm<T> {
    pub fn new(cfg: &IntrinsicConfig, obs_dim: usize, n_actions: usize, seed: u64) -> Self {
        let k = cfg.icm_feature_dim;
        let mut params = Params::new();
        let sizes = |i: usize, o: usize| [&[i][..], &cfg.hidden, &[o]].concat();
        let encoder = Mlp::new(&mut params, "encoder", &sizes(obs_dim, k), Activation::Relu, Activation::Identity);
        let inverse =
            Mlp::new(&mut params, "inverse", &sizes(2 * k, n_actions), Activation::Relu, Activation::Identity);
        let forward =
            Mlp::new(&mut params, "forward", &sizes(k + n_actions, k), Activation::Relu, Activation::Identity);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1c3);
        for m in [&encoder, &inverse, &forward] {
            m.init(&mut params, &mut rng, 1.0);
        }
        let adam = Adam::new(cfg.adam.clone(), params.len());
        Self {
            params,
            encoder,
            inverse,
            forward,
            feat: k,
            n_actions,
            beta: cfg.icm_beta,
            eta: cfg.icm_eta,
            adam,
            caches: Default::default(),
        }
    }

    /// Features of [o; o'] (2n rows), and the forward model's prediction of f(o').
    fn predict(&mut self, tr: &Transitions<T>) -> (Vec<T>, Vec<T>) {
        let (n, k, a) = (tr.len(), self.feat, self.n_actions);
        let x: Vec<T> = tr.obs.iter().chain(&tr.next).copied().collect();
        let f = self.encoder.forward(&self.params.values, &x, 2 * n, &mut self.caches[0]).to_vec();
        let mut xf = Vec::with_capacity(n * (k + a));
        for b in 0..n {
            xf.extend_from_slice(&f[b * k..(b + 1) * k]);
            xf.extend((0..a).map(|j| if j == tr.actions[b] as usize { T::one() } else { T::zero() }));
        }
        let pred = self.forward.forward(&self.params.values, &xf, n, &mut self.caches[2]).to_vec();
        (f, pred)
    }

    /// η/2·‖f̂(o') − f(o')‖² per transition.
    pub fn curiosity(&mut self, tr: &Transitions<T>) -> Vec<T> {
        let (n, k) = (tr.len(), self.feat);
        let (f, pred) = self.predict(tr);
        (0..n)
            .map(|b| {
                let e: f64 = (0..k).map(|j| (pred[b * k + j] - f[(n + b) * k + j]).f64().powi(2)).sum();
                T::c(0.5 * self.eta * e)
            })
            .collect()
    }

    /// The loss averaged over the transitions, with its gradient in `params.grads`.
    pub fn loss_and_grad(&mut self, tr: &Transitions<T>) -> IcmStats {
        let (n, k, a) = (tr.len(), self.feat, self.n_actions);
        let inv_n = 1.0 / n as f64;
        self.params.zero_grad();
        let (f, pred) = self.predict(tr);

        // Forward model: β·½‖f̂ − f(o')‖², with f(o') and its input f(o) held fixed.
        let mut fwd = 0.0;
        let dpred: Vec<T> = (0..n * k)
            .map(|i| {
                let r = (pred[i] - f[n * k + i]).f64();
                fwd += 0.5 * r * r;
                T::c(self.beta * r * inv_n)
            })
            .collect();
        self.forward.backward(&self.params.values, &mut self.params.grads, &mut self.caches[2], &dpred, None);

        // Inverse model: (1−β)·cross-entropy of a given (f(o), f(o')), into the encoder.
        let mut xi = Vec::with_capacity(n * 2 * k);
        for b in 0..n {
            xi.extend_from_slice(&f[b * k..(b + 1) * k]);
            xi.extend_from_slice(&f[(n + b) * k..(n + b + 1) * k]);
        }
        let logits = self.inverse.forward(&self.params.values, &xi, n, &mut self.caches[1]).to_vec();
        let mut inv = 0.0;
        let mut dlogits = vec![T::zero(); n * a];
        for b in 0..n {
            let row = &logits[b * a..(b + 1) * a];
            let max = row.iter().map(|v| v.f64()).fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = row.iter().map(|v| (v.f64() - max).exp()).sum();
            let act = tr.actions[b] as usize;
            inv -= row[act].f64() - max - z.ln();
            for j in 0..a {
                let p = (row[j].f64() - max).exp() / z;
                dlogits[b * a + j] = T::c((1.0 - self.beta) * (p - (j == act) as u8 as f64) * inv_n);
            }
        }
        let mut dxi = vec![T::zero(); n * 2 * k];
        self.inverse.backward(
            &self.params.values,
            &mut self.params.grads,
            &mut self.caches[1],
            &dlogits,
            Some(&mut dxi),
        );
        let mut df = vec![T::zero(); 2 * n * k];
        for b in 0..n {
            df[b * k..(b + 1) * k].copy_from_slice(&dxi[b * 2 * k..b * 2 * k + k]);
            df[(n + b) * k..(n + b + 1) * k].copy_from_slice(&dxi[b * 2 * k + k..(b + 1) * 2 * k]);
        }
        self.encoder.backward(&self.params.values, &mut self.params.grads, &mut self.caches[0], &df, None);
        let (inv, fwd) = (inv * inv_n, fwd * inv_n);
        IcmStats { loss: (1.0 - self.beta) * inv + self.beta * fwd, inverse: inv, forward: fwd }
    }
}

impl IntrinsicModule for Icm<f32> {
    fn name(&self) -> &'static str {
        "icm"
    }

    fn rewards(&mut self, rollout: &Rollout, out: &mut [f32]) {
        let tr = Transitions::<f32>::from_rollout(rollout);
        let values = if tr.is_empty() { Vec::new() } else { self.curiosity(&tr) };
        super::scatter(&values, &tr.index, out);
    }

    fn update(&mut self, rollout: &Rollout) -> Vec<(&'static str, f64)> {
        let tr = Transitions::<f32>::from_rollout(rollout);
        if tr.is_empty() {
            return Vec::new();
        }
        let s = self.loss_and_grad(&tr);
        self.adam.step(&mut self.params.values, &self.params.grads);
        vec![("icm_loss", s.loss), ("inverse", s.inverse), ("forward", s.forward)]
    }

    fn blobs(&self) -> BTreeMap<String, Blob> {
        BTreeMap::from([(
            "icm/model".into(),
            Blob { layout: self.params.layout().clone(), values: self.params.values.clone() },
        )])
    }

    fn load_blobs(&mut self, blobs: &BTreeMap<String, Blob>) -> Result<()> {
        let b = blobs.get("icm/model").ok_or_else(|| Error::Layout("missing blob `icm/model`".into()))?;
        self.params.load(&b.layout, &b.values)
    }

    fn optimiser(&self) -> Option<&Adam<f32>> {
        Some(&self.adam)
    }

    fn set_optimiser(&mut self, adam: Adam<f32>) -> Result<()> {
        super::replace_optimiser(&mut self.adam, adam)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::num::central_diff;
    use rand::Rng;

    #[test]
    fn icm_gradient_matches_finite_differences() {
        let cfg = IntrinsicConfig { hidden: vec![5], icm_feature_dim: 3, ..IntrinsicConfig::default() };
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (d, n, a) = (4, 6, 3);
        let tr = Transitions {
            obs_dim: d,
            obs: (0..n * d).map(|_| rng.random_range(-1.0..1.0)).collect(),
            next: (0..n * d).map(|_| rng.random_range(-1.0..1.0)).collect(),
            actions: (0..n).map(|i| (i % a) as u32).collect(),
            index: (0..n).collect(),
        };
        let mut m = Icm::<f64>::new(&cfg, d, a, 5);
        m.loss_and_grad(&tr);
        let analytic = m.params.grads.clone();
        let num = central_diff(
            |p| {
                let mut m = m.clone();
                m.params.values.copy_from_slice(p);
                m.loss_and_grad(&tr).loss
            },
            &m.params.values,
        );
        // The forward loss is not back-propagated into the encoder, so its
        // parameters' numeric gradient includes a term the analytic one
        // leaves out by design: compare everything except the encoder's.
        let enc = m
            .params
            .layout()
            .tensors()
            .iter()
            .filter(|t| t.name.starts_with("encoder"))
            .map(|t| t.range().end)
            .max()
            .unwrap();
        for i in enc..num.len() {
            assert!(
                (num[i] - analytic[i]).abs() < 1e-7 * (1.0 + num[i].abs()),
                "param {i}: {} vs {}",
                num[i],
                analytic[i]
            );
        }
        // The encoder's gradient is the inverse loss's alone.
        let mut inv_only = m.clone();
        inv_only.beta = 0.0;
        inv_only.loss_and_grad(&tr);
        let g_inv = inv_only.params.grads.clone();
        let num_inv = central_diff(
            |p| {
                let mut m = inv_only.clone();
                m.params.values.copy_from_slice(p);
                m.loss_and_grad(&tr).loss
            },
            &inv_only.params.values,
        );
        for i in 0..enc {
            assert!((num_inv[i] - g_inv[i]).abs() < 1e-7 * (1.0 + num_inv[i].abs()), "encoder param {i}");
            assert!(
                (analytic[i] - 0.8 * g_inv[i]).abs() < 1e-9 * (1.0 + g_inv[i].abs()),
                "encoder param {i}: forward loss leaked in"
            );
        }
    }
}
