//! IMSM: physical surprise. A prior p(z'|o,a) and a posterior q(z'|o,a,o')
//! over a latent physical state z', both diagonal Gaussians from MLPs, and a
//! decoder g(z') that predicts the next measurement φ'. The model trains on
//! the negative ELBO, w·E_q[−log N(φ'; g(z'), σ_φ²)] + KL[q‖p], with
//! reparameterised samples; the reward is J_i = KL[q‖p] in closed form.
//!
//! With [`Decoder::Physics`] g is the environment's physics operator and φ'
//! its measurement of o' (IMSM proper). With [`Decoder::Learned`] g is an MLP
//! that reconstructs o' itself and knows no physics: the LBS ablation.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::{IntrinsicConfig, IntrinsicModule, Transitions};
use crate::dist::DiagGaussian;
use crate::env::Physics;
use crate::nn::{Activation, Adam, Mlp, MlpCache, Params};
use crate::num::Real;
use crate::rl::Rollout;
use crate::wire::Blob;
use crate::{Error, Result};

/// Log-stds are clamped to this range: it keeps the KL finite early on.
const LOG_STD: (f64, f64) = (-7.0, 2.0);

/// What maps the latent state to the measurement.
pub enum Decoder {
    /// The environment's physics operator g and measurement map φ.
    Physics(Box<dyn Physics>),
    /// An MLP from a latent of this size to the next observation.
    Learned { latent_dim: usize },
}

impl std::fmt::Debug for Decoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Decoder::Physics(p) => write!(f, "Physics(latent {}, features {})", p.latent_dim(), p.feature_dim()),
            Decoder::Learned { latent_dim } => write!(f, "Learned(latent {latent_dim})"),
        }
    }
}

impl Decoder {
    pub fn learned(cfg: &IntrinsicConfig, _obs_dim: usize) -> Self {
        Decoder::Learned { latent_dim: cfg.latent_dim }
    }
}

pub struct Imsm<T = f32> {
    pub params: Params<T>,
    prior: Mlp,
    posterior: Mlp,
    /// The learned decoder (LBS), or the learned residual on the physics (IMSM with `residual`).
    decoder_net: Option<Mlp>,
    physics: Option<Box<dyn Physics>>,
    latent: usize,
    features: usize,
    obs_dim: usize,
    n_actions: usize,
    sigma_phi: f64,
    recon_weight: f64,
    adam: Adam<T>,
    rng: ChaCha8Rng,
    caches: [MlpCache<T>; 3],
}

impl<T> std::fmt::Debug for Imsm<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Imsm")
            .field("latent", &self.latent)
            .field("features", &self.features)
            .field("physics", &self.physics.is_some())
            .finish_non_exhaustive()
    }
}

/// What one evaluation of the loss gives.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ElboStats {
    pub loss: f64,
    pub kl: f64,
    pub recon: f64,
}

impl<T: Real> Imsm<T> {
    pub fn new(cfg: &IntrinsicConfig, decoder: Decoder, obs_dim: usize, n_actions: usize, seed: u64) -> Self {
        let mut params = Params::new();
        let (latent, features, physics) = match decoder {
            Decoder::Physics(p) => (p.latent_dim(), p.feature_dim(), Some(p)),
            Decoder::Learned { latent_dim } => (latent_dim, obs_dim, None),
        };
        let mlp = |params: &mut Params<T>, name: &str, input: usize, out: usize| {
            let sizes = [&[input][..], &cfg.hidden, &[out]].concat();
            Mlp::new(params, name, &sizes, Activation::Relu, Activation::Identity)
        };
        let prior = mlp(&mut params, "prior", obs_dim + n_actions, 2 * latent);
        let posterior = mlp(&mut params, "posterior", 2 * obs_dim + n_actions, 2 * latent);
        let decoder_net = match physics {
            None => Some(mlp(&mut params, "decoder", latent, obs_dim)),
            Some(_) if cfg.residual => Some(mlp(&mut params, "residual", latent, features)),
            Some(_) => None,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1a5e);
        prior.init(&mut params, &mut rng, 0.1);
        posterior.init(&mut params, &mut rng, 0.1);
        if let Some(d) = &decoder_net {
            // The residual starts small, so the physics leads.
            d.init(&mut params, &mut rng, if physics.is_some() { 0.01 } else { 1.0 });
        }
        let adam = Adam::new(cfg.adam.clone(), params.len());
        Self {
            params,
            prior,
            posterior,
            decoder_net,
            physics,
            latent,
            features,
            obs_dim,
            n_actions,
            sigma_phi: cfg.sigma_phi,
            recon_weight: cfg.recon_weight,
            adam,
            rng,
            caches: Default::default(),
        }
    }

    pub fn latent_dim(&self) -> usize {
        self.latent
    }

    /// [o, onehot(a)] and [o, onehot(a), o'] per transition.
    fn inputs(&self, tr: &Transitions<T>) -> (Vec<T>, Vec<T>) {
        let (d, a) = (self.obs_dim, self.n_actions);
        let (mut xp, mut xq) = (Vec::with_capacity(tr.len() * (d + a)), Vec::with_capacity(tr.len() * (2 * d + a)));
        for (b, &act) in tr.actions.iter().enumerate() {
            let o = &tr.obs[b * d..(b + 1) * d];
            let onehot = (0..a).map(|k| if k == act as usize { T::one() } else { T::zero() });
            xp.extend_from_slice(o);
            xp.extend(onehot.clone());
            xq.extend_from_slice(o);
            xq.extend(onehot);
            xq.extend_from_slice(&tr.next[b * d..(b + 1) * d]);
        }
        (xp, xq)
    }

    /// Prior and posterior outputs (mean ‖ raw log-std per row).
    fn heads(&mut self, tr: &Transitions<T>) -> (Vec<T>, Vec<T>) {
        let (xp, xq) = self.inputs(tr);
        let [cp, cq, _] = &mut self.caches;
        let p = self.prior.forward(&self.params.values, &xp, tr.len(), cp).to_vec();
        let q = self.posterior.forward(&self.params.values, &xq, tr.len(), cq).to_vec();
        (p, q)
    }

    fn split(&self, row: &[T]) -> (Vec<T>, Vec<T>) {
        let (m, s) = row.split_at(self.latent);
        (m.to_vec(), s.iter().map(|&v| v.max(T::c(LOG_STD.0)).min(T::c(LOG_STD.1))).collect())
    }

    /// J_i = KL[q(z'|o,a,o') ‖ p(z'|o,a)] per transition.
    pub fn surprise(&mut self, tr: &Transitions<T>) -> Vec<T> {
        let (p, q) = self.heads(tr);
        let w = 2 * self.latent;
        p.chunks_exact(w)
            .zip(q.chunks_exact(w))
            .map(|(p, q)| {
                let ((mp, sp), (mq, sq)) = (self.split(p), self.split(q));
                DiagGaussian::new(&mq, &sq).kl(&DiagGaussian::new(&mp, &sp))
            })
            .collect()
    }

    /// The measurement each transition's o' carries: φ(o') with physics, o' itself without.
    fn targets(&self, tr: &Transitions<T>) -> Vec<f64> {
        let d = self.obs_dim;
        match &self.physics {
            Some(ph) => {
                let mut out = Vec::with_capacity(tr.len() * self.features);
                let mut phi = vec![0.0f32; self.features];
                for b in 0..tr.len() {
                    let next: Vec<f32> = tr.next[b * d..(b + 1) * d].iter().map(|v| v.f64() as f32).collect();
                    ph.features(&next, &mut phi);
                    out.extend(phi.iter().map(|&v| v as f64));
                }
                out
            }
            None => tr.next.iter().map(|v| v.f64()).collect(),
        }
    }

    /// The negative ELBO averaged over the transitions, with the noise `eps`
    /// (one standard normal per latent unit and transition) fixed, and its
    /// gradient in `params.grads`.
    pub fn loss_and_grad(&mut self, tr: &Transitions<T>, eps: &[T]) -> ElboStats {
        let (n, l, f) = (tr.len(), self.latent, self.features);
        let inv_n = 1.0 / n as f64;
        let inv_var = 1.0 / (self.sigma_phi * self.sigma_phi);
        let (p, q) = self.heads(tr);
        let targets = self.targets(tr);
        self.params.zero_grad();

        // Reparameterised samples z = μ_q + σ_q·ε.
        let mut z = vec![T::zero(); n * l];
        for b in 0..n {
            let (mq, sq) = self.split(&q[b * 2 * l..(b + 1) * 2 * l]);
            for k in 0..l {
                z[b * l + k] = mq[k] + sq[k].exp() * eps[b * l + k];
            }
        }

        // Reconstruction: 0.5·Σ(g(z) − φ')²/σ² per transition, and ∂/∂z.
        let mut recon = 0.0;
        let mut dz = vec![T::zero(); n * l];
        match (&self.physics, &self.decoder_net) {
            (Some(ph), residual) => {
                let d = self.obs_dim;
                // The optional learned residual r(z), added to g(z).
                let extra =
                    residual.as_ref().map(|net| net.forward(&self.params.values, &z, n, &mut self.caches[2]).to_vec());
                let (mut g, mut r, mut dzb) = (vec![0.0; f], vec![0.0; f], vec![0.0; l]);
                let mut dres = vec![T::zero(); if extra.is_some() { n * f } else { 0 }];
                for b in 0..n {
                    let next: Vec<f32> = tr.next[b * d..(b + 1) * d].iter().map(|v| v.f64() as f32).collect();
                    let zb: Vec<f64> = z[b * l..(b + 1) * l].iter().map(|v| v.f64()).collect();
                    ph.decode(&next, &zb, &mut g);
                    for j in 0..f {
                        let pred = g[j] + extra.as_ref().map_or(0.0, |e| e[b * f + j].f64());
                        r[j] = pred - targets[b * f + j];
                        recon += 0.5 * r[j] * r[j] * inv_var;
                        r[j] *= inv_var * self.recon_weight * inv_n;
                        if extra.is_some() {
                            dres[b * f + j] = T::c(r[j]);
                        }
                    }
                    ph.vjp(&next, &zb, &r, &mut dzb);
                    for k in 0..l {
                        dz[b * l + k] = T::c(dzb[k]);
                    }
                }
                if let Some(net) = residual {
                    let mut dz_res = vec![T::zero(); n * l];
                    net.backward(
                        &self.params.values,
                        &mut self.params.grads,
                        &mut self.caches[2],
                        &dres,
                        Some(&mut dz_res),
                    );
                    for (a, b) in dz.iter_mut().zip(&dz_res) {
                        *a += *b;
                    }
                }
            }
            (None, Some(dec)) => {
                let cd = &mut self.caches[2];
                let y = dec.forward(&self.params.values, &z, n, cd).to_vec();
                let dy: Vec<T> = y
                    .iter()
                    .zip(&targets)
                    .map(|(&y, &t)| {
                        let r = y.f64() - t;
                        recon += 0.5 * r * r * inv_var;
                        T::c(r * inv_var * self.recon_weight * inv_n)
                    })
                    .collect();
                dec.backward(&self.params.values, &mut self.params.grads, cd, &dy, Some(&mut dz));
            }
            (None, None) => unreachable!("a learned decoder is built whenever there is no physics"),
        }

        // KL[q‖p] and the gradients of everything into the two heads.
        let mut kl_sum = 0.0;
        let (mut dp, mut dq) = (vec![T::zero(); n * 2 * l], vec![T::zero(); n * 2 * l]);
        let inv_n_t = T::c(inv_n);
        for b in 0..n {
            let rows = b * 2 * l..(b + 1) * 2 * l;
            let ((mp, sp), (mq, sq)) = (self.split(&p[rows.clone()]), self.split(&q[rows]));
            let (kl, gq, gp) = DiagGaussian::new(&mq, &sq).kl_with_grad(&DiagGaussian::new(&mp, &sp));
            kl_sum += kl.f64();
            let raw = |v: &[T], k: usize| v[b * 2 * l + l + k];
            for k in 0..l {
                let dzk = dz[b * l + k];
                let o = b * 2 * l;
                dq[o + k] = gq.mean[k] * inv_n_t + dzk;
                // The clamp passes gradient only inside its range.
                let inside = |s: T| s > T::c(LOG_STD.0) && s < T::c(LOG_STD.1);
                if inside(raw(&q, k)) {
                    dq[o + l + k] = gq.log_std[k] * inv_n_t + dzk * eps[b * l + k] * sq[k].exp();
                }
                dp[o + k] = gp.mean[k] * inv_n_t;
                if inside(raw(&p, k)) {
                    dp[o + l + k] = gp.log_std[k] * inv_n_t;
                }
            }
        }
        let [cp, cq, _] = &mut self.caches;
        self.prior.backward(&self.params.values, &mut self.params.grads, cp, &dp, None);
        self.posterior.backward(&self.params.values, &mut self.params.grads, cq, &dq, None);
        let (kl, recon) = (kl_sum * inv_n, recon * inv_n);
        ElboStats { loss: self.recon_weight * recon + kl, kl, recon }
    }

    /// Draws the reparameterisation noise for `n` transitions.
    pub fn noise(&mut self, n: usize) -> Vec<T> {
        (0..n * self.latent).map(|_| T::c(StandardNormal.sample(&mut self.rng))).collect()
    }
}

impl IntrinsicModule for Imsm<f32> {
    fn name(&self) -> &'static str {
        if self.physics.is_some() { "imsm" } else { "lbs" }
    }

    fn rewards(&mut self, rollout: &Rollout, out: &mut [f32]) {
        let tr = Transitions::<f32>::from_rollout(rollout);
        let values = if tr.is_empty() { Vec::new() } else { self.surprise(&tr) };
        super::scatter(&values, &tr.index, out);
    }

    fn update(&mut self, rollout: &Rollout) -> Vec<(&'static str, f64)> {
        let tr = Transitions::<f32>::from_rollout(rollout);
        if tr.is_empty() {
            return Vec::new();
        }
        let eps = self.noise(tr.len());
        let s = self.loss_and_grad(&tr, &eps);
        self.adam.step(&mut self.params.values, &self.params.grads);
        vec![("elbo_loss", s.loss), ("kl", s.kl), ("recon", s.recon)]
    }

    fn blobs(&self) -> BTreeMap<String, Blob> {
        let key = format!("{}/model", self.name());
        BTreeMap::from([(key, Blob { layout: self.params.layout().clone(), values: self.params.values.clone() })])
    }

    fn load_blobs(&mut self, blobs: &BTreeMap<String, Blob>) -> Result<()> {
        let key = format!("{}/model", self.name());
        let b = blobs.get(&key).ok_or_else(|| Error::Layout(format!("missing blob `{key}`")))?;
        self.params.load(&b.layout, &b.values)
    }

    fn optimiser(&self) -> Option<&Adam<f32>> {
        Some(&self.adam)
    }

    fn set_optimiser(&mut self, adam: Adam<f32>) -> Result<()> {
        super::replace_optimiser(&mut self.adam, adam)
    }

    /// The reparameterisation RNG, so a resumed run draws the same noise.
    fn save_state(&self) -> Vec<u8> {
        crate::env::snapshot(&self.rng)
    }

    fn load_state(&mut self, bytes: &[u8]) -> Result<()> {
        self.rng = crate::env::restore(bytes)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
