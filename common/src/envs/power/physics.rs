//! IMSM's physics on the power network: the latent, the decoder g(z) = H·E·z
//! over the work-list slots, and the prior the exact posterior starts from.

use super::*;

/// The measurement model as IMSM sees it. z: the per-unit voltages of the
/// grid's [`grid::Latent`] in rectangular coordinates, [Re z; Im z]: every
/// bus of a MATPOWER case, a feeder's nodes that a Kron reduction keeps
/// (IEEE 123: 101 of 278). φ: the readings of the work-list slots, as the
/// observation carries them. g(z) = H·E·z: each present, covered,
/// non-silent slot's rows of H at its bus (voltage rows, and current rows
/// from the network's admittances when the sensor reports currents), with E
/// rebuilding the eliminated nodes; zero elsewhere. Both are linear and
/// exact at every loading, so g is exact at every operating point; what it
/// does not know is the attack (an open line, false data, a false CT),
/// which is what surprise measures. It keeps the nominal taps, so while the
/// controls act it leaves out, in φ and in g alike, the current rows into a
/// regulated transformer ([`grid::Row::tapped`]): on IEEE 123 those were off
/// by up to 10⁴ times their base in 194 of 200 episodes.
#[derive(Clone, Debug)]
pub struct PowerPhysics {
    pub(super) grid: Arc<Grid>,
    pub(super) layout: ObsLayout,
    /// With `[intrinsic.physics] virtual_nodes = k`, z is k virtual nodes'
    /// weights and g = H·E·B (see [`virtual_nodes`]); otherwise z is the
    /// Kron latent.
    pub(super) virtual_nodes: Option<Arc<VirtualNodes>>,
    /// The environment's config: whether the controls act (so that tapped
    /// rows are left out), and the loads and noise the prior comes from.
    pub(super) cfg: Arc<PowerConfig>,
}

/// How many drawn episodes the exact posterior's prior is estimated from,
/// and their seed: every process estimates the same prior.
const PRIOR_DRAWS: usize = 1000;
const PRIOR_SEED: u64 = 0x5EED_0F13;
/// The largest latent an exact posterior is offered over: it costs two
/// d × d Cholesky factorisations a step.
pub const EXACT_MAX_LATENT: usize = 1024;

impl PowerPhysics {
    /// The physics of `cfg`'s environment, over `virtual_nodes` virtual
    /// nodes (0: the exact Kron latent).
    pub fn new(cfg: &PowerConfig, virtual_nodes: usize) -> Result<Self> {
        let mut p = PowerEnv::new(cfg.clone())?.physics;
        if virtual_nodes > 0 {
            p.virtual_nodes = Some(Arc::new(VirtualNodes::draw(&p.grid, cfg, virtual_nodes)?));
        }
        Ok(p)
    }

    /// The virtual nodes z stands for, if any.
    pub fn virtual_nodes(&self) -> Option<&VirtualNodes> {
        self.virtual_nodes.as_deref()
    }

    /// The latent z for per-unit grid states: the Kron latent as [Re; Im],
    /// or the virtual nodes' best (real) weights.
    pub fn latent_of(&self, states: &[c64]) -> Vec<f64> {
        match &self.virtual_nodes {
            Some(v) => v.weights(states),
            None => {
                let x = self.grid.latent.of(states);
                x.iter().map(|c| c.re).chain(x.iter().map(|c| c.im)).collect()
            }
        }
    }

    /// Whether g leaves `row` out (see [`PowerPhysics`]).
    fn left_out(&self, row: &grid::Row) -> bool {
        self.cfg.controls && row.tapped
    }

    /// The rows slot `j` of `obs` reads, if any.
    pub(super) fn slot_rows(&self, obs: &[f32], j: usize) -> Option<&[grid::Row]> {
        let l = self.layout;
        let b = &obs[j * l.block()..(j + 1) * l.block()];
        if b[ObsLayout::PRESENT] < 0.5 || b[ObsLayout::SILENT] > 0.5 || b[l.covered()] < 0.5 {
            return None;
        }
        let site = site_of(b[ObsLayout::SITE], self.grid.net.len())?;
        // Over virtual nodes, the rows over the states (sparse) meet B.
        let rows = if self.virtual_nodes.is_some() { &self.grid.rows[site] } else { &self.grid.latent.rows[site] };
        Some(&rows.rows[..rows.shown(b[l.full()] > 0.5, l.rows)])
    }

    /// Calls `each(a, b, c)` for every term of a row over z, which adds
    /// c·(z_a + i·z_b) (c·z_a where `b` is `None`): the row's coefficients
    /// over the Kron latent's complex states, or those over the grid states
    /// through B onto the virtual nodes' real weights (repeats add up).
    pub(super) fn terms(&self, row: &grid::Row, mut each: impl FnMut(usize, Option<usize>, c64)) {
        match &self.virtual_nodes {
            None => {
                let m = self.grid.latent.len();
                row.coeffs.iter().for_each(|&(i, c)| each(i as usize, Some(m + i as usize), c));
            }
            Some(v) => {
                for &(p, c) in &row.coeffs {
                    v.mode_row(p as usize).iter().enumerate().for_each(|(j, &b)| each(j, None, c * b));
                }
            }
        }
    }
}

impl Physics for PowerPhysics {
    fn feature_dim(&self) -> usize {
        self.layout.slots * 2 * self.layout.rows
    }

    fn latent_dim(&self) -> usize {
        self.virtual_nodes.as_ref().map_or(2 * self.grid.latent.len(), |v| v.len())
    }

    fn features(&self, obs: &[f32], phi: &mut [f32]) {
        let (l, w) = (self.layout, 2 * self.layout.rows);
        for j in 0..l.slots {
            let start = j * l.block() + l.readings();
            phi[j * w..(j + 1) * w].copy_from_slice(&obs[start..start + w]);
            for (r, _) in self.slot_rows(obs, j).into_iter().flatten().enumerate().filter(|(_, row)| self.left_out(row))
            {
                phi[j * w + 2 * r..j * w + 2 * r + 2].fill(0.0);
            }
        }
    }

    fn decode(&self, obs: &[f32], z: &[f64], phi: &mut [f64]) {
        let w = 2 * self.layout.rows;
        phi.fill(0.0);
        for j in 0..self.layout.slots {
            let Some(rows) = self.slot_rows(obs, j) else { continue };
            for (r, row) in rows.iter().enumerate().filter(|(_, row)| !self.left_out(row)) {
                let mut v = c64::new(0.0, 0.0);
                self.terms(row, |a, b, c| v += c * c64::new(z[a], b.map_or(0.0, |b| z[b])));
                phi[j * w + 2 * r] = v.re;
                phi[j * w + 2 * r + 1] = v.im;
            }
        }
    }

    fn jacobian(&self, obs: &[f32], _z: &[f64], jac: &mut [f64]) {
        let (w, d) = (2 * self.layout.rows, self.latent_dim());
        jac.fill(0.0);
        for j in 0..self.layout.slots {
            let Some(rows) = self.slot_rows(obs, j) else { continue };
            for (r, row) in rows.iter().enumerate().filter(|(_, row)| !self.left_out(row)) {
                let (re, im) = ((j * w + 2 * r) * d, (j * w + 2 * r + 1) * d);
                self.terms(row, |a, b, c| {
                    // c·(x + iy) = (c.re·x − c.im·y) + i(c.im·x + c.re·y)
                    jac[re + a] += c.re;
                    jac[im + a] += c.im;
                    if let Some(b) = b {
                        jac[re + b] -= c.im;
                        jac[im + b] += c.re;
                    }
                });
            }
        }
    }

    /// The spread of z over drawn episodes (loads and times as a reset
    /// draws them), with a small ridge: the loads drive fewer directions
    /// than z has, and the ridge keeps the prior proper, tighter in the
    /// others than any reading.
    fn gaussian_prior(&self) -> Result<Option<crate::env::GaussianPrior>> {
        if self.cfg.noise_std <= 0.0 {
            return Err(Error::config(
                "intrinsic.posterior",
                "an exact posterior needs reading noise, env.noise_std > 0",
            ));
        }
        let d = self.latent_dim();
        if d > EXACT_MAX_LATENT {
            return Err(Error::config(
                "intrinsic.posterior",
                format!(
                    "an exact posterior over {}'s {d} latents would cost two {d}×{d} factorisations a step; \
                     set [intrinsic.physics] virtual_nodes to at most {EXACT_MAX_LATENT}",
                    self.grid.name
                ),
            ));
        }
        let (states, _) = virtual_nodes::states(&self.grid, &self.cfg, PRIOR_DRAWS, PRIOR_SEED)?;
        let zs: Vec<Vec<f64>> = states.iter().map(|x| self.latent_of(x)).collect();
        let n = zs.len() as f64;
        let mean: Vec<f64> = (0..d).map(|i| zs.iter().map(|z| z[i]).sum::<f64>() / n).collect();
        let mut cov = vec![0.0; d * d];
        for z in &zs {
            let c: Vec<f64> = z.iter().zip(&mean).map(|(a, m)| a - m).collect();
            for (i, &ci) in c.iter().enumerate() {
                cov[i * d..(i + 1) * d].iter_mut().zip(&c).for_each(|(v, &cj)| *v += ci * cj / (n - 1.0));
            }
        }
        let ridge = 1e-4 * (0..d).map(|i| cov[i * d + i]).sum::<f64>() / d as f64 + 1e-12;
        (0..d).for_each(|i| cov[i * d + i] += ridge);
        Ok(Some(crate::env::GaussianPrior { mean, cov }))
    }

    /// The environment's reading error: circular Gaussian, σ·|t| in all,
    /// σ·|t|/√2 per component ([`NoiseRng`]), |t| estimated by the reading's
    /// own magnitude. Outliers are left out of the model, as an operator's
    /// least-squares estimator leaves them.
    fn reading_std(&self, _obs: &[f32], phi: &[f32], std: &mut [f64]) {
        for (s, p) in std.chunks_exact_mut(2).zip(phi.chunks_exact(2)) {
            let magnitude = f64::from(p[0]).hypot(f64::from(p[1])).max(1e-3);
            s.fill(self.cfg.noise_std * magnitude / std::f64::consts::SQRT_2);
        }
    }

    fn vjp(&self, obs: &[f32], _z: &[f64], r: &[f64], dz: &mut [f64]) {
        let w = 2 * self.layout.rows;
        dz.fill(0.0);
        for j in 0..self.layout.slots {
            let Some(rows) = self.slot_rows(obs, j) else { continue };
            for (k, row) in rows.iter().enumerate().filter(|(_, row)| !self.left_out(row)) {
                let (gr, gi) = (r[j * w + 2 * k], r[j * w + 2 * k + 1]);
                self.terms(row, |a, b, c| {
                    dz[a] += c.re * gr + c.im * gi;
                    if let Some(b) = b {
                        dz[b] += -c.im * gr + c.re * gi;
                    }
                });
            }
        }
    }
}
