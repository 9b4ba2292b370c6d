//! Shared library of the IMSM project: numerics, neural nets, distributions,
//! RL maths, environments, and (later) intrinsic modules and the wire protocol.
//!
//! Lower modules (`num`, `nn`, `distributions`, `env`) import none of the upper ones
//! (`rl`, `agent`, `train`), so each layer can be read and tested on its own.

pub mod agent;
pub mod checkpoint;
#[cfg(feature = "cli")]
pub mod cli;
pub mod distributions;
pub mod env;
pub mod envs;
pub mod error;
pub mod intrinsic;
pub mod metrics;
pub mod nn;
pub mod num;
pub mod rl;
pub mod train;
pub mod transport;
pub mod wire;

pub use error::{Error, Result};
/// The power-systems library, a crate of its own (`imsm-grid`); re-exported so that
/// `imsm_common::grid` names it.
pub use imsm_grid as grid;
