//! `learner`: trains a policy. For now the single-process trainer; the
//! distributed learner over Zenoh builds on the same `imsm_common::train`.

mod config_args;
mod ingest;
mod membership;
mod serve;
mod spawn;
mod train_cmd;

use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};
use tracing_subscriber::EnvFilter;

#[derive(Debug, Parser)]
#[command(version, about = "IMSM learner: trains sensor-management policies")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Single-process training: collect rollouts and update in one loop.
    Train(train_cmd::TrainArgs),
    /// Distributed learner: trajectories in over Zenoh, weights out.
    Run(Box<serve::RunArgs>),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| EnvFilter::new(imsm_common::metrics::DEFAULT_LOG_FILTER)),
        )
        .with_target(false)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // The whole cause chain on one line, never a backtrace: it is for users.
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train(args) => train_cmd::run(args),
        Command::Run(args) => serve::run(*args),
    }
}
