//! What an experiment reports: each trial's convergence from its metrics,
//! `summary.csv` (one row per trial) and `cases.csv` (one row per case and
//! method, with 95% intervals).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::spec::Convergence;
use super::trial::{Trial, TrialResult};
use crate::policy::wilson;

/// One update's point of a training curve.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    pub version: u64,
    pub env_steps: u64,
    /// The mean extrinsic return of the last 20 episodes, once there are any.
    pub mean_return: Option<f64>,
    pub extrinsic: f64,
    pub intrinsic: f64,
}

/// A trial's updates over all its sittings. A resumed sitting restarts from
/// its checkpoint, so the updates an earlier sitting made after that
/// checkpoint were lost, and its records of them are dropped.
pub fn curve(segments: &[impl AsRef<Path>]) -> Result<Vec<Point>> {
    let mut all: Vec<Point> = Vec::new();
    for path in segments {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)?;
        let mut seg = Vec::new();
        for line in text.lines() {
            // A sitting cut off mid-line leaves a partial last line.
            let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else { continue };
            if v["kind"] != "update" {
                continue;
            }
            let f = |k: &str| v[k].as_f64().unwrap_or(0.0);
            seg.push(Point {
                version: v["version"].as_u64().unwrap_or(0),
                env_steps: v["env_steps"].as_u64().unwrap_or(0),
                mean_return: v["mean_return_20"].as_f64(),
                extrinsic: f("extrinsic_mean"),
                intrinsic: f("intrinsic_mean"),
            });
        }
        if let Some(first) = seg.first() {
            all.retain(|p| p.version < first.version);
        }
        all.extend(seg);
    }
    Ok(all)
}

/// Where a curve converged by `c`'s rule: the first update from which the
/// moving average stays within `epsilon · max(1, |final|)` of its final value
/// to the end, if that span is at least `window` updates long.
pub fn converged_at(curve: &[Point], c: Convergence) -> Option<Point> {
    let ma: Vec<(usize, f64)> = curve.iter().enumerate().filter_map(|(i, p)| Some((i, p.mean_return?))).collect();
    let &(last, fin) = ma.last()?;
    let band = c.epsilon * fin.abs().max(1.0);
    let from = ma.iter().rev().take_while(|(_, m)| (m - fin).abs() <= band).last()?.0;
    let span = curve[last].version - curve[from].version;
    (span >= c.window).then_some(curve[from])
}

/// One trial's row of `summary.csv`.
pub struct Row {
    pub case: String,
    pub method: String,
    pub seed: u64,
    pub status: &'static str,
    pub result: Option<TrialResult>,
    pub converged: Option<Point>,
    pub last: Option<Point>,
    pub note: String,
}

impl Row {
    pub fn new(trial: &Trial, case: &str, c: Convergence) -> Result<Self> {
        let curve = curve(&trial.segments())?;
        let result = trial.result();
        let failure = trial.failure();
        let status = match (&result, &failure) {
            (Some(_), _) => "done",
            (None, Some(_)) => "failed",
            (None, None) if curve.is_empty() => "pending",
            (None, None) => "partial",
        };
        Ok(Self {
            case: case.into(),
            method: trial.method.clone(),
            seed: trial.seed,
            status,
            converged: converged_at(&curve, c),
            last: curve.last().copied(),
            result,
            note: failure.unwrap_or_default().lines().next().unwrap_or("").replace(',', ";"),
        })
    }

    fn success(&self) -> Option<f64> {
        self.result.as_ref()?.eval["success_rate"].as_f64()
    }
}

const HEADER: &str = "case,method,seed,status,success_rate,success_lo,success_hi,eval_episodes,eval_mean_return,\
converged,converged_at_update,converged_at_steps,final_mean_return,updates,env_steps,wall_s,note";

/// `summary.csv`: one row per trial.
pub fn summary_csv(rows: &[Row]) -> String {
    let mut s = format!("{HEADER}\n");
    for r in rows {
        let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.4}"));
        let (mut lo, mut hi, mut n, mut ret, mut wall) = (None, None, String::new(), None, None);
        if let Some(res) = &r.result {
            let e = &res.eval;
            let episodes = e["episodes"].as_u64().unwrap_or(0) as usize;
            if let Some(p) = e["success_rate"].as_f64().filter(|_| episodes > 0) {
                let k = (p * episodes as f64).round() as usize;
                let (l, h) = wilson(k, episodes);
                (lo, hi) = (Some(l), Some(h));
            }
            n = episodes.to_string();
            ret = e["mean_return"].as_f64();
            wall = Some(res.wall_s);
        }
        let conv = r.converged;
        let _ = writeln!(
            s,
            "{},{},{},{},{},{},{},{n},{},{},{},{},{},{},{},{},{}",
            r.case,
            r.method,
            r.seed,
            r.status,
            opt(r.success()),
            opt(lo),
            opt(hi),
            opt(ret),
            if r.last.is_some() { u8::from(conv.is_some()).to_string() } else { String::new() },
            conv.map_or(String::new(), |p| p.version.to_string()),
            conv.map_or(String::new(), |p| p.env_steps.to_string()),
            opt(r.last.and_then(|p| p.mean_return)),
            r.last.map_or(String::new(), |p| p.version.to_string()),
            r.last.map_or(String::new(), |p| p.env_steps.to_string()),
            wall.map_or(String::new(), |w| format!("{w:.1}")),
            r.note,
        );
    }
    s
}

/// A percentile-bootstrap 95% interval for the mean of `xs` (10 000 resamples, fixed seed).
pub fn bootstrap_mean(xs: &[f64]) -> (f64, f64) {
    if xs.len() < 2 {
        let m = xs.first().copied().unwrap_or(f64::NAN);
        return (m, m);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut means: Vec<f64> = (0..10_000)
        .map(|_| (0..xs.len()).map(|_| xs[rng.random_range(0..xs.len())]).sum::<f64>() / xs.len() as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    (means[249], means[9_749])
}

/// `cases.csv`: per case and method, over its finished trials, the mean
/// success rate of the final policies (bootstrap 95% interval over trials),
/// and the convergence rate, k of n (Wilson 95% interval); then each
/// baseline's success rate on the same episodes (Wilson, over episodes).
pub fn cases_csv(rows: &[Row], baselines: &[(String, String, serde_json::Value)]) -> String {
    let mut s = String::from(
        "case,method,trials,failed,success_mean,success_lo,success_hi,converged,convergence_rate,convergence_lo,convergence_hi\n",
    );
    let mut keys: Vec<(&str, &str)> = Vec::new();
    for r in rows {
        if !keys.contains(&(r.case.as_str(), r.method.as_str())) {
            keys.push((&r.case, &r.method));
        }
    }
    for (case, method) in keys {
        let mine: Vec<&Row> = rows.iter().filter(|r| r.case == case && r.method == method).collect();
        let done: Vec<&Row> = mine.iter().copied().filter(|r| r.result.is_some()).collect();
        let failed = mine.iter().filter(|r| r.status == "failed").count();
        let xs: Vec<f64> = done.iter().filter_map(|r| r.success()).collect();
        let (n, k) = (done.len(), done.iter().filter(|r| r.converged.is_some()).count());
        if n == 0 {
            let _ = writeln!(s, "{case},{method},0,{failed},,,,,,,");
            continue;
        }
        let mean = xs.iter().sum::<f64>() / xs.len().max(1) as f64;
        let (lo, hi) = bootstrap_mean(&xs);
        let (clo, chi) = wilson(k, n);
        let _ = writeln!(
            s,
            "{case},{method},{n},{failed},{mean:.4},{lo:.4},{hi:.4},{k},{:.4},{clo:.4},{chi:.4}",
            k as f64 / n as f64
        );
    }
    for (case, name, e) in baselines {
        let episodes = e["episodes"].as_u64().unwrap_or(0) as usize;
        let p = e["success_rate"].as_f64().unwrap_or(f64::NAN);
        let (lo, hi) = wilson((p * episodes as f64).round() as usize, episodes.max(1));
        let _ = writeln!(s, "{case},{name},,,{p:.4},{lo:.4},{hi:.4},,,,");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn curve_of(ma: &[f64]) -> Vec<Point> {
        let point = |(i, &m): (usize, &f64)| Point {
            version: i as u64 + 1,
            env_steps: 100 * (i as u64 + 1),
            mean_return: Some(m),
            extrinsic: 0.0,
            intrinsic: 0.0,
        };
        ma.iter().enumerate().map(point).collect()
    }

    /// A curve that rises and then holds converges where it starts to hold;
    /// one that keeps rising, or holds for less than the window, does not.
    #[test]
    fn convergence_is_the_start_of_the_final_plateau() {
        let c = Convergence { window: 10, epsilon: 0.05 };
        let mut ma: Vec<f64> = (0..20).map(|i| i as f64 * 0.5).collect();
        ma.extend(std::iter::repeat_n(10.0, 15));
        let at = converged_at(&curve_of(&ma), c).expect("converged");
        // 9.5 at index 19 is within 0.5 = 0.05 · 10 of the final 10.
        assert_eq!(at.version, 20);
        let rising: Vec<f64> = (0..40).map(|i| i as f64).collect();
        assert!(converged_at(&curve_of(&rising), c).is_none());
        let short: Vec<f64> = (0..30).map(|i| if i < 25 { i as f64 } else { 30.0 }).collect();
        assert!(converged_at(&curve_of(&short), c).is_none());
    }

    /// A resumed sitting replaces the records its predecessor made after the checkpoint.
    #[test]
    fn a_resumed_trials_curve_drops_the_lost_updates() {
        let dir = std::env::temp_dir().join(format!("imsm-curve-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let line = |v: u64, m: f64| {
            format!("{{\"kind\":\"update\",\"version\":{v},\"env_steps\":{},\"mean_return_20\":{m}}}\n", v * 10)
        };
        let a: String = (1..=7).map(|v| line(v, 1.0)).collect::<String>() + "{\"kind\":\"upd";
        let b: String = (6..=9).map(|v| line(v, 2.0)).collect();
        std::fs::write(dir.join("1.jsonl"), a).unwrap();
        std::fs::write(dir.join("2.jsonl"), b).unwrap();
        let c = curve(&[dir.join("1.jsonl"), dir.join("2.jsonl")]).unwrap();
        let versions: Vec<u64> = c.iter().map(|p| p.version).collect();
        assert_eq!(versions, [1, 2, 3, 4, 5, 6, 7, 8, 9]);
        assert_eq!(c[5].mean_return, Some(2.0));
        std::fs::remove_dir_all(dir).unwrap();
    }
}
