//! Power networks: cases read from the files power engineers use, their
//! topology, and PMU observability and placement.
//!
//! - [`matpower`]: MATPOWER case format v2.
//! - [`Network`]: buses by index, in-service branches as adjacency, and which
//!   buses are zero-injection.
//! - [`observe`]: topological observability under PMU and zero-injection rules.
//! - [`place`]: the minimum PMU placement, exact.

pub mod dss;
pub mod feeder;
pub mod matpower;
pub mod measure;
pub mod observe;
pub mod pf;
pub mod place;
pub mod ybus;

use std::collections::BTreeMap;

/// A network's topology, buses numbered 0..n in file order.
#[derive(Clone, Debug)]
pub struct Network {
    /// The file's bus numbers, by index.
    pub bus_ids: Vec<u32>,
    /// Neighbours of each bus over in-service branches, sorted, without repeats.
    pub adjacency: Vec<Vec<usize>>,
    /// Series admittance magnitude of each link in `adjacency` (parallel
    /// branches summed), per unit: the weights of the linear PMU model.
    pub admittance: Vec<Vec<f64>>,
    /// Buses with neither load, shunt nor in-service generation: by
    /// Kirchhoff's current law their injections are known to be zero.
    pub zero_injection: Vec<bool>,
}

impl Network {
    pub fn from_matpower(case: &matpower::Case) -> Self {
        let index: BTreeMap<u32, usize> = case.buses.iter().enumerate().map(|(i, b)| (b.id, i)).collect();
        let n = case.buses.len();
        let links: Vec<(usize, usize, f64)> = case
            .branches
            .iter()
            .filter(|b| b.in_service)
            .map(|br| (index[&br.from], index[&br.to], 1.0 / br.r.hypot(br.x)))
            .collect();
        let generating: Vec<bool> = {
            let mut g = vec![false; n];
            case.gens.iter().filter(|g| g.in_service).for_each(|unit| g[index[&unit.bus]] = true);
            g
        };
        let zero_injection = case
            .buses
            .iter()
            .zip(&generating)
            .map(|(b, &generates)| !generates && b.pd == 0.0 && b.qd == 0.0 && b.gs == 0.0 && b.bs == 0.0)
            .collect();
        Self::from_links(case.buses.iter().map(|b| b.id).collect(), &links, zero_injection)
    }

    /// A network from its links `(bus, bus, admittance magnitude)`, by bus
    /// index; parallel links are merged and their admittances summed.
    pub fn from_links(bus_ids: Vec<u32>, links: &[(usize, usize, f64)], zero_injection: Vec<bool>) -> Self {
        let mut merged: Vec<BTreeMap<usize, f64>> = vec![BTreeMap::new(); bus_ids.len()];
        for &(f, t, y) in links {
            *merged[f].entry(t).or_default() += y;
            *merged[t].entry(f).or_default() += y;
        }
        let adjacency = merged.iter().map(|l| l.keys().copied().collect()).collect();
        let admittance = merged.iter().map(|l| l.values().copied().collect()).collect();
        Self { bus_ids, adjacency, admittance, zero_injection }
    }

    pub fn len(&self) -> usize {
        self.bus_ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.bus_ids.is_empty()
    }

    /// Index of the bus numbered `id` in the file.
    pub fn index_of(&self, id: u32) -> Option<usize> {
        self.bus_ids.iter().position(|&b| b == id)
    }
}
