//! Observations as the policy sees them: the ground-truth representation of an environment's
//! current state as the policy's named input planes, and the batching of such planes into a
//! [`PolicyInput`]. The actor and the evaluation both build their observations here (or, on
//! predicted representations, in [`crate::predicted`]).
//!
//! Ground truth per variant (planes in [`PolicyConfig::inputs`] order, each C x S x S f32):
//! - `Ours`: `map` = the egocentric free-space map ([`free_space_map`], `map_size` cells over
//!   [`PlaneSpec::map_extent`] metres) in the policy's convention 1 = free, 0 = occupied; `mask` =
//!   the target attention mask of the front view (1 where the semantic render shows the target).
//! - `Aop`: `rgb` = the front view's RGB in [0, 1] (channel-major), and `mask`.
//! - `Gaple`: `seg` = the front view's semantic classes one-hot, and `depth` = metres divided by
//!   [`PlaneSpec::depth_max`], clamped to [0, 1].
//!
//! With a memory map ([`PolicyConfig::memory`]) `Ours` has a third plane, which
//! [`crate::memory::MemoryMaps`] appends to the two made here.
//!
//! Image planes are rendered with the environment's own camera, which must be `image_size`
//! pixels square.

use candle_core::{Device, Tensor};
use cogmap_models::nets::{PolicyConfig, PolicyInput, PolicyVariant};
use cogmap_sim::category::num_classes;
use cogmap_sim::episode::Env;
use cogmap_sim::render::{Frame, Pose};
use cogmap_sim::topdown::{MapSpec, free_space_map};
use serde::{Deserialize, Serialize};

/// How the policy's observation planes are made from a state (the env-server's `ObsSpec`, by
/// contrast, says which images and maps it renders).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlaneSpec {
    /// Side of the free-space map in metres (the mapper's 3.2 m by default).
    pub map_extent: f32,
    /// Depth that maps to 1.0 in the depth plane (metres).
    pub depth_max: f32,
}

impl Default for PlaneSpec {
    fn default() -> Self {
        Self { map_extent: 3.2, depth_max: 10.0 }
    }
}

/// Why an observation could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ObsError {
    /// The environment's camera does not render the policy's image size.
    #[error("the camera renders {width} x {height} images; the policy takes {side} x {side}")]
    Camera {
        /// Camera width.
        width: usize,
        /// Camera height.
        height: usize,
        /// The policy's image side.
        side: usize,
    },
    /// The policy's input cannot be made from ground truth (channel counts, map spec).
    #[error("ground-truth observation: {0}")]
    Config(String),
}

/// The ground-truth planes of `env`'s current state for `cfg`'s policy, one `Vec` of C * S * S
/// values per input plane, in [`PolicyConfig::inputs`] order.
pub fn ground_truth(env: &Env, cfg: &PolicyConfig, spec: &PlaneSpec) -> Result<Vec<Vec<f32>>, ObsError> {
    let cam = env.camera();
    let side = cfg.image_size;
    if cam.width != side || cam.height != side {
        return Err(ObsError::Camera { width: cam.width, height: cam.height, side });
    }
    let pose = Pose::from(env.state());
    let target = env.target().class_id();
    match cfg.variant {
        PolicyVariant::Ours => {
            let map_spec = MapSpec { extent: spec.map_extent, cells: cfg.map_size };
            map_spec.validate().map_err(ObsError::Config)?;
            let mut occupied = vec![0u8; cfg.map_size * cfg.map_size];
            free_space_map(env.world().scene(), pose, map_spec, &mut occupied);
            let map = occupied.iter().map(|&o| f32::from(o == 0)).collect();
            let mut semantic = vec![0u8; side * side];
            env.renderer().render_semantic(pose, &mut semantic);
            Ok(vec![map, mask(&semantic, target)])
        }
        PolicyVariant::Aop => {
            if cfg.rgb_channels != 3 {
                return Err(ObsError::Config(format!(
                    "ground-truth RGB has 3 channels, the policy takes {}",
                    cfg.rgb_channels
                )));
            }
            let mut frame = Frame::new(side, side);
            env.renderer().render(pose, &mut frame);
            let n = side * side;
            let mut rgb = vec![0f32; 3 * n];
            for (p, px) in frame.rgb.chunks_exact(3).enumerate() {
                for (c, &v) in px.iter().enumerate() {
                    rgb[c * n + p] = f32::from(v) / 255.0;
                }
            }
            Ok(vec![rgb, mask(&frame.semantic, target)])
        }
        PolicyVariant::Gaple => {
            let k = num_classes();
            if cfg.seg_classes != k {
                return Err(ObsError::Config(format!(
                    "the simulator has {k} classes, the policy takes {}",
                    cfg.seg_classes
                )));
            }
            if !(spec.depth_max.is_finite() && spec.depth_max > 0.0) {
                return Err(ObsError::Config(format!("depth_max {} must be positive", spec.depth_max)));
            }
            let mut frame = Frame::new(side, side);
            env.renderer().render(pose, &mut frame);
            let n = side * side;
            let mut seg = vec![0f32; k * n];
            for (p, &c) in frame.semantic.iter().enumerate() {
                if let Some(v) = seg.get_mut(usize::from(c) * n + p) {
                    *v = 1.0;
                }
            }
            let depth = frame.depth.iter().map(|d| (d / spec.depth_max).clamp(0.0, 1.0)).collect();
            Ok(vec![seg, depth])
        }
    }
}

fn mask(semantic: &[u8], target: u8) -> Vec<f32> {
    semantic.iter().map(|&c| f32::from(c == target)).collect()
}

/// Stacks per-environment observations (each as [`ground_truth`] returns them) into one batched
/// [`PolicyInput`]; refuses observations whose planes do not fit `cfg`.
pub fn batch_input(
    cfg: &PolicyConfig,
    observations: &[Vec<Vec<f32>>],
    device: &Device,
) -> candle_core::Result<PolicyInput> {
    let b = observations.len();
    let mut tensors = Vec::new();
    for (i, (name, c, s)) in cfg.inputs().into_iter().enumerate() {
        let n = c * s * s;
        let mut data = Vec::with_capacity(b * n);
        for obs in observations {
            match obs.get(i) {
                Some(p) if p.len() == n => data.extend_from_slice(p),
                _ => candle_core::bail!("observation plane `{name}` is missing or not {c} x {s} x {s}"),
            }
        }
        tensors.push(Tensor::from_vec(data, (b, c, s, s), device)?);
    }
    policy_input(cfg.variant, tensors)
}

/// Wraps the planes of a variant (in [`PolicyConfig::inputs`] order) as its [`PolicyInput`];
/// refuses another number of planes (two, or three for `Ours` with its memory map).
pub fn policy_input(variant: PolicyVariant, planes: Vec<Tensor>) -> candle_core::Result<PolicyInput> {
    let count = planes.len();
    let mut planes = planes.into_iter();
    let (Some(a), Some(b)) = (planes.next(), planes.next()) else {
        candle_core::bail!("policy input: {variant:?} takes 2 planes, not {count}");
    };
    let memory = planes.next();
    if planes.next().is_some() || (memory.is_some() && variant != PolicyVariant::Ours) {
        candle_core::bail!("policy input: {variant:?} takes 2 planes (3 with a memory map), not {count}");
    }
    Ok(match variant {
        PolicyVariant::Ours => PolicyInput::Ours { map: a, mask: b, memory },
        PolicyVariant::Aop => PolicyInput::Aop { rgb: a, mask: b },
        PolicyVariant::Gaple => PolicyInput::Gaple { segmentation: a, depth: b },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use cogmap_sim::episode::{EpisodeConfig, World};
    use cogmap_sim::procgen::{Split, generate_split};
    use cogmap_sim::render::Camera;
    use std::sync::Arc;

    fn env(side: usize) -> Env {
        let world = Arc::new(World::new(generate_split(Split::Val, 0).unwrap()).unwrap());
        let camera = Camera { width: side, height: side, ..Camera::default() };
        Env::new(world, camera, EpisodeConfig::default(), 1).unwrap()
    }

    #[test]
    fn ground_truth_planes_match_the_simulator() {
        let cfg = PolicyConfig { map_size: 32, image_size: 32, ..PolicyConfig::tiny(PolicyVariant::Ours) };
        let mut e = env(32);
        let mut seen_target = false;
        let (mut steps, mut centre_free) = (0, 0);
        for _ in 0..1000 {
            let planes = ground_truth(&e, &cfg, &PlaneSpec::default()).unwrap();
            assert_eq!((planes.len(), planes[0].len(), planes[1].len()), (2, 32 * 32, 32 * 32));
            // The policy's convention is the complement of the simulator's (1 = occupied).
            let mut occupied = vec![0u8; 32 * 32];
            let spec = MapSpec { extent: 3.2, cells: 32 };
            free_space_map(e.world().scene(), Pose::from(e.state()), spec, &mut occupied);
            let map = &planes[0];
            assert!(map.iter().zip(&occupied).all(|(&m, &o)| m == f32::from(o == 0)));
            assert!(map.contains(&0.0) && map.contains(&1.0));
            // The agent mostly stands on free space (an overhanging part may cover its cell).
            steps += 1;
            centre_free +=
                usize::from([(15, 15), (15, 16), (16, 15), (16, 16)].iter().all(|(i, j)| map[i * 32 + j] == 1.0));
            let pixels: f32 = planes[1].iter().sum();
            assert!(planes[1].iter().all(|&v| v == 0.0 || v == 1.0));
            assert_eq!(pixels as u32, e.target_pixels(), "the mask is the target's pixels");
            seen_target |= pixels > 0.0;
            let a = e.optimal_actions().first().copied().unwrap_or(cogmap_sim::nav::Action::RotateLeft);
            if e.step(a).done {
                break;
            }
        }
        assert!(e.stats().success, "the oracle reaches a goal");
        assert!(e.target_pixels() > 0, "a goal state sees the target");
        assert!(centre_free * 10 >= steps * 8, "centre free in {centre_free} of {steps} steps");
        assert!(seen_target, "following the oracle, the target comes into view");
        assert_eq!(
            ground_truth(&e, &cfg, &PlaneSpec::default()).unwrap()[1].iter().sum::<f32>() as u32,
            e.target_pixels()
        );
        let input = batch_input(&cfg, &[ground_truth(&e, &cfg, &PlaneSpec::default()).unwrap()], &Device::Cpu).unwrap();
        let PolicyInput::Ours { map, mask, .. } = input else { panic!("variant") };
        assert_eq!((map.dims(), mask.dims()), ([1, 1, 32, 32].as_slice(), [1, 1, 32, 32].as_slice()));
    }

    #[test]
    fn other_variants_and_refusals() {
        let e = env(16);
        let aop = PolicyConfig::tiny(PolicyVariant::Aop);
        let planes = ground_truth(&e, &aop, &PlaneSpec::default()).unwrap();
        assert_eq!(planes[0].len(), 3 * 16 * 16);
        assert!(planes[0].iter().all(|v| (0.0..=1.0).contains(v)) && planes[0].iter().any(|&v| v > 0.0));
        let gaple = PolicyConfig { seg_classes: num_classes(), ..PolicyConfig::tiny(PolicyVariant::Gaple) };
        let planes = ground_truth(&e, &gaple, &PlaneSpec::default()).unwrap();
        let n = 16 * 16;
        for p in 0..n {
            let hot: f32 = (0..num_classes()).map(|c| planes[0][c * n + p]).sum();
            assert_eq!(hot, 1.0, "one class per pixel");
        }
        assert!(planes[1].iter().all(|v| (0.0..=1.0).contains(v)));
        let wrong = PolicyConfig::tiny(PolicyVariant::Gaple);
        assert!(matches!(ground_truth(&e, &wrong, &PlaneSpec::default()), Err(ObsError::Config(_))));
        let big = PolicyConfig { image_size: 32, ..PolicyConfig::tiny(PolicyVariant::Ours) };
        assert!(matches!(ground_truth(&e, &big, &PlaneSpec::default()), Err(ObsError::Camera { .. })));
        let ours = PolicyConfig::tiny(PolicyVariant::Ours);
        assert!(batch_input(&ours, &[vec![vec![0.0; 64]]], &Device::Cpu).is_err());
    }
}
