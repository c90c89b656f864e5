//! A single-process A3C run of the library's pieces (no transport): `ENVS` environments in one
//! training house act with a weight replica, their chunks go straight to the learner, weights come
//! back every update; then the greedy policy and the random policy are evaluated on that house.
//! A reference for the actor/learner processes, and a quick check that learning happens.
//!
//! `CANDLE_NUM_THREADS=1 cargo run --release -p cogmap-learner --example local_train -- [SECONDS]`

use std::sync::Arc;
use std::time::Instant;

use candle_core::Device;
use cogmap_sim::episode::{Env, EpisodeConfig, World};
use cogmap_sim::nav::Action;
use cogmap_sim::procgen::{Split, generate_split};
use cogmap_sim::render::Camera;
use cogmap_learner::eval::{EvalConfig, EvalPolicy, evaluate};
use cogmap_learner::obs::{ObsSpec, batch_input, ground_truth};
use cogmap_learner::{ChunkBuilder, ChunkHeader, EpisodeSummary, Learner, LearnerConfig, PolicyReplica};
use cogmap_models::nets::{PolicyConfig, PolicyVariant};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const ENVS: usize = 16;
const STEPS: usize = 20;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let secs: f64 = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(150.0);
    let policy = PolicyConfig {
        map_size: 16,
        image_size: 16,
        tower_channels: vec![16, 16],
        hidden: 64,
        ..PolicyConfig::tiny(PolicyVariant::Ours)
    };
    let cfg = LearnerConfig { policy: policy.clone(), max_chunk_steps: STEPS, ..LearnerConfig::default() };
    let mut learner = Learner::new(cfg)?;
    let mut replica = PolicyReplica::new(&policy, 0, &Device::Cpu)?;
    replica.update(&learner.weights()?)?;
    let world = Arc::new(World::new(generate_split(Split::Train, 0)?)?);
    let camera = Camera { width: policy.image_size, height: policy.image_size, ..Camera::default() };
    let episode = EpisodeConfig { max_steps: 200, success_reward: 1.0, ..EpisodeConfig::default() };
    let mut envs = (0..ENVS)
        .map(|i| Env::new(world.clone(), camera, episode.clone(), 1000 + i as u64))
        .collect::<Result<Vec<_>, _>>()?;
    let mut builders: Vec<ChunkBuilder> = (0..ENVS).map(|_| ChunkBuilder::new(&policy, STEPS)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let spec = ObsSpec::default();
    let start = Instant::now();
    let mut sequence = 0;
    let (mut episodes, mut successes) = (0u64, 0u64);
    while start.elapsed().as_secs_f64() < secs {
        for _ in 0..STEPS {
            let obs = envs.iter().map(|e| ground_truth(e, &policy, &spec)).collect::<Result<Vec<_>, _>>()?;
            let out = replica.model().net.forward(&batch_input(&policy, &obs, &Device::Cpu)?)?;
            let logits = out.logits.to_vec2::<f32>()?;
            let values = out.value.to_vec1::<f32>()?;
            for (i, env) in envs.iter_mut().enumerate() {
                let max = logits[i].iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let z: f32 = logits[i].iter().map(|l| (l - max).exp()).sum();
                let logp: Vec<f32> = logits[i].iter().map(|l| l - max - z.ln()).collect();
                let u: f32 = rng.random();
                let mut acc = 0.0;
                let a = logp
                    .iter()
                    .position(|lp| {
                        acc += lp.exp();
                        u < acc
                    })
                    .unwrap_or(Action::ALL.len() - 1);
                let r = env.step(Action::ALL[a]);
                let mut end = None;
                if r.done {
                    let s = env.stats();
                    episodes += 1;
                    successes += u64::from(s.success);
                    end = Some(EpisodeSummary {
                        episode_return: s.ret,
                        length: s.steps,
                        success: s.success,
                        min_steps: s.min_steps,
                    });
                    env.reset()?;
                }
                builders[i].push(&obs[i], a as u8, r.reward, logp[a], values[i], end)?;
            }
        }
        let mut chunks = Vec::with_capacity(ENVS);
        for (i, (env, b)) in envs.iter().zip(&mut builders).enumerate() {
            let weight_version = replica.version().unwrap_or(0);
            let header = ChunkHeader { actor_id: 0, incarnation: 0, sequence, env_id: i as u64, weight_version };
            sequence += 1;
            chunks.push(b.finish(&ground_truth(env, &policy, &spec)?, header)?);
        }
        let out = learner.apply(chunks)?;
        if out.broadcast_due {
            replica.update(&learner.weights()?)?;
        }
        if learner.counters().updates.is_multiple_of(100)
            && let Some(u) = out.updates.first()
        {
            eprintln!(
                "t={:.0}s updates={} frames={} episodes={episodes} success={:.2} entropy/step={:.3}",
                start.elapsed().as_secs_f64(),
                learner.counters().updates,
                learner.counters().frames,
                successes as f64 / episodes.max(1) as f64,
                u.loss.entropy / u.loss.steps.max(1) as f32,
            );
            (episodes, successes) = (0, 0);
        }
    }
    let ec = EvalConfig { episodes_per_house: 30, max_steps: 200, seed: 5, ..EvalConfig::default() };
    let worlds = vec![world];
    let (greedy, _) = evaluate(&EvalPolicy::Greedy(learner.model()), &policy, &worlds, &ec)?;
    let (random, _) = evaluate(&EvalPolicy::Random, &policy, &worlds, &ec)?;
    println!(
        "{}",
        serde_json::json!({
            "frames": learner.counters().frames, "updates": learner.counters().updates,
            "wall_secs": start.elapsed().as_secs_f64(), "greedy": greedy, "random": random,
        })
    );
    Ok(())
}
