//! Measures the learner library on this machine: chunk encode/decode throughput, the time of one
//! learner update (A3C and V-trace) with the default policy (4 chunks of 20 steps an update), and
//! the size and encode time of a weight snapshot. Prints one JSON object. With `quick`, the
//! updates are those of `cogmap train --preset quick` (its small policy, 16 chunks an update);
//! with `thesis`, those of the thesis study's runs (the default policy, 16 chunks an update).
//!
//! `cargo run --release -p cogmap-learner --example learner_bench [-- UPDATES [quick|thesis]]`

use std::time::Instant;

/// The allocator of the `cogmap` binary, so that the timings are its.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use cogmap_learner::{Learner, LearnerConfig, VtraceConfig};
use cogmap_models::nets::PolicyConfig;
use cogmap_rollout::{Chunk, ChunkHeader};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A random valid chunk of `steps` steps from actor 1 with this sequence number and version.
fn chunk(cfg: &PolicyConfig, steps: usize, sequence: u64, version: u64, rng: &mut ChaCha8Rng) -> Chunk {
    let mut c = Chunk::synthetic(cfg, steps, rng.random());
    c.header = ChunkHeader { actor_id: 1, incarnation: 1, sequence, env_id: 0, weight_version: version };
    c
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let updates: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(10);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (policy, per_update) = match std::env::args().nth(2).as_deref() {
        None => (PolicyConfig::default(), 4),
        Some("quick") => (PolicyConfig::small(), 16),
        Some("thesis") => (PolicyConfig::default(), 16),
        Some(other) => return Err(format!("unknown mode {other:?} (quick or thesis)").into()),
    };

    // Codec: a 20-step chunk of the default policy's planes (~430 KB) and a ~1 MiB one.
    let mut codec = Vec::new();
    for steps in [20usize, 50] {
        let c = chunk(&policy, steps, 0, 0, &mut rng);
        let bytes = c.encode()?;
        let reps = 200;
        let t = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(c.encode()?);
        }
        let enc = t.elapsed().as_secs_f64() / reps as f64;
        let t = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(Chunk::decode(&bytes)?);
        }
        let dec = t.elapsed().as_secs_f64() / reps as f64;
        let t = Instant::now();
        for _ in 0..reps {
            c.validate(&policy, 128)?;
        }
        let val = t.elapsed().as_secs_f64() / reps as f64;
        let mb = bytes.len() as f64 / 1e6;
        codec.push(serde_json::json!({
            "steps": steps, "bytes": bytes.len(),
            "encode_mb_per_sec": mb / enc, "decode_mb_per_sec": mb / dec, "validate_mb_per_sec": mb / val,
        }));
    }

    // Updates: `per_update` chunks of 20 steps each.
    let mut upd = Vec::new();
    for vtrace in [None, Some(VtraceConfig::default())] {
        let mut l = Learner::new(LearnerConfig { policy: policy.clone(), vtrace, ..LearnerConfig::default() })?;
        let mut seq = 0;
        let mut batch = |l: &Learner, rng: &mut ChaCha8Rng| {
            (0..per_update)
                .map(|_| {
                    seq += 1;
                    chunk(&policy, 20, seq, l.version(), rng)
                })
                .collect::<Vec<_>>()
        };
        let warm = batch(&l, &mut rng);
        l.apply(warm)?;
        let mut total = 0.0;
        for _ in 0..updates {
            let chunks = batch(&l, &mut rng);
            let t = Instant::now();
            let out = l.apply(chunks)?;
            total += t.elapsed().as_secs_f64();
            assert_eq!(out.updates.len(), 1);
        }
        let per = total / updates as f64;
        upd.push(serde_json::json!({
            "vtrace": vtrace.is_some(), "update_ms": per * 1e3, "frames_per_update": 20 * per_update,
            "learner_frames_per_sec": (20 * per_update) as f64 / per, "updates_per_sec": 1.0 / per,
        }));
    }

    let l = Learner::new(LearnerConfig { policy: policy.clone(), ..LearnerConfig::default() })?;
    let t = Instant::now();
    let w = l.weights()?;
    let weights_ms = t.elapsed().as_secs_f64() * 1e3;

    let threads = std::env::var("CANDLE_NUM_THREADS").unwrap_or_else(|_| "default".into());
    println!(
        "{}",
        serde_json::json!({
            "codec": codec, "updates": upd, "weights_bytes": w.bytes.len(), "weights_encode_ms": weights_ms,
            "candle_num_threads": threads,
        })
    );
    Ok(())
}
