//! Actor–critic with V-trace, top to bottom: collecting rollouts, the update
//! step, and the single-process training loop that joins them.
//!
//! The distributed learner calls the same [`Learner::update`] on
//! trajectories that arrive from actors; the actors run [`Collector`].

use std::collections::{BTreeMap, VecDeque};
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::agent::{AcCache, ActorCritic, PolicyConfig};
use crate::checkpoint::Checkpoint;
use crate::dist::Categorical;
use crate::env::{EpisodeStats, Space, VecEnv};
use crate::envs::EnvConfig;
use crate::intrinsic::{self, IntrinsicConfig, IntrinsicModule, RewardNormaliser};
use crate::metrics::UpdateRecord;
use crate::nn::{Adam, AdamConfig, AdamStats};
use crate::rl::{
    EntropyFloor, LossConfig, LossStats, Rollout, VtraceConfig, actor_critic_loss, uniform_cross_entropy, vtrace,
};
use crate::{Error, Result};

/// Everything that defines a training run; one TOML file, CLI overrides.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub seed: u64,
    pub env: EnvConfig,
    /// M: environments stepped in lockstep.
    pub num_envs: usize,
    /// T: steps per environment per rollout.
    pub rollout_len: usize,
    pub total_steps: u64,
    /// Gradient steps of the policy on each batch: later passes are
    /// off-policy, which V-trace corrects.
    pub epochs: usize,
    /// Decay the policy's learning rate linearly towards 0 over
    /// `total_steps` (CleanRL's PPO default), so the final weights settle
    /// instead of drifting at a constant step size.
    pub anneal_lr: bool,
    pub gamma: f64,
    pub vtrace: VtraceConfig,
    pub loss: LossConfig,
    /// The policy's optimiser; a key `[adam]` leaves out keeps the trainer's
    /// default ([`TrainConfig::default_adam`]).
    #[serde(deserialize_with = "adam_over_default")]
    pub adam: AdamConfig,
    pub policy: PolicyConfig,
    /// The intrinsic reward and how it is mixed with the extrinsic one.
    pub intrinsic: IntrinsicConfig,
    /// Stop early once the mean return of the last 20 episodes reaches this.
    pub target_return: Option<f64>,
    /// Actor–learner settings; the single-process trainer ignores them.
    pub distributed: DistributedConfig,
}

/// How the distributed learner batches, broadcasts and checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistributedConfig {
    /// Run name; all keys live under `imsm/<run>/`.
    pub run: String,
    /// Trajectories (each `num_envs × rollout_len`) per update, asynchronous mode.
    pub batch_trajectories: usize,
    /// Trajectories from a policy more than this many versions old are dropped.
    pub max_lag: u64,
    /// Broadcast weights every this many updates.
    pub broadcast_every: u64,
    /// Checkpoint every this many updates (and on SIGINT/SIGTERM).
    pub checkpoint_every: u64,
    /// Bound of the learner's ingest queue, in messages: the backpressure.
    pub queue_capacity: usize,
    /// Trajectories an actor may send beyond the learner's last ack.
    pub max_in_flight: u64,
    pub max_message_bytes: usize,
    /// Trajectories with a larger |observation|, |reward| or |J_i| are
    /// rejected (`magnitude`): finite but large enough to overflow f32 in the update.
    pub max_abs_obs: f64,
    pub max_abs_reward: f64,
    pub max_abs_intrinsic: f64,
    /// At most this many actor ids are tracked (acks, counts); more are forgotten.
    pub max_tracked_actors: usize,
    /// Seconds an actor's counts are kept after it left.
    pub actor_grace_s: f64,
    /// Synchronous mode: each version takes exactly one trajectory from each
    /// of this many actors, ordered by actor id, so a seeded run is reproducible.
    pub sync_actors: Option<usize>,
}

impl Default for DistributedConfig {
    fn default() -> Self {
        Self {
            run: "default".into(),
            batch_trajectories: 1,
            max_lag: 8,
            broadcast_every: 1,
            checkpoint_every: 100,
            queue_capacity: 8,
            max_in_flight: 2,
            max_message_bytes: crate::wire::DEFAULT_MAX_MESSAGE_BYTES,
            max_abs_obs: 1e6,
            max_abs_reward: 1e6,
            max_abs_intrinsic: 1e6,
            max_tracked_actors: 1024,
            actor_grace_s: 30.0,
            sync_actors: None,
        }
    }
}

impl DistributedConfig {
    pub fn validate(&self) -> Result<()> {
        crate::transport::Keys::new(&self.run)?;
        for (v, f) in [
            (self.batch_trajectories as u64, "distributed.batch_trajectories"),
            (self.broadcast_every, "distributed.broadcast_every"),
            (self.checkpoint_every, "distributed.checkpoint_every"),
            (self.queue_capacity as u64, "distributed.queue_capacity"),
            (self.max_in_flight, "distributed.max_in_flight"),
            (self.max_message_bytes as u64, "distributed.max_message_bytes"),
            (self.max_tracked_actors as u64, "distributed.max_tracked_actors"),
        ] {
            if v == 0 {
                return Err(Error::config(f, "must be > 0"));
            }
        }
        if self.max_message_bytes > crate::wire::MAX_MESSAGE_BYTES_LIMIT {
            return Err(Error::config("distributed.max_message_bytes", "must be at most 1 GiB"));
        }
        for (v, f) in [
            (self.max_abs_obs, "distributed.max_abs_obs"),
            (self.max_abs_reward, "distributed.max_abs_reward"),
            (self.max_abs_intrinsic, "distributed.max_abs_intrinsic"),
            (self.actor_grace_s, "distributed.actor_grace_s"),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(Error::config(f, "must be finite and > 0"));
            }
        }
        if self.sync_actors == Some(0) {
            return Err(Error::config("distributed.sync_actors", "must be > 0"));
        }
        Ok(())
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            env: EnvConfig::Cartpole,
            num_envs: 8,
            rollout_len: 32,
            total_steps: 500_000,
            epochs: 1,
            anneal_lr: false,
            gamma: 0.99,
            vtrace: VtraceConfig::default(),
            loss: LossConfig::default(),
            adam: Self::default_adam(),
            policy: PolicyConfig::default(),
            intrinsic: IntrinsicConfig::default(),
            target_return: None,
            distributed: DistributedConfig::default(),
        }
    }
}

fn adam_over_default<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<AdamConfig, D::Error> {
    AdamConfig::deserialize_over(d, TrainConfig::default_adam())
}

impl TrainConfig {
    /// The policy's optimiser by default: lr 1e-3, gradients clipped to norm 0.5.
    pub fn default_adam() -> AdamConfig {
        AdamConfig { lr: 1e-3, max_grad_norm: Some(0.5), ..AdamConfig::default() }
    }

    pub fn validate(&self) -> Result<()> {
        if self.num_envs == 0 {
            return Err(Error::config("num_envs", "must be > 0"));
        }
        if self.rollout_len == 0 {
            return Err(Error::config("rollout_len", "must be > 0"));
        }
        if self.epochs == 0 {
            return Err(Error::config("epochs", "must be > 0"));
        }
        if !(0.0..=1.0).contains(&self.gamma) {
            return Err(Error::config("gamma", "must be in [0, 1]"));
        }
        self.env.validate()?;
        self.vtrace.validate()?;
        self.loss.validate()?;
        self.adam.validate()?;
        self.policy.validate()?;
        self.intrinsic.validate()?;
        if self.intrinsic.method == intrinsic::Method::Imsm && !self.env.has_physics() {
            return Err(Error::config(
                "intrinsic.method",
                format!("imsm needs an environment with physics; `{}` has none", self.env.id()),
            ));
        }
        self.distributed.validate()
    }
}

/// An environment's sizes, as the policy and the trajectories take them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EnvDims {
    pub obs: usize,
    pub actions: usize,
    /// Whether it reports valid actions ([`crate::env::Env::masks_actions`]).
    pub masked: bool,
    /// How its observation splits into slots, if it does ([`crate::env::Env::slot_shape`]).
    pub slots: Option<crate::nn::SlotShape>,
}

/// Observation and action sizes of an environment, checked for what the
/// policy supports (flat box observations, discrete actions).
pub fn env_dims(env: &EnvConfig, seed: u64) -> Result<EnvDims> {
    let probe = env.make(seed)?;
    let obs = match probe.observation_space() {
        Space::Box { low, .. } => low.len(),
        Space::Discrete(_) => return Err(Error::config("env", "discrete observations are not supported")),
    };
    match probe.action_space() {
        Space::Discrete(actions) => {
            Ok(EnvDims { obs, actions, masked: probe.masks_actions(), slots: probe.slot_shape() })
        }
        Space::Box { .. } => Err(Error::config("env", "continuous actions are not supported")),
    }
}

/// Runs a copy of the policy on M environments and records rollouts.
#[derive(Debug)]
pub struct Collector {
    venv: VecEnv,
    rng: ChaCha8Rng,
    cache: AcCache<f32>,
    actions: Vec<u32>,
    /// The same actions as `usize`, reused so an env step allocates nothing.
    step_actions: Vec<usize>,
    logp: Vec<f32>,
}

impl Collector {
    /// `problem_seed` fixes the MDP (e.g. Deep Sea's action mapping) and
    /// must be the run's seed, so every actor of a run plays the same
    /// problem; `stream_seed` fixes this collector's episodes and actions.
    pub fn new(env: &EnvConfig, num_envs: usize, problem_seed: u64, stream_seed: u64) -> Result<Self> {
        let envs = env.make_many(num_envs, problem_seed)?;
        Ok(Self {
            venv: VecEnv::new(envs, stream_seed),
            rng: ChaCha8Rng::seed_from_u64(stream_seed ^ 0x5eed_ac70),
            cache: AcCache::default(),
            actions: Vec::new(),
            step_actions: Vec::new(),
            logp: Vec::new(),
        })
    }

    /// The environments and the action RNG: what a synchronous actor sends
    /// with each trajectory, so a resumed run continues its episode streams.
    pub fn save_state(&self) -> Vec<u8> {
        crate::env::snapshot(&(self.venv.save_state(), &self.rng))
    }

    pub fn load_state(&mut self, bytes: &[u8]) -> Result<()> {
        let (venv, rng): (Vec<u8>, ChaCha8Rng) = crate::env::restore(bytes)?;
        self.venv.load_state(&venv)?;
        self.rng = rng;
        Ok(())
    }

    /// Fills `out` with `len` steps of every environment under `agent`.
    pub fn collect(&mut self, agent: &ActorCritic, len: usize, out: &mut Rollout) -> Result<()> {
        let m = self.venv.num_envs();
        *out = Rollout { num_envs: m, len, obs_dim: self.venv.obs_dim(), ..std::mem::take(out) };
        out.clear();
        // Filled by the intrinsic module once one is configured.
        out.intrinsic.resize(m * len, 0.0);
        for t in 0..len {
            out.obs.extend_from_slice(self.venv.obs());
            let masks = self.venv.masks();
            agent.act(self.venv.obs(), masks, m, &mut self.rng, &mut self.cache, &mut self.actions, &mut self.logp);
            out.masks.extend_from_slice(masks.unwrap_or_default());
            out.actions.extend_from_slice(&self.actions);
            out.behaviour_logp.extend_from_slice(&self.logp);
            self.step_actions.clear();
            self.step_actions.extend(self.actions.iter().map(|&a| a as usize));
            let s = self.venv.step(&self.step_actions)?;
            out.rewards.extend_from_slice(&s.rewards);
            out.terminated.extend_from_slice(&s.terminated);
            out.truncated.extend_from_slice(&s.truncated);
            out.final_obs.extend(s.final_obs.iter().map(|(i, o)| (t * m + i, o.clone())));
            out.episodes.extend_from_slice(&s.finished);
        }
        out.bootstrap_obs.extend_from_slice(self.venv.obs());
        Ok(())
    }
}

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
        let module = intrinsic::build(&cfg.intrinsic, &cfg.env, obs_dim, n_actions, cfg.seed)?;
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
    pub fn blobs(&self) -> BTreeMap<String, crate::wire::Blob> {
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

/// The end of a single-process run.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSummary {
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: Vec<EpisodeStats>,
    /// Env steps at which the last-20 mean first reached `target_return`.
    pub reached_target_at: Option<u64>,
}

/// The last 20 finished episodes, for the running means in the metrics.
#[derive(Clone, Debug, Default)]
pub struct RecentEpisodes(VecDeque<(f64, bool)>);

impl RecentEpisodes {
    pub const LEN: usize = 20;

    pub fn push(&mut self, e: &EpisodeStats) {
        if self.0.len() == Self::LEN {
            self.0.pop_front();
        }
        self.0.push_back((e.ret, e.success));
    }

    pub fn is_full(&self) -> bool {
        self.0.len() == Self::LEN
    }

    pub fn mean_return(&self) -> Option<f64> {
        (!self.0.is_empty()).then(|| self.0.iter().map(|e| e.0).sum::<f64>() / self.0.len() as f64)
    }

    pub fn success_rate(&self) -> Option<f64> {
        (!self.0.is_empty()).then(|| self.0.iter().filter(|e| e.1).count() as f64 / self.0.len() as f64)
    }
}

/// Single-process training: collect, update, repeat. `on_update` sees each
/// update's record and the episodes that finished in its rollout.
pub fn train(cfg: &TrainConfig, on_update: impl FnMut(&UpdateRecord, &[EpisodeStats])) -> Result<TrainSummary> {
    train_learner(cfg, on_update).map(|(summary, _)| summary)
}

/// [`train`], also handing back the trained learner (to checkpoint it).
pub fn train_learner(
    cfg: &TrainConfig,
    mut on_update: impl FnMut(&UpdateRecord, &[EpisodeStats]),
) -> Result<(TrainSummary, Learner)> {
    let mut learner = Learner::new(cfg)?;
    let mut collector = Collector::new(&cfg.env, cfg.num_envs, cfg.seed, cfg.seed)?;
    let mut rollout = Rollout::default();
    let mut recent = RecentEpisodes::default();
    let mut summary = TrainSummary { env_steps: 0, updates: 0, episodes: Vec::new(), reached_target_at: None };
    let start = Instant::now();
    while summary.env_steps < cfg.total_steps {
        collector.collect(&learner.agent, cfg.rollout_len, &mut rollout)?;
        learner.set_progress(summary.env_steps);
        // One process: the learner's module scores, as an actor's copy would.
        intrinsic::score(learner.module.as_mut(), &mut rollout);
        let stats = learner.update(&rollout);
        summary.env_steps += rollout.steps() as u64;
        summary.updates += 1;
        rollout.episodes.iter().for_each(|e| recent.push(e));
        summary.episodes.extend_from_slice(&rollout.episodes);
        let mean = recent.mean_return();
        let secs = start.elapsed().as_secs_f64().max(1e-9);
        let rec = UpdateRecord {
            version: summary.updates,
            env_steps: summary.env_steps,
            updates_per_s: summary.updates as f64 / secs,
            env_steps_per_s: summary.env_steps as f64 / secs,
            loss: stats.loss.total,
            policy_loss: stats.loss.policy,
            value_loss: stats.loss.value,
            entropy: stats.loss.entropy,
            grad_norm: stats.grad_norm,
            lr: learner.adam.config.lr,
            ent_floor_weight: stats.ent_floor_weight,
            skipped_updates: learner.skipped_updates,
            mean_return_20: mean,
            success_rate_20: recent.success_rate(),
            intrinsic_mean: stats.intrinsic_mean,
            extrinsic_mean: stats.extrinsic_mean,
            intrinsic_loss: stats.intrinsic_losses.first().map_or(0.0, |l| l.1),
            episodes: summary.episodes.len() as u64,
            time_s: secs,
            ..UpdateRecord::default()
        };
        on_update(&rec, &rollout.episodes);
        if let (Some(target), Some(mean)) = (cfg.target_return, mean)
            && recent.is_full()
            && mean >= target
        {
            summary.reached_target_at = Some(summary.env_steps);
            break;
        }
    }
    Ok((summary, learner))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A policy made deterministic (entropy ≈ 0) has no gradient back: the
    /// entropy bonus leaves it there, and the floor's term pulls it out. Once
    /// the entropy is above the floor, the term's weight falls back to 0.
    #[test]
    fn an_entropy_floor_pulls_a_deterministic_policy_back() {
        let run = |floor: f64| {
            // The threat field's sparse reward keeps the advantages small, as
            // in the runs where policies collapsed.
            let cfg = TrainConfig {
                env: EnvConfig::parse("threat:12").unwrap(),
                loss: LossConfig { ent_floor: floor, ..LossConfig::default() },
                ..TrainConfig::default()
            };
            let mut l = Learner::new(&cfg).unwrap();
            let p = &mut l.agent.params;
            let w = p.layout().get("actor.2.weight").unwrap().range();
            let b = p.layout().get("actor.2.bias").unwrap().range();
            p.values[w].fill(0.0);
            p.values[b].copy_from_slice(&[12.0, -12.0, -12.0, -12.0]);
            let mut collector = Collector::new(&cfg.env, cfg.num_envs, 1, 1).unwrap();
            let mut r = Rollout::default();
            let (mut first, mut last, mut peak) = (None, 0.0, 0.0f64);
            for _ in 0..300 {
                collector.collect(&l.agent, cfg.rollout_len, &mut r).unwrap();
                let s = l.update(&r);
                first.get_or_insert(s.loss.entropy);
                (last, peak) = (s.loss.entropy, peak.max(s.ent_floor_weight));
            }
            (first.unwrap(), last, peak, l.ent_floor.weight)
        };
        let (h0, h_fixed, peak_fixed, _) = run(0.0);
        assert!(h0 < 1e-3, "the start is deterministic: H = {h0}");
        assert!(h_fixed < 1e-3, "the bonus alone left it deterministic, H = {h_fixed}");
        assert_eq!(peak_fixed, 0.0);
        let (_, h_floor, peak, end) = run(0.3);
        assert!(h_floor > 0.3, "the floor brought the entropy back to {h_floor}");
        assert!(peak > 0.0 && peak <= 1.0, "the weight rose, boundedly, to {peak}");
        assert!(end < peak, "and fell once the entropy was above the floor ({end} < {peak})");
    }

    /// A partial `[adam]` or `[intrinsic.adam]` table changes only the keys
    /// it names; the rest keep the trainer's and the modules' own defaults,
    /// which differ from each other and from `AdamConfig::default()`.
    #[test]
    fn a_partial_adam_table_keeps_the_other_defaults() {
        let cfg: TrainConfig = toml::from_str("[adam]\nbeta1 = 0.9\n[intrinsic.adam]\nlr = 0.002\n").unwrap();
        assert_eq!(cfg.adam, AdamConfig { beta1: 0.9, ..TrainConfig::default_adam() });
        assert_eq!(cfg.intrinsic.adam, AdamConfig { lr: 0.002, ..IntrinsicConfig::default_adam() });
        assert_eq!(cfg.adam.max_grad_norm, Some(0.5));
        assert_eq!(cfg.intrinsic.adam.max_grad_norm, Some(1.0));
        // A whole table round-trips, and a misspelt key is named with its line.
        let back: TrainConfig = toml::from_str(&toml::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
        let e = toml::from_str::<TrainConfig>("seed = 2\n[adam]\nbeta_1 = 0.9\n").unwrap_err().to_string();
        assert!(e.contains("beta_1") && e.contains("line 3"), "{e}");
    }

    /// `[intrinsic.physics]` sets IMSM's latent; a misspelt key is named.
    #[test]
    fn the_physics_table_sets_the_virtual_nodes_and_names_a_misspelt_key() {
        let cfg: TrainConfig = toml::from_str("[intrinsic.physics]\nvirtual_nodes = 64\n").unwrap();
        assert_eq!(cfg.intrinsic.physics.virtual_nodes, 64);
        assert_eq!(TrainConfig::default().intrinsic.physics.virtual_nodes, 0);
        let e = toml::from_str::<TrainConfig>("[intrinsic.physics]\nvirtual_node = 64\n").unwrap_err().to_string();
        assert!(e.contains("virtual_node") && e.contains("line 2"), "{e}");
        // Only IMSM has a physical latent: with another method the key would do nothing.
        let e = cfg.intrinsic.validate().unwrap_err().to_string();
        assert!(e.contains("intrinsic.physics.virtual_nodes"), "{e}");
        let imsm = IntrinsicConfig { method: crate::intrinsic::Method::Imsm, ..cfg.intrinsic.clone() };
        assert!(imsm.validate().is_ok());
    }

    /// Each pass recomputes the target policy and values, so two epochs on a
    /// batch are exactly two one-epoch updates on it (with no intrinsic
    /// module, whose own update would also run twice).
    #[test]
    fn two_epochs_on_a_batch_are_two_updates_on_it() {
        let cfg = TrainConfig::default();
        let mut once = Learner::new(&cfg).unwrap();
        let mut twice = Learner::new(&TrainConfig { epochs: 2, ..cfg.clone() }).unwrap();
        let mut collector = Collector::new(&cfg.env, cfg.num_envs, 1, 1).unwrap();
        let mut r = Rollout::default();
        collector.collect(&once.agent, cfg.rollout_len, &mut r).unwrap();
        let first = once.update(&r);
        let after_one = once.agent.params.values.clone();
        once.update(&r);
        let s = twice.update(&r);
        assert_eq!(twice.adam.step, 2);
        assert_ne!(after_one, once.agent.params.values, "the second pass moved the policy");
        assert_eq!(twice.agent.params.values, once.agent.params.values);
        assert_eq!(s.loss, first.loss, "the report is the first pass's");
    }

    /// With `anneal_lr` the step size falls linearly in the env steps
    /// trained on before each update; without it, it stays put.
    #[test]
    fn anneal_lr_decays_the_step_size_linearly_over_the_run() {
        let base = TrainConfig { total_steps: 8 * 32 * 10, ..TrainConfig::default() };
        for anneal in [false, true] {
            let mut lrs = Vec::new();
            train(&TrainConfig { anneal_lr: anneal, ..base.clone() }, |rec, _| lrs.push(rec.lr)).unwrap();
            assert_eq!(lrs.len(), 10);
            for (k, lr) in lrs.iter().enumerate() {
                let want = if anneal { 1e-3 * (1.0 - k as f64 / 10.0) } else { 1e-3 };
                assert!((lr - want).abs() < 1e-12, "anneal {anneal}, update {k}: lr {lr}, want {want}");
            }
        }
    }

    #[test]
    fn an_update_on_extreme_values_is_skipped_and_the_policy_stays_finite() {
        let cfg = TrainConfig::default();
        let mut learner = Learner::new(&cfg).unwrap();
        let mut collector = Collector::new(&cfg.env, cfg.num_envs, 1, 1).unwrap();
        let mut good = Rollout::default();
        collector.collect(&learner.agent, cfg.rollout_len, &mut good).unwrap();
        assert!(!learner.update(&good).skipped);
        let before = learner.agent.params.values.clone();
        // Finite inputs whose activations overflow f32 (the worked example of the issue).
        let mut huge_obs = good.clone();
        huge_obs.obs.iter_mut().for_each(|v| *v = 1e30);
        let mut huge_reward = good.clone();
        huge_reward.rewards.iter_mut().for_each(|v| *v = 1e30);
        for r in [&huge_obs, &huge_reward] {
            assert!(r.validate().is_ok(), "finite, so the wire check alone lets it through");
            let s = learner.update(r);
            assert!(s.skipped, "loss {:?}, grad norm {}", s.loss, s.grad_norm);
            assert_eq!(learner.agent.params.values, before, "a skipped update changed the policy");
        }
        assert_eq!(learner.skipped_updates, 2);
        assert_eq!(learner.adam.step, 1);
        assert!(!learner.update(&good).skipped, "training goes on after a skipped batch");
        assert!(learner.agent.params.values.iter().all(|v| v.is_finite()));
    }
}
