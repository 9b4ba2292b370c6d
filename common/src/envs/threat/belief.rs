//! The agent's belief about the field: an independent Gaussian per cell,
//! updated exactly by each reading, and the Rényi information gain.
//!
//! A reading of cell c is y = h·f(c) + ε with known gain h and ε ~ N(0, σ²):
//! a linear-Gaussian observation, so the Gaussian prior is conjugate and the
//! posterior stays Gaussian. It is kept in information form (precision λ and
//! precision-weighted mean η = λμ), where an update is two additions:
//! λ ← λ + h²/σ², η ← η + h·y/σ².

/// Rényi divergence D_α(N(m1, v1) ‖ N(m2, v2)) of two univariate normals
/// (variances v), in nats. α = 1 is the KL divergence, its limit.
///
/// D_α = ln(σ2/σ1) + ln(v2/v_α) / (2(α−1)) + α(m1−m2)² / (2v_α), with
/// v_α = α·v2 + (1−α)·v1, which must be positive (always so for α ≤ 1, and
/// for any α when v1 ≤ v2, as for a posterior against its prior). Where it
/// is not, the divergence is infinite.
pub fn renyi_normal(alpha: f64, m1: f64, v1: f64, m2: f64, v2: f64) -> f64 {
    let d2 = (m1 - m2) * (m1 - m2);
    if alpha == 1.0 {
        return 0.5 * ((v2 / v1).ln() + (v1 + d2) / v2 - 1.0);
    }
    let va = alpha * v2 + (1.0 - alpha) * v1;
    if va <= 0.0 {
        return f64::INFINITY;
    }
    0.5 * (v2 / v1).ln() + (v2 / va).ln() / (2.0 * (alpha - 1.0)) + alpha * d2 / (2.0 * va)
}

/// The expected Rényi gain of one reading with gain `h` and noise variance
/// `noise_var` on a cell with belief variance `v`, taken over the reading's
/// predictive distribution. The posterior variance v' does not depend on the
/// reading, and the mean shift is N(0, v − v'), so
/// E[D_α] = ln(σ/σ') + ln(v/v_α)/(2(α−1)) + α(v − v')/(2v_α), v_α = αv + (1−α)v'.
pub fn expected_gain(alpha: f64, v: f64, h: f64, noise_var: f64) -> f64 {
    let v_post = 1.0 / (1.0 / v + h * h / noise_var);
    let shift = v - v_post;
    if alpha == 1.0 {
        return 0.5 * (v / v_post).ln();
    }
    let va = alpha * v + (1.0 - alpha) * v_post;
    0.5 * (v / v_post).ln() + (v / va).ln() / (2.0 * (alpha - 1.0)) + alpha * shift / (2.0 * va)
}

/// Per-cell Gaussian beliefs over an N×N grid, row-major.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Belief {
    pub prior_mean: f64,
    pub prior_var: f64,
    precision: Vec<f64>,
    info_mean: Vec<f64>,
}

impl Belief {
    pub fn new(cells: usize, prior_mean: f64, prior_std: f64) -> Self {
        let prior_var = prior_std * prior_std;
        Self {
            prior_mean,
            prior_var,
            precision: vec![1.0 / prior_var; cells],
            info_mean: vec![prior_mean / prior_var; cells],
        }
    }

    /// Back to the prior everywhere.
    pub fn reset(&mut self) {
        self.precision.fill(1.0 / self.prior_var);
        self.info_mean.fill(self.prior_mean / self.prior_var);
    }

    pub fn len(&self) -> usize {
        self.precision.len()
    }

    pub fn is_empty(&self) -> bool {
        self.precision.is_empty()
    }

    pub fn mean(&self, c: usize) -> f64 {
        self.info_mean[c] / self.precision[c]
    }

    pub fn var(&self, c: usize) -> f64 {
        1.0 / self.precision[c]
    }

    pub fn precision(&self, c: usize) -> f64 {
        self.precision[c]
    }

    /// Assimilates reading `y` = h·f(c) + N(0, noise_var) of cell `c` and
    /// returns the information it brought, D_α(new ‖ old).
    pub fn update(&mut self, c: usize, h: f64, y: f64, noise_var: f64, alpha: f64) -> f64 {
        let (m0, v0) = (self.mean(c), self.var(c));
        self.precision[c] += h * h / noise_var;
        self.info_mean[c] += h * y / noise_var;
        renyi_normal(alpha, self.mean(c), self.var(c), m0, v0)
    }

    /// D_α(belief ‖ prior) of cell `c`.
    pub fn gain_from_prior(&self, c: usize, alpha: f64) -> f64 {
        renyi_normal(alpha, self.mean(c), self.var(c), self.prior_mean, self.prior_var)
    }

    /// D_α(belief ‖ prior) of the whole grid: cells are independent, so the
    /// divergence of the product is the sum over cells.
    pub fn total_gain(&self, alpha: f64) -> f64 {
        (0..self.len()).map(|c| self.gain_from_prior(c, alpha)).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    /// The textbook posterior of a normal mean from n readings, computed
    /// in the moment form: 1/v = 1/v0 + Σh²/σ², μ = v(μ0/v0 + Σh·y/σ²).
    #[test]
    fn sequential_updates_equal_the_closed_form_posterior() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (m0, s0, sigma) = (0.3, 1.5, 0.4);
        let mut b = Belief::new(1, m0, s0);
        let (mut sum_h2, mut sum_hy) = (0.0, 0.0);
        for k in 0..25 {
            let h = 0.5 + 0.02 * k as f64;
            let y: f64 = h * 0.9 + sigma * Distribution::<f64>::sample(&StandardNormal, &mut rng);
            b.update(0, h, y, sigma * sigma, 0.5);
            sum_h2 += h * h;
            sum_hy += h * y;
            let v = 1.0 / (1.0 / (s0 * s0) + sum_h2 / (sigma * sigma));
            let mu = v * (m0 / (s0 * s0) + sum_hy / (sigma * sigma));
            assert!((b.var(0) - v).abs() < 1e-12 * v.max(1.0), "step {k}");
            assert!((b.mean(0) - mu).abs() < 1e-12, "step {k}");
        }
        // After 25 readings of a true value 0.9 the posterior is near it.
        assert!((b.mean(0) - 0.9).abs() < 3.0 * b.var(0).sqrt());
    }

    /// D_α = ln(∫ p^α q^(1−α) dx)/(α−1), integrated by Simpson's rule.
    fn renyi_numeric(alpha: f64, m1: f64, v1: f64, m2: f64, v2: f64) -> f64 {
        let pdf =
            |x: f64, m: f64, v: f64| (-(x - m) * (x - m) / (2.0 * v)).exp() / (2.0 * std::f64::consts::PI * v).sqrt();
        let (lo, hi, n) = (-30.0, 30.0, 60_000);
        let h = (hi - lo) / n as f64;
        let f = |x: f64| pdf(x, m1, v1).powf(alpha) * pdf(x, m2, v2).powf(1.0 - alpha);
        let mut s = f(lo) + f(hi);
        for i in 1..n {
            s += f(lo + i as f64 * h) * if i % 2 == 1 { 4.0 } else { 2.0 };
        }
        (s * h / 3.0).ln() / (alpha - 1.0)
    }

    #[test]
    fn renyi_matches_numerical_integration() {
        for &(a, m1, v1, m2, v2) in &[
            (0.5, 0.0, 1.0, 0.0, 1.0),
            (0.5, 0.7, 0.2, 0.0, 1.0),
            (0.25, -1.0, 0.5, 0.5, 2.0),
            (0.9, 2.0, 0.05, 0.0, 1.0),
            (2.0, 0.4, 0.3, 0.0, 1.0),
            (0.5, 0.0, 3.0, 1.0, 1.0),
        ] {
            let closed = renyi_normal(a, m1, v1, m2, v2);
            let num = renyi_numeric(a, m1, v1, m2, v2);
            assert!((closed - num).abs() < 1e-7 * num.abs().max(1.0), "α={a}: {closed} vs {num}");
        }
    }

    #[test]
    fn renyi_tends_to_kl_and_vanishes_on_itself() {
        let (m1, v1, m2, v2): (f64, f64, f64, f64) = (0.6, 0.3, -0.2, 1.7);
        let kl = 0.5 * ((v2 / v1).ln() + (v1 + 0.64) / v2 - 1.0);
        assert!((renyi_normal(1.0, m1, v1, m2, v2) - kl).abs() < 1e-15);
        for eps in [1e-3, 1e-5] {
            for a in [1.0 - eps, 1.0 + eps] {
                assert!((renyi_normal(a, m1, v1, m2, v2) - kl).abs() < 2.0 * eps, "α={a}");
            }
        }
        // The divergence grows with α (it is non-decreasing in the order).
        assert!(renyi_normal(0.3, m1, v1, m2, v2) < renyi_normal(0.7, m1, v1, m2, v2));
        for a in [0.1, 0.5, 1.0, 3.0] {
            assert!(renyi_normal(a, m1, v1, m1, v1).abs() < 1e-15);
        }
        let b = Belief::new(4, 0.0, 1.0);
        assert_eq!(b.total_gain(0.5), 0.0);
    }

    /// The expected gain against a Monte Carlo average over predicted readings.
    #[test]
    fn expected_gain_matches_monte_carlo() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (v, h, nv): (f64, f64, f64) = (0.6, 0.8, 0.09);
        for alpha in [0.5, 1.0] {
            let (m, n) = (0.2, 200_000);
            let mut acc = 0.0;
            for _ in 0..n {
                // y ~ N(hμ, h²v + σ²), the belief's predictive.
                let y = h * m + (h * h * v + nv).sqrt() * Distribution::<f64>::sample(&StandardNormal, &mut rng);
                let mut b = Belief::new(1, m, v.sqrt());
                acc += b.update(0, h, y, nv, alpha);
            }
            let mc = acc / n as f64;
            let closed = expected_gain(alpha, v, h, nv);
            assert!((mc - closed).abs() < 0.01 * closed, "α={alpha}: mc {mc} closed {closed}");
        }
    }
}
