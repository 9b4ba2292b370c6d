//! A three-phase distribution feeder built from an OpenDSS script, and its
//! unbalanced power flow.
//!
//! The model is OpenDSS's: every element is a primitive admittance matrix
//! between its conductors, in siemens, and conductors map to the nodes
//! `bus.phase` (node 0 is ground). The loaded flow is a current-injection
//! fixed point on the node admittance matrix Y (the network and the
//! source's Thévenin admittance) and the loads' currents, iterated with a
//! real Jacobian ([`super::chord`]) that a solve goes on with from the last
//! one while the network stands, as OpenDSS keeps its factored Y. Regulator
//! taps are then moved as OpenDSS's static control mode moves them
//! (`RegControl`, below) and the flow re-solved until no control acts.
//!
//! Modelled: `Vsource`/`Circuit`, `Line` (line codes with matrix or
//! sequence data, `units`, `switch=yes`), `Transformer` (wye/delta, taps,
//! `wdg=`, `buses=[…]`-style arrays), `Load` (models 1–5: constant power,
//! impedance and current, the motor and CVR models; kW given by kW and pf,
//! kW and kvar, kVA and pf, or allocated as `xfkVA × AllocationFactor`;
//! others as constant power, with a note), `Capacitor`, `RegControl`.
//! Every load can carry its own multiplier ([`Feeder::set_load_factors`]).
//! Elements it does not model are listed in [`Feeder::notes`] with
//! file:line, once per class.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{Arc, OnceLock};

use faer::c64;

use super::chord::{Assembly, Carry};
use super::control::{CapAction, build_capcontrol, build_regulator};
pub use super::control::{CapControl, Capacitor, Regulator};
use super::dss::{self, Object, Prop, Script, Span};
use super::geometry;
use super::profile::Profile;
pub use super::transformer::{Transformer, Winding};
use crate::{Error, Result};

const SQRT3: f64 = 1.732_050_807_568_877_2;

/// Largest change of any node voltage between iterations, relative to its
/// magnitude (or 1 V), at which the flow has converged. OpenDSS's default is
/// 1e-4; tighter than 1e-8 runs into round-off where a winding floats on
/// nothing but its anti-float admittance (a delta secondary).
const TOLERANCE: f64 = 1e-8;
/// The same for the flows controls decide on before they settle: 1e-6 of
/// 120 V is 0.1 mV, against bands of volts (OpenDSS decides at 1e-4).
const CONTROL_TOLERANCE: f64 = 1e-6;
const MAX_ITERATIONS: usize = 100;

/// Admittance from every node to ground, siemens: keeps Y regular where a
/// node would float (a delta secondary with nothing grounded on it).
pub const ANTI_FLOAT: f64 = 1e-12;

pub(super) fn czero() -> c64 {
    c64::new(0.0, 0.0)
}

pub(super) fn err(at: &Span, reason: String) -> Error {
    Error::Parse { file: at.file.clone(), line: at.line, reason }
}

/// An armed regulator control: the delay it was armed with, and the
/// change it wants now (V); an armed capacitor control's delay and action.
type ArmedTap = Option<(f64, f64)>;
type ArmedCap = Option<(f64, CapAction)>;

/// A conductor's node: `None` is ground.
pub type Node = Option<usize>;

/// An element as the solver sees it: a primitive admittance between nodes.
#[derive(Clone, Debug)]
pub struct Element {
    /// `class.name`.
    pub name: String,
    pub nodes: Vec<Node>,
    /// Row-major, `nodes.len()` square, siemens.
    pub y: Vec<c64>,
    /// The bus of each terminal, for topology (lines and transformers have two).
    pub buses: Vec<usize>,
    /// Opened by `Open class.name`: its buses stay, it carries nothing.
    pub open: bool,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LoadModel {
    ConstantPower,
    ConstantImpedance,
    ConstantCurrent,
    /// OpenDSS's model 4 (and model 3, the motor, as `watts = 0, vars = 2`):
    /// within [vmin, vmax], P = P₀·vᵂ and Q = Q₀·vⱽ at per-unit voltage v;
    /// outside, the constant-power load's impedances.
    Exponential {
        watts: f64,
        vars: f64,
    },
}

/// One load branch: between two nodes (wye: node and neutral/ground; delta: two phases).
#[derive(Clone, Debug)]
pub struct LoadBranch {
    pub name: String,
    pub from: Node,
    pub to: Node,
    /// Rated complex power, VA, and rated voltage across the branch, V.
    pub s: c64,
    pub v_base: f64,
    pub model: LoadModel,
    pub vmin: f64,
    pub vmax: f64,
    /// Below this (per unit) the load is its rated admittance (`vlowpu`).
    pub vlow: f64,
    /// Whether the load multiplier scales it: OpenDSS's `status=variable`
    /// (the default), not `fixed` or `exempt`.
    pub scaled: bool,
    /// This load's own multiplier ([`Feeder::set_load_factors`]), on top of
    /// the global one; 1 as read.
    pub factor: f64,
}

/// `vm` to the power `e`, by multiplication for the small integers CVR
/// exponents mostly are (ckt7's vars are 3): a `powf` was a fifth of a
/// ckt7 step.
fn power(vm: f64, e: f64) -> f64 {
    match e {
        0.0 => 1.0,
        1.0 => vm,
        2.0 => vm * vm,
        3.0 => vm * vm * vm,
        _ => vm.powf(e),
    }
}

/// (vm^a, vm^b) with one logarithm between them: a CVR load's two `powf`s
/// were a tenth of a drift step on ckt7.
fn powers(vm: f64, a: f64, b: f64) -> (f64, f64) {
    let simple = |e: f64| [0.0, 1.0, 2.0, 3.0].contains(&e);
    if simple(a) && simple(b) {
        return (power(vm, a), power(vm, b));
    }
    let ln = vm.ln();
    let raise = |e: f64| if simple(e) { power(vm, e) } else { (e * ln).exp() };
    (raise(a), raise(b))
}

impl LoadBranch {
    fn y_rated(&self) -> c64 {
        self.s.conj() / (self.v_base * self.v_base)
    }

    /// The current drawn from `from` to `to` at branch voltage `v`, with
    /// OpenDSS's voltage limits: outside [vmin, vmax] constant power and
    /// constant current become an impedance that matches at the limit; from
    /// vmin down to vlow the current magnitude falls linearly to the rated
    /// admittance's, and below vlow the load is that admittance.
    pub(super) fn current(&self, v: c64) -> c64 {
        let vm = v.norm_sqr().sqrt() / self.v_base;
        let y = self.y_rated();
        // The current at the lower limit, per unit of the rated current.
        let at_vmin = match self.model {
            LoadModel::ConstantImpedance => return y * v,
            LoadModel::ConstantPower | LoadModel::Exponential { .. } => 1.0 / self.vmin,
            LoadModel::ConstantCurrent => 1.0,
        };
        if vm <= self.vlow {
            return y * v;
        }
        if vm <= self.vmin {
            let i = self.vlow + (at_vmin - self.vlow) * (vm - self.vlow) / (self.vmin - self.vlow);
            return y * (i / vm) * v;
        }
        match self.model {
            LoadModel::ConstantPower | LoadModel::Exponential { .. } if vm > self.vmax => {
                y / (self.vmax * self.vmax) * v
            }
            LoadModel::ConstantCurrent if vm > self.vmax => y / self.vmax * v,
            LoadModel::ConstantPower => (self.s / v).conj(),
            LoadModel::Exponential { watts, vars } => {
                let (pa, pb) = powers(vm, watts, vars);
                (c64::new(self.s.re * pa, self.s.im * pb) / v).conj()
            }
            _ => (self.s / v).conj() * vm,
        }
    }

    /// The real 2×2 derivative of [`LoadBranch::current`] at `v`, in closed
    /// form, region by region as `current` draws: rows (Re I, Im I) over
    /// columns (Re v, Im v). A Jacobian used to take it by central
    /// differences, four `current`s a load, two `powf`s each on a CVR load.
    pub(super) fn derivative(&self, v: c64) -> [f64; 4] {
        let i = c64::new(0.0, 1.0);
        let block = |dx: c64, dy: c64| [dx.re, dy.re, dx.im, dy.im];
        let linear = |y: c64| block(y, i * y);
        let norm2 = v.norm_sqr();
        let vm = norm2.sqrt() / self.v_base;
        let y = self.y_rated();
        let at_vmin = match self.model {
            LoadModel::ConstantImpedance => return linear(y),
            LoadModel::ConstantPower | LoadModel::Exponential { .. } => 1.0 / self.vmin,
            LoadModel::ConstantCurrent => 1.0,
        };
        if vm <= self.vlow {
            return linear(y);
        }
        // vm's gradient over (Re v, Im v), as a complex number.
        let grad = v * (vm / norm2);
        if vm <= self.vmin {
            // I = y·g(vm)·v with g = i(vm)/vm and i linear in vm.
            let slope = (at_vmin - self.vlow) / (self.vmin - self.vlow);
            let i_vm = self.vlow + slope * (vm - self.vlow);
            let g = i_vm / vm;
            let dg = (slope * vm - i_vm) / (vm * vm);
            return block(y * (g + v * dg * grad.re), y * (i * g + v * dg * grad.im));
        }
        let (a, b) = match self.model {
            LoadModel::ConstantPower | LoadModel::Exponential { .. } if vm > self.vmax => {
                return linear(y / (self.vmax * self.vmax));
            }
            LoadModel::ConstantCurrent if vm > self.vmax => return linear(y / self.vmax),
            LoadModel::Exponential { watts, vars } => (watts, vars),
            LoadModel::ConstantCurrent => (1.0, 1.0),
            _ => (0.0, 0.0),
        };
        // I = conj(S(vm)) / conj(v), S(vm) = P·vm^a + jQ·vm^b.
        let (pa, pb) = powers(vm, a, b);
        let s_vm = c64::new(self.s.re * pa, self.s.im * pb).conj();
        let ds = c64::new(self.s.re * a * pa, self.s.im * b * pb).conj() / vm;
        let vc = v.conj();
        let over = s_vm / (vc * vc);
        block(ds * grad.re / vc - over, ds * grad.im / vc + i * over)
    }
}

#[derive(Clone, Debug)]
pub struct Source {
    pub nodes: Vec<Node>,
    /// Thévenin admittance (phases square) and open-circuit voltages.
    pub y: Vec<c64>,
    pub e: Vec<c64>,
}

#[derive(Clone, Debug)]
pub struct Feeder {
    pub name: String,
    /// Bus names, lower case, in order of first mention.
    pub buses: Vec<String>,
    /// Every non-ground node: (bus, phase number).
    pub nodes: Vec<(usize, u8)>,
    pub elements: Vec<Element>,
    pub loads: Vec<LoadBranch>,
    /// Each load, generator or PV system as the file names it (`load.x`),
    /// with the range of its branches in [`Feeder::loads`].
    pub load_groups: Vec<(String, std::ops::Range<usize>)>,
    /// Each load group's `yearly=` shape, an index into [`Feeder::shapes`]
    /// (`None` for a generator, or a load without one).
    pub yearly: Vec<Option<usize>>,
    /// The script's `LoadShape`s by lower-case name, at 15-minute steps
    /// over a year; shared by clones. A snapshot solve does not read them.
    pub shapes: Arc<Vec<(String, Profile)>>,
    pub transformers: Vec<Transformer>,
    pub regulators: Vec<Regulator>,
    pub capacitors: Vec<Capacitor>,
    pub capcontrols: Vec<CapControl>,
    pub source: Source,
    /// `Set VoltageBases`, kV line to line.
    pub voltage_bases: Vec<f64>,
    pub frequency: f64,
    /// What was read and not modelled, with file:line, once per kind.
    pub notes: Vec<String>,
    pub max_control_iterations: usize,
    /// `Set ControlMode=Off`: solve at the present taps and capacitor states.
    pub controls_off: bool,
    /// Where Y's and the Jacobian's entries land in their sparse factors
    /// ([`super::chord`]): made at the first solve, shared by clones.
    assembly: Arc<OnceLock<Assembly>>,
    /// The last solution, where the next solve starts (as OpenDSS's does)...
    last: Option<Vec<c64>>,
    /// ...and the factored J it ended with, which the next goes on with
    /// (as OpenDSS keeps its factored Y). [`Feeder::set_warm_start`] drops
    /// it, so that a solve from a given start gives the same bits wherever
    /// it runs.
    carry: Option<Carry>,
    /// Each bus's voltage base, kV line to line, fixed at the first solve.
    bus_kv: Option<Vec<f64>>,
    /// Scales every load's power, as OpenDSS's `Set LoadMult`.
    load_multiplier: f64,
    /// Capacitor controls that have opened their bank: a reclose waits
    /// for the dead time (static mode's clock stands still).
    pub(super) cap_opened: Vec<bool>,
}

/// A converged power flow.
#[derive(Clone, Debug)]
pub struct FlowSolution {
    /// Node voltages, volts, by node index.
    pub v: Vec<c64>,
    /// Per-unit magnitude of each node on its bus's voltage base.
    pub vm_pu: Vec<f64>,
    pub iterations: usize,
    /// Times the flow's Jacobian was factored: 0 when it went on with the
    /// last solve's (a load change; see [`Feeder::set_warm_start`]).
    pub factorizations: usize,
    pub control_iterations: usize,
    /// Tap position of each regulator, in steps from neutral.
    pub taps: Vec<i32>,
    /// Every control action, in order (OpenDSS's event log).
    pub events: Vec<ControlEvent>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ControlEvent {
    pub iteration: usize,
    /// `regcontrol.x: 3 taps to 1.01875`, `capcontrol.y: capacitor.z off`.
    pub action: String,
}

pub(super) struct Builder {
    buses: Vec<String>,
    bus_index: BTreeMap<String, usize>,
    nodes: Vec<(usize, u8)>,
    node_index: BTreeMap<(usize, u8), usize>,
    notes: Vec<String>,
    noted: std::collections::BTreeSet<String>,
}

impl Builder {
    fn bus(&mut self, name: &str) -> usize {
        let name = name.to_ascii_lowercase();
        if let Some(&b) = self.bus_index.get(&name) {
            return b;
        }
        self.buses.push(name.clone());
        self.bus_index.insert(name, self.buses.len() - 1);
        self.buses.len() - 1
    }

    fn node(&mut self, bus: usize, phase: u8) -> Node {
        if phase == 0 {
            return None;
        }
        if let Some(&n) = self.node_index.get(&(bus, phase)) {
            return Some(n);
        }
        self.nodes.push((bus, phase));
        self.node_index.insert((bus, phase), self.nodes.len() - 1);
        Some(self.nodes.len() - 1)
    }

    /// `name.1.2.3`: the bus and its conductors' nodes. A conductor not
    /// named takes its default, as in OpenDSS: its own number up to the
    /// phase count, ground (0) beyond it, so `bus2=x.1.2` on a three-phase
    /// line is `x.1.2.3` (dss-python's `NodeOrder`), not a grounded phase.
    pub(super) fn terminal(&mut self, spec: &Prop, conductors: usize, phases: usize) -> Result<(usize, Vec<Node>)> {
        let mut parts = spec.value.split('.');
        let name = parts.next().unwrap_or_default();
        if name.is_empty() {
            return Err(err(&spec.at, format!("`{}={}`: empty bus name", spec.key, spec.value)));
        }
        let given: Vec<u8> = parts
            .map(|p| {
                p.parse::<u8>()
                    .map_err(|_| err(&spec.at, format!("`{}={}`: node `{p}` is not a number", spec.key, spec.value)))
            })
            .collect::<Result<_>>()?;
        let bus = self.bus(name);
        let phases: Vec<u8> = (0..conductors)
            .map(|k| match given.get(k) {
                Some(&p) => p,
                None if k < phases => k as u8 + 1,
                None => 0,
            })
            .collect();
        let nodes = phases.iter().map(|&p| self.node(bus, p)).collect();
        Ok((bus, nodes))
    }

    fn note(&mut self, kind: &str, text: String) {
        if self.noted.insert(kind.to_string()) {
            self.notes.push(text);
        }
    }
}

fn num(o: &Object, key: &str, default: f64) -> Result<f64> {
    o.get(key).map_or(Ok(default), dss::number)
}

fn yes(p: &Prop) -> bool {
    matches!(p.value.to_ascii_lowercase().chars().next(), Some('y' | 't'))
}

/// Inverse of a small dense complex matrix, naming the element when it is singular.
fn invert_or(n: usize, m: &[c64], at: &Span, what: &str) -> Result<Vec<c64>> {
    invert(n, m).ok_or_else(|| err(at, format!("{what}: singular impedance matrix")))
}

/// Inverse of a small dense complex matrix (Gauss–Jordan, partial pivoting).
pub(super) fn invert(n: usize, m: &[c64]) -> Option<Vec<c64>> {
    let mut a = m.to_vec();
    let mut inv: Vec<c64> = (0..n * n).map(|k| if k / n == k % n { c64::new(1.0, 0.0) } else { czero() }).collect();
    for col in 0..n {
        let piv = (col..n).max_by(|&i, &j| a[i * n + col].norm().total_cmp(&a[j * n + col].norm())).unwrap_or(col);
        if a[piv * n + col].norm() < 1e-300 {
            return None;
        }
        for k in 0..n {
            a.swap(col * n + k, piv * n + k);
            inv.swap(col * n + k, piv * n + k);
        }
        let d = a[col * n + col];
        for k in 0..n {
            a[col * n + k] /= d;
            inv[col * n + k] /= d;
        }
        for r in (0..n).filter(|&r| r != col) {
            let f = a[r * n + col];
            if f != czero() {
                for k in 0..n {
                    let (pa, pi) = (a[col * n + k], inv[col * n + k]);
                    a[r * n + k] -= f * pa;
                    inv[r * n + k] -= f * pi;
                }
            }
        }
    }
    Some(inv)
}

/// Metres per length unit.
pub(super) fn unit_length(unit: &str, at: &Span) -> Result<Option<f64>> {
    Ok(Some(match unit.to_ascii_lowercase().as_str() {
        "none" | "" => return Ok(None),
        "mi" => 1609.344,
        "kft" => 304.8,
        "km" => 1000.0,
        "m" => 1.0,
        "ft" => 0.3048,
        "in" => 0.0254,
        "cm" => 0.01,
        "mm" => 0.001,
        other => return Err(err(at, format!("units={other}: expected none, mi, kft, km, m, ft, in, cm or mm"))),
    }))
}

/// Series impedance and shunt capacitance per unit length (ohm, nF), with the length unit.
struct PerLength {
    phases: usize,
    z: Vec<c64>,
    c: Vec<f64>,
    unit: Option<f64>,
    /// r1 x1 r0 x0 c1 c0, when the data came from sequence components: a
    /// line of another phase count then recomputes its matrices from them.
    seq: Option<[f64; 6]>,
}

/// Reads impedance data from a linecode or a line's own properties, in order,
/// as OpenDSS does (a later `r1` overrides an earlier matrix and vice versa).
fn per_length(obj: &Object, phases: usize, base: Option<&PerLength>) -> Result<PerLength> {
    // A sequence-data line code takes the line's phase count (OpenDSS
    // recomputes its matrices); a matrix line code keeps its own.
    let mut n = base.map_or(phases, |b| if b.seq.is_some() { phases } else { b.phases });
    let seq0 = base.and_then(|b| b.seq).unwrap_or([0.058, 0.1206, 0.1784, 0.4047, 3.4, 1.6]);
    let (mut seq, mut r, mut x, mut c) = (seq0, None, None, None);
    let mut seq_given = base.is_none();
    let mut unit = base.and_then(|b| b.unit);
    for p in &obj.props {
        match p.key.as_str() {
            "nphases" => n = dss::number(p)? as usize,
            "r1" => (seq[0], seq_given) = (dss::number(p)?, true),
            "x1" => (seq[1], seq_given) = (dss::number(p)?, true),
            "r0" => (seq[2], seq_given) = (dss::number(p)?, true),
            "x0" => (seq[3], seq_given) = (dss::number(p)?, true),
            "c1" => (seq[4], seq_given) = (dss::number(p)?, true),
            "c0" => (seq[5], seq_given) = (dss::number(p)?, true),
            "rmatrix" => r = Some((dss::matrix(p)?, p.at.clone())),
            "xmatrix" => x = Some((dss::matrix(p)?, p.at.clone())),
            "cmatrix" => c = Some((dss::matrix(p)?, p.at.clone())),
            "units" if obj.class == "linecode" => unit = unit_length(&p.value, &p.at)?,
            "switch" if yes(p) => {
                (seq, seq_given) = ([1.0, 1.0, 1.0, 1.0, 1.1, 1.0], true);
            }
            _ => {}
        }
    }
    let matrices = r.is_some() || x.is_some();
    if matrices {
        let mut z = vec![czero(); n * n];
        let mut cap = vec![0.0; n * n];
        for (m, part) in [(&r, 0), (&x, 1), (&c, 2)] {
            if let Some(((order, vals), at)) = m {
                if *order != n {
                    return Err(err(at, format!("matrix of order {order} for {n} phases")));
                }
                for k in 0..n * n {
                    match part {
                        0 => z[k].re = vals[k],
                        1 => z[k].im = vals[k],
                        _ => cap[k] = vals[k],
                    }
                }
            }
        }
        return Ok(PerLength { phases: n, z, c: cap, unit, seq: None });
    }
    // OpenDSS gives a one-phase line with sequence data its positive-sequence
    // impedance Z1 and C1, not (2·Z1 + Z0)/3; a wider line from a one-phase
    // sequence code grows that 1 × 1 matrix with Z1 on the new diagonal and
    // no mutual terms (checked against dss-python 0.15.7).
    let line = obj.class == "line";
    let from_one_phase_code = !seq_given && base.is_some_and(|b| b.phases == 1 && b.seq.is_some());
    if let Some(b) = base.filter(|b| !seq_given && (b.seq.is_none() || (b.phases == n && !(line && n == 1)))) {
        return Ok(PerLength { phases: b.phases, z: b.z.clone(), c: b.c.clone(), unit: b.unit, seq: b.seq });
    }
    let (z1, z0) = (c64::new(seq[0], seq[1]), c64::new(seq[2], seq[3]));
    let (zs, zm, cs, cm) = if line && (n == 1 || from_one_phase_code) {
        (z1, czero(), seq[4], 0.0)
    } else {
        ((z1 * 2.0 + z0) / 3.0, (z0 - z1) / 3.0, (2.0 * seq[4] + seq[5]) / 3.0, (seq[5] - seq[4]) / 3.0)
    };
    let z = (0..n * n).map(|k| if k / n == k % n { zs } else { zm }).collect();
    let cap = (0..n * n).map(|k| if k / n == k % n { cs } else { cm }).collect();
    Ok(PerLength { phases: n, z, c: cap, unit, seq: Some(seq) })
}

/// The impedance a line takes from `geometry=` or `spacing=` + `wires=`,
/// when that is the last way its impedance was given (OpenDSS lets a later
/// `linecode=`, sequence or matrix value, or `switch=yes` replace it).
fn line_geometry(
    o: &Object,
    geometries: &BTreeMap<String, geometry::Geometry>,
    spacings: &BTreeMap<String, geometry::Spacing>,
    wires: &BTreeMap<String, geometry::Wire>,
    frequency: f64,
) -> Result<Option<PerLength>> {
    const OTHERS: [&str; 13] =
        ["linecode", "r1", "x1", "r0", "x0", "c1", "c0", "b1", "b0", "rmatrix", "xmatrix", "cmatrix", "switch"];
    let last =
        |keys: &[&str]| o.props.iter().rposition(|p| keys.contains(&p.key.as_str()) && (p.key != "switch" || yes(p)));
    let geometry_at = last(&["geometry", "spacing", "wires", "cncables", "tscables"]);
    let other_at = last(&OTHERS);
    let Some(at) = geometry_at.filter(|&g| other_at.is_none_or(|k| k < g)) else { return Ok(None) };
    let p = &o.props[at];
    let g = match p.key.as_str() {
        "geometry" => geometries
            .get(&p.value.to_ascii_lowercase())
            .ok_or_else(|| err(&p.at, format!("geometry={}: no such LineGeometry", p.value)))?
            .clone(),
        "cncables" | "tscables" => {
            return Err(err(&p.at, format!("line.{}: {} (cable constants) is not supported", o.name, p.key)));
        }
        _ => {
            let (Some(s), Some(w)) = (o.get("spacing"), o.get("wires")) else {
                return Err(err(&p.at, format!("line.{}: spacing= and wires= go together", o.name)));
            };
            let spacing = spacings
                .get(&s.value.to_ascii_lowercase())
                .ok_or_else(|| err(&s.at, format!("spacing={}: no such LineSpacing", s.value)))?;
            geometry::from_spacing(spacing, w, wires)?
        }
    };
    let rho = num(o, "rho", 100.0)?;
    if rho <= 0.0 {
        return Err(err(&o.at, format!("line.{}: rho must be > 0", o.name)));
    }
    let model = o.get("earthmodel").map_or(Ok(geometry::EarthModel::Deri), geometry::EarthModel::parse)?;
    let (phases, z, c) = geometry::per_metre(&g, frequency, rho, model);
    Ok(Some(PerLength { phases, z, c, unit: Some(1.0), seq: None }))
}

impl Feeder {
    pub fn load(path: &Path) -> Result<Self> {
        Self::from_script(&Script::load(path)?)
    }

    pub fn from_script(script: &Script) -> Result<Self> {
        let objects = dss::resolve_like(script)?;
        let mut b = Builder {
            buses: Vec::new(),
            bus_index: BTreeMap::new(),
            nodes: Vec::new(),
            node_index: BTreeMap::new(),
            notes: script.notes.clone(),
            noted: Default::default(),
        };
        for p in &script.options {
            let why = match p.key.as_str() {
                "defaultbasefrequency"
                | "voltagebases"
                | "maxcontroliter"
                | "controlmode"
                | "loadmult"
                | "earthmodel" => continue,
                "maxiterations" | "tolerance" => "the solver always converges to 1e-8 within 100 iterations",
                "mode" if p.value.eq_ignore_ascii_case("snapshot") => continue,
                _ => "it is not modelled",
            };
            b.note(&format!("set {}", p.key), format!("{}: `Set {}={}` is ignored: {why}", p.at, p.key, p.value));
        }
        let frequency = script.option("defaultbasefrequency").map_or(Ok(60.0), dss::number)?;
        let omega = 2.0 * std::f64::consts::PI * frequency;
        let mut codes: BTreeMap<String, PerLength> = BTreeMap::new();
        for o in objects.iter().filter(|o| o.class == "linecode") {
            for p in ["b1", "b0"].iter().filter_map(|k| o.get(k)) {
                let text = format!("{}: linecode `{}=` (susceptance) is not modelled; give c1/c0 in nF", p.at, p.key);
                b.note("line b1", text);
            }
            codes.insert(o.name.clone(), per_length(o, 3, None)?);
        }
        let wires = objects
            .iter()
            .filter(|o| o.class == "wiredata")
            .map(|o| Ok((o.name.clone(), geometry::wire(o)?)))
            .collect::<Result<BTreeMap<_, _>>>()?;
        let spacings = objects
            .iter()
            .filter(|o| o.class == "linespacing")
            .map(|o| Ok((o.name.clone(), geometry::spacing(o)?)))
            .collect::<Result<BTreeMap<_, _>>>()?;
        let geometries = objects
            .iter()
            .filter(|o| o.class == "linegeometry")
            .map(|o| Ok((o.name.clone(), geometry::geometry(o, &wires, &spacings)?)))
            .collect::<Result<BTreeMap<_, _>>>()?;
        let xfmr_codes: BTreeMap<String, Object> =
            objects.iter().filter(|o| o.class == "xfmrcode").map(|o| (o.name.clone(), o.clone())).collect();
        let (mut elements, mut loads, mut transformers, mut regulators) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut capacitors, mut capcontrols) = (Vec::new(), Vec::new());
        let mut load_groups = Vec::new();
        let mut source = None;
        let mut name = String::from("circuit");
        let (mut yearly, mut shapes) = (Vec::new(), Vec::new());
        for o in objects.iter().filter(|o| o.class == "loadshape") {
            shapes.push((o.name.to_ascii_lowercase(), build_shape(o, &mut b)?));
        }
        for o in &objects {
            if o.get("enabled").is_some_and(|p| !yes(p)) {
                continue;
            }
            match o.class.as_str() {
                "circuit" | "vsource" => {
                    if o.class == "circuit" {
                        name.clone_from(&o.name);
                    } else if source.is_some() {
                        b.note("vsource", format!("{}: a second Vsource is not modelled", o.at));
                        continue;
                    }
                    source = Some(build_source(o, &mut b)?);
                }
                "linecode" | "xfmrcode" | "wiredata" | "linespacing" | "linegeometry" | "loadshape" => {}
                "line" => {
                    for p in ["b1", "b0"].iter().filter_map(|k| o.get(k)) {
                        let text =
                            format!("{}: line `{}=` (susceptance) is not modelled; give c1/c0 in nF", p.at, p.key);
                        b.note("line b1", text);
                    }
                    let code = match o.get("linecode") {
                        Some(p) => Some(
                            codes
                                .get(&p.value.to_ascii_lowercase())
                                .ok_or_else(|| err(&p.at, format!("linecode={}: no such LineCode", p.value)))?,
                        ),
                        None => None,
                    };
                    let from_geometry = line_geometry(o, &geometries, &spacings, &wires, frequency)?;
                    let given = o.get("phases").map(|p| dss::number(p).map(|v| v as usize)).transpose()?;
                    let phases = match &from_geometry {
                        Some(g) => match given {
                            Some(p) if p != g.phases => {
                                return Err(err(
                                    &o.at,
                                    format!(
                                        "line.{}: phases={p}, but its geometry has {} conductors",
                                        o.name, g.phases
                                    ),
                                ));
                            }
                            _ => g.phases,
                        },
                        None => given.unwrap_or(code.map_or(3, |c| c.phases)),
                    };
                    let data = match from_geometry {
                        Some(g) => g,
                        None => per_length(o, phases, code)?,
                    };
                    if data.phases != phases {
                        return Err(err(
                            &o.at,
                            format!("line.{} has {phases} phases, its line code {}", o.name, data.phases),
                        ));
                    }
                    let mut length = 1.0;
                    let mut unit = None;
                    for p in &o.props {
                        match p.key.as_str() {
                            "length" => length = dss::number(p)?,
                            "units" => unit = unit_length(&p.value, &p.at)?,
                            "switch" if yes(p) => (length, unit) = (0.001, None),
                            _ => {}
                        }
                    }
                    // Bring the length into the data's unit when both are given.
                    let scale = match (unit, data.unit) {
                        (Some(l), Some(d)) => length * l / d,
                        _ => length,
                    };
                    let bus1 = o.get("bus1").ok_or_else(|| err(&o.at, format!("line.{}: no bus1", o.name)))?;
                    let bus2 = o.get("bus2").ok_or_else(|| err(&o.at, format!("line.{}: no bus2", o.name)))?;
                    let (ba, na) = b.terminal(bus1, phases, phases)?;
                    let (bb, nb) = b.terminal(bus2, phases, phases)?;
                    let z: Vec<c64> = data.z.iter().map(|&z| z * scale).collect();
                    let ys = invert_or(phases, &z, &o.at, &format!("line.{}", o.name))?;
                    let n = phases;
                    let mut y = vec![czero(); 4 * n * n];
                    for i in 0..n {
                        for j in 0..n {
                            let sh = c64::new(0.0, omega * data.c[i * n + j] * 1e-9 * scale / 2.0);
                            y[i * 2 * n + j] = ys[i * n + j] + sh;
                            y[(i + n) * 2 * n + j + n] = ys[i * n + j] + sh;
                            y[i * 2 * n + j + n] = -ys[i * n + j];
                            y[(i + n) * 2 * n + j] = -ys[i * n + j];
                        }
                    }
                    elements.push(Element {
                        name: format!("line.{}", o.name),
                        nodes: na.into_iter().chain(nb).collect(),
                        y,
                        buses: vec![ba, bb],
                        open: false,
                    });
                }
                "transformer" => {
                    let t = super::transformer::build(o, &mut b, elements.len(), &xfmr_codes)?;
                    elements.push(Element {
                        name: format!("transformer.{}", o.name),
                        nodes: Vec::new(),
                        y: Vec::new(),
                        buses: Vec::new(),
                        open: false,
                    });
                    transformers.push(t);
                }
                "load" | "generator" | "pvsystem" => {
                    let start = loads.len();
                    loads.extend(if o.class == "load" { build_load(o, &mut b)? } else { build_injection(o, &mut b)? });
                    load_groups.push((format!("{}.{}", o.class, o.name), start..loads.len()));
                    let shape = o.get("yearly").filter(|_| o.class == "load");
                    yearly.push(shape.and_then(|p| {
                        let found = shapes.iter().position(|(n, _)| n.eq_ignore_ascii_case(p.value.trim()));
                        if found.is_none() {
                            let text = format!("{}: load.{}: yearly shape `{}` is not defined", p.at, o.name, p.value);
                            b.note("load yearly", text);
                        }
                        found
                    }));
                }
                "capacitor" => {
                    let (element, cap) = build_capacitor(o, &mut b, elements.len())?;
                    elements.push(element);
                    capacitors.push(cap);
                }
                "reactor" => elements.push(build_reactor(o, &mut b, omega)?),
                "regcontrol" => regulators.push(o.clone()),
                "capcontrol" => capcontrols.push(o.clone()),
                other => {
                    let text = format!("{}: {other}.{} is not modelled (class `{other}` is skipped)", o.at, o.name);
                    b.note(other, text);
                }
            }
            if let Some(p) = o.get("open").filter(|p| yes(p)) {
                match elements.last_mut().filter(|e| e.name == format!("{}.{}", o.class, o.name)) {
                    Some(e) => e.open = true,
                    None => {
                        return Err(err(&p.at, format!("`Open {}.{}`: only network elements open", o.class, o.name)));
                    }
                }
            }
        }
        let source =
            source.ok_or_else(|| Error::invalid("circuit", "the script defines no circuit (New Circuit.…)"))?;
        let regulators = regulators.iter().map(|o| build_regulator(o, &transformers)).collect::<Result<Vec<_>>>()?;
        let capcontrols =
            capcontrols.iter().map(|o| build_capcontrol(o, &elements, &capacitors)).collect::<Result<Vec<_>>>()?;
        let voltage_bases = script.option("voltagebases").map_or(Ok(Vec::new()), dss::numbers)?;
        let max_control_iterations = script.option("maxcontroliter").map_or(Ok(15.0), dss::number)? as usize;
        let controls_off = match script.option("controlmode") {
            None => false,
            Some(p) => match p.value.to_ascii_lowercase().as_str() {
                "off" => true,
                "static" => false,
                other => {
                    b.note("controlmode", format!("{}: ControlMode={other} is solved as static", p.at));
                    false
                }
            },
        };
        let load_multiplier = script.option("loadmult").map_or(Ok(1.0), dss::number)?;
        let mut feeder = Feeder {
            name,
            buses: b.buses,
            nodes: b.nodes,
            elements,
            loads,
            load_groups,
            yearly,
            shapes: Arc::new(shapes),
            transformers,
            regulators,
            capacitors,
            cap_opened: vec![false; capcontrols.len()],
            capcontrols,
            source,
            voltage_bases,
            frequency,
            notes: b.notes,
            max_control_iterations,
            controls_off,
            assembly: Arc::default(),
            last: None,
            carry: None,
            bus_kv: None,
            load_multiplier,
        };
        for k in 0..feeder.transformers.len() {
            feeder.rebuild_transformer(k);
        }
        for k in 0..feeder.capacitors.len() {
            let closed = feeder.capacitors[k].closed;
            feeder.set_capacitor(k, closed);
        }
        Ok(feeder)
    }

    /// Recomputes transformer `k`'s admittance from its windings and taps.
    pub(super) fn rebuild_transformer(&mut self, k: usize) {
        let t = &self.transformers[k];
        let (nodes, y) = t.admittance();
        let buses = t.windings.iter().map(|w| w.bus).collect();
        let e = t.element;
        let element = Element { name: format!("transformer.{}", t.name), nodes, y, buses, open: self.elements[e].open };
        self.elements[e] = element;
    }

    /// Scales every load (one snapshot of a [`super::profile::Profile`]).
    pub fn set_load_multiplier(&mut self, m: f64) -> Result<()> {
        if !(m.is_finite() && m >= 0.0) {
            return Err(Error::invalid("load multiplier", format!("must be finite and ≥ 0, got {m}")));
        }
        self.load_multiplier = m;
        Ok(())
    }

    /// Gives every load its own multiplier, one per [`Feeder::load_groups`]
    /// entry, on P and Q alike, on top of the global multiplier (which
    /// still skips `fixed` loads). The same as setting each load's `kW` and
    /// `kvar` to `factor` times the file's in OpenDSS. Y keeps the rated
    /// admittances, so nothing is refactored.
    pub fn set_load_factors(&mut self, factors: &[f64]) -> Result<()> {
        if factors.len() != self.load_groups.len() {
            return Err(Error::invalid(
                "load factors",
                format!("{} factors for {} loads", factors.len(), self.load_groups.len()),
            ));
        }
        if let Some((k, f)) = factors.iter().enumerate().find(|(_, f)| !(f.is_finite() && **f >= 0.0)) {
            return Err(Error::invalid(
                "load factors",
                format!("{}: must be finite and ≥ 0, got {f}", self.load_groups[k].0),
            ));
        }
        for ((_, range), &f) in self.load_groups.iter().zip(factors) {
            self.loads[range.clone()].iter_mut().for_each(|l| l.factor = f);
        }
        Ok(())
    }

    /// Adds a PV system of `kw` at full sun on load group `group`'s
    /// terminals, as a load group of its own (`pvsystem.<name>`, returned)
    /// whose factor is the irradiance: the same as `New PVSystem.<name>`
    /// with the load's bus, phases, connection and kV, `pmpp=<kw>
    /// irradiance=1 pf=1` in the file (constant power between OpenDSS's
    /// vminpu 0.9 and vmaxpu 1.1, never scaled by the load multiplier).
    pub fn add_pv(&mut self, group: usize, name: &str, kw: f64) -> Result<usize> {
        let Some((load, range)) = self.load_groups.get(group).cloned() else {
            return Err(Error::invalid("pv", format!("load group {group} of {}", self.load_groups.len())));
        };
        if !(kw.is_finite() && kw >= 0.0) {
            return Err(Error::invalid("pv", format!("{load}: kW must be finite and ≥ 0, got {kw}")));
        }
        let share = kw * 1e3 / range.len().max(1) as f64;
        let start = self.loads.len();
        for k in range {
            let l = &self.loads[k];
            self.loads.push(LoadBranch {
                name: format!("pvsystem.{name}"),
                from: l.from,
                to: l.to,
                s: c64::new(-share, 0.0),
                v_base: l.v_base,
                model: LoadModel::ConstantPower,
                vmin: 0.9,
                vmax: 1.1,
                vlow: 0.0,
                scaled: false,
                factor: 1.0,
            });
        }
        self.load_groups.push((format!("pvsystem.{name}"), start..self.loads.len()));
        self.yearly.push(None);
        // The loads' slots are part of the assembly: it is made again.
        self.assembly = Arc::default();
        self.carry = None;
        Ok(self.load_groups.len() - 1)
    }

    /// The multiplier on branch `l`'s rated current: its own factor, times
    /// the global multiplier unless it is fixed.
    pub(super) fn scale(&self, l: &LoadBranch) -> f64 {
        l.factor * if l.scaled { self.load_multiplier } else { 1.0 }
    }

    /// The solution the next solve starts from (the last one, as OpenDSS's
    /// does), or `None` for a cold start from the unloaded network.
    pub fn warm_start(&self) -> Option<&[c64]> {
        self.last.as_deref()
    }

    /// Sets where the next solve starts: node voltages in volts (a stored
    /// solution), or `None` for a cold start. The solution does not depend
    /// on it, only the iterations do.
    pub fn set_warm_start(&mut self, v: Option<Vec<c64>>) -> Result<()> {
        if let Some(v) = &v
            && (v.len() != self.nodes.len() || v.iter().any(|x| !(x.re.is_finite() && x.im.is_finite())))
        {
            return Err(Error::invalid(
                "warm start",
                format!("needs {} finite node voltages, got {}", self.nodes.len(), v.len()),
            ));
        }
        self.last = v;
        self.carry = None;
        Ok(())
    }

    /// Bus pairs joined by an element (lines, switches, series reactors,
    /// transformers; a three-winding unit joins its first bus to the other
    /// two), each pair once, smaller index first.
    pub fn links(&self) -> Vec<(usize, usize)> {
        let mut links: Vec<(usize, usize)> = self
            .elements
            .iter()
            .filter(|e| !e.open)
            .flat_map(|e| e.buses.iter().skip(1).map(|&b| (e.buses[0], b)))
            .filter(|(a, b)| a != b)
            .map(|(a, b)| (a.min(b), a.max(b)))
            .collect();
        links.sort_unstable();
        links.dedup();
        links
    }

    /// Whether the links close no loop (a tree, or a forest where open
    /// switches leave dead buses).
    pub fn is_radial(&self) -> bool {
        let links = self.links();
        let mut parent: Vec<usize> = (0..self.buses.len()).collect();
        fn root(p: &mut [usize], mut x: usize) -> usize {
            while p[x] != x {
                p[x] = p[p[x]];
                x = p[x];
            }
            x
        }
        for &(a, c) in &links {
            let (ra, rc) = (root(&mut parent, a), root(&mut parent, c));
            if ra == rc {
                return false;
            }
            parent[ra] = rc;
        }
        true
    }

    /// Complex power the source delivers into the feeder at node voltages
    /// `v`, VA (OpenDSS reports its negative as `TotalPower`).
    pub fn source_power(&self, v: &[c64]) -> c64 {
        let m = self.source.nodes.len();
        let volt = |n: Node| n.map_or(czero(), |k| v[k]);
        (0..m)
            .map(|a| {
                let i: c64 =
                    (0..m).map(|b| self.source.y[a * m + b] * (self.source.e[b] - volt(self.source.nodes[b]))).sum();
                volt(self.source.nodes[a]) * i.conj()
            })
            .sum()
    }

    /// The current into element `k` at each of its conductors (amperes, in
    /// [`Element::nodes`] order: OpenDSS's `CktElement.Currents`), from node
    /// voltages `v`. An opened element carries nothing.
    pub fn element_currents(&self, k: usize, v: &[c64]) -> Vec<c64> {
        let e = &self.elements[k];
        let m = e.nodes.len();
        if e.open {
            return vec![czero(); m];
        }
        let volt: Vec<c64> = e.nodes.iter().map(|n| n.map_or(czero(), |i| v[i])).collect();
        (0..m).map(|a| (0..m).map(|b| e.y[a * m + b] * volt[b]).sum()).collect()
    }

    /// `bus.phase`, as OpenDSS names nodes.
    pub fn node_name(&self, n: usize) -> String {
        let (bus, phase) = self.nodes[n];
        format!("{}.{phase}", self.buses[bus])
    }

    /// Solves with regulator and capacitor control, as OpenDSS's `Solve` in
    /// snapshot mode (see [`super::control`] for the order controls act in).
    pub fn solve(&mut self) -> Result<FlowSolution> {
        // Armed controls: the delay they were armed with, and what they want now.
        let mut taps: Vec<ArmedTap> = vec![None; self.regulators.len()];
        let mut caps: Vec<ArmedCap> = vec![None; self.capcontrols.len()];
        let (mut total, mut factorizations) = (0, 0);
        let mut events = Vec::new();
        if self.bus_kv.is_none() {
            self.bus_kv = Some(self.voltage_base_kv()?);
        }
        for control in 1..=self.max_control_iterations.max(1) {
            // Controls decide on a flow to CONTROL_TOLERANCE; only the one they
            // leave alone is taken on to TOLERANCE, and they look at it again.
            // Every flow goes on with the J the last one ended with, across
            // a control's move too.
            let mut loose = !self.controls_off;
            let (v, nearest) = loop {
                let start = self.last.take();
                let tolerance = if loose { CONTROL_TOLERANCE } else { TOLERANCE };
                let mut carry = self.carry.take();
                let (v, iterations, factored) = self.flow_to(start.as_deref(), tolerance, &mut carry)?;
                self.carry = carry;
                self.last = Some(v.clone());
                total += iterations;
                factorizations += factored;
                let (t, c) = if self.controls_off { (taps.clone(), caps.clone()) } else { self.arm(&taps, &caps, &v) };
                let nearest = t.iter().flatten().map(|t| t.0).chain(c.iter().flatten().map(|c| c.0)).reduce(f64::min);
                if nearest.is_none() && loose {
                    loose = false;
                    continue;
                }
                (taps, caps) = (t, c);
                break (v, nearest);
            };
            let Some(nearest) = nearest else {
                let vm_pu = self.per_unit(&v)?;
                let taps = self.regulators.iter().map(|r| self.tap_step(r)).collect();
                return Ok(FlowSolution {
                    v,
                    vm_pu,
                    iterations: total,
                    factorizations,
                    control_iterations: control,
                    taps,
                    events,
                });
            };
            for k in 0..self.regulators.len() {
                let Some((_, change)) = taps[k].filter(|t| t.0 == nearest) else { continue };
                let reg = self.regulators[k].clone();
                let w = &mut self.transformers[reg.transformer].windings[reg.winding];
                let inc = w.tap_increment();
                // Static mode moves 70% of the way, at least one step, at most max_tap_change.
                let steps = ((0.7 * change.abs() / inc).trunc() as u32).max(1).min(reg.max_tap_change);
                let moved = f64::from(steps) * inc * change.signum();
                w.tap = (w.tap + moved).clamp(w.min_tap, w.max_tap);
                let signed = i64::from(steps) * change.signum() as i64;
                let action = format!("regcontrol.{}: {signed} taps to {:.6}", reg.name, w.tap);
                events.push(ControlEvent { iteration: control, action });
                taps[k] = None;
                self.rebuild_transformer(reg.transformer);
            }
            for k in 0..self.capcontrols.len() {
                let Some((_, action)) = caps[k].filter(|c| c.0 == nearest) else { continue };
                let cap = self.capcontrols[k].capacitor;
                let closed = self.capacitors[cap].closed;
                let (now, word) = match action {
                    CapAction::Close => (closed + 1, "closed"),
                    CapAction::Open => (closed.saturating_sub(1), "opened"),
                };
                if action == CapAction::Open {
                    self.cap_opened[k] = true;
                }
                self.set_capacitor(cap, now);
                let c = &self.capacitors[cap];
                let action = format!(
                    "capcontrol.{}: capacitor.{} {word} ({} of {} steps)",
                    self.capcontrols[k].name, c.name, c.closed, c.steps
                );
                events.push(ControlEvent { iteration: control, action });
                caps[k] = None;
            }
        }
        Err(Error::NoConvergence {
            method: "control (regulators and capacitors)",
            iterations: self.max_control_iterations,
            mismatch: f64::NAN,
        })
    }

    /// The controls armed after a flow to `v`: each wanting to act keeps the
    /// delay it was armed with in `taps`/`caps`, or is armed now.
    fn arm(&self, taps: &[ArmedTap], caps: &[ArmedCap], v: &[c64]) -> (Vec<ArmedTap>, Vec<ArmedCap>) {
        let taps = self
            .regulators
            .iter()
            .zip(taps)
            .map(|(reg, t)| self.wanted_change(reg, v).map(|c| (t.map_or(reg.delay, |(d, _)| d), c)))
            .collect();
        let caps = self
            .capcontrols
            .iter()
            .zip(caps)
            .enumerate()
            .map(|(k, (cc, was))| {
                self.cap_wanted(cc, v).map(|a| {
                    let delay = match a {
                        CapAction::Open => cc.delay_off,
                        CapAction::Close if self.cap_opened[k] => cc.delay_on.max(cc.dead_time + cc.delay_on),
                        CapAction::Close => cc.delay_on,
                    };
                    (was.map_or(delay, |(d, _)| d), a)
                })
            })
            .collect();
        (taps, caps)
    }

    /// Per-unit magnitudes on each bus's voltage base.
    fn per_unit(&mut self, v: &[c64]) -> Result<Vec<f64>> {
        let bus_kv = match self.bus_kv.take() {
            Some(kv) => kv,
            None => self.voltage_base_kv()?,
        };
        let pu = self
            .nodes
            .iter()
            .enumerate()
            .map(|(n, &(bus, _))| v[n].norm_sqr().sqrt() / (bus_kv[bus] * 1e3 / SQRT3))
            .collect();
        self.bus_kv = Some(bus_kv);
        Ok(pu)
    }

    /// Each bus's base (kV line to line), chosen as OpenDSS's
    /// `CalcVoltageBases` chooses it: from an unloaded solve, the nearest
    /// entry of `Set VoltageBases` (the source's base if none are set).
    fn voltage_base_kv(&mut self) -> Result<Vec<f64>> {
        let (idle, _) = self.flow(false, None)?;
        let mut bus_kv = vec![f64::NAN; self.buses.len()];
        for (n, &(bus, _)) in self.nodes.iter().enumerate() {
            if bus_kv[bus].is_nan() {
                let kv_ll = idle[n].norm() * SQRT3 / 1e3;
                bus_kv[bus] = self
                    .voltage_bases
                    .iter()
                    .copied()
                    .min_by(|a, b| (a - kv_ll).abs().total_cmp(&(b - kv_ll).abs()))
                    .unwrap_or(self.source.e[0].norm() * SQRT3 / 1e3);
            }
        }
        Ok(bus_kv)
    }

    /// The power flow at the present taps; `with_loads = false` solves the
    /// feeder unloaded (one sparse LU solve). Loaded, it iterates from
    /// `start` (or the unloaded flow) as [`super::chord`] describes.
    /// Returns node voltages and iterations.
    pub fn flow(&mut self, with_loads: bool, start: Option<&[c64]>) -> Result<(Vec<c64>, usize)> {
        if with_loads {
            return self.flow_to(start, TOLERANCE, &mut None).map(|(v, iterations, _)| (v, iterations));
        }
        let i_src = self.source_currents();
        let assembly = self.assembly()?;
        Ok((assembly.solve(&assembly.factor_y(self)?, &i_src), 1))
    }

    /// The source's Norton currents into its nodes.
    fn source_currents(&self) -> Vec<c64> {
        let n = self.nodes.len();
        let m = self.source.nodes.len();
        let mut i_src = vec![czero(); n];
        for (a, na) in self.source.nodes.iter().enumerate() {
            if let Some(na) = na {
                i_src[*na] += (0..m).map(|b| self.source.y[a * m + b] * self.source.e[b]).sum::<c64>();
            }
        }
        i_src
    }

    /// The loaded flow from `start` (or the unloaded flow) to `tolerance`,
    /// going on with `carry`'s J if it holds one ([`Assembly::iterate`]).
    fn flow_to(
        &mut self,
        start: Option<&[c64]>,
        tolerance: f64,
        carry: &mut Option<Carry>,
    ) -> Result<(Vec<c64>, usize, usize)> {
        let i_src = self.source_currents();
        let assembly = self.assembly()?;
        let v = match start {
            Some(s) => s.to_vec(),
            None => assembly.solve(&assembly.factor_y(self)?, &i_src),
        };
        assembly.iterate(self, v, &i_src, tolerance, MAX_ITERATIONS, carry)
    }

    fn assembly(&self) -> Result<&Assembly> {
        if self.assembly.get().is_none() {
            let _ = self.assembly.set(Assembly::new(self)?);
        }
        Ok(self.assembly.get().expect("set above"))
    }

    /// The node admittance matrix Y as triplets (repeats add up): the
    /// network's closed elements, the source's Thévenin admittance, and
    /// [`ANTI_FLOAT`] from every node to ground.
    pub fn admittance(&self) -> Vec<(usize, usize, c64)> {
        let n = self.nodes.len();
        let mut triplets = Vec::new();
        let mut stamp = |nodes: &[Node], y: &[c64]| {
            let m = nodes.len();
            for (i, ni) in nodes.iter().enumerate() {
                for (j, nj) in nodes.iter().enumerate() {
                    if let (Some(a), Some(c)) = (ni, nj) {
                        triplets.push((*a, *c, y[i * m + j]));
                    }
                }
            }
        };
        for e in self.elements.iter().filter(|e| !e.open) {
            stamp(&e.nodes, &e.y);
        }
        stamp(&self.source.nodes, &self.source.y);
        triplets.extend((0..n).map(|i| (i, i, c64::new(ANTI_FLOAT, 0.0))));
        triplets
    }
}

fn build_source(o: &Object, b: &mut Builder) -> Result<Source> {
    let kv = num(o, "basekv", 115.0)?;
    let pu = num(o, "pu", 1.0)?;
    let angle = num(o, "angle", 0.0)?;
    let phases = num(o, "phases", 3.0)? as usize;
    let bus =
        o.get("bus1").cloned().unwrap_or(Prop { key: "bus1".into(), value: "sourcebus".into(), at: o.at.clone() });
    let (_, nodes) = b.terminal(&bus, phases, phases)?;
    let (z1, z0) = if o.get("r1").is_some() || o.get("x1").is_some() {
        (c64::new(num(o, "r1", 1.65)?, num(o, "x1", 6.6)?), c64::new(num(o, "r0", 1.9)?, num(o, "x0", 5.7)?))
    } else {
        // From short-circuit MVA and X/R, OpenDSS's defaults 2000/2100 MVA, 4 and 3.
        let (mva3, mva1) = (num(o, "mvasc3", 2000.0)?, num(o, "mvasc1", 2100.0)?);
        let (x1r1, x0r0) = (num(o, "x1r1", 4.0)?, num(o, "x0r0", 3.0)?);
        let z1m = kv * kv / mva3;
        let z1 = c64::from_polar(z1m, x1r1.atan());
        let zs_sum = 3.0 * kv * kv / mva1; // |2·Z1 + Z0|
        let z0m = (zs_sum - 2.0 * z1m).max(1e-9);
        (z1, c64::from_polar(z0m, x0r0.atan()))
    };
    let (zs, zm) = ((z1 * 2.0 + z0) / 3.0, (z0 - z1) / 3.0);
    let z: Vec<c64> = (0..phases * phases).map(|k| if k / phases == k % phases { zs } else { zm }).collect();
    let y = invert_or(phases, &z, &o.at, "vsource")?;
    let vln = kv * 1e3 / SQRT3 * pu;
    let e = (0..phases).map(|p| c64::from_polar(vln, (angle - 120.0 * p as f64).to_radians())).collect();
    Ok(Source { nodes, y, e })
}

/// A `LoadShape` as a multiplier profile; `action=normalize` scales its
/// peak to 1, as OpenDSS does.
fn build_shape(o: &Object, b: &mut Builder) -> Result<Profile> {
    let mut p = Profile::from_loadshape(o)?;
    if let Some(a) = o.get("action") {
        if a.value.to_ascii_lowercase().starts_with('n') {
            let peak = p.values.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if peak > 0.0 {
                p.values.iter_mut().for_each(|v| *v /= peak);
            }
        } else {
            b.note("loadshape action", format!("{}: loadshape.{}: action={} is not modelled", a.at, o.name, a.value));
        }
    }
    for key in ["useactual", "qmult"] {
        if let Some(q) = o.get(key).filter(|q| key != "useactual" || yes(q)) {
            let text = format!("{}: loadshape.{}: `{key}` is not modelled: its mult scales P and Q", q.at, o.name);
            b.note("loadshape useactual", text);
        }
    }
    Ok(p)
}

fn build_load(o: &Object, b: &mut Builder) -> Result<Vec<LoadBranch>> {
    let phases = num(o, "phases", 3.0)? as usize;
    let delta = o.get("conn").is_some_and(|p| p.value.to_ascii_lowercase().starts_with('d'));
    let kv = num(o, "kv", 12.47)?;
    let (kw, kvar) = load_power(o)?;
    // A wye load's neutral is open unless rneut ≥ 0 grounds it through rneut + j·xneut.
    if let Some(p) = o.get("rneut").filter(|p| dss::number(p).is_ok_and(|r| r >= 0.0)) {
        let text = format!("{}: load `rneut=` (a grounded neutral impedance) is not modelled: solved as open", p.at);
        b.note("load rneut", text);
    }
    let model = match num(o, "model", 1.0)? as i64 {
        1 => LoadModel::ConstantPower,
        2 => LoadModel::ConstantImpedance,
        3 => LoadModel::Exponential { watts: 0.0, vars: 2.0 },
        4 => LoadModel::Exponential { watts: num(o, "cvrwatts", 1.0)?, vars: num(o, "cvrvars", 2.0)? },
        5 => LoadModel::ConstantCurrent,
        m => {
            b.note(
                &format!("load model {m}"),
                format!("{}: load model {m} is solved as constant power (model 1)", o.at),
            );
            LoadModel::ConstantPower
        }
    };
    let (vmin, vmax, vlow) = (num(o, "vminpu", 0.95)?, num(o, "vmaxpu", 1.05)?, num(o, "vlowpu", 0.5)?);
    let scaled = match o.get("status").map(|p| (p, p.value.to_ascii_lowercase())) {
        None => true,
        Some((_, s)) if s.starts_with('v') => true,
        Some((_, s)) if s.starts_with('f') || s.starts_with('e') => false,
        Some((p, s)) => return Err(err(&p.at, format!("status={s}: expected variable, fixed or exempt"))),
    };
    if !(0.0 <= vlow && vlow < vmin && vmin < vmax) {
        return Err(err(
            &o.at,
            format!("load.{}: needs 0 ≤ vlowpu < vminpu < vmaxpu, got {vlow}, {vmin}, {vmax}", o.name),
        ));
    }
    let spec = Terminal { phases, delta, kv, s: c64::new(kw, kvar) * 1e3, model, vmin, vmax, vlow, scaled };
    spec.branches(o, b)
}

/// Where a load-like element draws its power, and how.
struct Terminal {
    phases: usize,
    delta: bool,
    kv: f64,
    /// Total complex power drawn at rated voltage, VA (negative: injected).
    s: c64,
    model: LoadModel,
    vmin: f64,
    vmax: f64,
    vlow: f64,
    scaled: bool,
}

impl Terminal {
    /// One branch per phase: wye between phase and neutral, delta between
    /// phases; a one-phase delta element sits between its two nodes.
    fn branches(&self, o: &Object, b: &mut Builder) -> Result<Vec<LoadBranch>> {
        let (phases, delta) = (self.phases, self.delta);
        let bus = o.get("bus1").ok_or_else(|| err(&o.at, format!("{}.{}: no bus1", o.class, o.name)))?;
        let conductors = if delta && phases == 1 {
            2
        } else if delta {
            phases
        } else {
            phases + 1
        };
        let (_, nodes) = b.terminal(bus, conductors, phases)?;
        let v_base = if phases == 1 || delta { self.kv * 1e3 } else { self.kv * 1e3 / SQRT3 };
        let s = self.s / phases as f64;
        let branches = (0..phases)
            .map(|p| {
                let (from, to) = if delta && phases == 1 {
                    (nodes[0], nodes[1])
                } else if delta {
                    (nodes[p], nodes[(p + 1) % phases])
                } else {
                    (nodes[p], nodes[phases])
                };
                LoadBranch {
                    name: format!("{}.{}", o.class, o.name),
                    from,
                    to,
                    s,
                    v_base,
                    model: self.model,
                    vmin: self.vmin,
                    vmax: self.vmax,
                    vlow: self.vlow,
                    scaled: self.scaled,
                    factor: 1.0,
                }
            })
            .collect();
        Ok(branches)
    }
}

/// A load's rated kW and kvar as OpenDSS derives them: the way given last
/// wins. `kW` with `pf` (the default, 10 kW at 0.88), `kW` with `kvar`,
/// `kVA` with `pf`, or allocated: `xfkVA × AllocationFactor` (0.5 unless
/// set) as kVA, with `pf`. A `pf` given later keeps the way and changes the
/// kvar, except after `kvar`. An allocated load with `xfkVA=0` keeps its kW.
fn load_power(o: &Object) -> Result<(f64, f64)> {
    #[derive(PartialEq)]
    enum Spec {
        KwPf,
        KwKvar,
        KvaPf,
        Allocated,
    }
    let mut spec = Spec::KwPf;
    let (mut kw, mut kvar, mut kva, mut pf, mut xfkva, mut factor) = (10.0, 5.0, None, 0.88, 0.0, 0.5);
    for p in &o.props {
        match p.key.as_str() {
            "kw" => (kw, spec) = (dss::number(p)?, Spec::KwPf),
            "kvar" => (kvar, spec) = (dss::number(p)?, Spec::KwKvar),
            "kva" => (kva, spec) = (Some(dss::number(p)?), Spec::KvaPf),
            "pf" => pf = dss::number(p)?,
            "xfkva" => (xfkva, spec) = (dss::number(p)?, Spec::Allocated),
            "allocationfactor" => {
                factor = dss::number(p)?;
                if xfkva > 0.0 {
                    spec = Spec::Allocated;
                }
            }
            "kwh" | "kwhdays" | "cfactor" => {
                return Err(err(
                    &p.at,
                    format!(
                        "load.{}: `{}=` (a load given by energy) is not supported; give kW or xfkVA",
                        o.name, p.key
                    ),
                ));
            }
            _ => {}
        }
    }
    if spec == Spec::KwKvar {
        return Ok((kw, kvar));
    }
    if pf == 0.0 || pf.abs() > 1.0 {
        return Err(err(&o.at, format!("load.{}: pf={pf}, expected 0 < |pf| ≤ 1", o.name)));
    }
    let kw = match spec {
        Spec::KvaPf => kva.unwrap_or_default() * pf.abs(),
        Spec::Allocated if xfkva > 0.0 => xfkva * factor * pf.abs(),
        // OpenDSS allocates nothing to `xfkVA=0` and keeps the kW it had
        // (10 by default): ckt24 has 54 such loads.
        _ => kw,
    };
    Ok((kw, kw * (1.0 / (pf * pf) - 1.0).max(0.0).sqrt() * pf.signum()))
}

/// `Generator` (model 1) and `PVSystem` as fixed injections: constant
/// power between OpenDSS's defaults vminpu 0.9 and vmaxpu 1.1, the
/// matching impedance outside, never scaled by the load multiplier. A
/// PVSystem gives `pmpp × irradiance × %pmpp/100`; its temperature and
/// efficiency curves and inverter controls are not modelled (noted).
fn build_injection(o: &Object, b: &mut Builder) -> Result<Vec<LoadBranch>> {
    let phases = num(o, "phases", 3.0)? as usize;
    let delta = o.get("conn").is_some_and(|p| p.value.to_ascii_lowercase().starts_with('d'));
    let kv = num(o, "kv", 12.47)?;
    let (p, default_pf) = if o.class == "generator" {
        (num(o, "kw", 1000.0)?, 0.88)
    } else {
        for key in ["effcurve", "p-tcurve", "%cutin", "%cutout", "wattpriority", "pfpriority"] {
            if let Some(p) = o.get(key) {
                b.note(&format!("pvsystem {key}"), format!("{}: pvsystem `{key}=` is not modelled", p.at));
            }
        }
        (num(o, "pmpp", 500.0)? * num(o, "irradiance", 1.0)? * num(o, "%pmpp", 100.0)? / 100.0, 1.0)
    };
    if o.class == "generator" && num(o, "model", 1.0)? != 1.0 {
        b.note("generator model", format!("{}: generator models other than 1 are solved as model 1", o.at));
    }
    let q = match o.get("kvar") {
        Some(k) => dss::number(k)?,
        None => {
            let pf = num(o, "pf", default_pf)?;
            if pf == 0.0 || pf.abs() > 1.0 {
                return Err(err(&o.at, format!("{}.{}: pf={pf}, expected 0 < |pf| ≤ 1", o.class, o.name)));
            }
            p * (1.0 / (pf * pf) - 1.0).sqrt() * pf.signum()
        }
    };
    let (vmin, vmax) = (num(o, "vminpu", 0.9)?, num(o, "vmaxpu", 1.1)?);
    if !(0.0 < vmin && vmin < vmax) {
        return Err(err(&o.at, format!("{}.{}: needs 0 < vminpu < vmaxpu", o.class, o.name)));
    }
    let s = -c64::new(p, q) * 1e3;
    // vlow = 0: below vmin the current falls linearly to zero, an impedance matching at vmin.
    let spec = Terminal { phases, delta, kv, s, model: LoadModel::ConstantPower, vmin, vmax, vlow: 0.0, scaled: false };
    spec.branches(o, b)
}

/// A `Capacitor` to ground (wye) or between phases (delta), in `numsteps`
/// equal steps of which `states` says which are closed (all, by default).
fn build_capacitor(o: &Object, b: &mut Builder, element: usize) -> Result<(Element, Capacitor)> {
    let phases = num(o, "phases", 3.0)? as usize;
    let kv = num(o, "kv", 12.47)?;
    let kvar = num(o, "kvar", 1200.0)?;
    let delta = o.get("conn").is_some_and(|p| p.value.to_ascii_lowercase().starts_with('d'));
    let bus = o.get("bus1").ok_or_else(|| err(&o.at, format!("capacitor.{}: no bus1", o.name)))?;
    let (bus_index, nodes) = b.terminal(bus, phases, phases)?;
    let v = if phases == 1 || delta { kv * 1e3 } else { kv * 1e3 / SQRT3 };
    let y = c64::new(0.0, kvar * 1e3 / phases as f64 / (v * v));
    let m = phases;
    let mut yp = vec![czero(); m * m];
    for p in 0..phases {
        if delta {
            let q = (p + 1) % phases;
            yp[p * m + p] += y;
            yp[q * m + q] += y;
            yp[p * m + q] -= y;
            yp[q * m + p] -= y;
        } else {
            yp[p * m + p] += y;
        }
    }
    let steps = (num(o, "numsteps", 1.0)? as usize).max(1);
    let closed = match o.get("states") {
        Some(p) => dss::numbers(p)?.iter().take(steps).filter(|&&s| s != 0.0).count(),
        None => steps,
    };
    if o.get("bus2").is_some() {
        b.note(
            "capacitor bus2",
            format!("{}: capacitor bus2 (a series capacitor) is not modelled; solved as a shunt", o.at),
        );
    }
    let name = format!("capacitor.{}", o.name);
    let cap = Capacitor { name: o.name.clone(), element, y_full: yp.clone(), steps, closed };
    Ok((Element { name, nodes, y: yp, buses: vec![bus_index], open: false }, cap))
}

/// A `Reactor`: in series between `bus1` and `bus2` when `bus2` is given,
/// else a shunt to ground. Its impedance is `rmatrix`/`xmatrix`, or `r` and
/// `x` per phase, or (neither given) the reactance that draws `kvar` at `kv`.
/// `lmh` (millihenries) stands for `x` at the base frequency.
fn build_reactor(o: &Object, b: &mut Builder, omega: f64) -> Result<Element> {
    let phases = num(o, "phases", 3.0)? as usize;
    let what = format!("reactor.{}", o.name);
    let delta = o.get("conn").is_some_and(|p| p.value.to_ascii_lowercase().starts_with('d'));
    for key in ["rp", "z1", "z2", "z0", "z", "rcurve", "lcurve", "parallel"] {
        if let Some(p) = o.get(key) {
            b.note(
                &format!("reactor {key}"),
                format!("{}: reactor `{key}=` is not modelled; r, x, lmh or kvar are", p.at),
            );
        }
    }
    let mut z = vec![czero(); phases * phases];
    if o.get("rmatrix").is_some() || o.get("xmatrix").is_some() {
        for (key, part) in [("rmatrix", 0), ("xmatrix", 1)] {
            if let Some(p) = o.get(key) {
                let (order, vals) = dss::matrix(p)?;
                if order != phases {
                    return Err(err(&p.at, format!("{what}: {key} of order {order} for {phases} phases")));
                }
                for (k, v) in vals.into_iter().enumerate() {
                    if part == 0 { z[k].re = v } else { z[k].im = v }
                }
            }
        }
    } else {
        let (r, x) = if o.get("r").is_some() || o.get("x").is_some() || o.get("lmh").is_some() {
            let x = match o.get("lmh") {
                Some(p) => omega * dss::number(p)? * 1e-3,
                None => num(o, "x", 0.0)?,
            };
            (num(o, "r", 0.0)?, x)
        } else {
            let (kvar, kv) = (num(o, "kvar", 1200.0)?, num(o, "kv", 12.47)?);
            let v = if phases == 1 || delta { kv * 1e3 } else { kv * 1e3 / SQRT3 };
            (0.0, v * v / (kvar * 1e3 / phases as f64))
        };
        for p in 0..phases {
            z[p * phases + p] = c64::new(r, x);
        }
    }
    let ys = invert_or(phases, &z, &o.at, &what)?;
    let bus1 = o.get("bus1").ok_or_else(|| err(&o.at, format!("{what}: no bus1")))?;
    let (ba, na) = b.terminal(bus1, phases, phases)?;
    let Some(bus2) = o.get("bus2") else {
        if delta {
            return Err(err(&o.at, format!("{what}: a delta shunt reactor is not modelled (wye, or give bus2)")));
        }
        return Ok(Element { name: format!("reactor.{}", o.name), nodes: na, y: ys, buses: vec![ba], open: false });
    };
    let (bb, nb) = b.terminal(bus2, phases, phases)?;
    let n = phases;
    let mut y = vec![czero(); 4 * n * n];
    for i in 0..n {
        for j in 0..n {
            let v = ys[i * n + j];
            y[i * 2 * n + j] = v;
            y[(i + n) * 2 * n + j + n] = v;
            y[i * 2 * n + j + n] = -v;
            y[(i + n) * 2 * n + j] = -v;
        }
    }
    Ok(Element {
        name: format!("reactor.{}", o.name),
        nodes: na.into_iter().chain(nb).collect(),
        y,
        buses: vec![ba, bb],
        open: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ieee123() -> Feeder {
        Feeder::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/123Bus/IEEE123Master.dss"))
            .unwrap()
    }

    /// OpenDSS itself reports 132 buses and 278 nodes for this feeder.
    #[test]
    fn ieee123_parses_to_the_published_size_and_is_radial() {
        let f = ieee123();
        assert_eq!((f.buses.len(), f.nodes.len()), (132, 278));
        assert!(f.is_radial());
        assert_eq!(f.regulators.len(), 7);
        assert_eq!(f.loads.iter().map(|l| l.name.as_str()).collect::<std::collections::BTreeSet<_>>().len(), 91);
    }

    /// OpenDSS itself reports 4876 buses and 8531 nodes for the IEEE 8500
    /// feeder; its 1177 service transformers are three-winding units and
    /// the network, with its open switches left out, is a tree.
    #[test]
    fn ieee8500_parses_to_opendss_size_and_is_radial() {
        let f = Feeder::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/8500-Node/Master.dss"))
            .unwrap();
        assert_eq!((f.buses.len(), f.nodes.len()), (4876, 8531));
        assert_eq!(f.transformers.iter().filter(|t| t.windings.len() == 3).count(), 1177);
        assert_eq!((f.regulators.len(), f.capacitors.len(), f.capcontrols.len()), (12, 10, 9));
        assert!(f.is_radial());
    }

    /// `Open` leaves the far bus dead; `Close` afterwards restores it.
    #[test]
    fn open_and_close_switch_an_element() {
        let head =
            "New Circuit.c basekv=12.47 bus1=a\nNew Line.sw bus1=a bus2=b switch=yes\nNew Load.l bus1=b kw=100\n";
        let v_b = |tail: &str| {
            let s = Script::parse(&format!("{head}{tail}"), "t.dss", Path::new(".")).unwrap();
            let mut f = Feeder::from_script(&s).unwrap();
            let sol = f.solve().unwrap();
            let b = f.nodes.iter().position(|&(bus, _)| f.buses[bus] == "b").unwrap();
            (sol.vm_pu[b], f.links().len())
        };
        assert_eq!(v_b("Open Line.sw 1\n"), (0.0, 0));
        let (closed, links) = v_b("Open Line.sw 1\nClose Line.sw 1\n");
        assert!(closed > 0.99 && links == 1, "{closed}");
    }

    /// Malformed scripts fail with file:line and what was expected, never a panic.
    #[test]
    fn malformed_scripts_name_file_and_line() {
        let dir = std::env::temp_dir().join(format!("imsm-dss-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let head = "Clear\nNew Circuit.c basekv=4.16 bus1=a\nNew Linecode.lc nphases=1 rmatrix=[0.1] xmatrix=[0.2] units=kft\n";
        for (body, line, expect) in [
            ("New Linecode.m nphases=3 rmatrix=[1 | 2 3 | 4 5]\n", 4, "neither lower-triangular nor square"),
            ("New Line.l phases=1 bus1=a.1 bus2=b.1 linecode=nope length=1\n", 4, "linecode=nope: no such LineCode"),
            ("New Line.l phases=1 bus1=a.1 bus2=b.1 linecode=lc length=1x\n", 4, "`1x` is not a finite number"),
            ("New Line.l phases=1 bus1=a.x bus2=b.1 linecode=lc\n", 4, "node `x` is not a number"),
            ("Redirect missing.dss\n", 4, "missing.dss"),
            ("New RegControl.r transformer=t9\n", 4, "transformer=t9: no such transformer"),
            ("New Line.l phases=1 bus1=a.1 bus2=b.1 linecode=lc units=furlong\n", 4, "units=furlong"),
            ("New CapControl.cc capacitor=nope element=line.x\n", 4, "capacitor=nope: no such capacitor"),
            (
                "New Capacitor.c bus1=a\nNew CapControl.cc capacitor=c element=line.x\n",
                5,
                "element=line.x: no such element",
            ),
            ("New Capacitor.c bus1=a\nNew CapControl.cc capacitor=c element=capacitor.c type=pf\n", 5, "type=pf"),
            ("New Load.l bus1=a status=maybe\n", 4, "status=maybe"),
            ("New Load.l bus1=a vminpu=1.1\n", 4, "vlowpu < vminpu < vmaxpu"),
            ("New Reactor.r bus1=a rmatrix=[1 | 0 1]\n", 4, "rmatrix of order 2 for 3 phases"),
        ] {
            let file = dir.join("bad.dss");
            std::fs::write(&file, format!("{head}{body}")).unwrap();
            let e = Feeder::load(&file).unwrap_err().to_string();
            let at = format!("{}:{line}:", file.display());
            assert!(e.starts_with(&at) && e.contains(expect), "{body:?}: {e}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn unsupported_elements_are_reported_once_with_file_and_line() {
        let s = Script::parse(
            "New Circuit.c basekv=4.16\nNew EnergyMeter.m1 element=line.x\nNew EnergyMeter.m2\nNew Monitor.mon\n",
            "t.dss",
            Path::new("."),
        )
        .unwrap();
        let f = Feeder::from_script(&s).unwrap();
        let notes: Vec<&String> = f.notes.iter().filter(|n| n.contains("not modelled")).collect();
        assert_eq!(notes.len(), 2, "{notes:?}");
        assert!(notes[0].starts_with("t.dss:2:") && notes[1].starts_with("t.dss:4:"), "{notes:?}");
    }

    /// Power drawn at the source rises with the multiplier (a second check
    /// that scaling reaches every load), and at 0 the feeder is unloaded.
    #[test]
    fn load_multiplier_scales_the_snapshot() {
        let mut f = ieee123();
        let mut drawn = Vec::new();
        for m in [0.0, 0.5, 1.0, 1.2] {
            f.set_load_multiplier(m).unwrap();
            let sol = f.solve().unwrap();
            let p: f64 = f
                .loads
                .iter()
                .map(|l| {
                    let vb = l.from.map_or(czero(), |k| sol.v[k]) - l.to.map_or(czero(), |k| sol.v[k]);
                    (vb * (l.current(vb) * if l.scaled { m } else { 1.0 }).conj()).re
                })
                .sum();
            drawn.push(p);
        }
        assert_eq!(drawn[0], 0.0);
        assert!(drawn.windows(2).all(|w| w[1] > w[0]), "{drawn:?}");
        // IEEE 123's loads total 3490 kW at rated voltage; voltage-dependent models move that a little.
        assert!((drawn[2] / 3.49e6 - 1.0).abs() < 0.05, "{}", drawn[2]);
        assert!(f.set_load_multiplier(f64::NAN).is_err());
    }

    /// A 120 V wye load of 8.87 kW at power factor 0.97 with IEEE 8500's
    /// voltage limits.
    fn branch(model: LoadModel) -> LoadBranch {
        LoadBranch {
            name: "load.x".into(),
            from: Some(0),
            to: None,
            s: c64::new(8870.0, 8870.0 * (1.0 / (0.97f64 * 0.97) - 1.0).sqrt()),
            v_base: 120.0,
            model,
            vmin: 0.88,
            vmax: 1.05,
            vlow: 0.5,
            scaled: true,
            factor: 1.0,
        }
    }

    /// OpenDSS's voltage limits on a constant-power load: rated power down
    /// to vminpu, then a current falling linearly to the rated admittance's
    /// at vlowpu, continuous at both knees. The point at 0.8216 pu is OpenDSS's
    /// own (load 21373784A0 of the IEEE 8500 feeder, controls off: 7.5696 of
    /// 8.87 kW per phase).
    #[test]
    fn load_limits_follow_opendss() {
        let p = |l: &LoadBranch, pu: f64| {
            let v = c64::from_polar(pu * 120.0, 0.3);
            (v * l.current(v).conj()).re / l.s.re
        };
        let power = branch(LoadModel::ConstantPower);
        assert!((p(&power, 0.82164602) - 7.5696 / 8.87).abs() < 2e-4, "{}", p(&power, 0.82164602));
        for knee in [0.5, 0.88, 1.05] {
            let (below, above) = (p(&power, knee - 1e-9), p(&power, knee + 1e-9));
            assert!((below - above).abs() < 1e-6, "jump at {knee}: {below} {above}");
        }
        assert!((p(&power, 0.3) - 0.09).abs() < 1e-12, "rated admittance below vlow");
        assert!((p(&power, 0.95) - 1.0).abs() < 1e-12);
        assert!((p(&power, 1.1) - (1.1f64 / 1.05).powi(2)).abs() < 1e-12);
        let current = branch(LoadModel::ConstantCurrent);
        assert!((p(&current, 0.95) - 0.95).abs() < 1e-12);
        assert!((p(&current, 1.1) - 1.1 * 1.1 / 1.05).abs() < 1e-12);
        for knee in [0.5, 0.88, 1.05] {
            assert!((p(&current, knee - 1e-9) - p(&current, knee + 1e-9)).abs() < 1e-6, "jump at {knee}");
        }
        assert!((p(&branch(LoadModel::ConstantImpedance), 0.8) - 0.64).abs() < 1e-12);
    }

    /// The closed-form derivative of a load's current equals central
    /// differences of `current` (a second method), for every model, in
    /// every region of OpenDSS's voltage limits, at several angles.
    #[test]
    fn a_loads_derivative_equals_central_differences() {
        let models = [
            LoadModel::ConstantPower,
            LoadModel::ConstantImpedance,
            LoadModel::ConstantCurrent,
            LoadModel::Exponential { watts: 0.8, vars: 3.0 },
            LoadModel::Exponential { watts: 0.0, vars: 2.0 },
        ];
        for model in models {
            let l = branch(model);
            // Below vlow, on the ramp, within the limits, above vmax.
            for pu in [0.3, 0.7, 0.95, 1.02, 1.2] {
                for angle in [0.3, -2.1, 2.9] {
                    let v = c64::from_polar(pu * 120.0, angle);
                    let h = 1e-5 * v.norm();
                    let dx = (l.current(v + c64::new(h, 0.0)) - l.current(v - c64::new(h, 0.0))) / (2.0 * h);
                    let dy = (l.current(v + c64::new(0.0, h)) - l.current(v - c64::new(0.0, h))) / (2.0 * h);
                    let numeric = [dx.re, dy.re, dx.im, dy.im];
                    let closed = l.derivative(v);
                    let scale = numeric.iter().map(|x| x.abs()).fold(0.0, f64::max);
                    for (a, b) in closed.iter().zip(&numeric) {
                        assert!(
                            (a - b).abs() < 1e-6 * scale,
                            "{model:?} at {pu} pu, {angle}: {closed:?} vs {numeric:?}"
                        );
                    }
                }
            }
        }
    }

    /// Per-load factors all equal to m are the global multiplier m (a
    /// second path through the code); the solution does not depend on
    /// where the solve starts: warm from another load level, or cold.
    #[test]
    fn load_factors_and_warm_start() {
        let mut f = ieee123();
        f.controls_off = true;
        f.set_load_multiplier(1.1).unwrap();
        let global = f.solve().unwrap().v;
        f.set_load_multiplier(1.0).unwrap();
        f.set_load_factors(&vec![1.1; f.load_groups.len()]).unwrap();
        f.set_warm_start(None).unwrap();
        let per_load = f.solve().unwrap();
        let worst =
            |a: &[c64], b: &[c64]| a.iter().zip(b).map(|(x, y)| (x - y).norm() / y.norm().max(1.0)).fold(0.0, f64::max);
        // Two solves converged to 1e-8 from different starts agree to about that.
        assert!(worst(&per_load.v, &global) < 1e-7, "{}", worst(&per_load.v, &global));
        // Uneven factors, from a cold start and from the uniform solution.
        let factors: Vec<f64> = (0..f.load_groups.len()).map(|k| 0.6 + 0.8 * ((k * 37) % 11) as f64 / 10.0).collect();
        f.set_load_factors(&factors).unwrap();
        let warm = f.solve().unwrap();
        f.set_warm_start(None).unwrap();
        let cold = f.solve().unwrap();
        assert!(worst(&warm.v, &cold.v) < 1e-7, "{}", worst(&warm.v, &cold.v));
        assert!(worst(&warm.v, &global) > 1e-3, "the factors changed nothing");
        assert!(f.set_load_factors(&factors[1..]).is_err());
        let mut bad = factors.clone();
        bad[3] = f64::NAN;
        let e = f.set_load_factors(&bad).unwrap_err().to_string();
        assert!(e.contains(&f.load_groups[3].0), "{e}");
        assert!(f.set_warm_start(Some(vec![c64::new(1.0, 0.0); 3])).is_err());
    }

    /// A load's kW and kvar follow the way given last, and an allocated
    /// load draws xfkVA × AllocationFactor; a one-phase line with sequence
    /// data takes Z1 and C1, and a two-phase line from a one-phase sequence
    /// code Z1 on the diagonal. Every expected number is dss-python
    /// 0.15.7's (`Loads.kW`/`kvar`, `Lines.Rmatrix`/`Xmatrix`).
    #[test]
    fn loads_and_lines_read_as_opendss_reads_them() {
        let s = Script::parse(
            "New Circuit.c basekv=12.47\n\
             New Load.a bus1=sourcebus kv=12.47 kw=0.0001 pf=0.9 model=4 cvrwatts=0.8 cvrvars=3 xfkva=50\n\
             Load.a.AllocationFactor=0.36956\n\
             New Load.b bus1=sourcebus kv=12.47 kvar=10 kw=20\n\
             New Load.c bus1=sourcebus kv=12.47 kw=20 kvar=10 pf=0.8\n\
             New Load.d bus1=sourcebus kv=12.47 kva=30 pf=-0.8\n\
             New Load.e bus1=sourcebus kv=12.47 xfkva=0 pf=0.98\n\
             Load.e.AllocationFactor=0.81\n\
             New Line.pa bus1=sourcebus.1.2.3 bus2=px.1.2 phases=3\n\
             New Line.pb bus1=sourcebus.2.3 bus2=py phases=3\n\
             New Line.pc bus1=sourcebus.3.1.2 bus2=pw.2 phases=3\n\
             New Linecode.a nphases=1 r1=1 x1=2 r0=4 x0=8 c1=3 c0=1 units=m\n\
             New Line.l1 bus1=sourcebus.1 bus2=x.1 linecode=a phases=1 length=1 units=m\n\
             New Line.l2 bus1=sourcebus.1.2 bus2=y.1.2 linecode=a phases=2 length=1 units=m\n",
            "t.dss",
            Path::new("."),
        )
        .unwrap();
        let f = Feeder::from_script(&s).unwrap();
        let power = |name: &str| -> c64 {
            let (_, r) = f.load_groups.iter().find(|(n, _)| n == name).unwrap();
            f.loads[r.clone()].iter().map(|l| l.s).sum::<c64>() / 1e3
        };
        for (name, kw, kvar) in [
            ("load.a", 16.6302, 8.054373467874456),
            ("load.b", 20.0, 10.794856442761745),
            ("load.c", 20.0, 10.0),
            ("load.d", 24.0, -18.0),
            ("load.e", 10.0, 2.030586606340042),
        ] {
            let s = power(name);
            assert!((s.re - kw).abs() < 1e-9 && (s.im - kvar).abs() < 1e-9, "{name}: {s}");
        }
        let a = &f.loads[f.load_groups[0].1.start];
        assert_eq!(a.model, LoadModel::Exponential { watts: 0.8, vars: 3.0 });
        // Conductors not named take their defaults (dss-python's NodeOrder).
        let order = |name: &str| -> Vec<u8> {
            let e = f.elements.iter().find(|e| e.name == name).unwrap();
            e.nodes.iter().map(|n| n.map_or(0, |k| f.nodes[k].1)).collect()
        };
        assert_eq!(order("line.pa"), [1, 2, 3, 1, 2, 3]);
        assert_eq!(order("line.pb"), [2, 3, 3, 1, 2, 3]);
        assert_eq!(order("line.pc"), [3, 1, 2, 2, 2, 3]);
        // Series admittance of a 1 m line: the inverse of Z1 = 1 + 2j Ω.
        let y = |name: &str| f.elements.iter().find(|e| e.name == name).unwrap().y.clone();
        let y1 = c64::new(1.0, 0.0) / c64::new(1.0, 2.0);
        let l1 = y("line.l1");
        assert!((l1[1] + y1).norm() < 1e-12, "{:?}", l1[1]);
        let l2 = y("line.l2");
        // 4 × 4 over (y.1, y.2 | x.1, x.2): no mutual term, Z1 on each phase.
        assert!((l2[2] + y1).norm() < 1e-12 && l2[1].norm() < 1e-12 && l2[3].norm() < 1e-12, "{l2:?}");
    }

    /// A settled solve's control state, set on a fresh copy, gives the same
    /// flow with the controls off; a state that does not fit is refused.
    #[test]
    fn a_control_state_carries_a_settled_solution() {
        let mut f = ieee123();
        f.set_load_multiplier(0.5).unwrap();
        let settled = f.solve().unwrap();
        let state = f.control_state();
        let mut g = ieee123();
        assert_ne!(state, g.control_state(), "the controls must have moved for this to test anything");
        g.controls_off = true;
        g.set_load_multiplier(0.5).unwrap();
        g.set_control_state(&state).unwrap();
        let held = g.solve().unwrap();
        let worst = held.v.iter().zip(&settled.v).map(|(a, b)| (a - b).norm() / b.norm().max(1.0)).fold(0.0, f64::max);
        assert!(worst < 1e-7, "differs by {worst:.2e}");
        let mut bad = state.clone();
        bad.taps[0] = 2.0;
        let named = format!("regcontrol.{}: tap 2", g.regulators[0].name);
        assert!(g.set_control_state(&bad).unwrap_err().to_string().contains(&named));
        bad.taps.pop();
        assert!(g.set_control_state(&bad).unwrap_err().to_string().contains("6 taps"));
    }

    /// PV added to loads gives the flow that the same PV systems written
    /// into the file give (a wye, a delta and a three-phase load).
    #[test]
    fn pv_added_at_loads_equals_pvsystems_in_the_file() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/123Bus");
        let text = std::fs::read_to_string(dir.join("IEEE123Master.dss")).unwrap();
        let pvs = [
            ("s1a", "1.1", 1, "wye", 2.4, 30.0),
            ("s35a", "35.1.2", 1, "delta", 4.16, 50.0),
            ("s47", "47", 3, "wye", 4.16, 90.0),
        ];
        let mut file = text.clone();
        for (load, bus, phases, conn, kv, kw) in pvs {
            file += &format!(
                "New PVSystem.pv_{load} bus1={bus} phases={phases} conn={conn} kv={kv} pmpp={kw} irradiance=1 pf=1\n"
            );
        }
        let script = Script::parse(&file, "IEEE123Master.dss", &dir).unwrap();
        let mut written = Feeder::from_script(&script).unwrap();
        let mut added = ieee123();
        for (load, .., kw) in pvs {
            let g = added.load_groups.iter().position(|(n, _)| *n == format!("load.{load}")).unwrap();
            added.add_pv(g, &format!("pv_{load}"), kw).unwrap();
        }
        for f in [&mut written, &mut added] {
            f.controls_off = true;
            f.set_load_multiplier(0.5).unwrap();
        }
        let (a, b) = (written.solve().unwrap(), added.solve().unwrap());
        let worst = a.v.iter().zip(&b.v).map(|(x, y)| (x - y).norm() / y.norm().max(1.0)).fold(0.0, f64::max);
        assert!(worst < 1e-9, "differs by {worst:.2e}");
        // ...and it moves the flow: without the PV, the voltages differ.
        let plain = {
            let mut f = ieee123();
            f.controls_off = true;
            f.set_load_multiplier(0.5).unwrap();
            f.solve().unwrap()
        };
        let moved = plain.v.iter().zip(&b.v).map(|(x, y)| (x - y).norm() / y.norm()).fold(0.0, f64::max);
        assert!(moved > 1e-4, "the PV changed the flow by only {moved:.2e}");
        assert!(added.add_pv(0, "bad", f64::NAN).is_err());
    }

    #[test]
    fn ieee123_converges_with_taps_in_band() {
        let mut f = ieee123();
        let sol = f.solve().unwrap();
        let (lo, hi) = sol.vm_pu.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        println!("taps {:?}, control iterations {}, vm {lo:.4}..{hi:.4}", sol.taps, sol.control_iterations);
        assert!(lo > 0.95 && hi < 1.06, "{lo} {hi}");
        // Every regulator ended inside its band: none wants a change.
        for r in &f.regulators {
            assert!(f.wanted_change(r, &sol.v).is_none(), "{} still out of band", r.name);
        }
    }
}
