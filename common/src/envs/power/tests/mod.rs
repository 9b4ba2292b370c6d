use super::*;
use crate::env::{Env, Policy, Space};

mod physics;

fn case14() -> PowerConfig {
    PowerConfig {
        attack: AttackConfig { line_outage: 0.0, jam: 0.0, ..AttackConfig::default() },
        sensors: ["2", "6", "7", "9"].map(String::from).to_vec(),
        ..PowerConfig::with_case("case14")
    }
}

fn bus(env: &PowerEnv, name: &str) -> usize {
    env.grid().net.index_of(name).unwrap()
}

/// IEEE 14 with PMUs at buses 2, 6, 7 and 9: N[2] = {1..5}, N[6] = {5, 6,
/// 11, 12, 13}, N[7] = {4, 7, 8, 9}, N[9] = {4, 7, 9, 10, 14}, which cover
/// every bus once or more. Silencing 6 and 9 leaves {1..5, 7, 8, 9}
/// observed; bus 7's zero injection adds nothing, since its group {4, 7, 8,
/// 9} is all observed. Re-enabling 6 alone leaves 10 and 14 dark,
/// re-enabling 9 alone leaves 6, 11, 12, 13; a relocation costs 0.5, more
/// than a re-enable's 0.2, and reaches only one of the two dark regions;
/// a channel switch does not revive a silenced sensor. So the optimum is
/// to re-enable both, cost 0.4, recovering 6 buses: sparse reward 5.6.
#[test]
fn baseline1_finds_the_known_optimal_repair_on_case14_and_the_sparse_reward_is_hand_computed() {
    let mut env = PowerEnv::new(case14()).unwrap();
    let sites: Vec<String> = env.sensors().iter().map(|s| env.grid().net.names[s.site].clone()).collect();
    assert_eq!(sites, ["2", "6", "7", "9"]);
    let k6 = env.sensors().iter().position(|s| s.site == bus(&env, "6")).unwrap();
    let k9 = env.sensors().iter().position(|s| s.site == bus(&env, "9")).unwrap();
    let mut obs = vec![0.0; env.layout().len()];
    let attack = Attack {
        outage: None,
        jammed: None,
        faults: vec![(k6, Fault::Silenced, (1.0, 0.0)), (k9, Fault::Silenced, (1.0, 0.0))],
    };
    let loads = env.grid().nominal_loads();
    env.reset_to(attack, loads, &mut obs).unwrap();
    assert_eq!(env.base_count(), 8);
    let dark: Vec<&str> = (0..14).filter(|&b| !env.observed()[b]).map(|b| env.grid().net.names[b].as_str()).collect();
    assert_eq!(dark, ["6", "10", "11", "12", "13", "14"]);

    let mut b1 = Baseline1::new();
    b1.reset(&env);
    let (mut ret, mut steps) = (0.0, 0);
    loop {
        let s = env.step(b1.act(&env, &obs).unwrap(), &mut obs);
        ret += f64::from(s.reward);
        steps += 1;
        if s.terminated || s.truncated {
            break;
        }
    }
    assert!(env.success());
    assert_eq!(steps, 2, "two re-enables and the network is observable");
    assert!((env.spent() - 0.4).abs() < 1e-12, "{}", env.spent());
    assert!((ret - 5.6).abs() < 1e-6, "{ret}");
}

/// Changes the first slot's channel while the mask allows it, then finishes.
struct ChannelOnly;

impl Policy<PowerEnv> for ChannelOnly {
    fn name(&self) -> &'static str {
        "channel-only"
    }

    fn act(&mut self, env: &PowerEnv, _obs: &[f32]) -> crate::Result<usize> {
        let mut mask = vec![false; env.layout().actions()];
        env.action_mask(&mut mask);
        let a = env.action(0, PowerEnv::channel_verb());
        Ok(if mask[a] { a } else { env.finish_action() })
    }
}

/// The evaluation's count per verb. On case14 without a jam a channel change
/// never brings a bus back, and each costs 0.1, so a policy that only changes
/// channels restores nothing and spends 0.1 a change. Baseline 1 restores at
/// least once in every episode it solves, since an attack that leaves the
/// network observable is drawn again. Both count every step the evaluation
/// played.
#[test]
fn an_evaluation_counts_each_verb_and_what_restored_a_bus() {
    let (cfg, episodes) = (case14(), 30);
    for policy in [&mut ChannelOnly as &mut dyn Policy<PowerEnv>, &mut Baseline1::new()] {
        let mut steps = 0;
        let e = evaluate_watched(&cfg, policy, episodes, 1, &mut |_| steps += 1).unwrap();
        assert_eq!(e.verbs.values().map(|c| c.taken).sum::<usize>(), steps);
        assert!(e.verbs.values().all(|c| c.restoring <= c.taken), "{:?}", e.verbs);
        let restoring: usize = e.verbs.values().map(|c| c.restoring).sum();
        if policy.name() == "channel-only" {
            let changes = e.verbs["channel"].taken;
            assert!(changes >= episodes, "{:?}", e.verbs);
            assert_eq!((restoring, e.success_rate), (0, 0.0), "{:?}", e.verbs);
            let cost = cfg.costs.channel * changes as f64 / episodes as f64;
            assert!((e.mean_cost - cost).abs() < 1e-9, "{} against {cost}", e.mean_cost);
        } else {
            let wins = (e.success_rate * episodes as f64).round() as usize;
            assert!(wins > 0 && restoring >= wins, "{wins} solved, {restoring} restoring steps: {:?}", e.verbs);
            assert!(e.verbs["reenable"].restoring > 0, "{:?}", e.verbs);
        }
    }
}

/// IEEE 123 with every load at 0.4 and at 1.6 of its rating: far enough
/// apart that the regulators settle at different taps.
fn light_and_heavy_ieee123() -> (PowerEnv, Loads, Loads) {
    let env = PowerEnv::new(PowerConfig::with_case("ieee123")).unwrap();
    let at = |f: f64| Loads { time: 0, factors: vec![f; env.grid().load_names.len()] };
    let (light, heavy) = (at(0.4), at(1.6));
    (env, light, heavy)
}

/// A feeder's solve starts its controls where they settle at the loads'
/// level, never where the instance's last solve left them: the same loads
/// give the same bits after any history.
#[test]
fn a_feeder_solve_depends_on_nothing_but_its_loads() {
    let (env, light, heavy) = light_and_heavy_ieee123();
    let grid = env.grid();
    let mut after = grid.solver(true);
    // The light loads move the taps far from where the heavy ones settle.
    let first = after.solve(grid, &light, None, None).unwrap();
    let then = after.solve(grid, &heavy, None, None).unwrap();
    let fresh = grid.solver(true).solve(grid, &heavy, None, None).unwrap();
    assert_eq!(then.v, fresh.v);
    assert_ne!(first.v, then.v);
}

/// A drift step's controls start where the last step left them, as a
/// regulator's taps stand from one quarter hour to the next: within its
/// band a regulator does not move, so heavy loads reached from light ones
/// keep taps that a solve from the heavy level's own settings does not
/// reach. Such a solve too depends on nothing but its arguments, and its
/// PMU rows are the ones its taps give.
#[test]
fn a_drift_step_starts_its_controls_where_the_last_one_left_them() {
    let (env, light, heavy) = light_and_heavy_ieee123();
    let grid = env.grid();
    let mut solver = grid.solver(true);
    let left = solver.solve(grid, &light, None, None).unwrap().controls.unwrap();
    let carried = solver.solve(grid, &heavy, None, Some(&left)).unwrap();
    let own = grid.solver(true).solve(grid, &heavy, None, None).unwrap();
    let taps = |s: &super::grid::Solved| s.controls.as_ref().unwrap().taps.clone();
    assert_ne!(taps(&carried), taps(&own), "the taps forgot where they stood");
    let again = grid.solver(true).solve(grid, &heavy, None, Some(&left)).unwrap();
    assert_eq!((&carried.v, taps(&carried)), (&again.v, taps(&again)));
    // The rows come from the taps as they stand, cached or not.
    let fresh = |s: &super::grid::Solved| s.rows.iter().map(|(b, r)| (*b, format!("{r:?}"))).collect::<Vec<_>>();
    assert_eq!(fresh(&carried), fresh(&again));
    assert_ne!(fresh(&carried), fresh(&own));
}

/// PV at half of IEEE 123's loads: at night it adds nothing, at noon it
/// lifts the voltages (the controls held, so that no regulator undoes it).
#[test]
fn pv_is_dark_at_night_and_lifts_the_voltages_at_noon() {
    let cfg =
        |pv_share| PowerConfig { pv_share, load_sigma: 0.0, controls: false, ..PowerConfig::with_case("ieee123") };
    let (plain, sunny) = (PowerEnv::new(cfg(0.0)).unwrap(), PowerEnv::new(cfg(0.5)).unwrap());
    let (g0, g1) = (plain.grid(), sunny.grid());
    let pv = g1.pv.as_ref().unwrap();
    assert_eq!(pv.systems.len(), (g0.load_names.len() as f64 * 0.5).round() as usize);
    let sun = &pv.irradiance.values;
    let noon = (0..sun.len()).max_by(|&a, &b| sun[a].total_cmp(&sun[b])).unwrap();
    let night = (0..sun.len()).find(|&k| sun[k] == 0.0).unwrap();
    let mean = |g: &Grid, time: usize| {
        let loads = Loads { time, factors: vec![1.0; g.load_names.len()] };
        let v = g.solver(false).solve(g, &loads, None, None).unwrap().v;
        (v.iter().zip(&g.vbase).map(|(v, b)| v.norm() / b).sum::<f64>() / v.len() as f64, v)
    };
    let ((_, dark_plain), (_, dark_pv)) = (mean(g0, night), mean(g1, night));
    let worst = dark_plain.iter().zip(&dark_pv).map(|(a, b)| (a - b).norm() / a.norm().max(1.0)).fold(0.0, f64::max);
    assert!(worst < 1e-9, "PV in the dark moved the flow by {worst:.2e}");
    let ((lit_plain, _), (lit_pv, _)) = (mean(g0, noon), mean(g1, noon));
    assert!(lit_pv > lit_plain + 1e-3, "noon: {lit_pv} with PV, {lit_plain} without");
}

/// Under drift each step moves the loads and solves them again: a resume
/// mid-episode on a feeder continues bit for bit, and the drift moves the
/// readings.
#[test]
fn a_drifting_feeder_episode_resumes_bit_for_bit() {
    let cfg = PowerConfig { drift: true, max_steps: 64, budget: 100.0, ..PowerConfig::with_case("ieee123") };
    let mut a = PowerEnv::new(cfg.clone()).unwrap();
    let mut obs = vec![0.0; a.layout().len()];
    a.reset(Some(5), &mut obs);
    let first = obs.clone();
    // Mode changes on the last slot: steps that do not end the episode.
    let act = a.action(a.layout().slots - 1, PowerEnv::mode_verb());
    for _ in 0..3 {
        assert!(!a.step(act, &mut obs).terminated);
    }
    assert_ne!(first, obs);
    let saved = a.save_state();
    let run = |env: &mut PowerEnv, obs: &mut Vec<f32>| -> Vec<Vec<f32>> {
        (0..4)
            .map(|_| {
                env.step(act, obs);
                obs.clone()
            })
            .collect()
    };
    let after_a = run(&mut a, &mut obs);
    let mut b = PowerEnv::new(cfg).unwrap();
    b.load_state(&saved).unwrap();
    assert_eq!(after_a, run(&mut b, &mut obs));
    // The flow's bits too, and the controls it left, which the next step starts from.
    assert!(a.settled.is_some());
    assert_eq!((&a.z, &a.settled), (&b.z, &b.settled));
}

#[test]
fn a_seeded_episode_is_bit_for_bit_repeatable_and_resumes_from_saved_state() {
    let run = |env: &mut PowerEnv, seed: u64, actions: &[usize]| -> Vec<Vec<f32>> {
        let mut obs = vec![0.0; env.layout().len()];
        env.reset(Some(seed), &mut obs);
        let mut out = vec![obs.clone()];
        for &a in actions {
            env.step(a % env.layout().actions(), &mut obs);
            out.push(obs.clone());
        }
        out
    };
    let cfg = PowerConfig { attack: AttackConfig { line_outage: 1.0, ..AttackConfig::default() }, ..case14() };
    let actions = [3, 1, 7, 0, 12, 5];
    let (mut a, mut b) = (PowerEnv::new(cfg.clone()).unwrap(), PowerEnv::new(cfg.clone()).unwrap());
    assert_eq!(run(&mut a, 7, &actions), run(&mut b, 7, &actions));
    assert_ne!(run(&mut a, 7, &actions), run(&mut b, 8, &actions));

    let mut obs = vec![0.0; a.layout().len()];
    a.reset(Some(11), &mut obs);
    a.step(2, &mut obs);
    let saved = a.save_state();
    let mut after_a = Vec::new();
    for &x in &actions {
        after_a.push((a.step(x, &mut obs), obs.clone()));
    }
    let mut c = PowerEnv::new(cfg).unwrap();
    c.load_state(&saved).unwrap();
    let mut after_c = Vec::new();
    for &x in &actions {
        after_c.push((c.step(x, &mut obs), obs.clone()));
    }
    assert_eq!(after_a, after_c);
    assert!(c.load_state(&saved[..saved.len() - 3]).is_err());
}

/// Loads whose flow does not converge are drawn again and counted: every
/// episode's voltages are the solution of its own loads, never the last
/// episode's. IEEE 8500 at the largest load spread diverges on about one
/// reset in ten (about 1 in 2 000 at the default spread).
#[test]
fn a_reset_whose_flow_diverges_draws_its_loads_again() {
    let cfg = PowerConfig { load_sigma: 2.0, ..PowerConfig::with_case("ieee8500") };
    let mut env = PowerEnv::new(cfg).unwrap();
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(1), &mut obs);
    for _ in 0..40 {
        env.reset(None, &mut obs);
        let a = &env.state.attack;
        assert!(
            matches!(&env.solved_for, Some((l, o, _)) if *l == env.state.loads && *o == a.outage),
            "an episode started from another draw's voltages"
        );
        if env.diverged() > 0 {
            break;
        }
    }
    assert!(env.diverged() > 0, "no draw diverged in 40 resets");
    assert!(env.redraws() >= env.diverged());
}

/// A drift step whose flow does not converge keeps the last operating
/// point, its loads and controls in the saved state too, so that a resume
/// from there solves what stands (it used to keep the drifted loads, and
/// the resume failed to solve them). IEEE 8500 at the largest load spread.
#[test]
fn a_drift_step_whose_flow_diverges_keeps_the_last_operating_point() {
    let cfg = PowerConfig {
        load_sigma: 2.0,
        drift: true,
        max_steps: 10_000,
        budget: 1e6,
        ..PowerConfig::with_case("ieee8500")
    };
    let mut env = PowerEnv::new(cfg.clone()).unwrap();
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(2), &mut obs);
    let act = env.action(env.layout().slots - 1, PowerEnv::mode_verb());
    for _ in 0..400 {
        let (loads, z) = (env.state.loads.clone(), env.z.clone());
        let s = env.step(act, &mut obs);
        if env.drift_held() > 0 {
            assert!(env.state.loads == loads && env.z == z, "a held step moved the operating point");
            let mut b = PowerEnv::new(cfg).unwrap();
            b.load_state(&env.save_state()).unwrap();
            assert!(b.z == env.z, "the resume solved another operating point");
            return;
        }
        if s.terminated || s.truncated {
            env.reset(None, &mut obs);
        }
    }
    panic!("no drift step diverged in 400");
}

#[test]
fn malformed_configs_name_the_field() {
    for (toml, field) in [
        ("case = \"case14\"\ncoverage = 1.5", "env.coverage"),
        ("case = \"case14\"\nbudget = -1.0", "env.budget"),
        ("case = \"case14\"\n[costs]\nrelocate = nan", "env.costs.relocate"),
        ("case = \"case14\"\n[attack]\njam = 2.0", "env.attack.jam"),
        ("case = \"case14\"\nchannels = 0", "env.channels"),
        ("case = \"case14\"\nsensors = [\"2\", \"99\"]", "env.sensors"),
        // One PMU cannot observe IEEE 14.
        ("case = \"case14\"\nsensors = [\"2\"]", "env.sensors"),
        ("case = \"case14\"\nchannels = 1\n[attack]\njam = 0.5", "env.attack.jam"),
        ("case = \"case14\"\n[attack]\nsensors = 40", "env.attack.sensors"),
        ("case = \"case14\"\npv_share = 0.5", "env.pv_share"),
        ("case = \"case14\"\npv_share = 1.5", "env.pv_share"),
        ("case = \"case14\"\npv_size = -1.0", "env.pv_size"),
        ("case = \"case14\"\nslot_rows = 2", "env.slot_rows"),
        // A PMU on every bus: one silenced sensor never darkens a bus, so
        // every episode would be a free success.
        (
            "case = \"case14\"\nsensors = [\"1\", \"2\", \"3\", \"4\", \"5\", \"6\", \"7\", \"8\", \"9\", \"10\", \"11\", \"12\", \"13\", \"14\"]\n\
             [attack]\nsensors = 1\njam = 0.0\nline_outage = 0.0\n[attack.mix]\nfalse_data = 0.0\nct_fault = 0.0",
            "env.attack",
        ),
    ] {
        let cfg: PowerConfig = toml::from_str(toml).unwrap();
        let e = PowerEnv::new(cfg).unwrap_err().to_string();
        assert!(e.contains(field), "{toml}: {e}");
    }
    let e = PowerEnv::new(PowerConfig::with_case("no/such/feeder.dss")).unwrap_err().to_string();
    assert!(e.contains("no/such/feeder.dss"), "{e}");
    let e = PowerEnv::new(PowerConfig::with_case("ieee123.txt")).unwrap_err().to_string();
    assert!(e.contains("env.case"), "{e}");
    assert!(toml::from_str::<PowerConfig>("case = \"case14\"\nbudjet = 3").unwrap_err().to_string().contains("budjet"));
    // The rows above reach `PowerEnv::new`; an action index, the vectorised step.
    let mut venv = crate::env::VecEnv::new(vec![Box::new(PowerEnv::new(PowerConfig::with_case("case14")).unwrap())], 1);
    let Space::Discrete(n) = venv.action_space() else { unreachable!() };
    let e = venv.step(&[n]).unwrap_err().to_string();
    assert!(e.contains("action") && e.contains(&n.to_string()), "{e}");
}

/// An attack draw that leaves the network observable is drawn again, and
/// counted: no episode starts as a free success.
#[test]
fn observable_draws_are_redrawn_and_counted() {
    // Silencing the PMU at 7 of 2, 6, 7 and 9 leaves IEEE 14 observable:
    // 8 follows from bus 7's zero injection (see `case14`).
    let mix = AttackMix { silence: 1.0, false_data: 0.0, ct_fault: 0.0 };
    let cfg = PowerConfig { attack: AttackConfig { sensors: 1, mix, ..case14().attack }, ..case14() };
    let mut env = PowerEnv::new(cfg).unwrap();
    let mut obs = vec![0.0; env.layout().len()];
    for seed in 0..50 {
        env.reset(Some(seed), &mut obs);
        assert!(env.base_count() < env.network().len(), "seed {seed} starts observable");
        env.step(env.finish_action(), &mut obs);
        assert!(!env.success(), "seed {seed}: finish at once succeeded");
    }
    assert!(env.redraws() > 0, "no draw was observable, so the test shows nothing");
    // Each finished episode carries its own reset's redraws into the
    // training metrics: over a VecEnv they add up to the environment's count.
    let mut v = crate::env::VecEnv::new(vec![Box::new(PowerEnv::new(env.config().clone()).unwrap())], 9);
    let finish = env.finish_action();
    let (mut counted, mut episodes) = (0u64, 0);
    for _ in 0..50 {
        let s = v.step(&[finish]).unwrap();
        counted += s.finished.iter().map(|e| u64::from(e.redraws)).sum::<u64>();
        episodes += s.finished.len();
    }
    assert_eq!(episodes, 50);
    // The same 50 episodes by hand: the redraws of their 50 resets.
    let mut again = PowerEnv::new(env.config().clone()).unwrap();
    for i in 0..50 {
        again.reset((i == 0).then_some(9), &mut obs);
        again.step(finish, &mut obs);
    }
    assert!(counted > 0, "no episode carried a redraw");
    assert_eq!(counted, again.redraws(), "the 50 episodes' redraws");
}

/// A jam silences one channel of one feeder section: on IEEE 123 in
/// sections of 10 sensors, every jammed sensor shares the jam's section
/// and channel, the same channel elsewhere still reports, and the sections
/// are groups of at most 10 in breadth-first order.
#[test]
fn a_jam_reaches_one_section() {
    let attack = AttackConfig { sensors: 1, jam: 1.0, section: 10, line_outage: 0.0, ..AttackConfig::default() };
    let mut env = PowerEnv::new(PowerConfig { attack, ..PowerConfig::with_case("ieee123") }).unwrap();
    let sections = env.section_of.iter().max().unwrap() + 1;
    assert_eq!(sections, env.sensors().len().div_ceil(10));
    for s in 0..sections {
        assert!(env.section_of.iter().filter(|&&x| x == s).count() <= 10);
    }
    let mut obs = vec![0.0; env.layout().len()];
    let mut seen = std::collections::HashSet::new();
    for seed in 0..40 {
        env.reset(Some(seed), &mut obs);
        let (section, channel) = env.attack().jammed.expect("jam = 1");
        seen.insert(section);
        let faulted: Vec<usize> = env.attack().faults.iter().map(|f| f.0).collect();
        for (k, s) in env.sensors().iter().enumerate().filter(|(k, _)| !faulted.contains(k)) {
            let hit = s.section == section && s.channel == channel;
            assert_eq!(env.silent(s), hit, "seed {seed}: sensor {k} in section {} on channel {}", s.section, s.channel);
        }
    }
    assert!(seen.len() > 1, "every jam fell in one section");
}

/// On ckt7 a service transformer's secondary carries a sensor that alone
/// sees its service drops. A false CT there: re-enabling does not clear it,
/// voltage only leaves the drops dark, and a crew's replacement in place
/// restores them; Baseline 1 finds that repair.
#[test]
fn a_false_ct_at_a_hub_is_mended_by_replacing_it() {
    let mut env = PowerEnv::new(PowerConfig::with_case("ckt7")).unwrap();
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(1), &mut obs);
    let (loads, n) = (env.loads().clone(), env.network().len());
    let ct = |k: usize| Attack { outage: None, jammed: None, faults: vec![(k, Fault::CtFault, (1.0, 0.0))] };
    // The sensor whose false CT, switched to voltage only, darkens the most buses.
    let mut worst = (0, 0);
    for k in 0..env.sensors().len() {
        env.reset_to(ct(k), loads.clone(), &mut obs).unwrap();
        env.step(env.action(0, PowerEnv::mode_verb()), &mut obs);
        worst = worst.max((n - env.state.count, k));
    }
    let (dark, k) = worst;
    assert!(dark >= 2, "no hub on ckt7: at most {dark} bus dark");
    env.reset_to(ct(k), loads.clone(), &mut obs).unwrap();
    assert_eq!(env.work_list()[0], k);
    for (verb, cleared) in [(PowerEnv::reenable_verb(), false), (PowerEnv::mode_verb(), false)] {
        env.step(env.action(0, verb), &mut obs);
        assert_eq!(env.state.count == n, cleared, "verb {verb}");
    }
    assert_eq!(n - env.state.count, dark);
    env.step(env.action(0, PowerEnv::replace_verb()), &mut obs);
    let s = &env.sensors()[k];
    assert!(s.fault == Fault::None && s.full);
    assert_eq!(env.state.count, n, "replaced in place, the drops are seen again");
    let spent = env.config().costs.reenable + env.config().costs.mode + env.config().costs.replace;
    assert!((env.spent() - spent).abs() < 1e-12);
    env.reset_to(ct(k), loads, &mut obs).unwrap();
    let mut b = Baseline1::default();
    b.reset(&env);
    loop {
        let s = env.step(b.act(&env, &obs).unwrap(), &mut obs);
        if s.terminated || s.truncated {
            break;
        }
    }
    assert!(env.success(), "Baseline 1 left {} buses dark", n - env.state.count);
}

/// The mask is what the observation says can help: over IEEE 123 episodes
/// of random valid play it allows `finish`, and on a present slot, if
/// affordable, a re-enable where the slot shows an alarm, a replacement
/// where it shows an alarm or voltage-only mode (either unless the slot
/// shows it tried without effect), a mode toggle, a channel
/// change, and each relocation whose target the slot lists; nothing else.
/// And stepping any masked action (each from the same saved state) leaves
/// every sensor as it was.
#[test]
fn a_masked_action_changes_no_sensor() {
    let mut env = PowerEnv::new(PowerConfig::with_case("ieee123")).unwrap();
    assert!(env.masks_actions());
    let (a, verbs) = (env.layout().actions(), env.layout().verbs());
    let mut obs = vec![0.0; env.layout().len()];
    let mut mask = vec![false; a];
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let (mut masked, mut valid, mut unaffordable) = (0, 0, 0);
    env.reset(Some(11), &mut obs);
    for _ in 0..3 {
        loop {
            env.action_mask(&mut mask);
            assert!(mask[env.finish_action()]);
            let saved = env.save_state();
            let sensors = env.sensors().to_vec();
            let l = env.layout();
            for action in 0..a - 1 {
                let (slot, verb) = (action / verbs, action % verbs);
                let b = &obs[slot * l.block()..(slot + 1) * l.block()];
                let alarm = b[ObsLayout::SILENT] == 1.0 || b[ObsLayout::FLAGGED] == 1.0;
                let affordable = env.cost(verb) <= env.budget_left() + 1e-9;
                unaffordable += usize::from(!affordable);
                let fresh = b[l.tried() + verb] == 0.0;
                let helps = match verb {
                    REENABLE => alarm && fresh,
                    REPLACE => (alarm || b[l.full()] == 0.0) && fresh,
                    MODE | CHANNEL => true,
                    v => b[l.targets() + v - RELOCATE] != 0.0,
                };
                let present = b[ObsLayout::PRESENT] == 1.0;
                assert_eq!(mask[action], present && affordable && helps, "action {action}: slot {slot}, verb {verb}");
                if slot >= env.work_list().len() {
                    continue;
                }
                if mask[action] {
                    valid += 1;
                    continue;
                }
                masked += 1;
                env.step(action, &mut vec![0.0; obs.len()]);
                assert_eq!(env.sensors(), &sensors[..], "masked action {action} (verb {verb}) changed a sensor");
                env.load_state(&saved).unwrap();
            }
            let allowed: Vec<usize> = (0..a).filter(|&x| mask[x]).collect();
            let s = env.step(allowed[rng.random_range(0..allowed.len())], &mut obs);
            if s.terminated || s.truncated {
                env.reset(None, &mut obs);
                break;
            }
        }
    }
    println!("{masked} masked ({unaffordable} unaffordable), {valid} allowed");
    assert!(masked > 0 && valid > 0 && unaffordable > 0);
}

/// The repair that makes a slot's sensor good and full (a replacement, or
/// a channel change off a jam for a sound one), chosen from the hidden
/// state as a checker may; `None` where no single action does.
fn mending(env: &PowerEnv, k: usize) -> Option<usize> {
    let s = &env.sensors()[k];
    if env.attack().jammed == Some((s.section, s.channel)) {
        (s.fault == Fault::None && s.full).then_some(CHANNEL)
    } else {
        (env.silent(s) || env.flagged(s) || !s.full).then_some(REPLACE)
    }
}

/// A slot's gain is what mending its sensor recovers, checked by taking
/// that action: over IEEE 123 resets at coverage 1.0 and 0.6, the model's
/// dark count (the observation's tail) falls by the slot's gain, and at
/// coverage 1.0, where the model is the network, so do the true dark buses.
/// Slots with nothing to mend show no gain.
#[test]
fn a_slots_gain_is_what_mending_its_sensor_recovers() {
    for coverage in [1.0, 0.6] {
        let cfg = PowerConfig { coverage, ..PowerConfig::with_case("ieee123") };
        let mut env = PowerEnv::new(cfg).unwrap();
        let l = env.layout();
        let (mut obs, mut after) = (vec![0.0; l.len()], vec![0.0; l.len()]);
        let (mut gained, mut idle) = (0, 0);
        for seed in 0..30 {
            env.reset(Some(seed), &mut obs);
            let dark = env.model_dark();
            let buses = env.model_network().len() as f32;
            assert_eq!((obs[l.slots * l.block() + 2] * buses).round() as usize, dark);
            for (j, &k) in env.work_list().to_vec().iter().enumerate() {
                let gain = (obs[j * l.block() + l.gain()] * dark as f32).round() as usize;
                let Some(verb) = mending(&env, k) else { continue };
                let (saved, count) = (env.save_state(), env.state.count);
                env.step(env.action(j, verb), &mut after);
                let s = &env.sensors()[k];
                assert!(
                    !env.silent(s) && !env.flagged(s) && s.full,
                    "seed {seed}: verb {verb} left sensor {k} unmended"
                );
                assert_eq!(dark - env.model_dark(), gain, "coverage {coverage}, seed {seed}, slot {j}");
                if coverage == 1.0 {
                    assert_eq!(env.state.count - count, gain, "seed {seed}, slot {j}: the true count");
                }
                if gain > 0 {
                    gained += 1
                } else {
                    idle += 1
                }
                env.load_state(&saved).unwrap();
            }
            for j in env.work_list().len()..l.slots {
                assert_eq!(obs[j * l.block() + l.gain()], 0.0);
            }
        }
        println!("coverage {coverage}: {gained} mendings gained, {idle} gained nothing");
        assert!(gained > 30 && idle > 30, "coverage {coverage}: {gained} gained, {idle} idle");
    }
}

/// The operator's memory and its communications alarm: a jammed sensor's
/// slot shows every sensor on its channel silent, one silenced alone its
/// share. A re-enable on a jammed sensor changes nothing
/// it can see, so the slot shows it tried and the mask drops it; a channel
/// change off the jam brings the telemetry back and clears the marks. A
/// re-enable that revives a silenced sensor leaves no mark.
#[test]
fn a_repair_tried_without_effect_is_remembered_and_masked_until_one_works() {
    let mut env = PowerEnv::new(PowerConfig::with_case("ieee123")).unwrap();
    let l = env.layout();
    let (mut obs, mut mask) = (vec![0.0; l.len()], vec![false; l.actions()]);
    env.reset(Some(3), &mut obs);
    let loads = env.loads().clone();
    let s = env.sensors()[5].clone();
    let jam = Attack { outage: None, jammed: Some((s.section, s.channel)), faults: Vec::new() };
    env.reset_to(jam, loads.clone(), &mut obs).unwrap();
    let slot = |env: &PowerEnv| env.work_list().iter().position(|&w| w == 5).unwrap();
    let tried = |obs: &[f32], j: usize, verb: usize| obs[j * l.block() + l.tried() + verb];
    let j = slot(&env);
    assert!(env.silent(&env.sensors()[5]));
    assert_eq!(obs[j * l.block() + l.peers_silent()], 1.0, "a jam silences every sensor on its channel");
    assert_eq!(tried(&obs, j, REENABLE), 0.0);
    env.action_mask(&mut mask);
    assert!(mask[env.action(j, REENABLE)]);
    env.step(env.action(j, REENABLE), &mut obs);
    let j = slot(&env);
    assert_eq!(tried(&obs, j, REENABLE), 1.0, "a re-enable under a jam did nothing the operator sees");
    env.action_mask(&mut mask);
    assert!(!mask[env.action(j, REENABLE)] && mask[env.action(j, CHANNEL)]);
    env.step(env.action(j, CHANNEL), &mut obs);
    assert!(!env.silent(&env.sensors()[5]), "off the jammed channel");
    let j = env.work_list().iter().position(|&w| w == 5).unwrap();
    assert!((0..l.verbs()).all(|v| tried(&obs, j, v) == 0.0), "the channel change worked, so the marks clear");

    let silenced = Attack { outage: None, jammed: None, faults: vec![(5, Fault::Silenced, (1.0, 0.0))] };
    env.reset_to(silenced, loads, &mut obs).unwrap();
    let peers = env.sensors().iter().filter(|o| (o.section, o.channel) == (s.section, s.channel)).count();
    assert_eq!(obs[slot(&env) * l.block() + l.peers_silent()], 1.0 / peers as f32);
    env.step(env.action(slot(&env), REENABLE), &mut obs);
    let j = slot(&env);
    assert!(!env.silent(&env.sensors()[5]));
    assert!((0..l.verbs()).all(|v| tried(&obs, j, v) == 0.0));
}
