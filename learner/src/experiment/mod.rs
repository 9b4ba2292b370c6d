//! `learner experiment FILE`: methods × cases × seeds from one TOML file,
//! each trial through `learner run --spawn-actors` and evaluated on held-out
//! episodes, beside Baseline 1 and random play. Results in
//! `<results>/<name>/<case>/<method>/seed-<s>/`; `summary.csv` and
//! `cases.csv` beside them, rewritten after every trial. Resumable: a
//! finished trial is never rerun, a cut-off one resumes from its
//! checkpoint, a failed one is tried again.

mod claims;
mod figures;
mod spec;
mod summary;
mod trial;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;

pub use spec::Spec;
use trial::Trial;

#[derive(Debug, Args)]
pub struct ExperimentArgs {
    /// The experiment file (`configs/experiments/smoke.toml`).
    spec: PathBuf,
    /// Where results go: `<results>/<name>/`.
    #[arg(long, default_value = "results")]
    results: PathBuf,
    /// Only write the summaries from what is there; train nothing.
    #[arg(long)]
    report_only: bool,
}

pub fn run(a: ExperimentArgs) -> Result<()> {
    let mut spec = Spec::load(&a.spec)?;
    let root = a.results.join(&spec.name);
    std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
    spec.prepare(&root)?;
    std::fs::copy(&a.spec, root.join("experiment.toml")).context("keeping the experiment file")?;
    let learner = std::env::current_exe().context("finding this learner binary")?;
    let mut trials = Vec::new();
    // Case by case; within a case in rounds of seeds, so that a sweep cut
    // short has whole cases and, in the last, as many seeds of every method.
    for (case, c) in spec.cases.iter().enumerate() {
        for &seed in &spec.seeds {
            for method in &spec.methods {
                let dir = root.join(&c.name).join(method).join(format!("seed-{seed}"));
                trials.push(Trial { case, method: method.clone(), seed, dir });
            }
        }
    }

    let mut baselines = Vec::new();
    if spec.eval.baselines && !a.report_only {
        for case in &spec.cases {
            for (name, policy) in trial::baselines(&case.env) {
                let dir = root.join(&case.name).join(name);
                match trial::baseline(&spec, case, policy, &learner, &dir) {
                    Ok(v) => baselines.push((case.name.clone(), name.to_string(), v)),
                    Err(e) => eprintln!("{} {name}: evaluation failed: {e:#}", case.name),
                }
            }
        }
    }
    let (mut done, mut failed, mut spent, mut ran) = (0, 0, 0.0, 0);
    let total = trials.len();
    for (i, t) in trials.iter().enumerate() {
        let case = &spec.cases[t.case].name;
        let what = format!("{case} {} seed {}", t.method, t.seed);
        if t.result().is_some() {
            done += 1;
            continue;
        }
        if a.report_only {
            continue;
        }
        let left = trials[i..].iter().filter(|t| t.result().is_none()).count();
        let eta = (ran > 0).then(|| spent / ran as f64 * left as f64 / 60.0);
        let eta = eta.map_or(String::new(), |m| format!(", ETA {m:.0} min"));
        eprintln!("[{}/{total}] {what}: running ({done} done, {failed} failed, {left} left{eta})", i + 1);
        let start = Instant::now();
        match t.run(&spec, &learner) {
            Ok(r) => {
                done += 1;
                eprintln!(
                    "[{}/{total}] {what}: success rate {:.2} in {:.0} s",
                    i + 1,
                    r.eval["success_rate"],
                    r.wall_s
                );
            }
            Err(e) => {
                failed += 1;
                eprintln!("[{}/{total}] {what}: FAILED: {e:#}", i + 1);
            }
        }
        spent += start.elapsed().as_secs_f64();
        ran += 1;
        write_summaries(&spec, &trials, &baselines_or_kept(&spec, &root, baselines.clone()), &root)?;
        draw_pictures(&spec, &trials, &learner, &root);
    }
    let kept = baselines_or_kept(&spec, &root, baselines);
    write_summaries(&spec, &trials, &kept, &root)?;
    draw_pictures(&spec, &trials, &learner, &root);
    eprintln!("{done} of {total} trials done, {failed} failed this sitting; {}", root.join("cases.csv").display());
    Ok(())
}

/// Each case's episode pictures (`trial::pictures`), once their trial is
/// done, while its checkpoint is there; a picture drawn is kept. A failure
/// is reported and the sweep goes on.
fn draw_pictures(spec: &Spec, trials: &[Trial], learner: &std::path::Path, root: &std::path::Path) {
    let first = spec.seeds[0];
    for (i, case) in spec.cases.iter().enumerate() {
        for (who, policy) in trial::pictures(&case.env) {
            let out = root.join("figures").join(format!("episode-{}-{who}.png", case.name));
            if out.exists() {
                continue;
            }
            let t = trials.iter().find(|t| t.case == i && t.method == who && t.seed == first);
            let ck = t.filter(|t| t.result().is_some()).map(|t| t.dir.join("checkpoint"));
            let who = match (policy, &ck) {
                (Some(p), _) if trials.iter().any(|t| t.case == i && t.result().is_some()) => Err(p),
                (None, Some(ck)) if ck.join("checkpoint.bin").exists() => Ok(ck.as_path()),
                _ => continue,
            };
            let _ = std::fs::create_dir_all(out.parent().unwrap_or(root));
            if let Err(e) = trial::picture(spec, case, who, learner, &out) {
                eprintln!("{}: {}: {e:#}", case.name, out.display());
            }
        }
    }
}

/// The baselines evaluated this sitting, or under `--report-only` those an
/// earlier one kept.
fn baselines_or_kept(
    spec: &Spec,
    root: &std::path::Path,
    fresh: Vec<(String, String, serde_json::Value)>,
) -> Vec<(String, String, serde_json::Value)> {
    if !fresh.is_empty() {
        return fresh;
    }
    let mut kept = Vec::new();
    for case in &spec.cases {
        for (name, _) in trial::baselines(&case.env) {
            let path = root.join(&case.name).join(name).join("eval.json");
            if let Some(v) = std::fs::read_to_string(path).ok().and_then(|t| serde_json::from_str(&t).ok()) {
                kept.push((case.name.clone(), name.to_string(), v));
            }
        }
    }
    kept
}

fn write_summaries(
    spec: &Spec,
    trials: &[Trial],
    baselines: &[(String, String, serde_json::Value)],
    root: &std::path::Path,
) -> Result<()> {
    let rows = trials
        .iter()
        .map(|t| summary::Row::new(t, &spec.cases[t.case], spec.convergence))
        .collect::<Result<Vec<_>>>()?;
    imsm_common::checkpoint::write_atomic(root, "summary.csv", summary::summary_csv(&rows).as_bytes())?;
    imsm_common::checkpoint::write_atomic(root, "cases.csv", summary::cases_csv(&rows, baselines).as_bytes())?;
    imsm_common::checkpoint::write_atomic(root, "tables.md", summary::tables_md(&rows, baselines).as_bytes())?;
    let grid = summary::convergence_csv(&rows, spec.convergence);
    imsm_common::checkpoint::write_atomic(root, "convergence.csv", grid.as_bytes())?;
    let claims = claims::claims_md(&spec.cases, &spec.methods, spec.seeds.len(), &rows, baselines);
    imsm_common::checkpoint::write_atomic(root, "claims.md", claims.as_bytes())?;
    let cases: Vec<String> = spec.cases.iter().map(|c| c.name.clone()).collect();
    figures::write(&cases, &spec.methods, &rows, baselines, &root.join("figures"))?;
    Ok(())
}
