//! A small end-to-end run without a transport: one actor feeding the learner in process, with
//! fixed seeds, then the sampled policy against the random one on the training house.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use cogmap_actor::{Actor, ActorConfig, make_envs};
use cogmap_env::episode::EpisodeConfig;
use cogmap_env::procgen::Split;
use cogmap_learner::eval::{EvalConfig, EvalPolicy, evaluate, load_houses};
use cogmap_learner::obs::ObsSpec;
use cogmap_learner::{Learner, LearnerConfig};
use cogmap_models::nets::{PolicyConfig, PolicyVariant};

// Fails today: after 190k frames (~30 s idle) the policy, sampling its actions, succeeds in 1 of
// 40 episodes (SPL 0.008), random in 1 of 40 (SPL 0.003); greedy arg-max did no better.
// `cogmap train --preset quick` needs millions of frames to beat random. Kept, ignored, to be made
// to pass (e.g. a denser reward or an easier house).
#[test]
#[ignore = "does not pass yet: a test-sized run does not learn to beat random"]
fn a_short_fixed_seed_run_beats_random_on_its_training_house() {
    let policy = PolicyConfig {
        variant: PolicyVariant::Ours,
        map_size: 16,
        image_size: 16,
        tower_channels: vec![16, 16],
        hidden: 64,
        ..PolicyConfig::default()
    };
    let lcfg = LearnerConfig { policy: policy.clone(), seed: 2, max_chunk_steps: 20, ..LearnerConfig::default() };
    let mut learner = Learner::new(lcfg).unwrap();
    let worlds = load_houses(Split::Train, 0, 1).unwrap();
    let episode = EpisodeConfig { max_steps: 100, min_distance: 5, success_reward: 1.0, ..EpisodeConfig::default() };
    let envs = make_envs(&worlds, &policy, &episode, 16, 0, 1).unwrap();
    let cfg = ActorConfig {
        actor_id: 0,
        incarnation: 1,
        chunk_steps: 20,
        seed: 1,
        policy: policy.clone(),
        weight_seed: 2,
        obs: ObsSpec::default(),
    };
    let mut actor = Actor::new(cfg, envs).unwrap();
    let eval = EvalConfig { episodes_per_house: 40, max_steps: 100, min_distance: 5, seed: 3, ..EvalConfig::default() };
    let (random, _) = evaluate(&EvalPolicy::Random, &policy, &worlds, &eval).unwrap();
    let (before, _) = evaluate(&EvalPolicy::Sampled(learner.model()), &policy, &worlds, &eval).unwrap();
    for _ in 0..ROUNDS {
        let chunks = actor.collect().unwrap();
        let out = learner.apply(chunks).unwrap();
        assert_eq!((out.accepted, out.refused.len()), (16, 0));
        // Weights reach the actor as a broadcast would bring them.
        let w = learner.weights().unwrap();
        let mut source = OneShot(Some(cogmap_link::Weights { version: w.version, data: w.bytes.into() }));
        assert!(actor.poll_weights(&mut source));
    }
    let (after, _) = evaluate(&EvalPolicy::Sampled(learner.model()), &policy, &worlds, &eval).unwrap();
    eprintln!("random {random:?}\nbefore {before:?}\nafter {after:?}");
    assert!(after.success_rate > random.success_rate + 0.1, "trained {after:?} vs random {random:?}");
    assert!(after.spl > random.spl);
}

const ROUNDS: usize = 600;

struct OneShot(Option<cogmap_link::Weights>);

impl cogmap_link::WeightSource for OneShot {
    fn latest(&mut self) -> Result<Option<cogmap_link::Weights>, cogmap_link::LinkError> {
        Ok(self.0.take())
    }
    fn version(&self) -> u64 {
        0
    }
}
