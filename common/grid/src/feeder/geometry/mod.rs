//! Overhead-line impedances from conductor data and positions (`WireData`,
//! `LineGeometry`, `LineSpacing`), computed as OpenDSS's `LineConstants`
//! does, so that a feeder described by geometry solves to OpenDSS's answer:
//!
//! - series impedance per metre, for conductors i, j at (x, h):
//!   Z_ii = R_i + jωμ0/2π·ln(1/GMR_i) + Ze_ii and Z_ij = jωμ0/2π·ln(1/D_ij) + Ze_ij,
//!   where the earth return Ze follows the earth model (Deri by default,
//!   OpenDSS's `DefaultEarthModel`). At power frequency (40–1000 Hz) only the
//!   real part of the internal impedance counts and GMR stands for the
//!   internal inductance;
//! - shunt capacitance from Maxwell's potential coefficients with images,
//!   P_ii = ln(2h_i/r_i), P_ij = ln(D'_ij/D_ij), times 1/(2πε0), inverted;
//! - with `reduce=yes` the neutrals (conductors after `nphases`) are Kron
//!   reduced out of Z, Z_pp − Z_pn·Z_nn⁻¹·Z_np, and C keeps the phase block of
//!   the full nodal C (a grounded neutral has zero potential).
//!
//! μ0 = 12.56637e-7 and ε0 = 8.854e-12 are OpenDSS's rounded constants, so
//! the matrices agree with its `Yprim` to 1e-10 (its 2π = 6.283185307 is the
//! rest).

use crate::Result;
use crate::dss::{self, Object, Prop, Span, err, unit_length};
use crate::linalg::{czero, invert};
use faer::c64;
use std::collections::BTreeMap;

const MU0: f64 = 12.56637e-7;
const E0: f64 = 8.854e-12;
const TWO_PI: f64 = std::f64::consts::TAU;

/// One conductor type, in SI units (ohm/m, m).
#[derive(Clone, Debug)]
pub struct Wire {
    pub rdc: f64,
    pub rac: f64,
    pub gmr: f64,
    pub radius: f64,
    /// Radius for the capacitance (bundles); the radius unless given.
    pub cap_radius: f64,
}

/// Where each conductor hangs, which wire it is, and how many are phases.
#[derive(Clone, Debug)]
pub struct Geometry {
    pub wires: Vec<Wire>,
    /// Horizontal position and height, metres.
    pub x: Vec<f64>,
    pub h: Vec<f64>,
    pub phases: usize,
    /// Kron-reduce the conductors after `phases` out.
    pub reduce: bool,
}

/// How the earth return path is modelled (OpenDSS's `EarthModel`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EarthModel {
    /// Carson's first two terms, with R_ac for the conductor.
    Carson,
    /// Carson's series to the fourth order (Tleis's notation).
    FullCarson,
    /// Deri's complex depth, with a skin-effect conductor from R_dc.
    Deri,
}

impl EarthModel {
    pub fn parse(p: &Prop) -> Result<Self> {
        match p.value.to_ascii_lowercase().as_str() {
            "carson" => Ok(Self::Carson),
            "fullcarson" => Ok(Self::FullCarson),
            "deri" => Ok(Self::Deri),
            other => Err(err(&p.at, format!("earthmodel={other}: expected Carson, FullCarson or Deri"))),
        }
    }
}

fn metres(p: &Prop) -> Result<f64> {
    Ok(unit_length(&p.value, &p.at)?.unwrap_or(1.0))
}

/// A `WireData` object. Properties are applied in order with OpenDSS's
/// defaulting rules (R_ac = 1.02·R_dc and back, GMR = 0.7788·radius and
/// back, a missing radius unit taken from the GMR's and back, the
/// capacitance radius from the first radius given, else the radius).
pub fn wire(o: &Object) -> Result<Wire> {
    let (mut rdc, mut rac, mut gmr, mut radius, mut cap) = (-1.0, -1.0, -1.0, -1.0, -1.0);
    let (mut r_unit, mut gmr_unit, mut rad_unit) = (None, None, None);
    for p in &o.props {
        match p.key.as_str() {
            "rdc" => {
                rdc = dss::number(p)?;
                if rac < 0.0 {
                    rac = 1.02 * rdc;
                }
            }
            "rac" => {
                rac = dss::number(p)?;
                if rdc < 0.0 {
                    rdc = rac / 1.02;
                }
            }
            "runits" => r_unit = Some(metres(p)?),
            "gmrac" => {
                gmr = dss::number(p)?;
                if radius < 0.0 {
                    radius = gmr / 0.7788;
                }
            }
            "gmrunits" => {
                gmr_unit = Some(metres(p)?);
                rad_unit = rad_unit.or(gmr_unit);
            }
            "radius" | "diam" => {
                radius = dss::number(p)? / if p.key == "diam" { 2.0 } else { 1.0 };
                if gmr < 0.0 {
                    gmr = 0.7788 * radius;
                }
                if cap < 0.0 {
                    cap = radius;
                }
            }
            "radunits" => {
                rad_unit = Some(metres(p)?);
                gmr_unit = gmr_unit.or(rad_unit);
            }
            "capradius" => cap = dss::number(p)?,
            _ => {}
        }
    }
    let what = format!("wiredata.{}", o.name);
    if rdc <= 0.0 && rac <= 0.0 {
        return Err(err(&o.at, format!("{what}: give Rdc or Rac (> 0)")));
    }
    if gmr <= 0.0 || radius <= 0.0 {
        return Err(err(&o.at, format!("{what}: give GMRac, radius or diam (> 0)")));
    }
    let (r, g, a) = (1.0 / r_unit.unwrap_or(1.0), gmr_unit.unwrap_or(1.0), rad_unit.unwrap_or(1.0));
    Ok(Wire {
        rdc: rdc * r,
        rac: rac * r,
        gmr: gmr * g,
        radius: radius * a,
        cap_radius: if cap < 0.0 { radius * a } else { cap * a },
    })
}

/// A `LineSpacing`: positions without wires, for a line's `spacing=` + `wires=`.
#[derive(Clone, Debug)]
pub struct Spacing {
    pub x: Vec<f64>,
    pub h: Vec<f64>,
    pub phases: usize,
    pub at: Span,
}

pub fn spacing(o: &Object) -> Result<Spacing> {
    let (mut n, mut phases, mut x, mut h, mut unit) = (3, None, None, None, 0.3048);
    for p in &o.props {
        match p.key.as_str() {
            "nconds" => n = count(p)?,
            "nphases" => phases = Some(count(p)?),
            "x" => x = Some(dss::numbers(p)?),
            "h" => h = Some(dss::numbers(p)?),
            "units" => unit = metres(p)?,
            _ => {}
        }
    }
    let what = format!("linespacing.{}", o.name);
    let coords = |v: Option<Vec<f64>>, key: &str| match v {
        Some(v) if v.len() == n => Ok(v.iter().map(|c| c * unit).collect()),
        Some(v) => Err(err(&o.at, format!("{what}: {key} has {} values for {n} conductors", v.len()))),
        None => Err(err(&o.at, format!("{what}: no {key}="))),
    };
    let (x, h) = (coords(x, "x")?, coords(h, "h")?);
    Ok(Spacing { x, h, phases: phases.unwrap_or(n).min(n), at: o.at.clone() })
}

fn count(p: &Prop) -> Result<usize> {
    let v = dss::number(p)?;
    if (1.0..=100.0).contains(&v) && v.fract() == 0.0 {
        Ok(v as usize)
    } else {
        Err(err(&p.at, format!("{}={}: expected a whole number from 1 to 100", p.key, p.value)))
    }
}

fn find_wire<'a>(wires: &'a BTreeMap<String, Wire>, name: &str, at: &Span) -> Result<&'a Wire> {
    wires.get(&name.to_ascii_lowercase()).ok_or_else(|| err(at, format!("wire={name}: no such WireData")))
}

/// A `LineGeometry`, read as OpenDSS edits one: `cond=` selects the
/// conductor that `wire=`, `x=`, `h=` and `units=` describe, and a conductor
/// without `units=` takes the last unit given (feet at first).
pub fn geometry(o: &Object, wires: &BTreeMap<String, Wire>, spacings: &BTreeMap<String, Spacing>) -> Result<Geometry> {
    let what = format!("linegeometry.{}", o.name);
    let mut n = 3;
    let mut phases = None;
    let mut active = 0;
    let mut last_unit = 0.3048;
    let mut wire: Vec<Option<Wire>> = vec![None; n];
    let (mut x, mut h) = (vec![0.0; n], vec![0.0; n]);
    let mut unit: Vec<Option<f64>> = vec![None; n];
    let mut reduce = false;
    for p in &o.props {
        match p.key.as_str() {
            "nconds" => {
                n = count(p)?;
                (wire, x, h, unit) = (vec![None; n], vec![0.0; n], vec![0.0; n], vec![None; n]);
                (active, last_unit) = (0, 0.3048);
            }
            "nphases" => phases = Some(count(p)?),
            "cond" => {
                let k = count(p)?;
                if k > n {
                    return Err(err(&p.at, format!("cond={k}: {what} has {n} conductors")));
                }
                active = k - 1;
                unit[active] = unit[active].or(Some(last_unit));
            }
            "wire" => wire[active] = Some(find_wire(wires, &p.value, &p.at)?.clone()),
            "x" => x[active] = dss::number(p)?,
            "h" => h[active] = dss::number(p)?,
            "units" => {
                last_unit = metres(p)?;
                unit[active] = Some(last_unit);
            }
            "reduce" => reduce = dss::yes(p),
            "wires" => {
                let names = dss::words(p);
                if names.len() != n {
                    return Err(err(&p.at, format!("wires: {} names for {n} conductors", names.len())));
                }
                for (k, name) in names.iter().enumerate() {
                    wire[k] = Some(find_wire(wires, name, &p.at)?.clone());
                }
            }
            "spacing" => {
                let s = spacings
                    .get(&p.value.to_ascii_lowercase())
                    .ok_or_else(|| err(&p.at, format!("spacing={}: no such LineSpacing", p.value)))?;
                if s.x.len() != n {
                    return Err(err(&p.at, format!("spacing={}: {} conductors, {what} has {n}", p.value, s.x.len())));
                }
                (x, h, unit) = (s.x.clone(), s.h.clone(), vec![Some(1.0); n]);
            }
            "cncable" | "tscable" | "cncables" | "tscables" => {
                return Err(err(&p.at, format!("{what}: {} (cable constants) is not supported", p.key)));
            }
            _ => {}
        }
    }
    let wires = wire
        .into_iter()
        .enumerate()
        .map(|(k, w)| w.ok_or_else(|| err(&o.at, format!("{what}: conductor {} has no wire=", k + 1))))
        .collect::<Result<Vec<_>>>()?;
    // A conductor never given a unit is in metres, as OpenDSS reads its -1 code.
    let scale = |v: Vec<f64>| v.iter().zip(&unit).map(|(c, u)| c * u.unwrap_or(1.0)).collect();
    let phases = match phases {
        Some(p) => p.min(n),
        None if reduce => return Err(err(&o.at, format!("{what}: reduce=yes needs nphases="))),
        None => n,
    };
    let g = Geometry { wires, x: scale(x), h: scale(h), phases, reduce };
    check(&g).map_err(|reason| err(&o.at, format!("{what}: {reason}")))?;
    Ok(g)
}

/// A line's own `spacing=` + `wires=`: OpenDSS reduces the neutrals whenever
/// the spacing has more conductors than phases.
pub fn from_spacing(s: &Spacing, names: &Prop, wires: &BTreeMap<String, Wire>) -> Result<Geometry> {
    let names = dss::words(names);
    let n = s.x.len();
    if names.len() != n {
        return Err(err(&s.at, format!("wires: {} names for a spacing of {n} conductors", names.len())));
    }
    let wires = names.iter().map(|w| find_wire(wires, w, &s.at).cloned()).collect::<Result<Vec<_>>>()?;
    let g = Geometry { wires, x: s.x.clone(), h: s.h.clone(), phases: s.phases, reduce: n > s.phases };
    check(&g).map_err(|reason| err(&s.at, reason))?;
    Ok(g)
}

/// OpenDSS's `ConductorsInSameSpace`: every height above ground, no two
/// conductors overlapping.
fn check(g: &Geometry) -> std::result::Result<(), String> {
    for (i, &h) in g.h.iter().enumerate() {
        if h <= 0.0 {
            return Err(format!("conductor {} height must be > 0", i + 1));
        }
    }
    for i in 0..g.x.len() {
        for j in i + 1..g.x.len() {
            if (g.x[i] - g.x[j]).hypot(g.h[i] - g.h[j]) < g.wires[i].radius + g.wires[j].radius {
                return Err(format!("conductors {} and {} occupy the same space", i + 1, j + 1));
            }
        }
    }
    Ok(())
}

/// Series impedance (ohm/m) and shunt capacitance (nF/m), row-major, of
/// order `phases` when reduced, else every conductor.
pub fn per_metre(g: &Geometry, frequency: f64, rho: f64, model: EarthModel) -> (usize, Vec<c64>, Vec<f64>) {
    let n = g.x.len();
    let w = TWO_PI * frequency;
    let l = c64::new(0.0, w * MU0 / TWO_PI);
    let me = c64::new(0.0, w * MU0 / rho).sqrt();
    let power_frequency = frequency > 40.0 && frequency < 1000.0;
    let ze = |i: usize, j: usize| -> c64 {
        let (hi, hj, dx) = (g.h[i].abs(), g.h[j].abs(), g.x[i] - g.x[j]);
        match model {
            EarthModel::Carson => c64::new(w * MU0 / 8.0, (w * MU0 / TWO_PI) * (658.5 * (rho / frequency).sqrt()).ln()),
            EarthModel::FullCarson => {
                full_carson(hi, hj, dx, i == j, frequency, rho) * (w * MU0 / std::f64::consts::PI)
            }
            EarthModel::Deri if i == j => l * ((c64::new(hi, 0.0) + me.inv()) * 2.0).ln(),
            EarthModel::Deri => {
                let hterm = c64::new(hi + hj, 0.0) + me.inv() * 2.0;
                l * (hterm * hterm + c64::new(dx * dx, 0.0)).sqrt().ln()
            }
        }
    };
    let zint = |i: usize| -> c64 {
        let wire = &g.wires[i];
        match model {
            EarthModel::Carson | EarthModel::FullCarson => c64::new(wire.rac, w * MU0 / (8.0 * std::f64::consts::PI)),
            EarthModel::Deri => {
                let one_j = c64::new(1.0, 1.0);
                let alpha = one_j * (frequency * MU0 / wire.rdc).sqrt();
                let ratio = if alpha.norm() > 35.0 { c64::new(1.0, 0.0) } else { bessel_i0(alpha) / bessel_i1(alpha) };
                one_j * ratio * ((wire.rdc * frequency * MU0).sqrt() / 2.0)
            }
        }
    };
    let mut z = vec![czero(); n * n];
    let mut p = vec![czero(); n * n];
    let pfactor = -1.0 / TWO_PI / E0 / w;
    for i in 0..n {
        let mut zi = zint(i);
        let spacing = if power_frequency {
            zi.im = 0.0;
            l * (1.0 / g.wires[i].gmr).ln()
        } else {
            l * (1.0 / g.wires[i].radius).ln()
        };
        z[i * n + i] = zi + spacing + ze(i, i);
        p[i * n + i] = c64::new(0.0, pfactor * (2.0 * g.h[i] / g.wires[i].cap_radius).ln());
        for j in 0..i {
            let d = (g.x[i] - g.x[j]).hypot(g.h[i] - g.h[j]);
            let image = (g.x[i] - g.x[j]).hypot(g.h[i] + g.h[j]);
            z[i * n + j] = l * (1.0 / d).ln() + ze(i, j);
            z[j * n + i] = z[i * n + j];
            p[i * n + j] = c64::new(0.0, pfactor * (image / d).ln());
            p[j * n + i] = p[i * n + j];
        }
    }
    // P is well conditioned (heights over radii), so it always inverts.
    let yc = invert(n, &p).unwrap_or_else(|| vec![czero(); n * n]);
    let keep = if g.reduce && g.phases < n { g.phases } else { n };
    let z = if keep < n { kron(n, keep, &z) } else { z };
    let c = (0..keep * keep).map(|k| yc[(k / keep) * n + k % keep].im / w * 1e9).collect();
    (keep, z, c)
}

/// Z_pp − Z_pn·Z_nn⁻¹·Z_np for the first `keep` conductors.
fn kron(n: usize, keep: usize, z: &[c64]) -> Vec<c64> {
    let m = n - keep;
    let znn: Vec<c64> = (0..m * m).map(|k| z[(keep + k / m) * n + keep + k % m]).collect();
    let inv = invert(m, &znn).unwrap_or_else(|| vec![czero(); m * m]);
    let mut out = vec![czero(); keep * keep];
    for i in 0..keep {
        for j in 0..keep {
            let mut s = z[i * n + j];
            for a in 0..m {
                for b in 0..m {
                    s -= z[i * n + keep + a] * inv[a * m + b] * z[(keep + b) * n + j];
                }
            }
            out[i * keep + j] = s;
        }
    }
    out
}

/// Carson's earth-return series to fourth order, in units of ωμ0/π, with
/// OpenDSS's correction term 0.5·ln(D_ij) (its Z already holds ln(1/D)).
fn full_carson(hi: f64, hj: f64, dx: f64, same: bool, f: f64, rho: f64) -> c64 {
    let pi = std::f64::consts::PI;
    let b1 = 1.0 / (3.0 * 2f64.sqrt());
    let b2 = 1.0 / 16.0;
    let b3 = b1 / 3.0 / 5.0;
    let b4 = b2 / 4.0 / 6.0;
    let (d2, d4) = (b2 * pi / 4.0, b4 * pi / 4.0);
    let c2: f64 = 1.3659315;
    let c4 = c2 + 1.0 / 4.0 + 1.0 / 6.0;
    let (d, theta) = if same {
        (2.0 * hi, 0.0)
    } else {
        let d = (hi + hj).hypot(dx);
        (d, ((hi + hj) / d).acos())
    };
    let m = 2.8099e-3 * d * (f / rho).sqrt();
    let re = pi / 8.0 - b1 * m * theta.cos()
        + b2 * m * m * ((c2.exp() / m).ln() * (2.0 * theta).cos() + theta * (2.0 * theta).sin())
        + b3 * m.powi(3) * (3.0 * theta).cos()
        - d4 * m.powi(4) * (4.0 * theta).cos();
    let im = 0.5 * (1.85138 / m).ln() + b1 * m * theta.cos() - d2 * m * m * (2.0 * theta).cos()
        + b3 * m.powi(3) * (3.0 * theta).cos()
        - b4 * m.powi(4) * ((c4.exp() / m).ln() * (4.0 * theta).cos() + theta * (4.0 * theta).sin())
        + 0.5 * d.ln();
    c64::new(re, im)
}

/// I0(z) = Σ (z²/4)^k / (k!)², summed until a term is below 1e-10.
fn bessel_i0(z: c64) -> c64 {
    let q = z * z * 0.25;
    let (mut sum, mut term) = (c64::new(1.0, 0.0) + q, q);
    for k in 2..=1000 {
        term = term * q / (k * k) as f64;
        sum += term;
        if term.norm_sqr() < 1e-20 {
            break;
        }
    }
    sum
}

/// I1(z) = (z/2)·Σ (z²/4)^k / (k!(k+1)!), summed until a term is below 1e-10.
fn bessel_i1(z: c64) -> c64 {
    let q = z * z * 0.25;
    let (mut term, mut sum) = (z * 0.5, z * 0.5);
    for k in 1..=500 {
        term = term * q / (k * (k + 1)) as f64;
        sum += term;
        if term.norm_sqr() < 1e-20 {
            break;
        }
    }
    sum
}

#[cfg(test)]
mod tests;
