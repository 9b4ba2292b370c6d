//! The loaded flow and the control loop around it, as OpenDSS's static control mode runs it.

use faer::c64;

use super::chord::{Assembly, Carry};
use super::control::CapAction;
use super::{ControlEvent, Feeder, FlowSolution};
use crate::linalg::{SQRT3, czero};
use crate::{Error, Result};

/// Largest change of any node voltage between iterations, relative to its
/// magnitude (or 1 V), at which the flow has converged. OpenDSS's default is
/// 1e-4; tighter than 1e-8 runs into round-off where a winding floats on
/// nothing but its anti-float admittance (a delta secondary).
const TOLERANCE: f64 = 1e-8;
/// The same for the flows controls decide on before they settle: 1e-6 of
/// 120 V is 0.1 mV, against bands of volts (OpenDSS decides at 1e-4).
const CONTROL_TOLERANCE: f64 = 1e-6;
const MAX_ITERATIONS: usize = 100;

/// An armed regulator control: the delay it was armed with, and the
/// change it wants now (V); an armed capacitor control's delay and action.
type ArmedTap = Option<(f64, f64)>;
type ArmedCap = Option<(f64, CapAction)>;

impl Feeder {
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
}
