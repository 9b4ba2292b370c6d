//! The trained state a checkpoint holds, and what a resume may change.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use imsm_common::checkpoint::{self, Checkpoint};
use imsm_common::intrinsic::RewardNormaliser;
use imsm_common::rl::EntropyFloor;
use imsm_common::train::{Learner, TrainConfig};
use imsm_common::wire::{Message, WeightsMsg};
use rand::Rng;

/// The trained state: what a checkpoint holds.
pub(super) struct Core {
    pub(super) cfg: TrainConfig,
    pub(super) learner: Learner,
    pub(super) version: u64,
    pub(super) env_steps: u64,
    /// Synchronous mode: each actor's collector state after the trajectory
    /// it last contributed, so a resume continues its episode streams.
    pub(super) actor_states: BTreeMap<String, Vec<u8>>,
    /// Random per process, so actors can tell a restarted learner from an old one.
    pub(super) id: u64,
}

/// Refuses a resume whose config changes what the checkpoint's state is
/// for, naming the field; every other field takes effect.
pub(super) fn check_resumable(stored: &TrainConfig, cfg: &TrainConfig, has_actor_states: bool) -> Result<()> {
    let (s, c) = (&stored.intrinsic, &cfg.intrinsic);
    let fixed = [
        ("env", stored.env != cfg.env, format!("{} -> {}", stored.env.id(), cfg.env.id())),
        (
            "seed",
            stored.seed != cfg.seed,
            format!("{} -> {} (it fixes the problem, e.g. Deep Sea's mapping)", stored.seed, cfg.seed),
        ),
        ("policy", stored.policy != cfg.policy, "the network's shape".into()),
        ("intrinsic.method", s.method != c.method, format!("{:?} -> {:?}", s.method, c.method)),
        (
            "intrinsic (network shape)",
            (&s.hidden, s.latent_dim, s.rnd_dim, s.icm_feature_dim, s.residual, s.learn_sigma)
                != (&c.hidden, c.latent_dim, c.rnd_dim, c.icm_feature_dim, c.residual, c.learn_sigma),
            "hidden, latent_dim, rnd_dim, icm_feature_dim, residual or learn_sigma".into(),
        ),
        (
            "num_envs",
            has_actor_states && stored.num_envs != cfg.num_envs,
            "the checkpointed actor states are for the old value".into(),
        ),
    ];
    match fixed.into_iter().find(|(_, changed, _)| *changed) {
        Some((field, _, detail)) => bail!("--resume cannot change `{field}` ({detail}); start a new run instead"),
        None => Ok(()),
    }
}

impl Core {
    pub(super) fn new(cfg: TrainConfig) -> Result<Self> {
        let learner = Learner::new(&cfg)?;
        Ok(Self { cfg, learner, version: 0, env_steps: 0, actor_states: BTreeMap::new(), id: rand::rng().random() })
    }

    /// A learner for `cfg` carrying on from `ck`. The optimisers keep their
    /// moments and step count but take `cfg`'s hyper-parameters, so `--lr`
    /// on a resume takes effect.
    pub(super) fn restore(ck: Checkpoint, cfg: TrainConfig) -> Result<Self> {
        let mut core = Self::new(cfg)?;
        let l = &mut core.learner;
        let blob = ck.blobs.get("policy").context("checkpoint has no `policy` blob")?;
        l.agent.load_blob(blob).context("the checkpoint's policy")?;
        l.module.load_blobs(&ck.blobs).context("the checkpoint's intrinsic module")?;
        if let Some(adam) = ck.optimisers.get("intrinsic") {
            let adam = adam.clone().with_config(core.cfg.intrinsic.adam.clone());
            l.module.set_optimiser(adam).context("the checkpoint's intrinsic optimiser")?;
        }
        let adam = ck.optimisers.get("policy").context("checkpoint has no `policy` optimiser")?;
        anyhow::ensure!(adam.len() == l.agent.params.len(), "the checkpoint's policy optimiser has the wrong size");
        l.adam = adam.clone().with_config(core.cfg.adam.clone());
        for (name, bytes) in &ck.states {
            match name.split_once('/') {
                None if name == "intrinsic" => {
                    l.module.load_state(bytes).context("the checkpoint's intrinsic state")?
                }
                None if name == "normaliser" => {
                    let n: RewardNormaliser =
                        imsm_common::env::restore(bytes).context("the checkpoint's normaliser")?;
                    l.normaliser = RewardNormaliser { gamma: core.cfg.intrinsic.gamma, ..n };
                }
                None if name == "entropy_floor" => {
                    let f: EntropyFloor = imsm_common::env::restore(bytes).context("the checkpoint's entropy floor")?;
                    l.ent_floor = f.checked().context("the checkpoint's entropy floor")?;
                }
                Some(("actor", id)) => {
                    core.actor_states.insert(id.to_string(), bytes.clone());
                }
                _ => tracing::warn!(state = name, "ignoring an unknown state in the checkpoint"),
            }
        }
        core.version = ck.version;
        core.env_steps = ck.env_steps;
        Ok(core)
    }

    pub(super) fn weights(&self) -> WeightsMsg {
        WeightsMsg {
            run: self.cfg.distributed.run.clone(),
            learner: self.id,
            version: self.version,
            blobs: self.learner.blobs(),
        }
    }

    pub(super) fn checkpoint(&self, dir: &Path) -> Result<()> {
        self.weights().validate().map_err(|e| anyhow::anyhow!("refusing to checkpoint: {e}"))?;
        let mut ck = self.learner.checkpoint(&self.cfg, self.version, self.env_steps)?;
        ck.states.extend(self.actor_states.iter().map(|(id, s)| (format!("actor/{id}"), s.clone())));
        checkpoint::save(dir, &ck)?;
        Ok(())
    }
}
