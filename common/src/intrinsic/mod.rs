//! Intrinsic rewards, computed where the data is collected (on the actor)
//! and carried in the trajectory, so every actor scores its own transitions
//! with its copy of the module; the learner trains the module.
//!
//! One module per method: [`imsm`] (physical surprise, and its LBS ablation
//! with a learned decoder), [`icm`], [`rnd`]. They share [`Transitions`], the
//! reward normaliser and the config.

pub mod exact;
pub mod icm;
pub mod imsm;
mod norm;
pub mod rnd;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::env::Physics;
use crate::nn::Blob;
use crate::nn::{Adam, AdamConfig};
use crate::rl::Rollout;
use crate::{Error, Result};
pub use norm::{RewardNormaliser, RunningMeanStd};

/// Which intrinsic reward a run uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    #[default]
    None,
    /// Physical surprise: KL[q(z'|o,a,o') ‖ p(z'|o,a)] with the env's physics as decoder.
    Imsm,
    /// The same with a learned MLP decoder of the next observation: no physics.
    Lbs,
    /// Random network distillation.
    Rnd,
    /// The intrinsic curiosity module: forward-model error in inverse-model features.
    Icm,
}

/// How IMSM has its posterior q(z'|o,a,o') and prior p(z'|o,a).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Posterior {
    /// Amortised: networks trained on the ELBO with the physics as decoder.
    #[default]
    Learned,
    /// In closed form, where the physics is linear-Gaussian (a power
    /// network's): nothing to learn. See [`exact`].
    Exact,
}

/// The `[intrinsic]` table of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IntrinsicConfig {
    pub method: Method,
    /// The policy maximises c1·J_e + c2·J_i.
    pub c1: f64,
    pub c2: f64,
    /// Hidden widths of the module's networks.
    pub hidden: Vec<usize>,
    #[serde(deserialize_with = "adam_over_default")]
    pub adam: AdamConfig,
    /// Gradient steps of the module per batch.
    pub epochs: usize,
    /// Divide J_i by a running std of its discounted return, for every
    /// method (as RND and LBS do), so c2 means the same across methods.
    pub normalise: bool,
    /// Discount of that return.
    pub gamma: f64,
    /// IMSM/LBS: std of the likelihood p(φ'|z') = N(g(z'), σ_φ²): where the
    /// learned σ_φ starts, or its fixed value with `learn_sigma = false`.
    pub sigma_phi: f64,
    /// IMSM/LBS: learn σ_φ per noise channel through the ELBO (the default).
    pub learn_sigma: bool,
    /// IMSM/LBS: the floor of the learned σ_φ.
    pub sigma_min: f64,
    /// IMSM: weigh each latent's surprise by how much of its reading is a
    /// persistent state, estimated from repeat readings (the default; only
    /// where the physics reads a static state directly, as the threat field's
    /// does). `false` is the ablation.
    pub persistence: bool,
    /// IMSM/LBS: weight of the reconstruction term in the negative ELBO.
    pub recon_weight: f64,
    /// IMSM: a learned posterior (the default) or the exact one.
    pub posterior: Posterior,
    /// IMSM: add a small learned MLP residual to the physics decoder, g(z) + r(z).
    pub residual: bool,
    /// LBS: size of the latent state (IMSM takes the physics' own).
    pub latent_dim: usize,
    /// IMSM: the `[intrinsic.physics]` table, how the physics' latent is built.
    pub physics: PhysicsConfig,
    /// RND: output size of the target and predictor networks.
    pub rnd_dim: usize,
    /// ICM: feature size, forward-loss weight β and reward scale η.
    pub icm_feature_dim: usize,
    pub icm_beta: f64,
    pub icm_eta: f64,
}

impl Default for IntrinsicConfig {
    fn default() -> Self {
        Self {
            method: Method::None,
            c1: 1.0,
            c2: 0.1,
            hidden: vec![64, 64],
            adam: Self::default_adam(),
            epochs: 1,
            normalise: true,
            gamma: 0.99,
            sigma_phi: 1.0,
            learn_sigma: true,
            sigma_min: 0.01,
            persistence: true,
            recon_weight: 1.0,
            posterior: Posterior::Learned,
            residual: false,
            latent_dim: 16,
            physics: PhysicsConfig::default(),
            rnd_dim: 32,
            icm_feature_dim: 32,
            icm_beta: 0.2,
            icm_eta: 1.0,
        }
    }
}

/// The `[intrinsic.physics]` table: IMSM's latent.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PhysicsConfig {
    /// On a power network, z is this many virtual nodes, the leading modes
    /// of the Kron latent over drawn episodes, and g is approximate (see
    /// `envs::power::virtual_nodes`). 0, the default: the exact Kron latent.
    pub virtual_nodes: usize,
}

fn adam_over_default<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<AdamConfig, D::Error> {
    AdamConfig::deserialize_over(d, IntrinsicConfig::default_adam())
}

impl IntrinsicConfig {
    /// Whether the module reads the environment's physics: IMSM does; LBS learns its decoder.
    pub fn needs_physics(&self) -> bool {
        self.method == Method::Imsm
    }

    /// The intrinsic modules' optimiser by default: lr 5e-4, gradients
    /// clipped to norm 1; a key `[intrinsic.adam]` leaves out keeps these.
    pub fn default_adam() -> AdamConfig {
        AdamConfig { lr: 5e-4, max_grad_norm: Some(1.0), ..AdamConfig::default() }
    }

    pub fn validate(&self) -> Result<()> {
        let f = |field: &str, reason: &str| Err(Error::config(format!("intrinsic.{field}"), reason));
        for (v, name) in [(self.c1, "c1"), (self.c2, "c2")] {
            if !(0.0..=1.0).contains(&v) {
                return f(name, "must be in [0, 1]");
            }
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return f("hidden", "needs at least one layer, all widths > 0");
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return f("gamma", "must be in [0, 1]");
        }
        if !(self.sigma_phi > 0.0 && self.sigma_phi.is_finite()) {
            return f("sigma_phi", "must be finite and > 0");
        }
        if self.learn_sigma && !(self.sigma_min > 0.0 && self.sigma_min < self.sigma_phi) {
            return f("sigma_min", "must be > 0 and below sigma_phi, where the learned σ_φ starts");
        }
        if !(self.recon_weight >= 0.0 && self.recon_weight.is_finite()) {
            return f("recon_weight", "must be finite and >= 0");
        }
        if self.epochs == 0 {
            return f("epochs", "must be > 0");
        }
        if self.latent_dim == 0 || self.rnd_dim == 0 || self.icm_feature_dim == 0 {
            return f("latent_dim", "latent_dim, rnd_dim and icm_feature_dim must be > 0");
        }
        if self.physics.virtual_nodes > 0 && self.method != Method::Imsm {
            return f("physics.virtual_nodes", "sets IMSM's physical latent; with another method it would do nothing");
        }
        if self.posterior == Posterior::Exact && (self.method != Method::Imsm || self.residual) {
            return f("posterior", "`exact` is IMSM's closed-form posterior over its physics, without a residual");
        }
        if !(0.0..=1.0).contains(&self.icm_beta) {
            return f("icm_beta", "must be in [0, 1]");
        }
        if !(self.icm_eta > 0.0 && self.icm_eta.is_finite()) {
            return f("icm_eta", "must be finite and > 0");
        }
        self.adam.validate().map_err(|e| match e {
            Error::Config { field, reason } => Error::config(format!("intrinsic.{field}"), reason),
            e => e,
        })
    }
}

/// A source of intrinsic reward for transitions (o, a, o').
pub trait IntrinsicModule: Send {
    /// The name used in configs and as the prefix of the module's blobs.
    fn name(&self) -> &'static str;
    /// Actor side: one raw intrinsic reward per transition of `rollout`
    /// (time-major) into `out`, with no gradients. A transition that ends an
    /// episode is scored against the episode's final observation
    /// ([`Rollout::final_obs`]), not the reset one that follows it.
    fn rewards(&mut self, rollout: &Rollout, out: &mut [f32]);
    /// Learner side: one gradient step on a rollout; returns named losses.
    fn update(&mut self, _rollout: &Rollout) -> Vec<(&'static str, f64)> {
        Vec::new()
    }
    /// The module's parameters and statistics as named blobs: what the
    /// weights message and checkpoints carry.
    fn blobs(&self) -> BTreeMap<String, Blob> {
        BTreeMap::new()
    }
    /// Loads what [`Self::blobs`] produced.
    fn load_blobs(&mut self, _blobs: &BTreeMap<String, Blob>) -> Result<()> {
        Ok(())
    }
    /// The optimiser's state, which checkpoints keep (the learner's side only).
    fn optimiser(&self) -> Option<&Adam<f32>> {
        None
    }
    fn set_optimiser(&mut self, _adam: Adam<f32>) -> Result<()> {
        Ok(())
    }
    /// Learner-side state outside the blobs, in full precision (RNGs, f64
    /// statistics), which checkpoints keep so a resume is exact.
    fn save_state(&self) -> Vec<u8> {
        Vec::new()
    }
    fn load_state(&mut self, _bytes: &[u8]) -> Result<()> {
        Ok(())
    }
}

/// Writes per-transition `values` to their time-major slots of `out`, and 0
/// to the rest (the transitions that end an episode).
pub(crate) fn scatter(values: &[f32], index: &[usize], out: &mut [f32]) {
    out.fill(0.0);
    for (v, &k) in values.iter().zip(index) {
        out[k] = *v;
    }
}

/// Replaces `slot` with `adam` if it is for as many parameters.
pub(crate) fn replace_optimiser(slot: &mut Adam<f32>, adam: Adam<f32>) -> Result<()> {
    if adam.len() != slot.len() {
        return Err(Error::shape("intrinsic optimiser state", slot.len(), adam.len()));
    }
    *slot = adam;
    Ok(())
}

/// No intrinsic reward.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoIntrinsic;

impl IntrinsicModule for NoIntrinsic {
    fn name(&self) -> &'static str {
        "none"
    }

    fn rewards(&mut self, _rollout: &Rollout, out: &mut [f32]) {
        out.fill(0.0);
    }
}

/// Builds the module a config names. `physics` is the environment's, where it has one; only
/// IMSM reads it ([`IntrinsicConfig::needs_physics`]).
pub fn build(
    cfg: &IntrinsicConfig,
    physics: Option<Box<dyn Physics>>,
    obs_dim: usize,
    n_actions: usize,
    seed: u64,
) -> Result<Box<dyn IntrinsicModule>> {
    cfg.validate()?;
    Ok(match cfg.method {
        Method::None => Box::new(NoIntrinsic),
        Method::Rnd => Box::new(rnd::Rnd::<f32>::new(cfg, obs_dim, seed)),
        Method::Icm => Box::new(icm::Icm::<f32>::new(cfg, obs_dim, n_actions, seed)),
        Method::Lbs => {
            Box::new(imsm::Imsm::<f32>::new(cfg, imsm::Decoder::learned(cfg, obs_dim), obs_dim, n_actions, seed))
        }
        Method::Imsm => {
            let physics = physics.ok_or_else(|| {
                Error::config("intrinsic.method", "imsm needs an environment with physics; this one has none")
            })?;
            match cfg.posterior {
                Posterior::Learned => {
                    Box::new(imsm::Imsm::<f32>::new(cfg, imsm::Decoder::Physics(physics), obs_dim, n_actions, seed))
                }
                Posterior::Exact => Box::new(exact::ExactImsm::new(physics)?),
            }
        }
    })
}

/// Fills `rollout.intrinsic` from `module`.
pub fn score(module: &mut dyn IntrinsicModule, rollout: &mut Rollout) {
    let mut out = std::mem::take(&mut rollout.intrinsic);
    out.resize(rollout.steps(), 0.0);
    module.rewards(rollout, &mut out);
    rollout.intrinsic = out;
}

/// The transitions (o, a, o') of a rollout, with their time-major index.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Transitions<T> {
    pub obs_dim: usize,
    pub obs: Vec<T>,
    pub actions: Vec<u32>,
    pub next: Vec<T>,
    pub index: Vec<usize>,
}

impl<T: crate::num::Real> Transitions<T> {
    /// Every transition of `r`, the last of each episode included, with the
    /// observation it led to: the episode's final one where it ended (so
    /// that the step that finishes the task is scored like any other; KL ≥
    /// 0 elsewhere, so leaving it out would pay for delay). A rollout
    /// without an ended step's final observation, which `validate` refuses,
    /// loses that step alone.
    pub fn from_rollout(r: &Rollout) -> Self {
        let (m, d) = (r.num_envs, r.obs_dim);
        let mut tr = Transitions { obs_dim: d, ..Self::default() };
        let mut finals = r.final_obs.iter().peekable();
        for k in 0..r.steps() {
            let next = if r.terminated[k] || r.truncated[k] {
                while finals.next_if(|(j, _)| *j < k).is_some() {}
                match finals.next_if(|(j, _)| *j == k) {
                    Some((_, o)) if o.len() == d => &o[..],
                    _ => continue,
                }
            } else if k + m < r.steps() {
                &r.obs[(k + m) * d..(k + m + 1) * d]
            } else {
                let i = k % m;
                &r.bootstrap_obs[i * d..(i + 1) * d]
            };
            tr.obs.extend(r.obs[k * d..(k + 1) * d].iter().map(|&v| T::c(v as f64)));
            tr.next.extend(next.iter().map(|&v| T::c(v as f64)));
            tr.actions.push(r.actions[k]);
            tr.index.push(k);
        }
        tr
    }

    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::{ActorCritic, PolicyConfig};
    use crate::envs::EnvConfig;
    use crate::train::Collector;
    use rand::SeedableRng;

    /// The step that ends an episode is scored against the episode's final
    /// observation, by every module: its J_i moves when that observation
    /// does, and nothing else's J_i does. (Before, such a step got J_i = 0
    /// whatever it led to.)
    #[test]
    fn every_module_scores_the_last_step_of_an_episode_against_its_final_observation() {
        let env = EnvConfig::DeepSea { size: 5, mapping_seed: None };
        let mut c = Collector::new(&env, 4, 0, 0).unwrap();
        let dims = crate::train::env_dims(&env, 0).unwrap();
        let (d, a) = (dims.obs, dims.actions);
        let agent = ActorCritic::<f32>::new(
            d,
            a,
            None,
            &PolicyConfig::default(),
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
        )
        .unwrap();
        let mut r = Rollout::default();
        c.collect(&agent, 12, &mut r).unwrap();
        r.validate().unwrap();
        let (k, _) = r.final_obs[0];
        assert!(r.terminated[k] || r.truncated[k]);
        for method in [Method::Icm, Method::Rnd, Method::Lbs, Method::Imsm] {
            let cfg = IntrinsicConfig { method, ..IntrinsicConfig::default() };
            let mut m = build(&cfg, env.physics(&cfg.physics).unwrap(), d, a, 3).unwrap();
            let mut before = vec![0.0; r.steps()];
            m.rewards(&r, &mut before);
            let mut moved = r.clone();
            moved.final_obs[0].1.iter_mut().for_each(|v| *v = 1.0 - *v);
            let mut after = vec![0.0; r.steps()];
            m.rewards(&moved, &mut after);
            assert!(before[k].is_finite() && before[k] != after[k], "{method:?}: J_i {} then {}", before[k], after[k]);
            for j in (0..r.steps()).filter(|&j| j != k) {
                assert_eq!(before[j], after[j], "{method:?}: step {j} moved with step {k}'s final observation");
            }
        }
    }
}
