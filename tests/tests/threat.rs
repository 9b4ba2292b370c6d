//! The threat field through the trainer and through the real actor and
//! learner processes.

use std::time::Duration;

use imsm_common::checkpoint;
use imsm_common::env::RandomPolicy;
use imsm_common::env::RewardMode;
use imsm_common::envs::EnvConfig;
use imsm_common::envs::threat::{ThreatConfig, planner};
use imsm_common::train::{TrainConfig, train};
use imsm_tests::{Proc, scratch};

/// A 12×12 field with two threats and the dense reward: small enough to
/// learn in about a second.
fn small_dense() -> ThreatConfig {
    ThreatConfig { size: 12, threats: 2, reward: RewardMode::Dense, ..ThreatConfig::default() }
}

#[test]
fn a2c_learns_the_dense_threat_field_and_beats_the_random_walk() {
    let env = small_dense();
    let random = planner::evaluate(&env, &mut RandomPolicy::new(9), 400, 5000).unwrap();
    for seed in [1, 2] {
        let cfg =
            TrainConfig { seed, env: EnvConfig::Threat(env.clone()), total_steps: 300_000, ..TrainConfig::default() };
        let s = train(&cfg, |_, _| {}).unwrap();
        let last: Vec<_> = s.episodes.iter().rev().take(400).collect();
        let ret = last.iter().map(|e| e.ret).sum::<f64>() / last.len() as f64;
        let success = last.iter().filter(|e| e.success).count() as f64 / last.len() as f64;
        assert!(ret > 1.8 * random.mean_return, "seed {seed}: return {ret} vs random walk {}", random.mean_return);
        assert!(
            success > random.success_rate + 0.15,
            "seed {seed}: success {success} vs random walk {}",
            random.success_rate
        );
    }
}

#[test]
fn the_actor_and_learner_train_on_the_threat_field_and_render_draws_the_result() {
    let dir = scratch("threat-dist");
    let (m, ck) = imsm_tests::sync_run_with_one_actor(
        &dir,
        "threat",
        "[env]\nname = \"threat\"\nsize = 12\nthreats = 2\nreward = \"dense\"\n",
        30,
    );
    let ckpt = checkpoint::load(&ck).unwrap();
    assert_eq!(ckpt.version, 30);
    assert!(ckpt.config_toml.contains("threat"));
    let episodes = imsm_tests::jsonl(&m).into_iter().filter(|v| v["kind"] == "episode").count();
    assert!(episodes > 0, "the learner saw no finished threat episodes");

    // The trained policy, drawn and evaluated from its checkpoint.
    let png = dir.join("trained.png");
    let mut r = Proc::spawn(
        &dir,
        "render",
        "learner",
        &["render", "--checkpoint", ck.to_str().unwrap(), "--seed", "3", "--out", png.to_str().unwrap()],
    );
    assert!(r.wait_timeout(Duration::from_secs(30)).expect("render finished").success());
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    assert!(r.log().contains("\"policy\":\"checkpoint\""), "{}", r.log());
}

#[test]
fn a_run_with_eval_episodes_reports_the_policy_beside_the_planners_on_the_same_seeds() {
    let dir = scratch("threat-report");
    let cfg = dir.join("run.toml");
    std::fs::write(&cfg, "seed = 5\n[env]\nname = \"threat\"\nsize = 12\nthreats = 2\n").unwrap();
    let ck = dir.join("ckpt");
    let out = std::process::Command::new(imsm_tests::bin("learner"))
        .args(["run", "--run", "report", "--listen", &imsm_tests::endpoint(imsm_tests::free_port())])
        .args(["--config", cfg.to_str().unwrap(), "--spawn-actors", "1", "--max-updates", "10"])
        .args(["--eval-episodes", "20", "--checkpoint-dir", ck.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8(out.stdout).unwrap();
    assert!(line.starts_with("threat N=12, success rate on episodes seeded 5..=24"), "{line}");
    // Baseline 1's figure is what `learner eval` gives on those episodes.
    let eval = std::process::Command::new(imsm_tests::bin("learner"))
        .args(["eval", "--config", cfg.to_str().unwrap(), "--policy", "baseline1", "--episodes", "20"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let v: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let b1 = format!("Baseline 1 {:.2} [", v["success_rate"].as_f64().unwrap());
    assert!(line.contains("trained (none) ") && line.contains(&b1) && line.contains("random walk "), "{line}");
    assert_eq!(&std::fs::read(ck.join("episode.png")).unwrap()[1..4], b"PNG");

    // Any other environment is reported against random play, with its mean return.
    let out = std::process::Command::new(imsm_tests::bin("learner"))
        .args(["run", "--env", "cartpole", "--run", "report-cartpole", "--seed", "9"])
        .args(["--listen", &imsm_tests::endpoint(imsm_tests::free_port()), "--spawn-actors", "1"])
        .args(["--max-updates", "3", "--eval-episodes", "5", "--checkpoint-dir", dir.join("cp").to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let line = String::from_utf8(out.stdout).unwrap();
    assert!(line.starts_with("cartpole, success rate on episodes seeded 9..=13 (95% CI): trained (none) "), "{line}");
    assert!(line.contains(", return ") && line.contains("  |  random "), "{line}");
}

/// `learner train --save` keeps the trained policy: `learner eval` of the
/// checkpoint, sampled or `--greedy`, beats the random walk on the same
/// evaluation episodes.
#[test]
fn train_saves_a_policy_that_eval_scores_above_the_random_walk() {
    let dir = scratch("threat-train-save");
    let cfg = dir.join("run.toml");
    std::fs::write(
        &cfg,
        "seed = 1\ntotal_steps = 300000\n[env]\nname = \"threat\"\nsize = 12\nthreats = 2\nreward = \"dense\"\n",
    )
    .unwrap();
    let ck = dir.join("ck");
    let learner = |args: &[&str]| {
        let out =
            std::process::Command::new(imsm_tests::bin("learner")).args(args).env("RUST_LOG", "warn").output().unwrap();
        assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        out.stdout
    };
    learner(&["train", "--config", cfg.to_str().unwrap(), "--save", ck.to_str().unwrap()]);
    let saved = checkpoint::load(&ck).unwrap();
    assert!(saved.env_steps >= 300_000 && saved.blobs.contains_key("policy"), "{:?}", saved.blobs.keys());
    let eval = |policy: &[&str]| -> f64 {
        let mut args = vec!["eval", "--episodes", "200", "--seed", "5000"];
        args.extend_from_slice(policy);
        let v: serde_json::Value = serde_json::from_slice(&learner(&args)).unwrap();
        assert_eq!(v["greedy"], policy.contains(&"--greedy"), "{v}");
        v["success_rate"].as_f64().unwrap()
    };
    let trained = eval(&["--checkpoint", ck.to_str().unwrap()]);
    let greedy = eval(&["--checkpoint", ck.to_str().unwrap(), "--greedy"]);
    let random = eval(&["--config", cfg.to_str().unwrap(), "--policy", "random_walk"]);
    assert!(trained > random + 0.15, "trained {trained} vs random walk {random}");
    // The most likely action of a trained policy is a good one too.
    assert!(greedy > random + 0.15, "greedy {greedy} vs random walk {random}");
}
