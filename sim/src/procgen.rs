//! Procedural houses, generated deterministically from a seed.
//!
//! The floor plan follows ProcTHOR's recipe: a room-spec tree (a public zone with the living room,
//! kitchen and dining room, a private zone with bedrooms, bathrooms and an office, and optionally a
//! hallway joining the two) with target areas is laid out by recursive rectangle subdivision of the
//! footprint on a 0.2 m grid, so that every wall lies on the navigation grid. Walls follow every
//! room boundary; doors form a spanning tree over room adjacency (bathrooms are leaves) plus a few
//! loops. Objects are placed per room type from priors and pairwise relations (a television on its
//! stand faces a sofa, nightstands flank a bed, chairs surround a dining table, a monitor stands on
//! a desk), with door clearances and a navigation check that keeps the free space one component.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::category::Category;
use crate::house::{Door, HOUSE_FORMAT_VERSION, House, Material, Object, Pattern, Room, RoomType, Wall};
use crate::nav::{AGENT_RADIUS, CELL, NavGrid};
use crate::scene::Scene;

/// Bits of a seed that hold the house index within a split.
pub const SPLIT_INDEX_BITS: u32 = 40;
/// The number of houses in each split (indices `0..SPLIT_INDEX_LIMIT`).
pub const SPLIT_INDEX_LIMIT: u64 = 1 << SPLIT_INDEX_BITS;
/// The most rooms the room-spec tree can hold (`GenConfig::max_rooms` may not exceed it).
pub const MAX_ROOMS: usize = 10;
/// Height of every door opening.
pub const DOOR_HEIGHT: f32 = 2.1;

/// The layout grid: room boundaries (wall centre lines) are multiples of this.
const UNIT: f32 = 0.2;
/// Clear wall between a door opening and the end of the shared boundary.
const DOOR_MARGIN: f32 = 0.3;
/// Length of the open door leaf as a fraction of the door width (as drawn by `Scene`).
const LEAF_FRACTION: f32 = 0.9;
/// Distance the end of a door leaf keeps from the room corner it points at.
const LEAF_CORNER_MARGIN: f32 = 0.3;
/// Depth of the object-free zone on each side of a door.
const DOOR_ZONE_DEPTH: f32 = 1.0;
/// Width of the object-free zone beyond the door width.
const DOOR_ZONE_EXTRA: f32 = 0.4;
/// Layout attempts per room list before a room is dropped.
const LAYOUT_ATTEMPTS: usize = 30;

/// Why a house could not be generated or addressed.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ProcgenError {
    /// A split name that is not train, val or test.
    #[error("unknown split {0:?} (expected train, val or test)")]
    UnknownSplit(String),
    /// A house index beyond the split's seed range.
    #[error("house index {index} is out of range for split {split} (indices must be below 2^40)")]
    IndexOutOfRange {
        /// The split asked for.
        split: Split,
        /// The index asked for.
        index: u64,
    },
    /// A generator configuration that cannot produce valid houses.
    #[error("invalid generator config: {0}")]
    InvalidConfig(String),
}

/// A named dataset split; each draws its houses from its own disjoint seed range.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// Training houses.
    Train,
    /// Validation houses.
    Val,
    /// Test houses.
    Test,
}

impl Split {
    /// Every split.
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    /// The lower-case name ("train", "val", "test").
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }

    fn id(self) -> u64 {
        match self {
            Split::Train => 0,
            Split::Val => 1,
            Split::Test => 2,
        }
    }

    /// The split and index a seed belongs to, if it lies in a split's range.
    pub fn of_seed(seed: u64) -> Option<(Split, u64)> {
        let id = seed >> SPLIT_INDEX_BITS;
        Split::ALL.into_iter().find(|s| s.id() + 1 == id).map(|s| (s, seed & (SPLIT_INDEX_LIMIT - 1)))
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Split {
    type Err = ProcgenError;

    fn from_str(s: &str) -> Result<Split, ProcgenError> {
        Split::ALL.into_iter().find(|x| x.name() == s).ok_or_else(|| ProcgenError::UnknownSplit(s.to_string()))
    }
}

/// The seed of house `index` of a split: `((split_id + 1) << 40) | index`, so the splits' seed
/// ranges are disjoint (and disjoint from small hand-picked seeds).
pub fn house_seed(split: Split, index: u64) -> Result<u64, ProcgenError> {
    if index >= SPLIT_INDEX_LIMIT {
        return Err(ProcgenError::IndexOutOfRange { split, index });
    }
    Ok(((split.id() + 1) << SPLIT_INDEX_BITS) | index)
}

/// Generator settings.
#[derive(Clone, Debug, PartialEq)]
pub struct GenConfig {
    /// Fewest rooms per house.
    pub min_rooms: usize,
    /// Most rooms per house (at most `MAX_ROOMS`).
    pub max_rooms: usize,
    /// Shortest footprint side in metres.
    pub min_side: f32,
    /// Longest footprint side in metres.
    pub max_side: f32,
    /// Wall thickness in metres.
    pub wall_thickness: f32,
    /// Floor-to-ceiling height in metres.
    pub wall_height: f32,
}

impl Default for GenConfig {
    fn default() -> Self {
        GenConfig { min_rooms: 1, max_rooms: 8, min_side: 6.0, max_side: 20.0, wall_thickness: 0.12, wall_height: 2.6 }
    }
}

impl GenConfig {
    /// Checks that the settings can produce valid, navigable houses.
    pub fn validate(&self) -> Result<(), ProcgenError> {
        let bad = |m: String| Err(ProcgenError::InvalidConfig(m));
        if self.min_rooms < 1 || self.min_rooms > self.max_rooms || self.max_rooms > MAX_ROOMS {
            return bad(format!(
                "rooms {}..={} must satisfy 1 <= min_rooms <= max_rooms <= {MAX_ROOMS}",
                self.min_rooms, self.max_rooms
            ));
        }
        if !(4.0..=40.0).contains(&self.min_side)
            || !(4.0..=40.0).contains(&self.max_side)
            || self.min_side > self.max_side
        {
            return bad(format!(
                "footprint sides {}..{} m must satisfy 4 <= min_side <= max_side <= 40",
                self.min_side, self.max_side
            ));
        }
        if (self.min_side / UNIT - 1e-3).ceil() > (self.max_side / UNIT + 1e-3).floor() {
            return bad(format!(
                "footprint sides {}..{} m contain no multiple of the {UNIT} m layout grid",
                self.min_side, self.max_side
            ));
        }
        if !(0.04..=0.16).contains(&self.wall_thickness) {
            return bad(format!("wall_thickness {} m is outside 0.04..0.16 m", self.wall_thickness));
        }
        if !(2.4..=5.0).contains(&self.wall_height) {
            return bad(format!("wall_height {} m is outside 2.4..5 m", self.wall_height));
        }
        Ok(())
    }
}

/// The house of a seed with the default settings.
pub fn generate(seed: u64) -> House {
    generate_validated(&GenConfig::default(), seed)
}

/// The house of a seed with explicit settings; fails only on an invalid configuration.
///
/// If the footprint cannot hold the drawn number of rooms (a very small `max_side`), rooms are
/// dropped until it can, so the house may have fewer than `min_rooms` rooms.
pub fn generate_with(config: &GenConfig, seed: u64) -> Result<House, ProcgenError> {
    config.validate()?;
    Ok(generate_validated(config, seed))
}

/// House `index` of a split (default settings).
pub fn generate_split(split: Split, index: u64) -> Result<House, ProcgenError> {
    Ok(generate(house_seed(split, index)?))
}

// ---------------------------------------------------------------------------------------------
// Small helpers

fn uni(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> f32 {
    if hi > lo { rng.random_range(lo..hi) } else { lo }
}

fn chance(rng: &mut ChaCha8Rng, p: f32) -> bool {
    rng.random::<f32>() < p
}

/// Index drawn with probability proportional to its weight (weights must not all be zero).
fn weighted(rng: &mut ChaCha8Rng, weights: &[f32]) -> usize {
    let total: f32 = weights.iter().sum();
    let mut x = rng.random::<f32>() * total;
    for (i, &w) in weights.iter().enumerate() {
        if x < w {
            return i;
        }
        x -= w;
    }
    weights.iter().rposition(|&w| w > 0.0).unwrap_or(0)
}

fn shuffle<T>(rng: &mut ChaCha8Rng, v: &mut [T]) {
    for i in (1..v.len()).rev() {
        let j = rng.random_range(0..=i);
        v.swap(i, j);
    }
}

/// Rounds to millimetres, so that the JSON stays readable.
fn mm(v: f32) -> f32 {
    (v * 1000.0).round() / 1000.0
}

/// Layout units (0.2 m) to metres, exactly as the decimal the JSON shows.
fn metres(u: i32) -> f32 {
    u as f32 / 5.0
}

fn overlaps(a: [f32; 4], b: [f32; 4]) -> bool {
    let e = 1e-3;
    a[0] < b[2] - e && b[0] < a[2] - e && a[1] < b[3] - e && b[1] < a[3] - e
}

fn inside(a: [f32; 4], outer: [f32; 4]) -> bool {
    let e = 1e-3;
    a[0] >= outer[0] - e && a[1] >= outer[1] - e && a[2] <= outer[2] + e && a[3] <= outer[3] + e
}

// ---------------------------------------------------------------------------------------------
// Floor plan

/// An axis-aligned rectangle in layout units.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Rect {
    x0: i32,
    y0: i32,
    x1: i32,
    y1: i32,
}

impl Rect {
    fn w(&self) -> i32 {
        self.x1 - self.x0
    }
    fn h(&self) -> i32 {
        self.y1 - self.y0
    }
    fn transposed(self) -> Rect {
        Rect { x0: self.y0, y0: self.x0, x1: self.y1, y1: self.x1 }
    }
}

/// A node of the room-spec tree: a room, or a group of subtrees laid out together.
enum Node {
    Leaf(usize),
    Group(Vec<Node>),
}

fn is_public(t: RoomType) -> bool {
    matches!(t, RoomType::LivingRoom | RoomType::Kitchen | RoomType::DiningRoom)
}

/// Smallest side of a room type in layout units.
fn min_side_units(t: RoomType) -> i32 {
    match t {
        RoomType::Bathroom => 10,
        RoomType::Hallway => 6,
        RoomType::LivingRoom | RoomType::DiningRoom => 14,
        _ => 12,
    }
}

/// The room types of a house with `n` rooms (fewer if the spec tree cannot hold more).
fn room_types(n: usize, rng: &mut ChaCha8Rng) -> Vec<RoomType> {
    use RoomType::*;
    let mut t = match n {
        0 | 1 => vec![[LivingRoom, LivingRoom, LivingRoom, Bedroom, Office][rng.random_range(0..5)]],
        2 => match weighted(rng, &[0.4, 0.35, 0.25]) {
            0 => vec![LivingRoom, Kitchen],
            1 => vec![LivingRoom, Bedroom],
            _ => vec![Bedroom, Bathroom],
        },
        3 if chance(rng, 0.4) => vec![LivingRoom, Bedroom, Bathroom],
        3 => vec![LivingRoom, Kitchen, Bedroom],
        _ => vec![LivingRoom, Kitchen, Bedroom, Bathroom],
    };
    while t.len() < n {
        let count = |k: RoomType, t: &[RoomType]| t.iter().filter(|&&x| x == k).count();
        let options = [
            (Bedroom, if count(Bedroom, &t) < 3 { 3.0 } else { 0.0 }),
            (DiningRoom, if count(DiningRoom, &t) < 1 { 2.0 } else { 0.0 }),
            (Office, if count(Office, &t) < 1 { 1.5 } else { 0.0 }),
            (Hallway, if count(Hallway, &t) < 1 && n >= 5 { 2.5 } else { 0.0 }),
            (Bathroom, if count(Bathroom, &t) < 2 && count(Bedroom, &t) >= 2 { 1.0 } else { 0.0 }),
            (Kitchen, if count(Kitchen, &t) < 1 { 3.0 } else { 0.0 }),
        ];
        let weights: Vec<f32> = options.iter().map(|o| o.1).collect();
        if weights.iter().all(|&w| w == 0.0) {
            break;
        }
        t.push(options[weighted(rng, &weights)].0);
    }
    t
}

/// Target floor area of a room in m².
fn target_area(t: RoomType, first_bedroom: bool, rng: &mut ChaCha8Rng) -> f32 {
    match t {
        RoomType::LivingRoom => uni(rng, 16.0, 28.0),
        RoomType::Kitchen => uni(rng, 8.0, 14.0),
        RoomType::DiningRoom => uni(rng, 9.0, 15.0),
        RoomType::Bedroom if first_bedroom => uni(rng, 11.0, 18.0),
        RoomType::Bedroom => uni(rng, 9.0, 15.0),
        RoomType::Bathroom => uni(rng, 4.5, 7.5),
        RoomType::Office => uni(rng, 7.0, 11.0),
        RoomType::Hallway => 0.0,
    }
}

struct Spec<'a> {
    areas: &'a [f32],
    mins: &'a [i32],
}

impl Spec<'_> {
    fn area(&self, n: &Node) -> f32 {
        match n {
            Node::Leaf(i) => self.areas[*i],
            Node::Group(c) => c.iter().map(|n| self.area(n)).sum(),
        }
    }

    fn min(&self, n: &Node) -> i32 {
        match n {
            Node::Leaf(i) => self.mins[*i],
            Node::Group(c) => c.iter().map(|n| self.min(n)).max().unwrap_or(0),
        }
    }

    fn subdivide(&self, n: &Node, r: Rect, rng: &mut ChaCha8Rng, out: &mut [Option<Rect>]) -> bool {
        match n {
            Node::Leaf(i) => {
                out[*i] = Some(r);
                true
            }
            Node::Group(c) => self.split_list(c, r, rng, out),
        }
    }

    /// Splits a rectangle between the subtrees by area, guillotine style: the list is cut in two
    /// near-equal halves, the rectangle across its longer side in proportion.
    fn split_list(&self, c: &[Node], r: Rect, rng: &mut ChaCha8Rng, out: &mut [Option<Rect>]) -> bool {
        match c {
            [] => false,
            [one] => self.subdivide(one, r, rng, out),
            _ => {
                let total: f32 = c.iter().map(|n| self.area(n)).sum();
                let mut best = (f32::INFINITY, 1);
                let mut acc = 0.0;
                for k in 1..c.len() {
                    acc += self.area(&c[k - 1]);
                    let score = (acc / total - 0.5).abs() + rng.random::<f32>() * 0.08;
                    if score < best.0 {
                        best = (score, k);
                    }
                }
                let (left, right) = c.split_at(best.1);
                let fl = left.iter().map(|n| self.area(n)).sum::<f32>() / total;
                let ml = left.iter().map(|n| self.min(n)).max().unwrap_or(0);
                let mr = right.iter().map(|n| self.min(n)).max().unwrap_or(0);
                let prefer_x = if r.w() == r.h() { rng.random::<bool>() } else { r.w() > r.h() };
                for cut_x in [prefer_x, !prefer_x] {
                    let len = if cut_x { r.w() } else { r.h() };
                    if len < ml + mr {
                        continue;
                    }
                    let cut = ((len as f32 * fl).round() as i32).clamp(ml, len - mr);
                    let (ra, rb) = if cut_x {
                        (Rect { x1: r.x0 + cut, ..r }, Rect { x0: r.x0 + cut, ..r })
                    } else {
                        (Rect { y1: r.y0 + cut, ..r }, Rect { y0: r.y0 + cut, ..r })
                    };
                    return self.split_list(left, ra, rng, out) && self.split_list(right, rb, rng, out);
                }
                false
            }
        }
    }
}

/// Layout without a hallway: `[public zone, private zone]`, each a group of rooms (a kitchen may
/// nest with the dining room, a bathroom with a bedroom, so that they end up neighbours).
fn tree_layout(types: &[RoomType], spec: &Spec, w: i32, d: i32, rng: &mut ChaCha8Rng) -> Option<Vec<Rect>> {
    let mut public: Vec<usize> = (0..types.len()).filter(|&i| is_public(types[i])).collect();
    let mut private: Vec<usize> = (0..types.len()).filter(|&i| !is_public(types[i])).collect();
    shuffle(rng, &mut public);
    shuffle(rng, &mut private);
    let nest = |ids: &[usize], a: RoomType, b: RoomType, rng: &mut ChaCha8Rng, p: f32| -> Vec<Node> {
        let ia = ids.iter().position(|&i| types[i] == a);
        let ib = ids.iter().position(|&i| types[i] == b);
        match (ia, ib) {
            (Some(ia), Some(ib)) if chance(rng, p) => {
                let mut nodes = vec![Node::Group(vec![Node::Leaf(ids[ia]), Node::Leaf(ids[ib])])];
                nodes.extend(ids.iter().enumerate().filter(|&(k, _)| k != ia && k != ib).map(|(_, &i)| Node::Leaf(i)));
                shuffle(rng, &mut nodes);
                nodes
            }
            _ => ids.iter().map(|&i| Node::Leaf(i)).collect(),
        }
    };
    let public = nest(&public, RoomType::Kitchen, RoomType::DiningRoom, rng, 0.5);
    let private = nest(&private, RoomType::Bedroom, RoomType::Bathroom, rng, 0.6);
    let mut root: Vec<Node> = [public, private].into_iter().filter(|g| !g.is_empty()).map(Node::Group).collect();
    shuffle(rng, &mut root);
    let mut out = vec![None; types.len()];
    spec.split_list(&root, Rect { x0: 0, y0: 0, x1: w, y1: d }, rng, &mut out).then_some(())?;
    out.into_iter().collect()
}

/// Layout with a hallway strip along the long axis: the public zone on one side (subdivided),
/// the private rooms as slices on the other, each touching the hallway.
fn hall_layout(
    types: &[RoomType],
    spec: &Spec,
    hall_w: i32,
    w: i32,
    d: i32,
    rng: &mut ChaCha8Rng,
) -> Option<Vec<Rect>> {
    let transpose = w < d;
    let (w, d) = if transpose { (d, w) } else { (w, d) };
    let hall = types.iter().position(|&t| t == RoomType::Hallway)?;
    let public: Vec<usize> = (0..types.len()).filter(|&i| is_public(types[i])).collect();
    let mut private: Vec<usize> =
        (0..types.len()).filter(|&i| !is_public(types[i]) && types[i] != RoomType::Hallway).collect();
    if public.is_empty() || private.is_empty() {
        return None;
    }
    shuffle(rng, &mut private);
    let rest = d - hall_w;
    let pub_area: f32 = public.iter().map(|&i| spec.areas[i]).sum();
    let priv_area: f32 = private.iter().map(|&i| spec.areas[i]).sum();
    if rest < 24 {
        return None;
    }
    let pub_d = ((rest as f32 * pub_area / (pub_area + priv_area)).round() as i32).clamp(12, rest - 12);
    let public_low = rng.random::<bool>();
    let (pub_rect, hall_rect, priv_rect) = if public_low {
        (
            Rect { x0: 0, y0: 0, x1: w, y1: pub_d },
            Rect { x0: 0, y0: pub_d, x1: w, y1: pub_d + hall_w },
            Rect { x0: 0, y0: pub_d + hall_w, x1: w, y1: d },
        )
    } else {
        (
            Rect { x0: 0, y0: d - pub_d, x1: w, y1: d },
            Rect { x0: 0, y0: d - pub_d - hall_w, x1: w, y1: d - pub_d },
            Rect { x0: 0, y0: 0, x1: w, y1: d - pub_d - hall_w },
        )
    };
    let mut out = vec![None; types.len()];
    out[hall] = Some(hall_rect);
    let mut nodes: Vec<Node> = public.iter().map(|&i| Node::Leaf(i)).collect();
    shuffle(rng, &mut nodes);
    spec.split_list(&nodes, pub_rect, rng, &mut out).then_some(())?;
    let mut x = 0;
    let mut acc = 0.0;
    for (k, &i) in private.iter().enumerate() {
        acc += spec.areas[i];
        let x1 = if k + 1 == private.len() { w } else { (w as f32 * acc / priv_area).round() as i32 };
        if x1 - x < spec.mins[i] {
            return None;
        }
        out[i] = Some(Rect { x0: x, x1, ..priv_rect });
        x = x1;
    }
    let rects: Vec<Rect> = out.into_iter().collect::<Option<_>>()?;
    Some(if transpose { rects.into_iter().map(Rect::transposed).collect() } else { rects })
}

/// A boundary segment shared by two rooms, in layout units.
#[derive(Clone, Copy, Debug)]
struct Shared {
    a: usize,
    b: usize,
    /// The line is horizontal (constant y).
    horizontal: bool,
    line: i32,
    s0: i32,
    s1: i32,
}

fn shared_edges(rects: &[Rect]) -> Vec<Shared> {
    let mut out = Vec::new();
    for a in 0..rects.len() {
        for b in a + 1..rects.len() {
            let (p, q) = (rects[a], rects[b]);
            for (horizontal, line) in [(false, p.x1), (false, p.x0), (true, p.y1), (true, p.y0)] {
                let touches = if horizontal { q.y0 == line || q.y1 == line } else { q.x0 == line || q.x1 == line };
                let same_side =
                    if horizontal { (p.y0 == line) == (q.y0 == line) } else { (p.x0 == line) == (q.x0 == line) };
                if !touches || same_side {
                    continue;
                }
                let (s0, s1) =
                    if horizontal { (p.x0.max(q.x0), p.x1.min(q.x1)) } else { (p.y0.max(q.y0), p.y1.min(q.y1)) };
                if s1 > s0 {
                    out.push(Shared { a, b, horizontal, line, s0, s1 });
                }
            }
        }
    }
    out
}

/// A door being planned: on edge `(a, b)`, centre `c` metres along the line, leaf in room `r0`.
#[derive(Clone, Copy, Debug)]
struct PlannedDoor {
    a: usize,
    b: usize,
    horizontal: bool,
    line: i32,
    c: f32,
    w: f32,
    r0: usize,
    /// +1 if `r0` lies on the +y (or +x) side of the line.
    side: i8,
}

impl PlannedDoor {
    fn opening(&self) -> (f32, f32) {
        (self.c - self.w / 2.0 - DOOR_MARGIN, self.c + self.w / 2.0 + DOOR_MARGIN)
    }

    fn leaf(&self) -> (f32, f32) {
        (self.c + self.w / 2.0, self.c + self.w / 2.0 + LEAF_FRACTION * self.w + 0.1)
    }

    fn conflicts(&self, o: &PlannedDoor) -> bool {
        if o.horizontal != self.horizontal || o.line != self.line {
            return false;
        }
        let ov = |p: (f32, f32), q: (f32, f32)| p.0 < q.1 && q.0 < p.1;
        ov(self.opening(), o.opening())
            || ov(self.leaf(), o.opening())
            || ov(self.opening(), o.leaf())
            || (self.side == o.side && ov(self.leaf(), o.leaf()))
    }
}

/// A door on a shared boundary that keeps clear of the boundary's ends and of the other doors,
/// with its leaf (on the +along side of the opening) short of the corner of the room it opens into.
fn plan_door(e: &Shared, rects: &[Rect], doors: &[PlannedDoor], rng: &mut ChaCha8Rng) -> Option<PlannedDoor> {
    let w0 = [0.9, 0.95, 1.0, 1.05, 1.1][rng.random_range(0..5)];
    let widths: &[f32] = if w0 > 0.9 { &[w0, 0.9] } else { &[0.9] };
    for &w in widths {
        let mut cands = Vec::new();
        for r0 in [e.a, e.b] {
            let r = rects[r0];
            let (hi, mid) = if e.horizontal { (r.x1, r.y0 + r.y1) } else { (r.y1, r.x0 + r.x1) };
            let side = if mid > 2 * e.line { 1 } else { -1 };
            for i in e.s0..e.s1 {
                let c = (2 * i + 1) as f32 / 10.0;
                if c - w / 2.0 < metres(e.s0) + DOOR_MARGIN - 1e-4
                    || c + w / 2.0 > metres(e.s1) - DOOR_MARGIN + 1e-4
                    || c + w / 2.0 + LEAF_FRACTION * w > metres(hi) - LEAF_CORNER_MARGIN + 1e-4
                {
                    continue;
                }
                let d = PlannedDoor { a: e.a, b: e.b, horizontal: e.horizontal, line: e.line, c, w, r0, side };
                if !doors.iter().any(|o| d.conflicts(o)) {
                    cands.push(d);
                }
            }
        }
        if !cands.is_empty() {
            return Some(cands[rng.random_range(0..cands.len())]);
        }
    }
    None
}

fn pair_weight(a: RoomType, b: RoomType) -> f32 {
    use RoomType::*;
    let has = |t: RoomType| a == t || b == t;
    if has(Hallway) {
        6.0
    } else if has(LivingRoom) && (has(Kitchen) || has(DiningRoom)) {
        4.0
    } else if has(Kitchen) && has(DiningRoom) {
        5.0
    } else if has(LivingRoom) {
        2.0
    } else if a == Bedroom && b == Bedroom {
        0.3
    } else if has(Kitchen) {
        0.4
    } else {
        0.8
    }
}

fn bathroom_weight(t: RoomType) -> f32 {
    match t {
        RoomType::Hallway => 6.0,
        RoomType::Bedroom => 4.0,
        RoomType::LivingRoom => 1.5,
        RoomType::Office => 0.8,
        RoomType::DiningRoom => 0.4,
        _ => 0.3,
    }
}

/// Doors: a random spanning tree (Prim, weighted by room-type affinity) over the rooms that are
/// not bathrooms, one door for each bathroom, then extra doors for loops.
fn plan_doors(types: &[RoomType], rects: &[Rect], rng: &mut ChaCha8Rng) -> Option<Vec<PlannedDoor>> {
    let n = types.len();
    let edges = shared_edges(rects);
    let bath = |i: usize| types[i] == RoomType::Bathroom;
    let start = types
        .iter()
        .position(|&t| t == RoomType::Hallway)
        .or_else(|| types.iter().position(|&t| t == RoomType::LivingRoom))
        .or_else(|| (0..n).find(|&i| !bath(i)))?;
    let mut in_tree = vec![false; n];
    in_tree[start] = true;
    let mut dead = vec![false; edges.len()];
    let mut doors: Vec<PlannedDoor> = Vec::new();
    let mut has_door = vec![false; edges.len()];
    while (0..n).any(|i| !bath(i) && !in_tree[i]) {
        let frontier: Vec<usize> = (0..edges.len())
            .filter(|&k| {
                let e = &edges[k];
                !dead[k] && !bath(e.a) && !bath(e.b) && in_tree[e.a] != in_tree[e.b]
            })
            .collect();
        if frontier.is_empty() {
            return None;
        }
        let weights: Vec<f32> = frontier.iter().map(|&k| pair_weight(types[edges[k].a], types[edges[k].b])).collect();
        let k = frontier[weighted(rng, &weights)];
        match plan_door(&edges[k], rects, &doors, rng) {
            Some(d) => {
                doors.push(d);
                has_door[k] = true;
                in_tree[edges[k].a] = true;
                in_tree[edges[k].b] = true;
            }
            None => dead[k] = true,
        }
    }
    for b in (0..n).filter(|&i| bath(i)) {
        let mut options: Vec<usize> = (0..edges.len())
            .filter(|&k| {
                let e = &edges[k];
                (e.a == b && !bath(e.b)) || (e.b == b && !bath(e.a))
            })
            .collect();
        let mut placed = false;
        while !options.is_empty() && !placed {
            let weights: Vec<f32> = options
                .iter()
                .map(|&k| bathroom_weight(types[if edges[k].a == b { edges[k].b } else { edges[k].a }]))
                .collect();
            let k = options.remove(weighted(rng, &weights));
            if let Some(d) = plan_door(&edges[k], rects, &doors, rng) {
                doors.push(d);
                has_door[k] = true;
                placed = true;
            }
        }
        if !placed {
            return None;
        }
    }
    for (k, e) in edges.iter().enumerate() {
        if has_door[k] || bath(e.a) || bath(e.b) {
            continue;
        }
        let p = if pair_weight(types[e.a], types[e.b]) >= 2.0 { 0.35 } else { 0.1 };
        if chance(rng, p)
            && let Some(d) = plan_door(e, rects, &doors, rng)
        {
            doors.push(d);
            has_door[k] = true;
        }
    }
    Some(doors)
}

/// Walls: the union of the room edges on every grid line, so collinear pieces merge.
fn walls_of(rects: &[Rect], thickness: f32) -> Vec<Wall> {
    let mut horizontal: BTreeMap<i32, Vec<(i32, i32)>> = BTreeMap::new();
    let mut vertical: BTreeMap<i32, Vec<(i32, i32)>> = BTreeMap::new();
    for r in rects {
        horizontal.entry(r.y0).or_default().push((r.x0, r.x1));
        horizontal.entry(r.y1).or_default().push((r.x0, r.x1));
        vertical.entry(r.x0).or_default().push((r.y0, r.y1));
        vertical.entry(r.x1).or_default().push((r.y0, r.y1));
    }
    let mut walls = Vec::new();
    for (is_h, lines) in [(true, horizontal), (false, vertical)] {
        for (line, mut spans) in lines {
            spans.sort_unstable();
            let mut merged: Vec<(i32, i32)> = Vec::new();
            for (a, b) in spans {
                match merged.last_mut() {
                    Some(last) if a <= last.1 => last.1 = last.1.max(b),
                    _ => merged.push((a, b)),
                }
            }
            for (a, b) in merged {
                let (pa, pb) = if is_h {
                    ([metres(a), metres(line)], [metres(b), metres(line)])
                } else {
                    ([metres(line), metres(a)], [metres(line), metres(b)])
                };
                walls.push(Wall { a: pa, b: pb, thickness });
            }
        }
    }
    walls
}

fn jitter_color(rng: &mut ChaCha8Rng, c: [u8; 3], brightness: f32, spread: f32) -> [u8; 3] {
    let b = uni(rng, 1.0 - brightness, 1.0 + brightness);
    let mut out = [0u8; 3];
    for (o, &v) in out.iter_mut().zip(c.iter()) {
        *o = (f32::from(v) * b + uni(rng, -spread, spread)).round().clamp(0.0, 255.0) as u8;
    }
    out
}

fn floor_material(t: RoomType, rng: &mut ChaCha8Rng) -> Material {
    const WOOD: [[u8; 3]; 5] = [[150, 110, 70], [180, 140, 95], [120, 85, 55], [200, 170, 130], [165, 120, 80]];
    const TILE: [[u8; 3]; 5] = [[220, 220, 215], [190, 195, 200], [170, 150, 130], [95, 100, 105], [200, 185, 160]];
    const CARPET: [[u8; 3]; 5] = [[150, 140, 130], [110, 120, 140], [170, 160, 140], [130, 100, 100], [120, 135, 115]];
    let pick = |rng: &mut ChaCha8Rng, p: &[[u8; 3]; 5]| p[rng.random_range(0..5)];
    let kind = match t {
        RoomType::LivingRoom => [0.8, 0.0, 0.2],
        RoomType::Bedroom => [0.6, 0.0, 0.4],
        RoomType::Office => [0.75, 0.0, 0.25],
        RoomType::Kitchen | RoomType::Bathroom => [0.0, 1.0, 0.0],
        RoomType::DiningRoom => [0.6, 0.4, 0.0],
        RoomType::Hallway => [0.6, 0.2, 0.2],
    };
    match weighted(rng, &kind) {
        0 => {
            let c = pick(rng, &WOOD);
            Material {
                color: jitter_color(rng, c, 0.08, 10.0),
                pattern: Pattern::Planks,
                scale: mm(uni(rng, 0.15, 0.25)),
            }
        }
        1 => {
            let c = pick(rng, &TILE);
            Material {
                color: jitter_color(rng, c, 0.08, 10.0),
                pattern: Pattern::Checker,
                scale: mm(uni(rng, 0.3, 0.6)),
            }
        }
        _ => {
            let c = pick(rng, &CARPET);
            Material {
                color: jitter_color(rng, c, 0.1, 12.0),
                pattern: Pattern::Noise,
                scale: mm(uni(rng, 0.05, 0.15)),
            }
        }
    }
}

fn wall_material(t: RoomType, rng: &mut ChaCha8Rng) -> Material {
    const PAINT: [[u8; 3]; 6] =
        [[235, 232, 222], [220, 225, 230], [230, 220, 200], [210, 225, 210], [240, 235, 235], [225, 215, 225]];
    let c = PAINT[rng.random_range(0..PAINT.len())];
    let color = jitter_color(rng, c, 0.06, 12.0);
    let kind = if t == RoomType::Bathroom { [0.4, 0.2, 0.0, 0.4] } else { [0.45, 0.35, 0.2, 0.0] };
    match weighted(rng, &kind) {
        0 => Material { color, pattern: Pattern::Plain, scale: 0.3 },
        1 => Material { color, pattern: Pattern::Noise, scale: mm(uni(rng, 0.2, 0.5)) },
        2 => Material { color, pattern: Pattern::Stripes, scale: mm(uni(rng, 0.1, 0.3)) },
        _ => Material { color, pattern: Pattern::Checker, scale: mm(uni(rng, 0.15, 0.3)) },
    }
}

/// A floor plan with its doors' orientations (true: the door's wall is horizontal).
struct Plan {
    house: House,
    door_horizontal: Vec<bool>,
}

fn try_floor_plan(config: &GenConfig, types: &[RoomType], seed: u64, rng: &mut ChaCha8Rng) -> Option<Plan> {
    let mut first_bedroom = true;
    let areas: Vec<f32> = types
        .iter()
        .map(|&t| {
            let a = target_area(t, first_bedroom && t == RoomType::Bedroom, rng);
            first_bedroom &= t != RoomType::Bedroom;
            a
        })
        .collect();
    let mins: Vec<i32> = types.iter().map(|&t| min_side_units(t)).collect();
    let has_hall = types.contains(&RoomType::Hallway);
    let hall_w = rng.random_range(6..=8);
    let total = areas.iter().sum::<f32>() * uni(rng, 0.9, 1.25);
    let aspect = if has_hall { uni(rng, 1.3, 2.0) } else { uni(rng, 1.0, 1.75) };
    let long = (total * aspect).sqrt();
    let short = total / long + if has_hall { metres(hall_w) } else { 0.0 };
    let (wm, dm) = if rng.random::<bool>() { (long, short) } else { (short, long) };
    let lo = (config.min_side / UNIT - 1e-3).ceil() as i32;
    let hi = (config.max_side / UNIT + 1e-3).floor() as i32;
    let w = ((wm / UNIT).round() as i32).clamp(lo, hi);
    let d = ((dm / UNIT).round() as i32).clamp(lo, hi);
    let spec = Spec { areas: &areas, mins: &mins };
    let rects =
        if has_hall { hall_layout(types, &spec, hall_w, w, d, rng)? } else { tree_layout(types, &spec, w, d, rng)? };
    for (r, &t) in rects.iter().zip(types) {
        let (a, b) = (r.w().min(r.h()), r.w().max(r.h()));
        if a < min_side_units(t) || (t != RoomType::Hallway && b as f32 > 3.0 * a as f32) {
            return None;
        }
    }
    let doors = plan_doors(types, &rects, rng)?;
    let rooms = rects
        .iter()
        .zip(types)
        .enumerate()
        .map(|(i, (r, &kind))| Room {
            id: i as u32,
            kind,
            min: [metres(r.x0), metres(r.y0)],
            max: [metres(r.x1), metres(r.y1)],
            floor: floor_material(kind, rng),
            wall: wall_material(kind, rng),
        })
        .collect();
    let house = House {
        version: HOUSE_FORMAT_VERSION,
        seed: Some(seed),
        width: metres(w),
        depth: metres(d),
        wall_height: config.wall_height,
        rooms,
        walls: walls_of(&rects, config.wall_thickness),
        doors: doors
            .iter()
            .map(|p| {
                let line = metres(p.line);
                let other = if p.r0 == p.a { p.b } else { p.a };
                Door {
                    center: if p.horizontal { [p.c, line] } else { [line, p.c] },
                    width: p.w,
                    height: DOOR_HEIGHT,
                    rooms: [p.r0 as u32, other as u32],
                }
            })
            .collect(),
        objects: Vec::new(),
    };
    let door_horizontal: Vec<bool> = doors.iter().map(|p| p.horizontal).collect();
    nav_ok(&house, &door_horizontal).then_some(Plan { house, door_horizontal })
}

/// The two navigation cells either side of a door's wall at the centre of its opening.
fn door_cells(d: &Door, horizontal: bool) -> [(i32, i32); 2] {
    let (along, across) = if horizontal { (d.center[0], d.center[1]) } else { (d.center[1], d.center[0]) };
    let i = (along / CELL).floor() as i32;
    let k = (across / CELL).round() as i32;
    if horizontal { [(i, k - 1), (i, k)] } else { [(k - 1, i), (k, i)] }
}

/// Whether the free space is one component with every door cell free.
fn nav_ok(house: &House, door_horizontal: &[bool]) -> bool {
    let grid = NavGrid::new(&Scene::new(house), AGENT_RADIUS);
    let (_, count) = grid.components();
    count == 1
        && house
            .doors
            .iter()
            .zip(door_horizontal)
            .all(|(d, &h)| door_cells(d, h).iter().all(|&(x, y)| grid.is_free(x, y)))
}

fn generate_validated(config: &GenConfig, seed: u64) -> House {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = rng.random_range(config.min_rooms..=config.max_rooms);
    let mut types = room_types(n, &mut rng);
    let plan = loop {
        if let Some(p) = (0..LAYOUT_ATTEMPTS).find_map(|_| try_floor_plan(config, &types, seed, &mut rng)) {
            break p;
        }
        if types.len() <= 1 {
            break single_room(config, types.first().copied().unwrap_or(RoomType::LivingRoom), seed, &mut rng);
        }
        match types.iter().position(|&t| t == RoomType::Hallway) {
            Some(h) => {
                types.remove(h);
            }
            None => {
                types.pop();
            }
        }
    };
    Furnisher::new(plan, config, rng).run()
}

/// The last resort: one room on a square footprint of the smallest side.
fn single_room(config: &GenConfig, kind: RoomType, seed: u64, rng: &mut ChaCha8Rng) -> Plan {
    let s = metres((config.min_side / UNIT - 1e-3).ceil() as i32);
    let rects = [Rect { x0: 0, y0: 0, x1: (s * 5.0).round() as i32, y1: (s * 5.0).round() as i32 }];
    let house = House {
        version: HOUSE_FORMAT_VERSION,
        seed: Some(seed),
        width: s,
        depth: s,
        wall_height: config.wall_height,
        rooms: vec![Room {
            id: 0,
            kind,
            min: [0.0, 0.0],
            max: [s, s],
            floor: floor_material(kind, rng),
            wall: wall_material(kind, rng),
        }],
        walls: walls_of(&rects, config.wall_thickness),
        doors: Vec::new(),
        objects: Vec::new(),
    };
    Plan { house, door_horizontal: Vec::new() }
}

// ---------------------------------------------------------------------------------------------
// Objects

/// Typical width (local x), depth (local y, front is +y) and height of a category in metres.
fn nominal_size(c: Category) -> [f32; 3] {
    use Category::*;
    match c {
        Sofa => [2.0, 0.9, 0.85],
        Armchair => [0.85, 0.85, 0.85],
        Television => [1.1, 0.25, 0.65],
        TvStand => [1.5, 0.45, 0.5],
        CoffeeTable => [1.1, 0.6, 0.42],
        Bed => [1.6, 2.05, 1.0],
        Nightstand => [0.45, 0.4, 0.55],
        Wardrobe => [1.2, 0.6, 2.0],
        Dresser => [1.0, 0.5, 0.85],
        Desk => [1.3, 0.65, 0.75],
        OfficeChair => [0.6, 0.6, 1.0],
        Bookshelf => [0.9, 0.35, 1.8],
        Toilet => [0.4, 0.7, 0.8],
        Sink => [0.55, 0.45, 0.85],
        Bathtub => [1.7, 0.75, 0.55],
        Shower => [0.9, 0.9, 2.0],
        Refrigerator => [0.7, 0.7, 1.8],
        Stove => [0.6, 0.6, 0.9],
        KitchenCabinet => [1.2, 0.6, 2.35],
        DiningTable => [1.6, 0.9, 0.75],
        DiningChair => [0.45, 0.5, 0.9],
        PottedPlant => [0.45, 0.45, 0.9],
        FloorLamp => [0.4, 0.4, 1.6],
        WashingMachine => [0.6, 0.6, 0.85],
        SideTable => [0.5, 0.5, 0.55],
        Piano => [1.5, 0.6, 1.25],
        ShoeRack => [0.8, 0.32, 0.6],
        CoatRack => [0.5, 0.5, 1.75],
        Rug => [2.0, 1.4, 0.01],
        TrashCan => [0.3, 0.3, 0.45],
        Microwave => [0.5, 0.38, 0.3],
        Monitor => [0.55, 0.18, 0.4],
        LaundryBasket => [0.45, 0.4, 0.55],
        TowelRack => [0.6, 0.25, 1.0],
    }
}

/// A realistic instance size: the nominal size with about ±15% jitter per side, in millimetres.
fn size_of(rng: &mut ChaCha8Rng, c: Category) -> [f32; 3] {
    let n = nominal_size(c);
    let mut s = [0.0; 3];
    for (o, v) in s.iter_mut().zip(n) {
        *o = mm(v * uni(rng, 0.87, 1.15));
    }
    if c == Category::Rug {
        s[2] = 0.01;
    }
    s
}

/// Instance colour (the category colour with brightness and per-channel jitter) and pattern.
fn instance_look(rng: &mut ChaCha8Rng, c: Category) -> ([u8; 3], Pattern) {
    use Category::*;
    use Pattern::*;
    let color = jitter_color(rng, c.base_color(), 0.2, 22.0);
    let options: &[(Pattern, f32)] = match c {
        Sofa | Armchair | Bed | Rug => &[(Plain, 2.0), (Noise, 3.0), (Stripes, 2.0), (Checker, 1.0)],
        TvStand | CoffeeTable | Nightstand | Wardrobe | Dresser | Desk | Bookshelf | DiningTable | DiningChair
        | SideTable | ShoeRack | CoatRack | KitchenCabinet | Piano => {
            &[(Plain, 2.0), (Planks, 3.0), (Stripes, 1.0), (Noise, 1.0)]
        }
        PottedPlant | LaundryBasket => &[(Noise, 3.0), (Plain, 1.0), (Checker, 1.0)],
        _ => &[(Plain, 4.0), (Noise, 2.0), (Stripes, 1.0)],
    };
    let weights: Vec<f32> = options.iter().map(|o| o.1).collect();
    (color, options[weighted(rng, &weights)].0)
}

/// One object of a group, in the group's frame (metres; +y points away from the wall or along
/// the group's front); `rot` is in quarter turns relative to the frame.
#[derive(Clone, Debug)]
struct Item {
    cat: Category,
    size: [f32; 3],
    at: [f32; 2],
    rot: u8,
    elevation: f32,
    support: Option<usize>,
    optional: bool,
}

impl Item {
    fn req(cat: Category, size: [f32; 3], at: [f32; 2], rot: u8) -> Item {
        Item { cat, size, at, rot, elevation: 0.0, support: None, optional: false }
    }

    fn opt(cat: Category, size: [f32; 3], at: [f32; 2], rot: u8) -> Item {
        Item { optional: true, ..Item::req(cat, size, at, rot) }
    }

    /// Stands on top of item `support` of the same group, `elevation` above the floor.
    fn on(self, support: usize, elevation: f32) -> Item {
        Item { support: Some(support), elevation: mm(elevation), ..self }
    }
}

/// An object as placed: the house object and the flags placement needs.
#[derive(Clone, Debug)]
struct Placed {
    obj: Object,
    rect: [f32; 4],
    solid: bool,
    optional: bool,
}

fn rotate(l: [f32; 2], frame: u8) -> [f32; 2] {
    let [x, y] = l;
    match frame % 4 {
        0 => [x, y],
        1 => [-y, x],
        2 => [-x, -y],
        _ => [y, -x],
    }
}

fn footprint_rect(pos: [f32; 2], size: [f32; 3], rot: u8) -> [f32; 4] {
    let (fx, fy) = if rot.is_multiple_of(2) { (size[0], size[1]) } else { (size[1], size[0]) };
    [pos[0] - fx / 2.0, pos[1] - fy / 2.0, pos[0] + fx / 2.0, pos[1] + fy / 2.0]
}

/// The along-wall span (lo, hi) and the depth across the room of a room interior's side
/// (0 south, 1 east, 2 north, 3 west: an object backed against side `s` has rotation `s`).
fn wall_span(inr: [f32; 4], s: u8) -> (f32, f32, f32) {
    if s.is_multiple_of(2) { (inr[0], inr[2], inr[3] - inr[1]) } else { (inr[1], inr[3], inr[2] - inr[0]) }
}

fn wall_origin(inr: [f32; 4], s: u8, a: f32, gap: f32) -> [f32; 2] {
    match s % 4 {
        0 => [a, inr[1] + gap],
        1 => [inr[2] - gap, a],
        2 => [a, inr[3] - gap],
        _ => [inr[0] + gap, a],
    }
}

/// The extent of a group's required items along frame axis `axis` (0 = x, 1 = y).
fn extent(items: &[Item], axis: usize) -> (f32, f32) {
    items.iter().filter(|it| !it.optional).fold((f32::INFINITY, f32::NEG_INFINITY), |acc, it| {
        let along_x = it.rot.is_multiple_of(2) == (axis == 0);
        let h = if along_x { it.size[0] } else { it.size[1] } / 2.0;
        (acc.0.min(it.at[axis] - h), acc.1.max(it.at[axis] + h))
    })
}

type Builder<'a> = dyn FnMut(&mut ChaCha8Rng, f32, f32) -> Option<Vec<Item>> + 'a;

/// Places the objects of every room.
struct Furnisher {
    rng: ChaCha8Rng,
    house: House,
    door_horizontal: Vec<bool>,
    placed: Vec<Placed>,
    /// Start index (into `placed`) of every committed group.
    groups: Vec<usize>,
    /// Object-free zones beside the doors and along the open leaves.
    zones: Vec<[f32; 4]>,
    caps: BTreeMap<Category, u32>,
    thickness: f32,
    gap: f32,
    cabinet_height: f32,
    dining_host: Option<usize>,
    washer_host: Option<usize>,
}

impl Furnisher {
    fn new(plan: Plan, config: &GenConfig, mut rng: ChaCha8Rng) -> Furnisher {
        use Category::*;
        let house = plan.house;
        let t = config.wall_thickness;
        let mut zones = Vec::new();
        for (d, &h) in house.doors.iter().zip(&plan.door_horizontal) {
            let (along, across) = if h { (d.center[0], d.center[1]) } else { (d.center[1], d.center[0]) };
            let half = (d.width + DOOR_ZONE_EXTRA) / 2.0;
            let depth = t / 2.0 + DOOR_ZONE_DEPTH;
            let mut local = vec![[along - half, across - depth, along + half, across + depth]];
            if let Some(r0) = house.rooms.get(d.rooms[0] as usize) {
                let mid = if h { r0.min[1] + r0.max[1] } else { r0.min[0] + r0.max[0] };
                let reach = t / 2.0 + 0.35;
                let (c0, c1) = if mid > 2.0 * across { (across, across + reach) } else { (across - reach, across) };
                let start = along + d.width / 2.0;
                local.push([start, c0, start + LEAF_FRACTION * d.width + 0.05, c1]);
            }
            for z in local {
                zones.push(if h { z } else { [z[1], z[0], z[3], z[2]] });
            }
        }
        let mut caps = BTreeMap::new();
        for &c in Category::ALL {
            let cap = match c {
                DiningChair | KitchenCabinet | Bed | Nightstand | Toilet | Sink => 99,
                Armchair | OfficeChair => 2,
                Wardrobe | Bathtub | Shower | TowelRack | Desk | Rug | PottedPlant | FloorLamp | TrashCan
                | Bookshelf | SideTable => 1 + u32::from(chance(&mut rng, 0.3)) + u32::from(chance(&mut rng, 0.1)),
                _ => 1,
            };
            caps.insert(c, cap);
        }
        let find = |k: RoomType| house.rooms.iter().position(|r| r.kind == k);
        let dining_host = match find(RoomType::DiningRoom) {
            Some(r) => Some(r),
            None if chance(&mut rng, 0.8) => {
                let kitchen = find(RoomType::Kitchen).filter(|_| chance(&mut rng, 0.6));
                kitchen.or_else(|| find(RoomType::LivingRoom))
            }
            None => None,
        };
        let washer_host = if chance(&mut rng, 0.55) {
            find(RoomType::Bathroom).or_else(|| find(RoomType::Kitchen))
        } else if chance(&mut rng, 0.5) {
            find(RoomType::Kitchen)
        } else {
            None
        };
        let gap = mm(uni(&mut rng, 0.08, 0.12));
        Furnisher {
            rng,
            house,
            door_horizontal: plan.door_horizontal,
            placed: Vec::new(),
            groups: Vec::new(),
            zones,
            caps,
            thickness: t,
            gap,
            cabinet_height: mm(2.35f32.min(config.wall_height - 0.15)),
            dining_host,
            washer_host,
        }
    }

    fn run(mut self) -> House {
        let priority = |k: RoomType| match k {
            RoomType::LivingRoom => 0,
            RoomType::Kitchen => 1,
            RoomType::DiningRoom => 2,
            RoomType::Office => 3,
            RoomType::Bedroom => 4,
            RoomType::Bathroom => 5,
            RoomType::Hallway => 6,
        };
        let mut order: Vec<usize> = (0..self.house.rooms.len()).collect();
        order.sort_by_key(|&r| (priority(self.house.rooms[r].kind), r));
        for r in order {
            let first_group = self.groups.len();
            match self.house.rooms[r].kind {
                RoomType::LivingRoom => self.living(r),
                RoomType::Kitchen => self.kitchen(r),
                RoomType::DiningRoom => self.dining(r),
                RoomType::Office => self.office(r),
                RoomType::Bedroom => self.bedroom(r),
                RoomType::Bathroom => self.bathroom(r),
                RoomType::Hallway => self.hallway(r),
            }
            self.settle(first_group);
        }
        self.house.objects = self.placed.into_iter().map(|p| p.obj).collect();
        self.house
    }

    fn chance(&mut self, p: f32) -> bool {
        chance(&mut self.rng, p)
    }

    fn count(&self, c: Category) -> u32 {
        self.placed.iter().filter(|p| p.obj.category == c).count() as u32
    }

    fn room_has(&self, room: usize, c: Category) -> bool {
        self.placed.iter().any(|p| p.obj.room as usize == room && p.obj.category == c)
    }

    fn interior(&self, room: usize) -> [f32; 4] {
        let r = &self.house.rooms[room];
        let h = self.thickness / 2.0;
        [r.min[0] + h, r.min[1] + h, r.max[0] - h, r.max[1] - h]
    }

    fn sides(&mut self) -> [u8; 4] {
        let mut s = [0, 1, 2, 3];
        shuffle(&mut self.rng, &mut s);
        s
    }

    /// The objects of a group placed at `origin` with frame rotation `frame`, if every required
    /// item fits (inside the room, clear of the door zones and of every solid object); optional
    /// items that do not fit are left out.
    fn try_group(&self, room: usize, items: &[Item], origin: [f32; 2], frame: u8) -> Option<Vec<Placed>> {
        let inr = self.interior(room);
        let mut slot: Vec<Option<usize>> = vec![None; items.len()];
        let mut out: Vec<Placed> = Vec::new();
        for pass_optional in [false, true] {
            for (gi, it) in items.iter().enumerate().filter(|(_, it)| it.optional == pass_optional) {
                let fits = (|| {
                    if self.count(it.cat) + out.iter().filter(|p| p.obj.category == it.cat).count() as u32
                        >= self.caps.get(&it.cat).copied().unwrap_or(1)
                    {
                        return None;
                    }
                    if let Some(s) = it.support {
                        slot[s]?;
                    }
                    let off = rotate(it.at, frame);
                    let pos = [mm(origin[0] + off[0]), mm(origin[1] + off[1])];
                    let rot = (frame + it.rot) % 4;
                    let rect = footprint_rect(pos, it.size, rot);
                    if !inside(rect, inr) {
                        return None;
                    }
                    let solid = it.cat != Category::Rug && it.support.is_none();
                    if solid
                        && (self.zones.iter().any(|&z| overlaps(rect, z))
                            || self.placed.iter().chain(out.iter()).any(|p| p.solid && overlaps(rect, p.rect)))
                    {
                        return None;
                    }
                    if it.elevation + it.size[2] > self.house.wall_height - 0.05 {
                        return None;
                    }
                    let obj = Object {
                        id: 0,
                        category: it.cat,
                        position: pos,
                        elevation: it.elevation,
                        rotation: rot,
                        size: it.size,
                        color: [0, 0, 0],
                        pattern: Pattern::Plain,
                        room: room as u32,
                    };
                    Some(Placed { obj, rect, solid, optional: it.optional })
                })();
                match fits {
                    Some(p) => {
                        slot[gi] = Some(out.len());
                        out.push(p);
                    }
                    None if !pass_optional => return None,
                    None => {}
                }
            }
        }
        Some(out)
    }

    fn commit(&mut self, group: Vec<Placed>) {
        self.groups.push(self.placed.len());
        for mut p in group {
            p.obj.id = self.placed.len() as u32;
            let (color, pattern) = instance_look(&mut self.rng, p.obj.category);
            p.obj.color = color;
            p.obj.pattern = pattern;
            self.placed.push(p);
        }
    }

    /// Places a group backed against one of the room's walls. `build` gets the usable wall length
    /// and room depth and returns the group with its back line at frame y = 0; `corner` puts the
    /// group at an end of the wall, otherwise along positions are drawn (ends included). Up to
    /// `rounds` rounds, each with freshly built groups.
    fn place_wall(&mut self, room: usize, corner: bool, rounds: usize, build: &mut Builder) -> bool {
        let inr = self.interior(room);
        let g = self.gap;
        for _ in 0..rounds {
            for s in self.sides() {
                let (lo, hi, across) = wall_span(inr, s);
                let Some(items) = build(&mut self.rng, hi - lo - 2.0 * g, across - 2.0 * g) else {
                    continue;
                };
                let (xmin, xmax) = extent(&items, 0);
                let (amin, amax) = if s < 2 { (lo + g - xmin, hi - g - xmax) } else { (lo + g + xmax, hi - g + xmin) };
                if amax.is_nan() || amin.is_nan() || amax < amin - 1e-4 {
                    continue;
                }
                let mut cands = vec![amin, amax];
                if self.rng.random::<bool>() {
                    cands.reverse();
                }
                if !corner {
                    let mut v: Vec<f32> = (0..5).map(|_| uni(&mut self.rng, amin, amax)).collect();
                    v.push((amin + amax) / 2.0);
                    v.extend(cands);
                    cands = v;
                }
                for a in cands {
                    if let Some(group) = self.try_group(room, &items, wall_origin(inr, s, a, g), s) {
                        self.commit(group);
                        return true;
                    }
                }
            }
        }
        false
    }

    /// Places a free-standing group as near the middle of the room as it fits, trying frames
    /// along the room's longer side first. `build` gets the room's interior length and width in
    /// that frame (smaller in later rounds). A group that fits is checked against the navigation
    /// grid at once (a free-standing group can cut a room in two) and moved on if it fails.
    fn place_free(&mut self, room: usize, build: &mut Builder) -> bool {
        let mut nav_budget = 4;
        let inr = self.interior(room);
        let (w, h) = (inr[2] - inr[0], inr[3] - inr[1]);
        let centre = [(inr[0] + inr[2]) / 2.0, (inr[1] + inr[3]) / 2.0];
        let along: [u8; 2] = if w >= h { [0, 2] } else { [1, 3] };
        let frames = [along[0], along[1], (along[0] + 1) % 4, (along[1] + 1) % 4];
        for shrink in [1.0, 0.85, 0.7] {
            let Some(items) = build(&mut self.rng, w.max(h) * shrink, w.min(h) * shrink) else {
                continue;
            };
            for frame in frames {
                let ((lx0, lx1), (ly0, ly1)) = (extent(&items, 0), extent(&items, 1));
                let corners = [[lx0, ly0], [lx1, ly1]].map(|c| rotate(c, frame));
                let (x0, x1) = (corners[0][0].min(corners[1][0]), corners[0][0].max(corners[1][0]));
                let (y0, y1) = (corners[0][1].min(corners[1][1]), corners[0][1].max(corners[1][1]));
                // origins for which the required items' bounding box stays inside the room
                let (ox0, ox1) = (inr[0] - x0, inr[2] - x1);
                let (oy0, oy1) = (inr[1] - y0, inr[3] - y1);
                if ox1 < ox0 || oy1 < oy0 {
                    continue;
                }
                let steps = |a: f32, b: f32| ((b - a) / UNIT).floor() as i32;
                let mut cands: Vec<(f32, [f32; 2])> = Vec::new();
                for i in 0..=steps(ox0, ox1).min(40) {
                    for j in 0..=steps(oy0, oy1).min(40) {
                        let o = [ox0 + i as f32 * UNIT, oy0 + j as f32 * UNIT];
                        let (dx, dy) = (o[0] - centre[0], o[1] - centre[1]);
                        let d = (dx * dx + dy * dy).sqrt() + uni(&mut self.rng, 0.0, 0.3);
                        cands.push((d, o));
                    }
                }
                cands.sort_by(|a, b| a.0.total_cmp(&b.0));
                for &(_, origin) in cands.iter().take(60) {
                    if let Some(group) = self.try_group(room, &items, origin, frame) {
                        let mark = self.placed.len();
                        self.commit(group);
                        if self.nav_ok() {
                            return true;
                        }
                        self.placed.truncate(mark);
                        self.groups.pop();
                        nav_budget -= 1;
                        if nav_budget == 0 {
                            return false;
                        }
                    }
                }
            }
        }
        false
    }

    /// One object with its back to a wall.
    fn single(&mut self, room: usize, cat: Category, corner: bool) -> bool {
        if self.count(cat) >= self.caps.get(&cat).copied().unwrap_or(1) {
            return false;
        }
        self.place_wall(room, corner, 2, &mut |rng, _, _| {
            let s = size_of(rng, cat);
            Some(vec![Item::req(cat, s, [0.0, s[1] / 2.0], 0)])
        })
    }

    /// Checks the room's groups against the navigation grid: if the free space is no longer one
    /// component (or a door cell is blocked), the groups are re-added one at a time, each kept in
    /// full, with its required items only, or not at all.
    fn settle(&mut self, first_group: usize) {
        let Some(&start) = self.groups.get(first_group) else {
            return;
        };
        if self.nav_ok() {
            return;
        }
        let mut ends: Vec<usize> = self.groups[first_group + 1..].to_vec();
        ends.push(self.placed.len());
        let tail: Vec<Placed> = self.placed.split_off(start);
        let mut groups: Vec<Vec<Placed>> = Vec::new();
        let mut begin = start;
        for end in ends {
            groups.push(tail[begin - start..end - start].to_vec());
            begin = end;
        }
        self.groups.truncate(first_group);
        for g in groups {
            let required: Vec<Placed> = g.iter().filter(|p| !p.optional).cloned().collect();
            let mut variants = vec![g.clone()];
            if required.len() < g.len() && !required.is_empty() {
                variants.push(required);
            }
            for v in variants {
                let mark = self.placed.len();
                self.groups.push(mark);
                for mut p in v {
                    p.obj.id = self.placed.len() as u32;
                    self.placed.push(p);
                }
                if self.nav_ok() {
                    break;
                }
                self.placed.truncate(mark);
                self.groups.pop();
            }
        }
    }

    fn nav_ok(&mut self) -> bool {
        self.house.objects = self.placed.iter().map(|p| p.obj.clone()).collect();
        let ok = nav_ok(&self.house, &self.door_horizontal);
        self.house.objects.clear();
        ok
    }

    // --- rooms ---

    fn living(&mut self, r: usize) {
        use Category::*;
        if !self.place_wall(r, false, 3, &mut living_group) {
            self.place_wall(r, false, 2, &mut sofa_group);
        }
        if self.dining_host == Some(r) {
            self.place_free(r, &mut dining_group);
        }
        for (cat, p, corner) in [
            (Piano, 0.3, false),
            (Bookshelf, 0.6, false),
            (PottedPlant, 0.7, true),
            (FloorLamp, 0.5, true),
            (Armchair, 0.25, true),
            (SideTable, 0.2, true),
            (TrashCan, 0.15, true),
        ] {
            if self.chance(p) {
                self.single(r, cat, corner);
            }
        }
    }

    fn kitchen(&mut self, r: usize) {
        use Category::*;
        let ch = self.cabinet_height;
        let corner = self.rng.random::<bool>();
        self.place_wall(r, corner, 3, &mut |rng, along, _| kitchen_run(rng, along, ch));
        if !self.room_has(r, Refrigerator) {
            self.single(r, Refrigerator, false);
        }
        if self.chance(0.5) {
            self.place_wall(r, true, 1, &mut |rng, along, _| {
                let len = mm(uni(rng, 0.8, 1.8).min(along));
                let depth = mm(uni(rng, 0.58, 0.64));
                (len >= 0.6).then(|| vec![Item::req(KitchenCabinet, [len, depth, ch], [0.0, depth / 2.0], 0)])
            });
        }
        if self.washer_host == Some(r) {
            self.single(r, WashingMachine, false);
        }
        if self.dining_host == Some(r) {
            self.place_free(r, &mut dining_group);
        }
        for (cat, p) in [(TrashCan, 0.6), (PottedPlant, 0.25)] {
            if self.chance(p) {
                self.single(r, cat, true);
            }
        }
    }

    fn dining(&mut self, r: usize) {
        use Category::*;
        self.place_free(r, &mut dining_group);
        for (cat, p, corner) in
            [(PottedPlant, 0.5, true), (SideTable, 0.3, false), (Bookshelf, 0.2, false), (FloorLamp, 0.3, true)]
        {
            if self.chance(p) {
                self.single(r, cat, corner);
            }
        }
    }

    fn office(&mut self, r: usize) {
        use Category::*;
        self.place_wall(r, false, 3, &mut |rng, _, _| Some(desk_group(rng, true)));
        for (cat, p, corner) in [
            (Bookshelf, 0.8, false),
            (FloorLamp, 0.4, true),
            (PottedPlant, 0.4, true),
            (TrashCan, 0.4, true),
            (Armchair, 0.2, true),
        ] {
            if self.chance(p) {
                self.single(r, cat, corner);
            }
        }
    }

    fn bedroom(&mut self, r: usize) {
        use Category::*;
        self.place_wall(r, false, 4, &mut bed_group);
        self.single(r, Wardrobe, false);
        if self.chance(0.5) {
            self.single(r, Dresser, false);
        }
        if self.count(Desk) == 0 && self.chance(0.4) {
            self.place_wall(r, false, 1, &mut |rng, _, _| Some(desk_group(rng, false)));
        }
        for (cat, p, corner) in [
            (FloorLamp, 0.3, true),
            (PottedPlant, 0.3, true),
            (LaundryBasket, 0.3, true),
            (Armchair, 0.15, true),
            (Bookshelf, 0.2, false),
        ] {
            if self.chance(p) {
                self.single(r, cat, corner);
            }
        }
    }

    fn bathroom(&mut self, r: usize) {
        use Category::*;
        let inr = self.interior(r);
        let long = (inr[2] - inr[0]).max(inr[3] - inr[1]);
        let tub_first = long >= 1.9 && self.chance(0.6);
        let order = if tub_first { [Bathtub, Shower] } else { [Shower, Bathtub] };
        for cat in order {
            if self.single(r, cat, true) {
                break;
            }
        }
        self.single(r, Toilet, false);
        self.single(r, Sink, false);
        self.single(r, TowelRack, false);
        if self.washer_host == Some(r) {
            self.single(r, WashingMachine, false);
        } else if self.chance(0.4) {
            self.single(r, LaundryBasket, true);
        }
        if self.chance(0.5) {
            self.single(r, TrashCan, true);
        }
    }

    fn hallway(&mut self, r: usize) {
        use Category::*;
        if self.chance(0.8) {
            self.single(r, ShoeRack, false);
        }
        if self.chance(0.7) {
            self.single(r, CoatRack, true);
        }
        if self.chance(0.6) {
            self.place_free(r, &mut |rng, len, width| {
                let size = [mm(len * uni(rng, 0.4, 0.7)), mm((width - 0.3).max(0.5)), 0.01];
                Some(vec![Item::req(Rug, size, [0.0, 0.0], 0)])
            });
        }
        if self.chance(0.3) {
            self.single(r, PottedPlant, true);
        }
    }
}

// --- group builders (frame: back line at y = 0, +y into the room) ---

/// TV stand against the wall with the television on it, a sofa facing it (against the opposite
/// wall, or free-standing if the room is deep), a coffee table between, optional armchairs
/// beside the table, a side table and a lamp at the sofa's ends, and a rug.
fn living_group(rng: &mut ChaCha8Rng, along: f32, across: f32) -> Option<Vec<Item>> {
    use Category::*;
    let stand = size_of(rng, TvStand);
    let mut tv = size_of(rng, Television);
    tv[0] = mm(tv[0].min(stand[0] - 0.1));
    tv[1] = mm(tv[1].min(stand[1] - 0.05));
    let sofa = size_of(rng, Sofa);
    let stand_front = stand[1];
    let mut view = across - sofa[1] - stand_front;
    if view < 1.3 {
        return None;
    }
    if view > 3.4 {
        view = uni(rng, 2.2, 3.2);
    } else if view > 1.8 && chance(rng, 0.4) {
        // a free-standing sofa leaves the wall behind it usable (and dodges door zones there)
        view = uni(rng, 1.6, view);
    }
    let sofa_front = mm(stand_front + view);
    let mut items = vec![
        Item::req(TvStand, stand, [0.0, stand[1] / 2.0], 0),
        Item::req(Television, tv, [0.0, stand[1] / 2.0], 0).on(0, stand[2]),
        Item::req(Sofa, sofa, [0.0, sofa_front + sofa[1] / 2.0], 2),
    ];
    let mut mid = (stand_front + sofa_front) / 2.0;
    let mut half = 0.5;
    if view >= 1.6 {
        let mut ct = size_of(rng, CoffeeTable);
        ct[1] = mm(ct[1].min(view - 0.35 - 0.6));
        ct[0] = mm(ct[0].min(sofa[0] - 0.2));
        if ct[1] >= 0.35 {
            mid = sofa_front - 0.35 - ct[1] / 2.0;
            half = ct[0] / 2.0;
            items.push(Item::opt(CoffeeTable, ct, [0.0, mid], 0));
        }
    }
    let chairs = weighted(rng, &[0.35, 0.4, 0.25]);
    let ac = size_of(rng, Armchair);
    let first = if rng.random::<bool>() { 1.0 } else { -1.0 };
    for k in 0..chairs {
        let sign = if k == 0 { first } else { -first };
        let fits = mid - ac[0] / 2.0 >= stand_front + 0.1 && mid + ac[0] / 2.0 <= sofa_front - 0.05;
        if fits {
            let rot = if sign < 0.0 { 3 } else { 1 };
            items.push(Item::opt(Armchair, ac, [sign * (half + 0.35 + ac[1] / 2.0), mid], rot));
        }
    }
    let ends = if rng.random::<bool>() { [1.0, -1.0] } else { [-1.0, 1.0] };
    if chance(rng, 0.5) {
        let st = size_of(rng, SideTable);
        items.push(Item::opt(
            SideTable,
            st,
            [ends[0] * (sofa[0] + st[0]) / 2.0 + ends[0] * 0.05, sofa_front + sofa[1] - st[1] / 2.0],
            2,
        ));
    }
    if chance(rng, 0.4) {
        let fl = size_of(rng, FloorLamp);
        items.push(Item::opt(
            FloorLamp,
            fl,
            [ends[1] * ((sofa[0] + fl[0]) / 2.0 + 0.05), sofa_front + sofa[1] - fl[1] / 2.0],
            2,
        ));
    }
    if chance(rng, 0.6) {
        let size = [mm(uni(rng, 1.6, 2.6).min(along - 0.3)), mm(uni(rng, 1.2, 2.2).min(view + 0.3)), 0.01];
        items.push(Item::opt(Rug, size, [0.0, (stand_front + sofa_front) / 2.0 + 0.15], 0));
    }
    Some(items)
}

/// A sofa with a coffee table in front of it (no television).
fn sofa_group(rng: &mut ChaCha8Rng, _along: f32, across: f32) -> Option<Vec<Item>> {
    use Category::*;
    let sofa = size_of(rng, Sofa);
    let ct = size_of(rng, CoffeeTable);
    if across < sofa[1] + 1.0 {
        return None;
    }
    Some(vec![
        Item::req(Sofa, sofa, [0.0, sofa[1] / 2.0], 0),
        Item::opt(CoffeeTable, ct, [0.0, sofa[1] + 0.35 + ct[1] / 2.0], 0),
    ])
}

/// A run of kitchen cabinets with the stove inside it, a refrigerator at one end and a microwave
/// on the worktop.
fn kitchen_run(rng: &mut ChaCha8Rng, along: f32, cabinet_height: f32) -> Option<Vec<Item>> {
    use Category::*;
    let depth = mm(uni(rng, 0.58, 0.64));
    let worktop = mm(cabinet_height * 0.38);
    let stove = [mm(uni(rng, 0.56, 0.66)), depth, worktop];
    let mut fridge = chance(rng, 0.75).then(|| size_of(rng, Refrigerator));
    if let Some(f) = fridge.as_mut() {
        f[1] = mm(f[1].min(0.75));
    }
    let want = uni(rng, 1.8, 3.8).min(along);
    let fridge_len = |f: &Option<[f32; 3]>| f.map_or(0.0, |f| f[0] + 0.03);
    let mut rest = want - stove[0] - fridge_len(&fridge);
    if rest < 0.4 && fridge.is_some() {
        fridge = None;
        rest = want - stove[0];
    }
    if rest < 0.4 {
        return None;
    }
    let (l1, l2) = if rest >= 0.8 {
        let l1 = mm((rest * uni(rng, 0.3, 0.7)).clamp(0.4, rest - 0.4));
        (l1, mm(rest - l1))
    } else {
        (mm(rest), 0.0)
    };
    let mirror = if rng.random::<bool>() { 1.0 } else { -1.0 };
    let total = l1 + stove[0] + l2 + fridge_len(&fridge);
    let mut x = -total / 2.0;
    let mut items = Vec::new();
    let mut cabinets = Vec::new();
    if let Some(f) = fridge {
        items.push(Item::opt(Refrigerator, f, [mirror * (x + f[0] / 2.0), f[1] / 2.0], 0));
        x += f[0] + 0.03;
    }
    for (kind, len) in [(KitchenCabinet, l1), (Stove, stove[0]), (KitchenCabinet, l2)] {
        if len <= 0.0 {
            continue;
        }
        let size = if kind == Stove { stove } else { [len, depth, cabinet_height] };
        if kind == KitchenCabinet {
            cabinets.push((items.len(), len, x + len / 2.0));
        }
        items.push(Item::req(kind, size, [mirror * (x + len / 2.0), depth / 2.0], 0));
        x += len;
    }
    if let Some(&(idx, len, cx)) = cabinets.iter().max_by(|a, b| a.1.total_cmp(&b.1))
        && chance(rng, 0.75)
    {
        let mut mw = size_of(rng, Microwave);
        mw[0] = mm(mw[0].min(len - 0.1));
        mw[1] = mm(mw[1].min(depth - 0.05));
        if mw[0] >= 0.3 {
            let off = uni(rng, -(len - mw[0]) / 2.0 + 0.05, (len - mw[0]) / 2.0 - 0.05);
            items.push(Item::opt(Microwave, mw, [mirror * (cx + off), mw[1] / 2.0 + 0.02], 0).on(idx, worktop));
        }
    }
    Some(items)
}

/// A dining table (frame centre) with chairs facing it on both long sides and maybe the ends.
fn dining_group(rng: &mut ChaCha8Rng, len: f32, width: f32) -> Option<Vec<Item>> {
    use Category::*;
    let mut table = size_of(rng, DiningTable);
    let chair = size_of(rng, DiningChair);
    let gap = 0.06;
    table[0] = mm(table[0].min(len - 0.8));
    table[1] = mm(table[1].min(width - 2.0 * (chair[1] + gap) - 0.4));
    if table[0] < 0.8 || table[1] < 0.6 {
        return None;
    }
    let mut items = vec![Item::req(DiningTable, table, [0.0, 0.0], 0)];
    let per_side = (((table[0] - 0.1) / 0.62).floor() as usize).clamp(1, 3);
    let spacing = table[0] / per_side as f32;
    for (sy, rot) in [(-1.0, 0u8), (1.0, 2u8)] {
        for k in 0..per_side {
            let x = -table[0] / 2.0 + spacing * (k as f32 + 0.5);
            let at = [x, sy * (table[1] / 2.0 + gap + chair[1] / 2.0)];
            items.push(if k == per_side / 2 {
                Item::req(DiningChair, chair, at, rot)
            } else {
                Item::opt(DiningChair, chair, at, rot)
            });
        }
    }
    for (sx, rot) in [(-1.0, 3u8), (1.0, 1u8)] {
        if chance(rng, 0.5) {
            items.push(Item::opt(DiningChair, chair, [sx * (table[0] / 2.0 + gap + chair[1] / 2.0), 0.0], rot));
        }
    }
    if chance(rng, 0.4) {
        items.push(Item::opt(Rug, [mm(table[0] + 1.2), mm(table[1] + 1.2), 0.01], [0.0, 0.0], 0));
    }
    Some(items)
}

/// A bed with its headboard at the wall, nightstands flanking it and maybe a rug under it.
fn bed_group(rng: &mut ChaCha8Rng, _along: f32, across: f32) -> Option<Vec<Item>> {
    use Category::*;
    let mut bed = size_of(rng, Bed);
    if chance(rng, 0.35) || bed[1] > across - 0.5 {
        bed[0] = mm(bed[0] * 0.62);
        bed[1] = mm(bed[1].min(2.0));
    }
    if bed[1] > across - 0.5 {
        return None;
    }
    let mut items = vec![Item::req(Bed, bed, [0.0, bed[1] / 2.0], 0)];
    let ns = size_of(rng, Nightstand);
    for sx in [-1.0, 1.0] {
        if chance(rng, 0.85) {
            items.push(Item::opt(
                Nightstand,
                ns,
                [sx * ((bed[0] + ns[0]) / 2.0 + uni(rng, 0.02, 0.06)), ns[1] / 2.0],
                0,
            ));
        }
    }
    if chance(rng, 0.35) {
        let size = [mm(bed[0] + uni(rng, 0.6, 1.0)), mm(bed[1] * uni(rng, 0.6, 0.8)), 0.01];
        items.push(Item::opt(Rug, size, [0.0, bed[1] * 0.6], 0));
    }
    Some(items)
}

/// A desk against the wall with an office chair in front of it and maybe a monitor on it.
fn desk_group(rng: &mut ChaCha8Rng, monitor: bool) -> Vec<Item> {
    use Category::*;
    let desk = size_of(rng, Desk);
    let chair = size_of(rng, OfficeChair);
    let mut items = vec![
        Item::req(Desk, desk, [0.0, desk[1] / 2.0], 0),
        Item::opt(OfficeChair, chair, [uni(rng, -0.1, 0.1), desk[1] + 0.08 + chair[1] / 2.0], 2),
    ];
    if monitor || chance(rng, 0.4) {
        let mut mon = size_of(rng, Monitor);
        mon[0] = mm(mon[0].min(desk[0] - 0.2));
        items.push(Item::opt(Monitor, mon, [uni(rng, -0.1, 0.1), mon[1] / 2.0 + 0.05], 0).on(0, desk[2]));
    }
    items
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::collections::BTreeSet;
    use std::sync::OnceLock;

    const N: u64 = 200;

    /// Houses 0..N, generated once for all the tests that inspect them.
    fn houses() -> &'static [House] {
        static HOUSES: OnceLock<Vec<House>> = OnceLock::new();
        HOUSES.get_or_init(|| (0..N).map(generate).collect())
    }

    fn rect_of(o: &Object) -> [f32; 4] {
        footprint_rect(o.position, o.size, o.rotation)
    }

    fn front(o: &Object) -> [f32; 2] {
        rotate([0.0, 1.0], o.rotation)
    }

    fn gap_between(a: [f32; 4], b: [f32; 4]) -> f32 {
        let dx = (a[0] - b[2]).max(b[0] - a[2]).max(0.0);
        let dy = (a[1] - b[3]).max(b[1] - a[3]).max(0.0);
        dx.hypot(dy)
    }

    fn dot(a: [f32; 2], b: [f32; 2]) -> f32 {
        a[0] * b[0] + a[1] * b[1]
    }

    fn towards(from: [f32; 2], to: [f32; 2]) -> [f32; 2] {
        [to[0] - from[0], to[1] - from[1]]
    }

    /// Whether a door lies on a horizontal wall (one that contains its centre).
    fn door_horizontal(h: &House, d: &Door) -> bool {
        h.walls.iter().any(|w| {
            let t = w.thickness / 2.0 + 1e-3;
            (w.a[1] - w.b[1]).abs() < 1e-3
                && (d.center[1] - w.a[1]).abs() <= t
                && d.center[0] >= w.a[0].min(w.b[0])
                && d.center[0] <= w.a[0].max(w.b[0])
        })
    }

    fn is_multiple_of_grid(v: f32) -> bool {
        (v / UNIT - (v / UNIT).round()).abs() < 1e-3
    }

    /// Everything a generated house must satisfy, for the property tests over configurations.
    fn check_house(h: &House, config: &GenConfig) -> Result<(), String> {
        h.validate().map_err(|e| e.to_string())?;
        if h.rooms.is_empty() || h.rooms.len() > config.max_rooms {
            return Err(format!("{} rooms", h.rooms.len()));
        }
        for v in [h.width, h.depth] {
            if v < config.min_side - 1e-3 || v > config.max_side + 1e-3 || !is_multiple_of_grid(v) {
                return Err(format!("footprint side {v}"));
            }
        }
        let area: f32 = h.rooms.iter().map(|r| (r.max[0] - r.min[0]) * (r.max[1] - r.min[1])).sum();
        if (area - h.width * h.depth).abs() > 1e-2 {
            return Err(format!("rooms cover {area} m² of {} m²", h.width * h.depth));
        }
        let horizontal: Vec<bool> = h.doors.iter().map(|d| door_horizontal(h, d)).collect();
        if !nav_ok(h, &horizontal) {
            return Err("free space is not one component or a door cell is blocked".into());
        }
        Ok(())
    }

    #[test]
    fn same_seed_gives_byte_identical_houses() {
        for seed in [0, 1, 42, 9_999, u64::MAX, house_seed(Split::Test, 3).unwrap()] {
            let a = generate(seed);
            assert_eq!(a.seed, Some(seed));
            assert_eq!(a.to_json(), generate(seed).to_json(), "seed {seed}");
        }
    }

    #[test]
    fn different_seeds_give_different_houses() {
        let texts: BTreeSet<String> = houses().iter().take(50).map(House::to_json).collect();
        assert_eq!(texts.len(), 50);
        let plans: BTreeSet<String> = houses()
            .iter()
            .take(50)
            .map(|h| format!("{:?}", h.rooms.iter().map(|r| (r.min, r.max)).collect::<Vec<_>>()))
            .collect();
        assert!(plans.len() >= 40, "only {} distinct floor plans in 50 houses", plans.len());
    }

    #[test]
    fn every_house_validates_and_tiles_its_footprint_on_the_grid() {
        let config = GenConfig::default();
        for h in houses() {
            check_house(h, &config).unwrap_or_else(|e| panic!("seed {:?}: {e}", h.seed));
            for r in &h.rooms {
                for v in [r.min[0], r.min[1], r.max[0], r.max[1]] {
                    assert!(is_multiple_of_grid(v), "seed {:?}: room edge {v}", h.seed);
                }
                let (a, b) =
                    ((r.max[0] - r.min[0]).min(r.max[1] - r.min[1]), (r.max[0] - r.min[0]).max(r.max[1] - r.min[1]));
                if r.kind == RoomType::Hallway {
                    assert!((1.2 - 1e-3..=1.6 + 1e-3).contains(&a), "hallway {a} m wide");
                } else {
                    assert!(a >= 2.0 - 1e-3 && b <= 3.0 * a + 1e-3, "seed {:?}: room {a} x {b}", h.seed);
                }
            }
            for w in &h.walls {
                assert_eq!(w.thickness, config.wall_thickness);
                assert!(w.a.iter().chain(&w.b).all(|&v| is_multiple_of_grid(v)));
            }
        }
    }

    #[test]
    fn room_counts_and_footprints_cover_their_ranges() {
        let counts: BTreeSet<usize> = houses().iter().map(|h| h.rooms.len()).collect();
        assert_eq!(counts, (1..=8).collect::<BTreeSet<_>>());
        let sides: Vec<f32> = houses().iter().flat_map(|h| [h.width, h.depth]).collect();
        assert!(sides.iter().all(|&s| (6.0..=20.0).contains(&s)));
        let lo = sides.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = sides.iter().copied().fold(0.0, f32::max);
        assert!(lo <= 6.5 && hi >= 14.0, "footprint sides only span {lo}..{hi} m");
    }

    #[test]
    fn every_room_type_and_at_least_thirty_categories_occur() {
        let kinds: BTreeSet<&str> = houses().iter().flat_map(|h| h.rooms.iter().map(|r| r.kind.name())).collect();
        assert_eq!(kinds.len(), RoomType::ALL.len(), "{kinds:?}");
        let cats: BTreeSet<Category> = houses().iter().flat_map(|h| h.objects.iter().map(|o| o.category)).collect();
        assert!(cats.len() >= 30, "only {} categories: {cats:?}", cats.len());
        let mean = houses().iter().map(|h| h.objects.len()).sum::<usize>() as f32 / N as f32;
        assert!(mean >= 10.0, "only {mean} objects per house");
    }

    #[test]
    fn most_categories_are_unique_and_targets_exist() {
        use Category::*;
        for h in houses() {
            for c in
                [Sofa, Television, TvStand, CoffeeTable, Refrigerator, Stove, Microwave, DiningTable, Piano, Monitor]
            {
                assert!(h.objects.iter().filter(|o| o.category == c).count() <= 1, "seed {:?}: {c:?} repeats", h.seed);
            }
            if h.objects.len() >= 3 {
                assert!(!h.unique_categories().is_empty(), "seed {:?} has no target", h.seed);
            }
        }
        let mean = houses().iter().map(|h| h.unique_categories().len()).sum::<usize>() as f32 / N as f32;
        assert!(mean >= 8.0, "only {mean} target categories per house");
    }

    #[test]
    fn instance_colours_and_patterns_vary() {
        let sofas: Vec<&Object> =
            houses().iter().flat_map(|h| &h.objects).filter(|o| o.category == Category::Sofa).collect();
        let colours: BTreeSet<[u8; 3]> = sofas.iter().map(|o| o.color).collect();
        let patterns: BTreeSet<String> = sofas.iter().map(|o| format!("{:?}", o.pattern)).collect();
        assert!(sofas.len() >= 50 && colours.len() * 10 >= sofas.len() * 9 && patterns.len() >= 3);
        let sizes: BTreeSet<String> = sofas.iter().map(|o| format!("{:?}", o.size)).collect();
        assert!(sizes.len() * 10 >= sofas.len() * 9);
        for o in &sofas {
            let n = nominal_size(Category::Sofa);
            assert!((0..3).all(|k| o.size[k] >= n[k] * 0.86 && o.size[k] <= n[k] * 1.16), "{:?}", o.size);
        }
        let floors: BTreeSet<String> =
            houses().iter().flat_map(|h| h.rooms.iter().map(|r| format!("{:?}", r.floor.pattern))).collect();
        let walls: BTreeSet<String> =
            houses().iter().flat_map(|h| h.rooms.iter().map(|r| format!("{:?}", r.wall.pattern))).collect();
        assert!(floors.len() >= 3 && walls.len() >= 3, "{floors:?} {walls:?}");
    }

    #[test]
    fn doors_connect_every_room_with_bathrooms_as_leaves() {
        let mut loops = 0;
        for h in houses() {
            let n = h.rooms.len();
            let mut seen = vec![false; n];
            seen[0] = true;
            let mut stack = vec![0usize];
            while let Some(r) = stack.pop() {
                for d in &h.doors {
                    let [a, b] = d.rooms.map(|x| x as usize);
                    for (p, q) in [(a, b), (b, a)] {
                        if p == r && !seen[q] {
                            seen[q] = true;
                            stack.push(q);
                        }
                    }
                }
            }
            assert!(seen.iter().all(|&s| s), "seed {:?}: rooms not connected", h.seed);
            loops += usize::from(h.doors.len() > n - 1);
            for r in h.rooms.iter().filter(|r| r.kind == RoomType::Bathroom && n > 1) {
                assert_eq!(h.doors.iter().filter(|d| d.rooms.contains(&r.id)).count(), 1, "seed {:?}", h.seed);
            }
            for d in &h.doors {
                assert!((0.9..=1.1).contains(&d.width) && d.height == DOOR_HEIGHT);
                assert!(d.width - 0.1 >= 0.8 - 1e-4, "clear width between the jambs");
            }
        }
        assert!(loops >= 10, "only {loops} houses have a door loop");
    }

    #[test]
    fn free_space_is_one_component_and_every_door_cell_is_free() {
        for h in houses() {
            let grid = NavGrid::new(&Scene::new(h), AGENT_RADIUS);
            let (_, count) = grid.components();
            assert_eq!(count, 1, "seed {:?}", h.seed);
            assert!(grid.free_count() > 50);
            for d in &h.doors {
                for (x, y) in door_cells(d, door_horizontal(h, d)) {
                    assert!(grid.is_free(x, y), "seed {:?}: door {:?} cell ({x}, {y}) blocked", h.seed, d.center);
                }
            }
        }
    }

    #[test]
    fn objects_keep_clear_of_each_other_and_of_doors() {
        for h in houses() {
            let t = h.walls[0].thickness;
            let standing: Vec<&Object> =
                h.objects.iter().filter(|o| o.category != Category::Rug && o.elevation == 0.0).collect();
            for (i, a) in standing.iter().enumerate() {
                for b in &standing[i + 1..] {
                    assert!(!overlaps(rect_of(a), rect_of(b)), "seed {:?}: {a:?} overlaps {b:?}", h.seed);
                }
                for d in &h.doors {
                    let half = (d.width + DOOR_ZONE_EXTRA) / 2.0;
                    let depth = t / 2.0 + DOOR_ZONE_DEPTH;
                    let z = if door_horizontal(h, d) {
                        [d.center[0] - half, d.center[1] - depth, d.center[0] + half, d.center[1] + depth]
                    } else {
                        [d.center[0] - depth, d.center[1] - half, d.center[0] + depth, d.center[1] + half]
                    };
                    assert!(!overlaps(rect_of(a), z), "seed {:?}: {:?} in front of a door", h.seed, a.category);
                }
            }
            // elevated objects stand on a support in the same room whose top is their base
            for o in h.objects.iter().filter(|o| o.elevation > 0.0) {
                let r = rect_of(o);
                let support = h.objects.iter().find(|s| {
                    s.elevation == 0.0 && s.room == o.room && inside(r, rect_of(s)) && {
                        let top = if s.category == Category::KitchenCabinet { s.size[2] * 0.38 } else { s.size[2] };
                        (top - o.elevation).abs() < 2e-3
                    }
                });
                let expected = match o.category {
                    Category::Television => Category::TvStand,
                    Category::Monitor => Category::Desk,
                    Category::Microwave => Category::KitchenCabinet,
                    c => panic!("unexpected elevated {c:?}"),
                };
                assert_eq!(support.map(|s| s.category), Some(expected), "seed {:?}", h.seed);
                if o.category == Category::Microwave {
                    assert!((0.8..=1.0).contains(&o.elevation), "worktop at {}", o.elevation);
                }
            }
        }
    }

    #[test]
    fn wall_furniture_has_its_back_to_a_wall() {
        use Category::*;
        let mut checked = 0;
        for h in houses() {
            let t = h.walls[0].thickness;
            for o in h.objects.iter().filter(|o| {
                [Wardrobe, Bookshelf, TvStand, Refrigerator, KitchenCabinet, Toilet, Sink, Dresser, Piano]
                    .contains(&o.category)
            }) {
                let room = &h.rooms[o.room as usize];
                let r = rect_of(o);
                // distance from the object's back face to the wall face behind it
                let back = match o.rotation {
                    0 => r[1] - (room.min[1] + t / 2.0),
                    1 => (room.max[0] - t / 2.0) - r[2],
                    2 => (room.max[1] - t / 2.0) - r[3],
                    _ => r[0] - (room.min[0] + t / 2.0),
                };
                assert!((0.05..=0.15).contains(&back), "seed {:?}: {:?} is {back} m from its wall", h.seed, o.category);
                checked += 1;
            }
        }
        assert!(checked > 300);
    }

    #[test]
    fn every_television_faces_a_sofa_that_faces_it() {
        let mut n = 0;
        for h in houses() {
            for tv in h.objects.iter().filter(|o| o.category == Category::Television) {
                let ok = h.objects.iter().any(|s| {
                    s.category == Category::Sofa && s.room == tv.room && {
                        let v = towards(s.position, tv.position);
                        let lateral = dot(v, rotate([1.0, 0.0], s.rotation)).abs();
                        dot(v, front(s)) > 1.0 && lateral < s.size[0] / 2.0 && dot(v, front(tv)) < 0.0
                    }
                });
                assert!(ok, "seed {:?}: television without a sofa facing it", h.seed);
                n += 1;
            }
        }
        assert!(n >= 100, "only {n} televisions");
    }

    #[test]
    fn nightstands_flank_their_bed() {
        let mut n = 0;
        for h in houses() {
            for ns in h.objects.iter().filter(|o| o.category == Category::Nightstand) {
                let ok = h.objects.iter().any(|b| {
                    b.category == Category::Bed && b.room == ns.room && b.rotation == ns.rotation && {
                        let v = towards(b.position, ns.position);
                        let lateral = dot(v, rotate([1.0, 0.0], b.rotation)).abs();
                        gap_between(rect_of(b), rect_of(ns)) <= 0.1 && lateral >= b.size[0] / 2.0
                    }
                });
                assert!(ok, "seed {:?}: nightstand away from a bed", h.seed);
                n += 1;
            }
        }
        assert!(n >= 100, "only {n} nightstands");
    }

    #[test]
    fn dining_chairs_surround_and_face_a_table() {
        let mut n = 0;
        for h in houses() {
            for c in h.objects.iter().filter(|o| o.category == Category::DiningChair) {
                let ok = h.objects.iter().any(|t| {
                    t.category == Category::DiningTable && t.room == c.room && {
                        let v = towards(c.position, t.position);
                        gap_between(rect_of(t), rect_of(c)) <= 0.8 && dot(v, front(c)) > 0.5 * v[0].hypot(v[1])
                    }
                });
                assert!(ok, "seed {:?}: dining chair not at a table", h.seed);
                n += 1;
            }
            for t in h.objects.iter().filter(|o| o.category == Category::DiningTable) {
                let chairs =
                    h.objects.iter().filter(|c| c.category == Category::DiningChair && c.room == t.room).count();
                assert!(chairs >= 2, "seed {:?}: a dining table with {chairs} chairs", h.seed);
            }
        }
        assert!(n >= 100, "only {n} dining chairs");
    }

    #[test]
    fn desks_have_their_chair_and_monitor_in_front_and_on_top() {
        let mut n = 0;
        for h in houses() {
            for m in h.objects.iter().filter(|o| o.category == Category::Monitor) {
                let desk = h.objects.iter().find(|d| d.category == Category::Desk && inside(rect_of(m), rect_of(d)));
                let desk = desk.unwrap_or_else(|| panic!("seed {:?}: monitor off a desk", h.seed));
                assert_eq!(m.rotation, desk.rotation);
                n += 1;
            }
            for c in h.objects.iter().filter(|o| o.category == Category::OfficeChair) {
                let ok = h.objects.iter().any(|d| {
                    d.category == Category::Desk && gap_between(rect_of(d), rect_of(c)) <= 0.2 && {
                        let v = towards(c.position, d.position);
                        dot(v, front(c)) > 0.0
                    }
                });
                assert!(ok, "seed {:?}: office chair away from a desk", h.seed);
            }
        }
        assert!(n >= 20, "only {n} monitors");
    }

    #[test]
    fn splits_have_disjoint_seeds_and_generate_split_is_deterministic() {
        let mut seen = BTreeSet::new();
        for split in Split::ALL {
            for index in [0, 1, 2, 1000, SPLIT_INDEX_LIMIT - 1] {
                let seed = house_seed(split, index).unwrap();
                assert!(seen.insert(seed), "seed {seed} repeats");
                assert_eq!(Split::of_seed(seed), Some((split, index)));
            }
            assert!(house_seed(split, 0).unwrap() >= N, "split seeds overlap the small hand-picked seeds");
            assert_eq!(
                house_seed(split, SPLIT_INDEX_LIMIT),
                Err(ProcgenError::IndexOutOfRange { split, index: SPLIT_INDEX_LIMIT })
            );
            let a = generate_split(split, 5).unwrap();
            assert_eq!(a.to_json(), generate_split(split, 5).unwrap().to_json());
            assert_eq!(a, generate(house_seed(split, 5).unwrap()));
        }
        assert_ne!(generate_split(Split::Train, 5).unwrap(), generate_split(Split::Val, 5).unwrap());
        assert!(generate_split(Split::Test, u64::MAX).unwrap_err().to_string().contains("out of range"));
        assert_eq!(Split::of_seed(7), None);
    }

    #[test]
    fn split_names_parse_and_display() {
        for split in Split::ALL {
            assert_eq!(split.to_string().parse::<Split>(), Ok(split));
            assert_eq!(split.to_string(), split.name());
        }
        let err = "training".parse::<Split>().unwrap_err();
        assert_eq!(err, ProcgenError::UnknownSplit("training".into()));
        assert!(err.to_string().contains("unknown split \"training\""));
    }

    #[test]
    fn invalid_configs_are_refused() {
        let ok = GenConfig::default();
        assert_eq!(ok.validate(), Ok(()));
        let bad = [
            GenConfig { min_rooms: 0, ..ok.clone() },
            GenConfig { min_rooms: 5, max_rooms: 4, ..ok.clone() },
            GenConfig { max_rooms: MAX_ROOMS + 1, ..ok.clone() },
            GenConfig { min_side: 12.0, max_side: 10.0, ..ok.clone() },
            GenConfig { min_side: f32::NAN, ..ok.clone() },
            GenConfig { max_side: 1e9, ..ok.clone() },
            GenConfig { wall_thickness: 0.5, ..ok.clone() },
            GenConfig { min_side: 8.05, max_side: 8.15, ..ok.clone() },
            GenConfig { wall_height: 2.0, ..ok.clone() },
        ];
        for c in bad {
            let e = generate_with(&c, 1).unwrap_err();
            assert!(
                matches!(e, ProcgenError::InvalidConfig(_)) && e.to_string().starts_with("invalid generator config")
            );
        }
        assert_eq!(generate_with(&ok, 17).unwrap(), generate(17));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]

        #[test]
        fn any_valid_config_gives_valid_navigable_houses(
            seed in any::<u64>(),
            min_rooms in 1usize..=6,
            extra_rooms in 0usize..=4,
            min_side in 6.0f32..12.0,
            extra_side in 0.0f32..10.0,
            wall_thickness in 0.06f32..0.16,
            wall_height in 2.4f32..3.5,
        ) {
            let config = GenConfig {
                min_rooms,
                max_rooms: (min_rooms + extra_rooms).min(MAX_ROOMS),
                min_side,
                max_side: min_side + extra_side.max(0.2),
                wall_thickness,
                wall_height,
            };
            let h = generate_with(&config, seed).unwrap();
            prop_assert_eq!(h.seed, Some(seed));
            prop_assert_eq!(h.wall_height, wall_height);
            if let Err(e) = check_house(&h, &config) {
                return Err(TestCaseError::fail(e));
            }
            prop_assert_eq!(generate_with(&config, seed).unwrap().to_json(), h.to_json());
        }
    }
}
