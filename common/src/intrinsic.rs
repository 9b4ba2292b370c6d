//! Intrinsic rewards, computed where the data is collected (on the actor)
//! and carried in the trajectory, so every actor scores its own transitions
//! with its copy of the module.
//!
//! Only the no-op module exists so far; IMSM, ICM, RND and LBS implement the
//! same trait in their own modules when the intrinsic-modules issue lands.

use crate::rl::Rollout;

/// A source of intrinsic reward for transitions (o, a, o').
pub trait IntrinsicModule: Send {
    /// The name used in configs and as the module's weights-blob name.
    fn name(&self) -> &'static str;
    /// One intrinsic reward per transition of `rollout` (time-major), into `out`.
    fn rewards(&mut self, rollout: &Rollout, out: &mut [f32]);
}

/// No intrinsic reward.
#[derive(Clone, Copy, Debug, Default)]
pub struct NoIntrinsic;

impl IntrinsicModule for NoIntrinsic {
    fn name(&self) -> &'static str {
        "none"
    }

    fn rewards(&mut self, _rollout: &Rollout, out: &mut [f32]) {
        out.fill(0.0);
    }
}

/// Fills `rollout.intrinsic` from `module`.
pub fn score(module: &mut dyn IntrinsicModule, rollout: &mut Rollout) {
    let mut out = std::mem::take(&mut rollout.intrinsic);
    out.resize(rollout.steps(), 0.0);
    module.rewards(rollout, &mut out);
    rollout.intrinsic = out;
}
