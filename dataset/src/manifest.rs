//! The dataset directory: `manifest.json` plus one shard per house; resumable writing and
//! checksum-verified reading.
//!
//! `write` records the spec in the manifest before any shard, adds each shard to it once the
//! shard's file has been renamed into place, and marks it complete at the end. Re-running with the
//! same spec keeps the shards whose bytes still match their recorded checksum and writes the rest;
//! since every house is sampled from its own seeded generator, the result is byte-identical to an
//! uninterrupted run.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::checksum::checksum64;
use crate::error::DatasetError;
use crate::kind::Kind;
use crate::sample::sample_house;
use crate::samples::{MapperSamples, PlannerSamples, Samples, SegmenterSamples};
use crate::shard;
use crate::spec::DatasetSpec;

/// The version of the manifest and shard format this build writes and reads. Version 2: houses are
/// seeded with SplitMix64 (version 1 mixed with a mistyped constant) and shards are checksummed
/// with XXH64; a dataset of another version is refused and has to be written again.
pub const FORMAT_VERSION: u32 = 2;
/// The manifest's file name inside a dataset directory.
pub const MANIFEST_FILE: &str = "manifest.json";
/// How often `write` rewrites the manifest while shards arrive.
const MANIFEST_INTERVAL: Duration = Duration::from_secs(1);

/// One shard: the samples of a run of houses.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardInfo {
    /// The file name inside the dataset directory.
    pub file: String,
    /// The first house index of the shard.
    pub first_house: u64,
    /// The number of houses in the shard.
    pub houses: usize,
    /// The number of samples in the shard (0 for a house that has none to give, e.g. a planner
    /// house without a usable target).
    pub samples: usize,
    /// The file size in bytes.
    pub bytes: u64,
    /// `checksum64` of the whole file, as 16 hex digits in JSON.
    #[serde(with = "hex_u64")]
    pub checksum: u64,
}

/// The contents of `manifest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// `FORMAT_VERSION` of the writer.
    pub format_version: u32,
    /// What the dataset holds.
    pub spec: DatasetSpec,
    /// The written shards, in house order.
    pub shards: Vec<ShardInfo>,
    /// Whether every house of the spec has its shard.
    pub complete: bool,
    /// The total number of samples in `shards`.
    pub samples: usize,
}

impl Manifest {
    fn new(spec: &DatasetSpec) -> Manifest {
        Manifest { format_version: FORMAT_VERSION, spec: spec.clone(), shards: Vec::new(), complete: false, samples: 0 }
    }

    /// The number of houses covered by the shards.
    pub fn houses_done(&self) -> usize {
        self.shards.iter().map(|s| s.houses).sum()
    }

    fn finish_update(&mut self) {
        self.shards.sort_by_key(|s| s.first_house);
        self.samples = self.shards.iter().map(|s| s.samples).sum();
        self.complete = self.houses_done() == self.spec.houses;
    }

    /// Reads and checks a manifest file (format version, spec, shard list).
    fn read(path: &Path) -> Result<Manifest, DatasetError> {
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        let bad = |reason: String| DatasetError::BadManifest { path: path.to_path_buf(), reason };
        let value: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let found = value.get("format_version").and_then(serde_json::Value::as_u64);
        match found {
            Some(v) if v == u64::from(FORMAT_VERSION) => {}
            Some(v) => {
                return Err(DatasetError::FormatVersion {
                    path: path.to_path_buf(),
                    found: u32::try_from(v).unwrap_or(u32::MAX),
                    expected: FORMAT_VERSION,
                });
            }
            None => return Err(bad("no format_version".into())),
        }
        let m: Manifest = serde_json::from_value(value).map_err(|e| bad(e.to_string()))?;
        m.spec.validate().map_err(|e| bad(e.to_string()))?;
        let houses = m.spec.house_indices();
        let mut next = houses.start;
        let mut sorted = m.shards.clone();
        sorted.sort_by_key(|s| s.first_house);
        for s in &sorted {
            if s.houses == 0 || s.first_house < next || s.first_house + s.houses as u64 > houses.end {
                return Err(bad(format!("shard {} covers houses outside the spec or overlaps another", s.file)));
            }
            if s.file.contains(['/', '\\']) || s.file.starts_with('.') {
                return Err(bad(format!("shard file name {:?} is not a plain file name", s.file)));
            }
            next = s.first_house + s.houses as u64;
        }
        if m.complete && m.shards.iter().map(|s| s.houses).sum::<usize>() != m.spec.houses {
            return Err(bad("marked complete but its shards do not cover every house".into()));
        }
        Ok(m)
    }

    /// Writes the manifest atomically.
    fn store(&self, dir: &Path) -> Result<(), DatasetError> {
        let mut text = serde_json::to_string_pretty(self)
            .map_err(|e| DatasetError::BadManifest { path: dir.join(MANIFEST_FILE), reason: e.to_string() })?;
        text.push('\n');
        write_atomic(&dir.join(MANIFEST_FILE), text.as_bytes())
    }
}

/// Serde of a u64 as 16 lower-case hex digits (JSON numbers lose precision above 2^53 in many readers).
mod hex_u64 {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &u64, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&format!("{v:016x}"))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
        let text = String::deserialize(d)?;
        u64::from_str_radix(&text, 16).map_err(serde::de::Error::custom)
    }
}

/// Writes a file atomically.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    cogmap_fs::write_atomic(path, bytes).map_err(|e| DatasetError::io(path, e))
}

/// The shard file name of house position `i` (0-based within the spec).
fn shard_file(i: usize) -> String {
    format!("shard-{i:06}.safetensors")
}

/// Whether a shard file on disk still has its recorded size and checksum.
fn shard_intact(dir: &Path, info: &ShardInfo) -> bool {
    std::fs::read(dir.join(&info.file)).is_ok_and(|b| b.len() as u64 == info.bytes && checksum64(&b) == info.checksum)
}

/// No samples of a kind with the spec's sizes (the shard of a house that has none to give).
fn empty_samples(spec: &DatasetSpec) -> Samples {
    let c = &spec.sample;
    match spec.kind {
        Kind::Mapper => {
            Samples::Mapper(MapperSamples { image_size: c.image_size, map_cells: c.map_cells, ..Default::default() })
        }
        Kind::Segmenter => Samples::Segmenter(SegmenterSamples { image_size: c.image_size, ..Default::default() }),
        Kind::Planner => Samples::Planner(PlannerSamples {
            classes: cogmap_sim::category::num_classes(),
            cells: c.planner_cells,
            ..Default::default()
        }),
    }
}

/// Samples, encodes and writes the shard of house position `i`.
fn write_shard(spec: &DatasetSpec, dir: &Path, i: usize) -> Result<ShardInfo, DatasetError> {
    let house = spec.first_house + i as u64;
    let samples = match sample_house(spec.kind, spec.split, house, spec.samples_per_house, spec.seed, &spec.sample) {
        Ok(s) => s,
        Err(e @ (DatasetError::NoTargets { .. } | DatasetError::NoFreeStates { .. })) => {
            tracing::warn!("{e}; the house gives no samples");
            empty_samples(spec)
        }
        Err(e) => return Err(e),
    };
    let bytes = shard::encode(&samples, house, 1)?;
    let file = shard_file(i);
    write_atomic(&dir.join(&file), &bytes)?;
    Ok(ShardInfo {
        file,
        first_house: house,
        houses: 1,
        samples: samples.len(),
        bytes: bytes.len() as u64,
        checksum: checksum64(&bytes),
    })
}

/// Writes (or resumes writing) a dataset into `dir`: one shard per house, then a complete
/// `manifest.json`. Houses are sampled in parallel (rayon); the bytes depend only on the spec.
/// `progress` is called on this thread with (houses done, houses total).
///
/// A directory holding a manifest of another spec, or a non-empty directory without a manifest,
/// is refused and left untouched. Shards of an earlier run whose checksum no longer matches are
/// written again.
pub fn write(spec: &DatasetSpec, dir: &Path, progress: &mut dyn FnMut(usize, usize)) -> Result<Manifest, DatasetError> {
    spec.validate()?;
    std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
    let manifest_path = dir.join(MANIFEST_FILE);
    let mut manifest = if manifest_path.exists() {
        let old = Manifest::read(&manifest_path)?;
        if old.spec != *spec {
            return Err(DatasetError::SpecMismatch {
                dir: dir.to_path_buf(),
                differences: old.spec.differences(spec).join(", "),
            });
        }
        old
    } else {
        let entries = std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| DatasetError::io(dir, e))?;
            if !cogmap_fs::is_temp_name(&entry.file_name().to_string_lossy()) {
                return Err(DatasetError::NotADatasetDir(dir.to_path_buf()));
            }
        }
        let m = Manifest::new(spec);
        m.store(dir)?;
        m
    };
    // keep the shards that are still intact, in their expected slots
    let before = manifest.shards.len();
    let kept: Vec<ShardInfo> = std::mem::take(&mut manifest.shards)
        .into_par_iter()
        .filter(|s| {
            let slot = s.first_house.checked_sub(spec.first_house).map(|i| shard_file(i as usize));
            s.houses == 1 && slot.as_deref() == Some(s.file.as_str()) && shard_intact(dir, s)
        })
        .collect();
    if kept.len() < before {
        tracing::warn!(
            "{} of {before} recorded shards are missing or corrupt and will be written again",
            before - kept.len()
        );
    }
    manifest.shards = kept;
    manifest.finish_update();
    let total = spec.houses;
    let done: std::collections::BTreeSet<u64> = manifest.shards.iter().map(|s| s.first_house).collect();
    let todo: Vec<usize> = (0..total).filter(|&i| !done.contains(&(spec.first_house + i as u64))).collect();
    progress(manifest.houses_done(), total);
    if todo.is_empty() {
        manifest.store(dir)?;
        return Ok(manifest);
    }
    tracing::info!(kind = %spec.kind, houses = todo.len(), kept = done.len(), "writing dataset shards");
    let (tx, rx) = mpsc::channel::<ShardInfo>();
    let result = std::thread::scope(|scope| {
        let worker = scope.spawn(move || {
            todo.into_par_iter().try_for_each_with(tx, |tx, i| {
                let info = write_shard(spec, dir, i)?;
                // the receiver only stops early when the caller is already returning an error
                let _ = tx.send(info);
                Ok::<(), DatasetError>(())
            })
        });
        let mut last_store = Instant::now();
        let mut stored = Ok(());
        for info in rx {
            manifest.shards.push(info);
            manifest.finish_update();
            progress(manifest.houses_done(), total);
            if stored.is_ok() && last_store.elapsed() >= MANIFEST_INTERVAL {
                stored = manifest.store(dir);
                last_store = Instant::now();
            }
        }
        let produced = match worker.join() {
            Ok(r) => r,
            Err(panic) => std::panic::resume_unwind(panic),
        };
        produced.and(stored)
    });
    manifest.finish_update();
    // record what was written even when a house failed, so that a re-run resumes from there
    let stored = manifest.store(dir);
    result?;
    stored?;
    tracing::info!(kind = %spec.kind, shards = manifest.shards.len(), samples = manifest.samples, "dataset complete");
    Ok(manifest)
}

/// A written dataset, opened for reading.
#[derive(Clone, Debug)]
pub struct Dataset {
    dir: PathBuf,
    manifest: Manifest,
}

impl Dataset {
    /// Opens a complete dataset: reads its manifest and checks that every shard file is present with
    /// its recorded size (checksums are verified when a shard is loaded).
    pub fn open(dir: &Path) -> Result<Dataset, DatasetError> {
        let path = dir.join(MANIFEST_FILE);
        if !path.is_file() {
            return Err(DatasetError::BadManifest {
                path,
                reason: "no such file: not a dataset directory (write one with `cogmap dataset`)".into(),
            });
        }
        let manifest = Manifest::read(&path)?;
        if !manifest.complete {
            return Err(DatasetError::Incomplete {
                dir: dir.to_path_buf(),
                done: manifest.houses_done(),
                total: manifest.spec.houses,
            });
        }
        for s in &manifest.shards {
            let p = dir.join(&s.file);
            let len = std::fs::metadata(&p)
                .map_err(|e| DatasetError::CorruptShard { path: p.clone(), reason: format!("cannot read it: {e}") })?;
            if len.len() != s.bytes {
                return Err(DatasetError::CorruptShard {
                    path: p,
                    reason: format!("{} bytes, the manifest records {}", len.len(), s.bytes),
                });
            }
        }
        Ok(Dataset { dir: dir.to_path_buf(), manifest })
    }

    /// The directory of the dataset.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The spec the dataset was written with.
    pub fn spec(&self) -> &DatasetSpec {
        &self.manifest.spec
    }

    /// The kind of the samples.
    pub fn kind(&self) -> Kind {
        self.manifest.spec.kind
    }

    /// The total number of samples.
    pub fn len(&self) -> usize {
        self.manifest.samples
    }

    /// Whether the dataset holds no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The number of shards.
    pub fn shard_count(&self) -> usize {
        self.manifest.shards.len()
    }

    /// Loads shard `i`, verifying its size, checksum, kind, sample count and sizes.
    pub fn load_shard(&self, i: usize) -> Result<Samples, DatasetError> {
        let info =
            self.manifest.shards.get(i).ok_or(DatasetError::ShardOutOfRange { index: i, count: self.shard_count() })?;
        let path = self.dir.join(&info.file);
        let corrupt = |reason: String| DatasetError::CorruptShard { path: path.clone(), reason };
        let bytes = std::fs::read(&path).map_err(|e| corrupt(format!("cannot read it: {e}")))?;
        if bytes.len() as u64 != info.bytes {
            return Err(corrupt(format!("{} bytes, the manifest records {}", bytes.len(), info.bytes)));
        }
        let sum = checksum64(&bytes);
        if sum != info.checksum {
            return Err(corrupt(format!("checksum {sum:016x}, the manifest records {:016x}", info.checksum)));
        }
        let samples = shard::decode(&bytes, &path, self.kind())?;
        if samples.len() != info.samples {
            return Err(corrupt(format!("{} samples, the manifest records {}", samples.len(), info.samples)));
        }
        let c = &self.manifest.spec.sample;
        let sizes_ok = match &samples {
            Samples::Mapper(s) => s.image_size == c.image_size && s.map_cells == c.map_cells,
            Samples::Segmenter(s) => s.image_size == c.image_size,
            Samples::Planner(s) => s.cells == c.planner_cells && s.classes == cogmap_sim::category::num_classes(),
        };
        if !sizes_ok {
            return Err(corrupt("its sizes differ from the manifest's spec".into()));
        }
        Ok(samples)
    }

    /// Loads every shard (in parallel) and joins them in house order.
    pub fn load_all(&self) -> Result<Samples, DatasetError> {
        let parts =
            (0..self.shard_count()).into_par_iter().map(|i| self.load_shard(i)).collect::<Result<Vec<_>, _>>()?;
        if parts.is_empty() {
            return Ok(empty_samples(&self.manifest.spec));
        }
        Samples::concat(parts)
    }
}
