//! Learner checkpoints, written atomically.
//!
//! A checkpoint is written to a temporary file, fsynced, renamed over
//! `checkpoint.bin` and the directory fsynced. A crash at any point leaves
//! either the old checkpoint or the new one, never a torn file. A checksum
//! over the body catches anything else (a copy gone wrong, a full disk).

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::nn::Adam;
use crate::nn::Blob;
use crate::{Error, Result};

pub const FILE_NAME: &str = "checkpoint.bin";
const MAGIC: &[u8; 8] = b"IMSMCKPT";
const FORMAT: u32 = 2;

/// Everything needed to continue training exactly where it stopped.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Checkpoint {
    pub version: u64,
    pub env_steps: u64,
    /// The run's config as TOML, as it ran.
    pub config_toml: String,
    /// Model parameters by name, as in the weights message.
    pub blobs: BTreeMap<String, Blob>,
    /// Optimiser state by model name.
    pub optimisers: BTreeMap<String, Adam<f32>>,
    /// Everything else a bit-exact resume needs, by name, as bytes: the
    /// intrinsic module's RNG and statistics (`intrinsic`), the reward
    /// normaliser (`normaliser`), and in synchronous mode each actor's
    /// collector state (`actor/<id>`).
    pub states: BTreeMap<String, Vec<u8>>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> Error + '_ {
    move |source| Error::Io { path: path.display().to_string(), source }
}

/// FNV-1a, 64 bit: enough to detect damage, not meant against tampering.
fn checksum(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

/// Writes `bytes` to `dir/name` so that readers see the old or the new file, never a mix.
pub fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<PathBuf> {
    fs::create_dir_all(dir).map_err(io_err(dir))?;
    let path = dir.join(name);
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
    f.write_all(bytes).map_err(io_err(&tmp))?;
    f.sync_all().map_err(io_err(&tmp))?;
    drop(f);
    fs::rename(&tmp, &path).map_err(io_err(&path))?;
    // Persist the rename itself.
    File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir))?;
    Ok(path)
}

pub fn save(dir: &Path, ck: &Checkpoint) -> Result<PathBuf> {
    let body = bincode::serde::encode_to_vec(ck, bincode::config::standard()).expect("encoding into a Vec");
    let mut bytes = Vec::with_capacity(body.len() + 20);
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&FORMAT.to_le_bytes());
    bytes.extend_from_slice(&checksum(&body).to_le_bytes());
    bytes.extend_from_slice(&body);
    write_atomic(dir, FILE_NAME, &bytes)
}

pub fn load(dir: &Path) -> Result<Checkpoint> {
    let path = dir.join(FILE_NAME);
    let bytes = fs::read(&path).map_err(io_err(&path))?;
    let bad = |reason: String| Error::Checkpoint { path: path.display().to_string(), reason };
    if bytes.len() < 20 || &bytes[..8] != MAGIC {
        return Err(bad("not a checkpoint file".into()));
    }
    let format = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if format != FORMAT {
        return Err(bad(format!("format {format}, this build reads {FORMAT}")));
    }
    let sum = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes"));
    let body = &bytes[20..];
    if checksum(body) != sum {
        return Err(bad("checksum mismatch: the file is damaged".into()));
    }
    let (ck, _): (Checkpoint, usize) = bincode::serde::decode_from_slice(body, bincode::config::standard())
        .map_err(|e| bad(format!("undecodable: {e}")))?;
    Ok(ck)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::{AdamConfig, Params};
    use rand::{Rng, SeedableRng};

    fn sample() -> Checkpoint {
        let mut p = Params::<f32>::new();
        p.alloc("w", &[3]);
        let mut adam = Adam::new(AdamConfig::default(), 3);
        adam.step(&mut p.values, &[1.0, -2.0, 0.5]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let _: u64 = rng.random();
        Checkpoint {
            version: 12,
            env_steps: 3456,
            config_toml: "seed = 1\n".into(),
            blobs: BTreeMap::from([("policy".into(), Blob { layout: p.layout().clone(), values: p.values.clone() })]),
            optimisers: BTreeMap::from([("policy".into(), adam)]),
            states: BTreeMap::from([("rng".into(), crate::env::snapshot(&rng))]),
        }
    }

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("imsm-ckpt-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn round_trip_restores_optimiser_and_rng() {
        let dir = scratch("rt");
        let ck = sample();
        save(&dir, &ck).unwrap();
        let mut back = load(&dir).unwrap();
        assert_eq!(back.version, 12);
        assert_eq!(back.blobs, ck.blobs);
        // The restored optimiser and RNG continue exactly as the originals would.
        let (mut a, mut b) = (ck.optimisers["policy"].clone(), back.optimisers.remove("policy").unwrap());
        let (mut pa, mut pb) = (vec![0.0f32; 3], vec![0.0f32; 3]);
        a.step(&mut pa, &[0.3, 0.3, 0.3]);
        b.step(&mut pb, &[0.3, 0.3, 0.3]);
        assert_eq!(pa, pb);
        let restore = |c: &Checkpoint| -> rand_chacha::ChaCha8Rng { crate::env::restore(&c.states["rng"]).unwrap() };
        let (mut ra, mut rb) = (restore(&ck), restore(&back));
        assert_eq!(ra.random::<u64>(), rb.random::<u64>());
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn damaged_or_foreign_files_are_rejected_with_the_path() {
        let dir = scratch("bad");
        let path = save(&dir, &sample()).unwrap();
        let good = fs::read(&path).unwrap();
        for (i, bytes) in [good[..good.len() / 2].to_vec(), b"hello".to_vec(), {
            let mut b = good.clone();
            let last = b.len() - 1;
            b[last] ^= 1;
            b
        }]
        .into_iter()
        .enumerate()
        {
            fs::write(&path, bytes).unwrap();
            let e = load(&dir).unwrap_err().to_string();
            assert!(e.contains(FILE_NAME), "case {i}: {e}");
        }
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_torn_temporary_file_does_not_replace_the_checkpoint() {
        // A writer killed mid-write leaves only its temp file behind.
        let dir = scratch("torn");
        save(&dir, &sample()).unwrap();
        fs::write(dir.join(format!(".{FILE_NAME}.tmp-999")), b"IMSMCKPT partial").unwrap();
        assert_eq!(load(&dir).unwrap().version, 12);
        let _ = fs::remove_dir_all(&dir);
    }
}
