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
