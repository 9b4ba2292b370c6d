//! The Zenoh side of the learner: the session, the subscribers that feed the training thread,
//! the publishers and queryables that carry weights, acks, config and metrics, and local actors.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::mpsc::TrySendError;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use imsm_common::transport::{self, DEFAULT_LEARNER_ENDPOINT, Keys};
use imsm_common::wire::{RunConfigMsg, encode, peek_trajectory};
use tokio::sync::watch;
use zenoh::bytes::Encoding;
use zenoh::handlers::FifoChannel;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

use super::RunArgs;
use super::resume::Core;
use super::train_loop::{Queue, TrainLoop};
use crate::ledger::Ledger;
use crate::membership::{self, Membership};
use crate::spawn::{ActorProgram, LocalActors};

pub(super) async fn serve(core: Core, a: RunArgs, dir: PathBuf) -> Result<()> {
    let cfg = core.cfg.clone();
    let keys = Keys::new(&cfg.distributed.run)?;
    let endpoints = a.zenoh.endpoints(&[DEFAULT_LEARNER_ENDPOINT]);
    let mut zcfg = transport::zenoh_config(&endpoints)?;
    transport::limit_message_size(&mut zcfg, cfg.distributed.max_message_bytes)?;
    let session = zenoh::open(zcfg.clone()).await.map_err(|e| anyhow::anyhow!("opening zenoh session: {e}"))?;
    let z = |what: &'static str| move |e: zenoh::Error| anyhow::anyhow!("{what}: {e}");
    tracing::info!(run = cfg.distributed.run, listen = ?endpoints.listen, connect = ?endpoints.connect, version = core.version, "learner up");

    let _token = session.liveliness().declare_token(keys.learner_token()).await.map_err(z("learner token"))?;
    let members: membership::Shared = Arc::new(Mutex::new(Membership::default()));
    let (changes_tx, changes) = tokio::sync::mpsc::unbounded_channel();
    let m = members.clone();
    let _actors = session
        .liveliness()
        .declare_subscriber(keys.actors_all())
        .history(true)
        .callback(move |s| membership::on_token(&m, &s, &changes_tx))
        .await
        .map_err(z("actor liveliness"))?;
    let (m, cap) = (members.clone(), cfg.distributed.max_message_bytes);
    let _stats = session
        .declare_subscriber(keys.stats_all())
        .callback(move |s| membership::on_stats(&m, &s, cap))
        .await
        .map_err(z("stats subscriber"))?;
    // The receive callback runs on Zenoh's few receive threads, so it never
    // blocks: with the queue full it drops the message, counts it against its
    // actor and frees the actor's slot, whose next ack says so.
    let ledger =
        Ledger::shared(cfg.distributed.max_tracked_actors, Duration::from_secs_f64(cfg.distributed.actor_grace_s));
    let queue = Arc::new(Queue::default());
    let (traj_tx, traj_rx) = std::sync::mpsc::sync_channel::<Sample>(cfg.distributed.queue_capacity);
    let (l, q, run, cap) =
        (ledger.clone(), queue.clone(), cfg.distributed.run.clone(), cfg.distributed.max_message_bytes);
    let _trajectories = session
        .declare_subscriber(keys.traj_all())
        .callback(move |sample| {
            q.depth.fetch_add(1, Ordering::SeqCst);
            if let Err(TrySendError::Full(sample)) = traj_tx.try_send(sample) {
                q.depth.fetch_sub(1, Ordering::SeqCst);
                let key_actor = Keys::actor_of(sample.key_expr().as_str());
                let mut l = l.lock().expect("ledger lock");
                match peek_trajectory(&sample.payload().to_bytes(), cap) {
                    Ok(h) if h.actor == key_actor && h.run == run => l.dropped(&h.actor, h.seq),
                    Ok(_) => l.reject("identity"),
                    Err(e) => l.reject(e.reason()),
                }
            }
        })
        .await
        .map_err(z("trajectory subscriber"))?;

    // Weights: the training thread writes the newest encoding into `weights`;
    // the broadcaster pushes it, the queryable answers with it.
    let (weights_tx, weights_rx) = watch::channel(Arc::new(encode(&core.weights())));
    // Observers may subscribe to the run-wide key; actors get their own.
    publish_latest(&session, keys.weights(), CongestionControl::Block, Encoding::ZENOH_BYTES, weights_rx.clone())
        .await?;
    tokio::spawn(deliver_per_actor(session.clone(), keys.clone(), changes, weights_rx.clone()));
    serve_queryable(&session, keys.weights_latest(), weights_rx).await?;
    // Acks may be dropped under congestion: an actor waits at most a second for one.
    let (acks_tx, acks_rx) = watch::channel(Arc::new(Vec::new()));
    publish_latest(&session, keys.acks(), CongestionControl::Drop, Encoding::ZENOH_BYTES, acks_rx).await?;
    let config_msg = encode(&RunConfigMsg {
        run: cfg.distributed.run.clone(),
        toml: toml::to_string(&cfg)?,
        actor_states: core.actor_states.clone(),
    });
    let (_config_tx, config_rx) = watch::channel(Arc::new(config_msg));
    serve_queryable(&session, keys.config(), config_rx).await?;

    // Metrics: JSON on the metrics key, for any Zenoh client.
    let (metrics_tx, metrics_rx) = watch::channel(Arc::new(Vec::new()));
    publish_latest(&session, keys.metrics(), CongestionControl::Drop, Encoding::APPLICATION_JSON, metrics_rx).await?;

    let stop = imsm_common::cli::stop_on_signals();
    if a.exit_with_parent {
        // Orphaned, a process is handed to another parent (init or a subreaper).
        let (stop, parent) = (stop.clone(), nix::unistd::getppid());
        tokio::spawn(async move {
            while nix::unistd::getppid() == parent {
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
            tracing::warn!("the process that started this learner has exited: stopping");
            stop.store(true, Ordering::SeqCst);
        });
    }

    let local = match a.spawn_actors {
        0 => None,
        n => {
            let prog = ActorProgram::resolve(a.actor_bin.as_deref())?;
            let endpoint = loopback_endpoint(&zcfg)?;
            let actors =
                LocalActors::spawn(n, &prog, &endpoint, &cfg.distributed.run, endpoints.config_file.as_deref())?;
            Some(Arc::new(Mutex::new(actors)))
        }
    };
    // Nobody restarts the actors this process spawned: once all of them have
    // exited there is nothing to train on, so stop (saving the checkpoint as
    // on a signal) and say why, rather than wait for ever.
    let orphaned: Arc<Mutex<Option<String>>> = Arc::default();
    if let Some(l) = &local {
        let (l, stop, orphaned) = (l.clone(), stop.clone(), orphaned.clone());
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_secs(1)).await;
                let ends = l.lock().map(|mut l| l.all_exited()).unwrap_or(None);
                if let Some(ends) = ends {
                    tracing::error!(actors = ends, "every spawned actor has exited: stopping");
                    *orphaned.lock().unwrap_or_else(|e| e.into_inner()) = Some(ends);
                    stop.store(true, Ordering::SeqCst);
                    break;
                }
            }
        });
    }

    let out = a.out.out()?;
    let ctx = TrainLoop {
        trajectories: traj_rx,
        queue,
        ledger,
        weights: weights_tx,
        acks: acks_tx,
        metrics: metrics_tx,
        members,
        stop,
        out,
        dir,
        bar: imsm_common::cli::progress_bar(cfg.total_steps, core.env_steps),
        log_every: a.out.log_every.max(1),
        max_updates: a.max_updates,
    };
    let trainer = std::thread::Builder::new().name("train".into()).spawn(move || ctx.run(core))?;
    let result = tokio::task::spawn_blocking(move || trainer.join()).await?;
    if let Some(l) = &local
        && let Ok(mut l) = l.lock()
    {
        l.stop(Duration::from_secs(5));
    }
    let _ = session.close().await;
    let result = match result {
        Ok(r) => r,
        Err(_) => bail!("training thread panicked"),
    };
    if let Some(ends) = orphaned.lock().unwrap_or_else(|e| e.into_inner()).take() {
        result?;
        bail!(
            "every actor --spawn-actors started has exited ({ends}), so the learner stopped at its last \
             checkpoint; see the actors' errors above"
        );
    }
    result
}

/// Publishes the newest bytes in `rx` on `key` each time they change. A
/// blocked put delays only this task; meanwhile newer values overwrite older
/// ones in the slot, so a slow link receives fewer, newer messages.
async fn publish_latest(
    session: &zenoh::Session,
    key: String,
    cc: CongestionControl,
    encoding: Encoding,
    mut rx: watch::Receiver<Arc<Vec<u8>>>,
) -> Result<tokio::task::JoinHandle<()>> {
    let publisher = session
        .declare_publisher(key.clone())
        .congestion_control(cc)
        .encoding(encoding)
        .express(true)
        .await
        .map_err(|e| anyhow::anyhow!("publisher {key}: {e}"))?;
    Ok(tokio::spawn(async move {
        loop {
            let bytes = rx.borrow_and_update().clone();
            if !bytes.is_empty()
                && let Err(e) = publisher.put(bytes.as_slice()).await
            {
                tracing::warn!(key, error = %e, "publish failed");
            }
            if rx.changed().await.is_err() {
                break;
            }
        }
    }))
}

/// One weights publisher per live actor, on `weights/to/<actor>`, with
/// congestion control Block: nothing is dropped, and an actor whose link is
/// full (hung, or slow) holds up only its own deliveries.
async fn deliver_per_actor(
    session: zenoh::Session,
    keys: Keys,
    mut changes: tokio::sync::mpsc::UnboundedReceiver<membership::Change>,
    weights: watch::Receiver<Arc<Vec<u8>>>,
) {
    let mut tasks: BTreeMap<String, tokio::task::JoinHandle<()>> = BTreeMap::new();
    while let Some(change) = changes.recv().await {
        match change {
            membership::Change::Joined(actor) => {
                let key = keys.weights_to(&actor);
                match publish_latest(&session, key, CongestionControl::Block, Encoding::ZENOH_BYTES, weights.clone())
                    .await
                {
                    Ok(task) => {
                        if let Some(old) = tasks.insert(actor, task) {
                            old.abort();
                        }
                    }
                    Err(e) => tracing::warn!(actor, error = %e, "per-actor weights publisher"),
                }
            }
            membership::Change::Gone(actor) => {
                if let Some(t) = tasks.remove(&actor) {
                    t.abort();
                }
            }
        }
    }
}

/// Answers every query on `key` with the newest bytes in `rx`.
async fn serve_queryable(session: &zenoh::Session, key: String, rx: watch::Receiver<Arc<Vec<u8>>>) -> Result<()> {
    let q = session
        .declare_queryable(key.clone())
        .with(FifoChannel::new(64))
        .await
        .map_err(|e| anyhow::anyhow!("queryable {key}: {e}"))?;
    tokio::spawn(async move {
        while let Ok(query) = q.recv_async().await {
            let (bytes, key) = (rx.borrow().clone(), key.clone());
            // A reply to a hung peer may block; it must not hold up the others.
            tokio::spawn(async move {
                if let Err(e) = query.reply(key, bytes.as_slice()).await {
                    tracing::debug!(error = %e, "reply failed");
                }
            });
        }
    });
    Ok(())
}

/// The loopback endpoint local actors should connect to.
fn loopback_endpoint(cfg: &zenoh::Config) -> Result<String> {
    let json = cfg.get_json("listen/endpoints").map_err(|e| anyhow::anyhow!("listen endpoints: {e}"))?;
    let eps: Vec<String> = match serde_json::from_str::<serde_json::Value>(&json)? {
        serde_json::Value::Array(v) => v.into_iter().filter_map(|e| e.as_str().map(String::from)).collect(),
        // Mode-dependent form: { peer: [...], router: [...] }.
        serde_json::Value::Object(m) => m
            .values()
            .flat_map(|v| v.as_array().cloned().unwrap_or_default())
            .filter_map(|e| e.as_str().map(String::from))
            .collect(),
        _ => vec![],
    };
    // TCP where the learner listens on it; otherwise TLS, whose certificate must then name
    // 127.0.0.1 (scripts/tools/make-certs always adds it).
    let ep = ["tcp/", "tls/"]
        .iter()
        .find_map(|proto| eps.iter().find(|e| e.starts_with(proto)))
        .context("--spawn-actors needs a tcp or tls listen endpoint")?;
    let (proto, port) = (&ep[..3], ep.rsplit(':').next().unwrap_or("7447"));
    anyhow::ensure!(port != "0", "--spawn-actors needs a fixed listen port, not {ep}");
    Ok(format!("{proto}/127.0.0.1:{port}"))
}
