//! One update's metrics record, built the same way by the single-process and the distributed
//! trainer; the distributed one adds its transport's fields.

use std::time::Instant;

use super::{Learner, RecentEpisodes, UpdateStats};
use crate::metrics::UpdateRecord;

/// Where a run's rates are measured from: its start, or where a resumed run picked up.
#[derive(Clone, Copy, Debug)]
pub struct RunClock {
    start: Instant,
    updates: u64,
    env_steps: u64,
}

impl RunClock {
    pub fn start(updates: u64, env_steps: u64) -> Self {
        Self { start: Instant::now(), updates, env_steps }
    }

    /// The record of the update that brought the run to `version` and `env_steps`, with
    /// `episodes` finished so far.
    pub fn record(
        &self,
        (version, env_steps, episodes): (u64, u64, u64),
        stats: &UpdateStats,
        learner: &Learner,
        recent: &RecentEpisodes,
    ) -> UpdateRecord {
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        UpdateRecord {
            version,
            env_steps,
            updates_per_s: (version - self.updates) as f64 / secs,
            env_steps_per_s: (env_steps - self.env_steps) as f64 / secs,
            loss: stats.loss.total,
            policy_loss: stats.loss.policy,
            value_loss: stats.loss.value,
            entropy: stats.loss.entropy,
            grad_norm: stats.grad_norm,
            lr: learner.adam.config.lr,
            ent_floor_weight: stats.ent_floor_weight,
            skipped_updates: learner.skipped_updates,
            mean_return_20: recent.mean_return(),
            success_rate_20: recent.success_rate(),
            intrinsic_mean: stats.intrinsic_mean,
            extrinsic_mean: stats.extrinsic_mean,
            intrinsic_loss: stats.intrinsic_losses.first().map_or(0.0, |l| l.1),
            episodes,
            time_s: secs,
            ..UpdateRecord::default()
        }
    }
}
