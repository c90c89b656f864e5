//! `cogmap dataset`: sample a supervised dataset (mapper, segmenter or planner) from simulator
//! houses into a directory of shards and a manifest; re-running the same command resumes it.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use cogmap_dataset::{DatasetSpec, Kind, SampleConfig, Split};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `cogmap dataset`.
#[derive(clap::Args, Debug, Clone)]
pub struct DatasetArgs {
    /// The network the dataset feeds: mapper, segmenter or planner.
    pub kind: Kind,
    /// The split the houses come from (train, val, test).
    #[arg(long, default_value = "train")]
    pub split: Split,
    /// The number of houses (one shard each).
    #[arg(long)]
    pub houses: usize,
    /// Output directory (created if missing; an existing dataset of the same spec is resumed).
    #[arg(long)]
    pub out: PathBuf,
    /// The first house index within the split.
    #[arg(long, default_value_t = 0)]
    pub first_house: u64,
    /// Samples drawn from each house.
    #[arg(long, default_value_t = 100)]
    pub samples_per_house: usize,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Side of the square RGB views in pixels (mapper, segmenter; the planner's goal camera).
    #[arg(long, default_value_t = 64)]
    pub image_size: usize,
    /// Mapper: free-space map cells per side.
    #[arg(long, default_value_t = 32)]
    pub map_cells: usize,
    /// Mapper: free-space map side in metres.
    #[arg(long, default_value_t = 3.2)]
    pub map_extent: f32,
    /// Planner: cells per side of each semantic scale (4, 2, 1 m).
    #[arg(long, default_value_t = 32)]
    pub planner_cells: usize,
    /// Mapper, segmenter: random position offset off the cell centre, up to this many metres (max 0.1).
    #[arg(long, default_value_t = 0.0)]
    pub jitter_m: f32,
    /// Mapper, segmenter: random heading offset, up to this many degrees either way (max 45).
    #[arg(long, default_value_t = 0.0)]
    pub jitter_yaw_deg: f32,
    /// Segmenter: use all 4 cross-views of each drawn state as samples, not only the front view.
    #[arg(long)]
    pub cross_views: bool,
}

impl DatasetArgs {
    fn spec(&self) -> DatasetSpec {
        DatasetSpec {
            kind: self.kind,
            split: self.split,
            first_house: self.first_house,
            houses: self.houses,
            samples_per_house: self.samples_per_house,
            seed: self.seed,
            sample: SampleConfig {
                image_size: self.image_size,
                map_cells: self.map_cells,
                map_extent_m: self.map_extent,
                planner_cells: self.planner_cells,
                jitter_m: self.jitter_m,
                jitter_yaw_deg: self.jitter_yaw_deg,
                segmenter_cross_views: self.cross_views,
                ..SampleConfig::default()
            },
        }
    }
}

/// Writes (or resumes) the dataset and prints a JSON summary as the last stdout line.
pub fn run(args: DatasetArgs) -> anyhow::Result<()> {
    let spec = args.spec();
    let started = Instant::now();
    let bar = ProgressBar::new(spec.houses as u64);
    if let Ok(style) = ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} houses, {elapsed} (eta {eta})") {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(format!("dataset {}", spec.kind));
    let mut kept = None;
    let mut progress = |done: usize, _total: usize| {
        if kept.is_none() {
            kept = Some(done);
            bar.reset_eta();
        }
        bar.set_position(done as u64);
    };
    let result = cogmap_dataset::write(&spec, &args.out, &mut progress);
    bar.finish_and_clear();
    let manifest = result.with_context(|| format!("writing the {} dataset into {}", spec.kind, args.out.display()))?;
    let seconds = started.elapsed().as_secs_f64();
    let kept = kept.unwrap_or(0);
    let written_houses = manifest.houses_done().saturating_sub(kept);
    // the samples drawn by this run (a house without samples, e.g. a planner house without a
    // usable target, still costs its sampling attempt)
    let drawn = (written_houses * spec.samples_per_house) as f64;
    let summary = serde_json::json!({
        "kind": spec.kind,
        "split": spec.split,
        "out": args.out.display().to_string(),
        "houses": manifest.houses_done(),
        "houses_resumed": kept,
        "houses_written": written_houses,
        "shards": manifest.shards.len(),
        "samples": manifest.samples,
        "bytes": manifest.shards.iter().map(|s| s.bytes).sum::<u64>(),
        "complete": manifest.complete,
        "seconds": seconds,
        "samples_per_sec": if seconds > 0.0 { drawn / seconds } else { 0.0 },
    });
    println!("{summary}");
    Ok(())
}
