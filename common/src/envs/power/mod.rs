//! Observability restoration in a power network: the second domain of IMSM.
//!
//! A network carries PMUs at a minimum placement ([`grid::Grid::deployment`]:
//! every bus is measured directly, before zero injection adds redundancy).
//! Each episode draws a power-flow snapshot from a load profile, then an
//! attack: k sensors silenced, sending false data, or with false current
//! transformers; with some probability a channel jammed and a line out.
//! The agent reconfigures sensors, each action with a cost, within a budget
//! and a step limit, until the network is observable again.
//!
//! **Coverage.** A fraction `coverage` of the buses, a connected region
//! grown breadth-first from the source, forms the operator's *system
//! basis*: the network model (buses, lines, which buses are zero-injection)
//! and the measurements it receives. Outside it the network and its sensors
//! are real (attacks reach them, commands reach them, their status
//! telemetry arrives), but their readings are not available, and
//! Baseline 1's model does not contain them. So Baseline 1 plans on an
//! incomplete basis: it cannot see a failure outside its region, and at its
//! region's edge it applies Kirchhoff's law to zero-injection buses whose
//! outside branches it does not know. The learned agent has no model at
//! all; the same observation at every coverage, less the missing readings.
//! Success is judged on the whole, true network.
//!
//! **Actions**, on a work list of at most `candidates` sensors (alarms
//! first, then by how many buses only they measure, so the list fits IEEE
//! 8500's 1747 sensors into a fixed size), each verb with its cost:
//! re-enable, next channel, toggle voltage-only, replace in place (sound,
//! full mode), relocate to one of the `relocations` nearest free buses;
//! and one `finish` action. An action
//! dearer than the budget left is refused and only uses a step.
//!
//! **Observation** ([`ObsLayout`]): per work-list slot, whether it holds a
//! sensor, its bus, silent and flagged telemetry, its channel (one-hot),
//! its mode, whether its bus is covered, its relocation targets, and its
//! readings in per unit (re, im per phasor, zero where none arrives), with
//! relative N(0, σ²) noise and outliers; then the budget and steps left.
//!
//! **Reward.** Sparse (the default): at the end, the buses observable then
//! minus those observable after the attack, minus the cost spent. Dense:
//! each step's change in observable buses minus its cost. **Success**: the
//! whole network numerically observable ([`crate::grid::observe::numerical_from`])
//! when the episode ends.

mod actions;
mod attack;
pub mod baseline;
pub mod config;
mod episode;
#[cfg(test)]
mod exact_surprise;
pub mod grid;
mod observation;
mod physics;
pub mod surprise;
#[cfg(test)]
mod tests;
pub mod virtual_nodes;

use std::sync::Arc;

use faer::c64;
use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::env::{Env, Physics, RewardMode, Space, Step};
use crate::grid::Network;
use crate::grid::feeder::control::ControlState;
use crate::grid::observe::numerical_from;
use crate::{Error, Result};
pub use baseline::{Baseline1, Evaluation, VerbCount, Watched, evaluate, evaluate_watched};
pub use config::{AttackConfig, AttackMix, Costs, PowerConfig};
use grid::{BusRows, Grid, Loads, Solver};
pub use observation::ObsLayout;
use observation::{site_of, slot_width};
pub use physics::{EXACT_MAX_LATENT, PowerPhysics};
use virtual_nodes::VirtualNodes;

/// The largest network an episode's return is bounded by (the learner
/// rejects episodes outside the bound).
pub const MAX_BUSES: usize = 1_000_000;

/// Attacks drawn at construction to check that some leave the network
/// unobservable, and the most one reset draws before it gives up.
const PROBE_DRAWS: usize = 256;
const MAX_DRAWS: usize = 4096;

/// Verbs before the relocations, per slot.
const REENABLE: usize = 0;
const CHANNEL: usize = 1;
const MODE: usize = 2;
const REPLACE: usize = 3;
const RELOCATE: usize = 4;

/// The hidden state of a sensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Fault {
    None,
    Silenced,
    FalseData,
    CtFault,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sensor {
    pub site: usize,
    pub fault: Fault,
    pub channel: usize,
    /// Its feeder section (see [`AttackConfig::section`]); a jam reaches one.
    pub section: usize,
    /// Reports voltage and currents; otherwise voltage only.
    pub full: bool,
    /// The complex factor false data multiplies readings by.
    pub distortion: (f64, f64),
}

/// One episode's attack or contingency.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Attack {
    /// Index into [`Grid::outages`].
    pub outage: Option<usize>,
    /// (section, channel) of a jam.
    pub jammed: Option<(usize, usize)>,
    /// (sensor, fault, distortion).
    pub faults: Vec<(usize, Fault, (f64, f64))>,
}

/// The deployment, sound, in full mode, spread over the channels in turn,
/// each in its section.
fn deployed(grid: &Grid, channels: usize, sections: &[usize]) -> Vec<Sensor> {
    let sound = |(i, &site): (usize, &usize)| Sensor {
        site,
        fault: Fault::None,
        channel: i % channels,
        section: sections[i],
        full: true,
        distortion: (1.0, 0.0),
    };
    grid.deployment.iter().enumerate().map(sound).collect()
}

/// Each sensor's section: consecutive groups of `size` sensors in the
/// breadth-first order of their buses from the source.
fn sections(grid: &Grid, size: usize) -> Vec<usize> {
    let n = grid.net.len();
    let mut rank = vec![usize::MAX; n];
    let mut queue = std::collections::VecDeque::from([grid.source_bus]);
    let mut next = 0;
    rank[grid.source_bus] = 0;
    while let Some(b) = queue.pop_front() {
        rank[b] = next;
        next += 1;
        for &j in &grid.net.adjacency[b] {
            if rank[j] == usize::MAX {
                rank[j] = usize::MAX - 1;
                queue.push_back(j);
            }
        }
    }
    let mut order: Vec<usize> = (0..grid.deployment.len()).collect();
    order.sort_by_key(|&i| (rank[grid.deployment[i]], grid.deployment[i]));
    let mut out = vec![0; order.len()];
    order.iter().enumerate().for_each(|(pos, &i)| out[i] = pos / size);
    out
}

/// The operator's model of the network where coverage leaves buses out:
/// the covered buses, renumbered, and the lines among them (with any
/// outage, which its topology processor sees), with their zero-injection
/// flags. Baseline 1 plans on it, and the observation's gains and dark
/// count come from its observability analysis.
#[derive(Clone, Debug)]
struct Model {
    net: Network,
    /// Each bus's index in `net`; `usize::MAX` outside the model.
    index: Vec<usize>,
}

impl Model {
    fn new(net: &Network, covered: &[bool]) -> Self {
        let mut index = vec![usize::MAX; net.len()];
        let buses: Vec<usize> = (0..net.len()).filter(|&b| covered[b]).collect();
        buses.iter().enumerate().for_each(|(i, &b)| index[b] = i);
        let links: Vec<(usize, usize)> = buses
            .iter()
            .flat_map(|&b| net.adjacency[b].iter().map(move |&j| (b, j)))
            .filter(|&(b, j)| b < j && index[j] != usize::MAX)
            .map(|(b, j)| (index[b], index[j]))
            .collect();
        let names = buses.iter().map(|&b| net.names[b].clone()).collect();
        let zi = buses.iter().map(|&b| net.zero_injection[b]).collect();
        Self { net: Network::from_links(names, &links, zi), index }
    }
}

/// Everything an episode changes, so that a resume continues bit for bit.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct State {
    rng: ChaCha8Rng,
    sensors: Vec<Sensor>,
    attack: Attack,
    spent: f64,
    steps: usize,
    base_count: usize,
    count: usize,
    done: bool,
    /// Seeds this step's reading noise.
    noise_seed: u64,
    /// Attack draws discarded because they left the network observable.
    redraws: u64,
    /// ...of which this episode's reset.
    episode_redraws: u32,
    /// The episode's loads (the physical state's cause)...
    loads: Loads,
    /// ...and where the controls stood when they came: after a drift step,
    /// where the last step's solve left them (`None`: at a reset, where
    /// they settle at the loads' level).
    controls: Option<ControlState>,
    /// Per sensor, a bit per verb tried on it without effect since its
    /// last action that had one (see [`PowerEnv::step`]).
    tried: Vec<u32>,
}

pub struct PowerEnv {
    cfg: PowerConfig,
    grid: Arc<Grid>,
    layout: ObsLayout,
    state: State,
    /// The topology after the attack's outage...
    net: Network,
    /// ...which this is, once built (cloning IEEE 8500's topology per try is not free).
    net_outage: Option<Option<usize>>,
    /// Per-unit states of the episode's power flow...
    z: Vec<c64>,
    /// ...the PMU rows at buses whose admittances the controls moved...
    moved: grid::MovedRows,
    /// ...where the controls settled...
    settled: Option<ControlState>,
    /// ...and what they were solved for: loads, outage, starting controls.
    solved_for: Option<(Loads, Option<usize>, Option<ControlState>)>,
    solver: Solver,
    /// Load draws whose flow did not converge, drawn again (see `reset`).
    diverged: u64,
    /// Drift steps whose flow did not converge (see `step`).
    drift_held: u64,
    observed: Vec<bool>,
    /// The operator's model of the network after the outage, where
    /// coverage leaves buses out (`None`: every bus, so `net` itself).
    model: Option<Model>,
    /// What its observability analysis finds, over the model's buses.
    model_observed: Vec<bool>,
    model_count: usize,
    /// Sensor indices in work-list order.
    list: Vec<usize>,
    physics: PowerPhysics,
    /// Each deployed sensor's feeder section, and how many there are.
    section_of: Vec<usize>,
    sections: usize,
}

impl std::fmt::Debug for PowerEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PowerEnv").field("grid", &self.grid).field("steps", &self.state.steps).finish_non_exhaustive()
    }
}

impl PowerEnv {
    pub fn new(cfg: PowerConfig) -> Result<Self> {
        cfg.validate()?;
        let grid = grid::shared(&cfg)?;
        if cfg.attack.line_outage > 0.0 && grid.outages.is_empty() {
            tracing::debug!(case = %cfg.case, "no branch can go out without islanding buses: line outages are off");
        }
        if cfg.attack.sensors > grid.deployment.len() {
            return Err(Error::config(
                "env.attack.sensors",
                format!("is {}, but {} carries only {} sensors", cfg.attack.sensors, grid.name, grid.deployment.len()),
            ));
        }
        let layout = ObsLayout {
            slots: cfg.candidates.min(grid.deployment.len()),
            channels: cfg.channels,
            relocations: cfg.relocations,
            rows: slot_width(&grid, cfg.slot_rows),
        };
        let section_of = sections(&grid, cfg.attack.section);
        let sensors = deployed(&grid, cfg.channels, &section_of);
        let state = State {
            rng: ChaCha8Rng::seed_from_u64(0),
            sensors,
            attack: Attack { outage: None, jammed: None, faults: Vec::new() },
            spent: 0.0,
            steps: 0,
            base_count: 0,
            count: 0,
            done: true,
            noise_seed: 0,
            redraws: 0,
            episode_redraws: 0,
            loads: grid.nominal_loads(),
            controls: None,
            tried: vec![0; grid.deployment.len()],
        };
        let net = grid.net.clone();
        let n = grid.net.len();
        let solver = grid.solver(cfg.controls);
        let physics = PowerPhysics { grid: grid.clone(), layout, virtual_nodes: None, cfg: Arc::new(cfg.clone()) };
        let mut env = Self {
            cfg,
            grid,
            layout,
            state,
            net,
            net_outage: None,
            z: Vec::new(),
            moved: Arc::default(),
            settled: None,
            solved_for: None,
            solver,
            diverged: 0,
            drift_held: 0,
            sections: section_of.iter().max().map_or(1, |m| m + 1),
            section_of,
            observed: vec![false; n],
            model: None,
            model_observed: Vec::new(),
            model_count: 0,
            list: Vec::new(),
            physics,
        };
        env.rebuild()?;
        env.check_attackable()?;
        Ok(env)
    }

    pub fn layout(&self) -> ObsLayout {
        self.layout
    }
    pub fn grid(&self) -> &Grid {
        &self.grid
    }
    pub fn config(&self) -> &PowerConfig {
        &self.cfg
    }
    pub fn sensors(&self) -> &[Sensor] {
        &self.state.sensors
    }
    pub fn attack(&self) -> &Attack {
        &self.state.attack
    }
    /// The network's topology this episode (after any outage).
    pub fn network(&self) -> &Network {
        &self.net
    }
    pub fn observed(&self) -> &[bool] {
        &self.observed
    }
    pub fn budget_left(&self) -> f64 {
        self.cfg.budget - self.state.spent
    }
    pub fn spent(&self) -> f64 {
        self.state.spent
    }
    /// Observable buses right after the attack.
    pub fn base_count(&self) -> usize {
        self.state.base_count
    }
    /// Sensor indices in work-list order: slot j acts on `work_list()[j]`.
    pub fn work_list(&self) -> &[usize] {
        &self.list
    }

    /// The initial deployment with the attack applied, as the operator finds it.
    fn initial_sensors(&self, attack: &Attack) -> Vec<Sensor> {
        let mut s = deployed(&self.grid, self.cfg.channels, &self.section_of);
        for &(k, fault, d) in &attack.faults {
            s[k].fault = fault;
            s[k].distortion = d;
        }
        s
    }

    /// The sensor's telemetry: it sends nothing.
    pub fn silent(&self, s: &Sensor) -> bool {
        s.fault == Fault::Silenced || self.state.attack.jammed == Some((s.section, s.channel))
    }

    /// The bad-data detector flags its frame.
    pub fn flagged(&self, s: &Sensor) -> bool {
        !self.silent(s) && (s.fault == Fault::FalseData || (s.fault == Fault::CtFault && s.full))
    }

    /// Buses measured directly by the sensors whose data is good.
    pub fn direct(&self) -> Vec<bool> {
        let mut seen = vec![false; self.net.len()];
        for s in self.state.sensors.iter().filter(|s| !self.silent(s) && !self.flagged(s)) {
            seen[s.site] = true;
            if s.full {
                self.net.adjacency[s.site].iter().for_each(|&j| seen[j] = true);
            }
        }
        seen
    }

    fn observe(&mut self) {
        self.observed = numerical_from(&self.net, self.direct(), self.cfg.zero_injection).0;
        self.state.count = self.observed.iter().filter(|&&o| o).count();
        self.model_observed = match &self.model {
            None => self.observed.clone(),
            Some(m) => numerical_from(&m.net, self.model_direct(), self.cfg.zero_injection).0,
        };
        self.model_count = self.model_observed.iter().filter(|&&o| o).count();
    }

    /// The operator's model network (see [`Model`]): the covered buses
    /// and the lines among them, after the outage.
    pub fn model_network(&self) -> &Network {
        self.model.as_ref().map_or(&self.net, |m| &m.net)
    }

    /// `bus`'s index in [`PowerEnv::model_network`], if the model holds it.
    pub fn model_bus(&self, bus: usize) -> Option<usize> {
        match &self.model {
            None => Some(bus),
            Some(m) => Some(m.index[bus]).filter(|&i| i != usize::MAX),
        }
    }

    /// The model's buses its observability analysis finds dark.
    pub fn model_dark(&self) -> usize {
        self.model_observed.len() - self.model_count
    }

    /// The model's buses a sensor at `site` measures directly: its own and,
    /// reporting currents, its neighbours in the model.
    fn model_covers(&self, site: usize, full: bool) -> impl Iterator<Item = usize> + '_ {
        let net = self.model_network();
        let i = self.model_bus(site);
        i.into_iter().chain(i.filter(|_| full).into_iter().flat_map(|i| net.adjacency[i].iter().copied()))
    }

    /// [`PowerEnv::direct`] over the model: what the good data of the
    /// covered sensors measures.
    fn model_direct(&self) -> Vec<bool> {
        let mut seen = vec![false; self.model_network().len()];
        for s in self.state.sensors.iter().filter(|s| !self.silent(s) && !self.flagged(s)) {
            self.model_covers(s.site, s.full).for_each(|b| seen[b] = true);
        }
        seen
    }

    /// How many of the model's dark buses sensor `k` would make observable
    /// if its data were good and full, given the model's direct
    /// measurements `base` (0 outside the model). What an operator's
    /// observability analysis answers from the covered model alone.
    pub fn gain(&self, k: usize, base: &[bool]) -> usize {
        let s = &self.state.sensors[k];
        // Unit rows of buses the analysis already finds observable lie in
        // H's row space, so they add nothing.
        if (!self.silent(s) && !self.flagged(s) && s.full)
            || self.model_covers(s.site, true).all(|b| self.model_observed[b])
        {
            return 0;
        }
        let mut seen = base.to_vec();
        self.model_covers(s.site, true).for_each(|b| seen[b] = true);
        let after = numerical_from(self.model_network(), seen, self.cfg.zero_injection).0;
        after.iter().filter(|&&o| o).count().saturating_sub(self.model_count)
    }

    /// Whether `verb` was tried on sensor `k` without effect since its last
    /// action that had one.
    pub fn tried(&self, k: usize, verb: usize) -> bool {
        self.state.tried[k] >> verb & 1 == 1
    }

    /// What the operator sees change when an action takes effect: the
    /// sensor's telemetry and the model's observable count.
    fn seen_effect(&self, k: usize) -> (bool, bool, usize) {
        let s = &self.state.sensors[k];
        (self.silent(s), self.flagged(s), self.model_count)
    }

    /// Recomputes what follows from the state: topology, voltages, observability, work list.
    fn rebuild(&mut self) -> Result<()> {
        let a = &self.state.attack;
        if self.net_outage != Some(a.outage) {
            let mut net = self.grid.net.clone();
            if let Some(k) = a.outage {
                let (p, q) =
                    *self.grid.outages.get(k).ok_or_else(|| Error::State(format!("outage {k} out of range")))?;
                net.adjacency[p].retain(|&j| j != q);
                net.adjacency[q].retain(|&j| j != p);
            }
            self.model = self.grid.covered.contains(&false).then(|| Model::new(&net, &self.grid.covered));
            self.net = net;
            self.net_outage = Some(a.outage);
        }
        if a.jammed.is_some_and(|(s, c)| s >= self.sections || c >= self.cfg.channels)
            || a.outage.is_some_and(|k| k >= self.grid.outages.len())
        {
            return Err(Error::State("the attack does not fit this scenario".into()));
        }
        let loads = &self.state.loads;
        if loads.factors.len() != self.grid.load_names.len()
            || loads.factors.iter().any(|f| !(f.is_finite() && *f >= 0.0))
        {
            return Err(Error::State(format!("the loads need {} finite factors ≥ 0", self.grid.load_names.len())));
        }
        let from = &self.state.controls;
        if !matches!(&self.solved_for, Some((l, o, c)) if l == loads && *o == a.outage && c == from) {
            let solved = self.solver.solve(&self.grid, loads, a.outage, from.as_ref())?;
            self.z = self.grid.per_unit(&solved.v);
            self.moved = solved.rows;
            self.settled = solved.controls;
            self.solved_for = Some((loads.clone(), a.outage, from.clone()));
        }
        self.observe();
        self.rank();
        Ok(())
    }

    /// The work list: alarms first, then sensors that alone measure more buses.
    fn rank(&mut self) {
        let n = self.grid.net.len();
        let mut times = vec![0u32; n];
        let near = |site: usize| std::iter::once(site).chain(self.grid.net.adjacency[site].iter().copied());
        for s in &self.state.sensors {
            near(s.site).for_each(|b| times[b] += 1);
        }
        let mut keyed: Vec<(bool, usize, usize)> = self
            .state
            .sensors
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let alarm = self.silent(s) || self.flagged(s);
                (!alarm, usize::MAX - near(s.site).filter(|&b| times[b] == 1).count(), i)
            })
            .collect();
        keyed.sort_unstable();
        self.list = keyed.into_iter().take(self.layout.slots).map(|k| k.2).collect();
    }

    /// Which buses carry a sensor.
    fn occupied(&self) -> Vec<bool> {
        let mut taken = vec![false; self.grid.net.len()];
        self.state.sensors.iter().for_each(|s| taken[s.site] = true);
        taken
    }

    /// The nearest buses without a sensor, by hops then index, at most `relocations`.
    pub fn targets(&self, sensor: usize) -> Vec<usize> {
        self.targets_given(sensor, &self.occupied(), &mut vec![false; self.grid.net.len()])
    }

    /// [`PowerEnv::targets`] with the buses `taken`, and `seen` all false,
    /// one per bus, which it leaves all false: one scratch for every slot
    /// of an observation (a hash set per slot was a tenth of a step).
    fn targets_given(&self, sensor: usize, taken: &[bool], seen: &mut [bool]) -> Vec<usize> {
        let want = self.cfg.relocations;
        let adj = &self.grid.net.adjacency;
        let start = self.state.sensors[sensor].site;
        let (mut out, mut layer, mut visited) = (Vec::new(), vec![start], vec![start]);
        seen[start] = true;
        while out.len() < want && !layer.is_empty() && visited.len() < 4096 {
            let mut next = Vec::new();
            for j in layer.iter().flat_map(|&b| adj[b].iter().copied()) {
                if !std::mem::replace(&mut seen[j], true) {
                    next.push(j);
                }
            }
            visited.extend_from_slice(&next);
            next.sort_unstable();
            out.extend(next.iter().copied().filter(|&b| !taken[b]).take(want - out.len()));
            layer = next;
        }
        visited.into_iter().for_each(|b| seen[b] = false);
        out
    }

    /// Draws discarded so far (over every episode since the seed): attacks
    /// that left the network observable, and loads whose flow diverged.
    pub fn redraws(&self) -> u64 {
        self.state.redraws
    }

    /// Load draws of this instance whose flow did not converge, drawn again.
    pub fn diverged(&self) -> u64 {
        self.diverged
    }

    /// Drift steps of this instance whose flow did not converge, where the
    /// last operating point stood.
    pub fn drift_held(&self) -> u64 {
        self.drift_held
    }

    /// The episode's loads.
    pub fn loads(&self) -> &Loads {
        &self.state.loads
    }

    /// The load multiplier of the profile at the episode's time.
    pub fn load_multiplier(&self) -> f64 {
        self.grid.profile.at(self.state.loads.time)
    }

    /// Per-unit voltage of every state this step (the physical state z).
    pub fn state_voltages(&self) -> &[c64] {
        &self.z
    }

    /// Power flows that needed the controls held (see [`Solver::solve`]).
    pub fn held_solves(&self) -> u64 {
        self.solver.held
    }
}
