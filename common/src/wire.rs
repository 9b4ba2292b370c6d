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
use crate::nn::Blob;
use crate::rl::Rollout;

pub const MAGIC: [u8; 4] = *b"IMSM";
/// Bumped on any incompatible change of a message body.
pub const PROTOCOL_VERSION: u16 = 6;
const HEADER: usize = 7;
/// Default cap on one message, in bytes.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 64 << 20;
/// The largest cap a config may set.
pub const MAX_MESSAGE_BYTES_LIMIT: usize = 1 << 30;

fn encode_config() -> impl bincode::config::Config {
    bincode::config::standard().with_little_endian()
}

/// Decodes a body with an allocation limit that follows its own size.
///
/// Bincode charges every value its in-memory size against the limit (a
/// varint `u32` of one byte costs 4, a `usize` 8, a string its length), so a
/// valid body is charged at most 8× its length. The limit is that, rounded
/// up to a power of two (at least 4 KiB): a hostile 20-byte message cannot
/// make us reserve more than 4 KiB, whatever its length prefixes say.
/// (`with_limit` takes a constant, hence the table.)
fn decode_body<M: DeserializeOwned>(body: &[u8]) -> Result<(M, usize), bincode::error::DecodeError> {
    macro_rules! limited {
        ($($shift:literal)*) => {
            match body.len().saturating_mul(8) {
                $(n if n <= 1usize << $shift => bincode::serde::decode_from_slice(
                    body,
                    bincode::config::standard().with_little_endian().with_limit::<{ 1usize << $shift }>(),
                ),)*
                _ => bincode::serde::decode_from_slice(
                    body,
                    bincode::config::standard().with_little_endian().with_limit::<MAX_MESSAGE_BYTES_LIMIT>(),
                ),
            }
        };
    }
    limited!(12 13 14 15 16 17 18 19 20 21 22 23 24 25 26 27 28 29 30 31 32 33)
}

/// A run or actor name: non-empty, at most 128 of [A-Za-z0-9._-], so it
/// can never widen a key expression.
pub fn valid_name(s: &str) -> bool {
    !s.is_empty() && s.len() <= 128 && s.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
}

fn check_name(what: &str, s: &str) -> Result<(), String> {
    if valid_name(s) { Ok(()) } else { Err(format!("{what} `{}` is not a valid name", s.escape_debug())) }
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
    bincode::serde::encode_into_std_write(msg, &mut out, encode_config()).expect("encoding into a Vec");
    out
}

pub fn decode<M: Message>(bytes: &[u8], max_bytes: usize) -> Result<M, WireError> {
    check_header(bytes, M::KIND, max_bytes)?;
    let (msg, used): (M, usize) = decode_body(&bytes[HEADER..]).map_err(|e| WireError::Body(e.to_string()))?;
    if used != bytes.len() - HEADER {
        return Err(WireError::Body(format!("{} trailing bytes", bytes.len() - HEADER - used)));
    }
    msg.validate().map_err(WireError::Invalid)?;
    Ok(msg)
}

fn check_header(bytes: &[u8], kind: Kind, max_bytes: usize) -> Result<(), WireError> {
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
    if bytes[6] != kind as u8 {
        return Err(WireError::WrongKind { got: bytes[6], expected: kind });
    }
    Ok(())
}

/// The first fields of a trajectory message, read without decoding the
/// rollout: what the receive callback needs to count and acknowledge a
/// message it has to drop.
#[derive(Clone, Debug, PartialEq, Eq, Deserialize)]
pub struct TrajectoryHead {
    pub run: String,
    pub actor: String,
    pub seq: u64,
}

/// Reads the [`TrajectoryHead`] of an encoded [`TrajectoryMsg`].
pub fn peek_trajectory(bytes: &[u8], max_bytes: usize) -> Result<TrajectoryHead, WireError> {
    check_header(bytes, Kind::Trajectory, max_bytes)?;
    // The head is a prefix of the body: decode it alone, ignoring the rest.
    let prefix = &bytes[HEADER..bytes.len().min(HEADER + 1024)];
    let (head, _): (TrajectoryHead, usize) = decode_body(prefix).map_err(|e| WireError::Body(e.to_string()))?;
    check_name("actor", &head.actor).map_err(WireError::Invalid)?;
    Ok(head)
}

/// A batch of T steps of M environments from one actor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryMsg {
    pub run: String,
    pub actor: String,
    /// Per-actor sequence number, to spot loss and duplicates.
    pub seq: u64,
    /// The learner whose weights the behaviour policy ran, and their
    /// version: versions count per learner process, so a lag means something
    /// only against the learner that made them.
    pub learner: u64,
    pub policy_version: u64,
    pub env: String,
    pub rollout: Rollout,
    /// Synchronous mode: the actor's collector state after this rollout
    /// (environments, RNG), which the learner checkpoints so a resumed run
    /// continues the same episode streams bit for bit.
    pub resume_state: Option<Vec<u8>>,
}

impl Message for TrajectoryMsg {
    const KIND: Kind = Kind::Trajectory;
    fn validate(&self) -> Result<(), String> {
        check_name("run", &self.run)?;
        check_name("actor", &self.actor)?;
        if self.seq == u64::MAX {
            return Err("sequence number at its maximum".into());
        }
        self.rollout.validate()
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
        check_name("run", &self.run)?;
        self.blobs.iter().try_for_each(|(name, b)| b.validate(name))
    }
}

/// Bound on the episodes one stats report may carry.
pub const MAX_REPORTED_EPISODES: usize = 100_000;
/// Bound on the actors one acks message may name.
pub const MAX_ACKED_ACTORS: usize = 100_000;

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
    fn validate(&self) -> Result<(), String> {
        check_name("run", &self.run)?;
        check_name("actor", &self.actor)?;
        if !(self.env_steps_per_s.is_finite() && self.env_steps_per_s >= 0.0) {
            return Err(format!("env_steps_per_s = {} is not a rate", self.env_steps_per_s));
        }
        if self.recent_episodes.len() > MAX_REPORTED_EPISODES {
            return Err(format!("{} episodes in one report", self.recent_episodes.len()));
        }
        if self.recent_episodes.iter().any(|e| !e.ret.is_finite()) {
            return Err("an episode return is not finite".into());
        }
        Ok(())
    }
}

/// Flow control: per actor, one past the highest sequence number the
/// learner has taken off its queue. An actor keeps at most
/// `max_in_flight` trajectories beyond its ack, so queues (and policy lag)
/// stay short however fast actors are.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AcksMsg {
    pub run: String,
    pub acks: BTreeMap<String, u64>,
    /// Per actor, trajectories dropped unread because the learner's queue
    /// was full (their slots are acknowledged all the same).
    pub dropped: BTreeMap<String, u64>,
}

impl Message for AcksMsg {
    const KIND: Kind = Kind::Acks;
    fn validate(&self) -> Result<(), String> {
        check_name("run", &self.run)?;
        if self.acks.len() > MAX_ACKED_ACTORS || self.dropped.len() > MAX_ACKED_ACTORS {
            return Err(format!("{} acks in one message", self.acks.len()));
        }
        self.acks.keys().chain(self.dropped.keys()).try_for_each(|a| check_name("actor", a))
    }
}

/// The run's configuration as TOML, served to joining actors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunConfigMsg {
    pub run: String,
    pub toml: String,
    /// Synchronous mode after a resume: each actor's checkpointed collector state.
    pub actor_states: BTreeMap<String, Vec<u8>>,
}

impl Message for RunConfigMsg {
    const KIND: Kind = Kind::RunConfig;
    /// The TOML itself is parsed and validated by the actor, which names
    /// the field that is wrong.
    fn validate(&self) -> Result<(), String> {
        check_name("run", &self.run)?;
        self.actor_states.keys().try_for_each(|a| check_name("actor", a))
    }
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
            learner: 11,
            policy_version: 3,
            env: "cartpole".into(),
            rollout: Rollout {
                num_envs: m,
                len: t,
                obs_dim: d,
                obs: (0..n * d).map(|i| i as f32).collect(),
                actions: vec![1; n],
                masks: vec![],
                rewards: vec![1.0; n],
                intrinsic: vec![0.0; n],
                behaviour_logp: vec![-0.7; n],
                terminated: vec![false; n],
                truncated: vec![false; n],
                final_obs: vec![],
                bootstrap_obs: vec![0.5; m * d],
                episodes: vec![EpisodeStats { ret: 3.0, len: 3, success: false, redraws: 0 }],
            },
            resume_state: None,
        }
    }

    #[test]
    fn round_trip() {
        let msg = traj();
        let bytes = encode(&msg);
        assert_eq!(decode::<TrajectoryMsg>(&bytes, 1 << 20).unwrap(), msg);
        // Rollouts of many small integers (an index per truncated step, the
        // actions), whose values cost bincode's limit up to 8× their encoded
        // size, decode at every size (swept, so that some sizes fall just
        // under a power of two, where a limit of 1× the length fails).
        let mut t = 16;
        while t < 4096 {
            let m = 8;
            let n = m * t;
            let mut big = traj();
            big.rollout = Rollout {
                num_envs: m,
                len: t,
                obs_dim: 1,
                obs: vec![0.5; n],
                actions: vec![1; n],
                masks: vec![],
                rewards: vec![0.0; n],
                intrinsic: vec![0.0; n],
                behaviour_logp: vec![-0.7; n],
                terminated: vec![false; n],
                truncated: vec![true; n],
                final_obs: (0..n).map(|k| (k, vec![0.0])).collect(),
                bootstrap_obs: vec![0.0; m],
                episodes: vec![],
            };
            assert_eq!(decode::<TrajectoryMsg>(&encode(&big), 1 << 26).unwrap(), big, "T = {t}");
            t = t * 9 / 8;
        }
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
        // Spoofed or overflowing identities and sequence numbers.
        let mut bad = traj();
        bad.actor = "a/*".into();
        assert_eq!(reason(&encode(&bad)), "invalid");
        let mut bad = traj();
        bad.seq = u64::MAX;
        assert_eq!(reason(&encode(&bad)), "invalid");
    }

    #[test]
    fn a_tiny_message_cannot_claim_a_large_allocation() {
        // A string whose length prefix claims 200 MiB, in a 20-byte body: the
        // limit follows the body's size, so bincode refuses before allocating.
        let mut b = MAGIC.to_vec();
        b.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
        b.push(Kind::RunConfig as u8);
        b.extend_from_slice(&[0xfc, 0x00, 0x00, 0x80, 0x0c]); // varint u32: 200 MiB
        b.extend_from_slice(&[b'x'; 8]);
        let e = decode::<RunConfigMsg>(&b, DEFAULT_MAX_MESSAGE_BYTES).unwrap_err();
        assert_eq!(e.reason(), "body");
        assert!(e.to_string().to_lowercase().contains("limit"), "{e}");
        // A valid message of any size still decodes.
        let big = RunConfigMsg { run: "r".into(), toml: "x".repeat(3 << 20), actor_states: BTreeMap::new() };
        assert_eq!(decode::<RunConfigMsg>(&encode(&big), DEFAULT_MAX_MESSAGE_BYTES).unwrap(), big);
    }

    #[test]
    fn every_message_kind_is_validated() {
        let cap = 1 << 20;
        let stats = ActorStatsMsg {
            run: "r".into(),
            actor: "a".into(),
            pid: 1,
            env_steps: 10,
            env_steps_per_s: f64::NAN,
            policy_version: 0,
            leaving: false,
            recent_episodes: vec![],
        };
        assert_eq!(decode::<ActorStatsMsg>(&encode(&stats), cap).unwrap_err().reason(), "invalid");
        let acks =
            AcksMsg { run: "r".into(), acks: BTreeMap::from([("x y".to_string(), 1)]), dropped: BTreeMap::new() };
        assert_eq!(decode::<AcksMsg>(&encode(&acks), cap).unwrap_err().reason(), "invalid");
        let cfg = RunConfigMsg { run: "../r".into(), toml: String::new(), actor_states: BTreeMap::new() };
        assert_eq!(decode::<RunConfigMsg>(&encode(&cfg), cap).unwrap_err().reason(), "invalid");
    }

    #[test]
    fn the_head_of_a_trajectory_is_read_without_the_rollout() {
        let msg = traj();
        let head = peek_trajectory(&encode(&msg), 1 << 20).unwrap();
        assert_eq!(head, TrajectoryHead { run: "r".into(), actor: "a".into(), seq: 7 });
        assert_eq!(peek_trajectory(&[0; 3], 1 << 20).unwrap_err().reason(), "truncated");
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
