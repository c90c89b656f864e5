//! A snapshot of one state of a house: the house as JSON and PNGs of everything the simulator
//! produces there (the 4 cross-views in RGB, depth and semantics, the target mask, the top-down
//! ground truth, and the whole house from above with the agent and its shortest path to the
//! target), plus the episode as JSON. What `cogmap render` writes.

use std::path::Path;
use std::sync::Arc;

use crate::category::{self, Category};
use crate::episode::Env;
use crate::episode::{EnvError, EpisodeConfig, GoalKind, TargetSet, World};
use crate::house::{House, HouseError};
use crate::nav::State;
use crate::render::{Camera, Frame, Pose};
use crate::topdown::{MapSpec, SEMANTIC_SCALES, free_space_map, semantic_map};
use crate::viz;

/// What a snapshot shows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SnapshotOptions {
    /// The agent's camera.
    pub camera: Camera,
    /// The egocentric top-down maps.
    pub map: MapSpec,
    /// Pixels per pixel of the views and maps in the PNGs (1 to 16).
    pub zoom: u32,
    /// The target (`None`: drawn from the house's by `episode_seed`).
    pub target: Option<Category>,
    /// Seed of the episode (start and target).
    pub episode_seed: u64,
}

/// Why a snapshot could not be written.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// The camera does not fit the house.
    #[error("invalid camera: {0}")]
    Camera(String),
    /// The map size is not usable.
    #[error("invalid map size: {0}")]
    Map(String),
    /// The house could not be prepared or an episode started in it.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// `house.json` could not be written.
    #[error(transparent)]
    House(#[from] HouseError),
    /// A picture could not be encoded.
    #[error("encoding {path}: {source}")]
    Encode {
        /// The picture.
        path: String,
        /// Why.
        source: image::ImageError,
    },
    /// A file could not be written.
    #[error("writing {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SnapshotError + '_ {
    move |source| SnapshotError::Io { path: path.display().to_string(), source }
}

fn save(img: &image::RgbImage, path: &Path) -> Result<(), SnapshotError> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|source| SnapshotError::Encode { path: path.display().to_string(), source })?;
    cogmap_fs::write_atomic(path, &bytes).map_err(io(path))
}

/// Writes the snapshot of `house` into `out` (every input is checked before anything is written)
/// and returns the episode's summary, which `out/episode.json` also holds.
pub fn write_snapshot(house: &House, opts: &SnapshotOptions, out: &Path) -> Result<serde_json::Value, SnapshotError> {
    let camera = opts.camera;
    camera.validate_in(house.wall_height).map_err(SnapshotError::Camera)?;
    let spec = opts.map;
    spec.validate().map_err(SnapshotError::Map)?;
    let zoom = opts.zoom.clamp(1, 16);
    let targets = opts.target.map_or(TargetSet::Any, TargetSet::fixed);
    let world = Arc::new(World::new(house.clone())?);
    let config = EpisodeConfig { targets, ..EpisodeConfig::default() };
    let env = Env::new(world.clone(), camera, config, opts.episode_seed)?;
    // every input is checked: only now is anything written
    std::fs::create_dir_all(out).map_err(io(out))?;
    house.save(&out.join("house.json"))?;
    let start = env.state();
    let target = env.target();
    let (w, h) = (camera.width, camera.height);

    let mut views: [Frame; 4] = std::array::from_fn(|_| Frame::new(w, h));
    env.render_views(&mut views);
    for (name, f) in ["front", "right", "back", "left"].iter().zip(&views) {
        save(&viz::upscale(&viz::rgb_image(w, h, &f.rgb), zoom), &out.join(format!("{name}_rgb.png")))?;
        save(&viz::upscale(&viz::depth_image(w, h, &f.depth, 8.0), zoom), &out.join(format!("{name}_depth.png")))?;
        save(&viz::upscale(&viz::semantic_image(w, h, &f.semantic), zoom), &out.join(format!("{name}_semantic.png")))?;
    }
    let mask: Vec<u8> = views[0].semantic.iter().map(|&c| u8::from(c == target.class_id())).collect();
    save(&viz::upscale(&viz::mask_image(w, h, &mask), zoom), &out.join("target_mask.png"))?;

    let pose = Pose::from(start);
    let mut free = vec![0; spec.cells * spec.cells];
    free_space_map(world.scene(), pose, spec, &mut free);
    save(&viz::upscale(&viz::free_space_image(spec.cells, &free), zoom), &out.join("free_space_map.png"))?;
    let mut sem = vec![0; spec.cells * spec.cells * category::num_classes()];
    for extent in SEMANTIC_SCALES {
        semantic_map(world.scene(), pose, MapSpec { extent, cells: spec.cells }, &mut sem);
        save(
            &viz::upscale(&viz::semantic_map_image(spec.cells, &sem), zoom),
            &out.join(format!("semantic_map_{extent}m.png")),
        )?;
    }

    // the whole house with the agent, the target, its goal states and the shortest path
    let goals = world.goals(target, GoalKind::BestViews, &camera)?;
    let path = goals.oracle.path(world.nav(), start).unwrap_or_default();
    let mut states = vec![start];
    let mut s = start;
    for a in &path {
        s = world.nav().step(s, *a).0;
        states.push(s);
    }
    let mut map = viz::HouseMap::new(house, world.scene());
    map.highlight(house, target, [230, 20, 20]);
    map.goals(&goals.states, [20, 170, 60]);
    map.path(&states, [30, 90, 230]);
    map.agent(start, [250, 200, 0]);
    save(&map.image, &out.join("house_topdown.png"))?;

    let summary = serde_json::json!({
        "seed": house.seed,
        "rooms": house.rooms.len(),
        "objects": house.objects.len(),
        "footprint_m": [house.width, house.depth],
        "target": target.name(),
        "start": { "x": start.x, "y": start.y, "heading": start.heading },
        "min_steps": path.len(),
        "goal_states": goals.states.iter().map(|g: &State| [g.x, g.y, i32::from(g.heading)]).collect::<Vec<_>>(),
        "actions": path.iter().map(|a| a.name()).collect::<Vec<_>>(),
    });
    let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    let path = out.join("episode.json");
    cogmap_fs::write_atomic(&path, text.as_bytes()).map_err(io(&path))?;
    Ok(summary)
}
