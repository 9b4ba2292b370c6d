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

pub mod baseline;
pub mod config;
#[cfg(test)]
mod exact_surprise;
pub mod grid;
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
pub use baseline::{Baseline1, Evaluation, Watched, evaluate, evaluate_watched};
pub use config::{AttackConfig, AttackMix, Costs, PowerConfig};
use grid::{BusRows, Grid, Loads, Solver};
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

/// Where each part of the observation sits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ObsLayout {
    pub slots: usize,
    pub channels: usize,
    pub relocations: usize,
    /// Phasors per slot.
    pub rows: usize,
}

impl ObsLayout {
    pub const PRESENT: usize = 0;
    pub const SITE: usize = 1;
    pub const SILENT: usize = 2;
    pub const FLAGGED: usize = 3;
    pub const CHANNEL: usize = 4;
    pub fn full(&self) -> usize {
        Self::CHANNEL + self.channels
    }
    pub fn covered(&self) -> usize {
        self.full() + 1
    }
    pub fn targets(&self) -> usize {
        self.covered() + 1
    }
    /// The buses this sensor would make observable in the operator's
    /// model if its data were good and full, as a share of the model's dark buses.
    pub fn gain(&self) -> usize {
        self.targets() + self.relocations
    }
    /// The share of the sensors on its channel in its section whose
    /// telemetry is silent: a communications alarm (a jam silences them all).
    pub fn peers_silent(&self) -> usize {
        self.gain() + 1
    }
    /// Per verb, 1 where it was tried on this sensor this episode without effect.
    pub fn tried(&self) -> usize {
        self.peers_silent() + 1
    }
    pub fn readings(&self) -> usize {
        self.tried() + self.verbs()
    }
    pub fn block(&self) -> usize {
        self.readings() + 2 * self.rows
    }
    /// The tail after the slots: the budget left, the steps left and the
    /// model's dark buses (as a share of its buses).
    pub const TAIL: usize = 3;
    pub fn len(&self) -> usize {
        self.slots * self.block() + Self::TAIL
    }
    pub fn is_empty(&self) -> bool {
        false
    }
    pub fn verbs(&self) -> usize {
        RELOCATE + self.relocations
    }
    pub fn actions(&self) -> usize {
        self.slots * self.verbs() + 1
    }
}

/// A slot's width in rows: the most any bus's PMU reads, at most
/// `slot_rows` (0: no limit). Where that cuts a PMU's rows, it says which,
/// once per grid and width: the physics and the observability analysis
/// still use them all, the observation shows the first ones.
fn slot_width(grid: &Grid, slot_rows: usize) -> usize {
    static WARNED: std::sync::Mutex<Vec<(String, usize)>> = std::sync::Mutex::new(Vec::new());
    if slot_rows == 0 || grid.max_rows <= slot_rows {
        return grid.max_rows;
    }
    let mut warned = WARNED.lock().unwrap_or_else(|p| p.into_inner());
    if !warned.contains(&(grid.name.clone(), slot_rows)) {
        warned.push((grid.name.clone(), slot_rows));
        let mut cut: Vec<usize> = (0..grid.rows.len()).filter(|&b| grid.rows[b].rows.len() > slot_rows).collect();
        cut.sort_by_key(|&b| std::cmp::Reverse(grid.rows[b].rows.len()));
        let shown: Vec<String> =
            cut.iter().take(4).map(|&b| format!("{} ({})", grid.net.names[b], grid.rows[b].rows.len())).collect();
        tracing::warn!(
            case = %grid.name,
            "{} of {} buses' PMUs read more than env.slot_rows = {slot_rows} rows ({}{}): a slot shows each \
             one's voltages and its first currents up to {slot_rows} rows, while the power flow and the \
             observability analysis use every row",
            cut.len(),
            grid.rows.len(),
            shown.join(", "),
            if cut.len() > 4 { ", …" } else { "" }
        );
    }
    slot_rows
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

/// A bus index as an observation value in (0, 1]; 0 means none.
fn site_code(bus: usize, n: usize) -> f32 {
    (bus + 1) as f32 / n as f32
}

fn site_of(code: f32, n: usize) -> Option<usize> {
    let k = (code * n as f32).round() as i64 - 1;
    (k >= 0 && (k as usize) < n).then_some(k as usize)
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

    /// A probe of [`PROBE_DRAWS`] attacks, from an RNG of its own: if none
    /// leaves the network unobservable, every episode would be a free
    /// success, so the configuration is refused.
    fn check_attackable(&mut self) -> Result<()> {
        let saved = self.state.clone();
        self.state.rng = ChaCha8Rng::seed_from_u64(0x9e37_79b9);
        let mut found = false;
        for _ in 0..PROBE_DRAWS {
            self.draw_attack()?;
            if self.state.count < self.net.len() {
                found = true;
                break;
            }
        }
        self.state = saved;
        self.rebuild()?;
        if found {
            Ok(())
        } else {
            Err(Error::config(
                "env.attack",
                format!(
                    "{PROBE_DRAWS} draws of this attack all leave {} observable (its sensors are redundant enough): \
                     raise attack.sensors or attack.jam",
                    self.grid.name
                ),
            ))
        }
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

    /// Draws attacks until one leaves the network unobservable, so that no
    /// episode is a free success; each extra draw is counted in
    /// [`PowerEnv::redraws`]. The construction's probe has shown that such
    /// draws exist; if [`MAX_DRAWS`] in a row still miss, that is an error.
    fn sample_attack(&mut self) -> Result<Attack> {
        for i in 0..MAX_DRAWS {
            let attack = self.draw_attack()?;
            if self.state.count < self.net.len() {
                self.state.redraws += i as u64;
                self.state.episode_redraws = i as u32;
                return Ok(attack);
            }
        }
        Err(Error::config(
            "env.attack",
            format!(
                "{MAX_DRAWS} draws in a row left {} observable: raise attack.sensors or attack.jam",
                self.grid.name
            ),
        ))
    }

    /// Draws one attack and starts an episode under it.
    fn draw_attack(&mut self) -> Result<Attack> {
        let (cfg, grid) = (self.cfg.clone(), self.grid.clone());
        let rng = &mut self.state.rng;
        let outage = (!grid.outages.is_empty() && rng.random_bool(cfg.attack.line_outage))
            .then(|| rng.random_range(0..grid.outages.len()));
        let sections = self.sections;
        // One section draws no section, so that such a feeder's episodes are as before sections.
        let jammed = rng.random_bool(cfg.attack.jam).then(|| {
            let section = if sections > 1 { rng.random_range(0..sections) } else { 0 };
            (section, rng.random_range(0..cfg.channels))
        });
        let k = cfg.attack.sensors;
        let m = cfg.attack.mix;
        let mut faults: Vec<(usize, Fault, (f64, f64))> = sample(rng, grid.deployment.len(), k)
            .into_iter()
            .map(|i| {
                let u = rng.random::<f64>() * (m.silence + m.false_data + m.ct_fault);
                let fault = if u < m.silence {
                    Fault::Silenced
                } else if u < m.silence + m.false_data {
                    Fault::FalseData
                } else {
                    Fault::CtFault
                };
                // False data is plausible, within ±30% and ±0.3 rad;
                // a false CT can be anything.
                let (mag, ang) = match fault {
                    Fault::CtFault => (rng.random_range(0.2..3.0), rng.random_range(-3.1..3.1)),
                    _ => (rng.random_range(0.7..1.3), rng.random_range(-0.3..0.3)),
                };
                (i, fault, (mag * f64::cos(ang), mag * f64::sin(ang)))
            })
            .collect();
        faults.sort_by_key(|f| f.0);
        let mut attack = Attack { outage, jammed, faults };
        if self.apply(attack.clone()).is_err() {
            // An outage whose power flow diverges: keep the rest of the attack.
            attack.outage = None;
            self.apply(attack.clone())?;
        }
        Ok(attack)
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

    /// Starts an episode under `attack`.
    fn apply(&mut self, attack: Attack) -> Result<()> {
        if attack.faults.iter().any(|f| f.0 >= self.grid.deployment.len()) {
            return Err(Error::State("a fault names a sensor that does not exist".into()));
        }
        self.state.sensors = self.initial_sensors(&attack);
        self.state.attack = attack;
        self.state.spent = 0.0;
        self.state.steps = 0;
        self.state.tried = vec![0; self.state.sensors.len()];
        self.state.done = false;
        self.state.noise_seed = self.state.rng.random();
        self.rebuild()?;
        self.state.base_count = self.state.count;
        Ok(())
    }

    /// Starts an episode under a given attack and loads, for hand-built scenarios.
    pub fn reset_to(&mut self, attack: Attack, loads: Loads, obs: &mut [f32]) -> Result<()> {
        self.state.loads = loads;
        self.state.controls = None;
        self.apply(attack)?;
        self.write_obs(obs);
        Ok(())
    }

    /// The cost of verb `verb` (see [`ObsLayout::verbs`]).
    pub fn cost(&self, verb: usize) -> f64 {
        let c = self.cfg.costs;
        match verb {
            REENABLE => c.reenable,
            CHANNEL => c.channel,
            MODE => c.mode,
            REPLACE => c.replace,
            _ => c.relocate,
        }
    }

    /// The action index of `verb` on work-list slot `slot`.
    pub fn action(&self, slot: usize, verb: usize) -> usize {
        slot * self.layout.verbs() + verb
    }
    pub fn finish_action(&self) -> usize {
        self.layout.actions() - 1
    }
    /// What `action` does, by name: `finish`, `reenable`, `channel`, `mode`,
    /// `replace` or `relocate`.
    pub fn verb_name(&self, action: usize) -> &'static str {
        if action >= self.finish_action() {
            return "finish";
        }
        match action % self.layout.verbs() {
            REENABLE => "reenable",
            CHANNEL => "channel",
            MODE => "mode",
            REPLACE => "replace",
            _ => "relocate",
        }
    }
    pub const fn reenable_verb() -> usize {
        REENABLE
    }
    pub const fn channel_verb() -> usize {
        CHANNEL
    }
    pub const fn mode_verb() -> usize {
        MODE
    }
    pub const fn replace_verb() -> usize {
        REPLACE
    }
    /// Relocation to the sensor's `t`-th target.
    pub const fn relocate_verb(t: usize) -> usize {
        RELOCATE + t
    }

    /// Whether `verb` on sensor `k` is affordable and can change something,
    /// judged on what the operator sees (the alarms, the mode, the free
    /// buses nearby, what it already tried), never on the hidden fault:
    /// re-enabling needs an alarm, a replacement an alarm or a
    /// voltage-only sensor, a channel change a second channel, a relocation
    /// its target. A re-enable or a replacement tried without effect is
    /// masked until an action on the sensor has one: each leaves the sensor
    /// as it left it the first time, so it would fail the same way.
    /// `targets` are `k`'s.
    fn can(&self, k: usize, verb: usize, targets: &[usize]) -> bool {
        let s = &self.state.sensors[k];
        let alarm = self.silent(s) || self.flagged(s);
        self.cost(verb) <= self.budget_left() + 1e-9
            && match verb {
                REENABLE => alarm && !self.tried(k, REENABLE),
                CHANNEL => self.cfg.channels > 1,
                MODE => true,
                REPLACE => (alarm || !s.full) && !self.tried(k, REPLACE),
                v => v - RELOCATE < targets.len(),
            }
    }

    /// Applies `verb` to sensor `k`; false if refused.
    fn act(&mut self, k: usize, verb: usize) -> bool {
        let cost = self.cost(verb);
        if cost > self.budget_left() + 1e-9 {
            return false;
        }
        let targets = if verb >= RELOCATE { self.targets(k) } else { Vec::new() };
        let channels = self.cfg.channels;
        let s = &mut self.state.sensors[k];
        match verb {
            REENABLE if matches!(s.fault, Fault::Silenced | Fault::FalseData) => s.fault = Fault::None,
            CHANNEL => s.channel = (s.channel + 1) % channels,
            MODE => s.full = !s.full,
            REPLACE => {
                s.fault = Fault::None;
                s.full = true;
            }
            v if v >= RELOCATE => match targets.get(v - RELOCATE) {
                // The crew installs it sound, in full mode.
                Some(&t) => {
                    s.site = t;
                    s.fault = Fault::None;
                    s.full = true;
                }
                None => return false,
            },
            _ => {}
        }
        self.state.spent += cost;
        true
    }

    /// The PMU rows at `bus` this episode: the grid's, or where the controls
    /// moved a regulator, its admittance now.
    fn rows_at(&self, bus: usize) -> &BusRows {
        self.moved.iter().find(|(b, _)| *b == bus).map_or(&self.grid.rows[bus], |(_, r)| r)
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

    /// Each good reading `obs` carries (flagged frames, which an attack
    /// distorts, left out), slot by slot, in the file's units (V and A for
    /// a feeder, per unit for a MATPOWER case): (sensor bus, its row at that
    /// bus, value). With `noise_std = 0` and `outlier_prob = 0` these are
    /// the noise-free readings, which a reference can check.
    pub fn readings(&self, obs: &[f32]) -> Vec<(usize, &grid::Row, c64)> {
        let l = self.layout;
        let mut out = Vec::new();
        for (j, &k) in self.list.iter().enumerate() {
            let s = &self.state.sensors[k];
            if self.silent(s) || self.flagged(s) || !self.grid.covered[s.site] {
                continue;
            }
            let rows = self.rows_at(s.site);
            for (r, row) in rows.rows.iter().take(rows.shown(s.full, l.rows)).enumerate() {
                let at = j * l.block() + l.readings() + 2 * r;
                let v = c64::new(f64::from(obs[at]), f64::from(obs[at + 1]));
                out.push((s.site, row, v * row.base));
            }
        }
        out
    }

    /// Writes the observation of the current state.
    pub fn write_obs(&self, obs: &mut [f32]) {
        let l = self.layout;
        let n = self.grid.net.len();
        obs.fill(0.0);
        let mut rng = NoiseRng(ChaCha8Rng::seed_from_u64(self.state.noise_seed));
        let taken = if l.relocations > 0 { self.occupied() } else { Vec::new() };
        let mut seen = vec![false; self.grid.net.len()];
        let (base, dark) = (self.model_direct(), self.model_dark());
        // (sensors, silent ones) per (section, channel).
        let mut peers = vec![(0u32, 0u32); self.sections * self.cfg.channels];
        for s in &self.state.sensors {
            let p = &mut peers[s.section * self.cfg.channels + s.channel];
            *p = (p.0 + 1, p.1 + u32::from(self.silent(s)));
        }
        for (j, &k) in self.list.iter().enumerate() {
            let b = &mut obs[j * l.block()..(j + 1) * l.block()];
            let s = &self.state.sensors[k];
            let (silent, flagged, covered) = (self.silent(s), self.flagged(s), self.grid.covered[s.site]);
            b[ObsLayout::PRESENT] = 1.0;
            b[ObsLayout::SITE] = site_code(s.site, n);
            b[ObsLayout::SILENT] = f32::from(u8::from(silent));
            b[ObsLayout::FLAGGED] = f32::from(u8::from(flagged));
            b[ObsLayout::CHANNEL + s.channel] = 1.0;
            b[l.full()] = f32::from(u8::from(s.full));
            b[l.covered()] = f32::from(u8::from(covered));
            for (t, bus) in self.targets_given(k, &taken, &mut seen).into_iter().enumerate() {
                b[l.targets() + t] = site_code(bus, n);
            }
            if dark > 0 {
                b[l.gain()] = self.gain(k, &base) as f32 / dark as f32;
            }
            let (all, quiet) = peers[s.section * self.cfg.channels + s.channel];
            b[l.peers_silent()] = quiet as f32 / all as f32;
            for verb in 0..l.verbs() {
                b[l.tried() + verb] = f32::from(u8::from(self.tried(k, verb)));
            }
            if silent || !covered {
                continue;
            }
            let rows = self.rows_at(s.site);
            let out = self.state.attack.outage.map(|o| self.grid.outages[o]);
            for (r, row) in rows.rows.iter().take(rows.shown(s.full, l.rows)).enumerate() {
                let mut t: c64 = match (row.towards, out) {
                    (Some(q), Some((a, c))) if (a, c) == (s.site.min(q), s.site.max(q)) => c64::new(0.0, 0.0),
                    _ => row.coeffs.iter().map(|&(i, c)| c * self.z[i as usize]).sum(),
                };
                let d = c64::new(s.distortion.0, s.distortion.1);
                if s.fault == Fault::FalseData || (s.fault == Fault::CtFault && r >= rows.voltages) {
                    t *= d;
                }
                // |t| without libm's hypot, a sixth of an observation on IEEE 123.
                let v = t + rng.error(t.norm_sqr().sqrt(), &self.cfg);
                b[l.readings() + 2 * r] = v.re as f32;
                b[l.readings() + 2 * r + 1] = v.im as f32;
            }
        }
        let tail = l.slots * l.block();
        obs[tail] = (self.budget_left() / self.cfg.budget.max(1e-9)) as f32;
        obs[tail + 1] = 1.0 - self.state.steps as f32 / self.cfg.max_steps as f32;
        obs[tail + 2] = dark as f32 / self.model_observed.len().max(1) as f32;
    }
}

/// Reading noise, from a seed the environment's RNG draws each step, so
/// that writing an observation twice gives the same one.
struct NoiseRng(ChaCha8Rng);

impl NoiseRng {
    /// Relative circular Gaussian error of total σ·|t|, an outlier's scaled.
    fn error(&mut self, magnitude: f64, cfg: &PowerConfig) -> c64 {
        let (a, b): (f64, f64) = (self.0.sample(StandardNormal), self.0.sample(StandardNormal));
        let mut s = cfg.noise_std * magnitude / std::f64::consts::SQRT_2;
        if self.0.random_bool(cfg.outlier_prob) {
            s *= self.0.random_range(cfg.outlier_scale[0]..=cfg.outlier_scale[1]);
        }
        c64::new(a * s, b * s)
    }
}

impl Env for PowerEnv {
    fn observation_space(&self) -> Space {
        let len = self.layout.len();
        Space::Box { low: vec![f32::NEG_INFINITY; len], high: vec![f32::INFINITY; len] }
    }

    fn action_space(&self) -> Space {
        Space::Discrete(self.layout.actions())
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.state.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let sigma = self.cfg.load_sigma;
        // Loads whose flow does not converge (about 1 draw in 2 000 on IEEE
        // 8500) are drawn again and counted as redraws: an episode never
        // starts from the last one's voltages.
        let mut diverged = 0u32;
        loop {
            self.state.loads = self.grid.draw_loads(&mut self.state.rng, sigma);
            self.state.controls = None;
            match self.sample_attack() {
                Err(Error::NoConvergence { .. }) if (diverged as usize) < MAX_DRAWS => diverged += 1,
                // The construction's probe found attacks that leave the network
                // unobservable, so 4096 misses in a row do not happen in practice;
                // if they do, the episode starts from the last draw, logged loudly.
                Err(e) => {
                    tracing::error!(case = %self.cfg.case, "{e}");
                    break;
                }
                Ok(_) => break,
            }
        }
        self.state.redraws += u64::from(diverged);
        self.state.episode_redraws += diverged;
        self.diverged += u64::from(diverged);
        self.write_obs(obs);
    }

    fn step(&mut self, action: usize, obs: &mut [f32]) -> Step {
        let (verbs, before) = (self.layout.verbs(), self.state.count);
        self.state.steps += 1;
        // An index past `finish` is refused like an unaffordable action (it
        // only uses a step); `VecEnv::step` rejects one before it gets here.
        let finish = action == self.finish_action();
        let spent = self.state.spent;
        let mut acted = None;
        if action < self.finish_action()
            && let Some(&k) = self.list.get(action / verbs)
        {
            let seen = self.seen_effect(k);
            acted = self.act(k, action % verbs).then_some((k, action % verbs, seen));
        }
        let cost = self.state.spent - spent;
        if self.cfg.drift {
            let sigma = self.cfg.load_sigma;
            let next = self.grid.drift(&self.state.loads, &mut self.state.rng, sigma);
            let last = std::mem::replace(&mut self.state.loads, next);
            let from = std::mem::replace(&mut self.state.controls, self.settled.clone());
            if let Err(e) = self.rebuild() {
                // The last operating point stands, loads and controls with its
                // solution, so that a resume from here solves what stands.
                tracing::warn!(case = %self.cfg.case, "drift: {e}");
                (self.state.loads, self.state.controls) = (last, from);
                self.drift_held += 1;
                self.observe();
                self.rank();
            }
        } else {
            self.observe();
            self.rank();
        }
        // The operator's memory of what failed: a verb whose action changed
        // neither the sensor's telemetry nor the model's observable count is
        // marked tried; any action on it that does clears its marks, since
        // what it tried may work from where it stands now.
        if let Some((k, verb, seen)) = acted {
            if self.seen_effect(k) == seen {
                self.state.tried[k] |= 1 << verb;
            } else {
                self.state.tried[k] = 0;
            }
        }
        self.state.noise_seed = self.state.rng.random();
        let terminated = finish || self.state.count == self.net.len();
        let truncated = !terminated && self.state.steps >= self.cfg.max_steps;
        self.state.done = terminated || truncated;
        let reward = match self.cfg.reward {
            RewardMode::Dense => self.state.count as f64 - before as f64 - cost,
            RewardMode::Sparse if self.state.done => {
                self.state.count as f64 - self.state.base_count as f64 - self.state.spent
            }
            RewardMode::Sparse => 0.0,
        };
        self.write_obs(obs);
        Step { reward: reward as f32, terminated, truncated }
    }

    fn success(&self) -> bool {
        self.state.done && self.state.count == self.net.len()
    }

    fn masks_actions(&self) -> bool {
        true
    }

    /// Empty slots, unaffordable verbs and verbs that cannot change
    /// anything are masked ([`PowerEnv::can`]); `finish` never is.
    fn action_mask(&self, mask: &mut [bool]) {
        let verbs = self.layout.verbs();
        mask.fill(false);
        let (occupied, mut seen) = (self.occupied(), vec![false; self.grid.net.len()]);
        for (j, &k) in self.list.iter().enumerate() {
            let targets = self.targets_given(k, &occupied, &mut seen);
            for verb in 0..verbs {
                mask[j * verbs + verb] = self.can(k, verb, &targets);
            }
        }
        mask[self.finish_action()] = true;
    }

    fn physics(&self) -> Option<&dyn Physics> {
        Some(&self.physics)
    }

    fn slot_shape(&self) -> Option<crate::nn::SlotShape> {
        let l = self.layout;
        Some(crate::nn::SlotShape { slots: l.slots, block: l.block(), tail: ObsLayout::TAIL, verbs: l.verbs() })
    }

    fn episode_redraws(&self) -> u32 {
        self.state.episode_redraws
    }

    fn save_state(&self) -> Vec<u8> {
        crate::env::snapshot(&self.state)
    }

    fn load_state(&mut self, bytes: &[u8]) -> Result<()> {
        let state: State = crate::env::restore(bytes)?;
        if state.sensors.len() != self.grid.deployment.len()
            || state.sensors.iter().zip(&self.section_of).any(|(s, &section)| {
                s.site >= self.grid.net.len() || s.channel >= self.cfg.channels || s.section != section
            })
            || state.tried.len() != state.sensors.len()
        {
            return Err(Error::State("the saved sensors do not fit this network".into()));
        }
        self.state = state;
        self.rebuild()
    }
}

/// The measurement model as IMSM sees it. z: the per-unit voltages of the
/// grid's [`grid::Latent`] in rectangular coordinates, [Re z; Im z]: every
/// bus of a MATPOWER case, a feeder's nodes that a Kron reduction keeps
/// (IEEE 123: 101 of 278). φ: the readings of the work-list slots, as the
/// observation carries them. g(z) = H·E·z: each present, covered,
/// non-silent slot's rows of H at its bus (voltage rows, and current rows
/// from the network's admittances when the sensor reports currents), with E
/// rebuilding the eliminated nodes; zero elsewhere. Both are linear and
/// exact at every loading, so g is exact at every operating point; what it
/// does not know is the attack (an open line, false data, a false CT),
/// which is what surprise measures. It keeps the nominal taps, so while the
/// controls act it leaves out, in φ and in g alike, the current rows into a
/// regulated transformer ([`grid::Row::tapped`]): on IEEE 123 those were off
/// by up to 10⁴ times their base in 194 of 200 episodes.
#[derive(Clone, Debug)]
pub struct PowerPhysics {
    grid: Arc<Grid>,
    layout: ObsLayout,
    /// With `[intrinsic.physics] virtual_nodes = k`, z is k virtual nodes'
    /// weights and g = H·E·B (see [`virtual_nodes`]); otherwise z is the
    /// Kron latent.
    virtual_nodes: Option<Arc<VirtualNodes>>,
    /// The environment's config: whether the controls act (so that tapped
    /// rows are left out), and the loads and noise the prior comes from.
    cfg: Arc<PowerConfig>,
}

/// How many drawn episodes the exact posterior's prior is estimated from,
/// and their seed: every process estimates the same prior.
const PRIOR_DRAWS: usize = 1000;
const PRIOR_SEED: u64 = 0x5EED_0F13;
/// The largest latent an exact posterior is offered over: it costs two
/// d × d Cholesky factorisations a step.
pub const EXACT_MAX_LATENT: usize = 1024;

impl PowerPhysics {
    /// The physics of `cfg`'s environment, over `virtual_nodes` virtual
    /// nodes (0: the exact Kron latent).
    pub fn new(cfg: &PowerConfig, virtual_nodes: usize) -> Result<Self> {
        let mut p = PowerEnv::new(cfg.clone())?.physics;
        if virtual_nodes > 0 {
            p.virtual_nodes = Some(Arc::new(VirtualNodes::draw(&p.grid, cfg, virtual_nodes)?));
        }
        Ok(p)
    }

    /// The virtual nodes z stands for, if any.
    pub fn virtual_nodes(&self) -> Option<&VirtualNodes> {
        self.virtual_nodes.as_deref()
    }

    /// The latent z for per-unit grid states: the Kron latent as [Re; Im],
    /// or the virtual nodes' best (real) weights.
    pub fn latent_of(&self, states: &[c64]) -> Vec<f64> {
        match &self.virtual_nodes {
            Some(v) => v.weights(states),
            None => {
                let x = self.grid.latent.of(states);
                x.iter().map(|c| c.re).chain(x.iter().map(|c| c.im)).collect()
            }
        }
    }

    /// Whether g leaves `row` out (see [`PowerPhysics`]).
    fn left_out(&self, row: &grid::Row) -> bool {
        self.cfg.controls && row.tapped
    }

    /// The rows slot `j` of `obs` reads, if any.
    fn slot_rows(&self, obs: &[f32], j: usize) -> Option<&[grid::Row]> {
        let l = self.layout;
        let b = &obs[j * l.block()..(j + 1) * l.block()];
        if b[ObsLayout::PRESENT] < 0.5 || b[ObsLayout::SILENT] > 0.5 || b[l.covered()] < 0.5 {
            return None;
        }
        let site = site_of(b[ObsLayout::SITE], self.grid.net.len())?;
        // Over virtual nodes, the rows over the states (sparse) meet B.
        let rows = if self.virtual_nodes.is_some() { &self.grid.rows[site] } else { &self.grid.latent.rows[site] };
        Some(&rows.rows[..rows.shown(b[l.full()] > 0.5, l.rows)])
    }

    /// Calls `each(a, b, c)` for every term of a row over z, which adds
    /// c·(z_a + i·z_b) (c·z_a where `b` is `None`): the row's coefficients
    /// over the Kron latent's complex states, or those over the grid states
    /// through B onto the virtual nodes' real weights (repeats add up).
    fn terms(&self, row: &grid::Row, mut each: impl FnMut(usize, Option<usize>, c64)) {
        match &self.virtual_nodes {
            None => {
                let m = self.grid.latent.len();
                row.coeffs.iter().for_each(|&(i, c)| each(i as usize, Some(m + i as usize), c));
            }
            Some(v) => {
                for &(p, c) in &row.coeffs {
                    v.mode_row(p as usize).iter().enumerate().for_each(|(j, &b)| each(j, None, c * b));
                }
            }
        }
    }
}

impl Physics for PowerPhysics {
    fn feature_dim(&self) -> usize {
        self.layout.slots * 2 * self.layout.rows
    }

    fn latent_dim(&self) -> usize {
        self.virtual_nodes.as_ref().map_or(2 * self.grid.latent.len(), |v| v.len())
    }

    fn features(&self, obs: &[f32], phi: &mut [f32]) {
        let (l, w) = (self.layout, 2 * self.layout.rows);
        for j in 0..l.slots {
            let start = j * l.block() + l.readings();
            phi[j * w..(j + 1) * w].copy_from_slice(&obs[start..start + w]);
            for (r, _) in self.slot_rows(obs, j).into_iter().flatten().enumerate().filter(|(_, row)| self.left_out(row))
            {
                phi[j * w + 2 * r..j * w + 2 * r + 2].fill(0.0);
            }
        }
    }

    fn decode(&self, obs: &[f32], z: &[f64], phi: &mut [f64]) {
        let w = 2 * self.layout.rows;
        phi.fill(0.0);
        for j in 0..self.layout.slots {
            let Some(rows) = self.slot_rows(obs, j) else { continue };
            for (r, row) in rows.iter().enumerate().filter(|(_, row)| !self.left_out(row)) {
                let mut v = c64::new(0.0, 0.0);
                self.terms(row, |a, b, c| v += c * c64::new(z[a], b.map_or(0.0, |b| z[b])));
                phi[j * w + 2 * r] = v.re;
                phi[j * w + 2 * r + 1] = v.im;
            }
        }
    }

    fn jacobian(&self, obs: &[f32], _z: &[f64], jac: &mut [f64]) {
        let (w, d) = (2 * self.layout.rows, self.latent_dim());
        jac.fill(0.0);
        for j in 0..self.layout.slots {
            let Some(rows) = self.slot_rows(obs, j) else { continue };
            for (r, row) in rows.iter().enumerate().filter(|(_, row)| !self.left_out(row)) {
                let (re, im) = ((j * w + 2 * r) * d, (j * w + 2 * r + 1) * d);
                self.terms(row, |a, b, c| {
                    // c·(x + iy) = (c.re·x − c.im·y) + i(c.im·x + c.re·y)
                    jac[re + a] += c.re;
                    jac[im + a] += c.im;
                    if let Some(b) = b {
                        jac[re + b] -= c.im;
                        jac[im + b] += c.re;
                    }
                });
            }
        }
    }

    /// The spread of z over drawn episodes (loads and times as a reset
    /// draws them), with a small ridge: the loads drive fewer directions
    /// than z has, and the ridge keeps the prior proper, tighter in the
    /// others than any reading.
    fn gaussian_prior(&self) -> Result<Option<crate::env::GaussianPrior>> {
        if self.cfg.noise_std <= 0.0 {
            return Err(Error::config(
                "intrinsic.posterior",
                "an exact posterior needs reading noise, env.noise_std > 0",
            ));
        }
        let d = self.latent_dim();
        if d > EXACT_MAX_LATENT {
            return Err(Error::config(
                "intrinsic.posterior",
                format!(
                    "an exact posterior over {}'s {d} latents would cost two {d}×{d} factorisations a step; \
                     set [intrinsic.physics] virtual_nodes to at most {EXACT_MAX_LATENT}",
                    self.grid.name
                ),
            ));
        }
        let (states, _) = virtual_nodes::states(&self.grid, &self.cfg, PRIOR_DRAWS, PRIOR_SEED)?;
        let zs: Vec<Vec<f64>> = states.iter().map(|x| self.latent_of(x)).collect();
        let n = zs.len() as f64;
        let mean: Vec<f64> = (0..d).map(|i| zs.iter().map(|z| z[i]).sum::<f64>() / n).collect();
        let mut cov = vec![0.0; d * d];
        for z in &zs {
            let c: Vec<f64> = z.iter().zip(&mean).map(|(a, m)| a - m).collect();
            for (i, &ci) in c.iter().enumerate() {
                cov[i * d..(i + 1) * d].iter_mut().zip(&c).for_each(|(v, &cj)| *v += ci * cj / (n - 1.0));
            }
        }
        let ridge = 1e-4 * (0..d).map(|i| cov[i * d + i]).sum::<f64>() / d as f64 + 1e-12;
        (0..d).for_each(|i| cov[i * d + i] += ridge);
        Ok(Some(crate::env::GaussianPrior { mean, cov }))
    }

    /// The environment's reading error: circular Gaussian, σ·|t| in all,
    /// σ·|t|/√2 per component ([`NoiseRng`]), |t| estimated by the reading's
    /// own magnitude. Outliers are left out of the model, as an operator's
    /// least-squares estimator leaves them.
    fn reading_std(&self, _obs: &[f32], phi: &[f32], std: &mut [f64]) {
        for (s, p) in std.chunks_exact_mut(2).zip(phi.chunks_exact(2)) {
            let magnitude = f64::from(p[0]).hypot(f64::from(p[1])).max(1e-3);
            s.fill(self.cfg.noise_std * magnitude / std::f64::consts::SQRT_2);
        }
    }

    fn vjp(&self, obs: &[f32], _z: &[f64], r: &[f64], dz: &mut [f64]) {
        let w = 2 * self.layout.rows;
        dz.fill(0.0);
        for j in 0..self.layout.slots {
            let Some(rows) = self.slot_rows(obs, j) else { continue };
            for (k, row) in rows.iter().enumerate().filter(|(_, row)| !self.left_out(row)) {
                let (gr, gi) = (r[j * w + 2 * k], r[j * w + 2 * k + 1]);
                self.terms(row, |a, b, c| {
                    dz[a] += c.re * gr + c.im * gi;
                    if let Some(b) = b {
                        dz[b] += -c.im * gr + c.re * gi;
                    }
                });
            }
        }
    }
}
