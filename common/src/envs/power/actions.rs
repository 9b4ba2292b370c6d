//! The verbs an operator has per work-list slot, what each costs, and what it does.

use super::*;

impl PowerEnv {
    /// The cost of verb `verb` (see [`ObsLayout::verbs`]).
    pub fn cost(&self, verb: usize) -> f64 {
        let c = self.cfg.costs;
        match verb {
            REENABLE => c.reenable,
            CHANNEL => c.channel,
            MODE => c.mode,
            REPLACE => c.replace,
            _ => c.relocate,
        }
    }

    /// The action index of `verb` on work-list slot `slot`.
    pub fn action(&self, slot: usize, verb: usize) -> usize {
        slot * self.layout.verbs() + verb
    }

    pub fn finish_action(&self) -> usize {
        self.layout.actions() - 1
    }

    /// What `action` does, by name: `finish`, `reenable`, `channel`, `mode`,
    /// `replace` or `relocate`.
    pub fn verb_name(&self, action: usize) -> &'static str {
        if action >= self.finish_action() {
            return "finish";
        }
        match action % self.layout.verbs() {
            REENABLE => "reenable",
            CHANNEL => "channel",
            MODE => "mode",
            REPLACE => "replace",
            _ => "relocate",
        }
    }

    pub const fn reenable_verb() -> usize {
        REENABLE
    }

    pub const fn channel_verb() -> usize {
        CHANNEL
    }

    pub const fn mode_verb() -> usize {
        MODE
    }

    pub const fn replace_verb() -> usize {
        REPLACE
    }

    /// Relocation to the sensor's `t`-th target.
    pub const fn relocate_verb(t: usize) -> usize {
        RELOCATE + t
    }

    /// Whether `verb` on sensor `k` is affordable and can change something,
    /// judged on what the operator sees (the alarms, the mode, the free
    /// buses nearby, what it already tried), never on the hidden fault:
    /// re-enabling needs an alarm, a replacement an alarm or a
    /// voltage-only sensor, a channel change a second channel, a relocation
    /// its target. A re-enable or a replacement tried without effect is
    /// masked until an action on the sensor has one: each leaves the sensor
    /// as it left it the first time, so it would fail the same way.
    /// `targets` are `k`'s.
    pub(super) fn can(&self, k: usize, verb: usize, targets: &[usize]) -> bool {
        let s = &self.state.sensors[k];
        let alarm = self.silent(s) || self.flagged(s);
        self.cost(verb) <= self.budget_left() + 1e-9
            && match verb {
                REENABLE => alarm && !self.tried(k, REENABLE),
                CHANNEL => self.cfg.channels > 1,
                MODE => true,
                REPLACE => (alarm || !s.full) && !self.tried(k, REPLACE),
                v => v - RELOCATE < targets.len(),
            }
    }

    /// Applies `verb` to sensor `k`; false if refused.
    pub(super) fn act(&mut self, k: usize, verb: usize) -> bool {
        let cost = self.cost(verb);
        if cost > self.budget_left() + 1e-9 {
            return false;
        }
        let targets = if verb >= RELOCATE { self.targets(k) } else { Vec::new() };
        let channels = self.cfg.channels;
        let s = &mut self.state.sensors[k];
        match verb {
            REENABLE if matches!(s.fault, Fault::Silenced | Fault::FalseData) => s.fault = Fault::None,
            CHANNEL => s.channel = (s.channel + 1) % channels,
            MODE => s.full = !s.full,
            REPLACE => {
                s.fault = Fault::None;
                s.full = true;
            }
            v if v >= RELOCATE => match targets.get(v - RELOCATE) {
                // The crew installs it sound, in full mode.
                Some(&t) => {
                    s.site = t;
                    s.fault = Fault::None;
                    s.full = true;
                }
                None => return false,
            },
            _ => {}
        }
        self.state.spent += cost;
        true
    }
}
