//! Concrete environments and the config that names them.

pub mod cartpole;
pub mod deep_sea;
pub mod power;
pub mod threat;

use serde::{Deserialize, Serialize};

use crate::env::{Env, Physics};
use crate::intrinsic::PhysicsConfig;
use crate::{Error, Result};

pub use cartpole::CartPole;
pub use deep_sea::DeepSea;
pub use power::{PowerConfig, PowerEnv};
pub use threat::{ThreatConfig, ThreatEnv};

/// What a finished episode of an environment can look like: reported
/// episode statistics outside these come from a broken or hostile actor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeLimits {
    pub max_len: u32,
    pub min_return: f64,
    pub max_return: f64,
}

impl EpisodeLimits {
    pub fn admits(&self, e: &crate::env::EpisodeStats) -> bool {
        e.len >= 1 && e.len <= self.max_len && e.ret >= self.min_return && e.ret <= self.max_return
    }
}

/// Which environment a run uses, as written in a run's TOML `[env]` table.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "snake_case", deny_unknown_fields)]
pub enum EnvConfig {
    #[default]
    Cartpole,
    DeepSea {
        size: usize,
        /// Seed of the per-cell action mapping; defaults to the run seed.
        #[serde(default)]
        mapping_seed: Option<u64>,
    },
    /// A UAV's sensor over an unknown threat field; see [`threat`].
    Threat(ThreatConfig),
    /// Observability restoration in a power network; see [`power`].
    Power(PowerConfig),
}

impl EnvConfig {
    /// Parses a CLI name such as `cartpole`, `deep_sea:20` or `threat:30`.
    pub fn parse(s: &str) -> Result<Self> {
        let (name, arg) = s.split_once(':').map_or((s, None), |(n, a)| (n, Some(a)));
        match (name, arg) {
            ("cartpole", None) => Ok(EnvConfig::Cartpole),
            ("deep_sea" | "deepsea", a) => {
                let size = a
                    .unwrap_or("10")
                    .parse()
                    .map_err(|_| Error::config("env", format!("bad deep_sea size in `{s}`")))?;
                Ok(EnvConfig::DeepSea { size, mapping_seed: None })
            }
            ("threat", a) => {
                let size = a
                    .unwrap_or("30")
                    .parse()
                    .map_err(|_| Error::config("env", format!("bad threat grid size in `{s}`")))?;
                Ok(EnvConfig::Threat(ThreatConfig::with_size(size)))
            }
            // `power:<case>[@<coverage>]`, e.g. `power:ieee123@0.6`.
            ("power", a) => {
                let (case, coverage) = match a.unwrap_or("ieee123").rsplit_once('@') {
                    Some((c, cov)) => {
                        (c, cov.parse().map_err(|_| Error::config("env", format!("bad coverage `{cov}` in `{s}`")))?)
                    }
                    None => (a.unwrap_or("ieee123"), 1.0),
                };
                Ok(EnvConfig::Power(PowerConfig { coverage, ..PowerConfig::with_case(case) }))
            }
            _ => Err(Error::Unknown {
                kind: "environment",
                name: s.into(),
                known: "cartpole, deep_sea[:N], threat[:N], power[:CASE[@COVERAGE]]".into(),
            }),
        }
    }

    /// The environment `s` names ([`EnvConfig::parse`]) over this one: of
    /// the same kind, only what `s` names changes (a size; a case and a
    /// coverage), and every other field stays, so that `--env` under a
    /// config file keeps the file's settings.
    pub fn overridden(&self, s: &str) -> Result<Self> {
        Ok(match (self, Self::parse(s)?) {
            (EnvConfig::Power(base), EnvConfig::Power(p)) => {
                EnvConfig::Power(PowerConfig { case: p.case, coverage: p.coverage, ..base.clone() })
            }
            (EnvConfig::Threat(base), EnvConfig::Threat(t)) => {
                EnvConfig::Threat(ThreatConfig { size: t.size, ..base.clone() })
            }
            (EnvConfig::DeepSea { mapping_seed, .. }, EnvConfig::DeepSea { size, .. }) => {
                EnvConfig::DeepSea { size, mapping_seed: *mapping_seed }
            }
            (_, named) => named,
        })
    }

    pub fn validate(&self) -> Result<()> {
        match self {
            EnvConfig::DeepSea { size, .. } if *size < 2 => Err(Error::config("env.size", "Deep Sea needs size >= 2")),
            EnvConfig::Threat(t) => t.validate(),
            EnvConfig::Power(p) => p.validate(),
            _ => Ok(()),
        }
    }

    /// A short id for logs and messages.
    pub fn id(&self) -> String {
        match self {
            EnvConfig::Cartpole => "cartpole".into(),
            EnvConfig::DeepSea { size, .. } => format!("deep_sea:{size}"),
            EnvConfig::Threat(t) => format!("threat:{}", t.size),
            EnvConfig::Power(p) => format!("power:{}@{}", p.case, p.coverage),
        }
    }

    /// Builds one instance; `run_seed` fills unset problem seeds, so every
    /// instance of a run sees the same MDP.
    pub fn make(&self, run_seed: u64) -> Result<Box<dyn Env>> {
        self.validate()?;
        Ok(match self {
            EnvConfig::Cartpole => Box::new(CartPole::new()),
            EnvConfig::DeepSea { size, mapping_seed } => {
                Box::new(DeepSea::new(*size, mapping_seed.unwrap_or(run_seed)))
            }
            EnvConfig::Threat(t) => Box::new(ThreatEnv::new(t.clone())?),
            EnvConfig::Power(p) => Box::new(PowerEnv::new(p.clone())?),
        })
    }

    /// The bounds of a finished episode.
    pub fn episode_limits(&self) -> EpisodeLimits {
        match self {
            // Reward 1 per step, truncated at 500 steps.
            EnvConfig::Cartpole => EpisodeLimits { max_len: cartpole::MAX_STEPS, min_return: 0.0, max_return: 500.0 },
            // Exactly N steps; at most N move costs of 0.01/N, and the treasure's 1.
            EnvConfig::DeepSea { size, .. } => EpisodeLimits {
                max_len: *size as u32,
                min_return: -(deep_sea::UNSCALED_MOVE_COST as f64) - 1e-4,
                max_return: 1.0 + 1e-4,
            },
            // Rewards are Rényi gains in nats per cell, never negative. The
            // bound above is generous: about 1.3 is typical at the end.
            EnvConfig::Threat(t) => {
                EpisodeLimits { max_len: t.max_steps() as u32, min_return: 0.0, max_return: threat::MAX_EPISODE_GAIN }
            }
            // Buses recovered or lost, at most every bus, less what was spent.
            EnvConfig::Power(p) => EpisodeLimits {
                max_len: p.max_steps as u32,
                min_return: -(power::MAX_BUSES as f64) - p.budget - 1e-3,
                max_return: power::MAX_BUSES as f64,
            },
        }
    }

    /// Whether the environment offers a physical model.
    pub fn has_physics(&self) -> bool {
        !matches!(self, EnvConfig::Cartpole)
    }

    /// The environment's physical model, for IMSM's decoder, if it has one,
    /// with its latent as `physics` asks.
    pub fn physics(&self, physics: &PhysicsConfig) -> Result<Option<Box<dyn Physics>>> {
        if physics.virtual_nodes > 0 && !matches!(self, EnvConfig::Power(_)) {
            return Err(Error::config(
                "intrinsic.physics.virtual_nodes",
                format!("only a power network's latent has virtual nodes, not `{}`'s", self.id()),
            ));
        }
        Ok(match self {
            EnvConfig::Cartpole => None,
            EnvConfig::DeepSea { size, .. } => Some(Box::new(deep_sea::DeepSeaPhysics { size: *size })),
            EnvConfig::Threat(t) => Some(Box::new(threat::ThreatPhysics::new(t))),
            EnvConfig::Power(p) => Some(Box::new(power::PowerPhysics::new(p, physics.virtual_nodes)?)),
        })
    }

    /// `n` instances, as a vectorised runner takes them.
    pub fn make_many(&self, n: usize, run_seed: u64) -> Result<Vec<Box<dyn Env>>> {
        (0..n).map(|_| self.make(run_seed)).collect()
    }
}
