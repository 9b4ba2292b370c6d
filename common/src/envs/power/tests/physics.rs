//! IMSM's physics on the power network: g against the noise-free readings and finite
//! differences, the rows it leaves out, and virtual nodes.

use super::*;

/// `case` with noise-free readings and one silenced sensor as the only
/// attack, so that every other reading is the physics alone.
fn noise_free(case: &str) -> PowerConfig {
    PowerConfig {
        noise_std: 0.0,
        outlier_prob: 0.0,
        attack: AttackConfig {
            sensors: 1,
            mix: AttackMix { silence: 1.0, false_data: 0.0, ct_fault: 0.0 },
            jam: 0.0,
            line_outage: 0.0,
            ..AttackConfig::default()
        },
        ..PowerConfig::with_case(case)
    }
}

#[test]
fn physics_decodes_the_noise_free_readings_and_its_jacobian_and_vjp_match_finite_differences() {
    // A slot 6 rows wide cuts IEEE 123's PMUs of more rows (up to 15):
    // φ and g show the same first rows.
    for (case, slot_rows) in [("case14", 24), ("ieee123", 24), ("ieee123", 6)] {
        let cfg = PowerConfig { slot_rows, ..noise_free(case) };
        let mut env = PowerEnv::new(cfg).unwrap();
        let mut obs = vec![0.0; env.layout().len()];
        env.reset(Some(3), &mut obs);
        assert_eq!(env.layout().rows, env.grid.max_rows.min(slot_rows));
        let cut = env.list.iter().filter(|&&k| env.grid.rows[env.state.sensors[k].site].rows.len() > slot_rows).count();
        assert_eq!(cut > 0, slot_rows == 6, "{case}: {cut} slots hold a PMU of more than {slot_rows} rows");
        let ph = env.physics().unwrap();
        let (f, d) = (ph.feature_dim(), ph.latent_dim());
        let mut phi = vec![0.0f32; f];
        ph.features(&obs, &mut phi);
        let zl = env.grid.latent.of(&env.z);
        assert_eq!(2 * zl.len(), d);
        // The Kron reduction keeps a feeder's injecting nodes only.
        if case == "ieee123" {
            assert!(zl.len() < env.grid.states / 2, "{case}: {} of {} states kept", zl.len(), env.grid.states);
        }
        let z: Vec<f64> = zl.iter().map(|c| c.re).chain(zl.iter().map(|c| c.im)).collect();
        let mut g = vec![0.0; f];
        ph.decode(&obs, &z, &mut g);
        let scale = phi.iter().map(|p| p.abs()).fold(0.0f32, f32::max);
        assert!(scale > 0.5, "{case}: readings present");
        // Per unit: a voltage reads near 1, whatever the feeder's kV.
        let l = env.layout();
        for j in 0..l.slots {
            let b = &obs[j * l.block()..(j + 1) * l.block()];
            let (re, im) = (b[l.readings()], b[l.readings() + 1]);
            if b[ObsLayout::SILENT] < 0.5 {
                let m = re.hypot(im);
                assert!((0.85..1.15).contains(&m), "{case}: slot {j} reads |V| = {m} pu");
            }
        }
        // Every reading, slots at a regulator the controls moved too: g
        // leaves out the rows into it, in φ as well.
        for (k, (&p, &q)) in phi.iter().zip(&g).enumerate() {
            // A current through a switch is a 1e7 pu admittance times a
            // voltage difference near zero. E comes from a dense solve of the
            // passive group, whose condition that switch sets (~1e7), so the
            // rebuilt voltages carry round-off of ~cond·ε and the row brings
            // it back multiplied: the bound grows with the row's Σ|c|·|V|,
            // the cancellation it carries (measured: 2e-12 of it on IEEE 123).
            let (j, r) = (k / (2 * l.rows), (k % (2 * l.rows)) / 2);
            let site = env.state.sensors[env.list[j]].site;
            let carried: f64 = env.grid.rows[site]
                .rows
                .get(r)
                .map_or(0.0, |row| row.coeffs.iter().map(|&(i, c)| c.norm() * env.z[i as usize].norm()).sum());
            let bound = 1e-5 * f64::from(scale) + 1e-10 * carried;
            assert!((f64::from(p) - q).abs() < bound, "{case}: reading {k}: {p} vs g(z_true) {q} (bound {bound:.1e})");
        }
        // H is the network's, not a selection: current rows mix buses.
        let mut jac = vec![0.0; f * d];
        ph.jacobian(&obs, &z, &mut jac);
        let mixing = jac.chunks(d).filter(|row| row.iter().filter(|&&v| v != 0.0).count() > 2).count();
        assert!(mixing > 0, "{case}: no current row couples several states");
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let dir: Vec<f64> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
        let h = 1e-6;
        let (zp, zm): (Vec<f64>, Vec<f64>) = z.iter().zip(&dir).map(|(&a, &e)| (a + h * e, a - h * e)).unzip();
        let (mut gp, mut gm) = (vec![0.0; f], vec![0.0; f]);
        ph.decode(&obs, &zp, &mut gp);
        ph.decode(&obs, &zm, &mut gm);
        for r in 0..f {
            let fd = (gp[r] - gm[r]) / (2.0 * h);
            let jd: f64 = jac[r * d..(r + 1) * d].iter().zip(&dir).map(|(a, b)| a * b).sum();
            assert!((fd - jd).abs() < 1e-6 * (1.0 + jd.abs()), "{case}: row {r}: FD {fd} vs J·e {jd}");
        }
        let w: Vec<f64> = (0..f).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut dz = vec![0.0; d];
        ph.vjp(&obs, &z, &w, &mut dz);
        let lhs: f64 = dz.iter().zip(&dir).map(|(a, b)| a * b).sum();
        let rhs: f64 = (0..f).map(|r| w[r] * (gp[r] - gm[r]) / (2.0 * h)).sum();
        assert!((lhs - rhs).abs() < 1e-6 * (1.0 + rhs.abs()), "{case}: VJP {lhs} vs FD {rhs}");
    }
}

/// With the controls acting, IMSM's g keeps the nominal taps; where they
/// moved a regulator, its current rows read a ratio g does not know, off by
/// up to 10⁴ times their base on IEEE 123. So g leaves the rows into a
/// regulated transformer out, in φ too, and every other reading of every
/// slot is g(z_true) over 200 episodes, the slots at moved regulators too.
#[test]
fn imsm_leaves_out_the_rows_into_a_regulator_the_controls_move() {
    let mut env = PowerEnv::new(noise_free("ieee123")).unwrap();
    let ph = env.physics.clone();
    let (f, l) = (ph.feature_dim(), env.layout());
    let mut obs = vec![0.0; l.len()];
    let (mut at_moved, mut left_out, mut kept) = (0, 0, 0);
    for seed in 0..200 {
        env.reset(Some(seed), &mut obs);
        let mut phi = vec![0.0f32; f];
        ph.features(&obs, &mut phi);
        let z = ph.latent_of(&env.z);
        let mut g = vec![0.0; f];
        ph.decode(&obs, &z, &mut g);
        for (j, &k) in env.list.iter().enumerate().take(l.slots) {
            let site = env.state.sensors[k].site;
            at_moved += usize::from(env.moved.iter().any(|(b, _)| *b == site));
            let Some(rows) = ph.slot_rows(&obs, j) else { continue };
            for (r, row) in rows.iter().enumerate() {
                let i = 2 * (j * l.rows + r);
                let p = c64::new(f64::from(phi[i]), f64::from(phi[i + 1]));
                let q = c64::new(g[i], g[i + 1]);
                if row.tapped {
                    left_out += 1;
                    assert_eq!((p, q), (c64::new(0.0, 0.0), c64::new(0.0, 0.0)), "seed {seed}: a tapped row kept");
                } else {
                    kept += 1;
                    // A switch's row carries round-off of its Σ|c|·|V| (see the test above).
                    let carried: f64 = env.grid.rows[site].rows[r]
                        .coeffs
                        .iter()
                        .map(|&(i, c)| c.norm() * env.z[i as usize].norm())
                        .sum();
                    let bound = 1e-3 * p.norm().max(0.1) + 1e-10 * carried;
                    assert!(
                        (p - q).norm() < bound,
                        "seed {seed}, slot {j} at bus {site}, row {r}: {p} against g(z) {q}"
                    );
                }
            }
        }
    }
    println!("{at_moved} slots at moved regulators, {left_out} rows left out, {kept} kept");
    assert!(at_moved > 100 && left_out > 100 && kept > 10 * left_out);
}

/// IMSM's virtual nodes on IEEE 123: 86 real weights (its 85 loads' factors
/// and the profile's time) hold held-out draws' readings, 8 do not; g over
/// them reproduces the environment's noise-free readings (checked against
/// OpenDSS elsewhere) to that accuracy; its Jacobian and VJP match finite
/// differences; every fit from the same config gives the same bits; and a
/// k the latent cannot hold, or virtual nodes on another environment, is
/// an error naming the field.
#[test]
fn virtual_nodes_hold_held_out_readings_and_g_stays_linear() {
    let cfg = noise_free("ieee123");
    let coarse = PowerPhysics::new(&cfg, 8).unwrap().virtual_nodes().unwrap().fit;
    let ph = PowerPhysics::new(&cfg, 86).unwrap();
    let fit = ph.virtual_nodes().unwrap().fit;
    println!("k = 8: {coarse:?}\nk = 86: {fit:?}");
    assert!(fit.reading_rms < 0.03, "{fit:?}");
    assert!(coarse.reading_rms > 3.0 * fit.reading_rms, "8 weights cannot hold 85 loads' currents: {coarse:?}");
    assert_eq!(ph.latent_dim(), 86);

    let mut env = PowerEnv::new(cfg.clone()).unwrap();
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(3), &mut obs);
    let (f, d) = (ph.feature_dim(), ph.latent_dim());
    let mut phi = vec![0.0f32; f];
    ph.features(&obs, &mut phi);
    let z = ph.latent_of(&env.z);
    let mut g = vec![0.0; f];
    ph.decode(&obs, &z, &mut g);
    // Each complex reading's error, relative, at every slot (g leaves out
    // the rows into a regulator, in φ too).
    let mut rel: Vec<f64> = (0..f / 2)
        .filter_map(|k| {
            let p = c64::new(f64::from(phi[2 * k]), f64::from(phi[2 * k + 1]));
            let q = c64::new(g[2 * k], g[2 * k + 1]);
            (p.norm() > 1e-3).then(|| (p - q).norm() / p.norm())
        })
        .collect();
    rel.sort_by(f64::total_cmp);
    let median = rel[rel.len() / 2];
    println!("{} readings, median relative error {median:.2e}, largest {:.2e}", rel.len(), rel[rel.len() - 1]);
    assert!(rel.len() > 50 && median < 1e-2, "g over 86 virtual nodes misses {median:.2e} of a median reading");

    // g is linear: its Jacobian's column i is g of the unit vector eᵢ, and
    // the VJP is Jᵀ·u. (Finite differences would measure round-off here:
    // some rows' coefficients reach 1e12 per unit, see `row_scales`.)
    let mut jac = vec![0.0; f * d];
    ph.jacobian(&obs, &z, &mut jac);
    let mut unit = vec![0.0; d];
    let mut col = vec![0.0; f];
    for i in 0..d {
        unit.fill(0.0);
        unit[i] = 1.0;
        ph.decode(&obs, &unit, &mut col);
        for r in 0..f {
            let j = jac[r * d + i];
            assert!((col[r] - j).abs() <= 1e-12 * (1.0 + j.abs()), "row {r}, weight {i}: g(eᵢ) {} vs J {j}", col[r]);
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let u: Vec<f64> = (0..f).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut dz = vec![0.0; d];
    ph.vjp(&obs, &z, &u, &mut dz);
    // Both sum terms that cancel; the bound is their round-off, by the size of the terms.
    let mut size = vec![0.0; d];
    let l = env.layout();
    let w = 2 * l.rows;
    for j in 0..l.slots {
        for (k, row) in ph.slot_rows(&obs, j).unwrap_or(&[]).iter().enumerate() {
            let uk = u[j * w + 2 * k].abs() + u[j * w + 2 * k + 1].abs();
            ph.terms(row, |a, _, c| size[a] += c.norm() * uk);
        }
    }
    for i in 0..d {
        let jtu: f64 = (0..f).map(|r| jac[r * d + i] * u[r]).sum();
        assert!(
            (dz[i] - jtu).abs() <= 1e-13 * (1.0 + size[i]),
            "weight {i}: VJP {} vs Jᵀu {jtu} (terms {:.1e})",
            dz[i],
            size[i]
        );
    }

    let again = PowerPhysics::new(&cfg, 86).unwrap();
    let mut g2 = vec![0.0; f];
    again.decode(&obs, &z, &mut g2);
    assert_eq!(g.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), g2.iter().map(|x| x.to_bits()).collect::<Vec<_>>());

    let e = PowerPhysics::new(&cfg, 10_000).unwrap_err().to_string();
    assert!(e.contains("intrinsic.physics.virtual_nodes"), "{e}");
    let threat = crate::envs::EnvConfig::Threat(Default::default());
    let physics = crate::intrinsic::PhysicsConfig { virtual_nodes: 4 };
    let e = threat.physics(&physics).err().expect("the threat field has no virtual nodes").to_string();
    assert!(e.contains("intrinsic.physics.virtual_nodes"), "{e}");
}
