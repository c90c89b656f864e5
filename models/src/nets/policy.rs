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
//! Between the fully connected layer and the heads sits the policy's core ([`Core`]): nothing (the
//! thesis's memoryless policy) or a GRU whose state carries over the steps of an episode. The
//! core's input is the fully connected layer's output, optionally with the previous action
//! (one-hot, all zeros at an episode's first step) and the previous reward appended
//! ([`PolicyConfig::prev_action`], [`PolicyConfig::prev_reward`]).
//!
//! There is no batch norm: the actor runs it on single observations and A3C updates on small,
//! correlated batches.

use candle_core::{DType, Result, Tensor, bail};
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

/// What sits between the shared fully connected layer and the heads.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Core {
    /// Nothing: the heads read the fully connected layer (a memoryless policy).
    #[default]
    Feedforward,
    /// A GRU of `hidden` units ([`GruCell`]); the heads read its state.
    Gru {
        /// Units of the recurrent state.
        hidden: usize,
    },
}

/// Channels of the memory plane: free space seen so far, area seen so far, cells visited.
pub const MEMORY_CHANNELS: usize = 3;

/// Shape of the egocentric memory map (after Gupta et al.'s Cognitive Mapping and Planning), an
/// input of [`PolicyVariant::Ours`] that the observation side accumulates over an episode from
/// the free-space maps and the exact pose changes (`cogmap_rollout::memory`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryMap {
    /// Cells per side, centred on the agent and aligned with its heading.
    pub cells: usize,
    /// Side of one cell in navigation-grid cells (0.2 m each).
    pub scale: usize,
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
    /// The core after the fully connected layer (absent in older configs: feedforward).
    #[serde(default)]
    pub core: Core,
    /// Whether the core also sees the previous action, one-hot (all zeros at an episode's start).
    #[serde(default)]
    pub prev_action: bool,
    /// Whether the core also sees the previous reward (0 at an episode's start).
    #[serde(default)]
    pub prev_reward: bool,
    /// The egocentric memory map, a third input plane of [`PolicyVariant::Ours`] (absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory: Option<MemoryMap>,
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
            core: Core::Feedforward,
            prev_action: false,
            prev_reward: false,
            memory: None,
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
            core: Core::Feedforward,
            prev_action: false,
            prev_reward: false,
            memory: None,
        }
    }

    /// (name, channels, side) of each input plane of the variant, in concatenation order.
    pub fn inputs(&self) -> Vec<(&'static str, usize, usize)> {
        match self.variant {
            PolicyVariant::Ours => {
                let mut planes = vec![("map", 1, self.map_size), ("mask", 1, self.image_size)];
                if let Some(m) = self.memory {
                    planes.push(("memory", MEMORY_CHANNELS, m.cells));
                }
                planes
            }
            PolicyVariant::Aop => vec![("rgb", self.rgb_channels, self.image_size), ("mask", 1, self.image_size)],
            PolicyVariant::Gaple => vec![("seg", self.seg_classes, self.image_size), ("depth", 1, self.image_size)],
        }
    }

    /// Values of the recurrent state per environment (0 for a feedforward core).
    pub fn state_size(&self) -> usize {
        match self.core {
            Core::Feedforward => 0,
            Core::Gru { hidden } => hidden,
        }
    }

    /// Whether the policy needs anything besides the current observation (a recurrent state or
    /// the previous action or reward).
    pub fn has_memory(&self) -> bool {
        self.state_size() > 0 || self.prev_action || self.prev_reward
    }

    /// Width of the core's input: the fully connected layer plus the previous action and reward.
    fn core_input(&self) -> usize {
        self.hidden + if self.prev_action { self.num_actions } else { 0 } + usize::from(self.prev_reward)
    }

    fn validate(&self) -> Result<()> {
        let n = self.tower_channels.len();
        if n == 0 || self.tower_channels.contains(&0) || self.hidden == 0 || self.num_actions == 0 {
            bail!("policy: tower channels, hidden and num_actions must be positive");
        }
        if self.core == (Core::Gru { hidden: 0 }) {
            bail!("policy: a GRU core needs at least one hidden unit");
        }
        if let Some(m) = self.memory {
            if self.variant != PolicyVariant::Ours {
                bail!("policy: only the `ours` variant has a memory map (it accumulates the free-space map)");
            }
            if m.scale == 0 || m.cells * m.scale > 512 {
                bail!(
                    "policy: a memory map of {} cells of scale {} must be at most 512 grid cells across",
                    m.cells,
                    m.scale
                );
            }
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
        /// The memory map (B, [`MEMORY_CHANNELS`], C, C) when the policy has one.
        memory: Option<Tensor>,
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

    fn planes(&self) -> Vec<&Tensor> {
        match self {
            Self::Ours { map, mask, memory } => {
                [Some(map), Some(mask), memory.as_ref()].into_iter().flatten().collect()
            }
            Self::Aop { rgb, mask } => vec![rgb, mask],
            Self::Gaple { segmentation, depth } => vec![segmentation, depth],
        }
    }
}

/// What a step sees besides its observation, one entry per row of the batch. Only the inputs the
/// configuration uses are read ([`PolicyConfig::prev_action`], [`PolicyConfig::prev_reward`]);
/// the others may be empty.
#[derive(Clone, Copy, Debug, Default)]
pub struct PrevInputs<'a> {
    /// The action taken before this step, `None` at an episode's first step.
    pub actions: &'a [Option<u32>],
    /// The reward received before this step (0 at an episode's first step).
    pub rewards: &'a [f32],
}

/// The policy's outputs.
#[derive(Clone, Debug)]
pub struct PolicyOutput {
    /// Action logits (B, num_actions).
    pub logits: Tensor,
    /// State values (B).
    pub value: Tensor,
}

/// A GRU cell (Cho et al. 2014, PyTorch's gate layout) over input `x` and state `h`:
///
/// `r = sigmoid(W_ir x + b_ir + W_hr h + b_hr)`, `z = sigmoid(W_iz x + b_iz + W_hz h + b_hz)`,
/// `n = tanh(W_in x + b_in + r * (W_hn h + b_hn))`, `h' = (1 - z) * n + z * h`.
///
/// The three input and the three state projections are one linear layer each (`ih`, `hh`, their
/// rows in the order r, z, n), so their variables follow the `.weight` / `.bias` names that
/// [`super::init_weights`] initialises (Kaiming-uniform weights, zero biases).
#[derive(Clone, Debug)]
pub struct GruCell {
    ih: Linear,
    hh: Linear,
    hidden: usize,
}

impl GruCell {
    /// A cell of `hidden` units over inputs of width `input`.
    pub fn new(vb: VarBuilder, input: usize, hidden: usize) -> Result<Self> {
        let ih = candle_nn::linear(input, 3 * hidden, vb.pp("ih"))?;
        let hh = candle_nn::linear(hidden, 3 * hidden, vb.pp("hh"))?;
        Ok(Self { ih, hh, hidden })
    }

    /// The input projections `W_i x + b_i` (N, 3 * hidden) of many rows at once.
    pub fn project(&self, x: &Tensor) -> Result<Tensor> {
        self.ih.forward(x)
    }

    /// The next state from the projected input `gi` (B, 3 * hidden) and the state `h` (B, hidden).
    pub fn step(&self, gi: &Tensor, h: &Tensor) -> Result<Tensor> {
        let k = self.hidden;
        let gh = self.hh.forward(h)?;
        let gate = |i: usize| -> Result<Tensor> { gi.narrow(1, i * k, k)? + gh.narrow(1, i * k, k)? };
        let r = candle_nn::ops::sigmoid(&gate(0)?)?;
        let z = candle_nn::ops::sigmoid(&gate(1)?)?;
        let n = (gi.narrow(1, 2 * k, k)? + (r * gh.narrow(1, 2 * k, k)?)?)?.tanh()?;
        &n + (z * (h - &n)?)?
    }
}

/// The actor-critic network.
#[derive(Clone, Debug)]
pub struct Policy {
    cfg: PolicyConfig,
    towers: Vec<Vec<Conv2d>>,
    fc: Linear,
    core: Option<GruCell>,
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
        let (core, heads_in) = match cfg.core {
            Core::Feedforward => (None, cfg.core_input()),
            Core::Gru { hidden } => (Some(GruCell::new(vb.pp("core"), cfg.core_input(), hidden)?), hidden),
        };
        let actor = candle_nn::linear(heads_in, cfg.num_actions, vb.pp("actor"))?;
        let critic = candle_nn::linear(heads_in, 1, vb.pp("critic"))?;
        Ok(Self { cfg: cfg.clone(), towers, fc, core, actor, critic })
    }

    /// Logits and values of a batch of observations, each at its episode's first step (a zero
    /// state, no previous action or reward); for a feedforward policy without previous inputs,
    /// simply its outputs. Refuses another variant's input or shapes.
    pub fn forward(&self, input: &PolicyInput) -> Result<PolicyOutput> {
        let feats = self.features(input)?;
        let b = feats.dim(0)?;
        let starts = vec![None; b];
        let rewards = vec![0f32; b];
        let prev = PrevInputs { actions: &starts, rewards: &rewards };
        let h = self.initial_state(b)?;
        Ok(self.step_from(feats, &prev, &h)?.0)
    }

    /// The zero state (B, [`PolicyConfig::state_size`]) every episode starts from.
    pub fn initial_state(&self, batch: usize) -> Result<Tensor> {
        Tensor::zeros((batch, self.cfg.state_size()), DType::F32, self.fc.weight().device())
    }

    /// One step of a batch of environments: outputs and the next state (B, H) from the
    /// observations, what came before them (`prev`, one entry per row) and the state `h` (B, H)
    /// (H = 0 for a feedforward core; the state then passes through).
    pub fn forward_step(
        &self,
        input: &PolicyInput,
        prev: &PrevInputs<'_>,
        h: &Tensor,
    ) -> Result<(PolicyOutput, Tensor)> {
        self.step_from(self.features(input)?, prev, h)
    }

    fn step_from(&self, feats: Tensor, prev: &PrevInputs<'_>, h: &Tensor) -> Result<(PolicyOutput, Tensor)> {
        self.check_state(h, feats.dim(0)?)?;
        let x = self.with_prev(feats, prev)?;
        match &self.core {
            None => Ok((self.heads(&x)?, h.clone())),
            Some(gru) => {
                let next = gru.step(&gru.project(&x)?, h)?;
                Ok((self.heads(&next)?, next))
            }
        }
    }

    /// The outputs of `steps` consecutive steps of B environments, rows time-major (row
    /// `t * B + e` is step `t` of environment `e`), from the initial states `h0` (B, H):
    /// `h_t = core(x_t, h_{t-1} * (1 - start_t))`, so the state is zeroed where `starts` (one flag
    /// per row) says an episode begins. Gradients flow through every step of the sequence
    /// (truncated back-propagation over it); `h0` is a constant. Also returns the state after the
    /// last step.
    pub fn forward_seq(
        &self,
        input: &PolicyInput,
        steps: usize,
        prev: &PrevInputs<'_>,
        starts: &[bool],
        h0: &Tensor,
    ) -> Result<(PolicyOutput, Tensor)> {
        let feats = self.features(input)?;
        let rows = feats.dim(0)?;
        if steps == 0 || !rows.is_multiple_of(steps) || starts.len() != rows {
            bail!("policy: {rows} rows and {} start flags for {steps} steps", starts.len());
        }
        let b = rows / steps;
        self.check_state(h0, b)?;
        let x = self.with_prev(feats, prev)?;
        let Some(gru) = &self.core else { return Ok((self.heads(&x)?, h0.clone())) };
        let gi = gru.project(&x)?;
        let mut h = h0.detach();
        let mut states = Vec::with_capacity(steps);
        for t in 0..steps {
            let flags = &starts[t * b..(t + 1) * b];
            if flags.iter().any(|s| *s) {
                let keep: Vec<f32> = flags.iter().map(|&s| f32::from(u8::from(!s))).collect();
                h = h.broadcast_mul(&Tensor::from_vec(keep, (b, 1), h.device())?)?;
            }
            h = gru.step(&gi.narrow(0, t * b, b)?, &h)?;
            states.push(h.clone());
        }
        Ok((self.heads(&Tensor::cat(&states, 0)?)?, h))
    }

    fn check_state(&self, h: &Tensor, batch: usize) -> Result<()> {
        let want = [batch, self.cfg.state_size()];
        if h.dims() != want {
            bail!("policy: state {:?}, expected {want:?}", h.dims());
        }
        Ok(())
    }

    /// The fully connected layer's output with the previous action and reward appended (as the
    /// configuration asks).
    fn with_prev(&self, feats: Tensor, prev: &PrevInputs<'_>) -> Result<Tensor> {
        if !self.cfg.prev_action && !self.cfg.prev_reward {
            return Ok(feats);
        }
        let rows = feats.dim(0)?;
        let dev = feats.device().clone();
        let mut parts = vec![feats];
        if self.cfg.prev_action {
            if prev.actions.len() != rows {
                bail!("policy: {} previous actions for {rows} rows", prev.actions.len());
            }
            let a = self.cfg.num_actions;
            let mut v = vec![0f32; rows * a];
            for (i, p) in prev.actions.iter().enumerate() {
                if let Some(p) = *p {
                    let p = p as usize;
                    if p >= a {
                        bail!("policy: previous action {p} out of range for {a} actions");
                    }
                    v[i * a + p] = 1.0;
                }
            }
            parts.push(Tensor::from_vec(v, (rows, a), &dev)?);
        }
        if self.cfg.prev_reward {
            if prev.rewards.len() != rows {
                bail!("policy: {} previous rewards for {rows} rows", prev.rewards.len());
            }
            parts.push(Tensor::from_slice(prev.rewards, (rows, 1), &dev)?);
        }
        Tensor::cat(&parts, 1)
    }

    fn heads(&self, h: &Tensor) -> Result<PolicyOutput> {
        Ok(PolicyOutput { logits: self.actor.forward(h)?, value: self.critic.forward(h)?.squeeze(1)? })
    }

    /// The fully connected layer's output (B, hidden) of the towers.
    fn features(&self, input: &PolicyInput) -> Result<Tensor> {
        if input.variant() != self.cfg.variant {
            bail!("policy: a {:?} input for a {:?} policy", input.variant(), self.cfg.variant);
        }
        let planes = input.planes();
        if planes.len() != self.towers.len() {
            bail!("policy: {} input planes for a policy of {}", planes.len(), self.towers.len());
        }
        let mut feats = Vec::new();
        let mut batch = None;
        for ((plane, (name, c, s)), tower) in planes.into_iter().zip(self.cfg.inputs()).zip(&self.towers) {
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
        crate::ops::relu(&self.fc.forward(&Tensor::cat(&feats, 1)?)?)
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
    use std::collections::BTreeMap;

    fn plane(rng: &mut ChaCha8Rng, b: usize, c: usize, s: usize) -> Tensor {
        let v: Vec<f32> = (0..b * c * s * s).map(|_| rng.random::<f32>()).collect();
        Tensor::from_vec(v, (b, c, s, s), &Device::Cpu).unwrap()
    }

    fn input(cfg: &PolicyConfig, b: usize, seed: u64) -> PolicyInput {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut planes: Vec<Tensor> = cfg.inputs().into_iter().map(|(_, c, s)| plane(&mut rng, b, c, s)).collect();
        let p2 = (planes.len() == 3).then(|| planes.remove(2));
        let [p0, p1] = <[Tensor; 2]>::try_from(planes).unwrap();
        match cfg.variant {
            PolicyVariant::Ours => PolicyInput::Ours { map: p0, mask: p1, memory: p2 },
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

    /// A memory map is a third tower on `ours`; its input moves the outputs, a missing or
    /// mis-shaped memory plane is refused, and other variants cannot have one.
    #[test]
    fn the_memory_map_is_a_third_input_of_ours() {
        let cfg =
            PolicyConfig { memory: Some(MemoryMap { cells: 8, scale: 2 }), ..PolicyConfig::tiny(PolicyVariant::Ours) };
        assert_eq!(cfg.inputs()[2], ("memory", MEMORY_CHANNELS, 8));
        let m = Model::<Policy>::new(&cfg, 3, &Device::Cpu).unwrap();
        let x = input(&cfg, 2, 1);
        let a = m.net.forward(&x).unwrap().logits.to_vec2::<f32>().unwrap();
        let PolicyInput::Ours { map, mask, memory } = x else { panic!() };
        let zeros = memory.as_ref().unwrap().zeros_like().unwrap();
        let other = PolicyInput::Ours { map: map.clone(), mask: mask.clone(), memory: Some(zeros) };
        assert_ne!(m.net.forward(&other).unwrap().logits.to_vec2::<f32>().unwrap(), a);
        assert!(m.net.forward(&PolicyInput::Ours { map: map.clone(), mask: mask.clone(), memory: None }).is_err());
        let wrong = Tensor::zeros((2, 1, 8, 8), DType::F32, &Device::Cpu).unwrap();
        assert!(m.net.forward(&PolicyInput::Ours { map, mask, memory: Some(wrong) }).is_err());
        let aop = PolicyConfig { memory: cfg.memory, ..PolicyConfig::tiny(PolicyVariant::Aop) };
        assert!(Model::<Policy>::new(&aop, 3, &Device::Cpu).is_err());
        // Configurations without one serialise as before (checkpoints and presets keep their bytes).
        let plain = serde_json::to_value(PolicyConfig::tiny(PolicyVariant::Ours)).unwrap();
        assert!(plain.get("memory").is_none());
        let back: PolicyConfig = serde_json::from_value(serde_json::to_value(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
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

    fn gru_config() -> PolicyConfig {
        PolicyConfig {
            core: Core::Gru { hidden: 8 },
            prev_action: true,
            prev_reward: true,
            ..PolicyConfig::tiny(PolicyVariant::Ours)
        }
    }

    /// Previous inputs of `rows` rows, with episode starts where `starts` says.
    fn prev_of(starts: &[bool], seed: u64) -> (Vec<Option<u32>>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        starts
            .iter()
            .map(|&s| if s { (None, 0.0) } else { (Some(rng.random_range(0..6)), rng.random_range(-1.0..1.0)) })
            .unzip()
    }

    fn random_state(b: usize, h: usize, seed: u64) -> Tensor {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let v: Vec<f32> = (0..b * h).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(v, (b, h), &Device::Cpu).unwrap()
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()
    }

    #[test]
    fn configs_without_the_core_fields_are_feedforward() {
        let mut json = serde_json::to_value(PolicyConfig::small()).unwrap();
        let obj = json.as_object_mut().unwrap();
        for k in ["core", "prev_action", "prev_reward"] {
            assert!(obj.remove(k).is_some(), "{k} is serialised");
        }
        let old: PolicyConfig = serde_json::from_value(json).unwrap();
        assert_eq!(old, PolicyConfig::small());
        assert_eq!((old.core, old.state_size(), old.has_memory()), (Core::Feedforward, 0, false));
        let gru = gru_config();
        let text = serde_json::to_string(&gru).unwrap();
        assert!(text.contains(r#""core":{"kind":"gru","hidden":8}"#), "{text}");
        assert_eq!(serde_json::from_str::<PolicyConfig>(&text).unwrap(), gru);
        assert_eq!((gru.state_size(), gru.has_memory()), (8, true));
        assert!(serde_json::from_str::<Core>(r#"{"kind":"gru"}"#).is_err());
        assert!(serde_json::from_str::<Core>(r#"{"kind":"lstm","hidden":3}"#).is_err());
        assert!(Model::<Policy>::new(&PolicyConfig { core: Core::Gru { hidden: 0 }, ..gru }, 1, &Device::Cpu).is_err());
    }

    /// The feedforward policy gives the same bits through every entry point, whatever the state
    /// and previous inputs say.
    #[test]
    fn feedforward_step_and_sequence_are_the_plain_forward() {
        let cfg = PolicyConfig::tiny(PolicyVariant::Ours);
        let m = Model::<Policy>::new(&cfg, 3, &Device::Cpu).unwrap();
        let x = input(&cfg, 6, 1);
        let plain = m.net.forward(&x).unwrap();
        let starts = [true, false, false, false, true, false];
        let (actions, rewards) = prev_of(&starts, 2);
        let prev = PrevInputs { actions: &actions, rewards: &rewards };
        let h = m.net.initial_state(6).unwrap();
        assert_eq!(h.dims(), [6, 0]);
        let (step, h1) = m.net.forward_step(&x, &prev, &h).unwrap();
        let (seq, h2) = m.net.forward_seq(&x, 3, &prev, &starts, &m.net.initial_state(2).unwrap()).unwrap();
        for out in [&step, &seq] {
            assert_eq!(bits(&out.logits), bits(&plain.logits));
            assert_eq!(bits(&out.value), bits(&plain.value));
        }
        assert_eq!((h1.dims(), h2.dims()), ([6, 0].as_slice(), [2, 0].as_slice()));
        assert!(m.net.forward_step(&x, &prev, &m.net.initial_state(5).unwrap()).is_err());
        assert!(m.net.forward_seq(&x, 4, &prev, &starts, &h2).is_err(), "6 rows are not 4 steps");
    }

    /// The sequence forward is the step forward iterated, with the state zeroed at starts (so a
    /// start forgets what came before it), and the previous inputs matter.
    #[test]
    fn gru_sequence_is_the_iterated_step_with_resets() {
        let cfg = gru_config();
        let m = Model::<Policy>::new(&cfg, 4, &Device::Cpu).unwrap();
        let (t, b) = (4, 2);
        let x = input(&cfg, t * b, 5);
        let starts = [false, true, false, false, true, false, false, false];
        let (actions, rewards) = prev_of(&starts, 6);
        let h0 = random_state(b, 8, 7);
        let (seq, last) =
            m.net.forward_seq(&x, t, &PrevInputs { actions: &actions, rewards: &rewards }, &starts, &h0).unwrap();
        assert_eq!((seq.logits.dims(), seq.value.dims()), ([t * b, NUM_ACTIONS].as_slice(), [t * b].as_slice()));
        let rows = |x: &PolicyInput, r: usize| {
            let PolicyInput::Ours { map, mask, memory } = x else { panic!() };
            PolicyInput::Ours {
                map: map.narrow(0, r, b).unwrap(),
                mask: mask.narrow(0, r, b).unwrap(),
                memory: memory.as_ref().map(|m| m.narrow(0, r, b).unwrap()),
            }
        };
        let mut h = h0.clone();
        for s in 0..t {
            let keep: Vec<f32> = starts[s * b..(s + 1) * b].iter().map(|&x| if x { 0.0 } else { 1.0 }).collect();
            h = h.broadcast_mul(&Tensor::from_vec(keep, (b, 1), &Device::Cpu).unwrap()).unwrap();
            let prev = PrevInputs { actions: &actions[s * b..(s + 1) * b], rewards: &rewards[s * b..(s + 1) * b] };
            let (out, next) = m.net.forward_step(&rows(&x, s * b), &prev, &h).unwrap();
            let want = seq.logits.narrow(0, s * b, b).unwrap();
            let diff = (out.logits - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "step {s}: {diff}");
            h = next;
        }
        let diff = (h - &last).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5);
        // Environment 1 starts at step 0: its outputs do not depend on its h0; environment 0's do.
        let other = random_state(b, 8, 8);
        let (seq2, _) =
            m.net.forward_seq(&x, t, &PrevInputs { actions: &actions, rewards: &rewards }, &starts, &other).unwrap();
        let l1 = seq.logits.to_vec2::<f32>().unwrap();
        let l2 = seq2.logits.to_vec2::<f32>().unwrap();
        for s in 0..t {
            assert_eq!(l1[s * b + 1], l2[s * b + 1], "env 1 started afresh");
        }
        assert_ne!(l1[0], l2[0], "env 0 remembers its h0");
        // The previous action is an input.
        let mut moved = actions.clone();
        moved[2] = Some((actions[2].unwrap() + 1) % 6);
        let (seq3, _) =
            m.net.forward_seq(&x, t, &PrevInputs { actions: &moved, rewards: &rewards }, &starts, &h0).unwrap();
        assert_ne!(seq3.logits.to_vec2::<f32>().unwrap()[2], l1[2]);
        // The GRU's variables: zero biases, Kaiming-bounded weights.
        let vars = var_bytes(m.varmap());
        let get = |n: &str| &vars.iter().find(|(k, _)| k == n).unwrap().1;
        assert!(get("core.ih.bias").iter().chain(get("core.hh.bias")).all(|v| *v == 0.0));
        let bound = (6.0f32 / 8.0).sqrt();
        let w = get("core.hh.weight");
        assert!(w.len() == 24 * 8 && w.iter().all(|v| v.abs() <= bound) && w.iter().any(|v| v.abs() > bound / 2.0));
    }

    /// Back-propagation through a 4-step sequence (an episode start in the middle of environment
    /// 1's) against central finite differences, on entries of the GRU's, the fully connected
    /// layer's and a head's weights; and the gradient reaches the first step's observation
    /// through the recurrence, except across a start.
    #[test]
    fn bptt_gradients_match_finite_differences() {
        let cfg = gru_config();
        let m = Model::<Policy>::new(&cfg, 9, &Device::Cpu).unwrap();
        let (t, b) = (4, 2);
        let x = input(&cfg, t * b, 10);
        let starts = [false, false, false, false, false, true, false, false];
        let (actions, rewards) = prev_of(&starts, 11);
        let h0 = random_state(b, 8, 12);
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let wl: Vec<f32> = (0..t * b * NUM_ACTIONS).map(|_| rng.random_range(-1.0..1.0)).collect();
        let wv: Vec<f32> = (0..t * b).map(|_| rng.random_range(-1.0..1.0)).collect();
        let wl = Tensor::from_vec(wl, (t * b, NUM_ACTIONS), &Device::Cpu).unwrap();
        let wv = Tensor::from_vec(wv, t * b, &Device::Cpu).unwrap();
        let loss_of = |x: &PolicyInput| {
            let prev = PrevInputs { actions: &actions, rewards: &rewards };
            let (out, _) = m.net.forward_seq(x, t, &prev, &starts, &h0).unwrap();
            let a = (out.logits * &wl).unwrap().sum_all().unwrap();
            let v = (out.value * &wv).unwrap().sum_all().unwrap();
            (a + v).unwrap()
        };
        let grads = loss_of(&x).backward().unwrap();
        let vars: BTreeMap<String, candle_core::Var> =
            m.varmap().data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        let eps = 1e-2f32;
        let mut checked = 0;
        for name in ["core.hh.weight", "core.ih.weight", "core.hh.bias", "core.ih.bias", "fc.weight", "critic.weight"] {
            let var = &vars[name];
            let g = grads.get(var.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let w0 = var.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let mut order: Vec<usize> = (0..g.len()).collect();
            order.sort_by(|&i, &j| g[j].abs().total_cmp(&g[i].abs()));
            assert!(g[order[0]].abs() > 1e-2, "{name}: the largest gradient is {}", g[order[0]]);
            for &i in order.iter().take(4) {
                let at = |delta: f32| {
                    let mut w = w0.clone();
                    w[i] += delta;
                    var.set(&Tensor::from_vec(w, var.dims(), &Device::Cpu).unwrap()).unwrap();
                    f64::from(loss_of(&x).to_scalar::<f32>().unwrap())
                };
                let fd = ((at(eps) - at(-eps)) / (2.0 * f64::from(eps))) as f32;
                var.set(&Tensor::from_vec(w0.clone(), var.dims(), &Device::Cpu).unwrap()).unwrap();
                let tol = 2e-2 * g[i].abs().max(fd.abs()) + 2e-3;
                assert!((fd - g[i]).abs() <= tol, "{name}[{i}]: back-propagated {} vs finite differences {fd}", g[i]);
                checked += 1;
            }
        }
        assert_eq!(checked, 24);
        // The last step's value through the recurrence back to the first step's map: non-zero for
        // environment 0, exactly zero for environment 1 (its episode starts at step 2).
        let PolicyInput::Ours { map, mask, .. } = &x else { panic!() };
        let map = candle_core::Var::from_tensor(map).unwrap();
        let xv = PolicyInput::Ours { map: map.as_tensor().clone(), mask: mask.clone(), memory: None };
        let prev = PrevInputs { actions: &actions, rewards: &rewards };
        let (out, _) = m.net.forward_seq(&xv, t, &prev, &starts, &h0).unwrap();
        let last = out.value.narrow(0, (t - 1) * b, b).unwrap().sum_all().unwrap();
        let gm = last.backward().unwrap();
        let gm = gm.get(map.as_tensor()).unwrap();
        let row_norm = |r: usize| gm.get(r).unwrap().abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(row_norm(0) > 1e-6, "step 0 of env 0 reaches step 3: {}", row_norm(0));
        assert_eq!((row_norm(1), row_norm(b + 1)), (0.0, 0.0), "env 1's steps before its start do not");
        assert!(row_norm(2 * b + 1) > 1e-6);
        let ghh = grads.get(vars["core.hh.weight"].as_tensor()).unwrap();
        assert!(ghh.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 1e-3);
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
        // A checkpoint written before the core fields existed loads into the feedforward policy.
        let cfg = PolicyConfig::tiny(PolicyVariant::Gaple);
        let mut old = serde_json::to_value(&cfg).unwrap();
        for k in ["core", "prev_action", "prev_reward"] {
            old.as_object_mut().unwrap().remove(k);
        }
        let old_path = dir.path().join("old.safetensors");
        crate::checkpoint::save_with(&old_path, Policy::KIND, &old, a.varmap(), &Default::default()).unwrap();
        let c = Model::<Policy>::new(&cfg, 7, &Device::Cpu).unwrap();
        c.load(&old_path).unwrap();
        assert_eq!(var_bytes(c.varmap()), var_bytes(a.varmap()));
        let gru_cfg = PolicyConfig { core: Core::Gru { hidden: 4 }, ..cfg };
        let gru = Model::<Policy>::new(&gru_cfg, 5, &Device::Cpu).unwrap();
        assert!(gru.load(&old_path).unwrap_err().to_string().contains("/core"));
    }
}
