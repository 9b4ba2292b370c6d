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
            learner: 0,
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

/// The example mutual-TLS configs with their `certs/` paths under `dir`.
fn tls_config(dir: &Path, example: &str, certs: &str, name: &str) -> std::path::PathBuf {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let text = std::fs::read_to_string(repo.join("configs/zenoh").join(example)).unwrap();
    let text = text.replace("\"certs/", &format!("\"{}/", dir.join(certs).display()));
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// Certificates from `scripts/tools/make-certs`: a CA in `dir/<sub>` and one per name.
fn make_certs(dir: &Path, sub: &str, names: &[&str]) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/tools/make-certs");
    let out = std::process::Command::new(script).arg(dir.join(sub)).args(names).output().expect("make-certs runs");
    assert!(out.status.success(), "make-certs: {}", String::from_utf8_lossy(&out.stderr));
}

/// Mutual TLS with the shipped configs: an actor whose certificate the learner's CA signed trains;
/// one with a certificate from another CA, and one with none, deliver nothing.
#[test]
fn only_actors_with_a_client_certificate_from_the_ca_deliver_over_tls() {
    let dir = scratch("tls");
    make_certs(&dir, "certs", &["learner", "actor"]);
    // A rogue CA's certificate for the same name, and the real CA to check the learner with.
    make_certs(&dir, "rogue", &["actor"]);
    std::fs::copy(dir.join("certs/ca.pem"), dir.join("rogue/ca.pem")).unwrap();
    let lcfg = tls_config(&dir, "learner-tls.json5", "certs", "learner.json5");
    let good = tls_config(&dir, "actor-tls.json5", "certs", "good.json5");
    let rogue = tls_config(&dir, "actor-tls.json5", "rogue", "rogue.json5");
    // The same config with its client certificate taken out, and mTLS off so that it dials without one.
    let text = std::fs::read_to_string(&good).unwrap();
    let cert = ["connect_private_key", "connect_certificate", "enable_mtls"];
    let bare: Vec<&str> = text.lines().filter(|l| !cert.iter().any(|c| l.contains(c))).collect();
    assert_eq!(bare.len() + 3, text.lines().count(), "the client certificate's lines");
    let bare = bare.join("\n");
    let bare_cfg = dir.join("nocert.json5");
    std::fs::write(&bare_cfg, bare).unwrap();

    let port = free_port();
    let ep = format!("tls/127.0.0.1:{port}");
    let m = dir.join("learner.jsonl");
    let (m_s, ck) = (m.to_str().unwrap().to_owned(), dir.join("ckpt").to_str().unwrap().to_owned());
    let _l = Proc::spawn(
        &dir,
        "learner",
        "learner",
        &["run", "--run", "tls", "--zenoh-config", lcfg.to_str().unwrap(), "--listen", &ep]
            .into_iter()
            .chain(["--metrics", &m_s, "--checkpoint-dir", &ck, "--total-steps", "100000000"])
            .collect::<Vec<_>>(),
    );
    let actor = |id: &str, cfg: &Path| {
        Proc::spawn(
            &dir,
            id,
            "actor",
            &["run", "--run", "tls", "--id", id, "--zenoh-config", cfg.to_str().unwrap(), "--connect", &ep],
        )
    };
    let _rogue = actor("rogue", &rogue);
    let _nocert = actor("nocert", &bare_cfg);
    let _good = actor("good", &good);
    let first = wait_update(&m, Duration::from_secs(60), "the actor with a valid certificate trains", |u| {
        accepted(u, "good") > 0
    });
    // Both intruders dialled and the learner refused their handshakes (rustls' words, logged by Zenoh).
    let refused = wait_until(Duration::from_secs(60), || {
        let log = std::fs::read_to_string(dir.join("learner.log")).unwrap_or_default();
        log.contains("UnknownIssuer") && log.contains("sent no certificates")
    });
    assert!(refused, "the learner never refused the intruders' handshakes");
    // Training goes on for a while with all three dialling.
    let later = wait_update(&m, Duration::from_secs(60), "200 more updates", |u| version(u) >= version(&first) + 200);
    for intruder in ["rogue", "nocert"] {
        assert!(
            later["received_by_actor"].get(intruder).is_none(),
            "{intruder}'s trajectories reached the learner: {later}"
        );
    }
    // The 200 updates since `first` were trained on the good actor's trajectories, the only ones
    // admitted. (Its count itself may restart: under load the learner can declare it lost for a
    // moment, and a lost actor's counts are pruned.)
    assert!(later["received_by_actor"].as_object().is_some_and(|r| r.keys().all(|k| k == "good")), "{later}");
}

/// `--spawn-actors` under the TLS config: the local actors dial `tls/127.0.0.1` with the
/// learner's own certificate, and train.
#[test]
fn a_learner_trains_its_local_actors_over_tls() {
    let dir = scratch("tls-local");
    make_certs(&dir, "certs", &["learner"]);
    let lcfg = tls_config(&dir, "learner-tls.json5", "certs", "learner.json5");
    let ep = format!("tls/127.0.0.1:{}", free_port());
    let m = dir.join("learner.jsonl");
    let (m_s, ck) = (m.to_str().unwrap().to_owned(), dir.join("ckpt").to_str().unwrap().to_owned());
    let mut l = Proc::spawn(
        &dir,
        "learner",
        "learner",
        &[
            "run",
            "--run",
            "tls-local",
            "--zenoh-config",
            lcfg.to_str().unwrap(),
            "--listen",
            &ep,
            "--spawn-actors",
            "1",
        ]
        .into_iter()
        .chain(["--max-updates", "30", "--metrics", &m_s, "--checkpoint-dir", &ck])
        .collect::<Vec<_>>(),
    );
    let status = l.wait_timeout(Duration::from_secs(120)).expect("the learner finishes its 30 updates");
    assert!(status.success(), "learner failed: {}", l.log());
    let u = last_update(&m).expect("updates were written");
    assert!(version(&u) >= 30 && accepted(&u, "actor-0") > 0, "{u}");
}
