//! `actor`: runs rollouts. `actor run` is the distributed actor (weights in,
//! trajectories out over Zenoh); `actor random` runs a uniform random
//! policy, the baseline every learning test is measured against.

use std::process::ExitCode;

use clap::Parser;

#[derive(Debug, Parser)]
#[command(version, about = "IMSM actor: runs environments and rollouts")]
struct Cli {
    #[command(subcommand)]
    command: actor::Command,
}

fn main() -> ExitCode {
    imsm_common::cli::init_logging();
    imsm_common::cli::exit(actor::run(Cli::parse().command))
}
