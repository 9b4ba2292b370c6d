//! IMSM: physical surprise. A prior p(z'|o,a) and a posterior q(z'|o,a,o')
//! over a latent physical state z', both diagonal Gaussians from MLPs, and a
//! decoder g(z') that predicts the next measurement φ'. The model trains on
//! the negative ELBO, w·E_q[−log N(φ'; g(z'), σ_φ²)] + KL[q‖p], with
//! reparameterised samples; the reward is J_i = KL[q‖p] in closed form.
//!
//! σ_φ is learned by default, one per noise channel of the physics (a
//! measurement, or the place it comes from; see [`NoiseScale`]). `learn_sigma
//! = false` keeps it fixed: the ablation.
//!
//! Where the physics reads a static state directly (the threat field), the
//! reward counts only the persistent part of each latent: every KL term is
//! weighed by whether its channel's readings repeat ([`Persistence`]), so a
//! channel of pure noise earns nothing. `persistence = false` is the ablation.
//!
//! With [`Decoder::Physics`] g is the environment's physics operator and φ'
//! its measurement of o' (IMSM proper). With [`Decoder::Learned`] g is an MLP
//! that reconstructs o' itself and knows no physics: the LBS ablation.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

mod persistence;
pub use persistence::Persistence;

use super::{IntrinsicConfig, IntrinsicModule, Transitions};
use crate::distributions::DiagGaussian;
use crate::env::Physics;
use crate::nn::Blob;
use crate::nn::{Activation, Adam, Mlp, MlpCache, Params};
use crate::num::Real;
use crate::rl::Rollout;
use crate::{Error, Result};

/// Log-stds are clamped to this range: it keeps the KL finite early on.
const LOG_STD: (f64, f64) = (-7.0, 2.0);

/// The physics reads observations in f32, whatever the model's precision.
fn as_f32<T: Real>(v: &[T]) -> Vec<f32> {
    v.iter().map(|x| x.f64() as f32).collect()
}

/// How much of its past each channel's noise estimate keeps per update.
const NOISE_DECAY: f64 = 0.99;

/// The learned likelihood scale: per noise channel, σ_φ² is the mean squared
/// residual (φ' − g(z'))² under the posterior, decayed over updates and
/// bounded below by σ_min². That mean is the σ_φ² that maximises the ELBO with
/// the rest of the model held fixed (its M-step), so σ_φ follows the model at
/// once rather than at the optimiser's pace.
///
/// What this does on a noisy TV: the first update sets σ_φ to the scale of
/// each channel's readings, where encoding them buys nothing, and a channel's
/// σ_φ falls only as far as the model learns to predict its readings. That
/// slows the posterior's encoding of noise but does not stop it: in a
/// linear-Gaussian model the ELBO alone cannot tell noise from an unknown
/// state (only the sum of prior and noise variance is identified), so the
/// TV's surprise still grows. [`Persistence`] is what removes it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoiseScale {
    sq: Vec<f64>,
    count: Vec<f64>,
    floor: f64,
}

impl NoiseScale {
    /// Every channel starts at `sigma` with the weight of one reading.
    pub fn new(channels: usize, sigma: f64, floor: f64) -> Self {
        Self { sq: vec![sigma * sigma; channels], count: vec![1.0; channels], floor }
    }

    pub fn var(&self, channel: usize) -> f64 {
        (self.sq[channel] / self.count[channel]).max(self.floor * self.floor)
    }

    pub fn sigma(&self) -> Vec<f64> {
        (0..self.sq.len()).map(|c| self.var(c).sqrt()).collect()
    }

    /// Folds in one update's squared residuals, each with its channel.
    pub fn observe(&mut self, channels: &[usize], residual_sq: &[f64]) {
        for (s, n) in self.sq.iter_mut().zip(&mut self.count) {
            *s *= NOISE_DECAY;
            *n *= NOISE_DECAY;
        }
        for (&c, &r2) in channels.iter().zip(residual_sq) {
            self.sq[c] += r2;
            self.count[c] += 1.0;
        }
    }
}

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
    /// The fixed σ_φ, or where the learned one starts.
    sigma_phi: f64,
    /// The learned σ_φ, if it is learned.
    noise: Option<NoiseScale>,
    /// How much of each channel is a persistent state, if the physics reads one directly.
    persistence: Option<Persistence>,
    /// The last loss evaluation's channels and squared residuals, for the M-step.
    residuals: (Vec<usize>, Vec<f64>),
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
        // With physics the posterior also reads the measurements φ(o) and φ(o'), so it can
        // place z' in states whose raw observation it has never seen (Deep Sea's
        // one-hot cells). The prior sees o and a only: it is the learned model of
        // the dynamics, and where it has no experience it has to be surprised.
        let m = if physics.is_some() { features } else { 0 };
        let prior = mlp(&mut params, "prior", obs_dim + n_actions, 2 * latent);
        let posterior = mlp(&mut params, "posterior", 2 * obs_dim + n_actions + 2 * m, 2 * latent);
        let decoder_net = match physics {
            None => Some(mlp(&mut params, "decoder", latent, obs_dim)),
            Some(_) if cfg.residual => Some(mlp(&mut params, "residual", latent, features)),
            Some(_) => None,
        };
        let channels = physics.as_ref().map_or(obs_dim, |p| p.noise_channels());
        let noise = cfg.learn_sigma.then(|| NoiseScale::new(channels, cfg.sigma_phi, cfg.sigma_min));
        let direct = physics.as_ref().is_some_and(|p| {
            p.latent_dim() == p.feature_dim() && p.direct_gains(&vec![0.0; obs_dim], &mut vec![0.0; p.feature_dim()])
        });
        let persistence = (cfg.persistence && direct).then(|| Persistence::new(channels));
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
            noise,
            persistence,
            residuals: Default::default(),
            recon_weight: cfg.recon_weight,
            adam,
            rng,
            caches: Default::default(),
        }
    }

    pub fn latent_dim(&self) -> usize {
        self.latent
    }

    /// σ_φ per noise channel: the learned values, or the fixed one for each.
    pub fn sigma(&self) -> Vec<f64> {
        match &self.noise {
            Some(n) => n.sigma(),
            None => vec![self.sigma_phi; self.physics.as_ref().map_or(self.obs_dim, |p| p.noise_channels())],
        }
    }

    /// The persistence estimate, if the reward uses one.
    pub fn persistence(&self) -> Option<&Persistence> {
        self.persistence.as_ref()
    }

    /// Per measurement of `obs`: its channel and its gain (physics that reads
    /// its state directly only).
    fn channels_and_gains(&self, obs: &[f32]) -> (Vec<usize>, Vec<f64>) {
        let ph = self.physics.as_ref().expect("persistence implies physics");
        let (mut ch, mut h) = (vec![0; self.features], vec![0.0; self.features]);
        ph.noise_channel(obs, &mut ch);
        ph.direct_gains(obs, &mut h);
        (ch, h)
    }

    /// [`Self::channels_and_gains`] and the readings themselves.
    fn direct_readings(&self, obs: &[f32]) -> (Vec<usize>, Vec<f64>, Vec<f32>) {
        let (ch, h) = self.channels_and_gains(obs);
        let mut phi = vec![0.0f32; self.features];
        self.physics.as_ref().expect("persistence implies physics").features(obs, &mut phi);
        (ch, h, phi)
    }

    /// The weight wⱼ of each latent of every transition's o' (see [`Persistence`]).
    fn persistence_weights(&self, tr: &Transitions<T>) -> Option<Vec<f64>> {
        let p = self.persistence.as_ref()?;
        let d = self.obs_dim;
        let mut w = Vec::with_capacity(tr.len() * self.latent);
        for b in 0..tr.len() {
            let (ch, h) = self.channels_and_gains(&as_f32(&tr.next[b * d..(b + 1) * d]));
            w.extend(ch.iter().zip(&h).map(|(&c, &h)| p.weight(c, h)));
        }
        Some(w)
    }

    /// Folds in the pairs of readings of one channel that each transition's
    /// o and o' hold (where the footprints overlap).
    fn observe_pairs(&mut self, tr: &Transitions<T>) {
        if self.persistence.is_none() {
            return;
        }
        let d = self.obs_dim;
        let mut pairs = Vec::new();
        for b in 0..tr.len() {
            let (c0, h0, r0) = self.direct_readings(&as_f32(&tr.obs[b * d..(b + 1) * d]));
            let (c1, h1, r1) = self.direct_readings(&as_f32(&tr.next[b * d..(b + 1) * d]));
            for j in (0..c1.len()).filter(|&j| h1[j] != 0.0) {
                if let Some(i) = (0..c0.len()).find(|&i| h0[i] != 0.0 && c0[i] == c1[j]) {
                    pairs.push((c1[j], (r0[i] as f64, h0[i]), (r1[j] as f64, h1[j])));
                }
            }
        }
        let p = self.persistence.as_mut().expect("checked above");
        for (c, a, b) in pairs {
            p.observe(c, a, b);
        }
        p.summarise();
    }

    /// The noise channel of each measurement of every transition's o'.
    fn channels(&self, tr: &Transitions<T>) -> Vec<usize> {
        let (d, f) = (self.obs_dim, self.features);
        match &self.physics {
            Some(ph) => {
                let mut out = vec![0; tr.len() * f];
                for (b, ch) in out.chunks_exact_mut(f).enumerate() {
                    let next = as_f32(&tr.next[b * d..(b + 1) * d]);
                    ph.noise_channel(&next, ch);
                }
                out
            }
            None => (0..tr.len()).flat_map(|_| 0..f).collect(),
        }
    }

    /// [o, onehot(a)] and [o, onehot(a), o', φ(o), φ(o')] per transition (no
    /// φ without physics).
    fn inputs(&self, tr: &Transitions<T>) -> (Vec<T>, Vec<T>) {
        let (d, a) = (self.obs_dim, self.n_actions);
        let m = if self.physics.is_some() { self.features } else { 0 };
        let (mut xp, mut xq) = (Vec::with_capacity(tr.len() * (d + a)), Vec::with_capacity(tr.len() * (2 * d + a + m)));
        let mut phi = vec![0.0f32; m];
        let mut measure = |o: &[T], out: &mut Vec<T>| {
            if let Some(ph) = &self.physics {
                let o = as_f32(o);
                ph.features(&o, &mut phi);
                out.extend(phi.iter().map(|&v| T::c(v as f64)));
            }
        };
        for (b, &act) in tr.actions.iter().enumerate() {
            let (o, next) = (&tr.obs[b * d..(b + 1) * d], &tr.next[b * d..(b + 1) * d]);
            let onehot = (0..a).map(|k| if k == act as usize { T::one() } else { T::zero() });
            xp.extend_from_slice(o);
            xp.extend(onehot.clone());
            xq.extend_from_slice(o);
            xq.extend(onehot);
            xq.extend_from_slice(next);
            measure(o, &mut xq);
            measure(next, &mut xq);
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

    /// J_i = KL[q(z'|o,a,o') ‖ p(z'|o,a)] per transition: the sum of its
    /// [`Self::surprise_terms`].
    pub fn surprise(&mut self, tr: &Transitions<T>) -> Vec<T> {
        let l = self.latent;
        self.surprise_terms(tr).chunks_exact(l).map(|t| t.iter().copied().sum()).collect()
    }

    /// Each latent's term of J_i, `latent_dim` per transition: its term of
    /// the KL, weighed by its persistence where that is estimated.
    pub fn surprise_terms(&mut self, tr: &Transitions<T>) -> Vec<T> {
        let (p, q) = self.heads(tr);
        let weights = self.persistence_weights(tr);
        let w = 2 * self.latent;
        let mut terms = Vec::with_capacity(tr.len() * self.latent);
        for (p, q) in p.chunks_exact(w).zip(q.chunks_exact(w)) {
            let ((mp, sp), (mq, sq)) = (self.split(p), self.split(q));
            terms.extend(DiagGaussian::new(&mq, &sq).kl_per_dim(&DiagGaussian::new(&mp, &sp)));
        }
        if let Some(wt) = weights {
            for (t, w) in terms.iter_mut().zip(wt) {
                *t *= T::c(w);
            }
        }
        terms
    }

    /// The measurement each transition's o' carries: φ(o') with physics, o' itself without.
    fn targets(&self, tr: &Transitions<T>) -> Vec<f64> {
        let d = self.obs_dim;
        match &self.physics {
            Some(ph) => {
                let mut out = Vec::with_capacity(tr.len() * self.features);
                let mut phi = vec![0.0f32; self.features];
                for b in 0..tr.len() {
                    let next = as_f32(&tr.next[b * d..(b + 1) * d]);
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

        // The predicted measurements g(z) (+ r(z)), or the learned decoder's o'.
        let d = self.obs_dim;
        let nexts: Vec<Vec<f32>> = match &self.physics {
            Some(_) => (0..n).map(|b| as_f32(&tr.next[b * d..(b + 1) * d])).collect(),
            None => Vec::new(),
        };
        let mut pred = vec![0.0; n * f];
        let net_out =
            self.decoder_net.as_ref().map(|net| net.forward(&self.params.values, &z, n, &mut self.caches[2]).to_vec());
        if let Some(ph) = &self.physics {
            for (b, g) in pred.chunks_exact_mut(f).enumerate() {
                let zb: Vec<f64> = z[b * l..(b + 1) * l].iter().map(|v| v.f64()).collect();
                ph.decode(&nexts[b], &zb, g);
            }
        }
        if let Some(y) = &net_out {
            for (p, y) in pred.iter_mut().zip(y) {
                *p += y.f64();
            }
        }

        // The likelihood: w·Σ ½(pred − φ')²/σ² per transition, with σ per channel.
        let channels = self.channels(tr);
        let mut recon = 0.0;
        let mut dpred = vec![0.0; n * f];
        let mut residual_sq = Vec::with_capacity(n * f);
        for (i, (dp, &ch)) in dpred.iter_mut().zip(&channels).enumerate() {
            let r = pred[i] - targets[i];
            let inv_var = self.noise.as_ref().map_or(inv_var, |s| 1.0 / s.var(ch));
            recon += 0.5 * r * r * inv_var;
            *dp = r * inv_var * self.recon_weight * inv_n;
            residual_sq.push(r * r);
        }
        self.residuals = (channels, residual_sq);

        // Back through the decoder to z.
        let mut dz = vec![T::zero(); n * l];
        if let Some(ph) = &self.physics {
            let mut dzb = vec![0.0; l];
            for b in 0..n {
                let zb: Vec<f64> = z[b * l..(b + 1) * l].iter().map(|v| v.f64()).collect();
                ph.vjp(&nexts[b], &zb, &dpred[b * f..(b + 1) * f], &mut dzb);
                for k in 0..l {
                    dz[b * l + k] = T::c(dzb[k]);
                }
            }
        }
        if let Some(net) = &self.decoder_net {
            let dy: Vec<T> = dpred.iter().map(|&v| T::c(v)).collect();
            let mut dz_net = vec![T::zero(); n * l];
            net.backward(&self.params.values, &mut self.params.grads, &mut self.caches[2], &dy, Some(&mut dz_net));
            for (a, b) in dz.iter_mut().zip(&dz_net) {
                *a += *b;
            }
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

    /// One training step: a gradient step on the negative ELBO, then the
    /// learned σ_φ's M-step on the residuals it saw.
    pub fn train_step(&mut self, tr: &Transitions<T>) -> ElboStats {
        let eps = self.noise(tr.len());
        let s = self.loss_and_grad(tr, &eps);
        self.adam.step(&mut self.params.values, &self.params.grads);
        if let Some(noise) = &mut self.noise {
            let (ch, r2) = std::mem::take(&mut self.residuals);
            noise.observe(&ch, &r2);
        }
        self.observe_pairs(tr);
        s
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
        let s = self.train_step(&tr);
        vec![("elbo_loss", s.loss), ("kl", s.kl), ("recon", s.recon)]
    }

    fn blobs(&self) -> BTreeMap<String, Blob> {
        let key = format!("{}/model", self.name());
        let mut blobs =
            BTreeMap::from([(key, Blob { layout: self.params.layout().clone(), values: self.params.values.clone() })]);
        if let Some(p) = &self.persistence {
            blobs.insert(persistence::BLOB.into(), p.blob());
        }
        blobs
    }

    fn load_blobs(&mut self, blobs: &BTreeMap<String, Blob>) -> Result<()> {
        let key = format!("{}/model", self.name());
        let b = blobs.get(&key).ok_or_else(|| Error::Layout(format!("missing blob `{key}`")))?;
        if let Some(p) = &mut self.persistence {
            let key = persistence::BLOB;
            p.load_blob(blobs.get(key).ok_or_else(|| Error::Layout(format!("missing blob `{key}`")))?)?;
        }
        self.params.load(&b.layout, &b.values)
    }

    fn optimiser(&self) -> Option<&Adam<f32>> {
        Some(&self.adam)
    }

    fn set_optimiser(&mut self, adam: Adam<f32>) -> Result<()> {
        super::replace_optimiser(&mut self.adam, adam)
    }

    /// The reparameterisation RNG, so a resumed run draws the same noise, the
    /// learned σ_φ and the persistence estimate.
    fn save_state(&self) -> Vec<u8> {
        crate::env::snapshot(&(&self.rng, &self.noise, &self.persistence))
    }

    fn load_state(&mut self, bytes: &[u8]) -> Result<()> {
        // Checkpoints from before the persistence estimate hold (rng, σ_φ)
        // only; such a run starts its estimate afresh.
        let fresh = self.persistence.as_ref().map(|p| Persistence::new(p.channels()));
        let (rng, noise, persistence): (ChaCha8Rng, Option<NoiseScale>, Option<Persistence>) =
            match crate::env::restore(bytes) {
                Ok(state) => state,
                Err(e) => match crate::env::restore::<(ChaCha8Rng, Option<NoiseScale>)>(bytes) {
                    Ok((rng, noise)) => (rng, noise, fresh),
                    Err(_) => return Err(e),
                },
            };
        let persistence = match (persistence, &self.persistence) {
            (Some(mut p), Some(_)) => {
                p.validate(self.sigma().len())?;
                p.summarise();
                Some(p)
            }
            (None, Some(_)) => {
                return Err(Error::State("the state has no persistence estimate, this model uses one".into()));
            }
            (Some(_), None) => {
                return Err(Error::State("the state has a persistence estimate, this model uses none".into()));
            }
            (None, None) => None,
        };
        let channels = |n: &Option<NoiseScale>| n.as_ref().map(|n| n.sq.len());
        if channels(&noise) != channels(&self.noise) {
            return Err(Error::State(format!(
                "the learned σ_φ has {:?} channels, this model {:?}",
                channels(&noise),
                channels(&self.noise)
            )));
        }
        if let Some(n) = &noise
            && n.sq.iter().chain(&n.count).any(|v| !v.is_finite() || *v < 0.0)
        {
            return Err(Error::State("the learned σ_φ holds a negative or non-finite value".into()));
        }
        self.rng = rng;
        self.noise = noise;
        self.persistence = persistence;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
