//! `learner run`: the distributed learner.
//!
//! Data path: Zenoh subscriber (bounded FIFO: the backpressure) → [`Ingest`]
//! (decode, validate, lag) → batch → `Learner::update` (V-trace) → weights
//! into a `watch` slot. An async task broadcasts whatever is newest in the
//! slot and a queryable serves it on request, so a stuck subscriber can
//! block the broadcast but never the training loop, and a late or lagging
//! actor pulls the newest version itself.
//!
//! Training runs on a plain thread; the tokio workers only move bytes.
//!
//! - [`resume`]: the trained state a checkpoint holds, and what a resume may change;
//! - [`net`]: the Zenoh side: subscribers, publishers, queryables, local actors;
//! - [`train_loop`]: the training thread: batch, update and broadcast, telemetry.

mod net;
mod resume;
mod train_loop;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use imsm_common::checkpoint;
use imsm_common::train::TrainConfig;
use imsm_common::transport::ZenohArgs;

use self::net::serve;
use self::resume::{Core, check_resumable};
use crate::config_args::{ConfigArgs, MetricsArgs};

#[derive(Debug, Args)]
pub struct RunArgs {
    #[command(flatten)]
    cfg: ConfigArgs,
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Run name (keys live under imsm/<run>/).
    #[arg(long)]
    run: Option<String>,
    /// Start N local actor processes connected over loopback.
    #[arg(long, default_value_t = 0)]
    spawn_actors: usize,
    /// Synchronous, bit-reproducible mode: each version takes one trajectory
    /// from each of K actors (K = --spawn-actors unless set in the config).
    #[arg(long)]
    sync: bool,
    /// Where checkpoints and the config as run go (default runs/<run>).
    #[arg(long)]
    checkpoint_dir: Option<PathBuf>,
    /// Continue from the checkpoint in DIR (and keep checkpointing there).
    #[arg(long)]
    resume: Option<PathBuf>,
    #[command(flatten)]
    out: MetricsArgs,
    /// Stop after this many updates (versions).
    #[arg(long)]
    max_updates: Option<u64>,
    /// Stop, checkpointing as on SIGTERM, once the process that started this
    /// one has exited: `learner experiment` sets it, so that its trial does not
    /// train on beside the next sitting's after the runner is killed outright.
    #[arg(long)]
    exit_with_parent: bool,
    /// The actor binary for --spawn-actors (default: this executable, in its actor mode).
    #[arg(long)]
    actor_bin: Option<PathBuf>,
    /// When training ends, evaluate the trained policy beside the environment's baselines
    /// (threat: Baseline 1 and the random walk; power: Baseline 1 and random; others: random)
    /// on these many episodes (the same seeds) and print one summary line; on the threat
    /// field and the power network also draw its first episode to <checkpoint dir>/episode.png.
    #[arg(long, default_value_t = 0)]
    eval_episodes: usize,
}

pub fn run(a: RunArgs) -> Result<()> {
    let ck = a.resume.as_deref().map(checkpoint::load).transpose()?;
    let stored = match &ck {
        Some(ck) => Some(toml::from_str::<TrainConfig>(&ck.config_toml).context("config stored in the checkpoint")?),
        None => None,
    };
    // Flags (and a --config) override the stored config on resume too.
    let mut cfg = a.cfg.apply(stored.clone())?;
    if let Some(run) = &a.run {
        cfg.distributed.run = run.clone();
    }
    if a.sync && cfg.distributed.sync_actors.is_none() {
        anyhow::ensure!(a.spawn_actors > 0, "--sync needs --spawn-actors N or distributed.sync_actors in the config");
        cfg.distributed.sync_actors = Some(a.spawn_actors);
    }
    if cfg.distributed.sync_actors.is_some() {
        // Actors wait for each version, so every version must go out.
        cfg.distributed.broadcast_every = 1;
    }
    a.cfg.validate(&cfg)?;
    if let (Some(stored), Some(ck)) = (&stored, &ck) {
        check_resumable(stored, &cfg, ck.states.keys().any(|k| k.starts_with("actor/")))?;
    }
    if let Some(w) = stale_epochs_warning(&cfg) {
        tracing::warn!("{w}");
    }
    if a.cfg.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    let core = match ck {
        Some(ck) => {
            let core = Core::restore(ck, cfg)?;
            tracing::info!(version = core.version, env_steps = core.env_steps, "resuming");
            core
        }
        None => Core::new(cfg)?,
    };
    // A resumed run keeps checkpointing where it came from unless told otherwise.
    let dir = a
        .checkpoint_dir
        .clone()
        .or_else(|| a.resume.clone())
        .unwrap_or_else(|| PathBuf::from("runs").join(&core.cfg.distributed.run));
    checkpoint::write_atomic(&dir, "config.toml", toml::to_string(&core.cfg)?.as_bytes())?;

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let episodes = a.eval_episodes;
    rt.block_on(serve(core, a, dir.clone()))?;
    drop(rt);
    if episodes > 0 {
        crate::eval_cmd::report(&dir, episodes)?;
    }
    Ok(())
}

/// More than one policy step per batch with asynchronous actors: each batch was collected on
/// weights some versions old, and every extra step widens that gap. On the threat field it
/// collapsed policies (`docs/results/experiments.md`, "The asynchronous path with one policy
/// step"), so a run asked for it says so rather than train quietly.
fn stale_epochs_warning(cfg: &TrainConfig) -> Option<String> {
    (cfg.epochs > 1 && cfg.distributed.sync_actors.is_none()).then(|| {
        format!(
            "epochs = {} with asynchronous actors: each batch comes from weights a few versions old and \
             every extra step widens the gap; on the threat field this collapsed policies that learn \
             with epochs = 1 (docs/results/experiments.md)",
            cfg.epochs
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn several_policy_steps_on_stale_batches_are_warned_of() {
        let mut cfg = TrainConfig { epochs: 4, ..TrainConfig::default() };
        assert!(stale_epochs_warning(&cfg).is_some_and(|w| w.contains("epochs = 4")));
        cfg.distributed.sync_actors = Some(2);
        assert_eq!(stale_epochs_warning(&cfg), None, "synchronous actors act on the current weights");
        cfg = TrainConfig { epochs: 1, ..TrainConfig::default() };
        assert_eq!(stale_epochs_warning(&cfg), None);
    }
}
