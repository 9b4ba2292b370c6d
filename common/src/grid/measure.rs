//! Sensor readings made from a solved network: PMUs and conventional
//! SCADA, each with seeded Gaussian noise and outliers.
//!
//! - A PMU at bus b reads the voltage phasor at b and the current phasor on
//!   every in-service branch at b, leaving b.
//! - SCADA at bus b reads |V_b|, the complex power injected at b, and the
//!   complex power flowing out of b on every branch at b.
//!
//! Noise is relative: a reading z of true value t is t + e with
//! e ~ σ·|t|·N(0, 1) (a circular complex Gaussian of total standard
//! deviation σ|t| for phasors and complex powers, a real one for |V|).
//! Relative, because instrument accuracy is specified as a fraction of the
//! reading (IEEE C37.118's total vector error, CT/VT accuracy classes),
//! and because flows span orders of magnitude, so one absolute σ in pu would
//! drown small flows and be negligible on large ones. A reading whose true
//! value is 0 (a zero-injection bus) is exact, as KCL makes it. With
//! probability `outlier_rate` a reading is an outlier: its error is scaled
//! by a factor drawn uniformly from `outlier_scale`.

use faer::c64;
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use super::ybus::Ybus;
use crate::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Noise {
    /// Relative standard deviation of a regular reading.
    pub sigma: f64,
    pub outlier_rate: f64,
    /// An outlier's error is this many times a regular one, drawn uniformly.
    pub outlier_scale: (f64, f64),
}

impl Default for Noise {
    fn default() -> Self {
        Self { sigma: 0.02, outlier_rate: 0.02, outlier_scale: (5.0, 10.0) }
    }
}

impl Noise {
    pub fn exact() -> Self {
        Self { sigma: 0.0, outlier_rate: 0.0, outlier_scale: (1.0, 1.0) }
    }

    pub fn validate(&self) -> Result<()> {
        let (lo, hi) = self.outlier_scale;
        if !(self.sigma.is_finite() && self.sigma >= 0.0) {
            return Err(Error::config("noise.sigma", format!("must be finite and ≥ 0, got {}", self.sigma)));
        }
        if !(0.0..=1.0).contains(&self.outlier_rate) {
            return Err(Error::config("noise.outlier_rate", format!("must be in [0, 1], got {}", self.outlier_rate)));
        }
        if !(lo.is_finite() && hi.is_finite() && 1.0 <= lo && lo <= hi) {
            return Err(Error::config("noise.outlier_scale", format!("must be 1 ≤ low ≤ high, got ({lo}, {hi})")));
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Quantity {
    /// Voltage phasor at `bus` (PMU).
    Voltage,
    /// Current phasor on branch `branch`, leaving `bus` (PMU).
    Current,
    /// Voltage magnitude at `bus` (SCADA); the value is real.
    VoltageMagnitude,
    /// Complex power injected at `bus` (SCADA).
    Injection,
    /// Complex power on branch `branch`, leaving `bus` (SCADA).
    Flow,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reading {
    pub quantity: Quantity,
    pub bus: usize,
    /// Index into [`Ybus::branches`], for currents and flows.
    pub branch: Option<usize>,
    pub truth: c64,
    pub value: c64,
    /// The regular error's standard deviation for this reading, σ·|truth|.
    pub sigma: f64,
    pub outlier: bool,
}

/// A solved network: its admittances and bus voltages (per unit).
#[derive(Clone, Copy, Debug)]
pub struct Snapshot<'a> {
    pub ybus: &'a Ybus,
    pub v: &'a [c64],
}

impl Snapshot<'_> {
    /// The current leaving `bus` into branch `k`.
    fn current(&self, k: usize, bus: usize) -> c64 {
        let b = &self.ybus.branches[k];
        if b.from == bus {
            b.yff * self.v[b.from] + b.yft * self.v[b.to]
        } else {
            b.ytf * self.v[b.from] + b.ytt * self.v[b.to]
        }
    }

    fn incident(&self, bus: usize) -> impl Iterator<Item = usize> + '_ {
        self.ybus.branches.iter().enumerate().filter(move |(_, b)| b.from == bus || b.to == bus).map(|(k, _)| k)
    }

    /// The true values a PMU at `bus` reads.
    pub fn pmu(&self, bus: usize) -> Vec<(Quantity, Option<usize>, c64)> {
        std::iter::once((Quantity::Voltage, None, self.v[bus]))
            .chain(self.incident(bus).map(|k| (Quantity::Current, Some(k), self.current(k, bus))))
            .collect()
    }

    /// The true values SCADA at `bus` reads.
    pub fn scada(&self, bus: usize) -> Vec<(Quantity, Option<usize>, c64)> {
        let injected: c64 = self.ybus.row(bus).map(|(j, y)| y * self.v[j]).sum();
        [
            (Quantity::VoltageMagnitude, None, c64::new(self.v[bus].norm(), 0.0)),
            (Quantity::Injection, None, self.v[bus] * injected.conj()),
        ]
        .into_iter()
        .chain(self.incident(bus).map(|k| (Quantity::Flow, Some(k), self.v[bus] * self.current(k, bus).conj())))
        .collect()
    }

    /// Readings of PMUs at `pmus` and SCADA at `scada`, in that order, with
    /// noise drawn from `rng`.
    pub fn read(&self, pmus: &[usize], scada: &[usize], noise: &Noise, rng: &mut impl Rng) -> Vec<Reading> {
        let truths = pmus
            .iter()
            .flat_map(|&b| self.pmu(b).into_iter().map(move |t| (b, t)))
            .chain(scada.iter().flat_map(|&b| self.scada(b).into_iter().map(move |t| (b, t))));
        truths.map(|(bus, (quantity, branch, truth))| noisy(quantity, bus, branch, truth, noise, rng)).collect()
    }
}

fn noisy(
    quantity: Quantity,
    bus: usize,
    branch: Option<usize>,
    truth: c64,
    noise: &Noise,
    rng: &mut impl Rng,
) -> Reading {
    let sigma = noise.sigma * truth.norm();
    // Draw every random number whatever the outcome, so that one reading's
    // outlier does not shift the stream for the rest.
    let outlier = rng.random::<f64>() < noise.outlier_rate;
    let scale = rng.random_range(noise.outlier_scale.0..=noise.outlier_scale.1);
    let (a, b): (f64, f64) = (StandardNormal.sample(rng), StandardNormal.sample(rng));
    let k = if outlier { scale } else { 1.0 };
    let error = if quantity == Quantity::VoltageMagnitude {
        c64::new(sigma * k * a, 0.0)
    } else {
        c64::new(a, b) * (sigma * k / std::f64::consts::SQRT_2)
    };
    Reading { quantity, bus, branch, truth, value: truth + error, sigma, outlier }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::grid::matpower::Case;
    use crate::grid::pf;

    fn solved() -> (Case, Ybus, Vec<c64>) {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/matpower/case14.m");
        let case = Case::load(&path).unwrap();
        let y = Ybus::from_case(&case);
        let v = pf::newton_raphson(&case, &y, pf::Options::default()).unwrap().phasors();
        (case, y, v)
    }

    /// A second method: the branch currents a PMU reads, plus the bus shunt,
    /// sum to the bus's injected current from Y·V; and the SCADA injection
    /// equals the case's generation minus demand.
    #[test]
    fn noise_free_readings_obey_kirchhoff_and_the_case_data() {
        let (case, y, v) = solved();
        let snap = Snapshot { ybus: &y, v: &v };
        let injected = y.currents(&v);
        for (b, bus) in case.buses.iter().enumerate() {
            let shunt = c64::new(bus.gs, bus.bs) / case.base_mva * v[b];
            let pmu = snap.pmu(b);
            assert_eq!(pmu[0].2, v[b]);
            let total: c64 = pmu[1..].iter().map(|r| r.2).sum::<c64>() + shunt;
            assert!((total - injected[b]).norm() < 1e-12, "bus {}", bus.id);
            let scada = snap.scada(b);
            let pg: f64 = case.gens.iter().filter(|g| g.in_service && g.bus == bus.id).map(|g| g.pg).sum();
            if bus.kind == crate::grid::matpower::BusKind::Pq {
                let s = scada[1].2 * case.base_mva;
                assert!((s.re - (pg - bus.pd)).abs() < 1e-6 && (s.im + bus.qd).abs() < 1e-6, "bus {}: {s}", bus.id);
            }
        }
    }

    #[test]
    fn errors_have_the_stated_spread_and_outlier_rate() {
        let (_, y, v) = solved();
        let snap = Snapshot { ybus: &y, v: &v };
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let all: Vec<usize> = (0..v.len()).collect();
        let noise = Noise::default();
        let (mut z2, mut count, mut outliers, mut total) = (0.0, 0usize, 0usize, 0usize);
        for _ in 0..400 {
            for r in snap.read(&all, &all, &noise, &mut rng) {
                total += 1;
                outliers += usize::from(r.outlier);
                if !r.outlier && r.sigma > 0.0 {
                    z2 += (r.value - r.truth).norm_sqr() / (r.sigma * r.sigma);
                    count += 1;
                }
            }
        }
        // E|e|²/σ² = 1 for regular readings (both kinds of noise).
        let ratio = z2 / count as f64;
        assert!((ratio - 1.0).abs() < 0.03, "mean squared error / σ² = {ratio}");
        // 2% outliers: a 99.9% binomial band around the rate.
        let rate = outliers as f64 / total as f64;
        let band = 3.3 * (0.02 * 0.98 / total as f64).sqrt();
        assert!((rate - 0.02).abs() < band, "outlier rate {rate} over {total}");
    }

    #[test]
    fn readings_are_seeded() {
        let (_, y, v) = solved();
        let snap = Snapshot { ybus: &y, v: &v };
        let read = |seed| snap.read(&[1, 5], &[3], &Noise::default(), &mut ChaCha8Rng::seed_from_u64(seed));
        assert_eq!(read(4), read(4));
        assert_ne!(read(4), read(5));
        let exact = snap.read(&[1], &[], &Noise::exact(), &mut ChaCha8Rng::seed_from_u64(4));
        assert!(exact.iter().all(|r| r.value == r.truth));
    }

    #[test]
    fn bad_noise_settings_name_the_field() {
        let bad = Noise { outlier_rate: 1.5, ..Noise::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("noise.outlier_rate"));
        let bad = Noise { sigma: f64::NAN, ..Noise::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("noise.sigma"));
    }
}
