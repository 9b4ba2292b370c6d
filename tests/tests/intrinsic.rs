//! Intrinsic rewards end to end: Deep Sea under bsuite's rules and scoring,
//! and the actor–learner with IMSM selected.

use std::time::Duration;

use imsm_common::checkpoint;
use imsm_common::envs::EnvConfig;
use imsm_common::intrinsic::{IntrinsicConfig, Method};
use imsm_common::train::{TrainConfig, train};
use imsm_tests::{Proc, endpoint, free_port, scratch};

/// bsuite's Deep Sea budget and score: over the first 10 000 episodes, the
/// agent has solved size N when fewer than 90% of them were "bad" (left the
/// optimal diagonal). Here a good episode is one that found the treasure.
/// Every method takes 4 module steps per batch, as `scripts/sweep-deep-sea` does.
fn good_fraction(method: Method, size: usize, seed: u64) -> f64 {
    let cfg = TrainConfig {
        seed,
        env: EnvConfig::DeepSea { size, mapping_seed: None },
        total_steps: 10_000 * size as u64,
        intrinsic: IntrinsicConfig { method, epochs: 4, ..IntrinsicConfig::default() },
        ..TrainConfig::default()
    };
    let s = train(&cfg, |_, _| {}).unwrap();
    let eps: Vec<_> = s.episodes.iter().take(10_000).collect();
    assert!(eps.len() >= 9_900, "{} episodes", eps.len());
    eps.iter().filter(|e| e.success).count() as f64 / eps.len() as f64
}

/// Measured over seeds 1–20 at N = 20 (README, "Intrinsic modules"): no
/// intrinsic reward solves 0 of 20, RND 20 of 20, IMSM 18 of 20 (all of
/// seeds 1–4: 0.64, 0.58, 0.37, 0.56). So the test asserts what holds across
/// seeds: none fails on seeds 1–4, RND solves seeds 1 and 2, and IMSM at
/// least 3 of seeds 1–4. An IMSM that gives no useful reward scores like none.
#[test]
fn deep_sea_20_is_not_solved_without_intrinsic_reward_and_is_with_rnd_and_imsm() {
    for seed in 1..=4 {
        let none = good_fraction(Method::None, 20, seed);
        assert!(none < 0.1, "no intrinsic reward, seed {seed}: {none} good episodes");
    }
    for seed in [1, 2] {
        let rnd = good_fraction(Method::Rnd, 20, seed);
        assert!(rnd >= 0.1, "RND, seed {seed}: only {rnd} good episodes");
    }
    let imsm: Vec<f64> = (1..=4).map(|seed| good_fraction(Method::Imsm, 20, seed)).collect();
    assert!(imsm.iter().filter(|&&g| g >= 0.1).count() >= 3, "IMSM solved fewer than 3 of seeds 1-4: {imsm:?}");
}

#[test]
fn the_actor_and_learner_run_imsm_and_the_learner_trains_it() {
    let dir = scratch("imsm-dist");
    let (m, ck) = imsm_tests::sync_run_with_one_actor(
        &dir,
        "imsm",
        "[env]\nname = \"threat\"\nsize = 12\nthreats = 2\n[intrinsic]\nmethod = \"imsm\"\n",
        40,
    );
    let ups = imsm_tests::updates(&m);
    assert_eq!(ups.len(), 40);
    // The actor scores with the module the learner trains. Measured: J_i
    // rises from 0.1 to about 4 nats over these 40 updates as the posterior
    // learns to read the measurements (KL[q||p] tends to what a reading
    // tells about z), where an actor that kept its initial module would
    // keep its initial J_i.
    let ji =
        |r: std::ops::Range<usize>| ups[r].iter().map(|u| u["intrinsic_mean"].as_f64().unwrap()).sum::<f64>() / 5.0;
    let (early, late) = (ji(0..5), ji(35..40));
    assert!(early > 0.0 && late > 5.0 * early, "J_i of the first and last 5 updates: {early} -> {late}");
    // The learner trained the model: its negative ELBO fell.
    let loss = |u: &serde_json::Value| u["intrinsic_loss"].as_f64().unwrap();
    let (first, last) = (loss(&ups[0]), loss(ups.last().unwrap()));
    assert!(last < 0.5 * first, "ELBO loss {first} -> {last}");
    let ckpt = checkpoint::load(&ck).unwrap();
    assert!(ckpt.blobs.contains_key("imsm/model"), "blobs: {:?}", ckpt.blobs.keys().collect::<Vec<_>>());
    assert!(ckpt.states.contains_key("normaliser") && ckpt.states.contains_key("intrinsic"));
    assert_eq!(ckpt.optimisers["intrinsic"].step, 40, "one module step per update");

    // Resuming continues the module's optimiser, not a fresh one.
    let m2 = dir.join("learner2.jsonl");
    let mut l2 = Proc::spawn(
        &dir,
        "learner2",
        "learner",
        &[
            "run",
            "--resume",
            ck.to_str().unwrap(),
            "--listen",
            &endpoint(free_port()),
            "--spawn-actors",
            "1",
            "--max-updates",
            "5",
            "--metrics",
            m2.to_str().unwrap(),
            "--checkpoint-dir",
            ck.to_str().unwrap(),
        ],
    );
    let status = l2.wait_timeout(Duration::from_secs(90)).expect("resumed learner did not finish within 90 s");
    assert!(status.success(), "resumed learner failed");
    let ckpt2 = checkpoint::load(&ck).unwrap();
    assert_eq!(ckpt2.version, 45);
    assert_eq!(ckpt2.optimisers["intrinsic"].step, 45);
}

mod noisy_tv {
    use imsm_common::env::Env;
    use imsm_common::envs::EnvConfig;
    use imsm_common::envs::threat::{NoisyTv, RewardMode, ThreatConfig, ThreatEnv};
    use imsm_common::intrinsic::imsm::{Decoder, Imsm};
    use imsm_common::intrinsic::{self, IntrinsicConfig, Method};
    use imsm_common::rl::Rollout;

    /// A rollout of `len` steps of one env whose UAV sweeps back and forth
    /// over the cells around (cx, cy).
    fn sweep(env: &mut ThreatEnv, obs: &mut [f32], len: usize, (cx, cy): (usize, usize), t0: usize) -> Rollout {
        let d = obs.len();
        let mut r = Rollout { num_envs: 1, len, obs_dim: d, ..Rollout::default() };
        for t in 0..len {
            r.obs.extend_from_slice(obs);
            let (x, y) = env.position();
            let a = if y < cy {
                1
            } else if y > cy {
                0
            } else if x < cx - 2 {
                3
            } else if x > cx + 2 {
                2
            } else if ((t0 + t) / 4).is_multiple_of(2) {
                3
            } else {
                2
            };
            let s = env.step(a, obs);
            r.actions.push(a as u32);
            r.behaviour_logp.push(-(4f32.ln()));
            r.rewards.push(s.reward);
            r.terminated.push(false);
            r.truncated.push(false);
        }
        r.bootstrap_obs.extend_from_slice(obs);
        r.intrinsic = vec![0.0; len];
        r
    }

    const TV: NoisyTv = NoisyTv { x: 12, y: 8, radius: 2.0, std: 1.0 };

    /// Trains `module` on 400 sweeps over the TV; returns its mean J_i on
    /// the TV early (sweeps 5–24) and late (the last 20).
    fn measure(module: &mut dyn intrinsic::IntrinsicModule, env: &mut ThreatEnv) -> (f64, f64) {
        let mut obs = vec![0.0; env.layout().len()];
        env.reset(Some(3), &mut obs);
        let mut mean_tv = Vec::new();
        for k in 0..400 {
            let mut r = sweep(env, &mut obs, 64, (12, 8), k * 64);
            intrinsic::score(module, &mut r);
            mean_tv.push(r.intrinsic[16..].iter().map(|&v| v as f64).sum::<f64>() / 48.0);
            module.update(&r);
        }
        let early = mean_tv[5..25].iter().sum::<f64>() / 20.0;
        let late = mean_tv[380..].iter().sum::<f64>() / 20.0;
        (early, late)
    }

    fn setup() -> (ThreatEnv, EnvConfig) {
        let cfg = ThreatConfig {
            size: 16,
            threats: 1,
            reward: RewardMode::Dense,
            horizon: 100.0,
            noisy_tv: Some(TV),
            ..ThreatConfig::default()
        };
        let env = ThreatEnv::new(cfg).unwrap();
        let env_cfg = EnvConfig::Threat(env.config().clone());
        (env, env_cfg)
    }

    /// IMSM with the env's physics, built directly so the test can read its σ_φ.
    fn imsm(icfg: &IntrinsicConfig, env_cfg: &EnvConfig, obs_dim: usize) -> Imsm<f32> {
        Imsm::new(icfg, Decoder::Physics(env_cfg.physics().unwrap().unwrap()), obs_dim, 4, 1)
    }

    /// The noisy TV: cells whose readings are pure N(0, τ²) noise, τ = 1.
    /// The UAV sweeps over it while each module trains on what it sees.
    ///
    /// Measured, and asserted with margins:
    /// - ICM's curiosity decays there (11.0 -> 1.44 nats): its inverse-model
    ///   features ignore what the action does not change.
    /// - IMSM with a **fixed** σ_φ = 0.1 (the ablation) does not decay: the
    ///   posterior learns to encode each noisy reading, which the prior
    ///   cannot predict, so KL[q‖p] rises towards the model's mutual
    ///   information, ½·ln(τ²/σ_φ²) per noisy reading (0.31 -> 23 nats).
    /// - IMSM at its **default**, a learned σ_φ per cell, never starts to
    ///   encode the noise: 0.15 -> 0.37 nats, 1.6% of the ablation's, and the
    ///   same when σ_φ starts at 0.1 (0.14 -> 0.35). σ_φ on the TV's cells
    ///   settles near τ, and on the real cells beside it far below.
    #[test]
    fn on_a_noisy_tv_icm_decays_and_imsm_with_a_learned_sigma_stays_quiet() {
        let (mut env, env_cfg) = setup();
        let d = IntrinsicConfig::default();
        let obs_dim = env.layout().len();

        let mut icm =
            intrinsic::build(&IntrinsicConfig { method: Method::Icm, ..d.clone() }, &env_cfg, obs_dim, 4, 1).unwrap();
        let (icm_early, icm_late) = measure(icm.as_mut(), &mut env);
        assert!(icm_late < 0.3 * icm_early, "ICM: {icm_early} -> {icm_late}");

        let fixed = IntrinsicConfig { method: Method::Imsm, learn_sigma: false, sigma_phi: 0.1, ..d.clone() };
        let (early, fixed_late) = measure(&mut imsm(&fixed, &env_cfg, obs_dim), &mut env);
        // 13 footprint readings; at most all of them on the TV.
        let limit = 13.0 * 0.5 * (1.0f64 / 0.01).ln();
        assert!(fixed_late > 10.0 * early, "IMSM, fixed σφ=0.1: {early} -> {fixed_late}");
        assert!(fixed_late > 0.3 * limit && fixed_late < 1.2 * limit, "fixed σφ: late {fixed_late} vs limit {limit}");

        for sigma_phi in [d.sigma_phi, 0.1] {
            let icfg = IntrinsicConfig { method: Method::Imsm, sigma_phi, ..d.clone() };
            let mut m = imsm(&icfg, &env_cfg, obs_dim);
            let (early, late) = measure(&mut m, &mut env);
            assert!(late < 0.05 * fixed_late, "learned σφ from {sigma_phi}: {early} -> {late}, fixed {fixed_late}");
            // Per cell: the TV's (within 2 of (12, 8)) and real cells beside it that the sweep reads.
            let sigma = m.sigma();
            let dist = |c: usize| (((c % 16) as f64 - 12.0).powi(2) + ((c / 16) as f64 - 8.0).powi(2)).sqrt();
            let tv: Vec<f64> = (0..256).filter(|&c| dist(c) <= 2.0).map(|c| sigma[c]).collect();
            let real: Vec<f64> =
                [(9, 8), (15, 8), (10, 7), (14, 7), (10, 9), (14, 9)].map(|(x, y)| sigma[y * 16 + x]).into();
            // τ = 1 on the TV; the sensor's own noise, 0.2, elsewhere.
            assert!(tv.iter().all(|s| (0.7..1.4).contains(s)), "σφ on the TV from {sigma_phi}: {tv:?}");
            assert!(real.iter().all(|s| (0.15..0.35).contains(s)), "σφ beside the TV from {sigma_phi}: {real:?}");
        }
    }
}
