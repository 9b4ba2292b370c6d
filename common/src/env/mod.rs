//! The environment interface, in the spirit of Gymnasium, and a vectorised
//! runner. Concrete environments live in [`crate::envs`].

mod policy;
mod vec_env;

use crate::{Error, Result};

pub use policy::{Event, Policy, RandomPolicy, play};
pub use vec_env::{EpisodeStats, VecEnv, VecStep};

/// When an environment pays its extrinsic reward.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardMode {
    /// Only at the episode's end, only on success (the paper's setting): the threat field pays
    /// the information gained over the episode, the power network the buses restored less the
    /// cost.
    #[default]
    Sparse,
    /// A part on every step, the ablation: each step's information gain, or its buses restored
    /// less its cost.
    Dense,
}

/// A space of observations or actions.
#[derive(Clone, Debug, PartialEq)]
pub enum Space {
    /// Actions `0..n`.
    Discrete(usize),
    /// A flat real vector with element-wise bounds (may be infinite).
    Box { low: Vec<f32>, high: Vec<f32> },
}

impl Space {
    /// Number of scalars (box) or of choices (discrete).
    pub fn dim(&self) -> usize {
        match self {
            Space::Discrete(n) => *n,
            Space::Box { low, .. } => low.len(),
        }
    }

    pub fn contains_action(&self, a: usize) -> bool {
        matches!(self, Space::Discrete(n) if a < *n)
    }
}

/// What one step returns besides the observation, which is written into the
/// caller's buffer so that stepping never allocates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    pub reward: f32,
    /// The MDP reached a terminal state: do not bootstrap.
    pub terminated: bool,
    /// Cut off by a time limit: bootstrap from the final observation.
    pub truncated: bool,
}

/// z ~ N(mean, cov): the prior of a physics whose g is linear.
#[derive(Clone, Debug, PartialEq)]
pub struct GaussianPrior {
    pub mean: Vec<f64>,
    /// d × d, row-major, positive definite.
    pub cov: Vec<f64>,
}

/// A physical model an environment may offer to the intrinsic module: the
/// measurement map φ(o) and an operator g from a latent physical state z to
/// measurements, with its Jacobian. IMSM's decoder embeds g; see DESIGN.md.
/// Environments without physics keep the default `None`.
///
/// g takes the observation whose measurements it predicts, because the
/// measurement model depends on the sensors' configuration, which the
/// observation carries: where the UAV is over a threat field, which PMUs are
/// placed in a power network.
pub trait Physics: Send + Sync {
    /// Length of the measurement vector φ.
    fn feature_dim(&self) -> usize;
    /// Length of the latent physical state z.
    fn latent_dim(&self) -> usize;
    /// φ(o): the physical measurements carried by an observation.
    fn features(&self, obs: &[f32], phi: &mut [f32]);
    /// g(z): the measurements that latent state z would produce under the
    /// sensor configuration of `obs`. In f64, so that gradient checks of
    /// the models built on it are exact to f64 precision.
    fn decode(&self, obs: &[f32], z: &[f64], phi: &mut [f64]);
    /// ∂g/∂z at z as a row-major `feature_dim × latent_dim` matrix.
    fn jacobian(&self, obs: &[f32], z: &[f64], jac: &mut [f64]);
    /// How many noise channels the measurements fall into: a learned σ_φ
    /// has one value per channel. By default each measurement is its own.
    fn noise_channels(&self) -> usize {
        self.feature_dim()
    }
    /// The channel of each measurement of `obs` (all `< noise_channels()`).
    fn noise_channel(&self, _obs: &[f32], channel: &mut [usize]) {
        for (j, c) in channel.iter_mut().enumerate() {
            *c = j;
        }
    }
    /// Whether each measurement j reads latent j directly, φⱼ = hⱼ·zⱼ + noise,
    /// where zⱼ is the state of j's noise channel and that state stays fixed
    /// over an episode (a static field under a moving sensor). If so, writes
    /// each gain hⱼ (0 where j reads nothing) and returns true. Two readings
    /// of one channel then share its state and differ only by noise, which
    /// is how IMSM's [`Persistence`](crate::intrinsic::imsm::Persistence)
    /// tells a physical state from noise. By default, false.
    fn direct_gains(&self, _obs: &[f32], _gains: &mut [f64]) -> bool {
        false
    }
    /// Where g is linear in z and the readings carry Gaussian noise of a
    /// std [`Self::reading_std`] gives: z's prior, with which p(z | o) is
    /// Gaussian in closed form and IMSM needs no learned posterior
    /// (`[intrinsic] posterior = "exact"`). By default, `Ok(None)`: no such
    /// model. An `Err` says why this physics cannot give one.
    fn gaussian_prior(&self) -> Result<Option<GaussianPrior>> {
        Ok(None)
    }
    /// Each reading's noise std in `obs`, whose readings are `phi` (where
    /// [`Self::gaussian_prior`] gives a model).
    fn reading_std(&self, _obs: &[f32], _phi: &[f32], std: &mut [f64]) {
        std.fill(1.0);
    }
    /// The vector–Jacobian product (∂g/∂z)ᵀ·r, which backprop needs. The
    /// default forms the Jacobian; sparse models override it.
    fn vjp(&self, obs: &[f32], z: &[f64], r: &[f64], dz: &mut [f64]) {
        let (f, d) = (self.feature_dim(), self.latent_dim());
        let mut jac = vec![0.0; f * d];
        self.jacobian(obs, z, &mut jac);
        dz.fill(0.0);
        for (row, &rj) in jac.chunks_exact(d).zip(r) {
            for (o, &j) in dz.iter_mut().zip(row) {
                *o += j * rj;
            }
        }
    }
}

/// A single environment. Seeded once by the first `reset(Some(seed))`, as in
/// Gymnasium; later `reset(None)` calls continue the environment's own RNG.
pub trait Env: Send {
    fn observation_space(&self) -> Space;
    fn action_space(&self) -> Space;
    /// Starts an episode and writes its first observation into `obs`.
    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]);
    /// Applies `action` and writes the next observation into `obs`.
    fn step(&mut self, action: usize, obs: &mut [f32]) -> Step;
    /// Scenario draws the current episode's reset discarded (the power
    /// environment redraws attacks that leave the network observable).
    fn episode_redraws(&self) -> u32 {
        0
    }
    /// Whether this environment reports which actions are valid each step
    /// ([`Env::action_mask`]). Fixed for its lifetime.
    fn masks_actions(&self) -> bool {
        false
    }
    /// Which actions are valid in the present state (`true`: valid; at
    /// least one is), one per action: after a reset, and after each step
    /// for the observation it wrote. The actor samples only valid actions
    /// and the learner's π is 0 elsewhere. Only called when
    /// [`Env::masks_actions`].
    fn action_mask(&self, mask: &mut [bool]) {
        mask.fill(true);
    }
    /// Whether the episode that just ended met the environment's goal.
    fn success(&self) -> bool {
        false
    }
    /// The environment's physical model, if it has one.
    fn physics(&self) -> Option<&dyn Physics> {
        None
    }
    /// How the observation splits into slots that each own some actions
    /// (the power environment's work list), for a policy that shares one
    /// network across slots; `None` for a flat observation.
    fn slot_shape(&self) -> Option<crate::nn::SlotShape> {
        None
    }
    /// The observation's parts by name and length, in order, so that a policy
    /// that leaves the project (`learner export`) says what it reads. With
    /// slots: one slot's block, then the tail (the block repeats per slot).
    fn observation_parts(&self) -> Vec<(&'static str, usize)> {
        vec![("obs", self.observation_space().dim())]
    }
    /// Everything the environment will do next depends on (its RNG included),
    /// so synchronous runs resume bit for bit. [`impl_state!`] writes both.
    fn save_state(&self) -> Vec<u8>;
    fn load_state(&mut self, bytes: &[u8]) -> Result<()>;
}

/// `save_state`/`load_state` for an environment that is `serde` data.
macro_rules! impl_state {
    () => {
        fn save_state(&self) -> Vec<u8> {
            $crate::env::snapshot(self)
        }
        fn load_state(&mut self, bytes: &[u8]) -> $crate::Result<()> {
            *self = $crate::env::restore(bytes)?;
            Ok(())
        }
    };
}
pub(crate) use impl_state;

/// `value` as bytes (bincode), for resumable state.
pub fn snapshot<T: serde::Serialize>(value: &T) -> Vec<u8> {
    bincode::serde::encode_to_vec(value, bincode::config::standard()).expect("encoding into a Vec")
}

/// The inverse of [`snapshot`].
pub fn restore<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T> {
    match bincode::serde::decode_from_slice(bytes, bincode::config::standard()) {
        Ok((v, used)) if used == bytes.len() => Ok(v),
        Ok(_) => Err(Error::State("trailing bytes".into())),
        Err(e) => Err(Error::State(e.to_string())),
    }
}
