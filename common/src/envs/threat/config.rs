//! The threat environment's configuration, as written in a run's `[env]`
//! table (`name = "threat"`), with the checks that make a bad file fail early.

use serde::{Deserialize, Serialize};

use crate::env::RewardMode;
use crate::{Error, Result};

/// Relative frequencies of the three threat types.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ThreatMix {
    pub point: f64,
    pub line: f64,
    pub gaussian: f64,
}

impl Default for ThreatMix {
    fn default() -> Self {
        Self { point: 1.0, line: 1.0, gaussian: 1.0 }
    }
}

/// A "noisy TV": cells within `radius` of (x, y) read pure noise,
/// N(0, std²), whatever the field holds. Unlearnable by construction.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoisyTv {
    pub x: usize,
    pub y: usize,
    pub radius: f64,
    pub std: f64,
}

/// Every knob of the environment. Distances are in cells.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ThreatConfig {
    /// N: the grid is N×N.
    pub size: usize,
    /// K: threats per episode.
    pub threats: usize,
    pub mix: ThreatMix,
    /// r: the sensor reads every cell within this Euclidean distance.
    pub footprint_radius: usize,
    /// Width of the sensor's Gaussian sensitivity: a cell at distance d is
    /// seen with gain exp(−d²/2w²).
    pub kernel_width: f64,
    /// σ of the Gaussian reading noise.
    pub noise_std: f64,
    /// Probability that a reading's noise is scaled by a factor drawn from
    /// `outlier_scale`. The belief does not model outliers: they are the
    /// model mismatch a real sensor has.
    pub outlier_prob: f64,
    pub outlier_scale: [f64; 2],
    /// Belief prior per cell: intensity ~ N(prior_mean, prior_std²).
    pub prior_mean: f64,
    pub prior_std: f64,
    /// α of the Rényi divergence that measures information gain.
    pub alpha: f64,
    pub reward: RewardMode,
    /// Episode length T = ceil(horizon · N²).
    pub horizon: f64,
    /// Adds a fifth action that keeps the UAV in place.
    pub stay_action: bool,
    /// Success: a threat counts as localised when the belief's best
    /// lower-confidence cell near it lies within this distance of it...
    pub success_radius: f64,
    /// ...and its lower confidence bound μ − κσ reaches `success_fraction`
    /// of the threat's peak intensity.
    pub success_kappa: f64,
    pub success_fraction: f64,
    /// k: the observation's local window is k×k cells around the UAV.
    pub window: usize,
    /// G: the coarse map of remaining uncertainty is G×G blocks.
    pub coarse: usize,
    /// Off by default; for testing how intrinsic rewards treat unlearnable noise.
    pub noisy_tv: Option<NoisyTv>,
}

impl Default for ThreatConfig {
    fn default() -> Self {
        Self {
            size: 30,
            threats: 3,
            mix: ThreatMix::default(),
            footprint_radius: 2,
            kernel_width: 4.0,
            noise_std: 0.2,
            outlier_prob: 0.0,
            outlier_scale: [5.0, 10.0],
            prior_mean: 0.0,
            prior_std: 1.0,
            alpha: 0.5,
            reward: RewardMode::Sparse,
            horizon: 0.25,
            stay_action: false,
            success_radius: 1.5,
            success_kappa: 1.0,
            success_fraction: 0.5,
            window: 7,
            coarse: 6,
            noisy_tv: None,
        }
    }
}

impl ThreatConfig {
    /// A default config on an N×N grid.
    pub fn with_size(size: usize) -> Self {
        Self { size, ..Self::default() }
    }

    /// T, the step limit.
    pub fn max_steps(&self) -> usize {
        (self.horizon * (self.size * self.size) as f64).ceil().max(1.0) as usize
    }

    pub fn validate(&self) -> Result<()> {
        let f = |field: &str, reason: String| Err(Error::config(format!("env.{field}"), reason));
        let n = self.size;
        if n < 2 * self.footprint_radius + 1 {
            return f(
                "size",
                format!(
                    "the grid ({n}×{n}) must be at least as wide as the sensor footprint \
                     (2·footprint_radius + 1 = {})",
                    2 * self.footprint_radius + 1
                ),
            );
        }
        if n > 4096 {
            return f("size", format!("{n} is larger than the supported 4096"));
        }
        if self.threats == 0 && self.reward == RewardMode::Sparse {
            return f(
                "threats",
                "0 threats with the sparse reward: the reward needs threats to localise, \
                 so no episode could ever pay one"
                    .into(),
            );
        }
        if !(self.alpha > 0.0 && self.alpha.is_finite()) {
            return f("alpha", format!("the Rényi order must be finite and > 0, got {}", self.alpha));
        }
        for (v, name) in [
            (self.kernel_width, "kernel_width"),
            (self.noise_std, "noise_std"),
            (self.prior_std, "prior_std"),
            (self.horizon, "horizon"),
            (self.success_radius, "success_radius"),
            (self.success_fraction, "success_fraction"),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return f(name, format!("must be finite and > 0, got {v}"));
            }
        }
        if !self.prior_mean.is_finite() {
            return f("prior_mean", "must be finite".into());
        }
        if !(self.success_kappa >= 0.0 && self.success_kappa.is_finite()) {
            return f("success_kappa", format!("must be finite and >= 0, got {}", self.success_kappa));
        }
        if !(0.0..=1.0).contains(&self.outlier_prob) {
            return f("outlier_prob", format!("must be in [0, 1], got {}", self.outlier_prob));
        }
        let [lo, hi] = self.outlier_scale;
        if !(lo.is_finite() && hi.is_finite() && 1.0 <= lo && lo <= hi) {
            return f("outlier_scale", format!("must be [lo, hi] with 1 <= lo <= hi, got [{lo}, {hi}]"));
        }
        let m = self.mix;
        if [m.point, m.line, m.gaussian].iter().any(|w| !(*w >= 0.0 && w.is_finite())) {
            return f("mix", "weights must be finite and >= 0".into());
        }
        if self.threats > 0 && m.point + m.line + m.gaussian <= 0.0 {
            return f("mix", "at least one threat type needs a positive weight".into());
        }
        if self.window == 0 || self.window.is_multiple_of(2) {
            return f("window", format!("must be odd and > 0, got {}", self.window));
        }
        if self.coarse == 0 || self.coarse > n {
            return f("coarse", format!("must be in 1..={n}, got {}", self.coarse));
        }
        if let Some(tv) = self.noisy_tv {
            if tv.x >= n || tv.y >= n {
                return f("noisy_tv", format!("({}, {}) is off the {n}×{n} grid", tv.x, tv.y));
            }
            if !(tv.std > 0.0 && tv.std.is_finite() && tv.radius >= 0.0 && tv.radius.is_finite()) {
                return f("noisy_tv", "std must be finite and > 0, radius finite and >= 0".into());
            }
        }
        if self.max_steps() > u32::MAX as usize {
            return f("horizon", "the episode would be longer than 2^32 steps".into());
        }
        Ok(())
    }
}
