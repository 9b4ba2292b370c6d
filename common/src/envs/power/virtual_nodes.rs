//! IMSM's compact latent on a large feeder: k virtual nodes, the leading
//! modes of the solved grid states over drawn episodes (a proper
//! orthogonal decomposition, weighted by what the sensors read).
//!
//! The Kron latent (the kept nodes' per-unit voltages, complex) is exact
//! but large: 4 786 reals on IEEE 8500. What moves the state from one
//! episode to the next is one real number per load (its factor, on P and Q
//! together) and the profile's time, through a near-linear network. So the
//! states are x ≈ Σⱼ wⱼ·bⱼ with complex modes bⱼ and *real* weights wⱼ, the
//! latent: about one weight per load holds a draw, and g(w) = H·B·w stays
//! linear. Complex weights (the first version) spend two reals on a
//! direction that one real spans.
//!
//! B is fitted to the readings, each row in its own scale, not to the
//! voltages: a current row reads a small difference of voltages times a
//! large admittance, and modes fitted to the voltages missed 14% of IEEE
//! 123's readings at k = 8. The snapshots are not centred, so the first
//! mode carries the feeder's profile and no offset is needed. g is
//! approximate below one mode per load; [`Fit`] says how much of held-out
//! draws' readings the modes miss.
//!
//! Each mode is scaled so that a weight reads about 1, and its sign fixed
//! (its largest entry's real part positive, the first one on a tie), so
//! that every process fits the same coordinates from the same seeds.

use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, c64};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::config::PowerConfig;
use super::grid::{BusRows, Grid, Row};
use crate::{Error, Result};

/// The draws the modes are fitted on, and the held-out ones that measure
/// them, come from these seeds: every process fits the same modes.
const FIT_SEED: u64 = 0x5EED_0F11;
const HELD_OUT_SEED: u64 = 0x5EED_0F12;

/// k virtual nodes over a grid of m states.
#[derive(Clone, Debug)]
pub struct VirtualNodes {
    k: usize,
    m: usize,
    /// B, m × k over the m grid states, row p (state p) contiguous.
    modes: Vec<c64>,
    /// P = Hᴴ·S²·H·B, m × k as B: the best weights of x solve N·w = Re(Pᴴ·x).
    project: Vec<c64>,
    /// N = Re((S·H·B)ᴴ·(S·H·B)), k × k, inverted.
    normal_inverse: Mat<f64>,
    /// S: each row's weight, 1 / its RMS reading over the snapshots, so that
    /// every reading counts in its own scale (see [`row_scales`]).
    scale: Vec<f64>,
    /// How well the modes hold held-out draws (see [`Fit`]).
    pub fit: Fit,
}

/// What k modes miss of draws they were not fitted on: the relative RMS
/// error of x − B·w* and of S·H·(x − B·w*) over every bus's rows (each
/// row in its own scale, S), w* the best weights.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Fit {
    pub snapshots: usize,
    pub held_out: usize,
    /// Draws passed over because their flow did not converge.
    pub skipped: usize,
    pub voltage_rms: f64,
    pub reading_rms: f64,
}

impl VirtualNodes {
    /// How many draws k modes are fitted on.
    pub fn snapshots(k: usize) -> usize {
        k + k / 2 + 64
    }

    /// Draws [`VirtualNodes::snapshots`] episodes' loads under `cfg` (a time
    /// and a factor per load, solved with the environment's controls), fits
    /// k modes to their states, and measures them on 32 more.
    pub fn draw(grid: &Grid, cfg: &PowerConfig, k: usize) -> Result<Self> {
        let m = grid.latent.len();
        if k == 0 || k > m {
            return Err(Error::config(
                "intrinsic.physics.virtual_nodes",
                format!("must be in 1..={m}: {} has {m} nodes after Kron reduction", grid.name),
            ));
        }
        // The rows g reads: with the controls acting, not those into a
        // regulated transformer (see `PowerPhysics`).
        let rows: Vec<BusRows> = grid
            .rows
            .iter()
            .map(|b| BusRows { rows: b.rows.iter().filter(|r| !(cfg.controls && r.tapped)).cloned().collect(), ..*b })
            .collect();
        let (fitted, a) = states(grid, cfg, Self::snapshots(k), FIT_SEED)?;
        let mut v = Self::fit(&rows, &fitted, k)?;
        let (held, b) = states(grid, cfg, 32, HELD_OUT_SEED)?;
        v.fit = v.measure(&rows, &held);
        v.fit.skipped = a + b;
        Ok(v)
    }

    /// The k modes that best hold the snapshots' readings (each snapshot
    /// the per-unit grid states x, read by every bus's rows H, each row
    /// weighted by S): with G = Re((S·H·X)ᴴ·(S·H·X)) = V·Λ·Vᵀ over the draws,
    /// B = X·V_k·Λ_k^(−1/2)·√R (R rows), so that S·H·B has orthogonal
    /// columns of norm √R. G's size is the draws', not the rows'.
    pub fn fit(rows: &[BusRows], snapshots: &[Vec<c64>], k: usize) -> Result<Self> {
        let field = "intrinsic.physics.virtual_nodes";
        let m = snapshots.first().map_or(0, Vec::len);
        let s = snapshots.len();
        if k == 0 || k > m.min(s) || snapshots.iter().any(|x| x.len() != m) {
            return Err(Error::config(field, format!("{k} modes from {s} draws of {m} states")));
        }
        let h: Vec<&Row> = rows.iter().flat_map(|b| &b.rows).collect();
        let scale = row_scales(&h, snapshots);
        let r = h.len().max(1) as f64;
        let mut gram = Mat::<f64>::zeros(s, s);
        for (block, scale) in h.chunks(512).zip(scale.chunks(512)) {
            // Re(yᴴy) = [Re y; Im y]ᵀ·[Re y; Im y].
            let n = block.len();
            let y = Mat::<f64>::from_fn(2 * n, s, |i, j| {
                let v = read(block[i % n], &snapshots[j]) * scale[i % n];
                if i < n { v.re } else { v.im }
            });
            gram += y.transpose() * &y;
        }
        let eig = gram
            .self_adjoint_eigen(faer::Side::Lower)
            .map_err(|e| Error::State(format!("virtual nodes: the eigensolver failed: {e:?}")))?;
        let (vecs, vals) = (eig.U(), eig.S().column_vector());
        let top = vals[s - 1];
        // Largest first; the draws must carry each mode above round-off.
        if let Some(j) = (0..k).find(|&j| !(vals[s - 1 - j] > 1e-12 * top && vals[s - 1 - j].is_finite())) {
            return Err(Error::config(field, format!("the draws hold only {j} modes' worth of readings, not {k}")));
        }
        let lead = Mat::<f64>::from_fn(s, k, |t, j| vecs[(t, s - 1 - j)] * (r / vals[s - 1 - j]).sqrt());
        // B = X·lead, by blocks of states: X's real and imaginary parts.
        let mut modes = vec![c64::new(0.0, 0.0); m * k];
        for start in (0..m).step_by(512) {
            let n = 512.min(m - start);
            let re = Mat::<f64>::from_fn(n, s, |i, t| snapshots[t][start + i].re) * &lead;
            let im = Mat::<f64>::from_fn(n, s, |i, t| snapshots[t][start + i].im) * &lead;
            for i in 0..n {
                for j in 0..k {
                    modes[(start + i) * k + j] = c64::new(re[(i, j)], im[(i, j)]);
                }
            }
        }
        let mut flip = vec![1.0; k];
        for (j, f) in flip.iter_mut().enumerate() {
            let big = (0..m).fold(0, |a, i| if modes[i * k + j].re.abs() > modes[a * k + j].re.abs() { i } else { a });
            if modes[big * k + j].re < 0.0 {
                *f = -1.0;
                (0..m).for_each(|i| modes[i * k + j] = -modes[i * k + j]);
            }
        }
        let mut project = vec![c64::new(0.0, 0.0); m * k];
        let mut b = vec![c64::new(0.0, 0.0); m];
        for j in 0..k {
            (0..m).for_each(|i| b[i] = modes[i * k + j]);
            for (row, &sr) in h.iter().zip(&scale) {
                let y = read(row, &b) * (sr * sr);
                row.coeffs.iter().for_each(|&(i, c)| project[i as usize * k + j] += c.conj() * y);
            }
        }
        // The weights are a least-squares fit on S·H·B, made explicit: N =
        // Re(Bᴴ·P) is R·I only to the accuracy of the trailing modes.
        let part = |v: &[c64], f: fn(&c64) -> f64| Mat::<f64>::from_fn(m, k, |i, j| f(&v[i * k + j]));
        let (br, bi) = (part(&modes, |c| c.re), part(&modes, |c| c.im));
        let (pr, pi) = (part(&project, |c| c.re), part(&project, |c| c.im));
        let normal = br.transpose() * &pr + bi.transpose() * &pi;
        let normal_inverse = normal.partial_piv_lu().inverse();
        let fit = Fit { snapshots: s, held_out: 0, skipped: 0, voltage_rms: f64::NAN, reading_rms: f64::NAN };
        Ok(Self { k, m, modes, project, normal_inverse, scale, fit })
    }

    /// The number of weights, k.
    pub fn len(&self) -> usize {
        self.k
    }

    pub fn is_empty(&self) -> bool {
        self.k == 0
    }

    /// State p's row of B: x_p = Σⱼ B_pj·w_j.
    pub fn mode_row(&self, p: usize) -> &[c64] {
        &self.modes[p * self.k..(p + 1) * self.k]
    }

    /// The best weights of grid states x: those whose readings S·H·B·w are
    /// nearest S·H·x.
    pub fn weights(&self, x: &[c64]) -> Vec<f64> {
        let mut rhs = vec![0.0; self.k];
        for (p, &xp) in x.iter().enumerate() {
            for (r, q) in rhs.iter_mut().zip(&self.project[p * self.k..(p + 1) * self.k]) {
                *r += (q.conj() * xp).re;
            }
        }
        (0..self.k).map(|a| (0..self.k).map(|b| self.normal_inverse[(a, b)] * rhs[b]).sum()).collect()
    }

    /// The grid states B·w.
    pub fn rebuild(&self, w: &[f64]) -> Vec<c64> {
        (0..self.m).map(|p| self.mode_row(p).iter().zip(w).map(|(b, &w)| b * w).sum()).collect()
    }

    /// What the modes miss of `held` (grid states), in the states and in
    /// the readings of every bus's `rows`.
    pub fn measure(&self, rows: &[BusRows], held: &[Vec<c64>]) -> Fit {
        let (mut dv, mut v, mut dr, mut r) = (0.0, 0.0, 0.0, 0.0);
        for x in held {
            let xb = self.rebuild(&self.weights(x));
            for (a, b) in x.iter().zip(&xb) {
                dv += (a - b).norm_sqr();
                v += a.norm_sqr();
            }
            for (row, &sr) in rows.iter().flat_map(|b| &b.rows).zip(&self.scale) {
                let (a, b) = (read(row, x), read(row, &xb));
                dr += (a - b).norm_sqr() * sr * sr;
                r += a.norm_sqr() * sr * sr;
            }
        }
        Fit {
            snapshots: self.fit.snapshots,
            held_out: held.len(),
            skipped: self.fit.skipped,
            voltage_rms: (dv / v.max(f64::MIN_POSITIVE)).sqrt(),
            reading_rms: (dr / r.max(f64::MIN_POSITIVE)).sqrt(),
        }
    }
}

/// Each row's weight: 1 / its RMS reading over the snapshots, floored at a
/// thousandth of the median RMS and at 1e-9 of what the row carries
/// (Σ|c|·|x|, whose round-off its reading holds); 0 for a row that never
/// reads anything. Unweighted, a few rows dominate: the rows into a
/// regulator, read at the nominal taps on states solved at others, read
/// 1 000–5 000 times their base on IEEE 123 (they are left out now), and
/// modes fitted to them missed 12% of a median row while the RMS over all
/// rows said 2e-4. And a
/// link with almost no nominal current has coefficients near 1e12 per unit,
/// so its reading is round-off: weighted by its RMS alone, it swamped the fit.
fn row_scales(h: &[&Row], snapshots: &[Vec<c64>]) -> Vec<f64> {
    let count = snapshots.len().max(1) as f64;
    let (rms, carried): (Vec<f64>, Vec<f64>) = h
        .iter()
        .map(|row| {
            let (mut r, mut c) = (0.0, 0.0);
            for x in snapshots {
                r += read(row, x).norm_sqr();
                c += row.coeffs.iter().map(|&(p, c)| c.norm() * x[p as usize].norm()).sum::<f64>().powi(2);
            }
            ((r / count).sqrt(), (c / count).sqrt())
        })
        .unzip();
    let mut sorted: Vec<f64> = rms.iter().copied().filter(|&x| x > 0.0).collect();
    sorted.sort_by(f64::total_cmp);
    let floor = 1e-3 * sorted.get(sorted.len() / 2).copied().unwrap_or(1.0);
    rms.iter().zip(&carried).map(|(&x, &c)| if x > 0.0 { 1.0 / x.max(floor).max(1e-9 * c) } else { 0.0 }).collect()
}

/// A row's reading of states `x`.
fn read(row: &Row, x: &[c64]) -> c64 {
    row.coeffs.iter().map(|&(p, c)| c * x[p as usize]).sum()
}

/// The per-unit grid states of `count` episodes' loads drawn from `seed`,
/// solved as the environment solves a reset, and how many draws did not
/// converge and were passed over (IEEE 8500: about 1 in 2 000).
pub fn states(grid: &Grid, cfg: &PowerConfig, count: usize, seed: u64) -> Result<(Vec<Vec<c64>>, usize)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut solver = grid.solver(cfg.controls);
    let (mut out, mut skipped) = (Vec::with_capacity(count), 0);
    while out.len() < count {
        let loads = grid.draw_loads(&mut rng, cfg.load_sigma);
        match solver.solve(grid, &loads, None, None) {
            Ok(solved) => out.push(grid.per_unit(&solved.v)),
            Err(Error::NoConvergence { .. }) if skipped < count / 10 + 1 => skipped += 1,
            Err(e) => return Err(e),
        }
    }
    Ok((out, skipped))
}
