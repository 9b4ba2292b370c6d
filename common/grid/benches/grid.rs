//! Power-system timings, one thread, one line of `key=value` per item, each
//! the median of repeated runs in milliseconds:
//! - `nr_<case>`: admittance matrix plus Newton–Raphson from a flat start;
//! - `<feeder>_cold` (IEEE 123 and 8500): parse the feeder and solve it
//!   with regulator and capacitor control;
//! - `<feeder>_resolve`: solve again with controls settled and nothing
//!   changed, from the last solution (what OpenDSS's `Solve` does the
//!   second time): "nothing changed", which measures almost nothing;
//! - `<feeder>_load_change`: controls off, the load multiplier moved
//!   between 0.90 and 1.08 before each solve, the solve alone timed, from
//!   the last solution (OpenDSS: `LoadMult`, then `Solve`);
//! - `<feeder>_observe`: the exact numerical observability check with the
//!   minimum placement (with zero injection on IEEE 123, without on 8500,
//!   where the zero-injection program is too slow; see the README);
//! - `<feeder>_observe_kcl`: the same check with zero injection and a
//!   seeded random third of the buses as PMUs, which leaves most of the
//!   work to eliminating the KCL rows.
//!
//! `scripts/bench/power` runs this beside OpenDSS, PYPOWER and pandapower
//! and reports ratios. Run alone: `cargo bench -p imsm-grid --bench grid`.

use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

use imsm_grid::feeder::Feeder;
use imsm_grid::matpower::Case;
use imsm_grid::matpower::{pf, ybus::Ybus};
use imsm_grid::{Network, observe, place};
use rand::SeedableRng;
use rand::seq::index::sample;
use rand_chacha::ChaCha8Rng;

fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[reps / 2]
}

/// Median time of a solve after the load multiplier moved (0.90 ↔ 1.08),
/// controls off, the change itself not timed.
fn load_change_ms(f: &mut Feeder, reps: usize) -> f64 {
    f.controls_off = true;
    let mut t: Vec<f64> = (0..=reps)
        .map(|k| {
            f.set_load_multiplier(if k % 2 == 0 { 0.90 } else { 1.08 }).expect("multiplier");
            let t0 = Instant::now();
            black_box(f.solve().expect("solves"));
            t0.elapsed().as_secs_f64() * 1e3
        })
        .skip(1)
        .collect();
    f.controls_off = false;
    f.set_load_multiplier(1.0).expect("multiplier");
    t.sort_by(f64::total_cmp);
    t[reps / 2]
}

fn main() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../data");
    for (case, reps) in [("case300", 50), ("case2869pegase", 11)] {
        let c = Case::load(&data.join(format!("matpower/{case}.m"))).expect("case");
        let ms = median_ms(reps, || {
            let y = Ybus::from_case(&c);
            black_box(pf::newton_raphson(&c, &y, pf::Options::default()).expect("converges"));
        });
        println!("nr_{case}={ms:.4}");
    }
    for (name, file, zero_injection) in
        [("ieee123", "123Bus/IEEE123Master.dss", true), ("ieee8500", "8500-Node/Master.dss", false)]
    {
        let master = data.join("opendss").join(file);
        let reps = if name == "ieee123" { 21 } else { 7 };
        let cold = median_ms(reps, || {
            let mut f = Feeder::load(&master).expect("feeder");
            black_box(f.solve().expect("solves"));
        });
        println!("{name}_cold={cold:.4}");
        let mut f = Feeder::load(&master).expect("feeder");
        f.solve().expect("solves");
        println!("{name}_resolve={:.4}", median_ms(10 * reps, || drop(black_box(f.solve().expect("solves")))));
        println!("{name}_load_change={:.4}", load_change_ms(&mut f, 10 * reps));
        let net = Network::from_feeder(&f);
        let pmus = place::minimum(&net, zero_injection).expect("placement").pmus;
        let check = median_ms(reps, || drop(black_box(observe::numerical(&net, &pmus, zero_injection))));
        println!("{name}_observe={check:.4}");
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let third = sample(&mut rng, net.len(), net.len() / 3).into_vec();
        let check = median_ms(reps, || drop(black_box(observe::numerical(&net, &third, true))));
        println!("{name}_observe_kcl={check:.4}");
    }
}
