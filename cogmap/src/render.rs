//! `cogmap render`: a house as JSON and PNGs of everything the simulator produces for one state:
//! the 4 cross-views (RGB, depth, semantics), the target mask, the top-down ground truth, and the
//! whole house from above with the agent and its shortest path to the target.

use std::path::PathBuf;

use anyhow::{Context, bail};
use cogmap_sim::category::Category;
use cogmap_sim::house::House;
use cogmap_sim::procgen::{Split, generate, generate_split};
use cogmap_sim::render::Camera;
use cogmap_sim::snapshot::{SnapshotOptions, write_snapshot};
use cogmap_sim::topdown::MapSpec;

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

/// Runs `cogmap render`.
pub fn run(args: RenderArgs) -> anyhow::Result<()> {
    let house: House = match (&args.house, args.split, args.seed) {
        (Some(path), _, _) => House::load(path).with_context(|| format!("loading house {}", path.display()))?,
        (None, Some(split), _) => generate_split(split, args.index.unwrap_or(0)).context("generating the house")?,
        (None, None, Some(seed)) => generate(seed),
        (None, None, None) => bail!("give --seed S, --house FILE.json or --split NAME --index I"),
    };
    let target = match &args.target {
        Some(name) => Some(Category::from_name(name).with_context(|| format!("unknown target category {name:?}"))?),
        None => None,
    };
    let opts = SnapshotOptions {
        camera: Camera { width: args.width, height: args.height, hfov_deg: args.hfov, eye_height: args.eye_height },
        map: MapSpec { extent: args.map_extent, cells: args.map_size },
        zoom: args.zoom,
        target,
        episode_seed: args.episode_seed,
    };
    let summary = write_snapshot(&house, &opts, &args.out).context("writing the snapshot")?;
    println!("{}", serde_json::to_string(&summary).context("encoding the summary")?);
    Ok(())
}
