#![allow(clippy::unwrap_used, clippy::expect_used)]

use super::*;
use cogmap_models::nets::PolicyVariant;
use cogmap_models::nets::{Model, Policy};
use cogmap_sim::procgen::{Split, generate_split};
use cogmap_transport::{Bytes, Weights};
use std::time::Duration;

/// Keeps every payload; `fail` makes the next sends report a lost learner.
#[derive(Default)]
struct MemSink {
    sent: Vec<(u64, Vec<u8>)>,
    fail: usize,
}

impl ChunkSink for MemSink {
    fn send(&mut self, weight_version: u64, payload: &[u8]) -> Result<u64, TransportError> {
        if self.fail > 0 {
            self.fail -= 1;
            return Err(TransportError::Disconnected { addr: "mem".into(), lost: 0 });
        }
        self.sent.push((weight_version, payload.to_vec()));
        Ok(self.sent.len() as u64 - 1)
    }
    fn flush(&mut self) -> Result<(), TransportError> {
        Ok(())
    }
    fn in_flight(&self) -> usize {
        0
    }
}

/// Hands out the weights queued in `pending`, newest-wins.
#[derive(Default)]
struct MemSource {
    pending: Option<Weights>,
    version: u64,
}

impl WeightSource for MemSource {
    fn latest(&mut self) -> Result<Option<Weights>, TransportError> {
        let w = self.pending.take();
        if let Some(w) = &w {
            self.version = w.version;
        }
        Ok(w)
    }
    fn version(&self) -> u64 {
        self.version
    }
}

fn setup(envs: usize, steps: usize) -> (Actor, PolicyConfig) {
    let policy = PolicyConfig::tiny(PolicyVariant::Ours);
    let world = Arc::new(World::new(generate_split(Split::Train, 0).unwrap()).unwrap());
    let episode = EpisodeConfig { max_steps: 10, ..EpisodeConfig::default() };
    let envs = make_envs(&[world], &policy, &episode, envs, 3, 11).unwrap();
    let cfg = ActorConfig {
        actor_id: 3,
        incarnation: 7,
        chunk_steps: steps,
        seed: 11,
        policy: policy.clone(),
        weight_seed: 5,
        obs: PlaneSpec::default(),
    };
    (Actor::new(cfg, envs).unwrap(), policy)
}

#[test]
fn the_loop_emits_valid_numbered_chunks_and_follows_the_weights() {
    let (mut actor, policy) = setup(2, 6);
    let mut sink = MemSink::default();
    let mut source = MemSource::default();
    let stop = AtomicBool::new(false);
    let reconnect = Reconnect::default();
    actor.run(&mut sink, &mut source, &stop, Some(2), &reconnect).unwrap();
    assert_eq!(sink.sent.len(), 4);
    let chunks: Vec<Chunk> = sink.sent.iter().map(|(_, b)| Chunk::decode(b).unwrap()).collect();
    for (i, c) in chunks.iter().enumerate() {
        c.validate(&policy, 6).unwrap();
        assert_eq!((c.header.actor_id, c.header.incarnation, c.header.sequence), (3, 7, i as u64));
        assert_eq!(c.header.env_id, (i % 2) as u64);
        assert_eq!(c.header.weight_version, 0);
        assert_eq!(c.steps(), 6);
    }
    // The bootstrap observation of a chunk is the first observation of the env's next chunk.
    let p0 = &chunks[0].planes[0];
    let n = p0.obs_len();
    assert_eq!(&p0.data[6 * n..], &chunks[2].planes[0].data[..n]);
    // 10-step episodes end inside 12 steps per env.
    assert!(chunks.iter().map(|c| c.episodes.len()).sum::<usize>() >= 2);
    assert!(chunks.iter().all(|c| c.dones.iter().filter(|d| **d).count() == c.episodes.len()));

    // A broadcast is applied before the next round; an older one afterwards is ignored.
    let other = Model::<Policy>::new(&policy, 6, &Device::Cpu).unwrap();
    let w = WeightsSnapshot::of(&other, 1).unwrap();
    assert_eq!(w.version, 1);
    source.pending = Some(Weights { version: w.version, data: Bytes::from(w.bytes.clone()) });
    actor.run(&mut sink, &mut source, &stop, Some(1), &reconnect).unwrap();
    assert_eq!(actor.weight_version(), 1);
    let c = Chunk::decode(&sink.sent[4].1).unwrap();
    assert_eq!((c.header.sequence, c.header.weight_version), (4, 1));
    assert_eq!(sink.sent[4].0, 1, "the sink is told the chunk's version");
    let older = WeightsSnapshot::of(&other, 0).unwrap();
    source.pending = Some(Weights { version: 0, data: Bytes::from(older.bytes) });
    assert!(!actor.poll_weights(&mut source));
    assert_eq!((actor.weight_version(), actor.stats().weight_updates), (1, 1));
}

#[test]
fn a_lost_learner_costs_only_the_chunks_it_could_not_take() {
    let (mut actor, _) = setup(2, 4);
    let mut sink = MemSink { fail: 3, ..MemSink::default() };
    let mut source = MemSource::default();
    let stop = AtomicBool::new(false);
    let reconnect =
        Reconnect { min_delay: Duration::from_millis(1), max_delay: Duration::from_millis(2), ..Reconnect::default() };
    let stats = actor.run(&mut sink, &mut source, &stop, Some(3), &reconnect).unwrap();
    assert_eq!((stats.chunks_lost, stats.chunks_sent), (3, 3));
    let seqs: Vec<u64> = sink.sent.iter().map(|(_, b)| Chunk::decode(b).unwrap().header.sequence).collect();
    assert_eq!(seqs, vec![3, 4, 5], "nothing is resent; numbering goes on");
    assert_eq!(stats.steps, 3 * 2 * 4);
}

#[test]
fn same_seed_same_chunks() {
    let run = || {
        let (mut actor, _) = setup(2, 5);
        actor.collect().unwrap().iter().map(|c| c.encode().unwrap()).collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (a, lp) = sample(&[0.0, 100.0, 0.0], &mut rng);
    assert_eq!(a, 1);
    assert!(lp <= 0.0 && lp > -1e-3);
}

/// A recurrent actor's chunks carry what their first step started from: replaying a chunk with
/// the sequence forward from its state gives the values the actor acted with, and the next chunk
/// of the same environment starts from the state and previous inputs the replay ends in.
#[test]
#[allow(clippy::needless_range_loop)]
fn recurrent_chunks_replay_to_the_actors_values() {
    use cogmap_models::nets::{Core, PrevInputs};
    let policy = PolicyConfig {
        core: Core::Gru { hidden: 6 },
        prev_action: true,
        prev_reward: true,
        ..PolicyConfig::tiny(PolicyVariant::Ours)
    };
    let world = Arc::new(World::new(generate_split(Split::Train, 0).unwrap()).unwrap());
    let episode = EpisodeConfig { max_steps: 7, ..EpisodeConfig::default() };
    let envs = make_envs(&[world], &policy, &episode, 2, 3, 11).unwrap();
    let cfg = ActorConfig {
        actor_id: 3,
        incarnation: 7,
        chunk_steps: 5,
        seed: 11,
        policy: policy.clone(),
        weight_seed: 5,
        obs: PlaneSpec::default(),
    };
    let mut actor = Actor::new(cfg, envs).unwrap();
    let model = Model::<Policy>::new(&policy, 5, &Device::Cpu).unwrap();
    let rounds: Vec<Vec<Chunk>> = (0..3).map(|_| actor.collect().unwrap()).collect();
    for env in 0..2 {
        let first = &rounds[0][env];
        assert_eq!((first.prev_action, first.initial_state.clone()), (None, vec![0.0; 6]));
        for r in 0..3 {
            let c = &rounds[r][env];
            c.validate(&policy, 5).unwrap();
            let batch = cogmap_rollout::ChunkBatch::stack(&[c]).unwrap();
            let input = batch.input(policy.variant, &Device::Cpu).unwrap();
            let h0 = batch.initial_state(&Device::Cpu).unwrap();
            // The first 5 rows only, so that the returned state is the one after step 4.
            let rows = |t: &candle_core::Tensor| t.narrow(0, 0, 5).unwrap();
            let cogmap_models::nets::PolicyInput::Ours { map, mask, .. } = input else { panic!() };
            let input = cogmap_models::nets::PolicyInput::Ours { map: rows(&map), mask: rows(&mask), memory: None };
            let prev = PrevInputs { actions: &batch.prev_actions[..5], rewards: &batch.prev_rewards[..5] };
            let (out, h) = model.net.forward_seq(&input, 5, &prev, &batch.starts[..5], &h0).unwrap();
            let values = out.value.to_vec1::<f32>().unwrap();
            for (v, b) in values.iter().zip(&c.behaviour_values) {
                assert!((v - b).abs() < 1e-4, "replayed value {v} vs the actor's {b}");
            }
            if r < 2 {
                let next = &rounds[r + 1][env];
                if c.dones[4] {
                    assert_eq!((next.prev_action, next.initial_state.clone()), (None, vec![0.0; 6]));
                } else {
                    assert_eq!((next.prev_action, next.prev_reward), (Some(c.actions[4]), c.rewards[4]));
                    let h = h.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    for (a, b) in h.iter().zip(&next.initial_state) {
                        assert!((a - b).abs() < 1e-4, "state {a} vs {b}");
                    }
                }
            }
        }
    }
    assert!(rounds.iter().flatten().any(|c| c.dones.iter().any(|d| *d)), "episodes end inside chunks");
    assert!(rounds.iter().flatten().any(|c| c.initial_state.iter().any(|v| *v != 0.0)));
}
