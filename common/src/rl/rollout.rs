use crate::env::EpisodeStats;

/// T steps of M environments, as collected by a behaviour policy.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Rollout {
    pub num_envs: usize,
    pub len: usize,
    pub obs_dim: usize,
    /// `T × M × obs_dim`: the observation each action was taken in.
    pub obs: Vec<f32>,
    pub actions: Vec<u32>,
    pub rewards: Vec<f32>,
    /// The behaviour policy's log-probability of each action.
    pub behaviour_logp: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// Final observation of each truncated step, by flat index: a time-limit
    /// cut bootstraps from here, not from the next episode's first state.
    pub truncated_obs: Vec<(usize, Vec<f32>)>,
    /// `M × obs_dim`: the observation after the last step.
    pub bootstrap_obs: Vec<f32>,
    /// Episodes that finished during the rollout.
    pub episodes: Vec<EpisodeStats>,
}

impl Rollout {
    pub fn new(num_envs: usize, len: usize, obs_dim: usize) -> Self {
        Self { num_envs, len, obs_dim, ..Default::default() }
    }

    pub fn clear(&mut self) {
        self.obs.clear();
        self.actions.clear();
        self.rewards.clear();
        self.behaviour_logp.clear();
        self.terminated.clear();
        self.truncated.clear();
        self.truncated_obs.clear();
        self.bootstrap_obs.clear();
        self.episodes.clear();
    }

    /// Number of transitions, `T × M`.
    pub fn steps(&self) -> usize {
        self.num_envs * self.len
    }
}
