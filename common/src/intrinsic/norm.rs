//! Running statistics: observation normalisation for RND, and the scale of
//! intrinsic rewards (RND's and LBS's running std of the discounted return).

use std::collections::BTreeMap;

use crate::nn::Blob;
use crate::nn::Params;
use crate::{Error, Result};

/// Mean and variance of a stream of vectors (Chan et al.'s parallel update).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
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
/// As in RND, the return runs on across batches, per environment stream
/// (an actor's environment `i`, say), and restarts at episode ends.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RewardNormaliser {
    pub gamma: f64,
    pub stats: RunningMeanStd,
    /// The running discounted return of each stream.
    pub carried: BTreeMap<String, f64>,
}

impl RewardNormaliser {
    pub fn new(gamma: f64) -> Self {
        Self { gamma, stats: RunningMeanStd::new(1), carried: BTreeMap::new() }
    }

    /// Updates the statistics with the discounted returns of `rewards`
    /// (time-major, one column per stream of `streams`; `done` marks episode ends).
    pub fn observe(&mut self, rewards: &[f32], done: &[bool], streams: &[String]) {
        let m = streams.len();
        let mut ret: Vec<f64> = streams.iter().map(|s| self.carried.get(s).copied().unwrap_or(0.0)).collect();
        let mut returns = Vec::with_capacity(rewards.len());
        for (k, (&r, &d)) in rewards.iter().zip(done).enumerate() {
            let i = k % m;
            ret[i] = self.gamma * ret[i] + r as f64;
            returns.push(ret[i]);
            if d {
                ret[i] = 0.0;
            }
        }
        for (s, r) in streams.iter().zip(ret) {
            self.carried.insert(s.clone(), r);
        }
        self.stats.update(&returns, returns.len());
    }

    /// Forgets the streams `keep` rejects (those of actors that left).
    pub fn retain_streams(&mut self, keep: impl Fn(&str) -> bool) {
        self.carried.retain(|s, _| keep(s));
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
        n.observe(&r, &vec![false; 1000], &["0".into()]);
        assert!((n.scale() - 1.0).abs() < 1e-3, "{}", n.scale());
    }

    #[test]
    fn the_discounted_return_runs_on_across_batches_per_stream() {
        // γ = 1, reward 1 per step: the returns of one stream are 1, 2, 3, …
        // however the steps are cut into batches, and a second stream does
        // not disturb the first.
        let (mut whole, mut cut) = (RewardNormaliser::new(1.0), RewardNormaliser::new(1.0));
        whole.observe(&[1.0; 6], &[false; 6], &["a".into()]);
        for _ in 0..3 {
            cut.observe(&[1.0; 2], &[false; 2], &["a".into()]);
            cut.observe(&[5.0], &[true], &["b".into()]);
        }
        assert_eq!(whole.carried["a"], 6.0);
        assert_eq!(cut.carried["a"], 6.0, "the return was cut at the batch boundary");
        assert_eq!(cut.carried["b"], 0.0, "an episode end restarts the return");
        cut.retain_streams(|s| s != "b");
        assert!(!cut.carried.contains_key("b"));
    }
}
