//! `learner export`: a trained policy as a `.npz` that numpy alone can run
//! (`scripts/tools/run-policy.py`). It holds every tensor by name, a `meta`
//! JSON with the networks' structure and the observation's layout, and
//! `check.*` rows (observations from the environment with the Rust policy's
//! logits and values) that a reader can compare its forward pass against.

use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::PathBuf;

use anyhow::{Context, Result, bail, ensure};
use clap::Args;
use imsm_common::agent::{AcCache, ActorCritic};
use imsm_common::nn::Blob;
use imsm_common::train::{EnvDims, TrainConfig, env_dims};
use npyz::WriterBuilder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use zip::write::SimpleFileOptions;

use crate::policy::load_checkpoint;

/// The `meta` JSON's format, raised when a reader would misread a file.
const FORMAT_VERSION: u32 = 1;

#[derive(Debug, Args)]
pub struct ExportArgs {
    /// The checkpoint directory of a `learner run` or `learner train`.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Where to write the `.npz`.
    #[arg(long)]
    out: PathBuf,
    /// Observations to store with the Rust policy's outputs (`check.*`), from
    /// episodes seeded 1 000 001 on, which no training run uses.
    #[arg(long, default_value_t = 16)]
    check_rows: usize,
}

pub fn run(a: ExportArgs) -> Result<()> {
    let (cfg, blob) = load_checkpoint(&a.checkpoint)?;
    let mut out = BufWriter::new(File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?);
    export(&cfg, &blob, a.check_rows, &mut out).with_context(|| format!("exporting to {}", a.out.display()))?;
    out.into_inner().map_err(|e| e.into_error())?.sync_all()?;
    println!("wrote {} ({} tensors, {} check rows)", a.out.display(), blob.layout.tensors().len(), a.check_rows);
    Ok(())
}

/// Writes the policy trained with `cfg` (its parameters in `blob`) as an npz to `w`.
pub fn export<W: Write + Seek>(cfg: &TrainConfig, blob: &Blob, check_rows: usize, w: W) -> Result<()> {
    let EnvDims { obs: obs_dim, actions, slots, masked } = env_dims(&cfg.env, cfg.seed)?;
    let mut agent = ActorCritic::new(obs_dim, actions, slots, &cfg.policy, &mut ChaCha8Rng::seed_from_u64(0))?;
    agent.load_blob(blob).context("the checkpoint's policy does not fit its own environment")?;
    let mut env = cfg.env.make(cfg.seed)?;
    let parts = env.observation_parts();
    let per = slots.map_or(obs_dim, |s| s.block + s.tail);
    let sum: usize = parts.iter().map(|p| p.1).sum();
    ensure!(sum == per, "{}'s observation parts sum to {sum}, its layout to {per}", cfg.env.id());

    // Observations along a random walk through held-out episodes.
    let (mut obs, mut rows, mut masks) = (vec![0.0; obs_dim], Vec::new(), Vec::new());
    let mut mask = vec![true; actions];
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut episode = 1_000_001;
    env.reset(Some(episode), &mut obs);
    for _ in 0..check_rows {
        mask.fill(true);
        if masked {
            env.action_mask(&mut mask);
        }
        rows.extend_from_slice(&obs);
        masks.extend(mask.iter().map(|&m| u8::from(m)));
        let valid: Vec<usize> = (0..actions).filter(|&i| mask[i]).collect();
        let step = env.step(valid[rng.random_range(0..valid.len())], &mut obs);
        if step.terminated || step.truncated {
            episode += 1;
            env.reset(Some(episode), &mut obs);
        }
    }
    let mut cache = AcCache::default();
    let (logits, values) = agent.forward(&rows, check_rows, &mut cache);
    let (logits, values) = (logits.to_vec(), values.to_vec());

    let (actor, critic) = agent.spec();
    // Offsets into the flat observation; a slot's parts are slot 0's, and
    // repeat every `block` features for each of the `slots`.
    let (mut offset, mut observation) = (0, Vec::new());
    for &(name, len) in &parts {
        let repeats = slots.filter(|s| offset < s.block).map_or(1, |s| s.slots);
        observation.push(json!({ "name": name, "offset": offset, "len": len, "repeats": repeats }));
        offset += len;
        if let Some(s) = slots.filter(|s| offset == s.block) {
            offset = s.slots * s.block;
        }
    }
    let meta = json!({
        "format": "imsm-policy",
        "version": FORMAT_VERSION,
        "env": cfg.env.id(),
        "env_config": toml::to_string(&cfg.env)?,
        "obs_dim": obs_dim,
        "n_actions": actions,
        "masked": masked,
        "slots": slots,
        "observation": observation,
        "actor": actor,
        "critic": critic,
        "outputs": "actor(obs) gives the logits (n × n_actions); critic(obs)[:, 0] the value",
    });

    let mut zip = zip::ZipWriter::new(w);
    let stored = SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for t in blob.layout.tensors() {
        array(&mut zip, stored, &t.name, &t.shape, &blob.values[t.range()])?;
    }
    array(&mut zip, stored, "check.obs", &[check_rows, obs_dim], &rows)?;
    array(&mut zip, stored, "check.logits", &[check_rows, actions], &logits)?;
    array(&mut zip, stored, "check.values", &[check_rows], &values)?;
    array(&mut zip, stored, "check.mask", &[check_rows, actions], &masks)?;
    let text = serde_json::to_vec_pretty(&meta)?;
    zip.start_file("meta.json", stored)?;
    zip.write_all(&text)?;
    zip.finish()?;
    Ok(())
}

/// One `name.npy` entry, as `numpy.savez` names them.
fn array<W, T>(zip: &mut zip::ZipWriter<W>, opts: SimpleFileOptions, name: &str, shape: &[usize], v: &[T]) -> Result<()>
where
    W: Write + Seek,
    T: npyz::AutoSerialize + Copy,
{
    if name.contains('/') || name.ends_with(".npy") {
        bail!("tensor name {name:?} cannot be an npz entry");
    }
    zip.start_file(format!("{name}.npy"), opts)?;
    let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
    let mut npy = npyz::WriteOptions::new().default_dtype().shape(&shape).writer(&mut *zip).begin_nd()?;
    npy.extend(v.iter().copied())?;
    npy.finish()?;
    Ok(())
}
