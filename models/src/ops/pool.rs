//! Max and average pooling and nearest up-sampling (NCHW, f32, CPU) as candle custom ops.
//!
//! candle 0.11.1's `max_pool2d` backward scales the gradient at the maximum by 1/(k*k); here the whole
//! gradient goes to the (first) maximum of each window, as in PyTorch. candle's nearest up-sampling
//! backward is a grouped convolution (one per channel); here it is a direct scatter-add.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use super::cpu_f32;

/// Sizes of one pooling: input planes `planes` = N*C of h x w, windows of k x k every `stride`
/// (with `pad` implicit padding that never wins a max and is not averaged), output oh x ow.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct PoolGeom {
    dims: [usize; 4],
    k: usize,
    stride: usize,
    pad: usize,
    oh: usize,
    ow: usize,
}

impl PoolGeom {
    fn new(x: &Tensor, k: usize, stride: usize, pad: usize, what: &str) -> Result<Self> {
        let (n, c, h, w) = x.dims4()?;
        if k == 0 || stride == 0 || 2 * pad > k || h + 2 * pad < k || w + 2 * pad < k {
            bail!("{what}: kernel {k}, stride {stride}, padding {pad} do not fit an input of {h}x{w}");
        }
        let oh = (h + 2 * pad - k) / stride + 1;
        let ow = (w + 2 * pad - k) / stride + 1;
        Ok(Self { dims: [n, c, h, w], k, stride, pad, oh, ow })
    }

    fn in_plane(&self) -> usize {
        self.dims[2] * self.dims[3]
    }

    fn out_plane(&self) -> usize {
        self.oh * self.ow
    }

    fn out_shape(&self) -> Shape {
        Shape::from((self.dims[0], self.dims[1], self.oh, self.ow))
    }

    /// The input rows (or columns) `lo..hi` under the window at output position `o`.
    fn window(&self, o: usize, len: usize) -> (usize, usize) {
        let start = (o * self.stride) as isize - self.pad as isize;
        let lo = start.max(0) as usize;
        let hi = ((start + self.k as isize) as usize).min(len);
        (lo, hi)
    }

    /// For every output position of one plane, the flat index (within the plane) of its first maximum.
    fn argmax(&self, x: &[f32], mut f: impl FnMut(usize, usize)) {
        let (h, w) = (self.dims[2], self.dims[3]);
        for oy in 0..self.oh {
            let (y0, y1) = self.window(oy, h);
            for ox in 0..self.ow {
                let (x0, x1) = self.window(ox, w);
                let mut best = y0 * w + x0;
                let mut best_v = f32::NEG_INFINITY;
                for iy in y0..y1 {
                    for (ix, &v) in x[iy * w + x0..iy * w + x1].iter().enumerate() {
                        if v > best_v || (v.is_nan() && !best_v.is_nan()) {
                            best_v = v;
                            best = iy * w + x0 + ix;
                        }
                    }
                }
                f(oy * self.ow + ox, best);
            }
        }
    }
}

fn check_fast(x: &Tensor, what: &str) -> Result<()> {
    if !x.device().is_cpu() || x.dtype() != DType::F32 {
        bail!("{what}: cogmap's op needs an f32 CPU tensor, got {:?} on {:?}", x.dtype(), x.device());
    }
    Ok(())
}

struct MaxPool {
    g: PoolGeom,
}

impl CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "cogmap-max-pool2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l, "max_pool2d input")?;
        let g = self.g;
        let mut out = vec![0f32; g.dims[0] * g.dims[1] * g.out_plane()];
        out.par_chunks_mut(g.out_plane()).zip(x.par_chunks(g.in_plane())).for_each(|(o, xp)| {
            g.argmax(xp, |oi, ii| o[oi] = xp[ii]);
        });
        Ok((CpuStorage::F32(out), g.out_shape()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, gy: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(&gy.contiguous()?, &MaxPoolBwd { g: self.g })?))
    }
}

struct MaxPoolBwd {
    g: PoolGeom,
}

impl CustomOp2 for MaxPoolBwd {
    fn name(&self) -> &'static str {
        "cogmap-max-pool2d-bwd"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s1, l1, "max_pool2d input")?;
        let gy = cpu_f32(s2, l2, "max_pool2d output gradient")?;
        let g = self.g;
        let mut gx = vec![0f32; x.len()];
        gx.par_chunks_mut(g.in_plane()).zip(x.par_chunks(g.in_plane())).zip(gy.par_chunks(g.out_plane())).for_each(
            |((gxp, xp), gyp)| {
                g.argmax(xp, |oi, ii| gxp[ii] += gyp[oi]);
            },
        );
        Ok((CpuStorage::F32(gx), Shape::from(&g.dims)))
    }
}

/// Max pooling over k x k windows every `stride`, with `padding` that never wins; the gradient goes
/// entirely to the first maximum of each window (PyTorch's semantics).
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let g = PoolGeom::new(x, kernel, stride, padding, "max_pool2d")?;
    check_fast(x, "max_pool2d")?;
    x.contiguous()?.apply_op1(MaxPool { g })
}

struct AvgPool {
    g: PoolGeom,
}

impl CustomOp1 for AvgPool {
    fn name(&self) -> &'static str {
        "cogmap-avg-pool2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l, "avg_pool2d input")?;
        let g = self.g;
        let (h, w) = (g.dims[2], g.dims[3]);
        let scale = 1.0 / (g.k * g.k) as f32;
        let mut out = vec![0f32; g.dims[0] * g.dims[1] * g.out_plane()];
        out.par_chunks_mut(g.out_plane()).zip(x.par_chunks(g.in_plane())).for_each(|(o, xp)| {
            for oy in 0..g.oh {
                let (y0, y1) = g.window(oy, h);
                for ox in 0..g.ow {
                    let (x0, x1) = g.window(ox, w);
                    let s: f32 = (y0..y1).map(|iy| xp[iy * w + x0..iy * w + x1].iter().sum::<f32>()).sum();
                    o[oy * g.ow + ox] = s * scale;
                }
            }
        });
        Ok((CpuStorage::F32(out), g.out_shape()))
    }

    fn bwd(&self, _x: &Tensor, _res: &Tensor, gy: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(gy.contiguous()?.apply_op1_no_bwd(&AvgPoolBwd { g: self.g })?))
    }
}

struct AvgPoolBwd {
    g: PoolGeom,
}

impl CustomOp1 for AvgPoolBwd {
    fn name(&self) -> &'static str {
        "cogmap-avg-pool2d-bwd"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let gy = cpu_f32(s, l, "avg_pool2d output gradient")?;
        let g = self.g;
        let (h, w) = (g.dims[2], g.dims[3]);
        let scale = 1.0 / (g.k * g.k) as f32;
        let mut gx = vec![0f32; g.dims[0] * g.dims[1] * g.in_plane()];
        gx.par_chunks_mut(g.in_plane()).zip(gy.par_chunks(g.out_plane())).for_each(|(gxp, gyp)| {
            for oy in 0..g.oh {
                let (y0, y1) = g.window(oy, h);
                for ox in 0..g.ow {
                    let (x0, x1) = g.window(ox, w);
                    let v = gyp[oy * g.ow + ox] * scale;
                    for iy in y0..y1 {
                        for d in &mut gxp[iy * w + x0..iy * w + x1] {
                            *d += v;
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(gx), Shape::from(&g.dims)))
    }
}

/// Average pooling over k x k windows every `stride` (no padding), with its backward for any stride.
pub fn avg_pool2d(x: &Tensor, kernel: usize, stride: usize) -> Result<Tensor> {
    let g = PoolGeom::new(x, kernel, stride, 0, "avg_pool2d")?;
    check_fast(x, "avg_pool2d")?;
    x.contiguous()?.apply_op1(AvgPool { g })
}

/// Sizes of a nearest up-sampling from h x w to oh x ow, over `planes` = N*C planes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct UpGeom {
    dims: [usize; 4],
    oh: usize,
    ow: usize,
}

impl UpGeom {
    /// The source index of output index `o` along a dimension of `len` up-sampled to `out`
    /// (`floor(o * len / out)`, PyTorch's and candle's `nearest`).
    fn src(o: usize, len: usize, out: usize) -> usize {
        (o * len / out).min(len - 1)
    }

    fn for_each(&self, mut f: impl FnMut(usize, usize)) {
        let (h, w) = (self.dims[2], self.dims[3]);
        let xs: Vec<usize> = (0..self.ow).map(|ox| Self::src(ox, w, self.ow)).collect();
        for oy in 0..self.oh {
            let iy = Self::src(oy, h, self.oh);
            for (ox, &ix) in xs.iter().enumerate() {
                f(oy * self.ow + ox, iy * w + ix);
            }
        }
    }
}

struct UpsampleNearest {
    g: UpGeom,
}

impl CustomOp1 for UpsampleNearest {
    fn name(&self) -> &'static str {
        "cogmap-upsample-nearest2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l, "upsample_nearest2d input")?;
        let g = self.g;
        let (ip, op) = (g.dims[2] * g.dims[3], g.oh * g.ow);
        let mut out = vec![0f32; g.dims[0] * g.dims[1] * op];
        out.par_chunks_mut(op).zip(x.par_chunks(ip)).for_each(|(o, xp)| g.for_each(|oi, ii| o[oi] = xp[ii]));
        Ok((CpuStorage::F32(out), Shape::from((g.dims[0], g.dims[1], g.oh, g.ow))))
    }

    fn bwd(&self, _x: &Tensor, _res: &Tensor, gy: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(gy.contiguous()?.apply_op1_no_bwd(&UpsampleNearestBwd { g: self.g })?))
    }
}

struct UpsampleNearestBwd {
    g: UpGeom,
}

impl CustomOp1 for UpsampleNearestBwd {
    fn name(&self) -> &'static str {
        "cogmap-upsample-nearest2d-bwd"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let gy = cpu_f32(s, l, "upsample_nearest2d output gradient")?;
        let g = self.g;
        let (ip, op) = (g.dims[2] * g.dims[3], g.oh * g.ow);
        let mut gx = vec![0f32; g.dims[0] * g.dims[1] * ip];
        gx.par_chunks_mut(ip).zip(gy.par_chunks(op)).for_each(|(gxp, gyp)| g.for_each(|oi, ii| gxp[ii] += gyp[oi]));
        Ok((CpuStorage::F32(gx), Shape::from(&g.dims)))
    }
}

/// Nearest-neighbour resize of `x` (N,C,H,W) to (N,C,oh,ow), any factor (also shrinking), with a
/// scatter-add backward.
pub fn upsample_nearest2d(x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    if h == 0 || w == 0 || oh == 0 || ow == 0 {
        bail!("upsample_nearest2d: cannot resize {h}x{w} to {oh}x{ow}");
    }
    check_fast(x, "upsample_nearest2d")?;
    x.contiguous()?.apply_op1(UpsampleNearest { g: UpGeom { dims: [n, c, h, w], oh, ow } })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use rand::{Rng, SeedableRng, seq::SliceRandom};
    use rand_chacha::ChaCha8Rng;

    /// A tensor of distinct values (a shuffled ramp), so that every max is unique.
    fn distinct(rng: &mut ChaCha8Rng, dims: &[usize]) -> Tensor {
        let n: usize = dims.iter().product();
        let mut v: Vec<f32> = (0..n).map(|i| i as f32 * 0.1 - 3.0).collect();
        v.shuffle(rng);
        Tensor::from_vec(v, dims, &Device::Cpu).unwrap()
    }

    fn vec(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1().unwrap()
    }

    #[test]
    fn max_pool_gradient_is_one_at_the_argmax() {
        let x = Var::from_tensor(
            &Tensor::from_vec(
                vec![1f32, 5., 2., 0., 3., 4., 9., 8., -1., -2., -3., -4., -5., -0.5, -6., -7.],
                (1, 1, 4, 4),
                &Device::Cpu,
            )
            .unwrap(),
        )
        .unwrap();
        let y = max_pool2d(&x, 2, 2, 0).unwrap();
        assert_eq!(vec(&y), [5., 9., -0.5, -3.]);
        let g = y.sum_all().unwrap().backward().unwrap();
        let expect = [0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 1., 0., 0., 1., 0., 0.];
        assert_eq!(vec(g.get(&x).unwrap()), expect);
        // candle 0.11.1 gives 0.25 there; this pins the correct value.
        let stock = x.max_pool2d(2).unwrap().sum_all().unwrap().backward().unwrap();
        assert_ne!(vec(stock.get(&x).unwrap()), expect);
    }

    #[test]
    fn forwards_match_candle() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let x = distinct(&mut rng, &[2, 3, 8, 6]);
        assert_eq!(vec(&max_pool2d(&x, 2, 2, 0).unwrap()), vec(&x.max_pool2d(2).unwrap()));
        assert_eq!(vec(&max_pool2d(&x, 3, 2, 0).unwrap()), vec(&x.max_pool2d_with_stride(3, 2).unwrap()));
        let a = vec(&avg_pool2d(&x, 2, 2).unwrap());
        let b = vec(&x.avg_pool2d(2).unwrap());
        assert!(a.iter().zip(&b).all(|(p, q)| (p - q).abs() < 1e-5));
        for (oh, ow) in [(16, 12), (24, 18), (5, 7), (3, 3)] {
            assert_eq!(vec(&upsample_nearest2d(&x, oh, ow).unwrap()), vec(&x.upsample_nearest2d(oh, ow).unwrap()));
        }
        assert!(max_pool2d(&x, 9, 1, 0).is_err());
        assert!(max_pool2d(&x, 2, 2, 2).is_err());
    }

    #[test]
    fn gradients_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let x = distinct(&mut rng, &[1, 2, 7, 6]);
        type Op = fn(&Tensor) -> Result<Tensor>;
        let ops: [(&str, Op); 5] = [
            ("max 2/2", |t| max_pool2d(t, 2, 2, 0)),
            ("max 3/2 pad 1", |t| max_pool2d(t, 3, 2, 1)),
            ("avg 3/2", |t| avg_pool2d(t, 3, 2)),
            ("up 14x15", |t| upsample_nearest2d(t, 14, 15)),
            ("down 4x3", |t| upsample_nearest2d(t, 4, 3)),
        ];
        for (name, op) in ops {
            let xv = Var::from_tensor(&x).unwrap();
            let y = op(&xv).unwrap();
            let r: Vec<f32> = (0..y.elem_count()).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let r = Tensor::from_vec(r, y.dims(), &Device::Cpu).unwrap();
            let analytic = vec((&y * &r).unwrap().sum_all().unwrap().backward().unwrap().get(&xv).unwrap());
            assert!(analytic.iter().any(|v| v.abs() > 0.05), "{name}");
            let base = vec(&x);
            // Values are 0.1 apart, so a 0.02 step never changes which element is a window's max.
            let eps = 0.02f32;
            for (i, &a) in analytic.iter().enumerate() {
                let f = |d: f32| {
                    let mut v = base.clone();
                    v[i] += d;
                    let t = Tensor::from_vec(v, x.dims(), &Device::Cpu).unwrap();
                    let y = op(&t).unwrap().to_dtype(DType::F64).unwrap();
                    (y * r.to_dtype(DType::F64).unwrap()).unwrap().sum_all().unwrap().to_scalar::<f64>().unwrap()
                };
                let numeric = (f(eps) - f(-eps)) / (2.0 * eps as f64);
                assert!((numeric - a as f64).abs() < 1e-3, "{name} index {i}: {a} vs {numeric}");
            }
        }
    }
}
