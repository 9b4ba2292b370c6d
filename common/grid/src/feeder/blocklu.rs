//! Sparse LU of a matrix of 2×2 real blocks on a symmetric node pattern:
//! a feeder's admittance matrix (each complex entry g + jb is the block
//! [g −b; b g]) or the power flow's real Jacobian, whose loads add blocks
//! no complex number holds.
//!
//! Nodes are eliminated in approximate-minimum-degree order (faer's AMD)
//! and each node's 2×2 block is its pivot, with no pivoting across nodes:
//! an admittance matrix is dominated by its diagonal blocks, and a radial
//! feeder eliminated leaves first fills almost nothing. A general sparse
//! LU with partial pivoting (faer's `sp_lu`, used before) picks rows by the
//! size of single reals, which on a mostly reactive network swaps rows
//! within and across blocks and filled IEEE 8500's factors ~20× (1.8 ms per
//! solve against ~0.1 ms here).
//!
//! The pattern (order, fill, and where each entry and update lands) is made
//! once per topology; numeric factors are then a gather and one pass of
//! block updates.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::SymbolicSparseColMatRef;

use crate::{Error, Result};

pub type Block = [f64; 4];

fn mul(a: &Block, b: &Block) -> Block {
    [a[0] * b[0] + a[1] * b[2], a[0] * b[1] + a[1] * b[3], a[2] * b[0] + a[3] * b[2], a[2] * b[1] + a[3] * b[3]]
}

fn apply(a: &Block, x: [f64; 2]) -> [f64; 2] {
    [a[0] * x[0] + a[1] * x[1], a[2] * x[0] + a[3] * x[1]]
}

fn inverse(a: &Block) -> Option<Block> {
    let det = a[0] * a[3] - a[1] * a[2];
    let inv = [a[3] / det, -a[1] / det, -a[2] / det, a[0] / det];
    (det != 0.0 && inv.iter().all(|x| x.is_finite())).then_some(inv)
}

/// A complex number as the real block that multiplies (re, im).
pub fn complex_block(y: faer::c64) -> Block {
    [y.re, -y.im, y.im, y.re]
}

/// The symbolic factorization: elimination order, the filled pattern, and
/// the slot of every entry.
#[derive(Debug)]
pub struct Pattern {
    /// `position[node]`: where the node is eliminated; `order` its inverse.
    position: Vec<usize>,
    order: Vec<usize>,
    /// Positions after k joined to k in the filled graph: `rows[ptr[k]..ptr[k+1]]`, ascending.
    ptr: Vec<usize>,
    rows: Vec<u32>,
    /// For pivot k, the slot of each (t, s) pair of its rows, t-major.
    plan: Vec<u32>,
    plan_ptr: Vec<usize>,
}

impl Pattern {
    /// The pattern of an `n`-node matrix with an entry at every (a, b) of
    /// `pairs` (either order; the diagonal is always there).
    pub fn new(n: usize, pairs: impl IntoIterator<Item = (usize, usize)>) -> Result<Self> {
        let mut adj: Vec<Vec<usize>> = vec![Vec::new(); n];
        for (a, b) in pairs {
            if a != b {
                adj[a].push(b);
                adj[b].push(a);
            }
        }
        adj.iter_mut().for_each(|a| {
            a.sort_unstable();
            a.dedup();
        });
        let order = amd_order(&adj)?;
        let mut position = vec![0; n];
        order.iter().enumerate().for_each(|(k, &node)| position[node] = k);
        // Fill by the elimination tree: a pivot's later rows pass to its parent.
        let mut sets: Vec<Vec<usize>> = (0..n)
            .map(|k| {
                let mut s: Vec<usize> = adj[order[k]].iter().map(|&b| position[b]).filter(|&p| p > k).collect();
                s.sort_unstable();
                s
            })
            .collect();
        for k in 0..n {
            let Some(&parent) = sets[k].first() else { continue };
            let pass: Vec<usize> = sets[k][1..].to_vec();
            let merged = merge(&sets[parent], &pass);
            sets[parent] = merged;
        }
        if n >= u32::MAX as usize {
            return Err(Error::invalid("power flow", format!("{n} nodes is too many")));
        }
        let mut ptr = vec![0];
        let mut rows = Vec::new();
        for s in &sets {
            rows.extend(s.iter().map(|&x| x as u32));
            ptr.push(rows.len());
        }
        let mut p = Self { position, order, ptr, rows, plan: Vec::new(), plan_ptr: vec![0] };
        let mut plan = Vec::new();
        for k in 0..n {
            let r = &p.rows[p.ptr[k]..p.ptr[k + 1]];
            for &q in r {
                for &s in r {
                    let slot = p.slot_at(q as usize, s as usize);
                    plan.push(u32::try_from(slot).map_err(|_| Error::invalid("power flow", "too many entries"))?);
                }
            }
            p.plan_ptr.push(plan.len());
        }
        p.plan = plan;
        Ok(p)
    }

    pub fn nodes(&self) -> usize {
        self.order.len()
    }

    /// Blocks a factor holds: the diagonal, then L's and U's off-diagonals.
    fn slots(&self) -> usize {
        self.nodes() + 2 * self.rows.len()
    }

    /// The slot of entry (row position q, column position s).
    fn slot_at(&self, q: usize, s: usize) -> usize {
        use std::cmp::Ordering::*;
        let find = |k: usize, x: usize| {
            let r = &self.rows[self.ptr[k]..self.ptr[k + 1]];
            self.ptr[k] + r.binary_search(&(x as u32)).expect("in the filled pattern")
        };
        match q.cmp(&s) {
            Equal => q,
            Greater => self.nodes() + find(s, q),
            Less => self.nodes() + self.rows.len() + find(q, s),
        }
    }

    /// The slot of entry (node a, node b), for assembling; `None` where the
    /// pattern has no entry.
    pub fn slot(&self, a: usize, b: usize) -> Option<usize> {
        let (q, s) = (self.position[a], self.position[b]);
        let k = q.min(s);
        let x = q.max(s);
        (q == s || self.rows[self.ptr[k]..self.ptr[k + 1]].binary_search(&(x as u32)).is_ok())
            .then(|| self.slot_at(q, s))
    }

    /// Zeroed values to assemble into, one block per slot.
    pub fn zeros(&self) -> Vec<Block> {
        vec![[0.0; 4]; self.slots()]
    }

    /// Factors assembled values (by [`Pattern::slot`]) in place: the
    /// diagonal slots become the pivots' inverses, L's are divided by their
    /// pivots, U's stay. `name(node)` names a node whose pivot is singular.
    pub fn factor(&self, mut val: Vec<Block>, name: impl Fn(usize) -> String) -> Result<Factors> {
        let n = self.nodes();
        let (lower, upper) = (n, n + self.rows.len());
        for k in 0..n {
            let Some(pinv) = inverse(&val[k]) else {
                return Err(Error::invalid("power flow", format!("singular at node {}", name(self.order[k]))));
            };
            val[k] = pinv;
            let range = self.ptr[k]..self.ptr[k + 1];
            for t in range.clone() {
                val[lower + t] = mul(&val[lower + t], &pinv);
            }
            let len = range.len();
            let plan = &self.plan[self.plan_ptr[k]..self.plan_ptr[k + 1]];
            for (i, t) in range.clone().enumerate() {
                let l = val[lower + t];
                for (j, s) in range.clone().enumerate() {
                    let d = mul(&l, &val[upper + s]);
                    let dst = &mut val[plan[i * len + j] as usize];
                    (0..4).for_each(|c| dst[c] -= d[c]);
                }
            }
        }
        Ok(Factors { val })
    }
}

/// Merges two ascending lists without repeats.
fn merge(a: &[usize], b: &[usize]) -> Vec<usize> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() || j < b.len() {
        let x = match (a.get(i), b.get(j)) {
            (Some(&x), Some(&y)) if x <= y => {
                i += 1;
                if x == y {
                    j += 1;
                }
                x
            }
            (_, Some(&y)) => {
                j += 1;
                y
            }
            (Some(&x), None) => {
                i += 1;
                x
            }
            (None, None) => unreachable!(),
        };
        out.push(x);
    }
    out
}

/// faer's AMD order of a symmetric pattern given as adjacency lists.
fn amd_order(adj: &[Vec<usize>]) -> Result<Vec<usize>> {
    let n = adj.len();
    let mut col_ptr = vec![0usize];
    let mut row_idx = Vec::new();
    for a in adj {
        row_idx.extend_from_slice(a);
        col_ptr.push(row_idx.len());
    }
    let pattern = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx);
    let (mut perm, mut inv) = (vec![0usize; n], vec![0usize; n]);
    let mut buf = MemBuffer::new(faer::sparse::linalg::amd::order_scratch::<usize>(n, row_idx.len()));
    faer::sparse::linalg::amd::order(&mut perm, &mut inv, pattern, Default::default(), MemStack::new(&mut buf))
        .map_err(|e| Error::invalid("power flow", format!("ordering: {e:?}")))?;
    Ok(perm)
}

/// Numeric factors of a [`Pattern`], in its slots: the pivots' inverses,
/// unit-lower L's off-diagonal blocks, and U's.
#[derive(Clone, Debug)]
pub struct Factors {
    val: Vec<Block>,
}

impl Factors {
    /// Gives the storage back, to assemble the next factors into without
    /// allocating.
    pub fn into_values(self) -> Vec<Block> {
        self.val
    }

    /// Solves A·x = b in place, `b` by node as (re, im) pairs; `y` is scratch.
    pub fn solve_in_place(&self, p: &Pattern, b: &mut [[f64; 2]], y: &mut Vec<[f64; 2]>) {
        let n = p.nodes();
        let (pivots, rest) = self.val.split_at(n);
        let (lower, upper) = rest.split_at(p.rows.len());
        y.clear();
        y.extend(p.order.iter().map(|&node| b[node]));
        for k in 0..n {
            let (range, yk) = (p.ptr[k]..p.ptr[k + 1], y[k]);
            for (&q, l) in p.rows[range.clone()].iter().zip(&lower[range]) {
                let d = apply(l, yk);
                let yq = &mut y[q as usize];
                yq[0] -= d[0];
                yq[1] -= d[1];
            }
        }
        for k in (0..n).rev() {
            let range = p.ptr[k]..p.ptr[k + 1];
            let mut r = y[k];
            for (&q, u) in p.rows[range.clone()].iter().zip(&upper[range]) {
                let d = apply(u, y[q as usize]);
                r[0] -= d[0];
                r[1] -= d[1];
            }
            y[k] = apply(&pivots[k], r);
        }
        for (&node, yk) in p.order.iter().zip(y.iter()) {
            b[node] = *yk;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against faer's dense LU on a random block matrix with a sparse,
    /// meshed pattern (so that elimination fills).
    #[test]
    fn solves_a_meshed_block_system_as_dense_lu_does() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let n = 60;
        let mut pairs: Vec<(usize, usize)> = (1..n).map(|k| (k, rng.random_range(0..k))).collect();
        pairs.extend((0..15).map(|_| (rng.random_range(0..n), rng.random_range(0..n))));
        let p = Pattern::new(n, pairs.clone()).unwrap();
        let mut dense = faer::Mat::<f64>::zeros(2 * n, 2 * n);
        let mut val = p.zeros();
        let mut add = |a: usize, b: usize, blk: Block, val: &mut Vec<Block>| {
            let s = p.slot(a, b).unwrap();
            (0..4).for_each(|c| val[s][c] += blk[c]);
            (0..4).for_each(|c| dense[(2 * a + c / 2, 2 * b + c % 2)] += blk[c]);
        };
        for &(a, b) in &pairs {
            let blk: Block = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            let blk2: Block = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
            add(a, b, blk, &mut val);
            add(b, a, blk2, &mut val);
        }
        for a in 0..n {
            add(a, a, [8.0, 0.5, -0.5, 8.0], &mut val);
        }
        let f = p.factor(val, |k| k.to_string()).unwrap();
        let mut b: Vec<[f64; 2]> = (0..n).map(|_| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)]).collect();
        let rhs = faer::Mat::<f64>::from_fn(2 * n, 1, |i, _| b[i / 2][i % 2]);
        f.solve_in_place(&p, &mut b, &mut Vec::new());
        use faer::linalg::solvers::Solve;
        let x = dense.partial_piv_lu().solve(&rhs);
        let worst = (0..2 * n).map(|i| (x[(i, 0)] - b[i / 2][i % 2]).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-12, "{worst:.3e}");
        let mut unique: Vec<(usize, usize)> =
            pairs.iter().filter(|(a, b)| a != b).map(|&(a, b)| (a.min(b), a.max(b))).collect();
        unique.sort_unstable();
        unique.dedup();
        assert!(p.rows.len() > unique.len(), "the pattern should have filled");
    }
}
