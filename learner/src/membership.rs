//! Who is in the run: actors' liveliness tokens and their stats reports.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};

use imsm_common::transport::Keys;
use imsm_common::wire::{ActorStatsMsg, decode};
use zenoh::sample::{Sample, SampleKind};

#[derive(Debug, Default)]
pub struct Membership {
    pub alive: BTreeSet<String>,
    pub joins: u64,
    /// Actors that said goodbye before their token went away.
    pub leaves: u64,
    /// Actors whose token vanished without a goodbye: crashed, killed, hung or cut off.
    pub losses: u64,
    leaving: BTreeSet<String>,
    pub env_steps_per_s: BTreeMap<String, f64>,
}

pub type Shared = Arc<Mutex<Membership>>;

/// A membership change, for whoever serves actors individually.
#[derive(Debug)]
pub enum Change {
    Joined(String),
    Gone(String),
}

/// Liveliness callback: a token appeared or vanished.
pub fn on_token(m: &Shared, sample: &Sample, changes: &tokio::sync::mpsc::UnboundedSender<Change>) {
    let actor = Keys::actor_of(sample.key_expr().as_str()).to_string();
    let mut m = m.lock().expect("membership lock");
    match sample.kind() {
        SampleKind::Put => {
            if m.alive.insert(actor.clone()) {
                m.joins += 1;
                tracing::info!(actor, alive = m.alive.len(), "actor joined");
                let _ = changes.send(Change::Joined(actor));
            }
        }
        SampleKind::Delete => {
            if m.alive.remove(&actor) {
                m.env_steps_per_s.remove(&actor);
                let _ = changes.send(Change::Gone(actor.clone()));
                if m.leaving.remove(&actor) {
                    m.leaves += 1;
                    tracing::info!(actor, alive = m.alive.len(), "actor left");
                } else {
                    m.losses += 1;
                    tracing::warn!(actor, alive = m.alive.len(), "actor lost (crashed, killed or unreachable)");
                }
            }
        }
    }
}

/// Stats callback: an actor's periodic report. Only live actors' reports
/// count, and only on their own key, so invented ids cannot grow the maps.
pub fn on_stats(m: &Shared, sample: &Sample, max_bytes: usize) {
    let Ok(s) = decode::<ActorStatsMsg>(&sample.payload().to_bytes(), max_bytes) else { return };
    let mut m = m.lock().expect("membership lock");
    if s.actor != Keys::actor_of(sample.key_expr().as_str()) || !m.alive.contains(&s.actor) {
        return;
    }
    if s.leaving {
        m.leaving.insert(s.actor.clone());
    }
    m.env_steps_per_s.insert(s.actor, s.env_steps_per_s);
}
