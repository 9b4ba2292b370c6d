//! The bundle an actor runs and a learner trains: actor and critic networks
//! in one flat parameter vector (the `policy` blob of the weights message),
//! MLPs over the flat observation or, where the observation is made of
//! slots, [`SlotNet`]s.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::distributions::Categorical;
use crate::nn::Blob;
use crate::nn::{Activation, Mlp, MlpCache, NetSpec, Params, SlotCache, SlotNet, SlotShape};
use crate::num::Real;
use crate::{Error, Result};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    pub kind: PolicyKind,
    /// Hidden widths, shared by actor and critic (a slot network's encoder).
    pub hidden: Vec<usize>,
    pub activation: Activation,
}

/// Which network reads the observation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKind {
    /// `slots` where the environment's observation is made of slots (the
    /// power environment's work list), `mlp` elsewhere.
    #[default]
    Auto,
    /// An MLP over the flat observation.
    Mlp,
    /// A [`SlotNet`]: one shared network scores each slot.
    Slots,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self { kind: PolicyKind::Auto, hidden: vec![64, 64], activation: Activation::Relu }
    }
}

impl PolicyConfig {
    pub fn validate(&self) -> Result<()> {
        if self.hidden.contains(&0) {
            return Err(Error::config("policy.hidden", "widths must be > 0"));
        }
        Ok(())
    }
}

/// Separate actor and critic networks, as CleanRL does: a shared trunk lets
/// the value loss's scale disturb the policy features.
#[derive(Clone, Debug)]
pub struct ActorCritic<T = f32> {
    pub params: Params<T>,
    actor: Net,
    critic: Net,
    pub obs_dim: usize,
    pub n_actions: usize,
}

#[derive(Clone, Debug)]
enum Net {
    Mlp(Mlp),
    Slots(SlotNet),
}

/// One network's forward cache, of either kind.
#[derive(Clone, Debug, Default)]
struct NetCache<T> {
    mlp: MlpCache<T>,
    slots: SlotCache<T>,
}

impl Net {
    fn forward<'c, T: Real>(&self, p: &[T], obs: &[T], n: usize, c: &'c mut NetCache<T>) -> &'c [T] {
        match self {
            Net::Mlp(m) => m.forward(p, obs, n, &mut c.mlp),
            Net::Slots(s) => s.forward(p, obs, n, &mut c.slots),
        }
    }

    fn backward<T: Real>(&self, p: &[T], g: &mut [T], c: &mut NetCache<T>, dy: &[T]) {
        match self {
            Net::Mlp(m) => m.backward(p, g, &mut c.mlp, dy, None),
            Net::Slots(s) => s.backward(p, g, &mut c.slots, dy),
        }
    }
}

/// Forward caches for one batch.
#[derive(Clone, Debug, Default)]
pub struct AcCache<T> {
    actor: NetCache<T>,
    critic: NetCache<T>,
}

impl<T: Real> ActorCritic<T> {
    /// The networks `cfg` names for an environment of `obs_dim` inputs and
    /// `n_actions` actions, whose observation is made of `slots` if any.
    pub fn new<R: Rng + ?Sized>(
        obs_dim: usize,
        n_actions: usize,
        slots: Option<SlotShape>,
        cfg: &PolicyConfig,
        rng: &mut R,
    ) -> Result<Self> {
        let mut params = Params::new();
        let slots = match (cfg.kind, slots) {
            (PolicyKind::Mlp, _) | (PolicyKind::Auto, None) => None,
            (_, Some(s)) if s.obs_dim() == obs_dim && s.actions() == n_actions => Some(s),
            (_, Some(s)) => {
                return Err(Error::State(format!("slots {s:?} do not make {obs_dim} inputs and {n_actions} actions")));
            }
            (PolicyKind::Slots, None) => {
                return Err(Error::config(
                    "policy.kind",
                    "`slots` needs an environment whose observation is made of slots (power); use `mlp`",
                ));
            }
        };
        let (actor, critic) = match slots {
            None => {
                let sizes = |out| [&[obs_dim][..], &cfg.hidden, &[out]].concat();
                let a = Mlp::new(&mut params, "actor", &sizes(n_actions), cfg.activation, Activation::Identity);
                let c = Mlp::new(&mut params, "critic", &sizes(1), cfg.activation, Activation::Identity);
                // CleanRL's gains: 0.01 on the policy head (near-uniform start), 1 on the value head.
                a.init(&mut params, rng, 0.01);
                c.init(&mut params, rng, 1.0);
                (Net::Mlp(a), Net::Mlp(c))
            }
            Some(s) => {
                let a = SlotNet::new(&mut params, "actor", s, &cfg.hidden, cfg.activation, true, 1);
                let c = SlotNet::new(&mut params, "critic", s, &cfg.hidden, cfg.activation, false, 1);
                a.init(&mut params, rng, 0.01);
                c.init(&mut params, rng, 1.0);
                (Net::Slots(a), Net::Slots(c))
            }
        };
        Ok(Self { params, actor, critic, obs_dim, n_actions })
    }

    /// Logits (`n × A`) and values (`n`) for `n` observations.
    pub fn forward<'c>(&self, obs: &[T], n: usize, cache: &'c mut AcCache<T>) -> (&'c [T], &'c [T]) {
        let logits = self.actor.forward(&self.params.values, obs, n, &mut cache.actor);
        let values = self.critic.forward(&self.params.values, obs, n, &mut cache.critic);
        (logits, values)
    }

    /// The actor's and the critic's structure by tensor name.
    pub fn spec(&self) -> (NetSpec, NetSpec) {
        let net = |n: &Net| match n {
            Net::Mlp(m) => NetSpec::Mlp(m.spec(self.params.layout())),
            Net::Slots(s) => s.spec(self.params.layout()),
        };
        (net(&self.actor), net(&self.critic))
    }

    /// The `policy` blob of the weights message.
    pub fn to_blob(&self) -> Blob {
        Blob {
            layout: self.params.layout().clone(),
            values: self.params.values.iter().map(|v| v.f64() as f32).collect(),
        }
    }

    /// Loads a `policy` blob; its layout must be this network's.
    pub fn load_blob(&mut self, blob: &Blob) -> Result<()> {
        let values: Vec<T> = blob.values.iter().map(|&v| T::c(v as f64)).collect();
        self.params.load(&blob.layout, &values)
    }

    /// Values only, for bootstrapping.
    pub fn values<'c>(&self, obs: &[T], n: usize, cache: &'c mut AcCache<T>) -> &'c [T] {
        self.critic.forward(&self.params.values, obs, n, &mut cache.critic)
    }

    /// Accumulates parameter gradients for loss gradients w.r.t. the last
    /// forward's logits and values.
    pub fn backward(&mut self, cache: &mut AcCache<T>, dlogits: &[T], dvalues: &[T]) {
        let (p, g) = (&self.params.values, &mut self.params.grads);
        self.actor.backward(p, g, &mut cache.actor, dlogits);
        self.critic.backward(p, g, &mut cache.critic, dvalues);
    }

    /// Samples one action per observation among those `masks` allows
    /// (`n × A`, if given); writes actions and their log-probs.
    #[allow(clippy::too_many_arguments)]
    pub fn act<R: Rng + ?Sized>(
        &self,
        obs: &[T],
        masks: Option<&[bool]>,
        n: usize,
        rng: &mut R,
        cache: &mut AcCache<T>,
        actions: &mut Vec<u32>,
        logp: &mut Vec<f32>,
    ) {
        let a = self.n_actions;
        let logits = self.actor.forward(&self.params.values, obs, n, &mut cache.actor);
        actions.clear();
        logp.clear();
        let mut c = Categorical::from_logits(&logits[..a]);
        for (k, row) in logits.chunks_exact(a).enumerate() {
            c.set_masked_logits(row, masks.map(|m| &m[k * a..(k + 1) * a]));
            let x = c.sample_with(rng.random());
            actions.push(x as u32);
            logp.push(c.log_prob(x).f64() as f32);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rl::{LossConfig, actor_critic_loss};
    use rand::SeedableRng;

    /// The full loss, through both networks, against finite differences.
    #[test]
    fn full_actor_critic_gradient_matches_finite_differences() {
        check_gradient(4, 3, None);
        let shape = SlotShape { slots: 3, block: 4, tail: 2, verbs: 2 };
        check_gradient(shape.obs_dim(), shape.actions(), Some(shape));
    }

    /// `auto` picks the slot network where the environment offers slots,
    /// `mlp` overrides it, and `slots` without them is a config error.
    #[test]
    fn the_policy_kind_follows_the_environment() {
        let shape = SlotShape { slots: 3, block: 4, tail: 2, verbs: 2 };
        let with = |kind, slots| {
            let cfg = PolicyConfig { kind, ..PolicyConfig::default() };
            ActorCritic::<f32>::new(14, 7, slots, &cfg, &mut rand_chacha::ChaCha8Rng::seed_from_u64(1))
        };
        let names =
            |ac: ActorCritic<f32>| ac.params.layout().tensors().iter().map(|t| t.name.clone()).collect::<Vec<_>>();
        assert!(names(with(PolicyKind::Auto, Some(shape)).unwrap()).iter().any(|n| n.starts_with("actor.head")));
        assert!(names(with(PolicyKind::Mlp, Some(shape)).unwrap()).iter().all(|n| !n.contains("head")));
        assert!(names(with(PolicyKind::Auto, None).unwrap()).iter().all(|n| !n.contains("head")));
        let e = with(PolicyKind::Slots, None).unwrap_err().to_string();
        assert!(e.contains("policy.kind"), "{e}");
    }

    fn check_gradient(obs_dim: usize, n_actions: usize, slots: Option<SlotShape>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let cfg = PolicyConfig { hidden: vec![8, 6], activation: Activation::Tanh, ..PolicyConfig::default() };
        let mut ac = ActorCritic::<f64>::new(obs_dim, n_actions, slots, &cfg, &mut rng).unwrap();
        // Bigger policy-head weights so the check is not dominated by the near-uniform start.
        for v in ac.params.values.iter_mut() {
            *v += 0.2 * rng.random_range(-1.0..1.0);
        }
        let n = 5;
        let obs: Vec<f64> = (0..n * obs_dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let actions: Vec<u32> = (0..n).map(|_| rng.random_range(0..n_actions as u32)).collect();
        let adv: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let tgt: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let lc = LossConfig { vf_coef: 0.5, ent_coef: 0.1, ..LossConfig::default() };
        let loss = |ac: &ActorCritic<f64>| {
            let mut cache = AcCache::default();
            let (l, v) = ac.forward(&obs, n, &mut cache);
            let (mut dl, mut dv) = (vec![0.0; l.len()], vec![0.0; n]);
            actor_critic_loss(l, None, v, &actions, &adv, &tgt, &lc, &mut dl, &mut dv).total
        };
        let mut cache = AcCache::default();
        let (l, v) = ac.forward(&obs, n, &mut cache);
        let (l, v) = (l.to_vec(), v.to_vec());
        let (mut dl, mut dv) = (vec![0.0; l.len()], vec![0.0; n]);
        actor_critic_loss(&l, None, &v, &actions, &adv, &tgt, &lc, &mut dl, &mut dv);
        ac.params.zero_grad();
        ac.backward(&mut cache, &dl, &dv);
        let grads = ac.params.grads.clone();
        let eps = 1e-6;
        for i in 0..grads.len() {
            let mut probe = ac.clone();
            probe.params.values[i] += eps;
            let up = loss(&probe);
            probe.params.values[i] -= 2.0 * eps;
            let fd = (up - loss(&probe)) / (2.0 * eps);
            assert!((fd - grads[i]).abs() < 1e-7 * (1.0 + fd.abs()), "param {i}: fd {fd} vs bp {}", grads[i]);
        }
    }
}
