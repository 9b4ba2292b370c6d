//! Threat-environment steps per second, one thread, at N = 30, 100, 200:
//! - `raw`: move the UAV and draw the footprint's noisy readings;
//! - `full`: `Env::step`, i.e. raw plus the exact belief update, the Rényi
//!   gain, the observation, and resets with a fresh field when episodes end;
//! - `floor`: drawing the same number of N(0, 1) samples from the same RNG,
//!   measured in the same run: the cost of the noise alone, against which
//!   the other two are reported as ratios.
//!
//! Run: `cargo bench -p imsm-common --bench threat`.

use std::hint::black_box;
use std::time::Instant;

use imsm_common::env::Env;
use imsm_common::envs::threat::{ThreatConfig, ThreatEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Median steps per second over 5 runs of ~0.3 s, after a warm-up.
fn rate(mut step: impl FnMut()) -> f64 {
    let run = |step: &mut dyn FnMut(), secs: f64| {
        let t0 = Instant::now();
        let mut k = 0u64;
        while t0.elapsed().as_secs_f64() < secs {
            for _ in 0..1000 {
                step();
            }
            k += 1000;
        }
        k as f64 / t0.elapsed().as_secs_f64()
    };
    run(&mut step, 0.2);
    let mut r: Vec<f64> = (0..5).map(|_| run(&mut step, 0.3)).collect();
    r.sort_by(f64::total_cmp);
    r[2]
}

fn main() {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let actions: Vec<usize> = (0..4096).map(|_| rng.random_range(0..4)).collect();
    println!(
        "{:>4} {:>14} {:>14} {:>14} {:>11} {:>11}",
        "N", "floor steps/s", "raw steps/s", "full steps/s", "raw/floor", "full/floor"
    );
    for n in [30, 100, 200] {
        let cfg = ThreatConfig::with_size(n);
        let mut env = ThreatEnv::new(cfg).unwrap();
        let taps = env.taps().len();
        let mut obs = vec![0.0; env.layout().len()];
        env.reset(Some(1), &mut obs);

        let mut noise_rng = ChaCha8Rng::seed_from_u64(1);
        let floor = rate(|| {
            let mut s = 0.0;
            for _ in 0..taps {
                s += noise_rng.sample::<f64, _>(StandardNormal);
            }
            black_box(s);
        });
        let mut i = 0;
        let raw = rate(|| {
            env.move_and_read(actions[i & 4095]);
            i += 1;
            black_box(env.readings());
        });
        env.reset(Some(2), &mut obs);
        let full = rate(|| {
            let s = env.step(actions[i & 4095], &mut obs);
            i += 1;
            if s.terminated {
                env.reset(None, &mut obs);
            }
            black_box(&obs);
        });
        println!("{n:>4} {floor:>14.0} {raw:>14.0} {full:>14.0} {:>11.2} {:>11.2}", raw / floor, full / floor);
    }
}
