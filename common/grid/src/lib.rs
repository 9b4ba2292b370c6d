//! `imsm-grid`: power networks, read from the files power engineers use, and their physics.
//! It knows nothing of reinforcement learning; `imsm-common`'s power environment is built on it.
//!
//! MATPOWER input and transmission physics:
//! - [`matpower`]: MATPOWER case format v2; [`matpower::ybus`], its bus admittance
//!   matrix; [`matpower::pf`], its Newton–Raphson power flow.
//!
//! OpenDSS input and the distribution feeder:
//! - [`dss`]: the OpenDSS language: the script and its redirects, property values, and the
//!   property order of each class.
//! - [`feeder`]: the three-phase feeder model a script builds, and its power flow. Inside it:
//!   the build, the loads, the solve and its controls ([`feeder::control`]), transformers
//!   ([`feeder::transformer`]), line impedances from conductor positions
//!   ([`feeder::geometry`]), and the flow's real Jacobian and 2×2-block sparse LU (private).
//! - [`profile`]: load and PV profiles, a multiplier per time step (OpenDSS `LoadShape`s).
//!
//! Topology and sensing:
//! - [`network`]: buses by index, in-service links as adjacency, zero-injection buses
//!   ([`Network`]), and graph algorithms on them (a region grown breadth-first, the links on cycles).
//! - [`measure`]: the one measurement model: PMU and SCADA readings with seeded noise and outliers.
//! - [`observe`]: topological and numerical observability under PMU and zero-injection rules.
//! - [`place`]: the minimum PMU placement, exact, by integer programming.
//! - [`kron`]: Kron reduction of a feeder to the nodes it keeps.
//!
//! [`case`]: one facade over both: a [`case::PowerCase`] offers the network, its loads, the
//! measurement model, the Kron reduction and the solves, without reaching into either model.
//!
//! [`Error`] is the crate's one error type. Small dense complex helpers are in `linalg` (private).

mod error;
pub use error::{Error, Result};

pub mod case;
pub mod dss;
pub mod feeder;
pub mod kron;
mod linalg;
pub mod matpower;
pub mod measure;
pub mod network;
pub mod observe;
pub mod place;
pub mod profile;

pub use network::Network;
