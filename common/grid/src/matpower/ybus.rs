//! The bus admittance matrix of a MATPOWER case, built as MATPOWER's
//! `makeYbus` builds it (π model, off-nominal tap and phase shift on the
//! from side, bus shunts in MW/MVAr at 1 pu), and the per-branch admittances
//! that turn voltages into branch currents.

use std::collections::BTreeMap;

use faer::c64;

use super::Case;

/// One in-service branch's two-port admittances, per unit:
/// `I_from = yff·V_from + yft·V_to`, `I_to = ytf·V_from + ytt·V_to`.
#[derive(Clone, Copy, Debug)]
pub struct BranchY {
    pub from: usize,
    pub to: usize,
    pub yff: c64,
    pub yft: c64,
    pub ytf: c64,
    pub ytt: c64,
}

/// A sparse square complex matrix in compressed rows, columns sorted.
#[derive(Clone, Debug)]
pub struct Ybus {
    pub n: usize,
    pub row_start: Vec<usize>,
    pub col: Vec<usize>,
    pub val: Vec<c64>,
    pub branches: Vec<BranchY>,
}

impl Ybus {
    pub fn from_case(case: &Case) -> Self {
        let index: BTreeMap<u32, usize> = case.buses.iter().enumerate().map(|(i, b)| (b.id, i)).collect();
        let n = case.buses.len();
        let mut entries: BTreeMap<(usize, usize), c64> = BTreeMap::new();
        let mut add = |i: usize, j: usize, y: c64| *entries.entry((i, j)).or_insert(c64::new(0.0, 0.0)) += y;
        let mut branches = Vec::new();
        for br in case.branches.iter().filter(|b| b.in_service) {
            let (f, t) = (index[&br.from], index[&br.to]);
            let ys = c64::new(1.0, 0.0) / c64::new(br.r, br.x);
            let ratio = if br.ratio == 0.0 { 1.0 } else { br.ratio };
            let tap = c64::from_polar(ratio, br.angle.to_radians());
            let ytt = ys + c64::new(0.0, br.b / 2.0);
            let y =
                BranchY { from: f, to: t, yff: ytt / (tap * tap.conj()), yft: -ys / tap.conj(), ytf: -ys / tap, ytt };
            add(f, f, y.yff);
            add(f, t, y.yft);
            add(t, f, y.ytf);
            add(t, t, y.ytt);
            branches.push(y);
        }
        for (i, b) in case.buses.iter().enumerate() {
            add(i, i, c64::new(b.gs, b.bs) / case.base_mva);
        }
        let mut row_start = vec![0; n + 1];
        let (mut col, mut val) = (Vec::with_capacity(entries.len()), Vec::with_capacity(entries.len()));
        for (&(i, j), &y) in &entries {
            row_start[i + 1] += 1;
            col.push(j);
            val.push(y);
        }
        for i in 0..n {
            row_start[i + 1] += row_start[i];
        }
        Self { n, row_start, col, val, branches }
    }

    /// Row `i`'s stored entries as (column, value).
    pub fn row(&self, i: usize) -> impl Iterator<Item = (usize, c64)> + '_ {
        let r = self.row_start[i]..self.row_start[i + 1];
        self.col[r.clone()].iter().copied().zip(self.val[r].iter().copied())
    }

    /// The injected currents `Y·V`.
    pub fn currents(&self, v: &[c64]) -> Vec<c64> {
        (0..self.n).map(|i| self.row(i).map(|(j, y)| y * v[j]).sum()).collect()
    }
}
