use crate::num::Real;

/// A categorical distribution over one row of logits, optionally masked.
/// Log-probabilities, probabilities and entropy are computed once, so the
/// loss's hot loop does one `exp` per logit; [`Categorical::set_logits`]
/// reuses the buffers. A masked action has probability 0 (log-probability
/// −∞), takes no part in the entropy, and gets no gradient.
#[derive(Clone, Debug, PartialEq)]
pub struct Categorical<T> {
    logp: Vec<T>,
    p: Vec<T>,
    entropy: T,
}

impl<T: Real> Categorical<T> {
    /// Numerically stable log-softmax of `logits`.
    pub fn from_logits(logits: &[T]) -> Self {
        let mut c = Self { logp: Vec::new(), p: Vec::new(), entropy: T::zero() };
        c.set_logits(logits);
        c
    }

    /// Softmax over the actions `mask` allows (`true`: valid); at least
    /// one must be.
    pub fn from_masked_logits(logits: &[T], mask: &[bool]) -> Self {
        let mut c = Self { logp: Vec::new(), p: Vec::new(), entropy: T::zero() };
        c.set_masked_logits(logits, Some(mask));
        c
    }

    /// Re-targets this distribution at new logits without allocating.
    pub fn set_logits(&mut self, logits: &[T]) {
        self.set_masked_logits(logits, None);
    }

    /// [`Categorical::set_logits`] over the actions `mask` allows, if given.
    pub fn set_masked_logits(&mut self, logits: &[T], mask: Option<&[bool]>) {
        self.logp.clear();
        self.logp.extend_from_slice(logits);
        if let Some(mask) = mask {
            debug_assert!(mask.len() == logits.len() && mask.contains(&true));
            self.logp.iter_mut().zip(mask).filter(|(_, ok)| !**ok).for_each(|(l, _)| *l = T::neg_infinity());
        }
        log_softmax_in_place(&mut self.logp);
        self.p.clear();
        self.p.extend(self.logp.iter().map(|l| l.exp()));
        // p = 0 terms are skipped: a masked action's 0·(−∞) is not a number.
        self.entropy = -self.p.iter().zip(&self.logp).filter(|(p, _)| **p > T::zero()).map(|(&p, &l)| p * l).sum::<T>();
    }

    pub fn log_probs(&self) -> &[T] {
        &self.logp
    }

    pub fn log_prob(&self, a: usize) -> T {
        self.logp[a]
    }

    pub fn prob(&self, a: usize) -> T {
        self.p[a]
    }

    /// `H = −Σ p log p`.
    pub fn entropy(&self) -> T {
        self.entropy
    }

    /// Inverse-CDF sample from a uniform `u ∈ [0, 1)`. Never an action of
    /// probability 0, even where rounding leaves the sum short of `u`.
    pub fn sample_with(&self, u: f64) -> usize {
        let mut acc = 0.0;
        for (a, &p) in self.p.iter().enumerate() {
            acc += p.f64();
            if u < acc && p > T::zero() {
                return a;
            }
        }
        self.p.iter().rposition(|&p| p > T::zero()).unwrap_or(self.p.len() - 1)
    }

    /// The most probable action (the first of equals).
    pub fn mode(&self) -> usize {
        self.p.iter().enumerate().fold(0, |best, (a, &p)| if p > self.p[best] { a } else { best })
    }

    /// `d ← d + s · ∂ log p(a) / ∂ logits = d + s · (onehot(a) − p)`.
    pub fn grad_log_prob(&self, a: usize, s: T, d: &mut [T]) {
        d.iter_mut().zip(&self.p).for_each(|(d, &p)| *d -= s * p);
        d[a] += s;
    }

    /// `d ← d + s · ∂H / ∂ logits = d − s · p ⊙ (log p + H)`.
    pub fn grad_entropy(&self, s: T, d: &mut [T]) {
        let h = self.entropy;
        for ((d, &p), &l) in d.iter_mut().zip(&self.p).zip(&self.logp) {
            if p > T::zero() {
                *d -= s * p * (l + h);
            }
        }
    }
}

/// Log-softmax of one row, in place; −∞ entries (masked) stay −∞.
pub fn log_softmax_in_place<T: Real>(x: &mut [T]) {
    let max = x.iter().copied().fold(T::neg_infinity(), T::max);
    let lse = max + x.iter().map(|&v| (v - max).exp()).sum::<T>().ln();
    x.iter_mut().for_each(|v| *v -= lse);
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;

    use crate::num::central_diff as fd;

    #[test]
    fn log_prob_and_entropy_gradients_match_finite_differences() {
        let logits = [0.3, -1.2, 2.0, 0.0];
        let c = Categorical::from_logits(&logits);
        for a in 0..4 {
            let mut g = vec![0.0; 4];
            c.grad_log_prob(a, 1.0, &mut g);
            let want = fd(|l| Categorical::from_logits(l).log_prob(a), &logits);
            for (g, w) in g.iter().zip(&want) {
                assert!((g - w).abs() < 1e-8, "{g} vs {w}");
            }
        }
        let mut g = vec![0.0; 4];
        c.grad_entropy(1.0, &mut g);
        let want = fd(|l| Categorical::from_logits(l).entropy(), &logits);
        for (g, w) in g.iter().zip(&want) {
            assert!((g - w).abs() < 1e-8, "{g} vs {w}");
        }
    }

    #[test]
    fn closed_forms() {
        // Uniform over 4: H = ln 4, every log-prob −ln 4.
        let c = Categorical::from_logits(&[5.0, 5.0, 5.0, 5.0]);
        assert!((c.entropy() - 4f64.ln()).abs() < 1e-12);
        assert!((c.log_prob(2) + 4f64.ln()).abs() < 1e-12);
        // Softmax is shift-invariant and stable for large logits.
        let big = Categorical::from_logits(&[1000.0, 1001.0]);
        assert!((big.prob(1) - 1.0 / (1.0 + (-1f64).exp())).abs() < 1e-12);
        // Inverse-CDF sampling picks the bucket u falls in.
        let c = Categorical::from_logits(&[0.0, -1e9, 0.0]);
        assert_eq!(c.sample_with(0.49), 0);
        assert_eq!(c.sample_with(0.51), 2);
    }

    /// A mask leaves the softmax of the valid logits alone (closed form), so
    /// no draw, the mode and the edge of u included, lands on a masked
    /// action, and the entropy is the valid actions' own.
    #[test]
    fn a_masked_action_is_never_drawn() {
        let (logits, mask) = ([3.0, 0.5, -1.0, 2.0, 0.0], [false, true, true, false, true]);
        let c = Categorical::<f64>::from_masked_logits(&logits, &mask);
        let z: f64 = [0.5f64, -1.0, 0.0].iter().map(|l| l.exp()).sum();
        for (a, &ok) in mask.iter().enumerate() {
            let want = if ok { logits[a].exp() / z } else { 0.0 };
            assert!((c.prob(a) - want).abs() < 1e-12, "action {a}");
        }
        let h: f64 = [0.5f64, -1.0, 0.0].iter().map(|l| -(l.exp() / z) * (l.exp() / z).ln()).sum();
        assert!((c.entropy() - h).abs() < 1e-12);
        assert_eq!(c.mode(), 1);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut counts = [0usize; 5];
        for _ in 0..100_000 {
            counts[c.sample_with(rand::Rng::random(&mut rng))] += 1;
        }
        counts[c.sample_with(1.0 - f64::EPSILON)] += 1;
        assert_eq!((counts[0], counts[3]), (0, 0), "{counts:?}");
        assert!((counts[1] as f64 / 1e5 - c.prob(1)).abs() < 0.01, "{counts:?}");
        // The last valid action takes what rounding leaves past the sum.
        assert_eq!(Categorical::<f64>::from_masked_logits(&[0.0, 0.0], &[true, false]).sample_with(1.0), 0);
    }
}
