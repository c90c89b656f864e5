//! Learner checkpoints in a directory: the policy's weights, RMSProp's state, the counters, the
//! version, the RNG state, the deduplication memory and the configuration, in one safetensors file
//! per checkpoint (via [`cogmap_models::checkpoint`], written to a temporary file and renamed).
//!
//! Files are named `learner-{seq:012}-u{updates:012}.safetensors`, where `seq` is one more than
//! the largest sequence of any checkpoint file already in the directory, loadable or not: a new
//! checkpoint always sorts after every existing one and never replaces one, so a corrupt file is
//! never overwritten. [`CheckpointDir::resume`] loads the newest file that loads and reports each
//! newer one it had to skip; pruning keeps the newest `keep` files and never deletes a file that
//! does not load (it warns instead). Saving every T seconds and at shutdown is the caller's job.

use std::path::{Path, PathBuf};

use cogmap_models::checkpoint::{self as ckpt, CheckpointError, Meta, SaveOptions};
use cogmap_models::nets::{Network, Policy, PolicyConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::learner::{Counters, DedupState, Learner, LearnerConfig, LearnerError};

const PREFIX: &str = "learner-";
const SUFFIX: &str = ".safetensors";

/// Why checkpoints could not be listed, written or read.
#[derive(Debug, thiserror::Error)]
pub enum LearnerCheckpointError {
    /// The directory could not be created or listed, or a file could not be removed.
    #[error("checkpoint directory {path}: {source}")]
    Io {
        /// The directory or file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The checkpoint file could not be written or was refused.
    #[error(transparent)]
    Checkpoint(#[from] Box<CheckpointError>),
    /// The learner's state could not be encoded, or a file's learner state is malformed.
    #[error("learner state in {origin}: {reason}")]
    State {
        /// The file.
        origin: String,
        /// What is wrong.
        reason: String,
    },
    /// The learner could not be rebuilt from the stored configuration.
    #[error(transparent)]
    Learner(#[from] LearnerError),
}

impl From<CheckpointError> for LearnerCheckpointError {
    fn from(e: CheckpointError) -> Self {
        Self::Checkpoint(Box::new(e))
    }
}

/// The learner state stored in a checkpoint's `extra` metadata.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct LearnerState {
    config: LearnerConfig,
    version: u64,
    rng: RngState,
    dedup: DedupState,
}

/// A ChaCha8 stream position (u128 as a decimal string, since JSON numbers stop at u64).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct RngState {
    seed: [u8; 32],
    stream: u64,
    word_pos: String,
}

impl RngState {
    fn of(rng: &ChaCha8Rng) -> Self {
        Self { seed: rng.get_seed(), stream: rng.get_stream(), word_pos: rng.get_word_pos().to_string() }
    }

    fn restore(&self) -> Result<ChaCha8Rng, String> {
        let pos: u128 = self.word_pos.parse().map_err(|e| format!("rng word position: {e}"))?;
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(pos);
        Ok(rng)
    }
}

/// A checkpoint file in the directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CheckpointFile {
    /// Its sequence (its position in the directory's order).
    pub seq: u64,
    /// The learner's update count when it was written.
    pub updates: u64,
    /// The file.
    pub path: PathBuf,
}

/// A checkpoint [`CheckpointDir::resume`] could not load.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedCheckpoint {
    /// The file.
    pub path: PathBuf,
    /// Why it did not load.
    pub reason: String,
}

/// The result of [`CheckpointDir::resume`].
pub struct Resumed {
    /// The restored learner, or `None` if no checkpoint loaded.
    pub learner: Option<Learner>,
    /// The file it came from.
    pub path: Option<PathBuf>,
    /// The newer files that were skipped, newest first.
    pub skipped: Vec<SkippedCheckpoint>,
}

/// A directory of learner checkpoints keeping the newest `keep`.
#[derive(Debug, Clone)]
pub struct CheckpointDir {
    dir: PathBuf,
    keep: usize,
}

impl CheckpointDir {
    /// The directory `dir` (created if missing), keeping at least 1 and at most `keep` files.
    pub fn new(dir: impl Into<PathBuf>, keep: usize) -> Result<Self, LearnerCheckpointError> {
        let dir = dir.into();
        std::fs::create_dir_all(&dir).map_err(|source| LearnerCheckpointError::Io { path: dir.clone(), source })?;
        Ok(Self { dir, keep: keep.max(1) })
    }

    /// The directory.
    pub fn path(&self) -> &Path {
        &self.dir
    }

    /// The checkpoint files (by name; loadable or not), oldest first.
    pub fn list(&self) -> Result<Vec<CheckpointFile>, LearnerCheckpointError> {
        let io = |source| LearnerCheckpointError::Io { path: self.dir.clone(), source };
        let mut out = Vec::new();
        for entry in std::fs::read_dir(&self.dir).map_err(io)? {
            let entry = entry.map_err(io)?;
            let name = entry.file_name();
            let Some(name) = name.to_str() else { continue };
            if let Some((seq, updates)) = parse_name(name) {
                out.push(CheckpointFile { seq, updates, path: entry.path() });
            }
        }
        out.sort_by_key(|f| (f.seq, f.updates));
        Ok(out)
    }

    /// Writes a checkpoint of `learner` atomically under a name that sorts after every existing
    /// one, then prunes to the newest `keep` (never deleting a file that does not load).
    pub fn save(&self, learner: &Learner) -> Result<PathBuf, LearnerCheckpointError> {
        let existing = self.list()?;
        let seq = existing.last().map_or(0, |f| f.seq + 1);
        let (version, counters, rng, dedup) = learner.state_parts();
        let state = LearnerState { config: learner.config().clone(), version, rng: RngState::of(rng), dedup };
        let path = self.dir.join(format!("{PREFIX}{seq:012}-u{:012}{SUFFIX}", counters.updates));
        let extra = serde_json::to_value(&state)
            .map_err(|e| LearnerCheckpointError::State { origin: path.display().to_string(), reason: e.to_string() })?;
        let options = SaveOptions { optimizer: Some(learner.optimizer()), counters: counters.to_map(), extra };
        learner.model().save_with(&path, &options).map_err(LearnerError::from)?;
        tracing::info!(path = %path.display(), updates = counters.updates, "wrote a learner checkpoint");
        self.prune()?;
        Ok(path)
    }

    fn prune(&self) -> Result<(), LearnerCheckpointError> {
        let files = self.list()?;
        let excess = files.len().saturating_sub(self.keep);
        for f in &files[..excess] {
            match ckpt::read_meta(&f.path) {
                Ok(_) => {
                    std::fs::remove_file(&f.path)
                        .map_err(|source| LearnerCheckpointError::Io { path: f.path.clone(), source })?;
                    tracing::debug!(path = %f.path.display(), "pruned an old checkpoint");
                }
                Err(e) => tracing::warn!(path = %f.path.display(), "kept an old checkpoint that does not load: {e}"),
            }
        }
        Ok(())
    }

    /// Loads the newest checkpoint that loads; every newer one that does not is skipped, reported
    /// in the result and with `tracing::warn!`, and left in place.
    pub fn resume(&self) -> Result<Resumed, LearnerCheckpointError> {
        let mut skipped = Vec::new();
        for f in self.list()?.into_iter().rev() {
            match load(&f.path) {
                Ok(learner) => {
                    tracing::info!(path = %f.path.display(), updates = learner.counters().updates, "resumed the learner");
                    return Ok(Resumed { learner: Some(learner), path: Some(f.path), skipped });
                }
                Err(e) => {
                    tracing::warn!(path = %f.path.display(), "skipped a checkpoint that does not load: {e}");
                    skipped.push(SkippedCheckpoint { path: f.path, reason: e.to_string() });
                }
            }
        }
        Ok(Resumed { learner: None, path: None, skipped })
    }
}

/// `learner-{seq}-u{updates}.safetensors` to (seq, updates).
fn parse_name(name: &str) -> Option<(u64, u64)> {
    let rest = name.strip_prefix(PREFIX)?.strip_suffix(SUFFIX)?;
    let (seq, updates) = rest.split_once("-u")?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if !digits(seq) || !digits(updates) {
        return None;
    }
    Some((seq.parse().ok()?, updates.parse().ok()?))
}

/// Rebuilds a learner from one checkpoint file: configuration, weights, optimizer state, counters,
/// version, RNG and deduplication memory, all checked before the learner is returned.
pub fn load(path: &Path) -> Result<Learner, LearnerCheckpointError> {
    let origin = path.display().to_string();
    let meta: Meta = ckpt::read_meta(path)?;
    let state: LearnerState = serde_json::from_value(meta.extra.clone())
        .map_err(|e| LearnerCheckpointError::State { origin: origin.clone(), reason: e.to_string() })?;
    let rng = state.rng.restore().map_err(|reason| LearnerCheckpointError::State { origin: origin.clone(), reason })?;
    let mut learner = Learner::new(state.config)?;
    let config = learner.model().config_json().map_err(LearnerError::from)?;
    let config = cogmap_models::nets::expected_config::<PolicyConfig>(&config, &meta.config);
    let varmap = learner.model().varmap().clone();
    ckpt::load_into_with_optimizer(path, Policy::KIND, &config, &varmap, learner.optimizer_mut())?;
    learner.restore_parts(state.version, Counters::from_map(&meta.counters), rng, state.dedup);
    Ok(learner)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::tests::{chunk, optimizer_bits, tiny_config, weight_bits};
    use rand::Rng;

    fn trained(updates: u64) -> Learner {
        let mut l = Learner::new(tiny_config()).unwrap();
        for seq in 0..updates {
            let c = chunk(&l, seq, seq + 1);
            l.apply(vec![c]).unwrap();
        }
        // Some bookkeeping that must come back too.
        let dup = chunk(&l, 0, 1);
        l.apply(vec![dup]).unwrap();
        let _: u64 = l.rng().random();
        l
    }

    #[test]
    fn resume_restores_everything_bit_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let cd = CheckpointDir::new(dir.path().join("ckpt"), 3).unwrap();
        let mut a = trained(3);
        let path = cd.save(&a).unwrap();
        assert!(path.file_name().unwrap().to_str().unwrap().starts_with("learner-000000000000-u000000000003"));
        let r = cd.resume().unwrap();
        assert!(r.skipped.is_empty());
        assert_eq!(r.path.as_deref(), Some(path.as_path()));
        let mut b = r.learner.unwrap();
        assert_eq!(b.counters(), a.counters());
        assert_eq!(b.counters().duplicates, 1);
        assert_eq!(b.version(), a.version());
        assert_eq!(b.config(), a.config());
        assert_eq!(weight_bits(b.model()), weight_bits(a.model()));
        assert_eq!(optimizer_bits(b.optimizer()), optimizer_bits(a.optimizer()));
        assert_eq!(a.rng().random::<u64>(), b.rng().random::<u64>(), "RNG continues where it stopped");
        // The deduplication memory came back: the old chunk is still a duplicate after resume.
        let dup = chunk(&b, 1, 2);
        assert_eq!(b.apply(vec![dup]).unwrap().duplicates, 1);
        // And both continue identically.
        let c = chunk(&a, 50, 5);
        a.apply(vec![c.clone()]).unwrap();
        b.apply(vec![c]).unwrap();
        assert_eq!(weight_bits(b.model()), weight_bits(a.model()));
        assert_eq!(optimizer_bits(b.optimizer()), optimizer_bits(a.optimizer()));
    }

    #[test]
    fn a_corrupt_newest_checkpoint_is_skipped_reported_and_kept() {
        let dir = tempfile::tempdir().unwrap();
        let cd = CheckpointDir::new(dir.path(), 5).unwrap();
        let a = trained(1);
        let first = cd.save(&a).unwrap();
        let b = trained(2);
        let second = cd.save(&b).unwrap();
        let mut bytes = std::fs::read(&second).unwrap();
        let n = bytes.len();
        bytes[n - 10] ^= 0x55;
        std::fs::write(&second, &bytes).unwrap();
        let r = cd.resume().unwrap();
        assert_eq!(r.path.as_deref(), Some(first.as_path()));
        assert_eq!(r.skipped.len(), 1);
        assert_eq!(r.skipped[0].path, second);
        assert!(r.skipped[0].reason.contains("corrupt"), "{}", r.skipped[0].reason);
        let l = r.learner.unwrap();
        assert_eq!(l.counters(), a.counters());
        assert_eq!(weight_bits(l.model()), weight_bits(a.model()));
        // Saving again (the resumed learner has fewer updates than the corrupt file) neither
        // overwrites nor deletes the corrupt file: the new one sorts after it.
        let third = cd.save(&l).unwrap();
        assert_ne!(third, second);
        assert_eq!(std::fs::read(&second).unwrap(), bytes);
        let files = cd.list().unwrap();
        assert_eq!(files.iter().map(|f| f.seq).collect::<Vec<_>>(), [0, 1, 2]);
        assert_eq!(files[2].updates, 1);
        assert_eq!(cd.resume().unwrap().path.as_deref(), Some(third.as_path()));
        // A truncated file and garbage named like a checkpoint are skipped too.
        std::fs::write(dir.path().join("learner-000000000009-u000000000000.safetensors"), b"garbage").unwrap();
        let r = cd.resume().unwrap();
        assert_eq!((r.skipped.len(), r.path.as_deref()), (1, Some(third.as_path())));
    }

    #[test]
    fn keeps_the_newest_n_and_never_prunes_a_corrupt_file() {
        let dir = tempfile::tempdir().unwrap();
        let cd = CheckpointDir::new(dir.path(), 2).unwrap();
        let l = trained(1);
        let p0 = cd.save(&l).unwrap();
        std::fs::write(&p0, b"not a checkpoint").unwrap();
        for _ in 0..3 {
            cd.save(&l).unwrap();
        }
        let seqs: Vec<u64> = cd.list().unwrap().iter().map(|f| f.seq).collect();
        assert_eq!(seqs, [0, 2, 3], "the corrupt file 0 stays, the good 1 was pruned");
        assert!(p0.exists());
        // Unrelated files are left alone and not listed.
        std::fs::write(dir.path().join("notes.txt"), b"x").unwrap();
        std::fs::write(dir.path().join("learner-12-u.safetensors"), b"x").unwrap();
        assert_eq!(cd.list().unwrap().len(), 3);
    }

    #[test]
    fn an_empty_directory_resumes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let r = CheckpointDir::new(dir.path(), 2).unwrap().resume().unwrap();
        assert!(r.learner.is_none() && r.skipped.is_empty() && r.path.is_none());
    }

    #[test]
    fn names_parse_strictly() {
        assert_eq!(parse_name("learner-000000000007-u000000000042.safetensors"), Some((7, 42)));
        assert_eq!(parse_name("learner-7-u42.safetensors"), Some((7, 42)));
        assert_eq!(parse_name(".learner-000000000007-u000000000042.safetensors.1.0.tmp"), None);
        assert_eq!(parse_name("learner--u1.safetensors"), None);
        assert_eq!(parse_name("learner-1-u+2.safetensors"), None);
    }
}
