//! Shared helpers for the integration tests: real `learner` and `actor`
//! processes on 127.0.0.1, each test on ports of its own, every wait bounded,
//! and everything started killed when the test ends (pass or fail).

use std::fs::File;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;
use serde_json::Value;

/// A binary of the workspace, from the same target directory as this test
/// executable (scripts/ci/test builds them before running the tests).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(Path::parent).expect("target/<profile>");
    let path = dir.join(name);
    assert!(
        path.exists(),
        "{} missing: build it first (`cargo build --release --workspace --bins`, as scripts/ci/test does)",
        path.display()
    );
    path
}

/// A TCP port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).expect("bind 127.0.0.1:0").port()
}

/// A fresh scratch directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("imsm-it-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch dir");
    d
}

/// A child process that is SIGKILLed when dropped. Its stdout and stderr
/// go to `<dir>/<name>.log`, printed if the test fails.
#[derive(Debug)]
pub struct Proc {
    pub name: String,
    child: Child,
    log: PathBuf,
    /// In a process group of its own, which drop kills whole.
    group: bool,
}

impl Proc {
    pub fn spawn(dir: &Path, name: &str, bin_name: &str, args: &[&str]) -> Proc {
        Self::spawn_path(dir, name, &bin(bin_name), args)
    }

    pub fn pid(&self) -> Pid {
        Pid::from_raw(self.child.id() as i32)
    }

    pub fn signal(&self, sig: Signal) {
        kill(self.pid(), sig).expect("signal");
    }

    /// Waits for the process to exit, for at most `timeout`.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                return Some(s);
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    pub fn is_running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.group {
            let _ = nix::sys::signal::killpg(self.pid(), Signal::SIGKILL);
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        if std::thread::panicking() {
            eprintln!("----- {} log -----\n{}", self.name, self.log());
        }
    }
}

/// Polls `f` every 50 ms until it holds or `timeout` passes.
pub fn wait_until(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    f()
}

/// The whole lines of a JSONL file written by a live process.
pub fn jsonl(path: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

/// The update records of a metrics file.
pub fn updates(path: &Path) -> Vec<serde_json::Value> {
    jsonl(path).into_iter().filter(|v| v["kind"] == "update").collect()
}

/// The last update record, if any.
pub fn last_update(path: &Path) -> Option<serde_json::Value> {
    updates(path).pop()
}

/// `tcp/127.0.0.1:<port>`.
pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A Zenoh peer on loopback with scouting off, connected to `connect`, for
/// tests that talk to a learner directly. `extra` is JSON5 merged in.
pub async fn loopback_session(connect: &str, extra: &[(&str, &str)]) -> zenoh::Session {
    let mut cfg = zenoh::Config::default();
    let connect_json = format!("[\"{connect}\"]");
    let mut keys = vec![
        ("mode", "\"peer\""),
        ("listen/endpoints", "[\"tcp/127.0.0.1:0\"]"),
        ("connect/endpoints", connect_json.as_str()),
        ("scouting/multicast/enabled", "false"),
        ("scouting/gossip/enabled", "false"),
    ];
    keys.extend_from_slice(extra);
    for (k, v) in keys {
        cfg.insert_json5(k, v).unwrap_or_else(|e| panic!("{k}: {e}"));
    }
    zenoh::open(cfg).await.expect("open zenoh session")
}

/// The id of run `run`'s learner, from its newest weights, as any client
/// reads it: a trajectory must carry it to be taken.
pub fn learner_id(session: &zenoh::Session, run: &str) -> u64 {
    use zenoh::Wait;
    let key = format!("imsm/{run}/weights/latest");
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        let replies = session.get(&key).timeout(Duration::from_secs(1)).wait().expect("query");
        while let Ok(r) = replies.recv() {
            let Ok(s) = r.result() else { continue };
            let bytes = s.payload().to_bytes();
            if let Ok(w) = imsm_common::wire::decode::<imsm_common::wire::WeightsMsg>(&bytes, usize::MAX) {
                return w.learner;
            }
        }
    }
    panic!("no weights on {key} in 10 s")
}

/// A synchronous learner run with one spawned actor: writes `config` to
/// `<dir>/run.toml`, runs `updates` versions, and waits up to 90 s for it to
/// finish successfully. Returns the metrics file and the checkpoint dir.
pub fn sync_run_with_one_actor(dir: &Path, run: &str, config: &str, updates: u64) -> (PathBuf, PathBuf) {
    let cfg = dir.join("run.toml");
    std::fs::write(&cfg, config).expect("config file");
    let (m, ck) = (dir.join("learner.jsonl"), dir.join("ckpt"));
    let (ep, n) = (endpoint(free_port()), updates.to_string());
    let (cfg_s, m_s, ck_s) = (cfg.to_str().unwrap(), m.to_str().unwrap(), ck.to_str().unwrap());
    let mut l = Proc::spawn(
        dir,
        "learner",
        "learner",
        &[
            "run",
            "--run",
            run,
            "--listen",
            &ep,
            "--config",
            cfg_s,
            "--spawn-actors",
            "1",
            "--sync",
            "--max-updates",
            &n,
            "--metrics",
            m_s,
            "--checkpoint-dir",
            ck_s,
        ],
    );
    let status = l.wait_timeout(Duration::from_secs(90)).expect("learner did not finish within 90 s");
    assert!(status.success(), "learner failed");
    (m, ck)
}

/// Trajectories of `actor` trained on, as of update record `u`.
pub fn accepted(u: &Value, actor: &str) -> u64 {
    u["accepted_by_actor"][actor].as_u64().unwrap_or(0)
}

pub fn version(u: &Value) -> u64 {
    u["version"].as_u64().unwrap()
}

pub fn learner(dir: &Path, name: &str, run: &str, port: u16, extra: &[&str]) -> Proc {
    let (m, d) = (dir.join(format!("{name}.jsonl")), dir.join("ckpt"));
    let mut args = vec!["run", "--run", run, "--listen"];
    let ep = endpoint(port);
    args.push(&ep);
    let (m, d) = (m.to_str().unwrap().to_string(), d.to_str().unwrap().to_string());
    args.extend(["--metrics", &m, "--checkpoint-dir", &d, "--log-every", "100"]);
    args.extend_from_slice(extra);
    Proc::spawn(dir, name, "learner", &args)
}

pub fn actor(dir: &Path, id: &str, run: &str, port: u16, extra: &[&str]) -> Proc {
    let ep = endpoint(port);
    let mut args = vec!["run", "--run", run, "--id", id, "--connect", &ep];
    if !extra.contains(&"--learner-timeout") {
        args.extend(["--learner-timeout", "60"]);
    }
    args.extend_from_slice(extra);
    Proc::spawn(dir, id, "actor", &args)
}

/// Waits for an update record satisfying `f`; returns it.
pub fn wait_update(metrics: &Path, timeout: Duration, what: &str, f: impl Fn(&Value) -> bool) -> Value {
    let mut found = None;
    let ok = wait_until(timeout, || {
        found = updates(metrics).into_iter().rev().find(|u| f(u));
        found.is_some()
    });
    assert!(ok, "timed out after {timeout:?} waiting for: {what}; last update: {:?}", last_update(metrics));
    found.unwrap()
}

impl Proc {
    /// Like [`Proc::spawn`], for a program at an explicit path.
    pub fn spawn_path(dir: &Path, name: &str, program: &Path, args: &[&str]) -> Proc {
        Self::start(dir, name, program, args, false)
    }

    /// Like [`Proc::spawn_path`], for a process that starts processes of its
    /// own (`learner experiment` its trials): drop kills them too, so a failed
    /// test leaves none behind.
    pub fn spawn_tree(dir: &Path, name: &str, program: &Path, args: &[&str]) -> Proc {
        Self::start(dir, name, program, args, true)
    }

    fn start(dir: &Path, name: &str, program: &Path, args: &[&str], group: bool) -> Proc {
        use std::os::unix::process::CommandExt;
        let log = dir.join(format!("{name}.log"));
        let out = File::create(&log).expect("log file");
        let mut cmd = Command::new(program);
        cmd.args(args).env("RUST_LOG", "info,zenoh=warn").stdout(out.try_clone().expect("log file")).stderr(out);
        if group {
            cmd.process_group(0);
        }
        let child = cmd.spawn().expect("spawn");
        Proc { name: name.into(), child, log, group }
    }

    /// Resident memory in bytes, from /proc.
    pub fn rss_bytes(&self) -> u64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap_or_default();
        status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
            .map_or(0, |kb| kb * 1024)
    }
}
