//! Controls that act between power-flow solutions, as OpenDSS's static
//! (snapshot) control mode runs them: `RegControl` moves transformer taps,
//! `CapControl` switches capacitor steps.
//!
//! Each control samples the last solution; one that wants to act is armed
//! with its delay and keeps its place while it still wants to act (a control
//! back inside its band is disarmed). Then every armed control whose delay is
//! the smallest acts, and the flow is solved again. Static mode does not
//! advance the clock, so a regulator (15 s by default) always acts before a
//! capacitor armed at 100 s, and a capacitor opened during the solve may
//! close again only after its dead time plus its on-delay. The facts are
//! from OpenDSS's `RegControl.pas` and `CapControl.pas`, read in the search
//! corpus.

use faer::c64;

use super::transformer::Transformer;
use super::{Element, Feeder, Node};
use crate::dss::{Object, err, num};
use crate::linalg::czero;
use crate::{Error, Result};

/// Where a feeder's controls stand: each regulator's tap (per unit, on
/// its tapped winding), each capacitor's closed steps, and which capacitor
/// controls have opened their bank (a reclose then waits for the dead time).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ControlState {
    pub taps: Vec<f64>,
    pub closed: Vec<usize>,
    pub opened: Vec<bool>,
}

/// A `RegControl` (without reverse power or a remote bus).
#[derive(Clone, Debug)]
pub struct Regulator {
    pub name: String,
    pub transformer: usize,
    /// Monitored (and tapped) winding, 0-based.
    pub winding: usize,
    pub vreg: f64,
    pub band: f64,
    pub pt_ratio: f64,
    pub ct_primary: f64,
    pub r: f64,
    pub x: f64,
    pub delay: f64,
    pub max_tap_change: u32,
    /// Phase monitored, 0-based.
    pub pt_phase: usize,
}

/// A capacitor bank, switchable in equal steps.
#[derive(Clone, Debug)]
pub struct Capacitor {
    pub name: String,
    pub element: usize,
    /// The admittance with every step closed.
    pub y_full: Vec<c64>,
    pub steps: usize,
    pub closed: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CapKind {
    /// Reactive power into the monitored terminal, kvar.
    Kvar,
    /// Current magnitude at the monitored phase over the CT ratio, A.
    Current,
    /// Voltage magnitude at the monitored phase over the PT ratio, V.
    Voltage,
}

/// A `CapControl` of type kvar, current or voltage, with voltage override.
#[derive(Clone, Debug)]
pub struct CapControl {
    pub name: String,
    pub capacitor: usize,
    /// Monitored element and its terminal (0-based).
    pub element: usize,
    pub terminal: usize,
    pub kind: CapKind,
    pub pt_ratio: f64,
    pub ct_ratio: f64,
    pub on: f64,
    pub off: f64,
    pub delay_on: f64,
    pub delay_off: f64,
    pub dead_time: f64,
    pub volt_override: bool,
    pub vmin: f64,
    pub vmax: f64,
    /// Phases sampled, 0-based.
    pub pt_phase: usize,
    pub ct_phase: usize,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CapAction {
    /// Close one more step.
    Close,
    /// Open one step.
    Open,
}

/// The position in `items` of the one `o` names by `key` (`transformer=t1`),
/// with `noun` in the error when there is none.
fn named<T>(o: &Object, key: &str, items: &[T], name: impl Fn(&T) -> &str, noun: &str) -> Result<usize> {
    let p = o.get(key).ok_or_else(|| err(&o.at, format!("{}.{}: no {key}=", o.class, o.name)))?;
    let wanted = p.value.to_ascii_lowercase();
    items.iter().position(|x| name(x) == wanted).ok_or_else(|| err(&p.at, format!("{key}={}: no such {noun}", p.value)))
}

pub(super) fn build_regulator(o: &Object, transformers: &[Transformer]) -> Result<Regulator> {
    let transformer = named(o, "transformer", transformers, |t| &t.name, "transformer")?;
    let winding = num(o, "winding", 1.0)? as usize;
    if !(1..=transformers[transformer].windings.len()).contains(&winding) {
        return Err(err(&o.at, format!("regcontrol.{}: winding={winding}", o.name)));
    }
    Ok(Regulator {
        name: o.name.clone(),
        transformer,
        winding: winding - 1,
        vreg: num(o, "vreg", 120.0)?,
        band: num(o, "band", 3.0)?,
        pt_ratio: num(o, "ptratio", 60.0)?,
        ct_primary: num(o, "ctprim", 300.0)?,
        r: num(o, "r", 0.0)?,
        x: num(o, "x", 0.0)?,
        delay: num(o, "delay", 15.0)?,
        max_tap_change: num(o, "maxtapchange", 16.0)? as u32,
        pt_phase: (num(o, "ptphase", 1.0)? as usize).saturating_sub(1),
    })
}

/// A `CapControl`, with OpenDSS's defaults (type current, PT and CT ratio
/// 60, on 300, off 200, 15 s delays, 300 s dead time, override limits 115
/// and 126 V).
pub(super) fn build_capcontrol(o: &Object, elements: &[Element], capacitors: &[Capacitor]) -> Result<CapControl> {
    let what = format!("capcontrol.{}", o.name);
    let capacitor = named(o, "capacitor", capacitors, |c| &c.name, "capacitor")?;
    let element = named(o, "element", elements, |e| &e.name, "element (class.name)")?;
    let terminal = num(o, "terminal", 1.0)? as usize;
    if !(1..=elements[element].buses.len()).contains(&terminal) {
        return Err(err(
            &o.at,
            format!("{what}: terminal={terminal}, {} has {}", elements[element].name, elements[element].buses.len()),
        ));
    }
    let kind = match o.get("type").map(|p| p.value.to_ascii_lowercase()) {
        None => CapKind::Current,
        Some(t) if t.starts_with("kvar") => CapKind::Kvar,
        Some(t) if t.starts_with('c') => CapKind::Current,
        Some(t) if t.starts_with('v') => CapKind::Voltage,
        Some(t) => {
            let at = &o.get("type").map_or(o.at.clone(), |p| p.at.clone());
            return Err(err(at, format!("type={t}: expected kvar, current or voltage (time and pf are not modelled)")));
        }
    };
    let phase = |key: &str| -> Result<usize> {
        match o.get(key) {
            Some(p) if p.value.parse::<usize>().is_err() => Err(err(
                &p.at,
                format!("{key}={}: expected a phase number (avg, max and min are not modelled)", p.value),
            )),
            _ => Ok((num(o, key, 1.0)? as usize).saturating_sub(1)),
        }
    };
    let yes = |key: &str| o.get(key).is_some_and(crate::dss::yes);
    Ok(CapControl {
        name: o.name.clone(),
        capacitor,
        element,
        terminal: terminal - 1,
        kind,
        pt_ratio: num(o, "ptratio", 60.0)?,
        ct_ratio: num(o, "ctratio", 60.0)?,
        on: num(o, "onsetting", 300.0)?,
        off: num(o, "offsetting", 200.0)?,
        delay_on: num(o, "delay", 15.0)?,
        delay_off: num(o, "delayoff", 15.0)?,
        dead_time: num(o, "deadtime", 300.0)?,
        volt_override: yes("voltoverride"),
        vmin: num(o, "vmin", 115.0)?,
        vmax: num(o, "vmax", 126.0)?,
        pt_phase: phase("ptphase")?,
        ct_phase: phase("ctphase")?,
    })
}

impl Feeder {
    pub(super) fn tap_step(&self, r: &Regulator) -> i32 {
        let w = &self.transformers[r.transformer].windings[r.winding];
        ((w.tap - (w.max_tap + w.min_tap) / 2.0) / w.tap_increment()).round() as i32
    }

    /// The tap change (per unit) a regulator wants, or `None` inside its band.
    pub(super) fn wanted_change(&self, reg: &Regulator, v: &[c64]) -> Option<f64> {
        let t = &self.transformers[reg.transformer];
        let w = &t.windings[reg.winding];
        let volt = |n: Node| n.map_or(czero(), |i| v[i]);
        let (a, bneg) = w.coil(reg.pt_phase, t.phases, t.delta_direction);
        let mut vcontrol = (volt(a) - volt(bneg)) / reg.pt_ratio;
        if reg.ct_primary > 0.0 && (reg.r != 0.0 || reg.x != 0.0) {
            // Current into the winding's terminal at the monitored phase.
            let e = &self.elements[t.element];
            let m = e.nodes.len();
            let row = t.windings[..reg.winding].iter().map(|w| w.nodes.len()).sum::<usize>() + reg.pt_phase;
            let i_in: c64 = (0..m).map(|j| e.y[row * m + j] * volt(e.nodes[j])).sum();
            vcontrol += c64::new(reg.r, reg.x) * (i_in / reg.ct_primary);
        }
        let actual = vcontrol.norm();
        if (reg.vreg - actual).abs() <= reg.band / 2.0 {
            return None;
        }
        let boost = (reg.vreg - actual) * reg.pt_ratio / w.coil_volts(t.phases);
        let inc = w.tap_increment();
        let change = (boost / inc).round() * inc;
        let room = if change > 0.0 { w.tap < w.max_tap } else { w.tap > w.min_tap };
        (change != 0.0 && room).then_some(change)
    }

    /// Voltages at, and currents into, an element's terminal.
    fn terminal_state(&self, element: usize, terminal: usize, v: &[c64]) -> (Vec<c64>, Vec<c64>) {
        let e = &self.elements[element];
        let m = e.nodes.len();
        let per = m / e.buses.len().max(1);
        let volt = |n: Node| n.map_or(czero(), |i| v[i]);
        let rows = terminal * per..(terminal + 1) * per;
        let vt = rows.clone().map(|k| volt(e.nodes[k])).collect();
        // An opened element carries nothing.
        let it = rows
            .map(|k| if e.open { czero() } else { (0..m).map(|j| e.y[k * m + j] * volt(e.nodes[j])).sum() })
            .collect();
        (vt, it)
    }

    /// What a capacitor control wants after the last solution, as
    /// `CapControl.Sample` decides it: the voltage override first, then the
    /// control's own quantity against its on and off settings.
    pub(super) fn cap_wanted(&self, cc: &CapControl, v: &[c64]) -> Option<CapAction> {
        let cap = &self.capacitors[cc.capacitor];
        let closed = cap.closed > 0;
        let (vt, it) = self.terminal_state(cc.element, cc.terminal, v);
        let at = |x: &[c64], p: usize| x.get(p).copied().unwrap_or_else(czero);
        if cc.volt_override && cc.kind != CapKind::Voltage {
            let vtest = at(&vt, cc.pt_phase).norm() / cc.pt_ratio;
            if !closed && vtest < cc.vmin {
                return Some(CapAction::Close);
            }
            if closed && vtest > cc.vmax {
                return Some(CapAction::Open);
            }
        }
        let value = match cc.kind {
            CapKind::Kvar => vt.iter().zip(&it).map(|(v, i)| (v * i.conj()).im).sum::<f64>() / 1e3,
            CapKind::Current => at(&it, cc.ct_phase).norm() / cc.ct_ratio,
            CapKind::Voltage => at(&vt, cc.pt_phase).norm() / cc.pt_ratio,
        };
        // Voltage control closes on low readings; kvar and current on high ones.
        let (wants_on, wants_off) = match cc.kind {
            CapKind::Voltage => (value < cc.on, value > cc.off),
            _ => (value > cc.on, value < cc.off),
        };
        if !closed {
            wants_on.then_some(CapAction::Close)
        } else if wants_off {
            Some(CapAction::Open)
        } else {
            (cap.closed < cap.steps && wants_on).then_some(CapAction::Close)
        }
    }

    /// Where the controls stand now (see [`ControlState`]).
    pub fn control_state(&self) -> ControlState {
        ControlState {
            taps: self.regulators.iter().map(|r| self.transformers[r.transformer].windings[r.winding].tap).collect(),
            closed: self.capacitors.iter().map(|c| c.closed).collect(),
            opened: self.cap_opened.clone(),
        }
    }

    /// Moves the controls to `state` (one taken from this feeder, or a
    /// clone of it), so that a solve starts from them.
    pub fn set_control_state(&mut self, state: &ControlState) -> Result<()> {
        let bad = |what: &str, why: String| Err(Error::invalid("control state", format!("{what}: {why}")));
        if state.taps.len() != self.regulators.len()
            || state.closed.len() != self.capacitors.len()
            || state.opened.len() != self.capcontrols.len()
        {
            return bad(
                "shape",
                format!(
                    "{} taps, {} capacitors and {} capacitor controls for {}, {} and {}",
                    state.taps.len(),
                    state.closed.len(),
                    state.opened.len(),
                    self.regulators.len(),
                    self.capacitors.len(),
                    self.capcontrols.len()
                ),
            );
        }
        for (r, &tap) in self.regulators.iter().zip(&state.taps) {
            let w = &self.transformers[r.transformer].windings[r.winding];
            if !(tap.is_finite() && (w.min_tap..=w.max_tap).contains(&tap)) {
                return bad(
                    &format!("regcontrol.{}", r.name),
                    format!("tap {tap} outside [{}, {}]", w.min_tap, w.max_tap),
                );
            }
        }
        if let Some((c, &n)) = self.capacitors.iter().zip(&state.closed).find(|(c, n)| **n > c.steps) {
            return bad(&format!("capacitor.{}", c.name), format!("{n} closed steps of {}", c.steps));
        }
        for k in 0..self.regulators.len() {
            let r = &self.regulators[k];
            let (t, w) = (r.transformer, r.winding);
            if self.transformers[t].windings[w].tap != state.taps[k] {
                self.transformers[t].windings[w].tap = state.taps[k];
                self.rebuild_transformer(t);
            }
        }
        for (k, &n) in state.closed.iter().enumerate() {
            if self.capacitors[k].closed != n {
                self.set_capacitor(k, n);
            }
        }
        self.cap_opened.clone_from(&state.opened);
        Ok(())
    }

    /// Sets how many of a capacitor's steps are closed, and its admittance.
    pub(super) fn set_capacitor(&mut self, k: usize, closed: usize) {
        let cap = &mut self.capacitors[k];
        cap.closed = closed.min(cap.steps);
        let share = cap.closed as f64 / cap.steps as f64;
        self.elements[cap.element].y = cap.y_full.iter().map(|y| y * share).collect();
    }
}
