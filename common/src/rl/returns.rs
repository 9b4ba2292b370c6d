//! Discounted returns and generalised advantage estimation.
//!
//! `discounts[k]` is γ for a step that continues and 0 for a step that ended
//! the episode, so episode boundaries need no special case.

/// `G_t = r_t + d_t G_{t+1}`, with `G_T = bootstrap`.
pub fn discounted_returns(rewards: &[f32], discounts: &[f32], bootstrap: &[f32]) -> Vec<f32> {
    let m = bootstrap.len();
    let mut out = vec![0.0; rewards.len()];
    let mut acc = bootstrap.to_vec();
    for t in (0..rewards.len() / m).rev() {
        for i in 0..m {
            let k = t * m + i;
            acc[i] = rewards[k] + discounts[k] * acc[i];
            out[k] = acc[i];
        }
    }
    out
}

/// GAE(λ): returns `(advantages, returns = advantages + values)`.
pub fn gae(rewards: &[f32], discounts: &[f32], values: &[f32], bootstrap: &[f32], lambda: f32) -> (Vec<f32>, Vec<f32>) {
    let m = bootstrap.len();
    let n = rewards.len();
    let mut adv = vec![0.0; n];
    let mut acc = vec![0.0f32; m];
    for t in (0..n / m).rev() {
        for i in 0..m {
            let k = t * m + i;
            let v_next = if k + m < n { values[k + m] } else { bootstrap[i] };
            let delta = rewards[k] + discounts[k] * v_next - values[k];
            acc[i] = delta + discounts[k] * lambda * acc[i];
            adv[k] = acc[i];
        }
    }
    let ret = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, ret)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn returns_respect_episode_ends() {
        // One env, T = 3, the episode ends after step 1.
        let g = discounted_returns(&[1.0, 2.0, 3.0], &[0.5, 0.0, 0.5], &[10.0]);
        assert_eq!(g, vec![1.0 + 0.5 * 2.0, 2.0, 3.0 + 0.5 * 10.0]);
    }

    #[test]
    fn gae_limits() {
        let r = [1.0, 0.0, 2.0, 1.0];
        let d = [0.9, 0.9, 0.0, 0.9];
        let v = [0.5, -0.2, 1.0, 0.3];
        let boot = [2.0];
        // λ = 1: advantage + value is the discounted return.
        let (_, ret) = gae(&r, &d, &v, &boot, 1.0);
        let g = discounted_returns(&r, &d, &boot);
        for (a, b) in ret.iter().zip(&g) {
            assert!((a - b).abs() < 1e-6);
        }
        // λ = 0: advantage is the one-step TD error.
        let (adv, _) = gae(&r, &d, &v, &boot, 0.0);
        let next = [v[1], v[2], v[3], boot[0]];
        for k in 0..4 {
            assert!((adv[k] - (r[k] + d[k] * next[k] - v[k])).abs() < 1e-6);
        }
    }
}
