//! The environment interface: reset, step, and the state a resume restores.

use super::*;

impl Env for PowerEnv {
    fn observation_space(&self) -> Space {
        let len = self.layout.len();
        Space::Box { low: vec![f32::NEG_INFINITY; len], high: vec![f32::INFINITY; len] }
    }

    fn action_space(&self) -> Space {
        Space::Discrete(self.layout.actions())
    }

    fn reset(&mut self, seed: Option<u64>, obs: &mut [f32]) {
        if let Some(s) = seed {
            self.state.rng = ChaCha8Rng::seed_from_u64(s);
        }
        let sigma = self.cfg.load_sigma;
        // Loads whose flow does not converge (about 1 draw in 2 000 on IEEE
        // 8500) are drawn again and counted as redraws: an episode never
        // starts from the last one's voltages.
        let mut diverged = 0u32;
        loop {
            self.state.loads = self.grid.draw_loads(&mut self.state.rng, sigma);
            self.state.controls = None;
            match self.sample_attack() {
                Err(Error::NoConvergence { .. }) if (diverged as usize) < MAX_DRAWS => diverged += 1,
                // The construction's probe found attacks that leave the network
                // unobservable, so 4096 misses in a row do not happen in practice;
                // if they do, the episode starts from the last draw, logged loudly.
                Err(e) => {
                    tracing::error!(case = %self.cfg.case, "{e}");
                    break;
                }
                Ok(_) => break,
            }
        }
        self.state.redraws += u64::from(diverged);
        self.state.episode_redraws += diverged;
        self.diverged += u64::from(diverged);
        self.write_obs(obs);
    }

    fn step(&mut self, action: usize, obs: &mut [f32]) -> Step {
        let (verbs, before) = (self.layout.verbs(), self.state.count);
        self.state.steps += 1;
        // An index past `finish` is refused like an unaffordable action (it
        // only uses a step); `VecEnv::step` rejects one before it gets here.
        let finish = action == self.finish_action();
        let spent = self.state.spent;
        let mut acted = None;
        if action < self.finish_action()
            && let Some(&k) = self.list.get(action / verbs)
        {
            let seen = self.seen_effect(k);
            acted = self.act(k, action % verbs).then_some((k, action % verbs, seen));
        }
        let cost = self.state.spent - spent;
        if self.cfg.drift {
            let sigma = self.cfg.load_sigma;
            let next = self.grid.drift(&self.state.loads, &mut self.state.rng, sigma);
            let last = std::mem::replace(&mut self.state.loads, next);
            let from = std::mem::replace(&mut self.state.controls, self.settled.clone());
            if let Err(e) = self.rebuild() {
                // The last operating point stands, loads and controls with its
                // solution, so that a resume from here solves what stands.
                tracing::warn!(case = %self.cfg.case, "drift: {e}");
                (self.state.loads, self.state.controls) = (last, from);
                self.drift_held += 1;
                self.observe();
                self.rank();
            }
        } else {
            self.observe();
            self.rank();
        }
        // The operator's memory of what failed: a verb whose action changed
        // neither the sensor's telemetry nor the model's observable count is
        // marked tried; any action on it that does clears its marks, since
        // what it tried may work from where it stands now.
        if let Some((k, verb, seen)) = acted {
            if self.seen_effect(k) == seen {
                self.state.tried[k] |= 1 << verb;
            } else {
                self.state.tried[k] = 0;
            }
        }
        self.state.noise_seed = self.state.rng.random();
        let terminated = finish || self.state.count == self.net.len();
        let truncated = !terminated && self.state.steps >= self.cfg.max_steps;
        self.state.done = terminated || truncated;
        let reward = match self.cfg.reward {
            RewardMode::Dense => self.state.count as f64 - before as f64 - cost,
            RewardMode::Sparse if self.state.done => {
                self.state.count as f64 - self.state.base_count as f64 - self.state.spent
            }
            RewardMode::Sparse => 0.0,
        };
        self.write_obs(obs);
        Step { reward: reward as f32, terminated, truncated }
    }

    fn success(&self) -> bool {
        self.state.done && self.state.count == self.net.len()
    }

    fn masks_actions(&self) -> bool {
        true
    }

    /// Empty slots, unaffordable verbs and verbs that cannot change
    /// anything are masked ([`PowerEnv::can`]); `finish` never is.
    fn action_mask(&self, mask: &mut [bool]) {
        let verbs = self.layout.verbs();
        mask.fill(false);
        let (occupied, mut seen) = (self.occupied(), vec![false; self.grid.net.len()]);
        for (j, &k) in self.list.iter().enumerate() {
            let targets = self.targets_given(k, &occupied, &mut seen);
            for verb in 0..verbs {
                mask[j * verbs + verb] = self.can(k, verb, &targets);
            }
        }
        mask[self.finish_action()] = true;
    }

    fn physics(&self) -> Option<&dyn Physics> {
        Some(&self.physics)
    }

    fn slot_shape(&self) -> Option<crate::nn::SlotShape> {
        let l = self.layout;
        Some(crate::nn::SlotShape { slots: l.slots, block: l.block(), tail: ObsLayout::TAIL, verbs: l.verbs() })
    }

    fn observation_parts(&self) -> Vec<(&'static str, usize)> {
        self.layout.parts()
    }

    fn episode_redraws(&self) -> u32 {
        self.state.episode_redraws
    }

    fn save_state(&self) -> Vec<u8> {
        crate::env::snapshot(&self.state)
    }

    fn load_state(&mut self, bytes: &[u8]) -> Result<()> {
        let state: State = crate::env::restore(bytes)?;
        if state.sensors.len() != self.grid.deployment.len()
            || state.sensors.iter().zip(&self.section_of).any(|(s, &section)| {
                s.site >= self.grid.net.len() || s.channel >= self.cfg.channels || s.section != section
            })
            || state.tried.len() != state.sensors.len()
        {
            return Err(Error::State("the saved sensors do not fit this network".into()));
        }
        self.state = state;
        self.rebuild()
    }
}
