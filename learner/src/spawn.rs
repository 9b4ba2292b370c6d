//! `--spawn-actors N`: local actor processes that live and die with the learner.

use std::io::{BufRead, BufReader, IsTerminal};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;

#[derive(Debug)]
pub struct LocalActors {
    children: Vec<(String, Child)>,
}

/// How to start an actor: a program and the arguments before `run`.
#[derive(Clone, Debug)]
pub struct ActorProgram {
    pub program: PathBuf,
    pub prefix: Vec<String>,
}

impl ActorProgram {
    /// `--actor-bin`, or else this very executable in its `actor` mode, so a
    /// fresh `cargo run -p learner` needs no second binary.
    pub fn resolve(explicit: Option<&Path>) -> Result<Self> {
        match explicit {
            Some(p) => {
                anyhow::ensure!(p.exists(), "actor binary {} not found (--actor-bin)", p.display());
                Ok(Self { program: p.to_path_buf(), prefix: vec![] })
            }
            None => Ok(Self {
                program: std::env::current_exe().context("locating this executable")?,
                prefix: vec!["actor".into()],
            }),
        }
    }
}

impl LocalActors {
    /// Starts `n` actors `actor-0 … actor-{n-1}` connecting to `endpoint`.
    pub fn spawn(
        n: usize,
        prog: &ActorProgram,
        endpoint: &str,
        run: &str,
        zenoh_config: Option<&Path>,
    ) -> Result<Self> {
        let mut children = Vec::with_capacity(n);
        for i in 0..n {
            let id = format!("actor-{i}");
            let mut cmd = Command::new(&prog.program);
            cmd.args(&prog.prefix);
            // An explicit loopback listen, so a shared config file's listen port is not reused; on the
            // endpoint's protocol (tcp or tls), which a TLS-only config requires.
            let listen = format!("{}/127.0.0.1:0", endpoint.split('/').next().unwrap_or("tcp"));
            cmd.args(["run", "--run", run, "--id", &id, "--connect", endpoint, "--listen", &listen]);
            if let Some(f) = zenoh_config {
                cmd.arg("--zenoh-config").arg(f);
            }
            // On a terminal the learner draws a progress bar; the actors' log
            // lines then go through the learner, above the bar, not across it.
            let forward = std::io::stderr().is_terminal();
            if forward {
                cmd.stderr(Stdio::piped());
            }
            let mut child = cmd.spawn().with_context(|| format!("starting {}", prog.program.display()))?;
            if let Some(err) = child.stderr.take() {
                std::thread::spawn(move || {
                    for line in BufReader::new(err).split(b'\n').map_while(Result::ok) {
                        imsm_common::cli::write_stderr_line(&line);
                    }
                });
            }
            tracing::info!(actor = id, pid = child.id(), "spawned local actor");
            children.push((id, child));
        }
        Ok(Self { children })
    }

    /// Once every actor has exited (and only then), how each one ended.
    pub fn all_exited(&mut self) -> Option<String> {
        let mut ends = Vec::with_capacity(self.children.len());
        for (id, c) in &mut self.children {
            match c.try_wait() {
                Ok(Some(status)) => ends.push(format!("{id}: {status}")),
                Ok(None) | Err(_) => return None,
            }
        }
        (!ends.is_empty()).then(|| ends.join(", "))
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
