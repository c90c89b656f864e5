//! Pictures: heat maps of the planner's reward and value maps beside the house with the episode's
//! trajectory (thesis Fig. 4.4), PNG output, and the font of the plots (DejaVu Sans, embedded:
//! nothing may be assumed installed or downloaded).

use std::path::Path;
use std::sync::Once;

use image::{Rgb, RgbImage};

use crate::error::{PretrainError, Result};

/// The font family the plots ask `plotters` for.
pub const FONT: &str = "sans-serif";

/// DejaVu Sans (Bitstream Vera licence, see `fonts/LICENSE`).
const DEJAVU_SANS: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

/// Registers the embedded font with `plotters` as [`FONT`] (once per process; later calls do
/// nothing). The font is part of the build, so it always parses; a test checks that.
pub fn register_fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font(FONT, plotters::style::FontStyle::Normal, DEJAVU_SANS).is_err() {
            tracing::warn!("the embedded plot font does not parse");
        }
    });
}

/// Pastes `src` into `dst` with its top-left at (x, y), clipped.
pub fn paste(dst: &mut RgbImage, src: &RgbImage, x: u32, y: u32) {
    for (sx, sy, p) in src.enumerate_pixels() {
        let (dx, dy) = (x + sx, y + sy);
        if dx < dst.width() && dy < dst.height() {
            dst.put_pixel(dx, dy, *p);
        }
    }
}

/// A diverging heat map of a row-major `side` x `side` map, each cell `zoom` pixels: negative
/// values blue, zero white, positive red, scaled by the largest magnitude (so that every map uses
/// its full range; the scale goes to the side JSON).
pub fn heat_map(values: &[f32], side: usize, zoom: u32) -> RgbImage {
    let peak = values.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
    RgbImage::from_fn(side as u32 * zoom, side as u32 * zoom, |x, y| {
        let v = values[(y / zoom) as usize * side + (x / zoom) as usize] / peak;
        let k = v.abs().clamp(0.0, 1.0);
        let fade = (255.0 * (1.0 - k)) as u8;
        if v >= 0.0 { Rgb([255, fade, fade]) } else { Rgb([fade, fade, 255]) }
    })
}

/// Encodes and writes a PNG atomically.
pub fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|source| PretrainError::Image { path: path.to_path_buf(), source })?;
    cogmap_fs::write_atomic(path, &bytes).map_err(|source| PretrainError::Io { path: path.to_path_buf(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heat_map_colours_sign_and_magnitude() {
        let img = heat_map(&[1.0, -0.5, 0.0, 0.25], 2, 1);
        assert_eq!(img.get_pixel(0, 0).0, [255, 0, 0]);
        assert_eq!(img.get_pixel(1, 0).0[2], 255);
        assert!(img.get_pixel(1, 0).0[0] > 100 && img.get_pixel(1, 0).0[0] < 150);
        assert_eq!(img.get_pixel(0, 1).0, [255, 255, 255]);
    }

    #[test]
    fn the_embedded_font_parses() {
        assert!(plotters::style::register_font(FONT, plotters::style::FontStyle::Normal, DEJAVU_SANS).is_ok());
    }
}
