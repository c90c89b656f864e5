//! The library's pieces together, as an actor and the learner will use them (without a
//! transport): ground-truth observations, behaviour sampling with a weight replica, chunk
//! assembly, the binary encoding, learner updates and weight broadcasts.

use std::sync::Arc;

use candle_core::Device;
use cogmap_sim::episode::{Env, EpisodeConfig, World};
use cogmap_sim::nav::Action;
use cogmap_sim::procgen::{Split, generate_split};
use cogmap_sim::render::Camera;
use cogmap_learner::obs::{ObsSpec, batch_input, ground_truth};
use cogmap_learner::{Chunk, ChunkBuilder, ChunkHeader, EpisodeSummary, Learner, LearnerConfig, PolicyReplica};
use cogmap_models::nets::{PolicyConfig, PolicyVariant};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn actor_loop_feeds_the_learner_and_follows_its_weights() {
    let policy = PolicyConfig::tiny(PolicyVariant::Ours);
    let cfg =
        LearnerConfig { policy: policy.clone(), max_policy_lag: 4, max_chunk_steps: 8, ..LearnerConfig::default() };
    let mut learner = Learner::new(cfg).unwrap();
    let mut replica = PolicyReplica::new(&policy, 123, &Device::Cpu).unwrap();
    assert!(replica.update(&learner.weights().unwrap()).unwrap());

    let world = Arc::new(World::new(generate_split(Split::Train, 0).unwrap()).unwrap());
    let camera = Camera { width: policy.image_size, height: policy.image_size, ..Camera::default() };
    let episode = EpisodeConfig { max_steps: 12, ..EpisodeConfig::default() };
    let mut envs: Vec<Env> = (0..3).map(|i| Env::new(world.clone(), camera, episode.clone(), i).unwrap()).collect();
    let mut builders: Vec<ChunkBuilder> = (0..3).map(|_| ChunkBuilder::new(&policy, 8)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let spec = ObsSpec::default();
    let (mut sequence, mut steps, mut ended) = (0u64, 0u64, 0u64);

    for _round in 0..5 {
        let mut wire: Vec<Vec<u8>> = Vec::new();
        for _ in 0..8 {
            let obs: Vec<Vec<Vec<f32>>> = envs.iter().map(|e| ground_truth(e, &policy, &spec).unwrap()).collect();
            let out = replica.model().net.forward(&batch_input(&policy, &obs, &Device::Cpu).unwrap()).unwrap();
            let logits = out.logits.to_vec2::<f32>().unwrap();
            let values = out.value.to_vec1::<f32>().unwrap();
            for (i, env) in envs.iter_mut().enumerate() {
                let max = logits[i].iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let z: f32 = logits[i].iter().map(|l| (l - max).exp()).sum();
                let logp: Vec<f32> = logits[i].iter().map(|l| l - max - z.ln()).collect();
                let u: f32 = rng.random();
                let mut acc = 0.0;
                let a = logp.iter().position(|lp| {
                    acc += lp.exp();
                    u < acc
                });
                let a = a.unwrap_or(5);
                let r = env.step(Action::ALL[a]);
                steps += 1;
                let end = r.done.then(|| {
                    let s = env.stats();
                    EpisodeSummary {
                        episode_return: s.ret,
                        length: s.steps,
                        success: s.success,
                        min_steps: s.min_steps,
                    }
                });
                if r.done {
                    ended += 1;
                    env.reset().unwrap();
                }
                builders[i].push(&obs[i][..], a as u8, r.reward, logp[a], values[i], end).unwrap();
            }
        }
        for (i, (env, b)) in envs.iter().zip(&mut builders).enumerate() {
            assert!(b.is_full());
            let header = ChunkHeader {
                actor_id: 9,
                incarnation: 1,
                sequence,
                env_id: i as u64,
                weight_version: replica.version().unwrap(),
            };
            sequence += 1;
            let chunk = b.finish(&ground_truth(env, &policy, &spec).unwrap(), header).unwrap();
            wire.push(chunk.encode().unwrap());
        }
        // A resent chunk (e.g. after a reconnect) is dropped, not applied twice.
        wire.push(wire[0].clone());
        let chunks: Vec<Chunk> = wire.iter().map(|b| Chunk::decode(b).unwrap()).collect();
        let out = learner.apply(chunks).unwrap();
        assert_eq!((out.accepted, out.duplicates, out.refused.len()), (3, 1, 0));
        assert_eq!(out.updates.len(), 1);
        assert!(out.updates[0].loss.total.is_finite() && out.updates[0].grad_norm.is_finite());
        if out.broadcast_due {
            let before = replica.version();
            assert!(replica.update(&learner.weights().unwrap()).unwrap());
            assert!(replica.version() > before);
        }
    }
    let c = learner.counters();
    assert_eq!((c.updates, c.frames, c.episodes, c.duplicates), (5, steps, ended, 5));
    assert!(ended > 0, "12-step episodes end inside 40-step runs");
    assert_eq!(replica.version(), Some(learner.version()));
}
