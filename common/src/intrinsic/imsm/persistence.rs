//! How much of each noise channel's readings is a persistent physical state.
//!
//! The learned σ_φ alone cannot keep a noisy TV quiet: in a linear-Gaussian
//! model only the sum of the prior's and the noise's variance is identified,
//! so the posterior can always encode part of the noise and be "surprised" by
//! it. What does tell them apart is physics: a static state is the same in
//! two readings of it, noise is not. Consecutive footprints overlap, so one
//! transition holds such pairs. For a pair of readings r = h·f + n and
//! r' = h'·f + n' of one channel (its state f, gains h and h', noise of
//! variance σ²):
//! - Cov(r/h, r'/h') = Var(f) =: S, the state's variance over the situations
//!   the channel is read in (zero on a TV, whose "state" never repeats);
//! - E[(r·h' − r'·h)² / (h² + h'²)] = σ².
//!
//! If the posterior's latent z = f + e has absorbed noise e (variance E),
//! the information its mean shift carries about f is, to first order in the
//! shift, w = S/(S + E) times its KL about z (E[f|z] = w·z). IMSM's surprise
//! weighs each latent's KL term by its w: J_i = Σⱼ wⱼ·KLⱼ. Where the model
//! fits (the learned σ_φ matches the noise, E ≈ 0), w is 1 if S > 0 and 0 if
//! S = 0, whatever the signal-to-noise ratio, so that is the weight used:
//! 1 once S is significantly above 0 (S > 3 standard errors), else 0.
//! A finer w (say h²S/(h²S + σ²)) would also rank real channels by their
//! signal-to-noise ratio, and measured on the threat field that starves the
//! border, where threats are rarer, of surprise.

use crate::nn::Blob;
use crate::nn::{Layout, Params};
use crate::{Error, Result};

/// Pairs a channel needs before its weight is trusted; until then it is 1
/// (no evidence of noise, no discount). Below a few dozen pairs the
/// covariance's sampling error is as large as the state's variance.
pub const MIN_PAIRS: f64 = 32.0;

/// The key of the summary in the module's blobs.
pub const BLOB: &str = "imsm/persistence";

/// How many standard errors above 0 S must be for a channel to count as a state.
pub const Z: f64 = 3.0;

/// Values per channel in the summary: pairs, S, σ² and S's standard error.
const SUMMARY: usize = 4;

/// Running sums over all pairs seen, per channel, and the f32 summary that
/// weights are computed from, here and in actors.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Persistence {
    /// Per channel: pairs, Σx, Σy, Σxy, Σx², Σy², Σ(r·h' − r'·h)²/(h² + h'²).
    sums: Vec<[f64; 7]>,
    #[serde(skip)]
    summary: Vec<f32>,
}

impl Persistence {
    pub fn new(channels: usize) -> Self {
        let mut p = Self { sums: vec![[0.0; 7]; channels], summary: Vec::new() };
        p.summarise();
        p
    }

    pub fn channels(&self) -> usize {
        self.sums.len()
    }

    /// One pair of readings of channel `c`: r with gain h, then r' with gain h'.
    pub fn observe(&mut self, c: usize, (r, h): (f64, f64), (r2, h2): (f64, f64)) {
        let (x, y) = (r / h, r2 / h2);
        let s = &mut self.sums[c];
        s[0] += 1.0;
        s[1] += x;
        s[2] += y;
        s[3] += x * y;
        s[4] += x * x;
        s[5] += y * y;
        s[6] += (r * h2 - r2 * h).powi(2) / (h * h + h2 * h2);
    }

    /// Recomputes the summary from the sums; call after observing.
    pub fn summarise(&mut self) {
        self.summary = self
            .sums
            .iter()
            .flat_map(|&[n, sx, sy, sxy, sxx, syy, se]| {
                let k = n.max(1.0);
                let (mx, my) = (sx / k, sy / k);
                let cov = sxy / k - mx * my;
                let (vx, vy) = ((sxx / k - mx * mx).max(0.0), (syy / k - my * my).max(0.0));
                // The standard error of a sample covariance.
                let err = ((vx * vy + cov * cov) / k).sqrt();
                [n as f32, cov.max(0.0) as f32, (se / k) as f32, err as f32]
            })
            .collect();
    }

    /// How many pairs of channel `c` the weights were computed from.
    pub fn pairs(&self, c: usize) -> f64 {
        self.summary[SUMMARY * c] as f64
    }

    /// (S, σ², S's standard error) of channel `c`, once it has [`MIN_PAIRS`].
    pub fn estimate(&self, c: usize) -> Option<(f64, f64, f64)> {
        let s = &self.summary[SUMMARY * c..SUMMARY * (c + 1)];
        (s[0] as f64 >= MIN_PAIRS).then(|| (s[1] as f64, s[2] as f64, s[3] as f64))
    }

    /// The weight of a reading of channel `c` with gain `h`: 0 when it reads
    /// nothing, 1 while the channel has too few pairs, then 1 or 0 as its
    /// readings do or do not repeat.
    pub fn weight(&self, c: usize, h: f64) -> f64 {
        if h == 0.0 {
            return 0.0;
        }
        match self.estimate(c) {
            None => 1.0,
            Some((s, _, err)) => (s > Z * err) as u8 as f64,
        }
    }

    fn layout(channels: usize) -> Layout {
        let mut p = Params::<f32>::new();
        p.alloc("pairs_signal_noise_stderr", &[channels, SUMMARY]);
        p.layout().clone()
    }

    /// The summary actors weigh their surprise with.
    pub fn blob(&self) -> Blob {
        Blob { layout: Self::layout(self.channels()), values: self.summary.clone() }
    }

    /// Takes an actor's summary from the learner's blob.
    pub fn load_blob(&mut self, b: &Blob) -> Result<()> {
        if b.layout != Self::layout(self.channels()) || b.values.len() != self.summary.len() {
            return Err(Error::Layout(format!(
                "blob `{BLOB}`: expected {} channels × {SUMMARY} values, got {} values",
                self.channels(),
                b.values.len()
            )));
        }
        if let Some(i) = b.values.iter().position(|v| !v.is_finite() || *v < 0.0) {
            return Err(Error::Layout(format!("blob `{BLOB}`: value {i} is negative or not finite")));
        }
        self.summary.clone_from(&b.values);
        Ok(())
    }

    /// Checks restored sums: one entry per channel, finite, counts ≥ 0.
    pub fn validate(&self, channels: usize) -> Result<()> {
        if self.sums.len() != channels {
            return Err(Error::State(format!(
                "the persistence estimate has {} channels, this model {channels}",
                self.sums.len()
            )));
        }
        if self.sums.iter().any(|s| s.iter().any(|v| !v.is_finite()) || [0, 4, 5, 6].iter().any(|&i| s[i] < 0.0)) {
            return Err(Error::State("the persistence estimate holds a negative or non-finite sum".into()));
        }
        Ok(())
    }
}
