//! Building a feeder from a script: buses and nodes, lines, transformers, loads, sources and controls.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

use faer::c64;

use super::control::{build_capcontrol, build_regulator};
use super::load::{build_injection, build_load};
use super::nodes::Builder;
use super::{Capacitor, Element, Feeder, Source, geometry};
use crate::dss::{self, Object, Prop, Script, Span, err, num, unit_length, yes};
use crate::linalg::{SQRT3, czero, invert};
use crate::profile::Profile;
use crate::{Error, Result};

/// Inverse of a small dense complex matrix, naming the element when it is singular.
fn invert_or(n: usize, m: &[c64], at: &Span, what: &str) -> Result<Vec<c64>> {
    invert(n, m).ok_or_else(|| err(at, format!("{what}: singular impedance matrix")))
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
        let mut b = Builder::new(script.notes.clone());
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
