//! bsuite's Deep Sea (Osband et al.), deterministic version.
//!
//! An N×N grid; the agent starts top-left and descends one row per step, so
//! an episode lasts exactly N steps. In each cell a seeded coin decides which
//! of the two actions means "right". Moving right costs 0.01/N; taking "right"
//! in the bottom-right column pays +1. Only the all-right path along the
//! diagonal earns it, so the optimal return is 1 − 0.01 = 0.99.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::env::{Env, Physics, Space, Step};

pub const UNSCALED_MOVE_COST: f32 = 0.01;

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct DeepSea {
    size: usize,
    /// `mapping[row * size + col]` is the action that moves right there.
    mapping: Vec<u8>,
    row: usize,
    col: usize,
    bad_episode: bool,
    found_treasure: bool,
    /// Episodes that left the optimal diagonal, as bsuite counts them.
    pub total_bad_episodes: u64,
}

impl DeepSea {
    pub fn new(size: usize, mapping_seed: u64) -> Self {
        assert!(size >= 2, "Deep Sea size must be at least 2");
        let mut rng = ChaCha8Rng::seed_from_u64(mapping_seed);
        let mapping = (0..size * size).map(|_| rng.random_bool(0.5) as u8).collect();
        Self { size, mapping, row: 0, col: 0, bad_episode: false, found_treasure: false, total_bad_episodes: 0 }
    }

    pub fn size(&self) -> usize {
        self.size
    }

    /// The action that moves right in cell (row, col).
    pub fn right_action(&self, row: usize, col: usize) -> usize {
        self.mapping[row * self.size + col] as usize
    }

    pub fn position(&self) -> (usize, usize) {
        (self.row, self.col)
    }

    pub fn optimal_return(&self) -> f32 {
        1.0 - UNSCALED_MOVE_COST
    }

    fn write_obs(&self, obs: &mut [f32]) {
        obs.fill(0.0);
        // After the last row the observation is all zeros, as in bsuite.
        if self.row < self.size {
            obs[self.row * self.size + self.col] = 1.0;
        }
    }
}

impl Env for DeepSea {
    crate::env::impl_state!();
    fn observation_space(&self) -> Space {
        let n = self.size * self.size;
        Space::Box { low: vec![0.0; n], high: vec![1.0; n] }
    }

    fn action_space(&self) -> Space {
        Space::Discrete(2)
    }

    fn reset(&mut self, _seed: Option<u64>, obs: &mut [f32]) {
        // Deterministic dynamics: the seed has nothing to randomise.
        self.row = 0;
        self.col = 0;
        self.bad_episode = false;
        self.found_treasure = false;
        self.write_obs(obs);
    }

    fn step(&mut self, action: usize, obs: &mut [f32]) -> Step {
        debug_assert!(self.row < self.size, "step after the episode ended; call reset");
        let right = action == self.right_action(self.row, self.col);
        let mut reward = 0.0;
        if self.col == self.size - 1 && right {
            reward += 1.0;
            self.found_treasure = true;
        }
        if right {
            self.col = (self.col + 1).min(self.size - 1);
            reward -= UNSCALED_MOVE_COST / self.size as f32;
        } else {
            if self.row == self.col {
                self.bad_episode = true;
            }
            self.col = self.col.saturating_sub(1);
        }
        self.row += 1;
        self.write_obs(obs);
        let terminated = self.row == self.size;
        if terminated && self.bad_episode {
            self.total_bad_episodes += 1;
        }
        Step { reward, terminated, truncated: false }
    }

    fn success(&self) -> bool {
        self.found_treasure
    }
}

/// Deep Sea's physics for IMSM. The latent state is the agent's position
/// (row, column), scaled to [0, 1]. The measurement is the one-hot
/// observation, which g renders from the position as a narrow bump on the
/// grid: g(z)_{r,c} = exp(−((r − z₀(N−1))² + (c − z₁(N−1))²) / 2w²), with
/// w = 0.5 cells. So the latent has 2 dimensions whatever N is.
#[derive(Clone, Copy, Debug)]
pub struct DeepSeaPhysics {
    pub size: usize,
}

const RENDER_WIDTH: f64 = 0.5;

impl DeepSeaPhysics {
    fn render(&self, z: &[f64]) -> impl Iterator<Item = (f64, f64, f64)> + '_ {
        let s = (self.size - 1) as f64;
        let (zr, zc) = (z[0] * s, z[1] * s);
        (0..self.size * self.size).map(move |k| {
            let (dr, dc) = ((k / self.size) as f64 - zr, (k % self.size) as f64 - zc);
            ((-(dr * dr + dc * dc) / (2.0 * RENDER_WIDTH * RENDER_WIDTH)).exp(), dr, dc)
        })
    }
}

impl Physics for DeepSeaPhysics {
    fn feature_dim(&self) -> usize {
        self.size * self.size
    }
    fn latent_dim(&self) -> usize {
        2
    }
    fn features(&self, obs: &[f32], phi: &mut [f32]) {
        phi.copy_from_slice(obs);
    }
    fn decode(&self, _obs: &[f32], z: &[f64], phi: &mut [f64]) {
        for (p, (g, _, _)) in phi.iter_mut().zip(self.render(z)) {
            *p = g;
        }
    }
    fn jacobian(&self, _obs: &[f32], z: &[f64], jac: &mut [f64]) {
        // ∂g/∂z₀ = g·dr·(N−1)/w², and likewise for the column.
        let k = (self.size - 1) as f64 / (RENDER_WIDTH * RENDER_WIDTH);
        for (row, (g, dr, dc)) in jac.chunks_exact_mut(2).zip(self.render(z)) {
            row[0] = g * dr * k;
            row[1] = g * dc * k;
        }
    }
    fn vjp(&self, _obs: &[f32], z: &[f64], r: &[f64], dz: &mut [f64]) {
        let k = (self.size - 1) as f64 / (RENDER_WIDTH * RENDER_WIDTH);
        dz.fill(0.0);
        for (&rj, (g, dr, dc)) in r.iter().zip(self.render(z)) {
            dz[0] += rj * g * dr * k;
            dz[1] += rj * g * dc * k;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(env: &mut DeepSea, policy: impl Fn(&DeepSea) -> usize) -> (f32, bool, usize) {
        let mut obs = vec![0.0; env.size * env.size];
        env.reset(Some(0), &mut obs);
        let (mut ret, mut steps) = (0.0, 0);
        loop {
            let a = policy(env);
            let s = env.step(a, &mut obs);
            ret += s.reward;
            steps += 1;
            if s.terminated {
                return (ret, env.success(), steps);
            }
        }
    }

    #[test]
    fn physics_renders_the_position_and_its_jacobian_matches_finite_differences() {
        let p = DeepSeaPhysics { size: 5 };
        // z at cell (row 2, col 3) renders 1 there, e^-2 on its four neighbours, less elsewhere.
        let z = [2.0 / 4.0, 3.0 / 4.0];
        let mut g = vec![0.0; 25];
        p.decode(&[], &z, &mut g);
        assert!((g[2 * 5 + 3] - 1.0).abs() < 1e-12);
        for k in [8, 18, 12, 14] {
            assert!((g[k] - (-2.0f64).exp()).abs() < 1e-12);
        }
        assert_eq!(g.iter().filter(|&&v| v > 0.1).count(), 5);
        let z = [0.37, 0.61];
        let mut jac = vec![0.0; 50];
        p.jacobian(&[], &z, &mut jac);
        for k in 0..2 {
            let (mut zp, mut zm) = (z, z);
            zp[k] += 1e-6;
            zm[k] -= 1e-6;
            let (mut gp, mut gm) = (vec![0.0; 25], vec![0.0; 25]);
            p.decode(&[], &zp, &mut gp);
            p.decode(&[], &zm, &mut gm);
            for j in 0..25 {
                assert!(((gp[j] - gm[j]) / 2e-6 - jac[j * 2 + k]).abs() < 1e-6, "cell {j}, z{k}");
            }
        }
        let r: Vec<f64> = (0..25).map(|j| (j as f64 * 0.37).sin()).collect();
        let mut dz = [0.0; 2];
        p.vjp(&[], &z, &r, &mut dz);
        for k in 0..2 {
            let jtr: f64 = (0..25).map(|j| jac[j * 2 + k] * r[j]).sum();
            assert!((dz[k] - jtr).abs() < 1e-12);
        }
    }

    #[test]
    fn all_right_path_earns_the_optimal_return() {
        for size in [2, 5, 10, 20] {
            let mut env = DeepSea::new(size, 42);
            let (ret, success, steps) = run(&mut env, |e| {
                let (r, c) = e.position();
                e.right_action(r, c)
            });
            assert!((ret - 0.99).abs() < 1e-6, "size {size}: return {ret}");
            assert!(success);
            assert_eq!(steps, size);
            assert_eq!(env.total_bad_episodes, 0);
        }
    }

    #[test]
    fn leaving_the_diagonal_earns_nothing_and_counts_as_bad() {
        let mut env = DeepSea::new(10, 42);
        let (ret, success, _) = run(&mut env, |e| {
            let (r, c) = e.position();
            if r == 3 { 1 - e.right_action(r, c) } else { e.right_action(r, c) }
        });
        assert!(ret < 0.0 && !success, "return {ret}");
        assert_eq!(env.total_bad_episodes, 1);
    }

    #[test]
    fn mapping_is_reproducible_from_the_seed() {
        let (a, b, c) = (DeepSea::new(20, 7), DeepSea::new(20, 7), DeepSea::new(20, 8));
        assert_eq!(a.mapping, b.mapping);
        assert_ne!(a.mapping, c.mapping);
        // Both actions occur: the mapping is a real coin per cell.
        let ones = a.mapping.iter().filter(|&&m| m == 1).count();
        assert!(ones > 100 && ones < 300, "{ones} of 400");
    }

    #[test]
    fn observation_is_one_hot_then_null_at_the_end() {
        let mut env = DeepSea::new(3, 1);
        let mut obs = vec![0.0; 9];
        env.reset(None, &mut obs);
        assert_eq!(obs, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let a = env.right_action(0, 0);
        env.step(a, &mut obs);
        assert_eq!(obs[3 + 1], 1.0);
        assert_eq!(obs.iter().sum::<f32>(), 1.0);
        env.step(0, &mut obs);
        env.step(0, &mut obs);
        assert!(obs.iter().all(|&v| v == 0.0));
    }
}
