//! Pictures: heat maps of the planner's reward and value maps beside the house with the episode's
//! trajectory (thesis Fig. 4.4), and a tiny bitmap font for the numbers on plots (no font files:
//! nothing may be assumed installed or downloaded).

use std::path::Path;

use image::{Rgb, RgbImage};

use crate::error::{PretrainError, Result};

/// 3x5 glyphs (rows top-down, 3 bits each, MSB left) of the digits, the letters (lower case is
/// drawn as upper case) and the punctuation of plot labels.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c.to_ascii_uppercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '.' => [0, 0, 0, 0, 2],
        ',' => [0, 0, 0, 2, 4],
        ':' => [0, 2, 0, 2, 0],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        '=' => [0, 7, 0, 7, 0],
        '_' => [0, 0, 0, 0, 7],
        '/' => [1, 1, 2, 4, 4],
        '%' => [5, 1, 2, 4, 5],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        _ => return None,
    })
}

/// Width in pixels of `text` drawn at `scale`.
pub fn text_width(text: &str, scale: u32) -> u32 {
    text.chars().count() as u32 * 4 * scale
}

/// Draws `text` with its top-left at (x, y); a character without a glyph (a space, say) leaves
/// a gap.
pub fn draw_text(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, color: [u8; 3]) {
    let s = i64::from(scale);
    for (k, c) in text.chars().enumerate() {
        let Some(rows) = glyph(c) else { continue };
        let ox = x + k as i64 * 4 * s;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    fill(img, ox + col * s, y + r as i64 * s, s, s, color);
                }
            }
        }
    }
}

/// Fills a rectangle, clipped to the image.
pub fn fill(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, color: [u8; 3]) {
    for yy in y.max(0)..(y + h).min(i64::from(img.height())) {
        for xx in x.max(0)..(x + w).min(i64::from(img.width())) {
            img.put_pixel(xx as u32, yy as u32, Rgb(color));
        }
    }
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
    cogmap_fs::write_atomic(path, &bytes)
        .map_err(|source| PretrainError::Io { path: path.to_path_buf(), source })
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
    fn text_draws_known_glyphs_only() {
        let mut img = RgbImage::new(40, 10);
        draw_text(&mut img, 0, 0, "1.5", 1, [255, 255, 255]);
        let lit = img.pixels().filter(|p| p.0 == [255, 255, 255]).count();
        assert_eq!(lit, 8 + 1 + 11);
        assert_eq!(text_width("1.5", 2), 24);
    }

    #[test]
    fn every_letter_has_a_glyph_and_lower_case_draws_as_upper() {
        let all: Vec<char> = ('A'..='Z').chain('0'..='9').chain(".,:-+=_/%()".chars()).collect();
        let mut seen = std::collections::HashSet::new();
        for &c in &all {
            let g = glyph(c).unwrap_or_else(|| panic!("no glyph for {c:?}"));
            assert!(seen.insert(g), "{c:?} looks like another glyph");
            assert_eq!(glyph(c.to_ascii_lowercase()), Some(g));
        }
        assert_eq!(glyph(' '), None);
    }
}
