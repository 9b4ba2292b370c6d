//! A three-phase distribution feeder built from an OpenDSS script, and its
//! unbalanced power flow.
//!
//! The model is OpenDSS's: every element is a primitive admittance matrix
//! between its conductors, in siemens, and conductors map to the nodes
//! `bus.phase` (node 0 is ground). The loaded flow is a current-injection
//! fixed point on the node admittance matrix Y (the network and the
//! source's Thévenin admittance) and the loads' currents, iterated with a
//! real Jacobian ([`super::chord`]) that a solve goes on with from the last
//! one while the network stands, as OpenDSS keeps its factored Y. Regulator
//! taps are then moved as OpenDSS's static control mode moves them
//! (`RegControl`, below) and the flow re-solved until no control acts.
//!
//! Modelled: `Vsource`/`Circuit`, `Line` (line codes with matrix or
//! sequence data, `units`, `switch=yes`), `Transformer` (wye/delta, taps,
//! `wdg=`, `buses=[…]`-style arrays), `Load` (models 1–5: constant power,
//! impedance and current, the motor and CVR models; kW given by kW and pf,
//! kW and kvar, kVA and pf, or allocated as `xfkVA × AllocationFactor`;
//! others as constant power, with a note), `Capacitor`, `RegControl`.
//! Every load can carry its own multiplier ([`Feeder::set_load_factors`]).
//! Elements it does not model are listed in [`Feeder::notes`] with
//! file:line, once per class.

mod blocklu;
mod build;
mod chord;
pub mod control;
pub mod geometry;
mod load;
mod nodes;
mod solve;
#[cfg(test)]
mod tests;
pub mod transformer;

use std::sync::{Arc, OnceLock};

use faer::c64;

use crate::linalg::czero;
use crate::profile::Profile;
use crate::{Error, Result};
use chord::{Assembly, Carry};
pub use control::{CapControl, Capacitor, Regulator};
pub use load::{LoadBranch, LoadModel};
pub use nodes::Node;
pub use transformer::{Transformer, Winding};

/// Admittance from every node to ground, siemens: keeps Y regular where a
/// node would float (a delta secondary with nothing grounded on it).
pub const ANTI_FLOAT: f64 = 1e-12;

/// An element as the solver sees it: a primitive admittance between nodes.
#[derive(Clone, Debug)]
pub struct Element {
    /// `class.name`.
    pub name: String,
    pub nodes: Vec<Node>,
    /// Row-major, `nodes.len()` square, siemens.
    pub y: Vec<c64>,
    /// The bus of each terminal, for topology (lines and transformers have two).
    pub buses: Vec<usize>,
    /// Opened by `Open class.name`: its buses stay, it carries nothing.
    pub open: bool,
}

#[derive(Clone, Debug)]
pub struct Source {
    pub nodes: Vec<Node>,
    /// Thévenin admittance (phases square) and open-circuit voltages.
    pub y: Vec<c64>,
    pub e: Vec<c64>,
}

#[derive(Clone, Debug)]
pub struct Feeder {
    pub name: String,
    /// Bus names, lower case, in order of first mention.
    pub buses: Vec<String>,
    /// Every non-ground node: (bus, phase number).
    pub nodes: Vec<(usize, u8)>,
    pub elements: Vec<Element>,
    pub loads: Vec<LoadBranch>,
    /// Each load, generator or PV system as the file names it (`load.x`),
    /// with the range of its branches in [`Feeder::loads`].
    pub load_groups: Vec<(String, std::ops::Range<usize>)>,
    /// Each load group's `yearly=` shape, an index into [`Feeder::shapes`]
    /// (`None` for a generator, or a load without one).
    pub yearly: Vec<Option<usize>>,
    /// The script's `LoadShape`s by lower-case name, at 15-minute steps
    /// over a year; shared by clones. A snapshot solve does not read them.
    pub shapes: Arc<Vec<(String, Profile)>>,
    pub transformers: Vec<Transformer>,
    pub regulators: Vec<Regulator>,
    pub capacitors: Vec<Capacitor>,
    pub capcontrols: Vec<CapControl>,
    pub source: Source,
    /// `Set VoltageBases`, kV line to line.
    pub voltage_bases: Vec<f64>,
    pub frequency: f64,
    /// What was read and not modelled, with file:line, once per kind.
    pub notes: Vec<String>,
    pub max_control_iterations: usize,
    /// `Set ControlMode=Off`: solve at the present taps and capacitor states.
    pub controls_off: bool,
    /// Where Y's and the Jacobian's entries land in their sparse factors
    /// ([`super::chord`]): made at the first solve, shared by clones.
    assembly: Arc<OnceLock<Assembly>>,
    /// The last solution, where the next solve starts (as OpenDSS's does)...
    last: Option<Vec<c64>>,
    /// ...and the factored J it ended with, which the next goes on with
    /// (as OpenDSS keeps its factored Y). [`Feeder::set_warm_start`] drops
    /// it, so that a solve from a given start gives the same bits wherever
    /// it runs.
    carry: Option<Carry>,
    /// Each bus's voltage base, kV line to line, fixed at the first solve.
    bus_kv: Option<Vec<f64>>,
    /// Scales every load's power, as OpenDSS's `Set LoadMult`.
    load_multiplier: f64,
    /// Capacitor controls that have opened their bank: a reclose waits
    /// for the dead time (static mode's clock stands still).
    pub(super) cap_opened: Vec<bool>,
}

/// A converged power flow.
#[derive(Clone, Debug)]
pub struct FlowSolution {
    /// Node voltages, volts, by node index.
    pub v: Vec<c64>,
    /// Per-unit magnitude of each node on its bus's voltage base.
    pub vm_pu: Vec<f64>,
    pub iterations: usize,
    /// Times the flow's Jacobian was factored: 0 when it went on with the
    /// last solve's (a load change; see [`Feeder::set_warm_start`]).
    pub factorizations: usize,
    pub control_iterations: usize,
    /// Tap position of each regulator, in steps from neutral.
    pub taps: Vec<i32>,
    /// Every control action, in order (OpenDSS's event log).
    pub events: Vec<ControlEvent>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ControlEvent {
    pub iteration: usize,
    /// `regcontrol.x: 3 taps to 1.01875`, `capcontrol.y: capacitor.z off`.
    pub action: String,
}

impl Feeder {
    /// Recomputes transformer `k`'s admittance from its windings and taps.
    pub(super) fn rebuild_transformer(&mut self, k: usize) {
        let t = &self.transformers[k];
        let (nodes, y) = t.admittance();
        let buses = t.windings.iter().map(|w| w.bus).collect();
        let e = t.element;
        let element = Element { name: format!("transformer.{}", t.name), nodes, y, buses, open: self.elements[e].open };
        self.elements[e] = element;
    }

    /// Scales every load (one snapshot of a [`super::profile::Profile`]).
    pub fn set_load_multiplier(&mut self, m: f64) -> Result<()> {
        if !(m.is_finite() && m >= 0.0) {
            return Err(Error::invalid("load multiplier", format!("must be finite and ≥ 0, got {m}")));
        }
        self.load_multiplier = m;
        Ok(())
    }

    /// Gives every load its own multiplier, one per [`Feeder::load_groups`]
    /// entry, on P and Q alike, on top of the global multiplier (which
    /// still skips `fixed` loads). The same as setting each load's `kW` and
    /// `kvar` to `factor` times the file's in OpenDSS. Y keeps the rated
    /// admittances, so nothing is refactored.
    pub fn set_load_factors(&mut self, factors: &[f64]) -> Result<()> {
        if factors.len() != self.load_groups.len() {
            return Err(Error::invalid(
                "load factors",
                format!("{} factors for {} loads", factors.len(), self.load_groups.len()),
            ));
        }
        if let Some((k, f)) = factors.iter().enumerate().find(|(_, f)| !(f.is_finite() && **f >= 0.0)) {
            return Err(Error::invalid(
                "load factors",
                format!("{}: must be finite and ≥ 0, got {f}", self.load_groups[k].0),
            ));
        }
        for ((_, range), &f) in self.load_groups.iter().zip(factors) {
            self.loads[range.clone()].iter_mut().for_each(|l| l.factor = f);
        }
        Ok(())
    }

    /// Adds a PV system of `kw` at full sun on load group `group`'s
    /// terminals, as a load group of its own (`pvsystem.<name>`, returned)
    /// whose factor is the irradiance: the same as `New PVSystem.<name>`
    /// with the load's bus, phases, connection and kV, `pmpp=<kw>
    /// irradiance=1 pf=1` in the file (constant power between OpenDSS's
    /// vminpu 0.9 and vmaxpu 1.1, never scaled by the load multiplier).
    pub fn add_pv(&mut self, group: usize, name: &str, kw: f64) -> Result<usize> {
        let Some((load, range)) = self.load_groups.get(group).cloned() else {
            return Err(Error::invalid("pv", format!("load group {group} of {}", self.load_groups.len())));
        };
        if !(kw.is_finite() && kw >= 0.0) {
            return Err(Error::invalid("pv", format!("{load}: kW must be finite and ≥ 0, got {kw}")));
        }
        let share = kw * 1e3 / range.len().max(1) as f64;
        let start = self.loads.len();
        for k in range {
            let l = &self.loads[k];
            self.loads.push(LoadBranch {
                name: format!("pvsystem.{name}"),
                from: l.from,
                to: l.to,
                s: c64::new(-share, 0.0),
                v_base: l.v_base,
                model: LoadModel::ConstantPower,
                vmin: 0.9,
                vmax: 1.1,
                vlow: 0.0,
                scaled: false,
                factor: 1.0,
            });
        }
        self.load_groups.push((format!("pvsystem.{name}"), start..self.loads.len()));
        self.yearly.push(None);
        // The loads' slots are part of the assembly: it is made again.
        self.assembly = Arc::default();
        self.carry = None;
        Ok(self.load_groups.len() - 1)
    }

    /// The multiplier on branch `l`'s rated current: its own factor, times
    /// the global multiplier unless it is fixed.
    pub(super) fn scale(&self, l: &LoadBranch) -> f64 {
        l.factor * if l.scaled { self.load_multiplier } else { 1.0 }
    }

    /// The solution the next solve starts from (the last one, as OpenDSS's
    /// does), or `None` for a cold start from the unloaded network.
    pub fn warm_start(&self) -> Option<&[c64]> {
        self.last.as_deref()
    }

    /// Sets where the next solve starts: node voltages in volts (a stored
    /// solution), or `None` for a cold start. The solution does not depend
    /// on it, only the iterations do.
    pub fn set_warm_start(&mut self, v: Option<Vec<c64>>) -> Result<()> {
        if let Some(v) = &v
            && (v.len() != self.nodes.len() || v.iter().any(|x| !(x.re.is_finite() && x.im.is_finite())))
        {
            return Err(Error::invalid(
                "warm start",
                format!("needs {} finite node voltages, got {}", self.nodes.len(), v.len()),
            ));
        }
        self.last = v;
        self.carry = None;
        Ok(())
    }

    /// Bus pairs joined by an element (lines, switches, series reactors,
    /// transformers; a three-winding unit joins its first bus to the other
    /// two), each pair once, smaller index first.
    pub fn links(&self) -> Vec<(usize, usize)> {
        let mut links: Vec<(usize, usize)> = self
            .elements
            .iter()
            .filter(|e| !e.open)
            .flat_map(|e| e.buses.iter().skip(1).map(|&b| (e.buses[0], b)))
            .filter(|(a, b)| a != b)
            .map(|(a, b)| (a.min(b), a.max(b)))
            .collect();
        links.sort_unstable();
        links.dedup();
        links
    }

    /// Whether the links close no loop (a tree, or a forest where open
    /// switches leave dead buses).
    pub fn is_radial(&self) -> bool {
        let links = self.links();
        let mut parent: Vec<usize> = (0..self.buses.len()).collect();
        fn root(p: &mut [usize], mut x: usize) -> usize {
            while p[x] != x {
                p[x] = p[p[x]];
                x = p[x];
            }
            x
        }
        for &(a, c) in &links {
            let (ra, rc) = (root(&mut parent, a), root(&mut parent, c));
            if ra == rc {
                return false;
            }
            parent[ra] = rc;
        }
        true
    }

    /// Complex power the source delivers into the feeder at node voltages
    /// `v`, VA (OpenDSS reports its negative as `TotalPower`).
    pub fn source_power(&self, v: &[c64]) -> c64 {
        let m = self.source.nodes.len();
        let volt = |n: Node| n.map_or(czero(), |k| v[k]);
        (0..m)
            .map(|a| {
                let i: c64 =
                    (0..m).map(|b| self.source.y[a * m + b] * (self.source.e[b] - volt(self.source.nodes[b]))).sum();
                volt(self.source.nodes[a]) * i.conj()
            })
            .sum()
    }

    /// The current into element `k` at each of its conductors (amperes, in
    /// [`Element::nodes`] order: OpenDSS's `CktElement.Currents`), from node
    /// voltages `v`. An opened element carries nothing.
    pub fn element_currents(&self, k: usize, v: &[c64]) -> Vec<c64> {
        let e = &self.elements[k];
        let m = e.nodes.len();
        if e.open {
            return vec![czero(); m];
        }
        let volt: Vec<c64> = e.nodes.iter().map(|n| n.map_or(czero(), |i| v[i])).collect();
        (0..m).map(|a| (0..m).map(|b| e.y[a * m + b] * volt[b]).sum()).collect()
    }

    /// `bus.phase`, as OpenDSS names nodes.
    pub fn node_name(&self, n: usize) -> String {
        let (bus, phase) = self.nodes[n];
        format!("{}.{phase}", self.buses[bus])
    }

    /// The buses of the branches whose admittance differs from `other`'s,
    /// ascending: `other` is this feeder at other control settings.
    pub fn buses_changed_from(&self, other: &Feeder) -> Vec<usize> {
        let mut buses: Vec<usize> = (0..self.elements.len())
            .filter(|&k| self.elements[k].y != other.elements[k].y && self.elements[k].buses.len() > 1)
            .flat_map(|k| self.elements[k].buses.iter().copied())
            .collect();
        buses.sort_unstable();
        buses.dedup();
        buses
    }

    /// The node admittance matrix Y as triplets (repeats add up): the
    /// network's closed elements, the source's Thévenin admittance, and
    /// [`ANTI_FLOAT`] from every node to ground.
    pub fn admittance(&self) -> Vec<(usize, usize, c64)> {
        let n = self.nodes.len();
        let mut triplets = Vec::new();
        let mut stamp = |nodes: &[Node], y: &[c64]| {
            let m = nodes.len();
            for (i, ni) in nodes.iter().enumerate() {
                for (j, nj) in nodes.iter().enumerate() {
                    if let (Some(a), Some(c)) = (ni, nj) {
                        triplets.push((*a, *c, y[i * m + j]));
                    }
                }
            }
        };
        for e in self.elements.iter().filter(|e| !e.open) {
            stamp(&e.nodes, &e.y);
        }
        stamp(&self.source.nodes, &self.source.y);
        triplets.extend((0..n).map(|i| (i, i, c64::new(ANTI_FLOAT, 0.0))));
        triplets
    }
}
