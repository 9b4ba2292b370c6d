//! What an experiment reports: each trial's convergence from its metrics,
//! `summary.csv` (one row per trial) and `cases.csv` (one row per case and
//! method, with 95% intervals).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result, bail};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::spec::{Case, Convergence};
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

/// The most points `curve.csv` keeps; longer curves are averaged in blocks.
pub const CURVE_POINTS: usize = 1000;

/// `curve` in blocks of consecutive updates, each block's last version and
/// env steps with the mean of its values, at most `CURVE_POINTS` blocks: what
/// a finished trial keeps (`curve.csv`) once its raw metrics are gone.
pub fn downsample(curve: &[Point]) -> Vec<Point> {
    let stride = curve.len().div_ceil(CURVE_POINTS).max(1);
    let mean = |xs: &mut dyn Iterator<Item = f64>| {
        let (s, n) = xs.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
        (n > 0).then(|| s / n as f64)
    };
    curve
        .chunks(stride)
        .map(|b| {
            let last = b[b.len() - 1];
            Point {
                version: last.version,
                env_steps: last.env_steps,
                mean_return: mean(&mut b.iter().filter_map(|p| p.mean_return)),
                extrinsic: mean(&mut b.iter().map(|p| p.extrinsic)).unwrap_or(0.0),
                intrinsic: mean(&mut b.iter().map(|p| p.intrinsic)).unwrap_or(0.0),
            }
        })
        .collect()
}

pub const CURVE_HEADER: &str = "version,env_steps,mean_return_20,extrinsic_mean,intrinsic_mean";

pub fn curve_csv(curve: &[Point]) -> String {
    let mut s = format!("{CURVE_HEADER}\n");
    for p in curve {
        // Five significant digits: beyond the noise of any curve, and half the size.
        let m = p.mean_return.map_or(String::new(), |m| format!("{m:.4e}"));
        let _ = writeln!(s, "{},{},{m},{:.4e},{:.4e}", p.version, p.env_steps, p.extrinsic, p.intrinsic);
    }
    s
}

/// Reads what `curve_csv` wrote.
pub fn read_curve_csv(path: &Path) -> Result<Vec<Point>> {
    let text = std::fs::read_to_string(path)?;
    let mut lines = text.lines();
    if lines.next() != Some(CURVE_HEADER) {
        bail!("{}: the first line is not `{CURVE_HEADER}`", path.display());
    }
    lines
        .enumerate()
        .map(|(i, line)| {
            let at = || format!("{}:{}", path.display(), i + 2);
            let f: Vec<&str> = line.split(',').collect();
            if f.len() != 5 {
                bail!("{}: expected 5 fields, found {}", at(), f.len());
            }
            let num = |s: &str| s.parse::<f64>().with_context(at);
            Ok(Point {
                version: f[0].parse().with_context(at)?,
                env_steps: f[1].parse().with_context(at)?,
                mean_return: if f[2].is_empty() { None } else { Some(num(f[2])?) },
                extrinsic: num(f[3])?,
                intrinsic: num(f[4])?,
            })
        })
        .collect()
}

/// The smoothed return at each point that has one: the mean of
/// `mean_return` over the points in the `smooth · budget` env steps up to it.
pub fn smoothed(curve: &[Point], smooth_steps: f64) -> Vec<(usize, f64)> {
    let pts: Vec<(usize, u64, f64)> =
        curve.iter().enumerate().filter_map(|(i, p)| Some((i, p.env_steps, p.mean_return?))).collect();
    let (mut lo, mut sum) = (0, 0.0);
    let mut out = Vec::with_capacity(pts.len());
    for (hi, &(i, steps, m)) in pts.iter().enumerate() {
        sum += m;
        while (steps - pts[lo].1) as f64 >= smooth_steps && lo < hi {
            sum -= pts[lo].2;
            lo += 1;
        }
        out.push((i, sum / (hi + 1 - lo) as f64));
    }
    out
}

/// Where a curve of a `budget`-step trial converged by `c`'s rule: the first
/// point from which the smoothed return stays within `epsilon · scale` of its
/// final value to the end, if that span is at least `hold · budget` env
/// steps. The scale is the smoothed return's range over the training, or its
/// final magnitude, or 1, whichever is largest: the power network's returns
/// rise by about 7 from a start of −5 to a final 2, the threat field's by
/// under 1.
pub fn converged_at(curve: &[Point], c: Convergence, budget: u64) -> Option<Point> {
    let ma = smoothed(curve, c.smooth * budget as f64);
    let &(last, fin) = ma.last()?;
    let (lo, hi) = ma.iter().fold((fin, fin), |(lo, hi), &(_, m)| (lo.min(m), hi.max(m)));
    let band = c.epsilon * (hi - lo).max(fin.abs()).max(1.0);
    let from = ma.iter().rev().take_while(|(_, m)| (m - fin).abs() <= band).last()?.0;
    let span = curve[last].env_steps - curve[from].env_steps;
    (span as f64 >= c.hold * budget as f64).then_some(curve[from])
}

/// A trial's curve: `curve.csv` once it is done (writing it from the raw
/// metrics if a trial finished without one), the raw metrics before.
pub fn kept_curve(trial: &Trial, done: bool) -> Result<Vec<Point>> {
    let kept = trial.dir.join(CURVE);
    if kept.exists() {
        return read_curve_csv(&kept);
    }
    let raw = curve(&trial.segments())?;
    if !done || raw.is_empty() {
        return Ok(raw);
    }
    let short = downsample(&raw);
    imsm_common::checkpoint::write_atomic(&trial.dir, CURVE, curve_csv(&short).as_bytes())?;
    Ok(short)
}

pub const CURVE: &str = "curve.csv";

/// One trial's row of `summary.csv`.
pub struct Row {
    pub case: String,
    pub budget: u64,
    /// As `curve.csv` keeps it once the trial is done; the raw one before.
    pub curve: Vec<Point>,
    pub method: String,
    pub seed: u64,
    pub status: &'static str,
    pub result: Option<TrialResult>,
    pub converged: Option<Point>,
    pub last: Option<Point>,
    pub note: String,
}

impl Row {
    pub fn new(trial: &Trial, case: &Case, c: Convergence) -> Result<Self> {
        let result = trial.result();
        let curve = kept_curve(trial, result.is_some())?;
        let failure = trial.failure();
        let status = match (&result, &failure) {
            (Some(_), _) => "done",
            (None, Some(_)) => "failed",
            (None, None) if curve.is_empty() => "pending",
            (None, None) => "partial",
        };
        Ok(Self {
            case: case.name.clone(),
            budget: case.total_steps,
            curve: curve.clone(),
            method: trial.method.clone(),
            seed: trial.seed,
            status,
            converged: converged_at(&curve, c, case.total_steps),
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

/// `xs` without repeats, in the order they first appear (the experiment file's).
fn distinct<T: PartialEq>(xs: impl Iterator<Item = T>) -> Vec<T> {
    let mut out = Vec::new();
    for x in xs {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

/// A baseline's evaluation: its episodes, its success rate, and the rate's
/// Wilson 95% interval over the episodes.
pub fn baseline_rate(e: &serde_json::Value) -> (usize, f64, (f64, f64)) {
    let episodes = e["episodes"].as_u64().unwrap_or(0) as usize;
    let p = e["success_rate"].as_f64().unwrap_or(f64::NAN);
    (episodes, p, wilson((p * episodes as f64).round() as usize, episodes.max(1)))
}

/// `cases.csv`: per case and method, over its finished trials, the mean
/// success rate of the final policies (bootstrap 95% interval over trials),
/// and the convergence rate, k of n (Wilson 95% interval); then each
/// baseline's success rate on the same episodes (Wilson, over episodes).
pub fn cases_csv(rows: &[Row], baselines: &[(String, String, serde_json::Value)]) -> String {
    let mut s = String::from(
        "case,method,trials,failed,success_mean,success_lo,success_hi,converged,convergence_rate,convergence_lo,convergence_hi\n",
    );
    let keys = distinct(rows.iter().map(|r| (r.case.as_str(), r.method.as_str())));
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
        let (_, p, (lo, hi)) = baseline_rate(e);
        let _ = writeln!(s, "{case},{name},,,{p:.4},{lo:.4},{hi:.4},,,,");
    }
    s
}

pub fn median(mut xs: Vec<f64>) -> Option<f64> {
    xs.sort_by(f64::total_cmp);
    let n = xs.len();
    (n > 0).then(|| if n % 2 == 1 { xs[n / 2] } else { (xs[n / 2 - 1] + xs[n / 2]) / 2.0 })
}

/// `tables.md`: per case, a Markdown table of each method's success and
/// convergence with their intervals, the median env steps to convergence and
/// the median wall time of a trial, then the baselines; for the results pages.
pub fn tables_md(rows: &[Row], baselines: &[(String, String, serde_json::Value)]) -> String {
    // First where the sweep stands, case by case.
    let mut s = String::from("### status\n\n| case | budget | trials done | failed |\n|---|---|---|---|\n");
    for case in distinct(rows.iter().map(|r| r.case.as_str())) {
        let mine: Vec<&Row> = rows.iter().filter(|r| r.case == case).collect();
        let done = mine.iter().filter(|r| r.status == "done").count();
        let failed = mine.iter().filter(|r| r.status == "failed").count();
        let b = mine[0].budget as f64;
        let budget = if b >= 1e6 { format!("{} M steps", b / 1e6) } else { format!("{} k steps", b / 1e3) };
        let _ = writeln!(s, "| {case} | {budget} | {done} of {} | {failed} |", mine.len());
    }
    s.push('\n');
    for case in distinct(rows.iter().map(|r| r.case.as_str())) {
        let mine: Vec<&Row> = rows.iter().filter(|r| r.case == case).collect();
        if mine.iter().all(|r| r.result.is_none()) {
            continue;
        }
        let _ = writeln!(s, "### {case}\n");
        let _ = writeln!(
            s,
            "| method | trials | success (95% CI) | converged (95% CI) | steps to converge, median | wall time, median |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|");
        for m in distinct(mine.iter().map(|r| r.method.as_str())) {
            let done: Vec<&&Row> = mine.iter().filter(|r| r.method == m && r.result.is_some()).collect();
            let (n, total) = (done.len(), mine.iter().filter(|r| r.method == m).count());
            if n == 0 {
                let _ = writeln!(s, "| {m} | 0 of {total} | | | | |");
                continue;
            }
            let xs: Vec<f64> = done.iter().filter_map(|r| r.success()).collect();
            let mean = xs.iter().sum::<f64>() / xs.len().max(1) as f64;
            let (lo, hi) = bootstrap_mean(&xs);
            let k = done.iter().filter(|r| r.converged.is_some()).count();
            let (clo, chi) = wilson(k, n);
            let steps = median(done.iter().filter_map(|r| Some(r.converged?.env_steps as f64)).collect());
            let wall = median(done.iter().filter_map(|r| Some(r.result.as_ref()?.wall_s)).collect());
            let steps = steps.map_or("–".into(), |v| format!("{:.0} k", v / 1e3));
            let wall = wall.map_or("–".into(), |v| format!("{:.1} min", v / 60.0));
            let _ = writeln!(
                s,
                "| {m} | {n} of {total} | {mean:.3} [{lo:.3}, {hi:.3}] | {k} of {n} [{clo:.2}, {chi:.2}] | {steps} | {wall} |"
            );
        }
        for (_, name, e) in baselines.iter().filter(|(c, _, _)| c == case) {
            let (episodes, p, (lo, hi)) = baseline_rate(e);
            let _ = writeln!(s, "| {name} | {episodes} episodes | {p:.3} [{lo:.3}, {hi:.3}] | | | |");
        }
        s.push_str(&scenarios_md(&mine, baselines.iter().filter(|(c, _, _)| c == case)));
        s.push_str(&verbs_md(&mine, baselines.iter().filter(|(c, _, _)| c == case)));
        s.push('\n');
    }
    s
}

/// Where an environment splits its evaluation by scenario (`eval.scenarios`,
/// the power network's faults with and without a jammed sensor), a table of
/// the episodes solved in each: per method the mean over its trials with the
/// least and most, per baseline its count.
fn scenarios_md<'a>(rows: &[&Row], baselines: impl Iterator<Item = &'a (String, String, serde_json::Value)>) -> String {
    let split = |e: &serde_json::Value| -> Vec<(String, u64, u64)> {
        let Some(m) = e["scenarios"].as_object() else { return Vec::new() };
        let count = |v: &serde_json::Value, k: &str| v[k].as_u64().unwrap_or(0);
        m.iter().map(|(k, v)| (k.clone(), count(v, "successes"), count(v, "episodes"))).collect()
    };
    let Some(first) = rows.iter().find_map(|r| Some(split(&r.result.as_ref()?.eval)).filter(|v| !v.is_empty())) else {
        return String::new();
    };
    let line = |cells: Vec<String>| format!("| {} |\n", cells.join(" | "));
    let mut s = String::from("\n");
    s += &line(
        std::iter::once("episodes solved".into()).chain(first.iter().map(|(k, _, n)| format!("{k} ({n})"))).collect(),
    );
    s += &format!("|---|{}\n", "---|".repeat(first.len()));
    let solved = |v: &[(String, u64, u64)], name: &str| v.iter().find(|(k, _, _)| k == name).map(|x| x.1);
    for m in distinct(rows.iter().map(|r| r.method.as_str())) {
        let splits: Vec<Vec<(String, u64, u64)>> =
            rows.iter().filter(|r| r.method == m).filter_map(|r| Some(split(&r.result.as_ref()?.eval))).collect();
        if splits.is_empty() {
            continue;
        }
        let mut cells = vec![format!("{m}, mean (least–most) of {} trials", splits.len())];
        for (name, _, _) in &first {
            let ks: Vec<u64> = splits.iter().filter_map(|v| solved(v, name)).collect();
            let mean = ks.iter().sum::<u64>() as f64 / ks.len().max(1) as f64;
            let (lo, hi) = (ks.iter().min().unwrap_or(&0), ks.iter().max().unwrap_or(&0));
            cells.push(format!("{mean:.1} ({lo}–{hi})"));
        }
        s += &line(cells);
    }
    for (_, name, e) in baselines {
        let v = split(e);
        let counts = first.iter().map(|(k, _, _)| solved(&v, k).map_or("–".into(), |x| x.to_string()));
        s += &line(std::iter::once(name.clone()).chain(counts).collect());
    }
    s
}

/// Where an evaluation counts its steps by verb (`eval.verbs`, the power
/// network's), a table of what the policies spent their steps on: per verb
/// the percentage of all steps, and the percentage that made a bus
/// observable; per method the mean over its trials with the least and most.
fn verbs_md<'a>(rows: &[&Row], baselines: impl Iterator<Item = &'a (String, String, serde_json::Value)>) -> String {
    // Percentages of one evaluation's steps: per verb, then restoring.
    let shares = |e: &serde_json::Value, verbs: &[String]| -> Option<Vec<f64>> {
        let m = e["verbs"].as_object()?;
        let count = |k: &str, f: &str| m.get(k).and_then(|v| v[f].as_u64()).unwrap_or(0) as f64;
        let total: f64 = m.keys().map(|k| count(k, "taken")).sum::<f64>().max(1.0);
        let restoring: f64 = m.keys().map(|k| count(k, "restoring")).sum();
        Some(verbs.iter().map(|k| 100.0 * count(k, "taken") / total).chain([100.0 * restoring / total]).collect())
    };
    let baselines: Vec<_> = baselines.collect();
    let evals = rows.iter().filter_map(|r| Some(&r.result.as_ref()?.eval)).chain(baselines.iter().map(|b| &b.2));
    let mut verbs: Vec<String> = Vec::new();
    for e in evals {
        for k in e["verbs"].as_object().into_iter().flat_map(|m| m.keys()) {
            if !verbs.contains(k) {
                verbs.push(k.clone());
            }
        }
    }
    if verbs.is_empty() {
        return String::new();
    }
    verbs.sort();
    let line = |cells: Vec<String>| format!("| {} |\n", cells.join(" | "));
    let mut s = String::from("\n");
    let head = std::iter::once("steps by verb, % of all".to_string()).chain(verbs.iter().cloned());
    s += &line(head.chain(["restoring a bus".into()]).collect());
    s += &format!("|---|{}\n", "---|".repeat(verbs.len() + 1));
    for m in distinct(rows.iter().map(|r| r.method.as_str())) {
        let per: Vec<Vec<f64>> =
            rows.iter().filter(|r| r.method == m).filter_map(|r| shares(&r.result.as_ref()?.eval, &verbs)).collect();
        if per.is_empty() {
            continue;
        }
        let mut cells = vec![format!("{m}, mean (least–most) of {} trials", per.len())];
        for j in 0..=verbs.len() {
            let xs: Vec<f64> = per.iter().map(|v| v[j]).collect();
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            let (lo, hi) = xs.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
            cells.push(format!("{mean:.0} ({lo:.0}–{hi:.0})"));
        }
        s += &line(cells);
    }
    for (_, name, e) in baselines {
        if let Some(v) = shares(e, &verbs) {
            s += &line(std::iter::once(name.clone()).chain(v.iter().map(|x| format!("{x:.0}"))).collect());
        }
    }
    s
}

/// The ε and hold fractions `convergence.csv` tries, around the defaults.
pub const EPSILONS: [f64; 3] = [0.02, 0.05, 0.1];
pub const HOLDS: [f64; 3] = [0.05, 0.1, 0.2];

/// `convergence.csv`: per case and method, the convergence rate of its
/// finished trials under each ε and hold in the grid (smoothing as `c`), to
/// show how much the rule's choice moves the rate.
pub fn convergence_csv(rows: &[Row], c: Convergence) -> String {
    let mut s =
        String::from("case,method,epsilon,hold,trials,converged,convergence_rate,convergence_lo,convergence_hi\n");
    let keys = distinct(rows.iter().filter(|r| r.result.is_some()).map(|r| (r.case.as_str(), r.method.as_str())));
    for (case, method) in keys {
        let done: Vec<&Row> =
            rows.iter().filter(|r| r.case == case && r.method == method && r.result.is_some()).collect();
        for epsilon in EPSILONS {
            for hold in HOLDS {
                let rule = Convergence { epsilon, hold, ..c };
                let k = done.iter().filter(|r| converged_at(&r.curve, rule, r.budget).is_some()).count();
                let n = done.len();
                let (lo, hi) = wilson(k, n);
                let _ =
                    writeln!(s, "{case},{method},{epsilon},{hold},{n},{k},{:.4},{lo:.4},{hi:.4}", k as f64 / n as f64);
            }
        }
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
    /// one that keeps rising, or holds for less than `hold`, does not.
    fn row_with(method: &str, eval: serde_json::Value) -> Row {
        let result = TrialResult {
            case: "c".into(),
            env: "power:case14".into(),
            method: method.into(),
            seed: 1,
            eval,
            wall_s: 1.0,
            segments: 1,
        };
        Row {
            case: "c".into(),
            budget: 100,
            curve: Vec::new(),
            method: method.into(),
            seed: 1,
            status: "done",
            result: Some(result),
            converged: None,
            last: None,
            note: String::new(),
        }
    }

    /// Two trials of 10 and 30 steps: 4 channel changes of 10 (40 %) and 3 of
    /// 30 (10 %) average to 25 %; restoring 5 of 10 and 6 of 30, 35 %. A verb
    /// only the baseline took gets a column, 0 % for the trials.
    #[test]
    fn the_verb_table_gives_each_verbs_share_of_the_steps() {
        let v = |c: u64, r: u64, cr: u64, rr: u64| {
            serde_json::json!({ "verbs": {
                "channel": { "taken": c, "restoring": cr },
                "reenable": { "taken": r, "restoring": rr },
            }})
        };
        let rows = [row_with("icm", v(4, 6, 1, 4)), row_with("icm", v(3, 27, 0, 6))];
        let b = (
            "c".to_string(),
            "baseline1".to_string(),
            serde_json::json!({ "verbs": {
                "finish": { "taken": 1, "restoring": 0 }, "reenable": { "taken": 3, "restoring": 3 },
            }}),
        );
        let md = verbs_md(&rows.iter().collect::<Vec<_>>(), std::iter::once(&b));
        let lines: Vec<&str> = md.lines().filter(|l| l.starts_with('|')).collect();
        assert_eq!(lines[0], "| steps by verb, % of all | channel | finish | reenable | restoring a bus |");
        assert_eq!(lines[2], "| icm, mean (least–most) of 2 trials | 25 (10–40) | 0 (0–0) | 75 (60–90) | 35 (20–50) |");
        assert_eq!(lines[3], "| baseline1 | 0 | 25 | 75 | 75 |");
        assert_eq!(verbs_md(&[&row_with("icm", serde_json::json!({}))], std::iter::empty()), "");
    }

    #[test]
    fn convergence_is_the_start_of_the_final_plateau() {
        // 35 points of 100 steps; hold 10 % = 350 steps; smoothing over 1 step is none.
        let c = Convergence { epsilon: 0.05, hold: 0.1, smooth: 1e-9 };
        let budget = 3500;
        let mut ma: Vec<f64> = (0..20).map(|i| i as f64 * 0.5).collect();
        ma.extend(std::iter::repeat_n(10.0, 15));
        let at = converged_at(&curve_of(&ma), c, budget).expect("converged");
        // 9.5 at index 19 is within 0.5 = 0.05 · 10 of the final 10.
        assert_eq!(at.version, 20);
        let rising: Vec<f64> = (0..35).map(|i| i as f64).collect();
        assert!(converged_at(&curve_of(&rising), c, budget).is_none());
        let short: Vec<f64> = (0..35).map(|i| if i < 32 { i as f64 } else { 40.0 }).collect();
        assert!(converged_at(&curve_of(&short), c, budget).is_none());
    }

    /// Noise of ±1 about a plateau of 10 breaks the band point by point, but
    /// the smoothed return (over 10 points here) holds within it.
    #[test]
    fn smoothing_keeps_noise_from_breaking_a_plateau() {
        let ma: Vec<f64> = (0..200).map(|i| 10.0 + if i % 2 == 0 { 1.0 } else { -1.0 }).collect();
        let curve = curve_of(&ma);
        let raw = Convergence { epsilon: 0.05, hold: 0.1, smooth: 1e-9 };
        assert!(converged_at(&curve, raw, 20_000).is_none());
        let smooth = Convergence { smooth: 0.05, ..raw };
        let at = converged_at(&curve, smooth, 20_000).expect("converged when smoothed");
        assert!(at.version <= 2, "{at:?}");
        let s = smoothed(&curve_of(&(0..20).map(f64::from).collect::<Vec<_>>()), 1000.0);
        assert_eq!(s[9].1, 4.5);
        assert_eq!(s[10].1, 5.5, "the window is the 10 points up to it");
    }

    /// The band scales with the curve's rise: a return that climbs from −5
    /// to 2 and then wobbles by ±0.15 has converged (0.3 < 5 % of 7.15), though
    /// the wobble is beyond 5 % of the final value.
    #[test]
    fn the_band_is_a_fraction_of_the_rise() {
        let mut ma: Vec<f64> = (0..20).map(|i| -5.0 + 7.0 * i as f64 / 19.0).collect();
        ma.extend((0..180).map(|i| 2.0 + if i % 2 == 0 { 0.15 } else { -0.15 }));
        let c = Convergence { epsilon: 0.05, hold: 0.1, smooth: 1e-9 };
        let at = converged_at(&curve_of(&ma), c, 20_000).expect("converged");
        // 1.63 at version 19 is within 0.36 of the final 1.85; 1.26 before it is not.
        assert_eq!(at.version, 19);
    }

    /// A downsampled curve keeps at most CURVE_POINTS block means, and
    /// survives its CSV.
    #[test]
    fn the_kept_curve_is_block_means_and_round_trips() {
        let n = 2 * CURVE_POINTS + 1;
        let ma: Vec<f64> = (0..n).map(|i| i as f64).collect();
        let mut curve = curve_of(&ma);
        curve[0].mean_return = None;
        for p in &mut curve {
            (p.extrinsic, p.intrinsic) = (-0.01 * p.version as f64, 1e-3 / p.version as f64);
        }
        let short = downsample(&curve);
        assert_eq!(short.len(), n.div_ceil(3));
        assert_eq!((short[0].version, short[0].mean_return), (3, Some(1.5)));
        assert_eq!((short[1].version, short[1].mean_return), (6, Some(4.0)));
        let path = std::env::temp_dir().join(format!("imsm-curve-csv-{}.csv", std::process::id()));
        std::fs::write(&path, curve_csv(&short)).unwrap();
        let back = read_curve_csv(&path).unwrap();
        assert_eq!(back.len(), short.len());
        for (a, b) in back.iter().zip(&short) {
            assert_eq!((a.version, a.env_steps), (b.version, b.env_steps));
            let close = |x: f64, y: f64| (x - y).abs() <= 1e-4 * y.abs().max(1e-9);
            assert!(a.mean_return.zip(b.mean_return).is_none_or(|(x, y)| close(x, y)), "{a:?} {b:?}");
            assert_eq!(a.mean_return.is_some(), b.mean_return.is_some());
            assert!(close(a.extrinsic, b.extrinsic) && close(a.intrinsic, b.intrinsic), "{a:?} {b:?}");
        }
        std::fs::write(&path, curve_csv(&short).replacen("\n3,", "\n3,x", 1)).unwrap();
        let e = format!("{:#}", read_curve_csv(&path).unwrap_err());
        assert!(e.contains(":2"), "{e}");
        std::fs::remove_file(path).unwrap();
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
