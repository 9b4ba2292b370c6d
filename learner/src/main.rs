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
    imsm_common::cli::init_logging();
    imsm_common::cli::exit(run(Cli::parse()))
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train(args) => train_cmd::run(args),
        Command::Run(args) => serve::run(*args),
    }
}
