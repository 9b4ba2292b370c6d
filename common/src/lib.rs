//! Shared library of the IMSM project: numerics, neural nets, distributions,
//! RL maths, environments, and (later) intrinsic modules and the wire protocol.
//!
//! Lower modules (`num`, `nn`, `dist`, `env`) import none of the upper ones
//! (`rl`, `agent`, `train`), so each layer can be read and tested on its own.

pub mod agent;
pub mod checkpoint;
#[cfg(feature = "cli")]
pub mod cli;
pub mod dist;
pub mod env;
pub mod envs;
pub mod error;
pub mod grid;
pub mod intrinsic;
pub mod metrics;
pub mod nn;
pub mod num;
pub mod rl;
pub mod train;
pub mod transport;
pub mod wire;

pub use error::{Error, Result};
