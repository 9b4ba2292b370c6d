//! What the learner knows of each actor: its ack, what it sent, what was
//! trained on and what the full queue dropped, plus rejections by reason.
//!
//! Shared by the Zenoh receive callback (drops) and the training thread
//! (everything else). It is bounded: entries of actors that left are pruned
//! after a grace period, and at most `cap` ids are tracked, so a peer that
//! invents ids cannot grow it.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use imsm_common::wire::AcksMsg;

#[derive(Clone, Debug)]
pub struct ActorEntry {
    /// One past the highest sequence number consumed (decoded or dropped).
    pub ack: u64,
    /// Trajectory messages decoded, trained on or not.
    pub received: u64,
    /// Trajectories trained on.
    pub accepted: u64,
    /// Trajectories the full queue dropped unread.
    pub dropped: u64,
    last_seen: Instant,
}

#[derive(Debug)]
pub struct Ledger {
    actors: BTreeMap<String, ActorEntry>,
    pub rejected: BTreeMap<&'static str, u64>,
    cap: usize,
    grace: Duration,
    /// Actors holding a liveliness token: never evicted to make room.
    alive: BTreeSet<String>,
}

pub type SharedLedger = Arc<Mutex<Ledger>>;

impl Ledger {
    pub fn new(cap: usize, grace: Duration) -> Self {
        Self { actors: BTreeMap::new(), rejected: BTreeMap::new(), cap: cap.max(1), grace, alive: BTreeSet::new() }
    }

    pub fn shared(cap: usize, grace: Duration) -> SharedLedger {
        Arc::new(Mutex::new(Self::new(cap, grace)))
    }

    pub fn tracked(&self) -> usize {
        self.actors.len()
    }

    pub fn total_rejected(&self) -> u64 {
        self.rejected.values().sum()
    }

    pub fn reject(&mut self, reason: &'static str) {
        *self.rejected.entry(reason).or_default() += 1;
    }

    fn entry(&mut self, actor: &str) -> &mut ActorEntry {
        let now = Instant::now();
        if !self.actors.contains_key(actor) && self.actors.len() >= self.cap {
            // Full: forget the id heard from least recently that is not a live
            // actor's. (Invented ids can arrive faster than any live actor
            // writes, so recency alone would evict the live ones.)
            let alive = &self.alive;
            let victim = self
                .actors
                .iter()
                .filter(|(id, _)| !alive.contains(*id))
                .min_by_key(|(_, e)| e.last_seen)
                .or_else(|| self.actors.iter().min_by_key(|(_, e)| e.last_seen))
                .map(|(k, _)| k.clone());
            if let Some(v) = victim {
                self.actors.remove(&v);
            }
        }
        let e = self.actors.entry(actor.to_string()).or_insert(ActorEntry {
            ack: 0,
            received: 0,
            accepted: 0,
            dropped: 0,
            last_seen: now,
        });
        e.last_seen = now;
        e
    }

    /// A decoded message: its slot in the actor's window is free.
    pub fn received(&mut self, actor: &str, seq: u64) {
        let e = self.entry(actor);
        e.ack = e.ack.max(seq.saturating_add(1));
        e.received += 1;
    }

    /// A message the full queue dropped: counted, and its slot freed too, so
    /// the actor's flow control learns of it through the next ack.
    pub fn dropped(&mut self, actor: &str, seq: u64) {
        let e = self.entry(actor);
        e.ack = e.ack.max(seq.saturating_add(1));
        e.dropped += 1;
        self.reject("queue_full");
    }

    pub fn accepted(&mut self, actor: &str) {
        self.entry(actor).accepted += 1;
    }

    /// The actors that hold a liveliness token now.
    pub fn set_alive(&mut self, alive: &BTreeSet<String>) {
        if self.alive != *alive {
            self.alive = alive.clone();
        }
    }

    /// Forgets actors that are not alive and were not heard from for the grace period.
    pub fn prune(&mut self, alive: &BTreeSet<String>) {
        let grace = self.grace;
        self.actors.retain(|id, e| alive.contains(id) || e.last_seen.elapsed() < grace);
    }

    /// Acks for the live actors only.
    pub fn acks(&self, run: &str, alive: &BTreeSet<String>) -> AcksMsg {
        let live = || self.actors.iter().filter(|(id, _)| alive.contains(*id));
        AcksMsg {
            run: run.to_string(),
            acks: live().map(|(id, e)| (id.clone(), e.ack)).collect(),
            dropped: live().filter(|(_, e)| e.dropped > 0).map(|(id, e)| (id.clone(), e.dropped)).collect(),
        }
    }

    /// One field of the live actors' entries, for the metrics.
    pub fn live(&self, alive: &BTreeSet<String>, f: impl Fn(&ActorEntry) -> u64) -> BTreeMap<String, u64> {
        self.actors.iter().filter(|(id, _)| alive.contains(*id)).map(|(id, e)| (id.clone(), f(e))).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ledger_is_bounded_and_forgets_departed_actors() {
        let mut l = Ledger::new(3, Duration::ZERO);
        let alive = BTreeSet::from(["a".to_string()]);
        l.set_alive(&alive);
        l.received("a", 4);
        for i in 0..1000 {
            l.received(&format!("spoof-{i}"), 0);
        }
        assert_eq!(l.tracked(), 3);
        l.dropped("a", 9);
        let acks = l.acks("r", &alive);
        assert_eq!(acks.acks, BTreeMap::from([("a".to_string(), 10)]));
        assert_eq!(acks.dropped["a"], 1);
        assert_eq!(l.live(&alive, |e| e.received)["a"], 1, "a flood of new ids evicted a live actor");
        l.prune(&alive);
        assert_eq!(l.tracked(), 1, "departed ids past the grace period are pruned");
        assert_eq!(l.rejected["queue_full"], 1);
    }
}
