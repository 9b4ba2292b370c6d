//! Three hosts on one machine: network namespaces joined by veth pairs, a
//! Zenoh router (`learner router`) in one, the learner in a second and two
//! actors in a third, each connecting only to the router in client mode.
//! The actors' link is cut for 10 s and restored. And a sweep
//! (`learner experiment`) trains through the router with an actor on another
//! host that outlives each trial's learner.
//!
//! The test builds its own namespaces, uses addresses inside them only, and
//! deletes them when it ends, pass or fail. Without namespaces (not root, no
//! `ip`) it fails and says why: it never skips.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use imsm_common::checkpoint;
use imsm_tests::{Proc, accepted, bin, scratch, updates, version, wait_until, wait_update};

/// Runs `ip <args>`, returning its stderr on failure.
fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip").args(args).output().map_err(|e| format!("running `ip`: {e}"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("`ip {}`: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
    }
}

/// Namespaces this test made; deleting one deletes its veth ends too.
struct Netns(Vec<String>);

impl Netns {
    fn add(&mut self, name: &str) {
        ip(&["netns", "add", name])
            .unwrap_or_else(|e| panic!("this test needs network namespaces (root and iproute2): {e}"));
        self.0.push(name.to_string());
        ip(&["-n", name, "link", "set", "lo", "up"]).unwrap();
    }

    /// A veth pair from namespace `a` (address `addr_a`) to `b` (`addr_b`), /24.
    fn link(&self, (a, dev_a, addr_a): (&str, &str, &str), (b, dev_b, addr_b): (&str, &str, &str)) {
        ip(&["link", "add", dev_a, "netns", a, "type", "veth", "peer", "name", dev_b, "netns", b]).unwrap();
        for (ns, dev, addr) in [(a, dev_a, addr_a), (b, dev_b, addr_b)] {
            ip(&["-n", ns, "addr", "add", &format!("{addr}/24"), "dev", dev]).unwrap();
            ip(&["-n", ns, "link", "set", dev, "up"]).unwrap();
        }
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        for ns in &self.0 {
            let _ = ip(&["netns", "del", ns]);
        }
    }
}

/// `program args…` inside namespace `ns`; `ip netns exec` execs it, so the
/// pid is the program's own and killing the Proc kills it.
fn spawn_in(ns: &str, dir: &Path, name: &str, program: &Path, args: &[&str]) -> Proc {
    Proc::spawn_path(dir, name, Path::new("ip"), &in_ns(ns, program, args))
}

fn in_ns<'a>(ns: &'a str, program: &'a Path, args: &[&'a str]) -> Vec<&'a str> {
    let mut all = vec!["netns", "exec", ns, program.to_str().unwrap()];
    all.extend_from_slice(args);
    all
}

/// The probe's replies: (seconds since it started, latency in ms, or None).
fn probe_lines(log: &str) -> Vec<(f64, Option<f64>)> {
    log.lines()
        .filter_map(|l| {
            let (t, v) = l.split_once(' ')?;
            Some((t.parse().ok()?, v.parse().ok()))
        })
        .collect()
}

/// The three hosts: a router's, the learner's (`l`, reaching the
/// router at 10.213.1.1) and the actors' (`a`, reaching it at 10.213.2.1, over
/// the veth end `a_r`), with the router up. `test` keeps two tests' names apart.
struct Hosts {
    l: String,
    a: String,
    a_r: String,
    router: Proc,
    _ns: Netns,
}

fn hosts(dir: &Path, test: char) -> Hosts {
    let tag = format!("{}{test}", std::process::id() % 100_000);
    let (r, l, a) = (format!("imsm{tag}r"), format!("imsm{tag}l"), format!("imsm{tag}a"));
    let mut ns = Netns(Vec::new());
    for n in [&r, &l, &a] {
        ns.add(n);
    }
    // Addresses live only inside these namespaces' own stacks.
    let (r_l, l_r, r_a, a_r) = (format!("v{tag}rl"), format!("v{tag}lr"), format!("v{tag}ra"), format!("v{tag}ar"));
    ns.link((&r, &r_l, "10.213.1.1"), (&l, &l_r, "10.213.1.2"));
    ns.link((&r, &r_a, "10.213.2.1"), (&a, &a_r, "10.213.2.2"));
    let router = spawn_in(
        &r,
        dir,
        "router",
        &bin("learner"),
        &["router", "--listen", "tcp/10.213.1.1:7447", "--listen", "tcp/10.213.2.1:7447"],
    );
    // Clients retry until it is up; waiting keeps the logs short.
    assert!(wait_until(Duration::from_secs(20), || router.log().contains("router up")), "the router did not start");
    Hosts { l, a, a_r, router, _ns: ns }
}

#[test]
fn a_cut_link_to_the_actors_stalls_nothing_and_they_rejoin_through_the_router() {
    let dir = scratch("cluster");
    let Hosts { l, a, a_r, router, _ns, .. } = hosts(&dir, 'c');
    let learner_bin = bin("learner");
    let cfg = dir.join("run.toml");
    std::fs::write(&cfg, "total_steps = 100000000\n[distributed]\ncheckpoint_every = 5\n").unwrap();
    let (m, ck) = (dir.join("learner.jsonl"), dir.join("ckpt"));
    let client = ["--run", "clu", "--mode", "client"];
    let mut learner_args = vec!["run"];
    learner_args.extend(client);
    learner_args.extend(["--connect", "tcp/10.213.1.1:7447", "--config", cfg.to_str().unwrap()]);
    learner_args.extend(["--metrics", m.to_str().unwrap(), "--checkpoint-dir", ck.to_str().unwrap()]);
    let mut learner = spawn_in(&l, &dir, "learner", &learner_bin, &learner_args);
    let probe =
        spawn_in(&l, &dir, "probe", Path::new(env!("CARGO_BIN_EXE_zenoh-probe")), &["tcp/10.213.1.1:7447", "clu"]);
    let actors: Vec<Proc> = ["a1", "a2"]
        .iter()
        .map(|id| {
            let mut args = vec!["actor", "run"];
            args.extend(client);
            args.extend(["--connect", "tcp/10.213.2.1:7447", "--id", id, "--learner-timeout", "120"]);
            spawn_in(&a, &dir, id, &learner_bin, &args)
        })
        .collect();

    wait_update(&m, Duration::from_secs(60), "both actors training through the router", |u| {
        accepted(u, "a1") > 5 && accepted(u, "a2") > 5
    });

    // Cut the actors' side of their link for 10 s.
    ip(&["-n", &a, "link", "set", &a_r, "down"]).unwrap();
    let cut = Instant::now();
    let before = updates(&m).last().map(version).unwrap();
    let lost = wait_until(Duration::from_secs(10), || learner.log().matches("actor lost").count() >= 2);
    assert!(lost, "the learner did not declare both actors lost within 10 s of the cut");
    std::thread::sleep(Duration::from_secs(10).saturating_sub(cut.elapsed()));
    let during = updates(&m).last().map(version).unwrap();
    ip(&["-n", &a, "link", "set", &a_r, "up"]).unwrap();
    let back = Instant::now();

    // Training resumes with both actors, by themselves.
    let resumed = wait_until(Duration::from_secs(30), || updates(&m).last().is_some_and(|u| version(u) > during));
    let resume_s = back.elapsed().as_secs_f64();
    assert!(resumed, "no update within 30 s of the link's return");
    let rejoined = wait_until(Duration::from_secs(30), || learner.log().matches("actor joined").count() >= 4);
    assert!(rejoined, "the actors did not rejoin within 30 s");
    let last = updates(&m).last().cloned().unwrap();
    wait_update(&m, Duration::from_secs(30), "both actors contributing after the cut", |u| {
        accepted(u, "a1") > accepted(&last, "a1") && accepted(u, "a2") > accepted(&last, "a2")
    });

    // The learner stayed responsive: the probe beside it was answered
    // throughout, never waiting a second (as measured, see the README).
    let replies = probe_lines(&probe.log());
    let window: Vec<_> = replies.iter().filter(|(t, _)| *t > 1.0).collect();
    assert!(window.len() > 50, "too few probe queries: {}", window.len());
    let unanswered = window.iter().filter(|(_, l)| l.is_none()).count();
    let worst = window.iter().filter_map(|(_, l)| *l).fold(0.0, f64::max);
    let mut gaps = window.windows(2).map(|w| w[1].0 - w[0].0);
    let widest = gaps.by_ref().fold(0.0, f64::max);
    eprintln!(
        "cluster: {} updates before the cut, {} during it; updates resumed {resume_s:.2} s after the link's return; probe: {} queries, worst reply {worst:.1} ms, widest gap {widest:.2} s",
        before,
        during - before,
        window.len()
    );
    assert_eq!(unanswered, 0, "the learner left {unanswered} probe queries unanswered");
    assert!(widest < 1.0, "the learner stalled: {widest:.2} s between probe replies");
    assert!(resume_s < 2.0, "updates resumed only {resume_s:.2} s after the link's return");

    // Stop cleanly; the checkpoint is whole.
    learner.signal(nix::sys::signal::Signal::SIGTERM);
    let status = learner.wait_timeout(Duration::from_secs(20)).expect("learner stops on SIGTERM");
    assert!(status.success(), "learner exited with {status}");
    let ckpt = checkpoint::load(&ck).expect("the checkpoint loads");
    assert!(ckpt.version >= during, "checkpoint at version {} < {during}", ckpt.version);
    drop((actors, router));
}

/// The cluster recipe of docs/experiments.md: a sweep whose trials connect to
/// the router, and one actor on another host, started once, that trains every
/// trial, following each new learner and its config (two environments here).
/// No local actors: a trial finishes only if the remote actor trains it.
#[test]
fn a_sweep_trains_through_the_router_with_an_actor_on_another_host() {
    let dir = scratch("cluster-sweep");
    let hosts = hosts(&dir, 's');
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let config = |f: &str| repo.join("configs").join(f).display().to_string();
    let spec = dir.join("sweep.toml");
    std::fs::write(
        &spec,
        format!(
            "name = \"clu\"\nseeds = [1]\nmethods = [\"none\"]\nspawn_actors = 0\nrun = \"sweep\"\n\
             run_args = [\"--connect\", \"tcp/10.213.1.1:7447\"]\n[eval]\nepisodes = 4\nbaselines = false\n\
             [[case]]\nname = \"threat\"\nenv = \"threat:12\"\nconfig = \"{}\"\ntotal_steps = 3000\n\
             [[case]]\nname = \"case14\"\nenv = \"power:case14\"\nconfig = \"{}\"\ntotal_steps = 3000\n",
            config("threat.toml"),
            config("power.toml")
        ),
    )
    .unwrap();
    let learner_bin = bin("learner");
    let args = ["actor", "run", "--run", "sweep", "--mode", "client", "--connect", "tcp/10.213.2.1:7447"];
    let actor = spawn_in(
        &hosts.a,
        &dir,
        "remote",
        &learner_bin,
        &[&args[..], &["--id", "remote", "--learner-timeout", "120"]].concat(),
    );
    let results = dir.join("results");
    let args = ["experiment", spec.to_str().unwrap(), "--results", results.to_str().unwrap()];
    let mut sweep = Proc::spawn_tree(&dir, "experiment", Path::new("ip"), &in_ns(&hosts.l, &learner_bin, &args));
    let status = sweep.wait_timeout(Duration::from_secs(300)).expect("the sweep finishes within 5 min");
    assert!(status.success(), "learner experiment exited with {status}");

    let summary = std::fs::read_to_string(results.join("clu/summary.csv")).unwrap();
    for case in ["threat", "case14"] {
        let trial = results.join("clu").join(case).join("none/seed-1");
        assert!(trial.join("result.json").exists(), "trial {case} did not finish:\n{summary}");
        let last = updates(&trial.join("metrics.1.jsonl")).pop().expect("the trial's updates");
        assert!(accepted(&last, "remote") > 0, "{case}: nothing from the remote actor: {last}");
    }
    let log = actor.log();
    assert_eq!(log.matches("following it").count(), 1, "the actor follows the second trial's learner once:\n{log}");
    drop((actor, hosts.router));
}
