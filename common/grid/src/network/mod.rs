//! A network's topology: buses, in-service links and zero-injection buses,
//! from a MATPOWER case or a feeder.

mod graph;

use std::collections::BTreeMap;

/// A network's topology, buses numbered 0..n in file order.
#[derive(Clone, Debug)]
pub struct Network {
    /// Bus names by index: a MATPOWER bus number, or an OpenDSS bus name.
    pub names: Vec<String>,
    /// Neighbours of each bus over in-service branches, sorted, without repeats.
    pub adjacency: Vec<Vec<usize>>,
    /// Buses with neither load, shunt nor in-service generation: by
    /// Kirchhoff's current law their injections are known to be zero.
    pub zero_injection: Vec<bool>,
}

impl Network {
    pub fn from_matpower(case: &crate::matpower::Case) -> Self {
        let index: BTreeMap<u32, usize> = case.buses.iter().enumerate().map(|(i, b)| (b.id, i)).collect();
        let n = case.buses.len();
        let links: Vec<(usize, usize)> =
            case.branches.iter().filter(|b| b.in_service).map(|br| (index[&br.from], index[&br.to])).collect();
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
        Self::from_links(case.buses.iter().map(|b| b.id.to_string()).collect(), &links, zero_injection)
    }

    /// A network from its links `(bus, bus)`, by bus index; parallel links
    /// are merged.
    pub fn from_links(names: Vec<String>, links: &[(usize, usize)], zero_injection: Vec<bool>) -> Self {
        let mut adjacency: Vec<Vec<usize>> = vec![Vec::new(); names.len()];
        for &(f, t) in links {
            adjacency[f].push(t);
            adjacency[t].push(f);
        }
        for a in &mut adjacency {
            a.sort_unstable();
            a.dedup();
        }
        Self { names, adjacency, zero_injection }
    }

    pub fn len(&self) -> usize {
        self.names.len()
    }

    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// Index of the bus named `name` (case-insensitive, as OpenDSS names are).
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|b| b.eq_ignore_ascii_case(name))
    }

    /// A feeder's buses and links (lines, switches, transformers). A bus is
    /// zero-injection when nothing but lines and transformers touch it (no
    /// load, capacitor or source). A PMU at a bus reads all its phases.
    pub fn from_feeder(f: &crate::feeder::Feeder) -> Self {
        let links = f.links();
        let mut injects = vec![false; f.buses.len()];
        for l in &f.loads {
            for n in [l.from, l.to].into_iter().flatten() {
                injects[f.nodes[n].0] = true;
            }
        }
        for e in f.elements.iter().filter(|e| e.buses.len() == 1) {
            injects[e.buses[0]] = true;
        }
        for n in f.source.nodes.iter().flatten() {
            injects[f.nodes[*n].0] = true;
        }
        Self::from_links(f.buses.clone(), &links, injects.iter().map(|&i| !i).collect())
    }
}
