use serde::{Deserialize, Serialize};

use crate::num::Real;

/// Element-wise nonlinearity. Its derivative is written in terms of the
/// output `y`, so backprop needs to keep only post-activation values.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Activation {
    #[default]
    Relu,
    Tanh,
    Identity,
}

impl Activation {
    pub fn apply<T: Real>(self, y: &mut [T]) {
        match self {
            Activation::Relu => y.iter_mut().for_each(|v| *v = v.max(T::zero())),
            Activation::Tanh => y.iter_mut().for_each(|v| *v = v.tanh()),
            Activation::Identity => {}
        }
    }

    /// `dy ← dy ⊙ f'(x)`, given `y = f(x)`.
    pub fn backward<T: Real>(self, y: &[T], dy: &mut [T]) {
        match self {
            // A select, not a branch, so the loop vectorises.
            Activation::Relu => {
                dy.iter_mut().zip(y).for_each(|(d, &v)| *d = if v > T::zero() { *d } else { T::zero() })
            }
            Activation::Tanh => dy.iter_mut().zip(y).for_each(|(d, &v)| *d *= T::one() - v * v),
            Activation::Identity => {}
        }
    }

    /// The gain CleanRL and PyTorch use for orthogonal init before this activation.
    pub fn gain(self) -> f64 {
        match self {
            Activation::Relu => 2f64.sqrt(),
            Activation::Tanh => 5.0 / 3.0,
            Activation::Identity => 1.0,
        }
    }
}
