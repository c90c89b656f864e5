//! Mini-batches: tensors from a dataset's u8 samples, with the left-right mirror augmentation.
//!
//! Mirroring the world about the agent's forward axis is a symmetry of every task: views flip
//! horizontally (and the right and left cross-views swap), egocentric maps flip their columns, and
//! the planner's shift/rotate actions swap sides. A batch entry is mirrored or not by a seeded coin,
//! so that a batch is a pure function of (seed, step) and a resumed run sees the same batches.

use candle_core::{Device, Tensor};
use cogmap_dataset::{MapperSamples, PlannerSamples, SegmenterSamples};
use cogmap_models::nets::one_hot;
use cogmap_models::nets::planner::PlannerInput;

use crate::error::Result;

/// The mirror image of an action index (shift and rotate swap sides; moves stay).
pub fn mirror_action(a: u8) -> u8 {
    match a {
        2 => 3,
        3 => 2,
        4 => 5,
        5 => 4,
        other => other,
    }
}

/// Copies a `side`-wide row-major plane into `out` as f32 * `scale`, flipped left-right if `mirror`.
fn push_plane(out: &mut Vec<f32>, plane: &[u8], side: usize, scale: f32, mirror: bool) {
    for row in plane.chunks_exact(side) {
        if mirror {
            out.extend(row.iter().rev().map(|&v| f32::from(v) * scale));
        } else {
            out.extend(row.iter().map(|&v| f32::from(v) * scale));
        }
    }
}

fn push_labels(out: &mut Vec<u32>, plane: &[u8], side: usize, mirror: bool) {
    for row in plane.chunks_exact(side) {
        if mirror {
            out.extend(row.iter().rev().map(|&v| u32::from(v)));
        } else {
            out.extend(row.iter().map(|&v| u32::from(v)));
        }
    }
}

/// Mapper batch: views (B, 4, 3, H, W) in [0, 1] and labels (B, S, S) u32.
pub fn mapper_batch(s: &MapperSamples, idx: &[usize], mirror: &[bool], device: &Device) -> Result<(Tensor, Tensor)> {
    let (h, m) = (s.image_size, s.map_cells);
    let view = 3 * h * h;
    let mut x = Vec::with_capacity(idx.len() * 4 * view);
    let mut y = Vec::with_capacity(idx.len() * m * m);
    for (&i, &flip) in idx.iter().zip(mirror) {
        let views = &s.views[i * 4 * view..(i + 1) * 4 * view];
        // front, right, back, left; mirrored: front, left, back, right (each flipped)
        let order: [usize; 4] = if flip { [0, 3, 2, 1] } else { [0, 1, 2, 3] };
        for v in order {
            for plane in views[v * view..(v + 1) * view].chunks_exact(h * h) {
                push_plane(&mut x, plane, h, 1.0 / 255.0, flip);
            }
        }
        push_labels(&mut y, &s.maps[i * m * m..(i + 1) * m * m], m, flip);
    }
    let b = idx.len();
    Ok((Tensor::from_vec(x, (b, 4, 3, h, h), device)?, Tensor::from_vec(y, (b, m, m), device)?))
}

/// Segmenter batch: images (B, 3, H, W) in [0, 1] and labels (B, H, W) u32.
pub fn segmenter_batch(
    s: &SegmenterSamples,
    idx: &[usize],
    mirror: &[bool],
    device: &Device,
) -> Result<(Tensor, Tensor)> {
    let h = s.image_size;
    let mut x = Vec::with_capacity(idx.len() * 3 * h * h);
    let mut y = Vec::with_capacity(idx.len() * h * h);
    for (&i, &flip) in idx.iter().zip(mirror) {
        for plane in s.images[i * 3 * h * h..(i + 1) * 3 * h * h].chunks_exact(h * h) {
            push_plane(&mut x, plane, h, 1.0 / 255.0, flip);
        }
        push_labels(&mut y, &s.labels[i * h * h..(i + 1) * h * h], h, flip);
    }
    let b = idx.len();
    Ok((Tensor::from_vec(x, (b, 3, h, h), device)?, Tensor::from_vec(y, (b, h, h), device)?))
}

/// A planner batch: the network input, the labelled actions and the optimal-action masks.
pub struct PlannerBatch {
    /// Maps and one-hot targets.
    pub input: PlannerInput,
    /// The labelled (single) optimal action of each entry (B) u32.
    pub actions: Tensor,
    /// Every optimal action of each entry, row-major (B * 6) in {0, 1}.
    pub optimal: Vec<u8>,
}

/// Planner batch from the dataset's class-first maps.
pub fn planner_batch(s: &PlannerSamples, idx: &[usize], mirror: &[bool], device: &Device) -> Result<PlannerBatch> {
    let (c, m) = (s.classes, s.cells);
    let scale = c * m * m;
    let b = idx.len();
    let mut maps: Vec<Vec<f32>> = (0..3).map(|_| Vec::with_capacity(b * scale)).collect();
    let mut targets = Vec::with_capacity(b);
    let mut actions = Vec::with_capacity(b);
    let mut optimal = Vec::with_capacity(b * 6);
    for (&i, &flip) in idx.iter().zip(mirror) {
        let sample = &s.maps[i * 3 * scale..(i + 1) * 3 * scale];
        for (k, out) in maps.iter_mut().enumerate() {
            for plane in sample[k * scale..(k + 1) * scale].chunks_exact(m * m) {
                push_plane(out, plane, m, 1.0, flip);
            }
        }
        targets.push(u32::from(s.targets[i]));
        let a = s.actions[i];
        actions.push(u32::from(if flip { mirror_action(a) } else { a }));
        let row = &s.optimal[i * 6..(i + 1) * 6];
        optimal.extend((0..6u8).map(|j| row[usize::from(if flip { mirror_action(j) } else { j })]));
    }
    let maps =
        maps.into_iter().map(|v| Tensor::from_vec(v, (b, c, m, m), device)).collect::<candle_core::Result<Vec<_>>>()?;
    let target = one_hot(&targets, c, device)?;
    Ok(PlannerBatch { input: PlannerInput { maps, target }, actions: Tensor::from_vec(actions, b, device)?, optimal })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mirror_swaps_sides_and_is_an_involution() {
        for a in 0..6u8 {
            assert_eq!(mirror_action(mirror_action(a)), a);
        }
        assert_eq!(mirror_action(0), 0);
        assert_eq!(mirror_action(2), 3);
        assert_eq!(mirror_action(4), 5);
    }

    #[test]
    fn mirrored_segmenter_batch_flips_images_and_labels() {
        let h = 8;
        let images: Vec<u8> = (0..3 * h * h).map(|i| (i % 251) as u8).collect();
        let labels: Vec<u8> = (0..h * h).map(|i| (i % h) as u8).collect();
        let s = SegmenterSamples { n: 1, image_size: h, images, labels };
        let (x0, y0) = segmenter_batch(&s, &[0], &[false], &Device::Cpu).unwrap();
        let (x1, y1) = segmenter_batch(&s, &[0], &[true], &Device::Cpu).unwrap();
        let a = x0.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let b = x1.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for r in 0..3 * h {
            for j in 0..h {
                assert_eq!(a[r * h + j], b[r * h + (h - 1 - j)]);
            }
        }
        assert_eq!(y0.flatten_all().unwrap().to_vec1::<u32>().unwrap()[..h], (0..h as u32).collect::<Vec<_>>());
        assert_eq!(y1.flatten_all().unwrap().to_vec1::<u32>().unwrap()[..h], (0..h as u32).rev().collect::<Vec<_>>());
    }
}
