//! Running statistics: observation normalisation for RND, and the scale of
//! intrinsic rewards (RND's and LBS's running std of the discounted return).

use crate::nn::Params;
use crate::wire::Blob;
use crate::{Error, Result};

/// Mean and variance of a stream of vectors (Chan et al.'s parallel update).
#[derive(Clone, Debug, PartialEq)]
pub struct RunningMeanStd {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

impl RunningMeanStd {
    pub fn new(dim: usize) -> Self {
        // A tiny prior count, as in baselines, so the first batch is not divided by zero.
        Self { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4 }
    }

    /// Folds in `rows` vectors of length `dim`, row-major.
    pub fn update(&mut self, x: &[f64], rows: usize) {
        if rows == 0 {
            return;
        }
        let d = self.mean.len();
        let n = rows as f64;
        for j in 0..d {
            let mean = (0..rows).map(|r| x[r * d + j]).sum::<f64>() / n;
            let var = (0..rows).map(|r| (x[r * d + j] - mean).powi(2)).sum::<f64>() / n;
            let delta = mean - self.mean[j];
            let total = self.count + n;
            self.mean[j] += delta * n / total;
            let m2 = self.var[j] * self.count + var * n + delta * delta * self.count * n / total;
            self.var[j] = m2 / total;
        }
        self.count += n;
    }

    pub fn std(&self, j: usize) -> f64 {
        (self.var[j] + 1e-8).sqrt()
    }

    pub fn to_blob(&self) -> Blob {
        let d = self.mean.len();
        let mut p = Params::<f32>::new();
        p.alloc("mean", &[d]);
        p.alloc("var", &[d]);
        p.alloc("count", &[1]);
        let values = self.mean.iter().chain(&self.var).chain([&self.count]).map(|&v| v as f32).collect();
        Blob { layout: p.layout().clone(), values }
    }

    pub fn load_blob(&mut self, b: &Blob) -> Result<()> {
        let d = self.mean.len();
        if b.values.len() != 2 * d + 1 || b.values.iter().any(|v| !v.is_finite()) {
            return Err(Error::Layout(format!("running statistics: expected {} finite values", 2 * d + 1)));
        }
        for j in 0..d {
            self.mean[j] = b.values[j] as f64;
            self.var[j] = (b.values[d + j] as f64).max(0.0);
        }
        self.count = b.values[2 * d] as f64;
        Ok(())
    }
}

/// Divides intrinsic rewards by a running std of their discounted return.
/// The returns are accumulated within each trajectory, per environment,
/// restarting at episode ends.
#[derive(Clone, Debug, PartialEq)]
pub struct RewardNormaliser {
    pub gamma: f64,
    pub stats: RunningMeanStd,
}

impl RewardNormaliser {
    pub fn new(gamma: f64) -> Self {
        Self { gamma, stats: RunningMeanStd::new(1) }
    }

    /// Updates the statistics with the discounted returns of `rewards`
    /// (time-major, `num_envs` per step; `done` marks episode ends).
    pub fn observe(&mut self, rewards: &[f32], done: &[bool], num_envs: usize) {
        let mut ret = vec![0.0; num_envs];
        let mut returns = Vec::with_capacity(rewards.len());
        for (k, (&r, &d)) in rewards.iter().zip(done).enumerate() {
            let i = k % num_envs;
            ret[i] = self.gamma * ret[i] + r as f64;
            returns.push(ret[i]);
            if d {
                ret[i] = 0.0;
            }
        }
        self.stats.update(&returns, returns.len());
    }

    /// The factor rewards are multiplied by.
    pub fn scale(&self) -> f64 {
        1.0 / self.stats.std(0).max(1e-8)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_moments_equal_the_batch_moments() {
        let x: Vec<f64> = (0..300).map(|i| ((i * 37) % 101) as f64 / 10.0 - 3.0).collect();
        let mut s = RunningMeanStd::new(3);
        for chunk in x.chunks(30) {
            s.update(chunk, 10);
        }
        for j in 0..3 {
            let col: Vec<f64> = (0..100).map(|r| x[r * 3 + j]).collect();
            let mean = col.iter().sum::<f64>() / 100.0;
            let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 100.0;
            assert!((s.mean[j] - mean).abs() < 1e-5 && (s.var[j] - var).abs() < 1e-4 * var.max(1.0));
        }
        let mut back = RunningMeanStd::new(3);
        back.load_blob(&s.to_blob()).unwrap();
        assert!((back.mean[1] - s.mean[1]).abs() < 1e-5);
        assert!(back.load_blob(&RunningMeanStd::new(2).to_blob()).is_err());
    }

    #[test]
    fn normaliser_scales_by_the_std_of_discounted_returns() {
        let mut n = RewardNormaliser::new(0.0);
        // γ = 0: returns are the rewards, alternating 0 and 2: std 1.
        let r: Vec<f32> = (0..1000).map(|i| if i % 2 == 0 { 0.0 } else { 2.0 }).collect();
        n.observe(&r, &vec![false; 1000], 1);
        assert!((n.scale() - 1.0).abs() < 1e-3, "{}", n.scale());
    }
}
