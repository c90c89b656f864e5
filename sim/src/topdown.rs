//! Egocentric top-down ground truth for the mapper (free space) and the planner (semantic maps at
//! the 3 scales of chapter 4), as a camera 2.5 m above the agent looking straight down would see it.
//!
//! Maps are agent-centred and heading-aligned: row 0 is the far edge ahead of the agent, the last
//! row behind it; column 0 is its left. Each cell is sampled at its centre (free space) or at 2x2
//! points inside it (semantics, so that thin parts are not missed at coarse scales).

use crate::category::{CLASS_FLOOR, CLASS_WALL, num_classes};
use crate::render::Pose;
use crate::scene::{ACCEL_CELL, NO_ROOM, Scene};

/// The 3 semantic-map scales of chapter 4: squares of 4 m, 2 m and 1 m.
pub const SEMANTIC_SCALES: [f32; 3] = [4.0, 2.0, 1.0];
/// Height of the top-down camera above the floor: everything below it is seen.
pub const VIEW_HEIGHT: f32 = 2.5;
/// Boxes lower than this (rugs) do not occupy the free-space map.
pub const FLAT_HEIGHT: f32 = 0.05;

/// Extent and resolution of an egocentric map.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapSpec {
    /// Side of the square in metres, centred on the agent.
    pub extent: f32,
    /// Cells per side.
    pub cells: usize,
}

impl MapSpec {
    /// Checks the spec: a positive extent up to 50 m and 1 to 1024 cells a side.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.extent > 0.0 && self.extent <= 50.0) {
            return Err(format!("map extent {} m must be in (0, 50]", self.extent));
        }
        if self.cells == 0 || self.cells > 1024 {
            return Err(format!("map size {} cells must be 1..1024", self.cells));
        }
        Ok(())
    }

    /// The world point of a sub-cell sample: `(fi, fj)` in cell units from the map's top-left;
    /// `axes` is `pose.axes()`, computed once per map.
    #[inline]
    fn world(&self, pose: &Pose, axes: ([f32; 2], [f32; 2]), fi: f32, fj: f32) -> [f32; 2] {
        let (fwd, right) = axes;
        let cs = self.extent / self.cells as f32;
        let half = self.cells as f32 / 2.0;
        let ahead = (half - fi) * cs;
        let side = (fj - half) * cs;
        [pose.x + ahead * fwd[0] + side * right[0], pose.y + ahead * fwd[1] + side * right[1]]
    }
}

/// Calls `f(box index)` for every box whose footprint contains the point.
#[inline]
fn boxes_at(scene: &Scene, p: [f32; 2], mut f: impl FnMut(usize)) {
    // boxes overhanging the footprint (outer walls) are bucketed in the edge cells
    let margin = 1.0;
    if p[0] < -margin || p[1] < -margin || p[0] > scene.width + margin || p[1] > scene.depth + margin {
        return;
    }
    let gx = ((p[0].max(0.0) / ACCEL_CELL) as usize).min(scene.accel_nx - 1);
    let gy = ((p[1].max(0.0) / ACCEL_CELL) as usize).min(scene.accel_ny - 1);
    for &bi in scene.accel_cell(gx, gy) {
        let b = &scene.boxes[bi as usize];
        if p[0] >= b.min[0] && p[0] <= b.max[0] && p[1] >= b.min[1] && p[1] <= b.max[1] {
            f(bi as usize);
        }
    }
}

/// The free-space map: `cells * cells` bytes, 1 occupied, 0 free. A cell is occupied when its
/// centre lies outside every room or under any wall or object that rises above rug height.
pub fn free_space_map(scene: &Scene, pose: Pose, spec: MapSpec, out: &mut [u8]) {
    let n = spec.cells;
    let axes = pose.axes();
    for i in 0..n {
        for j in 0..n {
            let p = spec.world(&pose, axes, i as f32 + 0.5, j as f32 + 0.5);
            let mut occupied = scene.room_index(p[0], p[1]) == NO_ROOM;
            if !occupied {
                boxes_at(scene, p, |bi| {
                    let b = &scene.boxes[bi];
                    occupied |= b.max[2] > FLAT_HEIGHT && b.min[2] < VIEW_HEIGHT;
                });
            }
            if let Some(cell) = out.get_mut(i * n + j) {
                *cell = u8::from(occupied);
            }
        }
    }
}

/// The semantic map: `cells * cells * num_classes()` bytes (cell-major: the class vector of cell
/// (i, j) starts at `(i * cells + j) * num_classes()`), a multi-hot vector of the classes seen in
/// the cell from above: floor where the floor shows, walls, doors and every object category.
pub fn semantic_map(scene: &Scene, pose: Pose, spec: MapSpec, out: &mut [u8]) {
    let n = spec.cells;
    let k = num_classes();
    let len = (n * n * k).min(out.len());
    out[..len].fill(0);
    let axes = pose.axes();
    for i in 0..n {
        for j in 0..n {
            let base = (i * n + j) * k;
            let Some(cell) = out.get_mut(base..base + k) else { continue };
            for (si, sj) in [(0.25, 0.25), (0.25, 0.75), (0.75, 0.25), (0.75, 0.75)] {
                let p = spec.world(&pose, axes, i as f32 + si, j as f32 + sj);
                let mut floor_seen = scene.room_index(p[0], p[1]) != NO_ROOM;
                boxes_at(scene, p, |bi| {
                    let b = &scene.boxes[bi];
                    if b.min[2] < VIEW_HEIGHT {
                        cell[usize::from(b.class)] = 1;
                        floor_seen &= b.max[2] <= FLAT_HEIGHT && b.class != CLASS_WALL;
                    }
                });
                if floor_seen {
                    cell[usize::from(CLASS_FLOOR)] = 1;
                }
            }
        }
    }
}

/// The 3 semantic maps of chapter 4 (`SEMANTIC_SCALES`), each `cells` a side, concatenated.
pub fn semantic_pyramid(scene: &Scene, pose: Pose, cells: usize, out: &mut [u8]) {
    semantic_pyramid_at(scene, pose, cells, &SEMANTIC_SCALES, out);
}

/// Semantic maps of any sides `extents` (metres, one map each), each `cells` a side,
/// concatenated: a planner that sees farther than chapter 4's 4 m.
pub fn semantic_pyramid_at(scene: &Scene, pose: Pose, cells: usize, extents: &[f32], out: &mut [u8]) {
    let one = cells * cells * num_classes();
    for (s, extent) in extents.iter().enumerate() {
        if let Some(part) = out.get_mut(s * one..(s + 1) * one) {
            semantic_map(scene, pose, MapSpec { extent: *extent, cells }, part);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::category::{CLASS_WALL, Category};
    use crate::house::{House, Material, Object, Pattern, Room, RoomType, Wall};

    fn house() -> House {
        let m = Material { color: [150, 150, 150], pattern: Pattern::Plain, scale: 0.3 };
        House {
            version: 1,
            seed: None,
            width: 6.0,
            depth: 4.0,
            wall_height: 2.5,
            rooms: vec![Room { id: 0, kind: RoomType::Office, min: [0.0, 0.0], max: [6.0, 4.0], floor: m, wall: m }],
            walls: vec![
                Wall { a: [0.0, 0.0], b: [6.0, 0.0], thickness: 0.1 },
                Wall { a: [6.0, 0.0], b: [6.0, 4.0], thickness: 0.1 },
                Wall { a: [6.0, 4.0], b: [0.0, 4.0], thickness: 0.1 },
                Wall { a: [0.0, 4.0], b: [0.0, 0.0], thickness: 0.1 },
            ],
            doors: vec![],
            objects: vec![Object {
                id: 0,
                category: Category::Wardrobe,
                position: [4.0, 2.0],
                elevation: 0.0,
                rotation: 0,
                size: [0.8, 0.8, 2.0],
                color: [10, 20, 30],
                pattern: Pattern::Plain,
                room: 0,
            }],
        }
    }

    #[test]
    fn free_space_is_egocentric_and_heading_aligned() {
        let scene = Scene::new(&house());
        let spec = MapSpec { extent: 3.2, cells: 32 };
        let mut map = vec![0; 32 * 32];
        // at (3, 2) facing +x, the wardrobe (x 3.6..4.4) is ahead: rows above the centre
        free_space_map(&scene, Pose { x: 3.0, y: 2.0, yaw: 0.0 }, spec, &mut map);
        let at = |i: usize, j: usize| map[i * 32 + j];
        assert_eq!(at(16, 16), 0, "the agent's own cell is free");
        assert_eq!(at(16 - 8, 16), 1, "0.8 m ahead is the wardrobe");
        assert_eq!(at(16 + 8, 16), 0, "0.8 m behind is free");
        // turned to face +y, the wardrobe is on the agent's right
        free_space_map(&scene, Pose { x: 3.0, y: 2.0, yaw: std::f32::consts::FRAC_PI_2 }, spec, &mut map);
        let at = |i: usize, j: usize| map[i * 32 + j];
        assert_eq!(at(16, 16 + 8), 1);
        assert_eq!(at(16 - 8, 16), 0);
        // beyond the south wall is occupied
        free_space_map(&scene, Pose { x: 3.0, y: 0.6, yaw: std::f32::consts::FRAC_PI_2 }, spec, &mut map);
        assert_eq!(map[(16 + 10) * 32 + 16], 1, "1.0 m behind is outside the house");
    }

    #[test]
    fn semantic_maps_are_multi_hot_per_cell() {
        let scene = Scene::new(&house());
        let k = num_classes();
        let mut maps = vec![0; 3 * 16 * 16 * k];
        semantic_pyramid(&scene, Pose { x: 3.4, y: 2.1, yaw: 0.0 }, 16, &mut maps);
        let cell = |s: usize, i: usize, j: usize| &maps[s * 16 * 16 * k + (i * 16 + j) * k..][..k];
        // at the 1 m scale the agent stands 0.2 m from the wardrobe's front: the cells ahead show it
        let wardrobe = usize::from(Category::Wardrobe.class_id());
        assert_eq!(cell(2, 0, 8)[wardrobe], 1);
        assert_eq!(cell(2, 8, 8)[usize::from(CLASS_FLOOR)], 1);
        assert_eq!(cell(2, 8, 8)[wardrobe], 0);
        // at the 4 m scale the north wall (y 3.95..4.05) shows in the leftmost column
        assert!((0..16).any(|i| cell(0, i, 0)[usize::from(CLASS_WALL)] == 1));
        assert!(maps.iter().all(|&v| v <= 1));
    }
}
