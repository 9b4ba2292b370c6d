//! Zenoh transport benchmarks on loopback, each against a baseline measured
//! in the same run:
//!
//! 1. Ingest: a synthetic actor publishes ~64 KiB trajectories as fast as it
//!    can, one put at a time; they are received through the learner's path
//!    (a non-blocking callback into a bounded queue, a consumer thread,
//!    decode, validate). Baseline: raw pub→sub of the
//!    same bytes into a callback that only counts them.
//! 2. Weights: latency from the learner's put to the actor having decoded,
//!    validated and loaded the weights, at 100 kB and 1 MB (p50/p99), one
//!    message in flight at a time.
//!
//! `cargo bench -p imsm-tests --bench transport`

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant};

use imsm_common::env::EpisodeStats;
use imsm_common::nn::Blob;
use imsm_common::nn::Params;
use imsm_common::rl::Rollout;
use imsm_common::transport::{Endpoints, zenoh_config};
use imsm_common::wire::{TrajectoryMsg, WeightsMsg, decode, encode};
use zenoh::Wait;
use zenoh::qos::CongestionControl;

fn sessions(port: u16) -> (zenoh::Session, zenoh::Session) {
    let ep = format!("tcp/127.0.0.1:{port}");
    let a = zenoh::open(zenoh_config(&Endpoints { listen: vec![ep.clone()], ..Default::default() }).unwrap())
        .wait()
        .unwrap();
    let b = zenoh::open(
        zenoh_config(&Endpoints { listen: vec!["tcp/127.0.0.1:0".into()], connect: vec![ep], ..Default::default() })
            .unwrap(),
    )
    .wait()
    .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    (a, b)
}

fn port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A valid trajectory message of about `kib` KiB (M = 8, T = 32).
fn trajectory(kib: usize) -> Vec<u8> {
    let (m, t) = (8, 32);
    let n = m * t;
    let obs_dim = (kib * 1024 / 4 / n).max(1);
    let rollout = Rollout {
        num_envs: m,
        len: t,
        obs_dim,
        obs: (0..n * obs_dim).map(|i| (i % 97) as f32 * 0.01).collect(),
        actions: vec![1; n],
        masks: vec![],
        rewards: vec![1.0; n],
        intrinsic: vec![0.0; n],
        behaviour_logp: vec![-0.69; n],
        terminated: vec![false; n],
        truncated: vec![false; n],
        final_obs: vec![],
        bootstrap_obs: vec![0.0; m * obs_dim],
        episodes: vec![EpisodeStats { ret: 10.0, len: 10, success: false, redraws: 0 }],
    };
    encode(&TrajectoryMsg {
        run: "bench".into(),
        actor: "a".into(),
        seq: 0,
        learner: 0,
        policy_version: 0,
        env: "x".into(),
        rollout,
        resume_state: None,
    })
}

/// MB/s of `n` messages of `payload` consumed from pub to sub, and how many
/// the full queue dropped; `learner_path` chooses the receiver.
fn throughput(payload: &[u8], n: u64, learner_path: bool) -> (f64, u64) {
    let (tx_side, rx_side) = sessions(port());
    let key = "imsm/bench/traj/a";
    let received = Arc::new(AtomicU64::new(0));
    let dropped = Arc::new(AtomicU64::new(0));
    let (done_tx, done_rx) = mpsc::channel();
    // The learner's path: a callback that never blocks hands samples to a
    // bounded queue (it would drop, counted, when full); a consumer decodes.
    let _keep = if learner_path {
        let (q_tx, q_rx) = mpsc::sync_channel::<zenoh::sample::Sample>(8);
        let (r, d, done) = (received.clone(), dropped.clone(), done_tx.clone());
        let sub = rx_side
            .declare_subscriber(key)
            .callback(move |s| {
                if q_tx.try_send(s).is_err() && d.fetch_add(1, Ordering::SeqCst) + 1 + r.load(Ordering::SeqCst) == n {
                    let _ = done.send(Instant::now());
                }
            })
            .wait()
            .unwrap();
        let (r, d) = (received.clone(), dropped.clone());
        std::thread::spawn(move || {
            while let Ok(s) = q_rx.recv() {
                let msg: TrajectoryMsg = decode(&s.payload().to_bytes(), 64 << 20).expect("valid");
                std::hint::black_box(&msg);
                if r.fetch_add(1, Ordering::SeqCst) + 1 + d.load(Ordering::SeqCst) == n {
                    let _ = done_tx.send(Instant::now());
                }
            }
        });
        Some(sub)
    } else {
        let r = received.clone();
        let sub = rx_side
            .declare_subscriber(key)
            .callback(move |s| {
                std::hint::black_box(s.payload().len());
                if r.fetch_add(1, Ordering::SeqCst) + 1 == n {
                    let _ = done_tx.send(Instant::now());
                }
            })
            .wait()
            .unwrap();
        Some(sub)
    };
    std::thread::sleep(Duration::from_millis(500));
    let publisher = tx_side.declare_publisher(key).congestion_control(CongestionControl::Block).wait().unwrap();
    let start = Instant::now();
    for _ in 0..n {
        publisher.put(payload.to_vec()).wait().unwrap();
    }
    let end = done_rx.recv_timeout(Duration::from_secs(120)).expect("all messages received");
    let secs = (end - start).as_secs_f64();
    let _ = (tx_side.close().wait(), rx_side.close().wait());
    let consumed = received.load(Ordering::SeqCst);
    (payload.len() as f64 * consumed as f64 / secs / 1e6, dropped.load(Ordering::SeqCst))
}

/// (p50, p99) in µs from put to weights loaded.
fn weights_latency(bytes: usize, rounds: usize) -> (f64, f64) {
    let (tx_side, rx_side) = sessions(port());
    let mut params = Params::<f32>::new();
    params.alloc("w", &[bytes / 4]);
    let blob = Blob { layout: params.layout().clone(), values: vec![0.01; bytes / 4] };
    let mut msg =
        WeightsMsg { run: "bench".into(), learner: 1, version: 0, blobs: BTreeMap::from([("policy".into(), blob)]) };
    let (tx, rx) = mpsc::channel();
    let layout = params.layout().clone();
    let params = std::sync::Mutex::new(params);
    let _sub = rx_side
        .declare_subscriber("imsm/bench/weights/to/a")
        .callback(move |s| {
            let w: WeightsMsg = decode(&s.payload().to_bytes(), 64 << 20).expect("valid");
            params.lock().unwrap().load(&layout, &w.blobs["policy"].values).expect("fits");
            let _ = tx.send(w.version);
        })
        .wait()
        .unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let publisher = tx_side
        .declare_publisher("imsm/bench/weights/to/a")
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .unwrap();
    let mut lat = Vec::with_capacity(rounds);
    for v in 0..(rounds + 20) as u64 {
        msg.version = v;
        let bytes = encode(&msg);
        let t = Instant::now();
        publisher.put(bytes).wait().unwrap();
        let got = rx.recv_timeout(Duration::from_secs(5)).expect("weights delivered");
        assert_eq!(got, v);
        if v >= 20 {
            lat.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    lat.sort_by(f64::total_cmp);
    let _ = (tx_side.close().wait(), rx_side.close().wait());
    (lat[lat.len() / 2], lat[lat.len() * 99 / 100])
}

fn main() {
    let payload = trajectory(64);
    let n = 4000;
    println!("ingest payload_bytes={} messages={n}", payload.len());
    // Five interleaved pairs: one run here varies by tens of percent.
    let mut ratios = Vec::new();
    for round in 1..=5 {
        let (raw, _) = throughput(&payload, n, false);
        let (ingest, dropped) = throughput(&payload, n, true);
        ratios.push(ingest / raw);
        println!(
            "ingest round={round} raw_mb_per_s={raw:.0} learner_path_mb_per_s={ingest:.0} dropped={dropped} ratio={:.2}",
            ingest / raw
        );
    }
    ratios.sort_by(f64::total_cmp);
    println!("ingest ratio median={:.2} min={:.2} max={:.2}", ratios[2], ratios[0], ratios[4]);
    for bytes in [100_000, 1_000_000] {
        let (p50, p99) = weights_latency(bytes, 1000);
        println!("weights bytes={bytes} p50_us={p50:.0} p99_us={p99:.0}");
    }
}
