//! V-trace off-policy correction (IMPALA, Espeholt et al. 2018, eqs. 1 and 2).
//!
//! With importance ratios `ratio_t = pi(a_t | x_t) / mu(a_t | x_t)` (target over behaviour),
//! `rho_t = min(rho_bar, ratio_t)`, `c_t = min(c_bar, ratio_t)` and the discount `gamma_t = gamma`
//! zeroed at episode ends, the targets are
//!
//! `v_s = V(x_s) + sum_{t >= s} (prod_{s <= i < t} gamma_i c_i) rho_t (r_t + gamma_t V(x_{t+1}) - V(x_t))`,
//!
//! computed backwards as `v_s - V(x_s) = delta_s + gamma_s c_s (v_{s+1} - V(x_{s+1}))`, with the
//! bootstrap value after the chunk's last step, and the policy-gradient advantages are
//! `rho_s (r_s + gamma_s v_{s+1} - V(x_s))`. On-policy with `rho_bar = c_bar = 1` the targets are the
//! n-step returns of A3C.

use candle_core::{D, DType, Tensor};
use candle_nn::ops::log_softmax;
use cogmap_models::loss::{A3cConfig, A3cLoss};
use serde::{Deserialize, Serialize};

/// The truncation levels of the importance weights.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VtraceConfig {
    /// rho-bar: truncation of the weights in the targets' temporal differences and in the policy
    /// gradient (what the value function converges to).
    pub rho_bar: f32,
    /// c-bar: truncation of the trace-cutting weights (how fast the contraction is).
    pub c_bar: f32,
}

impl Default for VtraceConfig {
    fn default() -> Self {
        Self { rho_bar: 1.0, c_bar: 1.0 }
    }
}

/// Why V-trace could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VtraceError {
    /// An input does not have one value per step (or per environment for the bootstrap).
    #[error("v-trace: `{field}` has {found} values, {expected} expected for {steps} steps x {envs} envs")]
    Length {
        /// The input.
        field: &'static str,
        /// Values expected.
        expected: usize,
        /// Values present.
        found: usize,
        /// Steps T.
        steps: usize,
        /// Environments B.
        envs: usize,
    },
    /// A truncation level that is not a positive finite number.
    #[error("v-trace: {0} must be positive and finite")]
    Config(&'static str),
}

/// The inputs of [`vtrace`], time-major (entry `t * envs + e`).
#[derive(Clone, Copy, Debug)]
pub struct VtraceInput<'a> {
    /// Steps T.
    pub steps: usize,
    /// Environments B.
    pub envs: usize,
    /// log mu(a_t | x_t) of the behaviour policy (T * B).
    pub behaviour_logp: &'a [f32],
    /// log pi(a_t | x_t) of the policy being learnt (T * B).
    pub target_logp: &'a [f32],
    /// Rewards (T * B).
    pub rewards: &'a [f32],
    /// Episode ends (T * B).
    pub dones: &'a [bool],
    /// V(x_t) of the policy being learnt (T * B).
    pub values: &'a [f32],
    /// V(x_T) after the last step of each environment (B).
    pub bootstrap: &'a [f32],
}

/// V-trace targets and advantages, time-major.
#[derive(Clone, Debug, PartialEq)]
pub struct VtraceReturns {
    /// The value targets v_s (T * B).
    pub vs: Vec<f32>,
    /// The policy-gradient advantages rho_s (r_s + gamma_s v_{s+1} - V(x_s)) (T * B).
    pub pg_advantages: Vec<f32>,
    /// The truncated importance weights rho_s (T * B), for logging.
    pub rhos: Vec<f32>,
}

/// Computes the V-trace targets and advantages (accumulated in f64).
pub fn vtrace(input: &VtraceInput<'_>, gamma: f32, cfg: &VtraceConfig) -> Result<VtraceReturns, VtraceError> {
    let (steps, envs) = (input.steps, input.envs);
    let n = steps * envs;
    for (field, len, expected) in [
        ("behaviour_logp", input.behaviour_logp.len(), n),
        ("target_logp", input.target_logp.len(), n),
        ("rewards", input.rewards.len(), n),
        ("dones", input.dones.len(), n),
        ("values", input.values.len(), n),
        ("bootstrap", input.bootstrap.len(), envs),
    ] {
        if len != expected {
            return Err(VtraceError::Length { field, expected, found: len, steps, envs });
        }
    }
    for (name, v) in [("rho_bar", cfg.rho_bar), ("c_bar", cfg.c_bar)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(VtraceError::Config(name));
        }
    }
    let (rho_bar, c_bar, gamma) = (f64::from(cfg.rho_bar), f64::from(cfg.c_bar), f64::from(gamma));
    let mut vs = vec![0f32; n];
    let mut pg = vec![0f32; n];
    let mut rhos = vec![0f32; n];
    for e in 0..envs {
        let boot = f64::from(input.bootstrap[e]);
        // v_{t+1} - V(x_{t+1}) and V(x_{t+1}) of the step after the current one.
        let mut next_diff = 0.0f64;
        let mut next_value = boot;
        let mut next_vs = boot;
        for t in (0..steps).rev() {
            let i = t * envs + e;
            let ratio = (f64::from(input.target_logp[i]) - f64::from(input.behaviour_logp[i])).exp();
            let rho = ratio.min(rho_bar);
            let c = ratio.min(c_bar);
            let g = if input.dones[i] { 0.0 } else { gamma };
            let r = f64::from(input.rewards[i]);
            let v = f64::from(input.values[i]);
            let delta = rho * (r + g * next_value - v);
            let diff = delta + g * c * next_diff;
            let v_s = v + diff;
            vs[i] = v_s as f32;
            pg[i] = (rho * (r + g * next_vs - v)) as f32;
            rhos[i] = rho as f32;
            next_diff = diff;
            next_value = v;
            next_vs = v_s;
        }
    }
    Ok(VtraceReturns { vs, pg_advantages: pg, rhos })
}

/// log pi(a) of each row of `logits` (N, A) at `actions` (N), detached, as host values.
pub fn action_log_probs(logits: &Tensor, actions: &[u32]) -> candle_core::Result<Vec<f32>> {
    let n = actions.len();
    let idx = Tensor::from_slice(actions, (n, 1), logits.device())?;
    log_softmax(&logits.detach().to_dtype(DType::F32)?, D::Minus1)?.gather(&idx, 1)?.squeeze(1)?.to_vec1::<f32>()
}

/// The V-trace-corrected actor-critic loss, with the same terms and weights as
/// [`cogmap_models::loss::a3c_loss`]: `value = sum (v_s - V(x_s))^2`,
/// `policy = -sum log pi(a_s) * pg_advantage_s` (advantages constant), `entropy = -sum pi log pi`,
/// `total = value_coef * value + policy - entropy_coef * entropy`. `logits` (N, A) and `values` (N)
/// are differentiable.
pub fn vtrace_loss(
    logits: &Tensor,
    values: &Tensor,
    actions: &[u32],
    returns: &VtraceReturns,
    cfg: &A3cConfig,
) -> candle_core::Result<A3cLoss> {
    let n = actions.len();
    let (rows, a) = logits.dims2()?;
    if rows != n || values.elem_count() != n || returns.vs.len() != n || returns.pg_advantages.len() != n {
        candle_core::bail!("vtrace_loss: logits {:?}, values {:?} for {n} actions", logits.dims(), values.dims());
    }
    if let Some(bad) = actions.iter().find(|&&x| x as usize >= a) {
        candle_core::bail!("vtrace_loss: action {bad} out of range for {a} actions");
    }
    let dev = logits.device();
    let values = values.reshape(n)?.to_dtype(DType::F32)?;
    let vs = Tensor::from_slice(&returns.vs, n, dev)?;
    let value = (&vs - &values)?.sqr()?.sum_all()?;
    let logp = log_softmax(&logits.to_dtype(DType::F32)?, 1)?;
    let idx = Tensor::from_slice(actions, (n, 1), dev)?;
    let logp_a = logp.gather(&idx, 1)?.squeeze(1)?;
    let adv = Tensor::from_slice(&returns.pg_advantages, n, dev)?;
    let policy = (logp_a * adv)?.sum_all()?.neg()?;
    let entropy = (logp.exp()? * &logp)?.sum_all()?.neg()?;
    let total = ((&value * f64::from(cfg.value_coef))? + &policy)?;
    let total = (total - (&entropy * f64::from(cfg.entropy_coef))?)?;
    Ok(A3cLoss {
        total,
        value,
        policy,
        entropy,
        returns: returns.vs.clone(),
        advantages: returns.pg_advantages.clone(),
    })
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use cogmap_models::loss::{Rollout, a3c_loss, n_step_returns};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Two environments of four steps, time-major; env 0 ends its episode at step 1, env 1 at its
    /// last step (so its bootstrap 5.0 must not count).
    struct Example {
        behaviour: Vec<f32>,
        target: Vec<f32>,
        rewards: Vec<f32>,
        dones: Vec<bool>,
        values: Vec<f32>,
        bootstrap: Vec<f32>,
    }

    fn example() -> Example {
        let env0 = (
            [-1.0f32, -0.5, -2.0, -1.5],
            [-0.8f32, -1.2, -0.5, -1.5],
            [1.0f32, 0.0, 0.5, 2.0],
            [false, true, false, false],
            [0.5f32, 1.0, -0.2, 0.3],
        );
        let env1 = (
            [-1.7f32, -0.3, -1.1, -0.9],
            [-1.7f32, -0.1, -2.5, -0.2],
            [0.0f32, 0.25, 0.0, 1.0],
            [false, false, false, true],
            [0.1f32, 0.2, 0.4, 0.8],
        );
        let inter = |a: [f32; 4], b: [f32; 4]| (0..4).flat_map(|t| [a[t], b[t]]).collect::<Vec<f32>>();
        Example {
            behaviour: inter(env0.0, env1.0),
            target: inter(env0.1, env1.1),
            rewards: inter(env0.2, env1.2),
            dones: (0..4).flat_map(|t| [env0.3[t], env1.3[t]]).collect(),
            values: inter(env0.4, env1.4),
            bootstrap: vec![0.7, 5.0],
        }
    }

    fn input(x: &Example) -> VtraceInput<'_> {
        VtraceInput {
            steps: 4,
            envs: 2,
            behaviour_logp: &x.behaviour,
            target_logp: &x.target,
            rewards: &x.rewards,
            dones: &x.dones,
            values: &x.values,
            bootstrap: &x.bootstrap,
        }
    }

    /// An independent reference: the explicit sum of eq. 1 (no recursion), per environment, in f64.
    fn reference(x: &VtraceInput<'_>, gamma: f64, rho_bar: f64, c_bar: f64) -> (Vec<f64>, Vec<f64>) {
        let (t_max, b) = (x.steps, x.envs);
        let mut vs = vec![0.0; t_max * b];
        let mut adv = vec![0.0; t_max * b];
        for e in 0..b {
            let at = |t: usize| t * b + e;
            let ratio: Vec<f64> = (0..t_max)
                .map(|t| (f64::from(x.target_logp[at(t)]) - f64::from(x.behaviour_logp[at(t)])).exp())
                .collect();
            let rho: Vec<f64> = ratio.iter().map(|r| r.min(rho_bar)).collect();
            let c: Vec<f64> = ratio.iter().map(|r| r.min(c_bar)).collect();
            let g: Vec<f64> = (0..t_max).map(|t| if x.dones[at(t)] { 0.0 } else { gamma }).collect();
            let v: Vec<f64> =
                (0..=t_max).map(|t| f64::from(if t == t_max { x.bootstrap[e] } else { x.values[at(t)] })).collect();
            let r = |t: usize| f64::from(x.rewards[at(t)]);
            let delta: Vec<f64> = (0..t_max).map(|t| rho[t] * (r(t) + g[t] * v[t + 1] - v[t])).collect();
            let mut v_s = vec![0.0; t_max + 1];
            v_s[t_max] = v[t_max];
            for s in 0..t_max {
                let mut sum = v[s];
                for t in s..t_max {
                    let coef: f64 = (s..t).map(|i| g[i] * c[i]).product();
                    sum += coef * delta[t];
                }
                v_s[s] = sum;
            }
            for s in 0..t_max {
                vs[at(s)] = v_s[s];
                adv[at(s)] = rho[s] * (r(s) + g[s] * v_s[s + 1] - v[s]);
            }
        }
        (vs, adv)
    }

    #[test]
    fn matches_pinned_reference_values() {
        let x = example();
        let out = vtrace(&input(&x), 0.9, &VtraceConfig { rho_bar: 1.2, c_bar: 0.8 }).unwrap();
        // Computed by hand (and with a plain Python loop over eq. 1) for this example.
        let want_vs = [1.8224586, 0.60276, 0.5034147, 0.7871667, 2.6416, 0.532176, 2.63, 1.04];
        let want_adv = [1.1436879, 0.60845, -0.4965853, 0.6347501, 3.6804, 0.132176, 2.33, 0.24];
        for i in 0..8 {
            assert!((out.vs[i] - want_vs[i]).abs() < 1e-5, "vs[{i}] = {} vs {}", out.vs[i], want_vs[i]);
            assert!((out.pg_advantages[i] - want_adv[i]).abs() < 1e-5, "adv[{i}] {}", out.pg_advantages[i]);
        }
        // Step 2 of env 0 has ratio e^1.5 (clipped to rho_bar), step 1 e^-0.7 (unclipped).
        assert!((out.rhos[4] - 1.2).abs() < 1e-6 && (out.rhos[2] - (-0.7f32).exp()).abs() < 1e-6);
        let (rvs, radv) = reference(&input(&x), 0.9, 1.2, 0.8);
        for i in 0..8 {
            assert!(
                (f64::from(out.vs[i]) - rvs[i]).abs() < 1e-5
                    && (f64::from(out.pg_advantages[i]) - radv[i]).abs() < 1e-5
            );
        }
    }

    #[test]
    fn matches_the_explicit_sum_on_random_data() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..20 {
            let (t, b) = (rng.random_range(1..12), rng.random_range(1..4));
            let n = t * b;
            let mut f = |lo: f32, hi: f32| (0..n).map(|_| rng.random_range(lo..hi)).collect::<Vec<f32>>();
            let (behaviour, target, rewards, values) = (f(-3.0, 0.0), f(-3.0, 0.0), f(-1.0, 2.0), f(-2.0, 2.0));
            let dones: Vec<bool> = (0..n).map(|_| rng.random_bool(0.2)).collect();
            let bootstrap: Vec<f32> = (0..b).map(|_| rng.random_range(-1.0..1.0)).collect();
            let cfg = VtraceConfig { rho_bar: rng.random_range(0.5..2.0), c_bar: rng.random_range(0.5..2.0) };
            let x = VtraceInput {
                steps: t,
                envs: b,
                behaviour_logp: &behaviour,
                target_logp: &target,
                rewards: &rewards,
                dones: &dones,
                values: &values,
                bootstrap: &bootstrap,
            };
            let out = vtrace(&x, 0.95, &cfg).unwrap();
            let (rvs, radv) = reference(&x, 0.95, f64::from(cfg.rho_bar), f64::from(cfg.c_bar));
            for i in 0..n {
                assert!((f64::from(out.vs[i]) - rvs[i]).abs() < 1e-4 * (1.0 + rvs[i].abs()));
                assert!((f64::from(out.pg_advantages[i]) - radv[i]).abs() < 1e-4 * (1.0 + radv[i].abs()));
            }
        }
    }

    #[test]
    fn on_policy_targets_are_the_n_step_returns() {
        let x = example();
        let on = VtraceInput { target_logp: &x.behaviour, ..input(&x) };
        let out = vtrace(&on, 0.9, &VtraceConfig::default()).unwrap();
        let r = n_step_returns(&x.rewards, &x.dones, &x.bootstrap, 4, 2, 0.9).unwrap();
        for i in 0..8 {
            assert!((out.vs[i] - r[i]).abs() < 1e-5, "{i}: {} vs {}", out.vs[i], r[i]);
            assert!((out.pg_advantages[i] - (r[i] - x.values[i])).abs() < 1e-5);
        }
        // Off-policy they differ (the test above is not vacuous).
        let off = vtrace(&input(&x), 0.9, &VtraceConfig::default()).unwrap();
        assert!(off.vs.iter().zip(&r).any(|(a, b)| (a - b).abs() > 1e-2));
    }

    /// On-policy with rho-bar = c-bar = 1 the V-trace loss is A3C's loss, gradients included.
    #[test]
    fn on_policy_loss_equals_the_a3c_loss() {
        let dev = Device::Cpu;
        let x = example();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let logits_v: Vec<f32> = (0..8 * 6).map(|_| rng.random_range(-1.0..1.0)).collect();
        let actions: Vec<u32> = (0..8).map(|_| rng.random_range(0..6)).collect();
        let logits = Var::from_vec(logits_v, (8, 6), &dev).unwrap();
        let values = Var::from_vec(x.values.clone(), 8, &dev).unwrap();
        let logp = action_log_probs(logits.as_tensor(), &actions).unwrap();
        let on = VtraceInput { behaviour_logp: &logp, target_logp: &logp, ..input(&x) };
        let ret = vtrace(&on, 0.99, &VtraceConfig::default()).unwrap();
        let cfg = A3cConfig::default();
        let v = vtrace_loss(logits.as_tensor(), values.as_tensor(), &actions, &ret, &cfg).unwrap();
        let rollout = Rollout {
            steps: 4,
            envs: 2,
            logits: logits.as_tensor(),
            values: values.as_tensor(),
            actions: &actions,
            rewards: &x.rewards,
            dones: &x.dones,
            bootstrap: &x.bootstrap,
        };
        let a = a3c_loss(&rollout, &cfg).unwrap();
        let s = |t: &Tensor| t.to_scalar::<f32>().unwrap();
        for (p, q) in [(&v.total, &a.total), (&v.value, &a.value), (&v.policy, &a.policy), (&v.entropy, &a.entropy)] {
            assert!((s(p) - s(q)).abs() < 1e-4 * (1.0 + s(q).abs()), "{} vs {}", s(p), s(q));
        }
        let gv = v.total.backward().unwrap();
        let ga = a.total.backward().unwrap();
        let g = |gs: &candle_core::backprop::GradStore| {
            gs.get(logits.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        for (p, q) in g(&gv).iter().zip(g(&ga)) {
            assert!((p - q).abs() < 1e-4);
        }
    }

    #[test]
    fn refuses_bad_lengths_and_configs() {
        let x = example();
        let short = VtraceInput { rewards: &x.rewards[..7], ..input(&x) };
        assert!(matches!(
            vtrace(&short, 0.9, &VtraceConfig::default()),
            Err(VtraceError::Length { field: "rewards", .. })
        ));
        let bad = VtraceConfig { rho_bar: 0.0, c_bar: 1.0 };
        assert_eq!(vtrace(&input(&x), 0.9, &bad), Err(VtraceError::Config("rho_bar")));
        let bad = VtraceConfig { rho_bar: 1.0, c_bar: f32::NAN };
        assert_eq!(vtrace(&input(&x), 0.9, &bad), Err(VtraceError::Config("c_bar")));
    }
}
