//! The experiment's figures, drawn from its summaries and kept curves, so a
//! clean checkout of committed results draws the same ones:
//! - `rates.png`: success and convergence rate per case and method, with
//!   their 95% intervals, Baseline 1 and random beside (the paper's Figs. 5, 6);
//! - `curves-<case>.png`: the extrinsic return and the intrinsic reward over
//!   training, mean ± std over seeds, per method (its Fig. 7).

use std::path::{Path, PathBuf};

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;

use super::summary::{Point, Row, baseline_rate, bootstrap_mean};
use crate::policy::wilson;
use crate::render::font;

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// A method's colour, the same in every figure.
fn colour(method: &str) -> RGBColor {
    match method {
        "none" => RGBColor(120, 120, 120),
        "icm" => RGBColor(230, 120, 0),
        "rnd" => RGBColor(40, 160, 60),
        "lbs" => RGBColor(150, 80, 190),
        "imsm" => RGBColor(30, 90, 220),
        "baseline1" => RGBColor(20, 20, 20),
        _ => RGBColor(190, 190, 190),
    }
}

fn label(method: &str) -> &str {
    match method {
        "none" => "no intrinsic",
        "icm" => "ICM",
        "rnd" => "RND",
        "lbs" => "LBS",
        "imsm" => "IMSM",
        "baseline1" => "Baseline 1",
        "random" => "random",
        m => m,
    }
}

fn err<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> anyhow::Error {
    anyhow!("drawing a figure: {e}")
}

/// A bar: its name, value and 95% interval.
struct Bar {
    method: String,
    value: f64,
    ci: (f64, f64),
}

/// Draws every figure into `dir`; the paths written.
pub fn write(
    cases: &[String],
    methods: &[String],
    rows: &[Row],
    baselines: &[(String, String, serde_json::Value)],
    dir: &Path,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir)?;
    let done = |case: &str, m: &str| -> Vec<&Row> {
        rows.iter().filter(|r| r.case == case && r.method == *m && r.result.is_some()).collect()
    };
    let cases: Vec<&String> = cases.iter().filter(|c| methods.iter().any(|m| !done(c, m).is_empty())).collect();
    let mut written = Vec::new();
    if cases.is_empty() {
        return Ok(written);
    }
    let mut success = Vec::new();
    let mut convergence = Vec::new();
    for case in &cases {
        let (mut s, mut c) = (Vec::new(), Vec::new());
        for m in methods {
            let d = done(case, m);
            let xs: Vec<f64> = d.iter().filter_map(|r| r.result.as_ref()?.eval["success_rate"].as_f64()).collect();
            if xs.is_empty() {
                continue;
            }
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            s.push(Bar { method: m.clone(), value: mean, ci: bootstrap_mean(&xs) });
            let k = d.iter().filter(|r| r.converged.is_some()).count();
            c.push(Bar { method: m.clone(), value: k as f64 / d.len() as f64, ci: wilson(k, d.len()) });
        }
        for (_, name, e) in baselines.iter().filter(|(bc, _, _)| bc == *case) {
            let (_, p, ci) = baseline_rate(e);
            s.push(Bar { method: name.clone(), value: p, ci });
        }
        success.push(s);
        convergence.push(c);
    }
    let names: Vec<String> = cases
        .iter()
        .map(|c| {
            let ns: Vec<usize> = methods.iter().map(|m| done(c, m).len()).filter(|&n| n > 0).collect();
            let (lo, hi) = (ns.iter().min().unwrap_or(&0), ns.iter().max().unwrap_or(&0));
            if lo == hi { format!("{c} ({lo} trials each)") } else { format!("{c} ({lo}–{hi} trials)") }
        })
        .collect();
    let path = dir.join("rates.png");
    {
        let root = BitMapBackend::new(&path, (1200, 820)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (top, bottom) = root.split_vertically(410);
        bars(&top, "Success rate of the final policy (95% CI over trials; baselines over episodes)", &names, &success)?;
        bars(&bottom, "Convergence rate (trials converged of all; Wilson 95% CI)", &names, &convergence)?;
        root.present().map_err(err)?;
    }
    written.push(path);

    for case in &cases {
        let per: Vec<(&String, Vec<&Row>)> =
            methods.iter().map(|m| (m, done(case, m))).filter(|(_, d)| !d.is_empty()).collect();
        let path = dir.join(format!("curves-{case}.png"));
        {
            let root = BitMapBackend::new(&path, (1200, 460)).into_drawing_area();
            root.fill(&WHITE).map_err(err)?;
            let (left, right) = root.split_horizontally(600);
            let budget = per.iter().flat_map(|(_, d)| d.iter().map(|r| r.budget)).max().unwrap_or(1);
            let ext = |p: &Point| p.mean_return;
            let int = |p: &Point| Some(p.intrinsic);
            curves(&left, &format!("{case}: extrinsic return (last 20 episodes)"), &per, budget, &ext, false)?;
            let with_bonus: Vec<_> = per.iter().filter(|(m, _)| m.as_str() != "none").cloned().collect();
            curves(&right, &format!("{case}: intrinsic reward per step (log)"), &with_bonus, budget, &int, true)?;
            root.present().map_err(err)?;
        }
        written.push(path);
    }
    Ok(written)
}

/// Grouped bars with interval whiskers: a group per case, a bar per method.
fn bars(whole: &Area, title: &str, cases: &[String], groups: &[Vec<Bar>]) -> Result<()> {
    let (w, _) = whole.dim_in_pixel();
    let (area, key) = whole.split_horizontally(w - 150);
    let area = &area;
    let mut chart = ChartBuilder::on(area)
        .caption(title, font(18)?)
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(48)
        .build_cartesian_2d(0.0..cases.len() as f64, 0.0..1.05)
        .map_err(err)?;
    chart.configure_mesh().disable_x_mesh().x_labels(0).y_desc("rate").label_style(font(13)?).draw().map_err(err)?;
    let mut legend: Vec<&str> = Vec::new();
    for (i, group) in groups.iter().enumerate() {
        let w = 0.8 / group.len().max(1) as f64;
        for (j, b) in group.iter().enumerate() {
            let x0 = i as f64 + 0.1 + j as f64 * w;
            let c = colour(&b.method);
            let bar = Rectangle::new([(x0 + 0.1 * w, 0.0), (x0 + 0.9 * w, b.value)], c.filled());
            let mid = x0 + 0.5 * w;
            let whisker = PathElement::new(vec![(mid, b.ci.0), (mid, b.ci.1)], BLACK.stroke_width(2));
            chart.draw_series([bar]).map_err(err)?;
            if !legend.contains(&b.method.as_str()) {
                legend.push(&b.method);
            }
            chart.draw_series([whisker]).map_err(err)?;
        }
        let (px, py) = chart.backend_coord(&(i as f64 + 0.5, 0.0));
        let style = font(14)?;
        let (tw, _) = area.estimate_text_size(&cases[i], &style).map_err(err)?;
        let (ox, oy) = area.get_base_pixel();
        area.draw_text(&cases[i], &style, (px - ox - tw as i32 / 2, py - oy + 8)).map_err(err)?;
    }
    // The key beside the chart, where no bar can hide it.
    let style = font(14)?;
    for (i, m) in legend.iter().enumerate() {
        let y = 48 + 24 * i as i32;
        key.draw(&Rectangle::new([(4, y), (20, y + 14)], colour(m).filled())).map_err(err)?;
        key.draw_text(label(m), &style, (28, y)).map_err(err)?;
    }
    Ok(())
}

/// The mean ± std over trials of `value` along the training, per method, on a
/// common grid of env steps (each trial's kept curve interpolated onto it).
fn curves(
    area: &Area,
    title: &str,
    per: &[(&String, Vec<&Row>)],
    budget: u64,
    value: &dyn Fn(&Point) -> Option<f64>,
    log: bool,
) -> Result<()> {
    const GRID: usize = 200;
    let xs: Vec<f64> = (1..=GRID).map(|i| budget as f64 * i as f64 / GRID as f64).collect();
    let mut series = Vec::new();
    for (m, trials) in per {
        let ys: Vec<Vec<f64>> = trials.iter().map(|r| interpolate(&r.curve, value, &xs)).collect();
        let stats: Vec<(f64, f64, f64)> = (0..GRID)
            .filter_map(|g| {
                let v: Vec<f64> = ys.iter().map(|y| y[g]).filter(|v| v.is_finite()).collect();
                if v.is_empty() {
                    return None;
                }
                let mean = v.iter().sum::<f64>() / v.len() as f64;
                let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
                Some((xs[g], mean, sd))
            })
            .collect();
        series.push((m.as_str(), trials.len(), stats));
    }
    let all = series.iter().flat_map(|(_, _, s)| s.iter().flat_map(|&(_, m, sd)| [m - sd, m + sd]));
    let (mut lo, mut hi) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if !lo.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    let caption = font(17)?;
    let mut builder = ChartBuilder::on(area);
    builder.caption(title, caption).margin(12).x_label_area_size(40).y_label_area_size(64);
    let xr = 0.0..budget as f64;
    let steps = |x: &f64| steps_label(*x, budget);
    if log {
        let positive = series.iter().flat_map(|(_, _, s)| s.iter().map(|&(_, m, _)| m)).filter(|&m| m > 0.0);
        let (plo, phi) = positive.fold((f64::INFINITY, 0.0_f64), |(a, b), v| (a.min(v), b.max(v)));
        let (plo, phi) = if plo.is_finite() { (plo / 3.0, phi * 3.0) } else { (1e-6, 1.0) };
        let chart = builder.build_cartesian_2d(xr, (plo..phi).log_scale()).map_err(err)?;
        // A log axis has no room for a band reaching zero or below.
        draw_bands(chart, &series, &steps, &|v: f64| v.max(plo))
    } else {
        let pad = 0.05 * (hi - lo).max(1e-6);
        let chart = builder.build_cartesian_2d(xr, (lo - pad)..(hi + pad)).map_err(err)?;
        draw_bands(chart, &series, &steps, &|v| v)
    }
}

/// An axis label for `x` env steps, in millions from a 2 M budget on and in thousands below.
/// One decimal where needed: plotters puts ticks at halves (0.5 M, 2.5 k), which whole units
/// would label twice over.
fn steps_label(x: f64, budget: u64) -> String {
    let (v, unit) = if budget >= 2_000_000 { (x / 1e6, "M") } else { (x / 1e3, "k") };
    let s = format!("{v:.1}");
    format!("{}{unit}", s.strip_suffix(".0").unwrap_or(&s))
}

/// A method's mean ± std over trials along the grid: (env steps, mean, std).
type Band<'s> = (&'s str, usize, Vec<(f64, f64, f64)>);

/// The mesh, each method's band and mean line (values through `clamp`), and the legend.
fn draw_bands<'a, Y>(
    mut chart: ChartContext<'a, BitMapBackend<'a>, Cartesian2d<plotters::coord::types::RangedCoordf64, Y>>,
    series: &[Band],
    steps: &dyn Fn(&f64) -> String,
    clamp: &dyn Fn(f64) -> f64,
) -> Result<()>
where
    Y: plotters::coord::ranged1d::Ranged<ValueType = f64> + plotters::coord::ranged1d::ValueFormatter<f64>,
{
    chart.configure_mesh().x_desc("env steps").x_label_formatter(steps).label_style(font(13)?).draw().map_err(err)?;
    for (m, n, s) in series {
        let c = colour(m);
        let band: Vec<(f64, f64)> = s
            .iter()
            .map(|&(x, m, sd)| (x, clamp(m + sd)))
            .chain(s.iter().rev().map(|&(x, m, sd)| (x, clamp(m - sd))))
            .collect();
        chart.draw_series([Polygon::new(band, c.mix(0.15))]).map_err(err)?;
        let mean: Vec<(f64, f64)> = s.iter().map(|&(x, m, _)| (x, clamp(m))).collect();
        chart
            .draw_series([PathElement::new(mean, c.stroke_width(2))])
            .map_err(err)?
            .label(format!("{} ({n})", label(m)))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(3)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(font(13)?)
        .draw()
        .map_err(err)?;
    Ok(())
}

/// `value` along `curve` at each of `xs` env steps, linearly between the
/// points that have one; NaN before the first and after the last.
pub fn interpolate(curve: &[Point], value: &dyn Fn(&Point) -> Option<f64>, xs: &[f64]) -> Vec<f64> {
    let pts: Vec<(f64, f64)> = curve.iter().filter_map(|p| Some((p.env_steps as f64, value(p)?))).collect();
    let mut j = 0;
    xs.iter()
        .map(|&x| {
            while j + 1 < pts.len() && pts[j + 1].0 < x {
                j += 1;
            }
            match (pts.get(j), pts.get(j + 1)) {
                (Some(&(x0, y0)), _) if x <= x0 => {
                    if x == x0 {
                        y0
                    } else {
                        f64::NAN
                    }
                }
                (Some(&(x0, y0)), Some(&(x1, y1))) => y0 + (y1 - y0) * (x - x0) / (x1 - x0),
                // The last point stands for the budget's end: a trial's final
                // update lands within one batch of it.
                (Some(&(x0, y0)), None) if x - x0 <= 0.01 * x.max(1.0) => y0,
                _ => f64::NAN,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn step_labels_tell_half_ticks_apart() {
        let labels: Vec<String> = [0.0, 5e5, 1e6, 1.5e6, 2e7].iter().map(|&x| steps_label(x, 5_000_000)).collect();
        assert_eq!(labels, ["0M", "0.5M", "1M", "1.5M", "20M"]);
        assert_eq!(steps_label(12_500.0, 300_000), "12.5k");
        assert_eq!(steps_label(300_000.0, 300_000), "300k");
    }

    #[test]
    fn interpolation_is_linear_between_points_and_absent_outside() {
        let p =
            |s: u64, m: f64| Point { version: s, env_steps: s, mean_return: Some(m), extrinsic: 0.0, intrinsic: 0.0 };
        let curve = [p(10, 1.0), p(20, 3.0), p(30, 2.0)];
        let v = interpolate(&curve, &|p| p.mean_return, &[5.0, 10.0, 15.0, 25.0, 30.0, 30.1, 40.0]);
        assert!(v[0].is_nan());
        assert_eq!(&v[1..6], [1.0, 2.0, 2.5, 2.0, 2.0]);
        assert!(v[6].is_nan());
    }
}
