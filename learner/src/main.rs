//! `learner`: trains a policy, in one process (`train`) or as the
//! distributed learner over Zenoh (`run`), both on `imsm_common::train`;
//! evaluates or draws policies on the threat field (`eval`, `render`); and
//! routes a cluster's traffic (`router`).

mod config_args;
mod eval_cmd;
mod experiment;
mod export_cmd;
mod grid_cmd;
mod ingest;
mod ledger;
mod membership;
mod policy;
mod power_cmd;
mod render;
mod router_cmd;
mod serve;
mod spawn;
mod threat_cmd;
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
    /// Success rate of a policy over seeded episodes: a planner or Baseline 1 (threat field, power network), random play, or a trained policy on any environment.
    Eval(eval_cmd::EvalArgs),
    /// Draw one episode as a PNG: the threat field (field, belief, path) or the power network (observability, sensors, attack).
    Render(eval_cmd::RenderArgs),
    /// Methods × cases × seeds from an experiment file (`configs/experiments/`), each trial through `run --spawn-actors`, evaluated beside Baseline 1 and random; resumable.
    Experiment(experiment::ExperimentArgs),
    /// A trained policy as a `.npz` for numpy (`scripts/tools/run-policy.py`): its tensors by name, its structure, the observation's layout, and check rows.
    Export(export_cmd::ExportArgs),
    /// Power networks (MATPOWER cases and OpenDSS feeders): size, power flow, PMU placement, observability.
    #[command(subcommand)]
    Grid(grid_cmd::GridCommand),
    /// A Zenoh router for a cluster: learner and actors connect to it with `--mode client`.
    Router(router_cmd::RouterArgs),
    /// The actor's commands (`learner actor run …`), so one binary can run
    /// both sides; `--spawn-actors` starts its local actors this way.
    #[command(subcommand, hide = true)]
    Actor(actor::Command),
}

fn main() -> ExitCode {
    imsm_common::cli::init_logging();
    imsm_common::cli::exit(run(Cli::parse()))
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train(args) => train_cmd::run(args),
        Command::Run(args) => serve::run(*args),
        Command::Eval(args) => eval_cmd::eval(args),
        Command::Render(args) => eval_cmd::render(args),
        Command::Export(args) => export_cmd::run(args),
        Command::Experiment(args) => experiment::run(args),
        Command::Grid(command) => grid_cmd::run(command),
        Command::Router(args) => router_cmd::run(args),
        Command::Actor(command) => actor::run(command),
    }
}
