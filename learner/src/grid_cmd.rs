//! `learner grid info|pf|place|observe <case.m>`: a MATPOWER case's size and
//! topology, its power flow, its minimum PMU placement, and whether given
//! PMUs observe it. (OpenDSS feeders are not built yet.)

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use imsm_common::grid::dss::{Prop, Script, Span};
use imsm_common::grid::feeder::Feeder;
use imsm_common::grid::matpower::Case;
use imsm_common::grid::matpower::pf;
use imsm_common::grid::matpower::ybus::Ybus;
use imsm_common::grid::{Network, observe, place};

#[derive(Debug, Subcommand)]
pub enum GridCommand {
    /// Buses, generators, branches, zero-injection buses, radial or meshed.
    Info(CaseArg),
    /// AC power flow (Newton-Raphson from a flat start): convergence,
    /// iterations, voltage extremes and the time it took.
    Pf {
        #[command(flatten)]
        case: CaseArg,
        /// Write every node's voltage as CSV (`node,vmag_pu,vang_deg`; a
        /// MATPOWER bus is node `<bus number>.1`).
        #[arg(long, value_name = "FILE.csv")]
        voltages: Option<PathBuf>,
        /// Scale every load (OpenDSS's `Set LoadMult`); feeders only.
        #[arg(long, value_name = "M")]
        load_mult: Option<f64>,
        /// Give loads their own multipliers, on P and Q: a CSV file of
        /// `load,factor` rows (`load.name`, as OpenDSS names it; a header
        /// line is allowed); loads not listed keep 1. Feeders only.
        #[arg(long, value_name = "FILE.csv")]
        load_factors: Option<PathBuf>,
        /// Print every control action (tap and capacitor changes) in order,
        /// as OpenDSS's event log; feeders only.
        #[arg(long)]
        events: bool,
        /// Write every element's conductor currents as CSV
        /// (`element,conductor,i_re,i_im`, amperes into the element, conductors
        /// numbered from 1 terminal by terminal as OpenDSS's
        /// `CktElement.Currents`); feeders only.
        #[arg(long, value_name = "FILE.csv")]
        currents: Option<PathBuf>,
    },
    /// The minimum number of PMUs for full observability, where, and the
    /// proof of minimality (integer program at zero gap, or the tree algorithm).
    Place {
        #[command(flatten)]
        case: CaseArg,
        /// Use the zero-injection rule (Kirchhoff's law at buses with no injection).
        #[arg(long)]
        zero_injection: bool,
    },
    /// Whether PMUs at the given buses make the network observable: the
    /// numerical rank test (the definition) beside the topological rules.
    Observe {
        #[command(flatten)]
        case: CaseArg,
        /// Comma-separated bus numbers (MATPOWER) or names (OpenDSS).
        #[arg(long, value_delimiter = ',', required_unless_present = "placement", conflicts_with = "placement")]
        pmus: Vec<String>,
        /// A file of buses separated by blanks, commas or newlines;
        /// `#` starts a comment.
        #[arg(long, value_name = "FILE")]
        placement: Option<PathBuf>,
        #[arg(long)]
        zero_injection: bool,
    },
}

#[derive(Debug, Args)]
pub struct CaseArg {
    /// A MATPOWER case (`.m`, format version 2) or an OpenDSS master script
    /// (`.dss`).
    case: PathBuf,
    /// An OpenDSS `Set` option applied after the script, e.g. `--set
    /// controlmode=off` or `--set maxcontroliter=50`; repeatable, feeders only.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

fn is_dss(a: &CaseArg) -> bool {
    a.case.extension().is_some_and(|e| e.eq_ignore_ascii_case("dss"))
}

fn feeder(a: &CaseArg) -> Result<Feeder> {
    let mut script = Script::load(&a.case)?;
    for s in &a.set {
        let Some((key, value)) = s.split_once('=') else { bail!("--set {s}: expected KEY=VALUE") };
        let at = Span { file: "--set".into(), line: 0 };
        script.options.push(Prop { key: key.trim().to_ascii_lowercase(), value: value.trim().to_string(), at });
    }
    Ok(Feeder::from_script(&script)?)
}

/// The case's topology; for a feeder, a `Case` is not available.
fn network(a: &CaseArg) -> Result<Network> {
    if is_dss(a) { Ok(Network::from_feeder(&feeder(a)?)) } else { Ok(load(a)?.1) }
}

fn load(a: &CaseArg) -> Result<(Case, Network)> {
    if !a.set.is_empty() {
        bail!("--set applies to OpenDSS feeders, not to {}", a.case.display());
    }
    if is_dss(a) {
        bail!("{}: this command reads MATPOWER cases only so far", a.case.display());
    }
    let case = Case::load(&a.case)?;
    let net = Network::from_matpower(&case);
    if net.is_empty() {
        bail!("{} has no buses", a.case.display());
    }
    Ok((case, net))
}

/// `load,factor` rows, by [`Feeder::load_groups`] name; unlisted loads keep 1.
fn read_load_factors(path: &std::path::Path, f: &Feeder) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let index: std::collections::BTreeMap<&str, usize> =
        f.load_groups.iter().enumerate().map(|(k, (name, _))| (name.as_str(), k)).collect();
    let mut factors = vec![1.0; f.load_groups.len()];
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || (i == 0 && line.to_ascii_lowercase().starts_with("load,")) {
            continue;
        }
        let at = format!("{}:{}", path.display(), i + 1);
        let Some((name, value)) = line.split_once(',') else { bail!("{at}: expected `load,factor`, got `{line}`") };
        let name = name.trim().to_ascii_lowercase();
        let Some(&k) = index.get(name.as_str()) else { bail!("{at}: no load `{name}` in this feeder") };
        factors[k] = value.trim().parse().with_context(|| format!("{at}: factor `{}`", value.trim()))?;
    }
    Ok(factors)
}

pub fn run(cmd: GridCommand) -> Result<()> {
    match cmd {
        GridCommand::Info(a) if is_dss(&a) => {
            let f = feeder(&a)?;
            println!("circuit: {}", f.name);
            println!("buses: {}", f.buses.len());
            println!("nodes: {}", f.nodes.len());
            println!("branches: {}", f.elements.iter().filter(|e| e.buses.len() == 2).count());
            println!("loads: {}", f.loads.iter().map(|l| &l.name).collect::<std::collections::BTreeSet<_>>().len());
            println!("regulators: {}", f.regulators.len());
            println!("topology: {}", if f.is_radial() { "radial" } else { "meshed" });
            for n in &f.notes {
                eprintln!("note: {n}");
            }
        }
        GridCommand::Info(a) => {
            let (case, net) = load(&a)?;
            let edges: usize = net.adjacency.iter().map(Vec::len).sum::<usize>() / 2;
            let zi: Vec<String> =
                (0..net.len()).filter(|&i| net.zero_injection[i]).map(|i| net.names[i].clone()).collect();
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
        GridCommand::Pf { case, voltages, load_mult, load_factors, events, currents } if is_dss(&case) => {
            let start = std::time::Instant::now();
            let mut f = feeder(&case)?;
            if let Some(m) = load_mult {
                f.set_load_multiplier(m).context("--load-mult")?;
            }
            if let Some(path) = load_factors {
                let factors = read_load_factors(&path, &f)?;
                f.set_load_factors(&factors).with_context(|| path.display().to_string())?;
            }
            let parsed = start.elapsed();
            let solved = std::time::Instant::now();
            let sol = match f.solve() {
                Ok(s) => s,
                Err(e) => {
                    println!("converged: no");
                    bail!("{}: {e}", case.case.display());
                }
            };
            let took = solved.elapsed();
            let resolve = std::time::Instant::now();
            f.solve()?;
            let again = resolve.elapsed();
            let (lo, hi) = extremes(&sol.vm_pu);
            println!("converged: yes");
            println!("iterations: {}", sol.iterations);
            println!("control iterations: {}", sol.control_iterations);
            let taps: Vec<String> =
                f.regulators.iter().zip(&sol.taps).map(|(r, t)| format!("{}={t}", r.name)).collect();
            println!("regulator taps: {}", taps.join(" "));
            if events {
                for e in &sol.events {
                    println!("control iteration {}: {}", e.iteration, e.action);
                }
            }
            println!("min voltage: {:.6} pu at node {}", sol.vm_pu[lo], f.node_name(lo));
            println!("max voltage: {:.6} pu at node {}", sol.vm_pu[hi], f.node_name(hi));
            let s = f.source_power(&sol.v) / 1e3;
            println!("source power: {:.1} kW, {:.1} kvar", s.re, s.im);
            println!(
                "time: {:.3} ms parse, {:.3} ms solve with controls, {:.3} ms re-solve (controls settled)",
                parsed.as_secs_f64() * 1e3,
                took.as_secs_f64() * 1e3,
                again.as_secs_f64() * 1e3
            );
            if let Some(path) = voltages {
                let rows = (0..f.nodes.len()).map(|n| (f.node_name(n), sol.vm_pu[n], sol.v[n].arg().to_degrees()));
                write_voltages(&path, rows)?;
            }
            if let Some(path) = currents {
                let mut out = String::from("element,conductor,i_re,i_im\n");
                for k in 0..f.elements.len() {
                    for (c, i) in f.element_currents(k, &sol.v).iter().enumerate() {
                        out += &format!("{},{},{:.12e},{:.12e}\n", f.elements[k].name, c + 1, i.re, i.im);
                    }
                }
                std::fs::write(&path, out).with_context(|| format!("writing {}", path.display()))?;
            }
        }
        GridCommand::Pf { case, voltages, load_mult, load_factors, currents, .. } => {
            if currents.is_some() || load_factors.is_some() {
                bail!("--currents and --load-factors apply to OpenDSS feeders");
            }
            if load_mult.is_some() {
                bail!("--load-mult applies to OpenDSS feeders; scale a MATPOWER case's Pd/Qd instead");
            }
            let (c, _) = load(&case)?;
            let start = std::time::Instant::now();
            let ybus = Ybus::from_case(&c);
            let sol = pf::newton_raphson(&c, &ybus, pf::Options::default());
            let took = start.elapsed();
            let sol = match sol {
                Ok(s) => s,
                Err(e) => {
                    println!("converged: no");
                    bail!("{}: {e}", case.case.display());
                }
            };
            let (lo, hi) = extremes(&sol.vm);
            println!("converged: yes");
            println!("iterations: {}", sol.iterations);
            println!("largest mismatch: {:.2e} pu", sol.mismatch);
            println!("min voltage: {:.6} pu at bus {}", sol.vm[lo], c.buses[lo].id);
            println!("max voltage: {:.6} pu at bus {}", sol.vm[hi], c.buses[hi].id);
            println!("time: {:.3} ms (admittance matrix and solve)", took.as_secs_f64() * 1e3);
            if let Some(path) = voltages {
                let rows = c.buses.iter().enumerate().map(|(i, b)| (format!("{}.1", b.id), sol.vm[i], sol.va[i]));
                write_voltages(&path, rows)?;
            }
        }
        GridCommand::Place { case, zero_injection } => {
            let net = network(&case)?;
            if zero_injection && net.len() > 1000 {
                // Measured: IEEE 8500 (4876 buses) does not finish in 10 minutes.
                eprintln!(
                    "note: {} buses with zero injection: the exact integer program may take many minutes",
                    net.len()
                );
            }
            let p = place::minimum(&net, zero_injection)?;
            let buses: Vec<String> = p.pmus.iter().map(|&i| net.names[i].clone()).collect();
            println!("count: {}", p.pmus.len());
            println!("buses: {}", buses.join(" "));
            println!("proof: {}", p.proof);
        }
        GridCommand::Observe { case, pmus, placement, zero_injection } => {
            let net = network(&case)?;
            let pmus = match placement {
                Some(file) => read_placement(&file)?,
                None => pmus,
            };
            let idx = pmus
                .iter()
                .map(|b| net.index_of(b).with_context(|| format!("PMU bus {b} is not in {}", case.case.display())))
                .collect::<Result<Vec<_>>>()?;
            let names = |seen: &[bool]| -> String {
                (0..net.len()).filter(|&i| !seen[i]).map(|i| net.names[i].clone()).collect::<Vec<_>>().join(" ")
            };
            let topo = observe::observed(&net, &idx, zero_injection);
            let (seen, rank) = observe::numerical_with_rank(&net, &idx, zero_injection);
            println!("rank of H: {rank} of {} states", net.len());
            let islands = observe::islands(&net, &seen);
            let missing = names(&seen);
            println!("observable: {}", if missing.is_empty() { "yes" } else { "no" });
            println!(
                "islands: {} (sizes {})",
                islands.len(),
                islands.iter().map(|i| i.len().to_string()).collect::<Vec<_>>().join(" ")
            );
            println!("unobserved buses: {missing}");
            println!("unobserved by the topological rules: {}", names(&topo));
            if !missing.is_empty() {
                bail!("{} of {} buses are not observed", seen.iter().filter(|&&s| !s).count(), net.len());
            }
        }
    }
    Ok(())
}

/// Indices of the smallest and the largest value.
fn extremes(v: &[f64]) -> (usize, usize) {
    let pick = |better: fn(f64, f64) -> bool| (0..v.len()).reduce(|a, b| if better(v[b], v[a]) { b } else { a });
    (pick(|a, b| a < b).unwrap_or(0), pick(|a, b| a > b).unwrap_or(0))
}

/// `node,vmag_pu,vang_deg`, one row per node.
fn write_voltages(path: &std::path::Path, rows: impl Iterator<Item = (String, f64, f64)>) -> Result<()> {
    let mut out = String::from("node,vmag_pu,vang_deg\n");
    for (node, vm, va) in rows {
        out += &format!("{node},{vm:.12},{va:.12}\n");
    }
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

/// Bus numbers from a placement file, with the line of anything that is not one.
fn read_placement(file: &std::path::Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("");
        for word in line.split(|c: char| c == ',' || c.is_whitespace()).filter(|w| !w.is_empty()) {
            let bus =
                word.parse().with_context(|| format!("{}:{}: `{word}` is not a bus number", file.display(), n + 1))?;
            out.push(bus);
        }
    }
    Ok(out)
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
