use super::*;
use crate::envs::deep_sea::DeepSeaPhysics;
use crate::envs::threat::{ThreatConfig, ThreatPhysics};
use crate::intrinsic::IntrinsicModule;
use crate::num::central_diff;
use rand::Rng;

fn small_threat() -> ThreatConfig {
    ThreatConfig { size: 5, footprint_radius: 1, window: 1, coarse: 1, ..ThreatConfig::default() }
}

fn cfg() -> IntrinsicConfig {
    IntrinsicConfig { hidden: vec![6], latent_dim: 3, sigma_phi: 0.5, recon_weight: 0.7, ..IntrinsicConfig::default() }
}

/// Random transitions whose observations carry a valid threat position.
fn transitions(obs_dim: usize, n: usize, n_actions: usize, seed: u64) -> Transitions<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut obs = |_| -> Vec<f64> { (0..obs_dim).map(|_| rng.random_range(0.0..1.0)).collect() };
    let o: Vec<f64> = (0..n).flat_map(&mut obs).collect();
    let next: Vec<f64> = (0..n).flat_map(&mut obs).collect();
    let actions = (0..n).map(|i| (i % n_actions) as u32).collect();
    Transitions { obs_dim, obs: o, actions, next, index: (0..n).collect() }
}

fn check_gradient(make: impl Fn() -> Imsm<f64>, tr: &Transitions<f64>) {
    let mut m = make();
    let eps: Vec<f64> = {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        (0..tr.len() * m.latent_dim()).map(|_| StandardNormal.sample(&mut rng)).collect()
    };
    m.loss_and_grad(tr, &eps);
    let analytic = m.params.grads.clone();
    let num = central_diff(
        |p| {
            let mut m = make();
            m.params.values.copy_from_slice(p);
            m.loss_and_grad(tr, &eps).loss
        },
        &m.params.values,
    );
    for (i, (n, a)) in num.iter().zip(&analytic).enumerate() {
        assert!((n - a).abs() < 1e-6 * (1.0 + n.abs()), "param {i} of {}: numeric {n} vs analytic {a}", num.len());
    }
}

#[test]
fn elbo_gradient_with_the_physics_decoder_matches_finite_differences() {
    let t = small_threat();
    let phys = ThreatPhysics::new(&t);
    let obs_dim = 2 + 5 + 2 + 1 + 1;
    let tr = transitions(obs_dim, 7, 4, 1);
    check_gradient(|| Imsm::<f64>::new(&cfg(), Decoder::Physics(Box::new(phys.clone())), obs_dim, 4, 9), &tr);
}

#[test]
fn elbo_gradient_with_physics_plus_a_learned_residual_matches_finite_differences() {
    let t = small_threat();
    let phys = ThreatPhysics::new(&t);
    let obs_dim = 2 + 5 + 2 + 1 + 1;
    let tr = transitions(obs_dim, 5, 4, 6);
    let cfg = IntrinsicConfig { residual: true, ..cfg() };
    let make = || {
        let mut m = Imsm::<f64>::new(&cfg, Decoder::Physics(Box::new(phys.clone())), obs_dim, 4, 9);
        // Larger residual weights than the init, so its gradient is exercised.
        let r = m
            .params
            .layout()
            .tensors()
            .iter()
            .filter(|t| t.name.starts_with("residual"))
            .map(|t| t.range())
            .collect::<Vec<_>>();
        for (i, range) in r.into_iter().enumerate() {
            for (k, v) in m.params.values[range].iter_mut().enumerate() {
                *v = 0.3 * ((i * 7 + k) as f64).sin();
            }
        }
        m
    };
    assert!(make().params.layout().tensors().iter().any(|t| t.name.starts_with("residual")));
    check_gradient(make, &tr);
}

#[test]
fn elbo_gradient_with_the_learned_decoder_matches_finite_differences() {
    let tr = transitions(5, 6, 3, 2);
    check_gradient(|| Imsm::<f64>::new(&cfg(), Decoder::Learned { latent_dim: 3 }, 5, 3, 9), &tr);
}

#[test]
fn surprise_is_zero_when_the_posterior_equals_the_prior() {
    let mut m = Imsm::<f64>::new(&cfg(), Decoder::Physics(Box::new(DeepSeaPhysics { size: 2 })), 4, 2, 0);
    let tr = transitions(4, 5, 2, 3);
    assert!(m.surprise(&tr).iter().all(|&s| s > 0.0), "random heads differ");
    // Zero both output layers: both heads then say N(0, 1) whatever the input.
    for name in ["prior", "posterior"] {
        let last = m
            .params
            .layout()
            .tensors()
            .iter()
            .filter(|t| t.name.starts_with(name))
            .map(|t| t.range())
            .collect::<Vec<_>>();
        for r in last.iter().rev().take(2) {
            m.params.values[r.clone()].fill(0.0);
        }
    }
    assert!(m.surprise(&tr).iter().all(|&s| s == 0.0));
}

/// Deep Sea's known dynamics: from one-hot cell (row, col), action "right"
/// leads to (row+1, col+1). After training on those transitions, a
/// transition to the cell the dynamics predict is less surprising than one
/// to a cell that contradicts them.
#[test]
fn a_contradicting_next_state_is_more_surprising_than_a_confirming_one() {
    let n = 4;
    let onehot = |r: usize, c: usize| -> Vec<f32> {
        let mut v = vec![0.0; n * n];
        v[r * n + c] = 1.0;
        v
    };
    let cfg = IntrinsicConfig {
        hidden: vec![32],
        adam: crate::nn::AdamConfig { lr: 3e-3, ..Default::default() },
        ..Default::default()
    };
    let mut m = Imsm::<f32>::new(&cfg, Decoder::Physics(Box::new(DeepSeaPhysics { size: n })), n * n, 2, 0);
    let seen = [(0, 0), (1, 1), (2, 2), (0, 1), (1, 2)];
    let batch = |next: &dyn Fn(usize, usize) -> (usize, usize)| {
        let mut tr = Transitions::<f32> { obs_dim: n * n, ..Default::default() };
        for &(r, c) in &seen {
            let (nr, nc) = next(r, c);
            tr.obs.extend(onehot(r, c));
            tr.next.extend(onehot(nr, nc));
            tr.actions.push(1);
            tr.index.push(tr.index.len());
        }
        tr
    };
    let confirm = batch(&|r, c| (r + 1, c + 1));
    let contradict = batch(&|r, c| (r + 1, c.saturating_sub(1)));
    for _ in 0..1500 {
        m.train_step(&confirm);
    }
    // The default learns σ_φ: deterministic moves are predictable, so it falls from its start.
    let sigma = m.sigma();
    assert!(sigma.iter().all(|&s| s < 0.2 * cfg.sigma_phi), "σ_φ {sigma:?}");
    let (a, b) = (m.surprise(&confirm), m.surprise(&contradict));
    for (k, (a, b)) in a.iter().zip(&b).enumerate() {
        assert!(*b > 3.0 * a, "transition {k}: contradicting {b} vs confirming {a}");
    }
}

/// A threat-field IMSM (f32) trained on a few random batches, so its
/// persistence estimate holds pairs.
fn trained_threat_imsm() -> (Imsm<f32>, Transitions<f32>) {
    let t = small_threat();
    let obs_dim = 2 + 5 + 2 + 1 + 1;
    let make = || Imsm::<f32>::new(&cfg(), Decoder::Physics(Box::new(ThreatPhysics::new(&t))), obs_dim, 4, 9);
    let mut m = make();
    let as_f32 = |tr: Transitions<f64>| Transitions::<f32> {
        obs_dim,
        obs: tr.obs.iter().map(|&v| v as f32).collect(),
        actions: tr.actions,
        next: tr.next.iter().map(|&v| v as f32).collect(),
        index: tr.index,
    };
    for k in 0..40 {
        m.train_step(&as_f32(transitions(obs_dim, 32, 4, k)));
    }
    assert!(m.persistence().is_some_and(|p| (0..25).any(|c| p.pairs(c) >= persistence::MIN_PAIRS)));
    (m, as_f32(transitions(obs_dim, 8, 4, 99)))
}

#[test]
fn the_persistence_summary_reaches_actors_and_bad_ones_are_refused() {
    let (mut m, tr) = trained_threat_imsm();
    let blobs = m.blobs();
    let mut actor = Imsm::<f32>::new(&cfg(), Decoder::Physics(Box::new(ThreatPhysics::new(&small_threat()))), 11, 4, 5);
    assert_ne!(actor.surprise(&tr), m.surprise(&tr));
    actor.load_blobs(&blobs).unwrap();
    assert_eq!(actor.surprise(&tr), m.surprise(&tr));

    let mut bad = |edit: &dyn Fn(&mut Blob)| {
        let mut b = blobs.clone();
        edit(b.get_mut(persistence::BLOB).unwrap());
        actor.load_blobs(&b).unwrap_err().to_string()
    };
    assert!(bad(&|b| b.values[1] = -1.0).contains("imsm/persistence"));
    assert!(bad(&|b| b.values[2] = f32::INFINITY).contains("not finite"));
    assert!(bad(&|b| b.values.truncate(8)).contains("imsm/persistence"));
    let mut missing = blobs.clone();
    missing.remove(persistence::BLOB);
    assert!(actor.load_blobs(&missing).unwrap_err().to_string().contains("imsm/persistence"));
}

#[test]
fn a_state_from_before_persistence_loads_with_a_fresh_estimate() {
    let (mut m, tr) = trained_threat_imsm();
    let state = m.save_state();
    let old = crate::env::snapshot(&(&m.rng, &m.noise));
    let mut fresh = Imsm::<f32>::new(&cfg(), Decoder::Physics(Box::new(ThreatPhysics::new(&small_threat()))), 11, 4, 9);
    fresh.load_state(&old).unwrap();
    assert!((0..26).all(|c| fresh.persistence().unwrap().pairs(c) == 0.0));
    fresh.load_state(&state).unwrap();
    assert_eq!(fresh.persistence(), m.persistence());
    fresh.params.values.clone_from(&m.params.values);
    assert_eq!(fresh.surprise(&tr), m.surprise(&tr));
    assert!(fresh.load_state(&state[..state.len() - 3]).is_err());
}
