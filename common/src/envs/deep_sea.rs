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

    fn observation_parts(&self) -> Vec<(&'static str, usize)> {
        vec![("cell_one_hot", self.size * self.size)]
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

/// Deep Sea's physics for IMSM. The latent state z is the agent's position
/// (row, column) scaled to [0, 1], and the measurement φ is that position as
/// the one-hot observation shows it, so g(z) = z. A linear g keeps the
/// likelihood's gradient proportional to the error at any distance; the
/// earlier rendering of a narrow bump on the grid gave almost none once the
/// bump was more than 2 cells from the truth, and a bad start never recovered.
/// The latent has 2 dimensions whatever N is.
#[derive(Clone, Copy, Debug)]
pub struct DeepSeaPhysics {
    pub size: usize,
}

impl Physics for DeepSeaPhysics {
    fn feature_dim(&self) -> usize {
        2
    }
    fn latent_dim(&self) -> usize {
        2
    }
    fn features(&self, obs: &[f32], phi: &mut [f32]) {
        // The terminal observation is all zeros; its transition never reaches the model.
        let k = obs.iter().position(|&v| v > 0.5).unwrap_or(0);
        let s = (self.size - 1) as f32;
        phi[0] = (k / self.size) as f32 / s;
        phi[1] = (k % self.size) as f32 / s;
    }
    fn decode(&self, _obs: &[f32], z: &[f64], phi: &mut [f64]) {
        phi.copy_from_slice(z);
    }
    fn jacobian(&self, _obs: &[f32], _z: &[f64], jac: &mut [f64]) {
        jac.copy_from_slice(&[1.0, 0.0, 0.0, 1.0]);
    }
    fn vjp(&self, _obs: &[f32], _z: &[f64], r: &[f64], dz: &mut [f64]) {
        dz.copy_from_slice(r);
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
    fn physics_reads_the_position_and_its_gradient_grows_with_the_error() {
        let p = DeepSeaPhysics { size: 5 };
        let mut env = DeepSea::new(5, 1);
        let mut obs = vec![0.0; 25];
        env.reset(None, &mut obs);
        for a in [env.right_action(0, 0), 1 - env.right_action(1, 1), env.right_action(2, 0)] {
            env.step(a, &mut obs);
            let (r, c) = env.position();
            let mut phi = [0.0; 2];
            p.features(&obs, &mut phi);
            assert_eq!(phi, [r as f32 / 4.0, c as f32 / 4.0]);
        }
        // g is the identity: the ELBO's pull on z is the error itself, near or far.
        let mut g = [0.0; 2];
        p.decode(&[], &[0.3, 0.9], &mut g);
        assert_eq!(g, [0.3, 0.9]);
        let mut jac = [0.0; 4];
        p.jacobian(&[], &[0.3, 0.9], &mut jac);
        for (near, far) in [(0.01, 0.5), (-0.02, -0.9)] {
            let (mut dn, mut df) = ([0.0; 2], [0.0; 2]);
            p.vjp(&[], &[0.3, 0.9], &[near, 0.0], &mut dn);
            p.vjp(&[], &[0.3, 0.9], &[far, 0.0], &mut df);
            assert!((df[0] / dn[0] - far / near).abs() < 1e-12);
            assert_eq!(dn[0], jac[0] * near);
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
