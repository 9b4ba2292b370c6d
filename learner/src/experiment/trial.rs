//! One trial (a case, a method, a seed) through the real distributed path,
//! `learner run --spawn-actors`, then its final policy evaluated on held-out
//! episodes by `learner eval`. Everything it makes stays in its directory;
//! `result.json` appears last, so a trial that has it is finished.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

use super::spec::{Case, Spec};
use super::summary;

#[derive(Clone, Debug)]
pub struct Trial {
    pub case: usize,
    pub method: String,
    pub seed: u64,
    pub dir: PathBuf,
}

/// What a finished trial keeps: the evaluation as `learner eval` printed it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrialResult {
    pub case: String,
    pub env: String,
    pub method: String,
    pub seed: u64,
    pub eval: serde_json::Value,
    /// Training and evaluation, over every sitting this trial took (a sitting
    /// cut off counts until its last metrics line).
    pub wall_s: f64,
    /// Sittings: 1, or more where a cut-off trial resumed from its checkpoint.
    pub segments: usize,
}

pub const RESULT: &str = "result.json";
pub const FAILED: &str = "failed.txt";

impl Trial {
    pub fn result(&self) -> Option<TrialResult> {
        let text = std::fs::read_to_string(self.dir.join(RESULT)).ok()?;
        serde_json::from_str(&text).ok()
    }

    pub fn failure(&self) -> Option<String> {
        std::fs::read_to_string(self.dir.join(FAILED)).ok()
    }

    /// The metrics files of its sittings, in order.
    pub fn segments(&self) -> Vec<PathBuf> {
        (1..).map(|k| self.dir.join(format!("metrics.{k}.jsonl"))).take_while(|p| p.exists()).collect()
    }

    /// Trains (resuming a checkpoint a cut-off sitting left), evaluates, and
    /// writes `result.json`; on failure writes `failed.txt` with the reason.
    pub fn run(&self, spec: &Spec, learner: &Path) -> Result<TrialResult> {
        let _ = std::fs::remove_file(self.dir.join(FAILED));
        let out = self.train_and_eval(spec, learner);
        if let Err(e) = &out {
            std::fs::create_dir_all(&self.dir)?;
            std::fs::write(self.dir.join(FAILED), format!("{e:#}\n"))?;
        }
        out
    }

    fn train_and_eval(&self, spec: &Spec, learner: &Path) -> Result<TrialResult> {
        let case = &spec.cases[self.case];
        std::fs::create_dir_all(&self.dir).with_context(|| format!("creating {}", self.dir.display()))?;
        let start = Instant::now();
        let earlier = self.segments();
        let prior: f64 = earlier.iter().map(|m| sitting_time(m)).sum();
        let segment = earlier.len() + 1;
        let ck = self.dir.join("checkpoint");
        let port = free_port()?;
        let mut cmd = Command::new(learner);
        cmd.arg("run");
        let run =
            spec.run.clone().unwrap_or_else(|| format!("{}-{}-{}-{}", spec.name, case.name, self.method, self.seed));
        cmd.args(["--run", &run]);
        cmd.args(["--listen", &format!("tcp/127.0.0.1:{port}"), "--spawn-actors", &spec.spawn_actors.to_string()]);
        cmd.arg("--checkpoint-dir").arg(&ck);
        cmd.arg("--metrics").arg(self.dir.join(format!("metrics.{segment}.jsonl")));
        cmd.args(["--log-every", "1000000", "--exit-with-parent"]);
        if ck.join("checkpoint.bin").exists() {
            // Its stored config is the trial's; a resume takes no other.
            cmd.arg("--resume").arg(&ck);
        } else {
            config_flags(&mut cmd, case);
            cmd.args(["--seed", &self.seed.to_string(), "--total-steps", &case.total_steps.to_string()]);
            cmd.args(["--intrinsic", &self.method]);
        }
        cmd.args(&spec.run_args);
        let log = self.dir.join(format!("run.{segment}.log"));
        let status = run_logged(&mut cmd, &log)?;
        if !status {
            bail!("`learner run` failed: {}", tail(&log));
        }

        let mut cmd = Command::new(learner);
        cmd.args(["eval", "--checkpoint"]).arg(&ck);
        cmd.args(["--seed", &spec.eval.seed.to_string(), "--episodes", &spec.eval.episodes.to_string()]);
        let eval = eval_json(&mut cmd, &self.dir.join("eval.log"))?;
        let r = TrialResult {
            case: case.name.clone(),
            env: case.env.clone(),
            method: self.method.clone(),
            seed: self.seed,
            eval,
            wall_s: prior + start.elapsed().as_secs_f64(),
            segments: segment,
        };
        // The raw metrics are too big to keep; the curve is what the figures need.
        let curve = summary::downsample(&summary::curve(&self.segments())?);
        imsm_common::checkpoint::write_atomic(&self.dir, summary::CURVE, summary::curve_csv(&curve).as_bytes())?;
        imsm_common::checkpoint::write_atomic(&self.dir, RESULT, &serde_json::to_vec_pretty(&r)?)?;
        Ok(r)
    }
}

/// How long an earlier sitting trained, by the learner's own clock: the last
/// `time_s` in its metrics file. A sitting cut off mid-run never wrote a wall
/// time of its own, so this is the one measure every sitting leaves; its
/// evaluation, if it got that far, is run again in the last sitting anyway.
fn sitting_time(metrics: &Path) -> f64 {
    let Ok(text) = std::fs::read_to_string(metrics) else { return 0.0 };
    // The line being written when the sitting was cut may be torn.
    text.lines()
        .rev()
        .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?.get("time_s")?.as_f64())
        .filter(|t| t.is_finite() && *t >= 0.0)
        .unwrap_or(0.0)
}

/// `--config` and `--env` for a case.
fn config_flags(cmd: &mut Command, case: &Case) {
    if let Some(c) = &case.run_config {
        cmd.arg("--config").arg(c);
    }
    cmd.args(["--env", &case.env]);
}

/// The hand-written policies a case is compared with: Baseline 1 where the
/// environment has one, and random play, by the names `learner eval` takes.
pub fn baselines(env: &str) -> Vec<(&'static str, &'static str)> {
    match env.split(':').next() {
        Some("threat") => vec![("baseline1", "baseline1"), ("random", "random_walk")],
        Some("power") => vec![("baseline1", "baseline1"), ("random", "random")],
        _ => vec![("random", "random")],
    }
}

/// A baseline on the case's evaluation episodes, kept in `dir/eval.json`.
pub fn baseline(spec: &Spec, case: &Case, policy: &str, learner: &Path, dir: &Path) -> Result<serde_json::Value> {
    let done = dir.join("eval.json");
    if let Some(v) = std::fs::read_to_string(&done).ok().and_then(|t| serde_json::from_str(&t).ok()) {
        return Ok(v);
    }
    std::fs::create_dir_all(dir)?;
    let mut cmd = Command::new(learner);
    cmd.arg("eval");
    config_flags(&mut cmd, case);
    cmd.args(["--policy", policy, "--seed", &spec.eval.seed.to_string()]);
    cmd.args(["--episodes", &spec.eval.episodes.to_string()]);
    let v = eval_json(&mut cmd, &dir.join("eval.log"))?;
    imsm_common::checkpoint::write_atomic(dir, "eval.json", &serde_json::to_vec_pretty(&v)?)?;
    Ok(v)
}

/// The episode pictures a case gets, beside the figures: on the threat field
/// IMSM's and ICM's threat maps (the paper's Fig. 8), on a power network
/// IMSM's repair and Baseline 1's. Each trained one is the first seed's, a
/// choice made before any result, so that no picture is picked for its looks.
pub fn pictures(env: &str) -> Vec<(&'static str, Option<&'static str>)> {
    match env.split(':').next() {
        Some("threat") => vec![("imsm", None), ("icm", None)],
        Some("power") => vec![("imsm", None), ("baseline1", Some("baseline1"))],
        _ => Vec::new(),
    }
}

/// Draws the first evaluation episode with `learner render`: a trained
/// policy's from `checkpoint`, or the hand-written `policy`'s.
pub fn picture(spec: &Spec, case: &Case, who: Result<&Path, &str>, learner: &Path, out: &Path) -> Result<()> {
    let mut cmd = Command::new(learner);
    cmd.arg("render");
    match who {
        Ok(ck) => cmd.arg("--checkpoint").arg(ck),
        Err(policy) => {
            config_flags(&mut cmd, case);
            cmd.args(["--policy", policy])
        }
    };
    cmd.args(["--seed", &spec.eval.seed.to_string()]).arg("--out").arg(out);
    let log = out.with_extension("log");
    if !run_logged(&mut cmd, &log)? {
        bail!("`learner render` failed: {}", tail(&log));
    }
    let _ = std::fs::remove_file(log);
    Ok(())
}

/// Runs an evaluation and parses the JSON line it prints last.
fn eval_json(cmd: &mut Command, log: &Path) -> Result<serde_json::Value> {
    let out = cmd.stderr(Stdio::from(std::fs::File::create(log)?)).output().context("starting `learner eval`")?;
    if !out.status.success() {
        bail!("`learner eval` failed: {}", tail(log));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().rev().find(|l| l.starts_with('{')).context("`learner eval` printed no JSON")?;
    let v: serde_json::Value = serde_json::from_str(line).context("`learner eval`'s JSON")?;
    if v.get("success_rate").and_then(|s| s.as_f64()).is_none() {
        bail!("`learner eval` printed no success_rate: {line}");
    }
    Ok(v)
}

/// Runs `cmd` with its output to `log`; whether it succeeded.
fn run_logged(cmd: &mut Command, log: &Path) -> Result<bool> {
    let f = std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
    cmd.stdout(Stdio::from(f.try_clone()?)).stderr(Stdio::from(f));
    Ok(cmd.status().with_context(|| format!("starting {:?}", cmd.get_program()))?.success())
}

/// The log's last lines, for an error message.
fn tail(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let last = lines[lines.len().saturating_sub(3)..].join(" / ");
    format!("{last} (log: {})", log.display())
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cut_sitting_counts_until_its_last_metrics_line() {
        let dir = std::env::temp_dir().join(format!("imsm-sitting-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let m = dir.join("metrics.1.jsonl");
        let lines = [
            r#"{"kind":"episode","env_steps":256,"return":-4.0}"#,
            r#"{"kind":"update","env_steps":256,"time_s":2.5}"#,
            r#"{"kind":"episode","env_steps":512,"return":1.0}"#,
            r#"{"kind":"update","env_steps":512,"time_s":41.25}"#,
            r#"{"kind":"update","env_steps":768,"ti"#,
        ];
        std::fs::write(&m, lines.join("\n")).unwrap();
        assert_eq!(sitting_time(&m), 41.25);
        assert_eq!(sitting_time(&dir.join("metrics.2.jsonl")), 0.0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
