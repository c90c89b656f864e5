//! Optimizers with checkpointable state, gradient clipping and learning-rate schedules.
//!
//! candle-nn's own SGD/AdamW keep their moments private, so a run resumed from a checkpoint would
//! restart them from zero. The optimizers here expose their whole state (moment tensors and step
//! counters) through [`OptimizerState`], so that [`crate::checkpoint`] can save it and a restored
//! optimizer continues bit-exactly where the saved one stopped.
//!
//! Parameters are named (the names of the network's `VarMap`) and kept in name order, so that
//! every update and every saved state is deterministic.

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

/// Why an optimizer, a clipping or a schedule refused to work.
#[derive(Debug, thiserror::Error)]
pub enum OptimError {
    /// A tensor operation failed inside candle.
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// A hyper-parameter is out of its valid range.
    #[error("invalid optimizer configuration: {0}")]
    InvalidConfig(String),
    /// A learning-rate schedule is malformed.
    #[error("invalid learning-rate schedule: {0}")]
    InvalidSchedule(String),
    /// Two parameters were given the same name.
    #[error("parameter `{0}` is given twice")]
    DuplicateParameter(String),
    /// The `VarMap`'s lock was poisoned by a panicking thread.
    #[error("the VarMap lock is poisoned")]
    Poisoned,
    /// A state tensor that this optimizer needs is missing from the restored state.
    #[error("optimizer state is missing tensor `{0}`")]
    MissingState(String),
    /// The restored state has a tensor this optimizer does not know (a different network?).
    #[error("optimizer state has unexpected tensor `{0}`")]
    UnexpectedState(String),
    /// A restored state tensor has another shape than its parameter.
    #[error("optimizer state tensor `{name}` has shape {found:?}, the parameter has {expected:?}")]
    StateShape {
        /// Name of the state tensor.
        name: String,
        /// Shape of the parameter.
        expected: Vec<usize>,
        /// Shape found in the restored state.
        found: Vec<usize>,
    },
    /// A restored state tensor has another dtype than its parameter.
    #[error("optimizer state tensor `{name}` has dtype {found:?}, the parameter has {expected:?}")]
    StateDType {
        /// Name of the state tensor.
        name: String,
        /// Dtype of the parameter.
        expected: DType,
        /// Dtype found in the restored state.
        found: DType,
    },
    /// A counter this optimizer needs is missing from the restored state.
    #[error("optimizer state is missing counter `{0}`")]
    MissingCounter(String),
    /// The restored state has a counter this optimizer does not know.
    #[error("optimizer state has unexpected counter `{0}`")]
    UnexpectedCounter(String),
    /// The global gradient norm is NaN or infinite; the gradients were left untouched.
    #[error("the global gradient norm is not finite ({0})")]
    NonFiniteGradNorm(f64),
}

/// The saveable state of an optimizer: what a checkpoint stores and restores.
///
/// Tensor and counter names are relative to the optimizer (a checkpoint namespaces them).
/// `load_state` checks the whole state before changing anything, so a refused restore leaves the
/// optimizer as it was.
pub trait OptimizerState {
    /// A short stable name of the algorithm (`"adam"`, `"rmsprop"`), checked on restore.
    fn kind(&self) -> &'static str;
    /// The hyper-parameters as JSON, stored for inspection (not checked on restore: a resumed run
    /// may change its learning rate).
    fn hyper_json(&self) -> serde_json::Value;
    /// Every state tensor, by name, in name order.
    fn state_tensors(&self) -> Vec<(String, Tensor)>;
    /// Every step counter, by name.
    fn counters(&self) -> BTreeMap<String, u64>;
    /// Replaces the whole state by a saved one; refuses a missing, extra or mis-shaped entry.
    fn load_state(
        &mut self,
        tensors: &BTreeMap<String, Tensor>,
        counters: &BTreeMap<String, u64>,
    ) -> Result<(), OptimError>;
}

/// An optimizer over a fixed set of named parameters.
pub trait Optimizer: OptimizerState {
    /// Applies one update from the gradients in `grads`; parameters without a gradient are left
    /// unchanged and their state does not advance. (A learner with explicit gradients builds a
    /// store with `GradStore::default()` and `insert`.)
    fn step(&mut self, grads: &GradStore) -> Result<(), OptimError>;
    /// The learning rate the next step uses.
    fn learning_rate(&self) -> f64;
    /// Sets the learning rate (e.g. from a [`LrSchedule`] before each step).
    fn set_learning_rate(&mut self, lr: f64);
    /// How many times `step` has run.
    fn steps(&self) -> u64;
    /// The parameters, in name order (e.g. for [`clip_grad_norm`]).
    fn vars(&self) -> Vec<Var>;
}

/// The float parameters of a `VarMap`, sorted by name.
pub fn named_vars(varmap: &VarMap) -> Result<Vec<(String, Var)>, OptimError> {
    let data = varmap.data().lock().map_err(|_| OptimError::Poisoned)?;
    let sorted: BTreeMap<&String, &Var> = data.iter().collect();
    Ok(sorted.into_iter().filter(|(_, v)| v.dtype().is_float()).map(|(k, v)| (k.clone(), v.clone())).collect())
}

fn sorted_params(params: Vec<(String, Var)>) -> Result<Vec<(String, Var)>, OptimError> {
    let mut map = BTreeMap::new();
    for (name, var) in params {
        if !var.dtype().is_float() {
            continue;
        }
        if map.insert(name.clone(), var).is_some() {
            return Err(OptimError::DuplicateParameter(name));
        }
    }
    Ok(map.into_iter().collect())
}

/// Checks a restored state against the expected tensor names (with their parameters) and counter
/// names, and returns the tensors moved to their parameters' devices.
fn check_state(
    expected: &[(String, &Var)],
    tensors: &BTreeMap<String, Tensor>,
    expected_counters: &[String],
    counters: &BTreeMap<String, u64>,
) -> Result<Vec<Tensor>, OptimError> {
    for name in tensors.keys() {
        if !expected.iter().any(|(n, _)| n == name) {
            return Err(OptimError::UnexpectedState(name.clone()));
        }
    }
    for name in counters.keys() {
        if !expected_counters.contains(name) {
            return Err(OptimError::UnexpectedCounter(name.clone()));
        }
    }
    if let Some(missing) = expected_counters.iter().find(|n| !counters.contains_key(*n)) {
        return Err(OptimError::MissingCounter(missing.clone()));
    }
    let mut out = Vec::with_capacity(expected.len());
    for (name, var) in expected {
        let t = tensors.get(name).ok_or_else(|| OptimError::MissingState(name.clone()))?;
        if t.dims() != var.dims() {
            return Err(OptimError::StateShape {
                name: name.clone(),
                expected: var.dims().to_vec(),
                found: t.dims().to_vec(),
            });
        }
        if t.dtype() != var.dtype() {
            return Err(OptimError::StateDType { name: name.clone(), expected: var.dtype(), found: t.dtype() });
        }
        out.push(t.to_device(var.device())?.detach());
    }
    Ok(out)
}

fn check_unit(name: &str, value: f64) -> Result<(), OptimError> {
    if (0.0..1.0).contains(&value) {
        Ok(())
    } else {
        Err(OptimError::InvalidConfig(format!("{name} must be in [0, 1), got {value}")))
    }
}

fn check_non_negative(name: &str, value: f64) -> Result<(), OptimError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(OptimError::InvalidConfig(format!("{name} must be finite and >= 0, got {value}")))
    }
}

fn check_positive(name: &str, value: f64) -> Result<(), OptimError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(OptimError::InvalidConfig(format!("{name} must be finite and > 0, got {value}")))
    }
}

/// Hyper-parameters of [`Adam`] (Kingma & Ba 2015); a non-zero `weight_decay` makes it AdamW
/// (decoupled decay, Loshchilov & Hutter 2019: `theta *= 1 - lr * weight_decay` before the step).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f64,
    /// Decay of the first moment.
    pub beta1: f64,
    /// Decay of the second moment.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
    /// Decoupled weight decay (0 = plain Adam).
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0 }
    }
}

impl AdamConfig {
    /// AdamW with the given learning rate and decoupled weight decay, other values default.
    pub fn adamw(lr: f64, weight_decay: f64) -> Self {
        Self { lr, weight_decay, ..Self::default() }
    }

    /// Refuses values outside their valid ranges.
    pub fn validate(&self) -> Result<(), OptimError> {
        check_non_negative("lr", self.lr)?;
        check_unit("beta1", self.beta1)?;
        check_unit("beta2", self.beta2)?;
        check_positive("eps", self.eps)?;
        check_non_negative("weight_decay", self.weight_decay)
    }
}

struct AdamParam {
    name: String,
    var: Var,
    m: Tensor,
    v: Tensor,
    /// Updates this parameter received (its bias correction uses its own count, as PyTorch does).
    t: u64,
}

/// Adam / AdamW whose moments and per-parameter step counts can be checkpointed.
///
/// State tensors are `m/<param>` and `v/<param>`; counters are `steps` and `t/<param>`.
pub struct Adam {
    params: Vec<AdamParam>,
    config: AdamConfig,
    steps: u64,
}

impl Adam {
    /// An optimizer over the given named parameters (non-float ones are skipped).
    pub fn new(params: Vec<(String, Var)>, config: AdamConfig) -> Result<Self, OptimError> {
        config.validate()?;
        let params = sorted_params(params)?
            .into_iter()
            .map(|(name, var)| {
                let m = var.zeros_like()?.detach();
                let v = var.zeros_like()?.detach();
                Ok(AdamParam { name, var, m, v, t: 0 })
            })
            .collect::<Result<Vec<_>, OptimError>>()?;
        Ok(Self { params, config, steps: 0 })
    }

    /// An optimizer over every float variable of a `VarMap`.
    pub fn from_varmap(varmap: &VarMap, config: AdamConfig) -> Result<Self, OptimError> {
        Self::new(named_vars(varmap)?, config)
    }

    /// The hyper-parameters in use.
    pub fn config(&self) -> &AdamConfig {
        &self.config
    }
}

impl OptimizerState for Adam {
    fn kind(&self) -> &'static str {
        "adam"
    }

    fn hyper_json(&self) -> serde_json::Value {
        serde_json::to_value(self.config).unwrap_or(serde_json::Value::Null)
    }

    fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self
            .params
            .iter()
            .flat_map(|p| [(format!("m/{}", p.name), p.m.clone()), (format!("v/{}", p.name), p.v.clone())])
            .collect();
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    fn counters(&self) -> BTreeMap<String, u64> {
        let mut out: BTreeMap<String, u64> = self.params.iter().map(|p| (format!("t/{}", p.name), p.t)).collect();
        out.insert("steps".to_string(), self.steps);
        out
    }

    fn load_state(
        &mut self,
        tensors: &BTreeMap<String, Tensor>,
        counters: &BTreeMap<String, u64>,
    ) -> Result<(), OptimError> {
        let mut expected = Vec::with_capacity(2 * self.params.len());
        for p in &self.params {
            expected.push((format!("m/{}", p.name), &p.var));
            expected.push((format!("v/{}", p.name), &p.var));
        }
        let mut counter_names: Vec<String> = self.params.iter().map(|p| format!("t/{}", p.name)).collect();
        counter_names.push("steps".to_string());
        let mut restored = check_state(&expected, tensors, &counter_names, counters)?.into_iter();
        for p in &mut self.params {
            if let (Some(m), Some(v)) = (restored.next(), restored.next()) {
                p.m = m;
                p.v = v;
            }
            p.t = counters.get(&format!("t/{}", p.name)).copied().unwrap_or(0);
        }
        self.steps = counters.get("steps").copied().unwrap_or(0);
        Ok(())
    }
}

impl Optimizer for Adam {
    fn step(&mut self, grads: &GradStore) -> Result<(), OptimError> {
        let AdamConfig { lr, beta1, beta2, eps, weight_decay } = self.config;
        for p in &mut self.params {
            let Some(g) = grads.get(&p.var) else { continue };
            let t = p.t + 1;
            let exp = i32::try_from(t).unwrap_or(i32::MAX);
            let m = ((&p.m * beta1)? + (g * (1.0 - beta1))?)?.detach();
            let v = ((&p.v * beta2)? + (g.sqr()? * (1.0 - beta2))?)?.detach();
            let m_hat = (&m * (1.0 / (1.0 - beta1.powi(exp))))?;
            let v_hat = (&v * (1.0 / (1.0 - beta2.powi(exp))))?;
            let theta = p.var.as_detached_tensor();
            let theta = if weight_decay > 0.0 { (theta * (1.0 - lr * weight_decay))? } else { theta };
            let update = ((m_hat / (v_hat.sqrt()? + eps)?)? * lr)?;
            p.var.set(&(theta - update)?)?;
            p.m = m;
            p.v = v;
            p.t = t;
        }
        self.steps += 1;
        Ok(())
    }

    fn learning_rate(&self) -> f64 {
        self.config.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    fn steps(&self) -> u64 {
        self.steps
    }

    fn vars(&self) -> Vec<Var> {
        self.params.iter().map(|p| p.var.clone()).collect()
    }
}

/// Hyper-parameters of the A3C [`RmsProp`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RmsPropConfig {
    /// Learning rate.
    pub lr: f64,
    /// Decay of the running mean of squared gradients (0.99 in Mnih et al. 2016).
    pub alpha: f64,
    /// Added inside the square root.
    pub eps: f64,
}

impl Default for RmsPropConfig {
    fn default() -> Self {
        Self { lr: 7e-4, alpha: 0.99, eps: 0.1 }
    }
}

impl RmsPropConfig {
    /// Refuses values outside their valid ranges.
    pub fn validate(&self) -> Result<(), OptimError> {
        check_non_negative("lr", self.lr)?;
        check_unit("alpha", self.alpha)?;
        check_positive("eps", self.eps)
    }
}

struct RmsParam {
    name: String,
    var: Var,
    g: Tensor,
}

/// The shared RMSProp of A3C (Mnih et al. 2016): `g = alpha * g + (1 - alpha) * grad^2`,
/// `theta -= lr * grad / sqrt(g + eps)`. In A3C the statistics `g` are shared by all workers; here
/// the one learner owns the one optimizer, so every actor's gradients update the same statistics.
///
/// State tensors are `g/<param>`; the counter is `steps`.
pub struct RmsProp {
    params: Vec<RmsParam>,
    config: RmsPropConfig,
    steps: u64,
}

impl RmsProp {
    /// An optimizer over the given named parameters (non-float ones are skipped).
    pub fn new(params: Vec<(String, Var)>, config: RmsPropConfig) -> Result<Self, OptimError> {
        config.validate()?;
        let params = sorted_params(params)?
            .into_iter()
            .map(|(name, var)| Ok(RmsParam { g: var.zeros_like()?.detach(), name, var }))
            .collect::<Result<Vec<_>, OptimError>>()?;
        Ok(Self { params, config, steps: 0 })
    }

    /// An optimizer over every float variable of a `VarMap`.
    pub fn from_varmap(varmap: &VarMap, config: RmsPropConfig) -> Result<Self, OptimError> {
        Self::new(named_vars(varmap)?, config)
    }

    /// The hyper-parameters in use.
    pub fn config(&self) -> &RmsPropConfig {
        &self.config
    }
}

impl OptimizerState for RmsProp {
    fn kind(&self) -> &'static str {
        "rmsprop"
    }

    fn hyper_json(&self) -> serde_json::Value {
        serde_json::to_value(self.config).unwrap_or(serde_json::Value::Null)
    }

    fn state_tensors(&self) -> Vec<(String, Tensor)> {
        self.params.iter().map(|p| (format!("g/{}", p.name), p.g.clone())).collect()
    }

    fn counters(&self) -> BTreeMap<String, u64> {
        BTreeMap::from([("steps".to_string(), self.steps)])
    }

    fn load_state(
        &mut self,
        tensors: &BTreeMap<String, Tensor>,
        counters: &BTreeMap<String, u64>,
    ) -> Result<(), OptimError> {
        let expected: Vec<(String, &Var)> = self.params.iter().map(|p| (format!("g/{}", p.name), &p.var)).collect();
        let restored = check_state(&expected, tensors, &["steps".to_string()], counters)?;
        for (p, g) in self.params.iter_mut().zip(restored) {
            p.g = g;
        }
        self.steps = counters.get("steps").copied().unwrap_or(0);
        Ok(())
    }
}

impl Optimizer for RmsProp {
    fn step(&mut self, grads: &GradStore) -> Result<(), OptimError> {
        let RmsPropConfig { lr, alpha, eps } = self.config;
        for p in &mut self.params {
            let Some(grad) = grads.get(&p.var) else { continue };
            let g = ((&p.g * alpha)? + (grad.sqr()? * (1.0 - alpha))?)?.detach();
            let update = ((grad / (&g + eps)?.sqrt()?)? * lr)?;
            p.var.set(&(p.var.as_detached_tensor() - update)?)?;
            p.g = g;
        }
        self.steps += 1;
        Ok(())
    }

    fn learning_rate(&self) -> f64 {
        self.config.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    fn steps(&self) -> u64 {
        self.steps
    }

    fn vars(&self) -> Vec<Var> {
        self.params.iter().map(|p| p.var.clone()).collect()
    }
}

/// The L2 norm of all gradients of `vars` taken together (accumulated in f64, in `vars` order);
/// vars without a gradient count as zero.
pub fn global_grad_norm(grads: &GradStore, vars: &[Var]) -> Result<f64, OptimError> {
    let mut sum = 0.0f64;
    for var in vars {
        if let Some(g) = grads.get(var) {
            sum += g.to_dtype(DType::F64)?.sqr()?.sum_all()?.to_scalar::<f64>()?;
        }
    }
    Ok(sum.sqrt())
}

/// Global-norm gradient clipping (as `torch.nn.utils.clip_grad_norm_`): when the global norm
/// exceeds `max_norm`, every gradient is scaled by `max_norm / (norm + 1e-6)`; otherwise nothing
/// changes. Returns the norm before clipping. A NaN or infinite norm is refused and the gradients
/// are left as they were, so that the caller can drop the update.
pub fn clip_grad_norm(grads: &mut GradStore, vars: &[Var], max_norm: f64) -> Result<f64, OptimError> {
    check_positive("max_norm", max_norm)?;
    let norm = global_grad_norm(grads, vars)?;
    if !norm.is_finite() {
        return Err(OptimError::NonFiniteGradNorm(norm));
    }
    if norm > max_norm {
        let coef = max_norm / (norm + 1e-6);
        for var in vars {
            if let Some(g) = grads.get(var) {
                let scaled = (g * coef)?;
                grads.insert(var, scaled);
            }
        }
    }
    Ok(norm)
}

/// A learning rate as a pure function of the optimizer step (0-based), so that a resumed run gets
/// the same rate as an uninterrupted one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum LrSchedule {
    /// The same rate at every step.
    Constant {
        /// The rate.
        lr: f64,
    },
    /// Linear interpolation from `start` (step 0) to `end` (step `steps` and after).
    Linear {
        /// Rate at step 0.
        start: f64,
        /// Rate from step `steps` on.
        end: f64,
        /// Length of the decay.
        steps: u64,
    },
    /// Linear warm-up to `peak` over `warmup` steps (`peak * (step + 1) / warmup`), then a cosine
    /// decay from `peak` (step `warmup`) to `min` (step `total` and after).
    WarmupCosine {
        /// Rate at the end of warm-up.
        peak: f64,
        /// Final rate.
        min: f64,
        /// Warm-up steps (0 = none).
        warmup: u64,
        /// Step at which the decay reaches `min`; must exceed `warmup`.
        total: u64,
    },
}

impl LrSchedule {
    /// Refuses negative or non-finite rates and empty decays.
    pub fn validate(&self) -> Result<(), OptimError> {
        let rate = |name: &str, v: f64| {
            check_non_negative(name, v).map_err(|_| OptimError::InvalidSchedule(format!("{name} = {v} is not >= 0")))
        };
        match *self {
            Self::Constant { lr } => rate("lr", lr),
            Self::Linear { start, end, steps } => {
                rate("start", start)?;
                rate("end", end)?;
                if steps == 0 {
                    return Err(OptimError::InvalidSchedule("linear decay over 0 steps".into()));
                }
                Ok(())
            }
            Self::WarmupCosine { peak, min, warmup, total } => {
                rate("peak", peak)?;
                rate("min", min)?;
                if total <= warmup {
                    return Err(OptimError::InvalidSchedule(format!("total ({total}) must exceed warmup ({warmup})")));
                }
                Ok(())
            }
        }
    }

    /// The learning rate at `step` (0-based).
    pub fn lr_at(&self, step: u64) -> f64 {
        match *self {
            Self::Constant { lr } => lr,
            Self::Linear { start, end, steps } => {
                let frac = if steps == 0 { 1.0 } else { (step.min(steps) as f64) / steps as f64 };
                start + (end - start) * frac
            }
            Self::WarmupCosine { peak, min, warmup, total } => {
                if step < warmup {
                    return peak * (step + 1) as f64 / warmup as f64;
                }
                let span = total.saturating_sub(warmup).max(1);
                let progress = (step - warmup).min(span) as f64 / span as f64;
                min + 0.5 * (peak - min) * (1.0 + (std::f64::consts::PI * progress).cos())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn var(values: &[f32]) -> Var {
        Var::from_slice(values, values.len(), &Device::Cpu).unwrap()
    }

    fn grads_for(pairs: &[(&Var, &[f32])]) -> GradStore {
        let mut store = GradStore::default();
        for (v, g) in pairs {
            store.insert(v, Tensor::from_slice(g, g.len(), &Device::Cpu).unwrap());
        }
        store
    }

    fn values(v: &Var) -> Vec<f32> {
        v.as_tensor().to_vec1::<f32>().unwrap()
    }

    fn assert_close(got: &[f32], want: &[f64], tol: f64) {
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert!((*g as f64 - w).abs() <= tol * w.abs().max(1.0), "got {got:?}, want {want:?}");
        }
    }

    /// Hand-rolled Adam in f64 for one scalar parameter.
    fn adam_reference(theta0: f64, grads: &[f64], c: AdamConfig) -> Vec<f64> {
        let (mut theta, mut m, mut v) = (theta0, 0.0, 0.0);
        let mut out = Vec::new();
        for (i, g) in grads.iter().enumerate() {
            let t = (i + 1) as i32;
            theta *= 1.0 - c.lr * c.weight_decay;
            m = c.beta1 * m + (1.0 - c.beta1) * g;
            v = c.beta2 * v + (1.0 - c.beta2) * g * g;
            let m_hat = m / (1.0 - c.beta1.powi(t));
            let v_hat = v / (1.0 - c.beta2.powi(t));
            theta -= c.lr * m_hat / (v_hat.sqrt() + c.eps);
            out.push(theta);
        }
        out
    }

    #[test]
    fn adam_matches_hand_computed_updates() {
        let c = AdamConfig { lr: 0.1, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0 };
        let w = var(&[1.0, -2.0]);
        let mut opt = Adam::new(vec![("w".into(), w.clone())], c).unwrap();
        let gs: [[f32; 2]; 3] = [[0.5, -1.0], [0.25, 2.0], [-0.125, 0.5]];
        let want0 = adam_reference(1.0, &gs.map(|g| g[0] as f64), c);
        let want1 = adam_reference(-2.0, &gs.map(|g| g[1] as f64), c);
        // The first Adam step moves every coordinate by about lr, whatever the gradient's size.
        assert!((want0[0] - 0.9).abs() < 1e-6 && (want1[0] + 1.9).abs() < 1e-6);
        for (i, g) in gs.iter().enumerate() {
            opt.step(&grads_for(&[(&w, g)])).unwrap();
            assert_close(&values(&w), &[want0[i], want1[i]], 1e-6);
        }
        assert_eq!(opt.steps(), 3);
        assert_eq!(opt.counters()["t/w"], 3);
    }

    #[test]
    fn adamw_decays_weights_decoupled() {
        let c = AdamConfig { lr: 0.01, weight_decay: 0.5, ..AdamConfig::default() };
        let w = var(&[3.0]);
        let mut opt = Adam::new(vec![("w".into(), w.clone())], c).unwrap();
        let gs = [0.2f32, -0.4, 0.1];
        let want = adam_reference(3.0, &gs.map(|g| g as f64), c);
        // Hand check of step 1: theta = 3 * (1 - 0.005) - 0.01 * 1 = 2.975 (m_hat/sqrt(v_hat) = 1).
        assert!((want[0] - 2.975).abs() < 1e-7);
        for (i, g) in gs.iter().enumerate() {
            opt.step(&grads_for(&[(&w, &[*g])])).unwrap();
            assert_close(&values(&w), &[want[i]], 1e-6);
        }
    }

    #[test]
    fn rmsprop_matches_hand_computed_updates() {
        let c = RmsPropConfig { lr: 0.01, alpha: 0.9, eps: 0.1 };
        let w = var(&[1.0, 0.0]);
        let mut opt = RmsProp::new(vec![("w".into(), w.clone())], c).unwrap();
        // Step 1, grad (1, -2): g = (0.1, 0.4); theta = (1 - 0.01/sqrt(0.2), 0 + 0.02/sqrt(0.5)).
        opt.step(&grads_for(&[(&w, &[1.0, -2.0])])).unwrap();
        let t1 = [1.0 - 0.01 / 0.2f64.sqrt(), 0.02 / 0.5f64.sqrt()];
        assert_close(&values(&w), &t1, 1e-6);
        // Step 2, grad (2, 1): g = (0.09 + 0.4, 0.36 + 0.1) = (0.49, 0.46).
        opt.step(&grads_for(&[(&w, &[2.0, 1.0])])).unwrap();
        let t2 = [t1[0] - 0.02 / 0.59f64.sqrt(), t1[1] - 0.01 / 0.56f64.sqrt()];
        assert_close(&values(&w), &t2, 1e-6);
        // Step 3, grad (0, 0.5): g = (0.441, 0.414 + 0.025).
        opt.step(&grads_for(&[(&w, &[0.0, 0.5])])).unwrap();
        let t3 = [t2[0], t2[1] - 0.005 / (0.439f64 + 0.1).sqrt()];
        assert_close(&values(&w), &t3, 1e-6);
        let g = opt.state_tensors()[0].1.to_vec1::<f32>().unwrap();
        assert_close(&g, &[0.441, 0.439], 1e-6);
        assert_eq!(opt.counters()["steps"], 3);
    }

    #[test]
    fn params_without_gradient_are_untouched() {
        let a = var(&[1.0]);
        let b = var(&[2.0]);
        let mut opt = Adam::new(vec![("a".into(), a.clone()), ("b".into(), b.clone())], AdamConfig::default()).unwrap();
        opt.step(&grads_for(&[(&a, &[1.0])])).unwrap();
        assert_eq!(values(&b), vec![2.0]);
        assert_ne!(values(&a), vec![1.0]);
        let c = opt.counters();
        assert_eq!((c["t/a"], c["t/b"], c["steps"]), (1, 0, 1));
    }

    fn run_steps(opt: &mut dyn Optimizer, w: &Var, from: usize, to: usize) {
        for i in from..to {
            let g: Vec<f32> = (0..4).map(|j| ((i * 7 + j * 3) % 11) as f32 / 5.0 - 1.0).collect();
            opt.step(&grads_for(&[(w, &g)])).unwrap();
        }
    }

    fn bits(v: &Var) -> Vec<u32> {
        values(v).iter().map(|x| x.to_bits()).collect()
    }

    /// State copied out and into a fresh optimizer continues with exactly the same bytes.
    fn check_restore(make: impl Fn(Var) -> Box<dyn Optimizer>) {
        let w = var(&[0.5, -0.25, 1.5, 2.0]);
        let mut a = make(w.clone());
        run_steps(a.as_mut(), &w, 0, 3);
        let tensors: BTreeMap<String, Tensor> = a.state_tensors().into_iter().collect();
        let counters = a.counters();
        let w2 = var(&values(&w));
        let mut b = make(w2.clone());
        b.load_state(&tensors, &counters).unwrap();
        run_steps(a.as_mut(), &w, 3, 6);
        run_steps(b.as_mut(), &w2, 3, 6);
        assert_eq!(bits(&w), bits(&w2));
        assert_eq!(a.counters(), b.counters());
        // Without the restore the continuation differs: the test is not vacuous.
        let w3 = var(&[0.5, -0.25, 1.5, 2.0]);
        let mut c = make(w3.clone());
        run_steps(c.as_mut(), &w3, 0, 3);
        let mut fresh = make(var(&values(&w3)));
        let w4 = fresh.vars()[0].clone();
        run_steps(fresh.as_mut(), &w4, 3, 6);
        assert_ne!(bits(&w), bits(&w4));
    }

    #[test]
    fn adam_state_restores_exactly() {
        check_restore(|w| Box::new(Adam::new(vec![("w".into(), w)], AdamConfig::adamw(0.05, 0.1)).unwrap()));
    }

    #[test]
    fn rmsprop_state_restores_exactly() {
        check_restore(|w| Box::new(RmsProp::new(vec![("w".into(), w)], RmsPropConfig::default()).unwrap()));
    }

    #[test]
    fn load_state_refuses_mismatches_and_changes_nothing() {
        let w = var(&[1.0, 2.0]);
        let mut opt = RmsProp::new(vec![("w".into(), w.clone())], RmsPropConfig::default()).unwrap();
        opt.step(&grads_for(&[(&w, &[1.0, 1.0])])).unwrap();
        let before = opt.state_tensors()[0].1.to_vec1::<f32>().unwrap();
        let steps = BTreeMap::from([("steps".to_string(), 9)]);
        let bad_shape = BTreeMap::from([("g/w".to_string(), Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap())]);
        let err = opt.load_state(&bad_shape, &steps).unwrap_err();
        assert_eq!(err.to_string(), "optimizer state tensor `g/w` has shape [3], the parameter has [2]");
        let bad_dtype = BTreeMap::from([("g/w".to_string(), Tensor::zeros(2, DType::F64, &Device::Cpu).unwrap())]);
        assert!(matches!(opt.load_state(&bad_dtype, &steps), Err(OptimError::StateDType { .. })));
        let err = opt.load_state(&BTreeMap::new(), &steps).unwrap_err();
        assert_eq!(err.to_string(), "optimizer state is missing tensor `g/w`");
        let extra = BTreeMap::from([("g/x".to_string(), Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap())]);
        assert!(matches!(opt.load_state(&extra, &steps), Err(OptimError::UnexpectedState(n)) if n == "g/x"));
        let good = BTreeMap::from([("g/w".to_string(), Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap())]);
        assert!(matches!(opt.load_state(&good, &BTreeMap::new()), Err(OptimError::MissingCounter(n)) if n == "steps"));
        assert_eq!(opt.state_tensors()[0].1.to_vec1::<f32>().unwrap(), before);
        assert_eq!(opt.steps(), 1);
    }

    #[test]
    fn configs_are_validated() {
        let w = var(&[1.0]);
        let bad = AdamConfig { beta1: 1.0, ..AdamConfig::default() };
        let err = Adam::new(vec![("w".into(), w.clone())], bad).err().unwrap();
        assert_eq!(err.to_string(), "invalid optimizer configuration: beta1 must be in [0, 1), got 1");
        let bad = RmsPropConfig { eps: 0.0, ..RmsPropConfig::default() };
        assert!(RmsProp::new(vec![("w".into(), w.clone())], bad).is_err());
        let dup = Adam::new(vec![("w".into(), w.clone()), ("w".into(), w)], AdamConfig::default()).err().unwrap();
        assert!(matches!(dup, OptimError::DuplicateParameter(n) if n == "w"));
    }

    #[test]
    fn from_varmap_sorts_by_name() {
        let vm = VarMap::new();
        for name in ["z.weight", "a.bias", "m.weight"] {
            vm.get(2, name, candle_nn::Init::Const(1.0), DType::F32, &Device::Cpu).unwrap();
        }
        let names: Vec<String> = named_vars(&vm).unwrap().into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, ["a.bias", "m.weight", "z.weight"]);
        let opt = Adam::from_varmap(&vm, AdamConfig::default()).unwrap();
        let names: Vec<String> = opt.state_tensors().into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, ["m/a.bias", "m/m.weight", "m/z.weight", "v/a.bias", "v/m.weight", "v/z.weight"]);
    }

    #[test]
    fn clipping_scales_large_gradients_to_max_norm() {
        let a = var(&[0.0, 0.0]);
        let b = var(&[0.0]);
        let mut grads = grads_for(&[(&a, &[3.0, 0.0]), (&b, &[4.0])]);
        let vars = [a.clone(), b.clone()];
        let norm = clip_grad_norm(&mut grads, &vars, 1.0).unwrap();
        assert!((norm - 5.0).abs() < 1e-9);
        let after = global_grad_norm(&grads, &vars).unwrap();
        assert!((after - 1.0).abs() < 1e-5, "clipped norm {after}");
        let ga = grads.get(&a).unwrap().to_vec1::<f32>().unwrap();
        assert!((ga[0] - 0.6).abs() < 1e-5 && ga[1] == 0.0, "direction kept: {ga:?}");
    }

    #[test]
    fn clipping_leaves_small_gradients_unchanged() {
        let a = var(&[0.0, 0.0]);
        let mut grads = grads_for(&[(&a, &[0.3, -0.4])]);
        let norm = clip_grad_norm(&mut grads, std::slice::from_ref(&a), 1.0).unwrap();
        assert!((norm - 0.5).abs() < 1e-7);
        let g = grads.get(&a).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(g.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), [0.3f32.to_bits(), (-0.4f32).to_bits()]);
    }

    #[test]
    fn clipping_refuses_non_finite_norms() {
        let a = var(&[0.0, 0.0]);
        let mut grads = grads_for(&[(&a, &[f32::NAN, 1.0])]);
        let err = clip_grad_norm(&mut grads, std::slice::from_ref(&a), 1.0).unwrap_err();
        assert!(matches!(err, OptimError::NonFiniteGradNorm(n) if n.is_nan()));
        assert_eq!(grads.get(&a).unwrap().to_vec1::<f32>().unwrap()[1], 1.0);
    }

    #[test]
    fn schedules_are_pure_functions_of_the_step() {
        let c = LrSchedule::Constant { lr: 0.5 };
        assert_eq!((c.lr_at(0), c.lr_at(1_000_000)), (0.5, 0.5));

        let l = LrSchedule::Linear { start: 1.0, end: 0.0, steps: 4 };
        let got: Vec<f64> = (0..6).map(|s| l.lr_at(s)).collect();
        assert_eq!(got, [1.0, 0.75, 0.5, 0.25, 0.0, 0.0]);

        let w = LrSchedule::WarmupCosine { peak: 1.0, min: 0.1, warmup: 4, total: 8 };
        let got: Vec<f64> = (0..10).map(|s| w.lr_at(s)).collect();
        assert_eq!(&got[..4], [0.25, 0.5, 0.75, 1.0]);
        assert!((got[4] - 1.0).abs() < 1e-12);
        assert!((got[6] - 0.55).abs() < 1e-12, "half-way is the mean of peak and min: {}", got[6]);
        assert!((got[8] - 0.1).abs() < 1e-12 && (got[9] - 0.1).abs() < 1e-12);
        assert!(got[4..9].windows(2).all(|p| p[1] < p[0]), "decreasing: {got:?}");

        for s in [c, l, w] {
            s.validate().unwrap();
            let json = serde_json::to_string(&s).unwrap();
            assert_eq!(serde_json::from_str::<LrSchedule>(&json).unwrap(), s);
        }
        assert!(LrSchedule::WarmupCosine { peak: 1.0, min: 0.0, warmup: 5, total: 5 }.validate().is_err());
        assert!(LrSchedule::Linear { start: 1.0, end: 0.0, steps: 0 }.validate().is_err());
        assert!(LrSchedule::Constant { lr: -1.0 }.validate().is_err());
    }
}
