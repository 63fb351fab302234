//! PNG figures of `magail report`, drawn with plotters on its bitmap backend. The font is
//! embedded so a figure looks the same on every machine and needs no system font lookup.

use crate::methods::MethodResult;
use anyhow::{Result, anyhow};
use magail_learner::eval::EvalEpisode;
use magail_sim::env::FRAME_DT;
use magail_sim::metrics::{Histogram, Quantity, Series};
use magail_sim::{Action, Env, SimConfig, Style, Track, Tracks};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::path::Path;
use std::sync::Arc;
use std::sync::OnceLock;

const FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
pub const FONT: &str = "sans-serif";

type DrawResult<T> = std::result::Result<T, Box<dyn std::error::Error + Send + Sync>>;

/// Registers the embedded font (once); every figure calls it before drawing text.
pub fn ensure_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(anyhow!("the embedded figure font could not be loaded"))
    }
}

/// A method's colour, fixed per method so every figure agrees ([`crate::methods`]).
fn colour(variant: &str) -> RGBColor {
    let (r, g, b) = crate::methods::colour_of(variant);
    RGBColor(r, g, b)
}

/// Draws every figure into `dir`; returns `(file name, caption)` of each.
pub fn draw_all(
    dir: &Path,
    results: &[MethodResult],
    experts: &[(Style, EvalEpisode)],
    sim: &SimConfig,
    tracks: &Arc<Tracks>,
) -> Result<Vec<(String, String)>> {
    ensure_font()?;
    let mut figs = Vec::new();
    let mut emit = |file: String, caption: String, r: DrawResult<()>| -> Result<()> {
        r.map_err(|e| anyhow!("drawing {}: {e}", dir.join(&file).display()))?;
        figs.push((file, caption));
        Ok(())
    };
    // The paper's input for each contrasted method: the camera run when there is one.
    let pick = |v: &str| {
        results
            .iter()
            .find(|r| r.method.variant == format!("{v}-camera"))
            .or_else(|| results.iter().find(|r| r.method.variant == v))
    };
    // Histograms: the methods the paper contrasts, against the experts.
    let contrasted: Vec<&MethodResult> = ["bc", "gail-gru", "ma-gail"]
        .iter()
        .filter_map(|v| pick(v))
        .collect();
    let expert_eps: Vec<&EvalEpisode> = experts.iter().map(|(_, e)| e).collect();
    for q in Quantity::ALL {
        let file = format!("hist-{}.png", q.name());
        let caption = format!(
            "Distribution of {} per frame on the evaluation seeds: experts vs models (the KL bins)",
            quantity_label(q)
        );
        let r = histogram(&dir.join(&file), q, &expert_eps, &contrasted);
        emit(file, caption, r)?;
    }
    // Action traces and trajectories on the first evaluation seed (like the paper's Figs 3-4).
    let traced: Vec<&MethodResult> = ["gail-gru", "ma-gail"]
        .iter()
        .filter_map(|v| pick(v))
        .collect();
    let expert_first = experts
        .iter()
        .find(|(s, _)| *s == Style::Normal)
        .map(|(_, e)| e);
    if let Some(expert) = expert_first {
        let r = traces(&dir.join("traces.png"), expert, &traced);
        emit(
            "traces.png".into(),
            format!(
                "Steering and pedal (accel − brake) chosen on evaluation seed {:#x}: the normal-style expert, GAIL-GRU and MA-GAIL",
                expert.seed
            ),
            r,
        )?;
        let r = trajectory(
            &dir.join("trajectory.png"),
            tracks.for_episode(expert.seed),
            expert,
            &traced,
        );
        emit(
            "trajectory.png".into(),
            format!(
                "Top-down view of the same episode (seed {:#x}) on the track; whole track and zoomed; filled dots mark the start, rings collisions, crosses off-road frames",
                expert.seed
            ),
            r,
        )?;
    }
    // What a camera policy sees (like the paper's Fig. 5): frames along its first evaluation
    // episode, re-rendered by replaying the actions it chose.
    let seen = ["ma-gail-camera", "info-gail-camera", "bc-camera"]
        .iter()
        .find_map(|v| results.iter().find(|r| r.method.variant == *v));
    if let Some(m) = seen
        && let Some(ep) = m.episodes.first()
    {
        let r = camera_strip(
            &dir.join("camera-strip.png"),
            sim,
            tracks,
            ep,
            m.method.label,
        );
        emit(
            "camera-strip.png".into(),
            format!(
                "What {} sees: its camera input (road grey, markings white, cars red; 3 × {}×{} \
                 raster, car at the marked pixel) at 8 moments of evaluation seed {:#x}, with \
                 the steering and pedal (accel − brake) it chose there",
                m.method.label, sim.camera.height, sim.camera.width, ep.seed
            ),
            r,
        )?;
    }
    let gail: Vec<&MethodResult> = results.iter().filter(|r| !r.curve.is_empty()).collect();
    if !gail.is_empty() {
        let r = training_curves(&dir.join("training.png"), &gail);
        emit(
            "training.png".into(),
            "Training curves of every GAIL variant: distance per training episode, critic loss, expert − policy critic score, TRPO KL per iteration".into(),
            r,
        )?;
    }
    Ok(figs)
}

type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// The legend entry of a line: a short thick stroke in its colour.
fn swatch(c: RGBColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3))
}

/// The legend box every figure uses.
fn draw_legend<'a, 'b: 'a>(chart: &mut Chart<'a, 'b>, font_size: u32) -> DrawResult<()> {
    chart
        .configure_series_labels()
        .label_font((FONT, font_size))
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()?;
    Ok(())
}

fn quantity_label(q: Quantity) -> &'static str {
    match q {
        Quantity::Speed => "speed (m/s)",
        Quantity::Accel => "acceleration (m/s²)",
        Quantity::TurnRate => "turn rate (rad/s)",
        Quantity::Jerk => "jerk (m/s³)",
        Quantity::InverseTtc => "inverse TTC (1/s)",
    }
}

/// Fraction of frames per KL bin.
fn density(q: Quantity, episodes: &[&EvalEpisode]) -> (Histogram, f64) {
    let mut h = Histogram::for_quantity(q, 0.0);
    for e in episodes {
        h.extend(Series::of(&e.info).get(q));
    }
    let n: f64 = h.counts.iter().sum();
    if n > 0.0 {
        for c in &mut h.counts {
            *c /= n;
        }
    }
    (h, n)
}

fn step_points(h: &Histogram) -> Vec<(f64, f64)> {
    let w = (h.hi - h.lo) / h.counts.len() as f64;
    let mut pts = Vec::with_capacity(2 * h.counts.len());
    for (i, &c) in h.counts.iter().enumerate() {
        pts.push((h.lo + i as f64 * w, c));
        pts.push((h.lo + (i + 1) as f64 * w, c));
    }
    pts
}

fn histogram(
    path: &Path,
    q: Quantity,
    experts: &[&EvalEpisode],
    methods: &[&MethodResult],
) -> DrawResult<()> {
    let mut curves = vec![("experts".to_string(), "Experts", density(q, experts).0)];
    for m in methods {
        let eps: Vec<&EvalEpisode> = m.episodes.iter().collect();
        curves.push((
            m.method.variant.to_string(),
            m.method.label,
            density(q, &eps).0,
        ));
    }
    let ymax = curves
        .iter()
        .flat_map(|c| c.2.counts.iter().copied())
        .fold(0.0f64, f64::max)
        .max(1e-3)
        * 1.05;
    let (lo, hi) = q.range();
    let root = BitMapBackend::new(path, (900, 540)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{} — experts vs models", quantity_label(q)),
            (FONT, 22),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(lo..hi, 0.0..ymax)?;
    chart
        .configure_mesh()
        .x_desc(quantity_label(q))
        .y_desc("fraction of frames")
        .label_style((FONT, 14))
        .draw()?;
    for (variant, label, h) in &curves {
        let c = colour(variant);
        let width = if variant == "experts" { 3 } else { 2 };
        chart
            .draw_series(LineSeries::new(step_points(h), c.stroke_width(width)))?
            .label(*label)
            .legend(swatch(c));
    }
    draw_legend(&mut chart, 14)?;
    root.present()?;
    Ok(())
}

/// Replays `ep` (its chosen actions from its seed; checked frame by frame against the recorded
/// outcome) and draws the camera raster at 8 evenly spaced frames with the action chosen there.
fn camera_strip(
    path: &Path,
    sim: &SimConfig,
    track: &Arc<Tracks>,
    ep: &EvalEpisode,
    label: &str,
) -> DrawResult<()> {
    const SHOWN: usize = 8;
    let n = ep.actions.len();
    if n == 0 {
        return Err("the episode has no frames".into());
    }
    let picks: Vec<usize> = (0..SHOWN).map(|k| k * (n - 1) / (SHOWN - 1)).collect();
    let mut env = Env::with_tracks(sim.clone(), Arc::clone(track), ep.seed)?;
    let mut cam = vec![0.0f32; env.camera_len()];
    let mut frames: Vec<(usize, Vec<f32>)> = Vec::with_capacity(SHOWN);
    for (t, a) in ep.actions.iter().enumerate() {
        if picks.contains(&t) && !frames.iter().any(|f| f.0 == t) {
            env.render_camera(&mut cam)?;
            frames.push((t, cam.clone()));
        }
        let info = *env.step(Action::clamped(a)?)?;
        if ep.info.get(t) != Some(&info) {
            return Err(format!(
                "replaying seed {:#x} diverges from the evaluation at frame {t}",
                ep.seed
            )
            .into());
        }
    }
    let (h, w) = (sim.camera.height, sim.camera.width);
    let px = (128 / h.max(w)).max(1) as i32;
    let (cell_w, cell_h) = (w as i32 * px + 16, h as i32 * px + 70);
    let root = BitMapBackend::new(
        path,
        ((cell_w * SHOWN as i32 + 16) as u32, (cell_h + 40) as u32),
    )
    .into_drawing_area();
    root.fill(&WHITE)?;
    root.draw(&Text::new(
        format!("{label}: camera input and chosen action"),
        (12, 8),
        (FONT, 18),
    ))?;
    let plane = h * w;
    let car_row = h - sim.camera.rows_behind;
    for (k, (t, c)) in frames.iter().enumerate() {
        let (x0, y0) = (16 + k as i32 * cell_w, 36);
        for row in 0..h {
            for col in 0..w {
                let i = row * w + col;
                let colour = if c[2 * plane + i] > 0.5 {
                    RGBColor(214, 39, 40)
                } else if c[plane + i] > 0.5 {
                    RGBColor(250, 250, 250)
                } else if c[i] > 0.5 {
                    RGBColor(105, 105, 105)
                } else {
                    RGBColor(70, 130, 60)
                };
                let (x, y) = (x0 + col as i32 * px, y0 + row as i32 * px);
                root.draw(&Rectangle::new([(x, y), (x + px, y + px)], colour.filled()))?;
            }
        }
        // The ego car's pixel.
        let (ex, ey) = (
            x0 + (w / 2) as i32 * px,
            y0 + car_row.min(h - 1) as i32 * px,
        );
        root.draw(&Rectangle::new(
            [(ex, ey), (ex + px, ey + px)],
            RGBColor(255, 215, 0).filled(),
        ))?;
        let a = &ep.actions[*t];
        let ty = y0 + h as i32 * px + 6;
        for (j, line) in [
            format!("t = {:.1} s", *t as f64 * FRAME_DT),
            format!("steer {:+.2}", a[0].clamp(-1.0, 1.0)),
            format!(
                "pedal {:+.2}",
                pedal(&[a[0], a[1].clamp(0.0, 1.0), a[2].clamp(0.0, 1.0)])
            ),
        ]
        .iter()
        .enumerate()
        {
            root.draw(&Text::new(
                line.clone(),
                (x0, ty + 18 * j as i32),
                (FONT, 14),
            ))?;
        }
    }
    root.present()?;
    Ok(())
}

fn pedal(a: &[f32; 3]) -> f64 {
    f64::from(a[1]) - f64::from(a[2])
}

fn traces(path: &Path, expert: &EvalEpisode, methods: &[&MethodResult]) -> DrawResult<()> {
    let mut lines: Vec<(&str, &str, &EvalEpisode)> = vec![("experts", "Expert (normal)", expert)];
    for m in methods {
        if let Some(e) = m.episodes.iter().find(|e| e.seed == expert.seed) {
            lines.push((m.method.variant, m.method.label, e));
        }
    }
    let frames = lines
        .iter()
        .map(|l| l.2.actions.len())
        .max()
        .unwrap_or(1)
        .max(1);
    let t_max = frames as f64 * FRAME_DT;
    let root = BitMapBackend::new(path, (1000, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 1));
    type Channel = fn(&[f32; 3]) -> f64;
    let channels: [(&str, Channel, (f64, f64)); 2] = [
        ("steering command", |a| f64::from(a[0]), (-1.05, 1.05)),
        ("pedal (accel − brake)", pedal, (-1.05, 1.05)),
    ];
    for (panel, (name, f, range)) in panels.iter().zip(channels) {
        let mut chart = ChartBuilder::on(panel)
            .caption(name, (FONT, 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..t_max, range.0..range.1)?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .label_style((FONT, 13))
            .draw()?;
        for (variant, label, ep) in &lines {
            let c = colour(variant);
            let pts = ep
                .actions
                .iter()
                .enumerate()
                .map(|(t, a)| (t as f64 * FRAME_DT, f(a).clamp(range.0, range.1)));
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
                .label(*label)
                .legend(swatch(c));
        }
        draw_legend(&mut chart, 13)?;
    }
    root.present()?;
    Ok(())
}

fn trajectory(
    path: &Path,
    track: &Track,
    expert: &EvalEpisode,
    methods: &[&MethodResult],
) -> DrawResult<()> {
    // Track edges sampled every 2 m.
    let n = (track.length / 2.0).ceil().max(8.0) as usize;
    let mut right = Vec::with_capacity(n + 1);
    let mut left = Vec::with_capacity(n + 1);
    let mut hint = 0;
    for i in 0..=n {
        let s = track.length * i as f64 / n as f64;
        hint = track.segment_at(s, hint);
        let (r, l) = track.edges_at(s, hint);
        let (xr, yr, _) = track.pose(s, r, hint);
        let (xl, yl, _) = track.pose(s, l, hint);
        right.push((xr, yr));
        left.push((xl, yl));
    }
    let mut lines: Vec<(&str, &str, &EvalEpisode)> = vec![("experts", "Expert (normal)", expert)];
    for m in methods {
        if let Some(e) = m.episodes.iter().find(|e| e.seed == expert.seed) {
            lines.push((m.method.variant, m.method.label, e));
        }
    }
    let driven: Vec<(f64, f64)> = lines
        .iter()
        .flat_map(|l| l.2.info.iter().map(|f| (f64::from(f.x), f64::from(f.y))))
        .collect();
    let (w, h) = (800u32, 760u32);
    let root = BitMapBackend::new(path, (2 * w, h)).into_drawing_area();
    root.fill(&WHITE)?;
    let (whole, zoom) = root.split_horizontally(w);
    let edges = [right, left];
    let track_box = bounds(edges.iter().flatten().copied(), 10.0);
    draw_track_panel(
        &whole,
        "The whole track (m)",
        track_box,
        &edges,
        &lines,
        w,
        h,
    )?;
    let zoom_box = bounds(driven.into_iter(), 40.0).unwrap_or(track_box.unwrap_or_default());
    draw_track_panel(
        &zoom,
        "Where the episode went (m)",
        Some(zoom_box),
        &edges,
        &lines,
        w,
        h,
    )?;
    root.present()?;
    Ok(())
}

/// The bounding box `(x0, x1, y0, y1)` of `pts`, grown by `margin`.
fn bounds(pts: impl Iterator<Item = (f64, f64)>, margin: f64) -> Option<(f64, f64, f64, f64)> {
    pts.fold(None, |b, (x, y)| match b {
        None => Some((x, x, y, y)),
        Some((x0, x1, y0, y1)) => Some((x0.min(x), x1.max(x), y0.min(y), y1.max(y))),
    })
    .map(|(x0, x1, y0, y1)| (x0 - margin, x1 + margin, y0 - margin, y1 + margin))
}

type Line<'a> = (&'a str, &'a str, &'a EvalEpisode);

fn draw_track_panel(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    title: &str,
    bbox: Option<(f64, f64, f64, f64)>,
    edges: &[Vec<(f64, f64)>; 2],
    lines: &[Line<'_>],
    w: u32,
    h: u32,
) -> DrawResult<()> {
    let (x0, x1, y0, y1) = bbox.unwrap_or((0.0, 1.0, 0.0, 1.0));
    // Equal scales on both axes.
    let span = ((x1 - x0) / f64::from(w))
        .max((y1 - y0) / f64::from(h))
        .max(1e-3);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (hx, hy) = (span * f64::from(w) / 2.0, span * f64::from(h) / 2.0);
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FONT, 20))
        .margin(12)
        .x_label_area_size(30)
        .y_label_area_size(50)
        .build_cartesian_2d(cx - hx..cx + hx, cy - hy..cy + hy)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .label_style((FONT, 12))
        .draw()?;
    let grey = RGBColor(120, 120, 120);
    for e in edges {
        chart.draw_series(LineSeries::new(e.iter().copied(), grey.stroke_width(1)))?;
    }
    for (variant, label, ep) in lines {
        let c = colour(variant);
        let pts: Vec<(f64, f64)> = ep
            .info
            .iter()
            .map(|f| (f64::from(f.x), f64::from(f.y)))
            .collect();
        if let Some(&start) = pts.first() {
            chart.draw_series(std::iter::once(Circle::new(start, 5, c.filled())))?;
        }
        chart
            .draw_series(LineSeries::new(pts, c.stroke_width(2)))?
            .label(*label)
            .legend(swatch(c));
        let hits = ep.info.iter().filter(|f| f.collisions > 0.0);
        chart.draw_series(
            hits.map(|f| Circle::new((f64::from(f.x), f64::from(f.y)), 6, c.stroke_width(2))),
        )?;
        let off = ep.info.iter().filter(|f| f.offroad > 0.0).step_by(5);
        chart.draw_series(
            off.map(|f| Cross::new((f64::from(f.x), f64::from(f.y)), 3, c.stroke_width(1))),
        )?;
    }
    draw_legend(&mut chart, 14)?;
    Ok(())
}

fn training_curves(path: &Path, methods: &[&MethodResult]) -> DrawResult<()> {
    type Metric = fn(&magail_learner::gail::IterationStats) -> f64;
    let panels_def: [(&str, Metric); 4] = [
        ("distance per training episode (km)", |s| s.distance_km),
        ("critic loss", |s| s.critic_loss),
        ("expert − policy critic score", |s| {
            s.expert_score - s.policy_score
        }),
        ("TRPO KL of the step", |s| s.trpo.kl),
    ];
    let iters = methods
        .iter()
        .map(|m| m.curve.len())
        .max()
        .unwrap_or(1)
        .max(2);
    const WIDTH: u32 = 1200;
    let slots = legend_slots(methods.len(), WIDTH);
    let strip = slots.last().map_or(0, |s| s.1) + LEGEND_ROW;
    let root = BitMapBackend::new(path, (WIDTH, 800 + strip as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    // One legend for the four panels, in a strip above them: drawn inside each panel it
    // covered curves wherever it went.
    let (legend, grid) = root.split_vertically(strip);
    for (m, &(x, y)) in methods.iter().zip(&slots) {
        let c = colour(m.method.variant);
        let mid = y + LEGEND_ROW / 2;
        legend.draw(&PathElement::new(
            vec![(x, mid), (x + 24, mid)],
            c.stroke_width(3),
        ))?;
        legend.draw(&Text::new(
            m.method.label,
            (x + 30, mid - 8),
            (FONT, 14).into_font().color(&BLACK),
        ))?;
    }
    let panels = grid.split_evenly((2, 2));
    for (panel, (name, f)) in panels.iter().zip(panels_def) {
        let vals = methods
            .iter()
            .flat_map(|m| m.curve.iter().map(f))
            .filter(|v| v.is_finite());
        let (mut lo, mut hi) = vals.fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
        if lo > hi {
            (lo, hi) = (0.0, 1.0);
        }
        let pad = ((hi - lo) * 0.08).max(1e-6);
        let mut chart = ChartBuilder::on(panel)
            .caption(name, (FONT, 18))
            .margin(10)
            .x_label_area_size(30)
            .y_label_area_size(60)
            .build_cartesian_2d(1.0..iters as f64, (lo - pad)..(hi + pad))?;
        chart
            .configure_mesh()
            .x_desc("iteration")
            .label_style((FONT, 12))
            .draw()?;
        for m in methods {
            let c = colour(m.method.variant);
            let pts = m
                .curve
                .iter()
                .enumerate()
                .filter(|(_, s)| f(s).is_finite())
                .map(|(i, s)| ((i + 1) as f64, f(s)));
            chart.draw_series(LineSeries::new(pts, c.stroke_width(2)))?;
        }
    }
    root.present()?;
    Ok(())
}

/// Height of one row of the shared legend, pixels.
const LEGEND_ROW: i32 = 26;
/// Width of one legend entry (swatch and label), pixels.
const LEGEND_SLOT: i32 = 230;

/// Top-left corners of `n` legend entries laid out in rows across `width` pixels.
fn legend_slots(n: usize, width: u32) -> Vec<(i32, i32)> {
    let per_row = ((width as i32 - 20) / LEGEND_SLOT).max(1) as usize;
    (0..n)
        .map(|i| {
            let (row, col) = (i / per_row, i % per_row);
            (10 + col as i32 * LEGEND_SLOT, 6 + row as i32 * LEGEND_ROW)
        })
        .collect()
}

/// One curve of a scaling plot: (x, median, min, max) per point.
pub type ScalingSeries = (String, Vec<(f64, f64, f64, f64)>);

/// A benchmark scaling curve as a PNG: medians joined by lines, min–max as error bars, both
/// axes logarithmic (the sweeps double their x).
pub fn scaling_plot(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[ScalingSeries],
) -> Result<()> {
    ensure_font()?;
    draw_scaling(path, title, x_desc, y_desc, series).map_err(|e| anyhow!("{e}"))
}

fn draw_scaling(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[ScalingSeries],
) -> DrawResult<()> {
    let pts = || series.iter().flat_map(|(_, p)| p.iter());
    let positive = |v: &f64| v.is_finite() && *v > 0.0;
    let (x0, x1) = pts()
        .map(|p| p.0)
        .filter(positive)
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    let (y0, y1) = pts()
        .flat_map(|p| [p.2, p.3])
        .filter(positive)
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(v), b.max(v)));
    if x0 > x1 || y0 > y1 {
        return Err("no positive data to plot".into());
    }
    let root = BitMapBackend::new(path, (900, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, (FONT, 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(80)
        .build_cartesian_2d(
            ((x0 / 1.2)..(x1 * 1.2)).log_scale(),
            ((y0 / 1.3)..(y1 * 1.3)).log_scale(),
        )?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .x_label_formatter(&|v| tick_label(*v))
        .y_label_formatter(&|v| tick_label(*v))
        .label_style((FONT, 14))
        .draw()?;
    let palette = [
        RGBColor(214, 39, 40),
        RGBColor(31, 119, 180),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
    ];
    for (k, (name, p)) in series.iter().enumerate() {
        let c = palette[k % palette.len()];
        chart
            .draw_series(LineSeries::new(
                p.iter().map(|q| (q.0, q.1)),
                c.stroke_width(2),
            ))?
            .label(name.as_str())
            .legend(swatch(c));
        // min–max of the repeats as a vertical bar at each point
        chart.draw_series(
            p.iter()
                .map(|q| PathElement::new(vec![(q.0, q.2), (q.0, q.3)], c.stroke_width(3))),
        )?;
        chart.draw_series(p.iter().map(|q| Circle::new((q.0, q.1), 4, c.filled())))?;
    }
    let corner = emptiest_corner(series, (x0 / 1.2, x1 * 1.2), (y0 / 1.3, y1 * 1.3));
    chart
        .configure_series_labels()
        .position(corner)
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.9))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// A tick label with at most three significant digits: log axes hand the formatter values such
/// as 0.6000000000000001, which the default label printed in full.
fn tick_label(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let decimals = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// The corner of a log–log scaling plot that the curves cross least, so the legend hides no
/// data: each segment is sampled in log space and the samples falling in a corner box (the
/// legend's size, 45 % × 35 % of the plot) are counted.
fn emptiest_corner(
    series: &[ScalingSeries],
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> SeriesLabelPosition {
    let unit = |v: f64, lo: f64, hi: f64| (v.ln() - lo.ln()) / (hi.ln() - lo.ln());
    let mut counts = [0usize; 4]; // upper left, upper right, lower left, lower right
    for (_, p) in series {
        let pts: Vec<(f64, f64)> = p
            .iter()
            .filter(|q| q.0 > 0.0 && q.1 > 0.0 && q.0.is_finite() && q.1.is_finite())
            .map(|q| (unit(q.0, x0, x1), unit(q.1, y0, y1)))
            .collect();
        let segments = pts.windows(2).map(|w| (w[0], w[1]));
        let lone = pts.first().filter(|_| pts.len() == 1).map(|&a| (a, a));
        for (a, b) in segments.chain(lone) {
            for k in 0..=20 {
                let t = k as f64 / 20.0;
                let (u, v) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
                let left = u < 0.45;
                let right = u > 0.55;
                let upper = v > 0.65;
                let lower = v < 0.35;
                for (i, hit) in [upper && left, upper && right, lower && left, lower && right]
                    .into_iter()
                    .enumerate()
                {
                    counts[i] += hit as usize;
                }
            }
        }
    }
    let corners = [
        SeriesLabelPosition::UpperLeft,
        SeriesLabelPosition::UpperRight,
        SeriesLabelPosition::LowerLeft,
        SeriesLabelPosition::LowerRight,
    ];
    let best = (0..4).min_by_key(|&i| counts[i]).unwrap_or(1);
    corners[best].clone()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(points: &[(f64, f64)]) -> ScalingSeries {
        (
            "s".into(),
            points.iter().map(|&(x, y)| (x, y, y, y)).collect(),
        )
    }

    #[test]
    fn the_training_legend_wraps_into_rows_within_the_width() {
        let slots = legend_slots(15, 1200);
        assert_eq!(slots.len(), 15);
        for (i, a) in slots.iter().enumerate() {
            assert!(a.0 >= 0 && a.0 + LEGEND_SLOT <= 1200, "entry {i} at {a:?}");
            for b in &slots[i + 1..] {
                let apart = (a.0 - b.0).abs() >= LEGEND_SLOT || (a.1 - b.1).abs() >= LEGEND_ROW;
                assert!(apart, "{a:?} overlaps {b:?}");
            }
        }
        // Five entries fit in one row of a 1 200-pixel figure.
        assert!(legend_slots(5, 1200).iter().all(|s| s.1 == slots[0].1));
    }

    #[test]
    fn log_axis_ticks_print_three_significant_digits() {
        assert_eq!(tick_label(0.6000000000000001), "0.6");
        assert_eq!(tick_label(0.30000000000000004), "0.3");
        assert_eq!(tick_label(2000.0), "2000");
        assert_eq!(tick_label(12.5), "12.5");
        assert_eq!(tick_label(0.0315), "0.0315");
        assert_eq!(tick_label(1.0), "1");
        assert_eq!(tick_label(0.0), "0");
    }

    #[test]
    fn scaling_legend_goes_where_no_curve_runs() {
        // Falling from upper left to lower right, hugging the top edge first: the lower left
        // corner is the only empty one.
        let falling = [line(&[(1.0, 1000.0), (10.0, 900.0), (100.0, 1.0)])];
        let c = emptiest_corner(&falling, (1.0, 100.0), (1.0, 1000.0));
        assert!(matches!(c, SeriesLabelPosition::LowerLeft), "{c:?}");
        // Rising along the bottom, then up the right edge: upper left is free.
        let rising = [line(&[(1.0, 1.0), (90.0, 2.0), (100.0, 1000.0)])];
        let c = emptiest_corner(&rising, (1.0, 100.0), (1.0, 1000.0));
        assert!(matches!(c, SeriesLabelPosition::UpperLeft), "{c:?}");
        // A flat line across the top leaves both lower corners; the first of them wins.
        let flat = [line(&[(1.0, 900.0), (100.0, 900.0)])];
        let c = emptiest_corner(&flat, (1.0, 100.0), (1.0, 1000.0));
        assert!(matches!(c, SeriesLabelPosition::LowerLeft), "{c:?}");
    }
}
