//! Rolling out a copy of the policy on M environments.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::Result;
use crate::agent::{AcCache, ActorCritic};
use crate::env::VecEnv;
use crate::envs::EnvConfig;
use crate::rl::Rollout;

/// Runs a copy of the policy on M environments and records rollouts.
#[derive(Debug)]
pub struct Collector {
    venv: VecEnv,
    rng: ChaCha8Rng,
    cache: AcCache<f32>,
    actions: Vec<u32>,
    /// The same actions as `usize`, reused so an env step allocates nothing.
    step_actions: Vec<usize>,
    logp: Vec<f32>,
}

impl Collector {
    /// `problem_seed` fixes the MDP (e.g. Deep Sea's action mapping) and
    /// must be the run's seed, so every actor of a run plays the same
    /// problem; `stream_seed` fixes this collector's episodes and actions.
    pub fn new(env: &EnvConfig, num_envs: usize, problem_seed: u64, stream_seed: u64) -> Result<Self> {
        let envs = env.make_many(num_envs, problem_seed)?;
        Ok(Self {
            venv: VecEnv::new(envs, stream_seed),
            rng: ChaCha8Rng::seed_from_u64(stream_seed ^ 0x5eed_ac70),
            cache: AcCache::default(),
            actions: Vec::new(),
            step_actions: Vec::new(),
            logp: Vec::new(),
        })
    }

    /// The environments and the action RNG: what a synchronous actor sends
    /// with each trajectory, so a resumed run continues its episode streams.
    pub fn save_state(&self) -> Vec<u8> {
        crate::env::snapshot(&(self.venv.save_state(), &self.rng))
    }

    pub fn load_state(&mut self, bytes: &[u8]) -> Result<()> {
        let (venv, rng): (Vec<u8>, ChaCha8Rng) = crate::env::restore(bytes)?;
        self.venv.load_state(&venv)?;
        self.rng = rng;
        Ok(())
    }

    /// Fills `out` with `len` steps of every environment under `agent`.
    pub fn collect(&mut self, agent: &ActorCritic, len: usize, out: &mut Rollout) -> Result<()> {
        let m = self.venv.num_envs();
        *out = Rollout { num_envs: m, len, obs_dim: self.venv.obs_dim(), ..std::mem::take(out) };
        out.clear();
        // Filled by the intrinsic module once one is configured.
        out.intrinsic.resize(m * len, 0.0);
        for t in 0..len {
            out.obs.extend_from_slice(self.venv.obs());
            let masks = self.venv.masks();
            agent.act(self.venv.obs(), masks, m, &mut self.rng, &mut self.cache, &mut self.actions, &mut self.logp);
            out.masks.extend_from_slice(masks.unwrap_or_default());
            out.actions.extend_from_slice(&self.actions);
            out.behaviour_logp.extend_from_slice(&self.logp);
            self.step_actions.clear();
            self.step_actions.extend(self.actions.iter().map(|&a| a as usize));
            let s = self.venv.step(&self.step_actions)?;
            out.rewards.extend_from_slice(&s.rewards);
            out.terminated.extend_from_slice(&s.terminated);
            out.truncated.extend_from_slice(&s.truncated);
            out.final_obs.extend(s.final_obs.iter().map(|(i, o)| (t * m + i, o.clone())));
            out.episodes.extend_from_slice(&s.finished);
        }
        out.bootstrap_obs.extend_from_slice(self.venv.obs());
        Ok(())
    }
}
