//! The power environment's speed on one thread, one `key=value` line per
//! item, each a median over repeats:
//! - `<feeder>_step_us`: one environment step with uniformly random
//!   actions, resets included, observability check and observation included;
//! - `<feeder>_observe_us`: one full numerical observability check from
//!   scratch on the same states (the check every step makes);
//! - `<feeder>_obs_us`: writing one observation (readings, noise, relocation
//!   targets of every work-list slot);
//! - `<feeder>_reset_us`: one reset (a time and a factor per load drawn,
//!   the power flow solved with controls, attack sampling, each try checked).
//!
//! On IEEE 123, EPRI's ckt7 and IEEE 8500, at the default configuration
//! (a varying state: the flow solved at every reset, controls acting),
//! with `drift` off and then on (`<feeder>_drift_…`: a re-solve every
//! step), and both again with the controls held (`…_held`). A case name as
//! the argument runs that case alone. Each is measured in
//! 5 rounds, the four interleaved within a round, and printed as the
//! median (range). Run: `cargo bench -p imsm-common --bench power_env`.

use std::hint::black_box;
use std::time::Instant;

use imsm_common::env::Env;
use imsm_common::envs::power::{PowerConfig, PowerEnv};
use imsm_common::grid::observe::numerical_from;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The median and the range, as `m (lo-hi)`.
fn spread(mut t: Vec<f64>) -> String {
    t.sort_by(f64::total_cmp);
    format!("{:.3} ({:.3}-{:.3})", t[t.len() / 2], t[0], t[t.len() - 1])
}

fn main() {
    let only = std::env::args().nth(1).filter(|a| !a.starts_with('-'));
    for (case, steps) in [("ieee123", 4_000), ("ckt7", 1_000), ("ieee8500", 100)] {
        if only.as_ref().is_some_and(|o| o != case) {
            continue;
        }
        for (drift, controls) in [(false, true), (true, true), (false, false), (true, false)] {
            let name = format!("{case}{}{}", if drift { "_drift" } else { "" }, if controls { "" } else { "_held" });
            bench(&name, PowerConfig { drift, controls, ..PowerConfig::with_case(case) }, steps);
        }
    }
}

fn bench(name: &str, cfg: PowerConfig, steps: usize) {
    {
        let mut env = PowerEnv::new(cfg).expect("env");
        let mut obs = vec![0.0; env.layout().len()];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let actions = env.layout().actions();
        env.reset(Some(1), &mut obs);
        let (mut step, mut observe, mut write, mut reset) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for _ in 0..5 {
            let t0 = Instant::now();
            for _ in 0..steps {
                let s = env.step(rng.random_range(0..actions), &mut obs);
                if s.terminated || s.truncated {
                    env.reset(None, &mut obs);
                }
            }
            step.push(t0.elapsed().as_secs_f64() * 1e6 / steps as f64);

            let reps = (steps / 10).max(10);
            let t0 = Instant::now();
            for _ in 0..reps {
                black_box(numerical_from(env.network(), env.direct(), env.config().zero_injection));
            }
            observe.push(t0.elapsed().as_secs_f64() * 1e6 / reps as f64);
            let t0 = Instant::now();
            for _ in 0..reps {
                env.write_obs(black_box(&mut obs));
            }
            write.push(t0.elapsed().as_secs_f64() * 1e6 / reps as f64);
            let t0 = Instant::now();
            for _ in 0..reps {
                env.reset(None, &mut obs);
            }
            reset.push(t0.elapsed().as_secs_f64() * 1e6 / reps as f64);
        }
        let ratio: Vec<f64> = step.iter().zip(&observe).map(|(s, o)| s / o).collect();
        let per_s: Vec<f64> = step.iter().map(|s| 1e6 / s).collect();
        println!("{name}_steps_per_s={}", spread(per_s));
        println!("{name}_step_us={}", spread(step));
        println!("{name}_observe_us={}", spread(observe));
        println!("{name}_step_over_observe={}", spread(ratio));
        println!("{name}_obs_us={}", spread(write));
        println!("{name}_reset_us={}", spread(reset));
        println!("{name}_held_solves={}", env.held_solves());
    }
}
