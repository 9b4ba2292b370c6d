//! The training loop's tests.

use crate::envs::EnvConfig;
use crate::intrinsic::IntrinsicConfig;
use crate::nn::AdamConfig;
use crate::rl::{LossConfig, Rollout};

use super::*;

/// A policy made deterministic (entropy ≈ 0) has no gradient back: the
/// entropy bonus leaves it there, and the floor's term pulls it out. Once
/// the entropy is above the floor, the term's weight falls back to 0.
#[test]
fn an_entropy_floor_pulls_a_deterministic_policy_back() {
    let run = |floor: f64| {
        // The threat field's sparse reward keeps the advantages small, as
        // in the runs where policies collapsed.
        let cfg = TrainConfig {
            env: EnvConfig::parse("threat:12").unwrap(),
            loss: LossConfig { ent_floor: floor, ..LossConfig::default() },
            ..TrainConfig::default()
        };
        let mut l = Learner::new(&cfg).unwrap();
        let p = &mut l.agent.params;
        let w = p.layout().get("actor.2.weight").unwrap().range();
        let b = p.layout().get("actor.2.bias").unwrap().range();
        p.values[w].fill(0.0);
        p.values[b].copy_from_slice(&[12.0, -12.0, -12.0, -12.0]);
        let mut collector = Collector::new(&cfg.env, cfg.num_envs, 1, 1).unwrap();
        let mut r = Rollout::default();
        let (mut first, mut last, mut peak) = (None, 0.0, 0.0f64);
        for _ in 0..300 {
            collector.collect(&l.agent, cfg.rollout_len, &mut r).unwrap();
            let s = l.update(&r);
            first.get_or_insert(s.loss.entropy);
            (last, peak) = (s.loss.entropy, peak.max(s.ent_floor_weight));
        }
        (first.unwrap(), last, peak, l.ent_floor.weight)
    };
    let (h0, h_fixed, peak_fixed, _) = run(0.0);
    assert!(h0 < 1e-3, "the start is deterministic: H = {h0}");
    assert!(h_fixed < 1e-3, "the bonus alone left it deterministic, H = {h_fixed}");
    assert_eq!(peak_fixed, 0.0);
    let (_, h_floor, peak, end) = run(0.3);
    assert!(h_floor > 0.3, "the floor brought the entropy back to {h_floor}");
    assert!(peak > 0.0 && peak <= 1.0, "the weight rose, boundedly, to {peak}");
    assert!(end < peak, "and fell once the entropy was above the floor ({end} < {peak})");
}

/// A partial `[adam]` or `[intrinsic.adam]` table changes only the keys
/// it names; the rest keep the trainer's and the modules' own defaults,
/// which differ from each other and from `AdamConfig::default()`.
#[test]
fn a_partial_adam_table_keeps_the_other_defaults() {
    let cfg: TrainConfig = toml::from_str("[adam]\nbeta1 = 0.9\n[intrinsic.adam]\nlr = 0.002\n").unwrap();
    assert_eq!(cfg.adam, AdamConfig { beta1: 0.9, ..TrainConfig::default_adam() });
    assert_eq!(cfg.intrinsic.adam, AdamConfig { lr: 0.002, ..IntrinsicConfig::default_adam() });
    assert_eq!(cfg.adam.max_grad_norm, Some(0.5));
    assert_eq!(cfg.intrinsic.adam.max_grad_norm, Some(1.0));
    // A whole table round-trips, and a misspelt key is named with its line.
    let back: TrainConfig = toml::from_str(&toml::to_string(&cfg).unwrap()).unwrap();
    assert_eq!(back, cfg);
    let e = toml::from_str::<TrainConfig>("seed = 2\n[adam]\nbeta_1 = 0.9\n").unwrap_err().to_string();
    assert!(e.contains("beta_1") && e.contains("line 3"), "{e}");
}

/// `[intrinsic.physics]` sets IMSM's latent; a misspelt key is named.
#[test]
fn the_physics_table_sets_the_virtual_nodes_and_names_a_misspelt_key() {
    let cfg: TrainConfig = toml::from_str("[intrinsic.physics]\nvirtual_nodes = 64\n").unwrap();
    assert_eq!(cfg.intrinsic.physics.virtual_nodes, 64);
    assert_eq!(TrainConfig::default().intrinsic.physics.virtual_nodes, 0);
    let e = toml::from_str::<TrainConfig>("[intrinsic.physics]\nvirtual_node = 64\n").unwrap_err().to_string();
    assert!(e.contains("virtual_node") && e.contains("line 2"), "{e}");
    // Only IMSM has a physical latent: with another method the key would do nothing.
    let e = cfg.intrinsic.validate().unwrap_err().to_string();
    assert!(e.contains("intrinsic.physics.virtual_nodes"), "{e}");
    let imsm = IntrinsicConfig { method: crate::intrinsic::Method::Imsm, ..cfg.intrinsic.clone() };
    assert!(imsm.validate().is_ok());
}

/// Each pass recomputes the target policy and values, so two epochs on a
/// batch are exactly two one-epoch updates on it (with no intrinsic
/// module, whose own update would also run twice).
#[test]
fn two_epochs_on_a_batch_are_two_updates_on_it() {
    let cfg = TrainConfig::default();
    let mut once = Learner::new(&cfg).unwrap();
    let mut twice = Learner::new(&TrainConfig { epochs: 2, ..cfg.clone() }).unwrap();
    let mut collector = Collector::new(&cfg.env, cfg.num_envs, 1, 1).unwrap();
    let mut r = Rollout::default();
    collector.collect(&once.agent, cfg.rollout_len, &mut r).unwrap();
    let first = once.update(&r);
    let after_one = once.agent.params.values.clone();
    once.update(&r);
    let s = twice.update(&r);
    assert_eq!(twice.adam.step, 2);
    assert_ne!(after_one, once.agent.params.values, "the second pass moved the policy");
    assert_eq!(twice.agent.params.values, once.agent.params.values);
    assert_eq!(s.loss, first.loss, "the report is the first pass's");
}

/// With `anneal_lr` the step size falls linearly in the env steps
/// trained on before each update; without it, it stays put.
#[test]
fn anneal_lr_decays_the_step_size_linearly_over_the_run() {
    let base = TrainConfig { total_steps: 8 * 32 * 10, ..TrainConfig::default() };
    for anneal in [false, true] {
        let mut lrs = Vec::new();
        train(&TrainConfig { anneal_lr: anneal, ..base.clone() }, |rec, _| lrs.push(rec.lr)).unwrap();
        assert_eq!(lrs.len(), 10);
        for (k, lr) in lrs.iter().enumerate() {
            let want = if anneal { 1e-3 * (1.0 - k as f64 / 10.0) } else { 1e-3 };
            assert!((lr - want).abs() < 1e-12, "anneal {anneal}, update {k}: lr {lr}, want {want}");
        }
    }
}

#[test]
fn an_update_on_extreme_values_is_skipped_and_the_policy_stays_finite() {
    let cfg = TrainConfig::default();
    let mut learner = Learner::new(&cfg).unwrap();
    let mut collector = Collector::new(&cfg.env, cfg.num_envs, 1, 1).unwrap();
    let mut good = Rollout::default();
    collector.collect(&learner.agent, cfg.rollout_len, &mut good).unwrap();
    assert!(!learner.update(&good).skipped);
    let before = learner.agent.params.values.clone();
    // Finite inputs whose activations overflow f32 (the worked example of the issue).
    let mut huge_obs = good.clone();
    huge_obs.obs.iter_mut().for_each(|v| *v = 1e30);
    let mut huge_reward = good.clone();
    huge_reward.rewards.iter_mut().for_each(|v| *v = 1e30);
    for r in [&huge_obs, &huge_reward] {
        assert!(r.validate().is_ok(), "finite, so the wire check alone lets it through");
        let s = learner.update(r);
        assert!(s.skipped, "loss {:?}, grad norm {}", s.loss, s.grad_norm);
        assert_eq!(learner.agent.params.values, before, "a skipped update changed the policy");
    }
    assert_eq!(learner.skipped_updates, 2);
    assert_eq!(learner.adam.step, 1);
    assert!(!learner.update(&good).skipped, "training goes on after a skipped batch");
    assert!(learner.agent.params.values.iter().all(|v| v.is_finite()));
}
