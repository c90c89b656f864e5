//! The actor-critic policy (thesis §3.4) and its baselines behind one interface.
//!
//! Every input plane goes through its own small convolutional tower (strided 3x3 convs + ReLU);
//! the towers' flattened outputs are concatenated and pass a fully connected layer, then two heads:
//! logits over the actions and a scalar value. The variants differ only in their input planes:
//! - [`PolicyVariant::Ours`]: the free-space map (1 x M x M, the mapper's free probability or the
//!   ground truth) and the target attention mask (1 x H x W);
//! - [`PolicyVariant::Aop`] (after Ye et al.'s active object perceiver): RGB (or RGB features,
//!   `rgb_channels`) and the target attention mask;
//! - [`PolicyVariant::Gaple`] (after GAPLE): the semantic segmentation (`seg_classes` x H x W,
//!   one-hot or probabilities) and depth (1 x H x W).
//!
//! There is no batch norm: the actor runs it on single observations and A3C updates on small,
//! correlated batches.

use candle_core::{Result, Tensor, bail};
use candle_nn::{Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};

use super::{NUM_ACTIONS, Network, conv};
use crate::ops::Conv2d;

/// Which representation the policy sees.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PolicyVariant {
    /// The thesis's: free-space map + target attention mask.
    Ours,
    /// AOP-style: RGB (features) + target attention mask.
    Aop,
    /// GAPLE-style: semantic segmentation + depth.
    Gaple,
}

/// Sizes of the [`Policy`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// The input representation.
    pub variant: PolicyVariant,
    /// Cells per side of the free-space map ([`PolicyVariant::Ours`]).
    pub map_size: usize,
    /// Pixels per side of the image-plane inputs (mask, RGB, segmentation, depth).
    pub image_size: usize,
    /// Channels of the RGB input or RGB features ([`PolicyVariant::Aop`]).
    pub rgb_channels: usize,
    /// Semantic classes of the segmentation input ([`PolicyVariant::Gaple`]).
    pub seg_classes: usize,
    /// Channels of each tower's strided 3x3 convolutions (each halves the resolution); every
    /// input side must be divisible by 2^len.
    pub tower_channels: Vec<usize>,
    /// Width of the shared fully connected layer.
    pub hidden: usize,
    /// Actions (logits) of the policy head.
    pub num_actions: usize,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self {
            variant: PolicyVariant::Ours,
            map_size: 32,
            image_size: 64,
            rgb_channels: 3,
            seg_classes: super::COGMAP_CLASSES,
            tower_channels: vec![16, 32, 32],
            hidden: 256,
            num_actions: NUM_ACTIONS,
        }
    }
}

impl PolicyConfig {
    /// The small policy of short CPU runs (`cogmap train --preset quick`, the end-to-end test):
    /// the thesis's inputs at 16 x 16, two 16-channel convolutions per tower, 64 hidden units.
    pub fn small() -> Self {
        Self {
            variant: PolicyVariant::Ours,
            map_size: 16,
            image_size: 16,
            tower_channels: vec![16, 16],
            hidden: 64,
            ..Self::default()
        }
    }

    /// A tiny configuration of `variant` for tests (8 x 8 map, 16 x 16 images).
    pub fn tiny(variant: PolicyVariant) -> Self {
        Self {
            variant,
            map_size: 8,
            image_size: 16,
            rgb_channels: 3,
            seg_classes: 5,
            tower_channels: vec![8, 8],
            hidden: 32,
            num_actions: NUM_ACTIONS,
        }
    }

    /// (name, channels, side) of each input plane of the variant, in concatenation order.
    pub fn inputs(&self) -> Vec<(&'static str, usize, usize)> {
        match self.variant {
            PolicyVariant::Ours => vec![("map", 1, self.map_size), ("mask", 1, self.image_size)],
            PolicyVariant::Aop => vec![("rgb", self.rgb_channels, self.image_size), ("mask", 1, self.image_size)],
            PolicyVariant::Gaple => vec![("seg", self.seg_classes, self.image_size), ("depth", 1, self.image_size)],
        }
    }

    fn validate(&self) -> Result<()> {
        let n = self.tower_channels.len();
        if n == 0 || self.tower_channels.contains(&0) || self.hidden == 0 || self.num_actions == 0 {
            bail!("policy: tower channels, hidden and num_actions must be positive");
        }
        for (name, c, s) in self.inputs() {
            if c == 0 || s == 0 || !s.is_multiple_of(1 << n) {
                bail!("policy: input `{name}` ({c} x {s} x {s}) must be non-empty with a side divisible by 2^{n}");
            }
        }
        Ok(())
    }
}

/// The observation of one variant, batched: every tensor is (B, C, S, S) f32.
#[derive(Clone, Debug)]
pub enum PolicyInput {
    /// [`PolicyVariant::Ours`].
    Ours {
        /// Free-space map (B, 1, M, M), 1 = free.
        map: Tensor,
        /// Target attention mask (B, 1, H, W), 1 = target pixel.
        mask: Tensor,
    },
    /// [`PolicyVariant::Aop`].
    Aop {
        /// RGB in [0, 1] or RGB features (B, rgb_channels, H, W).
        rgb: Tensor,
        /// Target attention mask (B, 1, H, W).
        mask: Tensor,
    },
    /// [`PolicyVariant::Gaple`].
    Gaple {
        /// Segmentation (B, seg_classes, H, W), one-hot or probabilities.
        segmentation: Tensor,
        /// Depth (B, 1, H, W), normalised by the caller (e.g. metres / max range).
        depth: Tensor,
    },
}

impl PolicyInput {
    /// The variant this input is for.
    pub fn variant(&self) -> PolicyVariant {
        match self {
            Self::Ours { .. } => PolicyVariant::Ours,
            Self::Aop { .. } => PolicyVariant::Aop,
            Self::Gaple { .. } => PolicyVariant::Gaple,
        }
    }

    fn planes(&self) -> [&Tensor; 2] {
        match self {
            Self::Ours { map, mask } => [map, mask],
            Self::Aop { rgb, mask } => [rgb, mask],
            Self::Gaple { segmentation, depth } => [segmentation, depth],
        }
    }
}

/// The policy's outputs.
#[derive(Clone, Debug)]
pub struct PolicyOutput {
    /// Action logits (B, num_actions).
    pub logits: Tensor,
    /// State values (B).
    pub value: Tensor,
}

/// The actor-critic network.
#[derive(Clone, Debug)]
pub struct Policy {
    cfg: PolicyConfig,
    towers: Vec<Vec<Conv2d>>,
    fc: Linear,
    actor: Linear,
    critic: Linear,
}

impl Policy {
    /// Builds the policy (refuses an inconsistent configuration).
    pub fn new(vb: VarBuilder, cfg: &PolicyConfig) -> Result<Self> {
        cfg.validate()?;
        let mut towers = Vec::new();
        let mut flat = 0;
        let n = cfg.tower_channels.len();
        for (name, c, s) in cfg.inputs() {
            let mut layers = Vec::new();
            let mut ic = c;
            for (i, &oc) in cfg.tower_channels.iter().enumerate() {
                layers.push(conv(vb.pp(format!("{name}.{i}")), ic, oc, 3, 2, 1, true)?);
                ic = oc;
            }
            flat += ic * (s >> n) * (s >> n);
            towers.push(layers);
        }
        let fc = candle_nn::linear(flat, cfg.hidden, vb.pp("fc"))?;
        let actor = candle_nn::linear(cfg.hidden, cfg.num_actions, vb.pp("actor"))?;
        let critic = candle_nn::linear(cfg.hidden, 1, vb.pp("critic"))?;
        Ok(Self { cfg: cfg.clone(), towers, fc, actor, critic })
    }

    /// Logits and values of a batch of observations (refuses another variant's input or shapes).
    pub fn forward(&self, input: &PolicyInput) -> Result<PolicyOutput> {
        if input.variant() != self.cfg.variant {
            bail!("policy: a {:?} input for a {:?} policy", input.variant(), self.cfg.variant);
        }
        let mut feats = Vec::new();
        let mut batch = None;
        for ((plane, (name, c, s)), tower) in input.planes().into_iter().zip(self.cfg.inputs()).zip(&self.towers) {
            let (b, pc, h, w) = plane.dims4()?;
            if pc != c || h != s || w != s || batch.is_some_and(|x| x != b) {
                bail!("policy: input `{name}` {:?}, expected (B, {c}, {s}, {s})", plane.dims());
            }
            batch = Some(b);
            let mut x = plane.clone();
            for layer in tower {
                x = layer.forward_relu(&x)?;
            }
            feats.push(x.flatten_from(1)?);
        }
        let h = crate::ops::relu(&self.fc.forward(&Tensor::cat(&feats, 1)?)?)?;
        Ok(PolicyOutput { logits: self.actor.forward(&h)?, value: self.critic.forward(&h)?.squeeze(1)? })
    }
}

impl Network for Policy {
    type Config = PolicyConfig;
    const KIND: &'static str = "policy";

    fn build(vb: VarBuilder, cfg: &PolicyConfig) -> Result<Self> {
        Self::new(vb, cfg)
    }

    fn config(&self) -> &PolicyConfig {
        &self.cfg
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::{A3cConfig, Rollout, a3c_loss};
    use crate::nets::Model;
    use crate::nets::test_util::{overfit, var_bytes};
    use candle_core::Device;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn plane(rng: &mut ChaCha8Rng, b: usize, c: usize, s: usize) -> Tensor {
        let v: Vec<f32> = (0..b * c * s * s).map(|_| rng.random::<f32>()).collect();
        Tensor::from_vec(v, (b, c, s, s), &Device::Cpu).unwrap()
    }

    fn input(cfg: &PolicyConfig, b: usize, seed: u64) -> PolicyInput {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let [(_, c0, s0), (_, c1, s1)] = cfg.inputs()[..] else { panic!() };
        let p0 = plane(&mut rng, b, c0, s0);
        let p1 = plane(&mut rng, b, c1, s1);
        match cfg.variant {
            PolicyVariant::Ours => PolicyInput::Ours { map: p0, mask: p1 },
            PolicyVariant::Aop => PolicyInput::Aop { rgb: p0, mask: p1 },
            PolicyVariant::Gaple => PolicyInput::Gaple { segmentation: p0, depth: p1 },
        }
    }

    const VARIANTS: [PolicyVariant; 3] = [PolicyVariant::Ours, PolicyVariant::Aop, PolicyVariant::Gaple];

    #[test]
    fn output_shapes_of_every_variant() {
        for v in VARIANTS {
            for cfg in [PolicyConfig { variant: v, ..PolicyConfig::default() }, PolicyConfig::tiny(v)] {
                let m = Model::<Policy>::new(&cfg, 1, &Device::Cpu).unwrap();
                let out = m.net.forward(&input(&cfg, 3, 0)).unwrap();
                assert_eq!(out.logits.dims(), [3, NUM_ACTIONS]);
                assert_eq!(out.value.dims(), [3]);
            }
        }
        let m = Model::<Policy>::new(&PolicyConfig::tiny(PolicyVariant::Ours), 1, &Device::Cpu).unwrap();
        assert!(m.net.forward(&input(&PolicyConfig::tiny(PolicyVariant::Aop), 1, 0)).is_err());
        assert!(m.net.forward(&input(&PolicyConfig::default(), 1, 0)).is_err());
    }

    /// Overfits the A3C value term (one-step episodes, so the returns are the rewards) plus the
    /// cross-entropy of one chosen action per observation: values and logits both learn.
    #[test]
    fn overfits_a_tiny_batch_with_the_a3c_loss() {
        for v in VARIANTS {
            let cfg = PolicyConfig::tiny(v);
            let m = Model::<Policy>::new(&cfg, 2, &Device::Cpu).unwrap();
            let x = input(&cfg, 4, 7);
            let actions = [1u32, 4, 2, 5];
            let rewards = [1.0f32, 0.5, 2.0, 1.5];
            let dones = [true; 4];
            let a3c = A3cConfig { entropy_coef: 0.0, ..A3cConfig::default() };
            // Value loss plus the negative log-likelihood of the rewarded actions (the policy term
            // with unit advantages), both zero at the optimum.
            let loss = || {
                let out = m.net.forward(&x).unwrap();
                let r = Rollout {
                    steps: 1,
                    envs: 4,
                    logits: &out.logits,
                    values: &out.value,
                    actions: &actions,
                    rewards: &rewards,
                    dones: &dones,
                    bootstrap: &[0.0; 4],
                };
                let l = a3c_loss(&r, &a3c).unwrap();
                let nll = crate::loss::class_cross_entropy(
                    &out.logits,
                    &Tensor::from_vec(actions.to_vec(), 4, &Device::Cpu).unwrap(),
                )
                .unwrap();
                (l.value + nll).unwrap()
            };
            let (first, best) = overfit(m.varmap(), 3e-3, 200, loss);
            assert!(best < 0.1 * first, "{v:?}: loss {first} -> {best}");
            let out = m.net.forward(&x).unwrap();
            let pred = out.logits.argmax(1).unwrap().to_vec1::<u32>().unwrap();
            assert_eq!(pred, actions);
        }
    }

    #[test]
    fn checkpoint_round_trip_and_refusal() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("policy.safetensors");
        let cfg = PolicyConfig::tiny(PolicyVariant::Gaple);
        let a = Model::<Policy>::new(&cfg, 5, &Device::Cpu).unwrap();
        a.save(&path).unwrap();
        let b = Model::<Policy>::new(&cfg, 6, &Device::Cpu).unwrap();
        b.load(&path).unwrap();
        assert_eq!(var_bytes(a.varmap()), var_bytes(b.varmap()));
        let other = Model::<Policy>::new(&PolicyConfig { seg_classes: 6, ..cfg }, 5, &Device::Cpu).unwrap();
        let err = other.load(&path).unwrap_err().to_string();
        assert!(err.contains("configuration differs at `/seg_classes`"), "{err}");
        let ours = Model::<Policy>::new(&PolicyConfig::tiny(PolicyVariant::Ours), 5, &Device::Cpu).unwrap();
        assert!(ours.load(&path).unwrap_err().to_string().contains("/variant"));
    }
}
