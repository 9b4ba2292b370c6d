//! One facade over a MATPOWER case and an OpenDSS feeder: what a study of
//! either needs, without reaching into the models. The network and its
//! states, the loads a study scales, the PMU measurement model, the Kron
//! reduction, and the solves: a MATPOWER case under scaled loads and a line
//! outage; a feeder's stateful flow with its controls ([`PowerCase::feeder`]).

use std::path::Path;
use std::sync::Arc;

use faer::c64;

use crate::feeder::Feeder;
use crate::kron::Reduction;
use crate::matpower::ybus::Ybus;
use crate::matpower::{BusKind, Case, pf};
use crate::measure::{self, PmuRow};
use crate::profile::Profile;
use crate::{Error, Network, Result};

/// A MATPOWER case or an OpenDSS feeder.
#[derive(Clone, Debug)]
pub struct PowerCase {
    model: Model,
}

#[derive(Clone, Debug)]
enum Model {
    Matpower {
        case: Box<Case>,
        ybus: Ybus,
        /// Buses with demand, the case's scalable loads.
        load_buses: Vec<usize>,
    },
    Feeder(Box<Feeder>),
}

/// A load the study can scale: a MATPOWER bus with demand, or a feeder's
/// load, generator or PV system.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadGroup {
    /// A MATPOWER bus number, or the feeder's `class.name` (`load.l1`).
    pub name: String,
    /// Rated real power, W (MATPOWER: MW), negative for an injection.
    pub p: f64,
    /// Rated |S| (VA; MATPOWER: MVA), negative where the group injects.
    pub size: f64,
    /// Whether the load multiplier scales it (OpenDSS's `status=fixed` is not).
    pub scaled: bool,
    /// Its `yearly=` shape, an index into [`PowerCase::shapes`].
    pub yearly: Option<usize>,
}

impl LoadGroup {
    /// A load proper: not a generator or PV system.
    pub fn is_load(&self) -> bool {
        !self.name.contains('.') || self.name.starts_with("load.")
    }
}

impl PowerCase {
    /// A `.m` MATPOWER case or a `.dss` OpenDSS script.
    pub fn load(path: &Path) -> Result<Self> {
        match path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
            Some("m") => Ok(Self::matpower(Case::load(path)?)),
            Some("dss") => Ok(Self::feeder(Feeder::load(path)?)),
            _ => Err(Error::invalid("case", format!("`{}`: expected a path ending in .m or .dss", path.display()))),
        }
    }

    pub fn matpower(case: Case) -> Self {
        let ybus = Ybus::from_case(&case);
        let load_buses =
            (0..case.buses.len()).filter(|&b| case.buses[b].pd != 0.0 || case.buses[b].qd != 0.0).collect();
        Self { model: Model::Matpower { case: Box::new(case), ybus, load_buses } }
    }

    pub fn feeder(feeder: Feeder) -> Self {
        Self { model: Model::Feeder(Box::new(feeder)) }
    }

    pub fn name(&self) -> &str {
        match &self.model {
            Model::Matpower { case, .. } => &case.name,
            Model::Feeder(f) => &f.name,
        }
    }

    /// The feeder, for its stateful flow (warm starts, controls); `None` for a MATPOWER case.
    pub fn as_feeder(&self) -> Option<&Feeder> {
        match &self.model {
            Model::Feeder(f) => Some(f),
            Model::Matpower { .. } => None,
        }
    }

    pub fn network(&self) -> Network {
        match &self.model {
            Model::Matpower { case, .. } => Network::from_matpower(case),
            Model::Feeder(f) => Network::from_feeder(f),
        }
    }

    /// The complex states: a MATPOWER bus, or a feeder node (one phase of a bus).
    pub fn states(&self) -> usize {
        match &self.model {
            Model::Matpower { case, .. } => case.buses.len(),
            Model::Feeder(f) => f.nodes.len(),
        }
    }

    /// Each state's bus.
    pub fn bus_of_state(&self) -> Vec<usize> {
        match &self.model {
            Model::Matpower { case, .. } => (0..case.buses.len()).collect(),
            Model::Feeder(f) => f.nodes.iter().map(|&(b, _)| b).collect(),
        }
    }

    /// A MATPOWER bus number, or a feeder node's `bus.phase`.
    pub fn state_names(&self) -> Vec<String> {
        match &self.model {
            Model::Matpower { case, .. } => case.buses.iter().map(|b| b.id.to_string()).collect(),
            Model::Feeder(f) => (0..f.nodes.len()).map(|n| f.node_name(n)).collect(),
        }
    }

    /// `from-to` bus numbers of a MATPOWER branch, or a feeder element's `class.name`.
    pub fn branch_names(&self) -> Vec<String> {
        match &self.model {
            Model::Matpower { case, ybus, .. } => {
                ybus.branches.iter().map(|b| format!("{}-{}", case.buses[b.from].id, case.buses[b.to].id)).collect()
            }
            Model::Feeder(f) => f.elements.iter().map(|e| e.name.clone()).collect(),
        }
    }

    /// The bus the system is fed from: the reference bus, or the feeder's source.
    pub fn source_bus(&self) -> usize {
        match &self.model {
            Model::Matpower { case, .. } => case.buses.iter().position(|b| b.kind == BusKind::Ref).unwrap_or(0),
            Model::Feeder(f) => f.source.nodes.iter().flatten().next().map_or(0, |&n| f.nodes[n].0),
        }
    }

    /// Links whose outage a study may take: those on cycles of a meshed
    /// case. None on a feeder, where a line outage islands what lies beyond it.
    pub fn outage_candidates(&self) -> Vec<(usize, usize)> {
        match &self.model {
            Model::Matpower { .. } => self.network().cycle_links(),
            Model::Feeder(_) => Vec::new(),
        }
    }

    /// The loads a study scales, in file order.
    pub fn loads(&self) -> Vec<LoadGroup> {
        match &self.model {
            Model::Matpower { case, load_buses, .. } => load_buses
                .iter()
                .map(|&b| {
                    let bus = &case.buses[b];
                    let size = bus.pd.hypot(bus.qd);
                    LoadGroup {
                        name: bus.id.to_string(),
                        p: bus.pd,
                        size: if bus.pd < 0.0 { -size } else { size },
                        scaled: true,
                        yearly: None,
                    }
                })
                .collect(),
            Model::Feeder(f) => f
                .load_groups
                .iter()
                .zip(&f.yearly)
                .map(|((name, range), &yearly)| {
                    let branches = &f.loads[range.clone()];
                    let p: f64 = branches.iter().map(|l| l.s.re).sum();
                    let size: f64 = branches.iter().map(|l| l.s.norm()).sum();
                    LoadGroup {
                        name: name.clone(),
                        p,
                        size: if p < 0.0 { -size } else { size },
                        scaled: branches.first().is_some_and(|l| l.scaled),
                        yearly,
                    }
                })
                .collect(),
        }
    }

    /// The feeder's `LoadShape`s that [`LoadGroup::yearly`] points into; none on a MATPOWER case.
    pub fn shapes(&self) -> Arc<Vec<(String, Profile)>> {
        match &self.model {
            Model::Matpower { .. } => Arc::default(),
            Model::Feeder(f) => f.shapes.clone(),
        }
    }

    /// Adds a PV system of `kw` at full sun beside load group `group` (feeders only).
    pub fn add_pv(&mut self, group: usize, name: &str, kw: f64) -> Result<usize> {
        match &mut self.model {
            Model::Feeder(f) => f.add_pv(group, name, kw),
            Model::Matpower { .. } => Err(Error::invalid("pv", "PV is modelled on OpenDSS feeders only")),
        }
    }

    /// Each load group's multiplier beyond the global one (feeders only).
    pub fn set_load_factors(&mut self, factors: &[f64]) -> Result<()> {
        match &mut self.model {
            Model::Feeder(f) => f.set_load_factors(factors),
            Model::Matpower { .. } => Err(Error::invalid("load factors", "set per solve on a MATPOWER case")),
        }
    }

    /// Each bus's PMU rows: its voltages, then the currents on its branches.
    pub fn pmu_rows(&self) -> Vec<Vec<PmuRow>> {
        match &self.model {
            Model::Matpower { case, ybus, .. } => (0..case.buses.len()).map(|b| measure::pmu_rows(ybus, b)).collect(),
            Model::Feeder(f) => measure::feeder_pmu_rows(f),
        }
    }

    /// The bus at the far end of branch `k` from bus `b` (`b` for a shunt).
    pub fn far_bus(&self, b: usize, k: usize) -> usize {
        match &self.model {
            Model::Matpower { ybus, .. } => {
                let br = &ybus.branches[k];
                if br.from == b { br.to } else { br.from }
            }
            Model::Feeder(f) => f.elements[k].buses.iter().copied().find(|&o| o != b).unwrap_or(b),
        }
    }

    /// Per branch: whether a regulator moves its taps.
    pub fn regulated_branches(&self) -> Vec<bool> {
        match &self.model {
            Model::Matpower { ybus, .. } => vec![false; ybus.branches.len()],
            Model::Feeder(f) => {
                let mut tapped = vec![false; f.elements.len()];
                f.regulators.iter().for_each(|r| tapped[f.transformers[r.transformer].element] = true);
                tapped
            }
        }
    }

    /// A feeder's Kron reduction to the nodes that carry injections; `None`
    /// for a MATPOWER case, whose buses are its state already.
    pub fn reduction(&self) -> Result<Option<Reduction>> {
        match &self.model {
            Model::Matpower { .. } => Ok(None),
            Model::Feeder(f) => Reduction::new(f).map(Some),
        }
    }

    /// The nominal solution, in the file's units. A feeder's controls settle
    /// there and stay: its later solves start from these settings.
    pub fn solve_nominal(&mut self) -> Result<Vec<c64>> {
        match &mut self.model {
            Model::Matpower { .. } => self.solve_scaled(1.0, None, None),
            Model::Feeder(f) => Ok(f.solve()?.v),
        }
    }

    /// A MATPOWER case's bus voltages (pu) with every load scaled by `m`,
    /// each by its factor too, and the branches between the buses of
    /// `outage` (by index) out. A feeder's flow is stateful: see [`PowerCase::as_feeder`].
    pub fn solve_scaled(&self, m: f64, factors: Option<&[f64]>, outage: Option<(usize, usize)>) -> Result<Vec<c64>> {
        let Model::Matpower { case, ybus, load_buses } = &self.model else {
            return Err(Error::invalid("solve", "a feeder solves through its own flow (PowerCase::as_feeder)"));
        };
        let mut c = (**case).clone();
        for (i, &b) in load_buses.iter().enumerate() {
            let f = m * factors.map_or(1.0, |f| f[i]);
            c.buses[b].pd *= f;
            c.buses[b].qd *= f;
        }
        let rebuilt;
        let y = match outage {
            None => ybus,
            Some((a, b)) => {
                let (ia, ib) = (c.buses[a].id, c.buses[b].id);
                for br in
                    c.branches.iter_mut().filter(|br| (br.from, br.to) == (ia, ib) || (br.from, br.to) == (ib, ia))
                {
                    br.in_service = false;
                }
                rebuilt = Ybus::from_case(&c);
                &rebuilt
            }
        };
        Ok(pf::newton_raphson(&c, y, pf::Options::default())?.phasors())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(rel: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data").join(rel)
    }

    /// The facade reports what the models hold, counted a second way.
    #[test]
    fn a_case_and_a_feeder_show_their_sizes_loads_and_source() {
        let case = PowerCase::load(&data("matpower/case14.m")).unwrap();
        assert_eq!((case.states(), case.network().len()), (14, 14));
        // IEEE 14 has demand at 11 buses, 20 branches of which 19 lie on cycles (bus 8 hangs on one).
        assert_eq!(case.loads().len(), 11);
        assert_eq!(case.branch_names().len(), 20);
        assert_eq!(case.outage_candidates().len(), 19);
        assert_eq!(case.state_names()[case.source_bus()], "1");
        assert!(case.as_feeder().is_none() && case.reduction().unwrap().is_none());

        let feeder = PowerCase::load(&data("opendss/123Bus/IEEE123Master.dss")).unwrap();
        let f = feeder.as_feeder().unwrap();
        assert_eq!(feeder.states(), f.nodes.len());
        assert!(feeder.outage_candidates().is_empty());
        // IEEE123Loads.DSS has 91 `New Load` lines; 3490 kW in all is the published total.
        let loads = feeder.loads();
        assert_eq!(loads.len(), 91);
        assert!(loads.iter().all(|l| l.is_load() && l.scaled && l.size > 0.0));
        let kw: f64 = loads.iter().map(|l| l.p).sum::<f64>() / 1e3;
        assert!((kw - 3490.0).abs() < 1e-6, "{kw} kW");
        assert_eq!(feeder.network().names[feeder.source_bus()], "150");
        let first = &feeder.state_names()[0];
        assert_eq!(first.split('.').next(), Some(&*feeder.network().names[feeder.bus_of_state()[0]]));
        assert!(PowerCase::load(Path::new("x.raw")).unwrap_err().to_string().contains("x.raw"));
    }
}
