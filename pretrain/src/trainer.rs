//! The generic supervised training loop: Adam with a warm-up + cosine learning-rate schedule,
//! global-norm gradient clipping, periodic validation, and checkpoints that hold the weights, the
//! optimizer state, the step and the history, so that a re-run with the same output directory
//! resumes where the last checkpoint left off.
//!
//! The data order is a pure function of (seed, step): step `s` takes positions `s * B .. (s + 1) * B`
//! of an endless sequence of per-epoch permutations (epoch `e` shuffled by a ChaCha8 stream seeded
//! from (seed, e)), and each entry's mirror coin comes from (seed, step). A resumed run therefore
//! sees exactly the batches an uninterrupted one would, with no random-number state to store.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Tensor;
use cogmap_models::checkpoint::{self, SaveOptions};
use cogmap_models::nets::{Model, Network};
use cogmap_models::optim::{Adam, AdamConfig, LrSchedule, Optimizer, clip_grad_norm};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{PretrainError, Result};
use crate::progress::Progress;

/// Validation metrics by name.
pub type Metrics = BTreeMap<String, f64>;

/// What the generic loop needs from one network's task.
pub trait Task {
    /// The network trained.
    type Net: Network;
    /// Training samples available.
    fn len(&self) -> usize;
    /// Whether there are no training samples.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The mean loss of the samples `idx` (mirrored where `mirror` says), differentiable.
    fn loss(&self, net: &Self::Net, idx: &[usize], mirror: &[bool]) -> Result<Tensor>;
    /// Metrics on held-out data (inference mode).
    fn validate(&self, net: &Self::Net) -> Result<Metrics>;
    /// The metric drawn on the learning curve (a key of [`Task::validate`]'s result).
    fn primary_metric(&self) -> &'static str;
}

/// Hyper-parameters of a training run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Optimizer steps in all.
    pub steps: u64,
    /// Samples per step.
    pub batch: usize,
    /// Peak learning rate (after warm-up).
    pub lr: f64,
    /// Final learning rate of the cosine decay, as a fraction of `lr`.
    pub min_lr_frac: f64,
    /// Warm-up steps.
    pub warmup: u64,
    /// Decoupled (AdamW) weight decay.
    pub weight_decay: f64,
    /// Global gradient-norm clip.
    pub clip: f64,
    /// Seed of the data order and the augmentation (the weights use `seed` too).
    pub seed: u64,
    /// Validate every this many steps (and at the end).
    pub eval_every: u64,
    /// Checkpoint every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// Mirror half of the samples left-right (a symmetry of every task).
    pub mirror: bool,
    /// Segmenter only: weight each class's pixels by (median class frequency / its frequency) to
    /// this power (0 = the plain cross-entropy of eq. 3.2; 0.5 = a softened median-frequency
    /// balance, which favours mean IoU over pixel accuracy).
    #[serde(default)]
    pub class_balance: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            steps: 2000,
            batch: 32,
            lr: 2e-3,
            min_lr_frac: 0.05,
            warmup: 100,
            weight_decay: 1e-4,
            clip: 5.0,
            seed: 0,
            eval_every: 250,
            checkpoint_every: 250,
            mirror: true,
            class_balance: 0.0,
        }
    }
}

impl TrainConfig {
    /// Refuses values the loop cannot run with.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(PretrainError::Config(m.to_string()));
        if self.batch == 0 {
            return bad("--batch must be at least 1");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("--lr must be a positive number");
        }
        if !(0.0..=1.0).contains(&self.min_lr_frac) {
            return bad("min_lr_frac must be in [0, 1]");
        }
        if !(self.clip.is_finite() && self.clip > 0.0) {
            return bad("the gradient clip must be positive");
        }
        if !(0.0..=2.0).contains(&self.class_balance) {
            return bad("class_balance must be in [0, 2]");
        }
        if self.eval_every == 0 || self.checkpoint_every == 0 {
            return bad("--eval-every and --checkpoint-every must be at least 1");
        }
        Ok(())
    }

    /// The learning-rate schedule: linear warm-up to `lr`, cosine decay to `lr * min_lr_frac`.
    pub fn schedule(&self) -> LrSchedule {
        let warmup = self.warmup.min(self.steps / 4);
        if self.steps <= warmup + 1 {
            return LrSchedule::Constant { lr: self.lr };
        }
        LrSchedule::WarmupCosine { peak: self.lr, min: self.lr * self.min_lr_frac, warmup, total: self.steps }
    }

    fn adam(&self) -> AdamConfig {
        AdamConfig { lr: self.lr, weight_decay: self.weight_decay, ..AdamConfig::default() }
    }
}

/// One validation point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValPoint {
    /// Steps done when it was measured.
    pub step: u64,
    /// The metrics.
    pub metrics: Metrics,
}

/// What a run has recorded: the loss of every step and the validation points.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct History {
    /// Training loss of step `i` at index `i`.
    pub loss: Vec<f32>,
    /// Validation points in step order.
    pub val: Vec<ValPoint>,
}

impl History {
    /// The last validation point, if any.
    pub fn last_val(&self) -> Option<&ValPoint> {
        self.val.last()
    }
}

/// Where pre-training's stream numbers start among a seed's SplitMix64 streams: stream `s` here is
/// `seed::stream(seed, s + STREAM_BASE)`, i.e. `mix64(seed ^ (s * GOLDEN_GAMMA + 0x632b_e59b_d9b4_e019))`,
/// which keeps every pre-training seed (and so the losses on fixed seeds) as it was.
const STREAM_BASE: u64 = 0x9887_59b3_3723_a0f4;

/// Mixes a seed with a stream number, for independent seeded streams.
pub fn mix(seed: u64, stream: u64) -> u64 {
    cogmap_sim::seed::stream(seed, stream.wrapping_add(STREAM_BASE))
}

/// The endless, seeded order of training samples (see the module docs).
struct Order {
    n: usize,
    seed: u64,
    epoch: Option<u64>,
    perm: Vec<usize>,
}

impl Order {
    fn new(n: usize, seed: u64) -> Self {
        Self { n, seed, epoch: None, perm: Vec::new() }
    }

    fn at(&mut self, position: u64) -> usize {
        let n = self.n as u64;
        let epoch = position / n;
        if self.epoch != Some(epoch) {
            let mut perm: Vec<usize> = (0..self.n).collect();
            perm.shuffle(&mut ChaCha8Rng::seed_from_u64(mix(self.seed, epoch.wrapping_add(1 << 32))));
            self.perm = perm;
            self.epoch = Some(epoch);
        }
        self.perm[(position % n) as usize]
    }

    fn batch(&mut self, step: u64, b: usize, mirror: bool) -> (Vec<usize>, Vec<bool>) {
        let idx = (0..b as u64).map(|k| self.at(step * b as u64 + k)).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(mix(self.seed, step.wrapping_add(1 << 48)));
        let flips = (0..b).map(|_| mirror && rng.random::<bool>()).collect();
        (idx, flips)
    }
}

/// The step counter name in checkpoints.
const STEP: &str = "step";

/// Extra knobs of [`train`] that the command line does not expose.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// Stop (after writing a checkpoint) once this many steps are done, as an interruption would.
    pub stop_at: Option<u64>,
}

/// The outcome of [`train`].
#[derive(Clone, Debug)]
pub struct Trained {
    /// The history (including the steps of earlier runs that this one resumed).
    pub history: History,
    /// The step the run resumed from (0 for a fresh run).
    pub resumed_from: u64,
    /// Steps done when it returned.
    pub step: u64,
}

/// Trains `model` on `task`, resuming from `checkpoint` if it exists (refusing one of another
/// network or configuration before anything is written), validating every `eval_every` steps and
/// at the end, and checkpointing every `checkpoint_every` steps and at the end.
pub fn train<T: Task>(
    task: &T,
    model: &Model<T::Net>,
    cfg: &TrainConfig,
    checkpoint_path: &Path,
    options: &TrainOptions,
    progress: &mut dyn Progress,
) -> Result<Trained> {
    cfg.validate()?;
    if task.is_empty() {
        return Err(PretrainError::Mismatch("the training set has no samples".into()));
    }
    let mut adam = Adam::from_varmap(model.varmap(), cfg.adam())?;
    let (mut step, mut history) = (0u64, History::default());
    if checkpoint_path.exists() {
        let meta = checkpoint::load_into_with_optimizer(
            checkpoint_path,
            T::Net::KIND,
            &model.config_json()?,
            model.varmap(),
            &mut adam,
        )?;
        step = meta.counters.get(STEP).copied().unwrap_or(0);
        history = serde_json::from_value(meta.extra.get("history").cloned().unwrap_or_default()).map_err(|e| {
            PretrainError::Resume(format!("{}: unreadable training history: {e}", checkpoint_path.display()))
        })?;
        history.loss.truncate(step as usize);
        history.val.retain(|v| v.step <= step);
        tracing::info!(step, "resuming from {}", checkpoint_path.display());
    }
    let resumed_from = step;
    let end = options.stop_at.map_or(cfg.steps, |s| s.min(cfg.steps));
    let schedule = cfg.schedule();
    let vars = adam.vars();
    let mut order = Order::new(task.len(), cfg.seed);
    let save = |history: &History, adam: &Adam, step: u64| -> Result<()> {
        let extra = serde_json::json!({ "history": history, "train": cfg });
        let counters = BTreeMap::from([(STEP.to_string(), step)]);
        model.save_with(checkpoint_path, &SaveOptions { optimizer: Some(adam), counters, extra })?;
        Ok(())
    };
    progress.begin("train", cfg.steps, step);
    let mut recent = std::collections::VecDeque::new();
    while step < end {
        adam.set_learning_rate(schedule.lr_at(step));
        let (idx, flips) = order.batch(step, cfg.batch, cfg.mirror);
        let loss = task.loss(&model.net, &idx, &flips)?;
        let value = loss.to_scalar::<f32>()?;
        if !value.is_finite() {
            return Err(PretrainError::Diverged { step, loss: value });
        }
        let mut grads = loss.backward()?;
        clip_grad_norm(&mut grads, &vars, cfg.clip)?;
        adam.step(&grads)?;
        history.loss.push(value);
        step += 1;
        recent.push_back(value);
        if recent.len() > 50 {
            recent.pop_front();
        }
        let mean = recent.iter().sum::<f32>() / recent.len() as f32;
        let last = history.last_val().map(|v| (v.step, v.metrics.get(task.primary_metric()).copied()));
        let msg = match last {
            Some((_, Some(m))) => format!("loss {mean:.4}  val {} {m:.4}", task.primary_metric()),
            _ => format!("loss {mean:.4}"),
        };
        progress.advance(step, &msg);
        if step.is_multiple_of(cfg.eval_every) || step == cfg.steps {
            let metrics = task.validate(&model.net)?;
            tracing::info!(step, loss = mean, ?metrics, "validation");
            history.val.push(ValPoint { step, metrics });
        }
        if step.is_multiple_of(cfg.checkpoint_every) || step == end {
            save(&history, &adam, step)?;
        }
    }
    if step >= cfg.steps && history.last_val().is_none_or(|v| v.step != step) {
        let metrics = task.validate(&model.net)?;
        history.val.push(ValPoint { step, metrics });
        save(&history, &adam, step)?;
    }
    progress.end();
    Ok(Trained { history, resumed_from, step })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The seeds the pre-training streams had before they went through `cogmap_sim::seed`.
    #[test]
    fn mix_keeps_its_seeds() {
        assert_eq!(
            [mix(0, 0), mix(0, 1), mix(0, 23)],
            [0x6db6_ca64_564d_aeaa, 0x5cc6_0547_7769_02ba, 0xd16e_b7f9_b150_b3c8]
        );
        assert_eq!(mix(12345, 1 << 48), 0x3091_ea75_d436_317b);
    }

    #[test]
    fn order_is_a_pure_function_of_the_step_and_covers_each_epoch() {
        let mut a = Order::new(10, 3);
        let first: Vec<(Vec<usize>, Vec<bool>)> = (0..7).map(|s| a.batch(s, 4, true)).collect();
        let mut b = Order::new(10, 3);
        assert_eq!(b.batch(5, 4, true), first[5]);
        assert_eq!(b.batch(2, 4, true), first[2]);
        let mut seen: Vec<usize> = (0..10).map(|p| a.at(p)).collect();
        seen.sort_unstable();
        assert_eq!(seen, (0..10).collect::<Vec<_>>());
        let epoch1: Vec<usize> = (10..20).map(|p| a.at(p)).collect();
        let epoch0: Vec<usize> = (0..10).map(|p| a.at(p)).collect();
        assert_ne!(epoch0, epoch1, "epochs are shuffled differently");
        assert!(first.iter().flat_map(|b| b.1.iter()).any(|&f| f));
        assert!(first.iter().flat_map(|b| b.1.iter()).any(|&f| !f));
        assert!(Order::new(10, 3).batch(0, 4, false).1.iter().all(|&f| !f));
    }

    #[test]
    fn schedule_warms_up_and_decays() {
        let cfg = TrainConfig { steps: 1000, warmup: 100, lr: 1e-3, min_lr_frac: 0.1, ..TrainConfig::default() };
        let s = cfg.schedule();
        assert!(s.lr_at(0) < 1e-4);
        assert!((s.lr_at(100) - 1e-3).abs() < 1e-9);
        assert!((s.lr_at(1000) - 1e-4).abs() < 1e-9);
        let tiny = TrainConfig { steps: 1, ..cfg };
        assert_eq!(tiny.schedule(), LrSchedule::Constant { lr: 1e-3 });
    }
}
