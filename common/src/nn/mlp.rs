use rand::Rng;
use serde::{Deserialize, Serialize};

use super::{Activation, Linear, Params, orthogonal};
use crate::num::Real;

/// A multilayer perceptron: `Linear → act → … → Linear → output act`.
///
/// The struct holds only shapes and offsets; values and gradients live in the
/// owning model's [`Params`], so several MLPs can share one flat vector.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Mlp {
    layers: Vec<Linear>,
    pub(super) hidden: Activation,
    pub(super) output: Activation,
}

/// Scratch space for one forward/backward pass. Reused across calls so the
/// hot path allocates only when the batch grows.
#[derive(Clone, Debug, Default)]
pub struct MlpCache<T> {
    batch: usize,
    /// `acts[0]` is the input, `acts[l + 1]` the output of layer `l`.
    acts: Vec<Vec<T>>,
    delta: Vec<T>,
    delta_prev: Vec<T>,
}

impl Mlp {
    /// `sizes = [in, hidden…, out]`; tensors are named `{prefix}.{l}.weight|bias`.
    pub fn new<T: Real>(
        params: &mut Params<T>,
        prefix: &str,
        sizes: &[usize],
        hidden: Activation,
        output: Activation,
    ) -> Self {
        assert!(sizes.len() >= 2, "an MLP needs at least input and output sizes");
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(l, w)| Linear::new(params, &format!("{prefix}.{l}"), w[0], w[1]))
            .collect();
        Self { layers, hidden, output }
    }

    pub fn input_dim(&self) -> usize {
        self.layers[0].inp
    }

    pub fn output_dim(&self) -> usize {
        self.layers[self.layers.len() - 1].out
    }

    pub fn layers(&self) -> &[Linear] {
        &self.layers
    }

    /// Orthogonal weights (gain of the following activation; `out_gain` for
    /// the last layer), zero biases: CleanRL's `layer_init`.
    pub fn init<T: Real, R: Rng + ?Sized>(&self, params: &mut Params<T>, rng: &mut R, out_gain: f64) {
        let n = self.layers.len();
        for (l, layer) in self.layers.iter().enumerate() {
            let gain = if l + 1 == n { out_gain } else { self.hidden.gain() };
            let w = orthogonal(rng, layer.out, layer.inp, gain);
            params.values[layer.weight_range()].iter_mut().zip(w).for_each(|(p, v)| *p = T::c(v));
            params.values[layer.bias_range()].fill(T::zero());
        }
    }

    /// Runs the net on `batch` rows of `x` and returns the output rows. The
    /// cache keeps what [`Mlp::backward`] needs.
    pub fn forward<'c, T: Real>(&self, p: &[T], x: &[T], batch: usize, cache: &'c mut MlpCache<T>) -> &'c [T] {
        assert_eq!(x.len(), batch * self.input_dim(), "MLP input size");
        cache.batch = batch;
        cache.acts.resize_with(self.layers.len() + 1, Vec::new);
        cache.acts[0].clear();
        cache.acts[0].extend_from_slice(x);
        let n = self.layers.len();
        for (l, layer) in self.layers.iter().enumerate() {
            let (done, rest) = cache.acts.split_at_mut(l + 1);
            let y = &mut rest[0];
            y.resize(batch * layer.out, T::zero());
            layer.forward(p, &done[l], batch, y);
            let act = if l + 1 == n { self.output } else { self.hidden };
            act.apply(y);
        }
        &cache.acts[n]
    }

    /// Backprop of `dy` (gradient w.r.t. the last forward's output):
    /// accumulates parameter gradients into `g` and, if `dx` is given, writes
    /// the gradient w.r.t. the input there.
    pub fn backward<T: Real>(&self, p: &[T], g: &mut [T], cache: &mut MlpCache<T>, dy: &[T], mut dx: Option<&mut [T]>) {
        let batch = cache.batch;
        let n = self.layers.len();
        assert_eq!(dy.len(), batch * self.output_dim(), "MLP output-gradient size");
        cache.delta.clear();
        cache.delta.extend_from_slice(dy);
        for l in (0..n).rev() {
            let layer = &self.layers[l];
            let act = if l + 1 == n { self.output } else { self.hidden };
            act.backward(&cache.acts[l + 1], &mut cache.delta);
            let input = &cache.acts[l];
            if l > 0 {
                cache.delta_prev.resize(batch * layer.inp, T::zero());
                layer.backward(p, g, input, &cache.delta, batch, Some(&mut cache.delta_prev));
                std::mem::swap(&mut cache.delta, &mut cache.delta_prev);
            } else {
                layer.backward(p, g, input, &cache.delta, batch, dx.as_deref_mut());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A scalar loss of the output with a known gradient: L = Σ c ⊙ y + ½ Σ y².
    fn loss(y: &[f64], c: &[f64]) -> (f64, Vec<f64>) {
        let l = y.iter().zip(c).map(|(y, c)| c * y + 0.5 * y * y).sum();
        let dy = y.iter().zip(c).map(|(y, c)| c + y).collect();
        (l, dy)
    }

    fn check_mlp(hidden: Activation, output: Activation) {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut params = Params::<f64>::new();
        let mlp = Mlp::new(&mut params, "net", &[5, 7, 6, 3], hidden, output);
        mlp.init(&mut params, &mut rng, 1.0);
        // Non-zero biases so the check also covers them.
        for v in params.values.iter_mut() {
            *v += 0.1 * rng.random_range(-1.0..1.0);
        }
        let batch = 4;
        let x: Vec<f64> = (0..batch * 5).map(|_| rng.random_range(-1.0..1.0)).collect();
        let c: Vec<f64> = (0..batch * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut cache = MlpCache::default();
        let y = mlp.forward(&params.values, &x, batch, &mut cache).to_vec();
        let (_, dy) = loss(&y, &c);
        params.zero_grad();
        let mut dx = vec![0.0; x.len()];
        let mut grads = std::mem::take(&mut params.grads);
        mlp.backward(&params.values, &mut grads, &mut cache, &dy, Some(&mut dx));

        let eps = 1e-6;
        let f = |p: &[f64], x: &[f64]| {
            let mut cache = MlpCache::default();
            loss(mlp.forward(p, x, batch, &mut cache), &c).0
        };
        for i in 0..params.values.len() {
            let mut p = params.values.clone();
            p[i] += eps;
            let up = f(&p, &x);
            p[i] -= 2.0 * eps;
            let dn = f(&p, &x);
            let fd = (up - dn) / (2.0 * eps);
            assert!((fd - grads[i]).abs() < 1e-6 * (1.0 + fd.abs()), "param {i}: fd {fd} vs bp {}", grads[i]);
        }
        for i in 0..x.len() {
            let mut xx = x.clone();
            xx[i] += eps;
            let up = f(&params.values, &xx);
            xx[i] -= 2.0 * eps;
            let dn = f(&params.values, &xx);
            let fd = (up - dn) / (2.0 * eps);
            assert!((fd - dx[i]).abs() < 1e-6 * (1.0 + fd.abs()), "input {i}: fd {fd} vs bp {}", dx[i]);
        }
    }

    #[test]
    fn mlp_gradients_match_finite_differences() {
        check_mlp(Activation::Tanh, Activation::Identity);
        check_mlp(Activation::Relu, Activation::Identity);
        check_mlp(Activation::Relu, Activation::Tanh);
    }

    #[test]
    fn linear_forward_matches_naive_product() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut params = Params::<f64>::new();
        let lin = Linear::new(&mut params, "l", 3, 2);
        for v in params.values.iter_mut() {
            *v = rng.random_range(-1.0..1.0);
        }
        let x: Vec<f64> = (0..6).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut y = vec![0.0; 4];
        lin.forward(&params.values, &x, 2, &mut y);
        let (w, b) = (&params.values[lin.weight_range()], &params.values[lin.bias_range()]);
        for r in 0..2 {
            for o in 0..2 {
                let want = b[o] + (0..3).map(|i| x[r * 3 + i] * w[o * 3 + i]).sum::<f64>();
                assert!((y[r * 2 + o] - want).abs() < 1e-12);
            }
        }
    }
}
