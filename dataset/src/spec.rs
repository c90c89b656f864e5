//! What a dataset holds: the sampling config and the full dataset spec.

use cogmap_sim::episode::{GoalKind, TargetSet};
use cogmap_sim::nav::CELL;
use cogmap_sim::procgen::{SPLIT_INDEX_LIMIT, Split};
use cogmap_sim::render::Camera;
use cogmap_sim::topdown::{MapSpec, SEMANTIC_SCALES};
use serde::{Deserialize, Serialize};

use crate::error::DatasetError;
use crate::kind::Kind;

/// How samples are drawn and rendered. `Default` gives the networks' default sizes; every field
/// has a serde default so that manifests stay readable when fields are added.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SampleConfig {
    /// Side of each square RGB view in pixels (camera: `Camera::default()` field of view and eye
    /// height). The planner's goal states are the best views of a camera of this size too.
    pub image_size: usize,
    /// Mapper free-space map cells per side.
    pub map_cells: usize,
    /// Mapper free-space map side in metres.
    pub map_extent_m: f32,
    /// Cells per side of each of the planner's 3 semantic scales.
    pub planner_cells: usize,
    /// Sides in metres of the planner's 3 semantic scales, largest first (default
    /// `SEMANTIC_SCALES`, the thesis's 4, 2 and 1 m); the planner must be built for the same.
    pub planner_extents_m: [f32; 3],
    /// Mapper and segmenter: the position is moved off the cell centre by up to this many metres
    /// along each axis (uniform; 0 = on the grid, the policy's setting; at most half a cell).
    pub jitter_m: f32,
    /// Mapper and segmenter: the heading is turned by up to this many degrees either way
    /// (uniform; 0 = the 4 grid headings; at most 45).
    pub jitter_yaw_deg: f32,
    /// Segmenter: every drawn state gives its 4 cross-views (front, right, back, left) as 4
    /// samples instead of only the front view.
    pub segmenter_cross_views: bool,
    /// Planner: the rule that picks the goal states of a target (the thesis's best views).
    pub planner_goal: GoalKind,
    /// Planner: how start states are spread over oracle distances.
    pub planner_distances: DistanceSampling,
    /// Planner: the targets drawn (the house's usable targets that this allows; chapter 4's
    /// setting 1 trains on some targets of a house and tests on the others).
    pub planner_targets: TargetSet,
}

/// How the planner's states are spread over their oracle distance to the target's goals.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistanceSampling {
    /// Uniform over the reachable non-goal states: mostly far states, since far rings are larger.
    UniformState,
    /// A distance uniform among the distances present, then a state at that distance: the mix of
    /// distances along shortest paths from uniformly far starts.
    UniformDistance,
    /// A bin uniform among the non-empty doubling bins of distance (1-2, 3-4, 5-8, 9-16, ...),
    /// then a distance uniform in the bin, then a state at that distance: near states (where the
    /// target is in the maps) are as common as mid-range and far ones.
    #[default]
    LogDistance,
}

impl Default for SampleConfig {
    fn default() -> Self {
        SampleConfig {
            image_size: 64,
            map_cells: 32,
            map_extent_m: 3.2,
            planner_cells: 32,
            planner_extents_m: SEMANTIC_SCALES,
            jitter_m: 0.0,
            jitter_yaw_deg: 0.0,
            segmenter_cross_views: false,
            planner_goal: GoalKind::BestViews,
            planner_distances: DistanceSampling::LogDistance,
            planner_targets: TargetSet::Any,
        }
    }
}

impl SampleConfig {
    /// The camera of the RGB views (and of the planner's goal states).
    pub fn camera(&self) -> Camera {
        Camera { width: self.image_size, height: self.image_size, ..Camera::default() }
    }

    /// The mapper's free-space map extent and resolution.
    pub fn map_spec(&self) -> MapSpec {
        MapSpec { extent: self.map_extent_m, cells: self.map_cells }
    }

    /// Whether positions or headings are jittered off the grid.
    pub fn jittered(&self) -> bool {
        self.jitter_m > 0.0 || self.jitter_yaw_deg > 0.0
    }

    /// Checks that the config can be sampled.
    pub fn validate(&self) -> Result<(), DatasetError> {
        let bad = |m: String| Err(DatasetError::InvalidSpec(m));
        if self.image_size == 0 || self.image_size > 1024 {
            return bad(format!("image size {} must be 1..=1024 pixels", self.image_size));
        }
        self.camera().validate().map_err(DatasetError::InvalidSpec)?;
        self.map_spec().validate().map_err(DatasetError::InvalidSpec)?;
        if self.planner_cells == 0 || self.planner_cells > 256 {
            return bad(format!("planner map size {} must be 1..=256 cells", self.planner_cells));
        }
        let e = self.planner_extents_m;
        if !(e.iter().all(|&x| x > 0.0 && x <= 50.0) && e[0] >= e[1] && e[1] >= e[2]) {
            return bad(format!("planner map extents {e:?} m must be in (0, 50] and largest first"));
        }
        if !(0.0..=CELL / 2.0).contains(&self.jitter_m) {
            return bad(format!("position jitter {} m must be in [0, {}]", self.jitter_m, CELL / 2.0));
        }
        if !(0.0..=45.0).contains(&self.jitter_yaw_deg) {
            return bad(format!("yaw jitter {}° must be in [0, 45]", self.jitter_yaw_deg));
        }
        Ok(())
    }
}

/// What to write: kind, split, which houses, how many samples per house, seed and sampling config.
/// Two runs with equal specs write byte-identical datasets.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetSpec {
    /// The network the dataset feeds.
    pub kind: Kind,
    /// The split the houses come from.
    pub split: Split,
    /// The first house index; the dataset holds houses `first_house .. first_house + houses`.
    pub first_house: u64,
    /// The number of houses.
    pub houses: usize,
    /// Samples drawn from each house.
    pub samples_per_house: usize,
    /// The seed of every random choice (states, targets, actions, jitter).
    pub seed: u64,
    /// How samples are drawn and rendered.
    #[serde(default)]
    pub sample: SampleConfig,
}

impl Default for DatasetSpec {
    fn default() -> Self {
        DatasetSpec {
            kind: Kind::Mapper,
            split: Split::Train,
            first_house: 0,
            houses: 1,
            samples_per_house: 100,
            seed: 0,
            sample: SampleConfig::default(),
        }
    }
}

impl DatasetSpec {
    /// Checks the spec: at least one house and one sample per house, house indices inside the
    /// split's range, and a valid sampling config.
    pub fn validate(&self) -> Result<(), DatasetError> {
        if self.houses == 0 {
            return Err(DatasetError::InvalidSpec("houses must be at least 1".into()));
        }
        if self.samples_per_house == 0 {
            return Err(DatasetError::InvalidSpec("samples per house must be at least 1".into()));
        }
        let end = self.first_house.checked_add(self.houses as u64);
        if end.is_none_or(|e| e > SPLIT_INDEX_LIMIT) {
            return Err(DatasetError::InvalidSpec(format!(
                "houses {}..{}+{} exceed the split's index range (2^40)",
                self.first_house, self.first_house, self.houses
            )));
        }
        self.sample.validate()
    }

    /// The house indices of the dataset, in order.
    pub fn house_indices(&self) -> std::ops::Range<u64> {
        self.first_house..self.first_house + self.houses as u64
    }

    /// The spec as compact JSON (for messages).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|e| format!("<unprintable spec: {e}>"))
    }

    /// The fields in which `other` differs from this spec, as `field: self -> other` (nested
    /// sampling fields as `sample.field`), for messages.
    pub fn differences(&self, other: &DatasetSpec) -> Vec<String> {
        fn walk(prefix: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
            match (a, b) {
                (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                    let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                    for k in keys {
                        let null = serde_json::Value::Null;
                        let name = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                        walk(&name, x.get(k).unwrap_or(&null), y.get(k).unwrap_or(&null), out);
                    }
                }
                _ if a != b => out.push(format!("{prefix}: {a} -> {b}")),
                _ => {}
            }
        }
        let json = |s: &DatasetSpec| serde_json::to_value(s).unwrap_or(serde_json::Value::Null);
        let mut out = Vec::new();
        walk("", &json(self), &json(other), &mut out);
        out
    }
}
