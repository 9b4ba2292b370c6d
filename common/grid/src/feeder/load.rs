//! Loads, generators and PV systems: their branches and voltage dependence, as OpenDSS models them.

use faer::c64;

use super::Node;
use super::nodes::Builder;
use crate::Result;
use crate::dss::{self, Object, err, num};
use crate::linalg::SQRT3;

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

pub(super) fn build_load(o: &Object, b: &mut Builder) -> Result<Vec<LoadBranch>> {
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
pub(super) fn build_injection(o: &Object, b: &mut Builder) -> Result<Vec<LoadBranch>> {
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
