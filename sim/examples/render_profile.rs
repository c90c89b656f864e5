//! A fixed rendering workload for profilers (callgrind, perf): the frames of `cogmap bench env`
//! (64x64 RGB + depth + semantics of grid-state views in training houses 0..4, one thread).
//!
//! `cargo run --release -p cogmap-sim --example render_profile -- [frames] [simd] [check] [poses=N]`
//! renders `frames` (default 2000) views with the fastest kernels (`best`), or `scalar`, `sse2` or `avx2`;
//! with `check` it then renders the 4096 poses once more and prints a hash of every byte, so that
//! builds can be compared. Besides frames per wall-clock second it prints frames per second of the
//! thread's CPU time, which a loaded machine disturbs less. `poses=N` cycles through only the
//! first N poses: with few, the branch predictor learns every branch of the frame, so the
//! difference to the full set is what mispredicted branches cost.

use std::sync::Arc;

use cogmap_sim::episode::{World, sample_poses};
use cogmap_sim::procgen::{Split, generate_split};
use cogmap_sim::render::{Camera, Frame, Renderer, Simd};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The poses of the workload (as many as `cogmap bench env` cycles through).
const POSES: usize = 4096;

fn main() -> Result<(), String> {
    let mut args = std::env::args().skip(1);
    let frames: usize = match args.next() {
        Some(a) => a.parse().map_err(|e| format!("frames {a:?} is not a count: {e}"))?,
        None => 2000,
    };
    let simd = match args.next().as_deref() {
        None | Some("best") => Simd::detect(),
        Some("scalar") => Simd::Scalar,
        Some("sse2") => Simd::Sse2,
        Some("avx2") => Simd::Avx2,
        Some(other) => return Err(format!("unknown kernels {other:?} (scalar, sse2, avx2)")),
    };
    let (mut check, mut cycle) = (false, POSES);
    for a in args {
        match a.split_once('=') {
            None if a == "check" => check = true,
            Some(("poses", n)) => {
                cycle = n.parse().map_err(|e| format!("poses {n:?} is not a count: {e}"))?;
                if !(1..=POSES).contains(&cycle) {
                    return Err(format!("poses={cycle} must be 1..={POSES}"));
                }
            }
            _ => return Err(format!("unknown argument {a:?} (check, poses=N)")),
        }
    }
    let camera = Camera::default();
    let mut worlds = Vec::new();
    for i in 0..4 {
        let house = generate_split(Split::Train, i).map_err(|e| format!("generating house {i}: {e}"))?;
        worlds.push(Arc::new(World::new(house).map_err(|e| format!("preparing house {i}: {e}"))?));
    }
    // the poses of `cogmap bench env`
    let renderers: Vec<Renderer> =
        worlds.iter().map(|w| Renderer::new(w.scene().clone(), camera).with_simd(simd)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let poses = sample_poses(&worlds, POSES, &mut rng);
    let mut frame = Frame::new(camera.width, camera.height);
    let (t, cpu) = (std::time::Instant::now(), cpu_secs());
    for k in 0..frames {
        let (h, pose) = poses[k % cycle];
        renderers[h].render(pose, &mut frame);
    }
    let secs = t.elapsed().as_secs_f64();
    print!("{frames} frames ({:?}) in {secs:.3} s: {:.0} frames/s", renderers[0].simd(), frames as f64 / secs);
    // on a shared machine the thread's CPU time is a steadier measure than the wall clock
    match (cpu, cpu_secs()) {
        (Some(a), Some(b)) if b > a => println!(", {:.0} frames per CPU second", frames as f64 / (b - a)),
        _ => println!(),
    }
    if check {
        let mut sum = 0xcbf2_9ce4_8422_2325u64;
        let mut mix = |bytes: &[u8]| {
            for &b in bytes {
                sum = (sum ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
            }
        };
        for &(h, pose) in &poses {
            renderers[h].render(pose, &mut frame);
            mix(&frame.rgb);
            mix(&frame.semantic);
            for d in &frame.depth {
                mix(&d.to_bits().to_le_bytes());
            }
        }
        println!("hash of {} frames: {sum:#018x}", poses.len());
    }
    Ok(())
}

/// The CPU time this thread has run, in seconds (Linux `schedstat`; `None` elsewhere).
fn cpu_secs() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: u64 = stat.split_whitespace().next()?.parse().ok()?;
    Some(ns as f64 * 1e-9)
}
