//! Supervised datasets sampled from cogmap's simulator: the inputs and labels of the mapper, the
//! segmenter and the planner, sampled deterministically per house (`sample_house`) and written as
//! resumable, checksummed safetensors shards with a `manifest.json` (`write`, `Dataset`).

mod checksum;
mod error;
mod kind;
mod manifest;
mod sample;
mod samples;
mod shard;
mod spec;

pub use checksum::checksum64;
pub use error::DatasetError;
pub use kind::Kind;
pub use manifest::{Dataset, FORMAT_VERSION, MANIFEST_FILE, Manifest, ShardInfo, write};
pub use sample::sample_house;
pub use samples::{
    MAP_FREE, MAP_OCCUPIED, MapperSamples, NUM_ACTIONS, PlannerSamples, SCALES, Samples, SegmenterSamples, VIEWS,
};
pub use spec::{DatasetSpec, DistanceSampling, SampleConfig};

pub use cogmap_sim::procgen::Split;
