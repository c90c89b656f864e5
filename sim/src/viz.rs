//! Pictures people look at: the whole house from above with the agent and its shortest path, and
//! false-colour versions of depth, segmentation and the top-down maps.

use image::{Rgb, RgbImage};

use crate::category::{CLASS_DOOR, CLASS_FLOOR, CLASS_NONE, CLASS_WALL, Category, class_color, num_classes};
use crate::house::House;
use crate::nav::{CELL, State};
use crate::scene::Scene;

/// Pixels per metre of the whole-house picture.
pub const HOUSE_PX_PER_M: f32 = 40.0;

fn lighten(c: [u8; 3], k: f32) -> [u8; 3] {
    let l = |v: u8| (f32::from(v) + (255.0 - f32::from(v)) * k) as u8;
    [l(c[0]), l(c[1]), l(c[2])]
}

/// A top-down picture of a house drawn on a floor plan at `HOUSE_PX_PER_M`.
pub struct HouseMap {
    /// The picture; north (+y) is up.
    pub image: RgbImage,
    margin: f32,
    depth: f32,
}

impl HouseMap {
    /// Draws rooms (their floor colour, lightened), objects (category colours, taller ones darker
    /// outlines), doors and walls.
    pub fn new(house: &House, scene: &Scene) -> HouseMap {
        let margin = 0.5;
        let w = ((house.width + 2.0 * margin) * HOUSE_PX_PER_M).ceil() as u32;
        let h = ((house.depth + 2.0 * margin) * HOUSE_PX_PER_M).ceil() as u32;
        let mut map = HouseMap { image: RgbImage::from_pixel(w, h, Rgb([250, 250, 250])), margin, depth: house.depth };
        for r in &house.rooms {
            map.fill_rect(r.min, r.max, lighten(r.floor.color, 0.55));
        }
        // lowest first, so that tall parts are drawn over flat ones
        let mut order: Vec<usize> = (0..scene.boxes.len()).collect();
        order.sort_by(|&a, &b| scene.boxes[a].max[2].total_cmp(&scene.boxes[b].max[2]).then(a.cmp(&b)));
        for i in order {
            let b = &scene.boxes[i];
            let color = match b.class {
                CLASS_WALL => [60, 60, 64],
                CLASS_DOOR => [220, 140, 40],
                c => class_color(c),
            };
            map.fill_rect([b.min[0], b.min[1]], [b.max[0], b.max[1]], color);
            if b.class != CLASS_WALL {
                map.outline_rect([b.min[0], b.min[1]], [b.max[0], b.max[1]], [40, 40, 40]);
            }
        }
        map
    }

    fn to_px(&self, p: [f32; 2]) -> (f32, f32) {
        ((p[0] + self.margin) * HOUSE_PX_PER_M, (self.depth + self.margin - p[1]) * HOUSE_PX_PER_M)
    }

    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.image.width() && (y as u32) < self.image.height() {
            self.image.put_pixel(x as u32, y as u32, Rgb(c));
        }
    }

    /// Fills a floor-plan rectangle.
    pub fn fill_rect(&mut self, min: [f32; 2], max: [f32; 2], c: [u8; 3]) {
        let (x0, y1) = self.to_px(min);
        let (x1, y0) = self.to_px(max);
        for y in y0.round() as i64..y1.round() as i64 {
            for x in x0.round() as i64..x1.round() as i64 {
                self.put(x, y, c);
            }
        }
    }

    /// Outlines a floor-plan rectangle.
    pub fn outline_rect(&mut self, min: [f32; 2], max: [f32; 2], c: [u8; 3]) {
        let (x0, y1) = self.to_px(min);
        let (x1, y0) = self.to_px(max);
        let (x0, x1, y0, y1) = (x0.round() as i64, x1.round() as i64 - 1, y0.round() as i64, y1.round() as i64 - 1);
        for x in x0..=x1 {
            self.put(x, y0, c);
            self.put(x, y1, c);
        }
        for y in y0..=y1 {
            self.put(x0, y, c);
            self.put(x1, y, c);
        }
    }

    /// Draws a line segment between floor-plan points.
    pub fn line(&mut self, a: [f32; 2], b: [f32; 2], c: [u8; 3], width: i64) {
        let (ax, ay) = self.to_px(a);
        let (bx, by) = self.to_px(b);
        let n = ((bx - ax).abs().max((by - ay).abs()).ceil() as i64).max(1);
        for k in 0..=n {
            let t = k as f32 / n as f32;
            let (x, y) = ((ax + (bx - ax) * t).round() as i64, (ay + (by - ay) * t).round() as i64);
            for dy in -(width / 2)..=(width / 2) {
                for dx in -(width / 2)..=(width / 2) {
                    self.put(x + dx, y + dy, c);
                }
            }
        }
    }

    /// Draws a filled disc.
    pub fn disc(&mut self, p: [f32; 2], radius: f32, c: [u8; 3]) {
        let (cx, cy) = self.to_px(p);
        let r = radius * HOUSE_PX_PER_M;
        let ri = r.ceil() as i64;
        for dy in -ri..=ri {
            for dx in -ri..=ri {
                if ((dx * dx + dy * dy) as f32) <= r * r {
                    self.put(cx.round() as i64 + dx, cy.round() as i64 + dy, c);
                }
            }
        }
    }

    /// Draws the agent: a disc with a tick along its heading.
    pub fn agent(&mut self, s: State, c: [u8; 3]) {
        let p = s.position();
        let (sin, cos) = s.yaw().sin_cos();
        self.disc(p, 0.16, c);
        self.line(p, [p[0] + 0.32 * cos, p[1] + 0.32 * sin], [0, 0, 0], 3);
    }

    /// Draws a path of states as a polyline through cell centres.
    pub fn path(&mut self, states: &[State], c: [u8; 3]) {
        for w in states.windows(2) {
            self.line(w[0].position(), w[1].position(), c, 3);
        }
    }

    /// Marks the goal states with small squares.
    pub fn goals(&mut self, goals: &[State], c: [u8; 3]) {
        for g in goals {
            let p = g.position();
            let h = CELL * 0.3;
            self.fill_rect([p[0] - h, p[1] - h], [p[0] + h, p[1] + h], c);
        }
    }

    /// Outlines every object of a category thickly (the search target).
    pub fn highlight(&mut self, house: &House, target: Category, c: [u8; 3]) {
        for o in house.objects.iter().filter(|o| o.category == target) {
            let [fx, fy] = o.footprint();
            for k in 0..3 {
                let d = 0.03 + k as f32 * 0.025;
                self.outline_rect(
                    [o.position[0] - fx / 2.0 - d, o.position[1] - fy / 2.0 - d],
                    [o.position[0] + fx / 2.0 + d, o.position[1] + fy / 2.0 + d],
                    c,
                );
            }
        }
    }
}

/// An RGB image from raw bytes.
pub fn rgb_image(width: usize, height: usize, rgb: &[u8]) -> RgbImage {
    RgbImage::from_fn(width as u32, height as u32, |x, y| {
        let o = (y as usize * width + x as usize) * 3;
        Rgb([rgb[o], rgb[o + 1], rgb[o + 2]])
    })
}

/// Segmentation in class colours.
pub fn semantic_image(width: usize, height: usize, classes: &[u8]) -> RgbImage {
    RgbImage::from_fn(width as u32, height as u32, |x, y| Rgb(class_color(classes[y as usize * width + x as usize])))
}

/// Depth as grey levels: near is bright, `max_depth` and beyond is black.
pub fn depth_image(width: usize, height: usize, depth: &[f32], max_depth: f32) -> RgbImage {
    RgbImage::from_fn(width as u32, height as u32, |x, y| {
        let d = depth[y as usize * width + x as usize];
        let v = (255.0 * (1.0 - (d / max_depth).clamp(0.0, 1.0))) as u8;
        Rgb([v, v, v])
    })
}

/// A binary mask (0 or 1 per pixel) in white on black.
pub fn mask_image(width: usize, height: usize, mask: &[u8]) -> RgbImage {
    RgbImage::from_fn(width as u32, height as u32, |x, y| {
        let v = if mask[y as usize * width + x as usize] != 0 { 255 } else { 0 };
        Rgb([v, v, v])
    })
}

/// A free-space map: free white, occupied black, the agent's cell red.
pub fn free_space_image(cells: usize, map: &[u8]) -> RgbImage {
    RgbImage::from_fn(cells as u32, cells as u32, |x, y| {
        if x as usize == cells / 2 && y as usize == cells / 2 {
            return Rgb([220, 30, 30]);
        }
        if map[y as usize * cells + x as usize] != 0 { Rgb([0, 0, 0]) } else { Rgb([255, 255, 255]) }
    })
}

/// A semantic map drawn with the colour of the most specific class in each cell: an object over
/// a door over a wall over the floor; empty cells black.
pub fn semantic_map_image(cells: usize, map: &[u8]) -> RgbImage {
    let k = num_classes();
    RgbImage::from_fn(cells as u32, cells as u32, |x, y| {
        let v = &map[(y as usize * cells + x as usize) * k..][..k];
        let pick = (usize::from(CLASS_DOOR) + 1..k)
            .rev()
            .find(|&c| v[c] != 0)
            .or_else(|| [CLASS_DOOR, CLASS_WALL, CLASS_FLOOR].into_iter().map(usize::from).find(|&c| v[c] != 0))
            .map_or(CLASS_NONE, |c| c as u8);
        Rgb(class_color(pick))
    })
}

/// Scales an image up by an integer factor (nearest neighbour), so that 64 px views are visible.
pub fn upscale(img: &RgbImage, k: u32) -> RgbImage {
    RgbImage::from_fn(img.width() * k, img.height() * k, |x, y| *img.get_pixel(x / k, y / k))
}
