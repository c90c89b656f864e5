//! Periodic evaluation while training: a background thread that evaluates snapshots of the
//! learner's weights with the greedy policy on held-out houses ([`cogmap_rollout::eval::evaluate`]), so
//! that the update loop never waits for it. At most one evaluation is in flight; a snapshot
//! offered while one runs is refused (the caller skips that round).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;
use std::time::Instant;

use candle_core::Device;
use cogmap_models::nets::PolicyConfig;
use cogmap_sim::procgen::Split;
use serde::{Deserialize, Serialize};

use cogmap_rollout::eval::{EvalConfig, EvalError, EvalPolicy, EvalReport, evaluate, load_houses};

use cogmap_rollout::replica::{PolicyReplica, ReplicaError, WeightsSnapshot};

/// Which houses a periodic evaluation uses and how.
#[derive(Clone, Debug, PartialEq)]
pub struct EvaluatorConfig {
    /// The split of the houses (validation: held out from training and from the final test).
    pub split: Split,
    /// Index of the first house in the split.
    pub first_house: u64,
    /// Houses evaluated.
    pub houses: u64,
    /// How episodes run (episodes per house, step limit, seed, ...).
    pub eval: EvalConfig,
    /// The policy's shape (must match the snapshots').
    pub policy: PolicyConfig,
}

/// One periodic evaluation: where training was when its weights were taken, and its figures
/// (one line of `eval.jsonl`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalPoint {
    /// Learner updates when the weights were taken.
    pub update: u64,
    /// The weights' version.
    pub version: u64,
    /// Frames learnt from when the weights were taken.
    pub frames: u64,
    /// Seconds since the learner started, when the weights were taken.
    pub wall_secs: f64,
    /// Seconds the evaluation took.
    pub eval_secs: f64,
    /// Houses evaluated.
    pub houses: u64,
    /// The evaluation's figures (flattened into the same JSON object).
    #[serde(flatten)]
    pub report: EvalReport,
}

/// A snapshot of the weights to evaluate, with where training was.
#[derive(Clone, Debug)]
pub struct EvalJob {
    /// The weights.
    pub weights: WeightsSnapshot,
    /// Learner updates at the snapshot.
    pub update: u64,
    /// Frames learnt from at the snapshot.
    pub frames: u64,
    /// Seconds since the learner started, at the snapshot.
    pub wall_secs: f64,
}

/// Why a periodic evaluation failed.
#[derive(Debug, thiserror::Error)]
pub enum EvaluatorError {
    /// The houses could not be generated or an episode could not run.
    #[error("periodic evaluation: {0}")]
    Eval(#[from] EvalError),
    /// The weights could not be loaded into the evaluation policy.
    #[error("periodic evaluation: {0}")]
    Weights(#[from] ReplicaError),
    /// The evaluation thread could not be started.
    #[error("periodic evaluation: starting the thread: {0}")]
    Spawn(std::io::Error),
}

/// The background evaluator; dropping it lets its thread finish the evaluation in flight (if any)
/// and exit, without waiting for it.
pub struct Evaluator {
    jobs: Option<SyncSender<EvalJob>>,
    results: Receiver<Result<EvalPoint, EvaluatorError>>,
    busy: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Evaluator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Evaluator").field("busy", &self.is_busy()).finish_non_exhaustive()
    }
}

impl Evaluator {
    /// Starts the thread; it generates the houses first (busy until they are ready). If they
    /// cannot be generated, the error is its one result and it takes no jobs.
    pub fn spawn(cfg: EvaluatorConfig) -> Result<Self, EvaluatorError> {
        let (job_tx, job_rx) = sync_channel::<EvalJob>(1);
        let (res_tx, res_rx) = sync_channel(1);
        let busy = Arc::new(AtomicBool::new(true));
        let b = busy.clone();
        let thread = std::thread::Builder::new()
            .name("evaluator".into())
            .spawn(move || worker(cfg, &job_rx, &res_tx, &b))
            .map_err(EvaluatorError::Spawn)?;
        Ok(Self { jobs: Some(job_tx), results: res_rx, busy, thread: Some(thread) })
    }

    /// Whether an evaluation (or the houses' generation) is in flight, or the thread has stopped.
    pub fn is_busy(&self) -> bool {
        self.busy.load(Ordering::Acquire) || self.is_stopped()
    }

    /// Whether the thread has stopped (it could not generate the houses or build the policy);
    /// its last result may still be waiting in [`Evaluator::try_recv`].
    pub fn is_stopped(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Hands `job` to the thread if it is idle: `true` if it was taken, `false` (job dropped) if an
    /// evaluation is in flight or the thread has stopped.
    pub fn try_submit(&self, job: EvalJob) -> bool {
        if self.is_busy() {
            return false;
        }
        let Some(tx) = &self.jobs else { return false };
        self.busy.store(true, Ordering::Release);
        match tx.try_send(job) {
            Ok(()) => true,
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => false,
        }
    }

    /// The next finished evaluation, if one is ready (never blocks).
    pub fn try_recv(&self) -> Option<Result<EvalPoint, EvaluatorError>> {
        self.results.try_recv().ok()
    }

    /// Waits for the next finished evaluation (`None` once the thread has stopped and every result
    /// was taken); for tests and for a final evaluation at shutdown.
    pub fn recv(&self) -> Option<Result<EvalPoint, EvaluatorError>> {
        self.results.recv().ok()
    }
}

impl Drop for Evaluator {
    fn drop(&mut self) {
        // Closing the job channel stops the thread after its current evaluation; it is detached
        // rather than joined so that shutdown never waits for an evaluation.
        self.jobs = None;
        drop(self.thread.take());
    }
}

fn worker(
    cfg: EvaluatorConfig,
    jobs: &Receiver<EvalJob>,
    results: &SyncSender<Result<EvalPoint, EvaluatorError>>,
    busy: &AtomicBool,
) {
    let worlds = match load_houses(cfg.split, cfg.first_house, cfg.houses) {
        Ok(w) => w,
        Err(e) => {
            let _ = results.send(Err(e.into()));
            return;
        }
    };
    let mut replica = match PolicyReplica::new(&cfg.policy, 0, &Device::Cpu) {
        Ok(r) => r,
        Err(e) => {
            let _ = results.send(Err(e.into()));
            return;
        }
    };
    tracing::debug!(houses = worlds.len(), split = ?cfg.split, "evaluator ready");
    busy.store(false, Ordering::Release);
    while let Ok(job) = jobs.recv() {
        let start = Instant::now();
        let result = (|| -> Result<EvalPoint, EvaluatorError> {
            replica.update(&job.weights)?;
            let (r, _) = evaluate(&EvalPolicy::Greedy(replica.model()), &cfg.policy, &worlds, &cfg.eval)?;
            Ok(EvalPoint {
                update: job.update,
                version: job.weights.version,
                frames: job.frames,
                wall_secs: job.wall_secs,
                eval_secs: start.elapsed().as_secs_f64(),
                houses: worlds.len() as u64,
                report: r,
            })
        })();
        let sent = results.send(result);
        busy.store(false, Ordering::Release);
        if sent.is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::Learner;
    use crate::learner::tests::{chunk, tiny_config};

    fn config(houses: u64) -> EvaluatorConfig {
        EvaluatorConfig {
            split: Split::Val,
            first_house: 0,
            houses,
            eval: EvalConfig { episodes_per_house: 2, max_steps: 30, seed: 5, ..EvalConfig::default() },
            policy: tiny_config().policy,
        }
    }

    fn job(l: &Learner) -> EvalJob {
        let c = l.counters();
        EvalJob { weights: l.weights().unwrap(), update: c.updates, frames: c.frames, wall_secs: 1.5 }
    }

    #[test]
    fn evaluates_snapshots_one_at_a_time_like_a_direct_evaluation() {
        let mut l = Learner::new(tiny_config()).unwrap();
        l.apply(vec![chunk(&l, 0, 1)]).unwrap();
        let ev = Evaluator::spawn(config(1)).unwrap();
        // Busy while generating the houses: wait until the first job is taken (no timing: the
        // loop ends as soon as the thread is ready; it always becomes ready).
        while !ev.try_submit(job(&l)) {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert!(!ev.try_submit(job(&l)), "a second job is refused while the first is in flight");
        let p = ev.recv().unwrap().unwrap();
        assert_eq!((p.update, p.version, p.frames, p.wall_secs), (1, 1, 8, 1.5));
        assert_eq!((p.houses, p.report.episodes), (1, 2));
        assert!(p.report.success_within_ms.windows(2).all(|w| w[0] <= w[1]));
        // The same figures as evaluating the learner's model directly.
        let worlds = load_houses(Split::Val, 0, 1).unwrap();
        let cfg = config(1);
        let (direct, _) = evaluate(&EvalPolicy::Greedy(l.model()), &cfg.policy, &worlds, &cfg.eval).unwrap();
        assert_eq!(
            (p.report.spl, p.report.success_within_ms, p.report.average_length),
            (direct.spl, direct.success_within_ms, direct.average_length)
        );
        // Idle again after its result: the next job is taken.
        while !ev.try_submit(job(&l)) {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert!(ev.recv().unwrap().is_ok());
        assert!(ev.try_recv().is_none());
    }

    #[test]
    fn weights_of_another_shape_are_an_error_not_a_crash() {
        let mut other = tiny_config();
        other.policy.hidden *= 2;
        let l = Learner::new(other).unwrap();
        let ev = Evaluator::spawn(config(1)).unwrap();
        while !ev.try_submit(job(&l)) {
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        assert!(matches!(ev.recv(), Some(Err(EvaluatorError::Weights(_)))));
    }
}
