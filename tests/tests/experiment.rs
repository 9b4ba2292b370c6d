//! `learner experiment`: the smoke experiment from `configs/experiments/`
//! produces every artefact, reports a broken trial as failed and goes on,
//! never reruns a finished trial, and resumes one cut off mid-run from its
//! checkpoint; a trial whose runner is killed outright stops by itself.
//! `training-stats` keeps what the raw metrics said once they are gone.

use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

use imsm_tests::*;
use nix::sys::signal::{Signal, kill, killpg};
use nix::unistd::Pid;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `learner experiment SPEC --results DIR`, from the repository root (case configs are relative to it).
fn experiment(spec: &Path, results: &Path) -> Output {
    let out = Command::new(bin("learner"))
        .arg("experiment")
        .arg(spec)
        .arg("--results")
        .arg(results)
        .current_dir(repo())
        .env("RUST_LOG", "warn")
        .output()
        .expect("learner experiment starts");
    assert!(out.status.success(), "learner experiment failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}

/// Whether a process of this machine has `arg` in its command line.
fn running_with(arg: &str) -> bool {
    let Ok(procs) = std::fs::read_dir("/proc") else { return false };
    procs.filter_map(Result::ok).any(|p| {
        std::fs::read(p.path().join("cmdline")).is_ok_and(|c| c.split(|&b| b == 0).any(|a| a == arg.as_bytes()))
    })
}

fn csv(path: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines().map(|l| l.split(',').map(str::to_owned).collect()).collect()
}

#[test]
fn the_smoke_experiment_reports_every_trial_and_a_broken_one_as_failed() {
    let dir = scratch("experiment");
    // The shipped smoke experiment, with a case whose `set` puts a field no config has over a
    // good config: its trials run the merged config, and fail naming the field.
    std::fs::write(dir.join("broken.toml"), "seed = 1\n").unwrap();
    let smoke = std::fs::read_to_string(repo().join("configs/experiments/smoke.toml")).unwrap();
    let broken = format!(
        "{smoke}\n[[case]]\nname = \"broken\"\nenv = \"cartpole\"\nconfig = \"{}\"\ntotal_steps = 1000\n\
         [case.set]\nnot_a_field = 3\n",
        dir.join("broken.toml").display()
    );
    let spec = dir.join("smoke.toml");
    std::fs::write(&spec, broken).unwrap();
    let results = dir.join("results");
    let first = experiment(&spec, &results);
    let root = results.join("smoke");

    let rows = csv(&root.join("summary.csv"));
    let (header, rows) = rows.split_first().unwrap();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"));
    assert_eq!(rows.len(), 3 * 2 * 2, "a row per case, method and seed");
    for r in rows {
        let (case, method, seed, status) = (&r[col("case")], &r[col("method")], &r[col("seed")], &r[col("status")]);
        let trial = root.join(case).join(method).join(format!("seed-{seed}"));
        if case == "broken" {
            assert_eq!(status, "failed", "{r:?}");
            let why = std::fs::read_to_string(trial.join("failed.txt")).unwrap();
            assert!(why.contains("not_a_field"), "the failure names the bad field: {why}");
            continue;
        }
        assert_eq!(status, "done", "{r:?}");
        for f in ["result.json", "metrics.1.jsonl", "checkpoint/checkpoint.bin", "eval.log", "curve.csv"] {
            assert!(trial.join(f).exists(), "{} missing", trial.join(f).display());
        }
        // The kept curve spans the training, one row per update at this size.
        let curve = csv(&trial.join("curve.csv"));
        assert_eq!(curve[0], ["version", "env_steps", "mean_return_20", "extrinsic_mean", "intrinsic_mean"]);
        let last = curve.last().unwrap();
        assert_eq!((&last[0], &last[1]), (&r[col("updates")], &r[col("env_steps")]), "{last:?}");
        assert_eq!(curve.len() - 1, r[col("updates")].parse::<usize>().unwrap(), "every update kept");
        let p: f64 = r[col("success_rate")].parse().unwrap();
        let (lo, hi): (f64, f64) = (r[col("success_lo")].parse().unwrap(), r[col("success_hi")].parse().unwrap());
        assert!(lo <= p && p <= hi, "{r:?}");
        assert_eq!(r[col("eval_episodes")], "20");
        assert!(r[col("converged")] == "0" || r[col("converged")] == "1");
        assert!(r[col("env_steps")].parse::<u64>().unwrap() >= 20_000, "{r:?}");
    }
    // Baseline 1 and random on the threat field and the power network, once per case.
    for case in ["threat-12", "case14"] {
        for b in ["baseline1", "random"] {
            let e: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(root.join(case).join(b).join("eval.json")).unwrap())
                    .unwrap();
            assert_eq!(e["episodes"], 20, "{case} {b}: {e}");
        }
    }
    let cases = csv(&root.join("cases.csv"));
    let names: Vec<(String, String)> = cases[1..].iter().map(|r| (r[0].clone(), r[1].clone())).collect();
    for case in ["threat-12", "case14"] {
        for m in ["none", "imsm", "baseline1", "random"] {
            assert!(names.contains(&(case.into(), m.into())), "cases.csv has no {case} {m}: {names:?}");
        }
    }
    // The convergence rule's grid: 3 epsilons × 3 holds per case and method that finished.
    let grid = csv(&root.join("convergence.csv"));
    assert_eq!(grid.len() - 1, 2 * 2 * 9, "{grid:?}");
    assert!(grid[1..].iter().all(|r| r[4] == "2"), "both seeds in every cell: {grid:?}");
    // tables.md: where each case stands, and the feeder's episodes split by scenario.
    let tables = std::fs::read_to_string(root.join("tables.md")).unwrap();
    for row in ["| threat-12 | 20 k steps | 4 of 4 | 0 |", "| broken | 1 k steps | 0 of 4 | 4 |"] {
        assert!(tables.contains(row), "{row} not in {tables}");
    }
    let feeder = &tables[tables.find("### case14").expect("case14's table")..];
    assert!(
        feeder.contains("| episodes solved |") && feeder.contains("| none, mean (least–most) of 2 trials |"),
        "{tables}"
    );
    assert!(
        !tables[..tables.find("### case14").unwrap()].contains("episodes solved"),
        "the threat field has no scenarios"
    );
    assert!(feeder.contains("| steps by verb, % of all |"), "the feeder's steps per verb: {tables}");
    // The claims: smoke has no ICM, so claim 1 waits for it on every case, and neither
    // network has two coverages.
    let claims = std::fs::read_to_string(root.join("claims.md")).unwrap();
    assert_eq!(claims.matches("| not yet: needs two seeds of imsm, icm and none |").count(), 3, "{claims}");
    assert!(claims.contains("No network here has cases at coverage 1.0 and below it."), "{claims}");
    // The figures: rates per case and method, and each case's curves.
    // And the episode pictures: trained IMSM (its first seed) on both, Baseline 1 on the feeder.
    let pictures = ["episode-threat-12-imsm.png", "episode-case14-imsm.png", "episode-case14-baseline1.png"];
    for f in ["rates.png", "curves-threat-12.png", "curves-case14.png"].into_iter().chain(pictures) {
        let png = std::fs::read(root.join("figures").join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(png.starts_with(b"\x89PNG") && png.len() > 10_000, "{f}: {} bytes", png.len());
    }
    assert!(!root.join("figures/curves-broken.png").exists(), "no curves for a case with no finished trial");
    let merged = std::fs::read_to_string(root.join("broken/config.toml")).unwrap();
    assert!(merged.contains("seed = 1") && merged.contains("not_a_field = 3"), "{merged}");
    let broken_row = cases.iter().find(|r| r[0] == "broken" && r[1] == "none").unwrap();
    assert_eq!((&broken_row[2][..], &broken_row[3][..]), ("0", "2"), "no trial done, two failed: {broken_row:?}");
    assert!(String::from_utf8_lossy(&first.stderr).contains("FAILED"));

    // A second sitting reruns only the failed trials.
    let stamp = |p: &Path| std::fs::metadata(p).unwrap().modified().unwrap();
    let done = root.join("case14/imsm/seed-2/result.json");
    let before = stamp(&done);
    let second = String::from_utf8_lossy(&experiment(&spec, &results).stderr).into_owned();
    let running: Vec<&str> = second.lines().filter(|l| l.contains(": running")).collect();
    assert_eq!(running.len(), 4, "only the broken case's 4 trials run again: {second}");
    assert!(running.iter().all(|l| l.contains("broken")), "{second}");
    assert_eq!(stamp(&done), before, "a finished trial was rerun");

    // `add-verbs` gives a result evaluated without the count the same count again, and
    // refuses where the re-run's episodes differ from the stored ones.
    let result = root.join("case14/imsm/seed-1/result.json");
    let original = std::fs::read_to_string(&result).unwrap();
    let mut doc: serde_json::Value = serde_json::from_str(&original).unwrap();
    let verbs = doc["eval"].as_object_mut().unwrap().remove("verbs").expect("a fresh result has eval.verbs");
    let add_verbs = || {
        Command::new("python3")
            .arg(repo().join("scripts/experiments/add-verbs"))
            .arg(&root)
            .arg("--learner")
            .arg(bin("learner"))
            .output()
            .expect("python3 runs add-verbs")
    };
    std::fs::write(&result, serde_json::to_string(&doc).unwrap()).unwrap();
    let out = add_verbs();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("1 added"), "{}", String::from_utf8_lossy(&out.stdout));
    let again: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&result).unwrap()).unwrap();
    assert_eq!(again["eval"]["verbs"], verbs);
    doc["eval"]["success_rate"] = serde_json::json!(doc["eval"]["success_rate"].as_f64().unwrap() + 0.05);
    let tampered = serde_json::to_string(&doc).unwrap();
    std::fs::write(&result, &tampered).unwrap();
    let out = add_verbs();
    assert!(!out.status.success(), "a mismatch is an error");
    assert!(String::from_utf8_lossy(&out.stderr).contains("differs in success_rate"), "{out:?}");
    assert_eq!(std::fs::read_to_string(&result).unwrap(), tampered, "left as it was");
    std::fs::write(&result, original).unwrap();

    // `paired` compares two experiments seed by seed: against a copy of this one with one
    // IMSM trial's success 0.25 higher, IMSM differs by -0.125 [-0.25, 0] over its two
    // seeds and the method left alone by exactly 0.
    let other = dir.join("other");
    std::fs::create_dir_all(other.join("threat-12/random")).unwrap();
    std::fs::copy(root.join("threat-12/random/eval.json"), other.join("threat-12/random/eval.json")).unwrap();
    let summary = std::fs::read_to_string(root.join("summary.csv")).unwrap();
    let shifted: Vec<String> = summary
        .lines()
        .map(|l| match l.strip_prefix("threat-12,imsm,1,done,") {
            Some(rest) => {
                let (rate, tail) = rest.split_once(',').unwrap();
                format!("threat-12,imsm,1,done,{:.4},{tail}", rate.parse::<f64>().unwrap() + 0.25)
            }
            None => l.to_owned(),
        })
        .collect();
    assert_ne!(shifted.join("\n"), summary.trim_end(), "the smoke summary has threat-12's IMSM seed 1");
    std::fs::write(other.join("summary.csv"), shifted.join("\n")).unwrap();
    let out = Command::new("python3")
        .arg(repo().join("scripts/experiments/paired"))
        .arg(&root)
        .arg("threat-12")
        .arg(&other)
        .arg("threat-12")
        .output()
        .expect("python3 runs paired");
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let row = |m: &str| table.lines().find(|l| l.starts_with(&format!("| {m} |"))).unwrap_or_else(|| panic!("{table}"));
    assert!(row("imsm").contains("| 2 |") && row("imsm").contains("-0.125 [-0.250, +0.000]"), "{table}");
    assert!(row("none").contains("+0.000 [+0.000, +0.000]"), "{table}");

    // `quiet-wall` counts a trial quiet when the load log saw no build beside it, and not
    // when the log saw one or a hand-noted busy interval covers it.
    let (log, built, busy) = (dir.join("load.log"), dir.join("built.log"), dir.join("busy.txt"));
    let script = "import datetime as d, sys\n\
        now = d.datetime.now(d.timezone.utc)\n\
        f = lambda t: t.strftime('%Y-%m-%dT%H:%M:%SZ')\n\
        open(sys.argv[1], 'w').writelines(f'{f(now + d.timedelta(seconds=30 * i))} 0.5 0.5 0.5 builds=0\\n' for i in range(-240, 5))\n\
        open(sys.argv[2], 'w').writelines(f'{f(now + d.timedelta(seconds=30 * i))} 2.5 2.5 2.5 builds=3\\n' for i in range(-240, 5))\n\
        open(sys.argv[3], 'w').write(f'BUSY {f(now - d.timedelta(hours=2))} {f(now)} a build\\n')\n";
    let made = Command::new("python3").args(["-c", script]).arg(&log).arg(&built).arg(&busy).status().unwrap();
    assert!(made.success());
    // The trials as a sweep leaves them, ended 10 s apart (add-verbs above rewrote one), and
    // as a copy leaves them, all at one time.
    let results_at = |when: &dyn Fn(u64) -> std::time::SystemTime| {
        let mut k = 0;
        for case in ["threat-12", "case14"] {
            for m in ["none", "imsm"] {
                for s in [1, 2] {
                    let f = std::fs::File::options()
                        .write(true)
                        .open(root.join(format!("{case}/{m}/seed-{s}/result.json")));
                    f.unwrap().set_modified(when(k)).unwrap();
                    k += 1;
                }
            }
        }
    };
    let now = std::time::SystemTime::now();
    results_at(&|k| now - Duration::from_secs(1800) + Duration::from_secs(10 * k));
    let quiet_wall = |log: &Path, extra: &[&Path]| {
        let out = Command::new("python3")
            .arg(repo().join("scripts/experiments/quiet-wall"))
            .arg(&root)
            .arg(log)
            .args(extra)
            .output()
            .expect("python3 runs quiet-wall");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let alone = quiet_wall(&log, &[]);
    assert_eq!(alone.lines().filter(|l| l.contains("2 of 2 quiet")).count(), 4, "{alone}");
    for beside in [quiet_wall(&built, &[]), quiet_wall(&log, &[&busy])] {
        assert_eq!(beside.lines().filter(|l| l.contains("0 of 2 quiet")).count(), 4, "{beside}");
    }
    // A trial cut and resumed ran in sittings that are not one span: it is left out.
    let cut = root.join("case14/imsm/seed-1/result.json");
    let kept = std::fs::read_to_string(&cut).unwrap();
    let mut r: serde_json::Value = serde_json::from_str(&kept).unwrap();
    r["segments"] = 2.into();
    std::fs::write(&cut, serde_json::to_vec_pretty(&r).unwrap()).unwrap();
    results_at(&|k| now - Duration::from_secs(1800) + Duration::from_secs(10 * k));
    let resumed = quiet_wall(&log, &[]);
    let row =
        resumed.lines().find(|l| l.starts_with("case14") && l.contains("imsm")).unwrap_or_else(|| panic!("{resumed}"));
    assert!(row.contains("1 of 1 quiet"), "{resumed}");
    std::fs::write(&cut, kept).unwrap();
    // Copied results carry the copy's mtimes, so their spans overlap: all are left out.
    results_at(&|_| now);
    let copied = quiet_wall(&log, &[]);
    assert!(copied.trim().is_empty(), "{copied}");
}

#[test]
fn a_trial_cut_off_mid_run_resumes_from_its_checkpoint() {
    let dir = scratch("experiment-cut");
    let spec = dir.join("cut.toml");
    std::fs::write(
        &spec,
        "name = \"cut\"\nseeds = [1]\nmethods = [\"none\"]\n[eval]\nepisodes = 5\nbaselines = false\n\
         [[case]]\nname = \"case14\"\nenv = \"power:case14\"\nconfig = \"configs/power.toml\"\ntotal_steps = 100000\n",
    )
    .unwrap();
    let results = dir.join("results");
    let trial = results.join("cut/case14/none/seed-1");
    // Its own process group, so that whatever survives the cut can be killed at once.
    let mut child = Command::new(bin("learner"))
        .arg("experiment")
        .arg(&spec)
        .arg("--results")
        .arg(&results)
        .current_dir(repo())
        .env("RUST_LOG", "warn")
        .process_group(0)
        .spawn()
        .unwrap();
    let group = Pid::from_raw(child.id() as i32);
    let saved = wait_until(Duration::from_secs(120), || trial.join("checkpoint/checkpoint.bin").exists());
    // The runner alone is killed outright: its trial (learner and actors) stops by itself.
    kill(group, Signal::SIGKILL).unwrap();
    child.wait().unwrap();
    let run = "cut-case14-none-1";
    let stopped = wait_until(Duration::from_secs(60), || !running_with(run));
    let _ = killpg(group, Signal::SIGKILL);
    assert!(saved, "no checkpoint within 120 s");
    assert!(stopped, "the trial's processes did not stop within 60 s of their runner's end");
    assert!(!trial.join("result.json").exists(), "the trial finished before the cut; cut earlier");
    // Orphaned, it would have trained to the end of its budget; it stopped instead.
    let left = imsm_common::checkpoint::load(&trial.join("checkpoint")).unwrap();
    assert!(left.env_steps < 100_000, "the trial trained on after its runner was killed: {} steps", left.env_steps);

    experiment(&spec, &results);
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(trial.join("result.json")).unwrap()).unwrap();
    assert_eq!(r["segments"], 2, "{r}");
    let second = updates(&trial.join("metrics.2.jsonl"));
    let first_version = second.first().map(version).expect("the second sitting trained");
    assert!(first_version > 1, "the second sitting started over instead of resuming: version {first_version}");
    let last = second.last().unwrap();
    assert!(last["env_steps"].as_u64().unwrap() >= 100_000, "{last}");
    // The cut sitting's training counts in the trial's wall time, not only the sitting that ended.
    let clock = |m: &str| last_update(&trial.join(m)).and_then(|u| u["time_s"].as_f64()).unwrap();
    let wall = r["wall_s"].as_f64().unwrap();
    let (cut, resumed) = (clock("metrics.1.jsonl"), clock("metrics.2.jsonl"));
    assert!(wall >= cut + resumed, "wall_s {wall} s left out a sitting: they trained {cut} s and {resumed} s");
}

#[test]
fn training_stats_finds_the_longest_collapse_across_restarts_and_keeps_rows_whose_metrics_are_gone() {
    let dir = scratch("training-stats");
    let update = |steps: u64, entropy: f64, lag: f64| {
        format!(
            "{{\"kind\":\"update\",\"env_steps\":{steps},\"entropy\":{entropy},\"lag_avg\":{lag},\"lag_max\":{}}}\n",
            lag as u64 + 1
        )
    };
    let trial = |case: &str, seed: u32, segments: &[Vec<(u64, f64)>]| {
        let t = dir.join(format!("{case}/imsm/seed-{seed}"));
        std::fs::create_dir_all(&t).unwrap();
        std::fs::write(t.join("result.json"), "{}").unwrap();
        for (i, seg) in segments.iter().enumerate() {
            let mut text = String::from("{\"kind\":\"eval\",\"entropy\":0.0}\n");
            text.extend(seg.iter().map(|&(s, e)| update(s, e, 2.0)));
            std::fs::write(t.join(format!("metrics.{}.jsonl", i + 1)), text).unwrap();
        }
        t
    };
    // Two low stretches, 2 updates and then 3 across the restart into metrics.2.jsonl, to the end.
    let first = trial(
        "a",
        3,
        &[vec![(100, 1.0), (200, 0.01), (300, 0.01), (400, 1.0), (500, 0.02)], vec![(600, 0.02), (700, 0.02)]],
    );
    let out = dir.join("stats.csv");
    let run = || {
        let done = Command::new("python3")
            .arg(repo().join("scripts/experiments/training-stats"))
            .arg(&dir)
            .arg(&out)
            .output()
            .expect("python3 runs training-stats");
        assert!(done.status.success(), "{}", String::from_utf8_lossy(&done.stderr));
        csv(&out)
    };
    let rows = run();
    let col = |name: &str| rows[0].iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}"));
    assert_eq!(rows.len(), 2, "{rows:?}");
    let r = &rows[1];
    let got: Vec<&str> = ["updates", "env_steps", "low_entropy_run", "low_run_from_step", "low_to_end", "lag_max"]
        .iter()
        .map(|c| r[col(c)].as_str())
        .collect();
    assert_eq!(got, ["7", "700", "3", "500", "1", "3"], "{rows:?}");
    assert_eq!((r[col("entropy_first")].as_str(), r[col("entropy_last")].as_str()), ("1.0000", "0.0200"));

    // The raw metrics of that trial go (as on a reset machine) and another trial finishes:
    // the first row stays as it was, the second is added.
    for f in ["metrics.1.jsonl", "metrics.2.jsonl"] {
        std::fs::remove_file(first.join(f)).unwrap();
    }
    trial("b", 1, &[vec![(100, 1.0), (200, 0.9)]]);
    let again = run();
    assert_eq!(again.len(), 3, "{again:?}");
    assert_eq!(again[1], rows[1], "the row of the trial without metrics is kept");
    assert_eq!((again[2][col("case")].as_str(), again[2][col("low_entropy_run")].as_str()), ("b", "0"));
}
