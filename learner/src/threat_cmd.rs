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
use imsm_common::train::{EnvDims, TrainConfig, env_dims};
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

#[derive(Debug, Args)]
pub struct EvalArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Power only: write the first episode's state to this directory and
    /// stop: `loads.csv` (`load,factor`, the drawn `time` and the profile's `loadmult`) and
    /// `readings.csv` (each reading of its first observation in volts and
    /// amperes, with its bus, node and element), for a reference to check.
    /// Set `noise_std=0` and `outlier_prob=0` for the noise-free readings.
    #[arg(long)]
    dump_readings: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct RenderArgs {
    #[command(flatten)]
    policy: PolicyArgs,
    /// The PNG to write.
    #[arg(long, default_value = "threat.png")]
    out: PathBuf,
}

/// A trained actor–critic as a planner: it samples from its policy, or
/// with `greedy` takes the most likely action.
#[derive(Debug)]
pub(crate) struct PolicyPlanner {
    agent: ActorCritic,
    greedy: bool,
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
        let mut obs = std::mem::take(&mut self.obs);
        obs.resize(env.layout().len(), 0.0);
        env.write_obs(&mut obs);
        let a = self.act_on(&obs, None);
        self.obs = obs;
        a
    }
}

impl PolicyPlanner {
    /// Takes the most likely action instead of sampling.
    pub(crate) fn greedy(self, greedy: bool) -> Self {
        Self { greedy, ..self }
    }

    /// The policy's action at `obs` among those `mask` allows: sampled, or
    /// the most likely one (the first on a tie).
    pub(crate) fn act_on(&mut self, obs: &[f32], mask: Option<&[bool]>) -> usize {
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

    /// The policy in `blob`, shaped by the config it was trained with, run on `cfg`'s env.
    pub(crate) fn new(cfg: &TrainConfig, trained: &TrainConfig, blob: &imsm_common::nn::Blob) -> Result<Self> {
        let EnvDims { obs: obs_dim, actions: n_actions, slots, .. } = env_dims(&cfg.env, cfg.seed)?;
        let mut agent =
            ActorCritic::new(obs_dim, n_actions, slots, &trained.policy, &mut ChaCha8Rng::seed_from_u64(0))?;
        agent.load_blob(blob).context("the checkpoint's policy does not fit this environment")?;
        Ok(Self {
            agent,
            greedy: false,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            cache: AcCache::default(),
            obs: Vec::new(),
            actions: Vec::new(),
            logp: Vec::new(),
        })
    }
}

/// The run config that `a` names, and the checkpoint's config and policy if it names one.
type Checkpoint = (TrainConfig, imsm_common::nn::Blob);

fn resolve(a: &PolicyArgs) -> Result<(TrainConfig, Option<Checkpoint>)> {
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
fn printed(a: &PolicyArgs, cfg: &TrainConfig) -> Result<bool> {
    if a.cfg.print_config {
        print!("{}", toml::to_string(cfg)?);
    }
    Ok(a.cfg.print_config)
}

/// The threat config and the policy that `a` names.
fn setup(cfg: TrainConfig, ck: Option<Checkpoint>, a: &PolicyArgs) -> Result<(ThreatConfig, u64, Box<dyn Planner>)> {
    let EnvConfig::Threat(threat) = &cfg.env else {
        bail!("`eval` and `render` run the threat and power environments; got `{}`", cfg.env.id())
    };
    let policy: Box<dyn Planner> = match ck {
        Some((ck_cfg, blob)) => Box::new(PolicyPlanner::new(&cfg, &ck_cfg, &blob)?.greedy(a.greedy)),
        None => planner::by_name(&a.policy, cfg.seed)?,
    };
    Ok((threat.clone(), cfg.seed, policy))
}

fn load_checkpoint(dir: &Path) -> Result<(TrainConfig, imsm_common::nn::Blob)> {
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
    let (cfg, ck) = resolve(&a.policy)?;
    if printed(&a.policy, &cfg)? {
        return Ok(());
    }
    if let EnvConfig::Power(p) = &cfg.env {
        if let Some(dir) = &a.dump_readings {
            return crate::power_cmd::dump_readings(&cfg, p, dir);
        }
        return crate::power_cmd::eval(&cfg, p, &a.policy, ck, a.episodes);
    }
    if a.dump_readings.is_some() {
        bail!("--dump-readings applies to the power environment");
    }
    let (cfg, seed, mut policy) = setup(cfg, ck, &a.policy)?;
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
            "policy": policy.name(), "greedy": a.policy.greedy, "size": cfg.size, "episodes": e.episodes, "seed": seed,
            "success_rate": e.success_rate, "localised_rate": e.localised_rate,
            "mean_return": e.mean_return, "mean_gain_per_cell": e.mean_gain_per_cell,
            "tv_fraction": e.tv_fraction,
        })
    );
    Ok(())
}

/// Plays one episode, seeded `seed`, to its end; returns the return.
fn play(env: &mut ThreatEnv, policy: &mut dyn Planner, seed: u64) -> f64 {
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(seed), &mut obs);
    policy.reset(env);
    let mut ret = 0.0;
    loop {
        let s = env.step(policy.act(env), &mut obs);
        ret += s.reward as f64;
        if s.terminated || s.truncated {
            return ret;
        }
    }
}

pub fn render(a: RenderArgs) -> Result<()> {
    let (cfg, ck) = resolve(&a.policy)?;
    if printed(&a.policy, &cfg)? {
        return Ok(());
    }
    if let EnvConfig::Power(p) = &cfg.env {
        return crate::power_cmd::render(&cfg, p, &a.policy, ck, &a.out);
    }
    let (cfg, seed, mut policy) = setup(cfg, ck, &a.policy)?;
    let mut env = ThreatEnv::new(cfg)?;
    let ret = play(&mut env, policy.as_mut(), seed);
    let title = format!("{}, seed {seed}", policy_title(policy.name()));
    render::threat_episode(&env, &title, &a.out).with_context(|| format!("writing {}", a.out.display()))?;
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

fn policy_title(name: &str) -> String {
    match name {
        "baseline1" => "Baseline 1".into(),
        "random_walk" => "random walk".into(),
        "checkpoint" => "trained policy".into(),
        other => other.into(),
    }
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

/// After `learner run --eval-episodes N` on the threat field: the trained
/// policy, Baseline 1 and the random walk on the same N episodes (seeded
/// `seed`, `seed + 1`, …), as one summary line on stdout, and the trained
/// policy's first episode drawn to `<dir>/episode.png`.
pub fn report(dir: &Path, episodes: usize) -> Result<()> {
    let (cfg, blob) = load_checkpoint(dir)?;
    let EnvConfig::Threat(threat) = &cfg.env else { bail!("--eval-episodes needs the threat field") };
    let method = format!("{:?}", cfg.intrinsic.method).to_lowercase();
    let mut parts = Vec::new();
    let mut json = serde_json::Map::new();
    let mut policies: Vec<(String, Box<dyn Planner>)> = vec![
        (format!("trained ({method})"), Box::new(PolicyPlanner::new(&cfg, &cfg, &blob)?)),
        ("Baseline 1".into(), planner::by_name("baseline1", cfg.seed)?),
        ("random walk".into(), planner::by_name("random_walk", cfg.seed)?),
    ];
    tracing::info!(episodes, "evaluating the trained policy, Baseline 1 and the random walk");
    for (name, policy) in &mut policies {
        let e = planner::evaluate(threat, policy.as_mut(), episodes, cfg.seed)?;
        let wins = (e.success_rate * episodes as f64).round() as usize;
        let (lo, hi) = wilson(wins, episodes);
        parts.push(format!("{name} {:.2} [{lo:.2}, {hi:.2}]", e.success_rate));
        json.insert(name.clone(), serde_json::json!({ "success_rate": e.success_rate, "ci95": [lo, hi] }));
    }
    let (last, n) = (cfg.seed + episodes as u64 - 1, threat.size);
    println!("threat N={n}, success rate on episodes seeded {}..={last} (95% CI): {}", cfg.seed, parts.join("  |  "));

    let out = dir.join("episode.png");
    let mut env = ThreatEnv::new(threat.clone())?;
    let mut trained = PolicyPlanner::new(&cfg, &cfg, &blob)?;
    play(&mut env, &mut trained, cfg.seed);
    let title = format!("trained policy ({method}), N = {n}, seed {}", cfg.seed);
    render::threat_episode(&env, &title, &out).with_context(|| format!("writing {}", out.display()))?;
    tracing::info!(picture = %out.display(), success = env.success(), summary = %serde_json::Value::Object(json), "report written");
    Ok(())
}
