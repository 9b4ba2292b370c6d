//! The threat field's `eval`, `render` and end-of-run report: a
//! hand-written planner or a trained policy, its success rate, or one
//! episode drawn.

use std::path::Path;

use anyhow::{Context, Result};
use imsm_common::env::{Env, Event, Policy, play};
use imsm_common::envs::threat::{ThreatConfig, ThreatEnv, planner};
use imsm_common::nn::Blob;
use imsm_common::train::TrainConfig;

use crate::eval_cmd::{Row, summary, trained_name};
use crate::policy::{Checkpoint, PolicyArgs, Trained, trained};
use crate::render;

/// The policy that `a` names: the checkpoint's, or a planner.
fn policy(cfg: &TrainConfig, a: &PolicyArgs, ck: Option<Checkpoint>) -> Result<Box<dyn Policy<ThreatEnv>>> {
    Ok(match ck {
        Some(ck) => Box::new(trained(cfg, a, &ck)?),
        None => planner::by_name(&a.policy, cfg.seed)?,
    })
}

pub fn eval(
    cfg: &TrainConfig,
    t: &ThreatConfig,
    a: &PolicyArgs,
    ck: Option<Checkpoint>,
    episodes: usize,
) -> Result<()> {
    let (seed, mut policy) = (cfg.seed, policy(cfg, a, ck)?);
    let e = planner::evaluate(t, policy.as_mut(), episodes, seed)?;
    tracing::info!(
        policy = policy.name(),
        n = t.size,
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
            "policy": policy.name(), "greedy": a.greedy, "size": t.size, "episodes": e.episodes, "seed": seed,
            "success_rate": e.success_rate, "localised_rate": e.localised_rate,
            "mean_return": e.mean_return, "mean_gain_per_cell": e.mean_gain_per_cell,
            "tv_fraction": e.tv_fraction,
        })
    );
    Ok(())
}

/// Plays one episode, seeded `seed`, to its end; returns the return.
fn play_one(env: &mut ThreatEnv, policy: &mut dyn Policy<ThreatEnv>, seed: u64) -> Result<f64> {
    let mut ret = 0.0;
    play(env, policy, 1, seed, |e| {
        if let Event::Step { step, .. } = e {
            ret += step.reward as f64;
        }
    })?;
    Ok(ret)
}

pub fn render(cfg: &TrainConfig, t: &ThreatConfig, a: &PolicyArgs, ck: Option<Checkpoint>, out: &Path) -> Result<()> {
    let (seed, mut policy) = (cfg.seed, policy(cfg, a, ck)?);
    let mut env = ThreatEnv::new(t.clone())?;
    let ret = play_one(&mut env, policy.as_mut(), seed)?;
    let title = format!("{}, seed {seed}", policy_title(policy.name()));
    render::threat_episode(&env, &title, out).with_context(|| format!("writing {}", out.display()))?;
    tracing::info!(out = %out.display(), policy = policy.name(), success = env.success(), "rendered");
    println!(
        "{}",
        serde_json::json!({
            "out": out, "policy": policy.name(), "seed": seed, "success": env.success(),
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

/// The trained policy, Baseline 1 and the random walk on the same episodes,
/// and the trained policy's first episode drawn to `<dir>/episode.png`.
pub fn report(dir: &Path, cfg: &TrainConfig, blob: &Blob, t: &ThreatConfig, episodes: usize) -> Result<()> {
    let name = trained_name(cfg);
    let mut policies: Vec<(String, Box<dyn Policy<ThreatEnv>>)> = vec![
        (name.clone(), Box::new(Trained::new(cfg, cfg, blob)?)),
        ("Baseline 1".into(), planner::by_name("baseline1", cfg.seed)?),
        ("random walk".into(), planner::by_name("random_walk", cfg.seed)?),
    ];
    tracing::info!(episodes, "evaluating the trained policy, Baseline 1 and the random walk");
    let mut rows = Vec::new();
    for (name, policy) in &mut policies {
        let e = planner::evaluate(t, policy.as_mut(), episodes, cfg.seed)?;
        let wins = (e.success_rate * episodes as f64).round() as usize;
        rows.push(Row { name: name.clone(), wins, mean_return: None });
    }
    println!("{}", summary(&format!("threat N={}", t.size), cfg.seed, episodes, &rows));

    let out = dir.join("episode.png");
    let mut env = ThreatEnv::new(t.clone())?;
    play_one(&mut env, &mut Trained::new(cfg, cfg, blob)?, cfg.seed)?;
    let title = format!("{}, N = {}, seed {}", name.replace("trained", "trained policy"), t.size, cfg.seed);
    render::threat_episode(&env, &title, &out).with_context(|| format!("writing {}", out.display()))?;
    tracing::info!(picture = %out.display(), success = env.success(), "report written");
    Ok(())
}
