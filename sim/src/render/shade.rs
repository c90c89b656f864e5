//! Shading: each column's runs of rows become pixels of the column-major scratch frame, a vector
//! of rows at a time, and the scratch frame is transposed into the row-major `Frame`.
//!
//! A pixel is `0xCCBBGGRR`: colour channels scaled by a brightness `k` in 1/256 units, and the
//! class in the top byte. Each channel is `(c * k) >> 8` as in 16-bit arithmetic, which is exact
//! because `c <= 255` and `k <= 256`; a textured brightness is `(k * texel) >> 8` with `k <= 255`
//! (every surface lies at positive depth, so the light is below 1) and `texel <= 256`.

use super::lanes::Lanes;
use super::{
    FACE_BOTTOM, FACE_TOP, FACE_X, FALLOFF, Frame, KEY_CEILING, KEY_FLOOR, PAD, Paint, Pose, Renderer, Scratch, fx,
    pixel,
};
use crate::category::{CLASS_CEILING, CLASS_FLOOR, ClassId};
use crate::scene::{NO_ROOM, ROOM_CELL};

/// Texels per side of a pattern texture; one texture spans two pattern periods.
pub(super) const TEX: usize = 64;

/// Adding 1.5 * 2^23 leaves the nearest integer of a float in the low mantissa bits (exact for
/// |x| < 2^22), which wraps into a texture with a mask and costs less than a conversion.
const MAGIC: f32 = 12_582_912.0;

/// The textures of the patterns, built once.
pub(super) struct Textures {
    /// One `TEX * TEX` map per pattern (plain first) of brightness factors 1..=256 (1/256 units),
    /// one after the other, then one entry of padding (wide gathers read 4 bytes).
    texels: Vec<u16>,
}

const PATTERNS: usize = 5;

/// The patterns' shades: the darker stripe, the darker checker square, noise and plank shades as
/// `base + (hash & 0xff) * step`, and the plank joints.
const STRIPE: f32 = 0.84;
const CHECKER: f32 = 0.78;
const NOISE: (f32, f32) = (0.82, 0.18 / 255.0);
const PLANK: (f32, f32) = (0.86, 0.14 / 255.0);
const PLANK_EDGE: f32 = 0.7;

/// A texel of shade `f` (0..=1): a brightness factor 1..=256.
fn level(f: f32) -> u16 {
    u16::from((f.clamp(0.0, 1.0) * 255.0) as u8) + 1
}

/// `level(base + k * step)` of the noise and plank shades (`NOISE`, `PLANK`) as
/// `(k * a + b) >> s` for every `k` in 0..256: the same texels as the float steps
/// (`integer_shades_are_the_float_shades` checks each), with a third of their latency.
const NOISE_LEVEL: (u32, u32) = (737, 860_641);
const NOISE_SHIFT: i32 = 12;
const PLANK_LEVEL: (u32, u32) = (1147, 1_804_697);
const PLANK_SHIFT: i32 = 13;

/// The level of shade `k` (0..256 per lane) of `(a, b)` and shift `S` (see `NOISE_LEVEL`).
#[inline(always)]
fn level_lanes<L: Lanes, const S: i32>(l: L, k: L::I, (a, b): (u32, u32)) -> L::I {
    l.shr::<S>(l.add_i(l.mul_i(k, l.splat_i(a)), l.splat_i(b)))
}

/// `hash2` per lane.
#[inline(always)]
fn hash2_lanes<L: Lanes>(l: L, a: L::I, b: L::I) -> L::I {
    let h = l.xor(l.mul_i(a, l.splat_i(0x9E37_79B1)), l.mul_i(b, l.splat_i(0x85EB_CA77)));
    let h = l.mul_i(l.xor(h, l.shr::<15>(h)), l.splat_i(0x2C1B_3C6D));
    l.xor(h, l.shr::<12>(h))
}

/// The texels of pattern `P` (1 stripes, 2 checker, 3 noise, 4 planks) at texel coordinates
/// `x`, `y` (0..TEX), computed as `Textures::build` computes its maps: no lookup, so no wait for
/// a gather (the short runs of a column leave the core little to overlap it with).
#[inline(always)]
fn texel<L: Lanes, const P: u8>(l: L, x: L::I, y: L::I) -> L::I {
    let half = l.splat_i(TEX as u32 / 2);
    let (full, zero) = (l.splat_i(256), l.splat_i(0));
    match P {
        1 => l.select_i(l.gt_i(half, x), full, l.splat_i(u32::from(level(STRIPE)))),
        2 => {
            let same = l.eq_i(l.and(x, half), l.and(y, half));
            l.select_i(same, full, l.splat_i(u32::from(level(CHECKER))))
        }
        3 => {
            let h = hash2_lanes(l, l.shr::<2>(x), l.shr::<2>(y));
            level_lanes::<L, NOISE_SHIFT>(l, l.and(h, l.splat_i(0xff)), NOISE_LEVEL)
        }
        _ => {
            // the plank rows' offsets and shades from tables (`PLANK_OFFSET`, `PLANK_SHADE`)
            let row = l.shr::<3>(y);
            let xo = l.add_i(x, l.table8(&PLANK_OFFSET, row));
            let plank = l.shr::<5>(xo);
            let odd = l.eq_i(l.and(plank, l.splat_i(1)), l.splat_i(1));
            // (no `array::map`: its closure does not inherit the caller's target features, and
            // where the inliner leaves it out of line every vector operation in it is a call,
            // which costs a quarter of the frame rate)
            let [s0, s1, s2, s3] = [
                l.table8(&PLANK_SHADE[0], row),
                l.table8(&PLANK_SHADE[1], row),
                l.table8(&PLANK_SHADE[2], row),
                l.table8(&PLANK_SHADE[3], row),
            ];
            let (low, high) = (l.select_i(odd, s1, s0), l.select_i(odd, s3, s2));
            let shade = l.select_i(l.gt_i(plank, l.splat_i(1)), high, low);
            let edge = l.or(l.eq_i(l.and(y, l.splat_i(7)), zero), l.eq_i(l.and(xo, l.splat_i(31)), zero));
            l.select_i(edge, l.splat_i(u32::from(level(PLANK_EDGE))), shade)
        }
    }
}

/// The texel coordinates of texture coordinates (u, v), wrapping.
#[inline(always)]
fn texel_xy<L: Lanes>(l: L, u: L::F, v: L::F) -> (L::I, L::I) {
    let (magic, mask) = (l.splat(MAGIC), l.splat_i(TEX as u32 - 1));
    (l.and(l.bits(l.add(u, magic)), mask), l.and(l.bits(l.add(v, magic)), mask))
}

/// The texels of pattern `P` at texture coordinates (u, v): computed for the patterns `texel`
/// knows, else (`P = 0`) read from `map`.
#[inline(always)]
fn lookup<L: Lanes, const P: u8>(l: L, map: &[u16], u: L::F, v: L::F) -> L::I {
    let (x, y) = texel_xy(l, u, v);
    if P == 0 { l.gather16(map, l.or(l.shl::<6>(y), x)) } else { texel::<L, P>(l, x, y) }
}

impl Textures {
    fn build() -> Textures {
        let half = TEX / 2;
        let maps: [&dyn Fn(usize, usize) -> f32; PATTERNS] = [
            &|_, _| 1.0,
            &|x, _| if x < half { 1.0 } else { STRIPE },
            &|x, y| if (x < half) == (y < half) { 1.0 } else { CHECKER },
            &|x, y| NOISE.0 + (hash2((x / 4) as i32, (y / 4) as i32) & 0xff) as f32 * NOISE.1,
            &|x, y| {
                let row = (y / 8) as i32;
                let off = (hash2(row, 7) % TEX as u32) as usize;
                let plank = ((x + off) / 32) as i32;
                if y.is_multiple_of(8) || (x + off).is_multiple_of(32) {
                    PLANK_EDGE
                } else {
                    PLANK.0 + (hash2(row, plank) & 0xff) as f32 * PLANK.1
                }
            },
        ];
        let mut texels = Vec::with_capacity(PATTERNS * TEX * TEX + 1);
        for f in maps {
            texels.extend((0..TEX * TEX).map(|i| level(f(i % TEX, i / TEX))));
        }
        texels.push(256);
        Textures { texels }
    }

    /// The map of pattern `tex` (plain for an unknown pattern), and the maps after it.
    #[inline(always)]
    fn map(&self, tex: u8) -> &[u16] {
        let tex = if usize::from(tex) < PATTERNS { usize::from(tex) } else { 0 };
        &self.texels[tex * TEX * TEX..]
    }
}

pub(super) fn textures() -> &'static Textures {
    static TEXTURES: std::sync::OnceLock<Textures> = std::sync::OnceLock::new();
    TEXTURES.get_or_init(Textures::build)
}

/// Per plank row (`y / 8`): how far its joints are shifted along x (`Textures::build`).
const PLANK_OFFSET: [u32; 8] = {
    let mut t = [0; 8];
    let mut row = 0;
    while row < 8 {
        t[row] = hash2(row as i32, 7) % TEX as u32;
        row += 1;
    }
    t
};

/// Per plank (`(x + offset) / 32`, 0..4) and plank row: its shade's level (`PLANK_LEVEL`).
const PLANK_SHADE: [[u32; 8]; 4] = {
    let mut t = [[0; 8]; 4];
    let mut plank = 0;
    while plank < 4 {
        let mut row = 0;
        while row < 8 {
            let k = hash2(row as i32, plank as i32) & 0xff;
            t[plank][row] = (k * PLANK_LEVEL.0 + PLANK_LEVEL.1) >> PLANK_SHIFT;
            row += 1;
        }
        plank += 1;
    }
    t
};

const fn hash2(a: i32, b: i32) -> u32 {
    let mut h = (a as u32).wrapping_mul(0x9E37_79B1) ^ (b as u32).wrapping_mul(0x85EB_CA77);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^ (h >> 12)
}

/// A colour and class, ready to turn vectors of brightness into pixels.
#[derive(Clone, Copy)]
struct Colour<L: Lanes> {
    /// Red and blue in the two 16-bit halves of each lane, green in the low half.
    rb: L::I,
    g: L::I,
    class: L::I,
    mask_rb: L::I,
    mask_g: L::I,
}

impl<L: Lanes> Colour<L> {
    #[inline(always)]
    fn new(l: L, rgb: [u8; 3], class: ClassId) -> Colour<L> {
        let [r, g, b] = rgb.map(u32::from);
        Colour {
            rb: l.splat_i(r | b << 16),
            g: l.splat_i(g),
            class: l.splat_i(u32::from(class) << 24),
            mask_rb: l.splat_i(0x00ff_00ff),
            mask_g: l.splat_i(0xff00),
        }
    }

    /// The pixels at brightness `k` (0..=256 per lane).
    #[inline(always)]
    fn at(&self, l: L, k: L::I) -> L::I {
        let kk = l.or(k, l.shl::<16>(k));
        let rb = l.and(l.shr::<8>(l.mul16(kk, self.rb)), self.mask_rb);
        let g = l.and(l.mul16(k, self.g), self.mask_g);
        l.or(l.or(rb, g), self.class)
    }
}

/// The end of the run of entries equal to `v[r]` that starts at `r`, at most `limit` (`v` holds
/// whole vectors of entries past `limit`), a whole aligned vector at a time.
#[inline(always)]
fn run_end<L: Lanes>(l: L, v: &[u32], r: usize, limit: usize) -> usize {
    let kv = l.splat_i(v[r]);
    let lanes = (1u32 << L::N) - 1;
    let mut i = r / L::N * L::N;
    // lanes before r do not count
    let mut skip = lanes << (r - i) & lanes;
    while i < limit {
        let ne = !l.mask_bits(l.eq_i(l.load_i(&v[i..i + L::N]), kv)) & skip;
        if ne != 0 {
            return (i + ne.trailing_zeros() as usize).min(limit);
        }
        skip = lanes;
        i += L::N;
    }
    limit
}

/// Marks in `ends` the rows of a column whose key differs from the next row's (and the last row),
/// a whole aligned vector of rows at a time (`keys` holds whole vectors past row `h`, and one
/// more vector).
#[inline(always)]
pub(super) fn run_ends<L: Lanes>(l: L, keys: &[u32], h: usize, ends: &mut [u64]) {
    let lanes = (1u32 << L::N) - 1;
    let mut v = l.load_i(&keys[..L::N]);
    for (word, e) in ends.iter_mut().enumerate() {
        let mut bits = 0u64;
        for k in 0..64 / L::N {
            let i = word * 64 + k * L::N;
            if i >= h {
                break;
            }
            let after = l.load_i(&keys[i + L::N..i + 2 * L::N]);
            let next = l.shift_in(v, after);
            let v = std::mem::replace(&mut v, after);
            bits |= u64::from(!l.mask_bits(l.eq_i(v, next)) & lanes) << (k * L::N);
        }
        *e = bits;
    }
    if let Some(e) = ends.get_mut((h - 1) / 64) {
        *e |= 1 << ((h - 1) % 64);
    }
}

/// The first row at or after `r` that ends a run (`ends` marks the last row, so there is one).
#[inline(always)]
fn next_end(ends: &[u64], r: usize) -> usize {
    let mut word = r / 64;
    let mut bits = ends.get(word).map_or(1, |&e| e >> (r % 64) << (r % 64));
    while bits == 0 {
        word += 1;
        bits = ends.get(word).copied().unwrap_or(1);
    }
    word * 64 + bits.trailing_zeros() as usize
}

/// Writes the vector of pixels of rows `i..i + L::N`. Runs are shaded top to bottom from their
/// first row, so the rows a vector writes past its run belong to a later run (or to the next
/// column, or the padding), which overwrites them.
#[inline(always)]
fn put<L: Lanes>(l: L, pix: &mut [u32], i: usize, v: L::I) {
    l.store_i(&mut pix[i..i + L::N], v);
}

/// Sets rows `a..b` to one pixel (and up to `L::N - 1` rows after them, see `put`).
#[inline(always)]
fn fill<L: Lanes>(l: L, pix: &mut [u32], a: usize, b: usize, p: u32) {
    let v = l.splat_i(p);
    let pix = &mut pix[..b + L::N];
    let mut i = a;
    while i < b {
        put(l, pix, i, v);
        i += L::N;
    }
}

/// The room under the camera and its `room_rects` rectangle, in which most floor runs lie.
#[derive(Clone, Copy, Debug)]
pub(super) struct RoomHint {
    room: usize,
    /// Empty (min > max) where the camera stands in no room's rectangle.
    rect: [i32; 4],
}

impl Renderer {
    /// The `RoomHint` of a camera position.
    pub(super) fn room_hint(&self, pose: Pose) -> RoomHint {
        let room = self.room_at(pose.x, pose.y);
        let rect = self.room_rects.get(room).copied().unwrap_or([0, 0, -1, -1]);
        RoomHint { room, rect }
    }

    /// Shades one column: `keys` and `depth` are its rows from `fill_rows`, `ends` its runs,
    /// `pix` receives its pixels (colour too if `RGB`, else only the class); each slice holds
    /// whole vectors of rows past the last row.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    pub(super) fn shade_column<L: Lanes, const RGB: bool>(
        &self,
        l: L,
        h: usize,
        pose: Pose,
        dir: [f32; 2],
        tex: &Textures,
        keys: &[u32],
        ends: &[u64],
        depth: &[f32],
        rooms: &mut [u32],
        pix: &mut [u32],
        hint: RoomHint,
    ) {
        let mut r = 0;
        while r < h {
            let key = keys[r];
            let end = (next_end(ends, r) + 1).min(h);
            if key == KEY_FLOOR || key == KEY_CEILING {
                self.shade_plane::<L, RGB>(l, pose, dir, tex, key == KEY_FLOOR, r, end, rooms, pix, hint);
            } else {
                self.shade_box::<L, RGB>(l, pose, dir, tex, key, r, end, depth, pix, hint);
            }
            r = end;
        }
    }

    /// `Scene::room_index` (`NO_ROOM` outside the grid), without its conversions to `usize`: a
    /// saturating `i32` truncation gives the same cells for the same points.
    #[inline(always)]
    fn room_at(&self, x: f32, y: f32) -> usize {
        self.room_near(x, y, RoomHint { room: 0, rect: [0, 0, -1, -1] })
    }

    /// `room_at`, without the lookup for points in the hint's rectangle.
    #[inline(always)]
    fn room_near(&self, x: f32, y: f32, hint: RoomHint) -> usize {
        let scene = &*self.scene;
        if x < 0.0 || y < 0.0 {
            return usize::from(NO_ROOM);
        }
        let (gx, gy) = ((x * (1.0 / ROOM_CELL)) as i32, (y * (1.0 / ROOM_CELL)) as i32);
        let [x0, y0, x1, y1] = hint.rect;
        if gx >= x0 && gx <= x1 && gy >= y0 && gy <= y1 {
            return hint.room;
        }
        let (gx, gy) = (gx as usize, gy as usize);
        if gx >= scene.room_nx || gy >= scene.room_ny {
            return usize::from(NO_ROOM);
        }
        usize::from(self.room_grid.get(gy * scene.room_nx + gx).copied().unwrap_or(NO_ROOM))
    }

    /// The room under every row of `r..end` (floor or ceiling rows, `r < end`), if the points
    /// under the first and the last row lie in that room's `room_rects` rectangle: the points of
    /// the rows between lie between them (each step of the vector lookup in `shade_plane` is
    /// monotonic in the depth, and the depths are monotonic over floor or ceiling rows), so in
    /// the rectangle too.
    #[inline(always)]
    fn run_room(&self, pose: Pose, dir: [f32; 2], r: usize, end: usize, hint: RoomHint) -> Option<usize> {
        let (ta, tb) = (self.plane_depth[r], self.plane_depth[end - 1]);
        let scene = &*self.scene;
        let lookup = |gx: i32, gy: i32| {
            let (gx, gy) = (gx as u32 as usize, gy as u32 as usize);
            if gx >= scene.room_nx || gy >= scene.room_ny {
                return None;
            }
            let room = usize::from(*self.room_grid.get(gy * scene.room_nx + gx)?);
            Some((room, *self.room_rects.get(room)?))
        };
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::x86_64::*;
            // SAFETY: SSE2 is part of the x86-64 baseline. The steps are those of the vector
            // lookup in `shade_plane` (`cvttps` included) for the two points (x, y) at once.
            unsafe {
                let t = _mm_setr_ps(ta, ta, tb, tb);
                let d = _mm_setr_ps(dir[0], dir[1], dir[0], dir[1]);
                let p = _mm_add_ps(_mm_setr_ps(pose.x, pose.y, pose.x, pose.y), _mm_mul_ps(t, d));
                // negative (the vector lookup's `outside`) or NaN
                if _mm_movemask_ps(_mm_cmpge_ps(p, _mm_setzero_ps())) != 0xf {
                    return None;
                }
                let g = _mm_cvttps_epi32(_mm_mul_ps(p, _mm_set1_ps(1.0 / ROOM_CELL)));
                // both cells in the camera's room's rectangle: that room, without a lookup
                let inside = |rect: [i32; 4]| {
                    let rect = _mm_loadu_si128(rect.as_ptr().cast());
                    let (lo, hi) = (_mm_shuffle_epi32::<0b01_00_01_00>(rect), _mm_shuffle_epi32::<0b11_10_11_10>(rect));
                    _mm_movemask_epi8(_mm_or_si128(_mm_cmpgt_epi32(lo, g), _mm_cmpgt_epi32(g, hi))) == 0
                };
                if inside(hint.rect) {
                    return Some(hint.room);
                }
                let (ax, ay) = (_mm_cvtsi128_si32(g), _mm_cvtsi128_si32(_mm_shuffle_epi32::<1>(g)));
                let (room, rect) = lookup(ax, ay)?;
                inside(rect).then_some(room)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let cell = |t: f32| {
                let (x, y) = (pose.x + t * dir[0], pose.y + t * dir[1]);
                // false for NaN, which the vector lookup sends outside
                (x >= 0.0 && y >= 0.0).then(|| ((x * (1.0 / ROOM_CELL)) as i32, (y * (1.0 / ROOM_CELL)) as i32))
            };
            let ((ax, ay), (bx, by)) = (cell(ta)?, cell(tb)?);
            let inside = |[x0, y0, x1, y1]: [i32; 4]| {
                let within = |x: i32, y: i32| x >= x0 && x <= x1 && y >= y0 && y <= y1;
                within(ax, ay) && within(bx, by)
            };
            // both cells in the camera's room's rectangle: that room, without a lookup
            if inside(hint.rect) {
                return Some(hint.room);
            }
            let (room, rect) = lookup(ax, ay)?;
            inside(rect).then_some(room)
        }
    }

    /// Rows `r..end` of floor (or ceiling): the room under each decides class and paint.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn shade_plane<L: Lanes, const RGB: bool>(
        &self,
        l: L,
        pose: Pose,
        dir: [f32; 2],
        tex: &Textures,
        floor: bool,
        r: usize,
        end: usize,
        rooms: &mut [u32],
        pix: &mut [u32],
        hint: RoomHint,
    ) {
        if let Some(room) = self.run_room(pose, dir, r, end, hint) {
            // one room under every row: the runs below with one lookup
            if !floor {
                if RGB {
                    let mut i = r;
                    while i < end {
                        put(l, pix, i, l.load_i(&self.ceiling_pix[i..i + L::N]));
                        i += L::N;
                    }
                } else {
                    fill(l, pix, r, end, u32::from(CLASS_CEILING) << 24);
                }
            } else if !RGB {
                fill(l, pix, r, end, u32::from(CLASS_FLOOR) << 24);
            } else {
                let paint = self.floor_paint.get(room).copied().unwrap_or(Paint::BLACK);
                let (t, kb) = (&self.plane_depth[..], &self.plane_bright[..]);
                horizontal::<L, false>(l, pose, dir, tex, paint, CLASS_FLOOR, t, kb, 0.0, r, end, pix);
            }
            return;
        }
        let scene = &*self.scene;
        let (px, py, dx, dy) = (l.splat(pose.x), l.splat(pose.y), l.splat(dir[0]), l.splat(dir[1]));
        let inv_cell = l.splat(1.0 / ROOM_CELL);
        let zero = l.splat(0.0);
        let (nx, ny) = (l.splat_i(scene.room_nx as u32), l.splat_i(scene.room_ny as u32));
        let minus_one = l.splat_i(u32::MAX);
        let outside = l.splat_i((self.room_grid.len() - PAD) as u32);
        let no_room = l.splat_i(u32::from(NO_ROOM));
        let ceiling = l.splat_i(u32::from(CLASS_CEILING) << 24);
        // `rooms` is read back a whole aligned vector at a time (`run_end`): stored the same way,
        // the loads are forwarded from the stores
        let mut i = if floor { r / L::N * L::N } else { r };
        while i < end {
            // `Scene::room_index` of the points under the rows
            let t = l.load(&self.plane_depth[i..i + L::N]);
            let (x, y) = (l.add(px, l.mul(t, dx)), l.add(py, l.mul(t, dy)));
            let (gx, gy) = (l.trunc(l.mul(x, inv_cell)), l.trunc(l.mul(y, inv_cell)));
            let inside =
                l.and(l.and(l.gt_i(gx, minus_one), l.gt_i(nx, gx)), l.and(l.gt_i(gy, minus_one), l.gt_i(ny, gy)));
            let negative = l.or(l.lt(x, zero), l.lt(y, zero));
            let idx = l.add_i(l.mul_i(gy, nx), gx);
            let idx = l.select_i(negative, outside, l.select_i(inside, idx, outside));
            let room = l.gather8(&self.room_grid, idx);
            if floor {
                l.store_i(&mut rooms[i..i + L::N], room);
            } else {
                let p = if RGB { l.load_i(&self.ceiling_pix[i..i + L::N]) } else { ceiling };
                put(l, pix, i, l.select_i(l.eq_i(room, no_room), l.splat_i(0), p));
            }
            i += L::N;
        }
        if !floor {
            return;
        }
        // runs of one room
        let mut a = r;
        while a < end {
            let room = rooms[a];
            let b = run_end(l, rooms, a, end);
            if room == u32::from(NO_ROOM) {
                fill(l, pix, a, b, 0);
            } else if !RGB {
                fill(l, pix, a, b, u32::from(CLASS_FLOOR) << 24);
            } else {
                let paint = self.floor_paint.get(room as usize).copied().unwrap_or(Paint::BLACK);
                let (t, kb) = (&self.plane_depth[..], &self.plane_bright[..]);
                horizontal::<L, false>(l, pose, dir, tex, paint, CLASS_FLOOR, t, kb, 0.0, a, b, pix);
            }
            a = b;
        }
    }

    /// Rows `r..end` of one face of a box.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn shade_box<L: Lanes, const RGB: bool>(
        &self,
        l: L,
        pose: Pose,
        dir: [f32; 2],
        tex: &Textures,
        key: u32,
        r: usize,
        end: usize,
        depth: &[f32],
        pix: &mut [u32],
        hint: RoomHint,
    ) {
        let Some(b) = self.boxes.get((key >> 2) as usize) else {
            return fill(l, pix, r, end, 0);
        };
        let class = b.class;
        if !RGB {
            return fill(l, pix, r, end, u32::from(class) << 24);
        }
        let face = key & 3;
        let t0 = depth[r];
        let (px, py) = (pose.x + t0 * dir[0], pose.y + t0 * dir[1]);
        let paint = if b.room_faced {
            // a wall takes the paint of the room its face looks into
            let back = 0.06;
            let room = self.room_near(px - back * dir[0], py - back * dir[1], hint);
            self.wall_paint.get(room).copied().unwrap_or(b.paint)
        } else {
            b.paint
        };
        if face == FACE_TOP || face == FACE_BOTTOM {
            let light = if face == FACE_TOP { 1.0 } else { 0.55 };
            let kb = &self.plane_bright[..];
            return horizontal::<L, true>(l, pose, dir, tex, paint, class, depth, kb, light, r, end, pix);
        }
        // a vertical face: one depth and one u for the whole run
        let (u, light) = if face == FACE_X { (py, 0.86) } else { (px, 0.72) };
        let kb = fx(light / (1.0 + FALLOFF * t0));
        if paint.tex == 0 {
            return fill(l, pix, r, end, pixel(paint.rgb, kb, class));
        }
        let eye = self.camera.eye_height;
        let (vk0, dvk, uk) = (l.splat(eye * paint.k), l.splat(t0 * paint.k), l.splat(u * paint.k));
        let (slant, kb) = (l.splat(0.37), l.splat_i(kb));
        let colour = Colour::new(l, paint.rgb, class);
        let map = tex.map(paint.tex);
        let row_y = &self.row_y[..];
        #[inline(always)]
        #[allow(clippy::too_many_arguments)]
        fn run<L: Lanes, const P: u8>(
            l: L,
            map: &[u16],
            row_y: &[f32],
            [vk0, dvk, uk, slant]: [L::F; 4],
            kb: L::I,
            colour: Colour<L>,
            r: usize,
            end: usize,
            pix: &mut [u32],
        ) {
            // one bounds check for the run: the slices end a vector past its last row
            let (row_y, pix) = (&row_y[..end + L::N], &mut pix[..end + L::N]);
            let mut i = r;
            while i < end {
                let vk = l.sub(vk0, l.mul(l.load(&row_y[i..i + L::N]), dvk));
                let k = l.shr::<8>(l.mul16(kb, lookup::<L, P>(l, map, l.add(uk, l.mul(slant, vk)), vk)));
                put(l, pix, i, colour.at(l, k));
                i += L::N;
            }
        }
        let v = [vk0, dvk, uk, slant];
        match paint.tex {
            1 => run::<L, 1>(l, map, row_y, v, kb, colour, r, end, pix),
            2 => run::<L, 2>(l, map, row_y, v, kb, colour, r, end, pix),
            3 => run::<L, 3>(l, map, row_y, v, kb, colour, r, end, pix),
            4 => run::<L, 4>(l, map, row_y, v, kb, colour, r, end, pix),
            _ => run::<L, 0>(l, map, row_y, v, kb, colour, r, end, pix),
        }
    }
}

/// The brightness (1/256 units) of rows of a horizontal surface at depths `t`: a box face's, lit
/// `light` (`FACE`), or the floor's from its table `kb`. (A function, not a closure: a closure
/// does not inherit the AVX2 target feature, and left out of line its vector operations would be
/// calls.)
#[inline(always)]
fn bright<L: Lanes, const FACE: bool>(l: L, t: L::F, kb: &[u32], light: f32) -> L::I {
    if FACE {
        let (one, falloff, scale) = (l.splat(1.0), l.splat(FALLOFF), l.splat(256.0));
        l.trunc(l.mul(l.div(l.splat(light), l.add(one, l.mul(falloff, t))), scale))
    } else {
        l.load_i(kb)
    }
}

/// Rows `a..b` of a horizontal surface (floor, or a box's top or bottom) at depths `t[a..b]`, lit
/// as `bright` says (`kb[a..b]` for the floor, `light` for a box face).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn horizontal<L: Lanes, const FACE: bool>(
    l: L,
    pose: Pose,
    dir: [f32; 2],
    tex: &Textures,
    paint: Paint,
    class: ClassId,
    t: &[f32],
    kb: &[u32],
    light: f32,
    a: usize,
    b: usize,
    pix: &mut [u32],
) {
    let colour = Colour::new(l, paint.rgb, class);
    // one bounds check for the run: the slices end a vector past its last row
    let (t, kb, pix) = (&t[..b + L::N], &kb[..b + L::N], &mut pix[..b + L::N]);
    let mut i = a;
    if paint.tex == 0 {
        while i < b {
            let k = bright::<L, FACE>(l, l.load(&t[i..i + L::N]), &kb[i..i + L::N], light);
            put(l, pix, i, colour.at(l, k));
            i += L::N;
        }
        return;
    }
    let (ax, bx) = (l.splat(pose.x * paint.k), l.splat(dir[0] * paint.k));
    let (ay, by) = (l.splat(pose.y * paint.k), l.splat(dir[1] * paint.k));
    let map = tex.map(paint.tex);
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn run<L: Lanes, const FACE: bool, const P: u8>(
        l: L,
        map: &[u16],
        [ax, bx, ay, by]: [L::F; 4],
        colour: Colour<L>,
        t: &[f32],
        kb: &[u32],
        light: f32,
        a: usize,
        b: usize,
        pix: &mut [u32],
    ) {
        let mut i = a;
        while i < b {
            let tv = l.load(&t[i..i + L::N]);
            let texels = lookup::<L, P>(l, map, l.add(ax, l.mul(tv, bx)), l.add(ay, l.mul(tv, by)));
            let k = l.shr::<8>(l.mul16(bright::<L, FACE>(l, tv, &kb[i..i + L::N], light), texels));
            put(l, pix, i, colour.at(l, k));
            i += L::N;
        }
    }
    let c = [ax, bx, ay, by];
    match paint.tex {
        1 => run::<L, FACE, 1>(l, map, c, colour, t, kb, light, a, b, pix),
        2 => run::<L, FACE, 2>(l, map, c, colour, t, kb, light, a, b, pix),
        3 => run::<L, FACE, 3>(l, map, c, colour, t, kb, light, a, b, pix),
        4 => run::<L, FACE, 4>(l, map, c, colour, t, kb, light, a, b, pix),
        _ => run::<L, FACE, 0>(l, map, c, colour, t, kb, light, a, b, pix),
    }
}

/// Writes the scratch frame (`w * h`, column-major) into the row-major frame, pixel by pixel.
pub(super) fn write_frame(s: &Scratch, w: usize, h: usize, frame: &mut Frame) {
    write_region(s, w, frame, 0..w, 0..h);
}

fn write_region(s: &Scratch, w: usize, frame: &mut Frame, cols: std::ops::Range<usize>, rows: std::ops::Range<usize>) {
    for r in rows {
        for c in cols.clone() {
            let (i, o) = (c * s.stride + r, r * w + c);
            let p = s.pix[i];
            frame.depth[o] = s.depth[i];
            frame.semantic[o] = (p >> 24) as u8;
            frame.rgb[o * 3..o * 3 + 3].copy_from_slice(&[p as u8, (p >> 8) as u8, (p >> 16) as u8]);
        }
    }
}

/// Writes the classes of the scratch frame into a row-major image.
pub(super) fn write_semantic(s: &Scratch, w: usize, h: usize, out: &mut [u8]) {
    for (r, row) in out.chunks_exact_mut(w).take(h).enumerate() {
        for (c, o) in row.iter_mut().enumerate() {
            *o = (s.pix[c * s.stride + r] >> 24) as u8;
        }
    }
}

/// `write_frame` in 8 x 8 blocks of AVX2 transposes; `W` and `H` are the frame's size when known
/// at compile time (0 otherwise), and a known `H` must equal the scratch stride.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) fn write_frame_avx2<const W: usize, const H: usize>(s: &Scratch, w: usize, h: usize, frame: &mut Frame) {
    use std::arch::x86_64::*;
    let (w, h, stride) = if W == 0 || H == 0 { (w, h, s.stride) } else { (W, H, H) };
    let n = w * h;
    assert!(stride >= h && s.depth.len() >= w * stride && s.pix.len() >= w * stride);
    assert!(frame.depth.len() == n && frame.semantic.len() == n && frame.rgb.len() == 3 * n);
    let (wb, hb) = (w / 8 * 8, h / 8 * 8);
    // per 128-bit lane: the RGB bytes of its 4 pixels, then their classes
    let bytes = _mm256_setr_epi8(
        0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, 3, 7, 11, 15, 0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, 3, 7, 11, 15,
    );
    // the 24 RGB bytes first, then the 8 classes
    let dwords = _mm256_setr_epi32(0, 1, 2, 4, 5, 6, 3, 7);
    let (depth_in, pix_in) = (s.depth.as_ptr(), s.pix.as_ptr());
    let (depth_out, rgb_out, sem_out) = (frame.depth.as_mut_ptr(), frame.rgb.as_mut_ptr(), frame.semantic.as_mut_ptr());
    // block row by block row: each row of the frame is written in one go
    for rb in (0..hb).step_by(8) {
        for cb in (0..wb).step_by(8) {
            // SAFETY: a block reads rows rb..rb + 8 <= h of columns cb..cb + 8 <= w of the
            // column-major scratch (`c * stride + r < w * stride`, checked above) and writes columns cb..cb + 8
            // of rows rb..rb + 8 of the row-major frame (`r * w + c < n`; 3 bytes a pixel in `rgb`);
            // all loads and stores are unaligned.
            unsafe {
                // (closures here inherit this function's AVX2; those outside it do not)
                let col = |j: usize| (cb + j) * stride + rb;
                let depth = transpose8(std::array::from_fn(|j| _mm256_loadu_ps(depth_in.add(col(j)))));
                let pix = transpose8(std::array::from_fn(|j| _mm256_loadu_ps(pix_in.add(col(j)).cast())));
                for i in 0..8 {
                    let o = (rb + i) * w + cb;
                    _mm256_storeu_ps(depth_out.add(o), depth[i]);
                    let v =
                        _mm256_permutevar8x32_epi32(_mm256_shuffle_epi8(_mm256_castps_si256(pix[i]), bytes), dwords);
                    _mm_storeu_si128(rgb_out.add(o * 3).cast(), _mm256_castsi256_si128(v));
                    let hi = _mm256_extracti128_si256::<1>(v);
                    _mm_storel_epi64(rgb_out.add(o * 3 + 16).cast(), hi);
                    _mm_storel_epi64(sem_out.add(o).cast(), _mm_srli_si128::<8>(hi));
                }
            }
        }
    }
    write_region(s, w, frame, wb..w, 0..h);
    write_region(s, w, frame, 0..wb, hb..h);
}

/// Transposes 8 x 8 lanes: `rows[j]` lane `i` becomes lane `j` of the result's vector `i`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn transpose8(rows: [std::arch::x86_64::__m256; 8]) -> [std::arch::x86_64::__m256; 8] {
    use std::arch::x86_64::*;
    let [r0, r1, r2, r3, r4, r5, r6, r7] = rows;
    let (t0, t1) = (_mm256_unpacklo_ps(r0, r1), _mm256_unpackhi_ps(r0, r1));
    let (t2, t3) = (_mm256_unpacklo_ps(r2, r3), _mm256_unpackhi_ps(r2, r3));
    let (t4, t5) = (_mm256_unpacklo_ps(r4, r5), _mm256_unpackhi_ps(r4, r5));
    let (t6, t7) = (_mm256_unpacklo_ps(r6, r7), _mm256_unpackhi_ps(r6, r7));
    let (u0, u1) = (_mm256_shuffle_ps::<0x44>(t0, t2), _mm256_shuffle_ps::<0xEE>(t0, t2));
    let (u2, u3) = (_mm256_shuffle_ps::<0x44>(t1, t3), _mm256_shuffle_ps::<0xEE>(t1, t3));
    let (u4, u5) = (_mm256_shuffle_ps::<0x44>(t4, t6), _mm256_shuffle_ps::<0xEE>(t4, t6));
    let (u6, u7) = (_mm256_shuffle_ps::<0x44>(t5, t7), _mm256_shuffle_ps::<0xEE>(t5, t7));
    [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::lanes::Scalar;

    /// `texel` for every texel of pattern `P` with lanes `l`, row by row.
    fn computed<L: Lanes, const P: u8>(l: L) -> Vec<u16> {
        let mut out = vec![0u32; TEX * TEX + 8];
        for i in (0..TEX * TEX).step_by(L::N) {
            let x = l.add_i(l.iota(), l.splat_i((i % TEX) as u32));
            let y = l.splat_i((i / TEX) as u32);
            l.store_i(&mut out[i..i + L::N], texel::<L, P>(l, x, y));
        }
        out[..TEX * TEX].iter().map(|&v| v as u16).collect()
    }

    fn check<L: Lanes>(l: L) {
        let tex = textures();
        let maps: [(u8, Vec<u16>); 4] =
            [(1, computed::<L, 1>(l)), (2, computed::<L, 2>(l)), (3, computed::<L, 3>(l)), (4, computed::<L, 4>(l))];
        for (p, texels) in maps {
            assert_eq!(texels, tex.map(p)[..TEX * TEX], "pattern {p}");
        }
    }

    #[test]
    fn integer_shades_are_the_float_shades() {
        let shades = [(NOISE, NOISE_LEVEL, NOISE_SHIFT), (PLANK, PLANK_LEVEL, PLANK_SHIFT)];
        for ((base, step), (a, b), shift) in shades {
            for k in 0..256u32 {
                let float = level(base + k as f32 * step);
                assert_eq!(u32::from(float), (k * a + b) >> shift, "shade {k} of base {base}");
            }
        }
    }

    #[test]
    fn computed_texels_are_the_texture_maps() {
        check(Scalar);
        #[cfg(target_arch = "x86_64")]
        {
            check(crate::render::lanes::Sse2::new());
            if let Some(l) = crate::render::lanes::Avx2::new() {
                // SAFETY: the token proves that this CPU has AVX2
                unsafe { check_avx2(l) }
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn check_avx2(l: crate::render::lanes::Avx2) {
        check(l);
    }
}
