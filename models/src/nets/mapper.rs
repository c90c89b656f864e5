//! The cognitive mapper (thesis §3.2, after Pan et al. 2019): 4 cross-view RGB images to the
//! egocentric 2-channel (occupied, free) top-down map.
//!
//! One shared-weight ResNet-style encoder (strided conv + batch norm + residual block per stage)
//! encodes each view; the 4 feature maps are summed, pass 2 fully connected layers and are
//! reshaped back to the feature map's size; a spatial-pyramid-pooling decoder (average pooling at
//! several bin counts, 1x1 conv, nearest up-sampling, concatenation) is followed by up-sampling
//! stages to the output map. The thesis's ResNet-50 is scaled down to a few thousand channels in
//! all, for CPUs.

use candle_core::{Result, Tensor, bail};
use candle_nn::{Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};

use super::{ConvBn, Network, ResBlock, conv};
use crate::ops::{Conv2d, avg_pool2d, upsample_nearest2d};

/// Output channel of the occupied class (the thesis's first channel).
pub const OCCUPIED: u32 = 0;
/// Output channel of the free class (the thesis's second channel).
pub const FREE: u32 = 1;

/// How the encoded views are combined before the fully connected layers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViewFusion {
    /// Sum the 4 feature maps. The sum is symmetric in the views, so the network cannot tell
    /// which view saw an obstacle (ahead or behind); kept for configurations written before
    /// [`ViewFusion::Concat`].
    Sum,
    /// Concatenate them, so that the first fully connected layer is a per-view linear view
    /// transformer followed by the sum (Pan et al. 2019): each view keeps its direction.
    Concat,
}

impl ViewFusion {
    /// The fusion of configurations that do not name one (written when only `Sum` existed).
    fn legacy() -> Self {
        Self::Sum
    }
}

/// Sizes of the [`Mapper`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapperConfig {
    /// Cross views per sample (front, right, back, left).
    pub views: usize,
    /// Side of each square RGB view in pixels; divisible by 2^(number of encoder stages).
    pub image_size: usize,
    /// Channels of each encoder stage; each stage halves the resolution (strided 3x3 conv) and
    /// adds one residual block.
    pub encoder_channels: Vec<usize>,
    /// How the views' features are combined before the fully connected layers.
    #[serde(default = "ViewFusion::legacy")]
    pub view_fusion: ViewFusion,
    /// Width of the first fully connected layer (the second restores the feature map's size).
    pub fc_hidden: usize,
    /// Bin counts of the spatial pyramid pooling (each divides the bottleneck side
    /// `image_size / 2^stages`).
    pub spp_bins: Vec<usize>,
    /// Channels of each pyramid level after its 1x1 conv.
    pub spp_channels: usize,
    /// Channels of each decoder up-sampling stage (nearest x2 + 3x3 conv); their count is
    /// log2(`map_size` / bottleneck side).
    pub decoder_channels: Vec<usize>,
    /// Cells per side of the output map (`cogmap_sim::topdown` free-space map `cells`).
    pub map_size: usize,
    /// Metres covered by the output map's side (the free-space map's `extent`); documents which
    /// ground truth the network was trained on, not used by the computation.
    pub map_extent_m: f32,
}

impl Default for MapperConfig {
    fn default() -> Self {
        Self {
            views: 4,
            image_size: 64,
            encoder_channels: vec![16, 32, 48, 64],
            view_fusion: ViewFusion::Concat,
            fc_hidden: 256,
            spp_bins: vec![1, 2, 4],
            spp_channels: 16,
            decoder_channels: vec![48, 32, 16],
            map_size: 32,
            map_extent_m: 3.2,
        }
    }
}

impl MapperConfig {
    /// A tiny configuration for tests (16 x 16 views, 8 x 8 map).
    pub fn tiny() -> Self {
        Self {
            views: 4,
            image_size: 16,
            encoder_channels: vec![8, 8],
            view_fusion: ViewFusion::Concat,
            fc_hidden: 32,
            spp_bins: vec![1, 2],
            spp_channels: 4,
            decoder_channels: vec![8],
            map_size: 8,
            map_extent_m: 3.2,
        }
    }

    /// Side of the bottleneck feature map.
    pub fn bottleneck(&self) -> usize {
        self.image_size >> self.encoder_channels.len()
    }

    fn validate(&self) -> Result<()> {
        let stages = self.encoder_channels.len();
        if self.views == 0 || stages == 0 || self.encoder_channels.contains(&0) || self.fc_hidden == 0 {
            bail!("mapper: views, encoder stages, their channels and fc_hidden must be positive");
        }
        if self.image_size == 0 || !self.image_size.is_multiple_of(1 << stages) {
            bail!("mapper: image_size {} is not divisible by 2^{stages}", self.image_size);
        }
        let b = self.bottleneck();
        if let Some(bad) = self.spp_bins.iter().find(|&&n| n == 0 || !b.is_multiple_of(n)) {
            bail!("mapper: spp bin count {bad} does not divide the {b}x{b} bottleneck");
        }
        if self.spp_channels == 0 && !self.spp_bins.is_empty() {
            bail!("mapper: spp_channels must be positive");
        }
        let up = b << self.decoder_channels.len();
        if up != self.map_size || self.decoder_channels.contains(&0) {
            bail!(
                "mapper: {} decoder stages take the {b}x{b} bottleneck to {up}x{up}, not map_size {}",
                self.decoder_channels.len(),
                self.map_size
            );
        }
        Ok(())
    }
}

/// The free-space class index of each cell of a `cogmap_sim::topdown::free_space_map` (1 occupied,
/// 0 free) in the mapper's channel order ([`OCCUPIED`], [`FREE`]).
pub fn labels_from_topdown(map: &[u8]) -> Vec<u32> {
    map.iter().map(|&b| if b != 0 { OCCUPIED } else { FREE }).collect()
}

#[derive(Clone, Debug)]
struct Stage {
    down: ConvBn,
    res: ResBlock,
}

/// The cognitive mapper: (B, views, 3, H, W) images in [0, 1] to (B, 2, map, map) logits.
#[derive(Clone, Debug)]
pub struct Mapper {
    cfg: MapperConfig,
    stages: Vec<Stage>,
    fc1: Linear,
    fc2: Linear,
    spp: Vec<(usize, Conv2d)>,
    fuse: ConvBn,
    ups: Vec<ConvBn>,
    head: Conv2d,
}

impl Mapper {
    /// Builds the mapper (refuses an inconsistent configuration).
    pub fn new(vb: VarBuilder, cfg: &MapperConfig) -> Result<Self> {
        cfg.validate()?;
        let mut stages = Vec::new();
        let mut c = 3;
        for (i, &oc) in cfg.encoder_channels.iter().enumerate() {
            let vb = vb.pp(format!("encoder.{i}"));
            stages.push(Stage {
                down: ConvBn::new(vb.pp("down"), c, oc, 3, 2, 1, true)?,
                res: ResBlock::new(vb.pp("res"), oc)?,
            });
            c = oc;
        }
        let b = cfg.bottleneck();
        let flat = c * b * b;
        let fused = match cfg.view_fusion {
            ViewFusion::Sum => flat,
            ViewFusion::Concat => cfg.views * flat,
        };
        let fc1 = candle_nn::linear(fused, cfg.fc_hidden, vb.pp("fc1"))?;
        let fc2 = candle_nn::linear(cfg.fc_hidden, flat, vb.pp("fc2"))?;
        let mut spp = Vec::new();
        for (i, &bins) in cfg.spp_bins.iter().enumerate() {
            spp.push((bins, conv(vb.pp(format!("spp.{i}")), c, cfg.spp_channels, 1, 1, 1, true)?));
        }
        let fused_in = c + cfg.spp_bins.len() * cfg.spp_channels;
        let mut dc = cfg.decoder_channels.first().copied().unwrap_or(c);
        let fuse = ConvBn::new(vb.pp("spp_fuse"), fused_in, dc, 3, 1, 1, true)?;
        let mut ups = Vec::new();
        for (i, &oc) in cfg.decoder_channels.iter().enumerate() {
            ups.push(ConvBn::new(vb.pp(format!("decoder.{i}")), dc, oc, 3, 1, 1, true)?);
            dc = oc;
        }
        let head = conv(vb.pp("head"), dc, 2, 1, 1, 1, true)?;
        Ok(Self { cfg: cfg.clone(), stages, fc1, fc2, spp, fuse, ups, head })
    }

    /// Logits (B, 2, map, map) over ([`OCCUPIED`], [`FREE`]) of `views` (B, views, 3, H, W);
    /// `train` uses batch statistics in the batch norms (and updates the running ones).
    pub fn forward_t(&self, views: &Tensor, train: bool) -> Result<Tensor> {
        let cfg = &self.cfg;
        let (b, v, c, h, w) = views.dims5()?;
        if v != cfg.views || c != 3 || h != cfg.image_size || w != cfg.image_size {
            bail!("mapper: input {:?}, expected (B, {}, 3, {s}, {s})", views.dims(), cfg.views, s = cfg.image_size);
        }
        let mut x = (views.reshape((b * v, c, h, w))? - 0.5)?;
        for s in &self.stages {
            x = s.res.forward_t(&s.down.forward_t(&x, train)?, train)?;
        }
        let (_, fc, fh, fw) = x.dims4()?;
        let x = match cfg.view_fusion {
            ViewFusion::Sum => x.reshape((b, v, fc, fh, fw))?.sum(1)?.flatten_from(1)?,
            ViewFusion::Concat => x.reshape((b, v * fc * fh * fw))?,
        };
        let x = self.fc1.forward(&x)?.relu()?;
        let x = self.fc2.forward(&x)?.relu()?.reshape((b, fc, fh, fw))?;
        let mut levels = vec![x.clone()];
        for (bins, proj) in &self.spp {
            let k = fh / bins;
            let pooled = if k == 1 { x.clone() } else { avg_pool2d(&x, k, k)? };
            let p = proj.forward(&pooled)?.relu()?;
            levels.push(if k == 1 { p } else { upsample_nearest2d(&p, fh, fw)? });
        }
        let mut y = self.fuse.forward_t(&Tensor::cat(&levels, 1)?, train)?;
        for up in &self.ups {
            let (_, _, uh, uw) = y.dims4()?;
            y = up.forward_t(&upsample_nearest2d(&y, 2 * uh, 2 * uw)?, train)?;
        }
        self.head.forward(&y)
    }
}

impl Network for Mapper {
    type Config = MapperConfig;
    const KIND: &'static str = "mapper";

    fn build(vb: VarBuilder, cfg: &MapperConfig) -> Result<Self> {
        Self::new(vb, cfg)
    }

    fn config(&self) -> &MapperConfig {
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

    fn images(b: usize, cfg: &MapperConfig, seed: u64) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = b * cfg.views * 3 * cfg.image_size * cfg.image_size;
        let v: Vec<f32> = (0..n).map(|_| rng.random::<f32>()).collect();
        Tensor::from_vec(v, (b, cfg.views, 3, cfg.image_size, cfg.image_size), &Device::Cpu).unwrap()
    }

    #[test]
    fn output_shapes_default_and_tiny() {
        for cfg in [MapperConfig::default(), MapperConfig::tiny()] {
            let m = Model::<Mapper>::new(&cfg, 1, &Device::Cpu).unwrap();
            let y = m.net.forward_t(&images(2, &cfg, 0), false).unwrap();
            assert_eq!(y.dims(), [2, 2, cfg.map_size, cfg.map_size]);
            let y = m.net.forward_t(&images(2, &cfg, 0), true).unwrap();
            assert_eq!(y.dims(), [2, 2, cfg.map_size, cfg.map_size]);
        }
        let bad = MapperConfig { map_size: 16, ..MapperConfig::tiny() };
        assert!(Model::<Mapper>::new(&bad, 1, &Device::Cpu).is_err());
        let wrong = images(1, &MapperConfig::default(), 0);
        let m = Model::<Mapper>::new(&MapperConfig::tiny(), 1, &Device::Cpu).unwrap();
        assert!(m.net.forward_t(&wrong, false).is_err());
    }

    #[test]
    fn concat_fusion_tells_the_views_apart_and_sum_cannot() {
        let x = images(1, &MapperConfig::tiny(), 4);
        // the same views with front and back swapped
        let order = Tensor::new(&[2u32, 1, 0, 3], &Device::Cpu).unwrap();
        let swapped = x.index_select(&order, 1).unwrap();
        for (fusion, differs) in [(ViewFusion::Sum, false), (ViewFusion::Concat, true)] {
            let cfg = MapperConfig { view_fusion: fusion, ..MapperConfig::tiny() };
            let m = Model::<Mapper>::new(&cfg, 2, &Device::Cpu).unwrap();
            let a = m.net.forward_t(&x, false).unwrap();
            let b = m.net.forward_t(&swapped, false).unwrap();
            let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(diff > 1e-4, differs, "{fusion:?}: {diff}");
        }
        let legacy: MapperConfig = serde_json::from_value(serde_json::json!({
            "views": 4, "image_size": 16, "encoder_channels": [8, 8], "fc_hidden": 32, "spp_bins": [1, 2],
            "spp_channels": 4, "decoder_channels": [8], "map_size": 8, "map_extent_m": 3.2
        }))
        .unwrap();
        assert_eq!(legacy.view_fusion, ViewFusion::Sum);
    }

    #[test]
    fn overfits_a_tiny_batch() {
        let cfg = MapperConfig::tiny();
        let m = Model::<Mapper>::new(&cfg, 3, &Device::Cpu).unwrap();
        let x = images(3, &cfg, 1);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let bytes: Vec<u8> = (0..3 * 64).map(|_| u8::from(rng.random::<f32>() < 0.4)).collect();
        let labels = Tensor::from_vec(labels_from_topdown(&bytes), (3, 8, 8), &Device::Cpu).unwrap();
        let (first, best) = overfit(m.varmap(), 1e-2, 200, || {
            pixel_cross_entropy(&m.net.forward_t(&x, true).unwrap(), &labels, None).unwrap()
        });
        assert!(best < 0.1 * first, "loss {first} -> {best}");
        let mut c = Confusion::new(2);
        c.add_logits(&m.net.forward_t(&x, true).unwrap(), &labels, None).unwrap();
        assert!(c.pixel_accuracy() > 0.95 && c.mean_iou() > 0.9, "{} {}", c.pixel_accuracy(), c.mean_iou());
    }

    #[test]
    fn checkpoint_round_trip_and_refusal() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mapper.safetensors");
        let cfg = MapperConfig::tiny();
        let a = Model::<Mapper>::new(&cfg, 5, &Device::Cpu).unwrap();
        a.save(&path).unwrap();
        let b = Model::<Mapper>::new(&cfg, 6, &Device::Cpu).unwrap();
        assert_ne!(var_bytes(a.varmap()), var_bytes(b.varmap()));
        b.load(&path).unwrap();
        assert_eq!(var_bytes(a.varmap()), var_bytes(b.varmap()));
        let x = images(1, &cfg, 9);
        let ya = a.net.forward_t(&x, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let yb = b.net.forward_t(&x, false).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(ya, yb);
        let (c, _) = Model::<Mapper>::from_checkpoint(&path, &Device::Cpu).unwrap();
        assert_eq!(var_bytes(c.varmap()), var_bytes(a.varmap()));

        let other = Model::<Mapper>::new(&MapperConfig { fc_hidden: 16, ..cfg }, 5, &Device::Cpu).unwrap();
        let before = var_bytes(other.varmap());
        let err = other.load(&path).unwrap_err().to_string();
        assert!(err.contains("configuration differs at `/fc_hidden`"), "{err}");
        assert_eq!(var_bytes(other.varmap()), before);
    }
}
