//! IMSM with its posterior in closed form (`[intrinsic] posterior =
//! "exact"`), where the physics allows it: g linear, z ~ N(μ₀, Σ₀) (the
//! physics' [`GaussianPrior`]) and each reading Gaussian about g(z) with a
//! known std. Then p(z | o) and p(z | o, o') are Gaussian, and a step's
//! surprise is exactly
//!
//!   J_i = KL[p(z | o, o') ‖ p(z | o)],
//!
//! what the learned KL[q(z'|o,a,o') ‖ p(z'|o,a)] estimates where the state
//! holds over an episode, as a feeder's does. Nothing is learned: no blobs,
//! no update, the same rewards in every process.
//!
//! In natural form a frame adds information: Λ = Λ₀ + WᵀW, η = η₀ + Wᵀy,
//! with W the frame's rows of ∂g/∂z and y its readings, each divided by its
//! std. With Λ₁ after o and Λ₂ = Λ₁ + W'ᵀW' after o' too, means mₖ = Λₖ⁻¹ηₖ,
//! Cholesky factors Λₖ = LₖLₖᵀ and δ = m₂ − m₁,
//!
//!   KL = ½[ln|Λ₂| − ln|Λ₁| − tr(W'Λ₂⁻¹W'ᵀ) + ‖L₁ᵀδ‖²],
//!
//! since tr(Λ₁Λ₂⁻¹) = d − tr(W'Λ₂⁻¹W'ᵀ), which sums over the sparse rows of
//! W' rather than cancelling d against a sum near d. A step costs two
//! factorisations and one inverse, O(d³).

use std::collections::VecDeque;
use std::sync::Arc;

use faer::linalg::solvers::{DenseSolveCore, Llt, Solve};
use faer::{Col, Mat, Side};

use super::{IntrinsicModule, Transitions};
use crate::env::{GaussianPrior, Physics};
use crate::rl::Rollout;
use crate::{Error, Result};

/// IMSM's surprise with the exact posterior of a linear-Gaussian physics.
pub struct ExactImsm {
    physics: Box<dyn Physics>,
    /// The prior in natural form: Λ₀ = Σ₀⁻¹ and η₀ = Λ₀μ₀.
    lam0: Mat<f64>,
    eta0: Col<f64>,
    /// Scratch: one frame's readings, their stds and its Jacobian (at z =
    /// 0, g being linear).
    phi: Vec<f32>,
    std: Vec<f64>,
    jac: Vec<f64>,
    zero: Vec<f64>,
    /// The frames last seen, newest last, at most `recent_cap`.
    recent: VecDeque<Arc<Frame>>,
    recent_cap: usize,
    /// Steps whose factorisation failed (scored 0), which should not happen.
    pub failed: u64,
}

impl std::fmt::Debug for ExactImsm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ExactImsm").field("latent", &self.eta0.nrows()).field("failed", &self.failed).finish()
    }
}

impl ExactImsm {
    pub fn new(physics: Box<dyn Physics>) -> Result<Self> {
        let prior = physics.gaussian_prior()?.ok_or_else(|| {
            Error::config("intrinsic.posterior", "`exact` needs a linear-Gaussian physics; this environment's is not")
        })?;
        Self::with_prior(physics, &prior)
    }

    /// With a given prior (`new` asks the physics for its own).
    pub fn with_prior(physics: Box<dyn Physics>, prior: &GaussianPrior) -> Result<Self> {
        let d = physics.latent_dim();
        if prior.mean.len() != d || prior.cov.len() != d * d {
            return Err(Error::shape("exact posterior's prior", d, prior.mean.len()));
        }
        let cov = Mat::from_fn(d, d, |i, j| prior.cov[i * d + j]);
        let llt = cov
            .llt(Side::Lower)
            .map_err(|e| Error::config("intrinsic.posterior", format!("the prior's covariance: {e:?}")))?;
        let lam0 = llt.inverse();
        let eta0 = &lam0 * Col::from_fn(d, |i| prior.mean[i]);
        let f = physics.feature_dim();
        Ok(Self {
            physics,
            lam0,
            eta0,
            phi: vec![0.0; f],
            std: vec![0.0; f],
            jac: vec![0.0; f * d],
            zero: vec![0.0; d],
            recent: VecDeque::new(),
            recent_cap: (RECENT_BYTES / (8 * d * d)).clamp(2, 64),
            failed: 0,
        })
    }

    pub fn latent_dim(&self) -> usize {
        self.eta0.nrows()
    }

    /// One frame's information: A = WᵀW and b = Wᵀy, with W the readings'
    /// rows of ∂g/∂z and y the readings, each divided by its std (a zero
    /// row, a reading g does not see, says nothing). A step's next frame is
    /// the following step's first, so recent frames are kept and looked up.
    fn frame(&mut self, obs: &[f32]) -> Arc<Frame> {
        if let Some(f) = self.recent.iter().find(|f| f.obs == obs) {
            return f.clone();
        }
        let d = self.latent_dim();
        self.physics.features(obs, &mut self.phi);
        self.physics.reading_std(obs, &self.phi, &mut self.std);
        self.physics.jacobian(obs, &self.zero, &mut self.jac);
        let jac = &self.jac;
        let rows: Vec<usize> =
            (0..self.phi.len()).filter(|&r| jac[r * d..(r + 1) * d].iter().any(|&v| v != 0.0)).collect();
        let w = Mat::from_fn(rows.len(), d, |k, i| jac[rows[k] * d + i] / self.std[rows[k]]);
        let y = Col::from_fn(rows.len(), |k| f64::from(self.phi[rows[k]]) / self.std[rows[k]]);
        let f = Arc::new(Frame { obs: obs.to_vec(), a: w.transpose() * &w, b: w.transpose() * &y });
        if self.recent.len() == self.recent_cap {
            self.recent.pop_front();
        }
        self.recent.push_back(f.clone());
        f
    }

    /// KL[p(z | o, o') ‖ p(z | o)] in nats, `None` if a factorisation fails.
    pub fn surprise(&mut self, obs: &[f32], next: &[f32]) -> Option<f64> {
        let (f1, f2) = (self.frame(obs), self.frame(next));
        let (lam1, eta1) = (&self.lam0 + &f1.a, &self.eta0 + &f1.b);
        let (lam2, eta2) = (&lam1 + &f2.a, &eta1 + &f2.b);
        let (l1, l2) = (lam1.llt(Side::Lower).ok()?, lam2.llt(Side::Lower).ok()?);
        let log_det = |l: &Llt<f64>| (0..l.L().nrows()).map(|i| 2.0 * l.L()[(i, i)].ln()).sum::<f64>();
        let delta = l2.solve(&eta2) - l1.solve(&eta1);
        let maha = (l1.L().transpose() * &delta).squared_norm_l2();
        // tr(W'Λ₂⁻¹W'ᵀ) = Σᵢⱼ (Λ₂⁻¹)ᵢⱼ A'ᵢⱼ, both symmetric.
        let sigma2 = l2.inverse();
        let d = self.latent_dim();
        let trace: f64 = (0..d).map(|j| (0..d).map(|i| sigma2[(i, j)] * f2.a[(i, j)]).sum::<f64>()).sum();
        // Rounding can take a vanishing KL just below 0.
        Some((0.5 * (log_det(&l2) - log_det(&l1) - trace + maha)).max(0.0))
    }
}

/// One frame's information about z (see [`ExactImsm::frame`]).
struct Frame {
    obs: Vec<f32>,
    /// WᵀW and Wᵀy.
    a: Mat<f64>,
    b: Col<f64>,
}

/// How much memory the recent frames may take.
const RECENT_BYTES: usize = 64 << 20;

impl IntrinsicModule for ExactImsm {
    fn name(&self) -> &'static str {
        "imsm"
    }

    fn rewards(&mut self, rollout: &Rollout, out: &mut [f32]) {
        let tr = Transitions::<f32>::from_rollout(rollout);
        let d = tr.obs_dim;
        let values: Vec<f32> = (0..tr.len())
            .map(|k| {
                let s = self.surprise(&tr.obs[k * d..(k + 1) * d], &tr.next[k * d..(k + 1) * d]);
                self.failed += u64::from(s.is_none());
                s.unwrap_or(0.0) as f32
            })
            .collect();
        super::scatter(&values, &tr.index, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two latents read directly, each by its own reading where the
    /// observation's flag for it is set: φⱼ = zⱼ + ε, σ = obs[2 + j].
    struct Direct;

    impl Physics for Direct {
        fn feature_dim(&self) -> usize {
            2
        }
        fn latent_dim(&self) -> usize {
            2
        }
        fn features(&self, obs: &[f32], phi: &mut [f32]) {
            phi.copy_from_slice(&obs[..2]);
        }
        fn decode(&self, obs: &[f32], z: &[f64], phi: &mut [f64]) {
            (0..2).for_each(|j| phi[j] = if obs[4 + j] > 0.5 { z[j] } else { 0.0 });
        }
        fn jacobian(&self, obs: &[f32], _z: &[f64], jac: &mut [f64]) {
            jac.fill(0.0);
            (0..2).for_each(|j| jac[j * 2 + j] = if obs[4 + j] > 0.5 { 1.0 } else { 0.0 });
        }
        fn reading_std(&self, obs: &[f32], _phi: &[f32], std: &mut [f64]) {
            (0..2).for_each(|j| std[j] = f64::from(obs[2 + j]));
        }
    }

    /// Scalar Gaussian updates and KLs, written out: the closed form the
    /// module's matrices must agree with, latent by latent.
    fn scalar_kl(m0: f64, v0: f64, readings: &[(f64, f64)], next: &[(f64, f64)]) -> f64 {
        let update = |(m, v): (f64, f64), (y, s): (f64, f64)| {
            let post = 1.0 / (1.0 / v + 1.0 / (s * s));
            (post * (m / v + y / (s * s)), post)
        };
        let (m1, v1) = readings.iter().fold((m0, v0), |a, &r| update(a, r));
        let (m2, v2) = next.iter().fold((m1, v1), |a, &r| update(a, r));
        0.5 * (v2 / v1 + (m2 - m1).powi(2) / v1 - 1.0 + (v1 / v2).ln())
    }

    #[test]
    fn the_exact_surprise_is_the_closed_form_kl_of_the_gaussian_update() {
        let prior = GaussianPrior { mean: vec![0.5, -1.0], cov: vec![2.0, 0.0, 0.0, 0.5] };
        let mut m = ExactImsm::with_prior(Box::new(Direct), &prior).unwrap();
        // o reads latent 0 only; o' reads both, latent 1 for the first time.
        let o = [1.2, 0.0, 0.3, 1.0, 1.0, 0.0];
        let next = [0.9, -0.2, 0.3, 0.4, 1.0, 1.0];
        // Observations are f32: the closed form takes the same numbers.
        let f = |i: usize, x: &[f32]| f64::from(x[i]);
        let want = scalar_kl(0.5, 2.0, &[(f(0, &o), f(2, &o))], &[(f(0, &next), f(2, &next))])
            + scalar_kl(-1.0, 0.5, &[], &[(f(1, &next), f(3, &next))]);
        let got = m.surprise(&o, &next).unwrap();
        assert!((got - want).abs() < 1e-12 * want.max(1.0), "{got} against {want}");
        // A frame that reads nothing new moves the posterior by its
        // information alone; one that reads nothing, not at all.
        let blind = [0.0, 0.0, 0.3, 1.0, 0.0, 0.0];
        assert_eq!(m.surprise(&o, &blind).unwrap(), 0.0);
        let first_sight = m.surprise(&blind, &o).unwrap();
        let again = m.surprise(&o, &o).unwrap();
        assert!(first_sight > 3.0 * again, "first sight {first_sight}, again {again}");
    }

    /// `posterior = "exact"` is IMSM's, without a residual, on a physics
    /// with a Gaussian prior and reading noise; anything else is refused,
    /// naming the field, before anything is built.
    #[test]
    fn an_exact_posterior_is_refused_where_it_does_not_apply() {
        use crate::envs::EnvConfig;
        use crate::envs::power::PowerConfig;
        use crate::intrinsic::{IntrinsicConfig, Method, Posterior, build};
        let exact = IntrinsicConfig { method: Method::Imsm, posterior: Posterior::Exact, ..IntrinsicConfig::default() };
        let power = EnvConfig::Power(PowerConfig::with_case("ieee123"));
        let err = |cfg: &IntrinsicConfig, env: &EnvConfig| {
            build(cfg, env.physics(&cfg.physics).unwrap(), 8, 2, 1).expect_err("refused").to_string()
        };
        for bad in [
            IntrinsicConfig { method: Method::Rnd, ..exact.clone() },
            IntrinsicConfig { residual: true, ..exact.clone() },
        ] {
            let e = err(&bad, &power);
            assert!(e.contains("intrinsic.posterior"), "{e}");
        }
        let e = err(&exact, &EnvConfig::Threat(Default::default()));
        assert!(e.contains("intrinsic.posterior") && e.contains("linear-Gaussian"), "{e}");
        let noiseless = EnvConfig::Power(PowerConfig { noise_std: 0.0, ..PowerConfig::with_case("ieee123") });
        let e = err(&exact, &noiseless);
        assert!(e.contains("noise_std"), "{e}");
        let env = PowerConfig::with_case("ieee123");
        let obs_dim = crate::envs::power::PowerEnv::new(env.clone()).unwrap().layout().len();
        let physics = EnvConfig::Power(env).physics(&exact.physics).unwrap();
        assert!(build(&exact, physics, obs_dim, 2, 1).is_ok());
    }
}
