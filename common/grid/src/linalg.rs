//! Small dense complex linear algebra that the feeder's element models share.

use faer::c64;

/// √3, the ratio of line-to-line to line-to-neutral voltage.
pub(crate) const SQRT3: f64 = 1.732_050_807_568_877_2;

pub(crate) fn czero() -> c64 {
    c64::new(0.0, 0.0)
}

/// Inverse of a small dense complex matrix (Gauss–Jordan, partial pivoting).
pub(crate) fn invert(n: usize, m: &[c64]) -> Option<Vec<c64>> {
    let mut a = m.to_vec();
    let mut inv: Vec<c64> = (0..n * n).map(|k| if k / n == k % n { c64::new(1.0, 0.0) } else { czero() }).collect();
    for col in 0..n {
        let piv = (col..n).max_by(|&i, &j| a[i * n + col].norm().total_cmp(&a[j * n + col].norm())).unwrap_or(col);
        if a[piv * n + col].norm() < 1e-300 {
            return None;
        }
        for k in 0..n {
            a.swap(col * n + k, piv * n + k);
            inv.swap(col * n + k, piv * n + k);
        }
        let d = a[col * n + col];
        for k in 0..n {
            a[col * n + k] /= d;
            inv[col * n + k] /= d;
        }
        for r in (0..n).filter(|&r| r != col) {
            let f = a[r * n + col];
            if f != czero() {
                for k in 0..n {
                    let (pa, pi) = (a[col * n + k], inv[col * n + k]);
                    a[r * n + k] -= f * pa;
                    inv[r * n + k] -= f * pi;
                }
            }
        }
    }
    Some(inv)
}
