//! `cogmap calibrate-starts`: arguments of the start-law calibration
//! (`cogmap_experiments::calibrate`).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use cogmap_experiments::calibrate::{CalibrateOptions, Houses, calibrate};
use cogmap_sim::procgen::Split;

/// Arguments of `cogmap calibrate-starts`.
#[derive(Args, Debug)]
pub struct CalibrateArgs {
    /// The split the law is fitted on (`train`, `val` or `test`).
    #[arg(long, default_value = "val", value_parser = split)]
    pub split: Split,
    /// Houses to fit on.
    #[arg(long, default_value_t = 100, value_parser = crate::args::count::<u64>)]
    pub houses: u64,
    /// Episodes per fitting house.
    #[arg(long, default_value_t = 30, value_parser = crate::args::count::<usize>)]
    pub episodes_per_house: usize,
    /// The split the chosen law is checked on.
    #[arg(long, default_value = "test", value_parser = split)]
    pub check_split: Split,
    /// Houses to check on (0: no check).
    #[arg(long, default_value_t = 200)]
    pub check_houses: u64,
    /// Episodes per checking house.
    #[arg(long, default_value_t = 15, value_parser = crate::args::count::<usize>)]
    pub check_episodes_per_house: usize,
    /// Steps after which an episode fails (the thesis's 1000).
    #[arg(long, default_value_t = 1000, value_parser = crate::args::count::<u32>)]
    pub max_steps: u32,
    /// The camera's side in pixels (it decides the best-view goals).
    #[arg(long, default_value_t = 64, value_parser = crate::args::count::<usize>)]
    pub image_size: usize,
    /// The truncations tried, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = [30u32, 60])]
    pub max_distances: Vec<u32>,
    /// Output directory: calibration.json (every candidate) and calibration.md (the table).
    #[arg(long)]
    pub out: PathBuf,
}

fn split(s: &str) -> Result<Split, String> {
    Split::ALL.into_iter().find(|x| x.name() == s).ok_or_else(|| format!("{s:?} is not train, val or test"))
}

/// Runs the calibration, writes its files, prints the table and then the chosen law as JSON.
pub fn run(args: CalibrateArgs) -> Result<()> {
    let standard = CalibrateOptions::standard();
    let opts = CalibrateOptions {
        fit: Houses {
            split: args.split,
            houses: args.houses,
            episodes_per_house: args.episodes_per_house,
            ..standard.fit
        },
        check: (args.check_houses > 0).then_some(Houses {
            split: args.check_split,
            first: 0,
            houses: args.check_houses,
            episodes_per_house: args.check_episodes_per_house,
            seed: 12,
        }),
        max_steps: args.max_steps,
        image_size: args.image_size,
        max_distances: args.max_distances,
        ..standard
    };
    let c = calibrate(&opts)?;
    c.write(&args.out)?;
    let table = c.table();
    print!("{table}");
    println!("{}", serde_json::json!({ "chosen": c.chosen }));
    Ok(())
}
