//! Random network distillation (Burda et al. 2019): a fixed random target
//! network f and a trained predictor f̂; the reward for reaching o' is the
//! prediction error ‖f̂(o') − f(o')‖² / k. Observations are normalised by
//! running statistics and clipped to [−5, 5], as RND does.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{IntrinsicConfig, IntrinsicModule, RunningMeanStd, Transitions};
use crate::nn::Blob;
use crate::nn::{Activation, Adam, Mlp, MlpCache, Params};
use crate::num::Real;
use crate::rl::Rollout;
use crate::{Error, Result};

#[derive(Clone, Debug)]
pub struct Rnd<T = f32> {
    /// The predictor, the only trained part.
    pub params: Params<T>,
    predictor: Mlp,
    target_params: Params<T>,
    target: Mlp,
    pub obs_norm: RunningMeanStd,
    adam: Adam<T>,
    cache: MlpCache<T>,
    target_cache: MlpCache<T>,
    out_dim: usize,
}

impl<T: Real> Rnd<T> {
    pub fn new(cfg: &IntrinsicConfig, obs_dim: usize, seed: u64) -> Self {
        let sizes = [&[obs_dim][..], &cfg.hidden, &[cfg.rnd_dim]].concat();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0e4d);
        let (mut params, mut target_params) = (Params::new(), Params::new());
        let predictor = Mlp::new(&mut params, "predictor", &sizes, Activation::Relu, Activation::Identity);
        let target = Mlp::new(&mut target_params, "target", &sizes, Activation::Relu, Activation::Identity);
        predictor.init(&mut params, &mut rng, 1.0);
        target.init(&mut target_params, &mut rng, 1.0);
        let adam = Adam::new(cfg.adam.clone(), params.len());
        Self {
            params,
            predictor,
            target_params,
            target,
            obs_norm: RunningMeanStd::new(obs_dim),
            adam,
            cache: MlpCache::default(),
            target_cache: MlpCache::default(),
            out_dim: cfg.rnd_dim,
        }
    }

    /// clip((o − μ)/σ, −5, 5) with the running statistics.
    pub fn normalise(&self, x: &[T]) -> Vec<T> {
        let d = self.obs_norm.mean.len();
        x.iter()
            .enumerate()
            .map(|(i, &v)| {
                let j = i % d;
                T::c(((v.f64() - self.obs_norm.mean[j]) / self.obs_norm.std(j)).clamp(-5.0, 5.0))
            })
            .collect()
    }

    /// Per-row squared prediction error, divided by k.
    pub fn errors(&mut self, x: &[T], rows: usize) -> Vec<T> {
        let t = self.target.forward(&self.target_params.values, x, rows, &mut self.target_cache).to_vec();
        let p = self.predictor.forward(&self.params.values, x, rows, &mut self.cache);
        let k = T::c(self.out_dim as f64);
        p.chunks_exact(self.out_dim)
            .zip(t.chunks_exact(self.out_dim))
            .map(|(p, t)| p.iter().zip(t).map(|(&a, &b)| (a - b) * (a - b)).sum::<T>() / k)
            .collect()
    }

    /// The mean prediction error over `rows` normalised inputs, with its
    /// gradient in `params.grads`.
    pub fn loss_and_grad(&mut self, x: &[T], rows: usize) -> T {
        let t = self.target.forward(&self.target_params.values, x, rows, &mut self.target_cache).to_vec();
        let p = self.predictor.forward(&self.params.values, x, rows, &mut self.cache).to_vec();
        let scale = T::c(1.0 / (self.out_dim * rows) as f64);
        let dy: Vec<T> = p.iter().zip(&t).map(|(&a, &b)| T::c(2.0) * (a - b) * scale).collect();
        let loss = p.iter().zip(&t).map(|(&a, &b)| (a - b) * (a - b)).sum::<T>() * scale;
        self.params.zero_grad();
        self.predictor.backward(&self.params.values, &mut self.params.grads, &mut self.cache, &dy, None);
        loss
    }
}

impl IntrinsicModule for Rnd<f32> {
    fn name(&self) -> &'static str {
        "rnd"
    }

    fn rewards(&mut self, rollout: &Rollout, out: &mut [f32]) {
        let tr = Transitions::<f32>::from_rollout(rollout);
        let x = self.normalise(&tr.next);
        let values = if tr.is_empty() { Vec::new() } else { self.errors(&x, tr.len()) };
        super::scatter(&values, &tr.index, out);
    }

    fn update(&mut self, rollout: &Rollout) -> Vec<(&'static str, f64)> {
        let tr = Transitions::<f32>::from_rollout(rollout);
        if tr.is_empty() {
            return Vec::new();
        }
        let raw: Vec<f64> = tr.next.iter().map(|&v| v as f64).collect();
        self.obs_norm.update(&raw, tr.len());
        let x = self.normalise(&tr.next);
        let loss = self.loss_and_grad(&x, tr.len());
        self.adam.step(&mut self.params.values, &self.params.grads);
        vec![("rnd_loss", loss as f64)]
    }

    fn blobs(&self) -> BTreeMap<String, Blob> {
        let blob = |p: &Params<f32>| Blob { layout: p.layout().clone(), values: p.values.clone() };
        BTreeMap::from([
            ("rnd/predictor".into(), blob(&self.params)),
            ("rnd/target".into(), blob(&self.target_params)),
            ("rnd/obs_norm".into(), self.obs_norm.to_blob()),
        ])
    }

    fn load_blobs(&mut self, blobs: &BTreeMap<String, Blob>) -> Result<()> {
        let get = |k: &str| blobs.get(k).ok_or_else(|| Error::Layout(format!("missing blob `{k}`")));
        let (p, t) = (get("rnd/predictor")?, get("rnd/target")?);
        self.params.load(&p.layout, &p.values)?;
        self.target_params.load(&t.layout, &t.values)?;
        self.obs_norm.load_blob(get("rnd/obs_norm")?)
    }

    fn optimiser(&self) -> Option<&Adam<f32>> {
        Some(&self.adam)
    }

    fn set_optimiser(&mut self, adam: Adam<f32>) -> Result<()> {
        super::replace_optimiser(&mut self.adam, adam)
    }

    /// The observation statistics in full precision (the blob holds them in f32).
    fn save_state(&self) -> Vec<u8> {
        crate::env::snapshot(&self.obs_norm)
    }

    fn load_state(&mut self, bytes: &[u8]) -> Result<()> {
        let s: RunningMeanStd = crate::env::restore(bytes)?;
        if s.mean.len() != self.obs_norm.mean.len() {
            return Err(Error::shape("rnd observation statistics", self.obs_norm.mean.len(), s.mean.len()));
        }
        self.obs_norm = s;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::num::central_diff;
    use rand::Rng;

    #[test]
    fn predictor_gradient_matches_finite_differences() {
        let cfg = IntrinsicConfig { hidden: vec![8], rnd_dim: 4, ..IntrinsicConfig::default() };
        let mut m = Rnd::<f64>::new(&cfg, 5, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let x: Vec<f64> = (0..6 * 5).map(|_| rng.random_range(-2.0..2.0)).collect();
        m.loss_and_grad(&x, 6);
        let analytic = m.params.grads.clone();
        let num = central_diff(
            |p| {
                let mut m = m.clone();
                m.params.values.copy_from_slice(p);
                m.loss_and_grad(&x, 6)
            },
            &m.params.values,
        );
        for (i, (n, a)) in num.iter().zip(&analytic).enumerate() {
            assert!((n - a).abs() < 1e-7 * (1.0 + n.abs()), "param {i}: {n} vs {a}");
        }
    }

    #[test]
    fn training_lowers_the_error_on_seen_inputs_more_than_on_new_ones() {
        let cfg =
            IntrinsicConfig { adam: crate::nn::AdamConfig { lr: 1e-3, ..Default::default() }, ..Default::default() };
        let mut m = Rnd::<f32>::new(&cfg, 4, 0);
        let seen: Vec<f32> = vec![1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0];
        let new: Vec<f32> = vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let (e_seen0, e_new0) = (m.errors(&seen, 2), m.errors(&new, 2));
        for _ in 0..300 {
            m.loss_and_grad(&seen, 2);
            m.adam.step(&mut m.params.values, &m.params.grads);
        }
        let (e_seen, e_new) = (m.errors(&seen, 2), m.errors(&new, 2));
        let sum = |v: &[f32]| v.iter().sum::<f32>();
        assert!(sum(&e_seen) < 0.05 * sum(&e_seen0), "{e_seen0:?} -> {e_seen:?}");
        assert!(sum(&e_new) > 5.0 * sum(&e_seen), "new {e_new:?} (was {e_new0:?}) vs seen {e_seen:?}");
    }
}
