//! A house compiled for rendering and navigation: every solid as an axis-aligned box with its
//! class and appearance, a fine room-lookup grid for floors and wall faces, and a coarse grid that
//! buckets boxes for ray traversal.

use crate::category::{CLASS_DOOR, CLASS_WALL, ClassId};
use crate::house::{House, Material, Pattern};

/// Marks a box that belongs to no object (walls, lintels, door parts).
pub const NO_OBJECT: u32 = u32::MAX;
/// Room-grid value outside every room.
pub const NO_ROOM: u8 = u8::MAX;

/// One solid axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SceneBox {
    /// Lower corner (x, y, z) in metres.
    pub min: [f32; 3],
    /// Upper corner.
    pub max: [f32; 3],
    /// Semantic class of every pixel of the box.
    pub class: ClassId,
    /// The object the box belongs to, or `NO_OBJECT`.
    pub object: u32,
    /// Surface appearance; walls take the material of the room their face looks into instead.
    pub material: Material,
    /// Whether the faces take the material of the room on their side (walls).
    pub room_faced: bool,
}

impl SceneBox {
    /// Whether the box reaches from the floor to the ceiling (opaque for every row of a column).
    pub fn full_height(&self, wall_height: f32) -> bool {
        self.min[2] <= 1e-4 && self.max[2] >= wall_height - 1e-4
    }
}

/// Cell size of the room-lookup grid.
pub const ROOM_CELL: f32 = 0.05;
/// Cell size of the ray-traversal grid.
pub const ACCEL_CELL: f32 = 0.5;

/// The compiled scene.
#[derive(Clone, Debug)]
pub struct Scene {
    /// Footprint width (x).
    pub width: f32,
    /// Footprint depth (y).
    pub depth: f32,
    /// Ceiling height.
    pub wall_height: f32,
    /// Every solid.
    pub boxes: Vec<SceneBox>,
    /// Floor material of each room.
    pub floors: Vec<Material>,
    /// Wall material of each room.
    pub walls: Vec<Material>,
    /// Ceiling material (shared).
    pub ceiling: Material,
    /// Room index per `ROOM_CELL` cell (row-major, y rows), `NO_ROOM` outside.
    pub room_grid: Vec<u8>,
    /// Room-grid columns.
    pub room_nx: usize,
    /// Room-grid rows.
    pub room_ny: usize,
    /// Ray-traversal grid columns.
    pub accel_nx: usize,
    /// Ray-traversal grid rows.
    pub accel_ny: usize,
    /// Start of each accel cell's box list in `accel_items` (length `accel_nx * accel_ny + 1`).
    pub accel_start: Vec<u32>,
    /// Box indices, bucketed by accel cell.
    pub accel_items: Vec<u32>,
}

fn wall_material_default() -> Material {
    Material { color: [200, 200, 195], pattern: Pattern::Plain, scale: 0.3 }
}

impl Scene {
    /// Compiles a (validated) house.
    pub fn new(house: &House) -> Scene {
        let mut boxes = Vec::new();
        let wh = house.wall_height;
        let plain = wall_material_default();
        // Walls, split around door openings; a lintel over each opening and a frame at its sides.
        for w in &house.walls {
            let horizontal = (w.a[1] - w.b[1]).abs() < 1e-3;
            let (lo, hi) = if horizontal {
                (w.a[0].min(w.b[0]), w.a[0].max(w.b[0]))
            } else {
                (w.a[1].min(w.b[1]), w.a[1].max(w.b[1]))
            };
            let line = if horizontal { w.a[1] } else { w.a[0] };
            let t = w.thickness / 2.0;
            // extend by half the thickness so that corners close
            let (lo, hi) = (lo - t, hi + t);
            let mut openings: Vec<(f32, f32, f32)> = house
                .doors
                .iter()
                .filter(|d| {
                    let (along, across) =
                        if horizontal { (d.center[0], d.center[1]) } else { (d.center[1], d.center[0]) };
                    (across - line).abs() <= t + 1e-3 && along >= lo && along <= hi
                })
                .map(|d| {
                    let along = if horizontal { d.center[0] } else { d.center[1] };
                    (along - d.width / 2.0, along + d.width / 2.0, d.height)
                })
                .collect();
            openings.sort_by(|a, b| a.0.total_cmp(&b.0));
            let mk = |a0: f32, a1: f32, z0: f32, z1: f32, pad: f32| -> ([f32; 3], [f32; 3]) {
                if horizontal {
                    ([a0, line - t - pad, z0], [a1, line + t + pad, z1])
                } else {
                    ([line - t - pad, a0, z0], [line + t + pad, a1, z1])
                }
            };
            let mut cursor = lo;
            for &(o0, o1, oh) in &openings {
                if o0 > cursor {
                    let (min, max) = mk(cursor, o0, 0.0, wh, 0.0);
                    boxes.push(SceneBox {
                        min,
                        max,
                        class: CLASS_WALL,
                        object: NO_OBJECT,
                        material: plain,
                        room_faced: true,
                    });
                }
                let (min, max) = mk(o0, o1, oh, wh, 0.0);
                boxes.push(SceneBox {
                    min,
                    max,
                    class: CLASS_WALL,
                    object: NO_OBJECT,
                    material: plain,
                    room_faced: true,
                });
                let frame = Material { color: [150, 110, 70], pattern: Pattern::Plain, scale: 0.3 };
                let jamb = 0.05;
                for (j0, j1) in [(o0, o0 + jamb), (o1 - jamb, o1)] {
                    let (min, max) = mk(j0, j1, 0.0, oh, 0.02);
                    boxes.push(SceneBox {
                        min,
                        max,
                        class: CLASS_DOOR,
                        object: NO_OBJECT,
                        material: frame,
                        room_faced: false,
                    });
                }
                cursor = cursor.max(o1);
            }
            if hi > cursor {
                let (min, max) = mk(cursor, hi, 0.0, wh, 0.0);
                boxes.push(SceneBox {
                    min,
                    max,
                    class: CLASS_WALL,
                    object: NO_OBJECT,
                    material: plain,
                    room_faced: true,
                });
            }
        }
        // An open door leaf against the wall beside each opening, on the side of its first room.
        for d in &house.doors {
            let Some(room) = house.rooms.get(d.rooms[0] as usize) else {
                continue;
            };
            let wall = house.walls.iter().find(|w| {
                let horizontal = (w.a[1] - w.b[1]).abs() < 1e-3;
                let across = if horizontal { (d.center[1] - w.a[1]).abs() } else { (d.center[0] - w.a[0]).abs() };
                across <= w.thickness / 2.0 + 1e-3
            });
            let Some(wall) = wall else { continue };
            let horizontal = (wall.a[1] - wall.b[1]).abs() < 1e-3;
            let t = wall.thickness / 2.0;
            let leaf = Material { color: [185, 140, 95], pattern: Pattern::Stripes, scale: 0.15 };
            let (min, max) = if horizontal {
                let side = if room.min[1] + room.max[1] > 2.0 * d.center[1] { 1.0 } else { -1.0 };
                let y0 = d.center[1] + side * (t + 0.01);
                let y1 = y0 + side * 0.04;
                let x0 = d.center[0] + d.width / 2.0;
                ([x0, y0.min(y1), 0.0], [(x0 + d.width * 0.9).min(room.max[0] - 0.02), y0.max(y1), d.height - 0.05])
            } else {
                let side = if room.min[0] + room.max[0] > 2.0 * d.center[0] { 1.0 } else { -1.0 };
                let x0 = d.center[0] + side * (t + 0.01);
                let x1 = x0 + side * 0.04;
                let y0 = d.center[1] + d.width / 2.0;
                ([x0.min(x1), y0, 0.0], [x0.max(x1), (y0 + d.width * 0.9).min(room.max[1] - 0.02), d.height - 0.05])
            };
            if max[0] > min[0] && max[1] > min[1] {
                boxes.push(SceneBox {
                    min,
                    max,
                    class: CLASS_DOOR,
                    object: NO_OBJECT,
                    material: leaf,
                    room_faced: false,
                });
            }
        }
        for o in &house.objects {
            let material = Material { color: o.color, pattern: o.pattern, scale: 0.12 };
            for (min, max) in o.part_boxes() {
                boxes.push(SceneBox {
                    min,
                    max,
                    class: o.category.class_id(),
                    object: o.id,
                    material,
                    room_faced: false,
                });
            }
        }

        let room_nx = (house.width / ROOM_CELL).ceil().max(1.0) as usize;
        let room_ny = (house.depth / ROOM_CELL).ceil().max(1.0) as usize;
        let mut room_grid = vec![NO_ROOM; room_nx * room_ny];
        for (ri, r) in house.rooms.iter().enumerate().take(usize::from(NO_ROOM)) {
            // include the half wall under the centre line, so floors meet under doors
            let grow = 0.16;
            let x0 = (((r.min[0] - grow) / ROOM_CELL).floor().max(0.0)) as usize;
            let y0 = (((r.min[1] - grow) / ROOM_CELL).floor().max(0.0)) as usize;
            let x1 = (((r.max[0] + grow) / ROOM_CELL).ceil() as usize).min(room_nx);
            let y1 = (((r.max[1] + grow) / ROOM_CELL).ceil() as usize).min(room_ny);
            for gy in y0..y1 {
                for gx in x0..x1 {
                    let cx = (gx as f32 + 0.5) * ROOM_CELL;
                    let cy = (gy as f32 + 0.5) * ROOM_CELL;
                    let inside = cx >= r.min[0] && cx <= r.max[0] && cy >= r.min[1] && cy <= r.max[1];
                    let cell = &mut room_grid[gy * room_nx + gx];
                    if inside || *cell == NO_ROOM {
                        *cell = ri as u8;
                    }
                }
            }
        }

        let accel_nx = (house.width / ACCEL_CELL).ceil().max(1.0) as usize;
        let accel_ny = (house.depth / ACCEL_CELL).ceil().max(1.0) as usize;
        let mut buckets: Vec<Vec<u32>> = vec![Vec::new(); accel_nx * accel_ny];
        for (bi, b) in boxes.iter().enumerate() {
            let x0 = ((b.min[0] / ACCEL_CELL).floor().max(0.0) as usize).min(accel_nx - 1);
            let y0 = ((b.min[1] / ACCEL_CELL).floor().max(0.0) as usize).min(accel_ny - 1);
            let x1 = ((b.max[0] / ACCEL_CELL).floor().max(0.0) as usize).min(accel_nx - 1);
            let y1 = ((b.max[1] / ACCEL_CELL).floor().max(0.0) as usize).min(accel_ny - 1);
            for gy in y0..=y1 {
                for gx in x0..=x1 {
                    buckets[gy * accel_nx + gx].push(bi as u32);
                }
            }
        }
        let mut accel_start = Vec::with_capacity(buckets.len() + 1);
        let mut accel_items = Vec::new();
        for b in &buckets {
            accel_start.push(accel_items.len() as u32);
            accel_items.extend_from_slice(b);
        }
        accel_start.push(accel_items.len() as u32);

        Scene {
            width: house.width,
            depth: house.depth,
            wall_height: wh,
            boxes,
            floors: house.rooms.iter().map(|r| r.floor).collect(),
            walls: house.rooms.iter().map(|r| r.wall).collect(),
            ceiling: Material { color: [236, 234, 228], pattern: Pattern::Plain, scale: 0.5 },
            room_grid,
            room_nx,
            room_ny,
            accel_nx,
            accel_ny,
            accel_start,
            accel_items,
        }
    }

    /// The room index at a floor point, or `NO_ROOM`.
    #[inline]
    pub fn room_index(&self, x: f32, y: f32) -> u8 {
        if x < 0.0 || y < 0.0 {
            return NO_ROOM;
        }
        let gx = (x * (1.0 / ROOM_CELL)) as usize;
        let gy = (y * (1.0 / ROOM_CELL)) as usize;
        if gx >= self.room_nx || gy >= self.room_ny {
            return NO_ROOM;
        }
        self.room_grid[gy * self.room_nx + gx]
    }

    /// The boxes bucketed in one ray-traversal cell.
    #[inline]
    pub fn accel_cell(&self, gx: usize, gy: usize) -> &[u32] {
        let i = gy * self.accel_nx + gx;
        &self.accel_items[self.accel_start[i] as usize..self.accel_start[i + 1] as usize]
    }
}
