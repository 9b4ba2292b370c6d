//! Probability distributions with the gradients the losses need, written out
//! analytically (no autodiff) and checked against finite differences.

mod categorical;
mod gaussian;

pub use categorical::Categorical;
pub use gaussian::DiagGaussian;
