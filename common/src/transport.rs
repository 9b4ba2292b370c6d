//! Zenoh configuration and the key expressions of a run.
//!
//! The default is a peer on loopback with multicast and gossip scouting
//! off: nothing is announced or discovered beyond the endpoints named on the
//! command line. A full Zenoh JSON5 file replaces the defaults, e.g. for a
//! router, TLS or user/password authentication (see README).

use std::path::PathBuf;

use crate::{Error, Result};

pub const DEFAULT_LEARNER_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// Where a process listens and what it connects to.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Endpoints {
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// A complete Zenoh config (JSON5); `listen`/`connect` still override its endpoints.
    pub config_file: Option<PathBuf>,
    /// `peer` (the default), `client` or `router`. Behind a Zenoh router,
    /// processes must be clients: peers connected to a router exchange nothing.
    pub mode: Option<String>,
}

fn transport_err(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Transport(format!("{what}: {e}"))
}

/// Builds the Zenoh config for `ep`.
pub fn zenoh_config(ep: &Endpoints) -> Result<zenoh::Config> {
    let mut cfg = match &ep.config_file {
        Some(path) => {
            zenoh::Config::from_file(path).map_err(|e| transport_err(&format!("zenoh config {}", path.display()), e))?
        }
        None => {
            let mut c = zenoh::Config::default();
            for (key, value) in [
                ("mode", r#""peer""#),
                ("scouting/multicast/enabled", "false"),
                ("scouting/gossip/enabled", "false"),
                // A hung peer is declared dead after 3 s instead of 10.
                ("transport/link/tx/lease", "3000"),
                // Measured: a Block put parked on one hung peer's full link
                // delays the whole session (acks, query replies, and in a
                // router everything it forwards from that sender) until Zenoh
                // closes that link, 5 s by default. Closing it after 250 ms
                // keeps delivery lossless for everyone else; the hung peer
                // reconnects and pulls the newest weights when it wakes.
                ("transport/link/tx/queue/congestion_control/block/wait_before_close", "250000"),
                // Reconnect quickly after the other side restarts.
                ("connect/retry", "{ period_init_ms: 100, period_max_ms: 1000, period_increase_factor: 2 }"),
            ] {
                c.insert_json5(key, value).map_err(|e| transport_err(key, e))?;
            }
            c
        }
    };
    if let Some(mode) = &ep.mode {
        if !["peer", "client", "router"].contains(&mode.as_str()) {
            return Err(Error::config("--mode", format!("`{mode}` is not one of peer, client, router")));
        }
        cfg.insert_json5("mode", &format!("\"{mode}\"")).map_err(|e| transport_err("--mode", e))?;
        if mode == "client" && ep.config_file.is_none() {
            // A client gives up at once if its router is not up yet; in a
            // cluster the start order should not matter, so it keeps trying
            // (and warns on each attempt).
            cfg.insert_json5("connect/timeout_ms", "-1").map_err(|e| transport_err("connect/timeout_ms", e))?;
        }
    }
    let list = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
    if !ep.listen.is_empty() {
        cfg.insert_json5("listen/endpoints", &list(&ep.listen)).map_err(|e| transport_err("--listen", e))?;
    }
    if !ep.connect.is_empty() {
        cfg.insert_json5("connect/endpoints", &list(&ep.connect)).map_err(|e| transport_err("--connect", e))?;
    }
    Ok(cfg)
}

/// The Zenoh flags both binaries take.
#[cfg(feature = "cli")]
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ZenohArgs {
    /// Endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447.
    #[arg(long = "listen")]
    pub listen: Vec<String>,
    /// Endpoint to connect to (repeatable), e.g. tcp/learner-host:7447.
    #[arg(long = "connect")]
    pub connect: Vec<String>,
    /// A full Zenoh config file (JSON5): router mode, TLS, user/password, ...
    #[arg(long = "zenoh-config")]
    pub zenoh_config: Option<PathBuf>,
    /// Zenoh mode: `peer` (default) or `client`, which is what a process
    /// behind a Zenoh router must be.
    #[arg(long = "mode")]
    pub mode: Option<String>,
}

#[cfg(feature = "cli")]
impl ZenohArgs {
    /// These flags as [`Endpoints`], with `default_listen` when none was given.
    pub fn endpoints(&self, default_listen: &[&str]) -> Endpoints {
        // A client only connects: the default listen endpoint is for peers.
        let client = self.mode.as_deref() == Some("client");
        let listen = if self.listen.is_empty() && self.zenoh_config.is_none() && !client {
            default_listen.iter().map(|s| s.to_string()).collect()
        } else {
            self.listen.clone()
        };
        Endpoints {
            listen,
            connect: self.connect.clone(),
            config_file: self.zenoh_config.clone(),
            mode: self.mode.clone(),
        }
    }
}

/// Makes Zenoh itself refuse messages over `max_bytes` (plus room for its
/// own framing): without this its defragmentation buffer accepts up to
/// 1 GiB before our size check ever sees the message.
pub fn limit_message_size(cfg: &mut zenoh::Config, max_bytes: usize) -> Result<()> {
    let limit = max_bytes.saturating_add(64 << 10);
    cfg.insert_json5("transport/link/rx/max_message_size", &limit.to_string())
        .map_err(|e| transport_err("transport/link/rx/max_message_size", e))
}

/// Opens a Zenoh session.
pub async fn open(ep: &Endpoints) -> Result<zenoh::Session> {
    zenoh::open(zenoh_config(ep)?).await.map_err(|e| transport_err("opening session", e))
}

/// A seed for an actor, fixed by the run seed and the actor's id.
pub fn actor_seed(run_seed: u64, actor: &str) -> u64 {
    actor.bytes().fold(run_seed ^ 0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// Key expressions of one run, all under `imsm/<run>/`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Keys {
    prefix: String,
}

impl Keys {
    /// `run` may hold letters, digits, `-`, `_` and `.`, so it can never
    /// widen a key expression.
    pub fn new(run: &str) -> Result<Self> {
        if !crate::wire::valid_name(run) {
            return Err(Error::config("run", format!("`{run}` must be 1 to 128 of [A-Za-z0-9._-]")));
        }
        Ok(Self { prefix: format!("imsm/{run}") })
    }

    fn key(&self, rest: &str) -> String {
        format!("{}/{rest}", self.prefix)
    }

    pub fn traj(&self, actor: &str) -> String {
        self.key(&format!("traj/{actor}"))
    }
    pub fn traj_all(&self) -> String {
        self.key("traj/*")
    }
    pub fn weights(&self) -> String {
        self.key("weights")
    }
    /// Per-actor weights delivery: a stuck actor blocks only its own publisher.
    pub fn weights_to(&self, actor: &str) -> String {
        self.key(&format!("weights/to/{actor}"))
    }
    pub fn weights_latest(&self) -> String {
        self.key("weights/latest")
    }
    pub fn acks(&self) -> String {
        self.key("acks")
    }
    pub fn config(&self) -> String {
        self.key("config")
    }
    pub fn stats(&self, actor: &str) -> String {
        self.key(&format!("stats/{actor}"))
    }
    pub fn stats_all(&self) -> String {
        self.key("stats/*")
    }
    pub fn actor_token(&self, actor: &str) -> String {
        self.key(&format!("actors/{actor}"))
    }
    pub fn actors_all(&self) -> String {
        self.key("actors/*")
    }
    pub fn learner_token(&self) -> String {
        self.key("learner")
    }
    pub fn metrics(&self) -> String {
        self.key("metrics")
    }
    /// The last path segment of a key under `traj/`, `actors/` or `stats/`.
    pub fn actor_of(key: &str) -> &str {
        key.rsplit('/').next().unwrap_or(key)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn example_zenoh_configs_parse() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/zenoh");
        for name in
            ["learner-usrpwd.json5", "actor-usrpwd.json5", "learner-tls.json5", "actor-tls.json5", "router.json5"]
        {
            let ep = Endpoints { config_file: Some(dir.join(name)), ..Default::default() };
            zenoh_config(&ep).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    #[test]
    fn run_names_cannot_widen_keys() {
        for bad in ["", "a/b", "*", "a**", "x$y", "has space"] {
            assert!(Keys::new(bad).is_err(), "{bad}");
        }
        let k = Keys::new("exp-1.a_b").unwrap();
        assert_eq!(k.traj("actor-0"), "imsm/exp-1.a_b/traj/actor-0");
        assert_eq!(Keys::actor_of(&k.actor_token("actor-3")), "actor-3");
    }

    #[test]
    fn default_config_is_loopback_peer_without_scouting() {
        let cfg =
            zenoh_config(&Endpoints { listen: vec![DEFAULT_LEARNER_ENDPOINT.into()], ..Default::default() }).unwrap();
        let json = format!("{cfg}");
        assert!(json.contains("127.0.0.1:7447"), "{json}");
        assert!(cfg.get_json("scouting/multicast/enabled").unwrap() == "false");
        assert!(cfg.get_json("scouting/gossip/enabled").unwrap() == "false");
        assert!(
            zenoh_config(&Endpoints { config_file: Some("/nonexistent.json5".into()), ..Default::default() })
                .unwrap_err()
                .to_string()
                .contains("/nonexistent.json5")
        );
    }
}
