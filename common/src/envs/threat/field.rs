//! The hidden threat field: K threats of three shapes summed into one
//! intensity map f(x) ≥ 0 on the grid. Cell (x, y) sits at integer
//! coordinates, x the column and y the row.

use rand::Rng;

use super::config::{ThreatConfig, ThreatMix};

/// The shape of one threat. Amplitudes are drawn from U[0.5, 1].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Shape {
    /// A tight peak on one cell: A·exp(−d²/2w²) with w = 0.7.
    Point { at: [f64; 2] },
    /// Intensity that decays with distance from a segment: A·exp(−d²/2w²), w = 0.8.
    Line { a: [f64; 2], b: [f64; 2] },
    /// A 2-D Gaussian bump with a random covariance, stored as Σ⁻¹ = [[p, q], [q, s]].
    Gaussian { mean: [f64; 2], inv_cov: [f64; 3] },
}

pub const POINT_WIDTH: f64 = 0.7;
pub const LINE_WIDTH: f64 = 0.8;

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Threat {
    pub shape: Shape,
    pub amplitude: f64,
    /// The largest value this threat alone takes on a grid cell.
    pub grid_peak: f64,
}

impl Threat {
    /// The threat's own intensity at (x, y).
    pub fn intensity(&self, x: f64, y: f64) -> f64 {
        let e = match &self.shape {
            Shape::Point { at } => dist2(x - at[0], y - at[1]) / (2.0 * POINT_WIDTH * POINT_WIDTH),
            Shape::Line { a, b } => seg_dist2([x, y], *a, *b) / (2.0 * LINE_WIDTH * LINE_WIDTH),
            Shape::Gaussian { mean, inv_cov: [p, q, s] } => {
                let (dx, dy) = (x - mean[0], y - mean[1]);
                0.5 * (p * dx * dx + 2.0 * q * dx * dy + s * dy * dy)
            }
        };
        self.amplitude * (-e).exp()
    }

    /// Distance from (x, y) to the threat's core, which the success test
    /// uses: to the centre of a point, to the segment of a line, and to the
    /// 1-σ ellipse of a Gaussian (0 inside it), measured along the ray from
    /// its centre. An extended threat is found anywhere in its core.
    pub fn distance(&self, x: f64, y: f64) -> f64 {
        match &self.shape {
            Shape::Point { at } => dist2(x - at[0], y - at[1]).sqrt(),
            Shape::Line { a, b } => seg_dist2([x, y], *a, *b).sqrt(),
            Shape::Gaussian { mean, inv_cov: [p, q, s] } => {
                let (dx, dy) = (x - mean[0], y - mean[1]);
                let mahalanobis = (p * dx * dx + 2.0 * q * dx * dy + s * dy * dy).sqrt();
                // The ray meets the ellipse at Euclidean distance d / m.
                let d = dist2(dx, dy).sqrt();
                if mahalanobis > 1.0 { d * (1.0 - 1.0 / mahalanobis) } else { 0.0 }
            }
        }
    }

    pub fn kind(&self) -> &'static str {
        match self.shape {
            Shape::Point { .. } => "point",
            Shape::Line { .. } => "line",
            Shape::Gaussian { .. } => "gaussian",
        }
    }
}

fn dist2(dx: f64, dy: f64) -> f64 {
    dx * dx + dy * dy
}

/// Squared distance from p to the segment [a, b].
fn seg_dist2(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (ux, uy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = ux * ux + uy * uy;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * ux + (p[1] - a[1]) * uy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    dist2(p[0] - a[0] - t * ux, p[1] - a[1] - t * uy)
}

/// Draws K threats and writes the summed field into `field` (row-major N×N).
pub fn generate(cfg: &ThreatConfig, rng: &mut impl Rng, field: &mut Vec<f32>) -> Vec<Threat> {
    let n = cfg.size;
    let hi = (n - 1) as f64;
    // Centres keep a margin of 2 cells where the grid allows it.
    let margin = 2.0_f64.min(hi / 2.0);
    let mut threats: Vec<Threat> = (0..cfg.threats)
        .map(|_| {
            let amplitude = rng.random_range(0.5..=1.0);
            let c = [rng.random_range(margin..=hi - margin), rng.random_range(margin..=hi - margin)];
            let shape = match pick(&cfg.mix, rng) {
                0 => Shape::Point { at: [c[0].round(), c[1].round()] },
                1 => {
                    let half = 0.5 * rng.random_range(3.0..=(n as f64 / 4.0).max(3.0));
                    let th = rng.random_range(0.0..std::f64::consts::PI);
                    let (dx, dy) = (half * th.cos(), half * th.sin());
                    let clip = |v: f64| v.clamp(0.0, hi);
                    Shape::Line { a: [clip(c[0] - dx), clip(c[1] - dy)], b: [clip(c[0] + dx), clip(c[1] + dy)] }
                }
                _ => {
                    let (s1, s2) = (rng.random_range(1.0..=3.0_f64), rng.random_range(1.0..=3.0_f64));
                    let th = rng.random_range(0.0..std::f64::consts::PI);
                    let (cs, sn) = (th.cos(), th.sin());
                    // Σ⁻¹ = R diag(1/s1², 1/s2²) Rᵀ.
                    let (l1, l2) = (1.0 / (s1 * s1), 1.0 / (s2 * s2));
                    let inv_cov = [l1 * cs * cs + l2 * sn * sn, (l1 - l2) * cs * sn, l1 * sn * sn + l2 * cs * cs];
                    Shape::Gaussian { mean: c, inv_cov }
                }
            };
            Threat { shape, amplitude, grid_peak: 0.0 }
        })
        .collect();
    field.clear();
    field.resize(n * n, 0.0);
    for t in &mut threats {
        for y in 0..n {
            for x in 0..n {
                let v = t.intensity(x as f64, y as f64);
                t.grid_peak = t.grid_peak.max(v);
                field[y * n + x] += v as f32;
            }
        }
    }
    threats
}

/// 0 point, 1 line, 2 Gaussian, with probabilities proportional to the mix.
fn pick(mix: &ThreatMix, rng: &mut impl Rng) -> usize {
    let w = [mix.point, mix.line, mix.gaussian];
    let mut u = rng.random_range(0.0..w.iter().sum::<f64>());
    for (i, wi) in w.iter().enumerate() {
        if u < *wi {
            return i;
        }
        u -= wi;
    }
    w.iter().rposition(|w| *w > 0.0).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn shapes_peak_where_they_should_and_decay() {
        let p = Threat { shape: Shape::Point { at: [5.0, 5.0] }, amplitude: 0.8, grid_peak: 0.0 };
        assert_eq!(p.intensity(5.0, 5.0), 0.8);
        assert!((p.intensity(6.0, 5.0) - 0.8 * (-1.0 / (2.0 * 0.49_f64)).exp()).abs() < 1e-12);
        let l = Threat { shape: Shape::Line { a: [0.0, 0.0], b: [10.0, 0.0] }, amplitude: 1.0, grid_peak: 0.0 };
        // Constant along the segment, decaying off it, and around its ends.
        assert_eq!(l.intensity(3.0, 0.0), 1.0);
        assert_eq!(l.intensity(7.0, 0.0), 1.0);
        assert!((l.distance(12.0, 0.0) - 2.0).abs() < 1e-12);
        assert!((l.distance(5.0, -3.0) - 3.0).abs() < 1e-12);
        assert!(l.intensity(5.0, 2.0) < 0.1);
        // A Gaussian with Σ = diag(4, 1): one std is 2 cells along x, 1 along y.
        let g = Threat {
            shape: Shape::Gaussian { mean: [5.0, 5.0], inv_cov: [0.25, 0.0, 1.0] },
            amplitude: 1.0,
            grid_peak: 0.0,
        };
        let e = (-0.5_f64).exp();
        assert!((g.intensity(7.0, 5.0) - e).abs() < 1e-12 && (g.intensity(5.0, 6.0) - e).abs() < 1e-12);
        // Its core is the 1-σ ellipse: (7, 5) and (5, 6) lie on it, (8, 5) is 1 cell out.
        assert_eq!(g.distance(6.0, 5.0), 0.0);
        assert!(g.distance(7.0, 5.0).abs() < 1e-12 && g.distance(5.0, 6.0).abs() < 1e-12);
        assert!((g.distance(8.0, 5.0) - 1.0).abs() < 1e-12 && (g.distance(5.0, 8.0) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn generated_fields_are_the_sum_of_their_threats_and_follow_the_mix() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut field = Vec::new();
        let cfg = ThreatConfig { threats: 4, ..ThreatConfig::default() };
        let threats = generate(&cfg, &mut rng, &mut field);
        assert_eq!(threats.len(), 4);
        for (x, y) in [(0, 0), (7, 19), (29, 29)] {
            let sum: f64 = threats.iter().map(|t| t.intensity(x as f64, y as f64)).sum();
            assert!((field[y * 30 + x] as f64 - sum).abs() < 1e-5);
        }
        assert!(field.iter().all(|v| *v >= 0.0));
        for t in &threats {
            assert!(t.grid_peak > 0.3 && t.grid_peak <= t.amplitude + 1e-12, "{t:?}");
        }
        let only_lines = ThreatConfig { mix: ThreatMix { point: 0.0, line: 1.0, gaussian: 0.0 }, ..cfg };
        let threats = generate(&only_lines, &mut rng, &mut field);
        assert!(threats.iter().all(|t| t.kind() == "line"));
    }
}
