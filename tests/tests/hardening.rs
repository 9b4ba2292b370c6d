//! Hardening: the learner's binary alone runs a distributed run; extreme
//! values, spoofed ids and floods neither poison nor grow the learner; a
//! distributed run is one MDP; a synchronous run resumes bit for bit.
//!
//! Real processes on 127.0.0.1, one test at a time (they share two cores).

use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use imsm_common::agent::{ActorCritic, PolicyConfig};
use imsm_common::checkpoint::{self, Checkpoint};
use imsm_common::envs::EnvConfig;
use imsm_common::rl::{EntropyFloor, Rollout};
use imsm_common::train::Collector;
use imsm_common::wire::{TrajectoryMsg, encode};
use imsm_tests::*;
use nix::sys::signal::Signal;
use rand::{Rng, SeedableRng};
use zenoh::Wait;

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap()
}

/// A CartPole trajectory from actor `actor` of run `run`.
fn trajectory(run: &str, actor: &str, seq: u64, policy_version: u64) -> TrajectoryMsg {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let agent = ActorCritic::<f32>::new(4, 2, None, &PolicyConfig::default(), &mut rng).unwrap();
    let mut c = Collector::new(&EnvConfig::Cartpole, 8, 0, seq).unwrap();
    let mut rollout = Rollout::default();
    c.collect(&agent, 32, &mut rollout).unwrap();
    TrajectoryMsg {
        run: run.into(),
        actor: actor.into(),
        seq,
        learner: 0,
        policy_version,
        env: "cartpole".into(),
        rollout,
        resume_state: None,
    }
}

fn all_finite(ck: &Checkpoint) -> bool {
    ck.blobs.values().all(|b| b.values.iter().all(|v| v.is_finite()))
}

#[test]
fn spawn_actors_needs_no_actor_binary() {
    let _g = serial();
    let dir = scratch("solo");
    // The learner binary alone, as `cargo run -p learner` leaves it.
    let alone = dir.join("bin");
    std::fs::create_dir_all(&alone).unwrap();
    let exe = alone.join("learner");
    std::fs::copy(bin("learner"), &exe).unwrap();
    let (ck, ep) = (dir.join("ckpt"), endpoint(free_port()));
    let mut l = Proc::spawn_path(
        &dir,
        "learner",
        &exe,
        &["run", "--run", "solo", "--listen", &ep, "--spawn-actors", "1", "--sync", "--max-updates", "5"]
            .into_iter()
            .chain(["--checkpoint-dir", ck.to_str().unwrap()])
            .collect::<Vec<_>>(),
    );
    let status = l.wait_timeout(Duration::from_secs(90)).expect("learner did not finish within 90 s");
    assert!(status.success(), "learner failed");
    assert_eq!(checkpoint::load(&ck).unwrap().version, 5);
}

/// Runs `updates` synchronous versions with two spawned actors, from
/// scratch (`config`) or resuming `ck`; returns the checkpoint.
fn sync_run(dir: &Path, name: &str, config: Option<&Path>, ck: &Path, updates: u64, resume: bool) -> Checkpoint {
    let (ep, n) = (endpoint(free_port()), updates.to_string());
    let mut args = vec!["run", "--run", name, "--listen", &ep, "--max-updates", &n];
    args.extend(["--checkpoint-dir", ck.to_str().unwrap()]);
    if resume {
        args.extend(["--resume", ck.to_str().unwrap()]);
    } else {
        args.extend(["--spawn-actors", "2", "--sync", "--config", config.unwrap().to_str().unwrap()]);
    }
    if resume {
        args.extend(["--spawn-actors", "2"]);
    }
    let mut l = Proc::spawn(dir, name, "learner", &args);
    let status = l.wait_timeout(Duration::from_secs(120)).expect("sync run did not finish");
    assert!(status.success(), "sync run {name} failed");
    checkpoint::load(ck).unwrap()
}

fn bits(ck: &Checkpoint) -> Vec<(String, Vec<u32>)> {
    ck.blobs.iter().map(|(k, b)| (k.clone(), b.values.iter().map(|v| v.to_bits()).collect())).collect()
}

#[test]
fn a_synchronous_run_resumed_at_20_ends_bit_identical_to_an_uninterrupted_one() {
    let _g = serial();
    for (method, config) in [
        ("none", "seed = 3\n"),
        // With the learning rate annealed, whose schedule must resume too, and
        // an entropy floor above ln 4, so that its weight moves at every step.
        (
            "imsm",
            "seed = 3\ntotal_steps = 50000\nanneal_lr = true\n[loss]\nent_floor = 2.0\n\
             [env]\nname = \"threat\"\nsize = 12\nthreats = 2\n[intrinsic]\nmethod = \"imsm\"\n",
        ),
    ] {
        let dir = scratch(&format!("exact-{method}"));
        let cfg = dir.join("run.toml");
        std::fs::write(&cfg, config).unwrap();
        let straight = sync_run(&dir, "straight", Some(&cfg), &dir.join("a"), 40, false);
        let first = sync_run(&dir, "halves", Some(&cfg), &dir.join("b"), 20, false);
        assert_eq!(first.version, 20);
        assert!(first.states.keys().any(|k| k.starts_with("actor/")), "no actor states: {:?}", first.states.keys());
        let resumed = sync_run(&dir, "halves", None, &dir.join("b"), 20, true);
        assert_eq!((straight.version, resumed.version), (40, 40));
        assert_eq!(straight.optimisers["policy"].step, resumed.optimisers["policy"].step);
        assert!(
            bits(&straight) == bits(&resumed),
            "{method}: the resumed run's weights differ from the uninterrupted run's"
        );
        assert_eq!(straight.states, resumed.states, "{method}: learner-side state differs");
        if method == "imsm" {
            let floor: EntropyFloor = imsm_common::env::restore(&resumed.states["entropy_floor"]).unwrap();
            assert!(floor.weight > 0.0, "the floor's weight never moved: {floor:?}");
            // The last update (version 40) ran after 39 batches of 2 × 8 × 32 steps.
            let want = 1e-3 * (1.0 - 39.0 * 512.0 / 50000.0);
            for ck in [&straight, &resumed] {
                let lr = ck.optimisers["policy"].config.lr;
                assert!((lr - want).abs() < 1e-12, "the annealed learning rate is {lr}, want {want}");
            }
        }
    }
}

#[test]
fn resume_refuses_flags_it_cannot_honour_and_applies_the_rest() {
    let _g = serial();
    let dir = scratch("resume-flags");
    let cfg = dir.join("run.toml");
    std::fs::write(&cfg, "seed = 2\n").unwrap();
    let ck = dir.join("ck");
    sync_run(&dir, "flags", Some(&cfg), &ck, 3, false);
    for (flags, field) in [(vec!["--env", "deep_sea:5"], "env"), (vec!["--seed", "9"], "seed")] {
        let mut args = vec!["run", "--resume", ck.to_str().unwrap(), "--max-updates", "1"];
        args.extend(flags);
        let out = std::process::Command::new(bin("learner")).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(&format!("`{field}`")), "{field}: {err}");
    }
    // --lr takes effect: the effective config says so.
    let out = std::process::Command::new(bin("learner"))
        .args(["run", "--resume", ck.to_str().unwrap(), "--lr", "0.0123", "--print-config"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stdout).contains("lr = 0.0123"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn extreme_values_are_rejected_or_skipped_and_the_weights_stay_finite() {
    let _g = serial();
    for (name, bounds) in [("extreme", ""), ("extreme-unbounded", "max_abs_obs = 1e38\nmax_abs_reward = 1e38\n")] {
        let dir = scratch(name);
        let port = free_port();
        let m = dir.join("learner.jsonl");
        let cfg = dir.join("run.toml");
        // A large max_lag: this learner updates so fast that the peer's
        // trajectories would otherwise arrive stale and never reach the update.
        std::fs::write(
            &cfg,
            format!("total_steps = 100000000\n[distributed]\ncheckpoint_every = 10\nmax_lag = 1000000000\n{bounds}"),
        )
        .unwrap();
        let mut l = learner(&dir, "learner", name, port, &["--config", cfg.to_str().unwrap()]);
        let _a0 = actor(&dir, "a0", name, port, &[]);
        wait_update(&m, Duration::from_secs(30), "training", |u| accepted(u, "a0") > 0);
        let rt = runtime();
        let session = rt.block_on(loopback_session(&endpoint(port), &[]));
        std::thread::sleep(Duration::from_secs(1));
        let key = format!("imsm/{name}/traj/evil");
        let id = learner_id(&session, name);
        for seq in 0..10 {
            let mut t = trajectory(name, "evil", seq, version(&last_update(&m).unwrap()));
            t.learner = id;
            if seq < 5 {
                t.rollout.obs.iter_mut().for_each(|v| *v = 1e30);
            } else {
                t.rollout.rewards.iter_mut().for_each(|v| *v = 1e30);
            }
            session.put(&key, encode(&t)).wait().unwrap();
        }
        let u = if bounds.is_empty() {
            // Bounded (the default): rejected as `magnitude` before training.
            wait_update(&m, Duration::from_secs(30), "10 magnitude rejections", |u| {
                u["rejected_by_reason"]["magnitude"].as_u64().unwrap_or(0) >= 10
            })
        } else {
            // Bounds lifted: they reach the update, which is skipped and counted.
            wait_update(&m, Duration::from_secs(30), "skipped updates", |u| u["skipped_updates"].as_u64().unwrap() >= 1)
        };
        assert!(l.log().contains("update skipped") || bounds.is_empty(), "no warning for skipped updates");
        let v = version(&u);
        wait_update(&m, Duration::from_secs(30), "training to go on", |u| version(u) > v + 20 && accepted(u, "a0") > 0);
        assert!(u["loss"].as_f64().is_some_and(f64::is_finite) || !bounds.is_empty());
        l.signal(Signal::SIGTERM);
        assert!(l.wait_timeout(Duration::from_secs(15)).expect("stops").success());
        let ck = checkpoint::load(&dir.join("ckpt")).unwrap();
        assert!(all_finite(&ck), "{name}: a non-finite weight reached the checkpoint");
        session.close().wait().unwrap();
    }
}

#[test]
fn imsm_solves_deep_sea_20_through_the_learner_and_two_actors() {
    let _g = serial();
    let dir = scratch("deep-sea-dist");
    let cfg = dir.join("run.toml");
    // Two actors of 4 environments: the single-process batch of 8.
    std::fs::write(
        &cfg,
        "seed = 2\nnum_envs = 4\ntotal_steps = 204800\n[env]\nname = \"deep_sea\"\nsize = 20\n[intrinsic]\nmethod = \"imsm\"\n",
    )
    .unwrap();
    let m = dir.join("learner.jsonl");
    let mut l = Proc::spawn(
        &dir,
        "learner",
        "learner",
        &[
            "run",
            "--run",
            "dsea",
            "--listen",
            &endpoint(free_port()),
            "--config",
            cfg.to_str().unwrap(),
            "--spawn-actors",
            "2",
            // Synchronous, so the run is the same bits every time. An
            // asynchronous run is a new draw each time, and one failed in CI
            // while another build loaded the machine.
            "--sync",
            "--metrics",
            m.to_str().unwrap(),
            "--checkpoint-dir",
            dir.join("ckpt").to_str().unwrap(),
        ],
    );
    let status = l.wait_timeout(Duration::from_secs(600)).expect("run did not finish within 600 s");
    assert!(status.success());
    let episodes: Vec<bool> = jsonl(&m)
        .into_iter()
        .filter(|r| r["kind"] == "episode")
        .take(10_000)
        .map(|r| r["success"].as_bool().unwrap())
        .collect();
    assert!(episodes.len() >= 9_900, "{} episodes", episodes.len());
    let good = episodes.iter().filter(|s| **s).count() as f64 / episodes.len() as f64;
    // bsuite's criterion. Measured in this set-up: 0.745 for seed 2, and of
    // seeds 1-6, 2 and 4-6 solve while 1 and 3 do not (IMSM solves 14 of
    // seeds 1-20 in one process, README).
    assert!(good >= 0.1, "IMSM through two actors: {good} good episodes");
}

#[test]
fn a_flood_of_spoofed_and_malformed_messages_leaves_the_learner_flat() {
    let _g = serial();
    let dir = scratch("flood");
    let port = free_port();
    let m = dir.join("learner.jsonl");
    let cfg = dir.join("run.toml");
    std::fs::write(&cfg, "total_steps = 100000000\n[distributed]\nmax_tracked_actors = 256\n").unwrap();
    let l = learner(&dir, "learner", "flood", port, &["--config", cfg.to_str().unwrap()]);
    let _a0 = actor(&dir, "a0", "flood", port, &[]);
    wait_update(&m, Duration::from_secs(30), "training", |u| accepted(u, "a0") > 10);
    std::thread::sleep(Duration::from_secs(2));
    let rss0 = l.rss_bytes();
    let rt = runtime();
    let session = rt.block_on(loopback_session(&endpoint(port), &[]));
    std::thread::sleep(Duration::from_secs(1));
    let mut small = trajectory("flood", "x", 0, 0);
    small.rollout.num_envs = 1;
    small.rollout.len = 1;
    let d = small.rollout.obs_dim;
    small.rollout.actions.truncate(1);
    small.rollout.obs.truncate(d);
    small.rollout.bootstrap_obs.truncate(d);
    for v in [&mut small.rollout.rewards, &mut small.rollout.intrinsic, &mut small.rollout.behaviour_logp] {
        v.truncate(1);
    }
    small.rollout.terminated.truncate(1);
    small.rollout.truncated = vec![false];
    small.rollout.final_obs.clear();
    small.rollout.episodes.clear();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let t0 = Instant::now();
    for k in 0..100_000u64 {
        let id = format!("id-{}", k % 50_000);
        let key = format!("imsm/flood/traj/{id}");
        let payload = match k % 3 {
            // Well-formed under an invented id: tracked, but bounded by the cap.
            0 => {
                let mut t = small.clone();
                t.actor = id.clone();
                t.seq = k;
                encode(&t)
            }
            // Spoofed: claims to be a0 on another key.
            1 => {
                let mut t = small.clone();
                t.actor = "a0".into();
                t.seq = 1 << 40;
                encode(&t)
            }
            _ => (0..rng.random_range(1..64)).map(|_| rng.random::<u8>()).collect(),
        };
        session.put(&key, payload).wait().unwrap();
    }
    eprintln!("flood sent in {:?}", t0.elapsed());
    let u = wait_update(&m, Duration::from_secs(60), "the flood counted", |u| {
        u["rejected_by_reason"]["identity"].as_u64().unwrap_or(0)
            + u["rejected_by_reason"]["queue_full"].as_u64().unwrap_or(0)
            > 1000
    });
    let v = version(&u);
    let after = wait_update(&m, Duration::from_secs(30), "training to go on", |u| version(u) > v + 20);
    let rss1 = l.rss_bytes();
    eprintln!("learner RSS {} MB -> {} MB; last update {after}", rss0 >> 20, rss1 >> 20);
    assert!(rss1 < rss0 + (50 << 20), "RSS grew from {rss0} to {rss1} bytes");
    assert!(after["tracked_actors"].as_u64().unwrap() <= 256, "{after}");
    let live: Vec<&String> = after["received_by_actor"].as_object().unwrap().keys().collect();
    assert_eq!(live, vec!["a0"], "the metrics carry per-actor maps for live actors only");
    assert!(accepted(&after, "a0") > accepted(&u, "a0"), "a0 stopped contributing");
    session.close().wait().unwrap();
}

#[test]
fn with_the_queue_full_eight_actors_never_block_a_joining_one() {
    let _g = serial();
    let dir = scratch("eight");
    let port = free_port();
    let m = dir.join("learner.jsonl");
    let cfg = dir.join("run.toml");
    // A learner made slow on purpose: large batches through a wide network.
    std::fs::write(
        &cfg,
        "total_steps = 1000000000\nnum_envs = 32\nrollout_len = 64\n[policy]\nhidden = [512, 512]\n[distributed]\nqueue_capacity = 2\nmax_in_flight = 4\n",
    )
    .unwrap();
    let l = learner(&dir, "learner", "eight", port, &["--config", cfg.to_str().unwrap()]);
    let _actors: Vec<Proc> = (0..8).map(|i| actor(&dir, &format!("a{i}"), "eight", port, &[])).collect();
    wait_update(&m, Duration::from_secs(60), "the queue overflowing", |u| {
        u["rejected_by_reason"]["queue_full"].as_u64().unwrap_or(0) > 20 && u["actors_alive"] == 8
    });
    let rss0 = l.rss_bytes();
    // While it overflows, the config and the weights are served promptly…
    let rt = runtime();
    let session = rt.block_on(loopback_session(&endpoint(port), &[]));
    std::thread::sleep(Duration::from_secs(1));
    for key in ["imsm/eight/config", "imsm/eight/weights/latest"] {
        let t = Instant::now();
        let replies = session.get(key).timeout(Duration::from_secs(5)).wait().unwrap();
        let got = replies.recv().ok().and_then(|r| r.result().ok().map(|s| s.payload().len()));
        eprintln!("{key}: {got:?} bytes after {:?}", t.elapsed());
        assert!(
            got.is_some_and(|n| n > 0) && t.elapsed() < Duration::from_secs(2),
            "{key}: {got:?} after {:?}",
            t.elapsed()
        );
    }
    // …and a ninth actor joins (it declares its token only once it has both).
    let t = Instant::now();
    let _late = actor(&dir, "late", "eight", port, &[]);
    let joined = wait_until(Duration::from_secs(20), || {
        l.log().lines().any(|x| x.contains("actor joined") && x.contains("late"))
    });
    eprintln!("the late actor joined after {:?}", t.elapsed());
    assert!(joined, "the late actor never joined");
    assert!(t.elapsed() < Duration::from_secs(2), "joining took {:?} with the queue full", t.elapsed());
    wait_update(&m, Duration::from_secs(30), "the late actor contributing", |u| accepted(u, "late") > 0);
    let rss1 = l.rss_bytes();
    eprintln!("learner RSS {} MB -> {} MB with the queue full", rss0 >> 20, rss1 >> 20);
    assert!(rss1 < rss0 + (100 << 20), "RSS grew from {rss0} to {rss1} bytes");
    session.close().wait().unwrap();
}
