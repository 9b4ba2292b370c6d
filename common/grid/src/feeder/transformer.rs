//! Transformers of any number of windings, as OpenDSS models them: wye or
//! delta windings, taps, leakage reactances between every pair of windings,
//! winding resistances, and a magnetising branch (`%imag`, `%noloadloss`).
//! Single-phase centre-tapped service transformers, as on the IEEE 8500
//! feeder's secondaries, are three-winding units whose third winding is
//! connected in reverse (`X.0.2`).
//!
//! The admittance follows OpenDSS's construction. Short-circuit impedances
//! between winding 1 and every other winding, and between each other pair,
//! give an (n−1)-square impedance matrix on a one-volt base; its inverse,
//! spread over the n windings by the incidence matrix `[−1 | I]`, is the
//! one-volt winding admittance. Scaling each winding by one over its coil
//! voltage and tap turns it into siemens between the coil's two conductors.

use faer::c64;

use super::nodes::{Builder, Node};
use crate::Result;
use crate::dss::{self, Object, Prop, err};
use crate::linalg::{SQRT3, czero, invert};

#[derive(Clone, Debug)]
pub struct Transformer {
    pub name: String,
    pub phases: usize,
    pub windings: Vec<Winding>,
    /// Short-circuit reactances in percent on winding 1's kVA, for the pairs
    /// 1–2, 1–3, …, 1–n, 2–3, …, (n−1)–n (OpenDSS's `XscArray` order).
    pub xsc: Vec<f64>,
    /// Magnetising current and no-load loss, percent of winding 1's rating.
    pub pct_imag: f64,
    pub pct_noload_loss: f64,
    /// Anti-float admittance, parts per million of the rating.
    pub ppm: f64,
    /// Index of its element in the feeder.
    pub element: usize,
    /// Which way delta coils turn: +1 puts phase p's coil from conductor p
    /// to p+1, −1 from p to p−1. OpenDSS chooses so that the low-voltage
    /// side of a delta–wye or wye–delta unit lags by 30° (ANSI), or leads
    /// with `LeadLag=Lead`/`Euro`.
    pub delta_direction: i8,
}

#[derive(Clone, Debug)]
pub struct Winding {
    pub bus: usize,
    /// Phase nodes, then the neutral (wye) — one per conductor.
    pub nodes: Vec<Node>,
    pub delta: bool,
    pub kv: f64,
    pub kva: f64,
    pub r_percent: f64,
    pub tap: f64,
    pub min_tap: f64,
    pub max_tap: f64,
    pub taps: u32,
    /// Neutral-to-ground impedance of a wye winding, ohms; `rneut < 0` is
    /// OpenDSS's "open" (the default).
    pub rneut: f64,
    pub xneut: f64,
}

impl Winding {
    /// Voltage across one coil at rated tap, volts.
    pub fn coil_volts(&self, phases: usize) -> f64 {
        if phases == 1 || self.delta { self.kv * 1e3 } else { self.kv * 1e3 / SQRT3 }
    }

    /// The conductors of phase `p`'s coil, as positions among this winding's
    /// conductors: (positive, negative), the negative absent for a wye
    /// winding whose neutral is not brought out.
    fn coil_conductors(&self, p: usize, phases: usize, direction: i8) -> (usize, Option<usize>) {
        if self.delta {
            let next = if direction < 0 { (p + phases - 1) % phases } else { (p + 1) % phases };
            (p, Some(next))
        } else {
            (p, (self.nodes.len() > phases).then_some(phases))
        }
    }

    /// The coil of phase `p`: (positive node, negative node).
    pub fn coil(&self, p: usize, phases: usize, direction: i8) -> (Node, Node) {
        let (a, b) = self.coil_conductors(p, phases, direction);
        (self.nodes[a], b.and_then(|b| self.nodes[b]))
    }

    pub fn tap_increment(&self) -> f64 {
        (self.max_tap - self.min_tap) / f64::from(self.taps)
    }
}

impl Transformer {
    /// OpenDSS's anti-float admittance for winding `i`: half of ppm·VA/V²
    /// on each conductor of each coil.
    fn y_ppm(&self, i: usize, va_phase: f64) -> c64 {
        let v = self.windings[i].coil_volts(self.phases);
        c64::new(0.0, -self.ppm * 1e-6 * va_phase / (v * v) / 2.0)
    }

    /// The short-circuit impedances between winding 1 and each other
    /// winding, with their mutual terms (OpenDSS's ZB), ohms on a one-volt
    /// base, order windings − 1.
    fn zb(&self) -> Vec<c64> {
        let nw = self.windings.len();
        // One-volt base: ohms per unit are per-unit values times 1/VA per phase.
        let zbase = self.phases as f64 / (self.windings[0].kva * 1e3);
        let r = |i: usize| self.windings[i].r_percent / 100.0;
        let pair = |i: usize, j: usize| -> f64 {
            // Position of pair (i, j), i < j, in 12, 13, …, 1n, 23, … order.
            let k = (0..i).map(|a| nw - 1 - a).sum::<usize>() + (j - i - 1);
            self.xsc[k] / 100.0
        };
        let m = nw - 1;
        let mut zb = vec![czero(); m * m];
        for i in 0..m {
            zb[i * m + i] = c64::new(r(0) + r(i + 1), pair(0, i + 1)) * zbase;
        }
        for i in 0..m {
            for j in i + 1..m {
                let zij = c64::new(r(i + 1) + r(j + 1), pair(i + 1, j + 1)) * zbase;
                let v = (zb[i * m + i] + zb[j * m + j] - zij) * 0.5;
                zb[i * m + j] = v;
                zb[j * m + i] = v;
            }
        }
        zb
    }

    /// The primitive admittance over all windings' conductors (winding 1's,
    /// then winding 2's, …), siemens, row-major.
    pub fn admittance(&self) -> (Vec<Node>, Vec<c64>) {
        let nw = self.windings.len();
        let phases = self.phases;
        let va_phase = self.windings[0].kva * 1e3 / phases as f64;
        let zbase = 1.0 / va_phase;
        let m = nw - 1;
        // Invertible: `build` checked it.
        let yb = invert(m, &self.zb()).unwrap_or_else(|| vec![czero(); m * m]);
        // Y_1V = Aᵀ·YB·A with A = [−1 | I].
        let mut y1 = vec![czero(); nw * nw];
        for i in 0..m {
            for j in 0..m {
                let v = yb[i * m + j];
                y1[(i + 1) * nw + (j + 1)] += v;
                y1[(i + 1) * nw] -= v;
                y1[j + 1] -= v;
                y1[0] += v;
            }
        }
        // OpenDSS puts the magnetising branch on winding 2, "closest to the core".
        if nw > 1 {
            y1[nw + 1] += c64::new(self.pct_noload_loss / 100.0, -self.pct_imag / 100.0) / zbase;
        }
        let scale: Vec<f64> = self.windings.iter().map(|w| 1.0 / (w.coil_volts(phases) * w.tap)).collect();
        let offset: Vec<usize> =
            self.windings.iter().scan(0, |acc, w| Some(std::mem::replace(acc, *acc + w.nodes.len()))).collect();
        let nodes: Vec<Node> = self.windings.iter().flat_map(|w| w.nodes.iter().copied()).collect();
        let n = nodes.len();
        let mut yp = vec![czero(); n * n];
        for p in 0..phases {
            let coils: Vec<(usize, Option<usize>)> = self
                .windings
                .iter()
                .zip(&offset)
                .map(|(w, &o)| {
                    let (a, b) = w.coil_conductors(p, phases, self.delta_direction);
                    (o + a, b.map(|b| o + b))
                })
                .collect();
            for (i, &(ai, bi)) in coils.iter().enumerate() {
                for (j, &(aj, bj)) in coils.iter().enumerate() {
                    let y = y1[i * nw + j] * (scale[i] * scale[j]);
                    for (x, sx) in [(Some(ai), 1.0), (bi, -1.0)] {
                        for (z, sz) in [(Some(aj), 1.0), (bj, -1.0)] {
                            if let (Some(x), Some(z)) = (x, z) {
                                yp[x * n + z] += y * (sx * sz);
                            }
                        }
                    }
                }
                // Anti-float: half of ppm·VA/V² on each conductor of each coil, as OpenDSS.
                let y_ppm = self.y_ppm(i, va_phase);
                yp[ai * n + ai] += y_ppm;
                if let Some(bi) = bi {
                    yp[bi * n + bi] += y_ppm;
                }
            }
        }
        // A wye neutral: grounded through rneut + j·xneut, or (open) bumped once more by the anti-float.
        for (i, w) in self.windings.iter().enumerate() {
            if w.delta || w.nodes.len() <= phases {
                continue;
            }
            let k = offset[i] + phases;
            yp[k * n + k] += match (w.rneut, w.xneut) {
                (r, _) if r < 0.0 => self.y_ppm(i, va_phase),
                (r, x) if r == 0.0 && x == 0.0 => c64::new(1e6, 0.0),
                (r, x) => c64::new(1.0, 0.0) / c64::new(r, x),
            };
        }
        (nodes, yp)
    }
}

/// One winding's data as the script gives it, before its bus is resolved.
#[derive(Clone)]
struct Spec {
    bus: Option<Prop>,
    delta: bool,
    kv: f64,
    kva: f64,
    r: f64,
    tap: f64,
    min_tap: f64,
    max_tap: f64,
    taps: u32,
    rneut: f64,
    xneut: f64,
}

impl Default for Spec {
    fn default() -> Self {
        Spec {
            bus: None,
            delta: false,
            kv: 12.47,
            kva: 1000.0,
            r: 0.2,
            tap: 1.0,
            min_tap: 0.9,
            max_tap: 1.1,
            taps: 32,
            rneut: -1.0,
            xneut: 0.0,
        }
    }
}

/// OpenDSS's default reactances for `n` windings: 7% (1–2), 35% (1–3), 30% (2–3), else 7%.
fn default_xsc(n: usize) -> Vec<f64> {
    let mut x = vec![7.0; n * (n - 1) / 2];
    if n >= 3 {
        x[1] = 35.0;
        x[n - 1] = 30.0;
    }
    x
}

/// A `Transformer` with its `XfmrCode`, if any: the code's properties stand
/// where `XfmrCode=` does, so later properties override them.
pub(super) fn build(
    o: &Object,
    b: &mut Builder,
    element: usize,
    codes: &std::collections::BTreeMap<String, Object>,
) -> Result<Transformer> {
    let mut props: Vec<Prop> = Vec::new();
    for p in &o.props {
        if p.key == "xfmrcode" {
            let code = codes
                .get(&p.value.to_ascii_lowercase())
                .ok_or_else(|| err(&p.at, format!("xfmrcode={}: no such XfmrCode", p.value)))?;
            props.extend(code.props.iter().cloned());
        } else {
            props.push(p.clone());
        }
    }
    let mut phases = 3;
    let mut w = vec![Spec::default(); 2];
    let mut xsc = default_xsc(2);
    let (mut pct_imag, mut pct_noload_loss, mut ppm, mut active) = (0.0, 0.0, 1.0, 0usize);
    let mut hv_leads_lv = false;
    let list = |p: &Prop| -> Vec<Prop> {
        dss::words(p).into_iter().map(|v| Prop { key: p.key.clone(), value: v, at: p.at.clone() }).collect()
    };
    let pair_index = |n: usize, i: usize, j: usize| (0..i).map(|a| n - 1 - a).sum::<usize>() + (j - i - 1);
    for p in &props {
        let n = w.len();
        match p.key.as_str() {
            "phases" => phases = dss::number(p)? as usize,
            "windings" => {
                let k = dss::number(p)? as usize;
                if !(2..=8).contains(&k) {
                    return Err(err(&p.at, format!("windings={k}: expected 2 to 8")));
                }
                w = vec![Spec::default(); k];
                xsc = default_xsc(k);
            }
            "wdg" => {
                let k = dss::number(p)? as usize;
                if !(1..=n).contains(&k) {
                    return Err(err(&p.at, format!("wdg={k}: this transformer has {n} windings")));
                }
                active = k - 1;
            }
            "bus" => w[active].bus = Some(p.clone()),
            "conn" => w[active].delta = p.value.to_ascii_lowercase().starts_with('d'),
            "kv" => w[active].kv = dss::number(p)?,
            "kva" => w[active].kva = dss::number(p)?,
            "%r" => w[active].r = dss::number(p)?,
            "tap" => w[active].tap = dss::number(p)?,
            "mintap" => w[active].min_tap = dss::number(p)?,
            "maxtap" => w[active].max_tap = dss::number(p)?,
            "numtaps" => w[active].taps = dss::number(p)? as u32,
            "rneut" => w[active].rneut = dss::number(p)?,
            "xneut" => w[active].xneut = dss::number(p)?,
            "buses" => list(p).into_iter().take(n).enumerate().for_each(|(k, v)| w[k].bus = Some(v)),
            "conns" => list(p)
                .iter()
                .take(n)
                .enumerate()
                .for_each(|(k, v)| w[k].delta = v.value.to_ascii_lowercase().starts_with('d')),
            "kvs" | "kvas" | "%rs" | "taps" => {
                for (k, v) in list(p).iter().take(n).enumerate() {
                    let x = dss::number(v)?;
                    match p.key.as_str() {
                        "kvs" => w[k].kv = x,
                        "kvas" => w[k].kva = x,
                        "%rs" => w[k].r = x,
                        _ => w[k].tap = x,
                    }
                }
            }
            "xhl" | "x12" => xsc[0] = dss::number(p)?,
            "xht" | "x13" if n >= 3 => xsc[1] = dss::number(p)?,
            "xlt" | "x23" if n >= 3 => xsc[pair_index(n, 1, 2)] = dss::number(p)?,
            "xscarray" => {
                let v = dss::numbers(p)?;
                if v.len() != xsc.len() {
                    return Err(err(
                        &p.at,
                        format!("xscarray: {} values for {n} windings (expected {})", v.len(), xsc.len()),
                    ));
                }
                xsc = v;
            }
            "%loadloss" => {
                let r = dss::number(p)? / 2.0;
                w[0].r = r;
                w[1].r = r;
            }
            "%noloadloss" => pct_noload_loss = dss::number(p)?,
            "%imag" => pct_imag = dss::number(p)?,
            "ppm_antifloat" => ppm = dss::number(p)?,
            "leadlag" => {
                hv_leads_lv = match p.value.to_ascii_lowercase().as_str() {
                    "lead" | "euro" => true,
                    "lag" | "ansi" => false,
                    other => return Err(err(&p.at, format!("leadlag={other}: expected lead, lag, ansi or euro"))),
                }
            }
            _ => {}
        }
    }
    if phases == 0 {
        return Err(err(&o.at, format!("transformer.{}: phases=0", o.name)));
    }
    if let Some(k) = xsc.iter().position(|x| x.is_nan() || *x <= 0.0) {
        return Err(err(&o.at, format!("transformer.{}: reactance {} is {}, expected > 0", o.name, k + 1, xsc[k])));
    }
    let mut windings = Vec::new();
    for (k, s) in w.into_iter().enumerate() {
        let bus = s.bus.ok_or_else(|| err(&o.at, format!("transformer.{}: winding {} has no bus", o.name, k + 1)))?;
        if !(s.kv > 0.0 && s.kva > 0.0) {
            return Err(err(&o.at, format!("transformer.{}: winding {} needs kV > 0 and kVA > 0", o.name, k + 1)));
        }
        let conductors = if s.delta { phases } else { phases + 1 };
        let (bus_index, nodes) = b.terminal(&bus, conductors, phases)?;
        windings.push(Winding {
            bus: bus_index,
            nodes,
            delta: s.delta,
            kv: s.kv,
            kva: s.kva,
            r_percent: s.r,
            tap: s.tap,
            min_tap: s.min_tap,
            max_tap: s.max_tap,
            taps: s.taps,
            rneut: s.rneut,
            xneut: s.xneut,
        });
    }
    let delta_direction = if windings[0].delta == windings[1].delta {
        1
    } else {
        let hv_delta = if windings[0].kv >= windings[1].kv { windings[0].delta } else { windings[1].delta };
        if hv_delta != hv_leads_lv { -1 } else { 1 }
    };
    let t = Transformer {
        name: o.name.clone(),
        phases,
        windings,
        xsc,
        pct_imag,
        pct_noload_loss,
        ppm,
        element,
        delta_direction,
    };
    if invert(t.windings.len() - 1, &t.zb()).is_none() {
        return Err(err(
            &o.at,
            format!("transformer.{}: its short-circuit impedances are singular (as when X12 + X13 = X23)", o.name),
        ));
    }
    Ok(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dss::Script;
    use crate::feeder::Feeder;
    use std::path::Path;

    /// Entries of OpenDSS's own `Yprim` (dss-python 0.15.7) for two of the
    /// IEEE 8500 feeder's transformers, with their definitions copied from
    /// its files: a centre-tapped service transformer and the delta–wye
    /// substation unit.
    #[test]
    fn admittance_matches_opendss_yprim() {
        let s = Script::parse(
            "New Circuit.c basekv=115\n\
             New XfmrCode.CT15 phases=1 windings=3 kvs=[7.2 0.12 0.12] kVAs=[15.0 15.0 15.0] %imag=0.5 \
             %Rs=[0.6 1.2 1.2] %noloadloss=.2 Xhl=2.04 Xht=2.04 Xlt=1.36\n\
             New Transformer.ct XfmrCode=CT15 buses=[L2804253.1 X2804253A.1.0 X2804253A.0.2]\n\
             New Transformer.HVMV_Sub phases=3 windings=2 buses=(sourcebus, lsb.1.2.3.0)\n\
             ~ conns=(delta wye) kvs=(115, 12.47) kvas=(27500, 27500) xhl=15.51 sub=y subname=HVMV_Sub\n\
             ~ wdg=1 %r=0.67202\n~ wdg=2 %r=0.67202\n",
            "t.dss",
            Path::new("."),
        )
        .unwrap();
        let f = Feeder::from_script(&s).unwrap();
        let y = |name: &str, i: usize, j: usize| {
            let e = f.elements.iter().find(|e| e.name == name).unwrap();
            e.y[i * e.nodes.len() + j]
        };
        let check = |got: c64, re: f64, im: f64| {
            let want = c64::new(re, im);
            assert!((got - want).norm() < 1e-9 * want.norm(), "{got} vs OpenDSS {want}");
        };
        // Conductors: L.1, ground | X.1, ground | ground, X.2.
        check(y("transformer.ct", 0, 0), 0.008018988965871183, -0.011360234512993434);
        check(y("transformer.ct", 0, 2), -0.24056966897613558, 0.34080703104952526);
        check(y("transformer.ct", 2, 2), 40.07241141775617, -28.846254660897724);
        check(y("transformer.ct", 2, 4), -25.636147945854706, 8.392623943759544);
        check(y("transformer.ct", 4, 4), 40.07032808442283, -28.841046327564392);
        // Conductors: HV a b c | LV a b c n (OpenDSS also lists an unused HV neutral).
        let sub = "transformer.hvmv_sub";
        check(y(sub, 0, 0), 0.0007687502654791265, -0.008871252008257178);
        check(y(sub, 3, 0), -0.006139702068416987, 0.07085114957973535);
        // The LV side lags (ANSI): phase a's coil faces HV a−c, not a−b.
        check(y(sub, 3, 2), 0.006139702068416987, -0.07085114957973535);
        assert_eq!(y(sub, 3, 1), czero());
        check(y(sub, 3, 3), 0.09807070821739408, -1.1317198917421172);
        check(y(sub, 6, 6), 0.29421212465218227, -3.3951597636502773);
    }

    #[test]
    fn bad_transformers_name_file_and_line() {
        for (body, expect) in [
            ("New Transformer.t windings=3 buses=[a b]\n", "winding 3 has no bus"),
            ("New Transformer.t xfmrcode=nope buses=[a b]\n", "xfmrcode=nope: no such XfmrCode"),
            ("New Transformer.t buses=[a b] xhl=0\n", "reactance 1 is 0"),
            (
                "New Transformer.t windings=3 buses=[a b c] %rs=[0 0 0] xhl=1 xht=1 xlt=4\n",
                "short-circuit impedances are singular",
            ),
            ("New Transformer.t buses=[a b] wdg=3\n", "wdg=3: this transformer has 2 windings"),
            ("New Transformer.t windings=3 buses=[a b c] xscarray=[1 2]\n", "xscarray: 2 values"),
            ("New Transformer.t buses=[a b] leadlag=sideways\n", "leadlag=sideways"),
        ] {
            let s = Script::parse(&format!("New Circuit.c\n{body}"), "t.dss", Path::new(".")).unwrap();
            let e = Feeder::from_script(&s).unwrap_err().to_string();
            assert!(e.starts_with("t.dss:2:") && e.contains(expect), "{body}: {e}");
        }
    }
}
