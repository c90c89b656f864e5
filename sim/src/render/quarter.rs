//! The trace of views that look along a floor-plan axis (the agent turns in quarter turns, so
//! every view an episode renders is one), box by box instead of ray by ray.
//!
//! Along an axis, every column ray advances one metre of depth per metre of `t`, so a box's near
//! and far depth are the same for all columns and only its sides depend on the column. Each box in
//! front of the camera is projected to the columns it can cover (from its corners' slopes, with a
//! column of margin), and the slab test of `slab` then runs across those columns a vector at a
//! time: first for the floor-to-ceiling boxes, whose nearest entry per column is the wall that
//! hides everything behind it, then for every box, keeping the crossings in front of that wall.
//! No grid walk, no per-box stamps, and the tests branch once per vector of columns, where the
//! walk branched per cell and per box. The same vector pass computes the rows each crossing's
//! faces cover (`Crossing::rows`), and each column's crossings stay in `CAP` slots of their own.
//!
//! The crossings are those the grid walk finds: every box whose slab the ray crosses beyond
//! `NEAR` with an entry no deeper than the nearest full-height entry beyond `NEAR`, in box order
//! (the order this trace finds them in, so no sort), with the same depths bit for bit (the same
//! operations in the same order). Only boxes entered at exactly the wall's depth differ: the walk
//! keeps those it happened to visit before the wall, this trace keeps them all, and the depth test
//! lets the lowest index win. A frame whose crossings would not fit `CAP` per column, or whose
//! rays have no lateral component (the middle column of an odd width), takes the walk.

use super::lanes::Lanes;
use super::{Crossing, FACE_X, FACE_Y, NEAR, Pose, Renderer, Scratch};
use crate::scene::Scene;

/// Crossings a column can hold in the box-major trace.
const CAP: usize = 24;

/// Slots per column: `CAP`, and one that every lane of a vector writes into once its column is
/// full (see the append in `trace_quarter`).
const SLOTS: usize = CAP + 1;

/// Boxes batched per culling step (the widest lanes).
const BATCH: usize = 8;

/// The boxes' footprints as arrays (padded to whole batches with boxes no view sees), for the
/// box-major trace.
#[derive(Clone, Debug, Default)]
pub(super) struct Footprints {
    /// Min x, min y, max x, max y of every box (`[axis][box]` with axis 0 = min x ... 3 = max y).
    fp: [Vec<f32>; 4],
    /// Whether each box reaches from floor to ceiling.
    full: Vec<bool>,
    /// Boxes (without the padding).
    n: usize,
}

impl Footprints {
    pub(super) fn new(scene: &Scene) -> Footprints {
        let n = scene.boxes.len();
        let padded = n.div_ceil(BATCH) * BATCH;
        let mut fp: [Vec<f32>; 4] = std::array::from_fn(|_| Vec::with_capacity(padded));
        for b in &scene.boxes {
            for (k, v) in [b.min[0], b.min[1], b.max[0], b.max[1]].into_iter().enumerate() {
                fp[k].push(v);
            }
        }
        // padding: NaN footprints fail every comparison, so the culling drops them
        for v in &mut fp {
            v.resize(padded, f32::NAN);
        }
        let full = scene.boxes.iter().map(|b| b.full_height(scene.wall_height)).collect();
        Footprints { fp, full, n }
    }
}

/// The column rays of a view along an axis: the same for every position.
#[derive(Clone, Debug)]
pub(super) struct AxisView {
    /// `Pose::axes` of the view.
    fwd: [f32; 2],
    right: [f32; 2],
    /// The depth axis (0 for x, 1 for y), along which every ray's component is `fwd[axis]`.
    axis: usize,
    /// Per column: the ray (exactly the grid walk's).
    dirs: Vec<[f32; 2]>,
    /// Per column (padded to whole vectors with 0, whose slabs no ray crosses): the inverse of
    /// the ray's lateral component.
    inv: Vec<f32>,
}

/// The views along the axes that the box-major trace can render with `col_x` (each column's
/// right offset per unit of depth): all four, unless a column looks straight ahead (the middle
/// column of an odd width), whose ray has no lateral component to invert.
pub(super) fn axis_views(col_x: &[f32]) -> Vec<AxisView> {
    (0..4)
        .filter_map(|k| {
            let (fwd, right) = Pose { x: 0.0, y: 0.0, yaw: k as f32 * std::f32::consts::FRAC_PI_2 }.axes();
            let axis = if fwd[1] == 0.0 { 0 } else { 1 };
            let dirs: Vec<[f32; 2]> =
                col_x.iter().map(|&cx| [fwd[0] + cx * right[0], fwd[1] + cx * right[1]]).collect();
            let mut inv: Vec<f32> = dirs.iter().map(|d| 1.0 / d[1 - axis]).collect();
            let usable = (fwd[axis] == 1.0 || fwd[axis] == -1.0)
                && right[axis] == 0.0
                && dirs.iter().all(|d| d[axis] == fwd[axis])
                && inv.iter().all(|v| v.is_finite());
            inv.resize(col_x.len().div_ceil(BATCH) * BATCH, 0.0);
            usable.then_some(AxisView { fwd, right, axis, dirs, inv })
        })
        .collect()
}

/// Per-frame buffers of the box-major trace.
#[derive(Default)]
pub(super) struct QuarterScratch {
    /// Per column: the entry depth of the nearest full-height box beyond `NEAR`.
    wall: Vec<f32>,
    /// Per box (padded): the first and last column it can cover.
    lo: Vec<u32>,
    hi: Vec<u32>,
    /// The boxes in view: index, first and last column.
    seen: Vec<(u32, u32, u32)>,
    /// How many crossings each column holds (in `SLOTS` slots of `Scratch::crossings`), for
    /// whole vectors of columns.
    count: Vec<u32>,
}

/// A box's slab test across a vector of columns.
struct Hit<L: Lanes> {
    t_in: L::F,
    t_out: L::F,
    /// `NEAR.max(t_in)`.
    t_near: L::F,
    /// Where the ray crosses the box beyond `NEAR`.
    hit: L::I,
    /// Where it enters through a face across the depth axis.
    x_face: L::I,
}

/// What the slab tests of one frame share.
struct Frame<L: Lanes> {
    /// The depth axis (0 for x, 1 for y).
    a: usize,
    /// The camera position.
    p: [f32; 2],
    /// The inverse of the rays' component along the depth axis (the same in every column).
    inv_a: f32,
    near: L::F,
    /// Eye height, focal length and the image's middle row (as `row_bounds` takes them).
    eye: f32,
    focal: f32,
    half: f32,
    /// The last row.
    last: u32,
}

impl<L: Lanes> Frame<L> {
    /// The per-box part of the slab test of box `i`: its near and far entry along the depth
    /// axis (the same for every column), and its lateral sides relative to the camera.
    #[inline(always)]
    fn slab(&self, foot: &Footprints, i: usize) -> [f32; 4] {
        let (a, b, p) = (self.a, 1 - self.a, self.p);
        let ta0 = (foot.fp[a][i] - p[a]) * self.inv_a;
        let ta1 = (foot.fp[a + 2][i] - p[a]) * self.inv_a;
        // `slab`'s `min_ps(x, y)` is `if x < y { x } else { y }`
        let (near, far) = if ta0 < ta1 { (ta0, ta1) } else { (ta1, ta0) };
        [near, far, foot.fp[b][i] - p[b], foot.fp[b + 2][i] - p[b]]
    }

    /// The slab test of `slab` for a box (`Frame::slab`) across the columns of vector `v`
    /// (`inv`: the rays' inverse lateral components).
    #[inline(always)]
    fn test(&self, l: L, [near, far, lo, hi]: [f32; 4], v: usize, inv: &[f32]) -> Hit<L> {
        let iv = l.load(&inv[v * L::N..(v + 1) * L::N]);
        let (tb0, tb1) = (l.mul(l.splat(lo), iv), l.mul(l.splat(hi), iv));
        let m = l.lt(tb0, tb1);
        let (bn, bf) = (l.select(m, tb0, tb1), l.select(m, tb1, tb0));
        let (an, af) = (l.splat(near), l.splat(far));
        let (txn, txf, tyn, tyf) = if self.a == 0 { (an, af, bn, bf) } else { (bn, bf, an, af) };
        let x_face = l.lt(tyn, txn);
        let t_in = l.select(x_face, txn, tyn);
        let t_near = l.max(self.near, t_in);
        let t_out = l.min(tyf, txf);
        Hit { t_in, t_out, t_near, hit: l.lt(t_near, t_out), x_face }
    }

    /// `row_bounds` of a box with heights `z0..z1` across a vector of columns: the first and
    /// last row of its top (or bottom) face and of its front face, unclamped.
    #[inline(always)]
    fn rows(&self, l: L, z: [f32; 2], t_in: L::F, t_out: L::F, t_near: L::F) -> [L::I; 4] {
        let eye = self.eye;
        let one = l.splat(1.0);
        let (dz, near_far) = if eye > z[1] {
            (eye - z[1], [t_out, t_near])
        } else if eye < z[0] {
            (eye - z[0], [t_near, t_out])
        } else {
            (0.0, [one, one])
        };
        [
            self.ceil(l, self.row(l, dz, near_far[0])),
            self.floor(l, self.row(l, dz, near_far[1])),
            self.ceil(l, self.row(l, eye - z[1], t_in)),
            self.floor(l, self.row(l, eye - z[0], t_in)),
        ]
    }

    /// The row (unrounded) of slope `num / den` per lane, as `row_bounds` computes it.
    #[inline(always)]
    fn row(&self, l: L, num: f32, den: L::F) -> L::F {
        l.add(l.mul(l.div(l.splat(num), den), l.splat(self.focal)), l.splat(self.half))
    }

    /// `clamp_rows` per lane (`front`: where the entry lies beyond `NEAR`).
    #[inline(always)]
    fn clamp(&self, l: L, [lo, hi, front_lo, front_hi]: [L::I; 4], plane: bool, front: L::I) -> [L::I; 4] {
        let (zero, one, last) = (l.splat_i(0), l.splat_i(1), l.splat_i(self.last));
        let (p0, p_last) = (l.max_i(lo, zero), l.min_i(hi, last));
        let shown = l.and(l.splat_i(if plane { u32::MAX } else { 0 }), l.gt_i(l.add_i(p_last, one), p0));
        let f1 = l.max_i(l.add_i(l.min_i(front_hi, last), one), zero);
        // (the front rows start at most at `u16::MAX`: beyond the image they are empty anyway)
        let f0 = l.min_i(l.max_i(front_lo, zero), l.splat_i(u32::from(u16::MAX)));
        [l.and(shown, p0), l.and(shown, l.add_i(p_last, one)), l.and(front, f0), l.and(front, f1)]
    }

    /// `ifloor` per lane.
    #[inline(always)]
    fn floor(&self, l: L, v: L::F) -> L::I {
        let i = l.trunc(v);
        // one less where truncation went up
        l.add_i(i, l.lt(v, l.float(i)))
    }

    /// `-ifloor(-v)` per lane, as `row_bounds` computes it.
    #[inline(always)]
    fn ceil(&self, l: L, v: L::F) -> L::I {
        l.mul_i(self.floor(l, l.mul(v, l.splat(-1.0))), l.splat_i(u32::MAX))
    }
}

impl Renderer {
    /// The box-major trace (see the module doc) into `s.crossings` (`SLOTS` per column, of
    /// which `s.spans` tells the used ones), `s.spans` and `s.dirs`, if `pose` looks along an
    /// axis; false (with nothing meaningful written) if the frame needs the grid walk.
    #[inline(always)]
    pub(super) fn trace_quarter<L: Lanes>(&self, l: L, pose: Pose, s: &mut Scratch) -> bool {
        let (fwd, right) = pose.axes();
        let bits = |v: [f32; 2]| v.map(f32::to_bits);
        let Some(view) = self.axis_views.iter().find(|v| bits(v.fwd) == bits(fwd) && bits(v.right) == bits(right))
        else {
            return false;
        };
        let (a, b) = (view.axis, 1 - view.axis);
        let w = self.camera.width;
        let nv = w.div_ceil(L::N);
        let Scratch { crossings, dirs, spans, quarter: q, .. } = s;
        // `SLOTS` per column of whole vectors, in place: the spans point into them
        crossings.resize(nv * L::N * SLOTS, Crossing { index: 0, t_in: 0.0, t_out: 0.0, face: 0, rows: [0; 2] });
        spans.clear();
        dirs.clear();
        dirs.extend_from_slice(&view.dirs);
        q.wall.clear();
        q.wall.resize(nv * L::N, super::FAR);
        q.count.clear();
        q.count.resize(nv * L::N, 0);
        // the lanes of vector `v` that are columns of the image
        let valid = |v: usize| if (v + 1) * L::N <= w { u32::MAX } else { (1u32 << (w - v * L::N)) - 1 };

        let foot = &self.foot;
        let p = [pose.x, pose.y];
        let inv_a = 1.0 / fwd[a];
        self.cull(l, p, a, fwd[a], right[b], q);

        let h = self.camera.height;
        let (eye, focal, half) = (self.camera.eye_height, self.focal, h as f32 / 2.0 - 0.5);
        let frame = Frame { a, p, inv_a, near: l.splat(NEAR), eye, focal, half, last: h as u32 - 1 };
        // the nearest full-height entry beyond NEAR per column
        for &(i, c0, c1) in &q.seen {
            let i = i as usize;
            if !foot.full[i] {
                continue;
            }
            let slab = frame.slab(foot, i);
            for v in c0 as usize / L::N..=c1 as usize / L::N {
                let Hit { t_in, hit, .. } = frame.test(l, slab, v, &view.inv);
                let wall = &mut q.wall[v * L::N..(v + 1) * L::N];
                let old = l.load(wall);
                let m = l.and(l.and(hit, l.lt(frame.near, t_in)), l.lt(t_in, old));
                l.store(wall, l.select(m, t_in, old));
            }
        }
        // every crossing in front of it
        let mut overflow = false;
        for &(i, c0, c1) in &q.seen {
            let iu = i as usize;
            let slab = frame.slab(foot, iu);
            for v in c0 as usize / L::N..=c1 as usize / L::N {
                let Hit { t_in, t_out, t_near, hit, x_face } = frame.test(l, slab, v, &view.inv);
                let wall = l.load(&q.wall[v * L::N..(v + 1) * L::N]);
                // in front of the wall (`t_in <= wall`), in columns of the image
                let bits = l.mask_bits(hit) & !l.mask_bits(l.lt(wall, t_in)) & valid(v);
                if bits == 0 {
                    continue;
                }
                let Some(bx) = self.boxes.get(iu) else { continue };
                let plane = eye > bx.z1 || eye < bx.z0;
                let bounds = frame.rows(l, [bx.z0, bx.z1], t_in, t_out, t_near);
                let [p0, p1, f0, f1] = frame.clamp(l, bounds, plane, l.lt(frame.near, t_in));
                // the lanes' fields, for the crossings to pick up
                let (mut ti, mut to) = ([0.0f32; 8], [0.0f32; 8]);
                let (mut faces, mut planes, mut fronts) = ([0u32; 8], [0u32; 8], [0u32; 8]);
                l.store(&mut ti[..L::N], t_in);
                l.store(&mut to[..L::N], t_out);
                l.store_i(&mut faces[..L::N], l.select_i(x_face, l.splat_i(FACE_X), l.splat_i(FACE_Y)));
                l.store_i(&mut planes[..L::N], l.or(p0, l.shl::<16>(p1)));
                l.store_i(&mut fronts[..L::N], l.or(f0, l.shl::<16>(f1)));
                // every lane into its column's next slot, but only a hit advances the count: no
                // branch per crossing (a slot past `CAP` takes the rest, and flags an overflow)
                let counts = &mut q.count[v * L::N..(v + 1) * L::N];
                let slots = &mut crossings[v * L::N * SLOTS..(v + 1) * L::N * SLOTS];
                for lane in 0..L::N {
                    let n = counts[lane].min(CAP as u32);
                    slots[lane * SLOTS + n as usize] = Crossing {
                        index: i,
                        t_in: ti[lane],
                        t_out: to[lane],
                        face: faces[lane],
                        rows: [planes[lane], fronts[lane]],
                    };
                    let n = n + (bits >> lane & 1);
                    overflow |= n > CAP as u32;
                    counts[lane] = n;
                }
            }
        }
        if overflow {
            return false;
        }
        for (c, &n) in q.count[..w].iter().enumerate() {
            let start = c * SLOTS;
            spans.push((start as u32, (start + n as usize) as u32));
        }
        true
    }

    /// The boxes in front of the camera and the columns each can cover, into `q.seen`: in
    /// camera space a box spans depths `[za, zb]` and lateral offsets `[sa, sb]`, and a column of
    /// slope `k` (lateral offset per metre of depth) can only cross it if `k` lies between the
    /// smallest and largest `s / z` of its corners (depths clamped to 1 mm: the crossings that
    /// count lie beyond `NEAR`).
    #[inline(always)]
    fn cull<L: Lanes>(&self, l: L, p: [f32; 2], a: usize, fa: f32, rb: f32, q: &mut QuarterScratch) {
        let b = 1 - a;
        let foot = &self.foot;
        let padded = foot.full.len().div_ceil(BATCH) * BATCH;
        q.lo.resize(padded, 0);
        q.hi.resize(padded, 0);
        q.seen.clear();
        let w = self.camera.width as f32;
        let (pa, pb, fa, rb) = (l.splat(p[a]), l.splat(p[b]), l.splat(fa), l.splat(rb));
        let (f, mid) = (l.splat(self.focal), l.splat(w / 2.0 - 0.5));
        let (one, zmin, near) = (l.splat(1.0), l.splat(1.0e-3), l.splat(NEAR));
        let (first, last) = (l.splat(0.0), l.splat(w - 1.0));
        let mut i = 0;
        while i + L::N <= padded {
            let (fa0, fa1) = (&foot.fp[a][i..i + L::N], &foot.fp[a + 2][i..i + L::N]);
            let (fb0, fb1) = (&foot.fp[b][i..i + L::N], &foot.fp[b + 2][i..i + L::N]);
            let (z0, z1) = (l.mul(l.sub(l.load(fa0), pa), fa), l.mul(l.sub(l.load(fa1), pa), fa));
            let (s0, s1) = (l.mul(l.sub(l.load(fb0), pb), rb), l.mul(l.sub(l.load(fb1), pb), rb));
            let (za, zb) = (l.min(z0, z1), l.max(z0, z1));
            let (sa, sb) = (l.min(s0, s1), l.max(s0, s1));
            let (izl, izb) = (l.div(one, l.max(za, zmin)), l.div(one, zb));
            let kmin = l.min(l.mul(sa, izl), l.mul(sa, izb));
            let kmax = l.max(l.mul(sb, izl), l.mul(sb, izb));
            // a column of margin on each side covers the rounding of these slopes
            let c0 = l.sub(l.add(l.mul(kmin, f), mid), one);
            let c1 = l.add(l.add(l.mul(kmax, f), mid), one);
            // in front, and overlapping the image (false for NaN: the padding)
            let inside = l.and(l.and(l.lt(near, zb), l.lt(c0, l.add(last, one))), l.lt(first, l.add(c1, one)));
            let mut bits = l.mask_bits(inside);
            l.store_i(&mut q.lo[i..i + L::N], l.trunc(l.max(c0, first)));
            l.store_i(&mut q.hi[i..i + L::N], l.trunc(l.min(c1, last)));
            while bits != 0 {
                let k = i + bits.trailing_zeros() as usize;
                bits &= bits - 1;
                if k < foot.n {
                    q.seen.push((k as u32, q.lo[k], q.hi[k]));
                }
            }
            i += L::N;
        }
    }
}
