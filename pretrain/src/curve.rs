//! The learning-curve picture: the training loss (smoothed; the raw loss faint) in the upper panel
//! and the validation metric in the lower one, against the step, drawn with `plotters` in
//! DejaVu Sans: numbered axes with their names and a legend in each panel. The numbers behind the
//! picture go to a JSON file beside it.

use std::path::Path;

use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::Serialize;

use crate::draw::{FONT, register_fonts, save_png};
use crate::error::{PretrainError, Result};
use crate::trainer::History;

const W: u32 = 900;
const H: u32 = 680;
/// The upper panel's height; the lower one has the rest (and the x axis's name).
const UPPER_H: u32 = 320;
const LOSS_RAW: [u8; 3] = [190, 205, 230];
const LOSS: [u8; 3] = [30, 80, 200];
const METRIC: [u8; 3] = [220, 90, 20];
const GRID: [u8; 3] = [225, 225, 225];
const AXIS: [u8; 3] = [60, 60, 60];

/// What the curve shows, as numbers.
#[derive(Clone, Debug, Serialize)]
pub struct CurveData {
    /// The validation metric of the lower panel.
    pub metric: String,
    /// What the x axis counts.
    pub x_label: String,
    /// (step, smoothed loss) points of the upper panel.
    pub loss: Vec<(u64, f64)>,
    /// (step, metric) points of the lower panel.
    pub val: Vec<(u64, f64)>,
    /// Smoothing window of the loss, in steps.
    pub window: usize,
    /// Colours: raw loss, smoothed loss, validation metric (RGB).
    pub colours: [[u8; 3]; 3],
}

/// Moving average of the loss over `window` steps, sampled at up to ~400 points.
fn smooth(loss: &[f32], window: usize) -> Vec<(u64, f64)> {
    let n = loss.len();
    let every = n.div_ceil(400).max(1);
    let mut out = Vec::new();
    let mut sum = 0f64;
    for (i, &l) in loss.iter().enumerate() {
        sum += f64::from(l);
        if i >= window {
            sum -= f64::from(loss[i - window]);
        }
        if (i + 1) % every == 0 || i + 1 == n {
            out.push(((i + 1) as u64, sum / (i + 1).min(window) as f64));
        }
    }
    out
}

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// What one panel draws: its y range and name, the series and its legend entry.
struct Panel<'a> {
    xmax: f64,
    y: (f64, f64),
    y_desc: &'a str,
    x_desc: Option<&'a str>,
    /// Faint single points under the series (the raw loss).
    faint: &'a [(f64, f64)],
    line: &'a [(f64, f64)],
    markers: bool,
    colour: [u8; 3],
    legend: &'a str,
}

type DrawResult = std::result::Result<(), DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>>;

fn draw_panel(area: &DrawingArea<BitMapBackend<'_>, Shift>, p: &Panel<'_>) -> DrawResult {
    let mut chart = ChartBuilder::on(area)
        .margin(12)
        .margin_right(32)
        .x_label_area_size(if p.x_desc.is_some() { 58 } else { 34 })
        .y_label_area_size(78)
        .build_cartesian_2d(0f64..p.xmax, p.y.0..p.y.1)?;
    let mut mesh = chart.configure_mesh();
    mesh.bold_line_style(rgb(GRID))
        .light_line_style(WHITE)
        .axis_style(rgb(AXIS))
        .x_labels(10)
        .y_labels(6)
        .label_style((FONT, 15).into_font().color(&rgb(AXIS)))
        .axis_desc_style((FONT, 17).into_font().color(&rgb(AXIS)))
        .y_desc(p.y_desc);
    if let Some(x) = p.x_desc {
        mesh.x_desc(x);
    }
    let whole = |v: &f64| format!("{v:.0}");
    if p.xmax >= 10.0 {
        mesh.x_label_formatter(&whole);
    }
    mesh.draw()?;
    chart.draw_series(p.faint.iter().map(|&xy| Pixel::new(xy, rgb(LOSS_RAW))))?;
    let style = rgb(p.colour).stroke_width(2);
    chart
        .draw_series(LineSeries::new(p.line.iter().copied(), style))?
        .label(p.legend)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], style));
    if p.markers || p.line.len() == 1 {
        chart.draw_series(p.line.iter().map(|&xy| Circle::new(xy, 3, rgb(p.colour).filled())))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(rgb(AXIS))
        .label_font((FONT, 15).into_font().color(&rgb(AXIS)))
        .draw()?;
    Ok(())
}

/// Draws the learning curve of `history` to `png` and its numbers to `json`; `x_label` names
/// what the x axis counts (the loss's index, which the validation points' steps share).
pub fn write_curve(history: &History, metric: &str, x_label: &str, png: &Path, json: &Path) -> Result<CurveData> {
    let n = history.loss.len();
    let window = (n / 50).clamp(1, 200);
    let loss = smooth(&history.loss, window);
    let val: Vec<(u64, f64)> = history.val.iter().filter_map(|v| v.metrics.get(metric).map(|&m| (v.step, m))).collect();
    let data = CurveData {
        metric: metric.to_string(),
        x_label: x_label.to_string(),
        loss: loss.clone(),
        val: val.clone(),
        window,
        colours: [LOSS_RAW, LOSS, METRIC],
    };
    let xmax = n.max(val.last().map_or(1, |v| v.0 as usize)).max(1) as f64;
    let finite = |&(_, y): &(f64, f64)| y.is_finite();
    // upper panel: the smoothed loss's range and 0 (the raw loss is clipped to it; an A3C loss
    // goes negative)
    let lmax = loss.iter().map(|p| p.1).fold(0f64, f64::max).max(1e-6) * 1.05;
    let lmin = loss.iter().map(|p| p.1).fold(0f64, f64::min) * 1.05;
    let every = n.div_ceil(2000).max(1);
    let raw: Vec<(f64, f64)> = history
        .loss
        .iter()
        .enumerate()
        .filter(|(i, _)| i % every == 0)
        .map(|(i, &l)| ((i + 1) as f64, f64::from(l).clamp(lmin, lmax)))
        .filter(finite)
        .collect();
    let smoothed: Vec<(f64, f64)> = loss.iter().map(|&(s, l)| (s as f64, l)).filter(finite).collect();
    // lower panel: the metric on [min(0, ..), max(1, ..)]
    let vmin = val.iter().map(|p| p.1).fold(0f64, f64::min);
    let vmax = val.iter().map(|p| p.1).fold(1f64, f64::max);
    let points: Vec<(f64, f64)> = val.iter().map(|&(s, m)| (s as f64, m)).filter(finite).collect();
    let metric_name = metric.replace('_', " ");
    let loss_legend = format!("loss, mean of {window}");
    let upper = Panel {
        xmax,
        y: (lmin, lmax),
        y_desc: "loss",
        x_desc: None,
        faint: &raw,
        line: &smoothed,
        markers: false,
        colour: LOSS,
        legend: &loss_legend,
    };
    let lower = Panel {
        xmax,
        y: (vmin, vmax),
        y_desc: &metric_name,
        x_desc: Some(x_label),
        faint: &[],
        line: &points,
        markers: true,
        colour: METRIC,
        legend: &metric_name,
    };
    register_fonts();
    let mut buf = vec![255u8; (W * H * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (W, H)).into_drawing_area();
        let (top, bottom) = root.split_vertically(UPPER_H);
        let drawn = draw_panel(&top, &upper).and_then(|()| draw_panel(&bottom, &lower)).and_then(|()| root.present());
        drawn.map_err(|e| PretrainError::Plot { path: png.to_path_buf(), reason: e.to_string() })?;
    }
    let img = RgbImage::from_raw(W, H, buf)
        .ok_or_else(|| PretrainError::Plot { path: png.to_path_buf(), reason: "picture buffer size".into() })?;
    save_png(&img, png)?;
    let bytes =
        serde_json::to_vec_pretty(&data).map_err(|source| PretrainError::Json { path: json.to_path_buf(), source })?;
    cogmap_fs::write_atomic(json, &bytes).map_err(|source| PretrainError::Io { path: json.to_path_buf(), source })?;
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trainer::ValPoint;

    #[test]
    fn smoothing_averages_the_window() {
        let s = smooth(&[1.0, 3.0, 5.0, 7.0], 2);
        assert_eq!(s, vec![(1, 1.0), (2, 2.0), (3, 4.0), (4, 6.0)]);
    }

    fn history() -> History {
        History {
            loss: (0..300).map(|i| 1.0 / (1.0 + i as f32 / 30.0)).collect(),
            val: (1..=3)
                .map(|k| ValPoint { step: k * 100, metrics: [("m".to_string(), 0.2 * k as f64)].into() })
                .collect(),
        }
    }

    /// Dark (text or axis) pixels in rows `rows` of the picture.
    fn dark(img: &RgbImage, rows: std::ops::Range<u32>) -> usize {
        rows.flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c < 140))
            .count()
    }

    #[test]
    fn writes_a_png_with_both_series_and_the_axis_name() {
        let dir = tempfile::tempdir().unwrap();
        let (png, json) = (dir.path().join("c.png"), dir.path().join("c.json"));
        let data = write_curve(&history(), "m", "optimizer step", &png, &json).unwrap();
        assert_eq!(data.val.len(), 3);
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (W, H));
        let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        assert!(count(LOSS) > 100 && count(METRIC) > 100, "{} {}", count(LOSS), count(METRIC));
        assert!(count(LOSS_RAW) > 20, "the raw loss is drawn faintly");
        // the x axis's name is text in the bottom strip, and a longer name covers more of it
        let strip = H - 30..H;
        let short = dark(&img, strip.clone());
        assert!(short > 50, "{short}");
        let (png2, json2) = (dir.path().join("d.png"), dir.path().join("d.json"));
        write_curve(&history(), "m", "optimizer step, counted in thousands of frames", &png2, &json2).unwrap();
        let long = dark(&image::open(&png2).unwrap().to_rgb8(), strip);
        assert!(long > short + 50, "{long} vs {short}");
        let back: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        assert_eq!(back["metric"], "m");
        assert_eq!(back["val"].as_array().unwrap().len(), 3);
    }

    #[test]
    fn an_empty_history_still_draws() {
        let dir = tempfile::tempdir().unwrap();
        let (png, json) = (dir.path().join("e.png"), dir.path().join("e.json"));
        let data = write_curve(&History::default(), "m", "step", &png, &json).unwrap();
        assert!(data.loss.is_empty() && data.val.is_empty());
        assert_eq!(image::open(&png).unwrap().to_rgb8().dimensions(), (W, H));
    }
}
