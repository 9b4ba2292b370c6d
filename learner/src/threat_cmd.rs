//! `learner eval` and `learner render`: run a policy on the threat field,
//! either a hand-written planner or a trained policy from a checkpoint, and
//! report its success rate or draw one episode.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use imsm_common::agent::{AcCache, ActorCritic};
use imsm_common::checkpoint;
use imsm_common::env::Env;
use imsm_common::envs::EnvConfig;
use imsm_common::envs::threat::{Planner, ThreatConfig, ThreatEnv, planner};
use imsm_common::train::{TrainConfig, env_dims};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::config_args::ConfigArgs;
use crate::render;

#[derive(Debug, Args)]
pub struct PolicyArgs {
    #[command(flatten)]
    cfg: ConfigArgs,
    /// A planner: `baseline1`, `lawnmower` or `random_walk`.
    #[arg(long, default_value = "baseline1", conflicts_with = "checkpoint")]
    policy: String,
    /// A trained policy: the checkpoint directory of a `learner run`. Its
    /// stored config is the base that `--config` and the flags override.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct EvalArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    #[arg(long, default_value_t = 20)]
    episodes: usize,
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    /// The PNG to write.
    #[arg(long, default_value = "threat.png")]
    out: PathBuf,
}

/// A trained actor–critic as a planner: it samples from its policy.
#[derive(Debug)]
struct PolicyPlanner {
    agent: ActorCritic,
    rng: ChaCha8Rng,
    cache: AcCache<f32>,
    obs: Vec<f32>,
    actions: Vec<u32>,
    logp: Vec<f32>,
}

impl Planner for PolicyPlanner {
    fn name(&self) -> &'static str {
        "checkpoint"
    }
    fn act(&mut self, env: &ThreatEnv) -> usize {
        self.obs.resize(env.layout().len(), 0.0);
        env.write_obs(&mut self.obs);
        self.agent.act(&self.obs, 1, &mut self.rng, &mut self.cache, &mut self.actions, &mut self.logp);
        self.actions[0] as usize
    }
}

/// The threat config and the policy that `a` names.
fn setup(a: &PolicyArgs) -> Result<(ThreatConfig, u64, Box<dyn Planner>)> {
    let ck = a.checkpoint.as_deref().map(load_checkpoint).transpose()?;
    let base = ck.as_ref().map(|(cfg, _)| cfg.clone()).or_else(|| {
        // Without a config file or --env, default to the threat field.
        (a.cfg.config.is_none() && a.cfg.env.is_none())
            .then(|| TrainConfig { env: EnvConfig::Threat(ThreatConfig::default()), ..TrainConfig::default() })
    });
    let cfg = a.cfg.apply(base)?;
    a.cfg.validate(&cfg)?;
    let EnvConfig::Threat(threat) = &cfg.env else {
        bail!("`eval` and `render` run the threat environment; got `{}`", cfg.env.id())
    };
    let policy: Box<dyn Planner> = match ck {
        Some((ck_cfg, blob)) => {
            let (obs_dim, n_actions) = env_dims(&cfg.env, cfg.seed)?;
            let mut agent = ActorCritic::new(obs_dim, n_actions, &ck_cfg.policy, &mut ChaCha8Rng::seed_from_u64(0));
            agent.load_blob(&blob).context("the checkpoint's policy does not fit this environment")?;
            Box::new(PolicyPlanner {
                agent,
                rng: ChaCha8Rng::seed_from_u64(cfg.seed),
                cache: AcCache::default(),
                obs: Vec::new(),
                actions: Vec::new(),
                logp: Vec::new(),
            })
        }
        None => planner::by_name(&a.policy, cfg.seed)?,
    };
    Ok((threat.clone(), cfg.seed, policy))
}

fn load_checkpoint(dir: &Path) -> Result<(TrainConfig, imsm_common::wire::Blob)> {
    let ck = checkpoint::load(dir)?;
    let cfg: TrainConfig = toml::from_str(&ck.config_toml)
        .with_context(|| format!("the config stored in checkpoint {}", dir.display()))?;
    let blob = ck.blobs.get("policy").with_context(|| format!("checkpoint {} has no `policy` blob", dir.display()))?;
    Ok((cfg, blob.clone()))
}

pub fn eval(a: EvalArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be > 0");
    }
    let (cfg, seed, mut policy) = setup(&a.policy)?;
    let e = planner::evaluate(&cfg, policy.as_mut(), a.episodes, seed)?;
    tracing::info!(
        policy = policy.name(),
        n = cfg.size,
        episodes = e.episodes,
        success_rate = format_args!("{:.3}", e.success_rate),
        localised_rate = format_args!("{:.3}", e.localised_rate),
        mean_return = format_args!("{:.4}", e.mean_return),
        gain_per_cell = format_args!("{:.4}", e.mean_gain_per_cell),
        "evaluated"
    );
    println!(
        "{}",
        serde_json::json!({
            "policy": policy.name(), "size": cfg.size, "episodes": e.episodes, "seed": seed,
            "success_rate": e.success_rate, "localised_rate": e.localised_rate,
            "mean_return": e.mean_return, "mean_gain_per_cell": e.mean_gain_per_cell,
        })
    );
    Ok(())
}

pub fn render(a: RenderArgs) -> Result<()> {
    let (cfg, seed, mut policy) = setup(&a.policy)?;
    let mut env = ThreatEnv::new(cfg)?;
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(seed), &mut obs);
    policy.reset(&env);
    let mut ret = 0.0;
    loop {
        let s = env.step(policy.act(&env), &mut obs);
        ret += s.reward as f64;
        if s.terminated || s.truncated {
            break;
        }
    }
    render::threat_episode(&env, &a.out).with_context(|| format!("writing {}", a.out.display()))?;
    tracing::info!(out = %a.out.display(), policy = policy.name(), success = env.success(), "rendered");
    println!(
        "{}",
        serde_json::json!({
            "out": a.out, "policy": policy.name(), "seed": seed, "success": env.success(),
            "localised": env.localised(), "threats": env.threats().iter().map(|t| t.kind()).collect::<Vec<_>>(),
            "return": ret, "steps": env.path().len() - 1,
        })
    );
    Ok(())
}
