use std::path::Path;

use super::*;
use crate::dss::Script;

fn ieee123() -> Feeder {
    Feeder::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/123Bus/IEEE123Master.dss")).unwrap()
}

/// OpenDSS itself reports 132 buses and 278 nodes for this feeder.
#[test]
fn ieee123_parses_to_the_published_size_and_is_radial() {
    let f = ieee123();
    assert_eq!((f.buses.len(), f.nodes.len()), (132, 278));
    assert!(f.is_radial());
    assert_eq!(f.regulators.len(), 7);
    assert_eq!(f.loads.iter().map(|l| l.name.as_str()).collect::<std::collections::BTreeSet<_>>().len(), 91);
}

/// OpenDSS itself reports 4876 buses and 8531 nodes for the IEEE 8500
/// feeder; its 1177 service transformers are three-winding units and
/// the network, with its open switches left out, is a tree.
#[test]
fn ieee8500_parses_to_opendss_size_and_is_radial() {
    let f =
        Feeder::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/8500-Node/Master.dss")).unwrap();
    assert_eq!((f.buses.len(), f.nodes.len()), (4876, 8531));
    assert_eq!(f.transformers.iter().filter(|t| t.windings.len() == 3).count(), 1177);
    assert_eq!((f.regulators.len(), f.capacitors.len(), f.capcontrols.len()), (12, 10, 9));
    assert!(f.is_radial());
}

/// `Open` leaves the far bus dead; `Close` afterwards restores it.
#[test]
fn open_and_close_switch_an_element() {
    let head = "New Circuit.c basekv=12.47 bus1=a\nNew Line.sw bus1=a bus2=b switch=yes\nNew Load.l bus1=b kw=100\n";
    let v_b = |tail: &str| {
        let s = Script::parse(&format!("{head}{tail}"), "t.dss", Path::new(".")).unwrap();
        let mut f = Feeder::from_script(&s).unwrap();
        let sol = f.solve().unwrap();
        let b = f.nodes.iter().position(|&(bus, _)| f.buses[bus] == "b").unwrap();
        (sol.vm_pu[b], f.links().len())
    };
    assert_eq!(v_b("Open Line.sw 1\n"), (0.0, 0));
    let (closed, links) = v_b("Open Line.sw 1\nClose Line.sw 1\n");
    assert!(closed > 0.99 && links == 1, "{closed}");
}

/// Malformed scripts fail with file:line and what was expected, never a panic.
#[test]
fn malformed_scripts_name_file_and_line() {
    let dir = std::env::temp_dir().join(format!("imsm-dss-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let head =
        "Clear\nNew Circuit.c basekv=4.16 bus1=a\nNew Linecode.lc nphases=1 rmatrix=[0.1] xmatrix=[0.2] units=kft\n";
    for (body, line, expect) in [
        ("New Linecode.m nphases=3 rmatrix=[1 | 2 3 | 4 5]\n", 4, "neither lower-triangular nor square"),
        ("New Line.l phases=1 bus1=a.1 bus2=b.1 linecode=nope length=1\n", 4, "linecode=nope: no such LineCode"),
        ("New Line.l phases=1 bus1=a.1 bus2=b.1 linecode=lc length=1x\n", 4, "`1x` is not a finite number"),
        ("New Line.l phases=1 bus1=a.x bus2=b.1 linecode=lc\n", 4, "node `x` is not a number"),
        ("Redirect missing.dss\n", 4, "missing.dss"),
        ("New RegControl.r transformer=t9\n", 4, "transformer=t9: no such transformer"),
        ("New Line.l phases=1 bus1=a.1 bus2=b.1 linecode=lc units=furlong\n", 4, "units=furlong"),
        ("New CapControl.cc capacitor=nope element=line.x\n", 4, "capacitor=nope: no such capacitor"),
        (
            "New Capacitor.c bus1=a\nNew CapControl.cc capacitor=c element=line.x\n",
            5,
            "element=line.x: no such element",
        ),
        ("New Capacitor.c bus1=a\nNew CapControl.cc capacitor=c element=capacitor.c type=pf\n", 5, "type=pf"),
        ("New Load.l bus1=a status=maybe\n", 4, "status=maybe"),
        ("New Load.l bus1=a vminpu=1.1\n", 4, "vlowpu < vminpu < vmaxpu"),
        ("New Reactor.r bus1=a rmatrix=[1 | 0 1]\n", 4, "rmatrix of order 2 for 3 phases"),
    ] {
        let file = dir.join("bad.dss");
        std::fs::write(&file, format!("{head}{body}")).unwrap();
        let e = Feeder::load(&file).unwrap_err().to_string();
        let at = format!("{}:{line}:", file.display());
        assert!(e.starts_with(&at) && e.contains(expect), "{body:?}: {e}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn unsupported_elements_are_reported_once_with_file_and_line() {
    let s = Script::parse(
        "New Circuit.c basekv=4.16\nNew EnergyMeter.m1 element=line.x\nNew EnergyMeter.m2\nNew Monitor.mon\n",
        "t.dss",
        Path::new("."),
    )
    .unwrap();
    let f = Feeder::from_script(&s).unwrap();
    let notes: Vec<&String> = f.notes.iter().filter(|n| n.contains("not modelled")).collect();
    assert_eq!(notes.len(), 2, "{notes:?}");
    assert!(notes[0].starts_with("t.dss:2:") && notes[1].starts_with("t.dss:4:"), "{notes:?}");
}

/// Power drawn at the source rises with the multiplier (a second check
/// that scaling reaches every load), and at 0 the feeder is unloaded.
#[test]
fn load_multiplier_scales_the_snapshot() {
    let mut f = ieee123();
    let mut drawn = Vec::new();
    for m in [0.0, 0.5, 1.0, 1.2] {
        f.set_load_multiplier(m).unwrap();
        let sol = f.solve().unwrap();
        let p: f64 = f
            .loads
            .iter()
            .map(|l| {
                let vb = l.from.map_or(czero(), |k| sol.v[k]) - l.to.map_or(czero(), |k| sol.v[k]);
                (vb * (l.current(vb) * if l.scaled { m } else { 1.0 }).conj()).re
            })
            .sum();
        drawn.push(p);
    }
    assert_eq!(drawn[0], 0.0);
    assert!(drawn.windows(2).all(|w| w[1] > w[0]), "{drawn:?}");
    // IEEE 123's loads total 3490 kW at rated voltage; voltage-dependent models move that a little.
    assert!((drawn[2] / 3.49e6 - 1.0).abs() < 0.05, "{}", drawn[2]);
    assert!(f.set_load_multiplier(f64::NAN).is_err());
}

/// A 120 V wye load of 8.87 kW at power factor 0.97 with IEEE 8500's
/// voltage limits.
fn branch(model: LoadModel) -> LoadBranch {
    LoadBranch {
        name: "load.x".into(),
        from: Some(0),
        to: None,
        s: c64::new(8870.0, 8870.0 * (1.0 / (0.97f64 * 0.97) - 1.0).sqrt()),
        v_base: 120.0,
        model,
        vmin: 0.88,
        vmax: 1.05,
        vlow: 0.5,
        scaled: true,
        factor: 1.0,
    }
}

/// OpenDSS's voltage limits on a constant-power load: rated power down
/// to vminpu, then a current falling linearly to the rated admittance's
/// at vlowpu, continuous at both knees. The point at 0.8216 pu is OpenDSS's
/// own (load 21373784A0 of the IEEE 8500 feeder, controls off: 7.5696 of
/// 8.87 kW per phase).
#[test]
fn load_limits_follow_opendss() {
    let p = |l: &LoadBranch, pu: f64| {
        let v = c64::from_polar(pu * 120.0, 0.3);
        (v * l.current(v).conj()).re / l.s.re
    };
    let power = branch(LoadModel::ConstantPower);
    assert!((p(&power, 0.82164602) - 7.5696 / 8.87).abs() < 2e-4, "{}", p(&power, 0.82164602));
    for knee in [0.5, 0.88, 1.05] {
        let (below, above) = (p(&power, knee - 1e-9), p(&power, knee + 1e-9));
        assert!((below - above).abs() < 1e-6, "jump at {knee}: {below} {above}");
    }
    assert!((p(&power, 0.3) - 0.09).abs() < 1e-12, "rated admittance below vlow");
    assert!((p(&power, 0.95) - 1.0).abs() < 1e-12);
    assert!((p(&power, 1.1) - (1.1f64 / 1.05).powi(2)).abs() < 1e-12);
    let current = branch(LoadModel::ConstantCurrent);
    assert!((p(&current, 0.95) - 0.95).abs() < 1e-12);
    assert!((p(&current, 1.1) - 1.1 * 1.1 / 1.05).abs() < 1e-12);
    for knee in [0.5, 0.88, 1.05] {
        assert!((p(&current, knee - 1e-9) - p(&current, knee + 1e-9)).abs() < 1e-6, "jump at {knee}");
    }
    assert!((p(&branch(LoadModel::ConstantImpedance), 0.8) - 0.64).abs() < 1e-12);
}

/// The closed-form derivative of a load's current equals central
/// differences of `current` (a second method), for every model, in
/// every region of OpenDSS's voltage limits, at several angles.
#[test]
fn a_loads_derivative_equals_central_differences() {
    let models = [
        LoadModel::ConstantPower,
        LoadModel::ConstantImpedance,
        LoadModel::ConstantCurrent,
        LoadModel::Exponential { watts: 0.8, vars: 3.0 },
        LoadModel::Exponential { watts: 0.0, vars: 2.0 },
    ];
    for model in models {
        let l = branch(model);
        // Below vlow, on the ramp, within the limits, above vmax.
        for pu in [0.3, 0.7, 0.95, 1.02, 1.2] {
            for angle in [0.3, -2.1, 2.9] {
                let v = c64::from_polar(pu * 120.0, angle);
                let h = 1e-5 * v.norm();
                let dx = (l.current(v + c64::new(h, 0.0)) - l.current(v - c64::new(h, 0.0))) / (2.0 * h);
                let dy = (l.current(v + c64::new(0.0, h)) - l.current(v - c64::new(0.0, h))) / (2.0 * h);
                let numeric = [dx.re, dy.re, dx.im, dy.im];
                let closed = l.derivative(v);
                let scale = numeric.iter().map(|x| x.abs()).fold(0.0, f64::max);
                for (a, b) in closed.iter().zip(&numeric) {
                    assert!((a - b).abs() < 1e-6 * scale, "{model:?} at {pu} pu, {angle}: {closed:?} vs {numeric:?}");
                }
            }
        }
    }
}

/// Per-load factors all equal to m are the global multiplier m (a
/// second path through the code); the solution does not depend on
/// where the solve starts: warm from another load level, or cold.
#[test]
fn load_factors_and_warm_start() {
    let mut f = ieee123();
    f.controls_off = true;
    f.set_load_multiplier(1.1).unwrap();
    let global = f.solve().unwrap().v;
    f.set_load_multiplier(1.0).unwrap();
    f.set_load_factors(&vec![1.1; f.load_groups.len()]).unwrap();
    f.set_warm_start(None).unwrap();
    let per_load = f.solve().unwrap();
    let worst =
        |a: &[c64], b: &[c64]| a.iter().zip(b).map(|(x, y)| (x - y).norm() / y.norm().max(1.0)).fold(0.0, f64::max);
    // Two solves converged to 1e-8 from different starts agree to about that.
    assert!(worst(&per_load.v, &global) < 1e-7, "{}", worst(&per_load.v, &global));
    // Uneven factors, from a cold start and from the uniform solution.
    let factors: Vec<f64> = (0..f.load_groups.len()).map(|k| 0.6 + 0.8 * ((k * 37) % 11) as f64 / 10.0).collect();
    f.set_load_factors(&factors).unwrap();
    let warm = f.solve().unwrap();
    f.set_warm_start(None).unwrap();
    let cold = f.solve().unwrap();
    assert!(worst(&warm.v, &cold.v) < 1e-7, "{}", worst(&warm.v, &cold.v));
    assert!(worst(&warm.v, &global) > 1e-3, "the factors changed nothing");
    assert!(f.set_load_factors(&factors[1..]).is_err());
    let mut bad = factors.clone();
    bad[3] = f64::NAN;
    let e = f.set_load_factors(&bad).unwrap_err().to_string();
    assert!(e.contains(&f.load_groups[3].0), "{e}");
    assert!(f.set_warm_start(Some(vec![c64::new(1.0, 0.0); 3])).is_err());
}

/// A load's kW and kvar follow the way given last, and an allocated
/// load draws xfkVA × AllocationFactor; a one-phase line with sequence
/// data takes Z1 and C1, and a two-phase line from a one-phase sequence
/// code Z1 on the diagonal. Every expected number is dss-python
/// 0.15.7's (`Loads.kW`/`kvar`, `Lines.Rmatrix`/`Xmatrix`).
#[test]
fn loads_and_lines_read_as_opendss_reads_them() {
    let s = Script::parse(
        "New Circuit.c basekv=12.47\n\
         New Load.a bus1=sourcebus kv=12.47 kw=0.0001 pf=0.9 model=4 cvrwatts=0.8 cvrvars=3 xfkva=50\n\
         Load.a.AllocationFactor=0.36956\n\
         New Load.b bus1=sourcebus kv=12.47 kvar=10 kw=20\n\
         New Load.c bus1=sourcebus kv=12.47 kw=20 kvar=10 pf=0.8\n\
         New Load.d bus1=sourcebus kv=12.47 kva=30 pf=-0.8\n\
         New Load.e bus1=sourcebus kv=12.47 xfkva=0 pf=0.98\n\
         Load.e.AllocationFactor=0.81\n\
         New Line.pa bus1=sourcebus.1.2.3 bus2=px.1.2 phases=3\n\
         New Line.pb bus1=sourcebus.2.3 bus2=py phases=3\n\
         New Line.pc bus1=sourcebus.3.1.2 bus2=pw.2 phases=3\n\
         New Linecode.a nphases=1 r1=1 x1=2 r0=4 x0=8 c1=3 c0=1 units=m\n\
         New Line.l1 bus1=sourcebus.1 bus2=x.1 linecode=a phases=1 length=1 units=m\n\
         New Line.l2 bus1=sourcebus.1.2 bus2=y.1.2 linecode=a phases=2 length=1 units=m\n",
        "t.dss",
        Path::new("."),
    )
    .unwrap();
    let f = Feeder::from_script(&s).unwrap();
    let power = |name: &str| -> c64 {
        let (_, r) = f.load_groups.iter().find(|(n, _)| n == name).unwrap();
        f.loads[r.clone()].iter().map(|l| l.s).sum::<c64>() / 1e3
    };
    for (name, kw, kvar) in [
        ("load.a", 16.6302, 8.054373467874456),
        ("load.b", 20.0, 10.794856442761745),
        ("load.c", 20.0, 10.0),
        ("load.d", 24.0, -18.0),
        ("load.e", 10.0, 2.030586606340042),
    ] {
        let s = power(name);
        assert!((s.re - kw).abs() < 1e-9 && (s.im - kvar).abs() < 1e-9, "{name}: {s}");
    }
    let a = &f.loads[f.load_groups[0].1.start];
    assert_eq!(a.model, LoadModel::Exponential { watts: 0.8, vars: 3.0 });
    // Conductors not named take their defaults (dss-python's NodeOrder).
    let order = |name: &str| -> Vec<u8> {
        let e = f.elements.iter().find(|e| e.name == name).unwrap();
        e.nodes.iter().map(|n| n.map_or(0, |k| f.nodes[k].1)).collect()
    };
    assert_eq!(order("line.pa"), [1, 2, 3, 1, 2, 3]);
    assert_eq!(order("line.pb"), [2, 3, 3, 1, 2, 3]);
    assert_eq!(order("line.pc"), [3, 1, 2, 2, 2, 3]);
    // Series admittance of a 1 m line: the inverse of Z1 = 1 + 2j Ω.
    let y = |name: &str| f.elements.iter().find(|e| e.name == name).unwrap().y.clone();
    let y1 = c64::new(1.0, 0.0) / c64::new(1.0, 2.0);
    let l1 = y("line.l1");
    assert!((l1[1] + y1).norm() < 1e-12, "{:?}", l1[1]);
    let l2 = y("line.l2");
    // 4 × 4 over (y.1, y.2 | x.1, x.2): no mutual term, Z1 on each phase.
    assert!((l2[2] + y1).norm() < 1e-12 && l2[1].norm() < 1e-12 && l2[3].norm() < 1e-12, "{l2:?}");
}

/// A settled solve's control state, set on a fresh copy, gives the same
/// flow with the controls off; a state that does not fit is refused.
#[test]
fn a_control_state_carries_a_settled_solution() {
    let mut f = ieee123();
    f.set_load_multiplier(0.5).unwrap();
    let settled = f.solve().unwrap();
    let state = f.control_state();
    let mut g = ieee123();
    assert_ne!(state, g.control_state(), "the controls must have moved for this to test anything");
    g.controls_off = true;
    g.set_load_multiplier(0.5).unwrap();
    g.set_control_state(&state).unwrap();
    let held = g.solve().unwrap();
    let worst = held.v.iter().zip(&settled.v).map(|(a, b)| (a - b).norm() / b.norm().max(1.0)).fold(0.0, f64::max);
    assert!(worst < 1e-7, "differs by {worst:.2e}");
    let mut bad = state.clone();
    bad.taps[0] = 2.0;
    let named = format!("regcontrol.{}: tap 2", g.regulators[0].name);
    assert!(g.set_control_state(&bad).unwrap_err().to_string().contains(&named));
    bad.taps.pop();
    assert!(g.set_control_state(&bad).unwrap_err().to_string().contains("6 taps"));
}

/// PV added to loads gives the flow that the same PV systems written
/// into the file give (a wye, a delta and a three-phase load).
#[test]
fn pv_added_at_loads_equals_pvsystems_in_the_file() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/opendss/123Bus");
    let text = std::fs::read_to_string(dir.join("IEEE123Master.dss")).unwrap();
    let pvs = [
        ("s1a", "1.1", 1, "wye", 2.4, 30.0),
        ("s35a", "35.1.2", 1, "delta", 4.16, 50.0),
        ("s47", "47", 3, "wye", 4.16, 90.0),
    ];
    let mut file = text.clone();
    for (load, bus, phases, conn, kv, kw) in pvs {
        file += &format!(
            "New PVSystem.pv_{load} bus1={bus} phases={phases} conn={conn} kv={kv} pmpp={kw} irradiance=1 pf=1\n"
        );
    }
    let script = Script::parse(&file, "IEEE123Master.dss", &dir).unwrap();
    let mut written = Feeder::from_script(&script).unwrap();
    let mut added = ieee123();
    for (load, .., kw) in pvs {
        let g = added.load_groups.iter().position(|(n, _)| *n == format!("load.{load}")).unwrap();
        added.add_pv(g, &format!("pv_{load}"), kw).unwrap();
    }
    for f in [&mut written, &mut added] {
        f.controls_off = true;
        f.set_load_multiplier(0.5).unwrap();
    }
    let (a, b) = (written.solve().unwrap(), added.solve().unwrap());
    let worst = a.v.iter().zip(&b.v).map(|(x, y)| (x - y).norm() / y.norm().max(1.0)).fold(0.0, f64::max);
    assert!(worst < 1e-9, "differs by {worst:.2e}");
    // ...and it moves the flow: without the PV, the voltages differ.
    let plain = {
        let mut f = ieee123();
        f.controls_off = true;
        f.set_load_multiplier(0.5).unwrap();
        f.solve().unwrap()
    };
    let moved = plain.v.iter().zip(&b.v).map(|(x, y)| (x - y).norm() / y.norm()).fold(0.0, f64::max);
    assert!(moved > 1e-4, "the PV changed the flow by only {moved:.2e}");
    assert!(added.add_pv(0, "bad", f64::NAN).is_err());
}

#[test]
fn ieee123_converges_with_taps_in_band() {
    let mut f = ieee123();
    let sol = f.solve().unwrap();
    let (lo, hi) = sol.vm_pu.iter().fold((f64::MAX, f64::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    println!("taps {:?}, control iterations {}, vm {lo:.4}..{hi:.4}", sol.taps, sol.control_iterations);
    assert!(lo > 0.95 && hi < 1.06, "{lo} {hi}");
    // Every regulator ended inside its band: none wants a change.
    for r in &f.regulators {
        assert!(f.wanted_change(r, &sol.v).is_none(), "{} still out of band", r.name);
    }
}
