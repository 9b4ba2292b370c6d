//! Load and PV profiles: a multiplier per time step, a year at 15-minute
//! resolution (35 040 steps) unless a source gives another length. Each step
//! is one power-flow snapshot: [`super::feeder::Feeder::set_load_multiplier`].
//!
//! Sources:
//! - an OpenDSS `LoadShape` (`mult=[…]` with `interval=` hours, `minterval=`
//!   minutes or `sinterval=` seconds), held and repeated to fill the year;
//! - a CSV file of multipliers, one per line (a header line is skipped; with
//!   several columns the last is used), at 15-minute steps;
//! - synthesis, seeded, with the formulas below.
//!
//! Synthetic load, at day d (0..365) and hour h:
//!   m(t) = (1 + 0.15·cos(2π(d − 15)/365)) · D(h) · (1 + e_t),
//!   D(h) = 0.55 + 0.25·exp(−(h − 8)²/4.5) + 0.45·exp(−(h − 19)²/8), scaled so max D = 1,
//!   e_t AR(1): e_t = 0.95·e_{t−1} + 0.02·N(0, 1),
//! a winter-peaking feeder with a morning and a larger evening peak.
//!
//! Synthetic PV, with day length L(d) = 12 + 3·cos(2π(d − 172)/365) hours
//! centred on noon:
//!   m(t) = S(d) · max(0, sin(π(h − 12 + L/2)/L)) · c_t,
//!   S(d) = 0.8 + 0.2·cos(2π(d − 172)/365),
//!   c_t = clamp(1 − |u_t|, 0.1, 1), u_t = 0.9·u_{t−1} + 0.15·N(0, 1) (clouds).

use std::f64::consts::PI;
use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::dss::{self, Object};
use crate::{Error, Result};

/// 15-minute steps in a (non-leap) year.
pub const YEAR_STEPS: usize = 365 * 96;

#[derive(Clone, Debug, PartialEq)]
pub struct Profile {
    /// Step length, minutes.
    pub step_minutes: f64,
    pub values: Vec<f64>,
}

impl Profile {
    /// The multiplier at step `k`, repeating past the end.
    pub fn at(&self, k: usize) -> f64 {
        self.values[k % self.values.len()]
    }

    pub fn synthetic_load(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let daily = |h: f64| 0.55 + 0.25 * (-(h - 8.0).powi(2) / 4.5).exp() + 0.45 * (-(h - 19.0).powi(2) / 8.0).exp();
        let peak = (0..96).map(|q| daily(f64::from(q) / 4.0)).fold(0.0, f64::max);
        let mut e = 0.0;
        let values = (0..YEAR_STEPS)
            .map(|k| {
                let (d, h) = ((k / 96) as f64, (k % 96) as f64 / 4.0);
                let n: f64 = StandardNormal.sample(&mut rng);
                e = 0.95 * e + 0.02 * n;
                (1.0 + 0.15 * (2.0 * PI * (d - 15.0) / 365.0).cos()) * daily(h) / peak * (1.0 + e)
            })
            .collect();
        Self { step_minutes: 15.0, values }
    }

    pub fn synthetic_pv(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut u = 0.0;
        let values = (0..YEAR_STEPS)
            .map(|k| {
                let (d, h) = ((k / 96) as f64, (k % 96) as f64 / 4.0);
                let n: f64 = StandardNormal.sample(&mut rng);
                u = 0.9 * u + 0.15 * n;
                let season = (2.0 * PI * (d - 172.0) / 365.0).cos();
                let length = 12.0 + 3.0 * season;
                let sun = (PI * (h - 12.0 + length / 2.0) / length).sin().max(0.0);
                let sun = if (h - 12.0).abs() > length / 2.0 { 0.0 } else { sun };
                (0.8 + 0.2 * season) * sun * (1.0 - u.abs()).clamp(0.1, 1.0)
            })
            .collect();
        Self { step_minutes: 15.0, values }
    }

    /// Multipliers from a CSV file; errors name the file and line.
    pub fn from_csv(path: &Path) -> Result<Self> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: file.clone(), source })?;
        let mut values = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let last = line.rsplit(',').next().unwrap_or(line).trim();
            match last.parse::<f64>() {
                Ok(v) if v.is_finite() && v >= 0.0 => values.push(v),
                Ok(v) => {
                    return Err(Error::Parse {
                        file,
                        line: i + 1,
                        reason: format!("multiplier {v}: expected finite, ≥ 0"),
                    });
                }
                Err(_) if values.is_empty() && i == 0 => {} // a header
                Err(_) => return Err(Error::Parse { file, line: i + 1, reason: format!("`{last}` is not a number") }),
            }
        }
        if values.is_empty() {
            return Err(Error::Parse { file, line: 1, reason: "no multipliers".into() });
        }
        Ok(Self { step_minutes: 15.0, values })
    }

    /// An OpenDSS `LoadShape`'s multipliers at 15-minute steps over a year
    /// (held from each point to the next, repeated).
    /// The points come from `mult=[…]`, `mult=(file=x.csv)` or `csvfile=x.csv`
    /// (one multiplier per line, or `hour,mult`: the last column is read),
    /// the file relative to the script that names it.
    pub fn from_loadshape(o: &Object) -> Result<Self> {
        let mult = o.get("mult").or_else(|| o.get("csvfile")).ok_or_else(|| Error::Parse {
            file: o.at.file.clone(),
            line: o.at.line,
            reason: format!("loadshape.{}: no mult=[…], mult=(file=…) or csvfile=", o.name),
        })?;
        let file = match (mult.key.as_str(), mult.value.split_once('=')) {
            ("csvfile", _) => Some(mult.value.as_str()),
            (_, Some((k, v))) if k.trim().eq_ignore_ascii_case("file") => Some(v),
            _ => None,
        };
        let points = match file {
            Some(name) => {
                let dir = Path::new(&mult.at.file).parent().unwrap_or(Path::new("."));
                Self::from_csv(&dir.join(name.trim()))
                    .map_err(|e| Error::Parse {
                        file: mult.at.file.clone(),
                        line: mult.at.line,
                        reason: format!("loadshape.{}: {e}", o.name),
                    })?
                    .values
            }
            None => dss::numbers(mult)?,
        };
        let hours = match (o.get("interval"), o.get("minterval"), o.get("sinterval")) {
            (_, Some(p), _) => dss::number(p)? / 60.0,
            (_, _, Some(p)) => dss::number(p)? / 3600.0,
            (Some(p), _, _) => dss::number(p)?,
            _ => 1.0,
        };
        if points.is_empty() || hours.is_nan() || hours <= 0.0 {
            return Err(Error::Parse {
                file: mult.at.file.clone(),
                line: mult.at.line,
                reason: format!("loadshape.{}: needs points and a positive interval", o.name),
            });
        }
        let values = (0..YEAR_STEPS).map(|k| points[((k as f64 * 0.25 / hours) as usize) % points.len()]).collect();
        Ok(Self { step_minutes: 15.0, values })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_shapes_follow_their_formulas() {
        let load = Profile::synthetic_load(1);
        assert_eq!(load.values.len(), YEAR_STEPS);
        assert_eq!(load, Profile::synthetic_load(1));
        assert_ne!(load, Profile::synthetic_load(2));
        // Mean over the year by quarter hour: the evening peak beats the morning one, and night is lowest.
        let by_hour = |p: &Profile, h: usize| (0..365).map(|d| p.values[d * 96 + h * 4]).sum::<f64>() / 365.0;
        let (night, morning, evening) = (by_hour(&load, 3), by_hour(&load, 8), by_hour(&load, 19));
        assert!(evening > morning && morning > night, "{night} {morning} {evening}");
        // Winter (January) above summer (July), by the ±15% seasonal term.
        let month =
            |p: &Profile, d0: usize| (d0 * 96..(d0 + 30) * 96).map(|k| p.values[k]).sum::<f64>() / (30.0 * 96.0);
        let ratio = month(&load, 0) / month(&load, 181);
        assert!((ratio - 1.15 / 0.85).abs() < 0.05, "{ratio}");
        let pv = Profile::synthetic_pv(1);
        assert!(
            (0..365).all(|d| pv.values[d * 96] == 0.0 && pv.values[d * 96 + 23 * 4] == 0.0),
            "dark at midnight and 23:00"
        );
        assert!(pv.values.iter().all(|&v| (0.0..=1.0).contains(&v)));
        assert!(month(&pv, 160) > 1.3 * month(&pv, 334), "June above December");
    }

    #[test]
    fn loadshapes_and_csv_files_are_read_with_file_and_line_errors() {
        let s =
            dss::Script::parse("New LoadShape.day npts=4 interval=6 mult=[0.5 1 0.8 0.6]\n", "t.dss", Path::new("."))
                .unwrap();
        let p = Profile::from_loadshape(&s.objects[0]).unwrap();
        assert_eq!((p.at(0), p.at(23), p.at(24), p.at(95), p.at(96)), (0.5, 0.5, 1.0, 0.6, 0.5));
        let dir = std::env::temp_dir().join(format!("imsm-profile-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("p.csv");
        std::fs::write(&f, "time,mult\n0,0.5\n15,0.7\n").unwrap();
        // A LoadShape reading that file, by either spelling, relative to its script.
        let script = dir.join("shape.dss");
        for spec in ["mult=(file=p.csv)", "csvfile=p.csv"] {
            std::fs::write(&script, format!("New LoadShape.s npts=2 interval=12 {spec}\n")).unwrap();
            let s = dss::Script::load(&script).unwrap();
            let shape = Profile::from_loadshape(&s.objects[0]).unwrap();
            assert_eq!((shape.at(0), shape.at(48)), (0.5, 0.7), "{spec}");
        }
        std::fs::write(&script, "New LoadShape.s npts=2 interval=12 mult=(file=none.csv)\n").unwrap();
        let e = Profile::from_loadshape(&dss::Script::load(&script).unwrap().objects[0]).unwrap_err().to_string();
        assert!(e.contains("shape.dss:1:") && e.contains("none.csv"), "{e}");
        assert_eq!(Profile::from_csv(&f).unwrap().values, vec![0.5, 0.7]);
        std::fs::write(&f, "time,mult\n0,0.5\n15,x\n").unwrap();
        let e = Profile::from_csv(&f).unwrap_err().to_string();
        assert!(e.ends_with("p.csv:3: `x` is not a number"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
