//! `learner eval`, `learner render`, and the report after `learner run
//! --eval-episodes`: one front for every environment. The threat field and
//! the power network have their own baselines and pictures (`threat_cmd`,
//! `power_cmd`); any other environment is scored against random play.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use clap::Args;
use imsm_common::env::{Env, Event, Policy, RandomPolicy, play};
use imsm_common::envs::EnvConfig;
use imsm_common::train::TrainConfig;

use crate::policy::{Checkpoint, PolicyArgs, Trained, load_checkpoint, printed, resolve, wilson};
use crate::{power_cmd, threat_cmd};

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

pub fn eval(a: EvalArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be > 0");
    }
    let (cfg, ck) = resolve(&a.policy)?;
    if printed(&a.policy, &cfg)? {
        return Ok(());
    }
    match (&cfg.env, &a.dump_readings) {
        (EnvConfig::Power(p), Some(dir)) => power_cmd::dump_readings(&cfg, p, dir),
        (_, Some(_)) => bail!("--dump-readings applies to the power environment"),
        (EnvConfig::Power(p), None) => power_cmd::eval(&cfg, p, &a.policy, ck, a.episodes),
        (EnvConfig::Threat(t), None) => threat_cmd::eval(&cfg, t, &a.policy, ck, a.episodes),
        (_, None) => eval_any(&cfg, &a.policy, ck.as_ref(), a.episodes),
    }
}

pub fn render(a: RenderArgs) -> Result<()> {
    let (cfg, ck) = resolve(&a.policy)?;
    if printed(&a.policy, &cfg)? {
        return Ok(());
    }
    match &cfg.env {
        EnvConfig::Power(p) => power_cmd::render(&cfg, p, &a.policy, ck, &a.out),
        EnvConfig::Threat(t) => threat_cmd::render(&cfg, t, &a.policy, ck, &a.out),
        other => bail!("`render` draws the threat field and the power network; got `{}`", other.id()),
    }
}

/// After `learner run --eval-episodes N`: the trained policy beside the
/// environment's baselines on the same N episodes (seeded `seed`, `seed +
/// 1`, …), as one summary line on stdout; on the threat field and the power
/// network also its first episode drawn to `<dir>/episode.png`.
pub fn report(dir: &Path, episodes: usize) -> Result<()> {
    let (cfg, blob) = load_checkpoint(dir)?;
    match &cfg.env {
        EnvConfig::Threat(t) => threat_cmd::report(dir, &cfg, &blob, t, episodes),
        EnvConfig::Power(p) => power_cmd::report(dir, &cfg, &blob, p, episodes),
        _ => {
            let mut trained = Trained::new(&cfg, &cfg, &blob)?;
            let mut random = RandomPolicy::new(cfg.seed);
            let mut rows = Vec::new();
            for (name, policy) in [
                (trained_name(&cfg), &mut trained as &mut dyn Policy<dyn Env>),
                ("random".into(), &mut random as &mut dyn Policy<dyn Env>),
            ] {
                let (wins, mean_return) = score(&cfg, policy, episodes)?;
                rows.push(Row { name, wins, mean_return: Some(mean_return) });
            }
            println!("{}", summary(&cfg.env.id(), cfg.seed, episodes, &rows));
            Ok(())
        }
    }
}

/// `trained (<intrinsic method>)`, as the report names the run's policy.
pub(crate) fn trained_name(cfg: &TrainConfig) -> String {
    format!("trained ({})", format!("{:?}", cfg.intrinsic.method).to_lowercase())
}

/// One policy's line in a report.
pub(crate) struct Row {
    pub name: String,
    pub wins: usize,
    pub mean_return: Option<f64>,
}

/// `<what>, success rate on episodes seeded a..=b (95% CI): name p [lo, hi]  |  …`.
pub(crate) fn summary(what: &str, seed: u64, episodes: usize, rows: &[Row]) -> String {
    let parts: Vec<String> = rows
        .iter()
        .map(|r| {
            let (lo, hi) = wilson(r.wins, episodes);
            let p = r.wins as f64 / episodes as f64;
            let ret = r.mean_return.map_or(String::new(), |m| format!(", return {m:.3}"));
            format!("{} {p:.2} [{lo:.2}, {hi:.2}]{ret}", r.name)
        })
        .collect();
    let last = seed + episodes as u64 - 1;
    format!("{what}, success rate on episodes seeded {seed}..={last} (95% CI): {}", parts.join("  |  "))
}

/// Successes and the mean return of `policy` on `episodes` episodes of `cfg`'s environment.
fn score(cfg: &TrainConfig, policy: &mut dyn Policy<dyn Env>, episodes: usize) -> Result<(usize, f64)> {
    let mut env = cfg.env.make(cfg.seed)?;
    let (mut wins, mut ret) = (0, 0.0);
    play(env.as_mut(), policy, episodes, cfg.seed, |e| match e {
        Event::Step { step, .. } => ret += f64::from(step.reward),
        Event::End(env) => wins += usize::from(env.success()),
        Event::Begin(_) => {}
    })?;
    Ok((wins, ret / episodes as f64))
}

/// `learner eval` on an environment without baselines of its own: a
/// checkpoint's policy, or `--policy random`.
fn eval_any(cfg: &TrainConfig, a: &PolicyArgs, ck: Option<&Checkpoint>, episodes: usize) -> Result<()> {
    let mut policy: Box<dyn Policy<dyn Env>> = match ck {
        Some(ck) => Box::new(crate::policy::trained(cfg, a, ck)?),
        None if a.policy == "random" => Box::new(RandomPolicy::new(cfg.seed)),
        None => bail!(
            "`{}` has no hand-written policies: pass --checkpoint, or --policy random; \
             baseline1 and the planners are the threat field's and the power network's",
            cfg.env.id()
        ),
    };
    let (wins, mean_return) = score(cfg, policy.as_mut(), episodes)?;
    let (lo, hi) = wilson(wins, episodes);
    println!(
        "{}",
        serde_json::json!({
            "policy": policy.name(), "env": cfg.env.id(), "episodes": episodes, "seed": cfg.seed,
            "success_rate": wins as f64 / episodes as f64, "ci95": [lo, hi], "mean_return": mean_return,
        })
    );
    Ok(())
}
