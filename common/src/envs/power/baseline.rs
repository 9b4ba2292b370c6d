//! Policies that need no training: Baseline 1, reconfiguration by
//! optimisation over the operator's system basis, and uniform random
//! actions; and the evaluation both run under.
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

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{PowerConfig, PowerEnv};
use crate::Result;
use crate::env::Env;
use crate::grid::Network;
use crate::grid::place::{self, Repair};

/// A policy over the power environment.
pub trait Operator {
    fn name(&self) -> &'static str;
    fn reset(&mut self, _env: &PowerEnv) {}
    /// The next action; an error where the policy itself fails (Baseline 1's
    /// integer program), never a silent `finish`.
    fn act(&mut self, env: &PowerEnv) -> Result<usize>;
}

/// Uniform random actions, `finish` included.
#[derive(Debug)]
pub struct RandomOperator(ChaCha8Rng);

impl RandomOperator {
    pub fn new(seed: u64) -> Self {
        Self(ChaCha8Rng::seed_from_u64(seed))
    }
}

impl Operator for RandomOperator {
    fn name(&self) -> &'static str {
        "random"
    }
    fn act(&mut self, env: &PowerEnv) -> Result<usize> {
        Ok(self.0.random_range(0..env.layout().actions()))
    }
}

#[derive(Debug, Default)]
pub struct Baseline1 {
    /// Per sensor, the rungs of its ladder already tried.
    tried: Vec<u8>,
}

impl Baseline1 {
    pub fn new() -> Self {
        Self::default()
    }

    /// The model network: covered buses (renumbered), the links among them.
    fn model(env: &PowerEnv) -> (Network, Vec<usize>) {
        let g = env.grid();
        let net = env.network();
        let mut index = vec![usize::MAX; net.len()];
        let buses: Vec<usize> = (0..net.len()).filter(|&b| g.covered[b]).collect();
        buses.iter().enumerate().for_each(|(i, &b)| index[b] = i);
        let links: Vec<(usize, usize)> = buses
            .iter()
            .flat_map(|&b| net.adjacency[b].iter().map(move |&j| (b, j)))
            .filter(|&(b, j)| b < j && index[j] != usize::MAX)
            .map(|(b, j)| (index[b], index[j]))
            .collect();
        let names = buses.iter().map(|&b| net.names[b].clone()).collect();
        let zi = buses.iter().map(|&b| net.zero_injection[b]).collect();
        (Network::from_links(names, &links, zi), index)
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

impl Operator for Baseline1 {
    fn name(&self) -> &'static str {
        "baseline1"
    }

    fn reset(&mut self, env: &PowerEnv) {
        self.tried = vec![0; env.sensors().len()];
    }

    fn act(&mut self, env: &PowerEnv) -> Result<usize> {
        let (model, index) = Self::model(env);
        let covers = |site: usize, full: bool| -> Vec<usize> {
            let i = index[site];
            let mut c = vec![i];
            if full {
                c.extend(&model.adjacency[i]);
            }
            c
        };
        let mut fixed = vec![false; model.len()];
        // (sensor, verb) of each option.
        let (mut options, mut what) = (Vec::new(), Vec::new());
        for (k, s) in env.sensors().iter().enumerate() {
            if index[s.site] == usize::MAX {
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
                if index[bus] != usize::MAX {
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
        let chosen = place::cheapest_repair(&model, env.config().zero_injection, &fixed, &options)?;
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
}

/// Runs `policy` for `episodes` episodes, the i-th seeded `seed + i`.
pub fn evaluate(cfg: &PowerConfig, policy: &mut dyn Operator, episodes: usize, seed: u64) -> Result<Evaluation> {
    let mut env = PowerEnv::new(cfg.clone())?;
    let mut obs = vec![0.0; env.layout().len()];
    let (mut wins, mut ret, mut cost, mut rec) = (0, 0.0, 0.0, 0.0);
    for i in 0..episodes {
        env.reset(Some(seed + i as u64), &mut obs);
        policy.reset(&env);
        loop {
            let s = env.step(policy.act(&env)?, &mut obs);
            ret += f64::from(s.reward);
            if s.terminated || s.truncated {
                break;
            }
        }
        wins += usize::from(env.success());
        cost += env.spent();
        rec += env.observed().iter().filter(|&&o| o).count() as f64 - env.base_count() as f64;
    }
    let n = episodes.max(1) as f64;
    Ok(Evaluation {
        episodes,
        success_rate: wins as f64 / n,
        mean_return: ret / n,
        mean_cost: cost / n,
        mean_recovered: rec / n,
        redraws: env.redraws(),
    })
}
