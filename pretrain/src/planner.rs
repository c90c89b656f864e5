//! The planner's task (thesis §4.4): 3-scale egocentric semantic maps and a one-hot target to the
//! oracle's action, trained with the cross-entropy of the set of optimal actions (the thesis uses
//! the single expert action's; validation reports both); and the planner as a policy over
//! ground-truth semantic maps in the evaluation harness's episodes ([`cogmap_rollout::eval`]).

use candle_core::{Device, Tensor};
use cogmap_dataset::{NUM_ACTIONS, PlannerSamples};
use cogmap_models::loss::{class_cross_entropy, set_cross_entropy};
use cogmap_models::nets::planner::{PlannerInput, PlannerOutput};
use cogmap_models::nets::{Model, Planner, PlannerConfig, one_hot};
use cogmap_rollout::eval::{Agent, EvalError, Streams, draw};
use cogmap_sim::episode::Env;
use cogmap_sim::nav::{Action, State};
use cogmap_sim::render::Pose;
use cogmap_sim::scene::Scene;
use cogmap_sim::topdown::semantic_pyramid_at;
use rayon::prelude::*;

use crate::batch::{PlannerBatch, planner_batch};
use crate::error::{PretrainError, Result};
use crate::trainer::{Metrics, Task};

const EVAL_BATCH: usize = 128;

/// Checks that a dataset's maps have the planner's sides: a planner evaluated on maps of other
/// extents than it was trained on sees another world.
pub fn check_extents(sample: &cogmap_dataset::SampleConfig, cfg: &PlannerConfig) -> Result<()> {
    if sample.planner_extents_m.as_slice() != cfg.scale_extents_m.as_slice() {
        return Err(PretrainError::Mismatch(format!(
            "the dataset's planner maps span {:?} m, the planner's scales {:?} m",
            sample.planner_extents_m, cfg.scale_extents_m
        )));
    }
    Ok(())
}

/// Checks that samples fit a planner configuration.
pub fn check_fit(s: &PlannerSamples, cfg: &PlannerConfig, what: &str) -> Result<()> {
    if s.classes != cfg.num_classes || s.cells != cfg.map_size || cfg.scale_extents_m.len() != 3 {
        return Err(PretrainError::Mismatch(format!(
            "{what}: {} classes on {} cells, the planner takes {} classes on {} cells at {} scales",
            s.classes,
            s.cells,
            cfg.num_classes,
            cfg.map_size,
            cfg.scale_extents_m.len()
        )));
    }
    if s.n == 0 {
        return Err(PretrainError::Mismatch(format!("{what} has no samples")));
    }
    Ok(())
}

/// Scales the value-iteration kernels of a freshly initialised planner by `factor`. With the
/// Kaiming bound of a 2-channel 3x3 kernel the value map can grow by a factor of ~2.5 per
/// iteration, so K = 15 iterations start with values (and losses) in the thousands; a damped
/// kernel starts contractive and lets training find the discount itself.
pub fn damp_value_iteration(model: &Model<Planner>, factor: f64) -> Result<()> {
    let data = model.varmap().data().lock().map_err(|_| PretrainError::Config("the VarMap lock is poisoned".into()))?;
    for (name, var) in data.iter() {
        if name.ends_with(".vi.weight") {
            var.set(&(var.as_tensor() * factor)?)?;
        }
    }
    Ok(())
}

/// The optimal-action sets of a batch as a (B, 6) f32 tensor of 0/1.
fn optimal_sets(b: &PlannerBatch, device: &Device) -> Result<Tensor> {
    let sets: Vec<f32> = b.optimal.iter().map(|&o| f32::from(o)).collect();
    let n = sets.len() / NUM_ACTIONS;
    Ok(Tensor::from_vec(sets, (n, NUM_ACTIONS), device)?)
}

/// Arg-max actions of a batch of logits.
fn argmax(logits: &Tensor) -> Result<Vec<u32>> {
    Ok(logits.argmax(1)?.to_vec1::<u32>()?)
}

/// Training and validation samples of the planner.
pub struct PlannerTask {
    /// Training samples.
    pub train: PlannerSamples,
    /// Held-out samples (validation houses).
    pub val: PlannerSamples,
    /// Where tensors live.
    pub device: Device,
}

impl Task for PlannerTask {
    type Net = Planner;

    fn len(&self) -> usize {
        self.train.n
    }

    /// The set cross-entropy over every optimal action ([`set_cross_entropy`]): the oracle has
    /// 2.5 optimal actions per state on average, and the label among them is an arbitrary pick.
    fn loss(&self, net: &Planner, idx: &[usize], mirror: &[bool]) -> Result<Tensor> {
        let b = planner_batch(&self.train, idx, mirror, &self.device)?;
        Ok(set_cross_entropy(&net.forward(&b.input)?.logits, &optimal_sets(&b, &self.device)?)?)
    }

    fn validate(&self, net: &Planner) -> Result<Metrics> {
        let (mut optimal, mut labelled, mut loss, mut label_loss) = (0usize, 0usize, 0f64, 0f64);
        let all: Vec<usize> = (0..self.val.n).collect();
        for chunk in all.chunks(EVAL_BATCH) {
            let b = planner_batch(&self.val, chunk, &vec![false; chunk.len()], &self.device)?;
            let logits = net.forward(&b.input)?.logits;
            loss += f64::from(set_cross_entropy(&logits, &optimal_sets(&b, &self.device)?)?.to_scalar::<f32>()?)
                * chunk.len() as f64;
            label_loss += f64::from(class_cross_entropy(&logits, &b.actions)?.to_scalar::<f32>()?) * chunk.len() as f64;
            let want = b.actions.to_vec1::<u32>()?;
            for (k, a) in argmax(&logits)?.into_iter().enumerate() {
                optimal += usize::from(b.optimal[k * 6 + a as usize] != 0);
                labelled += usize::from(a == want[k]);
            }
        }
        let n = self.val.n.max(1) as f64;
        Ok(Metrics::from([
            ("action_accuracy".to_string(), optimal as f64 / n),
            ("label_accuracy".to_string(), labelled as f64 / n),
            ("loss".to_string(), loss / n),
            ("label_loss".to_string(), label_loss / n),
        ]))
    }

    fn primary_metric(&self) -> &'static str {
        "action_accuracy"
    }
}

/// The planner's input at agent states: the ground-truth semantic maps of sides `extents` of each
/// (scene, state), class axis first, with the one-hot target classes: what the dataset's planner
/// samples hold for the same state and extents.
pub fn observe(
    scenes: &[(&Scene, State, u8)],
    classes: usize,
    cells: usize,
    extents: &[f32],
    device: &Device,
) -> Result<PlannerInput> {
    let one = cells * cells * classes;
    let per: Vec<Vec<f32>> = scenes
        .par_iter()
        .map(|&(scene, state, _)| {
            let mut raw = vec![0u8; 3 * one];
            semantic_pyramid_at(scene, Pose::from(state), cells, extents, &mut raw);
            // cell-major (i, j, class) to class-first (class, i, j), per scale
            let mut out = vec![0f32; 3 * one];
            for s in 0..3 {
                let (src, dst) = (&raw[s * one..(s + 1) * one], &mut out[s * one..(s + 1) * one]);
                for cell in 0..cells * cells {
                    for c in 0..classes {
                        dst[c * cells * cells + cell] = f32::from(src[cell * classes + c]);
                    }
                }
            }
            out
        })
        .collect();
    let b = scenes.len();
    let mut maps = Vec::with_capacity(3);
    for s in 0..3 {
        let mut v = Vec::with_capacity(b * one);
        for p in &per {
            v.extend_from_slice(&p[s * one..(s + 1) * one]);
        }
        maps.push(Tensor::from_vec(v, (b, classes, cells, cells), device)?);
    }
    let targets: Vec<u32> = scenes.iter().map(|&(_, _, t)| u32::from(t)).collect();
    Ok(PlannerInput { maps, target: one_hot(&targets, classes, device)? })
}

/// The planner as a policy on the ground-truth maps: greedy (the arg-max of its logits) or
/// drawing from its softmax with one seeded stream per episode. A memoryless greedy policy repeats
/// itself wherever it is wrong twice in a row (turn left, turn right, ...); sampling is how the
/// thesis's A3C policies act and breaks such loops.
pub struct PlannerPolicy<'a> {
    /// The network.
    pub net: &'a Planner,
    /// Where tensors live.
    pub device: Device,
    /// `Some`: sample actions, episode `i` from stream `i`; `None`: the arg-max.
    pub sample: Option<Streams>,
    /// The softmax temperature of sampling: below 1 the policy follows its arg-max more often and
    /// still breaks loops.
    pub temperature: f64,
}

impl<'a> PlannerPolicy<'a> {
    /// The greedy policy of `net`.
    pub fn greedy(net: &'a Planner, device: &Device) -> Self {
        Self { net, device: device.clone(), sample: None, temperature: 1.0 }
    }

    /// The policy sampling from `net`'s softmax at `temperature` (logits divided by it; must be
    /// positive) with the episodes' `streams`.
    pub fn sampled(net: &'a Planner, device: &Device, streams: Streams, temperature: f64) -> Self {
        Self { net, device: device.clone(), sample: Some(streams), temperature }
    }

    /// The planner's outputs at given (scene, state, target class) triples.
    pub fn outputs_at(&self, obs: &[(&Scene, State, u8)]) -> Result<PlannerOutput> {
        let cfg = cogmap_models::nets::Network::config(self.net);
        let input = observe(obs, cfg.num_classes, cfg.map_size, &cfg.scale_extents_m, &self.device)?;
        Ok(self.net.forward(&input)?)
    }

    /// The greedy actions at given (scene, state, target class) triples.
    pub fn actions_at(&self, obs: &[(&Scene, State, u8)]) -> Result<Vec<Action>> {
        let mut out = Vec::with_capacity(obs.len());
        for chunk in obs.chunks(EVAL_BATCH) {
            let logits = self.outputs_at(chunk)?.logits;
            out.extend(argmax(&logits)?.into_iter().map(|a| Action::from_index(a).unwrap_or(Action::MoveForward)));
        }
        Ok(out)
    }

    fn sampled_actions(
        &self,
        ids: &[usize],
        obs: &[(&Scene, State, u8)],
        streams: &mut Streams,
    ) -> Result<Vec<Action>> {
        let mut out = Vec::with_capacity(obs.len());
        for (chunk, ids) in obs.chunks(EVAL_BATCH).zip(ids.chunks(EVAL_BATCH)) {
            let logits = (self.outputs_at(chunk)?.logits / self.temperature)?;
            let probs = candle_nn::ops::softmax(&logits, 1)?.to_vec2::<f32>()?;
            for (row, &id) in probs.iter().zip(ids) {
                out.push(Action::from_index(draw(row, streams.get(id)?)).unwrap_or(Action::MoveForward));
            }
        }
        Ok(out)
    }
}

/// The ground-truth observations of episodes: (scene, state, target class).
fn observations<'e>(envs: &[&'e Env]) -> Vec<(&'e Scene, State, u8)> {
    envs.iter().map(|e| (e.world().scene().as_ref(), e.state(), e.target().class_id())).collect()
}

impl Agent for PlannerPolicy<'_> {
    fn act(&mut self, ids: &[usize], envs: &[&Env]) -> Result<Vec<Action>, EvalError> {
        let obs = observations(envs);
        let actions = match self.sample.take() {
            Some(mut streams) => {
                let actions = self.sampled_actions(ids, &obs, &mut streams);
                self.sample = Some(streams);
                actions
            }
            None => self.actions_at(&obs),
        };
        actions.map_err(|e| EvalError::Policy(e.to_string().into()))
    }
}

/// The states of each episode's shortest path (start to the last state before the goal), with
/// the oracle's optimal actions there: the held-out states on which action accuracy is measured.
pub fn oracle_paths(envs: &[Env]) -> Vec<Vec<(State, Vec<Action>)>> {
    envs.iter()
        .map(|e| {
            let nav = e.world().nav();
            let oracle = &e.goals().oracle;
            let mut s = e.state();
            let mut out = Vec::new();
            while oracle.distance(s).is_some_and(|d| d > 0) {
                let opt = oracle.optimal_actions(nav, s);
                let Some(&a) = opt.first() else { break };
                out.push((s, opt));
                s = nav.step(s, a).0;
            }
            out
        })
        .collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use cogmap_dataset::{Kind, SampleConfig, sample_house};
    use cogmap_sim::category::Category;
    use cogmap_sim::episode::World;
    use cogmap_sim::procgen::{Split, generate_split};

    use super::*;
    use crate::preset::WIDE_SCALES;

    /// What the evaluation feeds the planner at a state is what the dataset trained it on there:
    /// for dataset samples (wide scales), some free state of the house gives exactly the sample's
    /// maps through [`observe`], the same one-hot target, and the oracle's optimal actions at that
    /// state are the sample's optimal set (same action indices and heading convention).
    #[test]
    fn evaluation_observations_and_labels_match_the_dataset() {
        let cfg = SampleConfig {
            image_size: 16,
            planner_cells: 8,
            planner_extents_m: WIDE_SCALES,
            ..SampleConfig::default()
        };
        let (split, index, n) = (Split::Train, 0, 4);
        let s = sample_house(Kind::Planner, split, index, n, 11, &cfg).unwrap().into_planner().unwrap();
        let world = World::new(generate_split(split, index).unwrap()).unwrap();
        let nav = world.nav();
        let dev = Device::Cpu;
        let batch = planner_batch(&s, &(0..n).collect::<Vec<_>>(), &vec![false; n], &dev).unwrap();
        let want: Vec<Vec<f32>> =
            batch.input.maps.iter().map(|m| m.flatten_all().unwrap().to_vec1().unwrap()).collect();
        let per = s.classes * s.cells * s.cells;
        let states: Vec<State> = nav.free_states().collect();
        for i in 0..n {
            let target = Category::from_class_id(s.targets[i]).unwrap();
            let goals = world.goals(target, cfg.planner_goal, &cfg.camera()).unwrap();
            let obs: Vec<(&Scene, State, u8)> =
                states.iter().map(|&st| (world.scene().as_ref(), st, s.targets[i])).collect();
            let mut found = false;
            for (chunk, sts) in obs.chunks(256).zip(states.chunks(256)) {
                let input = observe(chunk, s.classes, s.cells, &WIDE_SCALES, &dev).unwrap();
                let got: Vec<Vec<f32>> =
                    input.maps.iter().map(|m| m.flatten_all().unwrap().to_vec1().unwrap()).collect();
                for (k, &st) in sts.iter().enumerate() {
                    let same = (0..3).all(|sc| got[sc][k * per..(k + 1) * per] == want[sc][i * per..(i + 1) * per]);
                    if !same {
                        continue;
                    }
                    let opt: Vec<u8> = {
                        let mut f = vec![0u8; NUM_ACTIONS];
                        for a in goals.oracle.optimal_actions(nav, st) {
                            f[a.index()] = 1;
                        }
                        f
                    };
                    if opt == s.optimal[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS] {
                        found = true;
                        let t = input.target.to_vec2::<f32>().unwrap();
                        assert_eq!(t[k][usize::from(s.targets[i])], 1.0);
                    }
                }
            }
            assert!(found, "sample {i}: no state of the house is observed as the dataset recorded it");
        }
    }

    #[test]
    fn a_planner_of_other_scales_than_its_dataset_is_refused() {
        let thesis = SampleConfig::default();
        let wide = PlannerConfig { scale_extents_m: WIDE_SCALES.to_vec(), ..PlannerConfig::default() };
        assert!(check_extents(&thesis, &wide).is_err());
        assert!(check_extents(&thesis, &PlannerConfig::default()).is_ok());
        let wide_data = SampleConfig { planner_extents_m: WIDE_SCALES, ..SampleConfig::default() };
        assert!(check_extents(&wide_data, &wide).is_ok());
    }
}
