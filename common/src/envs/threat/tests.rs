use super::*;
use crate::env::{Policy, RandomPolicy};
use crate::envs::EnvConfig;
use crate::train::TrainConfig;

fn episode(env: &mut ThreatEnv, planner: &mut dyn Policy<ThreatEnv>, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(seed), &mut obs);
    planner.reset(env);
    let (mut rewards, mut all_obs) = (Vec::new(), obs.clone());
    loop {
        let a = planner.act(env, &obs).unwrap();
        let s = env.step(a, &mut obs);
        rewards.push(s.reward);
        all_obs.extend_from_slice(&obs);
        if s.terminated {
            return (rewards, all_obs);
        }
    }
}

#[test]
fn same_seed_same_field_readings_and_rewards() {
    let cfg = ThreatConfig { reward: RewardMode::Dense, outlier_prob: 0.05, ..ThreatConfig::default() };
    let run = |seed| {
        let mut env = ThreatEnv::new(cfg.clone()).unwrap();
        let (r, o) = episode(&mut env, &mut RandomPolicy::new(3), seed);
        (env.field().to_vec(), env.threats().to_vec(), r, o)
    };
    let (a, b, c) = (run(11), run(11), run(12));
    assert_eq!(a, b);
    assert_ne!(a.0, c.0);
    assert_ne!(a.3, c.3);
    // Episodes after the first continue the env's RNG: a new field each time.
    let mut env = ThreatEnv::new(cfg).unwrap();
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(1), &mut obs);
    let first = env.field().to_vec();
    env.reset(None, &mut obs);
    assert_ne!(first, env.field());
}

#[test]
fn baseline1_beats_the_random_walk_by_a_clear_margin() {
    let cfg = ThreatConfig::with_size(30);
    let b1 = planner::evaluate(&cfg, &mut GreedyInfo::new(3), 30, 1000).unwrap();
    let rw = planner::evaluate(&cfg, &mut RandomPolicy::new(5), 30, 1000).unwrap();
    assert!(b1.success_rate >= rw.success_rate + 0.3, "baseline 1 {b1:?} vs random walk {rw:?}");
    assert!(b1.mean_gain_per_cell > 2.0 * rw.mean_gain_per_cell, "{b1:?} vs {rw:?}");
}

#[test]
fn lawnmower_localises_a_single_gaussian_threat_given_full_coverage() {
    let cfg = ThreatConfig {
        threats: 1,
        mix: ThreatMix { point: 0.0, line: 0.0, gaussian: 1.0 },
        horizon: 0.3, // 270 steps; the scan needs about 230
        ..ThreatConfig::default()
    };
    let e = planner::evaluate(&cfg, &mut Lawnmower::default(), 10, 50).unwrap();
    assert_eq!(e.success_rate, 1.0, "{e:?}");
    // With too little time for the scan, it fails on some.
    let short = ThreatConfig { horizon: 0.05, ..cfg };
    let e = planner::evaluate(&short, &mut Lawnmower::default(), 10, 50).unwrap();
    assert!(e.success_rate < 1.0, "{e:?}");
}

#[test]
fn lawnmower_covers_every_cell() {
    let cfg = ThreatConfig { horizon: 0.3, ..ThreatConfig::default() };
    let mut env = ThreatEnv::new(cfg).unwrap();
    episode(&mut env, &mut Lawnmower::default(), 4);
    let b = env.belief();
    assert!((0..b.len()).all(|c| b.var(c) < 0.5 * b.prior_var));
}

#[test]
fn sparse_reward_pays_the_episode_gain_only_at_a_successful_end() {
    let cfg = ThreatConfig { horizon: 0.3, ..ThreatConfig::default() };
    let mut env = ThreatEnv::new(cfg.clone()).unwrap();
    let (mut paid, mut unpaid) = (0, 0);
    for seed in 0..8 {
        let (r, _) = episode(&mut env, &mut Lawnmower::default(), seed);
        assert_eq!(r.len(), cfg.max_steps());
        assert!(r[..r.len() - 1].iter().all(|&x| x == 0.0));
        let last = *r.last().unwrap() as f64;
        if env.success() {
            assert!((last - env.episode_gain() / 900.0).abs() < 1e-6 && last > 0.0);
            paid += 1;
        } else {
            assert_eq!(last, 0.0);
            unpaid += 1;
        }
    }
    assert!(paid > 0, "no success in 8 lawnmower episodes ({unpaid} failures)");
}

#[test]
fn dense_reward_is_the_per_step_information_gain() {
    let cfg = ThreatConfig { reward: RewardMode::Dense, ..ThreatConfig::default() };
    let mut env = ThreatEnv::new(cfg).unwrap();
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(2), &mut obs);
    let (mut sum, mut revisit) = (0.0, f64::INFINITY);
    for t in 0..40 {
        // Right then left: the second pass reads known cells and gains less.
        let s = env.step(if t < 20 { 3 } else { 2 }, &mut obs);
        assert!((s.reward as f64 - env.step_gain() / 900.0).abs() < 1e-9);
        assert!(s.reward > 0.0);
        sum += env.step_gain();
        if t >= 22 {
            revisit = revisit.min(env.step_gain());
        }
    }
    assert!(revisit < sum / 40.0);
}

#[test]
fn physics_operator_reproduces_noise_free_readings_and_its_jacobian() {
    let cfg = ThreatConfig { noise_std: 1e-9, ..ThreatConfig::default() };
    let mut env = ThreatEnv::new(cfg.clone()).unwrap();
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(8), &mut obs);
    let phys = ThreatPhysics::new(&cfg);
    let m = phys.feature_dim();
    assert_eq!(m, 13);
    // Walk into a corner so that part of the footprint is off the grid.
    for a in [0, 2].into_iter().cycle().take(60).chain([1, 3, 3]) {
        env.step(a, &mut obs);
        let (x, y) = env.position();
        assert_eq!(phys.position(&obs), (x, y));
        // z: the true intensity under each footprint cell (0 off the grid).
        let z: Vec<f64> =
            env.taps().iter().map(|t| sensor::cell(30, x, y, t).map_or(0.0, |c| env.field()[c] as f64)).collect();
        let (mut phi, mut g) = (vec![0.0; m], vec![0.0; m]);
        phys.features(&obs, &mut phi);
        phys.decode(&obs, &z, &mut g);
        for j in 0..m {
            assert!((phi[j] as f64 - g[j]).abs() < 1e-6, "tap {j} at ({x}, {y}): {} vs {}", phi[j], g[j]);
        }
        // The Jacobian against central differences of g, and the VJP against Jᵀr.
        let mut jac = vec![0.0; m * m];
        phys.jacobian(&obs, &z, &mut jac);
        for k in 0..m {
            let (mut zp, mut zm) = (z.clone(), z.clone());
            zp[k] += 1e-6;
            zm[k] -= 1e-6;
            let (mut gp, mut gm) = (vec![0.0; m], vec![0.0; m]);
            phys.decode(&obs, &zp, &mut gp);
            phys.decode(&obs, &zm, &mut gm);
            for j in 0..m {
                assert!(((gp[j] - gm[j]) / 2e-6 - jac[j * m + k]).abs() < 1e-8);
            }
        }
        let r: Vec<f64> = (0..m).map(|j| j as f64 - 6.0).collect();
        let mut dz = vec![0.0; m];
        phys.vjp(&obs, &z, &r, &mut dz);
        for k in 0..m {
            let jtr: f64 = (0..m).map(|j| jac[j * m + k] * r[j]).sum();
            assert!((dz[k] - jtr).abs() < 1e-12);
        }
    }
    assert_eq!(env.position(), (2, 1));
    assert!(env.physics().is_some());
}

#[test]
fn observation_has_a_fixed_size_and_says_what_it_should() {
    let mut lens = Vec::new();
    for n in [30, 100] {
        let cfg = ThreatConfig::with_size(n);
        let mut env = ThreatEnv::new(cfg.clone()).unwrap();
        let l = env.layout();
        lens.push(l.len());
        let mut obs = vec![f32::NAN; l.len()];
        env.reset(Some(1), &mut obs);
        assert!(obs.iter().all(|v| v.is_finite()));
        assert_eq!(obs[l.time_left()], 1.0);
        let before: f32 = obs[l.coarse_map()].iter().sum();
        for _ in 0..10 {
            env.step(3, &mut obs);
        }
        let (x, y) = env.position();
        let centre = l.window * l.window / 2;
        let c = y * n + x;
        assert_eq!(obs[l.mean()][centre], env.belief().mean(c) as f32);
        assert_eq!(obs[l.std()][centre], env.belief().var(c).sqrt() as f32);
        assert_eq!(&obs[l.readings()], env.readings());
        assert!(obs[l.coarse_map()].iter().sum::<f32>() < before);
        assert!((obs[l.time_left()] - (1.0 - 10.0 / cfg.max_steps() as f32)).abs() < 1e-6);
    }
    assert_eq!(lens[0], lens[1]);
    assert_eq!(lens[0], 2 * 49 + 13 + 2 + 36 + 1);
}

#[test]
fn malformed_configs_name_the_field() {
    let field_of = |cfg: ThreatConfig| match cfg.validate() {
        Err(crate::Error::Config { field, reason }) => (field, reason),
        other => panic!("expected a config error, got {other:?}"),
    };
    let d = ThreatConfig::default();
    let (f, r) = field_of(ThreatConfig { size: 4, footprint_radius: 2, ..d.clone() });
    assert_eq!(f, "env.size");
    assert!(r.contains("footprint"), "{r}");
    assert_eq!(field_of(ThreatConfig { threats: 0, ..d.clone() }).0, "env.threats");
    assert!(ThreatConfig { threats: 0, reward: RewardMode::Dense, ..d.clone() }.validate().is_ok());
    for alpha in [0.0, -0.5, f64::NAN, f64::INFINITY] {
        assert_eq!(field_of(ThreatConfig { alpha, ..d.clone() }).0, "env.alpha");
    }
    assert_eq!(field_of(ThreatConfig { noise_std: 0.0, ..d.clone() }).0, "env.noise_std");
    assert_eq!(field_of(ThreatConfig { window: 4, ..d.clone() }).0, "env.window");
    assert_eq!(field_of(ThreatConfig { outlier_scale: [3.0, 2.0], ..d.clone() }).0, "env.outlier_scale");
    let tv = NoisyTv { x: 30, y: 3, radius: 2.0, std: 1.0 };
    assert_eq!(field_of(ThreatConfig { noisy_tv: Some(tv), ..d.clone() }).0, "env.noisy_tv");
    let tv = NoisyTv { x: 3, y: 3, radius: 2.0, std: 0.0 };
    assert_eq!(field_of(ThreatConfig { noisy_tv: Some(tv), ..d.clone() }).0, "env.noisy_tv");

    // Through a run's TOML: values, unknown keys and the env table.
    let parse = |s: &str| {
        toml::from_str::<TrainConfig>(s).map_err(|e| e.to_string()).and_then(|c| {
            c.validate().map_err(|e| e.to_string())?;
            Ok(c)
        })
    };
    let ok = parse("[env]\nname = \"threat\"\nsize = 40\nalpha = 0.7\n").unwrap();
    assert_eq!(ok.env, EnvConfig::Threat(ThreatConfig { size: 40, alpha: 0.7, ..d }));
    let e = parse("[env]\nname = \"threat\"\nalpha = 0.0\n").unwrap_err();
    assert!(e.contains("env.alpha"), "{e}");
    let e = parse("[env]\nname = \"threat\"\nsise = 40\n").unwrap_err();
    assert!(e.contains("sise"), "{e}");
    let e = parse("[env]\nname = \"threat\"\nreward = \"sometimes\"\n").unwrap_err();
    assert!(e.contains("sometimes") || e.contains("reward"), "{e}");
    assert!(EnvConfig::parse("threat:x").is_err());
    assert_eq!(EnvConfig::parse("threat:40").unwrap().id(), "threat:40");
    assert!(EnvConfig::Threat(ThreatConfig { size: 3, ..ThreatConfig::default() }).make(0).is_err());
}

#[test]
fn noisy_tv_cells_read_pure_noise() {
    let tv = NoisyTv { x: 10, y: 10, radius: 2.0, std: 1.5 };
    let cfg = ThreatConfig { noisy_tv: Some(tv), ..ThreatConfig::default() };
    let mut env = ThreatEnv::new(cfg).unwrap();
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(1), &mut obs);
    let (mut tv_sq, mut tv_n, mut other_sq, mut other_n) = (0.0, 0, 0.0, 0);
    for t in 0..4000 {
        // Stay around (10, 10): right, left, down, up.
        env.move_and_read([3, 2, 1, 0][t % 4]);
        if t == 0 {
            for _ in 0..40 {
                let (x, y) = env.position();
                let a = if x < 10 {
                    3
                } else if x > 10 {
                    2
                } else if y < 10 {
                    1
                } else {
                    0
                };
                env.move_and_read(a);
            }
        }
        let (x, y) = env.position();
        for (tap, r) in env.taps().iter().zip(env.readings()) {
            let Some(c) = sensor::cell(30, x, y, tap) else { continue };
            let (cx, cy) = ((c % 30) as f64, (c / 30) as f64);
            let resid = *r as f64 - tap.gain * env.field()[c] as f64;
            if (cx - 10.0).powi(2) + (cy - 10.0).powi(2) <= 4.0 {
                tv_sq += (*r as f64).powi(2);
                tv_n += 1;
            } else {
                other_sq += resid * resid;
                other_n += 1;
            }
        }
    }
    let (tv_std, other_std) = ((tv_sq / tv_n as f64).sqrt(), (other_sq / other_n as f64).sqrt());
    assert!((tv_std - 1.5).abs() < 0.05, "TV readings std {tv_std}");
    assert!((other_std - 0.2).abs() < 0.01, "other residual std {other_std}");
}

/// The evaluation's share of steps that read the TV, against a count from
/// the geometry alone: a step reads the TV when some grid cell lies both in
/// the footprint disc around the UAV and in the TV's disc.
#[test]
fn tv_fraction_counts_the_steps_whose_footprint_meets_the_tv() {
    let tv = NoisyTv { x: 8, y: 9, radius: 2.5, std: 1.0 };
    let cfg = ThreatConfig { size: 16, noisy_tv: Some(tv), ..ThreatConfig::default() };
    let (n, r) = (cfg.size as i64, cfg.footprint_radius as i64);
    let meets = |(x, y): (usize, usize)| {
        (0..n * n).any(|c| {
            let (cx, cy) = (c % n, c / n);
            let (dx, dy) = (cx - x as i64, cy - y as i64);
            let (tx, ty) = ((cx - tv.x as i64) as f64, (cy - tv.y as i64) as f64);
            dx * dx + dy * dy <= r * r && tx * tx + ty * ty <= tv.radius * tv.radius
        })
    };
    // The episodes `evaluate` plays: one env and one walk, episode i seeded 7 + i.
    let (mut env, mut walk) = (ThreatEnv::new(cfg.clone()).unwrap(), RandomPolicy::new(40));
    let mut obs = vec![0.0; env.layout().len()];
    let (mut steps, mut hits) = (0, 0);
    for i in 0..20 {
        env.reset(Some(7 + i), &mut obs);
        walk.reset(&env);
        loop {
            let s = env.step(walk.act(&env, &obs).unwrap(), &mut obs);
            steps += 1;
            hits += meets(env.position()) as usize;
            if s.terminated || s.truncated {
                break;
            }
        }
    }
    let want = hits as f64 / steps as f64;
    assert!(want > 0.05 && want < 0.95, "the walk should meet the TV on some steps only: {want}");
    let e = planner::evaluate(&cfg, &mut RandomPolicy::new(40), 20, 7).unwrap();
    assert_eq!(e.tv_fraction, Some(want));
    let none = ThreatConfig { noisy_tv: None, ..cfg };
    assert_eq!(planner::evaluate(&none, &mut RandomPolicy::new(40), 1, 7).unwrap().tv_fraction, None);
}

#[test]
fn outliers_appear_at_the_configured_rate() {
    // Fraction of readings more than 4σ from h·f. Without outliers that is
    // 2Φ(−4) ≈ 6e-5. With prob p the noise is scaled by m ~ U[5, 10], and
    // then exceeds 4σ with probability E_m[2Φ(−4/m)] ≈ 0.56.
    let tail = |p: f64| {
        let cfg = ThreatConfig { outlier_prob: p, ..ThreatConfig::default() };
        let mut env = ThreatEnv::new(cfg).unwrap();
        let mut obs = vec![0.0; env.layout().len()];
        env.reset(Some(6), &mut obs);
        let (mut far, mut all) = (0usize, 0usize);
        for t in 0..20_000 {
            env.move_and_read([0, 1, 2, 3][(t * 7 + t / 3) % 4]);
            let (x, y) = env.position();
            for (tap, r) in env.taps().iter().zip(env.readings()) {
                if let Some(c) = sensor::cell(30, x, y, tap) {
                    all += 1;
                    far += ((*r as f64 - tap.gain * env.field()[c] as f64).abs() > 0.8) as usize;
                }
            }
        }
        far as f64 / all as f64
    };
    let (clean, dirty) = (tail(0.0), tail(0.1));
    assert!(clean < 0.001, "{clean}");
    assert!((0.045..0.067).contains(&dirty), "{dirty}");
}
