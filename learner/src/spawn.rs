//! `--spawn-actors N`: local actor processes that live and die with the learner.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;

#[derive(Debug)]
pub struct LocalActors {
    children: Vec<(String, Child)>,
}

/// The `actor` binary: `--actor-bin`, or the one next to this executable.
pub fn actor_binary(explicit: Option<&Path>) -> Result<PathBuf> {
    let path = match explicit {
        Some(p) => p.to_path_buf(),
        None => std::env::current_exe()?.with_file_name("actor"),
    };
    anyhow::ensure!(path.exists(), "actor binary {} not found (build it, or pass --actor-bin)", path.display());
    Ok(path)
}

impl LocalActors {
    /// Starts `n` actors `actor-0 … actor-{n-1}` connecting to `endpoint`.
    pub fn spawn(n: usize, bin: &Path, endpoint: &str, run: &str, zenoh_config: Option<&Path>) -> Result<Self> {
        let mut children = Vec::with_capacity(n);
        for i in 0..n {
            let id = format!("actor-{i}");
            let mut cmd = Command::new(bin);
            // An explicit loopback listen, so a shared config file's listen port is not reused.
            cmd.args(["run", "--run", run, "--id", &id, "--connect", endpoint, "--listen", "tcp/127.0.0.1:0"]);
            if let Some(f) = zenoh_config {
                cmd.arg("--zenoh-config").arg(f);
            }
            let child = cmd.spawn().with_context(|| format!("starting {}", bin.display()))?;
            tracing::info!(actor = id, pid = child.id(), "spawned local actor");
            children.push((id, child));
        }
        Ok(Self { children })
    }

    /// SIGTERM to all, then SIGKILL to any still running after `grace`.
    pub fn stop(&mut self, grace: Duration) {
        for (_, c) in &self.children {
            let _ = kill(Pid::from_raw(c.id() as i32), Signal::SIGTERM);
        }
        let deadline = Instant::now() + grace;
        for (id, c) in &mut self.children {
            while Instant::now() < deadline && matches!(c.try_wait(), Ok(None)) {
                std::thread::sleep(Duration::from_millis(20));
            }
            if matches!(c.try_wait(), Ok(None)) {
                tracing::warn!(actor = id.as_str(), "actor ignored SIGTERM; killing it");
                let _ = c.kill();
            }
            let _ = c.wait();
        }
        self.children.clear();
    }
}

impl Drop for LocalActors {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(5));
    }
}
