//! `learner run`: the distributed learner.
//!
//! Data path: Zenoh subscriber (bounded FIFO: the backpressure) → [`Ingest`]
//! (decode, validate, lag) → batch → `Learner::update` (V-trace) → weights
//! into a `watch` slot. An async task broadcasts whatever is newest in the
//! slot and a queryable serves it on request, so a stuck subscriber can
//! block the broadcast but never the training loop, and a late or lagging
//! actor pulls the newest version itself.
//!
//! Training runs on a plain thread; the tokio workers only move bytes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use imsm_common::checkpoint::{self, Checkpoint};
use imsm_common::cli::ProgressBar;
use imsm_common::envs::EnvConfig;
use imsm_common::intrinsic::RewardNormaliser;
use imsm_common::metrics::{JsonlWriter, Record, UpdateRecord, trace_update};
use imsm_common::rl::{EntropyFloor, Rollout};
use imsm_common::train::{Learner, RecentEpisodes, TrainConfig, env_dims};
use imsm_common::transport::{self, DEFAULT_LEARNER_ENDPOINT, Keys, ZenohArgs};
use imsm_common::wire::{Message, RunConfigMsg, TrajectoryMsg, WeightsMsg, encode, peek_trajectory};
use rand::Rng;
use tokio::sync::watch;
use zenoh::bytes::Encoding;
use zenoh::handlers::FifoChannel;
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;

use crate::config_args::ConfigArgs;
use crate::ingest::{Expect, Ingest};
use crate::ledger::{Ledger, SharedLedger};
use crate::membership::{self, Membership};
use crate::spawn::{ActorProgram, LocalActors};

#[derive(Debug, Args)]
pub struct RunArgs {
    #[command(flatten)]
    cfg: ConfigArgs,
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Run name (keys live under imsm/<run>/).
    #[arg(long)]
    run: Option<String>,
    /// Start N local actor processes connected over loopback.
    #[arg(long, default_value_t = 0)]
    spawn_actors: usize,
    /// Synchronous, bit-reproducible mode: each version takes one trajectory
    /// from each of K actors (K = --spawn-actors unless set in the config).
    #[arg(long)]
    sync: bool,
    /// Where checkpoints and the config as run go (default runs/<run>).
    #[arg(long)]
    checkpoint_dir: Option<PathBuf>,
    /// Continue from the checkpoint in DIR (and keep checkpointing there).
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Write one JSON object per line: updates and finished episodes.
    #[arg(long)]
    metrics: Option<PathBuf>,
    /// Log every Nth update to the console.
    #[arg(long, default_value_t = 50)]
    log_every: u64,
    /// Stop after this many updates (versions).
    #[arg(long)]
    max_updates: Option<u64>,
    /// The actor binary for --spawn-actors (default: this executable, in its actor mode).
    #[arg(long)]
    actor_bin: Option<PathBuf>,
    /// Threat field: when training ends, evaluate the trained policy, Baseline 1 and the
    /// random walk on these many episodes (the same seeds), print one summary line, and
    /// draw the trained policy's first episode to <checkpoint dir>/episode.png.
    #[arg(long, default_value_t = 0)]
    eval_episodes: usize,
}

/// The trained state: what a checkpoint holds.
struct Core {
    cfg: TrainConfig,
    learner: Learner,
    version: u64,
    env_steps: u64,
    /// Synchronous mode: each actor's collector state after the trajectory
    /// it last contributed, so a resume continues its episode streams.
    actor_states: BTreeMap<String, Vec<u8>>,
    /// Random per process, so actors can tell a restarted learner from an old one.
    id: u64,
}

/// Refuses a resume whose config changes what the checkpoint's state is
/// for, naming the field; every other field takes effect.
fn check_resumable(stored: &TrainConfig, cfg: &TrainConfig, has_actor_states: bool) -> Result<()> {
    let (s, c) = (&stored.intrinsic, &cfg.intrinsic);
    let fixed = [
        ("env", stored.env != cfg.env, format!("{} -> {}", stored.env.id(), cfg.env.id())),
        (
            "seed",
            stored.seed != cfg.seed,
            format!("{} -> {} (it fixes the problem, e.g. Deep Sea's mapping)", stored.seed, cfg.seed),
        ),
        ("policy", stored.policy != cfg.policy, "the network's shape".into()),
        ("intrinsic.method", s.method != c.method, format!("{:?} -> {:?}", s.method, c.method)),
        (
            "intrinsic (network shape)",
            (&s.hidden, s.latent_dim, s.rnd_dim, s.icm_feature_dim, s.residual, s.learn_sigma)
                != (&c.hidden, c.latent_dim, c.rnd_dim, c.icm_feature_dim, c.residual, c.learn_sigma),
            "hidden, latent_dim, rnd_dim, icm_feature_dim, residual or learn_sigma".into(),
        ),
        (
            "num_envs",
            has_actor_states && stored.num_envs != cfg.num_envs,
            "the checkpointed actor states are for the old value".into(),
        ),
    ];
    match fixed.into_iter().find(|(_, changed, _)| *changed) {
        Some((field, _, detail)) => bail!("--resume cannot change `{field}` ({detail}); start a new run instead"),
        None => Ok(()),
    }
}

impl Core {
    fn new(cfg: TrainConfig) -> Result<Self> {
        let learner = Learner::new(&cfg)?;
        Ok(Self { cfg, learner, version: 0, env_steps: 0, actor_states: BTreeMap::new(), id: rand::rng().random() })
    }

    /// A learner for `cfg` carrying on from `ck`. The optimisers keep their
    /// moments and step count but take `cfg`'s hyper-parameters, so `--lr`
    /// on a resume takes effect.
    fn restore(ck: Checkpoint, cfg: TrainConfig) -> Result<Self> {
        let mut core = Self::new(cfg)?;
        let l = &mut core.learner;
        let blob = ck.blobs.get("policy").context("checkpoint has no `policy` blob")?;
        l.agent.load_blob(blob).context("the checkpoint's policy")?;
        l.module.load_blobs(&ck.blobs).context("the checkpoint's intrinsic module")?;
        if let Some(adam) = ck.optimisers.get("intrinsic") {
            let adam = adam.clone().with_config(core.cfg.intrinsic.adam.clone());
            l.module.set_optimiser(adam).context("the checkpoint's intrinsic optimiser")?;
        }
        let adam = ck.optimisers.get("policy").context("checkpoint has no `policy` optimiser")?;
        anyhow::ensure!(adam.len() == l.agent.params.len(), "the checkpoint's policy optimiser has the wrong size");
        l.adam = adam.clone().with_config(core.cfg.adam.clone());
        for (name, bytes) in &ck.states {
            match name.split_once('/') {
                None if name == "intrinsic" => {
                    l.module.load_state(bytes).context("the checkpoint's intrinsic state")?
                }
                None if name == "normaliser" => {
                    let n: RewardNormaliser =
                        imsm_common::env::restore(bytes).context("the checkpoint's normaliser")?;
                    l.normaliser = RewardNormaliser { gamma: core.cfg.intrinsic.gamma, ..n };
                }
                None if name == "entropy_floor" => {
                    let f: EntropyFloor = imsm_common::env::restore(bytes).context("the checkpoint's entropy floor")?;
                    l.ent_floor = f.checked().context("the checkpoint's entropy floor")?;
                }
                Some(("actor", id)) => {
                    core.actor_states.insert(id.to_string(), bytes.clone());
                }
                _ => tracing::warn!(state = name, "ignoring an unknown state in the checkpoint"),
            }
        }
        core.version = ck.version;
        core.env_steps = ck.env_steps;
        Ok(core)
    }

    fn weights(&self) -> WeightsMsg {
        WeightsMsg {
            run: self.cfg.distributed.run.clone(),
            learner: self.id,
            version: self.version,
            blobs: self.learner.blobs(),
        }
    }

    fn checkpoint(&self, dir: &Path) -> Result<()> {
        self.weights().validate().map_err(|e| anyhow::anyhow!("refusing to checkpoint: {e}"))?;
        let mut ck = self.learner.checkpoint(&self.cfg, self.version, self.env_steps)?;
        ck.states.extend(self.actor_states.iter().map(|(id, s)| (format!("actor/{id}"), s.clone())));
        checkpoint::save(dir, &ck)?;
        Ok(())
    }
}

pub fn run(a: RunArgs) -> Result<()> {
    let ck = a.resume.as_deref().map(checkpoint::load).transpose()?;
    let stored = match &ck {
        Some(ck) => Some(toml::from_str::<TrainConfig>(&ck.config_toml).context("config stored in the checkpoint")?),
        None => None,
    };
    // Flags (and a --config) override the stored config on resume too.
    let mut cfg = a.cfg.apply(stored.clone())?;
    if let Some(run) = &a.run {
        cfg.distributed.run = run.clone();
    }
    if a.sync && cfg.distributed.sync_actors.is_none() {
        anyhow::ensure!(a.spawn_actors > 0, "--sync needs --spawn-actors N or distributed.sync_actors in the config");
        cfg.distributed.sync_actors = Some(a.spawn_actors);
    }
    if cfg.distributed.sync_actors.is_some() {
        // Actors wait for each version, so every version must go out.
        cfg.distributed.broadcast_every = 1;
    }
    a.cfg.validate(&cfg)?;
    if a.eval_episodes > 0 && !matches!(cfg.env, EnvConfig::Threat(_)) {
        bail!("--eval-episodes evaluates on the threat field, and this run's env is `{}`", cfg.env.id());
    }
    if let (Some(stored), Some(ck)) = (&stored, &ck) {
        check_resumable(stored, &cfg, ck.states.keys().any(|k| k.starts_with("actor/")))?;
    }
    if a.cfg.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    let core = match ck {
        Some(ck) => {
            let core = Core::restore(ck, cfg)?;
            tracing::info!(version = core.version, env_steps = core.env_steps, "resuming");
            core
        }
        None => Core::new(cfg)?,
    };
    // A resumed run keeps checkpointing where it came from unless told otherwise.
    let dir = a
        .checkpoint_dir
        .clone()
        .or_else(|| a.resume.clone())
        .unwrap_or_else(|| PathBuf::from("runs").join(&core.cfg.distributed.run));
    checkpoint::write_atomic(&dir, "config.toml", toml::to_string(&core.cfg)?.as_bytes())?;

    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let episodes = a.eval_episodes;
    rt.block_on(serve(core, a, dir.clone()))?;
    drop(rt);
    if episodes > 0 {
        crate::threat_cmd::report(&dir, episodes)?;
    }
    Ok(())
}

async fn serve(core: Core, a: RunArgs, dir: PathBuf) -> Result<()> {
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

    let out = a.metrics.as_deref().map(JsonlWriter::create).transpose()?;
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
        log_every: a.log_every.max(1),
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

/// The tcp endpoint local actors should connect to.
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
    let tcp = eps.iter().find(|e| e.starts_with("tcp/")).context("--spawn-actors needs a tcp listen endpoint")?;
    let port = tcp.rsplit(':').next().unwrap_or("7447");
    anyhow::ensure!(port != "0", "--spawn-actors needs a fixed listen port, not {tcp}");
    Ok(format!("tcp/127.0.0.1:{port}"))
}

/// How many trajectories wait between the receive callback and the training thread.
#[derive(Debug, Default)]
struct Queue {
    depth: AtomicUsize,
}

struct TrainLoop {
    trajectories: Receiver<Sample>,
    queue: Arc<Queue>,
    ledger: SharedLedger,
    weights: watch::Sender<Arc<Vec<u8>>>,
    acks: watch::Sender<Arc<Vec<u8>>>,
    metrics: watch::Sender<Arc<Vec<u8>>>,
    members: membership::Shared,
    stop: Arc<AtomicBool>,
    out: Option<JsonlWriter>,
    dir: PathBuf,
    /// Drawn only on a terminal.
    bar: Option<ProgressBar>,
    log_every: u64,
    max_updates: Option<u64>,
}

impl TrainLoop {
    fn publish_acks(&self, run: &str, alive: &std::collections::BTreeSet<String>) {
        let acks = self.ledger.lock().expect("ledger lock").acks(run, alive);
        self.acks.send_replace(Arc::new(encode(&acks)));
    }

    fn run(mut self, mut core: Core) -> Result<()> {
        let cfg = core.cfg.clone();
        let dims = env_dims(&cfg.env, cfg.seed)?;
        let mut ingest = Ingest::new(Expect::new(&cfg, dims));
        let mut last_prune = Instant::now();
        let mut last_skip_warning: Option<Instant> = None;
        let sync = cfg.distributed.sync_actors;
        // Async: trajectories in arrival order. Sync: one per actor, by id.
        let mut pending: Vec<(String, TrajectoryMsg, u64)> = Vec::new();
        let mut recent = RecentEpisodes::default();
        let (start, start_updates, start_steps) = (Instant::now(), core.version, core.env_steps);
        let mut episodes = 0u64;
        let mut reached_target = false;
        loop {
            let done_steps = core.env_steps >= cfg.total_steps;
            let done_updates = self.max_updates.is_some_and(|m| core.version - start_updates >= m);
            if self.stop.load(Ordering::SeqCst) || done_steps || done_updates || reached_target {
                break;
            }
            let alive = self.members.lock().expect("membership lock").alive.clone();
            self.ledger.lock().expect("ledger lock").set_alive(&alive);
            if last_prune.elapsed() > Duration::from_secs(1) {
                self.ledger.lock().expect("ledger lock").prune(&alive);
                if sync.is_none() {
                    core.learner.normaliser.retain_streams(|s| s.split('/').next().is_some_and(|a| alive.contains(a)));
                }
                last_prune = Instant::now();
            }
            let sample = match self.trajectories.recv_timeout(Duration::from_millis(20)) {
                Ok(s) => s,
                Err(RecvTimeoutError::Timeout) => {
                    // Idle: repeat the acks in case one was dropped and an actor is
                    // waiting (they may also carry the drops of a full queue).
                    self.publish_acks(&cfg.distributed.run, &alive);
                    continue;
                }
                Err(RecvTimeoutError::Disconnected) => bail!("trajectory subscriber closed"),
            };
            self.queue.depth.fetch_sub(1, Ordering::SeqCst);
            let key = sample.key_expr().as_str().to_string();
            let accepted_msg = {
                let mut ledger = self.ledger.lock().expect("ledger lock");
                ingest.accept(&mut ledger, &key, &sample.payload().to_bytes(), core.version)
            };
            // Every decoded message frees a slot of its actor's in-flight window.
            self.publish_acks(&cfg.distributed.run, &alive);
            let Some((msg, lag)) = accepted_msg else { continue };
            if sync.is_some() {
                if lag != 0 || pending.iter().any(|(a, ..)| *a == msg.actor) {
                    self.ledger.lock().expect("ledger lock").reject("sync_duplicate");
                    continue;
                }
                pending.push((msg.actor.clone(), msg, lag));
                pending.sort_by(|a, b| a.0.cmp(&b.0));
            } else {
                pending.push((msg.actor.clone(), msg, lag));
            }
            if pending.len() < sync.unwrap_or(cfg.distributed.batch_trajectories) {
                continue;
            }

            let batch: Vec<_> = std::mem::take(&mut pending);
            {
                let mut ledger = self.ledger.lock().expect("ledger lock");
                batch.iter().for_each(|(actor, ..)| ledger.accepted(actor));
            }
            let parts: Vec<&Rollout> = batch.iter().map(|(_, m, _)| &m.rollout).collect();
            let rollout = Rollout::concat_envs(&parts);
            let streams: Vec<String> =
                batch.iter().flat_map(|(a, m, _)| (0..m.rollout.num_envs).map(move |i| format!("{a}/{i}"))).collect();
            core.learner.set_progress(core.env_steps);
            let stats = core.learner.update_streams(&rollout, &streams);
            if sync.is_some() {
                for (actor, m, _) in &batch {
                    if let Some(s) = &m.resume_state {
                        core.actor_states.insert(actor.clone(), s.clone());
                    }
                }
            }
            // A version is one consumed batch, skipped or not, so synchronous
            // actors never wait for a version that does not come.
            core.version += 1;
            core.env_steps += rollout.steps() as u64;
            if stats.skipped && last_skip_warning.is_none_or(|t| t.elapsed() > Duration::from_secs(1)) {
                last_skip_warning = Some(Instant::now());
                tracing::warn!(
                    version = core.version,
                    skipped = core.learner.skipped_updates,
                    loss = stats.loss.total,
                    grad_norm = stats.grad_norm,
                    "update skipped: its loss or gradient is not finite; the weights are unchanged"
                );
            }
            if core.version.is_multiple_of(cfg.distributed.broadcast_every) {
                let w = core.weights();
                // Never reached while Adam's guard holds; a last line of defence.
                match w.validate() {
                    Ok(()) => {
                        self.weights.send_replace(Arc::new(encode(&w)));
                    }
                    Err(e) => bail!("refusing to publish weights: {e}"),
                }
            }
            if core.version.is_multiple_of(cfg.distributed.checkpoint_every) {
                core.checkpoint(&self.dir)?;
            }

            rollout.episodes.iter().for_each(|e| recent.push(e));
            episodes += rollout.episodes.len() as u64;
            let lags: Vec<u64> = batch.iter().map(|(.., l)| *l).collect();
            let secs = start.elapsed().as_secs_f64().max(1e-9);
            let per_actor = self.members.lock().expect("membership lock").env_steps_per_s.clone();
            let ledger = self.ledger.lock().expect("ledger lock");
            let rec = UpdateRecord {
                version: core.version,
                env_steps: core.env_steps,
                updates_per_s: (core.version - start_updates) as f64 / secs,
                env_steps_per_s: (core.env_steps - start_steps) as f64 / secs,
                loss: stats.loss.total,
                policy_loss: stats.loss.policy,
                value_loss: stats.loss.value,
                entropy: stats.loss.entropy,
                grad_norm: stats.grad_norm,
                lr: core.learner.adam.config.lr,
                ent_floor_weight: stats.ent_floor_weight,
                mean_return_20: recent.mean_return(),
                success_rate_20: recent.success_rate(),
                intrinsic_mean: stats.intrinsic_mean,
                extrinsic_mean: stats.extrinsic_mean,
                intrinsic_loss: stats.intrinsic_losses.first().map_or(0.0, |l| l.1),
                episodes,
                time_s: secs,
                actors_alive: alive.len(),
                lag_min: lags.iter().copied().min().unwrap_or(0),
                lag_avg: lags.iter().sum::<u64>() as f64 / lags.len() as f64,
                lag_max: lags.iter().copied().max().unwrap_or(0),
                queue_depth: self.queue.depth.load(Ordering::SeqCst),
                skipped_updates: core.learner.skipped_updates,
                rejected: ledger.total_rejected(),
                rejected_by_reason: ledger.rejected.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
                accepted_by_actor: ledger.live(&alive, |e| e.accepted),
                received_by_actor: ledger.live(&alive, |e| e.received),
                dropped_by_actor: ledger.live(&alive, |e| e.dropped),
                tracked_actors: ledger.tracked(),
                actor_env_steps_per_s: per_actor,
            };
            drop(ledger);
            if let Some(bar) = &self.bar {
                bar.set_position(core.env_steps);
                let fmt = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
                // Over the last 20 episodes.
                bar.set_message(format!("return {}, success {}", fmt(rec.mean_return_20), fmt(rec.success_rate_20)));
            }
            if core.version.is_multiple_of(self.log_every) {
                let progress = 100.0 * core.env_steps as f64 / cfg.total_steps as f64;
                let rate = rec.env_steps_per_s.max(1.0);
                let eta = (cfg.total_steps.saturating_sub(core.env_steps)) as f64 / rate;
                tracing::info!(target: "imsm::progress", "{progress:5.1}% of {} env steps, eta {eta:.0}s", cfg.total_steps);
                trace_update(&rec);
            }
            if core.version.is_multiple_of(self.log_every) || core.version < 10 {
                self.metrics.send_replace(Arc::new(serde_json::to_vec(&rec)?));
            }
            if let Some(w) = self.out.as_mut() {
                for e in &rollout.episodes {
                    w.write(&Record::episode(core.env_steps, e))?;
                }
                w.write(&Record::Update(&rec))?;
                w.flush()?;
            }
            if let (Some(target), Some(mean)) = (cfg.target_return, rec.mean_return_20) {
                reached_target = recent.is_full() && mean >= target;
                if reached_target {
                    tracing::info!(version = core.version, env_steps = core.env_steps, mean, "target return reached");
                }
            }
        }
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
        core.checkpoint(&self.dir)?;
        let m = self.members.lock().expect("membership lock");
        tracing::info!(
            version = core.version,
            env_steps = core.env_steps,
            joins = m.joins,
            leaves = m.leaves,
            lost = m.losses,
            rejected = ?self.ledger.lock().expect("ledger lock").rejected,
            checkpoint = %self.dir.display(),
            "learner stopped"
        );
        Ok(())
    }
}
