//! A measurement, not a check (`#[ignore]`d): the exact Bayesian surprise of
//! a step, to set beside IMSM's learned one (`surprise.rs`).
//!
//! On a feeder g is linear, z ↦ Hz over the Kron latent, and a reading's
//! error is Gaussian with σ = `noise_std`·|t|/√2 per component. With a
//! Gaussian prior over z (its spread over 3 000 training resets), the
//! posterior after one frame o is Gaussian in closed form, and so is the
//! posterior after o and the next frame o'. A step's surprise is then
//! exactly KL[p(z | o, o') ‖ p(z | o)], the quantity IMSM's
//! KL[q(z'|o,a,o') ‖ p(z'|o,a)] estimates (the state does not change within
//! an episode). It splits the steps of 200 evaluation episodes (seeds from
//! 1 000 001, as `learner experiment` does) like [`super::SurpriseTally`]:
//! restoring (buses became observable, none lost) against unchanged.
//!
//!   cargo test --release -p imsm-common --lib -- --ignored exact_surprise --nocapture
//!
//! Outliers (2% of readings at 5–10 σ) are left in the data and out of the
//! model, as an operator's least-squares estimator would have them.

use super::*;
use crate::env::{Policy, RandomPolicy};

/// Cholesky factor L (row-major, lower) of a symmetric positive definite `a`.
fn cholesky(a: &[f64], d: usize) -> Vec<f64> {
    let mut l = vec![0.0; d * d];
    for i in 0..d {
        for j in 0..=i {
            let s = a[i * d + j] - (0..j).map(|k| l[i * d + k] * l[j * d + k]).sum::<f64>();
            if i == j {
                assert!(s > 0.0, "not positive definite at {i}: {s}");
                l[i * d + i] = s.sqrt();
            } else {
                l[i * d + j] = s / l[j * d + j];
            }
        }
    }
    l
}

fn log_det(l: &[f64], d: usize) -> f64 {
    (0..d).map(|i| 2.0 * l[i * d + i].ln()).sum()
}

/// Solves L Lᵀ x = b.
fn solve(l: &[f64], d: usize, b: &[f64]) -> Vec<f64> {
    let mut y = b.to_vec();
    for i in 0..d {
        y[i] = (y[i] - (0..i).map(|k| l[i * d + k] * y[k]).sum::<f64>()) / l[i * d + i];
    }
    for i in (0..d).rev() {
        y[i] = (y[i] - (i + 1..d).map(|k| l[k * d + i] * y[k]).sum::<f64>()) / l[i * d + i];
    }
    y
}

fn inverse(l: &[f64], d: usize) -> Vec<f64> {
    let mut inv = vec![0.0; d * d];
    for j in 0..d {
        let mut e = vec![0.0; d];
        e[j] = 1.0;
        solve(l, d, &e).iter().enumerate().for_each(|(i, &v)| inv[i * d + j] = v);
    }
    inv
}

/// Adds one frame's information in natural form: Λ += HᵀR⁻¹H, η += HᵀR⁻¹φ.
fn add_frame(ph: &PowerPhysics, obs: &[f32], noise_std: f64, lam: &mut [f64], eta: &mut [f64]) {
    let (f, d) = (ph.feature_dim(), ph.latent_dim());
    let mut phi = vec![0.0f32; f];
    ph.features(obs, &mut phi);
    let mut h = vec![0.0; f * d];
    ph.jacobian(obs, &vec![0.0; d], &mut h);
    for pair in 0..f / 2 {
        let magnitude = f64::from(phi[2 * pair]).hypot(f64::from(phi[2 * pair + 1]));
        let s = noise_std * magnitude.max(1e-3) / std::f64::consts::SQRT_2;
        for r in [2 * pair, 2 * pair + 1] {
            let row = &h[r * d..(r + 1) * d];
            let nz: Vec<usize> = (0..d).filter(|&i| row[i] != 0.0).collect();
            for &i in &nz {
                eta[i] += row[i] * f64::from(phi[r]) / (s * s);
                for &j in &nz {
                    lam[i * d + j] += row[i] * row[j] / (s * s);
                }
            }
        }
    }
}

#[test]
#[ignore = "a measurement: about 3 minutes in release"]
fn exact_surprise() {
    for (coverage, outlier_prob, operator) in [
        (0.6, 0.02, "baseline1"),
        (0.6, 0.0, "baseline1"),
        (0.6, 0.02, "random"),
        (1.0, 0.02, "baseline1"),
        (1.0, 0.02, "random"),
    ] {
        let cfg = PowerConfig { coverage, outlier_prob, ..PowerConfig::with_case("ieee123") };
        let mut env = PowerEnv::new(cfg.clone()).unwrap();
        let ph = env.physics.clone();
        let d = ph.latent_dim();
        let mut obs = vec![0.0; env.layout().len()];
        let n = 3000;
        let zs: Vec<Vec<f64>> = (0..n)
            .map(|s| {
                env.reset(Some(s), &mut obs);
                let zl = env.grid.latent.of(&env.z);
                zl.iter().map(|c| c.re).chain(zl.iter().map(|c| c.im)).collect()
            })
            .collect();
        let mean: Vec<f64> = (0..d).map(|i| zs.iter().map(|z| z[i]).sum::<f64>() / n as f64).collect();
        let mut cov = vec![0.0; d * d];
        for z in &zs {
            for i in 0..d {
                for j in 0..d {
                    cov[i * d + j] += (z[i] - mean[i]) * (z[j] - mean[j]) / (n - 1) as f64;
                }
            }
        }
        // The loads drive fewer directions than z has: a small ridge keeps
        // the prior proper, and tighter than any reading in those directions.
        let ridge = 1e-4 * (0..d).map(|i| cov[i * d + i]).sum::<f64>() / d as f64 + 1e-12;
        (0..d).for_each(|i| cov[i * d + i] += ridge);
        let lc = cholesky(&cov, d);
        let (lam0, eta0) = (inverse(&lc, d), solve(&lc, d, &mean));
        // [restoring, unchanged] × (steps, summed nats), in all and per verb.
        let mut all = [(0usize, 0.0f64); 2];
        let mut by_verb: std::collections::BTreeMap<&str, [(usize, f64); 2]> = Default::default();
        let mut op: Box<dyn Policy<PowerEnv>> =
            if operator == "random" { Box::new(RandomPolicy::new(7)) } else { Box::new(Baseline1::new()) };
        evaluate_watched(&cfg, op.as_mut(), 200, 1_000_001, &mut |w| {
            let pairs = || w.observed_after.iter().zip(w.observed_before);
            let (gained, lost) = (pairs().any(|(&a, &b)| a && !b), pairs().any(|(&a, &b)| !a && b));
            let class = match (gained, lost) {
                (true, false) => 0,
                (false, false) => 1,
                _ => return,
            };
            let (mut lam1, mut eta1) = (lam0.clone(), eta0.clone());
            add_frame(&ph, w.obs, cfg.noise_std, &mut lam1, &mut eta1);
            let (mut lam2, mut eta2) = (lam1.clone(), eta1.clone());
            add_frame(&ph, w.next, cfg.noise_std, &mut lam2, &mut eta2);
            let (l1, l2) = (cholesky(&lam1, d), cholesky(&lam2, d));
            let (m1, m2) = (solve(&l1, d, &eta1), solve(&l2, d, &eta2));
            // KL[N(m2, Λ2⁻¹) ‖ N(m1, Λ1⁻¹)] = ½[tr(Λ1Λ2⁻¹) + δᵀΛ1δ − d + ln|Λ2| − ln|Λ1|].
            let sigma2 = inverse(&l2, d);
            let trace: f64 = (0..d).map(|i| (0..d).map(|j| lam1[i * d + j] * sigma2[j * d + i]).sum::<f64>()).sum();
            let delta: Vec<f64> = m2.iter().zip(&m1).map(|(a, b)| a - b).collect();
            let maha: f64 = (0..d).map(|i| delta[i] * (0..d).map(|j| lam1[i * d + j] * delta[j]).sum::<f64>()).sum();
            let kl = 0.5 * (trace + maha - d as f64 + log_det(&l2, d) - log_det(&l1, d));
            let verb = by_verb.entry(w.verb).or_default();
            for t in [&mut all[class], &mut verb[class]] {
                *t = (t.0 + 1, t.1 + kl);
            }
        })
        .unwrap();
        let m = |t: (usize, f64)| t.1 / t.0.max(1) as f64;
        println!(
            "IEEE 123 at {coverage}, outliers {outlier_prob}, {operator}: restoring {} steps, {:.1} nats; \
             unchanged {} steps, {:.1} nats; ratio {:.2}",
            all[0].0,
            m(all[0]),
            all[1].0,
            m(all[1]),
            m(all[0]) / m(all[1])
        );
        for (verb, [r, u]) in &by_verb {
            println!("  {verb}: restoring {} × {:.1}, unchanged {} × {:.1}", r.0, m(*r), u.0, m(*u));
        }
    }
}
