//! The run-configuration flags shared by `train` and `run`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use imsm_common::train::TrainConfig;

/// Where `train` and `run` write their records.
#[derive(Debug, Args)]
pub struct MetricsArgs {
    /// Write one JSON object per line: updates and finished episodes.
    #[arg(long)]
    pub metrics: Option<PathBuf>,
    /// Write the same updates and episodes as TensorBoard scalars to an event file in DIR.
    #[arg(long, value_name = "DIR")]
    pub tensorboard: Option<PathBuf>,
    /// Log every Nth update to the console (the files get all of them).
    #[arg(long, default_value_t = 50)]
    pub log_every: u64,
}

impl MetricsArgs {
    pub fn out(&self) -> Result<imsm_common::metrics::MetricsOut> {
        Ok(imsm_common::metrics::MetricsOut::create(self.metrics.as_deref(), self.tensorboard.as_deref())?)
    }
}

#[derive(Debug, Args)]
pub struct ConfigArgs {
    /// Run configuration (TOML); flags below override its fields.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Environment: `cartpole`, `deep_sea:N`, `threat:N` or `power:CASE[@COVERAGE]` (`power:ieee123@0.6`). Over a `--config` of the same kind it sets only the size, or the case and coverage; the file's other fields stay.
    #[arg(long)]
    pub env: Option<String>,
    #[arg(long)]
    pub seed: Option<u64>,
    #[arg(long)]
    pub total_steps: Option<u64>,
    #[arg(long)]
    pub num_envs: Option<usize>,
    #[arg(long)]
    pub rollout_len: Option<usize>,
    #[arg(long)]
    pub lr: Option<f64>,
    /// Intrinsic reward: `none`, `imsm`, `lbs`, `rnd` or `icm` (`[intrinsic] method`).
    #[arg(long)]
    pub intrinsic: Option<String>,
    /// Stop once the mean return of the last 20 episodes reaches this.
    #[arg(long)]
    pub target_return: Option<f64>,
    /// Print the effective config as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

pub fn load_config(path: &Path) -> Result<TrainConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading config {}", path.display()))?;
    toml::from_str(&text).with_context(|| format!("invalid config {}", path.display()))
}

impl ConfigArgs {
    /// The file's config (or the defaults, or `base`) with the flags applied; not yet validated.
    pub fn apply(&self, base: Option<TrainConfig>) -> Result<TrainConfig> {
        let mut cfg = match (&self.config, base) {
            (Some(p), _) => load_config(p)?,
            (None, Some(b)) => b,
            (None, None) => TrainConfig::default(),
        };
        if let Some(e) = &self.env {
            cfg.env = cfg.env.overridden(e)?;
        }
        macro_rules! set {
            ($($flag:ident => $($field:ident).+),* $(,)?) => { $(if let Some(v) = self.$flag { cfg.$($field).+ = v; })* };
        }
        set!(seed => seed, total_steps => total_steps, num_envs => num_envs, rollout_len => rollout_len, lr => adam.lr);
        if self.target_return.is_some() {
            cfg.target_return = self.target_return;
        }
        if let Some(m) = &self.intrinsic {
            // serde's error lists the enum's variants, so the message cannot go stale.
            cfg.intrinsic.method = toml::Value::String(m.clone())
                .try_into()
                .map_err(|e: toml::de::Error| anyhow::anyhow!("unknown --intrinsic `{m}`: {}", e.message()))?;
        }
        Ok(cfg)
    }

    /// Validates `cfg`, naming the config file in the error.
    pub fn validate(&self, cfg: &TrainConfig) -> Result<()> {
        cfg.validate().with_context(|| match &self.config {
            Some(p) => format!("invalid configuration (from {} and flags)", p.display()),
            None => "invalid configuration".into(),
        })
    }
}
