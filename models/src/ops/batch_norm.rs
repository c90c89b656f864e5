//! Fused 2-D batch normalisation in training mode (NCHW, f32, CPU), optionally followed by a ReLU, as one
//! candle custom op with a one-pass backward.
//!
//! `candle_nn::BatchNorm` in training mode is a chain of about ten elementwise and reduction ops (each a
//! full pass over the activations, with a transpose copy); on the reference net it cost more than all
//! three convolutions together. In evaluation mode it is cheap and is what [`BatchNorm2d`] uses.

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor, Var, bail};
use candle_nn::{ModuleT, VarBuilder};
use rayon::prelude::*;

use super::cpu_f32;

/// Per-channel batch statistics: (mean, biased variance) of every channel.
type Stats = Vec<(f64, f64)>;

fn channel_stats(x: &[f32], dims: [usize; 4]) -> Stats {
    let [n, c, h, w] = dims;
    let hw = h * w;
    (0..c)
        .into_par_iter()
        .map(|ci| {
            let (mut s, mut s2) = (0f64, 0f64);
            for i in 0..n {
                let p = &x[(i * c + ci) * hw..(i * c + ci + 1) * hw];
                let (mut a, mut b) = (0f32, 0f32);
                for &v in p {
                    a += v;
                    b += v * v;
                }
                s += a as f64;
                s2 += b as f64;
            }
            let m = (n * hw) as f64;
            let mean = s / m;
            (mean, (s2 / m - mean * mean).max(0.0))
        })
        .collect()
}

struct BnTrain {
    dims: [usize; 4],
    eps: f64,
    relu: bool,
    stats: Arc<Mutex<Option<Stats>>>,
}

impl CustomOp3 for BnTrain {
    fn name(&self) -> &'static str {
        "cogmap-batch-norm-train"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s1, l1, "batch_norm input")?;
        let gamma = cpu_f32(s2, l2, "batch_norm weight")?;
        let beta = cpu_f32(s3, l3, "batch_norm bias")?;
        let [_, c, h, w] = self.dims;
        let hw = h * w;
        let stats = channel_stats(x, self.dims);
        let coef: Vec<(f32, f32)> = stats
            .iter()
            .zip(gamma.iter().zip(beta))
            .map(|(&(mean, var), (&g, &b))| {
                let a = g as f64 / (var + self.eps).sqrt();
                (a as f32, (b as f64 - mean * a) as f32)
            })
            .collect();
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(hw).zip(x.par_chunks(hw)).enumerate().for_each(|(pi, (yp, xp))| {
            let (a, b) = coef[pi % c];
            for (d, &v) in yp.iter_mut().zip(xp) {
                let o = v * a + b;
                *d = if self.relu { o.max(0.0) } else { o };
            }
        });
        if let Ok(mut cell) = self.stats.lock() {
            *cell = Some(stats);
        }
        Ok((CpuStorage::F32(y), Shape::from(&self.dims)))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let gb = Tensor::cat(&[gamma, beta], 0)?;
        let flat = x.apply_op3_no_bwd(
            &gy.contiguous()?,
            &gb,
            &BnTrainBwd { dims: self.dims, eps: self.eps, relu: self.relu },
        )?;
        let len = x.elem_count();
        let c = self.dims[1];
        let gx = flat.narrow(0, 0, len)?.reshape(&self.dims)?;
        let gg = flat.narrow(0, len, c)?;
        let gbeta = flat.narrow(0, len + c, c)?;
        Ok((Some(gx), Some(gg), Some(gbeta)))
    }
}

/// Backward of [`BnTrain`]: inputs (x, output gradient, gamma ++ beta), output the flat concatenation
/// of the input gradient, the gamma gradient and the beta gradient.
struct BnTrainBwd {
    dims: [usize; 4],
    eps: f64,
    relu: bool,
}

impl CustomOp3 for BnTrainBwd {
    fn name(&self) -> &'static str {
        "cogmap-batch-norm-train-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s1, l1, "batch_norm input")?;
        let gy = cpu_f32(s2, l2, "batch_norm output gradient")?;
        let gb = cpu_f32(s3, l3, "batch_norm weight and bias")?;
        let [n, c, h, w] = self.dims;
        let hw = h * w;
        let m = (n * hw) as f64;
        let stats = channel_stats(x, self.dims);
        let (gamma, beta) = gb.split_at(c);
        // Per channel: (mean, 1/std, d_gamma, d_beta), with the ReLU mask applied to the gradient.
        let per: Vec<(f32, f32, f64, f64)> = (0..c)
            .into_par_iter()
            .map(|ci| {
                let (mean, var) = stats[ci];
                let inv = 1.0 / (var + self.eps).sqrt();
                let (mean32, inv32, g, b) = (mean as f32, inv as f32, gamma[ci], beta[ci]);
                let (mut dg, mut db) = (0f64, 0f64);
                for i in 0..n {
                    let o = (i * c + ci) * hw;
                    let (mut a, mut s) = (0f32, 0f32);
                    for (&xv, &gv) in x[o..o + hw].iter().zip(&gy[o..o + hw]) {
                        let xhat = (xv - mean32) * inv32;
                        let gv = if self.relu && xhat * g + b <= 0.0 { 0.0 } else { gv };
                        a += gv * xhat;
                        s += gv;
                    }
                    dg += a as f64;
                    db += s as f64;
                }
                (mean32, inv32, dg, db)
            })
            .collect();
        let len = x.len();
        let mut out = vec![0f32; len + 2 * c];
        let (gx, tail) = out.split_at_mut(len);
        gx.par_chunks_mut(hw).enumerate().for_each(|(pi, gxp)| {
            let ci = pi % c;
            let (mean, inv, dg, db) = per[ci];
            let (g, b) = (gamma[ci], beta[ci]);
            let k = g * inv;
            let (dgm, dbm) = ((dg / m) as f32, (db / m) as f32);
            let o = pi * hw;
            for ((d, &xv), &gv) in gxp.iter_mut().zip(&x[o..o + hw]).zip(&gy[o..o + hw]) {
                let xhat = (xv - mean) * inv;
                let gv = if self.relu && xhat * g + b <= 0.0 { 0.0 } else { gv };
                *d = k * (gv - dbm - xhat * dgm);
            }
        });
        for (ci, &(_, _, dg, db)) in per.iter().enumerate() {
            tail[ci] = dg as f32;
            tail[c + ci] = db as f32;
        }
        Ok((CpuStorage::F32(out), Shape::from(len + 2 * c)))
    }
}

/// Batch normalisation in training mode over (N, H, W) of `x` (N,C,H,W), scaled by `gamma` and shifted by
/// `beta` (both (C)), then a ReLU if `relu`; differentiable in all three. Returns the output and the
/// per-channel batch (mean, biased variance) for the running statistics.
pub fn batch_norm_train(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64, relu: bool) -> Result<(Tensor, Stats)> {
    let (n, c, h, w) = x.dims4()?;
    if gamma.dims() != [c] || beta.dims() != [c] {
        bail!("batch_norm: weight {:?} and bias {:?} for {c} channels", gamma.dims(), beta.dims());
    }
    if !x.device().is_cpu() || x.dtype() != DType::F32 || n * h * w < 2 {
        bail!("batch_norm: cogmap's op needs an f32 CPU tensor with at least 2 values per channel");
    }
    let stats = Arc::new(Mutex::new(None));
    let op = BnTrain { dims: [n, c, h, w], eps, relu, stats: stats.clone() };
    let y = x.contiguous()?.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)?;
    let stats = stats.lock().ok().and_then(|mut s| s.take());
    match stats {
        Some(s) => Ok((y, s)),
        None => bail!("batch_norm: statistics were not recorded"),
    }
}

/// A 2-D batch-norm layer (PyTorch's `BatchNorm2d`: eps 1e-5, momentum 0.1, affine) whose training mode
/// is one fused op ([`batch_norm_train`]) and which can fuse a following ReLU.
#[derive(Clone, Debug)]
pub struct BatchNorm2d {
    gamma: Tensor,
    beta: Tensor,
    running_mean: Var,
    running_var: Var,
    eps: f64,
    momentum: f64,
    relu: bool,
}

impl BatchNorm2d {
    /// A layer from its parameters and running statistics (initial values).
    pub fn new(gamma: Tensor, beta: Tensor, running_mean: Tensor, running_var: Tensor, relu: bool) -> Result<Self> {
        Ok(Self {
            gamma,
            beta,
            running_mean: Var::from_tensor(&running_mean)?,
            running_var: Var::from_tensor(&running_var)?,
            eps: 1e-5,
            momentum: 0.1,
            relu,
        })
    }

    /// A layer over `channels` whose `weight`, `bias`, `running_mean` and `running_var` come from `vb`
    /// (ones, zeros, zeros, ones initially); with `relu` the output passes a ReLU.
    pub fn load(vb: VarBuilder, channels: usize, relu: bool) -> Result<Self> {
        let gamma = vb.get_with_hints(channels, "weight", candle_nn::Init::Const(1.0))?;
        let beta = vb.get_with_hints(channels, "bias", candle_nn::Init::Const(0.0))?;
        let rm = vb.get_with_hints(channels, "running_mean", candle_nn::Init::Const(0.0))?;
        let rv = vb.get_with_hints(channels, "running_var", candle_nn::Init::Const(1.0))?;
        Self::new(gamma, beta, rm, rv, relu)
    }

    /// The running mean (updated by every training-mode forward pass).
    pub fn running_mean(&self) -> &Tensor {
        self.running_mean.as_tensor()
    }

    /// The running (unbiased) variance.
    pub fn running_var(&self) -> &Tensor {
        self.running_var.as_tensor()
    }

    fn forward_eval(&self, x: &Tensor) -> Result<Tensor> {
        let c = self.gamma.dim(0)?;
        let inv = (self.running_var.as_tensor() + self.eps)?.sqrt()?.recip()?;
        let a = (&self.gamma * &inv)?;
        let b = (&self.beta - (self.running_mean.as_tensor() * &a)?)?;
        let y = x.broadcast_mul(&a.reshape((1, c, 1, 1))?)?.broadcast_add(&b.reshape((1, c, 1, 1))?)?;
        if self.relu { y.relu() } else { Ok(y) }
    }
}

impl ModuleT for BatchNorm2d {
    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train {
            return self.forward_eval(x);
        }
        let (n, _, h, w) = x.dims4()?;
        let (y, stats) = batch_norm_train(x, &self.gamma, &self.beta, self.eps, self.relu)?;
        let m = (n * h * w) as f64;
        let dev = x.device();
        let mean = Tensor::from_vec(stats.iter().map(|s| s.0 as f32).collect::<Vec<_>>(), stats.len(), dev)?;
        let var =
            Tensor::from_vec(stats.iter().map(|s| (s.1 * m / (m - 1.0)) as f32).collect::<Vec<_>>(), stats.len(), dev)?;
        let k = self.momentum;
        self.running_mean.set(&((self.running_mean.as_tensor() * (1.0 - k))? + (mean * k)?)?)?;
        self.running_var.set(&((self.running_var.as_tensor() * (1.0 - k))? + (var * k)?)?)?;
        Ok(y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rand_t(rng: &mut ChaCha8Rng, dims: &[usize], lo: f32, hi: f32) -> Tensor {
        let n: usize = dims.iter().product();
        Tensor::from_vec((0..n).map(|_| rng.random_range(lo..hi)).collect::<Vec<f32>>(), dims, &Device::Cpu).unwrap()
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
    }

    #[test]
    fn matches_candle_batch_norm_forward_backward_and_running_stats() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for relu in [false, true] {
            let x = Var::from_tensor(&rand_t(&mut rng, &[4, 3, 5, 6], -1.0, 2.0)).unwrap();
            let g = Var::from_tensor(&rand_t(&mut rng, &[3], 0.5, 1.5)).unwrap();
            let b = Var::from_tensor(&rand_t(&mut rng, &[3], -0.5, 0.5)).unwrap();
            let rm = rand_t(&mut rng, &[3], -0.1, 0.1);
            let rv = rand_t(&mut rng, &[3], 0.9, 1.1);
            let ours =
                BatchNorm2d::new(g.as_tensor().clone(), b.as_tensor().clone(), rm.clone(), rv.clone(), relu).unwrap();
            let theirs =
                candle_nn::BatchNorm::new(3, rm, rv, g.as_tensor().clone(), b.as_tensor().clone(), 1e-5).unwrap();
            let yo = ours.forward_t(&x, true).unwrap();
            let mut yt = theirs.forward_t(&x, true).unwrap();
            if relu {
                yt = yt.relu().unwrap();
            }
            assert!(max_diff(&yo, &yt) < 1e-4);
            assert!(max_diff(ours.running_mean(), theirs.running_mean()) < 1e-5);
            assert!(max_diff(ours.running_var(), theirs.running_var()) < 1e-5);
            let r = rand_t(&mut rng, &[4, 3, 5, 6], -1.0, 1.0);
            let go = (&yo * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let gt = (&yt * &r).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [x.as_tensor(), g.as_tensor(), b.as_tensor()] {
                let e = gt.get(v).unwrap();
                assert!(e.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap() > 1e-2);
                assert!(max_diff(go.get(v).unwrap(), e) < 1e-3, "relu {relu}");
            }
            let ye = ours.forward_t(&x, false).unwrap();
            let mut yte = theirs.forward_t(&x, false).unwrap();
            if relu {
                yte = yte.relu().unwrap();
            }
            assert!(max_diff(&ye, &yte) < 1e-4);
        }
    }
}
