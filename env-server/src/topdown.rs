//! Egocentric top-down ground truth for the mapper and the planner (API placeholder).

use crate::render::Pose;
use crate::scene::Scene;

/// The 3 semantic-map scales of chapter 4: squares of 4 m, 2 m and 1 m.
pub const SEMANTIC_SCALES: [f32; 3] = [4.0, 2.0, 1.0];

/// Extent and resolution of an egocentric map.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MapSpec {
    /// Side of the square in metres, centred on the agent.
    pub extent: f32,
    /// Cells per side.
    pub cells: usize,
}

/// The free-space map: `cells * cells` bytes, 1 occupied, 0 free; row 0 is the far edge ahead of
/// the agent, column 0 its left.
pub fn free_space_map(_scene: &Scene, _pose: Pose, _spec: MapSpec, _out: &mut [u8]) {
    unimplemented!("top-down maps land shortly")
}

/// The semantic map: `cells * cells * num_classes()` bytes, a multi-hot class vector per cell
/// (cell-major), same orientation as `free_space_map`.
pub fn semantic_map(_scene: &Scene, _pose: Pose, _spec: MapSpec, _out: &mut [u8]) {
    unimplemented!("top-down maps land shortly")
}
