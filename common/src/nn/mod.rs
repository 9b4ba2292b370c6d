//! Neural-net building blocks on faer: parameters in one flat vector per
//! model, dense layers, activations, MLPs with hand-written backprop, Adam.
//!
//! Activations are row-major `batch × features` slices; a layer's weight is a
//! row-major `out × in` matrix, as in PyTorch, so `y = x Wᵀ + b`.

mod activation;
mod adam;
mod init;
mod linear;
mod mlp;
mod params;
mod slots;
mod spec;

pub use activation::Activation;
pub use adam::{Adam, AdamConfig, AdamStats};
pub use init::orthogonal;
pub use linear::Linear;
pub use mlp::{Mlp, MlpCache};
pub use params::{Blob, Layout, Params, TensorInfo};
pub use slots::{SlotCache, SlotNet, SlotShape};
pub use spec::{MlpSpec, NetSpec};
