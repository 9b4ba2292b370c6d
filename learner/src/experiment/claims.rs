//! `claims.md`: the paper's three claims, judged on an experiment's finished
//! trials by rules fixed before its sweep (written out in
//! `docs/experiments.md`), so that a results page says what the numbers say.
//!
//! 1. IMSM's success ≥ ICM's > no intrinsic reward's, on each case.
//! 2. At coverage 1.0 every method's success is high; at a lower coverage
//!    Baseline 1 falls off and the learned agents do not.
//! 3. ICM converges faster than IMSM, but less stably: more of its trials
//!    converge to a local optimum.
//!
//! Comparisons between two methods pair their trials by seed and take a
//! bootstrap 95% interval of the mean difference: "above" when the interval
//! lies above 0, "below" when below, "level" otherwise. A claim of `≥` holds
//! when above or level; one of `>` only when above.

use std::fmt::Write as _;

use super::spec::Case;
use super::summary::{Row, baseline_rate, bootstrap_mean, median};

/// A success rate is high when the lower end of its 95% interval is at least this.
pub const HIGH: f64 = 0.9;
/// A converged trial sits at a local optimum when its success is more than
/// this below the best trial's on its case.
pub const LOCAL_GAP: f64 = 0.1;
/// One-sided significance for comparing counts of trials (Fisher's exact test).
pub const ALPHA: f64 = 0.05;

/// A finished trial, as the claims see it.
#[derive(Clone, Debug, PartialEq)]
pub struct Outcome {
    pub method: String,
    pub seed: u64,
    pub success: f64,
    /// The env steps at which it converged, if it did.
    pub converged: Option<u64>,
}

fn outcomes(rows: &[Row], case: &str) -> Vec<Outcome> {
    rows.iter()
        .filter(|r| r.case == case)
        .filter_map(|r| {
            Some(Outcome {
                method: r.method.clone(),
                seed: r.seed,
                success: r.result.as_ref()?.eval["success_rate"].as_f64()?,
                converged: r.converged.map(|p| p.env_steps),
            })
        })
        .collect()
}

/// How `a` compares with `b`, paired by seed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Diff {
    /// Seeds both finished (and, for steps to converge, both converged).
    pub n: usize,
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Order {
    Above,
    Level,
    Below,
}

impl Diff {
    pub fn order(&self) -> Order {
        if self.lo > 0.0 {
            Order::Above
        } else if self.hi < 0.0 {
            Order::Below
        } else {
            Order::Level
        }
    }

    fn show(&self, scale: f64, digits: usize, unit: &str) -> String {
        let word = match self.order() {
            Order::Above => "above",
            Order::Level => "level",
            Order::Below => "below",
        };
        let f = |v: f64| format!("{:+.digits$}", v / scale);
        format!("{}{unit} [{}, {}] ({word}, {} seeds)", f(self.mean), f(self.lo), f(self.hi), self.n)
    }
}

/// `f(a) − f(b)` over the seeds where both have a value; `None` with fewer than two.
pub fn paired(out: &[Outcome], a: &str, b: &str, f: impl Fn(&Outcome) -> Option<f64>) -> Option<Diff> {
    let ds: Vec<f64> = out
        .iter()
        .filter(|x| x.method == a)
        .filter_map(|x| {
            let y = out.iter().find(|y| y.method == b && y.seed == x.seed)?;
            Some(f(x)? - f(y)?)
        })
        .collect();
    if ds.len() < 2 {
        return None;
    }
    let (lo, hi) = bootstrap_mean(&ds);
    Some(Diff { n: ds.len(), mean: ds.iter().sum::<f64>() / ds.len() as f64, lo, hi })
}

fn ln_choose(n: usize, k: usize) -> f64 {
    (1..=k).map(|i| ((n - k + i) as f64).ln() - (i as f64).ln()).sum()
}

/// Fisher's exact test, one-sided: the chance of `k1` or more of the `k1 + k2`
/// events falling in the first group (of `n1`, against `n2`) if the two groups
/// were alike.
pub fn fisher_greater(k1: usize, n1: usize, k2: usize, n2: usize) -> f64 {
    let (k, n) = (k1 + k2, n1 + n2);
    let p = |x: usize| (ln_choose(n1, x) + ln_choose(n2, k - x) - ln_choose(n, k)).exp();
    (k1..=k.min(n1)).filter(|&x| k - x <= n2).map(p).sum::<f64>().min(1.0)
}

/// A success rate over trials: mean and bootstrap 95% interval.
fn rate(out: &[Outcome], method: &str) -> Option<(usize, f64, f64, f64)> {
    let xs: Vec<f64> = out.iter().filter(|o| o.method == method).map(|o| o.success).collect();
    if xs.is_empty() {
        return None;
    }
    let (lo, hi) = bootstrap_mean(&xs);
    Some((xs.len(), xs.iter().sum::<f64>() / xs.len() as f64, lo, hi))
}

/// Claim 1 on one case: (IMSM − ICM, ICM − none) and the verdict.
pub fn claim1(out: &[Outcome]) -> (Option<Diff>, Option<Diff>, String) {
    let s = |o: &Outcome| Some(o.success);
    let (a, b) = (paired(out, "imsm", "icm", s), paired(out, "icm", "none", s));
    let verdict = match (a.map(|d| d.order()), b.map(|d| d.order())) {
        (None, _) | (_, None) => "not yet: needs two seeds of imsm, icm and none".into(),
        (Some(Order::Below), _) => "does not hold: IMSM is below ICM".into(),
        (_, Some(Order::Above)) => "holds".into(),
        (_, Some(Order::Level)) => "does not hold: ICM is level with none, not above it".into(),
        (_, Some(Order::Below)) => "does not hold: ICM is below none".into(),
    };
    (a, b, verdict)
}

/// Claim 3 on one case: ICM − IMSM in steps to converge (paired over seeds
/// both converged), the local optima k of n of each, and the verdict.
pub fn claim3(out: &[Outcome]) -> (Option<Diff>, [(usize, usize); 2], f64, String) {
    let steps = |o: &Outcome| o.converged.map(|s| s as f64);
    let faster = paired(out, "icm", "imsm", steps);
    let best = out.iter().map(|o| o.success).fold(f64::NEG_INFINITY, f64::max);
    let local = |m: &str| {
        let mine: Vec<&Outcome> = out.iter().filter(|o| o.method == m).collect();
        (mine.iter().filter(|o| o.converged.is_some() && o.success < best - LOCAL_GAP).count(), mine.len())
    };
    let ((ki, ni), (km, nm)) = (local("icm"), local("imsm"));
    let p = fisher_greater(ki, ni, km, nm);
    let verdict = match faster.map(|d| d.order()) {
        _ if ni < 2 || nm < 2 => "not yet: needs two seeds of icm and imsm".into(),
        None => "does not hold: fewer than two seeds where both converged".into(),
        Some(Order::Below) if p < ALPHA => "holds".into(),
        Some(Order::Below) => format!("does not hold: ICM is faster, but not less stable (p = {p:.2})"),
        Some(_) if p < ALPHA => "does not hold: ICM is less stable, but not faster".into(),
        Some(_) => format!("does not hold: ICM is not faster, nor less stable (p = {p:.2})"),
    };
    (faster, [(ki, ni), (km, nm)], p, verdict)
}

/// A power case's network and coverage, from its `env`.
fn coverage(env: &str) -> Option<(&str, f64)> {
    let rest = env.strip_prefix("power")?;
    let rest = rest.strip_prefix(':').unwrap_or("ieee123");
    match rest.rsplit_once('@') {
        Some((net, c)) => Some((net, c.parse().ok()?)),
        None => Some((if rest.is_empty() { "ieee123" } else { rest }, 1.0)),
    }
}

type Baselines = [(String, String, serde_json::Value)];

/// `claims.md`.
pub fn claims_md(cases: &[Case], methods: &[String], seeds: usize, rows: &[Row], baselines: &Baselines) -> String {
    let mut s = String::from(
        "Generated by `learner experiment` from the finished trials; the rules are in docs/experiments.md \
         (\"The claims\"). A case with fewer than all its seeds finished is provisional.\n\n",
    );
    let done =
        |case: &str, m: &str| rows.iter().filter(|r| r.case == case && r.method == m && r.result.is_some()).count();
    let progress = |case: &str, ms: &[&str]| {
        let k: usize = ms.iter().map(|m| done(case, m)).sum();
        let n = ms.len() * seeds;
        if k == n { format!("{k} of {n}") } else { format!("{k} of {n}, provisional") }
    };

    s.push_str("## 1. IMSM's success ≥ ICM's > none's\n\n");
    s.push_str("| case | trials | IMSM − ICM | ICM − none | verdict |\n|---|---|---|---|---|\n");
    for c in cases {
        let out = outcomes(rows, &c.name);
        let (a, b, v) = claim1(&out);
        let show = |d: Option<Diff>| d.map_or("–".into(), |d| d.show(1.0, 3, ""));
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {v} |",
            c.name,
            progress(&c.name, &["imsm", "icm", "none"]),
            show(a),
            show(b)
        );
    }

    let _ = write!(
        s,
        "\n## 2. At coverage 1.0 every method is high; at a lower coverage Baseline 1 falls off and the learned agents do not\n\n\
         High: the lower end of the 95% interval ≥ {HIGH}. Falls off: the interval at the lower coverage lies wholly below the one at 1.0.\n\n"
    );
    let power: Vec<(&Case, &str, f64)> =
        cases.iter().filter_map(|c| coverage(&c.env).map(|(net, cov)| (c, net, cov))).collect();
    let mut any = false;
    for &(full, net, _) in power.iter().filter(|p| p.2 == 1.0) {
        for &(part, _, cov) in power.iter().filter(|p| p.1 == net && p.2 < 1.0) {
            any = true;
            let _ = writeln!(s, "### {net}: {} → {}\n", full.name, part.name);
            s.push_str("| method | at 1.0 | at the lower coverage |\n|---|---|---|\n");
            let (fo, po) = (outcomes(rows, &full.name), outcomes(rows, &part.name));
            let mut verdicts = Vec::new();
            let (mut full_high, mut part_high, mut seen) = (true, true, 0);
            for m in methods {
                let (f, p) = (rate(&fo, m), rate(&po, m));
                let cell = |r: Option<(usize, f64, f64, f64)>| {
                    r.map_or("–".into(), |(n, m, lo, hi)| format!("{m:.3} [{lo:.3}, {hi:.3}], {n} trials"))
                };
                let _ = writeln!(s, "| {m} | {} | {} |", cell(f), cell(p));
                if let (Some(f), Some(p)) = (f, p) {
                    seen += 1;
                    full_high &= f.2 >= HIGH;
                    part_high &= p.2 >= HIGH;
                }
            }
            let b1 = |case: &str| {
                baselines.iter().find(|(c, n, _)| c == case && n == "baseline1").map(|(_, _, e)| baseline_rate(e))
            };
            let cell = |r: Option<(usize, f64, (f64, f64))>| {
                r.map_or("–".into(), |(n, p, (lo, hi))| format!("{p:.3} [{lo:.3}, {hi:.3}], {n} episodes"))
            };
            let (bf, bp) = (b1(&full.name), b1(&part.name));
            let _ = writeln!(s, "| baseline1 | {} | {} |\n", cell(bf), cell(bp));
            let verdict = match (bf, bp) {
                _ if seen == 0 => "not yet: no method has finished trials at both coverages".to_string(),
                (Some((_, _, (flo, _))), Some((_, _, (_, phi)))) => {
                    let b1_high = flo >= HIGH;
                    let falls = phi < flo;
                    if !(full_high && b1_high) {
                        verdicts.push(format!(
                            "not every method is high at 1.0{}",
                            if b1_high { "" } else { " (Baseline 1 is not)" }
                        ));
                    }
                    if !falls {
                        verdicts.push("Baseline 1 does not fall off".into());
                    }
                    if !part_high {
                        verdicts.push(format!("the learned agents are not high at {cov}"));
                    }
                    if verdicts.is_empty() { "holds".into() } else { format!("does not hold: {}", verdicts.join("; ")) }
                }
                _ => "not yet: Baseline 1 is not evaluated at both coverages".into(),
            };
            let _ = writeln!(s, "Verdict: {verdict}.\n");
        }
    }
    if !any {
        s.push_str("No network here has cases at coverage 1.0 and below it.\n\n");
    }

    let _ = write!(
        s,
        "## 3. ICM converges faster than IMSM, but more of its trials converge to a local optimum\n\n\
         Faster: ICM − IMSM in steps to converge, over the seeds where both converged, lies below 0. \
         A local optimum: a converged trial whose success is more than {LOCAL_GAP} below the case's best trial. \
         Less stable: ICM has more, by Fisher's exact test, one-sided p < {ALPHA}.\n\n\
         | case | trials | ICM − IMSM, k steps to converge | local optima: ICM | IMSM | p | verdict |\n|---|---|---|---|---|---|---|\n"
    );
    for c in cases {
        let out = outcomes(rows, &c.name);
        let (d, [(ki, ni), (km, nm)], p, v) = claim3(&out);
        let d = d.map_or("–".into(), |d| d.show(1e3, 0, " k"));
        let _ = writeln!(
            s,
            "| {} | {} | {d} | {ki} of {ni} | {km} of {nm} | {} | {v} |",
            c.name,
            progress(&c.name, &["icm", "imsm"]),
            if ni.min(nm) < 2 { "–".to_string() } else { format!("{p:.2}") },
        );
    }
    let med = |c: &Case, m: &str| {
        median(
            outcomes(rows, &c.name)
                .iter()
                .filter(|o| o.method == m)
                .filter_map(|o| o.converged.map(|s| s as f64))
                .collect(),
        )
    };
    s.push_str(
        "\nMedian steps to converge, over each method's converged trials:\n\n| case | ICM | IMSM |\n|---|---|---|\n",
    );
    for c in cases {
        let f = |v: Option<f64>| v.map_or("–".into(), |v| format!("{:.0} k", v / 1e3));
        let _ = writeln!(s, "| {} | {} | {} |", c.name, f(med(c, "icm")), f(med(c, "imsm")));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn o(method: &str, seed: u64, success: f64, converged: Option<u64>) -> Outcome {
        Outcome { method: method.into(), seed, success, converged }
    }

    /// Fisher's exact test against values computed by hand from the
    /// hypergeometric distribution.
    #[test]
    fn fisher_matches_the_hypergeometric_tail() {
        // 3 of 3 events in the first of two groups of 3: C(3,3)C(3,0)/C(6,3) = 1/20.
        assert!((fisher_greater(3, 3, 0, 3) - 0.05).abs() < 1e-12);
        // 2 or more of 3 in the first: (C(3,2)C(3,1) + 1)/20 = 10/20.
        assert!((fisher_greater(2, 3, 1, 3) - 0.5).abs() < 1e-12);
        assert!((fisher_greater(0, 10, 0, 10) - 1.0).abs() < 1e-12);
        // 5 of 10 against 0 of 10: C(10,5)/C(20,5) = 252/15504.
        assert!((fisher_greater(5, 10, 0, 10) - 252.0 / 15504.0).abs() < 1e-12);
    }

    /// Claim 1 holds only where IMSM is not below ICM and ICM is clearly above none.
    #[test]
    fn claim1_needs_icm_above_none() {
        let mut out = Vec::new();
        for seed in 1..=10 {
            let wobble = seed as f64 * 1e-3;
            out.push(o("none", seed, 0.5 + wobble, None));
            out.push(o("icm", seed, 0.7 - wobble, None));
            out.push(o("imsm", seed, 0.7 + wobble, None));
        }
        let (a, b, v) = claim1(&out);
        assert_eq!((a.unwrap().order(), b.unwrap().order()), (Order::Above, Order::Above));
        assert_eq!(v, "holds");
        // none as ICM, give or take 0.01 by turns: level.
        for x in out.iter_mut().filter(|x| x.method == "none") {
            x.success = 0.7 - x.seed as f64 * 1e-3 + if x.seed % 2 == 0 { 0.01 } else { -0.01 };
        }
        assert!(claim1(&out).2.contains("level"), "{}", claim1(&out).2);
        for x in out.iter_mut().filter(|x| x.method == "imsm") {
            x.success -= 0.3;
        }
        assert!(claim1(&out).2.contains("IMSM is below ICM"), "{}", claim1(&out).2);
        assert!(claim1(&out[..3]).2.starts_with("not yet"));
    }

    /// Claim 3: ICM converging sooner on every seed, and 6 of 10 of its
    /// trials stuck well below the best against none of IMSM's, holds; the
    /// same trials stuck but unconverged are not local optima.
    #[test]
    fn claim3_counts_converged_trials_below_the_best() {
        let mut out = Vec::new();
        for seed in 1..=10 {
            let stuck = seed <= 6;
            out.push(o("icm", seed, if stuck { 0.5 } else { 0.95 }, Some(10_000 + seed)));
            out.push(o("imsm", seed, 0.95, Some(40_000 + 3 * seed)));
        }
        let (d, counts, p, v) = claim3(&out);
        assert_eq!(d.unwrap().order(), Order::Below);
        assert_eq!(counts, [(6, 10), (0, 10)]);
        assert!(p < ALPHA && v == "holds", "{p} {v}");
        for x in out.iter_mut().filter(|x| x.method == "icm" && x.success < 0.9) {
            x.converged = None;
        }
        let (_, counts, _, v) = claim3(&out);
        assert_eq!(counts, [(0, 10), (0, 10)]);
        assert!(v.contains("not less stable"), "{v}");
    }

    #[test]
    fn a_power_env_names_its_coverage() {
        assert_eq!(coverage("power:ieee123@0.6"), Some(("ieee123", 0.6)));
        assert_eq!(coverage("power:ckt7"), Some(("ckt7", 1.0)));
        assert_eq!(coverage("power"), Some(("ieee123", 1.0)));
        assert_eq!(coverage("threat:30"), None);
    }
}
