use crate::num::Real;

const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// A diagonal Gaussian N(μ, diag σ²), parameterised by mean and log-std.
///
/// Every gradient is w.r.t. `mean` and `log_std`, the quantities an MLP head
/// outputs. The KL is exact and closed form; it is IMSM's intrinsic reward.
#[derive(Clone, Copy, Debug)]
pub struct DiagGaussian<'a, T> {
    pub mean: &'a [T],
    pub log_std: &'a [T],
}

/// Gradients of a scalar w.r.t. a Gaussian's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct GaussianGrad<T> {
    pub mean: Vec<T>,
    pub log_std: Vec<T>,
}

impl<'a, T: Real> DiagGaussian<'a, T> {
    pub fn new(mean: &'a [T], log_std: &'a [T]) -> Self {
        assert_eq!(mean.len(), log_std.len(), "Gaussian mean and log-std lengths");
        Self { mean, log_std }
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Reparameterised sample `z = μ + σ ⊙ ε`.
    pub fn sample_with(&self, eps: &[T]) -> Vec<T> {
        self.mean.iter().zip(self.log_std).zip(eps).map(|((&m, &s), &e)| m + s.exp() * e).collect()
    }

    pub fn log_prob(&self, x: &[T]) -> T {
        let half = T::c(0.5);
        self.mean
            .iter()
            .zip(self.log_std)
            .zip(x)
            .map(|((&m, &s), &x)| {
                let u = (x - m) / s.exp();
                -half * u * u - s - half * T::c(LN_2PI)
            })
            .sum()
    }

    /// Gradient of `log p(x)` w.r.t. mean, log-std and `x`.
    pub fn grad_log_prob(&self, x: &[T]) -> (GaussianGrad<T>, Vec<T>) {
        let mut g = GaussianGrad { mean: Vec::with_capacity(self.dim()), log_std: Vec::with_capacity(self.dim()) };
        let mut dx = Vec::with_capacity(self.dim());
        for ((&m, &s), &x) in self.mean.iter().zip(self.log_std).zip(x) {
            let inv_var = (-(s + s)).exp();
            let d = x - m;
            g.mean.push(d * inv_var);
            g.log_std.push(d * d * inv_var - T::one());
            dx.push(-d * inv_var);
        }
        (g, dx)
    }

    /// `H = Σ log σ + ½ d (1 + ln 2π)`.
    pub fn entropy(&self) -> T {
        self.log_std.iter().copied().sum::<T>() + T::c(0.5 * (1.0 + LN_2PI)) * T::c(self.dim() as f64)
    }

    /// `KL(self ‖ p) = Σ log σp − log σq + (σq² + (μq − μp)²) / (2σp²) − ½`.
    pub fn kl(&self, p: &DiagGaussian<'_, T>) -> T {
        self.kl_terms(p).map(|(k, ..)| k).sum()
    }

    /// The KL's term of each dimension; they sum to [`Self::kl`].
    pub fn kl_per_dim<'b>(&'b self, p: &'b DiagGaussian<'_, T>) -> impl Iterator<Item = T> + 'b {
        self.kl_terms(p).map(|(k, ..)| k)
    }

    /// The KL and its gradients w.r.t. both arguments: `(∂/∂q, ∂/∂p)`.
    pub fn kl_with_grad(&self, p: &DiagGaussian<'_, T>) -> (T, GaussianGrad<T>, GaussianGrad<T>) {
        let d = self.dim();
        let mut gq = GaussianGrad { mean: Vec::with_capacity(d), log_std: Vec::with_capacity(d) };
        let mut gp = gq.clone();
        let mut kl = T::zero();
        for (k, dmq, dsq, dmp, dsp) in self.kl_terms(p) {
            kl += k;
            gq.mean.push(dmq);
            gq.log_std.push(dsq);
            gp.mean.push(dmp);
            gp.log_std.push(dsp);
        }
        (kl, gq, gp)
    }

    /// Per-dimension (kl, ∂μq, ∂log σq, ∂μp, ∂log σp).
    fn kl_terms<'b>(&'b self, p: &'b DiagGaussian<'_, T>) -> impl Iterator<Item = (T, T, T, T, T)> + 'b {
        assert_eq!(self.dim(), p.dim(), "KL of Gaussians of different dimension");
        let half = T::c(0.5);
        self.mean.iter().zip(self.log_std).zip(p.mean.iter().zip(p.log_std)).map(move |((&mq, &sq), (&mp, &sp))| {
            let inv_var_p = (-(sp + sp)).exp();
            let var_q = (sq + sq).exp();
            let dm = mq - mp;
            let ratio = (var_q + dm * dm) * inv_var_p;
            let k = sp - sq + half * ratio - half;
            (k, dm * inv_var_p, var_q * inv_var_p - T::one(), -dm * inv_var_p, T::one() - ratio)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::num::central_diff as fd;

    fn close(a: &[f64], b: &[f64], tol: f64) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < tol * (1.0 + y.abs()), "{a:?} vs {b:?}");
        }
    }

    const MQ: [f64; 3] = [0.5, -1.0, 2.0];
    const SQ: [f64; 3] = [-0.3, 0.2, 0.0];
    const MP: [f64; 3] = [0.0, 0.4, 1.5];
    const SP: [f64; 3] = [0.1, -0.5, 0.7];

    #[test]
    fn kl_matches_closed_form_on_known_values() {
        // KL(N(1, 1) ‖ N(0, 1)) = ½; KL(N(0, 1) ‖ N(0, 2²)) = ln 2 + 1/8 − ½.
        let (z, l2) = ([0.0f64], [2f64.ln()]);
        assert!((DiagGaussian::new(&[1.0], &z).kl(&DiagGaussian::new(&z, &z)) - 0.5).abs() < 1e-12);
        let want = 2f64.ln() + 0.125 - 0.5;
        assert!((DiagGaussian::new(&z, &z).kl(&DiagGaussian::new(&z, &l2)) - want).abs() < 1e-12);
        // Dimensions add up.
        let two = DiagGaussian::new(&[1.0, 0.0], &[0.0, 0.0]).kl(&DiagGaussian::new(&[0.0, 0.0], &[0.0, l2[0]]));
        assert!((two - 0.5 - want).abs() < 1e-12);
    }

    #[test]
    fn kl_of_a_distribution_with_itself_is_zero() {
        let q = DiagGaussian::new(&MQ, &SQ);
        let (k, gq, gp) = q.kl_with_grad(&q);
        assert!(k.abs() < 1e-15);
        // Zero is the minimum, so the gradient vanishes there too.
        assert!(gq.mean.iter().chain(&gq.log_std).chain(&gp.mean).chain(&gp.log_std).all(|g| g.abs() < 1e-15));
    }

    #[test]
    fn kl_agrees_with_monte_carlo() {
        // A second method: E_q[log q − log p] by sampling from q.
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let (q, p) = (DiagGaussian::new(&MQ, &SQ), DiagGaussian::new(&MP, &SP));
        let n = 200_000;
        let mc: f64 = (0..n)
            .map(|_| {
                let e: Vec<f64> = (0..3).map(|_| StandardNormal.sample(&mut rng)).collect();
                let z = q.sample_with(&e);
                q.log_prob(&z) - p.log_prob(&z)
            })
            .sum::<f64>()
            / n as f64;
        assert!((mc - q.kl(&p)).abs() < 0.02, "mc {mc} vs closed {}", q.kl(&p));
    }

    #[test]
    fn kl_gradients_match_finite_differences_in_both_arguments() {
        let (q, p) = (DiagGaussian::new(&MQ, &SQ), DiagGaussian::new(&MP, &SP));
        let (_, gq, gp) = q.kl_with_grad(&p);
        close(&gq.mean, &fd(|m| DiagGaussian::new(m, &SQ).kl(&p), &MQ), 1e-7);
        close(&gq.log_std, &fd(|s| DiagGaussian::new(&MQ, s).kl(&p), &SQ), 1e-7);
        close(&gp.mean, &fd(|m| q.kl(&DiagGaussian::new(m, &SP)), &MP), 1e-7);
        close(&gp.log_std, &fd(|s| q.kl(&DiagGaussian::new(&MP, s)), &SP), 1e-7);
    }

    #[test]
    fn log_prob_and_entropy() {
        // Standard normal at 0 in d = 1: −½ ln 2π; entropy ½ (1 + ln 2π).
        let z = [0.0];
        let n = DiagGaussian::new(&z, &z);
        assert!((n.log_prob(&z) + 0.5 * LN_2PI).abs() < 1e-12);
        assert!((n.entropy() - 0.5 * (1.0 + LN_2PI)).abs() < 1e-12);
        let x = [0.7, 0.1, -2.0];
        let q = DiagGaussian::new(&MQ, &SQ);
        let (g, dx) = q.grad_log_prob(&x);
        close(&g.mean, &fd(|m| DiagGaussian::new(m, &SQ).log_prob(&x), &MQ), 1e-7);
        close(&g.log_std, &fd(|s| DiagGaussian::new(&MQ, s).log_prob(&x), &SQ), 1e-7);
        close(&dx, &fd(|x| q.log_prob(x), &x), 1e-7);
        // Entropy equals −E[log p] (closed form vs. a second formula).
        let s: f64 = SQ.iter().sum();
        assert!((q.entropy() - (s + 1.5 * (1.0 + LN_2PI))).abs() < 1e-12);
    }
}
