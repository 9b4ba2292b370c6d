//! Does the surprise carry information? A trained run's intrinsic module
//! scores the transitions of an evaluation: its mean on the steps that made
//! buses observable against its mean on the steps that changed nothing
//! observable. A surprise worth the name is larger on the first.

use std::collections::BTreeMap;

use super::Watched;
use crate::intrinsic::IntrinsicModule;
use crate::rl::Rollout;

/// Steps and their summed intrinsic reward.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Tally {
    pub steps: u64,
    pub sum: f64,
}

impl Tally {
    pub fn mean(&self) -> f64 {
        if self.steps > 0 { self.sum / self.steps as f64 } else { 0.0 }
    }
}

/// Feed it every step of an evaluation ([`super::evaluate_watched`]); it
/// scores each episode once it ends, as the actor does (the last step
/// against the episode's final observation).
pub struct SurpriseTally {
    module: Box<dyn IntrinsicModule>,
    episode: Rollout,
    out: Vec<f32>,
    /// Per step of the current episode: its verb, and Some(true) where it
    /// made buses observable and lost none, Some(false) where it changed
    /// nothing observable, None where it lost some.
    kinds: Vec<(&'static str, Option<bool>)>,
    /// Steps that made buses observable and left none dark that was not.
    pub restoring: Tally,
    /// Steps after which the same buses were observable as before.
    pub unchanged: Tally,
    /// The same two by verb.
    pub by_verb: BTreeMap<&'static str, [Tally; 2]>,
}

impl std::fmt::Debug for SurpriseTally {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SurpriseTally")
            .field("module", &self.module.name())
            .field("restoring", &self.restoring)
            .field("unchanged", &self.unchanged)
            .finish()
    }
}

impl SurpriseTally {
    pub fn new(module: Box<dyn IntrinsicModule>, obs_dim: usize) -> Self {
        let episode = Rollout { num_envs: 1, obs_dim, ..Rollout::default() };
        Self {
            module,
            episode,
            out: Vec::new(),
            kinds: Vec::new(),
            restoring: Tally::default(),
            unchanged: Tally::default(),
            by_verb: BTreeMap::new(),
        }
    }

    pub fn module(&self) -> &dyn IntrinsicModule {
        self.module.as_ref()
    }

    /// Restoring mean over unchanged mean (infinite where the second is 0).
    pub fn ratio(&self) -> f64 {
        self.restoring.mean() / self.unchanged.mean()
    }

    pub fn watch(&mut self, w: Watched<'_>) {
        let r = &mut self.episode;
        r.obs.extend_from_slice(w.obs);
        r.actions.push(w.action as u32);
        r.rewards.push(0.0);
        r.behaviour_logp.push(0.0);
        r.terminated.push(w.ended);
        r.truncated.push(false);
        r.len += 1;
        let (mut gained, mut lost) = (false, false);
        for (&b, &a) in w.observed_before.iter().zip(w.observed_after) {
            gained |= a && !b;
            lost |= b && !a;
        }
        let kind = match (gained, lost) {
            (true, false) => Some(true),
            (false, false) => Some(false),
            _ => None,
        };
        self.kinds.push((w.verb, kind));
        if !w.ended {
            return;
        }
        r.final_obs.push((r.len - 1, w.next.to_vec()));
        r.bootstrap_obs = w.next.to_vec();
        self.out.resize(r.steps(), 0.0);
        self.module.rewards(r, &mut self.out);
        for (&(verb, kind), &j) in self.kinds.iter().zip(&self.out) {
            let Some(gained) = kind else { continue };
            let by_verb = &mut self.by_verb.entry(verb).or_default()[usize::from(!gained)];
            let all = if gained { &mut self.restoring } else { &mut self.unchanged };
            for t in [all, by_verb] {
                t.steps += 1;
                t.sum += f64::from(j);
            }
        }
        r.clear();
        r.len = 0;
        self.kinds.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{Policy, RandomPolicy};
    use crate::envs::power::{Baseline1, PowerConfig, PowerEnv, evaluate_watched};

    /// Scores each transition by what it is: its step within the episode
    /// times 1000 plus its action, plus 0.5 on the step that ends it (which
    /// only a scoring against the final observation reaches).
    struct Stub;

    impl IntrinsicModule for Stub {
        fn name(&self) -> &'static str {
            "stub"
        }
        fn rewards(&mut self, rollout: &Rollout, out: &mut [f32]) {
            let tr = crate::intrinsic::Transitions::<f32>::from_rollout(rollout);
            out.fill(0.0);
            for (i, &k) in tr.index.iter().enumerate() {
                let mark = if rollout.terminated[k] { 0.5 } else { 0.0 };
                out[k] = 1000.0 * k as f32 + tr.actions[i] as f32 + mark;
            }
        }
    }

    /// The tally puts each step's own score in the class its change of the
    /// observable buses says, the step that ends an episode included; a
    /// second count, from the same steps as the evaluation showed them,
    /// agrees to the last bit.
    #[test]
    fn the_tally_scores_each_step_in_the_class_its_observability_change_says() {
        let cfg = PowerConfig::with_case("case14");
        let obs_dim = crate::envs::power::PowerEnv::new(cfg.clone()).unwrap().layout().len();
        for op in [&mut Baseline1::new() as &mut dyn Policy<PowerEnv>, &mut RandomPolicy::new(3)] {
            let mut tally = SurpriseTally::new(Box::new(Stub), obs_dim);
            let (mut want, mut t, mut ends) = ([Tally::default(); 2], 0u64, 0);
            evaluate_watched(&cfg, op, 40, 7, &mut |w| {
                let before = w.observed_before.iter().filter(|&&b| b).count();
                let after = w.observed_after.iter().filter(|&&b| b).count();
                let score = 1000.0 * t as f64 + w.action as f64 + if w.ended { 0.5 } else { 0.0 };
                // A step that only adds buses, or changes none.
                let class = if after > before && w.observed_before.iter().zip(w.observed_after).all(|(&b, &a)| a || !b)
                {
                    Some(0)
                } else if w.observed_before == w.observed_after {
                    Some(1)
                } else {
                    None
                };
                if let Some(c) = class {
                    want[c].steps += 1;
                    want[c].sum += score;
                }
                t = if w.ended { 0 } else { t + 1 };
                ends += usize::from(w.ended);
                tally.watch(w);
            })
            .unwrap();
            assert_eq!(ends, 40);
            assert!(want[0].steps > 0 && want[1].steps > 0, "{want:?}");
            assert_eq!([tally.restoring, tally.unchanged], want);
            let by_verb: u64 = tally.by_verb.values().map(|[r, u]| r.steps + u.steps).sum();
            assert_eq!(by_verb, want[0].steps + want[1].steps);
        }
    }
}
