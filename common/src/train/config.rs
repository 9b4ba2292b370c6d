//! What defines a training run ([`TrainConfig`], one TOML file) and the sizes it implies.

use serde::{Deserialize, Serialize};

use crate::agent::PolicyConfig;
use crate::env::Space;
use crate::envs::EnvConfig;
use crate::intrinsic::{self, IntrinsicConfig, IntrinsicModule};
use crate::nn::AdamConfig;
use crate::rl::{LossConfig, VtraceConfig};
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
    /// The intrinsic module this run names, given the environment's physics where it reads it.
    pub fn intrinsic_module(&self, obs_dim: usize, n_actions: usize) -> Result<Box<dyn IntrinsicModule>> {
        let physics = if self.intrinsic.needs_physics() { self.env.physics(&self.intrinsic.physics)? } else { None };
        intrinsic::build(&self.intrinsic, physics, obs_dim, n_actions, self.seed)
    }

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
