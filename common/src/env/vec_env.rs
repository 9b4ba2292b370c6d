use serde::{Deserialize, Serialize};

use super::{Env, Space};

/// Return, length and success of one finished episode, and the scenario
/// draws its reset discarded ([`Env::episode_redraws`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    pub ret: f64,
    pub len: u32,
    pub success: bool,
    pub redraws: u32,
}

/// Per-environment outcome of one vectorised step.
#[derive(Clone, Debug, Default)]
pub struct VecStep {
    pub rewards: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// For each environment whose episode ended on this step, its final
    /// observation (the buffer already holds the next episode's first one).
    pub final_obs: Vec<(usize, Vec<f32>)>,
    pub finished: Vec<EpisodeStats>,
}

/// M environments stepped in lockstep with automatic reset.
///
/// Environment `i` is seeded with `seed + i`, so one seed fixes all of them.
pub struct VecEnv {
    envs: Vec<Box<dyn Env>>,
    obs_dim: usize,
    obs: Vec<f32>,
    /// `num_envs × actions`, each environment's [`Env::action_mask`] for
    /// its present observation; empty when the environments do not mask.
    masks: Vec<bool>,
    ep_ret: Vec<f64>,
    ep_len: Vec<u32>,
    step: VecStep,
}

impl std::fmt::Debug for VecEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VecEnv").field("num_envs", &self.envs.len()).field("obs_dim", &self.obs_dim).finish()
    }
}

impl VecEnv {
    pub fn new(mut envs: Vec<Box<dyn Env>>, seed: u64) -> Self {
        assert!(!envs.is_empty(), "VecEnv needs at least one environment");
        let obs_dim = envs[0].observation_space().dim();
        let mut obs = vec![0.0; envs.len() * obs_dim];
        for (i, (env, o)) in envs.iter_mut().zip(obs.chunks_exact_mut(obs_dim)).enumerate() {
            env.reset(Some(seed.wrapping_add(i as u64)), o);
        }
        let m = envs.len();
        let masks = if envs[0].masks_actions() { vec![true; m * envs[0].action_space().dim()] } else { Vec::new() };
        let mut v =
            Self { envs, obs_dim, obs, masks, ep_ret: vec![0.0; m], ep_len: vec![0; m], step: VecStep::default() };
        (0..m).for_each(|i| v.refresh_mask(i));
        v
    }

    /// Environment `i`'s mask, read again after its state changed.
    fn refresh_mask(&mut self, i: usize) {
        if !self.masks.is_empty() {
            let a = self.masks.len() / self.envs.len();
            self.envs[i].action_mask(&mut self.masks[i * a..(i + 1) * a]);
        }
    }

    /// Each environment's valid actions for its present observation,
    /// `num_envs × actions` row-major, if the environments mask actions.
    pub fn masks(&self) -> Option<&[bool]> {
        (!self.masks.is_empty()).then_some(&self.masks[..])
    }

    pub fn num_envs(&self) -> usize {
        self.envs.len()
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn action_space(&self) -> Space {
        self.envs[0].action_space()
    }

    pub fn env(&self, i: usize) -> &dyn Env {
        self.envs[i].as_ref()
    }

    /// Current observations, `num_envs × obs_dim`, row-major.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// Steps every environment; ended episodes are reset at once. An action
    /// outside the action space is an error, before any environment moves:
    /// an environment never reinterprets one (as `finish`, say).
    pub fn step(&mut self, actions: &[usize]) -> crate::Result<&VecStep> {
        if actions.len() != self.envs.len() {
            return Err(crate::Error::shape("VecEnv::step actions", self.envs.len(), actions.len()));
        }
        if let Space::Discrete(n) = self.envs[0].action_space()
            && let Some((i, &a)) = actions.iter().enumerate().find(|&(_, &a)| a >= n)
        {
            return Err(crate::Error::config(
                "action",
                format!("environment {i}: action {a} is not below the action count {n}"),
            ));
        }
        let s = &mut self.step;
        s.rewards.clear();
        s.terminated.clear();
        s.truncated.clear();
        s.final_obs.clear();
        s.finished.clear();
        for (i, (env, o)) in self.envs.iter_mut().zip(self.obs.chunks_exact_mut(self.obs_dim)).enumerate() {
            let r = env.step(actions[i], o);
            self.ep_ret[i] += r.reward as f64;
            self.ep_len[i] += 1;
            s.rewards.push(r.reward);
            s.terminated.push(r.terminated);
            s.truncated.push(r.truncated);
            if r.terminated || r.truncated {
                s.final_obs.push((i, o.to_vec()));
                s.finished.push(EpisodeStats {
                    ret: self.ep_ret[i],
                    len: self.ep_len[i],
                    success: env.success(),
                    redraws: env.episode_redraws(),
                });
                self.ep_ret[i] = 0.0;
                self.ep_len[i] = 0;
                env.reset(None, o);
            }
        }
        (0..self.envs.len()).for_each(|i| self.refresh_mask(i));
        Ok(&self.step)
    }

    /// The state of every environment and of the running episode statistics.
    pub fn save_state(&self) -> Vec<u8> {
        let envs: Vec<Vec<u8>> = self.envs.iter().map(|e| e.save_state()).collect();
        super::snapshot(&(envs, &self.obs, &self.ep_ret, &self.ep_len))
    }

    pub fn load_state(&mut self, bytes: &[u8]) -> crate::Result<()> {
        let (envs, obs, ep_ret, ep_len): (Vec<Vec<u8>>, Vec<f32>, Vec<f64>, Vec<u32>) = super::restore(bytes)?;
        if envs.len() != self.envs.len() || obs.len() != self.obs.len() {
            return Err(crate::Error::State(format!(
                "state of {} environments for {} (observations {} for {})",
                envs.len(),
                self.envs.len(),
                obs.len(),
                self.obs.len()
            )));
        }
        for (env, b) in self.envs.iter_mut().zip(&envs) {
            env.load_state(b)?;
        }
        (self.obs, self.ep_ret, self.ep_len) = (obs, ep_ret, ep_len);
        (0..self.envs.len()).for_each(|i| self.refresh_mask(i));
        Ok(())
    }
}
