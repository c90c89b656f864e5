//! The learning-curve picture: the training loss (smoothed; the raw loss faint) in the upper panel
//! and the validation metric in the lower one, against the step, with numbered axes, a legend
//! and the x axis's name. The numbers behind the picture go to a JSON file beside it.

use std::path::Path;

use image::{Rgb, RgbImage};
use serde::Serialize;

use crate::draw::{draw_text, fill, save_png, text_width};
use crate::error::{PretrainError, Result};
use crate::trainer::History;

const W: u32 = 900;
const PANEL_H: u32 = 280;
const LEFT: u32 = 70;
const RIGHT: u32 = 20;
const TOP: u32 = 20;
const GAP: u32 = 40;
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

/// A "nice" tick step for a range (1, 2 or 5 times a power of ten, about 5 ticks).
fn tick_step(span: f64) -> f64 {
    let raw = (span / 5.0).max(1e-12);
    let p = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * p).find(|&s| s >= raw).unwrap_or(10.0 * p)
}

fn label(v: f64, step: f64) -> String {
    if step >= 1.0 {
        format!("{}", v.round() as i64)
    } else {
        let decimals = (-step.log10().floor()) as usize;
        format!("{v:.decimals$}")
    }
}

struct Panel {
    y0: u32,
    xmax: f64,
    ymin: f64,
    ymax: f64,
}

impl Panel {
    fn px(&self, x: f64, y: f64) -> (i64, i64) {
        let pw = f64::from(W - LEFT - RIGHT);
        let ph = f64::from(PANEL_H);
        let fx = f64::from(LEFT) + pw * (x / self.xmax.max(1e-12));
        let fy = f64::from(self.y0) + ph * (1.0 - (y - self.ymin) / (self.ymax - self.ymin).max(1e-12));
        (fx.round() as i64, fy.round() as i64)
    }

    fn frame(&self, img: &mut RgbImage) {
        let ys = tick_step(self.ymax - self.ymin);
        let mut v = (self.ymin / ys).ceil() * ys;
        while v <= self.ymax + 1e-9 {
            let (_, y) = self.px(0.0, v);
            fill(img, i64::from(LEFT), y, i64::from(W - LEFT - RIGHT), 1, GRID);
            let t = label(v, ys);
            draw_text(img, i64::from(LEFT) - 6 - i64::from(text_width(&t, 2)), y - 5, &t, 2, AXIS);
            v += ys;
        }
        let xs = tick_step(self.xmax);
        let mut v = 0.0;
        while v <= self.xmax + 1e-9 {
            let (x, _) = self.px(v, self.ymin);
            fill(img, x, i64::from(self.y0), 1, i64::from(PANEL_H), GRID);
            let t = label(v, xs);
            let tw = i64::from(text_width(&t, 2));
            draw_text(img, x - tw / 2, i64::from(self.y0 + PANEL_H) + 6, &t, 2, AXIS);
            v += xs;
        }
        fill(img, i64::from(LEFT), i64::from(self.y0), 1, i64::from(PANEL_H) + 1, AXIS);
        fill(img, i64::from(LEFT), i64::from(self.y0 + PANEL_H), i64::from(W - LEFT - RIGHT), 1, AXIS);
    }

    fn polyline(&self, img: &mut RgbImage, points: &[(f64, f64)], color: [u8; 3], width: i64) {
        for w in points.windows(2) {
            let (a, b) = (self.px(w[0].0, w[0].1), self.px(w[1].0, w[1].1));
            let n = (b.0 - a.0).abs().max((b.1 - a.1).abs()).max(1);
            for k in 0..=n {
                let x = a.0 + (b.0 - a.0) * k / n;
                let y = a.1 + (b.1 - a.1) * k / n;
                fill(img, x - width / 2, y - width / 2, width, width, color);
            }
        }
        if points.len() == 1 {
            let p = self.px(points[0].0, points[0].1);
            fill(img, p.0 - 2, p.1 - 2, 5, 5, color);
        }
    }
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
    let h = TOP + 2 * PANEL_H + GAP + 50;
    let mut img = RgbImage::from_pixel(W, h, Rgb([255, 255, 255]));
    let xmax = n.max(val.last().map_or(1, |v| v.0 as usize)).max(1) as f64;
    // upper panel: the smoothed loss's range and 0 (the raw loss is clipped to it; an A3C loss
    // goes negative)
    let lmax = loss.iter().map(|p| p.1).fold(0f64, f64::max).max(1e-6) * 1.05;
    let lmin = loss.iter().map(|p| p.1).fold(0f64, f64::min) * 1.05;
    let top = Panel { y0: TOP, xmax, ymin: lmin, ymax: lmax };
    top.frame(&mut img);
    let every = n.div_ceil(2000).max(1);
    let raw: Vec<(f64, f64)> = history
        .loss
        .iter()
        .enumerate()
        .filter(|(i, _)| i % every == 0)
        .map(|(i, &l)| ((i + 1) as f64, f64::from(l).clamp(lmin, lmax)))
        .collect();
    for &(x, y) in &raw {
        let p = top.px(x, y);
        fill(&mut img, p.0, p.1, 1, 1, LOSS_RAW);
    }
    let pts: Vec<(f64, f64)> = loss.iter().map(|&(s, l)| (s as f64, l)).collect();
    top.polyline(&mut img, &pts, LOSS, 2);
    // lower panel: the metric on [min(0, ..), 1]
    let vmin = val.iter().map(|p| p.1).fold(0f64, f64::min);
    let vmax = val.iter().map(|p| p.1).fold(1f64, f64::max);
    let bottom = Panel { y0: TOP + PANEL_H + GAP, xmax, ymin: vmin, ymax: vmax };
    bottom.frame(&mut img);
    let pts: Vec<(f64, f64)> = val.iter().map(|&(s, m)| (s as f64, m)).collect();
    bottom.polyline(&mut img, &pts, METRIC, 2);
    for &(x, y) in &pts {
        let p = bottom.px(x, y);
        fill(&mut img, p.0 - 2, p.1 - 2, 5, 5, METRIC);
    }
    // legend: loss (top panel), metric (bottom panel), right-aligned; the x axis's name below
    let legend = |img: &mut RgbImage, y0: u32, text: &str, color: [u8; 3]| {
        let right = i64::from(W - RIGHT - 8);
        let tw = i64::from(text_width(text, 2));
        fill(img, right - tw - 28, i64::from(y0 + 8), 20, 8, color);
        draw_text(img, right - tw, i64::from(y0 + 7), text, 2, AXIS);
    };
    legend(&mut img, TOP, &format!("loss, mean of {window}"), LOSS);
    legend(&mut img, TOP + PANEL_H + GAP, &metric.replace('_', " "), METRIC);
    let tw = i64::from(text_width(x_label, 2));
    let mid = i64::from(LEFT + (W - LEFT - RIGHT) / 2);
    draw_text(&mut img, mid - tw / 2, i64::from(TOP + 2 * PANEL_H + GAP + 30), x_label, 2, AXIS);
    save_png(&img, png)?;
    let bytes =
        serde_json::to_vec_pretty(&data).map_err(|source| PretrainError::Json { path: json.to_path_buf(), source })?;
    cogmap_fs::write_atomic(json, &bytes)
        .map_err(|source| PretrainError::Io { path: json.to_path_buf(), source })?;
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trainer::ValPoint;

    #[test]
    fn ticks_are_nice() {
        assert_eq!(tick_step(1.0), 0.2);
        assert_eq!(tick_step(1000.0), 200.0);
        assert_eq!(tick_step(0.7), 0.2);
        assert_eq!(label(0.4, 0.2), "0.4");
        assert_eq!(label(400.0, 200.0), "400");
    }

    #[test]
    fn smoothing_averages_the_window() {
        let s = smooth(&[1.0, 3.0, 5.0, 7.0], 2);
        assert_eq!(s, vec![(1, 1.0), (2, 2.0), (3, 4.0), (4, 6.0)]);
    }

    #[test]
    fn writes_a_png_with_both_series() {
        let dir = tempfile::tempdir().unwrap();
        let history = History {
            loss: (0..300).map(|i| 1.0 / (1.0 + i as f32 / 30.0)).collect(),
            val: (1..=3)
                .map(|k| ValPoint { step: k * 100, metrics: [("m".to_string(), 0.2 * k as f64)].into() })
                .collect(),
        };
        let (png, json) = (dir.path().join("c.png"), dir.path().join("c.json"));
        let data = write_curve(&history, "m", "step", &png, &json).unwrap();
        assert_eq!(data.val.len(), 3);
        let img = image::open(&png).unwrap().to_rgb8();
        let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
        assert!(count(LOSS) > 100 && count(METRIC) > 100);
        // the x axis's name is written, in the axis colour below the lower panel's tick labels
        let below = (TOP + 2 * PANEL_H + GAP + 30..img.height())
            .flat_map(|y| (0..W).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0 == AXIS)
            .count();
        assert!(below > 20, "{below}");
        assert!(json.exists());
    }
}
