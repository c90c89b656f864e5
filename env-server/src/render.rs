//! The CPU renderer: RGB, depth and semantics of first-person views.
//!
//! Every surface in a cogmap house is a vertical extrusion (axis-aligned boxes) and the camera
//! never pitches, so each image column is one 2-D ray through the floor plan. The ray walks the
//! scene's bucket grid (DDA) and collects the boxes it crosses until the first floor-to-ceiling box
//! (a wall), which hides everything behind it. Each collected box covers one contiguous run of
//! rows in the column (its front face, then its top or bottom face), which is depth-tested against
//! a per-column row buffer that starts as floor and ceiling. Shading then fills each run of rows
//! from its winner: a face-dependent light, distance falloff and a procedural surface pattern.
//!
//! Speed comes from doing per column or per run whatever does not change per pixel: floor and
//! ceiling depth and falloff are per row, the floor's room along a column comes from the cells the
//! column ray walked (each cell whose room-grid neighbourhood holds one room answers for all the
//! floor points in it), texture coordinates are linear in depth, and a pixel's colour is one
//! multiply of packed channels.

use std::cell::RefCell;
use std::sync::Arc;

use crate::category::{CLASS_CEILING, CLASS_FLOOR, CLASS_NONE, ClassId};
use crate::house::{Material, Pattern};
use crate::nav::State;
use crate::scene::{ACCEL_CELL, NO_ROOM, ROOM_CELL, Scene};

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
        let n = width * height;
        if self.width != width
            || self.height != height
            || self.rgb.len() != n * 3
            || self.depth.len() != n
            || self.semantic.len() != n
        {
            *self = Frame::new(width, height);
        }
    }
}

/// What a row of a column shows: floor, ceiling, or `box index << 2 | face`.
const KEY_FLOOR: u32 = u32::MAX;
const KEY_CEILING: u32 = u32::MAX - 1;
/// Face codes of a box hit (the low two bits of a key).
const FACE_X: u32 = 0;
const FACE_Y: u32 = 1;
const FACE_TOP: u32 = 2;
const FACE_BOTTOM: u32 = 3;

/// A cell of the column ray whose room-grid neighbourhood holds more than one room.
const MIXED: u16 = u16::MAX;

/// A box the column ray crosses: entry and exit depth and the entry face.
#[derive(Clone, Copy)]
struct Crossing {
    index: u32,
    t_in: f32,
    t_out: f32,
    face: u32,
}

#[derive(Default)]
struct Scratch {
    crossings: Vec<Crossing>,
    /// Per box: the column in which it was last collected, so that a box bucketed in many cells
    /// is tested once per column.
    stamp: Vec<u32>,
    column: u32,
    /// The cells the column ray walked: the depth at which it leaves each, and the cell's room
    /// (`MIXED` when a per-point lookup is needed). The last entry is a sentinel at infinity.
    seg_t: Vec<f32>,
    seg_room: Vec<u16>,
    depth: Vec<f32>,
    key: Vec<u32>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// A material prepared for shading.
#[derive(Clone, Copy, Debug)]
struct Paint {
    /// The colour's channels in 16-bit lanes, so that one multiply scales all three.
    lanes: u64,
    /// Pattern texture (0 for plain).
    tex: u8,
    /// Texels per metre.
    k: f32,
}

impl Paint {
    fn of(m: &Material) -> Paint {
        let [r, g, b] = m.color;
        let tex = match m.pattern {
            Pattern::Plain => 0,
            Pattern::Stripes => 1,
            Pattern::Checker => 2,
            Pattern::Noise => 3,
            Pattern::Planks => 4,
        };
        Paint { lanes: u64::from(r) | u64::from(g) << 16 | u64::from(b) << 32, tex, k: (TEX / 2) as f32 / m.scale }
    }

    /// The colour at brightness `k8` (0..=256 for 0..=1).
    #[inline(always)]
    fn rgb(&self, k8: u32) -> [u8; 3] {
        let p = self.lanes * u64::from(k8);
        [(p >> 8) as u8, (p >> 24) as u8, (p >> 40) as u8]
    }
}

/// Per box: what the column rays and the shading need, packed.
#[derive(Clone, Copy, Debug)]
struct BoxInfo {
    z0: f32,
    z1: f32,
    full: bool,
    room_faced: bool,
    class: ClassId,
    paint: Paint,
}

/// Renders views of one scene with one camera.
#[derive(Clone, Debug)]
pub struct Renderer {
    scene: Arc<Scene>,
    camera: Camera,
    focal: f32,
    /// Per column: the ray's right offset per unit of forward depth.
    col_x: Vec<f32>,
    /// Per row: the ray's downward slope per unit of forward depth, and its inverse.
    row_y: Vec<f32>,
    inv_row_y: Vec<f32>,
    /// Per row: the depth of the floor (rows below the horizon) or the ceiling (above it).
    plane_depth: Vec<f32>,
    /// Per row: the brightness (0..=256) of the floor or ceiling at `plane_depth`.
    plane_bright: Vec<u32>,
    /// Per row: floor or ceiling.
    plane_key: Vec<u32>,
    /// Per row: the ceiling's colour there.
    ceiling_rgb: Vec<[u8; 3]>,
    /// Per box: its footprint (min x, min y, max x, max y), packed for the column rays.
    footprints: Vec<[f32; 4]>,
    boxes: Vec<BoxInfo>,
    /// Per room: floor and wall paint.
    floor_paint: Vec<Paint>,
    wall_paint: Vec<Paint>,
    /// Per accel cell: the room of every room-grid cell in it and around it, or `MIXED`.
    cell_room: Vec<u16>,
}

const NEAR: f32 = 0.02;
const FAR: f32 = 1.0e4;

/// The output of one view, column by column: `n` pixels in each buffer.
struct Out<'a> {
    rgb: &'a mut [u8],
    depth: &'a mut [f32],
    semantic: &'a mut [u8],
}

impl<'a> Out<'a> {
    /// The buffers of a frame of `n` pixels; `None` if they do not have that size.
    fn new(frame: &'a mut Frame, n: usize) -> Option<Out<'a>> {
        (frame.rgb.len() == n * 3 && frame.depth.len() == n && frame.semantic.len() == n).then_some(Out {
            rgb: &mut frame.rgb,
            depth: &mut frame.depth,
            semantic: &mut frame.semantic,
        })
    }

    /// Writes pixel `p`.
    ///
    /// # Safety
    /// `p` must be less than the `n` the buffers were made for. (Unchecked writes take an eighth
    /// off the cost of a frame.)
    #[inline(always)]
    unsafe fn put(&mut self, p: usize, t: f32, class: ClassId, rgb: [u8; 3]) {
        debug_assert!(p < self.semantic.len());
        // SAFETY: p < n by the caller's contract, and the buffers hold n, n and 3n entries
        unsafe {
            *self.depth.get_unchecked_mut(p) = t;
            *self.semantic.get_unchecked_mut(p) = class;
            self.rgb.get_unchecked_mut(p * 3..p * 3 + 3).copy_from_slice(&rgb);
        }
    }
}

impl Renderer {
    /// A renderer for a scene and camera (see `Camera::validate` for the supported range).
    pub fn new(scene: Arc<Scene>, camera: Camera) -> Renderer {
        let focal = camera.focal();
        let (w, h) = (camera.width as f32, camera.height as f32);
        let col_x = (0..camera.width).map(|c| (c as f32 + 0.5 - w / 2.0) / focal).collect();
        let row_y: Vec<f32> = (0..camera.height).map(|r| (r as f32 + 0.5 - h / 2.0) / focal).collect();
        let inv_row_y = row_y.iter().map(|&y| 1.0 / y).collect();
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
        let plane_key: Vec<u32> = row_y.iter().map(|&y| if y > 0.0 { KEY_FLOOR } else { KEY_CEILING }).collect();
        let plane_bright: Vec<u32> = plane_depth
            .iter()
            .zip(&plane_key)
            .map(|(&t, &key)| fx((if key == KEY_FLOOR { 0.92 } else { 0.8 }) / (1.0 + FALLOFF * t)))
            .collect();
        let ceiling = Paint::of(&scene.ceiling);
        let ceiling_rgb = plane_bright.iter().map(|&k| ceiling.rgb(k)).collect();
        let footprints = scene.boxes.iter().map(|b| [b.min[0], b.min[1], b.max[0], b.max[1]]).collect();
        let boxes = scene
            .boxes
            .iter()
            .map(|b| BoxInfo {
                z0: b.min[2],
                z1: b.max[2],
                full: b.full_height(scene.wall_height),
                room_faced: b.room_faced,
                class: b.class,
                paint: Paint::of(&b.material),
            })
            .collect();
        let floor_paint = scene.floors.iter().map(Paint::of).collect();
        let wall_paint = scene.walls.iter().map(Paint::of).collect();
        let cell_room = cell_rooms(&scene);
        Renderer {
            scene,
            camera,
            focal,
            col_x,
            row_y,
            inv_row_y,
            plane_depth,
            plane_bright,
            plane_key,
            ceiling_rgb,
            footprints,
            boxes,
            floor_paint,
            wall_paint,
            cell_room,
        }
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
        let tex = textures();
        let Some(mut out) = Out::new(frame, w * h) else {
            return;
        };
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            for c in 0..w {
                let dir = [fwd[0] + self.col_x[c] * right[0], fwd[1] + self.col_x[c] * right[1]];
                self.trace_column(pose, dir, s);
                self.shade_column(pose, dir, c, s, tex, &mut out);
            }
        });
    }

    /// Renders only the class ids of one view (`width * height` bytes, row-major).
    pub fn render_semantic(&self, pose: Pose, out: &mut [u8]) {
        let (w, h) = (self.camera.width, self.camera.height);
        if out.len() < w * h {
            // a short buffer gets the first pixels
            let mut full = vec![0; w * h];
            self.render_semantic(pose, &mut full);
            out.copy_from_slice(&full[..out.len()]);
            return;
        }
        let out = &mut out[..w * h];
        let (fwd, right) = pose.axes();
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            for c in 0..w {
                let dir = [fwd[0] + self.col_x[c] * right[0], fwd[1] + self.col_x[c] * right[1]];
                self.trace_column(pose, dir, s);
                let mut r = 0;
                while r < h {
                    let key = s.key[r];
                    let end = run_end(&s.key, r);
                    match key {
                        KEY_FLOOR | KEY_CEILING => {
                            let class = if key == KEY_FLOOR { CLASS_FLOOR } else { CLASS_CEILING };
                            let mut j = 0;
                            let mut visit = |row: usize| {
                                let t = self.plane_depth[row];
                                let room = self.plane_room(pose, dir, t, &s.seg_t, &s.seg_room, &mut j);
                                out[row * w + c] = if room == NO_ROOM { CLASS_NONE } else { class };
                            };
                            // depth grows downwards from the horizon (floor) and upwards to it (ceiling)
                            if key == KEY_FLOOR {
                                (r..end).rev().for_each(&mut visit);
                            } else {
                                (r..end).for_each(&mut visit);
                            }
                        }
                        _ => {
                            let class = self.boxes[(key >> 2) as usize].class;
                            for row in r..end {
                                out[row * w + c] = class;
                            }
                        }
                    }
                    r = end;
                }
            }
        });
    }

    /// The number of pixels of a class in one view (the size of an attention mask).
    pub fn count_class(&self, pose: Pose, class: ClassId) -> u32 {
        let (fwd, right) = pose.axes();
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            let mut n = 0;
            for c in 0..self.camera.width {
                let dir = [fwd[0] + self.col_x[c] * right[0], fwd[1] + self.col_x[c] * right[1]];
                // a column without a box of the class cannot contribute
                self.collect_crossings(pose, dir, s, false);
                if !s.crossings.iter().any(|x| self.boxes[x.index as usize].class == class) {
                    continue;
                }
                self.fill_rows(s);
                n += s
                    .key
                    .iter()
                    .filter(|&&key| key < KEY_CEILING && self.boxes[(key >> 2) as usize].class == class)
                    .count() as u32;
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
        self.collect_crossings(pose, dir, s, true);
        self.fill_rows(s);
    }

    /// Walks the bucket grid along the column ray and records every box it crosses in front of the
    /// first full-height box, sorted by entry depth, and the rooms of the cells it walks.
    fn collect_crossings(&self, pose: Pose, dir: [f32; 2], s: &mut Scratch, rooms: bool) {
        let scene = &*self.scene;
        s.crossings.clear();
        s.seg_t.clear();
        s.seg_room.clear();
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
            let t_exit = t_max_x.min(t_max_y);
            if inside {
                let cell = gy as usize * scene.accel_nx + gx as usize;
                if rooms {
                    s.seg_t.push(t_exit);
                    s.seg_room.push(self.cell_room.get(cell).copied().unwrap_or(MIXED));
                }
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
                    if t_in > NEAR && self.boxes[bi as usize].full {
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
            } else if rooms {
                s.seg_t.push(t_exit);
                s.seg_room.push(MIXED);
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
        s.seg_t.push(f32::INFINITY);
        s.seg_room.push(MIXED);
        // few crossings per column: an insertion sort beats the general sort
        let xs = &mut s.crossings[..];
        for i in 1..xs.len() {
            let x = xs[i];
            let mut j = i;
            while j > 0 && (xs[j - 1].t_in, xs[j - 1].index) > (x.t_in, x.index) {
                xs[j] = xs[j - 1];
                j -= 1;
            }
            xs[j] = x;
        }
        let n = xs.partition_point(|x| x.t_in <= t_wall);
        s.crossings.truncate(n);
    }

    /// Depth-tests the collected boxes against floor and ceiling, row by row.
    fn fill_rows(&self, s: &mut Scratch) {
        let h = self.camera.height;
        let eye = self.camera.eye_height;
        let f = self.focal;
        let half = h as f32 / 2.0 - 0.5;
        s.depth.clear();
        s.depth.extend_from_slice(&self.plane_depth);
        s.key.clear();
        s.key.extend_from_slice(&self.plane_key);
        let last = h as i32 - 1;
        let row_lo = |y: f32| (-ifloor(-(y * f + half))).max(0);
        let row_hi = |y: f32| ifloor(y * f + half).min(last);
        for x in &s.crossings {
            let b = &self.boxes[x.index as usize];
            let (z0, z1) = (b.z0, b.z1);
            let t_near = x.t_in.max(NEAR);
            let base = x.index << 2;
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
            if r0 <= r1 {
                let (r0, r1) = (r0 as usize, r1 as usize + 1);
                let key = base | face;
                for ((d, k), &iy) in s.depth[r0..r1].iter_mut().zip(&mut s.key[r0..r1]).zip(&self.inv_row_y[r0..r1]) {
                    let t = dz * iy;
                    if t < *d {
                        *d = t;
                        *k = key;
                    }
                }
            }
            // the front face: rows whose ray is inside [z0, z1] at the entry depth
            if x.t_in > NEAR {
                let r0 = row_lo((eye - z1) / x.t_in) as usize;
                let r1 = (row_hi((eye - z0) / x.t_in) + 1).max(0) as usize;
                if r0 < r1 {
                    let key = base | x.face;
                    depth_test(&mut s.depth[r0..r1], &mut s.key[r0..r1], x.t_in, key);
                }
            }
        }
    }

    /// The room under the floor or ceiling point at depth `t` of the traced column; `j` is the
    /// walked cell to start from, and moves forward (calls come in order of increasing depth).
    #[inline(always)]
    fn plane_room(&self, pose: Pose, dir: [f32; 2], t: f32, seg_t: &[f32], seg_room: &[u16], j: &mut usize) -> u8 {
        while seg_t.get(*j).is_some_and(|&e| t > e) {
            *j += 1;
        }
        match seg_room.get(*j) {
            Some(&room) if room != MIXED => room as u8,
            _ => self.scene.room_index(pose.x + t * dir[0], pose.y + t * dir[1]),
        }
    }

    fn shade_column(&self, pose: Pose, dir: [f32; 2], c: usize, s: &Scratch, tex: &Textures, out: &mut Out) {
        let scene = &*self.scene;
        let (w, h) = (self.camera.width, self.camera.height);
        let eye = self.camera.eye_height;
        let (seg_t, seg_room) = (&s.seg_t[..], &s.seg_room[..]);
        // the pixel writes below rely on these (rows come from runs of `s.key`)
        if c >= w || s.key.len() != h {
            return;
        }
        // every per-row table cut to `h` rows, so that indexing by a row below `end <= h` needs no check
        let (plane_depth, plane_bright, ceiling_rgb) =
            (&self.plane_depth[..h], &self.plane_bright[..h], &self.ceiling_rgb[..h]);
        let (row_y, keys, depths) = (&self.row_y[..h], &s.key[..h], &s.depth[..h]);
        let mut r = 0;
        while r < h {
            let key = keys[r];
            let end = run_end(keys, r).min(h);
            match key {
                KEY_FLOOR => {
                    let mut cur = u16::MAX;
                    let mut paint = Paint { lanes: 0, tex: 0, k: 0.0 };
                    let mut map = tex.map(0);
                    let (mut ax, mut bx, mut ay, mut by) = (0.0, 0.0, 0.0, 0.0);
                    let mut j = 0;
                    // nearest (bottom) row first, so that the walked cells are visited in order
                    for row in (r..end).rev() {
                        let t = plane_depth[row];
                        let room = self.plane_room(pose, dir, t, seg_t, seg_room, &mut j);
                        let p = row * w + c;
                        if room == NO_ROOM {
                            // SAFETY: row < h = s.key.len() and c < w (checked above), so the pixel is in the frame
                            unsafe { out.put(p, t, CLASS_NONE, [0, 0, 0]) };
                            continue;
                        }
                        if u16::from(room) != cur {
                            cur = u16::from(room);
                            paint = self.floor_paint.get(usize::from(room)).copied().unwrap_or(paint);
                            map = tex.map(paint.tex);
                            (ax, bx) = (pose.x * paint.k, dir[0] * paint.k);
                            (ay, by) = (pose.y * paint.k, dir[1] * paint.k);
                        }
                        let k = if paint.tex == 0 {
                            plane_bright[row]
                        } else {
                            (plane_bright[row] * texel(map, ax + t * bx, ay + t * by)) >> 8
                        };
                        // SAFETY: row < h = s.key.len() and c < w (checked above), so the pixel is in the frame
                        unsafe { out.put(p, t, CLASS_FLOOR, paint.rgb(k)) };
                    }
                }
                KEY_CEILING => {
                    let mut j = 0;
                    for row in r..end {
                        let t = plane_depth[row];
                        let room = self.plane_room(pose, dir, t, seg_t, seg_room, &mut j);
                        let p = row * w + c;
                        if room == NO_ROOM {
                            // SAFETY: row < h = s.key.len() and c < w (checked above), so the pixel is in the frame
                            unsafe { out.put(p, t, CLASS_NONE, [0, 0, 0]) };
                        } else {
                            // SAFETY: row < h = s.key.len() and c < w (checked above), so the pixel is in the frame
                            unsafe { out.put(p, t, CLASS_CEILING, ceiling_rgb[row]) };
                        }
                    }
                }
                _ => {
                    let b = &self.boxes[(key >> 2) as usize];
                    let face = key & 3;
                    let t0 = depths[r];
                    let (px, py) = (pose.x + t0 * dir[0], pose.y + t0 * dir[1]);
                    let paint = if b.room_faced {
                        // a wall takes the paint of the room its face looks into
                        let back = 0.06;
                        let room = scene.room_index(px - back * dir[0], py - back * dir[1]);
                        self.wall_paint.get(usize::from(room)).copied().unwrap_or(b.paint)
                    } else {
                        b.paint
                    };
                    let class = b.class;
                    match face {
                        FACE_X | FACE_Y => {
                            // a vertical face: one depth and one u for the whole run
                            let (u, light) = if face == FACE_X { (py, 0.86) } else { (px, 0.72) };
                            let kb = fx(light / (1.0 + FALLOFF * t0));
                            if paint.tex == 0 {
                                let rgb = paint.rgb(kb);
                                for row in r..end {
                                    // SAFETY: row < h = s.key.len() and c < w (checked above), so the pixel is in the frame
                                    unsafe { out.put(row * w + c, t0, class, rgb) };
                                }
                            } else {
                                let (vk0, dvk) = (eye * paint.k, t0 * paint.k);
                                let uk = u * paint.k;
                                let map = tex.map(paint.tex);
                                for (row, &y) in (r..end).zip(&row_y[r..end]) {
                                    let vk = vk0 - y * dvk;
                                    let k = (kb * texel(map, uk + 0.37 * vk, vk)) >> 8;
                                    // SAFETY: row < h = s.key.len() and c < w (checked above), so the pixel is in the frame
                                    unsafe { out.put(row * w + c, t0, class, paint.rgb(k)) };
                                }
                            }
                        }
                        _ => {
                            let light = if face == FACE_TOP { 1.0 } else { 0.55 };
                            let (ax, bx) = (pose.x * paint.k, dir[0] * paint.k);
                            let (ay, by) = (pose.y * paint.k, dir[1] * paint.k);
                            let map = tex.map(paint.tex);
                            for (row, &t) in depths[r..end].iter().enumerate() {
                                let kb = fx(light / (1.0 + FALLOFF * t));
                                let k =
                                    if paint.tex == 0 { kb } else { (kb * texel(map, ax + t * bx, ay + t * by)) >> 8 };
                                // SAFETY: row < h = s.key.len() and c < w (checked above), so the pixel is in the frame
                                unsafe { out.put((r + row) * w + c, t, class, paint.rgb(k)) };
                            }
                        }
                    }
                }
            }
            r = end;
        }
    }
}

/// Where `t` is nearer than `depth`, sets the depth to `t` and the key to `key` (a face at one
/// depth over a run of rows).
#[inline(always)]
fn depth_test(depth: &mut [f32], keys: &mut [u32], t: f32, key: u32) {
    let n = depth.len().min(keys.len());
    let (depth, keys) = (&mut depth[..n], &mut keys[..n]);
    let mut i = 0;
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        // SAFETY: SSE2 is part of the x86-64 baseline; every access is at i..i + 4 <= n
        unsafe {
            let (tv, kv) = (_mm_set1_ps(t), _mm_set1_epi32(key as i32));
            while i + 4 <= n {
                let dp = depth.as_mut_ptr().add(i);
                let kp = keys.as_mut_ptr().add(i) as *mut __m128i;
                let d = _mm_loadu_ps(dp);
                let m = _mm_cmplt_ps(tv, d);
                _mm_storeu_ps(dp, _mm_or_ps(_mm_and_ps(m, tv), _mm_andnot_ps(m, d)));
                let mi = _mm_castps_si128(m);
                let k = _mm_loadu_si128(kp);
                _mm_storeu_si128(kp, _mm_or_si128(_mm_and_si128(mi, kv), _mm_andnot_si128(mi, k)));
                i += 4;
            }
        }
    }
    for (d, k) in depth[i..].iter_mut().zip(&mut keys[i..]) {
        if t < *d {
            *d = t;
            *k = key;
        }
    }
}

/// The end of the run of equal keys that starts at row `r`.
#[inline(always)]
fn run_end(keys: &[u32], r: usize) -> usize {
    let key = keys[r];
    r + 1 + keys[r + 1..].iter().take_while(|&&k| k == key).count()
}

/// Per accel cell: the room index shared by every room-grid cell in the cell and in a ring of one
/// room cell around it (so that a point anywhere in the cell, give or take rounding, has that
/// room), or `MIXED`. Room cells outside the grid count as `NO_ROOM`, as `Scene::room_index` says.
fn cell_rooms(scene: &Scene) -> Vec<u16> {
    let ratio = ACCEL_CELL / ROOM_CELL;
    let n = ratio.round() as i64;
    let mut out = vec![MIXED; scene.accel_nx * scene.accel_ny];
    if (ratio - n as f32).abs() > 1e-4 || n < 1 {
        return out;
    }
    let room_at = |gx: i64, gy: i64| -> u8 {
        if gx < 0 || gy < 0 || gx >= scene.room_nx as i64 || gy >= scene.room_ny as i64 {
            NO_ROOM
        } else {
            scene.room_grid.get(gy as usize * scene.room_nx + gx as usize).copied().unwrap_or(NO_ROOM)
        }
    };
    for (i, cell) in out.iter_mut().enumerate() {
        let (ax, ay) = ((i % scene.accel_nx) as i64, (i / scene.accel_nx) as i64);
        let first = room_at(ax * n, ay * n);
        let uniform = (ay * n - 1..=ay * n + n).all(|gy| (ax * n - 1..=ax * n + n).all(|gx| room_at(gx, gy) == first));
        if uniform {
            *cell = u16::from(first);
        }
    }
    out
}

/// Distance falloff of the light, so that depth reads in the image.
const FALLOFF: f32 = 0.045;

/// A brightness in [0, 1] as 1/256 units.
#[inline(always)]
fn fx(k: f32) -> u32 {
    (k * 256.0) as u32
}

/// Texels per side of a pattern texture; one texture spans two pattern periods.
const TEX: usize = 64;

/// Brightness textures of the patterns, built once.
struct Textures {
    /// One `TEX * TEX` map per pattern (plain first) of brightness factors 1..=256 (1/256 units).
    maps: Vec<[u16; TEX * TEX]>,
}

impl Textures {
    fn build() -> Textures {
        let mk = |f: &dyn Fn(usize, usize) -> f32| -> [u16; TEX * TEX] {
            std::array::from_fn(|i| u16::from((f(i % TEX, i / TEX).clamp(0.0, 1.0) * 255.0) as u8) + 1)
        };
        let half = TEX / 2;
        Textures {
            maps: vec![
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

    /// The map of pattern `tex` (plain, all 256, for an unknown pattern).
    #[inline(always)]
    fn map(&self, tex: u8) -> &[u16; TEX * TEX] {
        self.maps.get(usize::from(tex)).unwrap_or(&self.maps[0])
    }
}

/// The brightness factor (1/256 units) of a texture map at texel coordinates (x, y).
#[inline(always)]
fn texel(map: &[u16; TEX * TEX], x: f32, y: f32) -> u32 {
    u32::from(map[texel_index(x, y)])
}

/// The index in a texture of the texel at (x, y), wrapping: adding 1.5 * 2^23 leaves the nearest
/// integer in the low mantissa bits (exact for |x| < 2^22), which costs less than a conversion.
#[inline(always)]
fn texel_index(x: f32, y: f32) -> usize {
    const MAGIC: f32 = 12_582_912.0;
    let x = (x + MAGIC).to_bits() as usize & (TEX - 1);
    let y = (y + MAGIC).to_bits() as usize & (TEX - 1);
    y * TEX + x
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
    use crate::category::{CLASS_DOOR, CLASS_WALL, Category};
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

    /// A brute-force per-pixel 3-D ray caster: every box, the floor and the ceiling, nearest hit.
    fn reference(scene: &Scene, cam: &Camera, pose: Pose) -> (Vec<f32>, Vec<u8>) {
        let foc = cam.focal();
        let (fwd, right) = pose.axes();
        let (w, h) = (cam.width, cam.height);
        let eye = cam.eye_height;
        let mut depth = vec![0.0; w * h];
        let mut class = vec![0; w * h];
        for row in 0..h {
            let y = (row as f32 + 0.5 - h as f32 / 2.0) / foc;
            for col in 0..w {
                let x = (col as f32 + 0.5 - w as f32 / 2.0) / foc;
                let d = [fwd[0] + x * right[0], fwd[1] + x * right[1]];
                let (mut best, mut best_class) = (FAR, CLASS_NONE);
                let plane = if y > 0.0 {
                    Some((eye / y, CLASS_FLOOR))
                } else if y < 0.0 {
                    Some(((scene.wall_height - eye) / -y, CLASS_CEILING))
                } else {
                    None
                };
                if let Some((t, c)) = plane {
                    best = t;
                    let room = scene.room_index(pose.x + t * d[0], pose.y + t * d[1]);
                    best_class = if room == NO_ROOM { CLASS_NONE } else { c };
                }
                for b in &scene.boxes {
                    let mut t_in = f32::NEG_INFINITY;
                    let mut t_out = f32::INFINITY;
                    let mut miss = false;
                    for (o, dd, lo, hi) in [
                        (pose.x, d[0], b.min[0], b.max[0]),
                        (pose.y, d[1], b.min[1], b.max[1]),
                        (eye, -y, b.min[2], b.max[2]),
                    ] {
                        if dd == 0.0 {
                            miss |= o < lo || o > hi;
                        } else {
                            let (a, c) = ((lo - o) / dd, (hi - o) / dd);
                            t_in = t_in.max(a.min(c));
                            t_out = t_out.min(a.max(c));
                        }
                    }
                    if !miss && t_in < t_out && t_in > NEAR && t_in < best {
                        best = t_in;
                        best_class = b.class;
                    }
                }
                depth[row * w + col] = best;
                class[row * w + col] = best_class;
            }
        }
        (depth, class)
    }

    #[test]
    fn the_column_renderer_agrees_with_a_per_pixel_ray_caster() {
        use crate::episode::World;
        use rand::{Rng, SeedableRng};
        use rand_chacha::ChaCha8Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut pixels, mut class_diff, mut depth_diff) = (0usize, 0usize, 0usize);
        for seed in 0..4 {
            let world = World::new(crate::procgen::generate(seed)).unwrap();
            let free: Vec<State> = world.nav().free_states().collect();
            for cam in [Camera::default(), Camera { width: 41, height: 23, hfov_deg: 75.0, eye_height: 1.1 }] {
                let r = Renderer::new(world.scene().clone(), cam);
                let mut f = Frame::new(1, 1);
                for k in 0..40 {
                    let s = free[rng.random_range(0..free.len())];
                    let mut pose = Pose::from(s);
                    if k % 2 == 1 {
                        pose.yaw = rng.random_range(0.0..std::f32::consts::TAU);
                    }
                    r.render(pose, &mut f);
                    let (depth, class) = reference(world.scene(), &cam, pose);
                    for p in 0..depth.len() {
                        pixels += 1;
                        class_diff += usize::from(f.semantic[p] != class[p]);
                        depth_diff += usize::from((f.depth[p] - depth[p]).abs() > 1e-4 * depth[p].max(1.0));
                    }
                }
            }
        }
        assert!(pixels > 100_000);
        // only pixels whose ray grazes an edge shared by two boxes may disagree
        assert!(class_diff * 10_000 <= pixels, "{class_diff} of {pixels} pixels differ in class");
        assert!(depth_diff * 10_000 <= pixels, "{depth_diff} of {pixels} pixels differ in depth");
        eprintln!("class differs at {class_diff}, depth at {depth_diff} of {pixels} pixels");
    }

    #[test]
    fn the_vector_depth_test_matches_the_scalar_one() {
        use rand::{Rng, SeedableRng};
        use rand_chacha::ChaCha8Rng;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut changed = 0;
        for n in 0..40 {
            let depth: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..4.0)).collect();
            let keys: Vec<u32> = (0..n).map(|_| rng.random::<u32>()).collect();
            let (t, key) = (rng.random_range(0.0..4.0), rng.random::<u32>());
            let (mut d, mut k) = (depth.clone(), keys.clone());
            depth_test(&mut d, &mut k, t, key);
            for i in 0..n {
                let nearer = t < depth[i];
                assert_eq!(d[i].to_bits(), if nearer { t } else { depth[i] }.to_bits());
                assert_eq!(k[i], if nearer { key } else { keys[i] });
                changed += usize::from(nearer);
            }
        }
        assert!(changed > 100);
    }

    #[test]
    fn semantics_and_counts_agree_with_full_frames_in_generated_houses() {
        use crate::episode::World;
        let world = World::new(crate::procgen::generate(5)).unwrap();
        let r = Renderer::new(world.scene().clone(), Camera::default());
        let mut f = Frame::new(64, 64);
        let mut sem = vec![0; 64 * 64];
        let mut seen = 0;
        for s in world.nav().free_states().step_by(37) {
            let pose = Pose::from(s);
            r.render(pose, &mut f);
            r.render_semantic(pose, &mut sem);
            assert_eq!(sem, f.semantic);
            for class in [
                CLASS_WALL,
                Category::Bed.class_id(),
                Category::Sofa.class_id(),
                Category::DiningChair.class_id(),
                CLASS_DOOR,
            ] {
                let n = f.semantic.iter().filter(|&&c| c == class).count() as u32;
                assert_eq!(r.count_class(pose, class), n);
                seen += usize::from(n > 0);
            }
            assert!(f.depth.iter().all(|d| d.is_finite() && *d > 0.0));
        }
        assert!(seen > 20);
    }
}
