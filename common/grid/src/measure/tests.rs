use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::matpower::Case;
use crate::matpower::pf;

fn solved() -> (Case, Ybus, Vec<c64>) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/matpower/case14.m");
    let case = Case::load(&path).unwrap();
    let y = Ybus::from_case(&case);
    let v = pf::newton_raphson(&case, &y, pf::Options::default()).unwrap().phasors();
    (case, y, v)
}

/// A second method: the branch currents a PMU reads, plus the bus shunt,
/// sum to the bus's injected current from Y·V; and the SCADA injection
/// equals the case's generation minus demand.
#[test]
fn noise_free_readings_obey_kirchhoff_and_the_case_data() {
    let (case, y, v) = solved();
    let snap = Snapshot { ybus: &y, v: &v };
    let injected = y.currents(&v);
    for (b, bus) in case.buses.iter().enumerate() {
        let shunt = c64::new(bus.gs, bus.bs) / case.base_mva * v[b];
        let pmu = snap.pmu(b);
        assert_eq!(pmu[0].value, v[b]);
        let total: c64 = pmu[1..].iter().map(|r| r.value).sum::<c64>() + shunt;
        assert!((total - injected[b]).norm() < 1e-12, "bus {}", bus.id);
        let scada = snap.scada(b);
        let pg: f64 = case.gens.iter().filter(|g| g.in_service && g.bus == bus.id).map(|g| g.pg).sum();
        if bus.kind == crate::matpower::BusKind::Pq {
            let s = scada[1].value * case.base_mva;
            assert!((s.re - (pg - bus.pd)).abs() < 1e-6 && (s.im + bus.qd).abs() < 1e-6, "bus {}: {s}", bus.id);
        }
    }
}

#[test]
fn errors_have_the_stated_spread_and_outlier_rate() {
    let (_, y, v) = solved();
    let snap = Snapshot { ybus: &y, v: &v };
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let all: Vec<usize> = (0..v.len()).collect();
    let noise = Noise::default();
    let (mut z2, mut count, mut outliers, mut total) = (0.0, 0usize, 0usize, 0usize);
    for _ in 0..400 {
        for r in snap.read(&all, &all, &noise, &mut rng) {
            total += 1;
            outliers += usize::from(r.outlier);
            if !r.outlier && r.sigma > 0.0 {
                z2 += (r.value - r.truth).norm_sqr() / (r.sigma * r.sigma);
                count += 1;
            }
        }
    }
    // E|e|²/σ² = 1 for regular readings (both kinds of noise).
    let ratio = z2 / count as f64;
    assert!((ratio - 1.0).abs() < 0.03, "mean squared error / σ² = {ratio}");
    // 2% outliers: a 99.9% binomial band around the rate.
    let rate = outliers as f64 / total as f64;
    let band = 3.3 * (0.02 * 0.98 / total as f64).sqrt();
    assert!((rate - 0.02).abs() < band, "outlier rate {rate} over {total}");
}

#[test]
fn readings_are_seeded() {
    let (_, y, v) = solved();
    let snap = Snapshot { ybus: &y, v: &v };
    let read = |seed| snap.read(&[1, 5], &[3], &Noise::default(), &mut ChaCha8Rng::seed_from_u64(seed));
    assert_eq!(read(4), read(4));
    assert_ne!(read(4), read(5));
    let exact = snap.read(&[1], &[], &Noise::exact(), &mut ChaCha8Rng::seed_from_u64(4));
    assert!(exact.iter().all(|r| r.value == r.truth));
}

fn ieee123() -> (Feeder, crate::feeder::FlowSolution) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/123Bus/IEEE123Master.dss");
    let mut f = Feeder::load(&path).unwrap();
    let sol = f.solve().unwrap();
    (f, sol)
}

/// Feeder readings on IEEE 123 against two other methods: the SCADA
/// injection at the source bus equals the power the Vsource delivers by
/// its own Thevenin equations, and at every zero-injection node the
/// currents into the elements cancel (Kirchhoff, as the solver solved
/// it). PMU currents are checked against OpenDSS's in
/// `scripts/ci/test-power-reference`.
#[test]
fn feeder_readings_meet_the_source_and_kirchhoff() {
    let (f, sol) = ieee123();
    let snap = FeederSnapshot { feeder: &f, v: &sol.v };
    let source = f.source_power(&sol.v);
    let bus = f.buses.iter().position(|b| b == "150").unwrap();
    let injected: c64 = snap.scada(bus).iter().filter(|t| t.quantity == Quantity::Injection).map(|t| t.value).sum();
    assert!((injected - source).norm() < 1e-9 * source.norm(), "{injected} vs {source}");
    let net = crate::Network::from_feeder(&f);
    let mut checked = 0;
    for b in (0..f.buses.len()).filter(|&b| net.zero_injection[b]) {
        for t in snap.scada(b).iter().filter(|t| t.quantity == Quantity::Injection) {
            assert!(t.value.norm() < 1e-6 * source.norm(), "node {}: {}", f.node_name(t.node.unwrap()), t.value);
            checked += 1;
        }
    }
    assert!(checked > 50, "{checked} zero-injection nodes");
    // A PMU reads each node's voltage and a current per node on each branch.
    let pmu = snap.pmu(bus);
    assert_eq!(pmu.iter().filter(|t| t.quantity == Quantity::Voltage).count(), 3);
    assert!(pmu.iter().filter(|t| t.quantity == Quantity::Current).all(|t| t.node.is_some() && t.branch.is_some()));
    let read = |seed| snap.read(&[bus], &[bus], &Noise::default(), &mut ChaCha8Rng::seed_from_u64(seed));
    assert_eq!(read(3), read(3));
    assert_ne!(read(3), read(4));
}

/// h at the snapshot reproduces the noise-free readings; its Jacobian
/// matches central differences entry by entry; and the VJP matches the
/// directional derivative of r·h. On IEEE 123 with PMUs and SCADA at the
/// source, a regulator, a capacitor and a load bus.
#[test]
fn measurement_model_matches_readings_and_finite_differences() {
    let (f, sol) = ieee123();
    let snap = FeederSnapshot { feeder: &f, v: &sol.v };
    let bus = |name: &str| f.buses.iter().position(|b| b == name).unwrap();
    let (pmus, scada) = ([bus("150"), bus("9"), bus("83")], [bus("150r"), bus("83"), bus("48"), bus("11")]);
    let model = MeasurementModel::new(&snap, &pmus, &scada);
    let n = f.nodes.len();
    let x0: Vec<f64> = sol.v.iter().map(|v| v.re).chain(sol.v.iter().map(|v| v.im)).collect();
    let h0 = model.eval(&f, &x0);
    let exact = snap.read(&pmus, &scada, &Noise::exact(), &mut ChaCha8Rng::seed_from_u64(1));
    let flat: Vec<f64> = exact
        .iter()
        .flat_map(|r| {
            if r.quantity == Quantity::VoltageMagnitude { vec![r.value.re] } else { vec![r.value.re, r.value.im] }
        })
        .collect();
    assert_eq!(h0.len(), model.len());
    assert!(h0.iter().zip(&flat).all(|(a, b)| (a - b).abs() <= 1e-9 * b.abs().max(1.0)));
    let triplets = model.jacobian(&f, &x0);
    let mut jac = vec![0.0; model.len() * 2 * n];
    for &(i, j, a) in &triplets {
        jac[i * 2 * n + j] += a;
    }
    let eps = 1e-3;
    let row_scale: Vec<f64> =
        (0..model.len()).map(|i| jac[i * 2 * n..(i + 1) * 2 * n].iter().fold(0.0f64, |m, a| m.max(a.abs()))).collect();
    for j in 0..2 * n {
        let (mut up, mut down) = (x0.clone(), x0.clone());
        up[j] += eps;
        down[j] -= eps;
        let (hu, hd) = (model.eval(&f, &up), model.eval(&f, &down));
        for i in 0..model.len() {
            let fd = (hu[i] - hd[i]) / (2.0 * eps);
            let got = jac[i * 2 * n + j];
            assert!((fd - got).abs() <= 1e-6 * row_scale[i].max(1e-12), "row {i} column {j}: {got} vs {fd}");
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let r: Vec<f64> = (0..model.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
    let u: Vec<f64> = (0..2 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
    let dx = MeasurementModel::vjp(&triplets, &r, 2 * n);
    let along = |t: f64| {
        let x: Vec<f64> = x0.iter().zip(&u).map(|(a, b)| a + t * b).collect();
        model.eval(&f, &x).iter().zip(&r).map(|(h, r)| h * r).sum::<f64>()
    };
    let fd = (along(eps) - along(-eps)) / (2.0 * eps);
    let got: f64 = dx.iter().zip(&u).map(|(a, b)| a * b).sum();
    assert!((fd - got).abs() <= 1e-7 * fd.abs(), "{got} vs {fd}");
}

#[test]
fn bad_noise_settings_name_the_field() {
    let bad = Noise { outlier_rate: 1.5, ..Noise::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("noise.outlier_rate"));
    let bad = Noise { sigma: f64::NAN, ..Noise::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("noise.sigma"));
}
