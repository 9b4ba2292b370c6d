//! An experiment file (`configs/experiments/*.toml`): cases × methods × seeds,
//! the budget of each case, and how trials are evaluated and judged converged.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::Deserialize;

/// The intrinsic methods a case trains with; Baseline 1 is evaluated, not trained.
pub const METHODS: [&str; 5] = ["none", "icm", "rnd", "lbs", "imsm"];

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Spec {
    /// Results go to `<results>/<name>/`.
    pub name: String,
    pub seeds: Vec<u64>,
    pub methods: Vec<String>,
    #[serde(default)]
    pub eval: EvalSpec,
    #[serde(default)]
    pub convergence: Convergence,
    /// Local actors per trial (`learner run --spawn-actors`).
    #[serde(default = "one")]
    pub spawn_actors: usize,
    /// The Zenoh run every trial trains on. Unset, each trial has its own
    /// (`<name>-<case>-<method>-<seed>`); remote actors need one name to wait
    /// on for the whole sweep, and follow each trial's learner on it.
    #[serde(default)]
    pub run: Option<String>,
    /// Extra `learner run` flags for every trial: how a cluster is reached,
    /// e.g. `["--connect", "tcp/router:7447"]` or a `--zenoh-config` with TLS.
    #[serde(default)]
    pub run_args: Vec<String>,
    #[serde(rename = "case")]
    pub cases: Vec<Case>,
}

/// The `learner run` flags a trial sets itself (from its case, method and seed, or always).
const TRIAL_FLAGS: [&str; 12] = [
    "--run",
    "--log-every",
    "--exit-with-parent",
    "--spawn-actors",
    "--checkpoint-dir",
    "--metrics",
    "--resume",
    "--config",
    "--env",
    "--seed",
    "--total-steps",
    "--intrinsic",
];

fn one() -> usize {
    1
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalSpec {
    pub episodes: usize,
    /// The first evaluation episode's seed; training seeds stay far below it.
    pub seed: u64,
    /// Evaluate Baseline 1 and random play on the same episodes, once per case.
    pub baselines: bool,
}

impl Default for EvalSpec {
    fn default() -> Self {
        Self { episodes: 100, seed: 1_000_001, baselines: true }
    }
}

/// A trial has converged when its smoothed extrinsic return stays within
/// `epsilon · scale` of its final value over at least the last `hold` of the
/// budget (the scale: the larger of the return's range over the training,
/// its final magnitude, and 1). The smoothed return at a point is the mean of
/// `mean_return_20` (the last 20 episodes' mean) over the `smooth` of the
/// budget before it, so that one lucky batch of episodes neither makes nor
/// breaks a plateau. `hold` and `smooth` are fractions of the case's
/// `total_steps`, so one rule fits budgets from 300 k to 20 M steps.
#[derive(Clone, Copy, Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Convergence {
    pub epsilon: f64,
    pub hold: f64,
    pub smooth: f64,
}

impl Default for Convergence {
    fn default() -> Self {
        Self { epsilon: 0.05, hold: 0.1, smooth: 0.05 }
    }
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Case {
    /// The case's directory name under the experiment's results.
    pub name: String,
    /// As `--env` takes it: `threat:30`, `power:ieee123@0.6`, …
    pub env: String,
    pub total_steps: u64,
    /// A run config the case starts from (relative to the working directory).
    pub config: Option<PathBuf>,
    /// Settings over `config`, as its TOML would hold them: `[case.set.intrinsic]
    /// posterior = "exact"`. Tables merge key by key; any other value replaces.
    #[serde(default)]
    pub set: toml::Table,
    /// The config every run of the case takes: `config`, or with `set` the
    /// merged file `Spec::prepare` wrote.
    #[serde(skip)]
    pub run_config: Option<PathBuf>,
}

/// `over` merged into `base`: tables key by key, any other value replacing.
pub fn merge(base: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (base.get_mut(k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            _ => {
                base.insert(k.clone(), v.clone());
            }
        }
    }
}

impl Spec {
    /// Sets each case's `run_config`: its `config`, or where it has `set`,
    /// `<root>/<case>/config.toml`, the two merged.
    pub fn prepare(&mut self, root: &Path) -> Result<()> {
        for (i, c) in self.cases.iter_mut().enumerate() {
            if c.set.is_empty() {
                c.run_config = c.config.clone();
                continue;
            }
            let mut base = match &c.config {
                Some(p) => {
                    let text = std::fs::read_to_string(p)
                        .with_context(|| format!("case[{i}].config: reading {}", p.display()))?;
                    toml::from_str(&text).with_context(|| format!("case[{i}].config: {}", p.display()))?
                }
                None => toml::Table::new(),
            };
            merge(&mut base, &c.set);
            let dir = root.join(&c.name);
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let path = dir.join("config.toml");
            let text = format!(
                "# {}'s config with case[{i}].set over it, as every run of the case takes it\n{}",
                c.name,
                toml::to_string(&base)?
            );
            imsm_common::checkpoint::write_atomic(&dir, "config.toml", text.as_bytes())?;
            c.run_config = Some(path);
        }
        Ok(())
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let spec: Spec = toml::from_str(&text).with_context(|| format!("invalid experiment {}", path.display()))?;
        spec.validate().with_context(|| format!("invalid experiment {}", path.display()))?;
        Ok(spec)
    }

    fn validate(&self) -> Result<()> {
        let ok_name = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
        if !ok_name(&self.name) {
            bail!("name: {:?} must be letters, digits, `-`, `_` or `.`", self.name);
        }
        if self.seeds.is_empty() || self.methods.is_empty() || self.cases.is_empty() {
            bail!("seeds, methods and [[case]] must each name at least one");
        }
        if let Some(m) = self.methods.iter().find(|m| !METHODS.contains(&m.as_str())) {
            bail!("methods: unknown {m:?}; expected one of {METHODS:?} (Baseline 1 comes with eval.baselines)");
        }
        for (i, c) in self.cases.iter().enumerate() {
            if !ok_name(&c.name) {
                bail!("case[{i}].name: {:?} must be letters, digits, `-`, `_` or `.`", c.name);
            }
            if self.cases[..i].iter().any(|d| d.name == c.name) {
                bail!("case[{i}].name: {:?} appears twice", c.name);
            }
        }
        if let Some(run) = &self.run
            && !ok_name(run)
        {
            bail!("run: {run:?} must be letters, digits, `-`, `_` or `.`");
        }
        // Each trial sets these itself; given twice, `learner run` would refuse every trial.
        if let Some(flag) = self.run_args.iter().find(|a| TRIAL_FLAGS.contains(&a.split('=').next().unwrap_or(a))) {
            let instead = match flag.split('=').next() {
                Some("--run") => "; set `run` instead",
                Some("--spawn-actors") => "; set `spawn_actors` instead",
                _ => "",
            };
            bail!("run_args: {flag:?} is set by each trial{instead}");
        }
        if self.eval.episodes == 0 {
            bail!("eval.episodes must be > 0");
        }
        let Convergence { epsilon, hold, smooth } = self.convergence;
        if !(epsilon > 0.0 && epsilon.is_finite()) {
            bail!("convergence.epsilon: {epsilon} must be > 0");
        }
        for (name, v) in [("hold", hold), ("smooth", smooth)] {
            if !(v > 0.0 && v <= 1.0) {
                bail!("convergence.{name}: {v} must be a fraction of the budget in (0, 1]");
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every shipped experiment parses, and each case's config file exists.
    #[test]
    fn the_shipped_experiments_parse() {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let dir = repo.join("configs/experiments");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            let spec = Spec::load(&path).unwrap_or_else(|e| panic!("{e:#}"));
            for c in &spec.cases {
                let config = c.config.as_ref().map(|p| repo.join(p));
                assert!(config.is_none_or(|p| p.exists()), "{}: case {}'s config is missing", path.display(), c.name);
            }
            n += 1;
        }
        assert!(n >= 3, "smoke, paper and extended");
    }

    /// `paper-wall.toml` times the paper's trials again, so each of its cases
    /// must be the paper's case of that name, budget and config, and its seeds the paper's.
    #[test]
    fn the_wall_time_rerun_has_the_papers_cases() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/experiments");
        let paper = Spec::load(&dir.join("paper.toml")).unwrap();
        let wall = Spec::load(&dir.join("paper-wall.toml")).unwrap();
        assert!(wall.seeds.iter().all(|s| paper.seeds.contains(s)), "{:?}", wall.seeds);
        assert_eq!((wall.methods.clone(), wall.spawn_actors), (paper.methods.clone(), paper.spawn_actors));
        assert_eq!((wall.eval.episodes, wall.eval.seed), (paper.eval.episodes, paper.eval.seed));
        for c in &wall.cases {
            let p = paper.cases.iter().find(|p| p.name == c.name);
            let p = p.unwrap_or_else(|| panic!("{} is not a paper case", c.name));
            assert_eq!(
                (&c.env, c.total_steps, &c.config, &c.set),
                (&p.env, p.total_steps, &p.config, &p.set),
                "{}",
                c.name
            );
        }
    }

    /// `set` merges into the case's config table by table, and replaces values.
    #[test]
    fn set_merges_into_the_config() {
        let mut base: toml::Table = toml::from_str("seed = 1\n[intrinsic]\nmethod = \"none\"\nc2 = 0.1\n").unwrap();
        let over: toml::Table =
            toml::from_str("seed = 2\n[intrinsic]\nposterior = \"exact\"\n[env]\nsize = 3\n").unwrap();
        merge(&mut base, &over);
        let want: toml::Table = toml::from_str(
            "seed = 2\n[intrinsic]\nmethod = \"none\"\nc2 = 0.1\nposterior = \"exact\"\n[env]\nsize = 3\n",
        )
        .unwrap();
        assert_eq!(base, want);
    }

    #[test]
    fn an_unknown_method_is_named() {
        let text = "name = \"x\"\nseeds = [1]\nmethods = [\"imsn\"]\n[[case]]\nname = \"c\"\nenv = \"cartpole\"\ntotal_steps = 1\n";
        let spec: Spec = toml::from_str(text).unwrap();
        let e = spec.validate().unwrap_err().to_string();
        assert!(e.contains("imsn") && e.contains("methods"), "{e}");
    }

    /// A flag each trial sets itself, given again in `run_args`, would fail
    /// every trial in `learner run`; it is refused up front, saying what to set.
    #[test]
    fn run_args_may_not_repeat_a_trials_own_flags() {
        let base = "name = \"x\"\nseeds = [1]\nmethods = [\"none\"]\n";
        let case = "[[case]]\nname = \"c\"\nenv = \"cartpole\"\ntotal_steps = 1\n";
        let check = |extra: &str| toml::from_str::<Spec>(&format!("{base}{extra}\n{case}")).unwrap().validate();
        let e = check("run_args = [\"--connect\", \"tcp/r:7447\", \"--run\", \"sweep\"]").unwrap_err().to_string();
        assert!(e.contains("run_args") && e.contains("set `run` instead"), "{e}");
        for flag in ["--seed=3", "--exit-with-parent"] {
            let e = check(&format!("run_args = [\"{flag}\"]")).unwrap_err().to_string();
            assert!(e.contains(flag), "{e}");
        }
        check("run = \"sweep\"\nrun_args = [\"--connect\", \"tcp/r:7447\", \"--mode\", \"client\"]").unwrap();
        let e = check("run = \"a/b\"").unwrap_err().to_string();
        assert!(e.contains("run:"), "{e}");
    }
}
