//! `learner router`: a Zenoh router for a cluster, so learner and actors on
//! different hosts can meet without installing `zenohd`. Both connect to it
//! with `--mode client`; it only routes, and keeps no state of the run.

use anyhow::{Result, ensure};
use imsm_common::transport::{self, Endpoints};
use imsm_common::wire::DEFAULT_MAX_MESSAGE_BYTES;

#[derive(Debug, clap::Args)]
pub struct RouterArgs {
    /// Endpoints to listen on, e.g. tcp/0.0.0.0:7447 (repeatable). Clients connect here.
    #[arg(long, required = true)]
    listen: Vec<String>,
    /// Other routers to connect to (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// Largest message the router accepts; set it to the run's `max_message_bytes`.
    #[arg(long, default_value_t = DEFAULT_MAX_MESSAGE_BYTES)]
    max_message_bytes: usize,
}

fn router_config(ep: &Endpoints, max_message_bytes: usize) -> Result<zenoh::Config> {
    let mut cfg = transport::zenoh_config(ep)?;
    transport::limit_message_size(&mut cfg, max_message_bytes)?;
    Ok(cfg)
}

pub fn run(a: RouterArgs) -> Result<()> {
    ensure!(a.max_message_bytes > 0, "--max-message-bytes must be positive");
    let ep = Endpoints { listen: a.listen, connect: a.connect, config_file: None, mode: Some("router".into()) };
    let cfg = router_config(&ep, a.max_message_bytes)?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async move {
        let session = zenoh::open(cfg).await.map_err(|e| anyhow::anyhow!("opening the router session: {e}"))?;
        tracing::info!(listen = ?ep.listen, connect = ?ep.connect, zid = %session.zid(), "router up");
        let stop = imsm_common::cli::stop_on_signals();
        while !stop.load(std::sync::atomic::Ordering::SeqCst) {
            tokio::time::sleep(std::time::Duration::from_millis(100)).await;
        }
        session.close().await.map_err(|e| anyhow::anyhow!("closing the router session: {e}"))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// zenohd users get what `learner router` sets: the two must not drift.
    #[test]
    fn the_zenohd_config_file_sets_what_learner_router_sets() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/zenoh/router.json5");
        let file = zenoh::Config::from_file(path).expect("router.json5 parses");
        let ep =
            Endpoints { listen: vec!["tcp/0.0.0.0:7447".into()], mode: Some("router".into()), ..Default::default() };
        let ours = router_config(&ep, DEFAULT_MAX_MESSAGE_BYTES).unwrap();
        for key in [
            "mode",
            "listen/endpoints",
            "scouting/multicast/enabled",
            "scouting/gossip/enabled",
            "transport/link/tx/lease",
            "transport/link/tx/queue/congestion_control/block/wait_before_close",
            "transport/link/rx/max_message_size",
        ] {
            assert_eq!(file.get_json(key).unwrap(), ours.get_json(key).unwrap(), "{key}");
        }
    }
}
