//! Policies that act on an environment, and the one loop that plays them:
//! every evaluation, render and end-of-run report runs through [`play`].

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Env, Step};
use crate::Result;

/// A policy. A planner or a baseline may read the environment's whole
/// state; a trained policy reads only `obs`, the last observation.
pub trait Policy<E: ?Sized>: Send {
    fn name(&self) -> &'static str;
    /// Called after every reset of the environment.
    fn reset(&mut self, _env: &E) {}
    /// The next action; an error where the policy itself fails (an integer
    /// program), never a silent default.
    fn act(&mut self, env: &E, obs: &[f32]) -> Result<usize>;
}

/// What [`play`] shows its caller.
#[derive(Debug)]
pub enum Event<'a, E: ?Sized> {
    /// An episode has been reset.
    Begin(&'a E),
    /// `action`, taken at `obs`, led to `next` (the episode's last observation where it ended).
    Step { env: &'a E, action: usize, step: Step, obs: &'a [f32], next: &'a [f32] },
    /// The episode has ended.
    End(&'a E),
}

/// Plays `episodes` episodes of `env` with `policy`, the i-th seeded
/// `seed + i`, showing `see` each one's start, steps and end.
pub fn play<E: Env + ?Sized>(
    env: &mut E,
    policy: &mut dyn Policy<E>,
    episodes: usize,
    seed: u64,
    mut see: impl FnMut(Event<'_, E>),
) -> Result<()> {
    let mut obs = vec![0.0; env.observation_space().dim()];
    let mut prev = obs.clone();
    for i in 0..episodes {
        env.reset(Some(seed + i as u64), &mut obs);
        policy.reset(env);
        see(Event::Begin(env));
        loop {
            prev.copy_from_slice(&obs);
            let action = policy.act(env, &prev)?;
            let step = env.step(action, &mut obs);
            see(Event::Step { env, action, step, obs: &prev, next: &obs });
            if step.terminated || step.truncated {
                break;
            }
        }
        see(Event::End(env));
    }
    Ok(())
}

/// Uniformly random actions among those the environment's mask allows
/// (all of them where it has none): the learned agents' starting point.
#[derive(Debug)]
pub struct RandomPolicy {
    name: &'static str,
    rng: ChaCha8Rng,
    mask: Vec<bool>,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> Self {
        Self::named("random", seed)
    }

    /// The same policy under another name (the threat field's `random_walk`).
    pub fn named(name: &'static str, seed: u64) -> Self {
        Self { name, rng: ChaCha8Rng::seed_from_u64(seed), mask: Vec::new() }
    }
}

impl<E: Env + ?Sized> Policy<E> for RandomPolicy {
    fn name(&self) -> &'static str {
        self.name
    }

    fn act(&mut self, env: &E, _obs: &[f32]) -> Result<usize> {
        let n = env.action_space().dim();
        self.mask.clear();
        self.mask.resize(n, true);
        if env.masks_actions() {
            env.action_mask(&mut self.mask);
        }
        let allowed = self.mask.iter().filter(|&&m| m).count();
        let pick = self.rng.random_range(0..allowed.max(1));
        Ok(self.mask.iter().enumerate().filter(|(_, m)| **m).nth(pick).map_or(0, |(a, _)| a))
    }
}
