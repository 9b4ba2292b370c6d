//! The single-process training loop: collect, score, update, report, repeat.

use std::collections::VecDeque;

use super::{Collector, Learner, RunClock, TrainConfig};
use crate::Result;
use crate::env::EpisodeStats;
use crate::intrinsic;
use crate::metrics::UpdateRecord;
use crate::rl::Rollout;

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
    let clock = RunClock::start(0, 0);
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
        let at = (summary.updates, summary.env_steps, summary.episodes.len() as u64);
        let rec = clock.record(at, &stats, &learner, &recent);
        on_update(&rec, &rollout.episodes);
        if let (Some(target), Some(mean)) = (cfg.target_return, rec.mean_return_20)
            && recent.is_full()
            && mean >= target
        {
            summary.reached_target_at = Some(summary.env_steps);
            break;
        }
    }
    Ok((summary, learner))
}
