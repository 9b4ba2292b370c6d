//! Step 1 of the learner's data path: raw bytes from Zenoh to a checked
//! trajectory, or a counted rejection.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use imsm_common::train::TrainConfig;
use imsm_common::wire::{TrajectoryMsg, decode};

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
}

impl Expect {
    pub fn new(cfg: &TrainConfig, obs_dim: usize, n_actions: usize) -> Self {
        Self {
            run: cfg.distributed.run.clone(),
            env: cfg.env.id(),
            obs_dim,
            n_actions,
            num_envs: cfg.num_envs,
            rollout_len: cfg.rollout_len,
            max_bytes: cfg.distributed.max_message_bytes,
            max_lag: cfg.distributed.max_lag,
        }
    }
}

/// Decodes and checks trajectories; counts every rejection by reason.
#[derive(Debug)]
pub struct Ingest {
    expect: Expect,
    pub rejected: BTreeMap<&'static str, u64>,
    /// Per actor, one past the highest sequence number decoded (accepted or not).
    pub acks: BTreeMap<String, u64>,
    /// Per actor, messages decoded (accepted or not).
    pub received: BTreeMap<String, u64>,
    last_warning: Option<Instant>,
}

impl Ingest {
    pub fn new(expect: Expect) -> Self {
        Self { expect, rejected: BTreeMap::new(), acks: BTreeMap::new(), received: BTreeMap::new(), last_warning: None }
    }

    pub fn total_rejected(&self) -> u64 {
        self.rejected.values().sum()
    }

    fn reject(&mut self, reason: &'static str, key: &str, detail: &str) -> Option<(TrajectoryMsg, u64)> {
        *self.rejected.entry(reason).or_default() += 1;
        // At most one warning a second, so a flood of garbage cannot flood the log.
        if self.last_warning.is_none_or(|t| t.elapsed() > Duration::from_secs(1)) {
            self.last_warning = Some(Instant::now());
            tracing::warn!(key, reason, detail, total = self.total_rejected(), "rejected trajectory");
        }
        None
    }

    /// The trajectory and its policy lag, if it is fit to train on at `version`.
    pub fn accept(&mut self, key: &str, bytes: &[u8], version: u64) -> Option<(TrajectoryMsg, u64)> {
        let msg: TrajectoryMsg = match decode(bytes, self.expect.max_bytes) {
            Ok(m) => m,
            Err(e) => return self.reject(e.reason(), key, &e.to_string()),
        };
        let ack = self.acks.entry(msg.actor.clone()).or_default();
        *ack = (*ack).max(msg.seq + 1);
        *self.received.entry(msg.actor.clone()).or_default() += 1;
        let e = &self.expect;
        let r = &msg.rollout;
        if msg.run != e.run || msg.env != e.env {
            let detail = format!("run {} env {}", msg.run, msg.env);
            return self.reject("mismatch", key, &detail);
        }
        if r.obs_dim != e.obs_dim || r.num_envs != e.num_envs || r.len != e.rollout_len {
            let detail = format!("M={} T={} obs_dim={}", r.num_envs, r.len, r.obs_dim);
            return self.reject("shape", key, &detail);
        }
        if r.actions.iter().any(|&a| a as usize >= e.n_actions) {
            return self.reject("action_range", key, "action out of range");
        }
        let Some(lag) = version.checked_sub(msg.policy_version) else {
            // From before a learner restart, ahead of the resumed version.
            let detail = format!("policy version {} > {version}", msg.policy_version);
            return self.reject("future", key, &detail);
        };
        if lag > e.max_lag {
            let detail = format!("lag {lag}");
            return self.reject("stale", key, &detail);
        }
        Some((msg, lag))
    }
}
