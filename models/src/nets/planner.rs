//! The VIN cascade planner (thesis §4.3, after Tamar et al. 2016).
//!
//! Egocentric semantic maps at several scales (by default 4 m, 2 m and 1 m, each `C x S x S`, the
//! agent at the centre) are processed from the largest to the smallest. At each scale a fuser turns
//! the map, the one-hot target and the previous scale's value map (its central part, up-sampled to
//! `S x S`, so that it covers the same ground; zeros at the first scale) into a reward map; a
//! value-iteration module then runs K iterations of `Q = conv([R, V])` (one channel per abstract
//! action) and `V = max_a Q`. In the thesis the last scale's value map, centre-cropped around the
//! agent, passes 2 fully connected layers to the action logits (softmax = the policy); that crop
//! spans less than one move at 1 m, and a planner trained so does no better than a constant
//! action. By default ([`PlannerHead::AllScales`]) the head reads, at every scale, VIN's attention
//! (the Q vector of the agent's cell) and the value map's centre crop. The reward and value map of
//! every scale are returned, so that they can be drawn (thesis Fig. 4.4).
//!
//! The thesis found that its fuser did not learn which category is the target: concatenating a
//! broadcast one-hot vector to the map leaves the network to discover the product of the two.
//! [`FuserKind::TargetGated`] gives it that product directly — a "target" channel (the map
//! multiplied by the one-hot target, summed over classes: where the target is) plus a learned
//! embedding of the target — so that the two can be compared; [`FuserKind::Plain`] is the thesis's.

use candle_core::{Result, Tensor, bail};
use candle_nn::{Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};

use super::{NUM_ACTIONS, Network, conv};
use crate::ops::{Conv2d, upsample_nearest2d};

/// How a scale's inputs are fused into its reward map.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FuserKind {
    /// The thesis's: concatenate map, broadcast one-hot target and previous value map; convolve.
    Plain,
    /// Also concatenate the target channel (map gated by the target) and a learned target
    /// embedding (broadcast), instead of the broadcast one-hot.
    TargetGated,
}

/// What the head reads to choose the action.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlannerHead {
    /// The thesis's: the centre crop of the last (finest) scale's value map. At 1 m and 32 cells
    /// an 8-cell crop spans 25 cm, less than one 0.2 m move, so the head barely sees where the
    /// values rise: kept for comparison.
    LastValueCrop,
    /// VIN's attention at every scale: the Q vector of the agent's cell (the mean over the
    /// central cells) and the centre crop of the value map, of each scale, coarsest first. At
    /// 4 m the crop spans the cells that one move reaches, so the head can compare them.
    #[default]
    AllScales,
}

/// Sizes of the [`Planner`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerConfig {
    /// Semantic classes C of the maps (and of the one-hot target).
    pub num_classes: usize,
    /// Cells S per side of every scale's map.
    pub map_size: usize,
    /// Side in metres of each scale, largest first (`cogmap_sim::topdown::SEMANTIC_SCALES`); each
    /// must be a fraction of the previous one that maps to a whole number of cells.
    pub scale_extents_m: Vec<f32>,
    /// Fusion of the inputs into the reward map.
    pub fuser: FuserKind,
    /// Channels of the fuser's hidden 3x3 convolution.
    pub fuser_hidden: usize,
    /// Width of the learned target embedding ([`FuserKind::TargetGated`]).
    pub target_embedding: usize,
    /// Abstract action channels of the value-iteration Q map.
    pub vi_actions: usize,
    /// Value-iteration iterations K per scale.
    pub vi_iterations: usize,
    /// What the head reads.
    #[serde(default)]
    pub head: PlannerHead,
    /// Side of the centre crop of the value map(s) fed to the head.
    pub crop: usize,
    /// Width of the head's hidden fully connected layer.
    pub fc_hidden: usize,
    /// Actions of the output softmax.
    pub num_actions: usize,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        Self {
            num_classes: super::COGMAP_CLASSES,
            map_size: 32,
            scale_extents_m: vec![4.0, 2.0, 1.0],
            fuser: FuserKind::TargetGated,
            fuser_hidden: 32,
            target_embedding: 8,
            vi_actions: 8,
            vi_iterations: 15,
            head: PlannerHead::AllScales,
            crop: 8,
            fc_hidden: 128,
            num_actions: NUM_ACTIONS,
        }
    }
}

impl PlannerConfig {
    /// A tiny configuration for tests (4 classes, 8 x 8 maps, 5 iterations).
    pub fn tiny(fuser: FuserKind) -> Self {
        Self {
            num_classes: 4,
            map_size: 8,
            scale_extents_m: vec![4.0, 2.0, 1.0],
            fuser,
            fuser_hidden: 8,
            target_embedding: 4,
            vi_actions: 4,
            vi_iterations: 5,
            head: PlannerHead::AllScales,
            crop: 4,
            fc_hidden: 32,
            num_actions: NUM_ACTIONS,
        }
    }

    /// Cells of scale `s - 1`'s map covering scale `s`'s extent (the side of the central crop that
    /// is up-sampled), for `s >= 1`.
    fn carried(&self, s: usize) -> Result<usize> {
        let ratio = f64::from(self.scale_extents_m[s]) / f64::from(self.scale_extents_m[s - 1]);
        let cells = ratio * self.map_size as f64;
        let rounded = cells.round();
        if !(ratio > 0.0 && ratio <= 1.0) || (cells - rounded).abs() > 1e-4 || rounded < 1.0 {
            bail!(
                "planner: scale {s} ({} m) is not a whole number of cells of scale {} ({} m) at {} cells",
                self.scale_extents_m[s],
                s - 1,
                self.scale_extents_m[s - 1],
                self.map_size
            );
        }
        Ok(rounded as usize)
    }

    fn validate(&self) -> Result<()> {
        if self.num_classes == 0 || self.map_size == 0 || self.scale_extents_m.is_empty() {
            bail!("planner: num_classes, map_size and the scales must be non-empty");
        }
        if self.fuser_hidden == 0 || self.vi_actions == 0 || self.fc_hidden == 0 || self.num_actions == 0 {
            bail!("planner: fuser_hidden, vi_actions, fc_hidden and num_actions must be positive");
        }
        if self.fuser == FuserKind::TargetGated && self.target_embedding == 0 {
            bail!("planner: the target-gated fuser needs a positive target_embedding");
        }
        if self.crop == 0 || self.crop > self.map_size || !(self.map_size - self.crop).is_multiple_of(2) {
            bail!("planner: crop {} must be 1..={} with an even margin", self.crop, self.map_size);
        }
        for s in 1..self.scale_extents_m.len() {
            let c = self.carried(s)?;
            if !(self.map_size - c).is_multiple_of(2) {
                bail!("planner: the {c}-cell crop of scale {} is not centred in {} cells", s - 1, self.map_size);
            }
        }
        Ok(())
    }
}

/// A batch of planner inputs.
#[derive(Clone, Debug)]
pub struct PlannerInput {
    /// One (B, C, S, S) f32 semantic map per scale, largest first (multi-hot cells, as
    /// `cogmap_sim::topdown::semantic_map` after moving the class axis first).
    pub maps: Vec<Tensor>,
    /// The target class, one-hot (B, C) f32 (see [`super::one_hot`]).
    pub target: Tensor,
}

/// The planner's outputs.
#[derive(Clone, Debug)]
pub struct PlannerOutput {
    /// Action logits (B, num_actions).
    pub logits: Tensor,
    /// The reward map (B, 1, S, S) of each scale, largest first.
    pub rewards: Vec<Tensor>,
    /// The value map (B, 1, S, S) after K iterations of each scale, largest first.
    pub values: Vec<Tensor>,
}

/// The value-iteration module: K iterations of `Q = conv3x3([R, V])` to `actions` channels and
/// `V = max over channels of Q`, from `V = 0`.
#[derive(Clone, Debug)]
pub struct ValueIteration {
    conv: Conv2d,
    iterations: usize,
}

impl ValueIteration {
    /// A module with `actions` Q channels running `iterations` iterations; its kernel is the
    /// variable `weight` (actions, 2, 3, 3) of `vb` (input channel 0 is R, 1 is V).
    pub fn new(vb: VarBuilder, actions: usize, iterations: usize) -> Result<Self> {
        Ok(Self { conv: conv(vb, 2, actions, 3, 1, 1, false)?, iterations })
    }

    /// The value map (B, 1, H, W) after the iterations over the reward map `r` (B, 1, H, W).
    pub fn forward(&self, r: &Tensor) -> Result<Tensor> {
        Ok(self.forward_q(r)?.0)
    }

    /// The value map (B, 1, H, W) and the last iteration's Q map (B, actions, H, W); with no
    /// iterations, V = 0 and Q is computed once from it.
    pub fn forward_q(&self, r: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut v = r.zeros_like()?;
        let mut q = self.conv.forward(&Tensor::cat(&[r, &v], 1)?)?;
        for k in 0..self.iterations {
            if k > 0 {
                q = self.conv.forward(&Tensor::cat(&[r, &v], 1)?)?;
            }
            v = q.max_keepdim(1)?;
        }
        Ok((v, q))
    }
}

#[derive(Clone, Debug)]
struct Scale {
    hidden: Conv2d,
    reward: Conv2d,
    vi: ValueIteration,
}

/// The VIN cascade planner.
#[derive(Clone, Debug)]
pub struct Planner {
    cfg: PlannerConfig,
    scales: Vec<Scale>,
    embedding: Option<Tensor>,
    fc1: Linear,
    fc2: Linear,
}

fn centre_crop(x: &Tensor, side: usize) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    x.narrow(2, (h - side) / 2, side)?.narrow(3, (w - side) / 2, side)
}

impl Planner {
    /// Builds the planner (refuses an inconsistent configuration).
    pub fn new(vb: VarBuilder, cfg: &PlannerConfig) -> Result<Self> {
        cfg.validate()?;
        let c = cfg.num_classes;
        let fused_in = match cfg.fuser {
            FuserKind::Plain => 2 * c + 1,
            FuserKind::TargetGated => c + 1 + cfg.target_embedding + 1,
        };
        let embedding = match cfg.fuser {
            FuserKind::Plain => None,
            FuserKind::TargetGated => Some(vb.get_with_hints(
                (c, cfg.target_embedding),
                "target_embedding.weight",
                candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 },
            )?),
        };
        let mut scales = Vec::new();
        for s in 0..cfg.scale_extents_m.len() {
            let vb = vb.pp(format!("scale.{s}"));
            scales.push(Scale {
                hidden: conv(vb.pp("fuser.hidden"), fused_in, cfg.fuser_hidden, 3, 1, 1, true)?,
                reward: conv(vb.pp("fuser.reward"), cfg.fuser_hidden, 1, 1, 1, 1, true)?,
                vi: ValueIteration::new(vb.pp("vi"), cfg.vi_actions, cfg.vi_iterations)?,
            });
        }
        let head_in = match cfg.head {
            PlannerHead::LastValueCrop => cfg.crop * cfg.crop,
            PlannerHead::AllScales => cfg.scale_extents_m.len() * (cfg.crop * cfg.crop + cfg.vi_actions),
        };
        let fc1 = candle_nn::linear(head_in, cfg.fc_hidden, vb.pp("fc1"))?;
        let fc2 = candle_nn::linear(cfg.fc_hidden, cfg.num_actions, vb.pp("fc2"))?;
        Ok(Self { cfg: cfg.clone(), scales, embedding, fc1, fc2 })
    }

    /// Logits, reward maps and value maps of a batch (refuses wrong shapes).
    pub fn forward(&self, input: &PlannerInput) -> Result<PlannerOutput> {
        let cfg = &self.cfg;
        let (c, s) = (cfg.num_classes, cfg.map_size);
        if input.maps.len() != self.scales.len() {
            bail!("planner: {} maps for {} scales", input.maps.len(), self.scales.len());
        }
        let (b, tc) = input.target.dims2()?;
        if tc != c {
            bail!("planner: target {:?}, expected (B, {c})", input.target.dims());
        }
        let target = input.target.reshape((b, c, 1, 1))?;
        let target_planes = match &self.embedding {
            None => target.broadcast_as((b, c, s, s))?.contiguous()?,
            Some(e) => {
                let k = cfg.target_embedding;
                input.target.matmul(e)?.reshape((b, k, 1, 1))?.broadcast_as((b, k, s, s))?.contiguous()?
            }
        };
        let (mut rewards, mut values, mut features) = (Vec::new(), Vec::new(), Vec::new());
        // The agent's cell: the central cell, or the mean of the central 2 x 2 at an even size.
        let agent = 2 - s % 2;
        for (i, (map, scale)) in input.maps.iter().zip(&self.scales).enumerate() {
            if map.dims() != [b, c, s, s] {
                bail!("planner: map of scale {i} {:?}, expected ({b}, {c}, {s}, {s})", map.dims());
            }
            let prev = match values.last() {
                None => Tensor::zeros((b, 1, s, s), map.dtype(), map.device())?,
                Some(v) => upsample_nearest2d(&centre_crop(v, cfg.carried(i)?)?, s, s)?,
            };
            let mut parts = vec![map.clone()];
            if self.embedding.is_some() {
                parts.push(map.broadcast_mul(&target)?.sum_keepdim(1)?);
            }
            parts.push(target_planes.clone());
            parts.push(prev);
            let h = scale.hidden.forward(&Tensor::cat(&parts, 1)?)?.relu()?;
            let r = scale.reward.forward(&h)?;
            let (v, q) = scale.vi.forward_q(&r)?;
            if cfg.head == PlannerHead::AllScales {
                features.push(centre_crop(&q, agent)?.mean((2, 3))?);
                features.push(centre_crop(&v, cfg.crop)?.flatten_from(1)?);
            }
            rewards.push(r);
            values.push(v);
        }
        let Some(last) = values.last() else { bail!("planner: no scales") };
        let x = match cfg.head {
            PlannerHead::LastValueCrop => centre_crop(last, cfg.crop)?.flatten_from(1)?,
            PlannerHead::AllScales => Tensor::cat(&features, 1)?,
        };
        let logits = self.fc2.forward(&self.fc1.forward(&x)?.relu()?)?;
        Ok(PlannerOutput { logits, rewards, values })
    }
}

impl Network for Planner {
    type Config = PlannerConfig;
    const KIND: &'static str = "planner";

    fn build(vb: VarBuilder, cfg: &PlannerConfig) -> Result<Self> {
        Self::new(vb, cfg)
    }

    fn config(&self) -> &PlannerConfig {
        &self.cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::class_cross_entropy;
    use crate::nets::test_util::{overfit, var_bytes};
    use crate::nets::{Model, one_hot};
    use candle_core::{DType, Device};
    use candle_nn::VarMap;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn input(cfg: &PlannerConfig, b: usize, seed: u64) -> (PlannerInput, Vec<u32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (c, s) = (cfg.num_classes, cfg.map_size);
        let maps = (0..cfg.scale_extents_m.len())
            .map(|_| {
                let v: Vec<f32> = (0..b * c * s * s).map(|_| f32::from(rng.random::<f32>() < 0.2)).collect();
                Tensor::from_vec(v, (b, c, s, s), &Device::Cpu).unwrap()
            })
            .collect();
        let targets: Vec<u32> = (0..b).map(|_| rng.random_range(0..c as u32)).collect();
        (PlannerInput { maps, target: one_hot(&targets, c, &Device::Cpu).unwrap() }, targets)
    }

    #[test]
    fn output_shapes_default_and_tiny_for_both_fusers() {
        for (fuser, head) in [
            (FuserKind::Plain, PlannerHead::AllScales),
            (FuserKind::TargetGated, PlannerHead::AllScales),
            (FuserKind::TargetGated, PlannerHead::LastValueCrop),
        ] {
            for cfg in [
                PlannerConfig { fuser, head, ..PlannerConfig::default() },
                PlannerConfig { head, ..PlannerConfig::tiny(fuser) },
            ] {
                let m = Model::<Planner>::new(&cfg, 1, &Device::Cpu).unwrap();
                let out = m.net.forward(&input(&cfg, 2, 0).0).unwrap();
                assert_eq!(out.logits.dims(), [2, NUM_ACTIONS]);
                assert_eq!(out.rewards.len(), 3);
                assert_eq!(out.values.len(), 3);
                for t in out.rewards.iter().chain(&out.values) {
                    assert_eq!(t.dims(), [2, 1, cfg.map_size, cfg.map_size]);
                }
            }
        }
        let bad = PlannerConfig { scale_extents_m: vec![4.0, 2.5], ..PlannerConfig::tiny(FuserKind::Plain) };
        assert!(Model::<Planner>::new(&bad, 1, &Device::Cpu).is_err());
    }

    /// Plain-Rust value iteration on an h x w grid: V <- max over 4 moves of R + gamma V(neighbour),
    /// with V = 0 outside the grid (the convolution's zero padding), from V = 0.
    fn value_iteration(r: &[f32], h: usize, w: usize, gamma: f32, k: usize) -> Vec<f32> {
        let mut v = vec![0f32; h * w];
        let moves = [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)];
        for _ in 0..k {
            let old = v.clone();
            for y in 0..h {
                for x in 0..w {
                    let best = moves
                        .iter()
                        .map(|&(dy, dx)| {
                            let (ny, nx) = (y as i64 + dy, x as i64 + dx);
                            let inside = ny >= 0 && nx >= 0 && ny < h as i64 && nx < w as i64;
                            let vn = if inside { old[ny as usize * w + nx as usize] } else { 0.0 };
                            r[y * w + x] + gamma * vn
                        })
                        .fold(f32::NEG_INFINITY, f32::max);
                    v[y * w + x] = best;
                }
            }
        }
        v
    }

    #[test]
    fn the_head_sees_every_scale_and_v_is_the_max_of_q() {
        let cfg = PlannerConfig::tiny(FuserKind::TargetGated);
        let m = Model::<Planner>::new(&cfg, 2, &Device::Cpu).unwrap();
        let vi = &m.net.scales[0].vi;
        let r = Tensor::randn(0f32, 1.0, (2, 1, 8, 8), &Device::Cpu).unwrap();
        let (v, q) = vi.forward_q(&r).unwrap();
        assert_eq!(q.dims(), [2, cfg.vi_actions, 8, 8]);
        let max = q.max_keepdim(1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v.flatten_all().unwrap().to_vec1::<f32>().unwrap(), max);
        assert_eq!(vi.forward(&r).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap(), max);
        // The coarsest map reaches the logits.
        let (x, _) = input(&cfg, 1, 9);
        let mut y = x.clone();
        y.maps[0] = y.maps[0].zeros_like().unwrap();
        let (a, b) = (m.net.forward(&x).unwrap(), m.net.forward(&y).unwrap());
        assert_ne!(a.logits.to_vec2::<f32>().unwrap(), b.logits.to_vec2::<f32>().unwrap());
    }

    #[test]
    fn value_iteration_matches_a_hand_computed_one() {
        let (h, w, gamma, k) = (5, 4, 0.9f32, 7);
        let varmap = VarMap::new();
        let vi = ValueIteration::new(VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu), 4, k).unwrap();
        // Q_a = R + gamma * V(x + d_a): kernel tap (1 + dy, 1 + dx) of the V channel.
        let mut kernel = vec![0f32; 4 * 2 * 9];
        for (a, (dy, dx)) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)].into_iter().enumerate() {
            kernel[a * 18 + 4] = 1.0;
            kernel[a * 18 + 9 + ((1 + dy) * 3 + (1 + dx)) as usize] = gamma;
        }
        let weight = varmap.data().lock().unwrap().get("weight").unwrap().clone();
        weight.set(&Tensor::from_vec(kernel, (4, 2, 3, 3), &Device::Cpu).unwrap()).unwrap();
        // A step cost everywhere, a goal, and a pit.
        let mut r = vec![-0.1f32; h * w];
        r[3 * w + 2] = 1.0;
        r[w + 1] = -2.0;
        let v = vi.forward(&Tensor::from_vec(r.clone(), (1, 1, h, w), &Device::Cpu).unwrap()).unwrap();
        let got = v.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let want = value_iteration(&r, h, w, gamma, k);
        for (g, e) in got.iter().zip(&want) {
            assert!((g - e).abs() < 1e-5, "{got:?} vs {want:?}");
        }
        // The values differ across cells (the check is not vacuous) and the goal's is the highest.
        assert!(want[3 * w + 2] > want[0] + 1.0);
    }

    #[test]
    fn overfits_a_tiny_batch_with_either_fuser() {
        for fuser in [FuserKind::Plain, FuserKind::TargetGated] {
            let cfg = PlannerConfig::tiny(fuser);
            let m = Model::<Planner>::new(&cfg, 4, &Device::Cpu).unwrap();
            let (x, _) = input(&cfg, 4, 3);
            let labels = Tensor::from_vec(vec![0u32, 3, 5, 1], 4, &Device::Cpu).unwrap();
            let (first, best) = overfit(m.varmap(), 1e-2, 200, || {
                class_cross_entropy(&m.net.forward(&x).unwrap().logits, &labels).unwrap()
            });
            assert!(best < 0.1 * first, "{fuser:?}: loss {first} -> {best}");
            let pred = m.net.forward(&x).unwrap().logits.argmax(1).unwrap().to_vec1::<u32>().unwrap();
            assert_eq!(pred, [0, 3, 5, 1], "{fuser:?}");
        }
    }

    #[test]
    fn checkpoint_round_trip_and_refusal() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("planner.safetensors");
        let cfg = PlannerConfig::tiny(FuserKind::TargetGated);
        let a = Model::<Planner>::new(&cfg, 5, &Device::Cpu).unwrap();
        a.save(&path).unwrap();
        let b = Model::<Planner>::new(&cfg, 6, &Device::Cpu).unwrap();
        b.load(&path).unwrap();
        assert_eq!(var_bytes(a.varmap()), var_bytes(b.varmap()));
        let (x, _) = input(&cfg, 1, 1);
        let la = a.net.forward(&x).unwrap().logits.to_vec2::<f32>().unwrap();
        let lb = b.net.forward(&x).unwrap().logits.to_vec2::<f32>().unwrap();
        assert_eq!(la, lb);
        let plain = Model::<Planner>::new(&PlannerConfig::tiny(FuserKind::Plain), 5, &Device::Cpu).unwrap();
        let err = plain.load(&path).unwrap_err().to_string();
        assert!(err.contains("configuration differs at `/fuser`"), "{err}");
        let k = Model::<Planner>::new(&PlannerConfig { vi_iterations: 6, ..cfg }, 5, &Device::Cpu).unwrap();
        assert!(k.load(&path).unwrap_err().to_string().contains("/vi_iterations"));
    }
}
