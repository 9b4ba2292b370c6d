//! Step 1 of the learner's data path: raw bytes from Zenoh to a checked
//! trajectory, or a counted rejection.

use std::time::{Duration, Instant};

use imsm_common::envs::EpisodeLimits;
use imsm_common::train::{EnvDims, TrainConfig};
use imsm_common::transport::Keys;
use imsm_common::wire::{TrajectoryMsg, decode};

use crate::ledger::Ledger;

/// What a trajectory has to match to be trained on.
#[derive(Debug, Clone)]
pub struct Expect {
    pub run: String,
    /// This learner's id: a trajectory made with another's weights is not
    /// this run's, whatever its version says.
    pub learner: u64,
    pub env: String,
    pub obs_dim: usize,
    pub n_actions: usize,
    /// Whether every step carries a mask of `n_actions`, or none does.
    pub masked: bool,
    pub num_envs: usize,
    pub rollout_len: usize,
    pub max_bytes: usize,
    pub max_lag: u64,
    pub max_abs: (f32, f32, f32),
    pub episodes: EpisodeLimits,
}

impl Expect {
    pub fn new(cfg: &TrainConfig, dims: EnvDims, learner: u64) -> Self {
        let d = &cfg.distributed;
        Self {
            run: d.run.clone(),
            learner,
            env: cfg.env.id(),
            obs_dim: dims.obs,
            n_actions: dims.actions,
            masked: dims.masked,
            num_envs: cfg.num_envs,
            rollout_len: cfg.rollout_len,
            max_bytes: d.max_message_bytes,
            max_lag: d.max_lag,
            max_abs: (d.max_abs_obs as f32, d.max_abs_reward as f32, d.max_abs_intrinsic as f32),
            episodes: cfg.env.episode_limits(),
        }
    }
}

/// Decodes and checks trajectories; counts every rejection by reason in the ledger.
#[derive(Debug)]
pub struct Ingest {
    expect: Expect,
    last_warning: Option<Instant>,
}

impl Ingest {
    pub fn new(expect: Expect) -> Self {
        Self { expect, last_warning: None }
    }

    fn reject(
        &mut self,
        ledger: &mut Ledger,
        reason: &'static str,
        key: &str,
        detail: &str,
    ) -> Option<(TrajectoryMsg, u64)> {
        ledger.reject(reason);
        // At most one warning a second, so a flood of garbage cannot flood the log.
        if self.last_warning.is_none_or(|t| t.elapsed() > Duration::from_secs(1)) {
            self.last_warning = Some(Instant::now());
            tracing::warn!(key, reason, detail, total = ledger.total_rejected(), "rejected trajectory");
        }
        None
    }

    /// The trajectory and its policy lag, if it is fit to train on at `version`.
    pub fn accept(
        &mut self,
        ledger: &mut Ledger,
        key: &str,
        bytes: &[u8],
        version: u64,
    ) -> Option<(TrajectoryMsg, u64)> {
        let msg: TrajectoryMsg = match decode(bytes, self.expect.max_bytes) {
            Ok(m) => m,
            Err(e) => return self.reject(ledger, e.reason(), key, &e.to_string()),
        };
        // The key is the sender's own (`traj/<actor>`): a message naming
        // another actor must not move that actor's ack or take its sync slot.
        if msg.actor != Keys::actor_of(key) || msg.run != self.expect.run {
            let detail = format!("run {} actor {} on {key}", msg.run, msg.actor);
            return self.reject(ledger, "identity", key, &detail);
        }
        ledger.received(&msg.actor, msg.seq);
        let e = &self.expect;
        let r = &msg.rollout;
        if msg.env != e.env {
            let detail = format!("env {}", msg.env);
            return self.reject(ledger, "mismatch", key, &detail);
        }
        if r.obs_dim != e.obs_dim || r.num_envs != e.num_envs || r.len != e.rollout_len {
            let detail = format!("M={} T={} obs_dim={}", r.num_envs, r.len, r.obs_dim);
            return self.reject(ledger, "shape", key, &detail);
        }
        if r.actions.iter().any(|&a| a as usize >= e.n_actions) {
            return self.reject(ledger, "action_range", key, "action out of range");
        }
        // Rollout::validate has checked the rows; here, that they are this
        // environment's (masks of its width, or none).
        let width = if e.masked { e.n_actions } else { 0 };
        if r.masks.len() != width * r.steps() {
            let detail = format!("{} mask values for {} steps of {width} actions", r.masks.len(), r.steps());
            return self.reject(ledger, "mask", key, &detail);
        }
        let (max_obs, max_reward, max_intrinsic) = e.max_abs;
        if let Err(detail) = r.check_magnitudes(max_obs, max_reward, max_intrinsic) {
            return self.reject(ledger, "magnitude", key, &detail);
        }
        if let Some(ep) = r.episodes.iter().find(|ep| !e.episodes.admits(ep)) {
            let detail = format!("episode return {} length {} outside {:?}", ep.ret, ep.len, e.episodes);
            return self.reject(ledger, "episode", key, &detail);
        }
        if msg.learner != e.learner {
            // Made before this learner started (a restart, or the previous
            // trial of a sweep), perhaps under another config.
            let detail = format!("weights of learner {:016x}", msg.learner);
            return self.reject(ledger, "learner", key, &detail);
        }
        let Some(lag) = version.checked_sub(msg.policy_version) else {
            // From before a learner restart, ahead of the resumed version.
            let detail = format!("policy version {} > {version}", msg.policy_version);
            return self.reject(ledger, "future", key, &detail);
        };
        if lag > e.max_lag {
            let detail = format!("lag {lag}");
            return self.reject(ledger, "stale", key, &detail);
        }
        Some((msg, lag))
    }
}

#[cfg(test)]
mod tests {
    use imsm_common::agent::{ActorCritic, PolicyConfig};
    use imsm_common::envs::{EnvConfig, PowerConfig};
    use imsm_common::rl::Rollout;
    use imsm_common::train::{Collector, env_dims};
    use imsm_common::wire::encode;
    use rand::SeedableRng;

    use super::*;

    /// An actor's trajectory on `env`, and what the learner expects of it.
    fn trajectory(env: EnvConfig) -> (TrajectoryMsg, Expect) {
        let dims = env_dims(&env, 0).unwrap();
        let cfg = TrainConfig { env: env.clone(), num_envs: 2, rollout_len: 8, ..TrainConfig::default() };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let agent =
            ActorCritic::<f32>::new(dims.obs, dims.actions, dims.slots, &PolicyConfig::default(), &mut rng).unwrap();
        let mut rollout = Rollout::default();
        Collector::new(&env, 2, 0, 1).unwrap().collect(&agent, 8, &mut rollout).unwrap();
        let (run, actor) = (cfg.distributed.run.clone(), "a0".to_string());
        let msg = TrajectoryMsg {
            run,
            actor,
            seq: 0,
            learner: 7,
            policy_version: 0,
            env: env.id(),
            rollout,
            resume_state: None,
        };
        (msg, Expect::new(&cfg, dims, 7))
    }

    /// The reason `msg` is refused for, if it is.
    fn refused(expect: &Expect, msg: &TrajectoryMsg) -> Option<&'static str> {
        let mut ledger = Ledger::new(8, Duration::ZERO);
        let key = format!("imsm/{}/traj/{}", msg.run, msg.actor);
        let accepted = Ingest::new(expect.clone()).accept(&mut ledger, &key, &encode(msg), 0).is_some();
        assert_eq!(accepted, ledger.rejected.is_empty());
        ledger.rejected.keys().next().copied()
    }

    /// A masked environment's trajectory is taken with its masks and
    /// refused without them, with masks of another width, with a row that
    /// allows nothing or with a masked action taken; an unmasked one is
    /// refused with masks. Each refusal is counted under its reason.
    #[test]
    fn a_trajectory_with_a_malformed_mask_is_refused_and_counted() {
        let (good, expect) = trajectory(EnvConfig::Power(PowerConfig::with_case("case14")));
        assert!(expect.masked && good.rollout.masks.contains(&false), "the power environment masks actions");
        assert_eq!(refused(&expect, &good), None);
        let a = expect.n_actions;
        let with = |f: &dyn Fn(&mut Rollout)| {
            let mut m = good.clone();
            f(&mut m.rollout);
            m
        };
        assert_eq!(refused(&expect, &with(&|r| r.masks.clear())), Some("mask"));
        assert_eq!(refused(&expect, &with(&|r| r.masks = vec![true; r.steps() * (a + 1)])), Some("mask"));
        assert_eq!(refused(&expect, &with(&|r| r.masks[a..2 * a].fill(false))), Some("invalid"));
        let masked_pick =
            |r: &mut Rollout| r.actions[3] = r.masks[3 * a..4 * a].iter().position(|ok| !ok).unwrap() as u32;
        assert_eq!(refused(&expect, &with(&masked_pick)), Some("invalid"));
        let (plain, expect) = trajectory(EnvConfig::Cartpole);
        assert!(!expect.masked && plain.rollout.masks.is_empty());
        assert_eq!(refused(&expect, &plain), None);
        let mut m = plain.clone();
        m.rollout.masks = vec![true; 2 * m.rollout.steps()];
        assert_eq!(refused(&expect, &m), Some("mask"));
    }

    /// A trajectory made with another learner's weights is refused, though
    /// everything else about it fits: its version counts that learner's updates.
    #[test]
    fn a_trajectory_from_another_learners_weights_is_refused() {
        let (mut msg, expect) = trajectory(EnvConfig::Cartpole);
        assert_eq!(refused(&expect, &msg), None);
        msg.learner = 8;
        assert_eq!(refused(&expect, &msg), Some("learner"));
    }
}
