//! A permutation-equivariant network over an observation made of slots: one
//! shared encoder reads every slot, their mean and the observation's tail
//! make a summary, and one shared head scores each slot's verbs from that
//! slot's code and the summary. A last MLP reads the summary alone: the
//! policy's `finish` logit, or the critic's value.
//!
//! Observation: `slots × block` features, then `tail`. Output: `slots ×
//! verbs` scores then the summary head's `out` values (policy), or `out`
//! values alone (critic, no slot head). The parameter count does not grow
//! with the number of slots, so IEEE 8500's work list needs no 3 000-wide
//! input layer.

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::{Activation, Mlp, MlpCache, Params};
use crate::num::Real;

/// How an observation splits into slots, and the verbs each slot scores.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlotShape {
    pub slots: usize,
    /// Features per slot.
    pub block: usize,
    /// Features after the slots.
    pub tail: usize,
    /// Actions per slot; the policy's last action reads the summary.
    pub verbs: usize,
}

impl SlotShape {
    pub fn obs_dim(&self) -> usize {
        self.slots * self.block + self.tail
    }
    pub fn actions(&self) -> usize {
        self.slots * self.verbs + 1
    }
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SlotNet {
    pub(super) shape: SlotShape,
    pub(super) encoder: Mlp,
    pub(super) summary: Mlp,
    /// Scores a slot's verbs from its code and the summary (policy only).
    pub(super) head: Option<Mlp>,
    /// Reads the summary: `finish`, or the value.
    pub(super) out: Mlp,
    width: usize,
    act: Activation,
}

#[derive(Clone, Debug, Default)]
pub struct SlotCache<T> {
    n: usize,
    encoder: MlpCache<T>,
    summary: MlpCache<T>,
    head: MlpCache<T>,
    out: MlpCache<T>,
    x: Vec<T>,
    codes: Vec<T>,
    y: Vec<T>,
    d_head: Vec<T>,
    d_summary: Vec<T>,
    d_out: Vec<T>,
    d_codes: Vec<T>,
    d_slot: Vec<T>,
    d_tail: Vec<T>,
}

impl SlotNet {
    /// Tensors under `{prefix}.encoder|summary|head|out`; `hidden` (≥ 1
    /// width) sets the encoder's layers, its last width the code's.
    /// `scores` adds the slot head (a policy); without it only `out` reads.
    pub fn new<T: Real>(
        params: &mut Params<T>,
        prefix: &str,
        shape: SlotShape,
        hidden: &[usize],
        act: Activation,
        scores: bool,
        out: usize,
    ) -> Self {
        let width = *hidden.last().expect("a hidden width");
        let encoder = Mlp::new(params, &format!("{prefix}.encoder"), &[&[shape.block][..], hidden].concat(), act, act);
        let summary = Mlp::new(params, &format!("{prefix}.summary"), &[width + shape.tail, width], act, act);
        let head = scores.then(|| {
            Mlp::new(params, &format!("{prefix}.head"), &[2 * width, width, shape.verbs], act, Activation::Identity)
        });
        let out = Mlp::new(params, &format!("{prefix}.out"), &[width, out], act, Activation::Identity);
        Self { shape, encoder, summary, head, out, width, act }
    }

    /// CleanRL's init throughout, `out_gain` on the output layers. The
    /// encoder and the summary end in the hidden activation, so their last
    /// layers take its gain like any hidden layer.
    pub fn init<T: Real, R: Rng + ?Sized>(&self, params: &mut Params<T>, rng: &mut R, out_gain: f64) {
        self.encoder.init(params, rng, self.act.gain());
        self.summary.init(params, rng, self.act.gain());
        if let Some(h) = &self.head {
            h.init(params, rng, out_gain);
        }
        self.out.init(params, rng, out_gain);
    }

    pub fn shape(&self) -> SlotShape {
        self.shape
    }

    pub fn output_dim(&self) -> usize {
        self.head.as_ref().map_or(0, |_| self.shape.slots * self.shape.verbs) + self.out.output_dim()
    }

    /// Runs on `n` observations (`n × obs_dim`); returns `n × output_dim`.
    pub fn forward<'c, T: Real>(&self, p: &[T], obs: &[T], n: usize, c: &'c mut SlotCache<T>) -> &'c [T] {
        let SlotShape { slots, block, verbs, .. } = self.shape;
        let (d, w) = (self.shape.obs_dim(), self.width);
        assert_eq!(obs.len(), n * d, "slot net input size");
        c.n = n;
        // Slots come first in each row, so a row's slots are contiguous.
        c.x.clear();
        (0..n).for_each(|r| c.x.extend_from_slice(&obs[r * d..r * d + slots * block]));
        let codes = self.encoder.forward(p, &c.x, n * slots, &mut c.encoder);
        c.codes.clear();
        c.codes.extend_from_slice(codes);
        c.x.clear();
        let scale = T::c(1.0 / slots as f64);
        for r in 0..n {
            let row = &c.codes[r * slots * w..(r + 1) * slots * w];
            c.x.extend((0..w).map(|k| (0..slots).fold(T::zero(), |s, j| s + row[j * w + k]) * scale));
            c.x.extend_from_slice(&obs[r * d + slots * block..(r + 1) * d]);
        }
        let s = self.summary.forward(p, &c.x, n, &mut c.summary);
        let o = self.out.forward(p, s, n, &mut c.out);
        let k = self.out.output_dim();
        c.y.clear();
        match &self.head {
            None => c.y.extend_from_slice(o),
            Some(head) => {
                c.x.clear();
                for r in 0..n {
                    for j in 0..slots {
                        c.x.extend_from_slice(&c.codes[(r * slots + j) * w..(r * slots + j + 1) * w]);
                        c.x.extend_from_slice(&s[r * w..(r + 1) * w]);
                    }
                }
                let scores = head.forward(p, &c.x, n * slots, &mut c.head);
                for r in 0..n {
                    c.y.extend_from_slice(&scores[r * slots * verbs..(r + 1) * slots * verbs]);
                    c.y.extend_from_slice(&o[r * k..(r + 1) * k]);
                }
            }
        }
        &c.y
    }

    /// Backprop of `dy` (`n × output_dim`, w.r.t. the last forward's output)
    /// into the parameter gradients `g`.
    pub fn backward<T: Real>(&self, p: &[T], g: &mut [T], c: &mut SlotCache<T>, dy: &[T]) {
        let SlotShape { slots, verbs, tail, .. } = self.shape;
        let (n, w, k) = (c.n, self.width, self.out.output_dim());
        assert_eq!(dy.len(), n * self.output_dim(), "slot net output-gradient size");
        let per = self.output_dim();
        // The summary's gradient: from `out`, and from every slot's head input.
        c.d_out.clear();
        (0..n).for_each(|r| c.d_out.extend_from_slice(&dy[r * per + per - k..(r + 1) * per]));
        c.d_summary.resize(n * w, T::zero());
        self.out.backward(p, g, &mut c.out, &c.d_out, Some(&mut c.d_summary));
        c.d_codes.clear();
        c.d_codes.resize(n * slots * w, T::zero());
        if let Some(head) = &self.head {
            c.d_slot.clear();
            (0..n).for_each(|r| c.d_slot.extend_from_slice(&dy[r * per..r * per + slots * verbs]));
            c.d_head.resize(n * slots * 2 * w, T::zero());
            head.backward(p, g, &mut c.head, &c.d_slot, Some(&mut c.d_head));
            for r in 0..n {
                for j in 0..slots {
                    let at = (r * slots + j) * 2 * w;
                    for q in 0..w {
                        c.d_codes[(r * slots + j) * w + q] = c.d_head[at + q];
                        c.d_summary[r * w + q] += c.d_head[at + w + q];
                    }
                }
            }
        }
        c.d_tail.resize(n * (w + tail), T::zero());
        self.summary.backward(p, g, &mut c.summary, &c.d_summary, Some(&mut c.d_tail));
        let scale = T::c(1.0 / slots as f64);
        for r in 0..n {
            for j in 0..slots {
                for q in 0..w {
                    let pooled = c.d_tail[r * (w + tail) + q] * scale;
                    c.d_codes[(r * slots + j) * w + q] += pooled;
                }
            }
        }
        self.encoder.backward(p, g, &mut c.encoder, &c.d_codes, None);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::num::central_diff;
    use rand::SeedableRng;

    fn check(scores: bool) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let shape = SlotShape { slots: 3, block: 4, tail: 2, verbs: 2 };
        let mut params = Params::<f64>::new();
        let net = SlotNet::new(&mut params, "s", shape, &[5, 4], Activation::Tanh, scores, 1);
        net.init(&mut params, &mut rng, 1.0);
        for v in params.values.iter_mut() {
            *v += 0.1 * rng.random_range(-1.0..1.0);
        }
        let n = 2;
        let obs: Vec<f64> = (0..n * shape.obs_dim()).map(|_| rng.random_range(-1.0..1.0)).collect();
        let weights: Vec<f64> = (0..n * net.output_dim()).map(|_| rng.random_range(-1.0..1.0)).collect();
        // L = Σ c ⊙ y + ½ Σ y².
        let loss = |y: &[f64]| y.iter().zip(&weights).map(|(y, c)| c * y + 0.5 * y * y).sum::<f64>();
        let mut cache = SlotCache::default();
        let y = net.forward(&params.values, &obs, n, &mut cache).to_vec();
        let dy: Vec<f64> = y.iter().zip(&weights).map(|(y, c)| c + y).collect();
        params.zero_grad();
        let mut g = std::mem::take(&mut params.grads);
        net.backward(&params.values, &mut g, &mut cache, &dy);
        let fd = central_diff(
            |p| {
                let mut c = SlotCache::default();
                loss(net.forward(p, &obs, n, &mut c))
            },
            &params.values,
        );
        for (i, (a, b)) in g.iter().zip(&fd).enumerate() {
            assert!((a - b).abs() < 1e-6 * (1.0 + b.abs()), "scores {scores}, param {i}: backprop {a}, fd {b}");
        }
    }

    #[test]
    fn slot_net_gradients_match_finite_differences() {
        check(true);
        check(false);
    }

    /// Permuting the slots permutes their scores and leaves the summary's
    /// output alone.
    #[test]
    fn permuting_the_slots_permutes_their_scores() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let shape = SlotShape { slots: 4, block: 3, tail: 2, verbs: 2 };
        let mut params = Params::<f64>::new();
        let net = SlotNet::new(&mut params, "s", shape, &[6], Activation::Relu, true, 1);
        net.init(&mut params, &mut rng, 1.0);
        let obs: Vec<f64> = (0..shape.obs_dim()).map(|_| rng.random_range(-1.0..1.0)).collect();
        let order = [2, 0, 3, 1];
        let mut moved = obs.clone();
        for (to, &from) in order.iter().enumerate() {
            moved[to * 3..to * 3 + 3].copy_from_slice(&obs[from * 3..from * 3 + 3]);
        }
        let y = net.forward(&params.values, &obs, 1, &mut SlotCache::default()).to_vec();
        let z = net.forward(&params.values, &moved, 1, &mut SlotCache::default()).to_vec();
        for (to, &from) in order.iter().enumerate() {
            for v in 0..2 {
                assert!((z[to * 2 + v] - y[from * 2 + v]).abs() < 1e-12);
            }
        }
        assert!((z[8] - y[8]).abs() < 1e-12);
    }
}
