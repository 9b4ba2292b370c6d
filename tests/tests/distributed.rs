//! The distributed actor–learner, with real processes on 127.0.0.1.
//!
//! Tests run one at a time (they measure timing-sensitive behaviour such as
//! update-loop stalls, and share two cores), each on its own port and run name.

use std::sync::Mutex;
use std::time::{Duration, Instant};

use imsm_common::agent::{ActorCritic, PolicyConfig};
use imsm_common::checkpoint;
use imsm_common::envs::EnvConfig;
use imsm_common::rl::Rollout;
use imsm_common::train::Collector;
use imsm_common::wire::{TrajectoryMsg, WeightsMsg, encode};
use imsm_tests::*;
use nix::sys::signal::Signal;
use rand::{Rng, SeedableRng};
use serde_json::Value;
use zenoh::Wait;

static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

#[test]
fn a_learner_and_an_actor_process_learn_cartpole() {
    let _g = serial();
    let dir = scratch("two");
    let port = free_port();
    let mut l = learner(&dir, "learner", "two", port, &["--target-return", "195", "--total-steps", "400000"]);
    let mut a = actor(&dir, "a0", "two", port, &["--learner-timeout", "10"]);
    let status = l.wait_timeout(Duration::from_secs(120)).expect("learner did not finish within 120 s");
    assert!(status.success(), "learner failed");
    let ups = updates(&dir.join("learner.jsonl"));
    let best = ups.iter().filter_map(|u| u["mean_return_20"].as_f64()).fold(0.0, f64::max);
    assert!(best >= 195.0, "best last-20 mean {best}");
    assert!(accepted(ups.last().unwrap(), "a0") > 0);
    // The actor notices the learner is gone and stops by itself.
    assert!(a.wait_timeout(Duration::from_secs(30)).is_some(), "actor kept running without a learner");
    assert!(a.log().contains("learner went away"));
}

#[test]
fn synchronous_mode_is_bit_reproducible() {
    let _g = serial();
    let run = |name: &str, seed: &str| -> Vec<f32> {
        let dir = scratch(name);
        let mut l = learner(
            &dir,
            "learner",
            name,
            free_port(),
            &["--spawn-actors", "2", "--sync", "--max-updates", "25", "--seed", seed],
        );
        let status = l.wait_timeout(Duration::from_secs(90)).expect("sync run did not finish");
        assert!(status.success(), "sync run failed");
        let ck = checkpoint::load(&dir.join("ckpt")).unwrap();
        assert_eq!(ck.version, 25);
        let last = last_update(&dir.join("learner.jsonl")).unwrap();
        assert_eq!(last["lag_max"], 0, "synchronous mode trains on fresh trajectories only");
        ck.blobs["policy"].values.clone()
    };
    let (a, b, c) = (run("sync-a", "11"), run("sync-b", "11"), run("sync-c", "12"));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a), bits(&b), "same seed, different weights");
    assert_ne!(bits(&a), bits(&c), "different seeds gave the same weights");
}

#[test]
fn killing_an_actor_does_not_stop_the_learner_and_a_new_one_joins() {
    let _g = serial();
    let dir = scratch("crash");
    let port = free_port();
    let m = dir.join("learner.jsonl");
    let mut l = learner(&dir, "learner", "crash", port, &["--total-steps", "100000000"]);
    let mut a0 = actor(&dir, "a0", "crash", port, &[]);
    let _a1 = actor(&dir, "a1", "crash", port, &[]);
    wait_update(&m, Duration::from_secs(30), "both actors contributing", |u| {
        u["actors_alive"] == 2 && accepted(u, "a0") > 0 && accepted(u, "a1") > 0
    });
    a0.signal(Signal::SIGKILL);
    a0.wait_timeout(Duration::from_secs(5)).expect("kill -9");
    let t = Instant::now();
    let u = wait_update(&m, Duration::from_secs(10), "membership to drop to 1", |u| u["actors_alive"] == 1);
    eprintln!("membership dropped {:?} after kill -9", t.elapsed());
    let v = version(&u);
    wait_update(&m, Duration::from_secs(10), "training to go on", |u| version(u) > v + 20);
    let _a2 = actor(&dir, "a2", "crash", port, &[]);
    wait_update(&m, Duration::from_secs(30), "the new actor to join and contribute", |u| {
        u["actors_alive"] == 2 && accepted(u, "a2") > 0
    });
    assert!(l.is_running());
    l.signal(Signal::SIGTERM);
    assert!(l.wait_timeout(Duration::from_secs(15)).expect("learner stops on SIGTERM").success());
    assert!(l.log().contains("actor lost"), "the crash was not logged as a loss");
}

#[test]
fn a_hung_actor_never_stalls_the_learner_and_catches_up_after() {
    let _g = serial();
    let dir = scratch("hung");
    let port = free_port();
    let m = dir.join("learner.jsonl");
    let _l = learner(&dir, "learner", "hung", port, &["--total-steps", "100000000"]);
    let a0 = actor(&dir, "a0", "hung", port, &[]);
    let _a1 = actor(&dir, "a1", "hung", port, &[]);
    let before = wait_update(&m, Duration::from_secs(30), "both actors contributing", |u| {
        accepted(u, "a0") > 0 && accepted(u, "a1") > 0
    });
    a0.signal(Signal::SIGSTOP);
    let stopped_at = last_update(&m).unwrap()["time_s"].as_f64().unwrap();
    std::thread::sleep(Duration::from_secs(20));
    let during: Vec<Value> = updates(&m).into_iter().filter(|u| u["time_s"].as_f64().unwrap() > stopped_at).collect();
    a0.signal(Signal::SIGCONT);
    // The update loop never paused for a second while a0 was stopped…
    let times: Vec<f64> = during.iter().map(|u| u["time_s"].as_f64().unwrap()).collect();
    assert!(times.last().unwrap() - stopped_at > 19.0, "updates stopped early: {times:?}");
    let max_gap = times.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
    assert!(max_gap < 1.0, "update loop stalled for {max_gap:.2} s");
    // …and a1 kept getting fresh weights: its trajectories stayed within the lag bound.
    let a1_gain = accepted(during.last().unwrap(), "a1") - accepted(&before, "a1");
    assert!(a1_gain > 100, "a1 contributed only {a1_gain} trajectories while a0 was stopped");
    // After SIGCONT, a0 catches up to the newest weights: its trajectories are accepted again.
    let a0_at_cont = accepted(&last_update(&m).unwrap(), "a0");
    wait_update(&m, Duration::from_secs(30), "a0 contributing again", |u| accepted(u, "a0") > a0_at_cont + 5);
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_and_actors_reconnect() {
    let _g = serial();
    let dir = scratch("resume");
    let port = free_port();
    let cfg = dir.join("run.toml");
    std::fs::write(&cfg, "total_steps = 100000000\n[distributed]\ncheckpoint_every = 10\n").unwrap();
    let cfg = cfg.to_str().unwrap();
    let mut l1 = learner(&dir, "learner1", "resume", port, &["--config", cfg]);
    let mut a0 = actor(&dir, "a0", "resume", port, &[]);
    wait_update(&dir.join("learner1.jsonl"), Duration::from_secs(30), "35 versions", |u| version(u) >= 35);
    l1.signal(Signal::SIGKILL);
    l1.wait_timeout(Duration::from_secs(5)).expect("kill -9");

    let ck = checkpoint::load(&dir.join("ckpt")).expect("a whole checkpoint after kill -9");
    assert!(ck.version >= 30 && ck.version.is_multiple_of(10), "checkpoint at version {}", ck.version);
    assert_eq!(ck.optimisers["policy"].step, ck.version, "one Adam step per version");

    let ckpt = dir.join("ckpt");
    let m2 = dir.join("learner2.jsonl");
    let ep = endpoint(port);
    let mut l2 = Proc::spawn(
        &dir,
        "learner2",
        "learner",
        &["run", "--resume", ckpt.to_str().unwrap(), "--listen", &ep, "--metrics", m2.to_str().unwrap()],
    );
    let first = wait_update(&m2, Duration::from_secs(60), "the resumed learner to train", |_| true);
    let first = updates(&m2).into_iter().next().unwrap_or(first);
    assert_eq!(version(&first), ck.version + 1, "versions continue from the checkpoint");
    wait_update(&m2, Duration::from_secs(60), "the old actor to reconnect and contribute", |u| {
        accepted(u, "a0") > 5 && version(u) > ck.version + 20
    });
    assert!(a0.is_running(), "the actor should have survived the learner restart");
    l2.signal(Signal::SIGTERM);
    assert!(l2.wait_timeout(Duration::from_secs(15)).expect("stops on SIGTERM").success());
    let ck2 = checkpoint::load(&ckpt).unwrap();
    assert!(ck2.version > ck.version + 20);
    assert_eq!(ck2.optimisers["policy"].step, ck2.version, "optimiser state continued, not restarted");
}

/// An actor outlives its learner, and a new learner of the run with another
/// config (the next trial of a sweep) trains on it: the actor asks for the new
/// config when weights of a new learner arrive, and starts over on it.
#[test]
fn an_actor_follows_a_new_learner_with_another_config() {
    let _g = serial();
    let dir = scratch("follow");
    let port = free_port();
    let run_a = dir.join("a.toml");
    std::fs::write(&run_a, "total_steps = 100000000\n").unwrap();
    let mut l1 = learner(&dir, "learner1", "follow", port, &["--config", run_a.to_str().unwrap()]);
    let mut a0 = actor(&dir, "a0", "follow", port, &[]);
    wait_update(&dir.join("learner1.jsonl"), Duration::from_secs(30), "a0 on CartPole", |u| accepted(u, "a0") > 5);
    l1.signal(Signal::SIGTERM);
    assert!(l1.wait_timeout(Duration::from_secs(15)).expect("stops on SIGTERM").success());

    // Another environment: the old config's trajectories would be refused as a mismatch.
    let second = dir.join("second");
    std::fs::create_dir_all(&second).unwrap();
    let m2 = second.join("learner2.jsonl");
    let _l2 = learner(&second, "learner2", "follow", port, &["--env", "deep_sea:6", "--total-steps", "100000000"]);
    let u = wait_update(&m2, Duration::from_secs(60), "a0 on Deep Sea", |u| accepted(u, "a0") > 5);
    assert!(a0.is_running());
    assert!(a0.log().contains("following it"), "{}", a0.log());
    assert_eq!(u["rejected_by_reason"]["mismatch"].as_u64().unwrap_or(0), 0, "{u}");
}

/// A trajectory the learner of run `run` would accept.
fn valid_trajectory(run: &str, policy_version: u64) -> TrajectoryMsg {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let agent = ActorCritic::<f32>::new(4, 2, None, &PolicyConfig::default(), &mut rng).unwrap();
    let mut c = Collector::new(&EnvConfig::Cartpole, 8, 0, 0).unwrap();
    let mut rollout = Rollout::default();
    c.collect(&agent, 32, &mut rollout).unwrap();
    TrajectoryMsg {
        run: run.into(),
        actor: "evil".into(),
        seq: 0,
        learner: 0,
        policy_version,
        env: "cartpole".into(),
        rollout,
        resume_state: None,
    }
}

#[test]
fn bad_input_is_rejected_and_counted_while_training_goes_on() {
    let _g = serial();
    let dir = scratch("bad");
    let port = free_port();
    let m = dir.join("learner.jsonl");
    let cfg = dir.join("run.toml");
    // A queue with room for the whole burst: a full one drops (and counts) what it cannot hold.
    std::fs::write(&cfg, "total_steps = 100000000\n[distributed]\nmax_message_bytes = 1000000\nqueue_capacity = 64\n")
        .unwrap();
    let _l = learner(&dir, "learner", "bad", port, &["--config", cfg.to_str().unwrap()]);
    let _a0 = actor(&dir, "a0", "bad", port, &[]);
    let start = wait_update(&m, Duration::from_secs(30), "training", |u| accepted(u, "a0") > 0);

    let good = encode(&valid_trajectory("bad", version(&start)));
    let mut wrong_version = good.clone();
    wrong_version[4] = 99;
    let mut nan = valid_trajectory("bad", version(&start));
    nan.rollout.rewards[3] = f32::NAN;
    let mut shape = valid_trajectory("bad", version(&start));
    shape.rollout.obs_dim = 2;
    shape.rollout.obs.truncate(shape.rollout.steps() * 2);
    shape.rollout.bootstrap_obs.truncate(16);
    shape.rollout.final_obs.iter_mut().for_each(|(_, o)| o.truncate(2));
    let weights = encode(&WeightsMsg { run: "bad".into(), learner: 0, version: 0, blobs: Default::default() });
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let mut payloads: Vec<(&str, Vec<u8>)> =
        (0..20).map(|_| ("bad_magic", (0..rng.random_range(8..2000)).map(|_| rng.random::<u8>()).collect())).collect();
    payloads.extend([
        ("truncated", good[..5].to_vec()),
        ("body", good[..good.len() / 2].to_vec()),
        ("version", wrong_version),
        ("invalid", encode(&nan)),
        ("shape", encode(&shape)),
        ("wrong_kind", weights),
        // Well formed, but made with weights no learner of this run sent (id 0).
        ("learner", good.clone()),
        // Over our cap but within Zenoh's slack for its own framing: counted.
        ("too_large", vec![0u8; 1_000_500]),
    ]);
    // Far over the cap: Zenoh itself refuses it (transport/link/rx/max_message_size).
    payloads.push(("transport", vec![0u8; 3_000_000]));
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let session = rt.block_on(loopback_session(&endpoint(port), &[]));
    // Give the new peer's declarations time to reach the learner.
    std::thread::sleep(Duration::from_secs(1));
    for (_, p) in &payloads {
        session.put("imsm/bad/traj/evil", p.clone()).wait().unwrap();
    }
    let u = wait_update(&m, Duration::from_secs(30), "every bad message counted", |u| {
        payloads
            .iter()
            .filter(|(reason, _)| *reason != "transport")
            .all(|(reason, _)| u["rejected_by_reason"][*reason].as_u64().unwrap_or(0) > 0)
            && u["rejected_by_reason"]["bad_magic"].as_u64().unwrap_or(0) >= 20
    });
    assert_eq!(accepted(&u, "evil"), 0);
    assert_eq!(u["rejected_by_reason"]["too_large"], 1, "the 3 MB message should never reach the learner: {u}");
    let v = version(&u);
    wait_update(&m, Duration::from_secs(10), "training to go on", |u| version(u) > v + 20);
    session.close().wait().unwrap();
}

/// Nobody restarts the actors `--spawn-actors` starts: once all of them
/// have exited the learner stops and says so, rather than wait for ever
/// (an IEEE-size trajectory Zenoh would not carry once left it so).
#[test]
fn a_learner_whose_spawned_actors_have_all_exited_stops_with_an_error_naming_them() {
    let _g = serial();
    let dir = scratch("orphaned");
    let mut l =
        learner(&dir, "learner", "orphaned", free_port(), &["--spawn-actors", "2", "--actor-bin", "/bin/false"]);
    let status = l.wait_timeout(Duration::from_secs(60)).expect("the learner kept waiting without its actors");
    assert!(!status.success());
    let log = l.log();
    assert!(
        log.contains("every actor --spawn-actors started has exited") && log.contains("actor-1: exit status: 1"),
        "{log}"
    );
}
