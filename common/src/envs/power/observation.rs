//! Where each part of the observation sits, and how an instance writes it.

use super::*;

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

    /// One slot's parts, then the tail's, as [`Env::observation_parts`] gives them.
    pub fn parts(&self) -> Vec<(&'static str, usize)> {
        let starts = [
            ("present", Self::PRESENT),
            ("site", Self::SITE),
            ("silent", Self::SILENT),
            ("flagged", Self::FLAGGED),
            ("channel", Self::CHANNEL),
            ("full", self.full()),
            ("covered", self.covered()),
            ("targets", self.targets()),
            ("gain", self.gain()),
            ("peers_silent", self.peers_silent()),
            ("tried", self.tried()),
            ("phasors", self.readings()),
        ];
        let ends = starts.iter().skip(1).map(|s| s.1).chain([self.block()]);
        let slot = starts.iter().zip(ends).map(|(&(name, at), end)| (name, end - at));
        slot.chain([("budget_left", 1), ("steps_left", 1), ("dark_share", 1)]).collect()
    }
}

/// A slot's width in rows: the most any bus's PMU reads, at most
/// `slot_rows` (0: no limit). Where that cuts a PMU's rows, it says which,
/// once per grid and width: the physics and the observability analysis
/// still use them all, the observation shows the first ones.
pub(super) fn slot_width(grid: &Grid, slot_rows: usize) -> usize {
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

/// A bus index as an observation value in (0, 1]; 0 means none.
pub(super) fn site_code(bus: usize, n: usize) -> f32 {
    (bus + 1) as f32 / n as f32
}

pub(super) fn site_of(code: f32, n: usize) -> Option<usize> {
    let k = (code * n as f32).round() as i64 - 1;
    (k >= 0 && (k as usize) < n).then_some(k as usize)
}

impl PowerEnv {
    /// The PMU rows at `bus` this episode: the grid's, or where the controls
    /// moved a regulator, its admittance now.
    pub(super) fn rows_at(&self, bus: usize) -> &BusRows {
        self.moved.iter().find(|(b, _)| *b == bus).map_or(&self.grid.rows[bus], |(_, r)| r)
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
pub(super) struct NoiseRng(ChaCha8Rng);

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
