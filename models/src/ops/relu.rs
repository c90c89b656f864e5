//! ReLU (f32, CPU) as a candle custom op with a one-pass backward.
//!
//! candle's `relu` backward builds a zero tensor, compares the input with it, converts the mask
//! to f32 and multiplies: four passes and three temporaries per activation. Here the backward
//! is one pass over the input and the output gradient. It passes the gradient where the input
//! is at least zero, as candle's does.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::cpu_f32;

/// Elements below which a pass runs on the calling thread.
const PAR_MIN: usize = 1 << 15;

/// `f(a[i])` into a new vector, over rayon's threads for long inputs.
fn map(a: &[f32], f: impl Fn(f32) -> f32 + Sync) -> Vec<f32> {
    if a.len() < PAR_MIN { a.iter().map(|&x| f(x)).collect() } else { a.par_iter().map(|&x| f(x)).collect() }
}

/// `f(a[i], b[i])` into a new vector, over rayon's threads for long inputs.
fn zip_map(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) -> Vec<f32> {
    if a.len() < PAR_MIN {
        a.iter().zip(b).map(|(&x, &y)| f(x, y)).collect()
    } else {
        a.par_iter().zip(b).map(|(&x, &y)| f(x, y)).collect()
    }
}

struct Relu;

impl CustomOp1 for Relu {
    fn name(&self) -> &'static str {
        "cogmap-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l, "relu input")?;
        Ok((CpuStorage::F32(map(x, |v| v.max(0.0))), l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let bwd = ReluBwd { passes: |v| v >= 0.0, what: "relu input" };
        Ok(Some(arg.apply_op2_no_bwd(&grad_res.contiguous()?, &bwd)?))
    }
}

/// A ReLU's input gradient, arguments (`of`, output gradient): the output gradient where
/// `passes(of)`, else zero. `of` is the ReLU's input here, a fused ReLU's output elsewhere.
pub(super) struct ReluBwd<P> {
    /// Whether the gradient passes at this value of the first argument (a function item or a
    /// closure, so that it inlines).
    pub(super) passes: P,
    /// What the first argument is, for errors.
    pub(super) what: &'static str,
}

impl<P: Fn(f32) -> bool + Send + Sync> CustomOp2 for ReluBwd<P> {
    fn name(&self) -> &'static str {
        "cogmap-relu-bwd"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s1, l1, self.what)?;
        let g = cpu_f32(s2, l2, "relu output gradient")?;
        if x.len() != g.len() {
            candle_core::bail!("relu backward: {} values of the {} for {} gradients", x.len(), self.what, g.len());
        }
        Ok((CpuStorage::F32(zip_map(x, g, |v, d| if (self.passes)(v) { d } else { 0.0 })), l1.shape().clone()))
    }
}

/// `max(x, 0)`, differentiable; contiguous f32 CPU tensors take the one-pass op, anything else
/// candle's `relu`.
pub fn relu(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == DType::F32 { x.contiguous()?.apply_op1(Relu) } else { x.relu() }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn relu_and_its_gradient_match_candle() {
        // zeros included: both pass the gradient there; long enough to run on the threads
        for n in [7usize, PAR_MIN + 5] {
            let v: Vec<f32> = (0..n).map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.5).collect();
            assert!(v.contains(&0.0));
            let x = Var::from_vec(v, n, &Device::Cpu).unwrap();
            let r: Vec<f32> = (0..n).map(|i| (i % 5) as f32 + 0.25).collect();
            let r = Tensor::from_vec(r, n, &Device::Cpu).unwrap();
            let ours = relu(&x).unwrap();
            let theirs = x.relu().unwrap();
            assert_eq!(ours.to_vec1::<f32>().unwrap(), theirs.to_vec1::<f32>().unwrap());
            let g_ours = (&ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let g_theirs = (&theirs * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let (a, b) = (g_ours.get(&x).unwrap(), g_theirs.get(&x).unwrap());
            assert_eq!(a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
            assert!(a.to_vec1::<f32>().unwrap().contains(&0.0));
        }
    }

    #[test]
    fn strided_and_f64_inputs_work() {
        let x = Tensor::from_vec(vec![-1.0f32, 2.0, -3.0, 4.0, 5.0, -6.0], (2, 3), &Device::Cpu).unwrap();
        let t = x.t().unwrap();
        assert_eq!(relu(&t).unwrap().to_vec2::<f32>().unwrap(), vec![vec![0.0, 4.0], vec![2.0, 5.0], vec![0.0, 0.0]]);
        let d = x.to_dtype(DType::F64).unwrap();
        assert_eq!(relu(&d).unwrap().to_vec2::<f64>().unwrap(), vec![vec![0.0, 2.0, 0.0], vec![4.0, 5.0, 0.0]]);
    }
}
