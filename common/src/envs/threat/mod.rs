//! A UAV's sensor over an unknown threat field: the first domain of IMSM.
//!
//! Each episode draws K hidden threats ([`field`]). The UAV starts on a
//! seeded cell and moves one cell per step; at every cell it reads its
//! footprint ([`sensor`]) with Gaussian noise, and the belief ([`belief`])
//! assimilates the readings exactly. Information gain is the Rényi
//! α-divergence of the belief from its prior. The extrinsic reward is that
//! gain, paid at the end and only if every threat is localised (sparse), or
//! paid per step (dense). Rewards are in nats per cell: the gain divided by N².
//!
//! **Success.** Threat k is localised when, among the cells within
//! `success_radius + 2` of its core, the cell ĉ with the largest lower
//! confidence bound μ − κσ of the belief lies within `success_radius` of the
//! core, and that bound reaches `success_fraction` × the threat's own peak
//! intensity on the grid. The core is the centre of a point threat, the
//! segment of a line, and the 1-σ ellipse of a Gaussian
//! ([`Threat::distance`]). So the belief must both point at the right place
//! and be sure of it. Where two threats overlap, the stronger can hide the
//! weaker. Success is decided at the end of the episode.
//!
//! **Observation** (fixed size for any N; see [`ObsLayout`]): a k×k window of
//! belief mean and std/σ₀ around the UAV (0 off the grid), the last readings
//! of the footprint, the normalised position, a G×G map of mean remaining
//! std/σ₀, and the fraction of time left.

pub mod belief;
pub mod config;
pub mod field;
pub mod planner;
pub mod sensor;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::Result;
use crate::env::{Env, Physics, RewardMode, Space, Step};
pub use belief::Belief;
pub use config::{NoisyTv, ThreatConfig, ThreatMix};
pub use field::{Shape, Threat};
pub use planner::{GreedyInfo, Lawnmower};
use sensor::Tap;

/// Up, down, left, right, and (if configured) stay.
/// Upper bound on an episode's return (nats per cell) that an actor may
/// report: a sanity bound, far above the ~1.3 seen at the end of a run.
pub const MAX_EPISODE_GAIN: f64 = 1e3;

pub const MOVES: [(i32, i32); 5] = [(0, -1), (0, 1), (-1, 0), (1, 0), (0, 0)];

/// Where each part of the observation vector sits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ObsLayout {
    pub window: usize,
    pub taps: usize,
    pub coarse: usize,
}

impl ObsLayout {
    pub fn mean(&self) -> std::ops::Range<usize> {
        0..self.window * self.window
    }
    pub fn std(&self) -> std::ops::Range<usize> {
        let k2 = self.window * self.window;
        k2..2 * k2
    }
    pub fn readings(&self) -> std::ops::Range<usize> {
        let s = 2 * self.window * self.window;
        s..s + self.taps
    }
    pub fn position(&self) -> std::ops::Range<usize> {
        let s = self.readings().end;
        s..s + 2
    }
    pub fn coarse_map(&self) -> std::ops::Range<usize> {
        let s = self.position().end;
        s..s + self.coarse * self.coarse
    }
    pub fn time_left(&self) -> usize {
        self.coarse_map().end
    }
    pub fn len(&self) -> usize {
        self.time_left() + 1
    }
    pub fn is_empty(&self) -> bool {
        false
    }
}

/// The sensing model as the intrinsic module sees it. The latent state z is
/// the field intensity under each footprint cell; the measurement φ is the
/// footprint's readings; g(z)ⱼ = hⱼ·zⱼ for cells on the grid and 0 off it.
/// g depends on the sensor's configuration (where the UAV is), which the
/// observation carries.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct ThreatPhysics {
    n: usize,
    taps: Vec<Tap>,
    layout: ObsLayout,
}

impl ThreatPhysics {
    pub fn new(cfg: &ThreatConfig) -> Self {
        let taps = sensor::footprint(cfg.footprint_radius, cfg.kernel_width);
        let layout = ObsLayout { window: cfg.window, taps: taps.len(), coarse: cfg.coarse };
        Self { n: cfg.size, taps, layout }
    }

    /// The UAV's cell, recovered from the normalised position in `obs`.
    pub fn position(&self, obs: &[f32]) -> (usize, usize) {
        let p = &obs[self.layout.position()];
        let s = (self.n - 1) as f32;
        let c = |v: f32| ((v * s).round().max(0.0) as usize).min(self.n - 1);
        (c(p[0]), c(p[1]))
    }

    /// The gain hⱼ of each footprint cell seen from `obs`'s position; 0 off the grid.
    fn gains(&self, obs: &[f32]) -> impl Iterator<Item = f64> + '_ {
        let (x, y) = self.position(obs);
        self.taps.iter().map(move |t| if sensor::cell(self.n, x, y, t).is_some() { t.gain } else { 0.0 })
    }
}

impl Physics for ThreatPhysics {
    fn feature_dim(&self) -> usize {
        self.taps.len()
    }

    fn latent_dim(&self) -> usize {
        self.taps.len()
    }

    fn features(&self, obs: &[f32], phi: &mut [f32]) {
        phi.copy_from_slice(&obs[self.layout.readings()]);
    }

    fn decode(&self, obs: &[f32], z: &[f64], phi: &mut [f64]) {
        for ((p, h), z) in phi.iter_mut().zip(self.gains(obs)).zip(z) {
            *p = h * z;
        }
    }

    fn jacobian(&self, obs: &[f32], _z: &[f64], jac: &mut [f64]) {
        let m = self.taps.len();
        jac.fill(0.0);
        for (j, h) in self.gains(obs).enumerate() {
            jac[j * m + j] = h;
        }
    }

    fn vjp(&self, obs: &[f32], _z: &[f64], r: &[f64], dz: &mut [f64]) {
        for ((d, h), r) in dz.iter_mut().zip(self.gains(obs)).zip(r) {
            *d = h * r;
        }
    }

    /// A reading is its cell's static intensity times the tap's gain, plus noise.
    fn direct_gains(&self, obs: &[f32], gains: &mut [f64]) -> bool {
        for (g, h) in gains.iter_mut().zip(self.gains(obs)) {
            *g = h;
        }
        true
    }

    /// One noise channel per grid cell, and one for the footprint's cells off
    /// the grid (which read 0 and are predicted 0). Noise is a property of the
    /// place a reading comes from, so a noisy region learns its own σ_φ while
    /// the rest of the field keeps a tight one.
    fn noise_channels(&self) -> usize {
        self.n * self.n + 1
    }

    fn noise_channel(&self, obs: &[f32], channel: &mut [usize]) {
        let (x, y) = self.position(obs);
        for (c, t) in channel.iter_mut().zip(&self.taps) {
            *c = sensor::cell(self.n, x, y, t).unwrap_or(self.n * self.n);
        }
    }
}

/// The environment. See the module docs for the rules.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct ThreatEnv {
    cfg: ThreatConfig,
    physics: ThreatPhysics,
    noise_var: f64,
    max_steps: usize,
    rng: ChaCha8Rng,
    field: Vec<f32>,
    threats: Vec<Threat>,
    belief: Belief,
    x: usize,
    y: usize,
    t: usize,
    /// The last readings per footprint cell (0 off the grid) and their cells.
    readings: Vec<f32>,
    cells: Vec<Option<u32>>,
    path: Vec<(u16, u16)>,
    /// Block of each row/column index, and per block the sum of std/σ₀ and the cell count.
    block: Vec<u16>,
    coarse_sum: Vec<f64>,
    coarse_cells: Vec<f64>,
    step_gain: f64,
    episode_gain: f64,
    localised: Vec<bool>,
    success: bool,
}

impl ThreatEnv {
    pub fn new(cfg: ThreatConfig) -> Result<Self> {
        cfg.validate()?;
        let n = cfg.size;
        let physics = ThreatPhysics::new(&cfg);
        let m = physics.taps.len();
        let g = cfg.coarse;
        let block: Vec<u16> = (0..n).map(|i| (i * g / n) as u16).collect();
        let mut coarse_cells = vec![0.0; g * g];
        for y in 0..n {
            for x in 0..n {
                coarse_cells[block[y] as usize * g + block[x] as usize] += 1.0;
            }
        }
        Ok(Self {
            noise_var: cfg.noise_std * cfg.noise_std,
            max_steps: cfg.max_steps(),
            rng: ChaCha8Rng::seed_from_u64(0),
            field: vec![0.0; n * n],
            threats: Vec::new(),
            belief: Belief::new(n * n, cfg.prior_mean, cfg.prior_std),
            x: 0,
            y: 0,
            t: 0,
            readings: vec![0.0; m],
            cells: vec![None; m],
            path: Vec::new(),
            block,
            coarse_sum: coarse_cells.clone(),
            coarse_cells,
            step_gain: 0.0,
            episode_gain: 0.0,
            localised: Vec::new(),
            success: false,
            physics,
            cfg,
        })
    }

    pub fn config(&self) -> &ThreatConfig {
        &self.cfg
    }
    pub fn layout(&self) -> ObsLayout {
        self.physics.layout
    }
    pub fn taps(&self) -> &[Tap] {
        &self.physics.taps
    }
    pub fn noise_var(&self) -> f64 {
        self.noise_var
    }
    pub fn field(&self) -> &[f32] {
        &self.field
    }
    pub fn threats(&self) -> &[Threat] {
        &self.threats
    }
    pub fn belief(&self) -> &Belief {
        &self.belief
    }
    pub fn position(&self) -> (usize, usize) {
        (self.x, self.y)
    }
    /// Every cell the UAV has occupied this episode, start included.
    pub fn path(&self) -> &[(u16, u16)] {
        &self.path
    }
    pub fn steps_left(&self) -> usize {
        self.max_steps - self.t
    }
    pub fn max_steps(&self) -> usize {
        self.max_steps
    }
    pub fn n_actions(&self) -> usize {
        if self.cfg.stay_action { 5 } else { 4 }
    }
    /// The last readings, one per footprint cell (0 off the grid).
    pub fn readings(&self) -> &[f32] {
        &self.readings
    }
    /// D_α(belief after ‖ belief before) of the last step, in nats.
    pub fn step_gain(&self) -> f64 {
        self.step_gain
    }
    /// D_α(belief ‖ prior) at the end of the last finished episode, in nats.
    pub fn episode_gain(&self) -> f64 {
        self.episode_gain
    }
    /// Per threat, whether it was localised at the end of the last episode.
    pub fn localised(&self) -> &[bool] {
        &self.localised
    }

    /// Moves the UAV and takes the footprint's readings without touching the
    /// belief: the raw field step, which the benchmark times on its own.
    pub fn move_and_read(&mut self, action: usize) {
        let (dx, dy) = MOVES[action];
        let hi = self.cfg.size as i64 - 1;
        self.x = (self.x as i64 + dx as i64).clamp(0, hi) as usize;
        self.y = (self.y as i64 + dy as i64).clamp(0, hi) as usize;
        self.read();
    }

    fn read(&mut self) {
        let (n, sigma) = (self.cfg.size, self.cfg.noise_std);
        let (p_out, [lo, hi]) = (self.cfg.outlier_prob, self.cfg.outlier_scale);
        for (j, tap) in self.physics.taps.iter().enumerate() {
            match sensor::cell(n, self.x, self.y, tap) {
                Some(c) if self.on_tv(c) => {
                    let std = self.cfg.noisy_tv.map_or(0.0, |tv| tv.std);
                    self.readings[j] = (std * self.rng.sample::<f64, _>(StandardNormal)) as f32;
                    // The belief is not told: a TV reading is assimilated like any other.
                    self.cells[j] = Some(c as u32);
                }
                Some(c) => {
                    let mut noise = sigma * self.rng.sample::<f64, _>(StandardNormal);
                    if p_out > 0.0 && self.rng.random_bool(p_out) {
                        noise *= self.rng.random_range(lo..=hi);
                    }
                    self.readings[j] = (tap.gain * self.field[c] as f64 + noise) as f32;
                    self.cells[j] = Some(c as u32);
                }
                None => {
                    self.readings[j] = 0.0;
                    self.cells[j] = None;
                }
            }
        }
    }

    /// Whether a reading of the last step came from the noisy TV: how often a
    /// policy looks at it is what a TV-distracted agent gives away.
    pub fn reads_tv(&self) -> bool {
        self.cells.iter().flatten().any(|&c| self.on_tv(c as usize))
    }

    /// Whether cell `c` lies on the noisy TV, if one is configured.
    fn on_tv(&self, c: usize) -> bool {
        self.cfg.noisy_tv.is_some_and(|tv| {
            let (x, y) = ((c % self.cfg.size) as f64, (c / self.cfg.size) as f64);
            (x - tv.x as f64).powi(2) + (y - tv.y as f64).powi(2) <= tv.radius * tv.radius
        })
    }

    /// Folds the last readings into the belief; returns their information gain.
    fn assimilate(&mut self) -> f64 {
        let (g, s0) = (self.cfg.coarse, self.cfg.prior_std);
        let mut gain = 0.0;
        for (j, tap) in self.physics.taps.iter().enumerate() {
            let Some(c) = self.cells[j] else { continue };
            let c = c as usize;
            let before = self.belief.var(c).sqrt();
            gain += self.belief.update(c, tap.gain, self.readings[j] as f64, self.noise_var, self.cfg.alpha);
            let (bx, by) = (self.block[c % self.cfg.size] as usize, self.block[c / self.cfg.size] as usize);
            self.coarse_sum[by * g + bx] += (self.belief.var(c).sqrt() - before) / s0;
        }
        gain
    }

    /// Writes the current observation into `obs` (what the last step returned).
    pub fn write_obs(&self, obs: &mut [f32]) {
        let l = self.physics.layout;
        let (n, k) = (self.cfg.size as i64, l.window as i64);
        let half = k / 2;
        let s0 = self.cfg.prior_std;
        let kk = l.window * l.window;
        let mut i = 0;
        for wy in 0..k {
            for wx in 0..k {
                let (cx, cy) = (self.x as i64 + wx - half, self.y as i64 + wy - half);
                let (m, s) = if cx >= 0 && cy >= 0 && cx < n && cy < n {
                    let c = (cy * n + cx) as usize;
                    (self.belief.mean(c) as f32, (self.belief.var(c).sqrt() / s0) as f32)
                } else {
                    (0.0, 0.0)
                };
                obs[i] = m;
                obs[kk + i] = s;
                i += 1;
            }
        }
        obs[l.readings()].copy_from_slice(&self.readings);
        let p = l.position().start;
        let hi = (self.cfg.size - 1) as f32;
        obs[p] = self.x as f32 / hi;
        obs[p + 1] = self.y as f32 / hi;
        for ((o, s), c) in obs[l.coarse_map()].iter_mut().zip(&self.coarse_sum).zip(&self.coarse_cells) {
            *o = (s / c) as f32;
        }
        obs[l.time_left()] = self.steps_left() as f32 / self.max_steps as f32;
    }

    /// Whether each threat is localised under the current belief (module docs).
    pub fn localisation(&self) -> Vec<bool> {
        let n = self.cfg.size;
        let (d, kappa) = (self.cfg.success_radius, self.cfg.success_kappa);
        let reach = d + 2.0;
        self.threats
            .iter()
            .map(|t| {
                let (lo, hi) = bbox(t);
                let clamp = |v: f64| v.clamp(0.0, (n - 1) as f64) as usize;
                let mut best: Option<(f64, f64)> = None; // (lcb, distance)
                for y in clamp((lo[1] - reach).floor())..=clamp((hi[1] + reach).ceil()) {
                    for x in clamp((lo[0] - reach).floor())..=clamp((hi[0] + reach).ceil()) {
                        let dist = t.distance(x as f64, y as f64);
                        if dist > reach {
                            continue;
                        }
                        let c = y * n + x;
                        let lcb = self.belief.mean(c) - kappa * self.belief.var(c).sqrt();
                        if best.is_none_or(|(b, _)| lcb > b) {
                            best = Some((lcb, dist));
                        }
                    }
                }
                best.is_some_and(|(lcb, dist)| dist <= d && lcb >= self.cfg.success_fraction * t.grid_peak)
            })
            .collect()
    }
}

/// The corners of the box around a threat's core.
fn bbox(t: &Threat) -> ([f64; 2], [f64; 2]) {
    match &t.shape {
        Shape::Point { at } => (*at, *at),
        Shape::Gaussian { mean: m, inv_cov: [p, q, s] } => {
            // The 1-σ ellipse spans ±√Σxx and ±√Σyy, with Σ = (Σ⁻¹)⁻¹.
            let det = p * s - q * q;
            let (hx, hy) = ((s / det).sqrt(), (p / det).sqrt());
            ([m[0] - hx, m[1] - hy], [m[0] + hx, m[1] + hy])
        }
        Shape::Line { a, b } => ([a[0].min(b[0]), a[1].min(b[1])], [a[0].max(b[0]), a[1].max(b[1])]),
    }
}

impl Env for ThreatEnv {
    crate::env::impl_state!();
    fn observation_space(&self) -> Space {
        let l = self.physics.layout.len();
        Space::Box { low: vec![f32::NEG_INFINITY; l], high: vec![f32::INFINITY; l] }
    }

    fn observation_parts(&self) -> Vec<(&'static str, usize)> {
        let l = self.physics.layout;
        let parts = [("mean", l.mean()), ("std", l.std()), ("readings", l.readings()), ("position", l.position())];
        let parts = parts.into_iter().chain([("coarse_map", l.coarse_map())]).map(|(n, r)| (n, r.len()));
        parts.chain([("time_left", 1)]).collect()
    }

    fn action_space(&self) -> Space {
        Space::Discrete(self.n_actions())
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let n = self.cfg.size;
        self.threats = field::generate(&self.cfg, &mut self.rng, &mut self.field);
        self.x = self.rng.random_range(0..n);
        self.y = self.rng.random_range(0..n);
        self.t = 0;
        self.success = false;
        self.belief.reset();
        self.coarse_sum.copy_from_slice(&self.coarse_cells);
        self.path.clear();
        self.path.push((self.x as u16, self.y as u16));
        // The UAV reads its footprint on arrival, so o₀ carries readings too.
        self.read();
        self.step_gain = self.assimilate();
        self.write_obs(obs);
    }

    fn step(&mut self, action: usize, obs: &mut [f32]) -> Step {
        debug_assert!(self.t < self.max_steps, "step after the episode ended; call reset");
        self.move_and_read(action);
        self.step_gain = self.assimilate();
        self.path.push((self.x as u16, self.y as u16));
        self.t += 1;
        let done = self.t >= self.max_steps;
        let cells = (self.cfg.size * self.cfg.size) as f64;
        let mut reward = match self.cfg.reward {
            RewardMode::Dense => self.step_gain / cells,
            RewardMode::Sparse => 0.0,
        };
        if done {
            self.localised = self.localisation();
            self.success = self.localised.iter().all(|&l| l);
            self.episode_gain = self.belief.total_gain(self.cfg.alpha);
            if self.cfg.reward == RewardMode::Sparse && self.success() {
                reward = self.episode_gain / cells;
            }
        }
        self.write_obs(obs);
        // The horizon is part of the task (time left is observed): a terminal state.
        Step { reward: reward as f32, terminated: done, truncated: false }
    }

    fn success(&self) -> bool {
        self.success
    }

    fn physics(&self) -> Option<&dyn Physics> {
        Some(&self.physics)
    }
}

#[cfg(test)]
mod tests;
