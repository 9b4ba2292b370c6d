//! The actor's side of the learner connection: fetching by query with
//! bounded backoff, and the newest-weights slot that pushes and pulls feed.

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use imsm_common::wire::{Message, WeightsMsg, decode};

/// Queries `key` once; the first reply that decodes, if any.
pub async fn query_once<M: Message>(
    session: &zenoh::Session,
    key: &str,
    timeout: Duration,
    max_bytes: usize,
) -> Option<M> {
    let replies = session.get(key).timeout(timeout).await.ok()?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            match decode::<M>(&sample.payload().to_bytes(), max_bytes) {
                Ok(m) => return Some(m),
                Err(e) => tracing::warn!(key, error = %e, "bad reply"),
            }
        }
    }
    None
}

/// Queries `key` until a learner answers, backing off from 100 ms to 2 s,
/// for at most `patience`.
pub async fn fetch<M: Message>(session: &zenoh::Session, key: &str, patience: Duration, max_bytes: usize) -> Result<M> {
    let deadline = Instant::now() + patience;
    let mut backoff = Duration::from_millis(100);
    loop {
        if let Some(m) = query_once(session, key, Duration::from_secs(1), max_bytes).await {
            return Ok(m);
        }
        if Instant::now() + backoff > deadline {
            bail!("no learner answered on {key} within {patience:?}");
        }
        tracing::debug!(key, ?backoff, "no learner yet; retrying");
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(2));
    }
}

/// The learner's ack for this actor: one past the highest sequence number it
/// has consumed. The rollout thread sleeps on it instead of polling.
#[derive(Debug, Default)]
pub struct Ack {
    value: Mutex<u64>,
    changed: Condvar,
    dropped: Mutex<(u64, Option<Instant>)>,
}

impl Ack {
    /// A new ack, with how many of this actor's trajectories the learner's
    /// full queue has dropped so far (said at most every 10 s).
    pub fn raise(&self, v: u64, dropped: u64) {
        let mut cur = self.value.lock().expect("ack");
        if v > *cur {
            *cur = v;
            self.changed.notify_all();
        }
        drop(cur);
        let mut d = self.dropped.lock().expect("ack");
        if dropped > d.0 && d.1.is_none_or(|t| t.elapsed() > Duration::from_secs(10)) {
            tracing::warn!(dropped, "the learner's queue is full: it dropped some of this actor's trajectories");
            d.1 = Some(Instant::now());
        }
        d.0 = d.0.max(dropped);
    }

    /// Waits up to `timeout` until fewer than `window` of `sent` messages are unacknowledged.
    pub fn wait_window(&self, sent: u64, window: u64, timeout: Duration) {
        let cur = self.value.lock().expect("ack");
        let _ = self.changed.wait_timeout_while(cur, timeout, |acked| sent.saturating_sub(*acked) >= window);
    }
}

/// Keeps only the newest weights. A different learner id means a restarted
/// learner, whose versions may repeat or go back, so it always wins.
#[derive(Debug, Default)]
pub struct WeightsSlot {
    latest: Mutex<Option<Arc<WeightsMsg>>>,
    changed: Condvar,
}

impl WeightsSlot {
    pub fn offer(&self, w: WeightsMsg) -> bool {
        let mut cur = self.latest.lock().expect("weights slot");
        let newer = cur.as_ref().is_none_or(|c| c.learner != w.learner || w.version > c.version);
        if newer {
            *cur = Some(Arc::new(w));
            self.changed.notify_all();
        }
        newer
    }

    pub fn latest(&self) -> Option<Arc<WeightsMsg>> {
        self.latest.lock().expect("weights slot").clone()
    }

    /// Waits up to `timeout` for weights other than (`learner`, `version`).
    pub fn wait_newer(&self, learner: u64, version: u64, timeout: Duration) -> Option<Arc<WeightsMsg>> {
        let cur = self.latest.lock().expect("weights slot");
        let (cur, _) = self
            .changed
            .wait_timeout_while(cur, timeout, |c| {
                c.as_ref().is_none_or(|w| w.learner == learner && w.version <= version)
            })
            .expect("weights slot");
        cur.as_ref().filter(|w| w.learner != learner || w.version > version).cloned()
    }
}

/// Weights that failed to decode or load. Each failure is an error in the
/// log, at most once a second, with the count and the reason: an actor that
/// keeps rolling out stale weights must say so loudly.
#[derive(Debug, Default)]
pub struct LoadFailures {
    state: Mutex<(u64, Option<Instant>)>,
}

impl LoadFailures {
    pub fn failed(&self, why: &str) {
        let mut s = self.state.lock().expect("load failures");
        s.0 += 1;
        if s.1.is_none_or(|t| t.elapsed() > Duration::from_secs(1)) {
            s.1 = Some(Instant::now());
            tracing::error!(
                failures = s.0,
                reason = why,
                "cannot use the learner's weights; still rolling out older ones"
            );
        }
    }

    pub fn clear(&self) {
        self.state.lock().expect("load failures").0 = 0;
    }
}
