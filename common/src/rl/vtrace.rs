//! V-trace (Espeholt et al. 2018, IMPALA): off-policy value targets and
//! policy-gradient advantages for trajectories from a slightly older policy.

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VtraceConfig {
    /// ρ̄: clips the importance weight in the TD error.
    pub rho_bar: f64,
    /// c̄: clips the trace-cutting coefficient.
    pub c_bar: f64,
    /// ρ̄ for the policy-gradient advantage.
    pub pg_rho_bar: f64,
    /// λ: an extra trace decay, as in IMPALA's `lambda_`.
    pub lambda: f64,
}

impl Default for VtraceConfig {
    fn default() -> Self {
        Self { rho_bar: 1.0, c_bar: 1.0, pg_rho_bar: 1.0, lambda: 0.95 }
    }
}

impl VtraceConfig {
    pub fn validate(&self) -> Result<()> {
        for (v, f) in
            [(self.rho_bar, "vtrace.rho_bar"), (self.c_bar, "vtrace.c_bar"), (self.pg_rho_bar, "vtrace.pg_rho_bar")]
        {
            if v.is_nan() || v <= 0.0 {
                return Err(Error::config(f, "must be > 0"));
            }
        }
        if !(0.0..=1.0).contains(&self.lambda) {
            return Err(Error::config("vtrace.lambda", "must be in [0, 1]"));
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct VtraceOut {
    /// Value targets `v_s`.
    pub vs: Vec<f32>,
    /// `ρ_s (r_s + d_s v_{s+1} − V(x_s))`.
    pub pg_adv: Vec<f32>,
}

/// V-trace targets by the backward recursion
/// `v_s − V(x_s) = δ_s + d_s c_s (v_{s+1} − V(x_{s+1}))`, `δ_s = ρ_s (r_s + d_s V(x_{s+1}) − V(x_s))`.
///
/// `log_rhos` are `log π(a|x) − log μ(a|x)` (target minus behaviour);
/// `discounts` are γ, or 0 where the episode ended. Time-major, `M = bootstrap.len()`.
pub fn vtrace(
    log_rhos: &[f32],
    rewards: &[f32],
    discounts: &[f32],
    values: &[f32],
    bootstrap: &[f32],
    cfg: &VtraceConfig,
) -> VtraceOut {
    let m = bootstrap.len();
    let n = rewards.len();
    assert!(
        log_rhos.len() == n && discounts.len() == n && values.len() == n && n.is_multiple_of(m),
        "V-trace inputs must all be T × M"
    );
    let mut vs = vec![0.0; n];
    let mut pg_adv = vec![0.0; n];
    let (rho_bar, c_bar, pg_rho_bar, lambda) =
        (cfg.rho_bar as f32, cfg.c_bar as f32, cfg.pg_rho_bar as f32, cfg.lambda as f32);
    let mut acc = vec![0.0f32; m]; // v_{s+1} − V(x_{s+1})
    for t in (0..n / m).rev() {
        for i in 0..m {
            let k = t * m + i;
            let rho = log_rhos[k].exp();
            let (v_next, vs_next) = if k + m < n { (values[k + m], vs[k + m]) } else { (bootstrap[i], bootstrap[i]) };
            let delta = rho.min(rho_bar) * (rewards[k] + discounts[k] * v_next - values[k]);
            acc[i] = delta + discounts[k] * lambda * rho.min(c_bar) * acc[i];
            vs[k] = values[k] + acc[i];
            pg_adv[k] = rho.min(pg_rho_bar) * (rewards[k] + discounts[k] * vs_next - values[k]);
        }
    }
    VtraceOut { vs, pg_adv }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rl::discounted_returns;
    use rand::{Rng, SeedableRng};

    fn random_case(seed: u64, t: usize, m: usize) -> [Vec<f32>; 4] {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = t * m;
        let r = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let d = (0..n).map(|_| if rng.random_bool(0.2) { 0.0 } else { 0.9 }).collect();
        let v = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let lr = (0..n).map(|_| rng.random_range(-1.5..1.5)).collect();
        [r, d, v, lr]
    }

    #[test]
    fn on_policy_without_clipping_is_the_n_step_return() {
        let (t, m) = (7, 3);
        let [r, d, v, _] = random_case(1, t, m);
        let boot = vec![0.3, -0.7, 1.1];
        let cfg = VtraceConfig { lambda: 1.0, ..Default::default() };
        let out = vtrace(&vec![0.0; t * m], &r, &d, &v, &boot, &cfg);
        let g = discounted_returns(&r, &d, &boot);
        for (a, b) in out.vs.iter().zip(&g) {
            assert!((a - b).abs() < 1e-5, "{a} vs {b}");
        }
        // And the advantage is the one-step lookahead on the targets.
        for k in 0..t * m {
            let next = if k + m < t * m { g[k + m] } else { boot[k % m] };
            assert!((out.pg_adv[k] - (r[k] + d[k] * next - v[k])).abs() < 1e-5);
        }
    }

    #[test]
    fn clipped_matches_brute_force_definition() {
        // v_s = V(x_s) + Σ_{t≥s} (Π_{i=s}^{t−1} d_i λ c_i) δ_t, straight from the paper's eq. (1).
        let (t, m) = (6, 2);
        let [r, d, v, lr] = random_case(2, t, m);
        let boot = vec![0.5, -0.2];
        let cfg = VtraceConfig { rho_bar: 0.8, c_bar: 0.6, pg_rho_bar: 0.9, lambda: 0.9 };
        let out = vtrace(&lr, &r, &d, &v, &boot, &cfg);
        let val = |k: usize| if k < t * m { v[k] as f64 } else { boot[k % m] as f64 };
        for i in 0..m {
            let mut vs_ref = vec![0.0f64; t + 1];
            vs_ref[t] = boot[i] as f64;
            for s in 0..t {
                let mut sum = 0.0;
                let mut coef = 1.0;
                for u in s..t {
                    let k = u * m + i;
                    let rho = (lr[k] as f64).exp();
                    let delta = rho.min(cfg.rho_bar) * (r[k] as f64 + d[k] as f64 * val(k + m) - v[k] as f64);
                    sum += coef * delta;
                    coef *= d[k] as f64 * cfg.lambda * rho.min(cfg.c_bar);
                }
                vs_ref[s] = v[s * m + i] as f64 + sum;
            }
            for s in 0..t {
                let k = s * m + i;
                assert!((out.vs[k] as f64 - vs_ref[s]).abs() < 1e-5, "vs[{s},{i}]");
                let rho = (lr[k] as f64).exp().min(cfg.pg_rho_bar);
                let adv = rho * (r[k] as f64 + d[k] as f64 * vs_ref[s + 1] - v[k] as f64);
                assert!((out.pg_adv[k] as f64 - adv).abs() < 1e-5, "adv[{s},{i}]");
            }
        }
    }
}
