//! What the power environment knows of its network, built once per case and
//! shared by every instance: the topology, the PMU measurement model in per
//! unit (from [`crate::grid::measure`], the model checked against OpenDSS),
//! the load profile, the covered region and the nominal sensor deployment;
//! and how one instance solves the network under an episode's loads.

use std::path::Path;
use std::sync::{Arc, Mutex, Weak};

use faer::c64;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

mod solver;

use super::config::PowerConfig;
use crate::grid::case::{LoadGroup, PowerCase};
use crate::grid::feeder::Feeder;
use crate::grid::feeder::control::ControlState;
use crate::grid::kron::Reduction;
use crate::grid::measure::{self, PmuRow, Quantity};
use crate::grid::profile::Profile;
use crate::grid::{Network, place};
use crate::{Error, Result};
use solver::Starts;
pub use solver::{LEVEL_STEP, MovedRows, Solved, Solver};

/// One complex PMU reading as a linear function of the per-unit node
/// voltages z: Σ coeff·z over `coeffs`, a [`PmuRow`] in per unit.
#[derive(Clone, Debug)]
pub struct Row {
    pub coeffs: Vec<(u32, c64)>,
    /// A current row's far bus (the link it flows on); `None` for a voltage.
    pub towards: Option<usize>,
    /// The reading in the file's units (V, A; per unit for MATPOWER) is
    /// the per-unit one times `base`.
    pub base: f64,
    /// The feeder node it reads (a voltage) or the current leaves from.
    pub node: Option<usize>,
    /// The branch or element a current flows into.
    pub branch: Option<usize>,
    /// A current into a transformer whose taps the controls move. IMSM's g
    /// keeps the nominal taps, and one step of 0.625% across a regulator's
    /// low impedance moves such a reading by up to 10⁴ times its base
    /// (IEEE 123's 25–25r), so g leaves these rows out while the controls act.
    pub tapped: bool,
}

/// What a PMU at a bus reads: first its voltage rows, then its current rows.
#[derive(Clone, Debug, Default)]
pub struct BusRows {
    pub rows: Vec<Row>,
    pub voltages: usize,
}

impl BusRows {
    /// How many rows a slot `width` rows wide shows from these: the
    /// voltages, and with `full` the currents after them, in order.
    pub fn shown(&self, full: bool, width: usize) -> usize {
        (if full { self.rows.len() } else { self.voltages }).min(width)
    }
}

/// IMSM's latent: the per-unit voltages of the states a Kron reduction
/// keeps (every bus of a MATPOWER case), and each bus's rows over them.
/// A feeder's eliminated nodes carry no injection, so their voltages are
/// a fixed linear map E of the kept ones at any loading, and the rows
/// over the latent, H·E, give the same readings as H over every node.
#[derive(Clone, Debug, Default)]
pub struct Latent {
    /// The grid states kept, ascending: latent state `i` is `kept[i]`.
    pub kept: Vec<usize>,
    /// [`Grid::rows`] with coefficients over the latent states.
    pub rows: Vec<BusRows>,
}

impl Latent {
    /// H·E in the grid's per unit: an eliminated state e, z_e = V_e / b_e =
    /// Σ E_ek·(b_k / b_e)·z_k over the kept states k.
    fn kron(rows: &[BusRows], r: &Reduction, vbase: &[f64]) -> Self {
        let mut through: Vec<Vec<(u32, c64)>> = vec![Vec::new(); r.position.len()];
        for (p, &k) in r.kept.iter().enumerate() {
            through[k] = vec![(p as u32, c64::new(1.0, 0.0))];
        }
        for (e, coeffs) in &r.rebuild {
            through[*e] = coeffs.iter().map(|&(p, c)| (p as u32, c * (vbase[r.kept[p]] / vbase[*e]))).collect();
        }
        let rows = rows
            .iter()
            .map(|bus| {
                let mut out = bus.clone();
                for row in &mut out.rows {
                    let mut acc: std::collections::BTreeMap<u32, c64> = std::collections::BTreeMap::new();
                    for &(s, c) in &row.coeffs {
                        for &(p, e) in &through[s as usize] {
                            *acc.entry(p).or_default() += c * e;
                        }
                    }
                    row.coeffs = acc.into_iter().collect();
                }
                out
            })
            .collect();
        Self { kept: r.kept.clone(), rows }
    }

    /// The complex dimension.
    pub fn len(&self) -> usize {
        self.kept.len()
    }

    pub fn is_empty(&self) -> bool {
        self.kept.is_empty()
    }

    /// The latent of per-unit grid states.
    pub fn of(&self, z: &[c64]) -> Vec<c64> {
        self.kept.iter().map(|&k| z[k]).collect()
    }
}

/// Loads that follow their own yearly shapes.
#[derive(Clone, Debug)]
pub struct Shapes {
    /// The feeder's `LoadShape`s ([`PowerCase::shapes`]).
    pub profiles: Arc<Vec<(String, Profile)>>,
    /// Each of [`Grid::load_names`]' shape, an index into `profiles`.
    pub of: Vec<Option<usize>>,
}

/// An episode's loads: a time on the profile and a factor per load.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Loads {
    /// A step of the profile (15 minutes each).
    pub time: usize,
    /// One per [`Grid::load_names`], on P and Q, on top of the profile's multiplier.
    pub factors: Vec<f64>,
}

pub struct Grid {
    pub name: String,
    pub net: Network,
    /// Complex states: a MATPOWER bus, or a feeder node (one phase of a bus).
    pub states: usize,
    pub bus_of_state: Vec<usize>,
    /// |V| of each state at the nominal solution: z = V / vbase.
    pub vbase: Vec<f64>,
    pub rows: Vec<BusRows>,
    /// IMSM's latent and the same rows over it.
    pub latent: Latent,
    /// The most readings any bus's PMU has (the observation shows at most
    /// [`PowerConfig::slot_rows`] of them).
    pub max_rows: usize,
    /// Node voltages (the file's units) at nominal load: every solve starts here.
    pub nominal: Vec<c64>,
    /// The load multiplier over the year (all ones under `shapes`).
    pub profile: Profile,
    /// The feeder's own yearly shapes, where each of its loads names one
    /// (`yearly=`, EPRI's ckt7 and ckt24) and `profile` is empty: each load
    /// then follows its own shape, and this is each load's shape.
    pub shapes: Option<Shapes>,
    /// The loads that get factors: a feeder's `load.name`s, or a MATPOWER
    /// case's buses with demand (by bus number).
    pub load_names: Vec<String>,
    /// PV systems added at some of a feeder's loads ([`PowerConfig::pv_share`]).
    pub pv: Option<Pv>,
    /// `bus.phase` of each feeder node, and each branch's (element's) name.
    pub node_names: Vec<String>,
    pub branch_names: Vec<String>,
    /// Links whose loss leaves the network connected (candidate outages).
    pub outages: Vec<(usize, usize)>,
    pub source_bus: usize,
    /// Buses inside the operator's system basis.
    pub covered: Vec<bool>,
    /// The nominal deployment: a minimum PMU placement without zero injection.
    pub deployment: Vec<usize>,
    /// The network model the power flow runs on; a feeder at its nominal
    /// solution, its controls at their settings there.
    case: PowerCase,
    /// A feeder's solve starts by load level; `None` for a MATPOWER case.
    starts: Option<Starts>,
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
        "{}|{:?}|{}|{}|{}|{}|{}|{}|{}|{}",
        cfg.case_path().display(),
        cfg.sensors,
        cfg.coverage,
        cfg.coverage_seed,
        cfg.profile,
        cfg.profile_seed,
        cfg.zero_injection,
        cfg.pv_share,
        cfg.pv_size,
        cfg.pv_seed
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
        let profile = match cfg.profile.as_str() {
            "" | "synthetic" => Profile::synthetic_load(cfg.profile_seed),
            file => Profile::from_csv(Path::new(file))?,
        };
        let mut g = match ext.as_deref() {
            Some("m") if cfg.pv_share > 0.0 => {
                return Err(Error::config("env.pv_share", "PV is modelled on OpenDSS feeders only".to_string()));
            }
            Some("m" | "dss") => Self::from_case(&path, profile, cfg)?,
            _ => {
                return Err(Error::config(
                    "env.case",
                    format!("`{}`: expected ieee123, ieee8500, or a path ending in .m or .dss", cfg.case),
                ));
            }
        };
        g.covered = g.net.region_from(g.source_bus, cfg.coverage, cfg.coverage_seed);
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

    /// With `cfg.profile` empty, a feeder's loads that all name a yearly shape follow them.
    fn from_case(path: &Path, mut profile: Profile, cfg: &PowerConfig) -> Result<Self> {
        let own_shapes = cfg.profile.is_empty();
        let mut case = PowerCase::load(path)?;
        let groups = case.loads();
        let shaped = groups.iter().filter(|l| l.is_load() && l.yearly.is_some()).count();
        let loads = groups.iter().filter(|l| l.is_load()).count();
        let shapes = (own_shapes && shaped > 0 && shaped == loads).then(|| {
            profile = Profile { step_minutes: 15.0, values: vec![1.0; crate::grid::profile::YEAR_STEPS] };
            Shapes { profiles: case.shapes(), of: groups.iter().map(|l| l.yearly).collect() }
        });
        if own_shapes && shaped > 0 && shaped < loads {
            tracing::warn!(
                feeder = %path.display(),
                "{shaped} of {loads} loads name a yearly shape: every load follows the synthetic profile instead"
            );
        }
        let load_names: Vec<String> = groups.iter().map(|l| l.name.clone()).collect();
        let real = load_names.len();
        let pv = add_pv(&mut case, &groups, cfg)?;
        if let Some(pv) = &pv {
            // The nominal state is the profile's first step, the PV's too.
            let mut factors = vec![1.0; real];
            factors.resize(real + pv.systems.len(), pv.irradiance.at(0));
            case.set_load_factors(&factors)?;
        }
        let net = case.network();
        let states = case.states();
        // A feeder's nominal solve leaves the controls at their settings
        // there, where every episode's solve starts, and the rows and the
        // Kron reduction take the admittances at those settings.
        let nominal = case.solve_nominal()?;
        let mut rows = bus_rows(&case.pmu_rows(), |b, k| case.far_bus(b, k));
        let tapped = case.regulated_branches();
        for row in rows.iter_mut().flat_map(|b| &mut b.rows) {
            row.tapped = row.branch.is_some_and(|k| tapped[k]);
        }
        let reduction = case.reduction()?;
        let starts = case.as_feeder().map(|_| Starts::new(&case.loads(), real));
        let mut g = Self {
            name: case.name().to_string(),
            net,
            states,
            bus_of_state: case.bus_of_state(),
            vbase: vec![1.0; states],
            rows,
            latent: Latent::default(),
            max_rows: 0,
            nominal: nominal.clone(),
            profile,
            shapes,
            load_names,
            pv,
            node_names: case.state_names(),
            branch_names: case.branch_names(),
            outages: case.outage_candidates(),
            source_bus: case.source_bus(),
            covered: Vec::new(),
            deployment: Vec::new(),
            case,
            starts,
        };
        g.scale(&nominal);
        g.latent = match reduction {
            Some(r) => Latent::kron(&g.rows, &r, &g.vbase),
            // A transmission case's buses are its state already (IEEE 14: 14).
            None => Latent { kept: (0..states).collect(), rows: g.rows.clone() },
        };
        Ok(g)
    }

    /// Per-unit scaling at the nominal solution: each state by its |V|, each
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
                row.base = base;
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

    /// Each load's multiplier beyond the profile's at `loads.time`: its
    /// factor, times its own shape's value then where loads follow shapes.
    pub fn load_factors<'a>(&self, loads: &'a Loads) -> std::borrow::Cow<'a, [f64]> {
        let mut factors = match &self.shapes {
            None => std::borrow::Cow::Borrowed(&loads.factors[..]),
            Some(Shapes { profiles, of }) => std::borrow::Cow::Owned(
                loads.factors.iter().zip(of).map(|(&f, s)| s.map_or(f, |s| f * profiles[s].1.at(loads.time))).collect(),
            ),
        };
        if let Some(pv) = &self.pv {
            let sun = pv.irradiance.at(loads.time);
            factors.to_mut().extend(std::iter::repeat_n(sun, pv.systems.len()));
        }
        factors
    }
    /// The uniform load multiplier a feeder's solve under `loads` starts
    /// its controls from ([`Starts`]); `None` for a MATPOWER case.
    pub fn start_level(&self, loads: &Loads) -> Option<f64> {
        let starts = self.starts.as_ref()?;
        Some(f64::from(starts.level(self.profile.at(loads.time), &self.load_factors(loads))) * LEVEL_STEP)
    }

    /// The nominal loads: the profile's first step, every factor 1.
    pub fn nominal_loads(&self) -> Loads {
        Loads { time: 0, factors: vec![1.0; self.load_names.len()] }
    }

    /// An episode's loads: a uniform time of the profile, and per load an
    /// independent lognormal factor of mean 1 and log-σ `sigma`.
    pub fn draw_loads(&self, rng: &mut ChaCha8Rng, sigma: f64) -> Loads {
        let time = rng.random_range(0..self.profile.values.len());
        let factors = (0..self.load_names.len()).map(|_| lognormal(rng.sample(StandardNormal), sigma)).collect();
        Loads { time, factors }
    }

    /// One 15-minute step of drift: the profile's next step, and each
    /// factor's log an AR(1) process, ρ = [`DRIFT_RHO`], that keeps its
    /// stationary law (the one [`Grid::draw_loads`] draws from).
    pub fn drift(&self, loads: &Loads, rng: &mut ChaCha8Rng, sigma: f64) -> Loads {
        let time = (loads.time + 1) % self.profile.values.len();
        let innovation = (1.0 - DRIFT_RHO * DRIFT_RHO).sqrt();
        let factors = loads
            .factors
            .iter()
            .map(|&f| {
                let x = if sigma > 0.0 { (f.ln() + sigma * sigma / 2.0) / sigma } else { 0.0 };
                let n: f64 = rng.sample(StandardNormal);
                lognormal(DRIFT_RHO * x + innovation * n, sigma)
            })
            .collect();
        Loads { time, factors }
    }
}

/// PV systems at some of a feeder's loads, all under one irradiance.
#[derive(Clone, Debug)]
pub struct Pv {
    /// The load each stands at, and its rating at full sun, kW.
    pub systems: Vec<(String, f64)>,
    /// Full sun is 1 (see [`Profile::synthetic_pv`]).
    pub irradiance: Profile,
}

/// Adds [`PowerConfig::pv_share`] of the feeder's loads a PV system each,
/// `pv_size` kW per kW of the load's rated P, chosen by `pv_seed`.
fn add_pv(case: &mut PowerCase, groups: &[LoadGroup], cfg: &PowerConfig) -> Result<Option<Pv>> {
    if cfg.pv_share <= 0.0 {
        return Ok(None);
    }
    let loads: Vec<usize> = (0..groups.len()).filter(|&k| groups[k].is_load()).collect();
    let count = (cfg.pv_share * loads.len() as f64).round() as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.pv_seed);
    let mut chosen = rand::seq::index::sample(&mut rng, loads.len(), count).into_vec();
    chosen.sort_unstable();
    let mut systems = Vec::with_capacity(count);
    for k in chosen {
        let name = groups[loads[k]].name.clone();
        let kw = cfg.pv_size * groups[loads[k]].p / 1e3;
        let load = name.trim_start_matches("load.");
        case.add_pv(loads[k], &format!("pv_{load}"), kw)?;
        systems.push((name, kw));
    }
    Ok(Some(Pv { systems, irradiance: Profile::synthetic_pv(cfg.pv_seed) }))
}

/// The correlation of a load factor's log from one 15-minute step to the next.
pub const DRIFT_RHO: f64 = 0.95;

/// exp(σx − σ²/2): a lognormal factor of mean 1 from a standard normal x.
fn lognormal(x: f64, sigma: f64) -> f64 {
    (sigma * x - sigma * sigma / 2.0).exp()
}

/// Per-bus rows from [`PmuRow`]s, voltages first; `other(b, k)` is the far
/// bus of branch `k` from `b`. Coefficients stay in the file's units until
/// [`Grid::scale`].
fn bus_rows(pmu: &[Vec<PmuRow>], other: impl Fn(usize, usize) -> usize) -> Vec<BusRows> {
    pmu.iter()
        .enumerate()
        .map(|(b, rows)| {
            let voltages = rows.iter().filter(|r| r.quantity == Quantity::Voltage).count();
            let rows = rows
                .iter()
                .map(|r| Row {
                    coeffs: r.coeffs.iter().map(|&(s, c)| (s as u32, c)).collect(),
                    towards: r.branch.map(|k| other(b, k)),
                    base: 1.0,
                    node: r.node,
                    branch: r.branch,
                    tapped: false,
                })
                .collect();
            BusRows { rows, voltages }
        })
        .collect()
}

fn row_value(row: &Row, v: &[c64]) -> c64 {
    row.coeffs.iter().map(|&(s, c)| c * v[s as usize]).sum()
}
