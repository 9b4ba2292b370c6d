//! Sensor readings made from a solved network: PMUs and conventional
//! SCADA, each with seeded Gaussian noise and outliers.
//!
//! - A PMU at bus b reads the voltage phasor at b and the current phasor on
//!   every in-service branch at b, leaving b.
//! - SCADA at bus b reads |V_b|, the complex power injected at b, and the
//!   complex power flowing out of b on every branch at b.
//!
//! Noise is relative: a reading z of true value t is t + e with
//! e ~ σ·|t|·N(0, 1) (a circular complex Gaussian of total standard
//! deviation σ|t| for phasors and complex powers, a real one for |V|).
//! Relative, because instrument accuracy is specified as a fraction of the
//! reading (IEEE C37.118's total vector error, CT/VT accuracy classes),
//! and because flows span orders of magnitude, so one absolute σ in pu would
//! drown small flows and be negligible on large ones. A reading whose true
//! value is 0 (a zero-injection bus) is exact, as KCL makes it. With
//! probability `outlier_rate` a reading is an outlier: its error is scaled
//! by a factor drawn uniformly from `outlier_scale`.

use faer::c64;
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::feeder::Feeder;
use crate::linalg::czero;
use crate::matpower::ybus::Ybus;
use crate::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Noise {
    /// Relative standard deviation of a regular reading.
    pub sigma: f64,
    pub outlier_rate: f64,
    /// An outlier's error is this many times a regular one, drawn uniformly.
    pub outlier_scale: (f64, f64),
}

impl Default for Noise {
    fn default() -> Self {
        Self { sigma: 0.02, outlier_rate: 0.02, outlier_scale: (5.0, 10.0) }
    }
}

impl Noise {
    pub fn exact() -> Self {
        Self { sigma: 0.0, outlier_rate: 0.0, outlier_scale: (1.0, 1.0) }
    }

    pub fn validate(&self) -> Result<()> {
        let (lo, hi) = self.outlier_scale;
        if !(self.sigma.is_finite() && self.sigma >= 0.0) {
            return Err(Error::invalid("noise.sigma", format!("must be finite and ≥ 0, got {}", self.sigma)));
        }
        if !(0.0..=1.0).contains(&self.outlier_rate) {
            return Err(Error::invalid("noise.outlier_rate", format!("must be in [0, 1], got {}", self.outlier_rate)));
        }
        if !(lo.is_finite() && hi.is_finite() && 1.0 <= lo && lo <= hi) {
            return Err(Error::invalid("noise.outlier_scale", format!("must be 1 ≤ low ≤ high, got ({lo}, {hi})")));
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Quantity {
    /// Voltage phasor at `bus` (PMU).
    Voltage,
    /// Current phasor on branch `branch`, leaving `bus` (PMU).
    Current,
    /// Voltage magnitude at `bus` (SCADA); the value is real.
    VoltageMagnitude,
    /// Complex power injected at `bus` (SCADA).
    Injection,
    /// Complex power on branch `branch`, leaving `bus` (SCADA).
    Flow,
}

/// A noise-free reading.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Truth {
    pub quantity: Quantity,
    /// Index into [`Ybus::branches`] (or a feeder's [`Feeder::elements`]),
    /// for currents and flows.
    pub branch: Option<usize>,
    /// A feeder's node (one phase of the bus); `None` for a MATPOWER bus.
    pub node: Option<usize>,
    pub value: c64,
}

/// One PMU reading as a linear function of the voltages (bus voltages in
/// per unit for a MATPOWER case, node voltages in volts for a feeder):
/// Σ coeff·V over `coeffs`. Every PMU reading is one, which is what makes
/// a PMU's measurement model exact at every operating point.
#[derive(Clone, Debug, PartialEq)]
pub struct PmuRow {
    /// [`Quantity::Voltage`] or [`Quantity::Current`].
    pub quantity: Quantity,
    /// The branch (or element) a current flows into.
    pub branch: Option<usize>,
    /// A feeder's node; `None` for a MATPOWER bus.
    pub node: Option<usize>,
    pub coeffs: Vec<(usize, c64)>,
}

impl PmuRow {
    pub fn value(&self, v: &[c64]) -> c64 {
        self.coeffs.iter().map(|&(k, c)| c * v[k]).sum()
    }

    fn truth(&self, v: &[c64]) -> Truth {
        truth(self.quantity, self.branch, self.node, self.value(v))
    }
}

/// A PMU's rows at `bus` of a MATPOWER case: its voltage, then the current
/// leaving it into each in-service branch, in branch order.
pub fn pmu_rows(ybus: &Ybus, bus: usize) -> Vec<PmuRow> {
    let voltage =
        PmuRow { quantity: Quantity::Voltage, branch: None, node: None, coeffs: vec![(bus, c64::new(1.0, 0.0))] };
    let currents = ybus.branches.iter().enumerate().filter(|(_, b)| b.from == bus || b.to == bus).map(|(k, b)| {
        let coeffs =
            if b.from == bus { vec![(b.from, b.yff), (b.to, b.yft)] } else { vec![(b.from, b.ytf), (b.to, b.ytt)] };
        PmuRow { quantity: Quantity::Current, branch: Some(k), node: None, coeffs }
    });
    std::iter::once(voltage).chain(currents).collect()
}

/// The PMU rows at every bus of a feeder ([`FeederSnapshot::pmu`]'s
/// readings), in one pass over its elements.
pub fn feeder_pmu_rows(feeder: &Feeder) -> Vec<Vec<PmuRow>> {
    let buses = feeder.buses.len();
    let (mut nodes, mut elements) = (vec![Vec::new(); buses], vec![Vec::new(); buses]);
    feeder.nodes.iter().enumerate().for_each(|(n, &(b, _))| nodes[b].push(n));
    for (k, e) in feeder.elements.iter().enumerate() {
        let mut at = e.buses.clone();
        at.sort_unstable();
        at.dedup();
        if at.len() > 1 {
            at.into_iter().for_each(|b| elements[b].push(k));
        }
    }
    (0..buses).map(|b| rows_at(feeder, b, &nodes[b], &elements[b])).collect()
}

/// The PMU rows at one bus of a feeder.
pub fn pmu_rows_at(feeder: &Feeder, bus: usize) -> Vec<PmuRow> {
    let snap = FeederSnapshot { feeder, v: &[] };
    let (nodes, elements): (Vec<usize>, Vec<usize>) = (snap.nodes(bus).collect(), snap.branches(bus).collect());
    rows_at(feeder, bus, &nodes, &elements)
}

/// A PMU at `bus` with its `nodes` and the `elements` joining it to other
/// buses: each node's voltage, then for each element (skipping opened
/// ones, which carry nothing) the current into it from each node of the
/// bus, its conductors on one node summed (a split-phase winding pair).
fn rows_at(feeder: &Feeder, bus: usize, nodes: &[usize], elements: &[usize]) -> Vec<PmuRow> {
    let mut out: Vec<PmuRow> = nodes
        .iter()
        .map(|&n| PmuRow {
            quantity: Quantity::Voltage,
            branch: None,
            node: Some(n),
            coeffs: vec![(n, c64::new(1.0, 0.0))],
        })
        .collect();
    for &k in elements.iter().filter(|&&k| !feeder.elements[k].open) {
        let e = &feeder.elements[k];
        let mut on: Vec<usize> = e.nodes.iter().flatten().copied().filter(|&n| feeder.nodes[n].0 == bus).collect();
        on.sort_unstable();
        on.dedup();
        out.extend(on.into_iter().map(|n| PmuRow {
            quantity: Quantity::Current,
            branch: Some(k),
            node: Some(n),
            coeffs: admittance_row(feeder, k, n),
        }));
    }
    out
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reading {
    pub quantity: Quantity,
    pub bus: usize,
    /// Index into [`Ybus::branches`] (or [`Feeder::elements`]), for currents and flows.
    pub branch: Option<usize>,
    /// A feeder's node; `None` for a MATPOWER bus.
    pub node: Option<usize>,
    pub truth: c64,
    pub value: c64,
    /// The regular error's standard deviation for this reading, σ·|truth|.
    pub sigma: f64,
    pub outlier: bool,
}

/// A solved network: its admittances and bus voltages (per unit).
#[derive(Clone, Copy, Debug)]
pub struct Snapshot<'a> {
    pub ybus: &'a Ybus,
    pub v: &'a [c64],
}

impl Snapshot<'_> {
    /// The current leaving `bus` into branch `k`.
    fn current(&self, k: usize, bus: usize) -> c64 {
        let b = &self.ybus.branches[k];
        if b.from == bus {
            b.yff * self.v[b.from] + b.yft * self.v[b.to]
        } else {
            b.ytf * self.v[b.from] + b.ytt * self.v[b.to]
        }
    }

    fn incident(&self, bus: usize) -> impl Iterator<Item = usize> + '_ {
        self.ybus.branches.iter().enumerate().filter(move |(_, b)| b.from == bus || b.to == bus).map(|(k, _)| k)
    }

    /// The true values a PMU at `bus` reads.
    pub fn pmu(&self, bus: usize) -> Vec<Truth> {
        pmu_rows(self.ybus, bus).iter().map(|r| r.truth(self.v)).collect()
    }

    /// The true values SCADA at `bus` reads.
    pub fn scada(&self, bus: usize) -> Vec<Truth> {
        let injected: c64 = self.ybus.row(bus).map(|(j, y)| y * self.v[j]).sum();
        [
            truth(Quantity::VoltageMagnitude, None, None, c64::new(self.v[bus].norm(), 0.0)),
            truth(Quantity::Injection, None, None, self.v[bus] * injected.conj()),
        ]
        .into_iter()
        .chain(
            self.incident(bus).map(|k| truth(Quantity::Flow, Some(k), None, self.v[bus] * self.current(k, bus).conj())),
        )
        .collect()
    }

    /// Readings of PMUs at `pmus` and SCADA at `scada`, in that order, with
    /// noise drawn from `rng`.
    pub fn read(&self, pmus: &[usize], scada: &[usize], noise: &Noise, rng: &mut impl Rng) -> Vec<Reading> {
        read(pmus, scada, |b| self.pmu(b), |b| self.scada(b), noise, rng)
    }
}

/// A solved three-phase feeder. Its readings are per node (one phase of a
/// bus), in volts, amperes and volt-amperes; the noise is relative, so the
/// units do not change it.
/// - A PMU at a bus reads each node's voltage phasor, and for every element
///   joining the bus to another (line, switch, transformer, series
///   reactor) the current from each node into it.
/// - SCADA reads each node's |V|, its injected power (the current into
///   every element at the node, loads and the source excluded, which by
///   Kirchhoff's law is what loads and sources inject), and each such
///   element's power flow.
#[derive(Clone, Copy, Debug)]
pub struct FeederSnapshot<'a> {
    pub feeder: &'a Feeder,
    /// Node voltages, volts ([`super::feeder::FlowSolution::v`]).
    pub v: &'a [c64],
}

impl FeederSnapshot<'_> {
    /// The current into element `k` from each node of `bus` it touches,
    /// its conductors on one node summed (a split-phase winding pair).
    fn currents(&self, k: usize, bus: usize) -> Vec<(usize, c64)> {
        let f = self.feeder;
        let i = f.element_currents(k, self.v);
        let mut out: Vec<(usize, c64)> = Vec::new();
        for (node, current) in f.elements[k].nodes.iter().zip(i) {
            let Some(n) = *node else { continue };
            if f.nodes[n].0 != bus {
                continue;
            }
            match out.iter_mut().find(|(m, _)| *m == n) {
                Some((_, total)) => *total += current,
                None => out.push((n, current)),
            }
        }
        out.sort_by_key(|&(n, _)| n);
        out
    }

    fn nodes(&self, bus: usize) -> impl Iterator<Item = usize> + '_ {
        (0..self.feeder.nodes.len()).filter(move |&n| self.feeder.nodes[n].0 == bus)
    }

    /// Elements joining `bus` to another bus.
    fn branches(&self, bus: usize) -> impl Iterator<Item = usize> + '_ {
        self.feeder
            .elements
            .iter()
            .enumerate()
            .filter(move |(_, e)| e.buses.len() > 1 && e.buses.contains(&bus) && e.buses.iter().any(|&b| b != bus))
            .map(|(k, _)| k)
    }

    pub fn pmu(&self, bus: usize) -> Vec<Truth> {
        let (nodes, elements): (Vec<usize>, Vec<usize>) = (self.nodes(bus).collect(), self.branches(bus).collect());
        rows_at(self.feeder, bus, &nodes, &elements).iter().map(|r| r.truth(self.v)).collect()
    }

    pub fn scada(&self, bus: usize) -> Vec<Truth> {
        let mut out: Vec<Truth> = self
            .nodes(bus)
            .map(|n| truth(Quantity::VoltageMagnitude, None, Some(n), c64::new(self.v[n].norm(), 0.0)))
            .collect();
        out.extend(
            self.nodes(bus).map(|n| truth(Quantity::Injection, None, Some(n), self.v[n] * injected_at(self, n).conj())),
        );
        for k in self.branches(bus) {
            out.extend(
                self.currents(k, bus)
                    .into_iter()
                    .map(|(n, i)| truth(Quantity::Flow, Some(k), Some(n), self.v[n] * i.conj())),
            );
        }
        out
    }

    /// Readings of PMUs at buses `pmus` and SCADA at buses `scada`, in that
    /// order, with noise drawn from `rng`.
    pub fn read(&self, pmus: &[usize], scada: &[usize], noise: &Noise, rng: &mut impl Rng) -> Vec<Reading> {
        read(pmus, scada, |b| self.pmu(b), |b| self.scada(b), noise, rng)
    }
}

/// The readings of PMUs at `pmus` and SCADA at `scada` as a real function h
/// of the node voltages in rectangular coordinates, x = [Re V; Im V]
/// (length 2 × nodes): each complex reading is two rows (real part, then
/// imaginary), |V| one, in [`FeederSnapshot::read`]'s order. PMU rows are
/// linear in x; SCADA's |V| and powers are not, and [`MeasurementModel::jacobian`]
/// is their derivative at the snapshot's voltages, so that
/// h(x) ≈ h(x0) + H·(x − x0) near the operating point.
#[derive(Clone, Debug)]
pub struct MeasurementModel {
    /// (quantity, element, node) of each reading, in order.
    readings: Vec<Truth>,
    nodes: usize,
}

impl MeasurementModel {
    pub fn new(snap: &FeederSnapshot<'_>, pmus: &[usize], scada: &[usize]) -> Self {
        let readings =
            pmus.iter().flat_map(|&b| snap.pmu(b)).chain(scada.iter().flat_map(|&b| snap.scada(b))).collect();
        Self { readings, nodes: snap.feeder.nodes.len() }
    }

    /// Number of real rows of h.
    pub fn len(&self) -> usize {
        self.readings.iter().map(|t| if t.quantity == Quantity::VoltageMagnitude { 1 } else { 2 }).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.readings.is_empty()
    }

    /// h(x): the noise-free readings at voltages x.
    pub fn eval(&self, feeder: &Feeder, x: &[f64]) -> Vec<f64> {
        let v = phasors(x, self.nodes);
        let snap = FeederSnapshot { feeder, v: &v };
        let mut out = Vec::with_capacity(self.len());
        for t in &self.readings {
            let n = t.node.unwrap_or(0);
            let value = match t.quantity {
                Quantity::Voltage => v[n],
                Quantity::VoltageMagnitude => {
                    out.push(v[n].norm());
                    continue;
                }
                Quantity::Current => current_at(&snap, t.branch.unwrap_or(0), n),
                Quantity::Flow => v[n] * current_at(&snap, t.branch.unwrap_or(0), n).conj(),
                Quantity::Injection => v[n] * injected_at(&snap, n).conj(),
            };
            out.extend([value.re, value.im]);
        }
        out
    }

    /// ∂h/∂x at voltages x, as (row, column, value) triplets.
    pub fn jacobian(&self, feeder: &Feeder, x: &[f64]) -> Vec<(usize, usize, f64)> {
        let n_nodes = self.nodes;
        let v = phasors(x, n_nodes);
        let snap = FeederSnapshot { feeder, v: &v };
        let mut out = Vec::new();
        let mut row = 0;
        // d(a + jb) over x from complex derivatives dz/dV_m = y (z linear in V):
        // d Re = Re y·dRe V − Im y·dIm V, d Im = Im y·dRe V + Re y·dIm V.
        let linear = |out: &mut Vec<(usize, usize, f64)>, row: usize, terms: &[(usize, c64)], scale: c64| {
            for &(m, y) in terms {
                let y = y * scale;
                out.extend([
                    (row, m, y.re),
                    (row, n_nodes + m, -y.im),
                    (row + 1, m, y.im),
                    (row + 1, n_nodes + m, y.re),
                ]);
            }
        };
        for t in &self.readings {
            let n = t.node.unwrap_or(0);
            match t.quantity {
                Quantity::Voltage => {
                    out.extend([(row, n, 1.0), (row + 1, n_nodes + n, 1.0)]);
                }
                Quantity::VoltageMagnitude => {
                    let m = v[n].norm();
                    if m > 0.0 {
                        out.extend([(row, n, v[n].re / m), (row, n_nodes + n, v[n].im / m)]);
                    }
                    row += 1;
                    continue;
                }
                Quantity::Current => {
                    linear(&mut out, row, &admittance_row(feeder, t.branch.unwrap_or(0), n), c64::new(1.0, 0.0))
                }
                Quantity::Flow | Quantity::Injection => {
                    let (i, terms) = match t.quantity {
                        Quantity::Flow => {
                            let k = t.branch.unwrap_or(0);
                            (current_at(&snap, k, n), admittance_row(feeder, k, n))
                        }
                        _ => (injected_at(&snap, n), injection_row(feeder, n)),
                    };
                    // S = V·conj(I): dS = conj(I)·dV + V·conj(dI). With V = a + jb and
                    // I = c + jd: P = ac + bd, Q = bc − ad.
                    let (a, b, c, d) = (v[n].re, v[n].im, i.re, i.im);
                    out.extend([(row, n, c), (row, n_nodes + n, d), (row + 1, n, -d), (row + 1, n_nodes + n, c)]);
                    for &(m, y) in &terms {
                        // dc = Re y·dRe V_m − Im y·dIm V_m, dd = Im y·dRe V_m + Re y·dIm V_m.
                        let (dc_re, dc_im, dd_re, dd_im) = (y.re, -y.im, y.im, y.re);
                        out.extend([
                            (row, m, a * dc_re + b * dd_re),
                            (row, n_nodes + m, a * dc_im + b * dd_im),
                            (row + 1, m, b * dc_re - a * dd_re),
                            (row + 1, n_nodes + m, b * dc_im - a * dd_im),
                        ]);
                    }
                }
            }
            row += 2;
        }
        out
    }

    /// Hᵀ·r, for backpropagation through h.
    pub fn vjp(jacobian: &[(usize, usize, f64)], r: &[f64], columns: usize) -> Vec<f64> {
        let mut dx = vec![0.0; columns];
        for &(i, j, a) in jacobian {
            dx[j] += a * r[i];
        }
        dx
    }
}

fn phasors(x: &[f64], n: usize) -> Vec<c64> {
    (0..n).map(|k| c64::new(x[k], x[n + k])).collect()
}

/// The current into element `k` from node `n`.
fn current_at(snap: &FeederSnapshot<'_>, k: usize, n: usize) -> c64 {
    let bus = snap.feeder.nodes[n].0;
    snap.currents(k, bus).into_iter().find(|&(m, _)| m == n).map_or(czero(), |(_, i)| i)
}

/// The current into every element at node `n`.
fn injected_at(snap: &FeederSnapshot<'_>, n: usize) -> c64 {
    let bus = snap.feeder.nodes[n].0;
    (0..snap.feeder.elements.len())
        .filter(|&k| snap.feeder.elements[k].buses.contains(&bus))
        .map(|k| current_at(snap, k, n))
        .sum()
}

/// ∂I/∂V_m of the current into element `k` from node `n`: the element's
/// admittance summed over its conductors on n (rows) and on m (columns).
fn admittance_row(feeder: &Feeder, k: usize, n: usize) -> Vec<(usize, c64)> {
    let e = &feeder.elements[k];
    let mut out: Vec<(usize, c64)> = Vec::new();
    if e.open {
        return out;
    }
    let size = e.nodes.len();
    for a in (0..size).filter(|&a| e.nodes[a] == Some(n)) {
        for b in 0..size {
            let Some(m) = e.nodes[b] else { continue };
            match out.iter_mut().find(|(j, _)| *j == m) {
                Some((_, y)) => *y += e.y[a * size + b],
                None => out.push((m, e.y[a * size + b])),
            }
        }
    }
    out
}

fn injection_row(feeder: &Feeder, n: usize) -> Vec<(usize, c64)> {
    let bus = feeder.nodes[n].0;
    let mut out: Vec<(usize, c64)> = Vec::new();
    for k in (0..feeder.elements.len()).filter(|&k| feeder.elements[k].buses.contains(&bus)) {
        for (m, y) in admittance_row(feeder, k, n) {
            match out.iter_mut().find(|(j, _)| *j == m) {
                Some((_, total)) => *total += y,
                None => out.push((m, y)),
            }
        }
    }
    out
}

fn truth(quantity: Quantity, branch: Option<usize>, node: Option<usize>, value: c64) -> Truth {
    Truth { quantity, branch, node, value }
}

fn read(
    pmus: &[usize],
    scada: &[usize],
    pmu: impl Fn(usize) -> Vec<Truth>,
    meter: impl Fn(usize) -> Vec<Truth>,
    noise: &Noise,
    rng: &mut impl Rng,
) -> Vec<Reading> {
    let truths = pmus
        .iter()
        .flat_map(|&b| pmu(b).into_iter().map(move |t| (b, t)))
        .chain(scada.iter().flat_map(|&b| meter(b).into_iter().map(move |t| (b, t))));
    truths.map(|(bus, t)| noisy(bus, t, noise, rng)).collect()
}

fn noisy(bus: usize, t: Truth, noise: &Noise, rng: &mut impl Rng) -> Reading {
    let Truth { quantity, branch, node, value: truth } = t;
    let sigma = noise.sigma * truth.norm();
    // Draw every random number whatever the outcome, so that one reading's
    // outlier does not shift the stream for the rest.
    let outlier = rng.random::<f64>() < noise.outlier_rate;
    let scale = rng.random_range(noise.outlier_scale.0..=noise.outlier_scale.1);
    let (a, b): (f64, f64) = (StandardNormal.sample(rng), StandardNormal.sample(rng));
    let k = if outlier { scale } else { 1.0 };
    let error = if quantity == Quantity::VoltageMagnitude {
        c64::new(sigma * k * a, 0.0)
    } else {
        c64::new(a, b) * (sigma * k / std::f64::consts::SQRT_2)
    };
    Reading { quantity, bus, branch, node, truth, value: truth + error, sigma, outlier }
}

#[cfg(test)]
mod tests;
