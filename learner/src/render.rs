//! The threat-episode picture (the paper's Fig. 8): three panels side by
//! side, all on the same grid, each titled, with colour scales and a legend.
//! 1. The true field f, with the threats' centres and segments marked in white.
//! 2. The final belief mean, on the same colour scale, with the UAV's path
//!    in white and its start as a white dot.
//! 3. The final belief std / σ₀ (dark = certain), with each threat marked
//!    green if localised and red if not.
//!
//! Text is drawn with the bundled DejaVu Sans (Bitstream Vera licence,
//! `learner/assets/DejaVuSans-LICENSE.txt`), so no system font library is needed.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Result, anyhow};
use imsm_common::env::Env;
use imsm_common::envs::threat::{Shape, ThreatEnv};
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

pub(crate) fn font(size: u32) -> Result<TextStyle<'static>> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| register_font("sans-serif", FontStyle::Normal, FONT).is_ok());
    if !ok {
        return Err(anyhow!("the bundled font does not load"));
    }
    Ok(("sans-serif", size).into_font().color(&BLACK))
}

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

/// Draws `env`'s finished episode under `title` to the PNG `out`.
pub fn threat_episode(env: &ThreatEnv, title: &str, out: &Path) -> Result<()> {
    let n = env.config().size;
    let px = (420 / n).max(2) as i32;
    let (pad, side) = (16_i32, n as i32 * px);
    let (top, bottom) = (64_i32, 112_i32);
    let size = ((3 * side + 4 * pad) as u32, (top + side + bottom) as u32);
    let root = BitMapBackend::new(out, size).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("{e}");
    root.fill(&WHITE).map_err(e)?;
    let (big, label, small) = (font(20)?, font(15)?, font(13)?);
    root.draw_text(title, &big, (pad, 8)).map_err(e)?;

    let b = env.belief();
    let f_max = env.field().iter().copied().fold(0.0_f32, f32::max).max(1e-6) as f64;
    let s0 = b.prior_var.sqrt();
    let panels: [(&str, Colouring); 3] = [
        ("True threat field", Box::new(|c| viridis(env.field()[c] as f64 / f_max))),
        ("Belief mean, with the UAV's path", Box::new(|c| viridis(b.mean(c) / f_max))),
        ("Belief std / prior std, threats marked", Box::new(|c| grey(b.var(c).sqrt() / s0))),
    ];
    let origin = |k: i32| (pad + k * (side + pad), top);
    // Pixel centre of cell (x, y) in panel k.
    let at = |k: i32, x: f64, y: f64| {
        let (ox, oy) = origin(k);
        (ox + ((x + 0.5) * px as f64) as i32, oy + ((y + 0.5) * px as f64) as i32)
    };
    for (k, (name, colour)) in panels.iter().enumerate() {
        let (ox, oy) = origin(k as i32);
        root.draw_text(name, &label, (ox, oy - 22)).map_err(e)?;
        for y in 0..n {
            for x in 0..n {
                let (x0, y0) = (ox + x as i32 * px, oy + y as i32 * px);
                root.draw(&Rectangle::new([(x0, y0), (x0 + px, y0 + px)], colour(y * n + x).filled())).map_err(e)?;
            }
        }
    }
    let marker = (px * 2 / 3).max(3);
    for (t, &found) in env.threats().iter().zip(env.localised()) {
        let mark = if found { LOCALISED } else { MISSED };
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

    // Colour scales under the panels: panels 1 and 2 share one.
    let y0 = top + side + 10;
    let (ox, _) = origin(0);
    colour_bar(&root, (ox, y0), 2 * side + pad, &viridis, [0.0, f_max], "threat intensity", &small)?;
    let (ox, _) = origin(2);
    colour_bar(&root, (ox, y0), side, &grey, [0.0, 1.0], "std / prior std (dark = certain)", &small)?;

    // Legend: white marks on a dark swatch, as they appear on the panels.
    let mut x = pad;
    let y = y0 + 66;
    let dark = RGBColor(40, 40, 60);
    let items: [(&str, Symbol); 5] = [
        (
            "UAV path",
            Box::new(|x, y| {
                root.draw(&PathElement::new(vec![(x + 3, y + 8), (x + 19, y + 8)], WHITE.stroke_width(2))).map_err(e)
            }),
        ),
        ("start", Box::new(|x, y| root.draw(&Circle::new((x + 11, y + 8), 5, WHITE.filled())).map_err(e))),
        (
            "threat (centre or segment)",
            Box::new(|x, y| root.draw(&Circle::new((x + 11, y + 8), 6, WHITE.stroke_width(2))).map_err(e)),
        ),
        (
            "localised",
            Box::new(|x, y| root.draw(&Circle::new((x + 11, y + 8), 6, LOCALISED.stroke_width(3))).map_err(e)),
        ),
        ("missed", Box::new(|x, y| root.draw(&Circle::new((x + 11, y + 8), 6, MISSED.stroke_width(3))).map_err(e))),
    ];
    for (text, symbol) in &items {
        root.draw(&Rectangle::new([(x, y), (x + 22, y + 17)], dark.filled())).map_err(e)?;
        symbol(x, y)?;
        root.draw_text(text, &label, (x + 28, y)).map_err(e)?;
        let (w, _) = root.estimate_text_size(text, &label).map_err(e)?;
        x += 28 + w as i32 + 24;
    }
    let verdict = if env.success() { "success: every threat localised" } else { "not every threat localised" };
    root.draw_text(verdict, &label, (x, y)).map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

/// A panel's colour for each cell index.
type Colouring<'a> = Box<dyn Fn(usize) -> RGBColor + 'a>;
/// A legend symbol drawn at a swatch's top-left corner.
type Symbol<'a> = Box<dyn Fn(i32, i32) -> Result<()> + 'a>;

const LOCALISED: RGBColor = RGBColor(0, 200, 0);
const MISSED: RGBColor = RGBColor(230, 0, 0);

/// A horizontal colour bar `width` wide at `(x, y)`, with its range's ends
/// and middle labelled.
fn colour_bar<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    (x, y): (i32, i32),
    width: i32,
    colour: &dyn Fn(f64) -> RGBColor,
    [lo, hi]: [f64; 2],
    name: &str,
    style: &TextStyle,
) -> Result<()> {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("{e}");
    for i in 0..width {
        let c = colour(i as f64 / (width - 1).max(1) as f64);
        root.draw(&Rectangle::new([(x + i, y), (x + i + 1, y + 12)], c.filled())).map_err(e)?;
    }
    root.draw(&Rectangle::new([(x, y), (x + width, y + 12)], BLACK.stroke_width(1))).map_err(e)?;
    for (f, v) in [(0.0, lo), (0.5, (lo + hi) / 2.0), (1.0, hi)] {
        let text = format!("{v:.2}");
        let (w, _) = root.estimate_text_size(&text, style).map_err(e)?;
        let tx = x + (f * width as f64) as i32 - (f * w as f64) as i32;
        root.draw_text(&text, style, (tx, y + 15)).map_err(e)?;
    }
    let (w, _) = root.estimate_text_size(name, style).map_err(e)?;
    root.draw_text(name, style, (x + width / 2 - w as i32 / 2, y + 31)).map_err(e)?;
    Ok(())
}
