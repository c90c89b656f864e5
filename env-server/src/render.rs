//! The CPU renderer: RGB, depth and semantics of first-person views.
//!
//! Every surface in a cogmap house is a vertical extrusion (axis-aligned boxes) and the camera
//! never pitches, so each image column is one 2-D ray through the floor plan. The ray walks the
//! scene's bucket grid (DDA) and collects the boxes it crosses until the first floor-to-ceiling box
//! (a wall), which hides everything behind it. Each collected box covers one contiguous run of
//! rows in the column (its front face, then its top or bottom face), which is depth-tested against
//! a per-column row buffer that starts as floor and ceiling. Shading then fills each row from the
//! winner: a face-dependent light, distance falloff and a procedural surface pattern.

use std::cell::RefCell;
use std::sync::Arc;

use crate::category::{CLASS_CEILING, CLASS_FLOOR, CLASS_NONE, ClassId};
use crate::house::{Material, Pattern};
use crate::nav::State;
use crate::scene::{ACCEL_CELL, NO_ROOM, Scene};

/// A pinhole camera at robot height that does not pitch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Horizontal field of view in degrees.
    pub hfov_deg: f32,
    /// Eye height above the floor in metres.
    pub eye_height: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Camera { width: 64, height: 64, hfov_deg: 90.0, eye_height: 0.9 }
    }
}

impl Camera {
    /// Focal length in pixels.
    pub fn focal(&self) -> f32 {
        (self.width as f32 / 2.0) / (self.hfov_deg.to_radians() / 2.0).tan()
    }

    /// Checks that the camera can render: a positive size up to 4096 pixels a side, a field of view
    /// in (10°, 170°) and an eye height in (0, 5) m.
    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 || self.width > 4096 || self.height > 4096 {
            return Err(format!("camera size {}x{} must be 1..4096 pixels a side", self.width, self.height));
        }
        if !(self.hfov_deg > 10.0 && self.hfov_deg < 170.0) {
            return Err(format!("horizontal field of view {}° must be in (10, 170)", self.hfov_deg));
        }
        if !(self.eye_height > 0.0 && self.eye_height < 5.0) {
            return Err(format!("eye height {} m must be in (0, 5)", self.eye_height));
        }
        Ok(())
    }
}

/// A camera pose on the floor plan.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Position x in metres.
    pub x: f32,
    /// Position y in metres.
    pub y: f32,
    /// Heading in radians, counter-clockwise from +x.
    pub yaw: f32,
}

impl From<State> for Pose {
    fn from(s: State) -> Pose {
        let [x, y] = s.position();
        Pose { x, y, yaw: s.yaw() }
    }
}

impl Pose {
    /// Unit forward and right vectors on the floor plan.
    pub fn axes(&self) -> ([f32; 2], [f32; 2]) {
        let (s, c) = self.yaw.sin_cos();
        // snap quarter turns exactly, so grid-aligned views are exact
        let snap = |v: f32| if v.abs() < 1e-6 { 0.0 } else { v };
        let (s, c) = (snap(s), snap(c));
        ([c, s], [s, -c])
    }
}

/// One rendered view: RGB (row-major, 3 bytes a pixel), depth in metres along the view axis, and
/// a class id per pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// RGB bytes, `width * height * 3`.
    pub rgb: Vec<u8>,
    /// Depth in metres, `width * height`.
    pub depth: Vec<f32>,
    /// Class ids, `width * height`.
    pub semantic: Vec<u8>,
}

impl Frame {
    /// A black frame of the given size.
    pub fn new(width: usize, height: usize) -> Frame {
        Frame {
            width,
            height,
            rgb: vec![0; width * height * 3],
            depth: vec![0.0; width * height],
            semantic: vec![0; width * height],
        }
    }

    fn fit(&mut self, width: usize, height: usize) {
        if self.width != width || self.height != height {
            *self = Frame::new(width, height);
        }
    }
}

/// What a row of a column shows.
const HIT_FLOOR: u32 = u32::MAX;
const HIT_CEILING: u32 = u32::MAX - 1;
/// Face codes of a box hit.
const FACE_X: u8 = 0;
const FACE_Y: u8 = 1;
const FACE_TOP: u8 = 2;
const FACE_BOTTOM: u8 = 3;

/// A box the column ray crosses: entry and exit depth and the entry face.
#[derive(Clone, Copy)]
struct Crossing {
    index: u32,
    t_in: f32,
    t_out: f32,
    face: u8,
}

#[derive(Default)]
struct Scratch {
    crossings: Vec<Crossing>,
    /// Per box: the column in which it was last collected, so that a box bucketed in many cells
    /// is tested once per column.
    stamp: Vec<u32>,
    column: u32,
    depth: Vec<f32>,
    hit: Vec<u32>,
    face: Vec<u8>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// Renders views of one scene with one camera.
#[derive(Clone, Debug)]
pub struct Renderer {
    scene: Arc<Scene>,
    camera: Camera,
    focal: f32,
    /// Per column: the ray's right offset per unit of forward depth.
    col_x: Vec<f32>,
    /// Per row: the ray's downward slope per unit of forward depth.
    row_y: Vec<f32>,
    /// Per row: the depth of the floor (rows below the horizon) or the ceiling (above it).
    plane_depth: Vec<f32>,
    /// Per row: the light falloff at `plane_depth`.
    plane_falloff: Vec<f32>,
    /// Per box: its footprint (min x, min y, max x, max y), packed for the column rays.
    footprints: Vec<[f32; 4]>,
    /// Per box: whether it reaches from floor to ceiling.
    full: Vec<bool>,
    /// Per row: floor or ceiling.
    plane_hit: Vec<u32>,
}

const NEAR: f32 = 0.02;
const FAR: f32 = 1.0e4;

impl Renderer {
    /// A renderer for a scene and camera (see `Camera::validate` for the supported range).
    pub fn new(scene: Arc<Scene>, camera: Camera) -> Renderer {
        let focal = camera.focal();
        let (w, h) = (camera.width as f32, camera.height as f32);
        let col_x = (0..camera.width).map(|c| (c as f32 + 0.5 - w / 2.0) / focal).collect();
        let row_y: Vec<f32> = (0..camera.height).map(|r| (r as f32 + 0.5 - h / 2.0) / focal).collect();
        let eye = camera.eye_height;
        let ceil = scene.wall_height - eye;
        let plane_depth: Vec<f32> = row_y
            .iter()
            .map(|&y| {
                if y > 0.0 {
                    eye / y
                } else if y < 0.0 {
                    ceil / -y
                } else {
                    FAR
                }
            })
            .collect();
        let plane_falloff = plane_depth.iter().map(|&t: &f32| 1.0 / (1.0 + FALLOFF * t)).collect();
        let footprints = scene.boxes.iter().map(|b| [b.min[0], b.min[1], b.max[0], b.max[1]]).collect();
        let full = scene.boxes.iter().map(|b| b.full_height(scene.wall_height)).collect();
        let plane_hit = row_y.iter().map(|&y| if y > 0.0 { HIT_FLOOR } else { HIT_CEILING }).collect();
        Renderer { scene, camera, focal, col_x, row_y, plane_depth, plane_falloff, footprints, full, plane_hit }
    }

    /// The camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// The scene.
    pub fn scene(&self) -> &Arc<Scene> {
        &self.scene
    }

    /// Renders RGB, depth and semantics of one view into `frame` (resized if needed).
    pub fn render(&self, pose: Pose, frame: &mut Frame) {
        let (w, h) = (self.camera.width, self.camera.height);
        frame.fit(w, h);
        let (fwd, right) = pose.axes();
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            for c in 0..w {
                let dir = [fwd[0] + self.col_x[c] * right[0], fwd[1] + self.col_x[c] * right[1]];
                self.trace_column(pose, dir, s);
                self.shade_column(pose, dir, c, s, frame);
            }
        });
    }

    /// Renders only the class ids of one view (`width * height` bytes, row-major).
    pub fn render_semantic(&self, pose: Pose, out: &mut [u8]) {
        let (w, h) = (self.camera.width, self.camera.height);
        let (fwd, right) = pose.axes();
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            for c in 0..w {
                let dir = [fwd[0] + self.col_x[c] * right[0], fwd[1] + self.col_x[c] * right[1]];
                self.trace_column(pose, dir, s);
                for r in 0..h {
                    if let Some(px) = out.get_mut(r * w + c) {
                        *px = self.class_of(pose, dir, s.hit[r], s.depth[r]);
                    }
                }
            }
        });
    }

    /// The number of pixels of a class in one view (the size of an attention mask).
    pub fn count_class(&self, pose: Pose, class: ClassId) -> u32 {
        let (fwd, right) = pose.axes();
        let boxes = &self.scene.boxes;
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            let mut n = 0;
            for c in 0..self.camera.width {
                let dir = [fwd[0] + self.col_x[c] * right[0], fwd[1] + self.col_x[c] * right[1]];
                // a column without a box of the class cannot contribute
                self.collect_crossings(pose, dir, s);
                if !s.crossings.iter().any(|x| boxes[x.index as usize].class == class) {
                    continue;
                }
                self.fill_rows(s);
                n +=
                    s.hit.iter().filter(|&&hit| hit < HIT_CEILING && boxes[hit as usize].class == class).count() as u32;
            }
            n
        })
    }

    /// The 4 cross-views of a state: front, right, back, left.
    pub fn render_cross_views(&self, state: State, frames: &mut [Frame; 4]) {
        for (k, f) in frames.iter_mut().enumerate() {
            let heading = (usize::from(state.heading) + [0, 3, 2, 1][k]) % 4;
            self.render(State { heading: heading as u8, ..state }.into(), f);
        }
    }

    /// Fills the scratch row buffers of one column.
    fn trace_column(&self, pose: Pose, dir: [f32; 2], s: &mut Scratch) {
        self.collect_crossings(pose, dir, s);
        self.fill_rows(s);
    }

    /// Walks the bucket grid along the column ray and records every box it crosses in front of the
    /// first full-height box, sorted by entry depth.
    fn collect_crossings(&self, pose: Pose, dir: [f32; 2], s: &mut Scratch) {
        let scene = &*self.scene;
        s.crossings.clear();
        if s.stamp.len() < scene.boxes.len() {
            s.stamp.resize(scene.boxes.len(), 0);
        }
        s.column = s.column.wrapping_add(1);
        if s.column == 0 {
            s.stamp.fill(0);
            s.column = 1;
        }
        let column = s.column;
        let inv = [1.0 / dir[0], 1.0 / dir[1]];
        let mut t_wall = FAR;
        // DDA over the bucket grid
        let gx0 = pose.x / ACCEL_CELL;
        let gy0 = pose.y / ACCEL_CELL;
        let mut gx = i64::from(ifloor(gx0));
        let mut gy = i64::from(ifloor(gy0));
        let step_x: i64 = if dir[0] > 0.0 { 1 } else { -1 };
        let step_y: i64 = if dir[1] > 0.0 { 1 } else { -1 };
        let next_bound = |g: i64, step: i64| (g + i64::from(step > 0)) as f32 * ACCEL_CELL;
        let mut t_max_x = if dir[0] != 0.0 { (next_bound(gx, step_x) - pose.x) * inv[0] } else { FAR };
        let mut t_max_y = if dir[1] != 0.0 { (next_bound(gy, step_y) - pose.y) * inv[1] } else { FAR };
        let t_delta_x = if dir[0] != 0.0 { ACCEL_CELL * inv[0].abs() } else { FAR };
        let t_delta_y = if dir[1] != 0.0 { ACCEL_CELL * inv[1].abs() } else { FAR };
        let (nx, ny) = (scene.accel_nx as i64, scene.accel_ny as i64);
        let mut t_enter = 0.0f32;
        // A ray starting outside the grid walks in until it enters it (or never does).
        loop {
            if t_enter > t_wall || t_enter >= FAR {
                break;
            }
            let inside = gx >= 0 && gy >= 0 && gx < nx && gy < ny;
            if inside {
                for &bi in scene.accel_cell(gx as usize, gy as usize) {
                    let seen = &mut s.stamp[bi as usize];
                    if *seen == column {
                        continue;
                    }
                    *seen = column;
                    let fp = &self.footprints[bi as usize];
                    let tx0 = (fp[0] - pose.x) * inv[0];
                    let tx1 = (fp[2] - pose.x) * inv[0];
                    let ty0 = (fp[1] - pose.y) * inv[1];
                    let ty1 = (fp[3] - pose.y) * inv[1];
                    let (txn, txf) = if tx0 < tx1 { (tx0, tx1) } else { (tx1, tx0) };
                    let (tyn, tyf) = if ty0 < ty1 { (ty0, ty1) } else { (ty1, ty0) };
                    // NaN (a zero direction component on the slab boundary) never wins a max/min
                    let (t_in, face) = if txn > tyn { (txn, FACE_X) } else { (tyn, FACE_Y) };
                    let t_out = txf.min(tyf);
                    if t_out <= NEAR.max(t_in) || t_in >= t_wall {
                        continue;
                    }
                    if t_in > NEAR && self.full[bi as usize] {
                        t_wall = t_wall.min(t_in);
                    }
                    s.crossings.push(Crossing { index: bi, t_in, t_out, face });
                }
            } else if (step_x > 0 && gx >= nx)
                || (step_x < 0 && gx < 0)
                || (step_y > 0 && gy >= ny)
                || (step_y < 0 && gy < 0)
            {
                break;
            }
            if t_max_x < t_max_y {
                t_enter = t_max_x;
                t_max_x += t_delta_x;
                gx += step_x;
            } else {
                t_enter = t_max_y;
                t_max_y += t_delta_y;
                gy += step_y;
            }
        }
        s.crossings.retain(|x| x.t_in <= t_wall);
        s.crossings.sort_unstable_by(|a, b| a.t_in.total_cmp(&b.t_in).then(a.index.cmp(&b.index)));
    }

    /// Depth-tests the collected boxes against floor and ceiling, row by row.
    fn fill_rows(&self, s: &mut Scratch) {
        let h = self.camera.height;
        let eye = self.camera.eye_height;
        let f = self.focal;
        let half = h as f32 / 2.0 - 0.5;
        s.depth.clear();
        s.depth.extend_from_slice(&self.plane_depth);
        s.hit.clear();
        s.hit.extend_from_slice(&self.plane_hit);
        s.face.clear();
        s.face.resize(h, FACE_TOP);
        let boxes = &self.scene.boxes;
        let last = h as i32 - 1;
        let row_lo = |y: f32| (-ifloor(-(y * f + half))).max(0);
        let row_hi = |y: f32| ifloor(y * f + half).min(last);
        for x in &s.crossings {
            let b = &boxes[x.index as usize];
            let (z0, z1) = (b.min[2], b.max[2]);
            let t_near = x.t_in.max(NEAR);
            // the top face seen from above, or the bottom face from below, between entry and exit
            let (dz, r0, r1, face) = if eye > z1 {
                let dz = eye - z1;
                (dz, row_lo(dz / x.t_out), row_hi(dz / t_near), FACE_TOP)
            } else if eye < z0 {
                let dz = eye - z0;
                (dz, row_lo(dz / t_near), row_hi(dz / x.t_out), FACE_BOTTOM)
            } else {
                (0.0, 1, 0, FACE_TOP)
            };
            for r in r0..=r1 {
                let r = r as usize;
                let t = dz / self.row_y[r];
                if t < s.depth[r] {
                    s.depth[r] = t;
                    s.hit[r] = x.index;
                    s.face[r] = face;
                }
            }
            // the front face: rows whose ray is inside [z0, z1] at the entry depth
            if x.t_in > NEAR {
                let r0 = row_lo((eye - z1) / x.t_in) as usize;
                let r1 = (row_hi((eye - z0) / x.t_in) + 1).max(0) as usize;
                if r0 < r1 {
                    for ((d, hit), face) in s.depth[r0..r1].iter_mut().zip(&mut s.hit[r0..r1]).zip(&mut s.face[r0..r1])
                    {
                        if x.t_in < *d {
                            *d = x.t_in;
                            *hit = x.index;
                            *face = x.face;
                        }
                    }
                }
            }
        }
    }

    #[inline]
    fn class_of(&self, pose: Pose, dir: [f32; 2], hit: u32, t: f32) -> ClassId {
        match hit {
            HIT_FLOOR | HIT_CEILING => {
                let room = self.scene.room_index(pose.x + t * dir[0], pose.y + t * dir[1]);
                if room == NO_ROOM {
                    CLASS_NONE
                } else if hit == HIT_FLOOR {
                    CLASS_FLOOR
                } else {
                    CLASS_CEILING
                }
            }
            i => self.scene.boxes[i as usize].class,
        }
    }

    fn shade_column(&self, pose: Pose, dir: [f32; 2], c: usize, s: &Scratch, frame: &mut Frame) {
        let scene = &*self.scene;
        let (w, h) = (self.camera.width, self.camera.height);
        let eye = self.camera.eye_height;
        let tex = textures();
        let mut r = 0;
        while r < h {
            let hit = s.hit[r];
            let face = s.face[r];
            let mut end = r + 1;
            while end < h && s.hit[end] == hit && s.face[end] == face {
                end += 1;
            }
            match hit {
                HIT_FLOOR => {
                    for row in r..end {
                        let t = s.depth[row];
                        let (px, py) = (pose.x + t * dir[0], pose.y + t * dir[1]);
                        let room = scene.room_index(px, py);
                        let p = row * w + c;
                        if room == NO_ROOM {
                            put(frame, p, t, CLASS_NONE, [0, 0, 0], 0);
                        } else {
                            let m = &scene.floors[usize::from(room)];
                            let k = fx(0.92 * self.plane_falloff[row]) * tex.factor(m, px, py);
                            put(frame, p, t, CLASS_FLOOR, m.color, k);
                        }
                    }
                }
                HIT_CEILING => {
                    let m = &scene.ceiling;
                    for row in r..end {
                        let t = s.depth[row];
                        let room = scene.room_index(pose.x + t * dir[0], pose.y + t * dir[1]);
                        let (class, k) = if room == NO_ROOM {
                            (CLASS_NONE, 0)
                        } else {
                            (CLASS_CEILING, fx(0.8 * self.plane_falloff[row]) << 8)
                        };
                        put(frame, row * w + c, t, class, m.color, k);
                    }
                }
                i => {
                    let b = &scene.boxes[i as usize];
                    let t0 = s.depth[r];
                    let (px, py) = (pose.x + t0 * dir[0], pose.y + t0 * dir[1]);
                    let m = if b.room_faced {
                        // a wall takes the paint of the room its face looks into
                        let back = 0.06;
                        let room = scene.room_index(px - back * dir[0], py - back * dir[1]);
                        scene.walls.get(usize::from(room)).unwrap_or(&b.material)
                    } else {
                        &b.material
                    };
                    match face {
                        FACE_X | FACE_Y => {
                            // a vertical face: one depth and one u for the whole run
                            let (u, light) = if face == FACE_X { (py, 0.86) } else { (px, 0.72) };
                            let k = fx(light / (1.0 + FALLOFF * t0));
                            for row in r..end {
                                let v = eye - self.row_y[row] * t0;
                                put(frame, row * w + c, t0, b.class, m.color, k * tex.factor(m, u + 0.37 * v, v));
                            }
                        }
                        _ => {
                            let light = if face == FACE_TOP { 1.0 } else { 0.55 };
                            for row in r..end {
                                let t = s.depth[row];
                                let (px, py) = (pose.x + t * dir[0], pose.y + t * dir[1]);
                                let k = fx(light / (1.0 + FALLOFF * t)) * tex.factor(m, px, py);
                                put(frame, row * w + c, t, b.class, m.color, k);
                            }
                        }
                    }
                }
            }
            r = end;
        }
    }
}

/// Distance falloff of the light, so that depth reads in the image.
const FALLOFF: f32 = 0.045;

/// Writes one pixel; `k` is the brightness in 1/65536 units (light x falloff x pattern).
#[inline(always)]
fn put(frame: &mut Frame, p: usize, t: f32, class: ClassId, color: [u8; 3], k: u32) {
    frame.depth[p] = t;
    frame.semantic[p] = class;
    let o = p * 3;
    if let Some(px) = frame.rgb.get_mut(o..o + 3) {
        px[0] = ((u32::from(color[0]) * k) >> 16) as u8;
        px[1] = ((u32::from(color[1]) * k) >> 16) as u8;
        px[2] = ((u32::from(color[2]) * k) >> 16) as u8;
    }
}

/// A brightness in [0, 1] as 1/256 units.
#[inline(always)]
fn fx(k: f32) -> u32 {
    (k * 256.0) as u32
}

/// Texels per side of a pattern texture; one texture spans two pattern periods.
const TEX: usize = 64;

/// Brightness textures of the patterns, built once.
struct Textures {
    /// One `TEX * TEX` brightness map (0..=255 for factors 0..=1) per pattern.
    maps: [Vec<u8>; 5],
}

impl Textures {
    fn build() -> Textures {
        let mk = |f: &dyn Fn(usize, usize) -> f32| -> Vec<u8> {
            (0..TEX * TEX).map(|i| (f(i % TEX, i / TEX).clamp(0.0, 1.0) * 255.0) as u8).collect()
        };
        let half = TEX / 2;
        Textures {
            maps: [
                mk(&|_, _| 1.0),
                mk(&|x, _| if x < half { 1.0 } else { 0.84 }),
                mk(&|x, y| if (x < half) == (y < half) { 1.0 } else { 0.78 }),
                mk(&|x, y| 0.82 + (hash2((x / 4) as i32, (y / 4) as i32) & 0xff) as f32 * (0.18 / 255.0)),
                mk(&|x, y| {
                    let row = (y / 8) as i32;
                    let off = (hash2(row, 7) % TEX as u32) as usize;
                    let plank = ((x + off) / 32) as i32;
                    if y.is_multiple_of(8) || (x + off).is_multiple_of(32) {
                        0.7
                    } else {
                        0.86 + (hash2(row, plank) & 0xff) as f32 * (0.14 / 255.0)
                    }
                }),
            ],
        }
    }

    /// The brightness factor (1/256 units) of a material at surface coordinates (u, v) in metres.
    #[inline(always)]
    fn factor(&self, m: &Material, u: f32, v: f32) -> u32 {
        let map = match m.pattern {
            Pattern::Plain => return 256,
            Pattern::Stripes => &self.maps[1],
            Pattern::Checker => &self.maps[2],
            Pattern::Noise => &self.maps[3],
            Pattern::Planks => &self.maps[4],
        };
        let k = (TEX / 2) as f32 / m.scale;
        // surface coordinates are (nearly) non-negative inside a house: truncation is the floor
        let x = ((u * k) as i32 as usize) & (TEX - 1);
        let y = ((v * k) as i32 as usize) & (TEX - 1);
        u32::from(map[y * TEX + x]) + 1
    }
}

fn textures() -> &'static Textures {
    static TEXTURES: std::sync::OnceLock<Textures> = std::sync::OnceLock::new();
    TEXTURES.get_or_init(Textures::build)
}

/// `floor` as an integer without a libm call (x86-64 baseline has no SSE4.1 `roundss`).
#[inline(always)]
fn ifloor(x: f32) -> i32 {
    let i = x as i32;
    i - i32::from((i as f32) > x)
}

#[inline]
fn hash2(a: i32, b: i32) -> u32 {
    let mut h = (a as u32).wrapping_mul(0x9E37_79B1) ^ (b as u32).wrapping_mul(0x85EB_CA77);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^ (h >> 12)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::category::{CLASS_WALL, Category};
    use crate::house::{House, Object, Room, RoomType, Wall};

    fn mat() -> Material {
        Material { color: [180, 170, 160], pattern: Pattern::Plain, scale: 0.3 }
    }

    /// A 4 x 4 m room with one 1 m cube (a dresser) centred at (3, 2).
    fn one_room() -> House {
        let walls = vec![
            Wall { a: [0.0, 0.0], b: [4.0, 0.0], thickness: 0.1 },
            Wall { a: [4.0, 0.0], b: [4.0, 4.0], thickness: 0.1 },
            Wall { a: [4.0, 4.0], b: [0.0, 4.0], thickness: 0.1 },
            Wall { a: [0.0, 4.0], b: [0.0, 0.0], thickness: 0.1 },
        ];
        House {
            version: 1,
            seed: None,
            width: 4.0,
            depth: 4.0,
            wall_height: 2.5,
            rooms: vec![Room {
                id: 0,
                kind: RoomType::Bedroom,
                min: [0.0, 0.0],
                max: [4.0, 4.0],
                floor: mat(),
                wall: mat(),
            }],
            walls,
            doors: vec![],
            objects: vec![Object {
                id: 0,
                category: Category::Dresser,
                position: [3.0, 2.0],
                elevation: 0.0,
                rotation: 0,
                size: [1.0, 1.0, 1.0],
                color: [100, 60, 40],
                pattern: Pattern::Plain,
                room: 0,
            }],
        }
    }

    fn renderer(house: &House) -> Renderer {
        Renderer::new(Arc::new(Scene::new(house)), Camera::default())
    }

    #[test]
    fn depth_matches_the_analytic_hit_of_the_centre_rays() {
        let house = one_room();
        let r = renderer(&house);
        let mut f = Frame::new(64, 64);
        // looking east from (1, 2): the cube's west face is at x = 2.5
        r.render(Pose { x: 1.0, y: 2.0, yaw: 0.0 }, &mut f);
        let mid = 32 * 64 + 32;
        assert!((f.depth[mid] - 1.5).abs() < 1e-4, "depth {}", f.depth[mid]);
        assert_eq!(f.semantic[mid], Category::Dresser.class_id());
        // a row well above the cube's top (z = 1) at column 32 hits the east wall (inner face x = 3.95)
        let top = 20 * 64 + 32;
        assert!((f.depth[top] - 2.95).abs() < 1e-3, "depth {}", f.depth[top]);
        assert_eq!(f.semantic[top], CLASS_WALL);
        // every depth re-projects to a point on the surface its class says
        let cam = Camera::default();
        let foc = cam.focal();
        for row in 0..64 {
            for col in 0..64 {
                let p = row * 64 + col;
                let t = f.depth[p];
                let x = (col as f32 + 0.5 - 32.0) / foc;
                let y = (row as f32 + 0.5 - 32.0) / foc;
                let (wx, wy, wz) = (1.0 + t, 2.0 - x * t, 0.9 - y * t);
                match f.semantic[p] {
                    c if c == CLASS_FLOOR => assert!(wz.abs() < 1e-3, "floor z {wz}"),
                    c if c == CLASS_CEILING => assert!((wz - 2.5).abs() < 1e-3),
                    c if c == CLASS_WALL => assert!(wx > 3.94 || !(0.06..=3.94).contains(&wy), "wall at {wx},{wy}"),
                    _ => {
                        let on_face = (wx - 2.5).abs() < 1e-3
                            || (wz - 1.0).abs() < 1e-3
                            || (wy - 1.5).abs() < 1e-3
                            || (wy - 2.5).abs() < 1e-3;
                        assert!(on_face && (2.499..=3.501).contains(&wx) && wz <= 1.001, "cube at {wx},{wy},{wz}");
                    }
                }
            }
        }
    }

    #[test]
    fn top_faces_are_seen_from_above_and_counts_agree_with_the_image() {
        let mut house = one_room();
        house.objects[0].size[2] = 0.5;
        let r = renderer(&house);
        let mut f = Frame::new(64, 64);
        let pose = Pose { x: 1.5, y: 2.0, yaw: 0.0 };
        r.render(pose, &mut f);
        let class = Category::Dresser.class_id();
        let n = f.semantic.iter().filter(|&&c| c == class).count() as u32;
        assert!(n > 100);
        assert_eq!(r.count_class(pose, class), n);
        let mut sem = vec![0; 64 * 64];
        r.render_semantic(pose, &mut sem);
        assert_eq!(sem, f.semantic);
        // some cube pixels lie on its top (z = 0.5) beyond the front face
        let foc = Camera::default().focal();
        let tops = (0..64 * 64)
            .filter(|&p| {
                f.semantic[p] == class && {
                    let y = ((p / 64) as f32 + 0.5 - 32.0) / foc;
                    (0.9 - y * f.depth[p] - 0.5).abs() < 1e-3 && f.depth[p] > 1.0 + 1e-3
                }
            })
            .count();
        assert!(tops > 20, "{tops} top pixels");
    }

    #[test]
    fn same_pose_gives_identical_bytes_and_views_turn_with_the_heading() {
        let house = one_room();
        let r = renderer(&house);
        let state = State { x: 5, y: 10, heading: 0 };
        let mut a: [Frame; 4] = std::array::from_fn(|_| Frame::new(64, 64));
        let mut b = a.clone();
        r.render_cross_views(state, &mut a);
        r.render_cross_views(state, &mut b);
        assert_eq!(a, b);
        // the front view sees the cube, the back view does not
        let class = Category::Dresser.class_id();
        assert!(a[0].semantic.contains(&class));
        assert!(!a[2].semantic.contains(&class));
        let mut single = Frame::new(64, 64);
        r.render(State { heading: 3, ..state }.into(), &mut single);
        assert_eq!(single, a[1]);
    }

    #[test]
    fn any_resolution_and_field_of_view_render() {
        let house = one_room();
        let cam = Camera { width: 97, height: 31, hfov_deg: 60.0, eye_height: 1.2 };
        assert!(cam.validate().is_ok());
        let r = Renderer::new(Arc::new(Scene::new(&house)), cam);
        let mut f = Frame::new(1, 1);
        r.render(Pose { x: 1.0, y: 1.0, yaw: 0.7 }, &mut f);
        assert_eq!((f.width, f.height, f.rgb.len()), (97, 31, 97 * 31 * 3));
        assert!(f.depth.iter().all(|d| d.is_finite() && *d > 0.0));
        assert!(!f.semantic.contains(&CLASS_NONE));
        assert!(Camera { width: 0, ..cam }.validate().is_err());
        assert!(Camera { hfov_deg: 180.0, ..cam }.validate().is_err());
    }
}
