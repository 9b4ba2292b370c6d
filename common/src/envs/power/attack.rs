//! An episode's attack or contingency: drawn so that it leaves the network unobservable, and applied.

use super::*;

impl PowerEnv {
    /// A probe of [`PROBE_DRAWS`] attacks, from an RNG of its own: if none
    /// leaves the network unobservable, every episode would be a free
    /// success, so the configuration is refused.
    pub(super) fn check_attackable(&mut self) -> Result<()> {
        let saved = self.state.clone();
        self.state.rng = ChaCha8Rng::seed_from_u64(0x9e37_79b9);
        let mut found = false;
        for _ in 0..PROBE_DRAWS {
            self.draw_attack()?;
            if self.state.count < self.net.len() {
                found = true;
                break;
            }
        }
        self.state = saved;
        self.rebuild()?;
        if found {
            Ok(())
        } else {
            Err(Error::config(
                "env.attack",
                format!(
                    "{PROBE_DRAWS} draws of this attack all leave {} observable (its sensors are redundant enough): \
                     raise attack.sensors or attack.jam",
                    self.grid.name
                ),
            ))
        }
    }

    /// Draws attacks until one leaves the network unobservable, so that no
    /// episode is a free success; each extra draw is counted in
    /// [`PowerEnv::redraws`]. The construction's probe has shown that such
    /// draws exist; if [`MAX_DRAWS`] in a row still miss, that is an error.
    pub(super) fn sample_attack(&mut self) -> Result<Attack> {
        for i in 0..MAX_DRAWS {
            let attack = self.draw_attack()?;
            if self.state.count < self.net.len() {
                self.state.redraws += i as u64;
                self.state.episode_redraws = i as u32;
                return Ok(attack);
            }
        }
        Err(Error::config(
            "env.attack",
            format!(
                "{MAX_DRAWS} draws in a row left {} observable: raise attack.sensors or attack.jam",
                self.grid.name
            ),
        ))
    }

    /// Draws one attack and starts an episode under it.
    pub(super) fn draw_attack(&mut self) -> Result<Attack> {
        let (cfg, grid) = (self.cfg.clone(), self.grid.clone());
        let rng = &mut self.state.rng;
        let outage = (!grid.outages.is_empty() && rng.random_bool(cfg.attack.line_outage))
            .then(|| rng.random_range(0..grid.outages.len()));
        let sections = self.sections;
        // One section draws no section, so that such a feeder's episodes are as before sections.
        let jammed = rng.random_bool(cfg.attack.jam).then(|| {
            let section = if sections > 1 { rng.random_range(0..sections) } else { 0 };
            (section, rng.random_range(0..cfg.channels))
        });
        let k = cfg.attack.sensors;
        let m = cfg.attack.mix;
        let mut faults: Vec<(usize, Fault, (f64, f64))> = sample(rng, grid.deployment.len(), k)
            .into_iter()
            .map(|i| {
                let u = rng.random::<f64>() * (m.silence + m.false_data + m.ct_fault);
                let fault = if u < m.silence {
                    Fault::Silenced
                } else if u < m.silence + m.false_data {
                    Fault::FalseData
                } else {
                    Fault::CtFault
                };
                // False data is plausible, within ±30% and ±0.3 rad;
                // a false CT can be anything.
                let (mag, ang) = match fault {
                    Fault::CtFault => (rng.random_range(0.2..3.0), rng.random_range(-3.1..3.1)),
                    _ => (rng.random_range(0.7..1.3), rng.random_range(-0.3..0.3)),
                };
                (i, fault, (mag * f64::cos(ang), mag * f64::sin(ang)))
            })
            .collect();
        faults.sort_by_key(|f| f.0);
        let mut attack = Attack { outage, jammed, faults };
        if self.apply(attack.clone()).is_err() {
            // An outage whose power flow diverges: keep the rest of the attack.
            attack.outage = None;
            self.apply(attack.clone())?;
        }
        Ok(attack)
    }

    /// Starts an episode under `attack`.
    pub(super) fn apply(&mut self, attack: Attack) -> Result<()> {
        if attack.faults.iter().any(|f| f.0 >= self.grid.deployment.len()) {
            return Err(Error::State("a fault names a sensor that does not exist".into()));
        }
        self.state.sensors = self.initial_sensors(&attack);
        self.state.attack = attack;
        self.state.spent = 0.0;
        self.state.steps = 0;
        self.state.tried = vec![0; self.state.sensors.len()];
        self.state.done = false;
        self.state.noise_seed = self.state.rng.random();
        self.rebuild()?;
        self.state.base_count = self.state.count;
        Ok(())
    }

    /// Starts an episode under a given attack and loads, for hand-built scenarios.
    pub fn reset_to(&mut self, attack: Attack, loads: Loads, obs: &mut [f32]) -> Result<()> {
        self.state.loads = loads;
        self.state.controls = None;
        self.apply(attack)?;
        self.write_obs(obs);
        Ok(())
    }
}
