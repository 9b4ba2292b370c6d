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
fn good_fraction(method: Method, size: usize, seed: u64) -> f64 {
    let cfg = TrainConfig {
        seed,
        env: EnvConfig::DeepSea { size, mapping_seed: None },
        total_steps: 10_000 * size as u64,
        intrinsic: IntrinsicConfig { method, ..IntrinsicConfig::default() },
        ..TrainConfig::default()
    };
    let s = train(&cfg, |_, _| {}).unwrap();
    let eps: Vec<_> = s.episodes.iter().take(10_000).collect();
    assert!(eps.len() >= 9_900, "{} episodes", eps.len());
    eps.iter().filter(|e| e.success).count() as f64 / eps.len() as f64
}

#[test]
fn deep_sea_20_is_not_solved_without_intrinsic_reward_and_is_with_rnd() {
    let none = good_fraction(Method::None, 20, 1);
    assert!(none < 0.1, "no intrinsic reward: {none} good episodes");
    for seed in [1, 2] {
        let rnd = good_fraction(Method::Rnd, 20, seed);
        assert!(rnd >= 0.1, "RND, seed {seed}: only {rnd} good episodes");
    }
}

#[test]
fn the_actor_and_learner_run_imsm_and_the_learner_trains_it() {
    let dir = scratch("imsm-dist");
    let cfg = dir.join("imsm.toml");
    std::fs::write(&cfg, "[env]\nname = \"deep_sea\"\nsize = 6\n[intrinsic]\nmethod = \"imsm\"\n").unwrap();
    let (m, ck) = (dir.join("learner.jsonl"), dir.join("ckpt"));
    let ep = endpoint(free_port());
    let mut l = Proc::spawn(
        &dir,
        "learner",
        "learner",
        &[
            "run",
            "--run",
            "imsm",
            "--listen",
            &ep,
            "--config",
            cfg.to_str().unwrap(),
            "--spawn-actors",
            "1",
            "--sync",
            "--max-updates",
            "40",
            "--metrics",
            m.to_str().unwrap(),
            "--checkpoint-dir",
            ck.to_str().unwrap(),
        ],
    );
    let status = l.wait_timeout(Duration::from_secs(90)).expect("learner did not finish within 90 s");
    assert!(status.success(), "learner failed");
    let ups = imsm_tests::updates(&m);
    assert_eq!(ups.len(), 40);
    // The actor computed surprise: every trajectory carries positive J_i.
    assert!(ups.iter().all(|u| u["intrinsic_mean"].as_f64().unwrap() > 0.0), "an update without J_i");
    // The learner trained the model: its negative ELBO fell.
    let loss = |u: &serde_json::Value| u["intrinsic_loss"].as_f64().unwrap();
    let (first, last) = (loss(&ups[0]), loss(ups.last().unwrap()));
    assert!(last < 0.5 * first, "ELBO loss {first} -> {last}");
    let ckpt = checkpoint::load(&ck).unwrap();
    assert!(ckpt.blobs.contains_key("imsm/model"), "blobs: {:?}", ckpt.blobs.keys().collect::<Vec<_>>());
    assert!(ckpt.blobs.contains_key("intrinsic_norm"));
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
