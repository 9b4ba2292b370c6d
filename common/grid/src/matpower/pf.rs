//! AC power flow of a MATPOWER case by Newton–Raphson in polar coordinates,
//! as MATPOWER's `newtonpf` does it, on faer's sparse LU.
//!
//! Unknowns are the angles of PV and PQ buses and the magnitudes of PQ
//! buses; the residual is the complex power mismatch `V·conj(Y·V) − S`.
//! The Jacobian's sparsity is that of Y, so its symbolic factorisation is
//! done once and only the numbers are refactored each iteration.
//! Generator reactive limits are not enforced (MATPOWER's default).

use std::collections::BTreeMap;

use faer::c64;
use faer::linalg::solvers::Solve;
use faer::prelude::Reborrow;
use faer::sparse::linalg::solvers::{Lu, SymbolicLu};
use faer::sparse::{Argsort, Pair, SparseColMat, SymbolicSparseColMat};

use super::ybus::Ybus;
use super::{BusKind, Case};
use crate::{Error, Result};

#[derive(Clone, Copy, Debug)]
pub struct Options {
    /// Converged when every bus's |ΔP| and |ΔQ| is below this, per unit.
    pub tolerance: f64,
    pub max_iterations: usize,
}

impl Default for Options {
    /// Tighter than MATPOWER's 1e-8 so that voltages settle to 1e-10 and
    /// comparisons against a reference measure the reference, not us.
    fn default() -> Self {
        Self { tolerance: 1e-10, max_iterations: 20 }
    }
}

/// A converged solution, by bus index.
#[derive(Clone, Debug)]
pub struct Solution {
    pub vm: Vec<f64>,
    /// Degrees.
    pub va: Vec<f64>,
    pub iterations: usize,
    /// Largest |mismatch| at the end, per unit.
    pub mismatch: f64,
}

impl Solution {
    pub fn phasors(&self) -> Vec<c64> {
        self.vm.iter().zip(&self.va).map(|(&m, &a)| c64::from_polar(m, a.to_radians())).collect()
    }
}

/// Solves from a flat start: 1 pu and the reference angle everywhere, except
/// generator buses, which start at their set point `Vg`.
pub fn newton_raphson(case: &Case, ybus: &Ybus, opts: Options) -> Result<Solution> {
    let n = case.buses.len();
    let index: BTreeMap<u32, usize> = case.buses.iter().enumerate().map(|(i, b)| (b.id, i)).collect();
    let mut s_bus = vec![c64::new(0.0, 0.0); n];
    let mut vg: Vec<Option<f64>> = vec![None; n];
    for g in case.gens.iter().filter(|g| g.in_service) {
        let i = index[&g.bus];
        s_bus[i] += c64::new(g.pg, g.qg) / case.base_mva;
        vg[i].get_or_insert(g.vg);
    }
    for (i, b) in case.buses.iter().enumerate() {
        s_bus[i] -= c64::new(b.pd, b.qd) / case.base_mva;
    }
    // MATPOWER's bustypes: a PV or reference bus without a generator in
    // service is solved as PQ.
    let refs: Vec<usize> = (0..n).filter(|&i| case.buses[i].kind == BusKind::Ref && vg[i].is_some()).collect();
    let &[slack] = refs.as_slice() else {
        return Err(Error::invalid(
            "mpc.bus",
            format!("power flow needs exactly one reference bus with a generator in service, found {}", refs.len()),
        ));
    };
    let pv: Vec<usize> = (0..n).filter(|&i| case.buses[i].kind == BusKind::Pv && vg[i].is_some()).collect();
    let pq: Vec<usize> =
        (0..n).filter(|&i| i != slack && !pv.contains(&i) && case.buses[i].kind != BusKind::Isolated).collect();
    let va0 = case.buses[slack].va.to_radians();
    let mut vm: Vec<f64> = (0..n).map(|i| vg[i].filter(|_| i == slack || pv.contains(&i)).unwrap_or(1.0)).collect();
    let mut va = vec![va0; n];

    // Unknown numbering: angle of pvpq[k] is k; magnitude of pq[k] is npvpq + k.
    let pvpq: Vec<usize> = pv.iter().chain(&pq).copied().collect();
    let mut ang_var = vec![usize::MAX; n];
    let mut mag_var = vec![usize::MAX; n];
    pvpq.iter().enumerate().for_each(|(k, &i)| ang_var[i] = k);
    pq.iter().enumerate().for_each(|(k, &i)| mag_var[i] = pvpq.len() + k);
    let dim = pvpq.len() + pq.len();
    // Equations: P at pvpq (row = ang_var), Q at pq (row = mag_var).
    let mut pattern = Vec::new();
    for i in 0..n {
        for (j, _) in ybus.row(i) {
            for &r in [ang_var[i], mag_var[i]].iter().filter(|&&r| r != usize::MAX) {
                for &c in [ang_var[j], mag_var[j]].iter().filter(|&&c| c != usize::MAX) {
                    pattern.push(Pair::new(r, c));
                }
            }
        }
    }
    let (symbolic, argsort): (SymbolicSparseColMat<usize>, Argsort<usize>) =
        SymbolicSparseColMat::try_new_from_indices(dim, dim, &pattern).map_err(|e| lu_error(format!("{e:?}")))?;
    let symbolic_lu = SymbolicLu::try_new(symbolic.rb()).map_err(|e| lu_error(format!("{e:?}")))?;

    let mut values = Vec::with_capacity(pattern.len());
    let mut rhs = vec![0.0; dim];
    for iteration in 0..=opts.max_iterations {
        let v: Vec<c64> = (0..n).map(|i| c64::from_polar(vm[i], va[i])).collect();
        let current = ybus.currents(&v);
        let mismatch: Vec<c64> = (0..n).map(|i| v[i] * current[i].conj() - s_bus[i]).collect();
        let mut worst = 0.0f64;
        for &i in &pvpq {
            rhs[ang_var[i]] = -mismatch[i].re;
            worst = worst.max(mismatch[i].re.abs());
        }
        for &i in &pq {
            rhs[mag_var[i]] = -mismatch[i].im;
            worst = worst.max(mismatch[i].im.abs());
        }
        if !worst.is_finite() {
            break;
        }
        if worst < opts.tolerance {
            let va = va.iter().map(|a| a.to_degrees()).collect();
            return Ok(Solution { vm, va, iterations: iteration, mismatch: worst });
        }
        if iteration == opts.max_iterations {
            return Err(Error::NoConvergence { method: "Newton-Raphson", iterations: iteration, mismatch: worst });
        }
        // dS_i/dθ_j = j·V_i·conj(δ_ij·I_i − Y_ij·V_j);
        // dS_i/d|V_j| = V_i·conj(Y_ij·V_j/|V_j|) + δ_ij·conj(I_i)·V_i/|V_i|.
        values.clear();
        for i in 0..n {
            for (j, y) in ybus.row(i) {
                let diag = if i == j { current[i] } else { c64::new(0.0, 0.0) };
                let d_ang = c64::new(0.0, 1.0) * v[i] * (diag - y * v[j]).conj();
                let d_mag = v[i] * (y * v[j] / vm[j]).conj()
                    + if i == j { current[i].conj() * v[i] / vm[i] } else { c64::new(0.0, 0.0) };
                for (r, part) in [(ang_var[i], 0), (mag_var[i], 1)] {
                    if r == usize::MAX {
                        continue;
                    }
                    let pick = |s: c64| if part == 0 { s.re } else { s.im };
                    if ang_var[j] != usize::MAX {
                        values.push(pick(d_ang));
                    }
                    if mag_var[j] != usize::MAX {
                        values.push(pick(d_mag));
                    }
                }
            }
        }
        let jac = SparseColMat::new_from_argsort(symbolic.clone(), &argsort, &values)
            .map_err(|e| lu_error(format!("{e:?}")))?;
        let lu = Lu::try_new_with_symbolic(symbolic_lu.clone(), jac.rb())
            .map_err(|e| lu_error(format!("singular Jacobian at iteration {}: {e:?}", iteration + 1)))?;
        let dx = lu.solve(faer::col::ColRef::from_slice(&rhs));
        for &i in &pvpq {
            va[i] += dx[ang_var[i]];
        }
        for &i in &pq {
            vm[i] += dx[mag_var[i]];
        }
    }
    Err(Error::NoConvergence { method: "Newton-Raphson", iterations: opts.max_iterations, mismatch: f64::NAN })
}

fn lu_error(reason: String) -> Error {
    Error::invalid("power flow", reason)
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    fn solve(file: &str) -> (Case, Solution) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/matpower").join(file);
        let case = Case::load(&path).unwrap();
        let sol = newton_raphson(&case, &Ybus::from_case(&case), Options::default()).unwrap();
        (case, sol)
    }

    /// The stored Vm/Va are rounded published values from another solver,
    /// so they bound a correct solution only loosely (the issue measures
    /// 0.0013 pu / 0.017° on case14 and 0.002 pu / 0.43° on case_ieee30).
    #[test]
    fn solutions_are_near_the_published_voltages() {
        for (file, iters) in [("case14.m", 6), ("case_ieee30.m", 6)] {
            let (case, sol) = solve(file);
            assert!(sol.iterations <= iters, "{file}: {} iterations", sol.iterations);
            for (i, b) in case.buses.iter().enumerate() {
                assert!((sol.vm[i] - b.vm).abs() < 0.003, "{file} bus {}: {} vs {}", b.id, sol.vm[i], b.vm);
                assert!((sol.va[i] - b.va).abs() < 0.5, "{file} bus {}: {}° vs {}°", b.id, sol.va[i], b.va);
            }
        }
    }

    /// A second method: at the solution, the injections computed from the
    /// voltages equal the scheduled ones (the residual is recomputed here
    /// from Y, independently of the Jacobian).
    #[test]
    fn solution_balances_every_bus() {
        let (case, sol) = solve("case_ieee30.m");
        let y = Ybus::from_case(&case);
        let v = sol.phasors();
        let i = y.currents(&v);
        for (k, b) in case.buses.iter().enumerate() {
            let s = v[k] * i[k].conj() * case.base_mva;
            let pg: f64 = case.gens.iter().filter(|g| g.in_service && g.bus == b.id).map(|g| g.pg).sum();
            if b.kind == BusKind::Pq {
                assert!((s.re - (pg - b.pd)).abs() < 1e-6, "bus {} P {}", b.id, s.re);
                assert!((s.im + b.qd).abs() < 1e-6, "bus {} Q {}", b.id, s.im);
            }
        }
    }

    #[test]
    fn divergence_is_an_error() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/matpower/case14.m");
        let mut case = Case::load(&path).unwrap();
        case.buses.iter_mut().for_each(|b| b.pd *= 20.0);
        let err = newton_raphson(&case, &Ybus::from_case(&case), Options::default()).unwrap_err();
        assert!(matches!(err, Error::NoConvergence { .. }), "{err}");
    }
}
