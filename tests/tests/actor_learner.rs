//! The actor and the learner together, in one process and without a transport: the actor's
//! chunks are what the learner accepts, the learner's broadcasts are what the actor follows, and a
//! short fixed-seed run learns.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;

use cogmap_actor::{Actor, ActorConfig, make_envs};
use cogmap_learner::{Learner, LearnerConfig};
use cogmap_models::nets::{PolicyConfig, PolicyVariant};
use cogmap_models::optim::LrSchedule;
use cogmap_rollout::eval::{EvalConfig, EvalPolicy, evaluate, load_houses};
use cogmap_rollout::obs::PlaneSpec;
use cogmap_rollout::{Chunk, WeightsSnapshot};
use cogmap_sim::episode::{EpisodeConfig, World};
use cogmap_sim::procgen::{Split, generate_split};
use cogmap_transport::{TransportError, WeightSource, Weights};

/// Hands out one set of weights, as a broadcast would bring them.
struct OneShot(Option<Weights>);

impl OneShot {
    fn of(w: WeightsSnapshot) -> Self {
        Self(Some(Weights { version: w.version, data: w.bytes.into() }))
    }
}

impl WeightSource for OneShot {
    fn latest(&mut self) -> Result<Option<Weights>, TransportError> {
        Ok(self.0.take())
    }
    fn version(&self) -> u64 {
        0
    }
}

#[test]
fn the_learner_accepts_the_actors_chunks_once_and_the_actor_follows_its_weights() {
    let policy = PolicyConfig::tiny(PolicyVariant::Ours);
    let steps = 8;
    let lcfg = LearnerConfig { policy: policy.clone(), seed: 5, max_chunk_steps: steps, ..LearnerConfig::default() };
    let mut learner = Learner::new(lcfg).unwrap();
    let world = Arc::new(World::new(generate_split(Split::Train, 0).unwrap()).unwrap());
    let episode = EpisodeConfig { max_steps: 12, ..EpisodeConfig::default() };
    let envs = make_envs(&[world], &policy, &episode, 3, 9, 1).unwrap();
    let cfg = ActorConfig {
        actor_id: 9,
        incarnation: 1,
        chunk_steps: steps,
        seed: 1,
        policy: policy.clone(),
        weight_seed: 5,
        obs: PlaneSpec::default(),
    };
    let mut actor = Actor::new(cfg, envs).unwrap();
    for round in 0..5u64 {
        let chunks = actor.collect().unwrap();
        assert_eq!(chunks.len(), 3);
        // A resent chunk (e.g. after a reconnect) is dropped, not applied twice.
        let mut wire: Vec<Chunk> = chunks.iter().map(|c| Chunk::decode(&c.encode().unwrap()).unwrap()).collect();
        wire.push(wire[0].clone());
        let out = learner.apply(wire).unwrap();
        assert_eq!((out.accepted, out.duplicates, out.refused.len()), (3, 1, 0), "round {round}");
        assert_eq!(out.updates.len(), 1);
        assert!(out.updates[0].loss.total.is_finite() && out.updates[0].grad_norm.is_finite());
        assert!(out.broadcast_due);
        assert!(actor.poll_weights(&mut OneShot::of(learner.weights().unwrap())));
        assert_eq!(actor.weight_version(), round + 1);
    }
    let c = learner.counters();
    let stats = actor.stats();
    assert_eq!((c.updates, c.frames, c.episodes, c.duplicates), (5, stats.steps, stats.episodes, 5));
    assert!(stats.episodes > 0, "12-step episodes end inside 40-step runs");
    // An older broadcast is ignored.
    let older = Learner::new(LearnerConfig { policy, seed: 5, ..LearnerConfig::default() }).unwrap();
    assert!(!actor.poll_weights(&mut OneShot::of(older.weights().unwrap())));
    assert_eq!(actor.weight_version(), learner.version());
}

/// `Split::Train` house 2: one 6 x 6 m room with three targets (bed, wardrobe, potted plant), small
/// enough for a test-sized run to learn in (`cogmap train` needs millions of frames in 8 houses).
const HOUSE: u64 = 2;
/// Training and evaluation episodes alike; random starts anywhere in the room.
const MAX_STEPS: u32 = 50;
const MIN_DISTANCE: u32 = 5;
const ENVS: usize = 16;
/// Short chunks: more updates for the same frames (n-step returns of 10 steps).
const CHUNK_STEPS: usize = 10;
/// 800 rounds of 16 x 10 steps: 128k frames, 800 updates.
const ROUNDS: usize = 800;
const EVAL_EPISODES: usize = 100;

// Every target of the house is drawn per episode, in training as in `evaluate` (which has no
// target setting), so the policy must learn to turn until the mask shows the target and then
// approach it. Measured with these seeds: the sampled policy succeeds in 57 of 100 episodes (SPL
// 0.36) with 1 rayon thread and in 42 (SPL 0.29) with 2, the random one in 1 (SPL 0.003); other
// learner seeds (1 thread, min_distance 3) gave 30 to 57. The greedy policy is printed but not
// asserted: being memoryless it loops wherever it errs twice, and its figures swing between runs
// (15 to 46 successes).
#[test]
fn a_short_fixed_seed_run_beats_random_on_its_training_house() {
    let policy = PolicyConfig::small();
    let lcfg = LearnerConfig {
        policy: policy.clone(),
        seed: 2,
        lr: LrSchedule::Constant { lr: 1e-3 },
        max_chunk_steps: CHUNK_STEPS,
        // The figures above were measured with step-limit ends as terminals; with timeouts
        // bootstrapped this seed's sampled policy succeeded in 20 of 100 episodes, not 63.
        bootstrap_timeouts: false,
        ..LearnerConfig::default()
    };
    let mut learner = Learner::new(lcfg).unwrap();
    let worlds = load_houses(Split::Train, HOUSE, 1).unwrap();
    let episode = EpisodeConfig {
        max_steps: MAX_STEPS,
        min_distance: MIN_DISTANCE,
        success_reward: 1.0,
        ..EpisodeConfig::default()
    };
    let envs = make_envs(&worlds, &policy, &episode, ENVS, 0, 1).unwrap();
    let cfg = ActorConfig {
        actor_id: 0,
        incarnation: 1,
        chunk_steps: CHUNK_STEPS,
        seed: 1,
        policy: policy.clone(),
        weight_seed: 2,
        obs: PlaneSpec::default(),
    };
    let mut actor = Actor::new(cfg, envs).unwrap();
    let eval = EvalConfig {
        episodes_per_house: EVAL_EPISODES,
        max_steps: MAX_STEPS,
        min_distance: MIN_DISTANCE,
        seed: 3,
        ..EvalConfig::default()
    };
    let (random, _) = evaluate(&EvalPolicy::Random, &policy, &worlds, &eval).unwrap();
    let (before, _) = evaluate(&EvalPolicy::Sampled(learner.model()), &policy, &worlds, &eval).unwrap();
    for _ in 0..ROUNDS {
        let chunks = actor.collect().unwrap();
        let out = learner.apply(chunks).unwrap();
        assert_eq!((out.accepted, out.refused.len()), (ENVS, 0));
        // Weights reach the actor as a broadcast would bring them.
        assert!(actor.poll_weights(&mut OneShot::of(learner.weights().unwrap())));
    }
    assert_eq!(actor.weight_version(), ROUNDS as u64);
    let (after, _) = evaluate(&EvalPolicy::Sampled(learner.model()), &policy, &worlds, &eval).unwrap();
    let (greedy, _) = evaluate(&EvalPolicy::Greedy(learner.model()), &policy, &worlds, &eval).unwrap();
    let stats = actor.stats();
    eprintln!(
        "training: {} episodes, {} successes\nrandom {random:?}\nbefore {before:?}\nafter  {after:?}\ngreedy {greedy:?}",
        stats.episodes, stats.successes
    );
    assert_eq!(after.episodes, EVAL_EPISODES);
    assert!(after.success_rate >= random.success_rate + 0.2, "trained {after:?} vs random {random:?}");
    assert!(after.success_rate >= before.success_rate + 0.2, "trained {after:?} vs untrained {before:?}");
    assert!(after.spl >= random.spl + 0.1, "trained {after:?} vs random {random:?}");
}
