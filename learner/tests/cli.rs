//! The `learner` binary as a user runs it.

use std::path::PathBuf;
use std::process::{Command, Output};

fn learner(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_learner")).args(args).env("RUST_LOG", "warn").output().unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("imsm-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn train_writes_jsonl_metrics() {
    let file = scratch("jsonl").join("m.jsonl");
    let out = learner(&["train", "--seed", "3", "--total-steps", "6000", "--metrics", file.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&file).unwrap();
    let (mut updates, mut episodes) = (0, 0);
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).expect("each line is one JSON object");
        match v["kind"].as_str().unwrap() {
            "update" => {
                updates += 1;
                assert_eq!(v["version"].as_u64(), Some(updates));
                assert!(v["entropy"].as_f64().unwrap() > 0.0);
            }
            "episode" => {
                episodes += 1;
                let (ret, len) = (v["return"].as_f64().unwrap(), v["length"].as_u64().unwrap());
                assert_eq!(ret, len as f64, "CartPole pays 1 per step");
                assert!(v["success"].is_boolean());
            }
            k => panic!("unknown kind {k}"),
        }
    }
    // 6000 steps at 8 envs × 32 steps per update is 24 updates.
    assert_eq!(updates, 24);
    assert!(episodes > 50, "{episodes} episodes");
}

#[test]
fn malformed_configs_name_the_file_and_field() {
    let dir = scratch("cfg");
    for (name, body, field) in [
        ("type.toml", "num_envs = \"eight\"\n", "num_envs"),
        ("unknown.toml", "seed = 1\nlearning_rate = 0.1\n", "learning_rate"),
        ("range.toml", "gamma = 1.5\n", "gamma"),
        ("nested.toml", "[adam]\nbeta1 = 1.0\n", "adam.beta1"),
        ("env.toml", "[env]\nname = \"pong\"\n", "pong"),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, body).unwrap();
        let out = learner(&["train", "--config", path.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{name} was accepted");
        assert!(err.contains(field), "{name}: error does not name `{field}`: {err}");
        assert!(err.contains(name), "{name}: error does not name the file: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
    }
}

#[test]
fn print_config_round_trips() {
    let dir = scratch("rt");
    let out = learner(&["train", "--env", "deep_sea:12", "--seed", "7", "--print-config"]);
    assert!(out.status.success());
    let path = dir.join("printed.toml");
    std::fs::write(&path, &out.stdout).unwrap();
    let again = learner(&["train", "--config", path.to_str().unwrap(), "--print-config"]);
    assert_eq!(String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&again.stdout));
    assert!(String::from_utf8_lossy(&out.stdout).contains("size = 12"));
}

/// `eval` and `render` print the config they would run, a file's fields
/// kept under the flag's case, and run nothing.
#[test]
fn eval_and_render_print_their_config() {
    let dir = scratch("evalcfg");
    let path = dir.join("drift.toml");
    std::fs::write(&path, "[env]\nname = \"power\"\ndrift = true\n").unwrap();
    for cmd in ["eval", "render"] {
        let out = learner(&[cmd, "--config", path.to_str().unwrap(), "--env", "power:ieee123@0.6", "--print-config"]);
        assert!(out.status.success(), "{cmd}: {}", String::from_utf8_lossy(&out.stderr));
        let toml = String::from_utf8_lossy(&out.stdout);
        for line in ["drift = true", "coverage = 0.6", "case = \"ieee123\""] {
            assert!(toml.contains(line), "{cmd}: no `{line}` in\n{toml}");
        }
        assert!(!toml.contains("success_rate"), "{cmd} ran: {toml}");
    }
}

#[test]
fn intrinsic_flag_sets_the_method_and_names_a_bad_one() {
    let threat = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs/threat.toml");
    let out = learner(&["train", "--config", threat.to_str().unwrap(), "--intrinsic", "imsm", "--print-config"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cfg: toml::Value = toml::from_str(&String::from_utf8_lossy(&out.stdout)).unwrap();
    assert_eq!(cfg["intrinsic"]["method"].as_str(), Some("imsm"));
    assert_eq!(cfg["epochs"].as_integer(), Some(4), "the file's other fields stay");
    let out = learner(&["train", "--env", "cartpole", "--intrinsic", "curiosity"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--intrinsic `curiosity`") && err.contains("rnd"), "{err}");
}

#[test]
fn example_configs_load() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../configs");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let out = learner(&["train", "--config", path.to_str().unwrap(), "--print-config"]);
            assert!(out.status.success(), "{}: {}", path.display(), String::from_utf8_lossy(&out.stderr));
            n += 1;
        }
    }
    assert!(n >= 2, "expected the example configs in {}", dir.display());
}

fn json_line(out: &Output) -> serde_json::Value {
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("stdout is one JSON object")
}

#[test]
fn eval_reports_planner_success_rates_as_json() {
    let b1 = json_line(&learner(&["eval", "--policy", "baseline1", "--episodes", "20", "--seed", "7"]));
    let rw = json_line(&learner(&["eval", "--policy", "random_walk", "--episodes", "20", "--seed", "7"]));
    assert_eq!(b1["size"], 30);
    assert_eq!(b1["episodes"], 20);
    let (b, r) = (b1["success_rate"].as_f64().unwrap(), rw["success_rate"].as_f64().unwrap());
    assert!(b > r + 0.3, "baseline 1 {b} vs random walk {r}");
    let out = learner(&["eval", "--policy", "oracle"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("baseline1, lawnmower, random_walk"));
}

#[test]
fn render_writes_a_png_of_three_panels() {
    let dir = scratch("render");
    let png = dir.join("ep.png");
    let v = json_line(&learner(&[
        "render",
        "--env",
        "threat:40",
        "--policy",
        "lawnmower",
        "--seed",
        "2",
        "--out",
        png.to_str().unwrap(),
    ]));
    assert_eq!(v["steps"], 400, "T = 0.25 · 40²");
    assert_eq!(v["localised"].as_array().unwrap().len(), 3);
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[1..4], b"PNG");
    let (w, h) =
        (u32::from_be_bytes(bytes[16..20].try_into().unwrap()), u32::from_be_bytes(bytes[20..24].try_into().unwrap()));
    // Three 40-cell panels of 10 px per cell, 16 px apart, under a 64 px
    // band of titles and above 112 px of colour scales and legend.
    assert_eq!((w, h), (3 * 400 + 4 * 16, 64 + 400 + 112));
}

#[test]
fn malformed_threat_configs_fail_with_the_file_and_field() {
    let dir = scratch("bad-threat");
    for (body, field) in [
        ("[env]\nname = \"threat\"\nalpha = -1.0\n", "env.alpha"),
        ("[env]\nname = \"threat\"\nsize = 3\nfootprint_radius = 2\n", "env.size"),
        ("[env]\nname = \"threat\"\nthreats = 0\n", "env.threats"),
        ("[env]\nname = \"threat\"\nfootprint = 2\n", "footprint"),
    ] {
        let file = dir.join("bad.toml");
        std::fs::write(&file, body).unwrap();
        for cmd in ["eval", "train"] {
            let out = learner(&[cmd, "--config", file.to_str().unwrap()]);
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "{cmd} accepted {body:?}");
            assert!(err.contains(field) && err.contains("bad.toml"), "{cmd} on {body:?}: {err}");
            assert!(!err.contains("panicked"), "{err}");
        }
    }
}

#[test]
fn grid_place_finds_the_published_minimum_pmu_counts_and_observe_checks_them() {
    let case = concat!(env!("CARGO_MANIFEST_DIR"), "/../data/matpower/case_ieee30.m");
    let line = |out: &std::process::Output, label: &str| -> String {
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        text.lines()
            .find_map(|l| l.strip_prefix(label))
            .unwrap_or_else(|| panic!("no `{label}` in {text}"))
            .trim()
            .to_string()
    };
    let out = learner(&["grid", "place", case, "--zero-injection"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(line(&out, "count:"), "7");
    let pmus = line(&out, "buses:").replace(' ', ",");
    // The placement it prints is observable with the rule and not without it.
    let ok = learner(&["grid", "observe", case, "--pmus", &pmus, "--zero-injection"]);
    assert!(ok.status.success() && line(&ok, "observable:") == "yes");
    let not = learner(&["grid", "observe", case, "--pmus", &pmus]);
    assert!(!not.status.success() && line(&not, "observable:") == "no");
    let info = learner(&["grid", "info", case]);
    assert_eq!(line(&info, "buses:"), "30");
    assert_eq!(line(&info, "topology:"), "meshed");
    let bad = learner(&["grid", "observe", case, "--pmus", "99"]);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("bus 99 is not in"));
}

#[test]
fn grid_pf_writes_one_csv_row_per_node() {
    let case = concat!(env!("CARGO_MANIFEST_DIR"), "/../data/matpower/case14.m");
    let dir = scratch("grid-pf");
    let csv = dir.join("v.csv");
    let out = learner(&["grid", "pf", case, "--voltages", csv.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && text.contains("converged: yes"), "{text}");
    let body = std::fs::read_to_string(&csv).unwrap();
    let mut lines = body.lines();
    assert_eq!(lines.next(), Some("node,vmag_pu,vang_deg"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 14);
    assert_eq!(rows[0][0], "1.1");
    // Bus 1 is the reference: its set point and angle are kept.
    assert_eq!(rows[0][1].parse::<f64>().unwrap(), 1.06);
    assert_eq!(rows[0][2].parse::<f64>().unwrap(), 0.0);
    // Bus 14 in the file: Vm 1.036, Va -16.04 (rounded published values).
    let (vm, va): (f64, f64) = (rows[13][1].parse().unwrap(), rows[13][2].parse().unwrap());
    assert!((vm - 1.036).abs() < 0.003 && (va + 16.04).abs() < 0.5, "{vm} {va}");
}
