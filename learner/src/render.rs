//! The threat-episode picture (the paper's Fig. 8): three panels side by
//! side, all on the same grid.
//! 1. The true field f, with the threats' centres and segments marked in white.
//! 2. The final belief mean, on the same colour scale, with the UAV's path
//!    in white and its start as a white dot.
//! 3. The final belief std / σ₀ (dark = certain), with each threat marked
//!    green if localised and red if not.
//!
//! The figure has no text, so it needs no font libraries; the README has the legend.

use std::path::Path;

use anyhow::{Result, anyhow};
use imsm_common::envs::threat::{Shape, ThreatEnv};
use plotters::prelude::*;

/// Viridis, sampled at 5 points and interpolated linearly; `v` in [0, 1].
fn viridis(v: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 5] =
        [(68.0, 1.0, 84.0), (59.0, 82.0, 139.0), (33.0, 145.0, 140.0), (94.0, 201.0, 98.0), (253.0, 231.0, 37.0)];
    let x = v.clamp(0.0, 1.0) * 4.0;
    let i = (x.floor() as usize).min(3);
    let t = x - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    let mix = |p: f64, q: f64| (p + (q - p) * t).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

fn grey(v: f64) -> RGBColor {
    let g = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    RGBColor(g, g, g)
}

pub fn threat_episode(env: &ThreatEnv, out: &Path) -> Result<()> {
    let n = env.config().size;
    let px = (480 / n).max(2) as i32;
    let (pad, side) = (12_i32, n as i32 * px);
    let size = ((3 * side + 4 * pad) as u32, (side + 2 * pad) as u32);
    let root = BitMapBackend::new(out, size).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("{e}");
    root.fill(&WHITE).map_err(e)?;

    let b = env.belief();
    let f_max = env.field().iter().copied().fold(0.0_f32, f32::max).max(1e-6) as f64;
    let s0 = b.prior_var.sqrt();
    let panels: [Box<dyn Fn(usize) -> RGBColor>; 3] = [
        Box::new(|c| viridis(env.field()[c] as f64 / f_max)),
        Box::new(|c| viridis(b.mean(c) / f_max)),
        Box::new(|c| grey(b.var(c).sqrt() / s0)),
    ];
    let origin = |k: i32| (pad + k * (side + pad), pad);
    // Pixel centre of cell (x, y) in panel k.
    let at = |k: i32, x: f64, y: f64| {
        let (ox, oy) = origin(k);
        (ox + ((x + 0.5) * px as f64) as i32, oy + ((y + 0.5) * px as f64) as i32)
    };
    for (k, colour) in panels.iter().enumerate() {
        let (ox, oy) = origin(k as i32);
        for y in 0..n {
            for x in 0..n {
                let (x0, y0) = (ox + x as i32 * px, oy + y as i32 * px);
                root.draw(&Rectangle::new([(x0, y0), (x0 + px, y0 + px)], colour(y * n + x).filled())).map_err(e)?;
            }
        }
    }
    let marker = (px * 2 / 3).max(3);
    for (t, &found) in env.threats().iter().zip(env.localised()) {
        let mark = if found { RGBColor(0, 200, 0) } else { RGBColor(230, 0, 0) };
        let (centre, seg) = match &t.shape {
            Shape::Point { at } | Shape::Gaussian { mean: at, .. } => (*at, None),
            Shape::Line { a, b } => ([(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0], Some((*a, *b))),
        };
        for (k, style) in [(0, WHITE.stroke_width(2)), (2, mark.stroke_width(3))] {
            if let Some((a, b)) = seg {
                root.draw(&PathElement::new(vec![at(k, a[0], a[1]), at(k, b[0], b[1])], style)).map_err(e)?;
            }
            root.draw(&Circle::new(at(k, centre[0], centre[1]), marker, style)).map_err(e)?;
        }
    }
    let path: Vec<(i32, i32)> = env.path().iter().map(|&(x, y)| at(1, x as f64, y as f64)).collect();
    root.draw(&PathElement::new(path.clone(), WHITE.stroke_width(2))).map_err(e)?;
    if let Some(&start) = path.first() {
        root.draw(&Circle::new(start, marker, WHITE.filled())).map_err(e)?;
    }
    root.present().map_err(e)?;
    Ok(())
}
