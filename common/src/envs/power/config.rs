//! The power environment's configuration, as written in a run's `[env]`
//! table (`name = "power"`), with the checks that make a bad file fail early.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::env::RewardMode;
use crate::{Error, Result};

/// Relative weights of the ways a compromised sensor fails.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AttackMix {
    /// The sensor sends nothing (a denial of service on the device).
    pub silence: f64,
    /// The sensor sends false phasors; the bad-data detector flags its frame.
    pub false_data: f64,
    /// Its current transformers read false; the whole frame is flagged, as
    /// IEEE C37.118 has one data-valid bit per frame. Re-enabling does not
    /// mend hardware; reporting voltage only does.
    pub ct_fault: f64,
}

impl Default for AttackMix {
    fn default() -> Self {
        Self { silence: 1.0, false_data: 1.0, ct_fault: 1.0 }
    }
}

/// What each episode knocks out.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AttackConfig {
    /// k: sensors compromised per episode.
    pub sensors: usize,
    pub mix: AttackMix,
    /// Probability that one communication channel of one feeder section
    /// is jammed as well, silencing every sensor of the section on it.
    pub jam: f64,
    /// Sensors per feeder section: consecutive groups of this many in
    /// breadth-first order from the source. A jam's reach scales with this,
    /// not with the feeder, so that a large feeder's jam is a local event
    /// (IEEE 8500's 1747 sensors are 28 sections; IEEE 123's 51, one).
    pub section: usize,
    /// Probability of a line outage as well: a branch whose loss leaves the
    /// network connected (none on a radial feeder).
    pub line_outage: f64,
}

impl Default for AttackConfig {
    fn default() -> Self {
        Self { sensors: 3, mix: AttackMix::default(), jam: 0.2, section: 64, line_outage: 0.3 }
    }
}

/// The cost of each reconfiguration.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Costs {
    /// Reset and re-authenticate a sensor.
    pub reenable: f64,
    /// Move a sensor to another channel.
    pub channel: f64,
    /// Switch a sensor between reporting voltage and currents, and voltage only.
    pub mode: f64,
    /// Replace a sensor where it stands, sound and in full mode: a crew
    /// visit, the one repair for a false CT at a bus no other sensor sees
    /// around (a service transformer's secondary with its drops).
    pub replace: f64,
    /// Relocate a sensor to another bus: a crew visit.
    pub relocate: f64,
}

/// In units of one bus's observability, which the reward counts: a
/// re-enable is worth a fifth of a bus, so that restoring a bus pays for
/// the actions it takes. At 1 a repair that recovers one bus nets nothing,
/// and ending every episode at once is optimal (measured: training settles
/// there within 13 k steps).
impl Default for Costs {
    fn default() -> Self {
        Self { reenable: 0.2, channel: 0.1, mode: 0.05, replace: 0.5, relocate: 0.5 }
    }
}

/// Every knob of the environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PowerConfig {
    /// `ieee123`, `ieee8500`, EPRI's `ckt7` and `ckt24`, a bundled MATPOWER
    /// case by name (`case14`), or a path to a `.m` or OpenDSS `.dss` file.
    pub case: String,
    /// The fraction of buses in the operator's system basis (see the module
    /// notes): in (0, 1].
    pub coverage: f64,
    /// Seeds the order in which the covered region grows from the source.
    pub coverage_seed: u64,
    /// The buses that carry PMUs, by name; empty (the default) places a
    /// minimum set without zero injection, so that every bus is measured directly.
    pub sensors: Vec<String>,
    /// Whether zero-injection buses count for observability (Kirchhoff's law).
    pub zero_injection: bool,
    /// Communication channels the sensors are spread over.
    pub channels: usize,
    pub attack: AttackConfig,
    pub costs: Costs,
    /// The most an episode may spend; a dearer action is refused.
    pub budget: f64,
    pub max_steps: usize,
    /// Relocation targets offered per sensor: the nearest free buses.
    pub relocations: usize,
    /// At most this many sensors are shown and acted on, alarms first, then
    /// by how many buses only they observe.
    pub candidates: usize,
    /// The most readings (complex rows) a slot of the observation shows: a
    /// PMU's voltages, then its branch currents in the file's order. A PMU
    /// that reads more (a service transformer's secondary with 168 drops
    /// on EPRI's ckt7 reads 510) shows its first `slot_rows`, with a
    /// warning naming it; the power flow and the observability analysis use
    /// every row. 0 shows them all. The default, 24, is above every bus of
    /// the bundled IEEE cases (at most 15 rows), so it cuts only utility
    /// feeders' secondaries.
    pub slot_rows: usize,
    pub reward: RewardMode,
    /// Relative σ of a reading's Gaussian error.
    pub noise_std: f64,
    pub outlier_prob: f64,
    pub outlier_scale: [f64; 2],
    /// The load multiplier over a year at 15-minute steps: a CSV file of
    /// multipliers (see `grid::profile`), `"synthetic"` for the synthetic
    /// profile, or empty (the default): a feeder's own yearly shapes where
    /// each of its loads names one (`yearly=`, EPRI's ckt7 and ckt24), the
    /// synthetic profile otherwise. Each episode draws a time from it.
    pub profile: String,
    /// Seeds the synthetic load profile.
    pub profile_seed: u64,
    /// Log-σ of each load's own lognormal factor (mean 1) on top of the
    /// profile, drawn at every reset; 0 scales every load alike.
    pub load_sigma: f64,
    /// Each step advances the profile by one 15-minute interval and moves
    /// each load's factor by an AR(1) step, and the flow is re-solved.
    pub drift: bool,
    /// Regulator and capacitor controls act in every episode's power flow;
    /// `false` holds them at their nominal settings (an operator who locks
    /// them).
    pub controls: bool,
    /// Share of a feeder's loads that carry a PV system (which ones, seeded
    /// by `pv_seed`); 0, the default, is none.
    pub pv_share: f64,
    /// Each PV system's rating at full sun, per kW of its load's rated P.
    pub pv_size: f64,
    /// Seeds which loads get PV and the synthetic irradiance profile every
    /// PV system follows (the same 15-minute steps as the load profile).
    pub pv_seed: u64,
}

impl Default for PowerConfig {
    fn default() -> Self {
        Self {
            case: "ieee123".into(),
            coverage: 1.0,
            coverage_seed: 0,
            sensors: Vec::new(),
            zero_injection: true,
            channels: 4,
            attack: AttackConfig::default(),
            costs: Costs::default(),
            budget: 2.0,
            max_steps: 16,
            relocations: 2,
            candidates: 64,
            slot_rows: 24,
            reward: RewardMode::Sparse,
            noise_std: 0.02,
            outlier_prob: 0.02,
            outlier_scale: [5.0, 10.0],
            profile: String::new(),
            profile_seed: 0,
            load_sigma: 0.2,
            drift: false,
            controls: true,
            pv_share: 0.0,
            pv_size: 1.0,
            pv_seed: 0,
        }
    }
}

impl PowerConfig {
    pub fn with_case(case: &str) -> Self {
        Self { case: case.into(), ..Self::default() }
    }

    /// The file `case` names: the bundled feeders by name, else a path.
    pub fn case_path(&self) -> PathBuf {
        let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data");
        match self.case.as_str() {
            "ieee123" => data.join("opendss/123Bus/IEEE123Master.dss"),
            "ieee8500" => data.join("opendss/8500-Node/Master.dss"),
            "ckt7" => data.join("opendss/EPRI/ckt7/Master_ckt7.dss"),
            "ckt24" => data.join("opendss/EPRI/ckt24/master_ckt24.dss"),
            other => match other.strip_prefix("case") {
                // `case14`, `case_ieee30`, …: a bundled MATPOWER case by name.
                Some(_) if !other.contains(['/', '.']) => data.join(format!("matpower/{other}.m")),
                _ => PathBuf::from(other),
            },
        }
    }

    pub fn validate(&self) -> Result<()> {
        let f = |field: &str, reason: String| Err(Error::config(format!("env.{field}"), reason));
        if !(self.coverage > 0.0 && self.coverage <= 1.0) {
            return f("coverage", format!("must be in (0, 1], got {}", self.coverage));
        }
        if self.channels == 0 || self.channels > 64 {
            return f("channels", format!("must be in 1..=64, got {}", self.channels));
        }
        if self.max_steps == 0 || self.max_steps > 100_000 {
            return f("max_steps", format!("must be in 1..=100000, got {}", self.max_steps));
        }
        if self.candidates == 0 || self.candidates > 4096 {
            return f("candidates", format!("must be in 1..=4096, got {}", self.candidates));
        }
        if self.slot_rows != 0 && !(3..=4096).contains(&self.slot_rows) {
            return f("slot_rows", format!("must be 0 (every row) or in 3..=4096, got {}", self.slot_rows));
        }
        if self.relocations > 16 {
            return f("relocations", format!("must be at most 16, got {}", self.relocations));
        }
        if !(self.load_sigma >= 0.0 && self.load_sigma <= 2.0) {
            return f("load_sigma", format!("must be in [0, 2], got {}", self.load_sigma));
        }
        if !(0.0..=1.0).contains(&self.pv_share) {
            return f("pv_share", format!("must be in [0, 1], got {}", self.pv_share));
        }
        if !(self.pv_size >= 0.0 && self.pv_size <= 100.0) {
            return f("pv_size", format!("must be in [0, 100] kW per kW of load, got {}", self.pv_size));
        }
        if !(self.budget >= 0.0 && self.budget.is_finite()) {
            return f("budget", format!("must be finite and >= 0, got {}", self.budget));
        }
        let c = self.costs;
        for (v, name) in [
            (c.reenable, "reenable"),
            (c.channel, "channel"),
            (c.mode, "mode"),
            (c.replace, "replace"),
            (c.relocate, "relocate"),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return f(&format!("costs.{name}"), format!("must be finite and >= 0, got {v}"));
            }
        }
        let a = self.attack;
        for (v, name) in [(a.jam, "jam"), (a.line_outage, "line_outage")] {
            if !(0.0..=1.0).contains(&v) {
                return f(&format!("attack.{name}"), format!("a probability in [0, 1], got {v}"));
            }
        }
        if a.section == 0 {
            return f("attack.section", "must be at least 1 sensor".into());
        }
        if self.channels == 1 && a.jam > 0.0 {
            return f(
                "attack.jam",
                format!(
                    "is {} with one channel, where no channel change can escape the jam: set channels >= 2 or jam = 0",
                    a.jam
                ),
            );
        }
        let m = a.mix;
        if [m.silence, m.false_data, m.ct_fault].iter().any(|w| !(*w >= 0.0 && w.is_finite())) {
            return f("attack.mix", "weights must be finite and >= 0".into());
        }
        if a.sensors > 0 && m.silence + m.false_data + m.ct_fault <= 0.0 {
            return f("attack.mix", "at least one kind needs a positive weight".into());
        }
        if a.sensors == 0 && a.jam == 0.0 && a.line_outage == 0.0 {
            return f("attack", "nothing is attacked: set sensors > 0, jam > 0 or line_outage > 0".into());
        }
        if !(self.noise_std >= 0.0 && self.noise_std.is_finite()) {
            return f("noise_std", format!("must be finite and >= 0, got {}", self.noise_std));
        }
        if !(0.0..=1.0).contains(&self.outlier_prob) {
            return f("outlier_prob", format!("must be in [0, 1], got {}", self.outlier_prob));
        }
        let [lo, hi] = self.outlier_scale;
        if !(lo.is_finite() && hi.is_finite() && 1.0 <= lo && lo <= hi) {
            return f("outlier_scale", format!("must be [lo, hi] with 1 <= lo <= hi, got [{lo}, {hi}]"));
        }
        Ok(())
    }
}
