//! Timings for `cogmap bench models`: every network's samples per second at its default size, and
//! the reference net's training step, the same net and batch as `models/bench/torch_conv_step.py`,
//! so that cogmap's ops, candle's stock ops and PyTorch can be compared side by side.
//!
//! The net (batch x: 32x3x64x64, target: 32x64): conv 3->32 k3 s2 p1 + BatchNorm(32, training) + relu,
//! conv 32->64 k3 s2 p1 + relu, conv 64->64 k3 s2 p1 + relu, nearest up-sampling to 16x16, avg-pool 2,
//! max-pool 2, mean over H and W, MSE against the target, AdamW (lr 1e-3, betas 0.9/0.999, eps 1e-8,
//! weight decay 0.01).

use std::time::Instant;

use candle_core::{D, DType, Device, Tensor, Var};
use candle_nn::{AdamW, BatchNorm, ModuleT, Optimizer, ParamsAdamW};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::ops::{self, BatchNorm2d, Conv2d, Conv2dConfig};

/// Why a benchmark could not run.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A tensor operation failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// The rayon thread pool could not be built.
    #[error("thread pool: {0}")]
    ThreadPool(#[from] rayon::ThreadPoolBuildError),
    /// `steps` or `threads` was zero.
    #[error("steps and threads must be positive")]
    Empty,
    /// Timing one network failed.
    #[error("timing the {net} on {threads} threads: {source}")]
    Network {
        /// The network's name.
        net: &'static str,
        /// The threads it ran on.
        threads: usize,
        /// Why.
        source: Box<BenchError>,
    },
    /// Timing the reference net failed.
    #[error("timing the reference net on {implementation:?} ops: {source}")]
    Reference {
        /// Which ops it used.
        implementation: RefImpl,
        /// Why.
        source: Box<BenchError>,
    },
}

/// Which implementation of the convolutions, pooling and up-sampling the reference net uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RefImpl {
    /// cogmap's custom ops (`crate::ops`).
    Cogmap,
    /// candle 0.11's own `conv2d`, `upsample_nearest2d`, `avg_pool2d`, `max_pool2d`.
    StockCandle,
}

/// Median milliseconds of each phase of one training step of the reference net.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReferenceTiming {
    /// Which ops the net used.
    pub implementation: RefImpl,
    /// Rayon threads the step ran on.
    pub threads: usize,
    /// Timed steps (after warm-up) the medians are over.
    pub steps: usize,
    /// Forward pass and loss, up to reading the loss value.
    pub forward_ms: f64,
    /// `loss.backward()`.
    pub backward_ms: f64,
    /// The AdamW step.
    pub optimizer_ms: f64,
    /// The whole step.
    pub total_ms: f64,
    /// The loss of the last step (to check that both implementations compute the same thing).
    pub last_loss: f32,
}

const WARMUP: usize = 3;

fn seeded(rng: &mut ChaCha8Rng, dims: &[usize], scale: f32) -> candle_core::Result<Tensor> {
    let n: usize = dims.iter().product();
    // Uniform with the variance of a normal of standard deviation `scale`.
    let a = scale * 3f32.sqrt();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-a..a)).collect();
    Tensor::from_vec(v, dims, &Device::Cpu)
}

struct RefNet {
    imp: RefImpl,
    convs: [Conv2d; 3],
    bn: BatchNorm,
    fused_bn: BatchNorm2d,
    vars: Vec<Var>,
}

impl RefNet {
    fn new(imp: RefImpl, rng: &mut ChaCha8Rng) -> candle_core::Result<Self> {
        let cfg = Conv2dConfig { padding: 1, stride: 2, ..Default::default() };
        let mut vars = Vec::new();
        let mut conv = |cin: usize, cout: usize| -> candle_core::Result<Conv2d> {
            let bound = 1.0 / ((cin * 9) as f32).sqrt();
            let w = Var::from_tensor(&seeded(rng, &[cout, cin, 3, 3], bound)?)?;
            let b = Var::from_tensor(&seeded(rng, &[cout], bound)?)?;
            let layer = Conv2d::new(w.as_tensor().clone(), Some(b.as_tensor().clone()), cfg);
            vars.push(w);
            vars.push(b);
            Ok(layer)
        };
        let convs = [conv(3, 32)?, conv(32, 64)?, conv(64, 64)?];
        let gamma = Var::ones(32, DType::F32, &Device::Cpu)?;
        let beta = Var::zeros(32, DType::F32, &Device::Cpu)?;
        let bn = BatchNorm::new(
            32,
            Tensor::zeros(32, DType::F32, &Device::Cpu)?,
            Tensor::ones(32, DType::F32, &Device::Cpu)?,
            gamma.as_tensor().clone(),
            beta.as_tensor().clone(),
            1e-5,
        )?;
        let fused_bn = BatchNorm2d::new(
            gamma.as_tensor().clone(),
            beta.as_tensor().clone(),
            Tensor::zeros(32, DType::F32, &Device::Cpu)?,
            Tensor::ones(32, DType::F32, &Device::Cpu)?,
            true,
        )?;
        vars.push(gamma);
        vars.push(beta);
        Ok(Self { imp, convs, bn, fused_bn, vars })
    }

    fn conv(&self, i: usize, x: &Tensor) -> candle_core::Result<Tensor> {
        let c = &self.convs[i];
        match self.imp {
            RefImpl::Cogmap => candle_nn::Module::forward(c, x),
            RefImpl::StockCandle => {
                let cfg = c.config();
                let y = x.conv2d(c.weight(), cfg.padding, cfg.stride, cfg.dilation, cfg.groups)?;
                match c.bias() {
                    Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
                    None => Ok(y),
                }
            }
        }
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = self.conv(0, x)?;
        let x = match self.imp {
            RefImpl::Cogmap => self.fused_bn.forward_t(&x, true)?,
            RefImpl::StockCandle => self.bn.forward_t(&x, true)?.relu()?,
        };
        let x = self.conv(1, &x)?.relu()?;
        let x = self.conv(2, &x)?.relu()?;
        let x = match self.imp {
            RefImpl::Cogmap => {
                let x = ops::upsample_nearest2d(&x, 16, 16)?;
                let x = ops::avg_pool2d(&x, 2, 2)?;
                ops::max_pool2d(&x, 2, 2, 0)?
            }
            RefImpl::StockCandle => x.upsample_nearest2d(16, 16)?.avg_pool2d(2)?.max_pool2d(2)?,
        };
        x.mean(D::Minus1)?.mean(D::Minus1)
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 { v[n / 2] } else { (v[n / 2 - 1] + v[n / 2]) / 2.0 }
}

/// Times `steps` training steps (after a short warm-up) of the reference net built on `imp`, on a
/// rayon pool of `threads` threads; deterministic inputs and weights (seed 0).
pub fn reference_step_with(imp: RefImpl, threads: usize, steps: usize) -> Result<ReferenceTiming, BenchError> {
    if threads == 0 || steps == 0 {
        return Err(BenchError::Empty);
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    pool.install(|| {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let net = RefNet::new(imp, &mut rng)?;
        let x = seeded(&mut rng, &[32, 3, 64, 64], 1.0)?;
        let target = seeded(&mut rng, &[32, 64], 1.0)?;
        let params = ParamsAdamW { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01 };
        let mut opt = AdamW::new(net.vars.clone(), params)?;
        let (mut fwd, mut bwd, mut step, mut total) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut last_loss = f32::NAN;
        for i in 0..WARMUP + steps {
            let t0 = Instant::now();
            let loss = net.forward(&x)?.sub(&target)?.sqr()?.mean_all()?;
            last_loss = loss.to_scalar::<f32>()?;
            let t1 = Instant::now();
            let grads = loss.backward()?;
            let t2 = Instant::now();
            opt.step(&grads)?;
            drop(grads);
            let t3 = Instant::now();
            if i >= WARMUP {
                fwd.push((t1 - t0).as_secs_f64() * 1e3);
                bwd.push((t2 - t1).as_secs_f64() * 1e3);
                step.push((t3 - t2).as_secs_f64() * 1e3);
                total.push((t3 - t0).as_secs_f64() * 1e3);
            }
        }
        Ok(ReferenceTiming {
            implementation: imp,
            threads,
            steps,
            forward_ms: median(&mut fwd),
            backward_ms: median(&mut bwd),
            optimizer_ms: median(&mut step),
            total_ms: median(&mut total),
            last_loss,
        })
    })
}

/// The reference net's training step on cogmap's ops (what `cogmap bench models` reports as
/// `reference_step_ms`).
pub fn reference_step(threads: usize, steps: usize) -> Result<ReferenceTiming, BenchError> {
    reference_step_with(RefImpl::Cogmap, threads, steps)
}

/// The networks `cogmap bench models` times at their default sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum NetKind {
    /// [`crate::nets::Mapper`]: 4 cross views of 64 x 64 to a 32 x 32 map.
    Mapper,
    /// [`crate::nets::Segmenter`]: a 64 x 64 image to 39 class logits per pixel.
    Segmenter,
    /// [`crate::nets::Policy`], the thesis's variant (free-space map + target mask).
    Policy,
    /// [`crate::nets::Planner`] with its default (target-gated) fuser and 3 scales.
    Planner,
}

impl NetKind {
    /// Every network, in the order they are reported.
    pub const ALL: [NetKind; 4] = [NetKind::Mapper, NetKind::Segmenter, NetKind::Policy, NetKind::Planner];

    /// The name used in JSON keys.
    pub fn name(self) -> &'static str {
        match self {
            NetKind::Mapper => "mapper",
            NetKind::Segmenter => "segmenter",
            NetKind::Policy => "policy",
            NetKind::Planner => "planner",
        }
    }
}

/// Samples per second of one network: inference forward passes, and forward + loss + backward.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NetThroughput {
    /// The network.
    pub net: NetKind,
    /// Rayon threads.
    pub threads: usize,
    /// Samples per batch.
    pub batch: usize,
    /// Parameters of the network.
    pub parameters: usize,
    /// Samples per second of the inference forward pass (batch norm in evaluation mode).
    pub forward_samples_per_sec: f64,
    /// Samples per second of a training forward pass, its loss and the backward pass.
    pub train_samples_per_sec: f64,
}

/// One network at its default size with a random batch and a loss to differentiate.
struct NetCase {
    vars: Vec<Var>,
    run: Box<dyn Fn(bool) -> candle_core::Result<Tensor>>,
}

fn uniform(rng: &mut ChaCha8Rng, dims: &[usize]) -> candle_core::Result<Tensor> {
    let n: usize = dims.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..1.0)).collect();
    Tensor::from_vec(v, dims, &Device::Cpu)
}

fn labels(rng: &mut ChaCha8Rng, n: usize, classes: usize, dims: &[usize]) -> candle_core::Result<Tensor> {
    let v: Vec<u32> = (0..n).map(|_| rng.random_range(0..classes as u32)).collect();
    Tensor::from_vec(v, dims, &Device::Cpu)
}

fn net_case(net: NetKind, batch: usize, seed: u64) -> Result<NetCase, BenchError> {
    use crate::loss::{class_cross_entropy, pixel_cross_entropy};
    use crate::nets::{
        Mapper, MapperConfig, Model, Planner, PlannerConfig, PlannerInput, Policy, PolicyConfig, PolicyInput,
        Segmenter, SegmenterConfig, one_hot,
    };
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
    let err = |e: crate::nets::NetError| BenchError::Candle(candle_core::Error::Msg(e.to_string()));
    let vars_of = |vm: &candle_nn::VarMap| vm.all_vars();
    Ok(match net {
        NetKind::Mapper => {
            let cfg = MapperConfig::default();
            let m = Model::<Mapper>::new(&cfg, seed, &dev).map_err(err)?;
            let x = uniform(&mut rng, &[batch, cfg.views, 3, cfg.image_size, cfg.image_size])?;
            let y = labels(&mut rng, batch * cfg.map_size * cfg.map_size, 2, &[batch, cfg.map_size, cfg.map_size])?;
            NetCase {
                vars: vars_of(m.varmap()),
                run: Box::new(move |train| {
                    let logits = m.net.forward_t(&x, train)?;
                    if train { pixel_cross_entropy(&logits, &y, None) } else { Ok(logits) }
                }),
            }
        }
        NetKind::Segmenter => {
            let cfg = SegmenterConfig::default();
            let m = Model::<Segmenter>::new(&cfg, seed, &dev).map_err(err)?;
            let x = uniform(&mut rng, &[batch, 3, 64, 64])?;
            let y = labels(&mut rng, batch * 64 * 64, cfg.num_classes, &[batch, 64, 64])?;
            NetCase {
                vars: vars_of(m.varmap()),
                run: Box::new(move |train| {
                    let logits = m.net.forward_t(&x, train)?;
                    if train { pixel_cross_entropy(&logits, &y, None) } else { Ok(logits) }
                }),
            }
        }
        NetKind::Policy => {
            let cfg = PolicyConfig::default();
            let m = Model::<Policy>::new(&cfg, seed, &dev).map_err(err)?;
            let input = PolicyInput::Ours {
                map: uniform(&mut rng, &[batch, 1, cfg.map_size, cfg.map_size])?.round()?,
                mask: uniform(&mut rng, &[batch, 1, cfg.image_size, cfg.image_size])?.round()?,
                memory: None,
            };
            let y = labels(&mut rng, batch, cfg.num_actions, &[batch])?;
            NetCase {
                vars: vars_of(m.varmap()),
                run: Box::new(move |train| {
                    let out = m.net.forward(&input)?;
                    if train {
                        class_cross_entropy(&out.logits, &y)? + out.value.sqr()?.mean_all()?
                    } else {
                        Ok(out.logits)
                    }
                }),
            }
        }
        NetKind::Planner => {
            let cfg = PlannerConfig::default();
            let m = Model::<Planner>::new(&cfg, seed, &dev).map_err(err)?;
            let s = cfg.map_size;
            let maps = (0..cfg.scale_extents_m.len())
                .map(|_| uniform(&mut rng, &[batch, cfg.num_classes, s, s])?.affine(1.0, -0.4)?.round())
                .collect::<candle_core::Result<Vec<_>>>()?;
            let targets: Vec<u32> = (0..batch).map(|_| rng.random_range(0..cfg.num_classes as u32)).collect();
            let input = PlannerInput { maps, target: one_hot(&targets, cfg.num_classes, &dev)? };
            let y = labels(&mut rng, batch, cfg.num_actions, &[batch])?;
            NetCase {
                vars: vars_of(m.varmap()),
                run: Box::new(move |train| {
                    let out = m.net.forward(&input)?;
                    if train { class_cross_entropy(&out.logits, &y) } else { Ok(out.logits) }
                }),
            }
        }
    })
}

/// Times `iters` inference forward passes and `iters` training passes (forward, loss, backward) of
/// `net` at its default size on a batch of `batch` random samples, on `threads` rayon threads; the
/// medians give the samples per second.
pub fn network_throughput(
    net: NetKind,
    threads: usize,
    batch: usize,
    iters: usize,
) -> Result<NetThroughput, BenchError> {
    if threads == 0 || iters == 0 || batch == 0 {
        return Err(BenchError::Empty);
    }
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    pool.install(|| {
        let case = net_case(net, batch, 1)?;
        let parameters = case.vars.iter().map(|v| v.elem_count()).sum();
        let (mut fwd, mut train) = (Vec::new(), Vec::new());
        for i in 0..1 + iters {
            let t0 = Instant::now();
            let y = (case.run)(false)?;
            // Reading one value waits for every lazy op of the pass.
            y.flatten_all()?.get(0)?.to_scalar::<f32>()?;
            let t1 = Instant::now();
            let loss = (case.run)(true)?;
            let grads = loss.backward()?;
            drop(grads);
            let t2 = Instant::now();
            if i > 0 {
                fwd.push((t1 - t0).as_secs_f64());
                train.push((t2 - t1).as_secs_f64());
            }
        }
        Ok(NetThroughput {
            net,
            threads,
            batch,
            parameters,
            forward_samples_per_sec: batch as f64 / median(&mut fwd),
            train_samples_per_sec: batch as f64 / median(&mut train),
        })
    })
}

/// What `cogmap bench models` runs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ModelsBenchConfig {
    /// Timed training steps of the reference net (after warm-up); the medians are reported.
    pub steps: usize,
    /// Threads (`None`: rayon's default, every core).
    pub threads: Option<usize>,
    /// Also time the reference net on stock candle (at most 5 steps: it is ~5x slower).
    pub stock: bool,
    /// Samples per batch of the per-network throughput runs.
    pub batch: usize,
    /// Timed passes per network and thread count (after one warm-up); medians are reported.
    pub iters: usize,
    /// Run the per-network throughput runs (on one thread and on `threads`).
    pub networks: bool,
}

impl Default for ModelsBenchConfig {
    fn default() -> Self {
        ModelsBenchConfig { steps: 20, threads: None, stock: true, batch: 32, iters: 5, networks: true }
    }
}

/// What the model benchmarks report while they run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ModelsBenchEvent<'a> {
    /// One network was timed on some threads.
    Network(&'a NetThroughput),
    /// The reference net's step was timed.
    Reference(&'a ReferenceTiming),
}

/// The figures of `cogmap bench models`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ModelsBenchReport {
    /// Median training step of the reference net on cogmap's ops, ms.
    pub reference_step_ms: f64,
    /// Its forward pass and loss, ms.
    pub reference_forward_ms: f64,
    /// Its backward pass, ms.
    pub reference_backward_ms: f64,
    /// Its AdamW step, ms.
    pub reference_optimizer_ms: f64,
    /// The same step on stock candle, ms (when timed).
    pub stock_candle_reference_step_ms: Option<f64>,
    /// Threads of the reference step and of the multi-threaded network runs.
    pub threads: usize,
    /// Timed reference steps.
    pub steps: usize,
    /// Samples per batch of the network runs.
    pub batch: usize,
    /// Every network's throughput; in JSON, one object per network name with its `parameters` and
    /// `forward_samples_per_sec_<T>t` and `train_samples_per_sec_<T>t` per thread count T.
    #[serde(serialize_with = "by_network")]
    pub networks: Vec<NetThroughput>,
}

fn by_network<S: serde::Serializer>(runs: &[NetThroughput], s: S) -> Result<S::Ok, S::Error> {
    use std::collections::BTreeMap;
    let mut map: BTreeMap<&str, BTreeMap<String, serde_json::Value>> = BTreeMap::new();
    for r in runs {
        let entry = map.entry(r.net.name()).or_default();
        entry.insert("parameters".into(), r.parameters.into());
        entry.insert(format!("forward_samples_per_sec_{}t", r.threads), r.forward_samples_per_sec.into());
        entry.insert(format!("train_samples_per_sec_{}t", r.threads), r.train_samples_per_sec.into());
    }
    map.serialize(s)
}

/// Runs the model benchmarks: every network on one thread and on `threads` (if more), then the
/// reference net's step on cogmap's ops and, if asked, on stock candle. Reports each timing to
/// `progress` as it is taken.
pub fn run_models_bench(
    config: &ModelsBenchConfig,
    progress: &mut dyn FnMut(ModelsBenchEvent<'_>),
) -> Result<ModelsBenchReport, BenchError> {
    let threads = config.threads.unwrap_or_else(rayon::current_num_threads);
    let mut networks = Vec::new();
    if config.networks {
        let mut counts = vec![1];
        if threads > 1 {
            counts.push(threads);
        }
        for net in NetKind::ALL {
            for &t in &counts {
                let r = network_throughput(net, t, config.batch, config.iters).map_err(|e| BenchError::Network {
                    net: net.name(),
                    threads: t,
                    source: Box::new(e),
                })?;
                progress(ModelsBenchEvent::Network(&r));
                networks.push(r);
            }
        }
    }
    let reference = |implementation, steps| {
        reference_step_with(implementation, threads, steps)
            .map_err(|e| BenchError::Reference { implementation, source: Box::new(e) })
    };
    let ours = reference(RefImpl::Cogmap, config.steps)?;
    progress(ModelsBenchEvent::Reference(&ours));
    let stock = if config.stock {
        let t = reference(RefImpl::StockCandle, config.steps.min(5))?;
        progress(ModelsBenchEvent::Reference(&t));
        Some(t.total_ms)
    } else {
        None
    };
    Ok(ModelsBenchReport {
        reference_step_ms: ours.total_ms,
        reference_forward_ms: ours.forward_ms,
        reference_backward_ms: ours.backward_ms,
        reference_optimizer_ms: ours.optimizer_ms,
        stock_candle_reference_step_ms: stock,
        threads,
        steps: config.steps,
        batch: config.batch,
        networks,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_implementations_compute_the_same_losses() {
        let ours = reference_step_with(RefImpl::Cogmap, 2, 2).unwrap();
        let stock = reference_step_with(RefImpl::StockCandle, 2, 2).unwrap();
        assert!(ours.last_loss.is_finite() && ours.last_loss > 0.0);
        // Same weights, same data; the steps differ only by candle's max-pool gradient (0.25 instead
        // of 1), which after a few small AdamW steps barely moves the loss.
        assert!((ours.last_loss - stock.last_loss).abs() < 1e-2 * ours.last_loss, "{ours:?} vs {stock:?}");
        assert!(ours.total_ms > 0.0 && ours.forward_ms > 0.0);
        assert!(matches!(reference_step(0, 1), Err(BenchError::Empty)));
    }

    #[test]
    fn every_network_reports_positive_throughput() {
        for net in NetKind::ALL {
            let t = network_throughput(net, 1, 2, 1).unwrap();
            assert!(t.parameters > 1000, "{t:?}");
            assert!(t.forward_samples_per_sec > 0.0 && t.forward_samples_per_sec.is_finite(), "{t:?}");
            assert!(t.train_samples_per_sec > 0.0 && t.train_samples_per_sec.is_finite(), "{t:?}");
        }
        assert!(matches!(network_throughput(NetKind::Policy, 1, 0, 1), Err(BenchError::Empty)));
    }

    #[test]
    fn a_tiny_net_on_cogmap_ops_trains() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let cfg = Conv2dConfig { padding: 1, stride: 2, ..Default::default() };
        let w1 = Var::from_tensor(&seeded(&mut rng, &[8, 3, 3, 3], 0.3).unwrap()).unwrap();
        let w2 = Var::from_tensor(&seeded(&mut rng, &[4, 8, 3, 3], 0.2).unwrap()).unwrap();
        let b2 = Var::zeros(4, DType::F32, &Device::Cpu).unwrap();
        let bn = BatchNorm2d::new(
            Var::ones(8, DType::F32, &Device::Cpu).unwrap().as_tensor().clone(),
            Var::zeros(8, DType::F32, &Device::Cpu).unwrap().as_tensor().clone(),
            Tensor::zeros(8, DType::F32, &Device::Cpu).unwrap(),
            Tensor::ones(8, DType::F32, &Device::Cpu).unwrap(),
            true,
        )
        .unwrap();
        let x = seeded(&mut rng, &[4, 3, 16, 16], 1.0).unwrap();
        let target = seeded(&mut rng, &[4, 4], 1.0).unwrap();
        let forward = || -> candle_core::Result<Tensor> {
            let h = bn.forward_t(&ops::conv2d(&x, &w1, None, cfg)?, true)?;
            let h = ops::conv2d(&h, &w2, Some(&b2), cfg)?;
            let h = ops::max_pool2d(&ops::avg_pool2d(&ops::upsample_nearest2d(&h, 8, 8)?, 2, 2)?, 2, 2, 0)?;
            h.mean(D::Minus1)?.mean(D::Minus1)?.sub(&target)?.sqr()?.mean_all()
        };
        let params = ParamsAdamW { lr: 1e-2, ..Default::default() };
        let mut opt = AdamW::new(vec![w1.clone(), w2.clone(), b2.clone()], params).unwrap();
        let first = forward().unwrap().to_scalar::<f32>().unwrap();
        for _ in 0..150 {
            opt.backward_step(&forward().unwrap()).unwrap();
        }
        let last = forward().unwrap().to_scalar::<f32>().unwrap();
        assert!(last < 0.1 * first, "loss went from {first} to {last}");
    }

    #[test]
    fn the_report_lists_every_network_by_name_and_thread_count() {
        let config = ModelsBenchConfig { steps: 1, threads: Some(2), stock: false, batch: 2, iters: 1, networks: true };
        let mut seen = Vec::new();
        let report = run_models_bench(&config, &mut |e| {
            seen.push(match e {
                ModelsBenchEvent::Network(r) => format!("{}:{}", r.net.name(), r.threads),
                ModelsBenchEvent::Reference(t) => format!("{:?}", t.implementation),
            })
        })
        .unwrap();
        assert_eq!(seen.len(), 2 * NetKind::ALL.len() + 1, "{seen:?}");
        assert_eq!(seen.last().map(String::as_str), Some("Cogmap"));
        let v = serde_json::to_value(&report).unwrap();
        assert_eq!(v["stock_candle_reference_step_ms"], serde_json::Value::Null);
        assert_eq!(v["threads"], 2);
        for net in NetKind::ALL {
            let entry = &v["networks"][net.name()];
            assert!(entry["parameters"].as_u64().unwrap() > 1000, "{v}");
            for key in ["forward_samples_per_sec_1t", "train_samples_per_sec_2t"] {
                assert!(entry[key].as_f64().unwrap() > 0.0, "{key} in {v}");
            }
        }
        let skipped = ModelsBenchConfig { networks: false, ..config };
        assert!(run_models_bench(&skipped, &mut |_| {}).unwrap().networks.is_empty());
    }
}
