//! `learner grid info|place|observe <case.m>`: a MATPOWER case's size and
//! topology, its minimum PMU placement, and whether given PMUs observe it.
//! (OpenDSS feeders and power flow are not built yet.)

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use imsm_common::grid::matpower::Case;
use imsm_common::grid::{Network, observe, place};

#[derive(Debug, Subcommand)]
pub enum GridCommand {
    /// Buses, generators, branches, zero-injection buses, radial or meshed.
    Info(CaseArg),
    /// The minimum number of PMUs for full observability, and where (exact).
    Place {
        #[command(flatten)]
        case: CaseArg,
        /// Use the zero-injection rule (Kirchhoff's law at buses with no injection).
        #[arg(long)]
        zero_injection: bool,
    },
    /// Whether PMUs at the given buses make the network observable.
    Observe {
        #[command(flatten)]
        case: CaseArg,
        /// Comma-separated bus numbers, as in the case file.
        #[arg(long, value_delimiter = ',', required = true)]
        pmus: Vec<u32>,
        #[arg(long)]
        zero_injection: bool,
    },
}

#[derive(Debug, Args)]
pub struct CaseArg {
    /// A MATPOWER case file (format version 2).
    case: PathBuf,
}

fn load(a: &CaseArg) -> Result<(Case, Network)> {
    let case = Case::load(&a.case)?;
    let net = Network::from_matpower(&case);
    if net.is_empty() {
        bail!("{} has no buses", a.case.display());
    }
    Ok((case, net))
}

pub fn run(cmd: GridCommand) -> Result<()> {
    match cmd {
        GridCommand::Info(a) => {
            let (case, net) = load(&a)?;
            let edges: usize = net.adjacency.iter().map(Vec::len).sum::<usize>() / 2;
            let zi: Vec<String> =
                (0..net.len()).filter(|&i| net.zero_injection[i]).map(|i| net.bus_ids[i].to_string()).collect();
            println!("case: {}", case.name);
            println!("buses: {}", case.buses.len());
            println!("generators: {}", case.gens.len());
            println!("branches: {}", case.branches.len());
            // A connected network with one path between buses has n - 1 distinct links.
            let connected = reachable(&net) == net.len();
            let shape = if connected && edges + 1 == net.len() { "radial" } else { "meshed" };
            println!("topology: {shape}{}", if connected { "" } else { " (not connected)" });
            println!("zero-injection buses: {}", zi.join(" "));
        }
        GridCommand::Place { case, zero_injection } => {
            let (_, net) = load(&case)?;
            let p = place::minimum(&net, zero_injection)?;
            let buses: Vec<String> = p.pmus.iter().map(|&i| net.bus_ids[i].to_string()).collect();
            println!("count: {}", p.pmus.len());
            println!("buses: {}", buses.join(" "));
            println!(
                "proof: exhaustive; all {} placements of {} PMUs leave the network unobservable",
                p.smaller_tried,
                p.pmus.len() - 1
            );
        }
        GridCommand::Observe { case, pmus, zero_injection } => {
            let (_, net) = load(&case)?;
            let idx = pmus
                .iter()
                .map(|&b| net.index_of(b).with_context(|| format!("--pmus: bus {b} is not in {}", case.case.display())))
                .collect::<Result<Vec<_>>>()?;
            let seen = observe::observed(&net, &idx, zero_injection);
            let missing: Vec<String> =
                (0..net.len()).filter(|&i| !seen[i]).map(|i| net.bus_ids[i].to_string()).collect();
            println!("observable: {}", if missing.is_empty() { "yes" } else { "no" });
            println!("unobserved buses: {}", missing.join(" "));
            if !missing.is_empty() {
                bail!("{} of {} buses are not observed", missing.len(), net.len());
            }
        }
    }
    Ok(())
}

/// Buses reachable from bus 0.
fn reachable(net: &Network) -> usize {
    let mut seen = vec![false; net.len()];
    let mut stack = vec![0];
    while let Some(b) = stack.pop() {
        if !std::mem::replace(&mut seen[b], true) {
            stack.extend(net.adjacency[b].iter().copied().filter(|&j| !seen[j]));
        }
    }
    seen.iter().filter(|&&s| s).count()
}
