//! Policies that need no training: Baseline 1, reconfiguration by
//! optimisation over the operator's system basis; and the evaluation
//! every power policy runs under.
//!
//! **Baseline 1**, after the linear-programming reconfiguration of PMU
//! channels that the paper cites. Its model is the covered region only:
//! those buses, the lines among them (with any outage, which its topology
//! processor sees), their zero-injection flags, and the sensors sited
//! there with their telemetry. Each step it solves
//! [`place::cheapest_repair`]: the cheapest set of repairs that makes its
//! model observable under the topological rules, given the sensors that
//! report good data. A repair is the next untried rung of a sensor's ladder:
//! - silent: re-enable, then switch channel; channel first when every known
//!   sensor on its channel is silent (a jam);
//! - flagged: re-enable, then report voltage only (which measures its bus alone).
//!
//! Or a crew replaces a flagged one in place, sound and in full mode, or
//! installs it, sound, at one of its relocation targets in the model. It
//! carries out the first repair of the optimum, and stops (`finish`) when
//! its model is observable or nothing is left to try. It cannot know
//! what lies outside its region, which is how coverage below 1 defeats it.

use super::{PowerConfig, PowerEnv};
use crate::Result;
use crate::env::{Env, Event, Policy, play};
use crate::grid::place::{self, Repair};

#[derive(Debug, Default)]
pub struct Baseline1 {
    /// Per sensor, the rungs of its ladder already tried.
    tried: Vec<u8>,
}

impl Baseline1 {
    pub fn new() -> Self {
        Self::default()
    }

    /// The verbs a sensor's ladder tries, in order.
    fn ladder(env: &PowerEnv, k: usize) -> [usize; 2] {
        let s = &env.sensors()[k];
        if env.flagged(s) {
            return [PowerEnv::reenable_verb(), PowerEnv::mode_verb()];
        }
        let g = env.grid();
        let peers: Vec<_> = env
            .sensors()
            .iter()
            .filter(|o| o.channel == s.channel && o.section == s.section && g.covered[o.site])
            .collect();
        if peers.len() >= 2 && peers.iter().all(|o| env.silent(o)) {
            [PowerEnv::channel_verb(), PowerEnv::reenable_verb()]
        } else {
            [PowerEnv::reenable_verb(), PowerEnv::channel_verb()]
        }
    }
}

impl Policy<PowerEnv> for Baseline1 {
    fn name(&self) -> &'static str {
        "baseline1"
    }

    fn reset(&mut self, env: &PowerEnv) {
        self.tried = vec![0; env.sensors().len()];
    }

    fn act(&mut self, env: &PowerEnv, _obs: &[f32]) -> Result<usize> {
        let model = env.model_network();
        let covers = |site: usize, full: bool| -> Vec<usize> { env.model_covers(site, full).collect() };
        let mut fixed = vec![false; model.len()];
        // (sensor, verb) of each option.
        let (mut options, mut what) = (Vec::new(), Vec::new());
        for (k, s) in env.sensors().iter().enumerate() {
            if env.model_bus(s.site).is_none() {
                continue;
            }
            if !env.silent(s) && !env.flagged(s) {
                covers(s.site, s.full).into_iter().for_each(|b| fixed[b] = true);
                continue;
            }
            if let Some(&verb) = Self::ladder(env, k).get(self.tried[k] as usize) {
                let full = if verb == PowerEnv::mode_verb() { !s.full } else { s.full };
                options.push(Repair { covers: covers(s.site, full), cost: env.cost(verb) });
                what.push((k, verb));
            }
            // A crew can replace a flagged one in place (a silent one the
            // ladder already mends), or install it at a nearby bus of the model.
            if env.flagged(s) {
                options.push(Repair { covers: covers(s.site, true), cost: env.cost(PowerEnv::replace_verb()) });
                what.push((k, PowerEnv::replace_verb()));
            }
            for (t, bus) in env.targets(k).into_iter().enumerate() {
                if env.model_bus(bus).is_some() {
                    options.push(Repair { covers: covers(bus, true), cost: env.config().costs.relocate });
                    what.push((k, PowerEnv::relocate_verb(t)));
                }
            }
        }
        let affordable: Vec<bool> = options.iter().map(|o| o.cost <= env.budget_left() + 1e-9).collect();
        let mut keep = affordable.iter();
        options.retain(|_| *keep.next().unwrap_or(&false));
        let mut keep = affordable.iter();
        what.retain(|_| *keep.next().unwrap_or(&false));
        let chosen = place::cheapest_repair(model, env.config().zero_injection, &fixed, &options)?;
        for r in chosen {
            let (k, verb) = what[r];
            if let Some(slot) = env.work_list().iter().position(|&w| w == k) {
                if verb < PowerEnv::replace_verb() {
                    self.tried[k] += 1;
                }
                return Ok(env.action(slot, verb));
            }
        }
        Ok(env.finish_action())
    }
}

/// Success and return over evaluation episodes.
#[derive(Clone, Debug, PartialEq)]
pub struct Evaluation {
    pub episodes: usize,
    pub success_rate: f64,
    pub mean_return: f64,
    pub mean_cost: f64,
    /// Buses observable at the end minus after the attack, on average.
    pub mean_recovered: f64,
    /// Attack draws discarded because they left the network observable.
    pub redraws: u64,
    /// Episodes and successes per scenario (see [`scenario`]).
    pub scenarios: std::collections::BTreeMap<&'static str, (usize, usize)>,
    /// Per verb ([`PowerEnv::verb_name`]): the steps that took it, and those of
    /// them that made a bus observable, so a report can say what a policy
    /// spends its steps on and whether that worked.
    pub verbs: std::collections::BTreeMap<&'static str, VerbCount>,
}

/// How often an evaluation took one verb, and how often that made a bus observable.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VerbCount {
    pub taken: usize,
    pub restoring: usize,
}

/// An episode's scenario as the evaluation breaks it down: whether its
/// attack brought a jammed channel, a line out, both, or neither.
pub fn scenario(attack: &super::Attack) -> &'static str {
    match (attack.jammed.is_some(), attack.outage.is_some()) {
        (false, false) => "faults",
        (true, false) => "faults+jam",
        (false, true) => "faults+outage",
        (true, true) => "faults+jam+outage",
    }
}

/// Runs `policy` for `episodes` episodes, the i-th seeded `seed + i`.
pub fn evaluate(
    cfg: &PowerConfig,
    policy: &mut dyn Policy<PowerEnv>,
    episodes: usize,
    seed: u64,
) -> Result<Evaluation> {
    evaluate_watched(cfg, policy, episodes, seed, &mut |_| {})
}

/// One step of an evaluation, for a caller that studies its transitions.
#[derive(Debug)]
pub struct Watched<'a> {
    /// The observation the action was taken in, and the one it led to (the
    /// episode's final one where it ended).
    pub obs: &'a [f32],
    pub action: usize,
    /// The action's verb ([`PowerEnv::verb_name`]).
    pub verb: &'static str,
    pub next: &'a [f32],
    /// Which buses were observable before the step, and after it.
    pub observed_before: &'a [bool],
    pub observed_after: &'a [bool],
    /// Whether the step ended the episode.
    pub ended: bool,
}

/// [`evaluate`], showing `watch` every step.
pub fn evaluate_watched(
    cfg: &PowerConfig,
    policy: &mut dyn Policy<PowerEnv>,
    episodes: usize,
    seed: u64,
    watch: &mut dyn FnMut(Watched<'_>),
) -> Result<Evaluation> {
    let mut env = PowerEnv::new(cfg.clone())?;
    // Which buses were observable before the step: after the reset, or the last step.
    let mut seen = Vec::new();
    let (mut wins, mut ret, mut cost, mut rec) = (0, 0.0, 0.0, 0.0);
    let mut scenarios = std::collections::BTreeMap::new();
    let mut verbs = std::collections::BTreeMap::<&'static str, VerbCount>::new();
    let mut kind = "";
    play(&mut env, policy, episodes, seed, |e| match e {
        Event::Begin(env) => {
            kind = scenario(env.attack());
            seen.clear();
            seen.extend_from_slice(env.observed());
        }
        Event::Step { env, action, step, obs, next } => {
            ret += f64::from(step.reward);
            let verb = env.verb_name(action);
            let count = verbs.entry(verb).or_default();
            count.taken += 1;
            count.restoring += usize::from(env.observed().iter().zip(&seen).any(|(&a, &b)| a && !b));
            watch(Watched {
                obs,
                action,
                verb,
                next,
                observed_before: &seen,
                observed_after: env.observed(),
                ended: step.terminated || step.truncated,
            });
            seen.clear();
            seen.extend_from_slice(env.observed());
        }
        Event::End(env) => {
            wins += usize::from(env.success());
            let e: &mut (usize, usize) = scenarios.entry(kind).or_default();
            *e = (e.0 + 1, e.1 + usize::from(env.success()));
            cost += env.spent();
            rec += env.observed().iter().filter(|&&o| o).count() as f64 - env.base_count() as f64;
        }
    })?;
    let n = episodes.max(1) as f64;
    Ok(Evaluation {
        episodes,
        success_rate: wins as f64 / n,
        mean_return: ret / n,
        mean_cost: cost / n,
        mean_recovered: rec / n,
        redraws: env.redraws(),
        scenarios,
        verbs,
    })
}
