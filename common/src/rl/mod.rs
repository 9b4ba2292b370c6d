//! Reinforcement-learning maths: rollout storage, returns, GAE, V-trace and
//! the actor–critic loss. Everything is time-major: index `t * M + i` is
//! step `t` of environment `i`.

mod loss;
mod returns;
mod rollout;
mod vtrace;

pub use loss::{EntropyFloor, LossConfig, LossStats, actor_critic_loss, uniform_cross_entropy, value_loss};
pub use returns::{discounted_returns, gae};
pub use rollout::Rollout;
pub use vtrace::{VtraceConfig, VtraceOut, vtrace};
