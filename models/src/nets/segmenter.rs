//! The semantic segmenter (thesis §3.3): a DeepLabv3+-style encoder-decoder, scaled for CPUs.
//!
//! Encoder: 3 strided stages (stem, low-level, middle; each a strided 3x3 conv + batch norm + a
//! residual block) to output stride 8, then a dilated stage (rate 2) at the same resolution.
//! ASPP: a 1x1 conv, 3 dilated 3x3 convs and an image-pooling branch (global average, 1x1 conv,
//! broadcast back), concatenated and projected by a 1x1 conv. Decoder: the ASPP output up-sampled
//! x2 to stride 4, concatenated with the 1x1-projected low-level feature (stride 4), a 3x3 conv,
//! per-pixel logits, nearest up-sampling x4 to the input size. (DeepLabv3+ up-samples bilinearly;
//! cogmap's fast ops have nearest up-sampling, and the 3x3 conv after the first up-sampling smooths
//! it.)

use candle_core::{DType, Result, Tensor, bail};
use candle_nn::{Module, VarBuilder};
use serde::{Deserialize, Serialize};

use super::{ConvBn, Network, ResBlock, conv};
use crate::ops::{Conv2d, upsample_nearest2d};

/// Sizes of the [`Segmenter`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmenterConfig {
    /// Semantic classes (the simulator's categories; 39 in cogmap).
    pub num_classes: usize,
    /// Channels of the 4 encoder stages: stem (stride 2), low-level (stride 4, the skip), middle
    /// (stride 8) and dilated (stride 8, rate 2).
    pub encoder_channels: [usize; 4],
    /// Dilation rates of the 3 dilated ASPP branches (DeepLab's 6/12/18 scaled to an 8x8 map).
    pub aspp_rates: [usize; 3],
    /// Channels of every ASPP branch and of its projection.
    pub aspp_channels: usize,
    /// Channels of the projected low-level skip feature.
    pub skip_channels: usize,
    /// Channels of the decoder's 3x3 conv.
    pub decoder_channels: usize,
}

impl Default for SegmenterConfig {
    fn default() -> Self {
        Self {
            num_classes: super::COGMAP_CLASSES,
            encoder_channels: [16, 24, 48, 64],
            aspp_rates: [2, 4, 6],
            aspp_channels: 32,
            skip_channels: 12,
            decoder_channels: 32,
        }
    }
}

impl SegmenterConfig {
    /// A tiny configuration for tests.
    pub fn tiny(num_classes: usize) -> Self {
        Self {
            num_classes,
            encoder_channels: [8, 8, 8, 8],
            aspp_rates: [1, 2, 3],
            aspp_channels: 8,
            skip_channels: 4,
            decoder_channels: 8,
        }
    }

    fn validate(&self) -> Result<()> {
        let sizes = [self.num_classes, self.aspp_channels, self.skip_channels, self.decoder_channels];
        if self.encoder_channels.contains(&0) || self.aspp_rates.contains(&0) || sizes.contains(&0) {
            bail!("segmenter: every channel count and rate must be positive");
        }
        Ok(())
    }
}

#[derive(Clone, Debug)]
struct Stage {
    down: ConvBn,
    res: ResBlock,
}

impl Stage {
    fn new(vb: VarBuilder, ic: usize, oc: usize) -> Result<Self> {
        Ok(Self { down: ConvBn::new(vb.pp("down"), ic, oc, 3, 2, 1, true)?, res: ResBlock::new(vb.pp("res"), oc)? })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.res.forward_t(&self.down.forward_t(x, train)?, train)
    }
}

/// The segmenter: (B, 3, H, W) images in [0, 1] (H and W divisible by 8, and H/8 and W/8 larger
/// than every dilation rate) to (B, classes, H, W) logits.
#[derive(Clone, Debug)]
pub struct Segmenter {
    cfg: SegmenterConfig,
    stem: Stage,
    low: Stage,
    mid: Stage,
    dilated: [ConvBn; 2],
    aspp_1x1: ConvBn,
    aspp_dilated: Vec<ConvBn>,
    aspp_pool: Conv2d,
    aspp_proj: ConvBn,
    skip: ConvBn,
    decoder: ConvBn,
    head: Conv2d,
}

impl Segmenter {
    /// Builds the segmenter (refuses an inconsistent configuration).
    pub fn new(vb: VarBuilder, cfg: &SegmenterConfig) -> Result<Self> {
        cfg.validate()?;
        let [c0, c1, c2, c3] = cfg.encoder_channels;
        let a = cfg.aspp_channels;
        let enc = vb.pp("encoder");
        let dilated = [
            ConvBn::new(enc.pp("dilated.0"), c2, c3, 3, 1, 2, true)?,
            ConvBn::new(enc.pp("dilated.1"), c3, c3, 3, 1, 2, true)?,
        ];
        let aspp = vb.pp("aspp");
        let aspp_dilated = cfg
            .aspp_rates
            .iter()
            .enumerate()
            .map(|(i, &rate)| ConvBn::new(aspp.pp(format!("dilated.{i}")), c3, a, 3, 1, rate, true))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            stem: Stage::new(enc.pp("stem"), 3, c0)?,
            low: Stage::new(enc.pp("low"), c0, c1)?,
            mid: Stage::new(enc.pp("mid"), c1, c2)?,
            dilated,
            aspp_1x1: ConvBn::new(aspp.pp("1x1"), c3, a, 1, 1, 1, true)?,
            aspp_dilated,
            aspp_pool: conv(aspp.pp("pool"), c3, a, 1, 1, 1, true)?,
            aspp_proj: ConvBn::new(aspp.pp("proj"), 5 * a, a, 1, 1, 1, true)?,
            skip: ConvBn::new(vb.pp("decoder.skip"), c1, cfg.skip_channels, 1, 1, 1, true)?,
            decoder: ConvBn::new(vb.pp("decoder.conv"), a + cfg.skip_channels, cfg.decoder_channels, 3, 1, 1, true)?,
            head: conv(vb.pp("head"), cfg.decoder_channels, cfg.num_classes, 1, 1, 1, true)?,
        })
    }

    /// Per-pixel logits (B, classes, H, W) of `images` (B, 3, H, W); `train` uses batch statistics
    /// in the batch norms (and updates the running ones).
    pub fn forward_t(&self, images: &Tensor, train: bool) -> Result<Tensor> {
        let (b, c, h, w) = images.dims4()?;
        if c != 3 || h == 0 || w == 0 || !h.is_multiple_of(8) || !w.is_multiple_of(8) {
            bail!("segmenter: input {:?}, expected (B, 3, H, W) with H and W divisible by 8", images.dims());
        }
        let rate = self.cfg.aspp_rates.iter().copied().max().unwrap_or(1).max(2);
        if h / 8 <= rate || w / 8 <= rate {
            bail!(
                "segmenter: a {h}x{w} input gives a {}x{} map at stride 8, too small for dilation rate {rate}",
                h / 8,
                w / 8
            );
        }
        let x = self.stem.forward_t(&(images - 0.5)?, train)?;
        let low = self.low.forward_t(&x, train)?;
        let x = self.mid.forward_t(&low, train)?;
        let x = self.dilated[1].forward_t(&self.dilated[0].forward_t(&x, train)?, train)?;
        let (_, _, fh, fw) = x.dims4()?;
        let mut branches = vec![self.aspp_1x1.forward_t(&x, train)?];
        for d in &self.aspp_dilated {
            branches.push(d.forward_t(&x, train)?);
        }
        let pooled = self.aspp_pool.forward(&x.mean_keepdim((2, 3))?)?.relu()?;
        branches.push(pooled.broadcast_as((b, self.cfg.aspp_channels, fh, fw))?.contiguous()?);
        let x = self.aspp_proj.forward_t(&Tensor::cat(&branches, 1)?, train)?;
        let (_, _, lh, lw) = low.dims4()?;
        let x = upsample_nearest2d(&x, lh, lw)?;
        let skip = self.skip.forward_t(&low, train)?;
        let x = self.decoder.forward_t(&Tensor::cat(&[x, skip], 1)?, train)?;
        upsample_nearest2d(&self.head.forward(&x)?, h, w)
    }
}

/// The target attention mask (B, 1, H, W) f32 of segmentation logits (B, K, H, W): 1 where the
/// predicted class is `target`.
pub fn attention_mask(logits: &Tensor, target: u32) -> Result<Tensor> {
    logits.argmax_keepdim(1)?.eq(target)?.to_dtype(DType::F32)
}

impl Network for Segmenter {
    type Config = SegmenterConfig;
    const KIND: &'static str = "segmenter";

    fn build(vb: VarBuilder, cfg: &SegmenterConfig) -> Result<Self> {
        Self::new(vb, cfg)
    }

    fn config(&self) -> &SegmenterConfig {
        &self.cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::{Confusion, pixel_cross_entropy};
    use crate::nets::Model;
    use crate::nets::test_util::{overfit, var_bytes};
    use candle_core::Device;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn images(b: usize, s: usize, seed: u64) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..b * 3 * s * s).map(|_| rng.random::<f32>()).collect();
        Tensor::from_vec(v, (b, 3, s, s), &Device::Cpu).unwrap()
    }

    #[test]
    fn output_shapes_default_and_tiny() {
        let m = Model::<Segmenter>::new(&SegmenterConfig::default(), 1, &Device::Cpu).unwrap();
        for train in [false, true] {
            assert_eq!(m.net.forward_t(&images(2, 64, 0), train).unwrap().dims(), [2, 39, 64, 64]);
        }
        let m = Model::<Segmenter>::new(&SegmenterConfig::tiny(5), 1, &Device::Cpu).unwrap();
        let y = m.net.forward_t(&images(2, 32, 0), true).unwrap();
        assert_eq!(y.dims(), [2, 5, 32, 32]);
        let mask = attention_mask(&y, 2).unwrap();
        assert_eq!(mask.dims(), [2, 1, 32, 32]);
        assert!(m.net.forward_t(&images(1, 12, 0), false).is_err());
        assert!(m.net.forward_t(&images(1, 24, 0), false).is_err(), "3x3 map, rate 3");
    }

    #[test]
    fn overfits_a_tiny_batch() {
        let cfg = SegmenterConfig::tiny(4);
        let m = Model::<Segmenter>::new(&cfg, 3, &Device::Cpu).unwrap();
        let x = images(2, 32, 1);
        // Blocky labels (4 x 4 regions), as objects are, which a stride-4 decoder can represent.
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let blocks: Vec<u32> = (0..2 * 64).map(|_| rng.random_range(0..4)).collect();
        let labels: Vec<u32> = (0..2 * 1024)
            .map(|i| {
                let (n, y, x) = (i / 1024, (i % 1024) / 32, i % 32);
                blocks[n * 64 + (y / 4) * 8 + x / 4]
            })
            .collect();
        let labels = Tensor::from_vec(labels, (2, 32, 32), &Device::Cpu).unwrap();
        let (first, best) = overfit(m.varmap(), 1e-2, 200, || {
            pixel_cross_entropy(&m.net.forward_t(&x, true).unwrap(), &labels, None).unwrap()
        });
        assert!(best < 0.1 * first, "loss {first} -> {best}");
        let mut c = Confusion::new(4);
        c.add_logits(&m.net.forward_t(&x, true).unwrap(), &labels, None).unwrap();
        assert!(c.mean_iou() > 0.8, "{}", c.mean_iou());
    }

    #[test]
    fn checkpoint_round_trip_and_refusal() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("segmenter.safetensors");
        let cfg = SegmenterConfig::tiny(5);
        let a = Model::<Segmenter>::new(&cfg, 5, &Device::Cpu).unwrap();
        // A training pass moves the running statistics, which the checkpoint must carry.
        a.net.forward_t(&images(2, 32, 3), true).unwrap();
        a.save(&path).unwrap();
        let b = Model::<Segmenter>::new(&cfg, 6, &Device::Cpu).unwrap();
        b.load(&path).unwrap();
        assert_eq!(var_bytes(a.varmap()), var_bytes(b.varmap()));
        let x = images(1, 32, 4);
        let ya = a.net.forward_t(&x, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let yb = b.net.forward_t(&x, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(ya, yb);
        let other = Model::<Segmenter>::new(&SegmenterConfig::tiny(6), 5, &Device::Cpu).unwrap();
        let err = other.load(&path).unwrap_err().to_string();
        assert!(err.contains("configuration differs at `/num_classes`"), "{err}");
    }
}
