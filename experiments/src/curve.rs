//! A training run's learning curve, `DIR/learning_curve.png`, drawn from the learner's
//! `DIR/metrics.jsonl`: four panels against the frames learnt from (millions), which is what a
//! run's budget counts and what stays comparable across machines and resumes:
//!
//! 1. the success rate: the training episodes' per metrics window (moving average), and the
//!    periodic evaluation's on validation houses (within 5x the minimal steps);
//! 2. the training episodes' mean return;
//! 3. the policy's mean entropy (nats; ln 6 is the uniform policy's);
//! 4. the gradient norm before clipping.
//!
//! The numbers behind the picture go to `DIR/learning_curve.json`.

use std::io::BufRead;
use std::path::Path;

use cogmap_learner::MetricsSnapshot;
use cogmap_pretrain::draw::{FONT, register_fonts, save_png};
use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::Serialize;

use crate::error::{Context, Result, bail};

const W: u32 = 960;
const PANEL_H: u32 = 250;
const AXIS: RGBColor = RGBColor(60, 60, 60);
const GRID: RGBColor = RGBColor(225, 225, 225);
const TRAIN: RGBColor = RGBColor(30, 80, 200);
const EVAL: RGBColor = RGBColor(220, 90, 20);
const RAW: RGBColor = RGBColor(190, 205, 230);

/// One named series of (M frames, value) points.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Series {
    /// The legend entry.
    pub name: String,
    /// (frames in millions, value).
    pub points: Vec<(f64, f64)>,
}

/// The numbers the curve shows.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Curve {
    /// Training success rate per metrics window.
    pub train_success: Series,
    /// Its moving average.
    pub train_success_smoothed: Series,
    /// Periodic evaluation success within 5x the minimal steps, at the frames of its weights.
    pub eval_success: Series,
    /// Mean training return per window (moving average).
    pub episode_return: Series,
    /// Mean policy entropy per window.
    pub entropy: Series,
    /// Mean gradient norm before clipping per window.
    pub grad_norm: Series,
    /// Windows of the moving averages.
    pub window: usize,
}

impl Curve {
    /// The curve of a run's metrics snapshots (in the order the learner wrote them).
    pub fn from_snapshots(snapshots: &[MetricsSnapshot]) -> Curve {
        let m = |f: u64| f as f64 / 1e6;
        let window = (snapshots.len() / 40).clamp(1, 25);
        let series = |name: &str, get: &dyn Fn(&MetricsSnapshot) -> Option<f64>| Series {
            name: name.into(),
            points: snapshots
                .iter()
                .filter_map(|s| get(s).filter(|v| v.is_finite()).map(|v| (m(s.frames), v)))
                .collect(),
        };
        let train_success = series("training episodes", &|s| s.success_rate);
        let eval_success = Series {
            name: "evaluation, validation houses (within 5x min. steps)".into(),
            points: snapshots
                .iter()
                .filter_map(|s| {
                    let rate = s.eval_success_within_ms?[4];
                    let update = s.eval_update?;
                    rate.is_finite().then(|| (m(frames_at(snapshots, update)), rate))
                })
                .collect(),
        };
        Curve {
            train_success_smoothed: smoothed(&train_success, window, "training episodes, moving average"),
            train_success,
            eval_success,
            episode_return: smoothed(&series("", &|s| s.episode_return), window, "training episodes' mean return"),
            entropy: series("mean policy entropy", &|s| s.entropy),
            grad_norm: series("mean gradient norm before clipping", &|s| s.grad_norm),
            window,
        }
    }
}

/// The frames learnt from when the learner made `update` (interpolated between snapshots).
fn frames_at(snapshots: &[MetricsSnapshot], update: u64) -> u64 {
    let mut prev = (0u64, 0u64);
    for s in snapshots {
        if s.updates >= update {
            let (u0, f0) = prev;
            if s.updates == u0 {
                return s.frames;
            }
            let t = (update - u0) as f64 / (s.updates - u0) as f64;
            return f0 + (t * (s.frames - f0) as f64) as u64;
        }
        prev = (s.updates, s.frames);
    }
    prev.1
}

fn smoothed(s: &Series, window: usize, name: &str) -> Series {
    let mut out = Vec::with_capacity(s.points.len());
    let mut sum = 0.0;
    for (i, &(x, y)) in s.points.iter().enumerate() {
        sum += y;
        if i >= window {
            sum -= s.points[i - window].1;
        }
        out.push((x, sum / (i + 1).min(window) as f64));
    }
    Series { name: name.into(), points: out }
}

/// Reads `dir/metrics.jsonl` (skipping lines that are not snapshots) and draws
/// `dir/learning_curve.png` and `dir/learning_curve.json`.
pub fn write_learning_curve(dir: &Path) -> Result<Curve> {
    let path = dir.join("metrics.jsonl");
    let file = std::fs::File::open(&path).with_context(|| format!("opening {}", path.display()))?;
    let mut snapshots = Vec::new();
    for line in std::io::BufReader::new(file).lines() {
        let line = line.with_context(|| format!("reading {}", path.display()))?;
        if let Ok(s) = serde_json::from_str::<MetricsSnapshot>(&line) {
            snapshots.push(s);
        }
    }
    if snapshots.is_empty() {
        bail!("{} has no metrics snapshots", path.display());
    }
    let curve = Curve::from_snapshots(&snapshots);
    let png = dir.join("learning_curve.png");
    draw(&curve, &png)?;
    let json = serde_json::to_vec_pretty(&curve).context("encoding the learning curve")?;
    let json_path = dir.join("learning_curve.json");
    cogmap_fs::write_atomic(&json_path, &json).with_context(|| format!("writing {}", json_path.display()))?;
    Ok(curve)
}

/// One panel: its y axis's name and range and its series (colour, faint points or a line, markers).
struct Panel<'a> {
    y_desc: &'a str,
    y: (f64, f64),
    series: Vec<(&'a Series, RGBColor, Style)>,
}

#[derive(Clone, Copy, PartialEq)]
enum Style {
    Faint,
    Line,
    Markers,
}

type DrawResult = std::result::Result<(), DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>>;

fn y_range(series: &[&Series], floor: Option<(f64, f64)>) -> (f64, f64) {
    let ys = series.iter().flat_map(|s| s.points.iter().map(|p| p.1));
    let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
    let (lo, hi) = match floor {
        Some((a, b)) => (lo.min(a), hi.max(b)),
        None if lo.is_finite() => (lo, hi),
        None => (0.0, 1.0),
    };
    let pad = ((hi - lo) * 0.05).max(1e-6);
    (lo - pad, hi + pad)
}

fn draw_panel(area: &DrawingArea<BitMapBackend<'_>, Shift>, p: &Panel<'_>, xmax: f64, last: bool) -> DrawResult {
    let mut chart = ChartBuilder::on(area)
        .margin(10)
        .margin_right(28)
        .x_label_area_size(if last { 56 } else { 30 })
        .y_label_area_size(78)
        .build_cartesian_2d(0f64..xmax, p.y.0..p.y.1)?;
    let mut mesh = chart.configure_mesh();
    mesh.bold_line_style(GRID)
        .light_line_style(WHITE)
        .axis_style(AXIS)
        .x_labels(10)
        .y_labels(5)
        .label_style((FONT, 14).into_font().color(&AXIS))
        .axis_desc_style((FONT, 16).into_font().color(&AXIS))
        .y_desc(p.y_desc);
    if last {
        mesh.x_desc("frames learnt from (millions)");
    }
    mesh.draw()?;
    for &(s, colour, style) in &p.series {
        match style {
            Style::Faint => {
                chart.draw_series(s.points.iter().map(|&xy| Circle::new(xy, 1, colour.filled())))?;
            }
            Style::Line | Style::Markers => {
                let line = colour.stroke_width(2);
                chart
                    .draw_series(LineSeries::new(s.points.iter().copied(), line))?
                    .label(s.name.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], line));
                if style == Style::Markers || s.points.len() == 1 {
                    chart.draw_series(s.points.iter().map(|&xy| Circle::new(xy, 3, colour.filled())))?;
                }
            }
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.85))
        .border_style(AXIS)
        .label_font((FONT, 14).into_font().color(&AXIS))
        .draw()?;
    Ok(())
}

fn draw(c: &Curve, png: &Path) -> Result<()> {
    let all = [&c.train_success, &c.eval_success, &c.episode_return, &c.entropy, &c.grad_norm];
    let xmax = all.iter().flat_map(|s| s.points.iter().map(|p| p.0)).fold(0f64, f64::max).max(1e-3) * 1.02;
    let panels = [
        Panel {
            y_desc: "success rate",
            y: y_range(&[&c.train_success, &c.eval_success], Some((0.0, 1.0))),
            series: vec![
                (&c.train_success, RAW, Style::Faint),
                (&c.train_success_smoothed, TRAIN, Style::Line),
                (&c.eval_success, EVAL, Style::Markers),
            ],
        },
        Panel {
            y_desc: "return",
            y: y_range(&[&c.episode_return], Some((0.0, 0.0))),
            series: vec![(&c.episode_return, TRAIN, Style::Line)],
        },
        Panel {
            y_desc: "entropy (nats)",
            y: y_range(&[&c.entropy], Some((0.0, 6f64.ln()))),
            series: vec![(&c.entropy, TRAIN, Style::Line)],
        },
        Panel {
            y_desc: "gradient norm",
            y: y_range(&[&c.grad_norm], Some((0.0, 0.0))),
            series: vec![(&c.grad_norm, TRAIN, Style::Line)],
        },
    ];
    let h = PANEL_H * panels.len() as u32 + 26;
    register_fonts();
    let mut buf = vec![255u8; (W * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (W, h)).into_drawing_area();
        let areas = root.split_evenly((panels.len(), 1));
        let n = panels.len();
        let drawn = panels
            .iter()
            .zip(&areas)
            .enumerate()
            .try_for_each(|(i, (p, area))| draw_panel(area, p, xmax, i + 1 == n))
            .and_then(|()| root.present());
        if let Err(e) = drawn {
            bail!("drawing {}: {e}", png.display());
        }
    }
    let Some(img) = RgbImage::from_raw(W, h, buf) else { bail!("drawing {}: picture buffer size", png.display()) };
    save_png(&img, png).with_context(|| format!("writing {}", png.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn snapshot(k: u64) -> MetricsSnapshot {
        let template = r#"{"elapsed_secs":0.0,"version":0,"updates":0,"frames":0,"episodes":0,"frames_per_sec":2000.0,"updates_per_sec":6.0,"lag_min":1.0,"lag_mean":1.0,"lag_max":1.0,"episode_return":0.5,"episode_length":150.0,"success_rate":0.0,"loss_total":0.0,"loss_value":1.0,"loss_policy":0.1,"entropy":1.7,"grad_norm":9.0,"lr":0.0007,"mean_rho":1.0,"queue_depth":4,"connected_actors":1,"dropped_stale":0,"refused_invalid":0,"duplicates":0}"#;
        let mut s: MetricsSnapshot = serde_json::from_str(template).unwrap();
        s.updates = 10 * k;
        s.frames = 64_000 * k;
        s.success_rate = Some(k as f64 / 80.0);
        s.entropy = Some(1.79 - k as f64 / 100.0);
        if k.is_multiple_of(10) {
            // the evaluation of update 10k - 5 finished in this window
            s.eval_update = Some(10 * k - 5);
            s.eval_success_within_ms = Some([0.1, 0.2, 0.3, 0.4, k as f64 / 50.0]);
        }
        s
    }

    #[test]
    fn the_curve_is_drawn_against_frames_with_evaluations_at_their_weights() {
        let dir = tempfile::tempdir().unwrap();
        let mut lines: String = (1..=40).map(|k| serde_json::to_string(&snapshot(k)).unwrap() + "\n").collect();
        lines.push_str("not json: skipped\n");
        std::fs::write(dir.path().join("metrics.jsonl"), lines).unwrap();
        let c = write_learning_curve(dir.path()).unwrap();
        assert_eq!(c.train_success.points.len(), 40);
        assert_eq!(c.train_success.points[39], (2.56, 0.5));
        // update 95 lies halfway between the snapshots of updates 90 (576k frames) and 100
        assert_eq!(c.eval_success.points.len(), 4);
        assert!((c.eval_success.points[0].0 - 0.608).abs() < 1e-9, "{:?}", c.eval_success.points);
        assert_eq!(c.eval_success.points[0].1, 0.2);
        assert_eq!(c.entropy.points.len(), 40);
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("learning_curve.json")).unwrap()).unwrap();
        assert_eq!(json["eval_success"]["points"][3][1], 0.8);
        let img = image::open(dir.path().join("learning_curve.png")).unwrap().to_rgb8();
        assert_eq!((img.width(), img.height()), (W, 4 * PANEL_H + 26));
        // the curves put colour on the page, not just axes
        let coloured = img.pixels().filter(|p| p.0 == [TRAIN.0, TRAIN.1, TRAIN.2]).count();
        assert!(coloured > 500, "{coloured}");
    }

    #[test]
    fn no_snapshots_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("metrics.jsonl"), "garbage\n").unwrap();
        assert!(write_learning_curve(dir.path()).is_err());
        assert!(write_learning_curve(&dir.path().join("missing")).is_err());
    }
}
