//! Actor–critic with V-trace, top to bottom: the run's config ([`config`]), collecting rollouts
//! ([`collector`]), the update step ([`learner`]), and the single-process loop that joins them
//! ([`local`]), and the update record both trainers write ([`record`]).
//!
//! The distributed learner calls the same [`Learner::update`] on trajectories that arrive from
//! actors; the actors run [`Collector`].

pub mod collector;
pub mod config;
pub mod learner;
pub mod local;
pub mod record;

pub use collector::Collector;
pub use config::{DistributedConfig, EnvDims, TrainConfig, env_dims};
pub use learner::{Learner, UpdateStats};
pub use local::{RecentEpisodes, TrainSummary, train, train_learner};
pub use record::RunClock;

#[cfg(test)]
mod tests;
