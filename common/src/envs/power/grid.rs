//! What the power environment knows of its network, built once per case and
//! shared by every instance: the topology, the PMU measurement model in per
//! unit, a bank of solved power-flow snapshots, the covered region and the
//! nominal sensor deployment.

use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::sync::{Arc, Mutex, Weak};

use faer::c64;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use super::config::PowerConfig;
use crate::grid::feeder::Feeder;
use crate::grid::matpower::Case;
use crate::grid::profile::{Profile, YEAR_STEPS};
use crate::grid::ybus::Ybus;
use crate::grid::{Network, pf, place};
use crate::{Error, Result};

/// Node voltages, shared.
pub type Voltages = Arc<Vec<c64>>;

/// One complex PMU reading as a linear function of the per-unit node
/// voltages z: Σ coeff·z over `coeffs`.
#[derive(Clone, Debug)]
pub struct Row {
    pub coeffs: Vec<(u32, c64)>,
    /// A current row's far bus (the link it flows on); `None` for a voltage.
    pub towards: Option<usize>,
}

/// What a PMU at a bus reads: first its voltage rows, then its current rows.
#[derive(Clone, Debug, Default)]
pub struct BusRows {
    pub rows: Vec<Row>,
    pub voltages: usize,
}

/// Where the case came from, for re-solving it under an outage.
enum Source {
    Matpower(Box<Case>),
    Feeder,
}

pub struct Grid {
    pub name: String,
    pub net: Network,
    /// Complex states: a MATPOWER bus, or a feeder node (one phase of a bus).
    pub states: usize,
    pub bus_of_state: Vec<usize>,
    /// |V| of each state at the nominal snapshot: z = V / vbase.
    pub vbase: Vec<f64>,
    pub rows: Vec<BusRows>,
    /// The most readings any bus's PMU has: the observation's slot width.
    pub max_rows: usize,
    /// Node voltages (the file's units) of each precomputed snapshot.
    pub snapshots: Vec<Arc<Vec<c64>>>,
    /// The load multiplier each snapshot was solved at.
    pub multipliers: Vec<f64>,
    /// Links whose loss leaves the network connected (candidate outages).
    pub outages: Vec<(usize, usize)>,
    pub source_bus: usize,
    /// Buses inside the operator's system basis.
    pub covered: Vec<bool>,
    /// The nominal deployment: a minimum PMU placement without zero injection.
    pub deployment: Vec<usize>,
    source: Source,
    /// Voltages under an outage, by (snapshot, outage).
    outage_cache: Mutex<HashMap<(usize, usize), Voltages>>,
}

impl std::fmt::Debug for Grid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Grid").field("name", &self.name).field("buses", &self.net.len()).finish_non_exhaustive()
    }
}

/// Grids are shared by every instance with the same case, profile and
/// coverage, so that `num_envs` instances of IEEE 8500 load it once.
pub fn shared(cfg: &PowerConfig) -> Result<Arc<Grid>> {
    static CACHE: Mutex<Vec<(String, Weak<Grid>)>> = Mutex::new(Vec::new());
    let key = format!(
        "{}|{:?}|{}|{}|{}|{}",
        cfg.case_path().display(),
        cfg.sensors,
        cfg.coverage,
        cfg.coverage_seed,
        cfg.snapshots,
        cfg.profile_seed
    );
    let mut cache = CACHE.lock().unwrap_or_else(|p| p.into_inner());
    cache.retain(|(_, w)| w.strong_count() > 0);
    if let Some(g) = cache.iter().find(|(k, _)| *k == key).and_then(|(_, w)| w.upgrade()) {
        return Ok(g);
    }
    let g = Arc::new(Grid::build(cfg)?);
    cache.push((key, Arc::downgrade(&g)));
    Ok(g)
}

impl Grid {
    pub fn build(cfg: &PowerConfig) -> Result<Self> {
        let path = cfg.case_path();
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        let mut g = match ext.as_deref() {
            Some("m") => Self::from_matpower(&path, cfg)?,
            Some("dss") => Self::from_feeder(&path, cfg)?,
            _ => {
                return Err(Error::config(
                    "env.case",
                    format!("`{}`: expected ieee123, ieee8500, or a path ending in .m or .dss", cfg.case),
                ));
            }
        };
        g.covered = cover(&g.net, g.source_bus, cfg.coverage, cfg.coverage_seed);
        g.deployment = if cfg.sensors.is_empty() {
            place::minimum(&g.net, false)?.pmus
        } else {
            let mut d = Vec::with_capacity(cfg.sensors.len());
            for name in &cfg.sensors {
                let b = g
                    .net
                    .index_of(name)
                    .ok_or_else(|| Error::config("env.sensors", format!("no bus `{name}` in {}", path.display())))?;
                if d.contains(&b) {
                    return Err(Error::config("env.sensors", format!("bus `{name}` is listed twice")));
                }
                d.push(b);
            }
            // Success means the whole network observable again: a deployment
            // that cannot observe it when sound makes every episode a loss.
            let seen = crate::grid::observe::numerical(&g.net, &d, cfg.zero_injection);
            let dark: Vec<&str> = (0..seen.len()).filter(|&b| !seen[b]).map(|b| g.net.names[b].as_str()).collect();
            if !dark.is_empty() {
                let shown = dark.iter().take(8).copied().collect::<Vec<_>>().join(", ");
                return Err(Error::config(
                    "env.sensors",
                    format!(
                        "these {} sensors leave {} of {} buses of {} unobservable ({shown}{}); \
                         leave `sensors` empty for a minimum placement",
                        d.len(),
                        dark.len(),
                        seen.len(),
                        path.display(),
                        if dark.len() > 8 { ", …" } else { "" }
                    ),
                ));
            }
            d
        };
        g.max_rows = g.rows.iter().map(|r| r.rows.len()).max().unwrap_or(0);
        Ok(g)
    }

    fn from_matpower(path: &Path, cfg: &PowerConfig) -> Result<Self> {
        let case = Case::load(path)?;
        let net = Network::from_matpower(&case);
        let ybus = Ybus::from_case(&case);
        let n = case.buses.len();
        let mut rows: Vec<BusRows> = (0..n)
            .map(|b| BusRows {
                rows: vec![Row { coeffs: vec![(b as u32, c64::new(1.0, 0.0))], towards: None }],
                voltages: 1,
            })
            .collect();
        for br in &ybus.branches {
            let (f, t) = (br.from, br.to);
            rows[f].rows.push(Row { coeffs: vec![(f as u32, br.yff), (t as u32, br.yft)], towards: Some(t) });
            rows[t].rows.push(Row { coeffs: vec![(f as u32, br.ytf), (t as u32, br.ytt)], towards: Some(f) });
        }
        let multipliers = multipliers(cfg);
        let snapshots =
            multipliers.iter().map(|&m| solve_matpower(&case, m, None).map(Arc::new)).collect::<Result<Vec<_>>>()?;
        let nominal = solve_matpower(&case, 1.0, None)?;
        let source_bus = case.buses.iter().position(|b| b.kind == crate::grid::matpower::BusKind::Ref).unwrap_or(0);
        let outages = non_bridges(&net);
        let mut g = Self {
            name: case.name.clone(),
            net,
            states: n,
            bus_of_state: (0..n).collect(),
            vbase: vec![1.0; n],
            rows,
            max_rows: 0,
            snapshots,
            multipliers,
            outages,
            source_bus,
            covered: Vec::new(),
            deployment: Vec::new(),
            source: Source::Matpower(Box::new(case)),
            outage_cache: Mutex::new(HashMap::new()),
        };
        g.scale(&nominal);
        Ok(g)
    }

    fn from_feeder(path: &Path, cfg: &PowerConfig) -> Result<Self> {
        let mut f = Feeder::load(path)?;
        let net = Network::from_feeder(&f);
        let nodes = f.nodes.len();
        let bus_of_state: Vec<usize> = f.nodes.iter().map(|&(b, _)| b).collect();
        let mut rows: Vec<BusRows> = vec![BusRows::default(); f.buses.len()];
        for (n, &b) in bus_of_state.iter().enumerate() {
            rows[b].rows.push(Row { coeffs: vec![(n as u32, c64::new(1.0, 0.0))], towards: None });
            rows[b].voltages += 1;
        }
        for e in f.elements.iter().filter(|e| !e.open) {
            let m = e.nodes.len();
            let mut buses = e.buses.clone();
            buses.sort_unstable();
            buses.dedup();
            if buses.len() < 2 {
                continue;
            }
            for &b in &buses {
                let towards = buses.iter().copied().find(|&o| o != b);
                // The current into the element at each of b's nodes, its
                // conductors on one node summed (a split-phase pair).
                let mut at: Vec<(usize, Vec<(u32, c64)>)> = Vec::new();
                for a in 0..m {
                    let Some(node) = e.nodes[a].filter(|&k| bus_of_state[k] == b) else { continue };
                    let slot = match at.iter().position(|(k, _)| *k == node) {
                        Some(i) => i,
                        None => {
                            at.push((node, Vec::new()));
                            at.len() - 1
                        }
                    };
                    for j in 0..m {
                        let (Some(col), y) = (e.nodes[j], e.y[a * m + j]) else { continue };
                        let c = &mut at[slot].1;
                        match c.iter_mut().find(|(k, _)| *k == col as u32) {
                            Some((_, v)) => *v += y,
                            None => c.push((col as u32, y)),
                        }
                    }
                }
                at.sort_by_key(|(k, _)| *k);
                rows[b].rows.extend(at.into_iter().map(|(_, coeffs)| Row { coeffs, towards }));
            }
        }
        let nominal = f.solve()?.v;
        let multipliers = multipliers(cfg);
        let mut snapshots = Vec::with_capacity(cfg.snapshots);
        let mut held = 0;
        for &m in &multipliers {
            let mut g = f.clone();
            g.set_load_multiplier(m)?;
            let v = match g.solve() {
                Ok(s) => s.v,
                // Where the controls hunt (IEEE 8500's below about 0.6 of
                // its load; OpenDSS exceeds its control iterations there
                // too), hold them at their nominal settings, as an operator
                // would lock them.
                Err(Error::NoConvergence { .. }) => {
                    held += 1;
                    let mut g = f.clone();
                    g.controls_off = true;
                    g.set_load_multiplier(m)?;
                    g.solve()?.v
                }
                Err(e) => return Err(e),
            };
            snapshots.push(Arc::new(v));
        }
        if held > 0 {
            tracing::info!(feeder = %f.name, held, of = multipliers.len(), "snapshots solved with controls held at their nominal settings");
        }
        let source_bus = f.source.nodes.iter().flatten().next().map_or(0, |&n| bus_of_state[n]);
        let mut g = Self {
            name: f.name.clone(),
            net,
            states: nodes,
            bus_of_state,
            vbase: vec![1.0; nodes],
            rows,
            max_rows: 0,
            snapshots,
            multipliers,
            // A line outage on a radial feeder islands what lies beyond it.
            outages: Vec::new(),
            source_bus,
            covered: Vec::new(),
            deployment: Vec::new(),
            source: Source::Feeder,
            outage_cache: Mutex::new(HashMap::new()),
        };
        g.scale(&nominal);
        Ok(g)
    }

    /// Per-unit scaling at the nominal snapshot: each state by its |V|, each
    /// current row by the largest nominal current of its bus's rows on the
    /// same link, so that readings are near 1 and the rows stay linear in z.
    fn scale(&mut self, v0: &[c64]) {
        const FLOOR: f64 = 1e-9;
        self.vbase = v0.iter().map(|v| if v.norm() > FLOOR { v.norm() } else { 1.0 }).collect();
        let vb = self.vbase.clone();
        let largest = self.rows.iter().flat_map(|r| &r.rows).map(|row| row_value(row, v0).norm()).fold(0.0, f64::max);
        for bus in &mut self.rows {
            let values: Vec<f64> = bus.rows.iter().map(|row| row_value(row, v0).norm()).collect();
            let towards: Vec<Option<usize>> = bus.rows.iter().map(|r| r.towards).collect();
            for row in &mut bus.rows {
                let base = match row.towards {
                    // A voltage reads its own state: z itself.
                    None => vb[row.coeffs[0].0 as usize],
                    // Rows of one link share a base, so its phases keep their ratios.
                    Some(t) => {
                        let b = (0..values.len())
                            .filter(|&j| towards[j] == Some(t))
                            .map(|j| values[j])
                            .fold(0.0, f64::max)
                            .max(1e-6 * largest);
                        if b > FLOOR { b } else { 1.0 }
                    }
                };
                for (s, c) in &mut row.coeffs {
                    *c *= vb[*s as usize] / base;
                }
            }
        }
    }

    /// The per-unit states of a voltage vector (the file's units).
    pub fn per_unit(&self, v: &[c64]) -> Vec<c64> {
        v.iter().zip(&self.vbase).map(|(v, b)| v / b).collect()
    }

    /// Node voltages of snapshot `t` with `outage` out, solved once and kept.
    pub fn voltages(&self, t: usize, outage: Option<usize>) -> Result<Arc<Vec<c64>>> {
        let Some(k) = outage else { return Ok(self.snapshots[t].clone()) };
        let mut cache = self.outage_cache.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(v) = cache.get(&(t, k)) {
            return Ok(v.clone());
        }
        let Source::Matpower(case) = &self.source else {
            return Err(Error::config("env.attack.line_outage", "outages are modelled on MATPOWER cases only"));
        };
        let v = Arc::new(solve_matpower(case, self.multipliers[t], Some(self.outages[k]))?);
        cache.insert((t, k), v.clone());
        Ok(v)
    }
}

fn row_value(row: &Row, v: &[c64]) -> c64 {
    row.coeffs.iter().map(|&(s, c)| c * v[s as usize]).sum()
}

/// The load multipliers of the snapshots: the synthetic profile's, at steps
/// spread evenly over its year (1460 steps apart for 24, so that the time of
/// day moves by 5 h from one to the next).
fn multipliers(cfg: &PowerConfig) -> Vec<f64> {
    let p = Profile::synthetic_load(cfg.profile_seed);
    (0..cfg.snapshots).map(|t| p.at(t * YEAR_STEPS / cfg.snapshots)).collect()
}

/// A MATPOWER case's bus voltages (pu) with its loads scaled by `m` and the
/// branches of `outage` (a bus pair, by index) out of service.
fn solve_matpower(case: &Case, m: f64, outage: Option<(usize, usize)>) -> Result<Vec<c64>> {
    let mut c = case.clone();
    for b in &mut c.buses {
        b.pd *= m;
        b.qd *= m;
    }
    if let Some((a, b)) = outage {
        let (ia, ib) = (c.buses[a].id, c.buses[b].id);
        for br in c.branches.iter_mut().filter(|br| (br.from, br.to) == (ia, ib) || (br.from, br.to) == (ib, ia)) {
            br.in_service = false;
        }
    }
    let y = Ybus::from_case(&c);
    Ok(pf::newton_raphson(&c, &y, pf::Options::default())?.phasors())
}

/// The covered region: the first ⌈c·n⌉ buses reached breadth-first from the
/// source, each bus's neighbours visited in a seeded order, then any bus
/// the search cannot reach.
fn cover(net: &Network, source: usize, coverage: f64, seed: u64) -> Vec<bool> {
    let n = net.len();
    let want = ((coverage * n as f64).ceil() as usize).clamp(1, n);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut seen = vec![false; n];
    let mut order = Vec::with_capacity(n);
    let mut queue = VecDeque::from([source]);
    seen[source] = true;
    while let Some(b) = queue.pop_front() {
        order.push(b);
        let mut next: Vec<usize> = net.adjacency[b].iter().copied().filter(|&j| !seen[j]).collect();
        next.shuffle(&mut rng);
        for j in next {
            seen[j] = true;
            queue.push_back(j);
        }
    }
    order.extend((0..n).filter(|&b| !seen[b]));
    let mut covered = vec![false; n];
    order.iter().take(want).for_each(|&b| covered[b] = true);
    covered
}

/// Links on a cycle (Tarjan's bridges, iteratively), smaller index first.
fn non_bridges(net: &Network) -> Vec<(usize, usize)> {
    let n = net.len();
    let (mut disc, mut low) = (vec![usize::MAX; n], vec![0; n]);
    let mut bridges = std::collections::HashSet::new();
    let mut time = 0;
    for root in 0..n {
        if disc[root] != usize::MAX {
            continue;
        }
        // (bus, parent, next neighbour index)
        let mut stack = vec![(root, usize::MAX, 0usize)];
        disc[root] = time;
        low[root] = time;
        time += 1;
        while let Some(&mut (b, parent, ref mut i)) = stack.last_mut() {
            if let Some(&j) = net.adjacency[b].get(*i) {
                *i += 1;
                if j == parent {
                    continue;
                }
                if disc[j] == usize::MAX {
                    disc[j] = time;
                    low[j] = time;
                    time += 1;
                    stack.push((j, b, 0));
                } else {
                    low[b] = low[b].min(disc[j]);
                }
            } else {
                stack.pop();
                if parent != usize::MAX {
                    low[parent] = low[parent].min(low[b]);
                    if low[b] > disc[parent] {
                        bridges.insert((parent.min(b), parent.max(b)));
                    }
                }
            }
        }
    }
    let mut out: Vec<(usize, usize)> = (0..n)
        .flat_map(|a| net.adjacency[a].iter().filter(move |&&b| a < b).map(move |&b| (a, b)))
        .filter(|l| !bridges.contains(l))
        .collect();
    out.sort_unstable();
    out
}
