//! Metric records, written as JSONL (one JSON object per line) and mirrored
//! to `tracing` with structured fields.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::env::EpisodeStats;
use crate::{Error, Result};

/// One learner update.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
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
    /// Mean return of the last (up to) 20 finished episodes.
    pub mean_return_20: Option<f64>,
    pub episodes: u64,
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
    },
}

impl Record<'_> {
    pub fn episode(env_steps: u64, e: &EpisodeStats) -> Self {
        Record::Episode { env_steps, ret: e.ret, length: e.len, success: e.success }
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
        mean_return_20 = r.mean_return_20.map(|v| format!("{v:.1}")).unwrap_or_default(),
        episodes = r.episodes,
        "update"
    );
}
