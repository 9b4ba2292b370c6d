//! The actor as a library: `actor run` (the distributed actor) and `actor
//! random` (the random-policy baseline). The `actor` binary is a thin wrapper,
//! and the `learner` binary embeds the same commands, so `learner run
//! --spawn-actors N` needs no second binary.

mod remote;
mod run_cmd;

use anyhow::{Result, bail};
use clap::Subcommand;
use imsm_common::env::{Space, VecEnv};
use imsm_common::envs::EnvConfig;
use rand::{Rng, SeedableRng};

pub use run_cmd::RunArgs;

/// The actor's commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Distributed actor: connect to a learner, run rollouts, publish trajectories.
    Run(Box<RunArgs>),
    /// Runs a uniform random policy and reports its episode statistics.
    Random {
        /// Environment: `cartpole`, `deep_sea:N` or `threat:N`.
        #[arg(long, default_value = "cartpole")]
        env: String,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 8)]
        num_envs: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

pub fn run(command: Command) -> Result<()> {
    match command {
        Command::Run(args) => run_cmd::run(*args),
        Command::Random { env, episodes, num_envs, seed } => random(&env, episodes, num_envs, seed),
    }
}

fn random(env: &str, episodes: usize, num_envs: usize, seed: u64) -> Result<()> {
    let env = EnvConfig::parse(env)?;
    env.validate()?;
    if num_envs == 0 || episodes == 0 {
        bail!("--num-envs and --episodes must be > 0");
    }
    let mut venv = VecEnv::new(env.make_many(num_envs, seed)?, seed);
    let Space::Discrete(n) = venv.action_space() else { bail!("{} has continuous actions", env.id()) };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut done = Vec::with_capacity(episodes);
    while done.len() < episodes {
        let actions: Vec<usize> = (0..num_envs).map(|_| rng.random_range(0..n)).collect();
        done.extend_from_slice(&venv.step(&actions)?.finished);
    }
    done.truncate(episodes);
    let k = done.len() as f64;
    let mean = done.iter().map(|e| e.ret).sum::<f64>() / k;
    let std = (done.iter().map(|e| (e.ret - mean).powi(2)).sum::<f64>() / k).sqrt();
    let success = done.iter().filter(|e| e.success).count() as f64 / k;
    tracing::info!(env = %env.id(), episodes, mean_return = format_args!("{mean:.2}"), std_return = format_args!("{std:.2}"), success_rate = format_args!("{success:.3}"), "random policy");
    Ok(())
}
