//! Buses and nodes as a script names them, numbered as they are first met.

use std::collections::BTreeMap;

use crate::Result;
use crate::dss::{Prop, err};

/// A conductor's node: `None` is ground.
pub type Node = Option<usize>;

/// The buses and nodes met so far, and the notes on what was not modelled.
pub(super) struct Builder {
    pub(super) buses: Vec<String>,
    bus_index: BTreeMap<String, usize>,
    pub(super) nodes: Vec<(usize, u8)>,
    node_index: BTreeMap<(usize, u8), usize>,
    pub(super) notes: Vec<String>,
    noted: std::collections::BTreeSet<String>,
}

impl Builder {
    pub(super) fn new(notes: Vec<String>) -> Self {
        Self {
            buses: Vec::new(),
            bus_index: BTreeMap::new(),
            nodes: Vec::new(),
            node_index: BTreeMap::new(),
            notes,
            noted: Default::default(),
        }
    }

    pub(super) fn bus(&mut self, name: &str) -> usize {
        let name = name.to_ascii_lowercase();
        if let Some(&b) = self.bus_index.get(&name) {
            return b;
        }
        self.buses.push(name.clone());
        self.bus_index.insert(name, self.buses.len() - 1);
        self.buses.len() - 1
    }

    pub(super) fn node(&mut self, bus: usize, phase: u8) -> Node {
        if phase == 0 {
            return None;
        }
        if let Some(&n) = self.node_index.get(&(bus, phase)) {
            return Some(n);
        }
        self.nodes.push((bus, phase));
        self.node_index.insert((bus, phase), self.nodes.len() - 1);
        Some(self.nodes.len() - 1)
    }

    /// `name.1.2.3`: the bus and its conductors' nodes. A conductor not
    /// named takes its default, as in OpenDSS: its own number up to the
    /// phase count, ground (0) beyond it, so `bus2=x.1.2` on a three-phase
    /// line is `x.1.2.3` (dss-python's `NodeOrder`), not a grounded phase.
    pub(super) fn terminal(&mut self, spec: &Prop, conductors: usize, phases: usize) -> Result<(usize, Vec<Node>)> {
        let mut parts = spec.value.split('.');
        let name = parts.next().unwrap_or_default();
        if name.is_empty() {
            return Err(err(&spec.at, format!("`{}={}`: empty bus name", spec.key, spec.value)));
        }
        let given: Vec<u8> = parts
            .map(|p| {
                p.parse::<u8>()
                    .map_err(|_| err(&spec.at, format!("`{}={}`: node `{p}` is not a number", spec.key, spec.value)))
            })
            .collect::<Result<_>>()?;
        let bus = self.bus(name);
        let phases: Vec<u8> = (0..conductors)
            .map(|k| match given.get(k) {
                Some(&p) => p,
                None if k < phases => k as u8 + 1,
                None => 0,
            })
            .collect();
        let nodes = phases.iter().map(|&p| self.node(bus, p)).collect();
        Ok((bus, nodes))
    }

    pub(super) fn note(&mut self, kind: &str, text: String) {
        if self.noted.insert(kind.to_string()) {
            self.notes.push(text);
        }
    }
}
