use serde::{Deserialize, Serialize};

use crate::env::EpisodeStats;

/// T steps of M environments, as collected by a behaviour policy. This is
/// also the body of the trajectory message, so [`Rollout::validate`] is the
/// check every trajectory from the network goes through.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Rollout {
    pub num_envs: usize,
    pub len: usize,
    pub obs_dim: usize,
    /// `T × M × obs_dim`: the observation each action was taken in.
    pub obs: Vec<f32>,
    pub actions: Vec<u32>,
    /// `T × M × A`: which actions were valid in each observation
    /// ([`crate::env::Env::action_mask`]); empty where the environment
    /// does not mask.
    pub masks: Vec<bool>,
    /// Extrinsic rewards.
    pub rewards: Vec<f32>,
    /// Intrinsic rewards, computed on the actor, already scaled.
    pub intrinsic: Vec<f32>,
    /// The behaviour policy's log-probability of each action.
    pub behaviour_logp: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    /// The final observation of each step that ended its episode, by flat
    /// index, ascending (`obs` already holds the next episode's first): a
    /// time-limit cut bootstraps its value from here, not from the next
    /// episode's start, and the intrinsic modules score the episode's last
    /// transition against it.
    pub final_obs: Vec<(usize, Vec<f32>)>,
    /// `M × obs_dim`: the observation after the last step.
    pub bootstrap_obs: Vec<f32>,
    /// Episodes that finished during the rollout.
    pub episodes: Vec<EpisodeStats>,
}

impl Rollout {
    pub fn clear(&mut self) {
        self.obs.clear();
        self.actions.clear();
        self.masks.clear();
        self.rewards.clear();
        self.intrinsic.clear();
        self.behaviour_logp.clear();
        self.terminated.clear();
        self.truncated.clear();
        self.final_obs.clear();
        self.bootstrap_obs.clear();
        self.episodes.clear();
    }

    /// Number of transitions, `T × M`.
    pub fn steps(&self) -> usize {
        self.num_envs * self.len
    }

    /// The actions a mask row covers (0 without masks); [`Rollout::validate`]
    /// checks that the masks divide into whole rows.
    pub fn mask_width(&self) -> usize {
        self.masks.len().checked_div(self.steps()).unwrap_or(0)
    }

    /// All masks, if the rollout has them.
    pub fn masks(&self) -> Option<&[bool]> {
        (!self.masks.is_empty()).then_some(&self.masks[..])
    }

    /// Checks that every buffer has the size the header claims and that every
    /// number is finite. Returns a description of the first problem.
    pub fn validate(&self) -> Result<(), String> {
        let (m, d) = (self.num_envs, self.obs_dim);
        // Header fields come off the network: no arithmetic on them may overflow.
        let n = m.checked_mul(self.len).ok_or("T × M overflows")?;
        if n == 0 || d == 0 {
            return Err(format!("empty rollout: T={} M={m} obs_dim={d}", self.len));
        }
        let sizes = [
            ("obs", self.obs.len(), n.checked_mul(d)),
            ("actions", self.actions.len(), Some(n)),
            ("rewards", self.rewards.len(), Some(n)),
            ("intrinsic", self.intrinsic.len(), Some(n)),
            ("behaviour_logp", self.behaviour_logp.len(), Some(n)),
            ("terminated", self.terminated.len(), Some(n)),
            ("truncated", self.truncated.len(), Some(n)),
            ("bootstrap_obs", self.bootstrap_obs.len(), m.checked_mul(d)),
        ];
        for (name, got, want) in sizes {
            if Some(got) != want {
                return Err(format!("{name} has {got} values, expected {want:?}"));
            }
        }
        // A mask row per step, each allowing something, and the action taken
        // among what it allows: a behaviour policy never draws a masked one.
        if !self.masks.is_empty() {
            if !self.masks.len().is_multiple_of(n) {
                return Err(format!("masks has {} values, not a whole row for each of {n} steps", self.masks.len()));
            }
            let a = self.masks.len() / n;
            for (k, row) in self.masks.chunks_exact(a).enumerate() {
                if !row.contains(&true) {
                    return Err(format!("mask row {k} allows no action"));
                }
                if !row.get(self.actions[k] as usize).is_some_and(|&ok| ok) {
                    return Err(format!("action {} at step {k} is masked", self.actions[k]));
                }
            }
        }
        // One per ended step, strictly increasing: a duplicate entry would
        // bootstrap its step twice.
        let mut last = None;
        for (k, o) in &self.final_obs {
            if *k >= n || !(self.terminated[*k] || self.truncated[*k]) || o.len() != d || last.is_some_and(|l| l >= *k)
            {
                return Err(format!("final_obs entry {k} does not match an ended step, or repeats"));
            }
            last = Some(*k);
        }
        let ended = self.terminated.iter().zip(&self.truncated).filter(|(a, b)| **a || **b).count();
        if self.final_obs.len() != ended {
            return Err(format!("{ended} steps ended an episode, but final_obs holds {}", self.final_obs.len()));
        }
        let finite = |name: &str, v: &[f32]| match v.iter().position(|x| !x.is_finite()) {
            Some(i) => Err(format!("{name}[{i}] is not finite")),
            None => Ok(()),
        };
        finite("obs", &self.obs)?;
        finite("rewards", &self.rewards)?;
        finite("intrinsic", &self.intrinsic)?;
        finite("bootstrap_obs", &self.bootstrap_obs)?;
        self.final_obs.iter().try_for_each(|(_, o)| finite("final_obs", o))?;
        // A log-probability is ≤ 0; anything else is a corrupt or foreign message.
        if let Some(i) = self.behaviour_logp.iter().position(|x| !(x.is_finite() && *x <= 0.0)) {
            return Err(format!("behaviour_logp[{i}] = {} is not a log-probability", self.behaviour_logp[i]));
        }
        if self.episodes.iter().any(|e| !e.ret.is_finite()) {
            return Err("an episode return is not finite".into());
        }
        Ok(())
    }

    /// The first value whose magnitude exceeds its bound, if any: finite
    /// values large enough to overflow the learner's f32 arithmetic.
    pub fn check_magnitudes(&self, max_obs: f32, max_reward: f32, max_intrinsic: f32) -> Result<(), String> {
        let over = |name: &str, v: &[f32], max: f32| match v.iter().position(|x| x.abs() > max) {
            Some(i) => Err(format!("|{name}[{i}]| = {:e} exceeds {max:e}", v[i].abs())),
            None => Ok(()),
        };
        over("obs", &self.obs, max_obs)?;
        over("bootstrap_obs", &self.bootstrap_obs, max_obs)?;
        self.final_obs.iter().try_for_each(|(_, o)| over("final_obs", o, max_obs))?;
        over("rewards", &self.rewards, max_reward)?;
        over("intrinsic", &self.intrinsic, max_intrinsic)
    }

    /// Joins rollouts of the same length side by side (their environments
    /// concatenated), keeping the time-major layout.
    pub fn concat_envs(parts: &[&Rollout]) -> Rollout {
        let first = parts.first().expect("at least one rollout");
        let (t, d) = (first.len, first.obs_dim);
        assert!(parts.iter().all(|p| p.len == t && p.obs_dim == d), "rollouts must agree in T and obs_dim");
        let w = first.mask_width();
        assert!(parts.iter().all(|p| p.mask_width() == w), "rollouts must agree in their masks");
        let m: usize = parts.iter().map(|p| p.num_envs).sum();
        let mut out = Rollout { num_envs: m, len: t, obs_dim: d, ..Default::default() };
        for step in 0..t {
            for p in parts {
                let (a, b) = (step * p.num_envs, (step + 1) * p.num_envs);
                out.obs.extend_from_slice(&p.obs[a * d..b * d]);
                out.actions.extend_from_slice(&p.actions[a..b]);
                out.masks.extend_from_slice(&p.masks[a * w..b * w]);
                out.rewards.extend_from_slice(&p.rewards[a..b]);
                out.intrinsic.extend_from_slice(&p.intrinsic[a..b]);
                out.behaviour_logp.extend_from_slice(&p.behaviour_logp[a..b]);
                out.terminated.extend_from_slice(&p.terminated[a..b]);
                out.truncated.extend_from_slice(&p.truncated[a..b]);
            }
        }
        let mut offset = 0;
        for p in parts {
            for (k, o) in &p.final_obs {
                let (step, env) = (k / p.num_envs, k % p.num_envs);
                out.final_obs.push((step * m + offset + env, o.clone()));
            }
            out.bootstrap_obs.extend_from_slice(&p.bootstrap_obs);
            out.episodes.extend_from_slice(&p.episodes);
            offset += p.num_envs;
        }
        out.final_obs.sort_by_key(|e| e.0);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A rollout whose every value encodes (step, env), so placement is checkable.
    fn tagged(m: usize, t: usize, tag: f32) -> Rollout {
        let n = m * t;
        let idx = |k: usize| tag + (k / m) as f32 * 10.0 + (k % m) as f32;
        let mut truncated = vec![false; n];
        truncated[n - 1] = true;
        Rollout {
            num_envs: m,
            len: t,
            obs_dim: 1,
            obs: (0..n).map(idx).collect(),
            actions: (0..n as u32).collect(),
            masks: vec![],
            rewards: (0..n).map(idx).collect(),
            intrinsic: vec![0.0; n],
            behaviour_logp: vec![-0.5; n],
            terminated: vec![false; n],
            truncated,
            final_obs: vec![(n - 1, vec![tag])],
            bootstrap_obs: (0..m).map(|i| tag + 100.0 + i as f32).collect(),
            episodes: vec![],
        }
    }

    #[test]
    fn concat_interleaves_environments_per_step() {
        let (a, b) = (tagged(2, 3, 0.0), tagged(1, 3, 1000.0));
        assert!(a.validate().is_ok() && b.validate().is_ok());
        let c = Rollout::concat_envs(&[&a, &b]);
        assert!(c.validate().is_ok(), "{:?}", c.validate());
        assert_eq!(c.num_envs, 3);
        assert_eq!(c.rewards, vec![0.0, 1.0, 1000.0, 10.0, 11.0, 1010.0, 20.0, 21.0, 1020.0]);
        assert_eq!(c.bootstrap_obs, vec![100.0, 101.0, 1100.0]);
        assert_eq!(c.final_obs, vec![(7, vec![0.0]), (8, vec![1000.0])]);
        assert!(c.truncated[7] && c.truncated[8]);
    }

    #[test]
    fn validate_rejects_inconsistent_and_non_finite() {
        let good = tagged(2, 2, 0.0);
        let mut r = good.clone();
        r.rewards.pop();
        assert!(r.validate().unwrap_err().contains("rewards"));
        let mut r = good.clone();
        r.obs[1] = f32::NAN;
        assert!(r.validate().unwrap_err().contains("obs[1]"));
        let mut r = good.clone();
        r.behaviour_logp[0] = 0.5;
        assert!(r.validate().unwrap_err().contains("behaviour_logp"));
        let mut r = good.clone();
        r.final_obs[0].0 = 0;
        assert!(r.validate().is_err());
        let mut r = good.clone();
        r.final_obs.push(r.final_obs[0].clone());
        assert!(r.validate().unwrap_err().contains("repeats"), "a duplicate would bootstrap twice");
        let mut r = good.clone();
        r.terminated[0] = true;
        assert!(r.validate().unwrap_err().contains("final_obs holds 1"), "an ended step without its final observation");
        r.final_obs.insert(0, (0, vec![0.0]));
        assert!(r.validate().is_ok());
        let mut r = good.clone();
        r.obs[2] = 1e30;
        assert!(r.validate().is_ok() && r.check_magnitudes(1e6, 1e6, 1e6).unwrap_err().contains("obs[2]"));
        let mut r = good;
        r.num_envs = usize::MAX;
        assert!(r.validate().is_err());
    }

    /// Masks travel with their steps through `concat_envs`, and a mask that
    /// is not whole rows, allows nothing, or masks the action taken is refused.
    #[test]
    fn masks_are_checked_and_travel_with_their_steps() {
        let masked = |r: &mut Rollout, a: usize| {
            r.actions.iter_mut().for_each(|x| *x %= a as u32);
            r.masks = r.actions.iter().flat_map(|&x| (0..a).map(move |j| j == x as usize || j == a - 1)).collect();
        };
        let (mut x, mut y) = (tagged(2, 3, 0.0), tagged(1, 3, 1000.0));
        masked(&mut x, 4);
        masked(&mut y, 4);
        assert!(x.validate().is_ok() && y.validate().is_ok());
        let c = Rollout::concat_envs(&[&x, &y]);
        assert!(c.validate().is_ok(), "{:?}", c.validate());
        assert_eq!(c.mask_width(), 4);
        for (k, row) in c.masks.chunks_exact(4).enumerate() {
            assert!(row[c.actions[k] as usize] && row[3], "step {k}: the mask moved off its action");
        }
        let mut r = x.clone();
        r.masks.pop();
        assert!(r.validate().unwrap_err().contains("whole row"));
        let mut r = x.clone();
        r.masks[..4].fill(false);
        assert!(r.validate().unwrap_err().contains("allows no action"));
        let mut r = x.clone();
        r.actions[1] = 0;
        r.masks[4..8].copy_from_slice(&[false, true, false, true]);
        assert!(r.validate().unwrap_err().contains("is masked"));
        let mut r = x;
        r.actions[0] = 9;
        assert!(r.validate().unwrap_err().contains("is masked"), "an action past the mask's row");
    }
}
