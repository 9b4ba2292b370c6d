//! `actor run`: rollouts with the newest weights, trajectories out.
//!
//! The rollout loop runs on a plain thread; the tokio runtime carries Zenoh
//! and the signal handler. The loop only pauses (never spins) while no
//! learner is present, and gives up after `--learner-timeout`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use clap::Args;
use imsm_common::agent::ActorCritic;
use imsm_common::env::EpisodeStats;
use imsm_common::intrinsic::{self, IntrinsicModule};
use imsm_common::rl::Rollout;
use imsm_common::train::{Collector, EnvDims, TrainConfig, env_dims};
use imsm_common::transport::{DEFAULT_LEARNER_ENDPOINT, Keys, ZenohArgs, actor_seed};
use imsm_common::wire::{
    AcksMsg, ActorStatsMsg, DEFAULT_MAX_MESSAGE_BYTES, RunConfigMsg, TrajectoryMsg, WeightsMsg, decode, encode,
};
use rand::SeedableRng;
use zenoh::Wait;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;

use crate::remote::{Ack, LoadFailures, WeightsSlot, fetch, query_once};

#[derive(Debug, Args)]
pub struct RunArgs {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Run name (keys live under imsm/<run>/).
    #[arg(long, default_value = "default")]
    run: String,
    /// Actor id, unique in the run (default actor-<pid>).
    #[arg(long)]
    id: Option<String>,
    /// Seed for this actor's environments and sampling (default: from the run seed and id).
    #[arg(long)]
    seed: Option<u64>,
    /// Exit after this many env steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Exit if no learner is present for this many seconds (also bounds the initial connect).
    #[arg(long, default_value_t = 60.0)]
    learner_timeout: f64,
}

/// Whether a learner holds its liveliness token, and since when not.
#[derive(Debug)]
struct LearnerPresence {
    present: bool,
    since: Instant,
}

pub fn run(a: RunArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(serve(a))
}

async fn serve(a: RunArgs) -> Result<()> {
    let keys = Keys::new(&a.run)?;
    let id = a.id.clone().unwrap_or_else(|| format!("actor-{}", std::process::id()));
    Keys::new(&id).context("--id")?;
    let mut endpoints = a.zenoh.endpoints(&["tcp/127.0.0.1:0"]);
    if endpoints.connect.is_empty() && endpoints.config_file.is_none() {
        endpoints.connect.push(DEFAULT_LEARNER_ENDPOINT.into());
    }
    let mut zcfg = imsm_common::transport::zenoh_config(&endpoints)?;
    imsm_common::transport::limit_message_size(&mut zcfg, DEFAULT_MAX_MESSAGE_BYTES)?;
    let session = zenoh::open(zcfg).await.map_err(|e| anyhow!("opening zenoh session: {e}"))?;
    let z = |what: &'static str| move |e: zenoh::Error| anyhow!("{what}: {e}");
    let patience = Duration::from_secs_f64(a.learner_timeout);
    let max_bytes = DEFAULT_MAX_MESSAGE_BYTES;

    let stop = imsm_common::cli::stop_on_signals();

    let presence = Arc::new(Mutex::new(LearnerPresence { present: false, since: Instant::now() }));
    let p = presence.clone();
    let _learner = session
        .liveliness()
        .declare_subscriber(keys.learner_token())
        .history(true)
        .callback(move |s| {
            let mut p = p.lock().expect("presence");
            p.present = s.kind() == SampleKind::Put;
            p.since = Instant::now();
            if !p.present {
                tracing::warn!("learner went away; pausing until it returns");
            }
        })
        .await
        .map_err(z("learner liveliness"))?;

    tracing::info!(actor = id, run = a.run, connect = ?endpoints.connect, "actor up; waiting for a learner");
    let cfg_msg: RunConfigMsg = fetch(&session, &keys.config(), patience, max_bytes).await?;
    let cfg = parse_config(&cfg_msg)?;

    let slot = Arc::new(WeightsSlot::default());
    let failures = Arc::new(LoadFailures::default());
    let (sl, fl) = (slot.clone(), failures.clone());
    let _weights = session
        .declare_subscriber(keys.weights_to(&id))
        .callback(move |s| match decode::<WeightsMsg>(&s.payload().to_bytes(), max_bytes) {
            Ok(w) => {
                sl.offer(w);
            }
            Err(e) => fl.failed(&e.to_string()),
        })
        .await
        .map_err(z("weights subscriber"))?;
    slot.offer(fetch(&session, &keys.weights_latest(), patience, max_bytes).await?);
    let acked = Arc::new(Ack::default());
    let (ack, run, me) = (acked.clone(), a.run.clone(), id.clone());
    let _acks = session
        .declare_subscriber(keys.acks())
        .callback(move |s| {
            if let Ok(m) = decode::<AcksMsg>(&s.payload().to_bytes(), max_bytes)
                && m.run == run
                && let Some(&a) = m.acks.get(&me)
            {
                ack.raise(a, m.dropped.get(&me).copied().unwrap_or(0));
            }
        })
        .await
        .map_err(z("acks subscriber"))?;
    let _token = session.liveliness().declare_token(keys.actor_token(&id)).await.map_err(z("actor token"))?;

    let traj_pub = session
        .declare_publisher(keys.traj(&id))
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(z("trajectory publisher"))?;
    let stats_pub = session.declare_publisher(keys.stats(&id)).await.map_err(z("stats publisher"))?;

    let mut ctx = Rollouts {
        seed: a.seed.unwrap_or_else(|| actor_seed(cfg.seed, &id)),
        given_seed: a.seed,
        resume_state: None,
        cfg,
        cfg_learner: None,
        seq: 0,
        run: a.run.clone(),
        id: id.clone(),
        max_steps: a.max_steps,
        patience,
        slot,
        failures,
        acked,
        presence,
        stop,
        rt: tokio::runtime::Handle::current(),
        session: session.clone(),
        weights_key: keys.weights_latest(),
        config_key: keys.config(),
    };
    ctx.follow(cfg_msg)?;
    let worker = std::thread::Builder::new().name("rollouts".into()).spawn(move || {
        let publish = |bytes| traj_pub.put(bytes).wait().map_err(|e| anyhow!("publish: {e}"));
        let report = |s: &ActorStatsMsg| {
            let _ = stats_pub.put(encode(s)).wait();
        };
        // A new learner on the run with another config (a sweep's next
        // trial): start over on its config, in this process.
        while let Some(next) = ctx.run(publish, report)? {
            ctx.follow(next)?;
            tracing::info!(actor = ctx.id, env = ctx.cfg.env.id(), "a new learner with another config; following it");
        }
        Ok(())
    })?;
    let result =
        tokio::task::spawn_blocking(move || worker.join()).await?.map_err(|_| anyhow!("rollout thread panicked"))?;
    let _ = session.close().await;
    tracing::info!(actor = id, "actor stopped");
    result
}

/// The learner's run config, checked like a local config file, so that a
/// bad one is an error naming the field, not an assertion deep in the
/// rollout loop.
fn parse_config(msg: &RunConfigMsg) -> Result<TrainConfig> {
    let cfg: TrainConfig = toml::from_str(&msg.toml).context("run config from the learner")?;
    cfg.validate().context("run config from the learner")?;
    Ok(cfg)
}

struct Rollouts {
    cfg: TrainConfig,
    /// The learner whose weights showed `cfg` is its config: the first to
    /// send weights after it was fetched, then any that sends the same.
    cfg_learner: Option<u64>,
    resume_state: Option<Vec<u8>>,
    run: String,
    id: String,
    seed: u64,
    /// `--seed`, which holds across configs; without it, each config's run seed gives one.
    given_seed: Option<u64>,
    /// Trajectories sent, over every config: the acks count them.
    seq: u64,
    max_steps: Option<u64>,
    patience: Duration,
    slot: Arc<WeightsSlot>,
    failures: Arc<LoadFailures>,
    /// One past the highest sequence number the learner has consumed.
    acked: Arc<Ack>,
    presence: Arc<Mutex<LearnerPresence>>,
    stop: Arc<AtomicBool>,
    rt: tokio::runtime::Handle,
    session: zenoh::Session,
    weights_key: String,
    config_key: String,
}

impl Rollouts {
    /// Takes `msg` as the run's config from now on.
    fn follow(&mut self, msg: RunConfigMsg) -> Result<()> {
        let cfg = parse_config(&msg)?;
        self.seed = self.given_seed.unwrap_or_else(|| actor_seed(cfg.seed, &self.id));
        // After a resume in synchronous mode, continue this actor's episode
        // streams from the learner's checkpoint.
        self.resume_state = msg.actor_states.get(&self.id).cloned().filter(|_| cfg.distributed.sync_actors.is_some());
        (self.cfg, self.cfg_learner) = (cfg, None);
        Ok(())
    }

    /// Whether weights from `learner` are for this actor's config: yes from
    /// the one that showed it, and from another (a restart, a new trial)
    /// only once its config is asked for and found the same. `Err` holds a
    /// different one; `Ok(false)` means no answer yet.
    fn config_holds(&mut self, learner: u64) -> Result<bool, RunConfigMsg> {
        match self.cfg_learner {
            None => {
                self.cfg_learner = Some(learner);
                return Ok(true);
            }
            Some(l) if l == learner => return Ok(true),
            Some(_) => {}
        }
        let got = self.rt.block_on(query_once::<RunConfigMsg>(
            &self.session,
            &self.config_key,
            Duration::from_millis(500),
            DEFAULT_MAX_MESSAGE_BYTES,
        ));
        match got {
            Some(m) if parse_config(&m).is_ok_and(|c| c == self.cfg) => {
                self.cfg_learner = Some(learner);
                Ok(true)
            }
            Some(m) => Err(m),
            None => Ok(false),
        }
    }

    /// Asks the learner for its newest weights (the pull half of delivery).
    fn pull(&self) {
        let got = self.rt.block_on(query_once::<WeightsMsg>(
            &self.session,
            &self.weights_key,
            Duration::from_millis(500),
            DEFAULT_MAX_MESSAGE_BYTES,
        ));
        if let Some(w) = got {
            self.slot.offer(w);
        }
    }

    /// Rollouts until done (`None`), or until a learner with another config
    /// sends weights (`Some`, its config).
    fn run(
        &mut self,
        publish: impl Fn(Vec<u8>) -> Result<()>,
        report: impl Fn(&ActorStatsMsg),
    ) -> Result<Option<RunConfigMsg>> {
        let cfg = self.cfg.clone();
        let cfg = &cfg;
        let EnvDims { obs: obs_dim, actions: n_actions, slots, .. } = env_dims(&cfg.env, cfg.seed)?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed);
        let mut agent = ActorCritic::<f32>::new(obs_dim, n_actions, slots, &cfg.policy, &mut rng)?;
        // The run's seed fixes the problem, this actor's seed only its episodes.
        let mut collector = Collector::new(&cfg.env, cfg.num_envs, cfg.seed, self.seed)?;
        let sync = cfg.distributed.sync_actors.is_some();
        if let Some(state) = &self.resume_state {
            collector.load_state(state).context("this actor's state in the learner's checkpoint")?;
            tracing::info!(actor = self.id, "continuing the episode streams of the checkpoint");
        }
        let mut rollout = Rollout::default();
        // Scores transitions locally with this actor's copy of the module,
        // whose weights arrive with the policy's.
        let mut module: Box<dyn IntrinsicModule> = cfg.intrinsic_module(obs_dim, n_actions)?;
        let mut applied = (0u64, u64::MAX); // (learner id, version) of the weights in `agent`
        let mut refused: Option<(u64, u64)> = None; // the last weights that failed to load
        let mut published: Option<(u64, u64)> = None; // weights of the last trajectory sent
        let mut steps = 0u64;
        let mut last_new_weights = Instant::now();
        let (mut last_report, mut steps_at_report) = (Instant::now(), 0u64);
        let mut recent: Vec<EpisodeStats> = Vec::new();
        let result = loop {
            if self.stop.load(Ordering::SeqCst) || self.max_steps.is_some_and(|m| steps >= m) {
                break Ok(None);
            }
            let (present, since) = {
                let p = self.presence.lock().expect("presence");
                (p.present, p.since)
            };
            if !present {
                if since.elapsed() > self.patience {
                    break Err(anyhow!("no learner for {:?}; giving up", self.patience));
                }
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
            // Weights: push keeps the slot fresh; pull when nothing new came for a while.
            if last_new_weights.elapsed() > Duration::from_secs(1) {
                self.pull();
                last_new_weights = Instant::now();
            }
            // Flow control: stay within `max_in_flight` of the learner's ack. Acks
            // are hints sent with Drop: the wait is bounded (an ack's round trip is
            // ~0.2 ms), so a lost ack or a restarted learner costs at most 50 ms.
            self.acked.wait_window(self.seq, cfg.distributed.max_in_flight, Duration::from_millis(50));
            if sync && published.is_some_and(|p| p == applied) {
                // One trajectory per version: wait for the next one.
                if self.slot.wait_newer(applied.0, applied.1, Duration::from_millis(200)).is_none() {
                    self.pull();
                }
            }
            if let Some(w) = self
                .slot
                .latest()
                .filter(|w| (w.learner, w.version) != applied && Some((w.learner, w.version)) != refused)
            {
                match self.config_holds(w.learner) {
                    Ok(true) => {}
                    Ok(false) => continue,
                    Err(next) => break Ok(Some(next)),
                }
                // Weights that do not load are refused loudly, and the actor
                // goes on with the ones it has rather than stopping.
                let loaded = w
                    .blobs
                    .get("policy")
                    .ok_or_else(|| anyhow!("weights without a `policy` blob"))
                    .and_then(|b| agent.load_blob(b).context("weights do not fit this run's policy"))
                    .and_then(|()| {
                        module.load_blobs(&w.blobs).context("weights do not fit this run's intrinsic module")
                    });
                match loaded {
                    Ok(()) => {
                        applied = (w.learner, w.version);
                        self.failures.clear();
                    }
                    Err(e) => {
                        self.failures.failed(&format!("version {}: {e:#}", w.version));
                        refused = Some((w.learner, w.version));
                    }
                }
                last_new_weights = Instant::now();
            }
            if sync && published.is_some_and(|p| p == applied) {
                continue;
            }

            collector.collect(&agent, cfg.rollout_len, &mut rollout)?;
            intrinsic::score(module.as_mut(), &mut rollout);
            steps += rollout.steps() as u64;
            recent.extend_from_slice(&rollout.episodes);
            let msg = TrajectoryMsg {
                run: self.run.clone(),
                actor: self.id.clone(),
                seq: self.seq,
                learner: applied.0,
                policy_version: applied.1,
                env: cfg.env.id(),
                rollout: std::mem::take(&mut rollout),
                resume_state: sync.then(|| collector.save_state()),
            };
            publish(encode(&msg))?;
            rollout = msg.rollout;
            self.seq = self.seq.saturating_add(1);
            published = Some(applied);

            if last_report.elapsed() > Duration::from_secs(1) {
                let rate = (steps - steps_at_report) as f64 / last_report.elapsed().as_secs_f64();
                report(&self.stats(steps, rate, applied.1, false, std::mem::take(&mut recent)));
                (last_report, steps_at_report) = (Instant::now(), steps);
            }
        };
        if matches!(result, Ok(Some(_))) {
            return result;
        }
        // Say goodbye so the learner logs a leave, not a loss.
        report(&self.stats(steps, 0.0, applied.1, true, recent));
        if result.is_ok() {
            tracing::info!(actor = self.id, env_steps = steps, trajectories = self.seq, "rollouts done");
        }
        result
    }

    fn stats(&self, steps: u64, rate: f64, version: u64, leaving: bool, episodes: Vec<EpisodeStats>) -> ActorStatsMsg {
        ActorStatsMsg {
            run: self.run.clone(),
            actor: self.id.clone(),
            pid: std::process::id(),
            env_steps: steps,
            env_steps_per_s: rate,
            policy_version: version,
            leaving,
            recent_episodes: episodes,
        }
    }
}
