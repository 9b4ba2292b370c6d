//! Metric records, written as JSONL (one JSON object per line) and as TensorBoard scalars, and
//! mirrored to `tracing` with structured fields.

pub mod tensorboard;

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::env::EpisodeStats;
use crate::{Error, Result};

/// The binaries' default `RUST_LOG` filter. Gossip scouting is off on
/// purpose (actors must not advertise their loopback locators to each other),
/// and Zenoh's peer router warns about that at every start; we silence it.
/// Zenoh's own info lines (its id, its locators) are left out too: the
/// learner and actors log their endpoints themselves.
pub const DEFAULT_LOG_FILTER: &str = "info,zenoh=warn,zenoh::net::routing::hat::peer=error";

/// One learner update.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct UpdateRecord {
    pub version: u64,
    pub env_steps: u64,
    pub updates_per_s: f64,
    pub env_steps_per_s: f64,
    pub loss: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub grad_norm: f64,
    /// The policy's learning rate in this update (it falls with `anneal_lr`).
    #[serde(default)]
    pub lr: f64,
    /// The weight of the entropy floor's term after this update (`loss.ent_floor`).
    #[serde(default)]
    pub ent_floor_weight: f64,
    /// Mean return of the last (up to) 20 finished episodes.
    pub mean_return_20: Option<f64>,
    /// Fraction of those episodes that met the environment's goal.
    pub success_rate_20: Option<f64>,
    /// Mean raw intrinsic and extrinsic reward per step of the batch.
    pub intrinsic_mean: f64,
    pub extrinsic_mean: f64,
    /// The intrinsic module's main loss (0 without a module).
    pub intrinsic_loss: f64,
    pub episodes: u64,
    /// Seconds since the run (this process) started.
    pub time_s: f64,
    /// Distributed learner only: actors holding a liveliness token.
    pub actors_alive: usize,
    /// Policy lag (versions) of the trajectories in this update.
    pub lag_min: u64,
    pub lag_avg: f64,
    pub lag_max: u64,
    /// Messages waiting in the ingest queue.
    pub queue_depth: usize,
    /// Updates skipped because their loss or gradient was not finite.
    pub skipped_updates: u64,
    /// Rejected messages so far, all reasons.
    pub rejected: u64,
    /// Rejected messages so far, by reason.
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// Trajectory messages decoded so far (trained on or rejected), by live actor.
    pub received_by_actor: BTreeMap<String, u64>,
    /// Trajectories trained on so far, by live actor.
    pub accepted_by_actor: BTreeMap<String, u64>,
    /// Trajectories the full ingest queue dropped unread, by live actor.
    pub dropped_by_actor: BTreeMap<String, u64>,
    /// Actor ids the learner keeps counts for (bounded by `max_tracked_actors`).
    pub tracked_actors: usize,
    /// Last reported env steps/s of each actor.
    pub actor_env_steps_per_s: BTreeMap<String, f64>,
}

/// One JSONL line.
#[derive(Clone, Debug, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Record<'a> {
    Update(&'a UpdateRecord),
    Episode {
        env_steps: u64,
        #[serde(rename = "return")]
        ret: f64,
        length: u32,
        success: bool,
        /// Scenario draws its reset discarded (see `Env::episode_redraws`).
        redraws: u32,
    },
}

impl Record<'_> {
    pub fn episode(env_steps: u64, e: &EpisodeStats) -> Self {
        Record::Episode { env_steps, ret: e.ret, length: e.len, success: e.success, redraws: e.redraws }
    }
}

/// Appends records to a JSONL file, flushing after each update so a tail
/// of the file is always whole lines.
#[derive(Debug)]
pub struct JsonlWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl JsonlWriter {
    pub fn create(path: &Path) -> Result<Self> {
        let file = File::create(path).map_err(|source| Error::Io { path: path.display().to_string(), source })?;
        Ok(Self { path: path.to_owned(), out: BufWriter::new(file) })
    }

    pub fn write(&mut self, rec: &Record<'_>) -> Result<()> {
        let io = |source| Error::Io { path: self.path.display().to_string(), source };
        serde_json::to_writer(&mut self.out, rec).map_err(|e| io(e.into()))?;
        self.out.write_all(b"\n").map_err(io)
    }

    pub fn flush(&mut self) -> Result<()> {
        self.out.flush().map_err(|source| Error::Io { path: self.path.display().to_string(), source })
    }
}

/// Where a run's records go: a JSONL file, a TensorBoard directory, both or neither.
#[derive(Debug, Default)]
pub struct MetricsOut {
    jsonl: Option<JsonlWriter>,
    tensorboard: Option<tensorboard::EventWriter>,
}

impl MetricsOut {
    pub fn create(jsonl: Option<&Path>, tensorboard: Option<&Path>) -> Result<Self> {
        Ok(Self {
            jsonl: jsonl.map(JsonlWriter::create).transpose()?,
            tensorboard: tensorboard.map(tensorboard::EventWriter::create).transpose()?,
        })
    }

    /// An update and the episodes that finished in its batch, episodes first; flushed, so that
    /// either file is whole records at any moment.
    pub fn update(&mut self, rec: &UpdateRecord, episodes: &[EpisodeStats]) -> Result<()> {
        let records = episodes.iter().map(|e| Record::episode(rec.env_steps, e)).chain([Record::Update(rec)]);
        for r in records {
            if let Some(w) = self.jsonl.as_mut() {
                w.write(&r)?;
            }
            if let Some(w) = self.tensorboard.as_mut() {
                let mut scalars = Vec::new();
                flatten(
                    "",
                    &serde_json::to_value(&r).map_err(|e| Error::config("metrics", e.to_string()))?,
                    &mut scalars,
                );
                let kind = if matches!(r, Record::Update(_)) { "update" } else { "episode" };
                let tagged: Vec<(String, f64)> = scalars.into_iter().map(|(k, v)| (format!("{kind}/{k}"), v)).collect();
                w.scalars(rec.env_steps, tagged.iter().map(|(k, v)| (k.as_str(), *v)))?;
            }
        }
        self.jsonl.as_mut().map_or(Ok(()), JsonlWriter::flush)?;
        self.tensorboard.as_mut().map_or(Ok(()), tensorboard::EventWriter::flush)
    }
}

/// Every number and flag of a JSON record, nested keys joined by `/`: the JSONL line's fields as
/// TensorBoard tags. Strings (the record's `kind`) and nulls have no scalar.
fn flatten(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, f64)>) {
    use serde_json::Value;
    let key = |k: &str| if prefix.is_empty() { k.to_owned() } else { format!("{prefix}/{k}") };
    match v {
        Value::Object(m) => m.iter().for_each(|(k, v)| flatten(&key(k), v, out)),
        Value::Number(n) => out.extend(n.as_f64().map(|x| (prefix.to_owned(), x))),
        Value::Bool(b) => out.push((prefix.to_owned(), f64::from(u8::from(*b)))),
        Value::Null | Value::String(_) | Value::Array(_) => {}
    }
}

/// Emits an update on the `imsm::metrics` tracing target with one field per metric.
pub fn trace_update(r: &UpdateRecord) {
    tracing::info!(
        target: "imsm::metrics",
        version = r.version,
        env_steps = r.env_steps,
        updates_per_s = format_args!("{:.1}", r.updates_per_s),
        env_steps_per_s = format_args!("{:.0}", r.env_steps_per_s),
        loss = format_args!("{:.4}", r.loss),
        value_loss = format_args!("{:.4}", r.value_loss),
        entropy = format_args!("{:.4}", r.entropy),
        grad_norm = format_args!("{:.3}", r.grad_norm),
        mean_return_20 = r.mean_return_20.map(|v| format!("{v:.3}")).unwrap_or_default(),
        success_rate_20 = r.success_rate_20.map(|v| format!("{v:.2}")).unwrap_or_default(),
        episodes = r.episodes,
        actors = r.actors_alive,
        lag_max = r.lag_max,
        queue = r.queue_depth,
        rejected = r.rejected,
        "update"
    );
}
