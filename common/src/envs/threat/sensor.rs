//! The UAV's sensor: which cells one reading covers, and with what gain.

/// One cell of the footprint, relative to the UAV.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Tap {
    pub dx: i32,
    pub dy: i32,
    /// Sensitivity h = exp(−d²/2w²) at distance d from the UAV.
    pub gain: f64,
}

/// The cells within Euclidean distance `radius`, row by row.
pub fn footprint(radius: usize, kernel_width: f64) -> Vec<Tap> {
    let r = radius as i32;
    let mut taps = Vec::new();
    for dy in -r..=r {
        for dx in -r..=r {
            let d2 = (dx * dx + dy * dy) as f64;
            if d2 <= (r * r) as f64 {
                taps.push(Tap { dx, dy, gain: (-d2 / (2.0 * kernel_width * kernel_width)).exp() });
            }
        }
    }
    taps
}

/// The cell index of `tap` seen from (x, y) on an N×N grid, if on the grid.
#[inline]
pub fn cell(n: usize, x: usize, y: usize, tap: &Tap) -> Option<usize> {
    let (cx, cy) = (x as i64 + tap.dx as i64, y as i64 + tap.dy as i64);
    let n = n as i64;
    (cx >= 0 && cy >= 0 && cx < n && cy < n).then(|| (cy * n + cx) as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn footprint_is_a_disc_with_decaying_gain() {
        assert_eq!(footprint(0, 1.0).len(), 1);
        // Gauss's circle problem: 13 lattice points within radius 2, 29 within 3.
        assert_eq!(footprint(2, 1.0).len(), 13);
        assert_eq!(footprint(3, 1.0).len(), 29);
        let f = footprint(2, 2.0);
        let centre = f.iter().find(|t| t.dx == 0 && t.dy == 0).unwrap();
        assert_eq!(centre.gain, 1.0);
        let edge = f.iter().find(|t| t.dx == 2 && t.dy == 0).unwrap();
        assert!((edge.gain - (-0.5_f64).exp()).abs() < 1e-15);
        assert_eq!(cell(5, 0, 0, &Tap { dx: -1, dy: 0, gain: 1.0 }), None);
        assert_eq!(cell(5, 4, 4, &Tap { dx: 0, dy: -1, gain: 1.0 }), Some(3 * 5 + 4));
    }
}
