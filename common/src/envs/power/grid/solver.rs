//! How one instance solves the network under an episode's loads: a feeder's
//! solves start from a settled point per load level, and its controls move.

use super::*;

/// Where a feeder's solves start: per load level (the net load over the
/// rated loads, in steps of [`LEVEL_STEP`]), the flow at that uniform
/// loading with the controls settled from the nominal settings. An
/// episode's controls then start where they had settled at its level, as
/// a feeder's controls stand when the load comes to it, and need a step or
/// two, not IEEE 8500's twelve from the nominal settings. Each entry
/// depends on nothing but its level, so it is the same whenever and on
/// whichever instance it is first made; made on first use, shared.
pub(super) struct Starts {
    /// Each load group's rated |S|, negative for an injection, the level's
    /// weights, and whether the load multiplier scales it.
    weights: Vec<(f64, bool)>,
    /// Groups from here on are the added PV, left out of a level's start.
    pv_from: usize,
    by_level: Mutex<std::collections::BTreeMap<u32, Arc<Start>>>,
}

/// A settled operating point: voltages and control positions.
pub(super) struct Start {
    v: Vec<c64>,
    controls: ControlState,
}

/// The load levels' spacing in [`Starts`].
pub const LEVEL_STEP: f64 = 0.05;

/// Control iterations a level's start may take to settle (the episode's
/// own solve keeps the file's `MaxControlIter`).
pub(super) const SETTLE_ITERATIONS: usize = 200;

impl Starts {
    pub(super) fn new(loads: &[LoadGroup], pv_from: usize) -> Self {
        let weights = loads.iter().map(|l| (l.size, l.scaled)).collect();
        Self { weights, pv_from, by_level: Mutex::default() }
    }

    /// The level of loads at multiplier `m` with per-group `factors`, in
    /// steps of [`LEVEL_STEP`]: what the loads draw less what injections
    /// give, over the rated loads.
    pub(super) fn level(&self, m: f64, factors: &[f64]) -> u32 {
        let rated: f64 = self.weights.iter().map(|&(w, _)| w.max(0.0)).sum();
        let net: f64 =
            self.weights.iter().zip(factors).map(|(&(w, scaled), f)| w * f * if scaled { m } else { 1.0 }).sum();
        (net / rated.max(f64::MIN_POSITIVE) / LEVEL_STEP).round().clamp(0.0, 1e4) as u32
    }

    /// The start for loads at multiplier `m` with per-group `factors`.
    fn at(&self, base: &Feeder, m: f64, factors: &[f64]) -> Result<Arc<Start>> {
        let key = self.level(m, factors);
        if let Some(s) = self.by_level.lock().unwrap_or_else(|p| p.into_inner()).get(&key) {
            return Ok(s.clone());
        }
        let mut f = base.clone();
        f.max_control_iterations = SETTLE_ITERATIONS;
        f.set_load_multiplier(f64::from(key) * LEVEL_STEP)?;
        let uniform: Vec<f64> = (0..self.weights.len()).map(|g| if g < self.pv_from { 1.0 } else { 0.0 }).collect();
        f.set_load_factors(&uniform)?;
        let start = match f.solve() {
            Ok(s) => Start { v: s.v, controls: f.control_state() },
            // Controls that never settle there: the nominal point stands.
            Err(crate::grid::Error::NoConvergence { .. }) => {
                Start { v: base.warm_start().map(<[c64]>::to_vec).unwrap_or_default(), controls: base.control_state() }
            }
            Err(e) => return Err(e.into()),
        };
        // Another instance may have made the same (bit-identical) start meanwhile.
        Ok(self.by_level.lock().unwrap_or_else(|p| p.into_inner()).entry(key).or_insert(Arc::new(start)).clone())
    }
}

/// The PMU rows of the buses at regulators whose taps the controls moved.
pub type MovedRows = Arc<Vec<(usize, BusRows)>>;

/// One instance's copy of the feeder, whose controls move as it solves.
#[derive(Clone, Default)]
pub struct Solver {
    feeder: Option<Feeder>,
    /// Solves whose controls did not settle, and were held (see [`Solver::solve`]).
    pub held: u64,
    /// Whether the controls act ([`PowerConfig::controls`]).
    controls: bool,
    /// The PMU rows the last solve's controls gave, and those controls
    /// (the elements' admittances depend on nothing else): a drift step's
    /// taps mostly stand, and rebuilding the rows cost IEEE 123 a sixth of
    /// its step.
    rows_for: Option<(ControlState, MovedRows)>,
}

impl std::fmt::Debug for Solver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Solver").field("held", &self.held).finish_non_exhaustive()
    }
}

/// A solved episode: node voltages (the file's units), where the
/// controls moved a regulator's taps the PMU rows of the buses at it, and
/// where the controls settled (`None` on a MATPOWER case, or with the
/// controls held).
#[derive(Clone, Debug, Default)]
pub struct Solved {
    pub v: Vec<c64>,
    pub rows: MovedRows,
    pub controls: Option<ControlState>,
}

impl Solver {
    /// The network under `loads` with `outage` out, solved with controls.
    /// They start from `from` where given (a drift step: where the last
    /// step left them, as a feeder's regulators stand from one quarter
    /// hour to the next), else from where they settle at the loads' level
    /// ([`Starts`]). Either way the result depends on nothing but the
    /// arguments: the same bits on every instance and after a resume.
    /// Where the controls still do not settle within the file's control
    /// iterations, they are held where they started, as an operator would
    /// lock them, and [`Solver::held`] counts it.
    pub fn solve(
        &mut self,
        grid: &Grid,
        loads: &Loads,
        outage: Option<usize>,
        from: Option<&ControlState>,
    ) -> Result<Solved> {
        let m = grid.profile.at(loads.time);
        match (grid.case.as_feeder(), &grid.starts) {
            (Some(base), Some(starts)) => {
                let factors = grid.load_factors(loads);
                let start = starts.at(base, m, &factors)?;
                // Held controls stay at their nominal settings, as `controls = false` says.
                let nominal;
                let controls = match from {
                    _ if !self.controls => {
                        nominal = base.control_state();
                        &nominal
                    }
                    Some(c) => c,
                    None => &start.controls,
                };
                let v0 = &start.v;
                let f = self.feeder.get_or_insert_with(|| base.clone());
                f.controls_off = !self.controls;
                f.set_control_state(controls)?;
                f.set_load_multiplier(m)?;
                f.set_load_factors(&factors)?;
                f.set_warm_start(Some(v0.clone()))?;
                let solved = match f.solve() {
                    Ok(s) => s,
                    Err(crate::grid::Error::NoConvergence { .. }) if self.controls => {
                        self.held += 1;
                        f.controls_off = true;
                        f.set_control_state(controls)?;
                        f.set_warm_start(Some(v0.clone()))?;
                        f.solve()?
                    }
                    Err(e) => return Err(e.into()),
                };
                let settled = f.control_state();
                let rows = match &self.rows_for {
                    Some((at, rows)) if *at == settled => rows.clone(),
                    _ => {
                        // The PMU rows across a regulator whose taps differ from
                        // the nominal get its admittance as it stands.
                        let buses = f.buses_changed_from(base);
                        let rows: Vec<_> =
                            buses.into_iter().map(|b| (b, grid.rescaled(b, &measure::pmu_rows_at(f, b)))).collect();
                        let rows = Arc::new(rows);
                        self.rows_for = Some((settled.clone(), rows.clone()));
                        rows
                    }
                };
                Ok(Solved { v: solved.v, rows, controls: self.controls.then_some(settled) })
            }
            _ => {
                let out = outage.map(|k| grid.outages[k]);
                let v = grid.case.solve_scaled(m, Some(&loads.factors), out)?;
                Ok(Solved { v, ..Solved::default() })
            }
        }
    }
}

impl Grid {
    /// Bus `b`'s rows with the coefficients of `pmu` (the same readings on
    /// different admittances), in the grid's per unit.
    fn rescaled(&self, b: usize, pmu: &[PmuRow]) -> BusRows {
        let mut out = self.rows[b].clone();
        for (row, p) in out.rows.iter_mut().zip(pmu) {
            row.coeffs = p.coeffs.iter().map(|&(s, c)| (s as u32, c * self.vbase[s] / row.base)).collect();
        }
        out
    }

    /// A solver of this network for one environment instance.
    pub fn solver(&self, controls: bool) -> Solver {
        Solver { controls, ..Solver::default() }
    }
}
