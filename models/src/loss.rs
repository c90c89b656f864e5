//! The losses of the thesis and their metrics: per-cell / per-pixel softmax cross-entropy (eqs. 3.1
//! and 3.2) with mean IoU and pixel accuracy, the planner's action cross-entropy, and the A3C loss
//! (eqs. 3.3 to 3.10) over a batch of trajectory chunks with n-step returns.

use candle_core::{D, DType, Result, Tensor, bail};
use candle_nn::ops::log_softmax;
use serde::{Deserialize, Serialize};

/// Mean softmax cross-entropy of `logits` (N, K, H, W) against class indices `labels` (N, H, W) of
/// dtype u32 (eqs. 3.1 and 3.2, averaged over the counted cells rather than summed, so that the
/// learning rate does not depend on the map size). Cells labelled `ignore` (if given) do not count;
/// if no cell counts the loss is 0.
pub fn pixel_cross_entropy(logits: &Tensor, labels: &Tensor, ignore: Option<u32>) -> Result<Tensor> {
    let (n, k, h, w) = logits.dims4()?;
    if labels.dims() != [n, h, w] {
        bail!("pixel_cross_entropy: labels {:?} for logits {:?}", labels.dims(), logits.dims());
    }
    let flat = logits.permute((0, 2, 3, 1))?.reshape((n * h * w, k))?;
    class_cross_entropy_masked(&flat, &labels.flatten_all()?, ignore)
}

/// Mean softmax cross-entropy of `logits` (N, K) against class indices `labels` (N) of dtype u32
/// (the planner's loss over the oracle's actions).
pub fn class_cross_entropy(logits: &Tensor, labels: &Tensor) -> Result<Tensor> {
    class_cross_entropy_masked(logits, labels, None)
}

/// Mean negative log-probability of the set of correct classes: `-log sum_{a in S} p(a)` per row,
/// where `correct` (N, K) marks S with 1 (any other value: not in S). When several actions are
/// optimal (the oracle's ties), this asks only that the policy put its mass on them, not on the one
/// the dataset happened to label. Refuses a row with no correct class.
pub fn set_cross_entropy(logits: &Tensor, correct: &Tensor) -> Result<Tensor> {
    let (n, k) = logits.dims2()?;
    if correct.dims() != [n, k] {
        bail!("set_cross_entropy: sets {:?} for logits {:?}", correct.dims(), logits.dims());
    }
    let mask = correct.to_dtype(DType::F32)?.eq(1f64)?;
    if mask.to_dtype(DType::U32)?.sum(1)?.to_vec1::<u32>()?.contains(&0) {
        bail!("set_cross_entropy: a row has no correct class");
    }
    let logp = log_softmax(logits, D::Minus1)?;
    let floor = logp.ones_like()?.affine(0.0, -1e4)?;
    let x = mask.where_cond(&logp, &floor)?;
    let m = x.max_keepdim(1)?.detach();
    let lse = (x.broadcast_sub(&m)?.exp()?.sum_keepdim(1)?.log()? + m)?;
    lse.neg()?.mean_all()
}

fn class_cross_entropy_masked(logits: &Tensor, labels: &Tensor, ignore: Option<u32>) -> Result<Tensor> {
    let (n, k) = logits.dims2()?;
    if labels.dims() != [n] {
        bail!("cross_entropy: labels {:?} for logits {:?}", labels.dims(), logits.dims());
    }
    let labels = labels.to_dtype(DType::U32)?;
    let host = labels.to_vec1::<u32>()?;
    if let Some(bad) = host.iter().find(|&&l| Some(l) != ignore && l as usize >= k) {
        bail!("cross_entropy: label {bad} out of range for {k} classes");
    }
    let logp = log_softmax(logits, D::Minus1)?;
    match ignore {
        None => logp.gather(&labels.unsqueeze(1)?, 1)?.neg()?.mean_all(),
        Some(ig) => {
            let keep: Vec<f32> = host.iter().map(|&l| f32::from(l != ig)).collect();
            let count: f32 = keep.iter().sum();
            let safe: Vec<u32> = host.iter().map(|&l| if l == ig { 0 } else { l }).collect();
            let safe = Tensor::from_vec(safe, (n, 1), logits.device())?;
            let keep = Tensor::from_vec(keep, n, logits.device())?;
            let nll = logp.gather(&safe, 1)?.squeeze(1)?.neg()?;
            (nll * keep)?.sum_all()? / f64::from(count.max(1.0))
        }
    }
}

/// A confusion matrix over `classes` classes, for mean IoU and pixel accuracy.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Confusion {
    classes: usize,
    /// `counts[truth * classes + predicted]`.
    counts: Vec<u64>,
}

impl Confusion {
    /// An empty matrix.
    pub fn new(classes: usize) -> Self {
        Self { classes, counts: vec![0; classes * classes] }
    }

    /// Adds the predicted class of every cell of `logits` (N, K, H, W) (the arg-max over K) against
    /// `labels` (N, H, W); labels equal to `ignore` or out of range are skipped.
    pub fn add_logits(&mut self, logits: &Tensor, labels: &Tensor, ignore: Option<u32>) -> Result<()> {
        let pred = logits.argmax(1)?.flatten_all()?.to_vec1::<u32>()?;
        let truth = labels.to_dtype(DType::U32)?.flatten_all()?.to_vec1::<u32>()?;
        if pred.len() != truth.len() {
            bail!("confusion: {} predictions for {} labels", pred.len(), truth.len());
        }
        self.add(&pred, &truth, ignore);
        Ok(())
    }

    /// Adds predicted and true class indices, pairwise.
    pub fn add(&mut self, predicted: &[u32], truth: &[u32], ignore: Option<u32>) {
        for (&p, &t) in predicted.iter().zip(truth) {
            if Some(t) == ignore || t as usize >= self.classes || p as usize >= self.classes {
                continue;
            }
            self.counts[t as usize * self.classes + p as usize] += 1;
        }
    }

    /// Cells counted.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Fraction of cells whose predicted class is the true one (0 if none was counted).
    pub fn pixel_accuracy(&self) -> f64 {
        let correct: u64 = (0..self.classes).map(|c| self.counts[c * self.classes + c]).sum();
        let total = self.total();
        if total == 0 { 0.0 } else { correct as f64 / total as f64 }
    }

    /// Intersection over union of each class; `None` for a class that is neither predicted nor
    /// present.
    pub fn iou(&self) -> Vec<Option<f64>> {
        let k = self.classes;
        (0..k)
            .map(|c| {
                let tp = self.counts[c * k + c];
                let truth: u64 = (0..k).map(|p| self.counts[c * k + p]).sum();
                let pred: u64 = (0..k).map(|t| self.counts[t * k + c]).sum();
                let union = truth + pred - tp;
                (union > 0).then(|| tp as f64 / union as f64)
            })
            .collect()
    }

    /// Mean IoU over the classes that are predicted or present (0 if none is).
    pub fn mean_iou(&self) -> f64 {
        let ious: Vec<f64> = self.iou().into_iter().flatten().collect();
        if ious.is_empty() { 0.0 } else { ious.iter().sum::<f64>() / ious.len() as f64 }
    }
}

/// Hyper-parameters of the A3C loss (eq. 3.10 and the returns of eq. 3.4).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct A3cConfig {
    /// Discount factor gamma of the n-step returns.
    pub gamma: f32,
    /// Weight alpha of the value loss.
    pub value_coef: f32,
    /// Weight beta of the entropy bonus.
    pub entropy_coef: f32,
}

impl Default for A3cConfig {
    fn default() -> Self {
        Self { gamma: 0.99, value_coef: 0.5, entropy_coef: 0.01 }
    }
}

/// A batch of trajectory chunks: `steps` time steps of `envs` environments, time-major (entry
/// `t * envs + e` is step `t` of environment `e`).
#[derive(Clone, Copy, Debug)]
pub struct Rollout<'a> {
    /// Time steps T per chunk.
    pub steps: usize,
    /// Environments B.
    pub envs: usize,
    /// Policy logits (T*B, A) or (T, B, A), differentiable.
    pub logits: &'a Tensor,
    /// Value estimates (T*B), (T, B) or (T*B, 1), differentiable.
    pub values: &'a Tensor,
    /// The actions taken (T*B).
    pub actions: &'a [u32],
    /// The rewards received after each action (T*B).
    pub rewards: &'a [f32],
    /// Whether the episode ended with that step (T*B): no bootstrapping across it.
    pub dones: &'a [bool],
    /// The value estimate of the state after the last step of each environment (B), used when
    /// the episode did not end within the chunk.
    pub bootstrap: &'a [f32],
}

/// The A3C loss and its terms, each a scalar tensor (the terms for logging, `total` to
/// differentiate).
#[derive(Clone, Debug)]
pub struct A3cLoss {
    /// `value_coef * value + policy - entropy_coef * entropy`.
    pub total: Tensor,
    /// Eq. 3.7: sum of (R - V)^2.
    pub value: Tensor,
    /// Eq. 3.8: -sum of log pi(a) * A, with the advantage A = R - V held constant.
    pub policy: Tensor,
    /// Eq. 3.9: the policy's entropy -sum pi log pi, summed over the steps.
    pub entropy: Tensor,
    /// The n-step returns R (T*B, time-major).
    pub returns: Vec<f32>,
    /// The advantages R - V (T*B, time-major), as used in the policy term.
    pub advantages: Vec<f32>,
}

/// The n-step discounted returns of eq. 3.4 for every step of the chunks (time-major):
/// `R_t = r_t + gamma * R_{t+1}`, with `R_T` the bootstrap value and `R_{t+1} = 0` after a step
/// that ended its episode.
pub fn n_step_returns(
    rewards: &[f32],
    dones: &[bool],
    bootstrap: &[f32],
    steps: usize,
    envs: usize,
    gamma: f32,
) -> Result<Vec<f32>> {
    let n = steps * envs;
    if rewards.len() != n || dones.len() != n || bootstrap.len() != envs {
        bail!(
            "n_step_returns: {} rewards, {} dones, {} bootstrap values for {steps} steps x {envs} envs",
            rewards.len(),
            dones.len(),
            bootstrap.len()
        );
    }
    let mut returns = vec![0f32; n];
    for (e, &boot) in bootstrap.iter().enumerate() {
        let mut r = boot;
        for t in (0..steps).rev() {
            let i = t * envs + e;
            if dones[i] {
                r = 0.0;
            }
            r = rewards[i] + gamma * r;
            returns[i] = r;
        }
    }
    Ok(returns)
}

/// The A3C loss (Mnih et al. 2016) of a [`Rollout`], differentiable with respect to its logits and
/// values.
///
/// The thesis writes the total as `L = alpha L^v + L^p + beta L^e` (eq. 3.10) with `L^e` the
/// entropy (eq. 3.9), which would *penalise* entropy and push the policy to collapse early onto one
/// action (its text indeed says the term makes the policy more deterministic). Standard A3C instead
/// *subtracts* the entropy (maximises it) to keep exploring, and this is what is implemented:
/// `total = alpha * value + policy - beta * entropy`. The terms are sums over all T*B steps, as in
/// eqs. 3.7 to 3.9.
pub fn a3c_loss(rollout: &Rollout<'_>, cfg: &A3cConfig) -> Result<A3cLoss> {
    let n = rollout.steps * rollout.envs;
    let logits = rollout.logits;
    let a = *logits.dims().last().unwrap_or(&0);
    if logits.elem_count() != n * a || a == 0 {
        bail!("a3c_loss: logits {:?} for {} steps x {} envs", logits.dims(), rollout.steps, rollout.envs);
    }
    if rollout.values.elem_count() != n {
        bail!("a3c_loss: values {:?} for {n} steps", rollout.values.dims());
    }
    if rollout.actions.len() != n {
        bail!("a3c_loss: {} actions for {n} steps", rollout.actions.len());
    }
    if let Some(bad) = rollout.actions.iter().find(|&&x| x as usize >= a) {
        bail!("a3c_loss: action {bad} out of range for {a} actions");
    }
    let returns =
        n_step_returns(rollout.rewards, rollout.dones, rollout.bootstrap, rollout.steps, rollout.envs, cfg.gamma)?;
    let dev = logits.device();
    let logits = logits.reshape((n, a))?.to_dtype(DType::F32)?;
    let values = rollout.values.reshape(n)?.to_dtype(DType::F32)?;
    let r = Tensor::from_vec(returns.clone(), n, dev)?;
    let diff = (&r - &values)?;
    let advantages = diff.detach().to_vec1::<f32>()?;
    let value = diff.sqr()?.sum_all()?;
    let logp = log_softmax(&logits, 1)?;
    let actions = Tensor::from_vec(rollout.actions.to_vec(), (n, 1), dev)?;
    let logp_a = logp.gather(&actions, 1)?.squeeze(1)?;
    let policy = (logp_a * diff.detach())?.sum_all()?.neg()?;
    let entropy = (logp.exp()? * &logp)?.sum_all()?.neg()?;
    let total = ((&value * f64::from(cfg.value_coef))? + &policy)?;
    let total = (total - (&entropy * f64::from(cfg.entropy_coef))?)?;
    Ok(A3cLoss { total, value, policy, entropy, returns, advantages })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn close(a: f32, b: f32, tol: f32) -> bool {
        (a - b).abs() <= tol * (1.0 + b.abs())
    }

    #[test]
    fn set_cross_entropy_matches_hand_values() {
        let dev = Device::Cpu;
        // Row 0: logits (0, ln 2, ln 3), S = {1, 2}: p = 5/6. Row 1: S = {0}: the ordinary CE.
        let logits = Tensor::from_vec(vec![0f32, 2f32.ln(), 3f32.ln(), 1.0, 2.0, 3.0], (2, 3), &dev).unwrap();
        let sets = Tensor::from_vec(vec![0f32, 1.0, 1.0, 1.0, 0.0, 0.0], (2, 3), &dev).unwrap();
        let got = set_cross_entropy(&logits, &sets).unwrap().to_scalar::<f32>().unwrap();
        let ce1 = -(1f32.exp() / (1f32.exp() + 2f32.exp() + 3f32.exp())).ln();
        let want = (-(5f32 / 6.0).ln() + ce1) / 2.0;
        assert!(close(got, want, 1e-5), "{got} vs {want}");
        // A singleton set is class_cross_entropy.
        let one = Tensor::from_vec(vec![0f32, 0.0, 1.0, 0.0, 1.0, 0.0], (2, 3), &dev).unwrap();
        let labels = Tensor::from_vec(vec![2u32, 1], 2, &dev).unwrap();
        let a = set_cross_entropy(&logits, &one).unwrap().to_scalar::<f32>().unwrap();
        let b = class_cross_entropy(&logits, &labels).unwrap().to_scalar::<f32>().unwrap();
        assert!(close(a, b, 1e-5), "{a} vs {b}");
        // The gradient moves mass into the set and nothing is NaN with a -1e4 floor.
        let v = Var::from_tensor(&logits).unwrap();
        let g = set_cross_entropy(v.as_tensor(), &sets).unwrap().backward().unwrap();
        let g = g.get(v.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        assert!(g[0][0] > 0.0 && g[0][1] < 0.0 && g[0][2] < 0.0, "{g:?}");
        assert!(g.iter().flatten().all(|x| x.is_finite()));
        let empty = Tensor::zeros((2, 3), DType::F32, &dev).unwrap();
        assert!(set_cross_entropy(&logits, &empty).is_err());
    }

    #[test]
    fn pixel_cross_entropy_matches_hand_values_and_ignores() {
        let dev = Device::Cpu;
        // 1 image, 2 classes, 1x2 cells: logits (0, ln 3) and (0, 0).
        let logits = Tensor::from_vec(vec![0f32, 0.0, 3f32.ln(), 0.0], (1, 2, 1, 2), &dev).unwrap();
        let labels = Tensor::from_vec(vec![1u32, 0], (1, 1, 2), &dev).unwrap();
        let l = pixel_cross_entropy(&logits, &labels, None).unwrap().to_scalar::<f32>().unwrap();
        let want = (-(0.75f32).ln() - (0.5f32).ln()) / 2.0;
        assert!(close(l, want, 1e-5), "{l} vs {want}");
        let labels = Tensor::from_vec(vec![1u32, 255], (1, 1, 2), &dev).unwrap();
        let l = pixel_cross_entropy(&logits, &labels, Some(255)).unwrap().to_scalar::<f32>().unwrap();
        assert!(close(l, -(0.75f32).ln(), 1e-5));
        assert!(pixel_cross_entropy(&logits, &labels, None).is_err(), "label 255 out of range");
    }

    #[test]
    fn confusion_metrics() {
        let mut c = Confusion::new(3);
        // truth: 0 0 1 1, predicted: 0 1 1 1; class 2 absent everywhere.
        c.add(&[0, 1, 1, 1], &[0, 0, 1, 1], None);
        assert_eq!(c.total(), 4);
        assert!((c.pixel_accuracy() - 0.75).abs() < 1e-12);
        let iou = c.iou();
        assert_eq!(iou[2], None);
        assert!((iou[0].unwrap() - 0.5).abs() < 1e-12);
        assert!((iou[1].unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert!((c.mean_iou() - (0.5 + 2.0 / 3.0) / 2.0).abs() < 1e-12);
        let logits = Tensor::from_vec(vec![1f32, 0.0, 0.0, 1.0], (1, 2, 1, 2), &Device::Cpu).unwrap();
        let labels = Tensor::from_vec(vec![0u32, 0], (1, 1, 2), &Device::Cpu).unwrap();
        let mut c = Confusion::new(2);
        c.add_logits(&logits, &labels, None).unwrap();
        assert!((c.pixel_accuracy() - 0.5).abs() < 1e-12);
        assert!((c.mean_iou() - 0.25).abs() < 1e-12, "iou0 = 1/2, iou1 = 0");
    }

    /// A 3-step trajectory of one environment, by hand: gamma 0.9, rewards (1, 0, 2), not done,
    /// bootstrap 0.5; 2 actions.
    #[test]
    fn a3c_loss_matches_hand_computation_on_a_three_step_trajectory() {
        let dev = Device::Cpu;
        let logits_v = [[0.0f32, 0.0], [1.0, 0.0], [0.0, 2.0]];
        let values_v = [1.0f32, 0.5, 1.5];
        let actions = [0u32, 1, 1];
        let rewards = [1.0f32, 0.0, 2.0];
        let dones = [false; 3];
        let bootstrap = [0.5f32];
        let gamma = 0.9f32;
        // Returns backwards: R2 = 2 + 0.9*0.5 = 2.45, R1 = 0 + 0.9*2.45 = 2.205, R0 = 1 + 0.9*2.205.
        let want_r = [1.0 + 0.9 * 2.205, 2.205, 2.45];
        let want_a: Vec<f32> = want_r.iter().zip(values_v).map(|(r, v)| r - v).collect();
        let logp = |row: [f32; 2], i: usize| row[i] - (row[0].exp() + row[1].exp()).ln();
        let want_value: f32 = want_a.iter().map(|a| a * a).sum();
        let want_policy: f32 = -(0..3).map(|t| logp(logits_v[t], actions[t] as usize) * want_a[t]).sum::<f32>();
        let want_entropy: f32 = -(0..3)
            .map(|t| (0..2).map(|i| logp(logits_v[t], i).exp() * logp(logits_v[t], i)).sum::<f32>())
            .sum::<f32>();

        let logits = Var::from_vec(logits_v.concat(), (3, 2), &dev).unwrap();
        let values = Var::from_vec(values_v.to_vec(), 3, &dev).unwrap();
        let rollout = Rollout {
            steps: 3,
            envs: 1,
            logits: logits.as_tensor(),
            values: values.as_tensor(),
            actions: &actions,
            rewards: &rewards,
            dones: &dones,
            bootstrap: &bootstrap,
        };
        let cfg = A3cConfig { gamma, ..A3cConfig::default() };
        let loss = a3c_loss(&rollout, &cfg).unwrap();
        for (got, want) in loss.returns.iter().zip(want_r) {
            assert!(close(*got, want, 1e-6), "{got} vs {want}");
        }
        for (got, want) in loss.advantages.iter().zip(&want_a) {
            assert!(close(*got, *want, 1e-6));
        }
        let s = |t: &Tensor| t.to_scalar::<f32>().unwrap();
        assert!(close(s(&loss.value), want_value, 1e-5));
        assert!(close(s(&loss.policy), want_policy, 1e-5));
        assert!(close(s(&loss.entropy), want_entropy, 1e-5));
        let want_total = 0.5 * want_value + want_policy - 0.01 * want_entropy;
        assert!(close(s(&loss.total), want_total, 1e-5));

        // Gradients: dL/dV_t = -2 alpha (R_t - V_t) (the policy term's advantage is constant);
        // dL/dlogit = -(onehot(a) - pi) A - beta dH/dlogit.
        let grads = loss.total.backward().unwrap();
        let gv = grads.get(values.as_tensor()).unwrap().to_vec1::<f32>().unwrap();
        for t in 0..3 {
            assert!(close(gv[t], -2.0 * 0.5 * want_a[t], 1e-5), "{} vs {}", gv[t], -want_a[t]);
        }
        let gl = grads.get(logits.as_tensor()).unwrap().to_vec2::<f32>().unwrap();
        for t in 0..3 {
            let p: Vec<f32> = (0..2).map(|i| logp(logits_v[t], i).exp()).collect();
            let lp: Vec<f32> = (0..2).map(|i| logp(logits_v[t], i)).collect();
            let h: f32 = -(0..2).map(|i| p[i] * lp[i]).sum::<f32>();
            for i in 0..2 {
                let onehot = f32::from(actions[t] as usize == i);
                let dh = -p[i] * (lp[i] + h);
                let want = -(onehot - p[i]) * want_a[t] - 0.01 * dh;
                assert!(close(gl[t][i], want, 1e-5), "t{t} a{i}: {} vs {want}", gl[t][i]);
            }
        }
    }

    #[test]
    fn returns_stop_at_episode_ends_and_are_per_env() {
        // 2 steps x 2 envs, time-major: env 0 ends at step 0, env 1 never.
        let r = n_step_returns(&[1.0, 2.0, 3.0, 4.0], &[true, false, false, false], &[10.0, 20.0], 2, 2, 0.5).unwrap();
        assert_eq!(r, vec![1.0, 2.0 + 0.5 * (4.0 + 0.5 * 20.0), 3.0 + 0.5 * 10.0, 4.0 + 0.5 * 20.0]);
        assert!(n_step_returns(&[1.0], &[false], &[0.0, 0.0], 1, 1, 0.9).is_err());
    }
}
