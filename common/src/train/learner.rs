//! The update step: V-trace actor–critic on a batch, the intrinsic module, the learning rate.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::config::{EnvDims, TrainConfig, env_dims};
use crate::agent::{AcCache, ActorCritic};
use crate::checkpoint::Checkpoint;
use crate::distributions::Categorical;
use crate::intrinsic::{self, IntrinsicConfig, IntrinsicModule, RewardNormaliser};
use crate::nn::{Adam, AdamStats};
use crate::rl::{
    EntropyFloor, LossConfig, LossStats, Rollout, VtraceConfig, actor_critic_loss, uniform_cross_entropy, vtrace,
};
use crate::{Error, Result};

/// What one update did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct UpdateStats {
    pub loss: LossStats,
    pub grad_norm: f64,
    /// The loss or the gradient was not finite, so the policy did not change.
    pub skipped: bool,
    /// Mean importance ratio π/μ over the batch (1 when on-policy).
    pub mean_rho: f64,
    /// Mean raw J_i and J_e per step of the batch.
    pub intrinsic_mean: f64,
    pub extrinsic_mean: f64,
    /// The intrinsic module's own losses.
    pub intrinsic_losses: Vec<(&'static str, f64)>,
    /// The weight of the entropy floor's term after the update (`loss.ent_floor`).
    pub ent_floor_weight: f64,
}

/// The policy, its optimiser, the intrinsic module and the update rule.
#[derive(Debug)]
pub struct Learner {
    pub agent: ActorCritic,
    pub adam: Adam<f32>,
    pub gamma: f32,
    pub vtrace: VtraceConfig,
    pub loss: LossConfig,
    pub epochs: usize,
    /// The configured policy learning rate, and the run's length when it is
    /// annealed (see [`Learner::set_progress`]).
    base_lr: f64,
    anneal_over: Option<u64>,
    /// The intrinsic module the learner trains; actors score with copies.
    pub module: Box<dyn IntrinsicModule>,
    pub normaliser: RewardNormaliser,
    pub mix: IntrinsicConfig,
    /// Updates whose loss or gradient was not finite and so changed nothing.
    pub skipped_updates: u64,
    /// The weight of the entropy floor's term (`loss.ent_floor`).
    pub ent_floor: EntropyFloor,
    cache: AcCache<f32>,
    aux: AcCache<f32>,
}

impl std::fmt::Debug for Box<dyn IntrinsicModule> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "IntrinsicModule({})", self.name())
    }
}

impl Learner {
    pub fn new(cfg: &TrainConfig) -> Result<Self> {
        cfg.validate()?;
        let EnvDims { obs: obs_dim, actions: n_actions, slots, .. } = env_dims(&cfg.env, cfg.seed)?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let agent = ActorCritic::new(obs_dim, n_actions, slots, &cfg.policy, &mut rng)?;
        let adam = Adam::new(cfg.adam.clone(), agent.params.len());
        let module = cfg.intrinsic_module(obs_dim, n_actions)?;
        Ok(Self {
            agent,
            adam,
            gamma: cfg.gamma as f32,
            vtrace: cfg.vtrace.clone(),
            loss: cfg.loss.clone(),
            epochs: cfg.epochs,
            base_lr: cfg.adam.lr,
            anneal_over: cfg.anneal_lr.then_some(cfg.total_steps),
            module,
            normaliser: RewardNormaliser::new(cfg.intrinsic.gamma),
            mix: cfg.intrinsic.clone(),
            skipped_updates: 0,
            ent_floor: EntropyFloor::default(),
            cache: AcCache::default(),
            aux: AcCache::default(),
        })
    }

    /// Every trained model's parameters by name, as the weights message and
    /// a checkpoint carry them: `policy` and the intrinsic module's.
    pub fn blobs(&self) -> BTreeMap<String, crate::nn::Blob> {
        let mut b = self.module.blobs();
        b.insert("policy".to_string(), self.agent.to_blob());
        b
    }

    /// The learner's whole state at `version` / `env_steps` of the run `cfg`,
    /// as a checkpoint; the caller adds any actor states.
    pub fn checkpoint(&self, cfg: &TrainConfig, version: u64, env_steps: u64) -> Result<Checkpoint> {
        let config_toml =
            toml::to_string(cfg).map_err(|e| Error::config("config", format!("cannot be written as TOML: {e}")))?;
        let mut optimisers = BTreeMap::from([("policy".to_string(), self.adam.clone())]);
        if let Some(a) = self.module.optimiser() {
            optimisers.insert("intrinsic".to_string(), a.clone());
        }
        Ok(Checkpoint {
            version,
            env_steps,
            config_toml,
            blobs: self.blobs(),
            optimisers,
            states: BTreeMap::from([
                ("intrinsic".to_string(), self.module.save_state()),
                ("normaliser".to_string(), crate::env::snapshot(&self.normaliser)),
                ("entropy_floor".to_string(), crate::env::snapshot(&self.ent_floor)),
            ]),
        })
    }

    /// Tells the learner how many env steps the run has trained on before the
    /// next update. With `anneal_lr` the policy's learning rate becomes
    /// `lr · (1 − env_steps / total_steps)`; it is a function of the count
    /// alone, so a resumed run continues the same schedule.
    pub fn set_progress(&mut self, env_steps: u64) {
        if let Some(total) = self.anneal_over {
            let frac = 1.0 - env_steps as f64 / total.max(1) as f64;
            self.adam.config.lr = self.base_lr * frac.clamp(0.0, 1.0);
        }
    }

    /// One gradient step of the policy on `r`, its rewards and discounts
    /// given; the values (and so the bootstraps) are the current ones.
    /// Returns the loss, the optimiser's report and the log importance ratios.
    fn policy_step(
        &mut self,
        r: &Rollout,
        rewards: &[f32],
        discounts: &[f32],
        truncated: &(Vec<usize>, Vec<f32>),
    ) -> (LossStats, AdamStats, Vec<f32>) {
        let (n, m, a, gamma) = (r.steps(), r.num_envs, self.agent.n_actions, self.gamma);
        let mut rewards = rewards.to_vec();
        let (steps, obs) = truncated;
        if !steps.is_empty() {
            let v = self.agent.values(obs, steps.len(), &mut self.aux);
            for (k, v) in steps.iter().zip(v) {
                rewards[*k] += gamma * v;
            }
        }
        let bootstrap = self.agent.values(&r.bootstrap_obs, m, &mut self.aux).to_vec();

        // Target policy on the batch.
        let (logits, values) = self.agent.forward(&r.obs, n, &mut self.cache);
        let (logits, values) = (logits.to_vec(), values.to_vec());
        let masks = r.masks();
        let mut c = Categorical::from_logits(&logits[..a]);
        let log_rhos: Vec<f32> = (0..n)
            .map(|k| {
                c.set_masked_logits(&logits[k * a..(k + 1) * a], masks.map(|m| &m[k * a..(k + 1) * a]));
                c.log_prob(r.actions[k] as usize) - r.behaviour_logp[k]
            })
            .collect();
        let vt = vtrace(&log_rhos, &rewards, discounts, &values, &bootstrap, &self.vtrace);

        // Loss, backprop, Adam.
        let (mut dlogits, mut dvalues) = (vec![0.0; n * a], vec![0.0; n]);
        let mut loss = actor_critic_loss(
            &logits,
            masks,
            &values,
            &r.actions,
            &vt.pg_adv,
            &vt.vs,
            &self.loss,
            &mut dlogits,
            &mut dvalues,
        );
        if self.ent_floor.weight > 0.0 {
            loss.total += uniform_cross_entropy(&logits, a, masks, self.ent_floor.weight as f32, &mut dlogits);
        }
        self.ent_floor.observe(&self.loss, loss.entropy);
        self.agent.params.zero_grad();
        self.agent.backward(&mut self.cache, &dlogits, &dvalues);
        let p = &mut self.agent.params;
        // A non-finite loss or gradient leaves the policy as it was (Adam
        // refuses the step); the batch is counted as skipped.
        let s = if loss.total.is_finite() {
            self.adam.step(&mut p.values, &p.grads)
        } else {
            AdamStats { grad_norm: f64::NAN, clip_scale: 0.0, skipped: true }
        };
        (loss, s, log_rhos)
    }

    /// An update on a rollout whose environment `i` is stream `i` (the
    /// single-process trainer's case).
    pub fn update(&mut self, r: &Rollout) -> UpdateStats {
        let streams: Vec<String> = (0..r.num_envs).map(|i| i.to_string()).collect();
        self.update_streams(r, &streams)
    }

    /// `epochs` gradient steps on a rollout, correcting for the behaviour policy
    /// with V-trace. `streams` names each column's environment stream (e.g.
    /// `actor-0/3`), across which the intrinsic normaliser carries its return.
    pub fn update_streams(&mut self, r: &Rollout, streams: &[String]) -> UpdateStats {
        let (n, gamma) = (r.steps(), self.gamma);

        // Rewards: c1·J_e + c2·J_i, with J_i scaled by the running std of its
        // discounted return. Discounts: a time-limit cut ends the trace but is
        // paid the discounted value of the state it cut off.
        let done: Vec<bool> = r.terminated.iter().zip(&r.truncated).map(|(&d, &t)| d || t).collect();
        let mut scale = 1.0;
        if self.mix.method != intrinsic::Method::None && self.mix.normalise {
            self.normaliser.observe(&r.intrinsic, &done, streams);
            scale = self.normaliser.scale();
        }
        let (c1, c2) = (self.mix.c1 as f32, (self.mix.c2 * scale) as f32);
        let rewards: Vec<f32> = r.rewards.iter().zip(&r.intrinsic).map(|(e, i)| c1 * e + c2 * i).collect();
        let discounts: Vec<f32> =
            r.terminated.iter().zip(&r.truncated).map(|(&d, &t)| if d || t { 0.0 } else { gamma }).collect();
        // A time-limit cut bootstraps from its final observation; a terminal one does not.
        let cut = || r.final_obs.iter().filter(|(k, _)| r.truncated[*k]);
        let truncated: (Vec<usize>, Vec<f32>) =
            (cut().map(|(k, _)| *k).collect(), cut().flat_map(|(_, o)| o.iter().copied()).collect());
        let mut stats = Vec::with_capacity(self.epochs);
        for _ in 0..self.epochs {
            stats.push(self.policy_step(r, &rewards, &discounts, &truncated));
        }
        // The report is the first pass's, on the behaviour policy's batch.
        let skipped = stats.iter().any(|(_, s, _)| s.skipped);
        let (loss, s, log_rhos) = stats.swap_remove(0);
        self.skipped_updates += skipped as u64;
        let mean_rho = log_rhos.iter().map(|l| (*l as f64).exp()).sum::<f64>() / n as f64;
        let mut intrinsic_losses = Vec::new();
        for _ in 0..self.mix.epochs {
            intrinsic_losses = self.module.update(r);
        }
        let intrinsic_mean = r.intrinsic.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let extrinsic_mean = r.rewards.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        UpdateStats {
            loss,
            grad_norm: s.grad_norm,
            skipped,
            mean_rho,
            intrinsic_mean,
            extrinsic_mean,
            intrinsic_losses,
            ent_floor_weight: self.ent_floor.weight,
        }
    }
}
