use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

/// A row-major `rows × cols` matrix with orthonormal rows or columns (whichever
/// is fewer), scaled by `gain`; the same distribution as `torch.nn.init.orthogonal_`.
///
/// Modified Gram–Schmidt in f64 on a Gaussian matrix is QR with a positive
/// diagonal of R, which is what makes the result Haar-distributed.
pub fn orthogonal<R: Rng + ?Sized>(rng: &mut R, rows: usize, cols: usize, gain: f64) -> Vec<f64> {
    // Orthonormalise the `k` short vectors of length `n`.
    let (k, n) = if rows <= cols { (rows, cols) } else { (cols, rows) };
    let mut q: Vec<Vec<f64>> = (0..k).map(|_| (0..n).map(|_| StandardNormal.sample(rng)).collect()).collect();
    for i in 0..k {
        for j in 0..i {
            let (done, rest) = q.split_at_mut(i);
            let d: f64 = done[j].iter().zip(&rest[0]).map(|(a, b)| a * b).sum();
            rest[0].iter_mut().zip(&done[j]).for_each(|(v, u)| *v -= d * u);
        }
        let norm = q[i].iter().map(|v| v * v).sum::<f64>().sqrt();
        q[i].iter_mut().for_each(|v| *v /= norm);
    }
    let mut out = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            out[r * cols + c] = gain * if rows <= cols { q[r][c] } else { q[c][r] };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn orthogonal_is_orthonormal_both_ways() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for &(r, c) in &[(5usize, 3usize), (3, 5), (4, 4)] {
            let w = orthogonal(&mut rng, r, c, 1.0);
            // The Gram matrix of the shorter side is the identity.
            let (k, n, at) = if r <= c {
                (r, c, Box::new(move |i: usize, j: usize| w[i * c + j]) as Box<dyn Fn(usize, usize) -> f64>)
            } else {
                (c, r, Box::new(move |i: usize, j: usize| w[j * c + i]) as Box<dyn Fn(usize, usize) -> f64>)
            };
            for i in 0..k {
                for j in 0..k {
                    let d: f64 = (0..n).map(|t| at(i, t) * at(j, t)).sum();
                    let want = if i == j { 1.0 } else { 0.0 };
                    assert!((d - want).abs() < 1e-12, "{r}x{c}: <{i},{j}> = {d}");
                }
            }
        }
    }
}
