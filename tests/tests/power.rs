//! The power environment through the trainer, and through the real learner
//! and actor processes with every intrinsic module.

use imsm_common::env::RandomPolicy;
use imsm_common::env::RewardMode;
use imsm_common::envs::EnvConfig;
use imsm_common::envs::power::{self, Baseline1, PowerConfig};
use imsm_common::train::{TrainConfig, train};
use imsm_tests::scratch;

/// IEEE 123 at coverage 1.0 with the sparse reward (the default) and
/// `configs/power.toml`'s training settings (the slot policy, an entropy
/// weight of 0.01, a learning rate of 3·10⁻⁴), which the trainer learns in
/// 300 k steps: over seeds 1–10, evaluation success 0.80–0.81 (README,
/// "Power-system environment"), against 0.01 for random play among the
/// allowed actions.
fn ieee123_sparse() -> TrainConfig {
    let mut cfg = TrainConfig {
        env: EnvConfig::Power(PowerConfig::with_case("ieee123")),
        total_steps: 300_000,
        ..TrainConfig::default()
    };
    cfg.loss.ent_coef = 0.01;
    cfg.adam.lr = 3e-4;
    cfg
}

#[test]
fn a_trained_agent_restores_ieee123_under_the_sparse_reward_far_more_often_than_random_play() {
    let env = PowerConfig::with_case("ieee123");
    assert_eq!(env.reward, RewardMode::Sparse, "the default reward");
    let random = power::evaluate(&env, &mut RandomPolicy::new(9), 400, 5000).unwrap();
    assert!(random.success_rate < 0.05, "random play among the allowed actions succeeds {}", random.success_rate);
    for seed in [1, 2] {
        let s = train(&TrainConfig { seed, ..ieee123_sparse() }, |_, _| {}).unwrap();
        let last: Vec<_> = s.episodes.iter().rev().take(1000).collect();
        let success = last.iter().filter(|e| e.success).count() as f64 / last.len() as f64;
        assert!(
            success > random.success_rate + 0.4,
            "seed {seed}: success {success} over the last 1000 episodes vs random {}",
            random.success_rate
        );
    }
}

/// Baseline 1 with the whole system basis restores most episodes; random
/// reconfiguration almost none. (At coverage 0.6 its rate is measured and
/// reported by `learner experiment`, not asserted.)
#[test]
fn baseline1_with_the_full_system_basis_beats_random_reconfiguration() {
    let env = PowerConfig::with_case("ieee123");
    let b1 = power::evaluate(&env, &mut Baseline1::new(), 200, 1).unwrap();
    let random = power::evaluate(&env, &mut RandomPolicy::new(1), 200, 1).unwrap();
    assert!(b1.success_rate > random.success_rate + 0.5, "Baseline 1 {b1:?} vs random {random:?}");
}

#[test]
fn the_power_environment_trains_through_the_learner_and_an_actor_with_every_intrinsic_module() {
    for method in ["none", "icm", "rnd", "lbs", "imsm"] {
        let dir = scratch(&format!("power-{method}"));
        let (m, ck) = imsm_tests::sync_run_with_one_actor(
            &dir,
            &format!("power-{method}"),
            &format!(
                "num_envs = 4\nrollout_len = 16\n[env]\nname = \"power\"\ncase = \"ieee123\"\n\
                 [intrinsic]\nmethod = \"{method}\"\n"
            ),
            6,
        );
        let ups = imsm_tests::updates(&m);
        assert_eq!(ups.len(), 6, "{method}");
        let ck_dir = ck;
        let ck = imsm_common::checkpoint::load(&ck_dir).unwrap();
        assert_eq!(ck.version, 6, "{method}");
        if method != "none" {
            // The actor scored with the module and the learner trained it.
            let ji: Vec<f64> = ups.iter().filter_map(|u| u["intrinsic_mean"].as_f64()).collect();
            assert!(!ji.is_empty() && ji.iter().all(|v| v.is_finite()), "{method}: {ji:?}");
            assert!(ck.optimisers.contains_key("intrinsic"), "{method}: the learner has no optimiser for the module");
        }
        // `learner eval` on the checkpoint scores its transitions with the
        // run's own module, split by what they did to the observable buses.
        let out = std::process::Command::new(imsm_tests::bin("learner"))
            .args(["eval", "--checkpoint", ck_dir.to_str().unwrap(), "--episodes", "5", "--seed", "1000001"])
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        assert!(out.status.success(), "{method}: {}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let j = &v["surprise"];
        if method == "none" {
            assert!(j.is_null(), "{v}");
            continue;
        }
        assert_eq!(j["method"], method, "{v}");
        let steps = |k: &str| j[k]["steps"].as_u64().unwrap();
        assert!(steps("restoring") > 0 && steps("restoring") + steps("unchanged") <= 5 * 16, "{method}: {j}");
        for k in ["restoring", "unchanged"] {
            assert!(j[k]["mean"].as_f64().is_some_and(f64::is_finite), "{method}: {j}");
        }
    }
}

#[test]
fn eval_prints_the_success_rate_and_render_draws_the_feeder() {
    let dir = scratch("power-cli");
    let out = std::process::Command::new(imsm_tests::bin("learner"))
        .args(["eval", "--env", "power:ieee123@0.6", "--policy", "baseline1", "--episodes", "5", "--seed", "3"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rate = v["success_rate"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&rate) && v["episodes"] == 5 && v["coverage"] == 0.6, "{v}");

    // The picture lists the episode's actions; each costs what its verb costs, or nothing where
    // it was refused, and a restored network took at least one action that changed something.
    let png = dir.join("feeder.png");
    let out = std::process::Command::new(imsm_tests::bin("learner"))
        .args(["render", "--env", "power:ieee123@0.6", "--policy", "baseline1", "--seed", "3"])
        .arg("--out")
        .arg(&png)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let acts = v["actions"].as_array().expect("the actions taken");
    let c = PowerConfig::default().costs;
    let price = |verb: &str| match verb {
        "reenable" => c.reenable,
        "channel" => c.channel,
        "mode" => c.mode,
        "replace" => c.replace,
        "relocate" => c.relocate,
        _ => 0.0,
    };
    for a in acts {
        let cost = a["cost"].as_f64().unwrap();
        let verb = a["verb"].as_str().unwrap();
        assert!(cost == 0.0 || (cost - price(verb)).abs() < 1e-9, "{a}");
        assert_eq!(a["bus"].is_null(), verb == "finish", "{a}");
        assert_eq!(a["to"].is_null(), verb != "relocate" || !a["changed"].as_bool().unwrap(), "{a}");
    }
    let spent: f64 = acts.iter().map(|a| a["cost"].as_f64().unwrap()).sum();
    assert!((spent - v["spent"].as_f64().unwrap()).abs() < 1e-9, "{v}");
    if v["success"] == true {
        assert!(acts.iter().any(|a| a["changed"] == true), "restored without a change: {v}");
    }
    assert!(
        acts.iter().any(|a| a["changed"] == true),
        "seed 3 (a jam): some of Baseline 1's channel moves change what the operator sees: {v}"
    );

    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[env]\nname = \"power\"\ncase = \"ieee123\"\ncoverage = 0\n").unwrap();
    let out = std::process::Command::new(imsm_tests::bin("learner"))
        .args(["eval", "--config", bad.to_str().unwrap(), "--policy", "random"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("bad.toml") && err.contains("env.coverage"), "{err}");
}

/// The example config lists every environment field at its default.
#[test]
fn configs_power_toml_is_the_default_environment() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/power.toml");
    let cfg: TrainConfig = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    cfg.validate().unwrap();
    assert_eq!(cfg.env, EnvConfig::Power(PowerConfig::default()));
}

/// IMSM with the exact posterior (`[intrinsic] posterior = "exact"`) on
/// IEEE 123 at coverage 0.6: seed 1, trained 50 k steps through `learner
/// train`, restores most of Baseline 1's evaluation episodes, and its
/// surprise on the steps that made buses observable is more than 1.5 times
/// that on the steps that changed nothing observable (#27's short test; the
/// learned posterior's ratio is about 1). Random play's steps give about 2
/// under the same surprise: the ratio measures the signal, not the policy.
#[test]
fn the_exact_surprise_pays_restoring_steps_more_than_unchanged_ones_after_training() {
    let dir = scratch("power-exact");
    let cfg = dir.join("exact.toml");
    std::fs::write(
        &cfg,
        "seed = 1\ntotal_steps = 50000\n[intrinsic]\nmethod = \"imsm\"\nposterior = \"exact\"\n\
         [env]\nname = \"power\"\ncase = \"ieee123\"\ncoverage = 0.6\n\
         [loss]\nent_coef = 0.01\n[adam]\nlr = 0.0003\n",
    )
    .unwrap();
    let ck = dir.join("ck");
    let run = |args: &[&str]| {
        let out =
            std::process::Command::new(imsm_tests::bin("learner")).args(args).env("RUST_LOG", "warn").output().unwrap();
        assert!(out.status.success(), "learner {args:?}: {}", String::from_utf8_lossy(&out.stderr));
        out.stdout
    };
    run(&["train", "--config", cfg.to_str().unwrap(), "--save", ck.to_str().unwrap()]);
    let out = run(&["eval", "--checkpoint", ck.to_str().unwrap(), "--episodes", "200", "--seed", "1000001"]);
    let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
    // Random play restores 0.010 of these episodes, Baseline 1 0.285.
    assert!(v["success_rate"].as_f64().unwrap() > 0.5, "{v}");
    let j = &v["surprise"];
    assert_eq!(j["method"], "imsm", "{v}");
    let mean = |k: &str| j[k]["mean"].as_f64().unwrap();
    let ratio = mean("restoring") / mean("unchanged");
    assert!(ratio > 1.5, "restoring over unchanged {ratio}: {j}");
}

/// `learner run --eval-episodes` on the power network: the trained policy
/// beside Baseline 1 and random reconfiguration on the same episodes, with
/// Baseline 1's figure the one `learner eval` gives, and its first episode drawn.
#[test]
fn a_power_run_with_eval_episodes_reports_the_policy_beside_baseline1_and_random() {
    let dir = scratch("power-report");
    let cfg = dir.join("run.toml");
    std::fs::write(
        &cfg,
        "seed = 4\nnum_envs = 4\nrollout_len = 16\n[env]\nname = \"power\"\ncase = \"ieee123\"\ncoverage = 0.6\n",
    )
    .unwrap();
    let ck = dir.join("ckpt");
    let out = std::process::Command::new(imsm_tests::bin("learner"))
        .args(["run", "--run", "power-report", "--listen", &imsm_tests::endpoint(imsm_tests::free_port())])
        .args(["--config", cfg.to_str().unwrap(), "--spawn-actors", "1", "--max-updates", "3"])
        .args(["--eval-episodes", "6", "--checkpoint-dir", ck.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8(out.stdout).unwrap();
    let head = "power ieee123 (coverage 0.6), success rate on episodes seeded 4..=9 (95% CI): trained (none) ";
    assert!(line.starts_with(head), "{line}");
    let eval = std::process::Command::new(imsm_tests::bin("learner"))
        .args(["eval", "--config", cfg.to_str().unwrap(), "--policy", "baseline1", "--episodes", "6"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let b1 = format!("Baseline 1 {:.2} [", v["success_rate"].as_f64().unwrap());
    assert!(line.contains(&b1) && line.contains("  |  random "), "{line}");
    assert_eq!(&std::fs::read(ck.join("episode.png")).unwrap()[1..4], b"PNG");
}
