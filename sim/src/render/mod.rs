//! The CPU renderer: RGB, depth and semantics of first-person views.
//!
//! Every surface in a cogmap house is a vertical extrusion (axis-aligned boxes) and the camera
//! never pitches, so each image column is one 2-D ray through the floor plan. The ray collects
//! the boxes it crosses until the first floor-to-ceiling box (a wall), which hides everything
//! behind it: for views along an axis (every view of an episode) box by box, eight columns at a
//! time (`quarter`), for other views by walking the scene's bucket grid (DDA). Each collected
//! box covers one contiguous run of rows in the column (its front face, then its top or bottom
//! face), which is depth-tested against a per-column row buffer that starts as floor and
//! ceiling. Shading then fills each run of rows from its winner: a face-dependent light,
//! distance falloff and a procedural surface pattern.
//!
//! Speed comes from doing per column or per run whatever does not change per pixel, and from
//! vector kernels (`lanes`: SSE2, or AVX2 when the CPU has it, and a portable fallback) for what
//! does: a column is shaded top to bottom into a column-major scratch frame (depth, and colour
//! with the class in the top byte), the rooms under floor and ceiling pixels are looked up eight at
//! a time, and one transpose at the end writes the row-major frame. All kernels give identical
//! bytes.
//!
//! A column that crosses the same boxes at the same depths as the column before it (a face
//! square to the view, common since the agent turns in quarter turns) keeps that column's rows
//! and only shades them again.

mod lanes;
mod line;
mod quarter;
mod shade;

use std::cell::RefCell;
use std::sync::Arc;

pub use lanes::Simd;
#[cfg(target_arch = "x86_64")]
use lanes::{Avx2, Sse2};
use lanes::{Lanes, Scalar};
use line::Lined;

use crate::category::{CLASS_CEILING, ClassId};
use crate::house::{Material, Pattern};
use crate::nav::State;
use crate::scene::Scene;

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

    /// `validate`, and that the eye is below the ceiling of a house whose walls are
    /// `wall_height` m high (above it the ceiling would lie below the horizon, at negative depth).
    pub fn validate_in(&self, wall_height: f32) -> Result<(), String> {
        self.validate()?;
        if !wall_height.is_finite() || self.eye_height >= wall_height {
            return Err(format!(
                "eye height {} m must be below the house's ceiling at {wall_height} m",
                self.eye_height
            ));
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

/// Slack after every per-row table and column buffer: kernels write whole vectors from the start
/// of a run of rows, up to `PAD - 1` entries past its end (a later run, or the next column,
/// overwrites them).
const PAD: usize = 8;

/// A box the column ray crosses: entry and exit depth and the entry face.
#[derive(Clone, Copy)]
struct Crossing {
    index: u32,
    t_in: f32,
    t_out: f32,
    face: u32,
    /// The rows of its top or bottom face and of its front face, each as `first | end << 16`
    /// (rows `first..end`, empty where it shows no such face; see `Renderer::crossing_rows`).
    rows: [u32; 2],
}

#[derive(Default)]
struct Scratch {
    /// Every column's crossings, column after column (after the grid walk) or in a fixed number
    /// of slots per column (after the box-major trace); `spans` says where.
    crossings: Vec<Crossing>,
    /// Per box: the column in which it was last collected, so that a box bucketed in many cells
    /// is tested once per column.
    stamp: Vec<u32>,
    column: u32,
    /// Per column: the ray's direction, and where its crossings are in `crossings`.
    dirs: Vec<[f32; 2]>,
    spans: Vec<(u32, u32)>,
    /// The winner of each row of the current column (`stride + PAD`: `run_ends` reads a whole
    /// vector past the last vector of rows).
    key: Lined<u32>,
    /// Bit `r` of each column's run ends: row `r` is the last of its run.
    ends: Vec<u64>,
    /// The room under each floor or ceiling row of the current column (`h + PAD`).
    rooms: Lined<u32>,
    /// The frame, column-major (`w * stride + PAD`): depth, and colour `0xCCBBGGRR` with the
    /// class in the top byte.
    depth: Lined<f32>,
    pix: Lined<u32>,
    /// Entries from one column to the next: the height rounded up to whole vectors of rows.
    stride: usize,
    /// The box-major trace's buffers.
    quarter: quarter::QuarterScratch,
}

impl Scratch {
    fn fit(&mut self, w: usize, h: usize, boxes: usize) {
        if self.stamp.len() < boxes {
            self.stamp.resize(boxes, 0);
        }
        self.stride = h.div_ceil(PAD) * PAD;
        self.key.resize(self.stride + PAD, 0);
        self.ends.resize(h.div_ceil(64), 0);
        self.rooms.resize(h + PAD, 0);
        self.depth.resize(w * self.stride + PAD, 0.0);
        self.pix.resize(w * self.stride + PAD, 0);
    }
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

/// A material prepared for shading.
#[derive(Clone, Copy, Debug)]
struct Paint {
    /// The colour's channels.
    rgb: [u8; 3],
    /// Pattern texture (0 for plain).
    tex: u8,
    /// Texels per metre.
    k: f32,
}

impl Paint {
    const BLACK: Paint = Paint { rgb: [0; 3], tex: 0, k: 0.0 };

    fn of(m: &Material) -> Paint {
        let tex = match m.pattern {
            Pattern::Plain => 0,
            Pattern::Stripes => 1,
            Pattern::Checker => 2,
            Pattern::Noise => 3,
            Pattern::Planks => 4,
        };
        Paint { rgb: m.color, tex, k: (shade::TEX / 2) as f32 / m.scale }
    }
}

/// Per box: what the column rays and the shading need, packed.
#[derive(Clone, Copy, Debug)]
struct BoxInfo {
    z0: f32,
    z1: f32,
    room_faced: bool,
    class: ClassId,
    paint: Paint,
}

/// The kernels a renderer runs, with the token that proves the CPU has them.
#[derive(Clone, Copy, Debug)]
enum Kernels {
    Scalar(Scalar),
    #[cfg(target_arch = "x86_64")]
    Sse2(Sse2),
    #[cfg(target_arch = "x86_64")]
    Avx2(Avx2),
}

impl Kernels {
    fn new(simd: Simd) -> Kernels {
        match simd.supported() {
            #[cfg(target_arch = "x86_64")]
            Simd::Avx2 => Avx2::new().map_or(Kernels::Sse2(Sse2::new()), Kernels::Avx2),
            #[cfg(target_arch = "x86_64")]
            Simd::Sse2 => Kernels::Sse2(Sse2::new()),
            _ => Kernels::Scalar(Scalar),
        }
    }

    fn simd(self) -> Simd {
        match self {
            Kernels::Scalar(_) => Simd::Scalar,
            #[cfg(target_arch = "x86_64")]
            Kernels::Sse2(_) => Simd::Sse2,
            #[cfg(target_arch = "x86_64")]
            Kernels::Avx2(_) => Simd::Avx2,
        }
    }
}

/// Cell size of the grid the column rays walk.
const GRID_CELL: f32 = 1.0;

/// A box in a grid cell: what a column ray tests it with.
#[derive(Clone, Copy, Debug)]
struct Item {
    /// Footprint: min x, min y, max x, max y.
    fp: [f32; 4],
    index: u32,
    /// Whether it reaches from floor to ceiling.
    full: bool,
}

/// The boxes bucketed by `GRID_CELL` cells of the floor plan, each cell's in box order. The grid
/// has one cell of margin on every side (cell `(gx, gy)` starts at `(gx - 1, gy - 1) * GRID_CELL`),
/// so that the parts of boxes that stick out of the floor plan (the outer walls' thickness) lie in
/// cells of their own, which a ray from outside the house walks through.
#[derive(Clone, Debug)]
struct Grid {
    nx: usize,
    ny: usize,
    /// Each cell's items: `items[start..end]`.
    cells: Vec<(u32, u32)>,
    items: Vec<Item>,
}

impl Grid {
    fn new(scene: &Scene) -> Grid {
        let nx = (scene.width / GRID_CELL).ceil().max(1.0) as usize + 2;
        let ny = (scene.depth / GRID_CELL).ceil().max(1.0) as usize + 2;
        let mut buckets: Vec<Vec<Item>> = vec![Vec::new(); nx * ny];
        for (bi, b) in scene.boxes.iter().enumerate() {
            let cell = |v: f32, n: usize| (((v / GRID_CELL).floor() + 1.0).max(0.0) as usize).min(n - 1);
            let (x0, y0, x1, y1) = (cell(b.min[0], nx), cell(b.min[1], ny), cell(b.max[0], nx), cell(b.max[1], ny));
            let item = Item {
                fp: [b.min[0], b.min[1], b.max[0], b.max[1]],
                index: bi as u32,
                full: b.full_height(scene.wall_height),
            };
            for gy in y0..=y1 {
                for gx in x0..=x1 {
                    buckets[gy * nx + gx].push(item);
                }
            }
        }
        let mut cells = Vec::with_capacity(buckets.len());
        let mut items = Vec::new();
        for b in &buckets {
            let start = items.len() as u32;
            items.extend_from_slice(b);
            cells.push((start, items.len() as u32));
        }
        Grid { nx, ny, cells, items }
    }
}

/// Renders views of one scene with one camera.
#[derive(Clone, Debug)]
pub struct Renderer {
    scene: Arc<Scene>,
    camera: Camera,
    focal: f32,
    kernels: Kernels,
    /// Per column (`w + PAD`): the ray's right offset per unit of forward depth.
    col_x: Lined<f32>,
    /// Per row (`h + PAD`): the ray's downward slope per unit of forward depth, and its inverse.
    row_y: Lined<f32>,
    inv_row_y: Lined<f32>,
    /// Per row (`h + PAD`): the depth of the floor (rows below the horizon) or the ceiling (above).
    plane_depth: Lined<f32>,
    /// Per row (`h + PAD`): the brightness (0..=255) of the floor or ceiling at `plane_depth`.
    plane_bright: Lined<u32>,
    /// Per row (`h + PAD`): floor or ceiling.
    plane_key: Lined<u32>,
    /// Per row (`h + PAD`): the ceiling's pixel there.
    ceiling_pix: Lined<u32>,
    /// The boxes bucketed for the column rays.
    grid: Grid,
    /// The boxes' footprints and the column rays for the box-major trace of views along an axis.
    foot: quarter::Footprints,
    axis_views: Vec<quarter::AxisView>,
    boxes: Vec<BoxInfo>,
    /// Per room: floor and wall paint.
    floor_paint: Vec<Paint>,
    wall_paint: Vec<Paint>,
    /// The scene's room grid, then `NO_ROOM` padding (read at `room_grid.len() - PAD` for points
    /// outside the grid).
    room_grid: Vec<u8>,
    /// Per room: a rectangle of room-grid cells (min x, min y, max x, max y, inclusive; empty if
    /// min > max) that holds only that room, so that a run of floor rows whose nearest and
    /// farthest points lie in it lies wholly in that room.
    room_rects: Vec<[i32; 4]>,
}

const NEAR: f32 = 0.02;
const FAR: f32 = 1.0e4;

/// Per room of `scene`: the largest rectangle of room-grid cells of that room only that peeling
/// the room's bounding box side by side finds (see `Renderer::room_rects`).
fn room_rects(scene: &Scene) -> Vec<[i32; 4]> {
    let (nx, ny) = (scene.room_nx, scene.room_ny);
    let grid = &scene.room_grid;
    let rooms = scene.floors.len().min(usize::from(crate::scene::NO_ROOM));
    let mut rects = vec![[0, 0, -1, -1]; rooms];
    if grid.len() < nx * ny {
        return rects;
    }
    let mut bbox = vec![[usize::MAX, usize::MAX, 0, 0]; rooms];
    let mut seen = vec![false; rooms];
    for gy in 0..ny {
        for (gx, &room) in grid[gy * nx..(gy + 1) * nx].iter().enumerate() {
            if let Some(b) = bbox.get_mut(usize::from(room)) {
                *b = [b[0].min(gx), b[1].min(gy), b[2].max(gx), b[3].max(gy)];
                seen[usize::from(room)] = true;
            }
        }
    }
    for (room, (rect, b)) in rects.iter_mut().zip(&bbox).enumerate() {
        if !seen[room] {
            continue;
        }
        let only = |x0: usize, y0: usize, x1: usize, y1: usize| {
            (y0..=y1).all(|gy| grid[gy * nx + x0..=gy * nx + x1].iter().all(|&c| usize::from(c) == room))
        };
        let [mut x0, mut y0, mut x1, mut y1] = *b;
        // peel every side whose edge holds another room until none does
        loop {
            if x0 > x1 || y0 > y1 {
                break;
            }
            let before = [x0, y0, x1, y1];
            if !only(x0, y0, x0, y1) {
                x0 += 1;
            } else if !only(x1, y0, x1, y1) {
                x1 -= 1;
            } else if !only(x0, y0, x1, y0) {
                y0 += 1;
            } else if !only(x0, y1, x1, y1) {
                y1 -= 1;
            }
            // (an edge that is one column or row is tested as the min side first, so a max side
            // never passes below its min side)
            if before == [x0, y0, x1, y1] {
                break;
            }
        }
        if x0 <= x1 && y0 <= y1 && only(x0, y0, x1, y1) {
            *rect = [x0 as i32, y0 as i32, x1 as i32, y1 as i32];
        }
    }
    rects
}

/// Extends a per-row table by `PAD` copies of its last entry.
fn padded<T: Copy + Default>(mut v: Vec<T>) -> Lined<T> {
    let last = v.last().copied().unwrap_or_default();
    v.extend(std::iter::repeat_n(last, PAD));
    Lined::from_slice(&v)
}

impl Renderer {
    /// A renderer for a scene and camera (see `Camera::validate` for the supported range), with
    /// the fastest kernels this CPU runs.
    pub fn new(scene: Arc<Scene>, camera: Camera) -> Renderer {
        let focal = camera.focal();
        let (w, h) = (camera.width as f32, camera.height as f32);
        let col_x: Vec<f32> = (0..camera.width).map(|c| (c as f32 + 0.5 - w / 2.0) / focal).collect();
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
        let ceiling_pix = plane_bright.iter().map(|&k| pixel(ceiling.rgb, k, CLASS_CEILING)).collect();
        let grid = Grid::new(&scene);
        let foot = quarter::Footprints::new(&scene);
        let boxes = scene
            .boxes
            .iter()
            .map(|b| BoxInfo {
                z0: b.min[2],
                z1: b.max[2],
                room_faced: b.room_faced,
                class: b.class,
                paint: Paint::of(&b.material),
            })
            .collect();
        let floor_paint = scene.floors.iter().map(Paint::of).collect();
        let wall_paint = scene.walls.iter().map(Paint::of).collect();
        let room_rects = room_rects(&scene);
        let mut room_grid = scene.room_grid.clone();
        room_grid.extend([crate::scene::NO_ROOM; PAD]);
        let axis_views = quarter::axis_views(&col_x);
        Renderer {
            scene,
            camera,
            axis_views,
            focal,
            kernels: Kernels::new(Simd::detect()),
            col_x: padded(col_x),
            row_y: padded(row_y),
            inv_row_y: padded(inv_row_y),
            plane_depth: padded(plane_depth),
            plane_bright: padded(plane_bright),
            plane_key: padded(plane_key),
            ceiling_pix: padded(ceiling_pix),
            grid,
            foot,
            boxes,
            floor_paint,
            wall_paint,
            room_grid,
            room_rects,
        }
    }

    /// The same renderer with other kernels (`simd` if this CPU runs it, else the fastest it
    /// does); every choice renders identical bytes.
    pub fn with_simd(mut self, simd: Simd) -> Renderer {
        self.kernels = Kernels::new(simd);
        self
    }

    /// The kernels in use.
    pub fn simd(&self) -> Simd {
        self.kernels.simd()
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
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            s.fit(w, h, self.boxes.len());
            match self.kernels {
                Kernels::Scalar(l) => {
                    self.columns_any::<_, true>(l, pose, s);
                    shade::write_frame(s, w, h, frame);
                }
                #[cfg(target_arch = "x86_64")]
                Kernels::Sse2(l) => {
                    self.columns_any::<_, true>(l, pose, s);
                    shade::write_frame(s, w, h, frame);
                }
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the token proves that this CPU has AVX2
                Kernels::Avx2(l) => unsafe { self.render_avx2(l, pose, s, frame) },
            }
        });
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn render_avx2(&self, l: Avx2, pose: Pose, s: &mut Scratch, frame: &mut Frame) {
        if self.camera.height == 64 {
            self.columns::<_, true, 64>(l, pose, s);
        } else {
            self.columns_avx2_any(l, pose, s);
        }
        let (w, h) = (self.camera.width, self.camera.height);
        if (w, h) == (64, 64) && s.stride == 64 {
            shade::write_frame_avx2::<64, 64>(s, w, h, frame);
        } else {
            shade::write_frame_avx2::<0, 0>(s, w, h, frame);
        }
    }

    /// `columns` in colour for any height, out of line: `render_avx2` then holds one copy of
    /// the column loop (for 64 rows), not two (24 KiB of code instead of 41).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline(never)]
    fn columns_avx2_any(&self, l: Avx2, pose: Pose, s: &mut Scratch) {
        self.columns::<_, true, 0>(l, pose, s);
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
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            s.fit(w, h, self.boxes.len());
            match self.kernels {
                Kernels::Scalar(l) => self.columns_any::<_, false>(l, pose, s),
                #[cfg(target_arch = "x86_64")]
                Kernels::Sse2(l) => self.columns_any::<_, false>(l, pose, s),
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the token proves that this CPU has AVX2
                Kernels::Avx2(l) => unsafe { self.semantic_avx2(l, pose, s) },
            }
            shade::write_semantic(s, w, h, out);
        });
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn semantic_avx2(&self, l: Avx2, pose: Pose, s: &mut Scratch) {
        self.columns_any::<_, false>(l, pose, s);
    }

    /// The number of pixels of a class in one view (the size of an attention mask). Only box
    /// classes count (objects, walls, doors), not floor or ceiling.
    pub fn count_class(&self, pose: Pose, class: ClassId) -> u32 {
        let (w, h) = (self.camera.width, self.camera.height);
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            s.fit(w, h, self.boxes.len());
            match self.kernels {
                Kernels::Scalar(l) => self.count::<_>(l, pose, class, s),
                #[cfg(target_arch = "x86_64")]
                Kernels::Sse2(l) => self.count::<_>(l, pose, class, s),
                #[cfg(target_arch = "x86_64")]
                // SAFETY: the token proves that this CPU has AVX2
                Kernels::Avx2(l) => unsafe { self.count_avx2(l, pose, class, s) },
            }
        })
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn count_avx2(&self, l: Avx2, pose: Pose, class: ClassId, s: &mut Scratch) -> u32 {
        self.count::<_>(l, pose, class, s)
    }

    #[inline(always)]
    fn count<L: Lanes>(&self, l: L, pose: Pose, class: ClassId, s: &mut Scratch) -> u32 {
        let h = self.camera.height;
        let mut n = 0;
        self.trace(pose, s);
        for &(a, b) in &s.spans {
            let crossings = &s.crossings[a as usize..b as usize];
            // a column without a box of the class cannot contribute
            if !crossings.iter().any(|x| self.boxes[x.index as usize].class == class) {
                continue;
            }
            let (depth, key) = (&mut s.depth[..h + PAD], &mut s.key[..]);
            self.fill_rows(l, h, crossings, depth, key);
            n += key[..h]
                .iter()
                .filter(|&&key| key < KEY_CEILING && self.boxes[(key >> 2) as usize].class == class)
                .count() as u32;
        }
        n
    }

    /// The 4 cross-views of a state: front, right, back, left.
    pub fn render_cross_views(&self, state: State, frames: &mut [Frame; 4]) {
        for (k, f) in frames.iter_mut().enumerate() {
            let heading = (usize::from(state.heading) + [0, 3, 2, 1][k]) % 4;
            self.render(State { heading: heading as u8, ..state }.into(), f);
        }
    }

    /// Traces and shades every column into the scratch frame (colour too if `RGB`); `H` is the
    /// camera height, or 0 for any height (a known height lets the compiler unroll the per-row
    /// loops and drop their bounds checks).
    #[inline(always)]
    fn columns<L: Lanes, const RGB: bool, const H: usize>(&self, l: L, pose: Pose, s: &mut Scratch) {
        let (w, h) = (self.camera.width, if H == 0 { self.camera.height } else { H });
        let tex = shade::textures();
        let hint = self.room_hint(pose);
        self.trace(pose, s);
        for c in 0..w {
            let Scratch { crossings, dirs, spans, key, ends, rooms, depth, pix, stride, .. } = s;
            let (dir, (a, b)) = (dirs[c], spans[c]);
            let o = c * *stride;
            // a column that crosses the same boxes at the same depths as the column before it
            // (a face square to the view: common, since the agent turns in quarter turns) has the
            // same rows: its keys and run ends are still in `key` and `ends`
            let same = c > 0 && {
                let (pa, pb) = spans[c - 1];
                same_crossings(&crossings[pa as usize..pb as usize], &crossings[a as usize..b as usize])
            };
            let crossings = &crossings[a as usize..b as usize];
            let (key, rooms, ends) = (&mut key[..*stride + PAD], &mut rooms[..h + PAD], &mut ends[..h.div_ceil(64)]);
            if same {
                let n = h.div_ceil(L::N) * L::N;
                // vector copies: a fixed count the compiler unrolls, where `copy_within` calls
                // into libc
                let (before, here) = depth.split_at_mut(o);
                let prev = &before[o - *stride..o - *stride + n];
                for (d, p) in here[..n].chunks_exact_mut(L::N).zip(prev.chunks_exact(L::N)) {
                    l.store(d, l.load(p));
                }
            } else {
                self.fill_rows(l, h, crossings, &mut depth[o..o + h + PAD], key);
                shade::run_ends(l, key, h, ends);
            }
            let (depth, pix) = (&depth[o..o + h + PAD], &mut pix[o..o + h + PAD]);
            self.shade_column::<L, RGB>(l, h, pose, dir, tex, key, ends, depth, rooms, pix, hint);
        }
    }

    /// `columns` for this camera, specialised for the common 64-row height.
    #[inline(always)]
    fn columns_any<L: Lanes, const RGB: bool>(&self, l: L, pose: Pose, s: &mut Scratch) {
        if self.camera.height == 64 {
            self.columns::<L, RGB, 64>(l, pose, s);
        } else {
            self.columns::<L, RGB, 0>(l, pose, s);
        }
    }

    /// Records each box every column ray crosses in front of the first full-height box, in box
    /// order (into `s.crossings`, `s.spans`; the depth test then lets the lowest box index win
    /// a tie, and needs no sort by depth): box by box for views along an axis (see
    /// `quarter`), else by walking the bucket grid along each ray.
    #[inline(always)]
    fn trace(&self, pose: Pose, s: &mut Scratch) {
        match self.kernels {
            Kernels::Scalar(l) => self.trace_base(l, pose, s),
            #[cfg(target_arch = "x86_64")]
            Kernels::Sse2(l) => self.trace_base(l, pose, s),
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the token proves that this CPU has AVX2
            Kernels::Avx2(l) => unsafe { self.trace_avx2(l, pose, s) },
        }
    }

    /// `trace` for the x86-64 baseline (kept out of line: inlined into the kernels' column loop,
    /// it makes the SSE2 code slower).
    #[inline(never)]
    fn trace_base<L: Lanes>(&self, l: L, pose: Pose, s: &mut Scratch) {
        if !self.trace_quarter(l, pose, s) {
            self.trace_columns(pose, s);
        }
    }

    /// `trace` compiled with AVX2 (three-operand forms: fewer register copies).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    #[inline(never)]
    fn trace_avx2(&self, l: Avx2, pose: Pose, s: &mut Scratch) {
        if !self.trace_quarter(l, pose, s) {
            self.trace_columns(pose, s);
        }
    }

    /// The walk of `trace`.
    #[inline(always)]
    fn trace_columns(&self, pose: Pose, s: &mut Scratch) {
        let grid = &self.grid;
        let (fwd, right) = pose.axes();
        let Scratch { crossings, stamp, column, dirs, spans, .. } = s;
        let stamp = &mut stamp[..];
        crossings.clear();
        dirs.clear();
        spans.clear();
        let (gx0, gy0) = (i64::from(ifloor(pose.x / GRID_CELL)) + 1, i64::from(ifloor(pose.y / GRID_CELL)) + 1);
        let (nx, ny) = (grid.nx as i64, grid.ny as i64);
        let inside = gx0 >= 0 && gy0 >= 0 && gx0 < nx && gy0 < ny;
        let next_bound = |g: i64, step: i64| (g - 1 + i64::from(step > 0)) as f32 * GRID_CELL;
        for &cx in &self.col_x[..self.camera.width] {
            let dir = [fwd[0] + cx * right[0], fwd[1] + cx * right[1]];
            dirs.push(dir);
            *column = column.wrapping_add(1);
            if *column == 0 {
                stamp.fill(0);
                *column = 1;
            }
            let col = *column;
            let start = crossings.len();
            let inv = [1.0 / dir[0], 1.0 / dir[1]];
            let mut t_wall = FAR;
            // DDA over the bucket grid
            let (mut gx, mut gy) = (gx0, gy0);
            let step_x: i64 = if dir[0] > 0.0 { 1 } else { -1 };
            let step_y: i64 = if dir[1] > 0.0 { 1 } else { -1 };
            let mut t_max_x = if dir[0] != 0.0 { (next_bound(gx, step_x) - pose.x) * inv[0] } else { FAR };
            let mut t_max_y = if dir[1] != 0.0 { (next_bound(gy, step_y) - pose.y) * inv[1] } else { FAR };
            let t_delta_x = if dir[0] != 0.0 { GRID_CELL * inv[0].abs() } else { FAR };
            let t_delta_y = if dir[1] != 0.0 { GRID_CELL * inv[1].abs() } else { FAR };
            let mut t_enter = 0.0f32;
            if inside {
                // inside the grid: walk until the ray leaves it (it cannot come back)
                let mut cell = (gy * nx + gx) as usize;
                let mut left_x = if step_x > 0 { nx - 1 - gx } else { gx };
                let mut left_y = if step_y > 0 { ny - 1 - gy } else { gy };
                let (dcx, dcy) = (step_x as isize, (step_y * nx) as isize);
                loop {
                    self.visit(pose, inv, col, cell, &mut t_wall, stamp, crossings);
                    if t_max_x < t_max_y {
                        if left_x == 0 {
                            break;
                        }
                        left_x -= 1;
                        t_enter = t_max_x;
                        t_max_x += t_delta_x;
                        cell = cell.wrapping_add_signed(dcx);
                    } else {
                        if left_y == 0 {
                            break;
                        }
                        left_y -= 1;
                        t_enter = t_max_y;
                        t_max_y += t_delta_y;
                        cell = cell.wrapping_add_signed(dcy);
                    }
                    if t_enter > t_wall || t_enter >= FAR {
                        break;
                    }
                }
            } else {
                // a ray starting outside the grid walks in until it enters it (or never does);
                // a ray that is not finite (a pose that is not) stops at once: its grid steps
                // would never reach the grid or `FAR`
                loop {
                    if !(t_enter <= t_wall && t_enter < FAR) {
                        break;
                    }
                    if gx >= 0 && gy >= 0 && gx < nx && gy < ny {
                        let cell = (gy * nx + gx) as usize;
                        self.visit(pose, inv, col, cell, &mut t_wall, stamp, crossings);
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
            }
            // few crossings per column: an insertion sort beats the general sort
            let xs = &mut crossings[start..];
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
            crossings.truncate(start + n);
            // in box order, as the box-major trace leaves them (each box is here once)
            crossings[start..].sort_unstable_by_key(|x| x.index);
            for x in &mut crossings[start..] {
                x.rows = self.crossing_rows(x);
            }
            spans.push((start as u32, crossings.len() as u32));
        }
    }

    /// Tests the boxes of one grid cell against the column ray, appending the crossings.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn visit(
        &self,
        pose: Pose,
        inv: [f32; 2],
        column: u32,
        cell: usize,
        t_wall: &mut f32,
        stamp: &mut [u32],
        crossings: &mut Vec<Crossing>,
    ) {
        let grid = &self.grid;
        let Some(&(a, b)) = grid.cells.get(cell) else { return };
        for it in grid.items.get(a as usize..b as usize).unwrap_or_default() {
            let Some(seen) = stamp.get_mut(it.index as usize) else { continue };
            if *seen == column {
                continue;
            }
            *seen = column;
            let (t_in, t_out, near, face) = slab(&it.fp, pose, inv);
            if t_out <= near || t_in >= *t_wall {
                continue;
            }
            if t_in > NEAR && it.full {
                *t_wall = t_wall.min(t_in);
            }
            crossings.push(Crossing { index: it.index, t_in, t_out, face, rows: [0; 2] });
        }
    }

    /// Depth-tests the collected boxes against floor and ceiling, row by row (`depth` and `keys`
    /// hold one column's rows, and `PAD` more).
    #[inline(always)]
    fn fill_rows<L: Lanes>(&self, l: L, h: usize, crossings: &[Crossing], depth: &mut [f32], keys: &mut [u32]) {
        let n = h.div_ceil(L::N) * L::N;
        for (d, p) in depth[..n].chunks_exact_mut(L::N).zip(self.plane_depth[..n].chunks_exact(L::N)) {
            l.store(d, l.load(p));
        }
        for (k, p) in keys[..n].chunks_exact_mut(L::N).zip(self.plane_key[..n].chunks_exact(L::N)) {
            l.store_i(k, l.load_i(p));
        }
        let eye = self.camera.eye_height;
        for x in crossings {
            let base = x.index << 2;
            let [p0, p1, f0, f1] =
                [x.rows[0] & 0xffff, x.rows[0] >> 16, x.rows[1] & 0xffff, x.rows[1] >> 16].map(|r| r as usize);
            if p0 < p1 {
                let (dz, face) = match self.boxes.get(x.index as usize) {
                    Some(b) if eye > b.z1 => (eye - b.z1, FACE_TOP),
                    Some(b) => (eye - b.z0, FACE_BOTTOM),
                    None => continue,
                };
                plane_test(l, depth, keys, &self.inv_row_y, p0, p1, dz, base | face);
            }
            if f0 < f1 {
                depth_test(l, depth, keys, f0, f1, x.t_in, base | x.face);
            }
        }
    }

    /// The rows of a crossing's faces (`Crossing::rows`): the top face seen from above, or the
    /// bottom face from below, between entry and exit, and the front face: rows whose ray is
    /// inside the box's heights at the entry depth.
    #[inline(always)]
    fn crossing_rows(&self, x: &Crossing) -> [u32; 2] {
        let Some(b) = self.boxes.get(x.index as usize) else { return [0; 2] };
        let h = self.camera.height;
        let eye = self.camera.eye_height;
        let half = h as f32 / 2.0 - 0.5;
        let t_near = x.t_in.max(NEAR);
        let (dz, near_far) = if eye > b.z1 {
            (eye - b.z1, [x.t_out, t_near])
        } else if eye < b.z0 {
            (eye - b.z0, [t_near, x.t_out])
        } else {
            (0.0, [1.0, 1.0])
        };
        let plane = eye > b.z1 || eye < b.z0;
        let bounds =
            row_bounds([dz, dz, eye - b.z1, eye - b.z0], [near_far[0], near_far[1], x.t_in, x.t_in], self.focal, half);
        clamp_rows(bounds, plane, x.t_in > NEAR, h)
    }
}

/// `Crossing::rows` from the unclamped row bounds of `row_bounds` (first and last row of the
/// top or bottom face, then of the front face): clamped to the image, and empty for a face the
/// crossing does not show.
#[inline(always)]
fn clamp_rows([lo, hi, front_lo, front_hi]: [i32; 4], plane: bool, front: bool, h: usize) -> [u32; 2] {
    let last = h as i32 - 1;
    let (p0, p1) = if plane && lo.max(0) <= hi.min(last) { (lo.max(0), hi.min(last) + 1) } else { (0, 0) };
    let (f0, f1) = if front { (front_lo.max(0), (front_hi.min(last) + 1).max(0)) } else { (0, 0) };
    let [p0, p1, f0, f1] = [p0, p1, f0, f1].map(|r| r.clamp(0, i32::from(u16::MAX)) as u32);
    [p0 | p1 << 16, f0 | f1 << 16]
}

/// Whether two columns cross the same boxes at the same depths (bit for bit).
#[inline(always)]
fn same_crossings(a: &[Crossing], b: &[Crossing]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(p, q)| {
            p.index == q.index
                && p.face == q.face
                && p.t_in.to_bits() == q.t_in.to_bits()
                && p.t_out.to_bits() == q.t_out.to_bits()
        })
}

/// Where a ray from `pose` with inverse direction `inv` enters and leaves a footprint `fp` (min
/// x, min y, max x, max y): entry depth, exit depth, `NEAR.max(entry)`, and the entry face.
#[inline(always)]
fn slab(fp: &[f32; 4], pose: Pose, inv: [f32; 2]) -> (f32, f32, f32, u32) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        // SAFETY: SSE2 is part of the x86-64 baseline. Each step is the scalar one below in
        // vector form: `min_ps(a, b)` is `if a < b { a } else { b }` and `max_ps(a, b)` is
        // `if a > b { a } else { b }`, so NaN picks the same operand as the scalar code.
        unsafe {
            let o = _mm_setr_ps(pose.x, pose.y, pose.x, pose.y);
            let iv = _mm_setr_ps(inv[0], inv[1], inv[0], inv[1]);
            let t = _mm_mul_ps(_mm_sub_ps(_mm_loadu_ps(fp.as_ptr()), o), iv);
            let hi = _mm_movehl_ps(t, t);
            let (n, f) = (_mm_min_ps(t, hi), _mm_max_ps(hi, t));
            let (txn, tyn) = (_mm_cvtss_f32(n), _mm_cvtss_f32(_mm_shuffle_ps::<1>(n, n)));
            let (txf, tyf) = (_mm_cvtss_f32(f), _mm_cvtss_f32(_mm_shuffle_ps::<1>(f, f)));
            let t_in = _mm_max_ss(n, _mm_shuffle_ps::<1>(n, n));
            let near = _mm_cvtss_f32(_mm_max_ss(t_in, _mm_set_ss(NEAR)));
            let face = if txn > tyn { FACE_X } else { FACE_Y };
            // `txf` is NaN only where `inv[0]` is infinite; elsewhere `min_ss(tyf, txf)` is
            // `txf.min(tyf)` (NaN-free, it picks `txf` on ties as `min` does) in one instruction
            let t_out = if inv[0].is_finite() {
                _mm_cvtss_f32(_mm_min_ss(_mm_set_ss(tyf), _mm_set_ss(txf)))
            } else {
                txf.min(tyf)
            };
            (_mm_cvtss_f32(t_in), t_out, near, face)
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let tx0 = (fp[0] - pose.x) * inv[0];
        let tx1 = (fp[2] - pose.x) * inv[0];
        let ty0 = (fp[1] - pose.y) * inv[1];
        let ty1 = (fp[3] - pose.y) * inv[1];
        let (txn, txf) = if tx0 < tx1 { (tx0, tx1) } else { (tx1, tx0) };
        let (tyn, tyf) = if ty0 < ty1 { (ty0, ty1) } else { (ty1, ty0) };
        // NaN (a zero direction component on the slab boundary) never wins a max/min
        let (t_in, face) = if txn > tyn { (txn, FACE_X) } else { (tyn, FACE_Y) };
        (t_in, txf.min(tyf), NEAR.max(t_in), face)
    }
}

/// The lanes of the vector of rows from `i` that lie in rows `a..b`.
#[inline(always)]
fn row_mask<L: Lanes>(l: L, i: usize, a: usize, b: usize) -> L::I {
    let rows = l.add_i(l.iota(), l.splat_i(i as u32));
    l.and(l.gt_i(rows, l.splat_i((a as u32).wrapping_sub(1))), l.gt_i(l.splat_i(b as u32), rows))
}

/// Where `t` is nearer than `depth` in rows `r0..r1`, sets the depth to `t` and the key to `key`
/// (a face at one depth over a run of rows). The slices hold whole vectors of rows past `r1`;
/// rows are visited a whole, aligned vector at a time.
#[inline(always)]
fn depth_test<L: Lanes>(l: L, depth: &mut [f32], keys: &mut [u32], r0: usize, r1: usize, t: f32, key: u32) {
    let (tv, kv) = (l.splat(t), l.splat_i(key));
    let (depth, keys) = (&mut depth[..r1 + L::N], &mut keys[..r1 + L::N]);
    let mut i = r0 / L::N * L::N;
    while i < r1 {
        let (d, k) = (&mut depth[i..i + L::N], &mut keys[i..i + L::N]);
        // masked everywhere: a branch on whether the vector lies wholly in the run mispredicts
        let m = l.and(row_mask(l, i, r0, r1), l.lt(tv, l.load(d)));
        l.blend(d, m, tv);
        l.blend_i(k, m, kv);
        i += L::N;
    }
}

/// Where a horizontal face at height difference `dz` (depth `dz / y` in a row of slope `y`) is
/// nearer than `depth` in rows `r0..r1`, sets depth and key (as `depth_test`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn plane_test<L: Lanes>(
    l: L,
    depth: &mut [f32],
    keys: &mut [u32],
    inv_y: &[f32],
    r0: usize,
    r1: usize,
    dz: f32,
    key: u32,
) {
    let (dzv, kv) = (l.splat(dz), l.splat_i(key));
    let (depth, keys, inv_y) = (&mut depth[..r1 + L::N], &mut keys[..r1 + L::N], &inv_y[..r1 + L::N]);
    let mut i = r0 / L::N * L::N;
    while i < r1 {
        let (d, k) = (&mut depth[i..i + L::N], &mut keys[i..i + L::N]);
        let t = l.mul(dzv, l.load(&inv_y[i..i + L::N]));
        let m = l.and(row_mask(l, i, r0, r1), l.lt(t, l.load(d)));
        l.blend(d, m, t);
        l.blend_i(k, m, kv);
        i += L::N;
    }
}

/// Distance falloff of the light, so that depth reads in the image.
const FALLOFF: f32 = 0.045;

/// A brightness in [0, 1] as 1/256 units.
#[inline(always)]
fn fx(k: f32) -> u32 {
    (k * 256.0) as u32
}

/// The pixel of colour `rgb` at brightness `k` (0..=256) with class `class` (the scalar twin of
/// the kernels' colour step).
fn pixel(rgb: [u8; 3], k: u32, class: ClassId) -> u32 {
    let c = |v: u8| (u32::from(v) * k) >> 8 & 0xff;
    c(rgb[0]) | c(rgb[1]) << 8 | c(rgb[2]) << 16 | u32::from(class) << 24
}

/// For slopes `num / den`, the first row below (lanes 0 and 2) and the last row above (lanes 1
/// and 3) them: `-floor(-(y * f + half))` and `floor(y * f + half)`, four at once.
#[inline(always)]
fn row_bounds(num: [f32; 4], den: [f32; 4], f: f32, half: f32) -> [i32; 4] {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        // SAFETY: SSE2 is part of the x86-64 baseline
        unsafe {
            let v = _mm_add_ps(
                _mm_mul_ps(_mm_div_ps(_mm_loadu_ps(num.as_ptr()), _mm_loadu_ps(den.as_ptr())), _mm_set1_ps(f)),
                _mm_set1_ps(half),
            );
            let sign = _mm_setr_ps(-1.0, 1.0, -1.0, 1.0);
            let w = _mm_mul_ps(v, sign);
            let i = _mm_cvttps_epi32(w);
            // `ifloor`: one less where truncation went up
            let fl = _mm_add_epi32(i, _mm_castps_si128(_mm_cmpgt_ps(_mm_cvtepi32_ps(i), w)));
            let s = _mm_setr_epi32(-1, 1, -1, 1);
            let fl = _mm_sub_epi32(
                _mm_xor_si128(fl, _mm_cmpgt_epi32(_mm_setzero_si128(), s)),
                _mm_cmpgt_epi32(_mm_setzero_si128(), s),
            );
            let mut out = [0i32; 4];
            _mm_storeu_si128(out.as_mut_ptr().cast(), fl);
            out
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let sign = [-1.0, 1.0, -1.0, 1.0];
        std::array::from_fn(|k| {
            let v = num[k] / den[k] * f + half;
            if sign[k] < 0.0 { -ifloor(-v) } else { ifloor(v) }
        })
    }
}

/// `floor` as an integer without a libm call (x86-64 baseline has no SSE4.1 `roundss`),
/// saturating like `as` (`-inf` and values below `i32::MIN` give `i32::MIN`).
#[inline(always)]
fn ifloor(x: f32) -> i32 {
    let i = x as i32;
    i.saturating_sub(i32::from((i as f32) > x))
}

#[cfg(test)]
mod tests;
