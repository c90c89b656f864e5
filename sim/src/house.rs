//! The house data model: rooms, walls, doors and objects, with JSON load/save and validation.
//!
//! Coordinates are metres on the floor plan: x to the east, y to the north, z up; the footprint
//! spans `[0, width] x [0, depth]`. All geometry is axis-aligned (objects turn in quarter turns),
//! which keeps the renderer and the navigation grid exact.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::category::Category;

/// The JSON format version written by this build.
pub const HOUSE_FORMAT_VERSION: u32 = 1;

/// A room type.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoomType {
    /// Living room.
    LivingRoom,
    /// Kitchen.
    Kitchen,
    /// Bedroom.
    Bedroom,
    /// Bathroom.
    Bathroom,
    /// Dining room.
    DiningRoom,
    /// Office.
    Office,
    /// Hallway.
    Hallway,
}

impl RoomType {
    /// Every room type.
    pub const ALL: &'static [RoomType] = &[
        RoomType::LivingRoom,
        RoomType::Kitchen,
        RoomType::Bedroom,
        RoomType::Bathroom,
        RoomType::DiningRoom,
        RoomType::Office,
        RoomType::Hallway,
    ];

    /// The snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            RoomType::LivingRoom => "living_room",
            RoomType::Kitchen => "kitchen",
            RoomType::Bedroom => "bedroom",
            RoomType::Bathroom => "bathroom",
            RoomType::DiningRoom => "dining_room",
            RoomType::Office => "office",
            RoomType::Hallway => "hallway",
        }
    }
}

/// A procedural surface pattern, modulating a base colour.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Pattern {
    /// Uniform colour.
    #[default]
    Plain,
    /// Parallel stripes (wallpaper, planks).
    Stripes,
    /// A checkerboard (tiles).
    Checker,
    /// Fine value noise (fabric, carpet, plaster).
    Noise,
    /// Staggered planks (wooden floors).
    Planks,
}

/// A surface material: base colour, pattern and pattern scale in metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Material {
    /// Base colour, sRGB.
    pub color: [u8; 3],
    /// The pattern drawn over the base colour.
    #[serde(default)]
    pub pattern: Pattern,
    /// Size of one pattern period in metres.
    #[serde(default = "default_pattern_scale")]
    pub scale: f32,
}

fn default_pattern_scale() -> f32 {
    0.3
}

/// A rectangular room.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Room {
    /// Index of the room in `House::rooms`.
    pub id: u32,
    /// Its type.
    #[serde(rename = "type")]
    pub kind: RoomType,
    /// South-west corner of the floor (inside the walls' centre lines).
    pub min: [f32; 2],
    /// North-east corner.
    pub max: [f32; 2],
    /// Floor material.
    pub floor: Material,
    /// Wall material (the room's side of its walls).
    pub wall: Material,
}

/// An axis-aligned wall segment from `a` to `b` (its centre line), floor to ceiling.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Wall {
    /// One end of the centre line.
    pub a: [f32; 2],
    /// The other end; `a` and `b` share x or y.
    pub b: [f32; 2],
    /// Thickness in metres.
    pub thickness: f32,
}

/// A doorway: an opening in a wall, with an open door leaf beside it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Door {
    /// Centre of the opening on the wall's centre line.
    pub center: [f32; 2],
    /// Clear width of the opening.
    pub width: f32,
    /// Height of the opening (the lintel above it reaches the ceiling).
    #[serde(default = "default_door_height")]
    pub height: f32,
    /// The two rooms the door connects (indices into `House::rooms`).
    pub rooms: [u32; 2],
}

fn default_door_height() -> f32 {
    2.1
}

/// An object: a category shape scaled to `size`, turned by `rotation` quarter turns.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Object {
    /// Index of the object in `House::objects`.
    pub id: u32,
    /// Category.
    pub category: Category,
    /// Centre of the footprint.
    pub position: [f32; 2],
    /// Height of the object's base above the floor (a microwave on a counter).
    #[serde(default)]
    pub elevation: f32,
    /// Quarter turns counter-clockwise; 0 means the object's front faces +y.
    #[serde(default)]
    pub rotation: u8,
    /// Width (local x), depth (local y) and height, before rotation.
    pub size: [f32; 3],
    /// Instance colour.
    pub color: [u8; 3],
    /// Instance surface pattern.
    #[serde(default)]
    pub pattern: Pattern,
    /// The room the object stands in.
    pub room: u32,
}

impl Object {
    /// The footprint extents along world x and y after rotation.
    pub fn footprint(&self) -> [f32; 2] {
        if self.rotation.is_multiple_of(2) { [self.size[0], self.size[1]] } else { [self.size[1], self.size[0]] }
    }

    /// The world-space axis-aligned boxes of the object's parts.
    pub fn part_boxes(&self) -> Vec<([f32; 3], [f32; 3])> {
        let [w, d, h] = self.size;
        let [fx, fy] = self.footprint();
        let ox = self.position[0] - fx / 2.0;
        let oy = self.position[1] - fy / 2.0;
        self.category
            .parts()
            .iter()
            .map(|p| {
                // local unit box -> local metres, then rotate in quarter turns within the footprint
                let (lx0, lx1) = (p.min[0] * w, p.max[0] * w);
                let (ly0, ly1) = (p.min[1] * d, p.max[1] * d);
                let (x0, x1, y0, y1) = match self.rotation % 4 {
                    0 => (lx0, lx1, ly0, ly1),
                    1 => (d - ly1, d - ly0, lx0, lx1),
                    2 => (w - lx1, w - lx0, d - ly1, d - ly0),
                    _ => (ly0, ly1, w - lx1, w - lx0),
                };
                ([ox + x0, oy + y0, self.elevation + p.min[2] * h], [ox + x1, oy + y1, self.elevation + p.max[2] * h])
            })
            .collect()
    }
}

/// A single-floor house.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct House {
    /// Format version (`HOUSE_FORMAT_VERSION`).
    pub version: u32,
    /// The seed the house was generated from, if any.
    #[serde(default)]
    pub seed: Option<u64>,
    /// Footprint width (x) in metres.
    pub width: f32,
    /// Footprint depth (y) in metres.
    pub depth: f32,
    /// Floor-to-ceiling height.
    pub wall_height: f32,
    /// Rooms.
    pub rooms: Vec<Room>,
    /// Walls.
    pub walls: Vec<Wall>,
    /// Doors.
    pub doors: Vec<Door>,
    /// Objects.
    pub objects: Vec<Object>,
}

/// Why a house file or layout was refused.
#[derive(Debug, thiserror::Error)]
pub enum HouseError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The text is not valid house JSON.
    #[error("invalid house JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// The JSON parses but describes impossible geometry.
    #[error("invalid house geometry: {0}")]
    Geometry(String),
}

fn finite(v: &[f32]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl House {
    /// Parses and validates a house from JSON text; unknown fields, category and room-type names
    /// are refused with their name and position.
    pub fn from_json(text: &str) -> Result<House, HouseError> {
        let house: House = serde_json::from_str(text)?;
        house.validate()?;
        Ok(house)
    }

    /// Serialises the house as pretty JSON (stable key order, so the same house gives the same bytes).
    pub fn to_json(&self) -> String {
        // Serialising plain data with string keys cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Loads and validates a house file.
    pub fn load(path: &Path) -> Result<House, HouseError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| HouseError::Io { path: path.display().to_string(), source })?;
        House::from_json(&text)
    }

    /// Writes the house to `path` atomically (temporary file, then rename).
    pub fn save(&self, path: &Path) -> Result<(), HouseError> {
        cogmap_fs::write_atomic(path, self.to_json().as_bytes())
            .map_err(|source| HouseError::Io { path: path.display().to_string(), source })
    }

    /// Checks that the geometry is possible: finite numbers, a footprint of sane size, rooms inside
    /// it and not overlapping, axis-aligned walls, doors on walls between the rooms they name, and
    /// objects with positive size inside their room.
    pub fn validate(&self) -> Result<(), HouseError> {
        let bad = |m: String| Err(HouseError::Geometry(m));
        if self.version != HOUSE_FORMAT_VERSION {
            return bad(format!(
                "unsupported format version {} (this build reads {HOUSE_FORMAT_VERSION})",
                self.version
            ));
        }
        if !finite(&[self.width, self.depth, self.wall_height]) {
            return bad("width, depth and wall_height must be finite numbers".into());
        }
        if !(1.0..=100.0).contains(&self.width) || !(1.0..=100.0).contains(&self.depth) {
            return bad(format!("footprint {} x {} m is outside 1..100 m a side", self.width, self.depth));
        }
        if !(1.5..=10.0).contains(&self.wall_height) {
            return bad(format!("wall_height {} m is outside 1.5..10 m", self.wall_height));
        }
        if self.rooms.is_empty() {
            return bad("a house needs at least one room".into());
        }
        let eps = 1e-3;
        for (i, r) in self.rooms.iter().enumerate() {
            if r.id as usize != i {
                return bad(format!("room {i} has id {} (ids must equal their index)", r.id));
            }
            if !finite(&[r.min[0], r.min[1], r.max[0], r.max[1], r.floor.scale, r.wall.scale]) {
                return bad(format!("room {i} has a non-finite coordinate or pattern scale"));
            }
            if r.max[0] - r.min[0] < 0.6 || r.max[1] - r.min[1] < 0.6 {
                return bad(format!("room {i} is smaller than 0.6 m on a side"));
            }
            if r.min[0] < -eps || r.min[1] < -eps || r.max[0] > self.width + eps || r.max[1] > self.depth + eps {
                return bad(format!("room {i} lies outside the {} x {} m footprint", self.width, self.depth));
            }
            if r.floor.scale <= 0.0 || r.wall.scale <= 0.0 {
                return bad(format!("room {i} has a non-positive pattern scale"));
            }
            for (j, o) in self.rooms.iter().enumerate().take(i) {
                let ox = r.max[0].min(o.max[0]) - r.min[0].max(o.min[0]);
                let oy = r.max[1].min(o.max[1]) - r.min[1].max(o.min[1]);
                if ox > eps && oy > eps {
                    return bad(format!("rooms {j} and {i} overlap"));
                }
            }
        }
        for (i, w) in self.walls.iter().enumerate() {
            if !finite(&[w.a[0], w.a[1], w.b[0], w.b[1], w.thickness]) {
                return bad(format!("wall {i} has a non-finite coordinate"));
            }
            if (w.a[0] - w.b[0]).abs() > eps && (w.a[1] - w.b[1]).abs() > eps {
                return bad(format!("wall {i} from {:?} to {:?} is not axis-aligned", w.a, w.b));
            }
            if (w.a[0] - w.b[0]).abs() <= eps && (w.a[1] - w.b[1]).abs() <= eps {
                return bad(format!("wall {i} at {:?} has zero length", w.a));
            }
            let far = |p: [f32; 2]| p.iter().any(|v| v.abs() > 1000.0);
            if far(w.a) || far(w.b) {
                return bad(format!("wall {i} from {:?} to {:?} lies far outside the footprint", w.a, w.b));
            }
            if !(0.02..=1.0).contains(&w.thickness) {
                return bad(format!("wall {i} has thickness {} m (0.02..1 m allowed)", w.thickness));
            }
        }
        let nrooms = self.rooms.len() as u32;
        for (i, d) in self.doors.iter().enumerate() {
            if !finite(&[d.center[0], d.center[1], d.width, d.height]) {
                return bad(format!("door {i} has a non-finite coordinate"));
            }
            if !(0.5..=3.0).contains(&d.width) || !(1.0..=self.wall_height).contains(&d.height) {
                return bad(format!(
                    "door {i} has width {} m, height {} m (0.5..3 m wide, 1 m..wall height high)",
                    d.width, d.height
                ));
            }
            if d.rooms[0] >= nrooms || d.rooms[1] >= nrooms || d.rooms[0] == d.rooms[1] {
                return bad(format!("door {i} names rooms {:?}, which are not two distinct rooms", d.rooms));
            }
            let Some(wall) = self.walls.iter().find(|w| wall_contains(w, d.center, eps)) else {
                return bad(format!("door {i} at {:?} is not on any wall", d.center));
            };
            let tol = wall.thickness / 2.0 + eps;
            let [a, b] = d.rooms.map(|r| &self.rooms[r as usize]);
            if !on_boundary(a, d.center, tol) || !on_boundary(b, d.center, tol) {
                return bad(format!(
                    "door {i} at {:?} is not on the boundary between rooms {} and {}",
                    d.center, d.rooms[0], d.rooms[1]
                ));
            }
        }
        for (i, o) in self.objects.iter().enumerate() {
            if o.id as usize != i {
                return bad(format!("object {i} has id {} (ids must equal their index)", o.id));
            }
            if !finite(&[o.position[0], o.position[1], o.elevation, o.size[0], o.size[1], o.size[2]]) {
                return bad(format!("object {i} ({}) has a non-finite coordinate", o.category.name()));
            }
            if o.size.iter().any(|&s| s <= 0.0 || s > 10.0) {
                return bad(format!(
                    "object {i} ({}) has size {:?} (each side must be in (0, 10] m)",
                    o.category.name(),
                    o.size
                ));
            }
            if o.rotation > 3 {
                return bad(format!("object {i} has rotation {} (quarter turns 0..3)", o.rotation));
            }
            if o.elevation < 0.0 || o.elevation + o.size[2] > self.wall_height + eps {
                return bad(format!("object {i} ({}) does not fit between floor and ceiling", o.category.name()));
            }
            let Some(room) = self.rooms.get(o.room as usize) else {
                return bad(format!("object {i} names room {}, which does not exist", o.room));
            };
            let [fx, fy] = o.footprint();
            let tol = 0.05;
            if o.position[0] - fx / 2.0 < room.min[0] - tol
                || o.position[0] + fx / 2.0 > room.max[0] + tol
                || o.position[1] - fy / 2.0 < room.min[1] - tol
                || o.position[1] + fy / 2.0 > room.max[1] + tol
            {
                return bad(format!("object {i} ({}) is not inside its room {}", o.category.name(), o.room));
            }
        }
        Ok(())
    }

    /// The room containing a floor point, if any.
    pub fn room_at(&self, p: [f32; 2]) -> Option<&Room> {
        self.rooms.iter().find(|r| p[0] >= r.min[0] && p[0] <= r.max[0] && p[1] >= r.min[1] && p[1] <= r.max[1])
    }

    /// Categories with exactly one instance in the house: the possible search targets.
    pub fn unique_categories(&self) -> Vec<Category> {
        let mut counts = std::collections::BTreeMap::new();
        for o in &self.objects {
            *counts.entry(o.category).or_insert(0u32) += 1;
        }
        counts.into_iter().filter(|&(_, n)| n == 1).map(|(c, _)| c).collect()
    }
}

/// Whether a point lies on a room's outline (within `tol` across it).
fn on_boundary(r: &Room, p: [f32; 2], tol: f32) -> bool {
    let within = |v: f32, lo: f32, hi: f32| v >= lo - tol && v <= hi + tol;
    let near = |v: f32, a: f32, b: f32| (v - a).abs() <= tol || (v - b).abs() <= tol;
    (near(p[0], r.min[0], r.max[0]) && within(p[1], r.min[1], r.max[1]))
        || (near(p[1], r.min[1], r.max[1]) && within(p[0], r.min[0], r.max[0]))
}

fn wall_contains(w: &Wall, p: [f32; 2], eps: f32) -> bool {
    let (lo_x, hi_x) = (w.a[0].min(w.b[0]), w.a[0].max(w.b[0]));
    let (lo_y, hi_y) = (w.a[1].min(w.b[1]), w.a[1].max(w.b[1]));
    let t = w.thickness / 2.0 + eps;
    p[0] >= lo_x - t && p[0] <= hi_x + t && p[1] >= lo_y - t && p[1] <= hi_y + t
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::procgen::generate;
    use serde_json::{Value, json};

    /// A generated house with several rooms, doors and objects, as a JSON value to break.
    fn sample() -> (House, Value) {
        let h = generate(0);
        assert!(h.rooms.len() >= 3 && !h.doors.is_empty() && !h.objects.is_empty());
        let v = serde_json::to_value(&h).unwrap();
        (h, v)
    }

    fn refusal(v: &Value) -> String {
        refusal_text(&v.to_string())
    }

    fn refusal_text(text: &str) -> String {
        match House::from_json(text) {
            Ok(_) => panic!("accepted an invalid house"),
            Err(e) => e.to_string(),
        }
    }

    fn assert_mentions(msg: &str, parts: &[&str]) {
        for p in parts {
            assert!(msg.contains(p), "{msg:?} does not mention {p:?}");
        }
    }

    #[test]
    fn json_round_trip_of_generated_houses_is_exact() {
        for seed in [0, 5, 77, 1234] {
            let h = generate(seed);
            let text = h.to_json();
            let back = House::from_json(&text).unwrap();
            assert_eq!(back, h);
            assert_eq!(back.to_json(), text);
        }
    }

    #[test]
    fn save_and_load_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("house.json");
        let h = generate(9);
        h.save(&path).unwrap();
        assert_eq!(House::load(&path).unwrap(), h);
        let missing = dir.path().join("missing.json");
        assert_mentions(&House::load(&missing).unwrap_err().to_string(), &["missing.json"]);
    }

    #[test]
    fn malformed_json_is_refused_with_its_position() {
        let (h, _) = sample();
        let text = h.to_json();
        let cut = &text[..text.len() / 2];
        assert_mentions(&refusal_text(cut), &["invalid house JSON", "line"]);
        assert_mentions(&refusal_text("not json"), &["invalid house JSON", "line 1"]);
    }

    #[test]
    fn unknown_names_and_fields_are_named() {
        let (_, v) = sample();
        let mut bad = v.clone();
        bad["objects"][0]["category"] = json!("spaceship");
        assert_mentions(&refusal(&bad), &["unknown variant `spaceship`", "sofa"]);
        let mut bad = v.clone();
        bad["rooms"][0]["type"] = json!("ballroom");
        assert_mentions(&refusal(&bad), &["unknown variant `ballroom`", "living_room"]);
        let mut bad = v.clone();
        bad["objects"][0]["colour"] = json!([1, 2, 3]);
        assert_mentions(&refusal(&bad), &["unknown field `colour`"]);
        let mut bad = v;
        bad.as_object_mut().unwrap().remove("rooms");
        assert_mentions(&refusal(&bad), &["missing field `rooms`"]);
    }

    #[test]
    fn wrong_version_is_refused() {
        let (_, mut v) = sample();
        v["version"] = json!(7);
        assert_mentions(&refusal(&v), &["unsupported format version 7"]);
    }

    #[test]
    fn overlapping_rooms_are_refused() {
        let (h, mut v) = sample();
        v["rooms"][1]["min"] = json!(h.rooms[0].min);
        v["rooms"][1]["max"] = json!(h.rooms[0].max);
        assert_mentions(&refusal(&v), &["rooms 0 and 1 overlap"]);
    }

    #[test]
    fn object_outside_its_room_is_refused() {
        let (h, mut v) = sample();
        let o = &h.objects[0];
        let other = h.rooms.iter().find(|r| r.id != o.room).unwrap();
        v["objects"][0]["room"] = json!(other.id);
        assert_mentions(&refusal(&v), &["object 0", "is not inside its room"]);
        let (_, mut v) = sample();
        v["objects"][0]["room"] = json!(99);
        assert_mentions(&refusal(&v), &["object 0 names room 99"]);
    }

    #[test]
    fn misplaced_doors_are_refused() {
        let (h, v) = sample();
        let r = &h.rooms[0];
        let middle = [(r.min[0] + r.max[0]) / 2.0, (r.min[1] + r.max[1]) / 2.0];
        let mut bad = v.clone();
        bad["doors"][0]["center"] = json!(middle);
        assert_mentions(&refusal(&bad), &["door 0", "is not on any wall"]);
        // a door on a real wall, but naming two rooms it does not lie between
        let d = &h.doors[0];
        let stranger = h
            .rooms
            .iter()
            .find(|r| !d.rooms.contains(&r.id) && !on_boundary(r, d.center, 0.1))
            .expect("a room away from door 0");
        let mut bad = v.clone();
        bad["doors"][0]["rooms"] = json!([d.rooms[0], stranger.id]);
        assert_mentions(&refusal(&bad), &["door 0", "not on the boundary between rooms"]);
        let mut bad = v.clone();
        bad["doors"][0]["rooms"] = json!([0, 99]);
        assert_mentions(&refusal(&bad), &["door 0 names rooms [0, 99]"]);
        let mut bad = v;
        bad["doors"][0]["width"] = json!(0.1);
        assert_mentions(&refusal(&bad), &["door 0 has width 0.1"]);
    }

    #[test]
    fn huge_and_out_of_range_numbers_are_refused() {
        let (_, v) = sample();
        // beyond f32: parses as infinity
        let mut bad = v.clone();
        bad["width"] = json!(1e39);
        assert_mentions(&refusal(&bad), &["must be finite"]);
        let mut bad = v.clone();
        bad["objects"][0]["position"][0] = json!(1e39);
        assert_mentions(&refusal(&bad), &["object 0", "non-finite"]);
        // beyond f64: the JSON parser itself refuses
        let mut bad = v.clone();
        bad["depth"] = json!(12345.5);
        let text = bad.to_string().replace("12345.5", "1e999");
        assert_mentions(&refusal_text(&text), &["invalid house JSON", "number out of range"]);
        let mut bad = v;
        bad["width"] = json!(500.0);
        assert_mentions(&refusal(&bad), &["footprint 500 x"]);
    }

    #[test]
    fn negative_sizes_and_bad_rotations_are_refused() {
        let (_, v) = sample();
        let mut bad = v.clone();
        bad["objects"][0]["size"][1] = json!(-0.5);
        assert_mentions(&refusal(&bad), &["object 0", "has size", "-0.5"]);
        let mut bad = v.clone();
        bad["objects"][0]["rotation"] = json!(7);
        assert_mentions(&refusal(&bad), &["object 0 has rotation 7"]);
        let mut bad = v.clone();
        bad["objects"][0]["rotation"] = json!(-1);
        assert_mentions(&refusal(&bad), &["invalid house JSON", "-1"]);
        let mut bad = v.clone();
        bad["walls"][0]["thickness"] = json!(-0.1);
        assert_mentions(&refusal(&bad), &["wall 0 has thickness -0.1"]);
        let mut bad = v;
        bad["walls"][0]["b"] = bad["walls"][0]["a"].clone();
        assert_mentions(&refusal(&bad), &["wall 0", "zero length"]);
    }

    #[test]
    fn unique_categories_are_those_with_one_instance() {
        let h = generate(4);
        let u = h.unique_categories();
        assert!(!u.is_empty());
        for c in &u {
            assert_eq!(h.objects.iter().filter(|o| o.category == *c).count(), 1);
        }
        for o in &h.objects {
            let n = h.objects.iter().filter(|p| p.category == o.category).count();
            assert_eq!(u.contains(&o.category), n == 1);
        }
    }
}
