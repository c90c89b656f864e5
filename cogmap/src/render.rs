//! `cogmap render`: a house as JSON and PNGs of everything the simulator produces for one state:
//! the 4 cross-views (RGB, depth, semantics), the target mask, the top-down ground truth, and the
//! whole house from above with the agent and its shortest path to the target.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use cogmap_sim::category::Category;
use cogmap_sim::episode::{EpisodeConfig, GoalKind, TargetSet, World};
use cogmap_sim::house::House;
use cogmap_sim::nav::State;
use cogmap_sim::procgen::{Split, generate, generate_split};
use cogmap_sim::render::{Camera, Frame, Pose};
use cogmap_sim::topdown::{MapSpec, SEMANTIC_SCALES, free_space_map, semantic_map};
use cogmap_sim::{category, viz};

/// Arguments of `cogmap render`.
#[derive(clap::Args, Debug, Clone)]
pub struct RenderArgs {
    /// Generate the house from this seed.
    #[arg(long, conflicts_with_all = ["house", "split"])]
    pub seed: Option<u64>,
    /// Load the house from a JSON file instead.
    #[arg(long)]
    pub house: Option<PathBuf>,
    /// Take house `--index` of a named split (train, val, test).
    #[arg(long, requires = "index")]
    pub split: Option<Split>,
    /// Index within `--split`.
    #[arg(long)]
    pub index: Option<u64>,
    /// Output directory (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Target category (default: drawn among the house's single-instance categories).
    #[arg(long)]
    pub target: Option<String>,
    /// Seed of the episode (start state and target).
    #[arg(long, default_value_t = 0)]
    pub episode_seed: u64,
    /// View width in pixels.
    #[arg(long, default_value_t = 64)]
    pub width: usize,
    /// View height in pixels.
    #[arg(long, default_value_t = 64)]
    pub height: usize,
    /// Horizontal field of view in degrees.
    #[arg(long, default_value_t = 90.0)]
    pub hfov: f32,
    /// Camera height in metres (below the house's ceiling).
    #[arg(long, default_value_t = 0.9)]
    pub eye_height: f32,
    /// Cells per side of the top-down maps.
    #[arg(long, default_value_t = 32)]
    pub map_size: usize,
    /// Side of the free-space map in metres.
    #[arg(long, default_value_t = 3.2)]
    pub map_extent: f32,
    /// Up-scaling factor of the small PNGs, so that 64 px views are visible (1 keeps native size).
    #[arg(long, default_value_t = 4)]
    pub zoom: u32,
}

fn save(img: &image::RgbImage, path: &Path) -> anyhow::Result<()> {
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .with_context(|| format!("encoding {}", path.display()))?;
    cogmap_fs::write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

/// Runs `cogmap render`.
pub fn run(args: RenderArgs) -> anyhow::Result<()> {
    let house: House = match (&args.house, args.split, args.seed) {
        (Some(path), _, _) => House::load(path).with_context(|| format!("loading house {}", path.display()))?,
        (None, Some(split), _) => generate_split(split, args.index.unwrap_or(0)).context("generating the house")?,
        (None, None, Some(seed)) => generate(seed),
        (None, None, None) => bail!("give --seed S, --house FILE.json or --split NAME --index I"),
    };
    let camera = Camera { width: args.width, height: args.height, hfov_deg: args.hfov, eye_height: args.eye_height };
    camera.validate_in(house.wall_height).map_err(anyhow::Error::msg).context("invalid camera")?;
    let spec = MapSpec { extent: args.map_extent, cells: args.map_size };
    spec.validate().map_err(anyhow::Error::msg).context("invalid map size")?;
    let zoom = args.zoom.clamp(1, 16);

    let targets = match &args.target {
        Some(name) => {
            TargetSet::fixed(Category::from_name(name).with_context(|| format!("unknown target category {name:?}"))?)
        }
        None => TargetSet::Any,
    };
    let world = Arc::new(World::new(house.clone()).context("preparing the house")?);
    let config = EpisodeConfig { targets, ..EpisodeConfig::default() };
    let env = cogmap_sim::episode::Env::new(world.clone(), camera, config, args.episode_seed)
        .context("starting an episode in the house")?;
    // every input is checked: only now is anything written
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    house.save(&args.out.join("house.json")).context("writing house.json")?;
    let start = env.state();
    let target = env.target();
    let (w, h) = (camera.width, camera.height);

    let mut views: [Frame; 4] = std::array::from_fn(|_| Frame::new(w, h));
    env.render_views(&mut views);
    for (name, f) in ["front", "right", "back", "left"].iter().zip(&views) {
        save(&viz::upscale(&viz::rgb_image(w, h, &f.rgb), zoom), &args.out.join(format!("{name}_rgb.png")))?;
        save(&viz::upscale(&viz::depth_image(w, h, &f.depth, 8.0), zoom), &args.out.join(format!("{name}_depth.png")))?;
        save(
            &viz::upscale(&viz::semantic_image(w, h, &f.semantic), zoom),
            &args.out.join(format!("{name}_semantic.png")),
        )?;
    }
    let mask: Vec<u8> = views[0].semantic.iter().map(|&c| u8::from(c == target.class_id())).collect();
    save(&viz::upscale(&viz::mask_image(w, h, &mask), zoom), &args.out.join("target_mask.png"))?;

    let pose = Pose::from(start);
    let mut free = vec![0; spec.cells * spec.cells];
    free_space_map(world.scene(), pose, spec, &mut free);
    save(&viz::upscale(&viz::free_space_image(spec.cells, &free), zoom), &args.out.join("free_space_map.png"))?;
    let mut sem = vec![0; spec.cells * spec.cells * category::num_classes()];
    for extent in SEMANTIC_SCALES {
        semantic_map(world.scene(), pose, MapSpec { extent, cells: spec.cells }, &mut sem);
        save(
            &viz::upscale(&viz::semantic_map_image(spec.cells, &sem), zoom),
            &args.out.join(format!("semantic_map_{extent}m.png")),
        )?;
    }

    // the whole house with the agent, the target, its goal states and the shortest path
    let goals = world.goals(target, GoalKind::BestViews, &camera).context("computing goal states")?;
    let path = goals.oracle.path(world.nav(), start).unwrap_or_default();
    let mut states = vec![start];
    let mut s = start;
    for a in &path {
        s = world.nav().step(s, *a).0;
        states.push(s);
    }
    let mut map = viz::HouseMap::new(&house, world.scene());
    map.highlight(&house, target, [230, 20, 20]);
    map.goals(&goals.states, [20, 170, 60]);
    map.path(&states, [30, 90, 230]);
    map.agent(start, [250, 200, 0]);
    save(&map.image, &args.out.join("house_topdown.png"))?;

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
    let text = serde_json::to_string_pretty(&summary).context("encoding the summary")?;
    cogmap_fs::write_atomic(&args.out.join("episode.json"), text.as_bytes()).context("writing episode.json")?;
    println!("{}", serde_json::to_string(&summary).context("encoding the summary")?);
    Ok(())
}
