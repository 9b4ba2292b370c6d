//! The loaded power flow's iteration: a chord method on the real Jacobian
//! of the feeder's current balance.
//!
//! At every node, Y·V + Σ s·I_load(v_b) = I_source, where v_b is a load's
//! branch voltage and s its multiplier. A constant-power load draws
//! conj(S/v_b): its current depends on conj(v_b), so its derivative is not
//! one complex number and a complex Y cannot hold it. In real form (Re, Im
//! per node) it is a 2×2 block D. OpenDSS, and this solver before, keep only
//! the rated admittance in Y, which gets the angle part of D right and the
//! magnitude part wrong by twice the load, so the iteration contracted
//! slowly on a loaded feeder (54 iterations on IEEE 8500).
//!
//! J = Y + Σ D, with each D at the voltage it is made at, is factored
//! ([`super::blocklu`]), kept for the next solve while the network it was
//! made on stands (a load change leaves it), and each iteration solves
//!   J·V' = I_source + Σ (D·v_b − s·I(v_b)),
//! whose fixed point is the balance itself, whatever D is; D sets only how
//! fast it contracts. When a step shrinks by less than 4× the one before it
//! with the same J, J is factored again at the present iterate (a Newton
//! step). It stays a fixed point rather than Newton's V − J⁻¹·F(V) because
//! F's Y·V cancels to round-off at a winding that floats on its 1e-12 S
//! anti-float admittance, and J⁻¹ multiplies that round-off by 1e12. From
//! a warm start set afresh (which drops a kept J), J depends on nothing but
//! the solve's own start, network and loads, so such a solve gives the same
//! bits wherever it runs.

use std::sync::{Arc, Mutex};

use faer::c64;

use super::blocklu::{Block, Factors, Pattern, complex_block};
use super::{ANTI_FLOAT, Feeder};
use crate::linalg::czero;
use crate::{Error, Result};

/// Where every entry of Y and of the loads' blocks lands in the factors,
/// made once per feeder topology and shared by clones.
#[derive(Debug)]
pub(super) struct Assembly {
    pattern: Pattern,
    /// Each element's m×m entries' slots, row-major (`u32::MAX`: ground).
    elements: Vec<Vec<u32>>,
    source: Vec<u32>,
    /// Each load's (from, from), (from, to), (to, from), (to, to) slots.
    loads: Vec<[u32; 4]>,
    /// The elements controls change (regulated transformers, capacitors).
    controlled: Vec<usize>,
    /// Y without them, by which elements are open: a solve then copies it
    /// and stamps only the few elements a tap or a bank moved.
    fixed: Mutex<Option<(OpenKey, Arc<Vec<Block>>)>>,
}

/// A factored J, its loads' blocks, and the network it was made on, to go
/// on iterating with while that network stands (a load change leaves it).
#[derive(Clone, Debug)]
pub(super) struct Carry {
    lu: Factors,
    blocks: Vec<Block>,
    open: OpenKey,
    /// Each controlled element's admittance as J holds it (`None`: open).
    stamped: Vec<Option<Vec<c64>>>,
}

/// Which elements are open, as bits ([`open_key`]).
type OpenKey = Vec<u64>;

fn open_key(f: &Feeder) -> OpenKey {
    f.elements.chunks(64).map(|c| c.iter().enumerate().fold(0u64, |m, (i, e)| m | (u64::from(e.open) << i))).collect()
}

const GROUND: u32 = u32::MAX;

fn node_v(v: &[c64], n: Option<usize>) -> c64 {
    n.map_or(czero(), |k| v[k])
}

/// Adds an element's entries `y` into their `slots`.
fn stamp(val: &mut [Block], slots: &[u32], y: &[c64]) {
    for (&s, &y) in slots.iter().zip(y) {
        if s != GROUND {
            let b = complex_block(y);
            (0..4).for_each(|c| val[s as usize][c] += b[c]);
        }
    }
}

impl Assembly {
    pub(super) fn new(f: &Feeder) -> Result<Self> {
        let square = |nodes: &[Option<usize>]| -> Vec<(Option<usize>, Option<usize>)> {
            nodes.iter().flat_map(|&a| nodes.iter().map(move |&b| (a, b))).collect()
        };
        let mut pairs: Vec<(usize, usize)> = Vec::new();
        let mut add = |nodes: &[Option<usize>]| {
            pairs.extend(square(nodes).into_iter().filter_map(|(a, b)| Some((a?, b?))));
        };
        f.elements.iter().for_each(|e| add(&e.nodes));
        add(&f.source.nodes);
        f.loads.iter().for_each(|l| add(&[l.from, l.to]));
        let pattern = Pattern::new(f.nodes.len(), pairs)?;
        let slots = |nodes: &[Option<usize>]| -> Vec<u32> {
            square(nodes)
                .into_iter()
                .map(|(a, b)| match (a, b) {
                    (Some(a), Some(b)) => pattern.slot(a, b).map_or(GROUND, |s| s as u32),
                    _ => GROUND,
                })
                .collect()
        };
        let elements = f.elements.iter().map(|e| slots(&e.nodes)).collect();
        let source = slots(&f.source.nodes);
        let loads = f
            .loads
            .iter()
            .map(|l| {
                let s = slots(&[l.from, l.to]);
                [s[0], s[1], s[2], s[3]]
            })
            .collect();
        let regulated = f.regulators.iter().map(|r| f.transformers[r.transformer].element);
        let mut controlled: Vec<usize> = regulated.chain(f.capacitors.iter().map(|c| c.element)).collect();
        controlled.sort_unstable();
        controlled.dedup();
        Ok(Self { pattern, elements, source, loads, controlled, fixed: Mutex::default() })
    }

    pub(super) fn nodes(&self) -> usize {
        self.pattern.nodes()
    }

    /// Y's values into `val`: the fixed part (made once per set of open
    /// elements), then the controlled elements as they are now.
    fn admittance(&self, f: &Feeder, val: &mut Vec<Block>) {
        let fixed = {
            let key = open_key(f);
            let mut slot = self.fixed.lock().unwrap_or_else(|p| p.into_inner());
            match slot.as_ref() {
                Some((k, y)) if *k == key => y.clone(),
                _ => {
                    let y = Arc::new(self.assemble_fixed(f));
                    *slot = Some((key, y.clone()));
                    y
                }
            }
        };
        val.clear();
        val.extend_from_slice(&fixed);
        for &k in &self.controlled {
            let e = &f.elements[k];
            if !e.open {
                stamp(val, &self.elements[k], &e.y);
            }
        }
    }

    /// Y without the controlled elements: the rest, the source, the
    /// anti-float admittance.
    fn assemble_fixed(&self, f: &Feeder) -> Vec<Block> {
        let mut val = self.pattern.zeros();
        for (k, (e, slots)) in f.elements.iter().zip(&self.elements).enumerate() {
            if !e.open && self.controlled.binary_search(&k).is_err() {
                stamp(&mut val, slots, &e.y);
            }
        }
        stamp(&mut val, &self.source, &f.source.y);
        for k in 0..self.nodes() {
            let s = self.pattern.slot(k, k).expect("the diagonal is in every pattern");
            val[s][0] += ANTI_FLOAT;
            val[s][3] += ANTI_FLOAT;
        }
        val
    }

    /// Y's factors (the unloaded network).
    pub(super) fn factor_y(&self, f: &Feeder) -> Result<Factors> {
        let mut val = Vec::new();
        self.admittance(f, &mut val);
        self.pattern.factor(val, |k| f.node_name(k))
    }

    /// Each controlled element's admittance now (`None`: open).
    fn controlled_now(&self, f: &Feeder) -> Vec<Option<Vec<c64>>> {
        self.controlled.iter().map(|&k| (!f.elements[k].open).then(|| f.elements[k].y.clone())).collect()
    }

    /// J = Y + Σ D at voltages `v`, factored, with each load's D (times its
    /// scale); `spent` lends its buffers.
    fn jacobian(&self, f: &Feeder, v: &[c64], spent: Option<Carry>) -> Result<Carry> {
        let (mut val, mut blocks) = spent.map_or_else(Default::default, |c| (c.lu.into_values(), c.blocks));
        self.admittance(f, &mut val);
        blocks.clear();
        for (l, slots) in f.loads.iter().zip(&self.loads) {
            let d = l.derivative(node_v(v, l.from) - node_v(v, l.to)).map(|x| x * f.scale(l));
            for (&s, sign) in slots.iter().zip([1.0, -1.0, -1.0, 1.0]) {
                if s != GROUND {
                    (0..4).for_each(|c| val[s as usize][c] += sign * d[c]);
                }
            }
            blocks.push(d);
        }
        let lu = self.pattern.factor(val, |k| f.node_name(k))?;
        Ok(Carry { lu, blocks, open: open_key(f), stamped: self.controlled_now(f) })
    }

    /// Whether `c` was made on the network as it is now: a carried J
    /// must hold today's Y, since the iteration's fixed point is the
    /// balance only for J = Y + Σ D. (Taking a control's move up on the
    /// right side instead, as (Y_J − Y)·v, contracted badly on IEEE 8500,
    /// a step of 40% at the secondaries after four regulators moved.)
    fn fits(&self, f: &Feeder, c: &Carry) -> bool {
        c.blocks.len() == f.loads.len()
            && c.open == open_key(f)
            && self.controlled.iter().zip(&c.stamped).all(|(&k, then)| {
                let e = &f.elements[k];
                then.as_ref() == (!e.open).then_some(&e.y)
            })
    }

    /// Solves with Y's factors: the unloaded flow's voltages.
    pub(super) fn solve(&self, lu: &Factors, b: &[c64]) -> Vec<c64> {
        let mut x: Vec<[f64; 2]> = b.iter().map(|c| [c.re, c.im]).collect();
        lu.solve_in_place(&self.pattern, &mut x, &mut Vec::new());
        x.into_iter().map(|[re, im]| c64::new(re, im)).collect()
    }

    /// Iterates from `v` to the balance at the feeder's present network and
    /// loads. Returns the voltages, the iterations and how many times J
    /// was factored.
    /// `carry` holds a J made earlier, to go on with if the network has not
    /// changed since (after a load change, or a flow taken on to a tighter
    /// tolerance); it is left holding the J this call ended with.
    pub(super) fn iterate(
        &self,
        f: &Feeder,
        mut v: Vec<c64>,
        i_src: &[c64],
        tolerance: f64,
        max_iterations: usize,
        carry: &mut Option<Carry>,
    ) -> Result<(Vec<c64>, usize, usize)> {
        let mut factored = 0;
        let mut j = match carry.take() {
            Some(c) if self.fits(f, &c) => c,
            spent => {
                factored += 1;
                self.jacobian(f, &v, spent)?
            }
        };
        let mut scratch = Vec::with_capacity(v.len());
        let mut rhs = vec![[0.0; 2]; v.len()];
        let (mut worst, mut previous) = (f64::NAN, f64::INFINITY);
        for iteration in 1..=max_iterations {
            if worst > 0.25 * previous {
                j = self.jacobian(f, &v, Some(j))?;
                factored += 1;
                // A J's rate shows only over two of its own steps: judged
                // on the step before it too, IEEE 8500 refactored twice
                // after a load change where once does.
                worst = f64::NAN;
            }
            for (r, i) in rhs.iter_mut().zip(i_src) {
                *r = [i.re, i.im];
            }
            for (l, d) in f.loads.iter().zip(&j.blocks) {
                let vb = node_v(&v, l.from) - node_v(&v, l.to);
                let i = l.current(vb) * f.scale(l);
                let re = d[0] * vb.re + d[1] * vb.im - i.re;
                let im = d[2] * vb.re + d[3] * vb.im - i.im;
                if let Some(a) = l.from {
                    rhs[a][0] += re;
                    rhs[a][1] += im;
                }
                if let Some(c) = l.to {
                    rhs[c][0] -= re;
                    rhs[c][1] -= im;
                }
            }
            j.lu.solve_in_place(&self.pattern, &mut rhs, &mut scratch);
            previous = if worst.is_nan() { f64::INFINITY } else { worst };
            // Squared, to spare a hypot per node.
            let mut worst2 = 0.0f64;
            for (vk, x) in v.iter_mut().zip(&rhs) {
                let x = c64::new(x[0], x[1]);
                worst2 = worst2.max((x - *vk).norm_sqr() / vk.norm_sqr().max(1.0));
                *vk = x;
            }
            worst = worst2.sqrt();
            if !worst.is_finite() {
                break;
            }
            if worst < tolerance {
                *carry = Some(j);
                return Ok((v, iteration, factored));
            }
        }
        Err(Error::NoConvergence { method: "current injection (chord)", iterations: max_iterations, mismatch: worst })
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    /// On IEEE 8500 a 20% load change converges in a handful of iterations
    /// (the rated-admittance iteration took 54), starting from the J the
    /// last solve ended with and factoring once more, and to the solution a
    /// cold start reaches: J sets the path, never the answer.
    #[test]
    fn a_load_change_on_ieee8500_converges_in_few_iterations() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/8500-Node/Master.dss");
        let mut f = Feeder::load(&path).unwrap();
        f.controls_off = true;
        f.set_load_multiplier(0.9).unwrap();
        f.solve().unwrap();
        f.set_load_multiplier(1.08).unwrap();
        let warm = f.solve().unwrap();
        println!("{} iterations, {} factorizations after the load change", warm.iterations, warm.factorizations);
        assert!(warm.iterations <= 12, "{} iterations", warm.iterations);
        // The old J contracts slowly at first; one Newton step mends it.
        assert_eq!(warm.factorizations, 1);
        f.set_warm_start(None).unwrap();
        let cold = f.solve().unwrap();
        println!("cold: {} iterations, {} factorizations", cold.iterations, cold.factorizations);
        assert!(cold.factorizations >= 1);
        // With nothing changed, the next solve goes on with the J this one
        // ended with (as OpenDSS with its factored Y): no factorization.
        let again = f.solve().unwrap();
        assert_eq!((again.iterations, again.factorizations), (1, 0));
        let worst = warm.v.iter().zip(&cold.v).map(|(a, b)| (a - b).norm() / b.norm().max(1.0)).fold(0.0, f64::max);
        assert!(worst < 1e-7, "warm and cold differ by {worst:.2e}");
    }
}
