//! Times the parts of the reference net one at a time (development aid).

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var};
use cogmap_models::ops::{self, Conv2dConfig};

fn time<F: FnMut() -> candle_core::Result<()>>(name: &str, mut f: F) -> candle_core::Result<()> {
    for _ in 0..2 {
        f()?;
    }
    let mut v = Vec::new();
    for _ in 0..7 {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    v.sort_by(f64::total_cmp);
    println!("{name:40} {:8.2} ms", v[3]);
    Ok(())
}

fn main() -> candle_core::Result<()> {
    let threads: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(2);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().map_err(candle_core::Error::wrap)?;
    pool.install(|| {
        let dev = Device::Cpu;
        let cfg = Conv2dConfig { padding: 1, stride: 2, ..Default::default() };
        for (n, c, h, oc) in [(32, 3, 64, 32), (32, 32, 32, 64), (32, 64, 16, 64)] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1., (n, c, h, h), &dev)?)?;
            let w = Var::from_tensor(&Tensor::randn(0f32, 0.1, (oc, c, 3, 3), &dev)?)?;
            let b = Var::from_tensor(&Tensor::randn(0f32, 0.1, oc, &dev)?)?;
            time(&format!("ours fwd {c}->{oc} @{h}"), || ops::conv2d(&x, &w, Some(&b), cfg).map(|_| ()))?;
            time(&format!("ours fwd+bwd {c}->{oc} @{h}"), || {
                ops::conv2d(&x, &w, Some(&b), cfg)?.sum_all()?.backward().map(|_| ())
            })?;
            time(&format!("stock fwd {c}->{oc} @{h}"), || x.conv2d(&w, 1, 2, 1, 1).map(|_| ()))?;
            time(&format!("stock fwd+bwd {c}->{oc} @{h}"), || {
                x.conv2d(&w, 1, 2, 1, 1)?.sum_all()?.backward().map(|_| ())
            })?;
        }
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (32, 32, 32, 32), &dev)?)?;
        let bn = candle_nn::BatchNorm::new(
            32,
            Tensor::zeros(32, DType::F32, &dev)?,
            Tensor::ones(32, DType::F32, &dev)?,
            Var::ones(32, DType::F32, &dev)?.as_tensor().clone(),
            Var::zeros(32, DType::F32, &dev)?.as_tensor().clone(),
            1e-5,
        )?;
        use candle_nn::ModuleT;
        time("bn fwd", || bn.forward_t(&x, true).map(|_| ()))?;
        time("bn fwd+bwd", || bn.forward_t(&x, true)?.sum_all()?.backward().map(|_| ()))?;
        time("relu fwd+bwd 32x32x32x32", || x.relu()?.sum_all()?.backward().map(|_| ()))?;
        time("sum fwd+bwd 32x32x32x32", || x.sum_all()?.backward().map(|_| ()))?;
        let y = Var::from_tensor(&Tensor::randn(0f32, 1., (32, 64, 2, 2), &dev)?)?;
        time("ours up+avg+max fwd+bwd", || {
            let z = ops::upsample_nearest2d(&y, 16, 16)?;
            let z = ops::avg_pool2d(&z, 2, 2)?;
            ops::max_pool2d(&z, 2, 2, 0)?.sum_all()?.backward().map(|_| ())
        })?;
        time("stock up+avg+max fwd+bwd", || {
            y.upsample_nearest2d(16, 16)?.avg_pool2d(2)?.max_pool2d(2)?.sum_all()?.backward().map(|_| ())
        })?;
        Ok(())
    })
}
