//! The thesis's Fig. 4.4 for one episode: the house from above with the target (red outline), its
//! goal states (green), the trajectory (blue), the start (yellow) and the end (magenta); beside it,
//! for each scale (4 m, 2 m, 1 m, left to right), the ground-truth semantic map, the learned reward
//! map and the value map at the start state (rows, top to bottom). Heat maps are scaled to their
//! own largest magnitude (red positive, blue negative); the scales go to the returned JSON.

use std::path::Path;

use candle_core::Device;
use cogmap_models::nets::{Network, Planner};
use cogmap_rollout::eval::EpisodeRecord;
use cogmap_sim::category::num_classes;
use cogmap_sim::episode::World;
use cogmap_sim::render::Pose;
use cogmap_sim::topdown::semantic_pyramid_at;
use cogmap_sim::viz::{HouseMap, semantic_map_image, upscale};
use image::{Rgb, RgbImage};
use serde_json::{Value, json};

use crate::draw::{heat_map, paste, save_png};
use crate::error::{PretrainError, Result};
use crate::planner::PlannerPolicy;

const ZOOM: u32 = 5;
const PAD: u32 = 6;

/// Draws one episode's figure to `path` (creating its directory); returns the heat-map scales.
/// `record` must hold its path (a harness that records paths) and `world` be its house.
pub fn draw_episode(
    net: &Planner,
    world: &World,
    record: &EpisodeRecord,
    device: &Device,
    path: &Path,
) -> Result<Value> {
    let mut map = HouseMap::new(world.house(), world.scene());
    map.highlight(world.house(), record.target, [220, 30, 30]);
    map.goals(&record.goals, [30, 170, 60]);
    map.path(&record.path, [40, 90, 230]);
    if let (Some(&first), Some(&last)) = (record.path.first(), record.path.last()) {
        map.agent(last, [200, 40, 200]);
        map.agent(first, [240, 200, 20]);
    }
    let policy = PlannerPolicy::greedy(net, device);
    let out = policy.outputs_at(&[(world.scene().as_ref(), record.start, record.target.class_id())])?;
    let cells = net.config().map_size;
    let k = num_classes();
    let one = cells * cells * k;
    let mut raw = vec![0u8; 3 * one];
    semantic_pyramid_at(world.scene(), Pose::from(record.start), cells, &net.config().scale_extents_m, &mut raw);
    let tile = cells as u32 * ZOOM;
    let grid_w = 3 * tile + 4 * PAD;
    let grid_h = 3 * tile + 4 * PAD;
    let house = &map.image;
    let (w, h) = (house.width() + PAD + grid_w, house.height().max(grid_h));
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    paste(&mut img, house, 0, 0);
    let x0 = house.width() + PAD;
    let mut scales = Vec::new();
    for s in 0..3 {
        let x = x0 + PAD + s as u32 * (tile + PAD);
        let sem = upscale(&semantic_map_image(cells, &raw[s * one..(s + 1) * one]), ZOOM);
        paste(&mut img, &sem, x, PAD);
        let r = out.rewards[s].flatten_all()?.to_vec1::<f32>()?;
        let v = out.values[s].flatten_all()?.to_vec1::<f32>()?;
        paste(&mut img, &heat_map(&r, cells, ZOOM), x, 2 * PAD + tile);
        paste(&mut img, &heat_map(&v, cells, ZOOM), x, 3 * PAD + 2 * tile);
        let peak = |m: &[f32]| m.iter().fold(0f32, |a, b| a.max(b.abs()));
        let extent = net.config().scale_extents_m.get(s).copied().unwrap_or(0.0);
        scales.push(json!({ "extent_m": extent, "reward_peak": peak(&r), "value_peak": peak(&v) }));
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|source| PretrainError::Io { path: dir.to_path_buf(), source })?;
    }
    save_png(&img, path)?;
    Ok(json!(scales))
}
