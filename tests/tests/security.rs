//! User/password authentication: a peer with wrong credentials gets no
//! answers and nothing it publishes reaches the learner. (In peer mode its
//! session still opens, so the test checks what is delivered.)

use std::path::Path;
use std::time::Duration;

use imsm_common::agent::{ActorCritic, PolicyConfig};
use imsm_common::envs::EnvConfig;
use imsm_common::rl::Rollout;
use imsm_common::train::Collector;
use imsm_common::wire::{TrajectoryMsg, encode};
use imsm_tests::*;
use rand::SeedableRng;
use zenoh::Wait;

fn config(path: &Path, listen: Option<u16>, user: &str, password: &str, dictionary: Option<&Path>) {
    let listen = listen.map(|p| format!("listen: {{ endpoints: [\"tcp/127.0.0.1:{p}\"] }},")).unwrap_or_default();
    let dict = dictionary.map(|d| format!(", dictionary_file: \"{}\"", d.display())).unwrap_or_default();
    let text = format!(
        "{{ mode: \"peer\", {listen} scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
           transport: {{ auth: {{ usrpwd: {{ user: \"{user}\", password: \"{password}\"{dict} }} }} }} }}"
    );
    std::fs::write(path, text).unwrap();
}

#[test]
fn wrong_credentials_deliver_nothing() {
    let dir = scratch("auth");
    let port = free_port();
    let creds = dir.join("credentials.txt");
    std::fs::write(&creds, "actor:actor-secret\n").unwrap();
    let (lcfg, acfg) = (dir.join("learner.json5"), dir.join("actor.json5"));
    config(&lcfg, Some(port), "learner", "learner-secret", Some(&creds));
    config(&acfg, None, "actor", "actor-secret", None);
    let m = dir.join("learner.jsonl");
    let ep = endpoint(port);
    let _l = Proc::spawn(
        &dir,
        "learner",
        "learner",
        &[
            "run",
            "--run",
            "auth",
            "--zenoh-config",
            lcfg.to_str().unwrap(),
            "--metrics",
            m.to_str().unwrap(),
            "--checkpoint-dir",
            dir.join("ckpt").to_str().unwrap(),
            "--total-steps",
            "100000000",
        ],
    );
    let _good = Proc::spawn(
        &dir,
        "good",
        "actor",
        &[
            "run",
            "--run",
            "auth",
            "--id",
            "good",
            "--zenoh-config",
            acfg.to_str().unwrap(),
            "--listen",
            "tcp/127.0.0.1:0",
            "--connect",
            &ep,
        ],
    );
    assert!(
        wait_until(Duration::from_secs(30), || last_update(&m)
            .is_some_and(|u| u["accepted_by_actor"]["good"].as_u64().unwrap_or(0) > 0)),
        "the actor with the right password never contributed"
    );

    // An intruder with the right user name and a wrong password.
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let evil = rt.block_on(loopback_session(
        &ep,
        &[("transport/auth/usrpwd/user", "\"actor\""), ("transport/auth/usrpwd/password", "\"guess\"")],
    ));
    std::thread::sleep(Duration::from_secs(1));
    let replies = evil.get("imsm/auth/config").timeout(Duration::from_secs(2)).wait().unwrap();
    let answered = std::iter::from_fn(|| replies.recv().ok()).filter(|r| r.result().is_ok()).count();
    assert_eq!(answered, 0, "the learner answered a peer with wrong credentials");

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let agent = ActorCritic::<f32>::new(4, 2, None, &PolicyConfig::default(), &mut rng).unwrap();
    let mut collector = Collector::new(&EnvConfig::Cartpole, 8, 0, 0).unwrap();
    let mut rollout = Rollout::default();
    collector.collect(&agent, 32, &mut rollout).unwrap();
    let version = last_update(&m).unwrap()["version"].as_u64().unwrap();
    for seq in 0..50 {
        let msg = TrajectoryMsg {
            run: "auth".into(),
            actor: "evil".into(),
            seq,
            policy_version: version,
            env: "cartpole".into(),
            rollout: rollout.clone(),
            resume_state: None,
        };
        evil.put("imsm/auth/traj/evil", encode(&msg)).wait().unwrap();
    }
    std::thread::sleep(Duration::from_secs(3));
    let u = last_update(&m).unwrap();
    assert!(u["accepted_by_actor"].get("evil").is_none(), "a trajectory from the intruder was trained on: {u}");
    assert!(u["received_by_actor"].get("evil").is_none(), "the intruder's messages reached the learner: {u}");
    assert!(u["received_by_actor"]["good"].as_u64().unwrap() > 0);
    assert!(u["version"].as_u64().unwrap() > version, "training stopped");
    evil.close().wait().unwrap();
}
