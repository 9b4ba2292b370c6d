//! Hand-written policies for the threat field: Baseline 1, the model-based
//! planner, and two references, a lawnmower scan and a random walk.

use super::belief::expected_gain;
use super::{MOVES, ThreatEnv};
use crate::env::{Env, Event, Policy, RandomPolicy, play};
use crate::{Error, Result};

/// Builds a planner by name: `baseline1` (alias `greedy`), `lawnmower`, `random_walk`.
pub fn by_name(name: &str, seed: u64) -> Result<Box<dyn Policy<ThreatEnv>>> {
    match name {
        "baseline1" | "greedy" => Ok(Box::new(GreedyInfo::new(3))),
        "lawnmower" => Ok(Box::new(Lawnmower::default())),
        "random_walk" | "random" => Ok(Box::new(RandomPolicy::named("random_walk", seed))),
        _ => Err(Error::Unknown {
            kind: "planner",
            name: name.into(),
            known: "baseline1, lawnmower, random_walk".into(),
        }),
    }
}

/// A boustrophedon scan: horizontal lanes 2r+1 rows apart, so the
/// footprints of neighbouring lanes just touch, entered from the corner
/// nearest the start. When the scan ends it starts over.
#[derive(Clone, Debug, Default)]
pub struct Lawnmower {
    waypoints: Vec<(usize, usize)>,
}

impl Lawnmower {
    fn plan(&mut self, env: &ThreatEnv) {
        let n = env.config().size;
        let r = env.config().footprint_radius;
        let mut lanes: Vec<usize> = (r..n.saturating_sub(r)).step_by(2 * r + 1).collect();
        if lanes.last().is_none_or(|&y| y + r < n - 1) {
            lanes.push(n - 1 - r);
        }
        let (x0, y0) = env.position();
        let mut best: Option<(usize, Vec<(usize, usize)>)> = None;
        for (bottom_up, right_first) in [(false, false), (false, true), (true, false), (true, true)] {
            let mut order = lanes.clone();
            if bottom_up {
                order.reverse();
            }
            let mut wps = Vec::new();
            for (i, &y) in order.iter().enumerate() {
                let (a, b) = if (i % 2 == 0) != right_first { (0, n - 1) } else { (n - 1, 0) };
                wps.push((a, y));
                wps.push((b, y));
            }
            let d = wps[0].0.abs_diff(x0) + wps[0].1.abs_diff(y0);
            if best.as_ref().is_none_or(|(bd, _)| d < *bd) {
                best = Some((d, wps));
            }
        }
        let mut wps = best.map(|b| b.1).unwrap_or_default();
        wps.reverse(); // popped from the back
        self.waypoints = wps;
    }
}

/// The move that brings (x, y) one step closer to (tx, ty), columns first.
fn toward((x, y): (usize, usize), (tx, ty): (usize, usize)) -> Option<usize> {
    use std::cmp::Ordering::*;
    match (tx.cmp(&x), ty.cmp(&y)) {
        (Greater, _) => Some(3),
        (Less, _) => Some(2),
        (Equal, Greater) => Some(1),
        (Equal, Less) => Some(0),
        (Equal, Equal) => None,
    }
}

impl Policy<ThreatEnv> for Lawnmower {
    fn name(&self) -> &'static str {
        "lawnmower"
    }
    fn reset(&mut self, env: &ThreatEnv) {
        self.plan(env);
    }
    fn act(&mut self, env: &ThreatEnv, _obs: &[f32]) -> Result<usize> {
        Ok(self.next_action(env))
    }
}

impl Lawnmower {
    fn next_action(&mut self, env: &ThreatEnv) -> usize {
        loop {
            let Some(&wp) = self.waypoints.last() else {
                self.plan(env);
                continue;
            };
            match toward(env.position(), wp) {
                Some(a) => return a,
                None => {
                    self.waypoints.pop();
                }
            }
        }
    }
}

/// Baseline 1: the model-based planner of Kreucher, Kastella & Hero. It knows
/// the sensing model (footprint, gains, noise) and the belief's prior, and
/// picks the move that starts the `depth`-step path with the greatest
/// expected Rényi information gain. The expectation is exact: under the
/// belief's predictive distribution a reading's gain depends only on the
/// cell's variance ([`expected_gain`]), so the look-ahead is a deterministic
/// search over variances.
///
/// A myopic planner stalls inside a region it has already mapped, where
/// every short path gains about nothing. When the best path gains less than
/// 5% of one fresh footprint, it heads for the nearest cell whose std is
/// still above half the prior's.
#[derive(Clone, Debug)]
pub struct GreedyInfo {
    pub depth: usize,
    /// The local patch of variances the search updates in place.
    patch: Vec<f64>,
}

impl GreedyInfo {
    pub fn new(depth: usize) -> Self {
        Self { depth: depth.max(1), patch: Vec::new() }
    }

    /// Moves to (nx, ny) on the patch: adds each footprint cell's expected
    /// gain, updates its variance, and records the old one in `saved`.
    fn visit(
        &mut self,
        env: &ThreatEnv,
        (nx, ny): (i64, i64),
        o: (i64, i64),
        side: i64,
        saved: &mut Vec<(usize, f64)>,
    ) -> f64 {
        let (n, alpha, nv) = (env.config().size as i64, env.config().alpha, env.noise_var());
        let mut g = 0.0;
        for tap in env.taps() {
            let (cx, cy) = (nx + tap.dx as i64, ny + tap.dy as i64);
            if cx < 0 || cy < 0 || cx >= n || cy >= n {
                continue;
            }
            let p = ((cy - o.1) * side + (cx - o.0)) as usize;
            let v = self.patch[p];
            g += expected_gain(alpha, v, tap.gain, nv);
            saved.push((p, v));
            self.patch[p] = 1.0 / (1.0 / v + tap.gain * tap.gain / nv);
        }
        g
    }

    fn undo(&mut self, saved: &[(usize, f64)]) {
        for &(p, v) in saved.iter().rev() {
            self.patch[p] = v;
        }
    }

    /// The cell that `a` moves (x, y) to; moving into the edge stays put.
    fn moved(env: &ThreatEnv, (x, y): (i64, i64), a: usize) -> (i64, i64) {
        let n = env.config().size as i64;
        let (dx, dy) = MOVES[a];
        ((x + dx as i64).clamp(0, n - 1), (y + dy as i64).clamp(0, n - 1))
    }

    /// The best total expected gain of a path of `depth` moves from `at`,
    /// on a patch of side `side` whose (0, 0) is grid cell `o`.
    fn search(&mut self, env: &ThreatEnv, at: (i64, i64), depth: usize, o: (i64, i64), side: i64) -> f64 {
        if depth == 0 {
            return 0.0;
        }
        let mut best = 0.0_f64;
        let mut saved = Vec::with_capacity(env.taps().len());
        for a in 0..env.n_actions() {
            let next = Self::moved(env, at, a);
            saved.clear();
            let total = self.visit(env, next, o, side, &mut saved) + self.search(env, next, depth - 1, o, side);
            best = best.max(total);
            self.undo(&saved);
        }
        best
    }

    /// Total expected gain of each first move: its own plus the best continuation.
    pub fn scores(&mut self, env: &ThreatEnv) -> Vec<f64> {
        let cfg = env.config();
        let n = cfg.size as i64;
        let (x, y) = env.position();
        let at = (x as i64, y as i64);
        let reach = (self.depth + cfg.footprint_radius) as i64;
        let side = 2 * reach + 1;
        let o = (at.0 - reach, at.1 - reach);
        self.patch.clear();
        for py in 0..side {
            for px in 0..side {
                let (cx, cy) = (o.0 + px, o.1 + py);
                let inside = cx >= 0 && cy >= 0 && cx < n && cy < n;
                self.patch.push(if inside { env.belief().var((cy * n + cx) as usize) } else { f64::NAN });
            }
        }
        let mut saved = Vec::with_capacity(env.taps().len());
        (0..env.n_actions())
            .map(|a| {
                let next = Self::moved(env, at, a);
                saved.clear();
                let total =
                    self.visit(env, next, o, side, &mut saved) + self.search(env, next, self.depth - 1, o, side);
                self.undo(&saved);
                total
            })
            .collect()
    }

    /// The nearest cell whose std exceeds half the prior's, if any.
    fn frontier(env: &ThreatEnv) -> Option<(usize, usize)> {
        let n = env.config().size;
        let b = env.belief();
        let limit = 0.25 * b.prior_var;
        let (x, y) = env.position();
        (0..n * n)
            .filter(|&c| b.var(c) > limit)
            .map(|c| (c % n, c / n))
            .min_by_key(|&(cx, cy)| cx.abs_diff(x).pow(2) + cy.abs_diff(y).pow(2))
    }
}

impl Policy<ThreatEnv> for GreedyInfo {
    fn name(&self) -> &'static str {
        "baseline1"
    }
    fn act(&mut self, env: &ThreatEnv, _obs: &[f32]) -> Result<usize> {
        Ok(self.next_action(env))
    }
}

impl GreedyInfo {
    fn next_action(&mut self, env: &ThreatEnv) -> usize {
        let scores = self.scores(env);
        let (best_a, best) = scores
            .iter()
            .copied()
            .enumerate()
            .fold((0, f64::NEG_INFINITY), |b, (a, s)| if s > b.1 { (a, s) } else { b });
        let cfg = env.config();
        let fresh: f64 = env
            .taps()
            .iter()
            .map(|t| expected_gain(cfg.alpha, cfg.prior_std * cfg.prior_std, t.gain, env.noise_var()))
            .sum();
        if best < 0.05 * fresh
            && let Some(target) = Self::frontier(env)
            && let Some(a) = toward(env.position(), target)
        {
            return a;
        }
        best_a
    }
}

/// What a planner achieved over a set of episodes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlannerEval {
    pub episodes: usize,
    pub success_rate: f64,
    pub mean_return: f64,
    /// Mean D_α(final belief ‖ prior), in nats per cell.
    pub mean_gain_per_cell: f64,
    /// Fraction of threats localised, over all episodes.
    pub localised_rate: f64,
    /// With a noisy TV: the fraction of steps with a reading from it.
    pub tv_fraction: Option<f64>,
}

/// Runs `policy` for `episodes` episodes; episode i is seeded `seed + i`.
pub fn evaluate(
    cfg: &super::ThreatConfig,
    policy: &mut dyn Policy<ThreatEnv>,
    episodes: usize,
    seed: u64,
) -> Result<PlannerEval> {
    let mut env = ThreatEnv::new(cfg.clone())?;
    let cells = (cfg.size * cfg.size) as f64;
    let (mut wins, mut ret, mut gain, mut found, mut total) = (0usize, 0.0, 0.0, 0usize, 0usize);
    let (mut steps, mut on_tv) = (0usize, 0usize);
    play(&mut env, policy, episodes, seed, |e| match e {
        Event::Begin(_) => {}
        Event::Step { env, step, .. } => {
            ret += step.reward as f64;
            steps += 1;
            on_tv += env.reads_tv() as usize;
        }
        Event::End(env) => {
            wins += env.success() as usize;
            gain += env.episode_gain() / cells;
            found += env.localised().iter().filter(|&&l| l).count();
            total += env.localised().len();
        }
    })?;
    let k = episodes.max(1) as f64;
    Ok(PlannerEval {
        episodes,
        success_rate: wins as f64 / k,
        mean_return: ret / k,
        mean_gain_per_cell: gain / k,
        localised_rate: found as f64 / total.max(1) as f64,
        tv_fraction: cfg.noisy_tv.map(|_| on_tv as f64 / steps.max(1) as f64),
    })
}
