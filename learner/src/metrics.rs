//! Training metrics: a [`Metrics`] accumulator fed with the learner's outcomes, periodic
//! [`MetricsSnapshot`]s (rates and means over the window since the previous snapshot), and three
//! sinks: JSON lines, CSV (both appended and flushed per snapshot) and TensorBoard event files
//! (tfrecord framing with masked CRC-32C around TensorBoard's `Event` protobufs, encoded by prost).
//!
//! Time is passed in by the caller (seconds on any monotonic clock), so that the accumulator is a
//! pure function of its inputs and its tests do not depend on timing.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use prost::Message;
use serde::{Deserialize, Serialize};

use crate::evaluator::EvalPoint;
use crate::hash::masked_crc32c;
use crate::learner::{ApplyOutcome, Counters};

/// Why a metrics sink failed.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// A file could not be opened, read or written.
    #[error("metrics file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// An existing CSV file has other columns.
    #[error("metrics file {path} has the header {found:?}, this build writes {expected:?}")]
    CsvHeader {
        /// The file.
        path: PathBuf,
        /// The header this build writes.
        expected: String,
        /// The header found.
        found: String,
    },
    /// A snapshot could not be serialised.
    #[error("metrics serialisation: {0}")]
    Json(#[from] serde_json::Error),
    /// A tfrecord is truncated or fails its CRC.
    #[error("tfrecord at byte {offset}: {reason}")]
    Record {
        /// Offset of the record.
        offset: usize,
        /// What is wrong.
        reason: String,
    },
}

/// Running sums over the window since the last snapshot.
#[derive(Clone, Debug, Default)]
struct Window {
    frames: u64,
    updates: u64,
    lag_min: Option<u64>,
    lag_max: Option<u64>,
    lag_sum: f64,
    lag_chunks: u64,
    episodes: u64,
    return_sum: f64,
    length_sum: f64,
    successes: u64,
    loss_total: f64,
    loss_value: f64,
    loss_policy: f64,
    entropy: f64,
    entropy_steps: u64,
    grad_norm: f64,
    lr: f64,
    mean_rho: f64,
    eval: Option<EvalPoint>,
}

/// Accumulates the learner's outcomes between snapshots.
#[derive(Clone, Debug)]
pub struct Metrics {
    start: f64,
    last: f64,
    window: Window,
    queue_depth: u64,
    connected_actors: u64,
}

/// Rates and means over one window, plus totals (serialised as one JSONL line or CSV row).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsSnapshot {
    /// Seconds since the accumulator was created.
    pub elapsed_secs: f64,
    /// Learner version (total updates plus version jumps).
    pub version: u64,
    /// Total updates.
    pub updates: u64,
    /// Total environment steps learnt from.
    pub frames: u64,
    /// Total episodes finished.
    pub episodes: u64,
    /// Environment steps learnt from per second over the window.
    pub frames_per_sec: f64,
    /// Updates per second over the window.
    pub updates_per_sec: f64,
    /// Smallest policy lag of the window's chunks.
    pub lag_min: Option<f64>,
    /// Mean policy lag of the window's chunks.
    pub lag_mean: Option<f64>,
    /// Largest policy lag of the window's chunks.
    pub lag_max: Option<f64>,
    /// Mean return of the window's finished episodes.
    pub episode_return: Option<f64>,
    /// Mean length of the window's finished episodes.
    pub episode_length: Option<f64>,
    /// Fraction of the window's finished episodes that succeeded.
    pub success_rate: Option<f64>,
    /// Mean total loss per update.
    pub loss_total: Option<f64>,
    /// Mean value term per update.
    pub loss_value: Option<f64>,
    /// Mean policy term per update.
    pub loss_policy: Option<f64>,
    /// Mean entropy of the policy per step.
    pub entropy: Option<f64>,
    /// Mean gradient norm (before clipping) per update.
    pub grad_norm: Option<f64>,
    /// Mean learning rate per update.
    pub lr: Option<f64>,
    /// Mean truncated importance weight per update (1 without V-trace).
    pub mean_rho: Option<f64>,
    /// Chunks waiting in the learner's queue (last value set).
    pub queue_depth: u64,
    /// Actors connected (last value set).
    pub connected_actors: u64,
    /// Total stale chunks dropped.
    pub dropped_stale: u64,
    /// Total invalid chunks refused.
    pub refused_invalid: u64,
    /// Total duplicate chunks dropped.
    pub duplicates: u64,
    /// Total chunks refused because their bytes did not decode (included in `refused_invalid`).
    #[serde(default)]
    pub undecodable: u64,
    /// Learner update of the weights of the periodic evaluation that finished in this window.
    #[serde(default)]
    pub eval_update: Option<u64>,
    /// That evaluation's success rates within 1 to 5 times the minimal steps.
    #[serde(default)]
    pub eval_success_within_ms: Option<[f64; 5]>,
    /// That evaluation's SPL.
    #[serde(default)]
    pub eval_spl: Option<f64>,
    /// That evaluation's mean episode length.
    #[serde(default)]
    pub eval_average_length: Option<f64>,
    /// That evaluation's episodes.
    #[serde(default)]
    pub eval_episodes: Option<u64>,
}

impl MetricsSnapshot {
    /// Every field as (name, value), in the CSV's column order (`None` for no data).
    pub fn scalars(&self) -> Vec<(&'static str, Option<f64>)> {
        let n = |x: u64| Some(x as f64);
        vec![
            ("elapsed_secs", Some(self.elapsed_secs)),
            ("version", n(self.version)),
            ("updates", n(self.updates)),
            ("frames", n(self.frames)),
            ("episodes", n(self.episodes)),
            ("frames_per_sec", Some(self.frames_per_sec)),
            ("updates_per_sec", Some(self.updates_per_sec)),
            ("lag_min", self.lag_min),
            ("lag_mean", self.lag_mean),
            ("lag_max", self.lag_max),
            ("episode_return", self.episode_return),
            ("episode_length", self.episode_length),
            ("success_rate", self.success_rate),
            ("loss_total", self.loss_total),
            ("loss_value", self.loss_value),
            ("loss_policy", self.loss_policy),
            ("entropy", self.entropy),
            ("grad_norm", self.grad_norm),
            ("lr", self.lr),
            ("mean_rho", self.mean_rho),
            ("queue_depth", n(self.queue_depth)),
            ("connected_actors", n(self.connected_actors)),
            ("dropped_stale", n(self.dropped_stale)),
            ("refused_invalid", n(self.refused_invalid)),
            ("duplicates", n(self.duplicates)),
            ("undecodable", n(self.undecodable)),
            ("eval_update", self.eval_update.map(|x| x as f64)),
            ("eval_success_within_ms_1", self.eval_success_within_ms.map(|x| x[0])),
            ("eval_success_within_ms_2", self.eval_success_within_ms.map(|x| x[1])),
            ("eval_success_within_ms_3", self.eval_success_within_ms.map(|x| x[2])),
            ("eval_success_within_ms_4", self.eval_success_within_ms.map(|x| x[3])),
            ("eval_success_within_ms_5", self.eval_success_within_ms.map(|x| x[4])),
            ("eval_spl", self.eval_spl),
            ("eval_average_length", self.eval_average_length),
            ("eval_episodes", self.eval_episodes.map(|x| x as f64)),
        ]
    }
}

impl Metrics {
    /// An accumulator starting at time `now` (seconds).
    pub fn new(now: f64) -> Self {
        Self { start: now, last: now, window: Window::default(), queue_depth: 0, connected_actors: 0 }
    }

    /// Adds what one [`crate::Learner::apply`] did.
    pub fn record(&mut self, outcome: &ApplyOutcome) {
        let w = &mut self.window;
        for u in &outcome.updates {
            w.updates += 1;
            w.frames += u.frames as u64;
            w.lag_min = Some(w.lag_min.map_or(u.lag_min, |m| m.min(u.lag_min)));
            w.lag_max = Some(w.lag_max.map_or(u.lag_max, |m| m.max(u.lag_max)));
            w.lag_sum += u.lag_mean * u.chunks as f64;
            w.lag_chunks += u.chunks as u64;
            w.loss_total += f64::from(u.loss.total);
            w.loss_value += f64::from(u.loss.value);
            w.loss_policy += f64::from(u.loss.policy);
            w.entropy += f64::from(u.loss.entropy);
            w.entropy_steps += u.loss.steps as u64;
            w.grad_norm += u.grad_norm;
            w.lr += u.lr;
            w.mean_rho += f64::from(u.loss.mean_rho);
        }
        for e in &outcome.episodes {
            w.episodes += 1;
            w.return_sum += f64::from(e.episode_return);
            w.length_sum += f64::from(e.length);
            w.successes += u64::from(e.success);
        }
    }

    /// Adds a periodic evaluation that finished (the window's snapshot carries the latest one).
    pub fn record_eval(&mut self, point: &EvalPoint) {
        self.window.eval = Some(point.clone());
    }

    /// Sets the learner queue's current depth.
    pub fn set_queue_depth(&mut self, depth: usize) {
        self.queue_depth = depth as u64;
    }

    /// Sets the number of connected actors.
    pub fn set_connected_actors(&mut self, actors: usize) {
        self.connected_actors = actors as u64;
    }

    /// The snapshot of the window ending at `now` (with the learner's totals), and a new window.
    pub fn snapshot(&mut self, now: f64, version: u64, counters: &Counters) -> MetricsSnapshot {
        let w = std::mem::take(&mut self.window);
        let dt = now - self.last;
        self.last = now;
        let rate = |x: u64| if dt > 0.0 { x as f64 / dt } else { 0.0 };
        let per = |sum: f64, n: u64| (n > 0).then(|| sum / n as f64);
        MetricsSnapshot {
            elapsed_secs: now - self.start,
            version,
            updates: counters.updates,
            frames: counters.frames,
            episodes: counters.episodes,
            frames_per_sec: rate(w.frames),
            updates_per_sec: rate(w.updates),
            lag_min: w.lag_min.map(|x| x as f64),
            lag_mean: per(w.lag_sum, w.lag_chunks),
            lag_max: w.lag_max.map(|x| x as f64),
            episode_return: per(w.return_sum, w.episodes),
            episode_length: per(w.length_sum, w.episodes),
            success_rate: per(w.successes as f64, w.episodes),
            loss_total: per(w.loss_total, w.updates),
            loss_value: per(w.loss_value, w.updates),
            loss_policy: per(w.loss_policy, w.updates),
            entropy: per(w.entropy, w.entropy_steps),
            grad_norm: per(w.grad_norm, w.updates),
            lr: per(w.lr, w.updates),
            mean_rho: per(w.mean_rho, w.updates),
            queue_depth: self.queue_depth,
            connected_actors: self.connected_actors,
            dropped_stale: counters.dropped_stale,
            refused_invalid: counters.refused_invalid,
            duplicates: counters.duplicates,
            undecodable: counters.undecodable,
            eval_update: w.eval.as_ref().map(|e| e.update),
            eval_success_within_ms: w.eval.as_ref().map(|e| e.report.success_within_ms),
            eval_spl: w.eval.as_ref().map(|e| e.report.spl),
            eval_average_length: w.eval.as_ref().map(|e| e.report.average_length),
            eval_episodes: w.eval.as_ref().map(|e| e.report.episodes as u64),
        }
    }
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> MetricsError + '_ {
    move |source| MetricsError::Io { path: path.to_path_buf(), source }
}

fn open_append(path: &Path) -> Result<File, MetricsError> {
    OpenOptions::new().create(true).append(true).open(path).map_err(io_err(path))
}

/// Appends one JSON object per line to a file (metrics snapshots, evaluation points), flushed
/// after each.
#[derive(Debug)]
pub struct JsonlWriter {
    path: PathBuf,
    file: File,
}

impl JsonlWriter {
    /// Opens `path` for appending (created if missing).
    pub fn append(path: impl Into<PathBuf>) -> Result<Self, MetricsError> {
        let path = path.into();
        let file = open_append(&path)?;
        Ok(Self { path, file })
    }

    /// Writes one line.
    pub fn write<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), MetricsError> {
        let mut line = serde_json::to_vec(value)?;
        line.push(b'\n');
        self.file.write_all(&line).map_err(io_err(&self.path))?;
        self.file.flush().map_err(io_err(&self.path))
    }
}

/// Appends one CSV row per snapshot (columns of [`MetricsSnapshot::scalars`], empty for no data),
/// writing the header into a new file and checking it in an existing one.
#[derive(Debug)]
pub struct CsvWriter {
    path: PathBuf,
    file: File,
}

impl CsvWriter {
    /// The header line this build writes.
    pub fn header() -> String {
        let probe = Metrics::new(0.0).snapshot(0.0, 0, &Counters::default());
        probe.scalars().iter().map(|(k, _)| *k).collect::<Vec<_>>().join(",")
    }

    /// Opens `path` for appending; refuses an existing file with another header.
    pub fn append(path: impl Into<PathBuf>) -> Result<Self, MetricsError> {
        let path = path.into();
        let header = Self::header();
        let existing = match File::open(&path) {
            Ok(f) => {
                let mut first = String::new();
                BufReader::new(f).read_line(&mut first).map_err(io_err(&path))?;
                Some(first.trim_end().to_string())
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(io_err(&path)(e)),
        };
        let mut file = open_append(&path)?;
        match existing {
            Some(found) if !found.is_empty() && found != header => {
                return Err(MetricsError::CsvHeader { path, expected: header, found });
            }
            Some(found) if !found.is_empty() => {}
            _ => {
                file.write_all(format!("{header}\n").as_bytes()).map_err(io_err(&path))?;
                file.flush().map_err(io_err(&path))?;
            }
        }
        Ok(Self { path, file })
    }

    /// Writes one row.
    pub fn write(&mut self, snapshot: &MetricsSnapshot) -> Result<(), MetricsError> {
        let row: Vec<String> =
            snapshot.scalars().iter().map(|(_, v)| v.map(|x| x.to_string()).unwrap_or_default()).collect();
        self.file.write_all(format!("{}\n", row.join(",")).as_bytes()).map_err(io_err(&self.path))?;
        self.file.flush().map_err(io_err(&self.path))
    }
}

/// Writes TensorBoard event files: a `file_version` event, then one event of scalar summaries per
/// call, each a tfrecord (length, masked CRC-32C of the length, data, masked CRC-32C of the data).
#[derive(Debug)]
pub struct EventWriter {
    path: PathBuf,
    file: File,
}

impl EventWriter {
    /// Creates `dir/events.out.tfevents.{wall_time}.{host}.{pid}` (with a `.N` suffix if that
    /// exists; TensorBoard reads every file whose name contains `tfevents`) with its
    /// `brain.Event:2` header event. An existing file is never written to.
    pub fn create(dir: &Path, wall_time: f64) -> Result<Self, MetricsError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let host = std::env::var("HOSTNAME").ok().filter(|h| !h.is_empty() && !h.contains('/'));
        let name = format!(
            "events.out.tfevents.{}.{}.{}",
            wall_time.max(0.0) as u64,
            host.as_deref().unwrap_or("cogmap"),
            std::process::id()
        );
        let mut n = 0;
        let (path, file) = loop {
            let path = if n == 0 { dir.join(&name) } else { dir.join(format!("{name}.{n}")) };
            match OpenOptions::new().create_new(true).write(true).open(&path) {
                Ok(file) => break (path, file),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 1000 => n += 1,
                Err(e) => return Err(io_err(&path)(e)),
            }
        };
        let mut w = Self { path, file };
        let what = Some(tb::What::FileVersion("brain.Event:2".into()));
        w.write_record(&tb::Event { wall_time, step: 0, what }.encode_to_vec())?;
        Ok(w)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one event with a `simple_value` summary per (tag, value) at `step`.
    pub fn write_scalars(&mut self, step: i64, wall_time: f64, scalars: &[(&str, f32)]) -> Result<(), MetricsError> {
        let value = scalars
            .iter()
            .map(|&(tag, v)| tb::Value { tag: tag.to_string(), value: Some(tb::Simple::SimpleValue(v)) })
            .collect();
        let what = Some(tb::What::Summary(tb::Summary { value }));
        self.write_record(&tb::Event { wall_time, step, what }.encode_to_vec())
    }

    /// Writes a snapshot's defined scalars as `learner/<name>` at step `updates`.
    pub fn write_snapshot(&mut self, snapshot: &MetricsSnapshot, wall_time: f64) -> Result<(), MetricsError> {
        let tags: Vec<(String, f32)> =
            snapshot.scalars().into_iter().filter_map(|(k, v)| v.map(|v| (format!("learner/{k}"), v as f32))).collect();
        let refs: Vec<(&str, f32)> = tags.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        self.write_scalars(i64::try_from(snapshot.updates).unwrap_or(i64::MAX), wall_time, &refs)
    }

    fn write_record(&mut self, data: &[u8]) -> Result<(), MetricsError> {
        let len = (data.len() as u64).to_le_bytes();
        let mut rec = Vec::with_capacity(data.len() + 16);
        rec.extend_from_slice(&len);
        rec.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
        rec.extend_from_slice(data);
        rec.extend_from_slice(&masked_crc32c(data).to_le_bytes());
        self.file.write_all(&rec).map_err(io_err(&self.path))?;
        self.file.flush().map_err(io_err(&self.path))
    }
}

/// Splits tfrecord bytes into their records, checking both CRCs of each.
pub fn read_records(bytes: &[u8]) -> Result<Vec<&[u8]>, MetricsError> {
    let mut out = Vec::new();
    let mut pos = 0;
    while pos < bytes.len() {
        let err = |reason: &str| MetricsError::Record { offset: pos, reason: reason.to_string() };
        let head = bytes.get(pos..pos + 12).ok_or_else(|| err("truncated header"))?;
        let (len_bytes, len_crc) = head.split_at(8);
        if masked_crc32c(len_bytes).to_le_bytes() != len_crc {
            return Err(err("length CRC mismatch"));
        }
        let mut l = [0u8; 8];
        l.copy_from_slice(len_bytes);
        let len = usize::try_from(u64::from_le_bytes(l)).map_err(|_| err("length too large"))?;
        let start = pos + 12;
        let end = start.checked_add(len).ok_or_else(|| err("length too large"))?;
        let data = bytes.get(start..end).ok_or_else(|| err("truncated data"))?;
        let crc = bytes.get(end..end + 4).ok_or_else(|| err("truncated data CRC"))?;
        if masked_crc32c(data).to_le_bytes() != crc {
            return Err(err("data CRC mismatch"));
        }
        out.push(data);
        pos = end + 4;
    }
    Ok(out)
}

/// The messages of TensorBoard's `event.proto` and `summary.proto` that scalar events use, with
/// their field numbers (the other fields and `oneof` cases are left out).
mod tb {
    /// `tensorflow.Event`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Event {
        /// Seconds since the Unix epoch.
        #[prost(double, tag = "1")]
        pub wall_time: f64,
        /// The global step.
        #[prost(int64, tag = "2")]
        pub step: i64,
        /// What the event carries.
        #[prost(oneof = "What", tags = "3, 5")]
        pub what: Option<What>,
    }

    /// `Event.what`.
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum What {
        /// The file's first event: the format version, `brain.Event:2`.
        #[prost(string, tag = "3")]
        FileVersion(String),
        /// Summaries of values.
        #[prost(message, tag = "5")]
        Summary(Summary),
    }

    /// `tensorflow.Summary`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Summary {
        /// The values.
        #[prost(message, repeated, tag = "1")]
        pub value: Vec<Value>,
    }

    /// `tensorflow.Summary.Value`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Value {
        /// The series' name.
        #[prost(string, tag = "1")]
        pub tag: String,
        /// The value.
        #[prost(oneof = "Simple", tags = "2")]
        pub value: Option<Simple>,
    }

    /// `Summary.Value.value`, of which scalars need only one case.
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum Simple {
        /// A scalar.
        #[prost(float, tag = "2")]
        SimpleValue(f32),
    }
}

/// Seconds since the Unix epoch (for event wall times).
pub fn unix_time() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::{LossTerms, UpdateOutcome};
    use cogmap_rollout::chunk::EpisodeSummary;

    fn update(lag_min: u64, lag_max: u64, lag_mean: f64, chunks: usize, total: f32) -> UpdateOutcome {
        UpdateOutcome {
            version: 1,
            chunks,
            frames: 20 * chunks,
            loss: LossTerms { total, value: 2.0, policy: -1.0, entropy: 35.0, steps: 20 * chunks, mean_rho: 1.0 },
            grad_norm: 3.0,
            lr: 1e-3,
            lag_min,
            lag_mean,
            lag_max,
        }
    }

    fn outcome() -> ApplyOutcome {
        let ep =
            |r: f32, len: u32, success: bool| EpisodeSummary { episode_return: r, length: len, success, min_steps: 5 };
        ApplyOutcome {
            updates: vec![update(0, 2, 1.0, 2, 1.0), update(1, 5, 3.0, 2, 3.0)],
            episodes: vec![ep(1.0, 10, true), ep(0.0, 30, false), ep(2.0, 20, true), ep(1.0, 40, true)],
            ..ApplyOutcome::default()
        }
    }

    #[test]
    fn snapshot_rates_and_means_over_the_window() {
        let mut m = Metrics::new(10.0);
        m.record(&outcome());
        m.set_queue_depth(7);
        m.set_connected_actors(3);
        let counters = Counters { updates: 2, frames: 80, episodes: 4, duplicates: 1, ..Counters::default() };
        let s = m.snapshot(12.0, 2, &counters);
        assert_eq!(s.elapsed_secs, 2.0);
        assert_eq!((s.frames_per_sec, s.updates_per_sec), (40.0, 1.0));
        assert_eq!((s.lag_min, s.lag_mean, s.lag_max), (Some(0.0), Some(2.0), Some(5.0)));
        assert_eq!((s.episode_return, s.episode_length, s.success_rate), (Some(1.0), Some(25.0), Some(0.75)));
        assert_eq!((s.loss_total, s.loss_value, s.grad_norm), (Some(2.0), Some(2.0), Some(3.0)));
        assert_eq!(s.entropy, Some(70.0 / 80.0), "entropy per step");
        assert_eq!((s.queue_depth, s.connected_actors, s.duplicates), (7, 3, 1));
        // The next window is empty: rates 0, means undefined.
        let s = m.snapshot(14.0, 2, &counters);
        assert_eq!((s.frames_per_sec, s.lag_mean, s.episode_return), (0.0, None, None));
        assert_eq!(s.elapsed_secs, 4.0);
    }

    #[test]
    fn jsonl_and_csv_append_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let mut m = Metrics::new(0.0);
        m.record(&outcome());
        let s1 = m.snapshot(1.0, 2, &Counters::default());
        let s2 = m.snapshot(2.0, 2, &Counters::default());
        let jp = dir.path().join("metrics.jsonl");
        JsonlWriter::append(&jp).unwrap().write(&s1).unwrap();
        JsonlWriter::append(&jp).unwrap().write(&s2).unwrap();
        let lines: Vec<MetricsSnapshot> =
            std::fs::read_to_string(&jp).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        assert_eq!(lines, [s1.clone(), s2.clone()]);
        let cp = dir.path().join("metrics.csv");
        CsvWriter::append(&cp).unwrap().write(&s1).unwrap();
        CsvWriter::append(&cp).unwrap().write(&s2).unwrap();
        let text = std::fs::read_to_string(&cp).unwrap();
        let rows: Vec<&str> = text.lines().collect();
        assert_eq!(rows.len(), 3, "one header, two rows");
        assert_eq!(rows[0], CsvWriter::header());
        let cols: Vec<&str> = rows[0].split(',').collect();
        let r1: Vec<&str> = rows[1].split(',').collect();
        let r2: Vec<&str> = rows[2].split(',').collect();
        let at = |name: &str| cols.iter().position(|c| *c == name).unwrap();
        assert_eq!(r1[at("success_rate")], "0.75");
        assert_eq!(r1[at("frames_per_sec")], "80");
        assert_eq!(r2[at("lag_mean")], "", "no data is an empty cell");
        std::fs::write(dir.path().join("other.csv"), "a,b\n1,2\n").unwrap();
        assert!(matches!(CsvWriter::append(dir.path().join("other.csv")), Err(MetricsError::CsvHeader { .. })));
    }

    /// The first two records of the event file below, as the writer has always framed and encoded
    /// them (length, masked CRC, `Event`, masked CRC).
    const PINNED: &str = "1800000000000000a37f4b220900002040fc54d9411a0d627261696e2e4576656e743a322b353110370000\
        0000000000e7e8ca590900005040fc54d94110ac022a290a130a0c6c6561726e65722f6c6f7373150000003f0a120a0b6c6561726e65\
        722f6670731500409a444da10241";

    fn hex(bytes: &[u8]) -> String {
        bytes.iter().map(|b| format!("{b:02x}")).collect()
    }

    #[test]
    fn event_files_have_valid_crcs_and_decode() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path(), 1_700_000_000.5).unwrap();
        w.write_scalars(300, 1_700_000_001.25, &[("learner/loss", 0.5), ("learner/fps", 1234.0)]).unwrap();
        let pinned_len = std::fs::metadata(w.path()).unwrap().len() as usize;
        let mut m = Metrics::new(0.0);
        m.record(&outcome());
        let snap = m.snapshot(1.0, 2, &Counters { updates: 2, ..Counters::default() });
        w.write_snapshot(&snap, 1_700_000_002.0).unwrap();
        let path = w.path().to_path_buf();
        assert!(path.file_name().unwrap().to_str().unwrap().starts_with("events.out.tfevents.1700000000."));
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(hex(&bytes[..pinned_len]), PINNED);
        let records = read_records(&bytes).unwrap();
        assert_eq!(records.len(), 3);
        let events: Vec<tb::Event> = records.iter().map(|r| tb::Event::decode(*r).unwrap()).collect();

        assert_eq!(
            events[0],
            tb::Event {
                wall_time: 1_700_000_000.5,
                step: 0,
                what: Some(tb::What::FileVersion("brain.Event:2".into()))
            }
        );
        let scalar = |tag: &str, v: f32| tb::Value { tag: tag.into(), value: Some(tb::Simple::SimpleValue(v)) };
        assert_eq!(
            events[1],
            tb::Event {
                wall_time: 1_700_000_001.25,
                step: 300,
                what: Some(tb::What::Summary(tb::Summary {
                    value: vec![scalar("learner/loss", 0.5), scalar("learner/fps", 1234.0)]
                }))
            }
        );
        assert_eq!(events[1].encode_to_vec(), records[1], "re-encoding gives the same bytes");

        let Some(tb::What::Summary(summary)) = &events[2].what else { panic!("{:?}", events[2]) };
        let expected: Vec<tb::Value> = snap
            .scalars()
            .into_iter()
            .filter_map(|(k, v)| v.map(|v| scalar(&format!("learner/{k}"), v as f32)))
            .collect();
        assert_eq!((events[2].step, &summary.value), (2, &expected));

        // A flipped byte is caught by the CRCs.
        for at in [3, 14, bytes.len() - 2] {
            let mut bad = bytes.clone();
            bad[at] ^= 1;
            assert!(read_records(&bad).is_err(), "flip at {at}");
        }
        assert!(read_records(&bytes[..bytes.len() - 1]).is_err());
        // A second writer never clobbers the first file.
        let second = EventWriter::create(dir.path(), 1_700_000_000.5).unwrap();
        assert_ne!(second.path(), path);
        assert_eq!(std::fs::read(&path).unwrap(), bytes);
    }
}
