//! The wire protocol between actors and the learner.
//!
//! Every message is `MAGIC (4) | protocol version (u16 LE) | kind (u8) | bincode body`.
//! [`decode`] checks, in order: the size cap, the header, the kind, the body's
//! encoding, and finally the message's own [`Message::validate`]: shapes and
//! finite numbers. A peer can therefore send nothing that panics or poisons
//! training. Each rejection comes back as a [`WireError`] whose
//! [`WireError::reason`] is a short label for counting.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize, de::DeserializeOwned};
use thiserror::Error;

use crate::env::EpisodeStats;
use crate::nn::Layout;
use crate::rl::Rollout;

pub const MAGIC: [u8; 4] = *b"IMSM";
/// Bumped on any incompatible change of a message body.
pub const PROTOCOL_VERSION: u16 = 1;
const HEADER: usize = 7;
/// Bincode never claims more than this while decoding, whatever the lengths in
/// a hostile message say; the runtime cap on the message size is checked first.
const DECODE_LIMIT: usize = 256 << 20;
/// Default cap on one message, in bytes.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 64 << 20;

fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard().with_little_endian().with_limit::<DECODE_LIMIT>()
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    Trajectory = 1,
    Weights = 2,
    ActorStats = 3,
    RunConfig = 4,
    Acks = 5,
}

#[derive(Debug, Error, PartialEq)]
pub enum WireError {
    #[error("message of {len} bytes exceeds the cap of {max}")]
    TooLarge { len: usize, max: usize },
    #[error("message of {0} bytes is shorter than the header")]
    Truncated(usize),
    #[error("not an IMSM message (bad magic)")]
    BadMagic,
    #[error("protocol version {got}, this build speaks {PROTOCOL_VERSION}")]
    Version { got: u16 },
    #[error("message kind {got}, expected {expected:?}")]
    WrongKind { got: u8, expected: Kind },
    #[error("undecodable body: {0}")]
    Body(String),
    #[error("invalid message: {0}")]
    Invalid(String),
}

impl WireError {
    /// A short, stable label for metrics.
    pub fn reason(&self) -> &'static str {
        match self {
            WireError::TooLarge { .. } => "too_large",
            WireError::Truncated(_) => "truncated",
            WireError::BadMagic => "bad_magic",
            WireError::Version { .. } => "version",
            WireError::WrongKind { .. } => "wrong_kind",
            WireError::Body(_) => "body",
            WireError::Invalid(_) => "invalid",
        }
    }
}

/// A message type of the protocol.
pub trait Message: Serialize + DeserializeOwned {
    const KIND: Kind;
    /// Semantic checks beyond what decoding guarantees.
    fn validate(&self) -> Result<(), String> {
        Ok(())
    }
}

pub fn encode<M: Message>(msg: &M) -> Vec<u8> {
    let mut out = Vec::with_capacity(256);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    out.push(M::KIND as u8);
    // Encoding plain data into a Vec cannot fail.
    bincode::serde::encode_into_std_write(msg, &mut out, bincode_config()).expect("encoding into a Vec");
    out
}

pub fn decode<M: Message>(bytes: &[u8], max_bytes: usize) -> Result<M, WireError> {
    if bytes.len() > max_bytes {
        return Err(WireError::TooLarge { len: bytes.len(), max: max_bytes });
    }
    if bytes.len() < HEADER {
        return Err(WireError::Truncated(bytes.len()));
    }
    if bytes[..4] != MAGIC {
        return Err(WireError::BadMagic);
    }
    let version = u16::from_le_bytes([bytes[4], bytes[5]]);
    if version != PROTOCOL_VERSION {
        return Err(WireError::Version { got: version });
    }
    if bytes[6] != M::KIND as u8 {
        return Err(WireError::WrongKind { got: bytes[6], expected: M::KIND });
    }
    let (msg, used): (M, usize) = bincode::serde::decode_from_slice(&bytes[HEADER..], bincode_config())
        .map_err(|e| WireError::Body(e.to_string()))?;
    if used != bytes.len() - HEADER {
        return Err(WireError::Body(format!("{} trailing bytes", bytes.len() - HEADER - used)));
    }
    msg.validate().map_err(WireError::Invalid)?;
    Ok(msg)
}

/// A batch of T steps of M environments from one actor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryMsg {
    pub run: String,
    pub actor: String,
    /// Per-actor sequence number, to spot loss and duplicates.
    pub seq: u64,
    /// Version of the weights the behaviour policy ran.
    pub policy_version: u64,
    pub env: String,
    pub rollout: Rollout,
}

impl Message for TrajectoryMsg {
    const KIND: Kind = Kind::Trajectory;
    fn validate(&self) -> Result<(), String> {
        self.rollout.validate()
    }
}

/// One model's parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Blob {
    pub layout: Layout,
    pub values: Vec<f32>,
}

impl Blob {
    pub fn validate(&self, name: &str) -> Result<(), String> {
        if self.values.len() != self.layout.len() {
            return Err(format!("blob {name}: {} values for a layout of {}", self.values.len(), self.layout.len()));
        }
        match self.values.iter().position(|v| !v.is_finite()) {
            Some(i) => Err(format!("blob {name}: value {i} is not finite")),
            None => Ok(()),
        }
    }
}

/// Named parameter blobs at a version. New models add names, never fields.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WeightsMsg {
    pub run: String,
    /// Random per learner process: a restarted learner's versions may repeat.
    pub learner: u64,
    pub version: u64,
    pub blobs: BTreeMap<String, Blob>,
}

impl Message for WeightsMsg {
    const KIND: Kind = Kind::Weights;
    fn validate(&self) -> Result<(), String> {
        self.blobs.iter().try_for_each(|(name, b)| b.validate(name))
    }
}

/// An actor's periodic report; `leaving` marks its last one.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActorStatsMsg {
    pub run: String,
    pub actor: String,
    pub pid: u32,
    pub env_steps: u64,
    pub env_steps_per_s: f64,
    pub policy_version: u64,
    pub leaving: bool,
    pub recent_episodes: Vec<EpisodeStats>,
}

impl Message for ActorStatsMsg {
    const KIND: Kind = Kind::ActorStats;
}

/// Flow control: per actor, one past the highest sequence number the
/// learner has taken off its queue. An actor keeps at most
/// `max_in_flight` trajectories beyond its ack, so queues (and policy lag)
/// stay short however fast actors are.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AcksMsg {
    pub run: String,
    pub acks: BTreeMap<String, u64>,
}

impl Message for AcksMsg {
    const KIND: Kind = Kind::Acks;
}

/// The run's configuration as TOML, served to joining actors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunConfigMsg {
    pub run: String,
    pub toml: String,
}

impl Message for RunConfigMsg {
    const KIND: Kind = Kind::RunConfig;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj() -> TrajectoryMsg {
        let (m, t, d) = (2, 3, 4);
        let n = m * t;
        TrajectoryMsg {
            run: "r".into(),
            actor: "a".into(),
            seq: 7,
            policy_version: 3,
            env: "cartpole".into(),
            rollout: Rollout {
                num_envs: m,
                len: t,
                obs_dim: d,
                obs: (0..n * d).map(|i| i as f32).collect(),
                actions: vec![1; n],
                rewards: vec![1.0; n],
                intrinsic: vec![0.0; n],
                behaviour_logp: vec![-0.7; n],
                terminated: vec![false; n],
                truncated: vec![false; n],
                truncated_obs: vec![],
                bootstrap_obs: vec![0.5; m * d],
                episodes: vec![EpisodeStats { ret: 3.0, len: 3, success: false }],
            },
        }
    }

    #[test]
    fn round_trip() {
        let msg = traj();
        let bytes = encode(&msg);
        assert_eq!(decode::<TrajectoryMsg>(&bytes, 1 << 20).unwrap(), msg);
    }

    #[test]
    fn every_kind_of_bad_input_is_rejected_without_panic() {
        let good = encode(&traj());
        let cap = 1 << 20;
        let reason = |b: &[u8]| decode::<TrajectoryMsg>(b, cap).unwrap_err().reason();
        assert_eq!(reason(&good[..3]), "truncated");
        for cut in [HEADER, HEADER + 1, good.len() / 2, good.len() - 1] {
            assert_eq!(reason(&good[..cut]), "body", "cut at {cut}");
        }
        let mut b = good.clone();
        b[0] = b'X';
        assert_eq!(reason(&b), "bad_magic");
        let mut b = good.clone();
        b[4] = 99;
        assert_eq!(reason(&b), "version");
        assert_eq!(decode::<WeightsMsg>(&good, cap).unwrap_err().reason(), "wrong_kind");
        assert_eq!(decode::<TrajectoryMsg>(&good, good.len() - 1).unwrap_err().reason(), "too_large");
        let mut b = good.clone();
        b.push(0);
        assert_eq!(reason(&b), "body");
        let mut nan = traj();
        nan.rollout.rewards[2] = f32::NAN;
        assert_eq!(reason(&encode(&nan)), "invalid");
        let mut short = traj();
        short.rollout.actions.pop();
        assert_eq!(reason(&encode(&short)), "invalid");
        // Random bytes behind a valid header, and a header claiming a huge vector.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..2000 {
            let mut b = good[..HEADER].to_vec();
            let len = rng.random_range(0..400);
            b.extend((0..len).map(|_| rng.random::<u8>()));
            assert!(decode::<TrajectoryMsg>(&b, cap).is_err());
        }
        let mut huge = good[..HEADER].to_vec();
        huge.extend_from_slice(&[1, b'r', 1, b'a', 7, 3, 8]);
        huge.extend_from_slice(&[0xfd, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x0f]);
        assert!(decode::<TrajectoryMsg>(&huge, cap).is_err());
    }

    #[test]
    fn weights_validate_blob_sizes_and_values() {
        let mut params = crate::nn::Params::<f32>::new();
        params.alloc("w", &[2, 2]);
        let blob = Blob { layout: params.layout().clone(), values: vec![0.1; 4] };
        let mut w =
            WeightsMsg { run: "r".into(), learner: 1, version: 2, blobs: BTreeMap::from([("policy".into(), blob)]) };
        assert!(decode::<WeightsMsg>(&encode(&w), 1 << 20).is_ok());
        w.blobs.get_mut("policy").unwrap().values[3] = f32::INFINITY;
        assert_eq!(decode::<WeightsMsg>(&encode(&w), 1 << 20).unwrap_err().reason(), "invalid");
        w.blobs.get_mut("policy").unwrap().values.pop();
        assert_eq!(decode::<WeightsMsg>(&encode(&w), 1 << 20).unwrap_err().reason(), "invalid");
    }
}
