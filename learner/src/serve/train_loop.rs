//! The training thread: batches from the ingest queue, the update and its broadcast, and the
//! run's telemetry.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use imsm_common::cli::ProgressBar;
use imsm_common::metrics::{MetricsOut, UpdateRecord, trace_update};
use imsm_common::rl::Rollout;
use imsm_common::train::{RecentEpisodes, RunClock, UpdateStats, env_dims};
use imsm_common::wire::{Message, TrajectoryMsg, encode};
use tokio::sync::watch;
use zenoh::sample::Sample;

use super::resume::Core;
use crate::ingest::{Expect, Ingest};
use crate::ledger::SharedLedger;
use crate::membership;

/// How many trajectories wait between the receive callback and the training thread.
#[derive(Debug, Default)]
pub(super) struct Queue {
    pub(super) depth: AtomicUsize,
}

pub(super) struct TrainLoop {
    pub(super) trajectories: Receiver<Sample>,
    pub(super) queue: Arc<Queue>,
    pub(super) ledger: SharedLedger,
    pub(super) weights: watch::Sender<Arc<Vec<u8>>>,
    pub(super) acks: watch::Sender<Arc<Vec<u8>>>,
    pub(super) metrics: watch::Sender<Arc<Vec<u8>>>,
    pub(super) members: membership::Shared,
    pub(super) stop: Arc<AtomicBool>,
    pub(super) out: MetricsOut,
    pub(super) dir: PathBuf,
    /// Drawn only on a terminal.
    pub(super) bar: Option<ProgressBar>,
    pub(super) log_every: u64,
    pub(super) max_updates: Option<u64>,
}

/// What one consumed batch holds: trajectories (actor, message, lag) and the actors alive when
/// it was made.
struct Batch {
    trajectories: Vec<(String, TrajectoryMsg, u64)>,
    alive: BTreeSet<String>,
}

/// The ingest side of the loop: decoding, and the trajectories waiting for a full batch.
struct Batcher {
    ingest: Ingest,
    /// Async: trajectories in arrival order. Sync: one per actor, by id.
    pending: Vec<(String, TrajectoryMsg, u64)>,
    last_prune: Instant,
}

/// The telemetry side: the recent episodes, the rates' clock, and whether the target is reached.
struct Telemetry {
    recent: RecentEpisodes,
    clock: RunClock,
    episodes: u64,
    last_skip_warning: Option<Instant>,
    reached_target: bool,
}

impl TrainLoop {
    fn publish_acks(&self, run: &str, alive: &BTreeSet<String>) {
        let acks = self.ledger.lock().expect("ledger lock").acks(run, alive);
        self.acks.send_replace(Arc::new(encode(&acks)));
    }

    /// Batch, update and broadcast, telemetry; until the run's end, a stop, or the target.
    pub(super) fn run(mut self, mut core: Core) -> Result<()> {
        let cfg = core.cfg.clone();
        let dims = env_dims(&cfg.env, cfg.seed)?;
        let mut batcher = Batcher {
            ingest: Ingest::new(Expect::new(&cfg, dims, core.id)),
            pending: Vec::new(),
            last_prune: Instant::now(),
        };
        let mut telemetry = Telemetry {
            recent: RecentEpisodes::default(),
            clock: RunClock::start(core.version, core.env_steps),
            episodes: 0,
            last_skip_warning: None,
            reached_target: false,
        };
        let start_updates = core.version;
        loop {
            let done_steps = core.env_steps >= cfg.total_steps;
            let done_updates = self.max_updates.is_some_and(|m| core.version - start_updates >= m);
            if self.stop.load(Ordering::SeqCst) || done_steps || done_updates || telemetry.reached_target {
                break;
            }
            let Some(batch) = self.next_batch(&mut batcher, &mut core)? else { continue };
            let (rollout, stats) = self.update_and_broadcast(&mut core, &batch)?;
            self.telemetry(&mut telemetry, &core, &batch, &rollout, &stats)?;
        }
        self.finish(&core)
    }

    /// Takes one trajectory off the queue (waiting at most 20 ms) and returns a batch once it is
    /// full: `batch_trajectories` in arrival order, or in sync mode one from each actor, by id.
    fn next_batch(&self, b: &mut Batcher, core: &mut Core) -> Result<Option<Batch>> {
        let cfg = &core.cfg;
        let sync = cfg.distributed.sync_actors;
        let alive = self.members.lock().expect("membership lock").alive.clone();
        self.ledger.lock().expect("ledger lock").set_alive(&alive);
        if b.last_prune.elapsed() > Duration::from_secs(1) {
            self.ledger.lock().expect("ledger lock").prune(&alive);
            if sync.is_none() {
                core.learner.normaliser.retain_streams(|s| s.split('/').next().is_some_and(|a| alive.contains(a)));
            }
            b.last_prune = Instant::now();
        }
        let sample = match self.trajectories.recv_timeout(Duration::from_millis(20)) {
            Ok(s) => s,
            Err(RecvTimeoutError::Timeout) => {
                // Idle: repeat the acks in case one was dropped and an actor is
                // waiting (they may also carry the drops of a full queue).
                self.publish_acks(&cfg.distributed.run, &alive);
                return Ok(None);
            }
            Err(RecvTimeoutError::Disconnected) => bail!("trajectory subscriber closed"),
        };
        self.queue.depth.fetch_sub(1, Ordering::SeqCst);
        let key = sample.key_expr().as_str().to_string();
        let accepted_msg = {
            let mut ledger = self.ledger.lock().expect("ledger lock");
            b.ingest.accept(&mut ledger, &key, &sample.payload().to_bytes(), core.version)
        };
        // Every decoded message frees a slot of its actor's in-flight window.
        self.publish_acks(&cfg.distributed.run, &alive);
        let Some((msg, lag)) = accepted_msg else { return Ok(None) };
        if sync.is_some() {
            if lag != 0 || b.pending.iter().any(|(a, ..)| *a == msg.actor) {
                self.ledger.lock().expect("ledger lock").reject("sync_duplicate");
                return Ok(None);
            }
            b.pending.push((msg.actor.clone(), msg, lag));
            b.pending.sort_by(|a, b| a.0.cmp(&b.0));
        } else {
            b.pending.push((msg.actor.clone(), msg, lag));
        }
        if b.pending.len() < sync.unwrap_or(cfg.distributed.batch_trajectories) {
            return Ok(None);
        }
        Ok(Some(Batch { trajectories: std::mem::take(&mut b.pending), alive }))
    }

    /// One update on the batch; the new version goes out and, on schedule, to a checkpoint.
    fn update_and_broadcast(&self, core: &mut Core, batch: &Batch) -> Result<(Rollout, UpdateStats)> {
        let trajectories = &batch.trajectories;
        {
            let mut ledger = self.ledger.lock().expect("ledger lock");
            trajectories.iter().for_each(|(actor, ..)| ledger.accepted(actor));
        }
        let parts: Vec<&Rollout> = trajectories.iter().map(|(_, m, _)| &m.rollout).collect();
        let rollout = Rollout::concat_envs(&parts);
        let streams: Vec<String> = trajectories
            .iter()
            .flat_map(|(a, m, _)| (0..m.rollout.num_envs).map(move |i| format!("{a}/{i}")))
            .collect();
        core.learner.set_progress(core.env_steps);
        let stats = core.learner.update_streams(&rollout, &streams);
        if core.cfg.distributed.sync_actors.is_some() {
            for (actor, m, _) in trajectories {
                if let Some(s) = &m.resume_state {
                    core.actor_states.insert(actor.clone(), s.clone());
                }
            }
        }
        // A version is one consumed batch, skipped or not, so synchronous
        // actors never wait for a version that does not come.
        core.version += 1;
        core.env_steps += rollout.steps() as u64;
        if core.version.is_multiple_of(core.cfg.distributed.broadcast_every) {
            let w = core.weights();
            // Never reached while Adam's guard holds; a last line of defence.
            match w.validate() {
                Ok(()) => {
                    self.weights.send_replace(Arc::new(encode(&w)));
                }
                Err(e) => bail!("refusing to publish weights: {e}"),
            }
        }
        if core.version.is_multiple_of(core.cfg.distributed.checkpoint_every) {
            core.checkpoint(&self.dir)?;
        }
        Ok((rollout, stats))
    }

    /// The update's record: to the JSONL and TensorBoard files, the metrics key, the console and
    /// the progress bar; and whether the run has reached its target return.
    fn telemetry(
        &mut self,
        t: &mut Telemetry,
        core: &Core,
        batch: &Batch,
        rollout: &Rollout,
        stats: &UpdateStats,
    ) -> Result<()> {
        let cfg = &core.cfg;
        if stats.skipped && t.last_skip_warning.is_none_or(|w| w.elapsed() > Duration::from_secs(1)) {
            t.last_skip_warning = Some(Instant::now());
            tracing::warn!(
                version = core.version,
                skipped = core.learner.skipped_updates,
                loss = stats.loss.total,
                grad_norm = stats.grad_norm,
                "update skipped: its loss or gradient is not finite; the weights are unchanged"
            );
        }
        rollout.episodes.iter().for_each(|e| t.recent.push(e));
        t.episodes += rollout.episodes.len() as u64;
        let lags: Vec<u64> = batch.trajectories.iter().map(|(.., l)| *l).collect();
        let per_actor = self.members.lock().expect("membership lock").env_steps_per_s.clone();
        let alive = &batch.alive;
        let ledger = self.ledger.lock().expect("ledger lock");
        let rec = UpdateRecord {
            actors_alive: alive.len(),
            lag_min: lags.iter().copied().min().unwrap_or(0),
            lag_avg: lags.iter().sum::<u64>() as f64 / lags.len() as f64,
            lag_max: lags.iter().copied().max().unwrap_or(0),
            queue_depth: self.queue.depth.load(Ordering::SeqCst),
            rejected: ledger.total_rejected(),
            rejected_by_reason: ledger.rejected.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
            accepted_by_actor: ledger.live(alive, |e| e.accepted),
            received_by_actor: ledger.live(alive, |e| e.received),
            dropped_by_actor: ledger.live(alive, |e| e.dropped),
            tracked_actors: ledger.tracked(),
            actor_env_steps_per_s: per_actor,
            ..t.clock.record((core.version, core.env_steps, t.episodes), stats, &core.learner, &t.recent)
        };
        drop(ledger);
        if let Some(bar) = &self.bar {
            bar.set_position(core.env_steps);
            let fmt = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
            // Over the last 20 episodes.
            bar.set_message(format!("return {}, success {}", fmt(rec.mean_return_20), fmt(rec.success_rate_20)));
        }
        if core.version.is_multiple_of(self.log_every) {
            let progress = 100.0 * core.env_steps as f64 / cfg.total_steps as f64;
            let rate = rec.env_steps_per_s.max(1.0);
            let eta = (cfg.total_steps.saturating_sub(core.env_steps)) as f64 / rate;
            tracing::info!(target: "imsm::progress", "{progress:5.1}% of {} env steps, eta {eta:.0}s", cfg.total_steps);
            trace_update(&rec);
        }
        if core.version.is_multiple_of(self.log_every) || core.version < 10 {
            self.metrics.send_replace(Arc::new(serde_json::to_vec(&rec)?));
        }
        self.out.update(&rec, &rollout.episodes)?;
        if let (Some(target), Some(mean)) = (cfg.target_return, rec.mean_return_20) {
            t.reached_target = t.recent.is_full() && mean >= target;
            if t.reached_target {
                tracing::info!(version = core.version, env_steps = core.env_steps, mean, "target return reached");
            }
        }
        Ok(())
    }

    /// The last checkpoint, and the run's summary line.
    fn finish(self, core: &Core) -> Result<()> {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
        core.checkpoint(&self.dir)?;
        let m = self.members.lock().expect("membership lock");
        tracing::info!(
            version = core.version,
            env_steps = core.env_steps,
            joins = m.joins,
            leaves = m.leaves,
            lost = m.losses,
            rejected = ?self.ledger.lock().expect("ledger lock").rejected,
            checkpoint = %self.dir.display(),
            "learner stopped"
        );
        Ok(())
    }
}
