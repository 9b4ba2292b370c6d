use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use imsm_common::checkpoint;
use imsm_common::metrics::trace_update;
use imsm_common::train::train_learner;

use crate::config_args::{ConfigArgs, MetricsArgs};

#[derive(Debug, Args)]
pub struct TrainArgs {
    #[command(flatten)]
    cfg: ConfigArgs,
    #[command(flatten)]
    out: MetricsArgs,
    /// Write the trained learner to this directory at the end, as a
    /// checkpoint that `learner eval --checkpoint` and `render` read.
    #[arg(long)]
    save: Option<PathBuf>,
}

pub fn run(a: TrainArgs) -> Result<()> {
    let cfg = a.cfg.apply(None)?;
    a.cfg.validate(&cfg)?;
    if a.cfg.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    tracing::info!(env = %cfg.env.id(), seed = cfg.seed, total_steps = cfg.total_steps, "training");
    let mut out = a.out.out()?;
    let mut write_err = None;
    let (summary, learner) = train_learner(&cfg, |rec, episodes| {
        if rec.version.is_multiple_of(a.out.log_every.max(1)) {
            trace_update(rec);
        }
        if let Err(e) = out.update(rec, episodes) {
            write_err.get_or_insert(e);
        }
    })?;
    if let Some(e) = write_err {
        return Err(e).context("writing metrics");
    }
    if let Some(dir) = &a.save {
        let ck = learner.checkpoint(&cfg, summary.updates, summary.env_steps)?;
        let path = checkpoint::save(dir, &ck).with_context(|| format!("saving the checkpoint to {}", dir.display()))?;
        tracing::info!(path = %path.display(), "saved");
    }
    let tail: Vec<f64> = summary.episodes.iter().rev().take(20).map(|e| e.ret).collect();
    let mean = tail.iter().sum::<f64>() / tail.len().max(1) as f64;
    tracing::info!(
        env_steps = summary.env_steps,
        updates = summary.updates,
        episodes = summary.episodes.len(),
        mean_return_last_20 = format_args!("{mean:.1}"),
        reached_target_at = ?summary.reached_target_at,
        "done"
    );
    Ok(())
}
