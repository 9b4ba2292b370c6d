//! Test helper: asks a learner for its run config through Zenoh every 100 ms
//! and prints one line per query, `<seconds since start> <reply latency ms>`
//! or `<seconds> none`. The cluster test runs it beside the learner to see
//! whether the learner stays responsive while actors are cut off.
//!
//!   zenoh-probe <client-connect-endpoint> <run>

use std::io::Write;
use std::time::{Duration, Instant};

fn main() {
    let mut args = std::env::args().skip(1);
    let (Some(connect), Some(run)) = (args.next(), args.next()) else {
        eprintln!("usage: zenoh-probe <connect-endpoint> <run>");
        std::process::exit(2);
    };
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("runtime");
    rt.block_on(async move {
        let mut cfg = zenoh::Config::default();
        for (k, v) in [
            ("mode", "\"client\"".to_string()),
            ("connect/endpoints", format!("[\"{connect}\"]")),
            ("scouting/multicast/enabled", "false".into()),
            ("scouting/gossip/enabled", "false".into()),
            ("connect/timeout_ms", "-1".into()),
        ] {
            cfg.insert_json5(k, &v).unwrap_or_else(|e| panic!("{k}: {e}"));
        }
        let session = zenoh::open(cfg).await.expect("open zenoh session");
        let key = format!("imsm/{run}/config");
        let start = Instant::now();
        loop {
            let t = Instant::now();
            let replies = session.get(&key).timeout(Duration::from_secs(5)).await.expect("get");
            let answered = matches!(replies.recv_async().await, Ok(r) if r.result().is_ok());
            let at = start.elapsed().as_secs_f64();
            let mut out = std::io::stdout().lock();
            let _ = if answered {
                writeln!(out, "{at:.3} {:.1}", t.elapsed().as_secs_f64() * 1e3)
            } else {
                writeln!(out, "{at:.3} none")
            };
            let _ = out.flush();
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    });
}
