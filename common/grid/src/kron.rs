//! Kron reduction of a feeder: the passive nodes, where nothing injects
//! current (no load, generator, shunt or source) and no regulator's tap
//! sits, are eliminated.
//!
//! With Y split by kept (k) and eliminated (e) nodes and I_e = 0,
//!   V_e = −Y_ee⁻¹·Y_ek·V_k = E·V_k,   I_k = (Y_kk − Y_ke·Y_ee⁻¹·Y_ek)·V_k,
//! exactly, at any loading: the loads sit on kept nodes. Y_ee is
//! block-diagonal over the connected groups of passive nodes, so each group
//! is solved alone (dense, it is small) against the kept nodes around it.
//! These are the paper's virtual nodes: the kept voltages are a complete,
//! smaller physical state from which every node voltage, and so every PMU
//! reading, follows linearly.

use std::collections::BTreeMap;

use faer::c64;
use faer::linalg::solvers::Solve;

use crate::feeder::Feeder;
use crate::{Error, Result};

#[derive(Clone, Debug)]
pub struct Reduction {
    /// Feeder node indices kept, ascending: the reduced state.
    pub kept: Vec<usize>,
    /// Each feeder node's position in `kept`, `None` where eliminated.
    pub position: Vec<Option<usize>>,
    /// Each eliminated node with its voltage as Σ c·V over kept positions.
    pub rebuild: Vec<(usize, Vec<(usize, c64)>)>,
    /// The reduced admittance over kept positions, as (row, column, value),
    /// one entry per pair.
    pub y: Vec<(usize, usize, c64)>,
}

impl Reduction {
    pub fn new(f: &Feeder) -> Result<Self> {
        let n = f.nodes.len();
        let mut rows: Vec<BTreeMap<usize, c64>> = vec![BTreeMap::new(); n];
        for (a, c, y) in f.admittance() {
            *rows[a].entry(c).or_insert(c64::new(0.0, 0.0)) += y;
        }
        let mut injects = vec![false; n];
        for l in &f.loads {
            [l.from, l.to].into_iter().flatten().for_each(|k| injects[k] = true);
        }
        for e in f.elements.iter().filter(|e| e.buses.len() == 1) {
            e.nodes.iter().flatten().for_each(|&k| injects[k] = true);
        }
        f.source.nodes.iter().flatten().for_each(|&k| injects[k] = true);
        // A regulated winding's nodes are kept too, so that no E crosses a
        // tap: E holds at every tap setting, and a moved tap changes only
        // the reduced Y between the nodes at the regulator.
        for r in &f.regulators {
            f.elements[f.transformers[r.transformer].element].nodes.iter().flatten().for_each(|&k| injects[k] = true);
        }
        let kept: Vec<usize> = (0..n).filter(|&k| injects[k]).collect();
        let mut position = vec![None; n];
        kept.iter().enumerate().for_each(|(p, &k)| position[k] = Some(p));

        // Reduced Y starts as Y_kk; each passive group adds Y_kC·X_C.
        let mut reduced: BTreeMap<(usize, usize), c64> = BTreeMap::new();
        for &k in &kept {
            for (&c, &y) in &rows[k] {
                if let Some(pc) = position[c] {
                    *reduced.entry((position[k].unwrap_or_default(), pc)).or_default() += y;
                }
            }
        }
        let mut rebuild = Vec::with_capacity(n - kept.len());
        let mut seen = vec![false; n];
        for start in 0..n {
            if injects[start] || seen[start] {
                continue;
            }
            // The group of passive nodes joined to `start` through Y.
            let mut group = vec![start];
            seen[start] = true;
            let mut i = 0;
            while i < group.len() {
                for &c in rows[group[i]].keys() {
                    if !injects[c] && !seen[c] {
                        seen[c] = true;
                        group.push(c);
                    }
                }
                i += 1;
            }
            group.sort_unstable();
            let mut boundary: Vec<usize> =
                group.iter().flat_map(|&g| rows[g].keys().copied()).filter(|&c| injects[c]).collect();
            boundary.sort_unstable();
            boundary.dedup();
            let local: BTreeMap<usize, usize> = group.iter().enumerate().map(|(i, &g)| (g, i)).collect();
            let (m, b) = (group.len(), boundary.len());
            let y_cc = faer::Mat::<c64>::from_fn(m, m, |i, j| {
                rows[group[i]].get(&group[j]).copied().unwrap_or(c64::new(0.0, 0.0))
            });
            let y_cb = faer::Mat::<c64>::from_fn(m, b, |i, j| {
                -rows[group[i]].get(&boundary[j]).copied().unwrap_or(c64::new(0.0, 0.0))
            });
            let x = y_cc.partial_piv_lu().solve(&y_cb);
            if !(0..m).all(|i| (0..b).all(|j| x[(i, j)].re.is_finite() && x[(i, j)].im.is_finite())) {
                return Err(Error::invalid(
                    "kron reduction",
                    format!("the passive nodes around {} form a singular block", f.node_name(start)),
                ));
            }
            for (i, &g) in group.iter().enumerate() {
                let coeffs = (0..b).filter_map(|j| {
                    let c = x[(i, j)];
                    (c.norm() > 0.0).then(|| (position[boundary[j]].unwrap_or_default(), c))
                });
                rebuild.push((g, coeffs.collect()));
            }
            // Y_red[k][k'] += Σ_i Y[k][group i]·X[i][k'].
            for &k in &boundary {
                let pk = position[k].unwrap_or_default();
                for (&c, &y) in &rows[k] {
                    let Some(&i) = local.get(&c) else { continue };
                    for j in 0..b {
                        *reduced.entry((pk, position[boundary[j]].unwrap_or_default())).or_default() += y * x[(i, j)];
                    }
                }
            }
        }
        rebuild.sort_by_key(|(g, _)| *g);
        let y = reduced.into_iter().map(|((r, c), v)| (r, c, v)).collect();
        Ok(Self { kept, position, rebuild, y })
    }

    /// The kept nodes' voltages of a full node-voltage vector.
    pub fn reduce(&self, v: &[c64]) -> Vec<c64> {
        self.kept.iter().map(|&k| v[k]).collect()
    }

    /// Every node's voltage from the kept ones: V = E·z.
    pub fn expand(&self, z: &[c64]) -> Vec<c64> {
        let mut v = vec![c64::new(0.0, 0.0); self.position.len()];
        for (&k, &zk) in self.kept.iter().zip(z) {
            v[k] = zk;
        }
        for (g, coeffs) in &self.rebuild {
            v[*g] = coeffs.iter().map(|&(p, c)| c * z[p]).sum();
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    /// Buses whose common-mode voltage nothing fixes: no path to ground or
    /// to the source through elements that carry a common mode (an element
    /// carries it from a terminal when Y·1 over that terminal's nodes is not
    /// ~0; a delta winding's is), and no load or shunt on them.
    fn floating_buses(f: &Feeder) -> Vec<bool> {
        let nb = f.buses.len();
        let mut grounded = vec![false; nb];
        let mut links: Vec<Vec<usize>> = vec![Vec::new(); nb];
        for l in &f.loads {
            [l.from, l.to].into_iter().flatten().for_each(|k| grounded[f.nodes[k].0] = true);
        }
        f.source.nodes.iter().flatten().for_each(|&k| grounded[f.nodes[k].0] = true);
        for e in f.elements.iter().filter(|e| !e.open) {
            let m = e.nodes.len();
            if e.buses.len() == 1 {
                e.buses.iter().for_each(|&b| grounded[b] = true);
                continue;
            }
            let size: f64 = e.y.iter().map(|y| y.norm()).sum::<f64>() / m as f64;
            for &b in &e.buses {
                let on_b: Vec<bool> = e.nodes.iter().map(|n| n.is_some_and(|k| f.nodes[k].0 == b)).collect();
                let carried = (0..m).any(|i| {
                    let s: c64 = (0..m).filter(|&j| on_b[j]).map(|j| e.y[i * m + j]).sum();
                    s.norm() > 1e-6 * size
                });
                if carried {
                    e.buses.iter().filter(|&&o| o != b).for_each(|&o| links[b].push(o));
                }
            }
        }
        // b is held when a bus it carries its common mode to is held.
        let mut rev: Vec<Vec<usize>> = vec![Vec::new(); nb];
        for (b, to) in links.iter().enumerate() {
            to.iter().for_each(|&o| rev[o].push(b));
        }
        let mut stack: Vec<usize> = (0..nb).filter(|&b| grounded[b]).collect();
        while let Some(o) = stack.pop() {
            for &b in &rev[o] {
                if !grounded[b] {
                    grounded[b] = true;
                    stack.push(b);
                }
            }
        }
        grounded.iter().map(|g| !g).collect()
    }

    /// On IEEE 123 and IEEE 8500 the eliminated nodes rebuilt from the kept
    /// ones equal the full power flow's voltages (solved on the whole Y by
    /// sparse LU), and the reduced Y gives the kept nodes' injections that
    /// the full Y gives.
    #[test]
    fn rebuilt_voltages_and_injections_equal_the_full_flow() {
        for file in ["123Bus/IEEE123Master.dss", "8500-Node/Master.dss"] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss").join(file);
            let mut f = Feeder::load(&path).unwrap();
            let v = f.solve().unwrap().v;
            let r = Reduction::new(&f).unwrap();
            println!("{file}: {} of {} nodes kept, |z| = {} reals", r.kept.len(), f.nodes.len(), 2 * r.kept.len());
            assert!(r.kept.len() < f.nodes.len() && !r.rebuild.is_empty());
            let rebuilt = r.expand(&r.reduce(&v));
            // A bus behind a winding that passes no common mode (a delta
            // secondary with nothing grounded on it) has a common-mode
            // voltage fixed only by the 1e-12 S regularisation: both solves
            // are exact to round-off there (backward error ~1e-17) yet differ
            // by ~1e-8, so such buses are compared phase to phase.
            let floating = floating_buses(&f);
            let grounded: Vec<usize> = (0..v.len()).filter(|&k| !floating[f.nodes[k].0]).collect();
            let worst = grounded.iter().map(|&k| (rebuilt[k] - v[k]).norm() / v[k].norm().max(1.0)).fold(0.0, f64::max);
            assert!(worst < 1e-9, "{file}: {worst:.2e}");
            let mut pairs = 0;
            for a in (0..v.len()).filter(|&k| floating[f.nodes[k].0]) {
                for b in (0..v.len()).filter(|&k| k != a && f.nodes[k].0 == f.nodes[a].0) {
                    let (d, d0) = (rebuilt[a] - rebuilt[b], v[a] - v[b]);
                    assert!((d - d0).norm() < 1e-9 * d0.norm().max(1.0), "{file}: {}", f.node_name(a));
                    pairs += 1;
                }
            }
            println!("{file}: {} floating nodes, {pairs} phase pairs compared", v.len() - grounded.len());
            let mut full = vec![c64::new(0.0, 0.0); v.len()];
            for (a, c, y) in f.admittance() {
                full[a] += y * v[c];
            }
            let z = r.reduce(&v);
            let mut red = vec![c64::new(0.0, 0.0); z.len()];
            for &(a, c, y) in &r.y {
                red[a] += y * z[c];
            }
            let scale = full.iter().map(|i| i.norm()).fold(0.0, f64::max);
            let worst = r.kept.iter().enumerate().map(|(p, &k)| (red[p] - full[k]).norm()).fold(0.0, f64::max);
            assert!(worst < 1e-9 * scale, "{file}: injections off by {worst:.3e} of {scale:.3e}");
        }
    }
}
