//! Step 1 of the learner's data path: raw bytes from Zenoh to a checked
//! trajectory, or a counted rejection.

use std::time::{Duration, Instant};

use imsm_common::envs::EpisodeLimits;
use imsm_common::train::TrainConfig;
use imsm_common::transport::Keys;
use imsm_common::wire::{TrajectoryMsg, decode};

use crate::ledger::Ledger;

/// What a trajectory has to match to be trained on.
#[derive(Debug, Clone)]
pub struct Expect {
    pub run: String,
    pub env: String,
    pub obs_dim: usize,
    pub n_actions: usize,
    pub num_envs: usize,
    pub rollout_len: usize,
    pub max_bytes: usize,
    pub max_lag: u64,
    pub max_abs: (f32, f32, f32),
    pub episodes: EpisodeLimits,
}

impl Expect {
    pub fn new(cfg: &TrainConfig, obs_dim: usize, n_actions: usize) -> Self {
        let d = &cfg.distributed;
        Self {
            run: d.run.clone(),
            env: cfg.env.id(),
            obs_dim,
            n_actions,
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
        let (max_obs, max_reward, max_intrinsic) = e.max_abs;
        if let Err(detail) = r.check_magnitudes(max_obs, max_reward, max_intrinsic) {
            return self.reject(ledger, "magnitude", key, &detail);
        }
        if let Some(ep) = r.episodes.iter().find(|ep| !e.episodes.admits(ep)) {
            let detail = format!("episode return {} length {} outside {:?}", ep.ret, ep.len, e.episodes);
            return self.reject(ledger, "episode", key, &detail);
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
