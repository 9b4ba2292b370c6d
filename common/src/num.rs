//! The scalar trait that the numerical code is generic over.
//!
//! Training runs in `f32`; gradient checks run the very same code in `f64`,
//! where central finite differences are accurate to ~1e-8 instead of ~1e-3.

use std::fmt::Debug;

/// A real floating-point scalar usable both by faer's matmul and by our own
/// element-wise code.
pub trait Real:
    faer::traits::RealField + num_traits::Float + Default + Debug + Send + Sync + std::iter::Sum + 'static
{
    /// Converts an `f64` constant (lossy for `f32`).
    fn c(x: f64) -> Self;
    /// Widens to `f64`.
    fn f64(self) -> f64;
}

impl Real for f32 {
    #[inline(always)]
    fn c(x: f64) -> Self {
        x as f32
    }
    #[inline(always)]
    fn f64(self) -> f64 {
        self as f64
    }
}

impl Real for f64 {
    #[inline(always)]
    fn c(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn f64(self) -> f64 {
        self
    }
}

/// Central finite differences of `f` at `x` with step 1e-6, for gradient
/// checks in f64.
#[cfg(test)]
pub(crate) fn central_diff(f: impl Fn(&[f64]) -> f64, x: &[f64]) -> Vec<f64> {
    let eps = 1e-6;
    (0..x.len())
        .map(|i| {
            let mut p = x.to_vec();
            p[i] += eps;
            let up = f(&p);
            p[i] -= 2.0 * eps;
            (up - f(&p)) / (2.0 * eps)
        })
        .collect()
}
