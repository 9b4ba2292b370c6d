use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use imsm_common::envs::EnvConfig;
use imsm_common::metrics::{JsonlWriter, Record, trace_update};
use imsm_common::train::{TrainConfig, train};

#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Run configuration (TOML); flags below override its fields.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Environment: `cartpole` or `deep_sea:N`.
    #[arg(long)]
    env: Option<String>,
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    total_steps: Option<u64>,
    #[arg(long)]
    num_envs: Option<usize>,
    #[arg(long)]
    rollout_len: Option<usize>,
    #[arg(long)]
    lr: Option<f64>,
    /// Stop once the mean return of the last 20 episodes reaches this.
    #[arg(long)]
    target_return: Option<f64>,
    /// Write one JSON object per line: updates and finished episodes.
    #[arg(long)]
    metrics: Option<PathBuf>,
    /// Log every Nth update to the console (JSONL gets all of them).
    #[arg(long, default_value_t = 50)]
    log_every: u64,
    /// Print the effective config as TOML and exit.
    #[arg(long)]
    print_config: bool,
}

pub fn load_config(path: &std::path::Path) -> Result<TrainConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("invalid config {}", path.display()))
}

fn effective_config(a: &TrainArgs) -> Result<TrainConfig> {
    let mut cfg = match &a.config {
        Some(p) => load_config(p)?,
        None => TrainConfig::default(),
    };
    if let Some(e) = &a.env {
        cfg.env = EnvConfig::parse(e)?;
    }
    macro_rules! set {
        ($($flag:ident => $($field:ident).+),* $(,)?) => { $(if let Some(v) = a.$flag { cfg.$($field).+ = v; })* };
    }
    set!(seed => seed, total_steps => total_steps, num_envs => num_envs, rollout_len => rollout_len, lr => adam.lr);
    if a.target_return.is_some() {
        cfg.target_return = a.target_return;
    }
    cfg.validate().with_context(|| match &a.config {
        Some(p) => format!("invalid configuration (from {} and flags)", p.display()),
        None => "invalid configuration".into(),
    })?;
    Ok(cfg)
}

pub fn run(a: TrainArgs) -> Result<()> {
    let cfg = effective_config(&a)?;
    if a.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    tracing::info!(env = %cfg.env.id(), seed = cfg.seed, total_steps = cfg.total_steps, "training");
    let mut out = a.metrics.as_deref().map(JsonlWriter::create).transpose()?;
    let mut write_err = None;
    let summary = train(&cfg, |rec, episodes| {
        if rec.version % a.log_every.max(1) == 0 {
            trace_update(rec);
        }
        if let Some(w) = out.as_mut() {
            let res = episodes
                .iter()
                .try_for_each(|e| w.write(&Record::episode(rec.env_steps, e)))
                .and_then(|_| w.write(&Record::Update(rec)))
                .and_then(|_| w.flush());
            if let Err(e) = res {
                write_err.get_or_insert(e);
            }
        }
    })?;
    if let Some(e) = write_err {
        return Err(e).context("writing metrics");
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
