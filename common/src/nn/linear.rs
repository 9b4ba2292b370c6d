use std::ops::Range;

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use serde::{Deserialize, Serialize};

use super::Params;
use crate::num::Real;

/// A dense layer `y = x Wᵀ + b` whose weights live in a [`Params`] vector.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Linear {
    pub inp: usize,
    pub out: usize,
    w: Range<usize>,
    b: Range<usize>,
}

impl Linear {
    pub fn new<T: Real>(params: &mut Params<T>, name: &str, inp: usize, out: usize) -> Self {
        let w = params.alloc(format!("{name}.weight"), &[out, inp]);
        let b = params.alloc(format!("{name}.bias"), &[out]);
        Self { inp, out, w, b }
    }

    pub fn weight_range(&self) -> Range<usize> {
        self.w.clone()
    }

    pub fn bias_range(&self) -> Range<usize> {
        self.b.clone()
    }

    /// `y ← x Wᵀ + b` for `batch` rows.
    pub fn forward<T: Real>(&self, p: &[T], x: &[T], batch: usize, y: &mut [T]) {
        debug_assert_eq!(x.len(), batch * self.inp);
        debug_assert_eq!(y.len(), batch * self.out);
        let b = &p[self.b.clone()];
        for row in y.chunks_exact_mut(self.out) {
            row.copy_from_slice(b);
        }
        matmul(
            MatMut::from_row_major_slice_mut(y, batch, self.out),
            Accum::Add,
            MatRef::from_row_major_slice(x, batch, self.inp),
            MatRef::from_row_major_slice(&p[self.w.clone()], self.out, self.inp).transpose(),
            T::one(),
            Par::Seq,
        );
    }

    /// Accumulates `dW += dyᵀ x`, `db += Σ_rows dy` into `g`, and writes
    /// `dx = dy W` when asked for.
    pub fn backward<T: Real>(&self, p: &[T], g: &mut [T], x: &[T], dy: &[T], batch: usize, dx: Option<&mut [T]>) {
        debug_assert_eq!(dy.len(), batch * self.out);
        matmul(
            MatMut::from_row_major_slice_mut(&mut g[self.w.clone()], self.out, self.inp),
            Accum::Add,
            MatRef::from_row_major_slice(dy, batch, self.out).transpose(),
            MatRef::from_row_major_slice(x, batch, self.inp),
            T::one(),
            Par::Seq,
        );
        let gb = &mut g[self.b.clone()];
        for row in dy.chunks_exact(self.out) {
            gb.iter_mut().zip(row).for_each(|(a, &d)| *a += d);
        }
        if let Some(dx) = dx {
            matmul(
                MatMut::from_row_major_slice_mut(dx, batch, self.inp),
                Accum::Replace,
                MatRef::from_row_major_slice(dy, batch, self.out),
                MatRef::from_row_major_slice(&p[self.w.clone()], self.out, self.inp),
                T::one(),
                Par::Seq,
            );
        }
    }
}
