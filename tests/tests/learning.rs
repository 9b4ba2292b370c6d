//! The single-process trainer learns CartPole; a random policy does not.

use imsm_common::env::VecEnv;
use imsm_common::envs::EnvConfig;
use imsm_common::train::{TrainConfig, train};
use rand::{Rng, SeedableRng};

/// Steps each seed may use. Seeds reach the target in ~35–45k steps on this
/// config; the budget leaves a wide margin.
const BUDGET: u64 = 300_000;

fn cartpole(seed: u64) -> TrainConfig {
    TrainConfig { seed, total_steps: BUDGET, target_return: Some(195.0), ..TrainConfig::default() }
}

/// Mean return of a uniformly random policy over `episodes` episodes.
fn random_policy_mean(episodes: usize, seed: u64) -> f64 {
    let env = EnvConfig::Cartpole;
    let mut venv = VecEnv::new(env.make_many(8, seed).unwrap(), seed);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut returns = Vec::new();
    while returns.len() < episodes {
        let actions: Vec<usize> = (0..8).map(|_| rng.random_range(0..2)).collect();
        returns.extend(venv.step(&actions).unwrap().finished.iter().map(|e| e.ret));
    }
    returns.iter().take(episodes).sum::<f64>() / episodes as f64
}

#[test]
fn trainer_solves_cartpole_on_three_seeds_and_random_does_not() {
    let random = random_policy_mean(500, 99);
    assert!((17.0..27.0).contains(&random), "random policy mean {random}, expected about 22");
    for seed in [1, 2, 3] {
        let s = train(&cartpole(seed), |_, _| {}).unwrap();
        let last20: Vec<f64> = s.episodes.iter().rev().take(20).map(|e| e.ret).collect();
        let mean = last20.iter().sum::<f64>() / 20.0;
        assert!(s.reached_target_at.is_some(), "seed {seed}: no last-20 mean >= 195 within {BUDGET} steps");
        assert!(mean >= 195.0 && mean > 5.0 * random, "seed {seed}: last-20 mean {mean} vs random {random}");
    }
}

#[test]
fn same_seed_gives_the_same_run() {
    let cfg = TrainConfig { total_steps: 20_000, ..cartpole(4) };
    let (a, b) = (train(&cfg, |_, _| {}).unwrap(), train(&cfg, |_, _| {}).unwrap());
    assert_eq!(a, b);
    let c = train(&TrainConfig { seed: 5, ..cfg }, |_, _| {}).unwrap();
    assert_ne!(a.episodes, c.episodes);
}

/// Success rate of a uniformly random policy on Deep Sea `size` (about 2^-N).
fn random_deep_sea_success(size: usize, episodes: usize) -> f64 {
    let env = EnvConfig::DeepSea { size, mapping_seed: None };
    let mut venv = VecEnv::new(env.make_many(8, 1).unwrap(), 1);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut done = Vec::new();
    while done.len() < episodes {
        let actions: Vec<usize> = (0..8).map(|_| rng.random_range(0..2)).collect();
        done.extend(venv.step(&actions).unwrap().finished.iter().map(|e| e.success));
    }
    done.iter().take(episodes).filter(|s| **s).count() as f64 / episodes as f64
}

#[test]
fn trainer_learns_deep_sea_8_which_random_almost_never_solves() {
    // Measured: the last quarter of episodes succeeds 0.99 on seeds 1–3,
    // against 2^-8 ≈ 0.004 for a random policy.
    let random = random_deep_sea_success(8, 4000);
    assert!(random < 0.02, "random policy succeeds {random}");
    for seed in [1, 2] {
        let cfg = TrainConfig {
            seed,
            env: EnvConfig::DeepSea { size: 8, mapping_seed: None },
            total_steps: 60_000,
            ..TrainConfig::default()
        };
        let s = train(&cfg, |_, _| {}).unwrap();
        assert!(s.episodes.iter().all(|e| e.len == 8), "every Deep Sea episode lasts N steps");
        let last: Vec<bool> = s.episodes.iter().rev().take(s.episodes.len() / 4).map(|e| e.success).collect();
        let rate = last.iter().filter(|x| **x).count() as f64 / last.len() as f64;
        assert!(rate > 0.5 && rate > 20.0 * random, "seed {seed}: final success {rate} vs random {random}");
    }
}
