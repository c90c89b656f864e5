//! The CPU renderer (API placeholder; the implementation lands shortly).

use std::sync::Arc;

use crate::category::ClassId;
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
}

/// Renders views of one scene with one camera.
#[derive(Clone, Debug)]
pub struct Renderer {
    scene: Arc<Scene>,
    camera: Camera,
}

impl Renderer {
    /// A renderer for a scene and camera.
    pub fn new(scene: Arc<Scene>, camera: Camera) -> Renderer {
        Renderer { scene, camera }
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
    pub fn render(&self, _pose: Pose, _frame: &mut Frame) {
        unimplemented!("renderer lands shortly")
    }

    /// Renders only the class ids of one view (`width * height` bytes).
    pub fn render_semantic(&self, _pose: Pose, _out: &mut [u8]) {
        unimplemented!("renderer lands shortly")
    }

    /// The number of pixels of a class in one view.
    pub fn count_class(&self, _pose: Pose, _class: ClassId) -> u32 {
        unimplemented!("renderer lands shortly")
    }

    /// The 4 cross-views of a state: front, right, back, left.
    pub fn render_cross_views(&self, state: State, frames: &mut [Frame; 4]) {
        for (k, f) in frames.iter_mut().enumerate() {
            let heading = (state.heading as usize + [0, 3, 2, 1][k]) % 4;
            self.render(State { heading: heading as u8, ..state }.into(), f);
        }
    }
}
