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
/// Every method takes 4 module steps per batch, as the second Deep Sea table in docs/results/deep-sea.md did.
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
    use imsm_common::env::RewardMode;
    use imsm_common::env::{Env, Physics};
    use imsm_common::envs::EnvConfig;
    use imsm_common::envs::threat::{NoisyTv, ThreatConfig, ThreatEnv};
    use imsm_common::intrinsic::imsm::{Decoder, Imsm};
    use imsm_common::intrinsic::{self, IntrinsicConfig, Method, Transitions};
    use imsm_common::rl::Rollout;

    const TV: NoisyTv = NoisyTv { x: 12, y: 8, radius: 2.0, std: 1.0 };
    const SIZE: usize = 16;

    fn on_tv(c: usize) -> bool {
        let (x, y) = ((c % SIZE) as f64 - TV.x as f64, (c / SIZE) as f64 - TV.y as f64);
        x * x + y * y <= TV.radius * TV.radius
    }

    /// One episode of `len` steps on a freshly drawn field: the UAV walks to
    /// the TV and circles it clockwise on the rectangle x ∈ [10, 14],
    /// y ∈ [7, 9], so the footprint always holds TV cells and real ones,
    /// and moves in all four directions (consecutive footprints overlap).
    fn circle(env: &mut ThreatEnv, obs: &mut [f32], len: usize) -> Rollout {
        env.reset(None, obs);
        let d = obs.len();
        let mut r = Rollout { num_envs: 1, len, obs_dim: d, ..Rollout::default() };
        for _ in 0..len {
            r.obs.extend_from_slice(obs);
            // Actions: 0 up (y − 1), 1 down, 2 left (x − 1), 3 right.
            let a = match env.position() {
                (x, 7) if (10..14).contains(&x) => 3,
                (14, y) if (7..9).contains(&y) => 1,
                (x, 9) if (11..=14).contains(&x) => 2,
                (10, y) if (8..=9).contains(&y) => 0,
                (x, y) => [(x < 10, 3), (x > 10, 2), (y < 7, 1), (y > 7, 0)].into_iter().find(|c| c.0).unwrap().1,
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

    const SWEEPS: usize = 400;

    /// Trains `module` on 400 episodes around the TV; returns its mean J_i
    /// per transition early (episodes 5–24) and late (the last 20).
    fn measure(module: &mut dyn intrinsic::IntrinsicModule, env: &mut ThreatEnv) -> (f64, f64) {
        let mut obs = vec![0.0; env.layout().len()];
        env.reset(Some(3), &mut obs);
        let mut mean = Vec::new();
        for _ in 0..SWEEPS {
            let mut r = circle(env, &mut obs, 64);
            intrinsic::score(module, &mut r);
            mean.push(r.intrinsic.iter().map(|&v| v as f64).sum::<f64>() / 64.0);
            module.update(&r);
        }
        (window(&mean, 0..5), window(&mean, SWEEPS - 20..SWEEPS))
    }

    fn window(v: &[f64], r: std::ops::Range<usize>) -> f64 {
        let n = r.len() as f64;
        v[r].iter().sum::<f64>() / n
    }

    /// What [`measure_split`] reads off one IMSM run.
    struct Split {
        /// Mean J_i term per TV reading and per real reading, (early, late).
        tv: (f64, f64),
        real: (f64, f64),
        /// Per cell, the variance of the true field over the episodes.
        field_var: Vec<f64>,
    }

    /// Trains IMSM on 400 episodes around the TV, splitting its J_i into
    /// the terms of TV cells and of real cells, early (episodes 0–4) and
    /// late (the last 20).
    fn measure_split(m: &mut Imsm<f32>, env: &mut ThreatEnv, phys: &dyn Physics) -> Split {
        let mut obs = vec![0.0; env.layout().len()];
        env.reset(Some(3), &mut obs);
        let (l, d) = (m.latent_dim(), obs.len());
        let (mut tv, mut real, mut fields) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..SWEEPS {
            let r = circle(env, &mut obs, 64);
            fields.push(env.field().to_vec());
            let tr = Transitions::<f32>::from_rollout(&r);
            let terms = m.surprise_terms(&tr);
            let mut ch = vec![0; l];
            let (mut sum, mut n) = ([0.0; 2], [0usize; 2]);
            for b in 0..tr.len() {
                phys.noise_channel(&tr.next[b * d..(b + 1) * d], &mut ch);
                for (j, &c) in ch.iter().enumerate().filter(|(_, c)| **c < SIZE * SIZE) {
                    let k = on_tv(c) as usize;
                    sum[k] += terms[b * l + j] as f64;
                    n[k] += 1;
                }
            }
            real.push(sum[0] / n[0] as f64);
            tv.push(sum[1] / n[1] as f64);
            intrinsic::IntrinsicModule::update(m, &r);
        }
        let ends = |v: &[f64]| (window(v, 0..5), window(v, SWEEPS - 20..SWEEPS));
        let field_var = (0..SIZE * SIZE)
            .map(|c| {
                let mean = fields.iter().map(|f| f[c] as f64).sum::<f64>() / SWEEPS as f64;
                fields.iter().map(|f| (f[c] as f64 - mean).powi(2)).sum::<f64>() / SWEEPS as f64
            })
            .collect();
        Split { tv: ends(&tv), real: ends(&real), field_var }
    }

    fn setup() -> (ThreatEnv, EnvConfig) {
        let cfg = ThreatConfig {
            size: SIZE,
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
        Imsm::new(icfg, Decoder::Physics(env_cfg.physics(&Default::default()).unwrap().unwrap()), obs_dim, 4, 1)
    }

    /// The noisy TV: cells whose readings are pure N(0, τ²) noise, τ = 1, in
    /// a field redrawn every episode. The UAV circles it while each module
    /// trains on what it sees. Measured, and asserted with margins:
    /// - ICM's curiosity decays (8.4 -> 3.5 nats a step): its inverse-model
    ///   features ignore what the action does not change.
    /// - IMSM with a **fixed** σ_φ = 0.1 and no persistence (the old
    ///   ablation): the posterior learns to encode each noisy reading, which
    ///   the prior cannot predict, so KL[q‖p] per TV reading rises to the
    ///   model's mutual information, ½·ln(τ²/σ_φ²) = 2.30 nats
    ///   (0.0076 -> 2.44).
    /// - A **learned** σ_φ alone slows that but does not stop it: 0.0070 ->
    ///   0.061 per TV reading, as much as a real cell earns (0.054).
    /// - IMSM's **default** adds the persistence weight: the TV's readings
    ///   never repeat, so its cells earn exactly 0 once each has 32 pairs
    ///   (0.0037 -> 0), while real cells keep their surprise (0.052). The
    ///   estimate behind it matches the truth: per cell, the noise it finds
    ///   is τ² on the TV and the sensor's 0.2² elsewhere, and the state's
    ///   variance is the true field's variance over the episodes.
    #[test]
    fn on_a_noisy_tv_icm_decays_and_imsm_earns_nothing_from_noise() {
        let (mut env, env_cfg) = setup();
        let d = IntrinsicConfig::default();
        let obs_dim = env.layout().len();
        let phys = env_cfg.physics(&Default::default()).unwrap().unwrap();

        let mut icm =
            intrinsic::build(&IntrinsicConfig { method: Method::Icm, ..d.clone() }, None, obs_dim, 4, 1).unwrap();
        let (icm_early, icm_late) = measure(icm.as_mut(), &mut env);
        assert!(icm_late < 0.6 * icm_early, "ICM: {icm_early} -> {icm_late}");

        let imsm_cfg = IntrinsicConfig { method: Method::Imsm, ..d.clone() };
        let fixed = IntrinsicConfig { learn_sigma: false, sigma_phi: 0.1, persistence: false, ..imsm_cfg.clone() };
        let (early, late) = measure_split(&mut imsm(&fixed, &env_cfg, obs_dim), &mut env, phys.as_ref()).tv;
        let limit = 0.5 * (1.0f64 / 0.01).ln();
        assert!(late > 10.0 * early, "fixed σφ=0.1: {early} -> {late} per TV reading");
        assert!((0.7 * limit..1.3 * limit).contains(&late), "fixed σφ: late {late} vs limit {limit}");

        let sigma_only = IntrinsicConfig { persistence: false, ..imsm_cfg.clone() };
        let s = measure_split(&mut imsm(&sigma_only, &env_cfg, obs_dim), &mut env, phys.as_ref());
        assert!(s.tv.1 > 3.0 * s.tv.0, "learned σφ alone: {:?} per TV reading", s.tv);

        for sigma_phi in [d.sigma_phi, 0.1] {
            let icfg = IntrinsicConfig { sigma_phi, ..imsm_cfg.clone() };
            let mut m = imsm(&icfg, &env_cfg, obs_dim);
            let got = measure_split(&mut m, &mut env, phys.as_ref());
            let (tv, real) = (got.tv, got.real);
            assert!(tv.1 <= 0.2 * tv.0, "default from σφ={sigma_phi}: {tv:?} per TV reading");
            assert!(
                real.1 > 0.5 * s.real.1,
                "default from σφ={sigma_phi}: real {real:?}, without persistence {:?}",
                s.real
            );

            // The learned σ_φ on the cells the loop reads most: τ = 1 on the TV; on real cells the
            // sensor's 0.2 plus what the model has not learned of a field redrawn every episode
            // (measured 0.26-0.38).
            let (p, sigma) = (m.persistence().unwrap(), m.sigma());
            let (tv_sigma, real_sigma): (Vec<_>, Vec<_>) = (0..SIZE * SIZE)
                .filter(|&c| p.pairs(c) >= 1000.0)
                .map(|c| (on_tv(c), sigma[c]))
                .partition(|(tv, _)| *tv);
            assert!(tv_sigma.iter().all(|(_, s)| (0.85..1.15).contains(s)), "σφ on the TV: {tv_sigma:?}");
            assert!(real_sigma.iter().all(|(_, s)| (0.15..0.45).contains(s)), "σφ on real cells: {real_sigma:?}");

            // The estimate, cell by cell, against the truth.
            let mut checked = 0;
            for c in 0..SIZE * SIZE {
                let Some((state, noise, _)) = p.estimate(c) else { continue };
                if on_tv(c) {
                    assert!((noise - 1.0).abs() < 0.15, "cell {c} on the TV: noise {noise}");
                    assert_eq!(p.weight(c, 1.0), 0.0, "cell {c} on the TV: state {state}");
                } else if p.pairs(c) >= 1000.0 {
                    let var = got.field_var[c];
                    assert!((noise - 0.04).abs() < 0.15 * 0.04, "cell {c}: noise {noise}");
                    assert!((state - var).abs() < 0.3 * var + 0.002, "cell {c}: state {state} vs field {var}");
                    assert_eq!(p.weight(c, 1.0), 1.0, "cell {c}: state {state}");
                    checked += 1;
                }
            }
            assert!(checked >= 10, "{checked} real cells with 1000 pairs");
        }
    }
}
