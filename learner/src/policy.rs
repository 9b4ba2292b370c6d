//! What `eval`, `render` and the end-of-run report share on every
//! environment: the policy flags, a trained policy from a checkpoint, and
//! the interval they report success with.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use imsm_common::agent::{AcCache, ActorCritic};
use imsm_common::checkpoint;
use imsm_common::env::{Env, Policy};
use imsm_common::envs::EnvConfig;
use imsm_common::envs::threat::ThreatConfig;
use imsm_common::nn::Blob;
use imsm_common::train::{EnvDims, TrainConfig, env_dims};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config_args::ConfigArgs;

#[derive(Debug, Args)]
pub struct PolicyArgs {
    #[command(flatten)]
    pub(crate) cfg: ConfigArgs,
    /// A hand-written policy. Threat field: `baseline1`, `lawnmower` or `random_walk`;
    /// power: `baseline1` or `random`.
    #[arg(long, default_value = "baseline1", conflicts_with = "checkpoint")]
    pub(crate) policy: String,
    /// A trained policy: the checkpoint directory of a `learner run`. Its
    /// stored config is the base that `--config` and the flags override.
    #[arg(long)]
    pub(crate) checkpoint: Option<PathBuf>,
    /// With `--checkpoint`: take the policy's most likely action instead of
    /// sampling it, as a deterministic planner does.
    #[arg(long, requires = "checkpoint")]
    pub(crate) greedy: bool,
}

/// A checkpoint's config and its policy's parameters.
pub(crate) type Checkpoint = (TrainConfig, Blob);

/// The run config that `a` names, and the checkpoint's config and policy if it names one.
pub(crate) fn resolve(a: &PolicyArgs) -> Result<(TrainConfig, Option<Checkpoint>)> {
    let ck = a.checkpoint.as_deref().map(load_checkpoint).transpose()?;
    let base = ck.as_ref().map(|(cfg, _)| cfg.clone()).or_else(|| {
        // Without a config file or --env, default to the threat field.
        (a.cfg.config.is_none() && a.cfg.env.is_none())
            .then(|| TrainConfig { env: EnvConfig::Threat(ThreatConfig::default()), ..TrainConfig::default() })
    });
    let cfg = a.cfg.apply(base)?;
    a.cfg.validate(&cfg)?;
    Ok((cfg, ck))
}

/// `--print-config`: the effective config as TOML, instead of the command.
pub(crate) fn printed(a: &PolicyArgs, cfg: &TrainConfig) -> Result<bool> {
    if a.cfg.print_config {
        print!("{}", toml::to_string(cfg)?);
    }
    Ok(a.cfg.print_config)
}

pub(crate) fn load_checkpoint(dir: &Path) -> Result<Checkpoint> {
    let ck = checkpoint::load(dir)?;
    let cfg: TrainConfig = toml::from_str(&ck.config_toml)
        .with_context(|| format!("the config stored in checkpoint {}", dir.display()))?;
    let blob = ck.blobs.get("policy").with_context(|| format!("checkpoint {} has no `policy` blob", dir.display()))?;
    Ok((cfg, blob.clone()))
}

/// A trained actor–critic: it samples from its policy among the actions
/// the environment's mask allows, or with `greedy` takes the most likely one.
#[derive(Debug)]
pub(crate) struct Trained {
    agent: ActorCritic,
    greedy: bool,
    rng: ChaCha8Rng,
    cache: AcCache<f32>,
    mask: Vec<bool>,
    actions: Vec<u32>,
    logp: Vec<f32>,
}

impl<E: Env + ?Sized> Policy<E> for Trained {
    fn name(&self) -> &'static str {
        "checkpoint"
    }

    fn act(&mut self, env: &E, obs: &[f32]) -> imsm_common::Result<usize> {
        let mut mask = std::mem::take(&mut self.mask);
        let masked = env.masks_actions();
        if masked {
            mask.resize(env.action_space().dim(), true);
            env.action_mask(&mut mask);
        }
        let a = self.act_on(obs, masked.then_some(&mask[..]));
        self.mask = mask;
        Ok(a)
    }
}

impl Trained {
    /// The policy in `blob`, shaped by the config it was trained with, run on `cfg`'s env.
    pub(crate) fn new(cfg: &TrainConfig, trained: &TrainConfig, blob: &Blob) -> Result<Self> {
        let EnvDims { obs: obs_dim, actions: n_actions, slots, .. } = env_dims(&cfg.env, cfg.seed)?;
        let mut agent =
            ActorCritic::new(obs_dim, n_actions, slots, &trained.policy, &mut ChaCha8Rng::seed_from_u64(0))?;
        agent.load_blob(blob).context("the checkpoint's policy does not fit this environment")?;
        Ok(Self {
            agent,
            greedy: false,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cache: AcCache::default(),
            mask: Vec::new(),
            actions: Vec::new(),
            logp: Vec::new(),
        })
    }

    /// Takes the most likely action instead of sampling.
    pub(crate) fn greedy(self, greedy: bool) -> Self {
        Self { greedy, ..self }
    }

    /// The policy's action at `obs` among those `mask` allows: sampled, or
    /// the most likely one (the first on a tie).
    fn act_on(&mut self, obs: &[f32], mask: Option<&[bool]>) -> usize {
        if self.greedy {
            let (logits, _) = self.agent.forward(obs, 1, &mut self.cache);
            let valid = |i: usize| mask.is_none_or(|m| m[i]);
            let first = (0..logits.len()).find(|&i| valid(i)).unwrap_or(0);
            return (0..logits.len())
                .filter(|&i| valid(i))
                .fold(first, |b, i| if logits[i] > logits[b] { i } else { b });
        }
        self.agent.act(obs, mask, 1, &mut self.rng, &mut self.cache, &mut self.actions, &mut self.logp);
        self.actions[0] as usize
    }
}

/// The checkpoint's policy on `cfg`'s environment, `--greedy` as `a` says.
pub(crate) fn trained(cfg: &TrainConfig, a: &PolicyArgs, ck: &Checkpoint) -> Result<Trained> {
    Ok(Trained::new(cfg, &ck.0, &ck.1)?.greedy(a.greedy))
}

/// 95% Wilson score interval for `k` successes in `n` trials.
pub(crate) fn wilson(k: usize, n: usize) -> (f64, f64) {
    let (n, z) = (n as f64, 1.96_f64);
    let p = k as f64 / n;
    let d = 1.0 + z * z / n;
    let c = (p + z * z / (2.0 * n)) / d;
    let h = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / d;
    ((c - h).max(0.0), (c + h).min(1.0))
}
