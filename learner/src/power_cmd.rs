//! `learner eval` and `learner render` on the power environment: Baseline 1,
//! random reconfiguration, or a trained policy from a checkpoint.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, anyhow, bail};
use imsm_common::checkpoint;
use imsm_common::env::{Env, Event, Policy, RandomPolicy, play};
use imsm_common::envs::power::surprise::{SurpriseTally, Tally};
use imsm_common::envs::power::{self, Baseline1, PowerConfig, PowerEnv, Sensor};
use imsm_common::intrinsic::Method;
use imsm_common::nn::Blob;
use imsm_common::train::TrainConfig;
use plotters::prelude::*;

use crate::eval_cmd::{Row, summary, trained_name};
use crate::policy::{Checkpoint, PolicyArgs, Trained, trained, wilson};
use crate::render::font;

/// The policy that `a` names: the checkpoint's, Baseline 1, or random reconfiguration.
fn operator(cfg: &TrainConfig, a: &PolicyArgs, ck: Option<Checkpoint>) -> Result<Box<dyn Policy<PowerEnv>>> {
    Ok(match (ck, a.policy.as_str()) {
        (Some(ck), _) => Box::new(trained(cfg, a, &ck)?),
        (None, "baseline1") => Box::new(Baseline1::new()),
        (None, "random") => Box::new(RandomPolicy::new(cfg.seed)),
        (None, other) => bail!("unknown policy `{other}` for the power environment (known: baseline1, random)"),
    })
}

/// The first episode's loads and readings, as `--dump-readings` describes.
pub fn dump_readings(cfg: &TrainConfig, p: &PowerConfig, dir: &Path) -> Result<()> {
    use std::fmt::Write as _;
    let mut env = PowerEnv::new(p.clone())?;
    let mut obs = vec![0.0; env.layout().len()];
    env.reset(Some(cfg.seed), &mut obs);
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let g = env.grid();
    let mut loads = format!("load,factor\ntime,{}\nloadmult,{:e}\n", env.loads().time, env.load_multiplier());
    if let Some(level) = g.start_level(env.loads()) {
        writeln!(loads, "start_level,{level:e}")?;
    }
    for (name, f) in g.load_names.iter().zip(g.load_factors(env.loads()).iter()) {
        writeln!(loads, "{name},{f:e}")?;
    }
    let table = |env: &PowerEnv, obs: &[f32]| -> Result<(String, usize)> {
        let g = env.grid();
        let mut out = String::from("bus,quantity,node,element,re,im\n");
        let readings = env.readings(obs);
        for (bus, row, v) in &readings {
            let node = row.node.map_or(String::new(), |n| g.node_names[n].clone());
            let element = row.branch.map_or(String::new(), |k| g.branch_names[k].clone());
            let kind = if row.towards.is_some() { "I" } else { "V" };
            writeln!(out, "{},{kind},{node},{element},{:e},{:e}", g.net.names[*bus], v.re, v.im)?;
        }
        Ok((out, readings.len()))
    };
    let (first, count) = table(&env, &obs)?;
    // Then every other slot of the work list switched to voltage only (as
    // far as budget and steps allow), for the voltage-only sensors' rows.
    let mut toggled = 0;
    for slot in (0..env.layout().slots).step_by(2) {
        let s = &env.sensors()[env.work_list()[slot]];
        if toggled + 1 >= p.max_steps {
            break;
        }
        if env.silent(s) || !s.full || env.budget_left() < env.cost(PowerEnv::mode_verb()) {
            continue;
        }
        let step = env.step(env.action(slot, PowerEnv::mode_verb()), &mut obs);
        toggled += 1;
        if step.terminated || step.truncated {
            bail!("the episode ended after {toggled} mode changes: raise max_steps");
        }
    }
    let (mixed, _) = table(&env, &obs)?;
    let g = env.grid();
    for (file, text) in [("loads.csv", loads), ("readings.csv", first), ("readings-voltage-only.csv", mixed)] {
        let path = dir.join(file);
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    println!(
        "{}",
        serde_json::json!({
            "case": p.case, "seed": cfg.seed, "readings": count, "voltage_only": toggled, "loadmult": env.load_multiplier(),
            "loads": g.load_names.len(), "held_solves": env.held_solves(), "dir": dir.display().to_string(),
        })
    );
    Ok(())
}

/// The trained run's intrinsic module, where it had one, to score the
/// evaluation's transitions.
fn surprise(dir: &Path, trained: &TrainConfig, obs_dim: usize, n_actions: usize) -> Result<Option<SurpriseTally>> {
    if trained.intrinsic.method == Method::None {
        return Ok(None);
    }
    let ck = checkpoint::load(dir)?;
    let mut module = trained.intrinsic_module(obs_dim, n_actions)?;
    module.load_blobs(&ck.blobs).with_context(|| format!("the intrinsic module in checkpoint {}", dir.display()))?;
    Ok(Some(SurpriseTally::new(module, obs_dim)))
}

pub fn eval(
    cfg: &TrainConfig,
    p: &PowerConfig,
    policy: &PolicyArgs,
    ck: Option<Checkpoint>,
    episodes: usize,
) -> Result<()> {
    let env = PowerEnv::new(p.clone())?;
    let (l, sensors, buses) = (env.layout(), env.sensors().len(), env.grid().net.len());
    let mut surprise = match (&ck, policy.checkpoint.as_deref()) {
        (Some((trained, _)), Some(dir)) => surprise(dir, trained, l.len(), l.actions())?,
        _ => None,
    };
    let mut op = operator(cfg, policy, ck)?;
    // `env` stays alive so that `evaluate` shares its grid rather than rebuilding it.
    let e = power::evaluate_watched(p, op.as_mut(), episodes, cfg.seed, &mut |w| {
        if let Some(s) = surprise.as_mut() {
            s.watch(w);
        }
    })?;
    drop(env);
    let wins = (e.success_rate * episodes as f64).round() as usize;
    let (lo, hi) = wilson(wins, episodes);
    tracing::info!(
        policy = op.name(),
        case = %p.case,
        coverage = p.coverage,
        episodes,
        success_rate = format_args!("{:.3}", e.success_rate),
        mean_return = format_args!("{:.3}", e.mean_return),
        "evaluated"
    );
    let scenarios: serde_json::Map<String, serde_json::Value> = e
        .scenarios
        .iter()
        .map(|(k, &(n, w))| ((*k).to_string(), serde_json::json!({ "episodes": n, "successes": w })))
        .collect();
    let verbs: serde_json::Map<String, serde_json::Value> = e
        .verbs
        .iter()
        .map(|(k, c)| ((*k).to_string(), serde_json::json!({ "taken": c.taken, "restoring": c.restoring })))
        .collect();
    println!(
        "{}",
        serde_json::json!({
            "policy": op.name(), "case": p.case, "coverage": p.coverage, "episodes": episodes, "seed": cfg.seed,
            "success_rate": e.success_rate, "ci95": [lo, hi], "mean_return": e.mean_return,
            "mean_cost": e.mean_cost, "mean_recovered": e.mean_recovered, "redraws": e.redraws,
            "scenarios": scenarios, "verbs": verbs, "surprise": surprise.as_ref().map(|s| {
                let split = |r: &Tally, u: &Tally| serde_json::json!({
                    "restoring": { "steps": r.steps, "mean": r.mean() },
                    "unchanged": { "steps": u.steps, "mean": u.mean() },
                });
                let mut out = split(&s.restoring, &s.unchanged);
                out["method"] = s.module().name().into();
                out["by_verb"] = s.by_verb.iter().map(|(v, [r, u])| ((*v).to_string(), split(r, u))).collect();
                out
            }),
            "buses": buses, "sensors": sensors, "obs_dim": l.len(), "actions": l.actions(),
        })
    );
    Ok(())
}

/// What a panel draws: which buses are observed, where sensors are.
struct Frame {
    observed: Vec<bool>,
    sensors: Vec<(Sensor, bool, bool)>,
}

fn frame(env: &PowerEnv) -> Frame {
    let sensors = env.sensors().iter().map(|s| (s.clone(), env.silent(s), env.flagged(s))).collect();
    Frame { observed: env.observed().to_vec(), sensors }
}

pub fn render(
    cfg: &TrainConfig,
    p: &PowerConfig,
    policy: &PolicyArgs,
    ck: Option<Checkpoint>,
    out: &Path,
) -> Result<()> {
    let mut op = operator(cfg, policy, ck)?;
    let mut env = PowerEnv::new(p.clone())?;
    let title = format!("{} on {} (coverage {}), seed {}", op.name(), p.case, p.coverage, cfg.seed);
    let (ret, acts) = draw_episode(&mut env, op.as_mut(), p, cfg.seed, &title, out)?;
    let a = env.attack();
    println!(
        "{}",
        serde_json::json!({
            "out": out, "policy": op.name(), "seed": cfg.seed, "success": env.success(), "return": ret,
            "spent": env.spent(), "faults": a.faults.len(), "jammed": a.jammed, "actions": acts,
            "line_outage": a.outage.map(|k| {
                let (x, y) = env.grid().outages[k];
                format!("{}-{}", env.grid().net.names[x], env.grid().net.names[y])
            }),
        })
    );
    Ok(())
}

/// One step of an episode as the picture lists it.
#[derive(Clone, Debug, serde::Serialize)]
struct Act {
    verb: &'static str,
    /// The acted-on sensor's bus before the step (none for `finish`).
    bus: Option<String>,
    /// Where a relocation moved it.
    to: Option<String>,
    cost: f64,
    /// Whether it changed what the operator sees: the observed buses, or the
    /// sensor's telemetry (silent, flagged), mode or site. A channel move that
    /// leaves the sensor as silent as before changed nothing.
    changed: bool,
}

/// What a step needs from the state before it.
struct Before {
    list: Vec<usize>,
    sensors: Vec<Sensor>,
    seen: Vec<Seen>,
    observed: Vec<bool>,
    spent: f64,
}

/// What the operator sees of a sensor: silent, flagged, full, site.
type Seen = (bool, bool, bool, usize);

fn seen(env: &PowerEnv) -> Vec<Seen> {
    env.sensors().iter().map(|s| (env.silent(s), env.flagged(s), s.full, s.site)).collect()
}

fn before(env: &PowerEnv) -> Before {
    Before {
        list: env.work_list().to_vec(),
        sensors: env.sensors().to_vec(),
        seen: seen(env),
        observed: env.observed().to_vec(),
        spent: env.spent(),
    }
}

fn act(env: &PowerEnv, was: &Before, action: usize) -> Act {
    let names = &env.grid().net.names;
    let verb = env.verb_name(action);
    let k = (verb != "finish").then(|| was.list.get(action / env.layout().verbs()).copied()).flatten();
    let moved = k.filter(|&k| env.sensors()[k].site != was.sensors[k].site);
    Act {
        verb,
        bus: k.map(|k| names[was.sensors[k].site].clone()),
        to: moved.map(|k| names[env.sensors()[k].site].clone()),
        cost: env.spent() - was.spent,
        changed: k.is_some_and(|k| seen(env)[k] != was.seen[k]) || env.observed() != &was.observed[..],
    }
}

/// Plays episode `seed` and draws the network after the attack and at the
/// end, side by side, with the actions taken, to `out`; returns the
/// episode's return and its actions.
fn draw_episode(
    env: &mut PowerEnv,
    op: &mut dyn Policy<PowerEnv>,
    p: &PowerConfig,
    seed: u64,
    title: &str,
    out: &Path,
) -> Result<(f64, Vec<Act>)> {
    let (mut first, mut ret, mut was, mut acts) = (None, 0.0, None, Vec::new());
    play(env, op, 1, seed, |e| match e {
        Event::Begin(env) => {
            first = Some(frame(env));
            was = Some(before(env));
        }
        Event::Step { env, action, step, .. } => {
            ret += f64::from(step.reward);
            if let Some(w) = &was {
                acts.push(act(env, w, action));
            }
            was = Some(before(env));
        }
        Event::End(_) => {}
    })?;
    let (first, after) = (first.context("the episode never began")?, frame(env));
    draw(env, &p.case_path(), title, [("After the attack", &first), ("After the policy", &after)], &acts, out)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok((ret, acts))
}

/// The trained policy, Baseline 1 and random reconfiguration on the same
/// episodes, and the trained policy's first episode drawn to `<dir>/episode.png`.
pub fn report(dir: &Path, cfg: &TrainConfig, blob: &Blob, p: &PowerConfig, episodes: usize) -> Result<()> {
    let name = trained_name(cfg);
    let mut policies: Vec<(String, Box<dyn Policy<PowerEnv>>)> = vec![
        (name.clone(), Box::new(Trained::new(cfg, cfg, blob)?)),
        ("Baseline 1".into(), Box::new(Baseline1::new())),
        ("random".into(), Box::new(RandomPolicy::new(cfg.seed))),
    ];
    tracing::info!(episodes, "evaluating the trained policy, Baseline 1 and random reconfiguration");
    let mut rows = Vec::new();
    for (name, policy) in &mut policies {
        let e = power::evaluate(p, policy.as_mut(), episodes, cfg.seed)?;
        let wins = (e.success_rate * episodes as f64).round() as usize;
        rows.push(Row { name: name.clone(), wins, mean_return: Some(e.mean_return) });
    }
    let what = format!("power {} (coverage {})", p.case, p.coverage);
    println!("{}", summary(&what, cfg.seed, episodes, &rows));

    let out = dir.join("episode.png");
    let mut env = PowerEnv::new(p.clone())?;
    let title = format!("{} on {} (coverage {}), seed {}", name, p.case, p.coverage, cfg.seed);
    draw_episode(&mut env, &mut Trained::new(cfg, cfg, blob)?, p, cfg.seed, &title, &out)?;
    tracing::info!(picture = %out.display(), "report written");
    Ok(())
}

/// Bus coordinates from a `*coords*` file beside the case (`bus x y`,
/// comma- or space-separated; `!` and `//` start comments), if one exists.
fn file_coords(case: &Path) -> HashMap<String, (f64, f64)> {
    let mut out = HashMap::new();
    let Some(dir) = case.parent() else { return out };
    let Ok(entries) = std::fs::read_dir(dir) else { return out };
    for e in entries.flatten() {
        if !e.file_name().to_string_lossy().to_ascii_lowercase().contains("coord") {
            continue;
        }
        let Ok(text) = std::fs::read_to_string(e.path()) else { continue };
        for line in text.lines() {
            let line = line.split("!").next().unwrap_or("").split("//").next().unwrap_or("");
            let f: Vec<&str> = line.split(|c: char| c == ',' || c.is_whitespace()).filter(|s| !s.is_empty()).collect();
            if let [name, x, y, ..] = f[..]
                && let (Ok(x), Ok(y)) = (x.parse(), y.parse())
            {
                out.insert(name.to_ascii_lowercase(), (x, y));
            }
        }
    }
    out
}

/// Each bus's position: from the file's coordinates where every bus has
/// one, else by breadth-first depth from the source (x) and order (y).
fn layout(env: &PowerEnv, case: &Path) -> Vec<(f64, f64)> {
    let g = env.grid();
    let coords = file_coords(case);
    let named: Vec<Option<(f64, f64)>> =
        g.net.names.iter().map(|b| coords.get(&b.to_ascii_lowercase()).copied()).collect();
    let have = named.iter().filter(|c| c.is_some()).count();
    if have * 10 >= g.net.len() * 9 {
        // A few buses (regulator outputs, open points) lack coordinates: put
        // each beside a neighbour that has them.
        return (0..g.net.len())
            .map(|b| named[b].or_else(|| g.net.adjacency[b].iter().find_map(|&j| named[j])).unwrap_or((0.0, 0.0)))
            .collect();
    }
    let n = g.net.len();
    let mut depth = vec![usize::MAX; n];
    let mut rank = vec![0usize; n];
    let mut per_depth: Vec<usize> = Vec::new();
    let mut queue = std::collections::VecDeque::from([g.source_bus]);
    depth[g.source_bus] = 0;
    while let Some(b) = queue.pop_front() {
        if per_depth.len() <= depth[b] {
            per_depth.push(0);
        }
        rank[b] = per_depth[depth[b]];
        per_depth[depth[b]] += 1;
        for &j in &g.net.adjacency[b] {
            if depth[j] == usize::MAX {
                depth[j] = depth[b] + 1;
                queue.push_back(j);
            }
        }
    }
    (0..n).map(|b| (depth[b].min(per_depth.len()) as f64, -(rank[b] as f64))).collect()
}

fn draw(env: &PowerEnv, case: &Path, title: &str, panels: [(&str, &Frame); 2], acts: &[Act], out: &Path) -> Result<()> {
    let g = env.grid();
    let pos = layout(env, case);
    let (w, h, pad, top, list) = (640_i32, 640_i32, 24_i32, 72_i32, 420_i32);
    let size = ((2 * w + 4 * pad + list) as u32, (top + h + 96) as u32);
    let root = BitMapBackend::new(out, size).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("{e}");
    root.fill(&WHITE).map_err(e)?;
    let (big, label, small) = (font(20)?, font(15)?, font(13)?);
    root.draw_text(title, &big, (pad, 10)).map_err(e)?;
    let (x0, x1) = pos.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (y0, y1) = pos.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let at = |k: i32, b: usize| {
        let (x, y) = pos[b];
        let fx = if x1 > x0 { (x - x0) / (x1 - x0) } else { 0.5 };
        let fy = if y1 > y0 { (y1 - y) / (y1 - y0) } else { 0.5 };
        (pad + k * (w + pad) + 8 + (fx * f64::from(w - 16)) as i32, top + 8 + (fy * f64::from(h - 16)) as i32)
    };
    let outage = env.attack().outage.map(|k| g.outages[k]);
    let radius = if g.net.len() > 1000 { 1 } else { 4 };
    for (k, (name, f)) in panels.iter().enumerate() {
        let k = k as i32;
        root.draw_text(name, &label, (pad + k * (w + pad), top - 24)).map_err(e)?;
        for a in 0..g.net.len() {
            for &b in g.net.adjacency[a].iter().filter(|&&b| b > a) {
                let style =
                    if outage == Some((a, b)) { RED.stroke_width(3) } else { RGBColor(170, 170, 170).stroke_width(1) };
                root.draw(&PathElement::new(vec![at(k, a), at(k, b)], style)).map_err(e)?;
            }
        }
        for b in 0..g.net.len() {
            let c = if f.observed[b] { RGBColor(40, 160, 70) } else { RGBColor(210, 40, 40) };
            // Hollow: outside the operator's system basis.
            let style = if g.covered[b] { c.filled() } else { c.stroke_width(1) };
            root.draw(&Circle::new(at(k, b), radius, style)).map_err(e)?;
        }
        for (s, silent, flagged) in &f.sensors {
            let (x, y) = at(k, s.site);
            let c = if *silent {
                BLACK
            } else if *flagged {
                RGBColor(240, 150, 0)
            } else {
                RGBColor(30, 90, 220)
            };
            let r = radius + 3;
            root.draw(&Rectangle::new([(x - r, y - r), (x + r, y + r)], c.stroke_width(2))).map_err(e)?;
        }
    }
    // The actions, in order: what each did to which sensor, its cost, and whether it changed anything.
    let x = 3 * pad + 2 * w;
    root.draw_text("Actions", &label, (x, top - 24)).map_err(e)?;
    let rows = (h / 18) as usize;
    for (i, a) in acts.iter().enumerate().take(rows) {
        let what = match (&a.bus, &a.to) {
            (Some(b), Some(t)) => format!("{} {b} -> {t}", a.verb),
            (Some(b), None) => format!("{} at {b}", a.verb),
            _ => a.verb.to_string(),
        };
        let effect = if a.changed { "changed" } else { "no effect" };
        let line = format!("{:>2}. {what}, cost {:.2}, {effect}", i + 1, a.cost);
        let style = if a.changed { small.clone() } else { small.clone().color(&RGBColor(150, 150, 150)) };
        root.draw_text(&line, &style, (x, top + 4 + 18 * i as i32)).map_err(e)?;
    }
    if acts.len() > rows {
        root.draw_text(&format!("… {} more", acts.len() - rows), &small, (x, top + 4 + 18 * rows as i32)).map_err(e)?;
    }
    let spent: f64 = acts.iter().map(|a| a.cost).sum();
    let total = format!("spent {spent:.2} of budget {:.2}", env.config().budget);
    root.draw_text(&total, &label, (x, top + h - 10)).map_err(e)?;
    let legend = "buses: green observed, red unobserved, hollow outside the system basis  |  sensors (squares): blue good, orange flagged, black silent  |  red line: outage";
    root.draw_text(legend, &small, (pad, top + h + 16)).map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}
