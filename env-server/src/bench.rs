//! The workload of `cogmap bench env`: the simulator's frames/s and steps/s on one core, and the
//! EnvService's steps/s through gRPC on loopback and through iceoryx2 shared memory, on batches of
//! [`BATCH`] environments with 4 views each.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use cogmap_sim::episode::{Env, EnvError, EpisodeConfig, World, sample_poses};
use cogmap_sim::nav::Action;
use cogmap_sim::procgen::{ProcgenError, Split, generate_split};
use cogmap_sim::render::{Camera, Frame, Renderer};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Serialize, Serializer};

use crate::client::{ClientError, EnvClient, GrpcEnvClient};
use crate::grpc::{ServerConfig, serve_grpc};
use crate::ipc::{IpcEnvClient, IpcError, serve_ipc};
use crate::pool::{EnvPool, HouseSource, ObsSpec, PoolConfig};

/// Environments per batch of the transport workloads.
pub const BATCH: usize = 16;

/// Bytes of one observation's RGB planes: 4 views of 64 x 64 x 3.
const VIEWS_RGB_BYTES: usize = 4 * 64 * 64 * 3;

/// The sizes of `cogmap bench env`'s workloads.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EnvBenchConfig {
    /// Frames rendered for the frame rate.
    pub frames: usize,
    /// Environment steps (4 views each) for the step rate.
    pub steps: usize,
    /// Batches of [`BATCH`] environments stepped through each transport.
    pub batches: usize,
    /// Training houses the workload cycles through (at least 1).
    pub houses: u64,
    /// Timed passes the frames and the steps are each split into; the median pass's rate is
    /// reported (a moment in which the machine ran something else moves it less than the total).
    pub passes: usize,
}

impl Default for EnvBenchConfig {
    fn default() -> Self {
        EnvBenchConfig { frames: 40_000, steps: 5_000, batches: 400, houses: 4, passes: 8 }
    }
}

/// The spread of the timed passes behind a median rate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Passes {
    /// Passes that took time.
    pub count: usize,
    /// The slowest pass's rate per second.
    pub min: f64,
    /// The fastest pass's rate per second.
    pub max: f64,
}

/// What the workload reports while it runs.
#[derive(Clone, Debug, PartialEq)]
pub enum EnvBenchEvent {
    /// A phase of `len` units starts (the previous one, if any, is over).
    Phase {
        /// What the phase counts.
        what: &'static str,
        /// Units it runs.
        len: u64,
    },
    /// Units of the current phase done so far.
    Position(u64),
    /// A figure was measured.
    Measured {
        /// Its key in [`EnvBenchReport`].
        key: &'static str,
        /// Its value per second.
        value: f64,
        /// The passes behind a median, for the figures that have them.
        passes: Option<Passes>,
        /// What was measured, in words.
        detail: String,
    },
}

/// Why the workload could not run.
#[derive(Debug, thiserror::Error)]
pub enum EnvBenchError {
    /// A benchmark house could not be generated.
    #[error("generating a benchmark house: {0}")]
    House(#[from] ProcgenError),
    /// A house or an episode could not be prepared.
    #[error("preparing an episode: {0}")]
    Episode(#[from] EnvError),
    /// The loopback gRPC server could not start.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The error.
        source: std::io::Error,
    },
    /// The gRPC client failed.
    #[error("gRPC: {0}")]
    Grpc(#[from] ClientError),
    /// The shared-memory client failed.
    #[error("iceoryx2: {0}")]
    Ipc(#[from] IpcError),
    /// A batch came back with fewer observations or views than were asked for.
    #[error("short {0} batch")]
    ShortBatch(&'static str),
}

fn io(what: &'static str) -> impl FnOnce(std::io::Error) -> EnvBenchError {
    move |source| EnvBenchError::Io { what, source }
}

/// The figures of `cogmap bench env`, rates per second rounded to whole numbers in JSON.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EnvBenchReport {
    /// 64 x 64 RGB + depth + semantics frames of single views per second, one thread.
    #[serde(serialize_with = "whole")]
    pub frames_per_sec_per_core: f64,
    /// Environment steps with their 4 cross-views per second, one thread.
    #[serde(serialize_with = "whole")]
    pub steps_per_sec_per_core: f64,
    /// Environment steps per second through gRPC on loopback.
    #[serde(serialize_with = "whole")]
    pub grpc_steps_per_sec: f64,
    /// Environment steps per second through iceoryx2 shared memory.
    #[serde(serialize_with = "whole")]
    pub ipc_steps_per_sec: f64,
    /// `ipc_steps_per_sec / grpc_steps_per_sec`, to two decimals.
    #[serde(serialize_with = "hundredths")]
    pub ipc_over_grpc: f64,
    /// The camera's width and height.
    pub resolution: [usize; 2],
    /// The renderer's kernels (the frame rate depends on them).
    pub simd: String,
    /// Environments per transport batch.
    pub batch: usize,
    /// Rayon's threads.
    pub threads: usize,
    /// Houses the workload cycled through.
    pub houses: u64,
}

fn whole<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64(v.round())
}

fn hundredths<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_f64((v * 100.0).round() / 100.0)
}

/// Runs `work(k)` for `k` in `0..n`, timed in `passes` consecutive passes (as even as `n`
/// allows), and returns the median pass's rate per second with the passes' spread.
fn timed_passes<E>(
    n: usize,
    passes: usize,
    mut work: impl FnMut(usize) -> Result<(), E>,
) -> Result<(f64, Option<Passes>), E> {
    let passes = passes.clamp(1, n.max(1));
    let mut rates = Vec::with_capacity(passes);
    for p in 0..passes {
        let (a, b) = (n * p / passes, n * (p + 1) / passes);
        let t = Instant::now();
        for k in a..b {
            work(k)?;
        }
        let secs = t.elapsed().as_secs_f64();
        if b > a && secs > 0.0 {
            rates.push((b - a) as f64 / secs);
        }
    }
    Ok(median_and_spread(rates))
}

fn median_and_spread(mut rates: Vec<f64>) -> (f64, Option<Passes>) {
    rates.sort_by(f64::total_cmp);
    let m = rates.len() / 2;
    let median = match (rates.len() % 2, rates.get(m), m.checked_sub(1).and_then(|i| rates.get(i))) {
        (1, Some(&mid), _) => mid,
        (_, Some(&hi), Some(&lo)) => (lo + hi) / 2.0,
        _ => return (0.0, None),
    };
    let spread = match (rates.first(), rates.last()) {
        (Some(&min), Some(&max)) => Some(Passes { count: rates.len(), min, max }),
        _ => None,
    };
    (median, spread)
}

/// Runs the workload and reports each phase and figure to `progress` as it goes.
pub fn run_env_bench(
    config: &EnvBenchConfig,
    progress: &mut dyn FnMut(EnvBenchEvent),
) -> Result<EnvBenchReport, EnvBenchError> {
    let camera = Camera::default();
    let houses = config.houses.max(1);
    let mut worlds = Vec::new();
    for i in 0..houses {
        worlds.push(Arc::new(World::new(generate_split(Split::Train, i)?)?));
    }

    // 1. frames: RGB + depth + semantics of single views, one thread
    let renderers: Vec<Renderer> = worlds.iter().map(|w| Renderer::new(w.scene().clone(), camera)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let poses = sample_poses(&worlds, 4096, &mut rng);
    let mut frame = Frame::new(camera.width, camera.height);
    let mut checksum = 0u64;
    progress(EnvBenchEvent::Phase { what: "frames (1 thread)", len: config.frames as u64 });
    let (frames_per_sec, passes) = timed_passes(config.frames, config.passes, |k| {
        let (h, pose) = poses[k % poses.len()];
        renderers[h].render(pose, &mut frame);
        checksum = checksum.wrapping_add(u64::from(frame.rgb[k % frame.rgb.len()]));
        if k % 1024 == 0 {
            progress(EnvBenchEvent::Position(k as u64));
        }
        Ok::<_, EnvBenchError>(())
    })?;
    let simd = renderers.first().map_or(String::new(), |r| format!("{:?}", r.simd()).to_lowercase());
    progress(EnvBenchEvent::Measured {
        key: "frames_per_sec_per_core",
        value: frames_per_sec,
        passes,
        detail: format!("{}x{} RGB + depth + semantics, checksum {checksum}", camera.width, camera.height),
    });

    // 2. steps: an environment step with its 4 cross-views, one thread
    let mut envs = Vec::new();
    for (i, w) in worlds.iter().enumerate() {
        envs.push(Env::new(w.clone(), camera, EpisodeConfig::default(), i as u64)?);
    }
    let mut views: [Frame; 4] = std::array::from_fn(|_| Frame::new(camera.width, camera.height));
    progress(EnvBenchEvent::Phase { what: "env steps (1 thread)", len: config.steps as u64 });
    let (steps_per_sec, passes) = timed_passes(config.steps, config.passes, |k| {
        let env = &mut envs[k % worlds.len()];
        let action = Action::ALL[rng.random_range(0..6)];
        if env.step(action).done {
            env.reset()?;
        }
        env.render_views(&mut views);
        if k % 256 == 0 {
            progress(EnvBenchEvent::Position(k as u64));
        }
        Ok::<_, EnvBenchError>(())
    })?;
    progress(EnvBenchEvent::Measured {
        key: "steps_per_sec_per_core",
        value: steps_per_sec,
        passes,
        detail: "step + 4 cross-views".into(),
    });

    // 3. transports: the same batches through gRPC on loopback and through iceoryx2
    let sources: Vec<HouseSource> =
        (0..BATCH as u64).map(|i| HouseSource::Split { split: Split::Train, index: i % houses }).collect();
    let spec = ObsSpec { rgb: true, depth: true, semantic: true, ..ObsSpec::default() };
    let pool = Arc::new(EnvPool::new(PoolConfig::default()));
    let grpc_steps = grpc_steps_per_sec(pool.clone(), &sources, &spec, config.batches, progress)?;
    progress(EnvBenchEvent::Measured {
        key: "grpc_steps_per_sec",
        value: grpc_steps,
        passes: None,
        detail: format!("batches of {BATCH}, 4 views, loopback"),
    });
    let ipc_steps = ipc_steps_per_sec(pool, &sources, &spec, config.batches, progress)?;
    progress(EnvBenchEvent::Measured {
        key: "ipc_steps_per_sec",
        value: ipc_steps,
        passes: None,
        detail: format!("batches of {BATCH}, 4 views, shared memory"),
    });

    Ok(EnvBenchReport {
        frames_per_sec_per_core: frames_per_sec,
        steps_per_sec_per_core: steps_per_sec,
        grpc_steps_per_sec: grpc_steps,
        ipc_steps_per_sec: ipc_steps,
        ipc_over_grpc: ipc_steps / grpc_steps,
        resolution: [camera.width, camera.height],
        simd,
        batch: BATCH,
        threads: rayon::current_num_threads(),
        houses,
    })
}

fn random_actions(rng: &mut ChaCha8Rng) -> Vec<u32> {
    (0..BATCH).map(|_| rng.random_range(0..6)).collect()
}

/// Steps `batches` batches of `houses` through a gRPC server on loopback (after 10 untimed ones).
fn grpc_steps_per_sec(
    pool: Arc<EnvPool>,
    houses: &[HouseSource],
    spec: &ObsSpec,
    batches: usize,
    progress: &mut dyn FnMut(EnvBenchEvent),
) -> Result<f64, EnvBenchError> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().map_err(io("starting the runtime"))?;
    rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.map_err(io("binding a loopback port"))?;
        let addr = listener.local_addr().map_err(io("reading the bound address"))?;
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve_grpc(listener, pool, ServerConfig::default(), async move {
            let _ = stop_rx.await;
        }));
        let mut client = GrpcEnvClient::connect(&format!("http://{addr}")).await?;
        let obs = client.create(houses.to_vec(), spec.clone(), EpisodeConfig::default(), 1).await?;
        let ids: Vec<u64> = obs.iter().map(|o| o.env_id).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..10 {
            client.step(&ids, &random_actions(&mut rng)).await?;
        }
        progress(EnvBenchEvent::Phase { what: "gRPC batches", len: batches as u64 });
        let t = Instant::now();
        for k in 0..batches {
            let obs = client.step(&ids, &random_actions(&mut rng)).await?;
            if obs.len() != ids.len() || obs[0].rgb.len() != VIEWS_RGB_BYTES {
                return Err(EnvBenchError::ShortBatch("gRPC"));
            }
            progress(EnvBenchEvent::Position(k as u64));
        }
        let rate = (batches * ids.len()) as f64 / t.elapsed().as_secs_f64();
        client.close(&ids).await?;
        // the server's graceful shutdown waits for open session streams
        drop(client);
        let _ = stop_tx.send(());
        let _ = server.await;
        Ok(rate)
    })
}

/// Steps `batches` batches of `houses` through an iceoryx2 server on a thread of this process
/// (after 10 untimed ones).
fn ipc_steps_per_sec(
    pool: Arc<EnvPool>,
    houses: &[HouseSource],
    spec: &ObsSpec,
    batches: usize,
    progress: &mut dyn FnMut(EnvBenchEvent),
) -> Result<f64, EnvBenchError> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let name = format!("cogmap-bench-{}-{}", std::process::id(), COUNTER.fetch_add(1, Ordering::Relaxed));
    let shutdown = Arc::new(AtomicBool::new(false));
    let server = {
        let (name, shutdown) = (name.clone(), shutdown.clone());
        std::thread::spawn(move || serve_ipc(&name, pool, shutdown))
    };
    let result = (|| -> Result<f64, EnvBenchError> {
        // the server thread needs a moment to create its services
        let mut attempts = 0;
        let mut client = loop {
            match IpcEnvClient::connect(&name) {
                Ok(c) => break c,
                Err(e) if attempts >= 200 => return Err(e.into()),
                Err(_) => {
                    attempts += 1;
                    std::thread::sleep(Duration::from_millis(10));
                }
            }
        };
        let obs = client.create_blocking(houses, spec, &EpisodeConfig::default(), 1)?;
        let ids: Vec<u64> = obs.iter().map(|o| o.env_id).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..10 {
            client.step_blocking(&ids, &random_actions(&mut rng))?;
        }
        progress(EnvBenchEvent::Phase { what: "iceoryx2 batches", len: batches as u64 });
        let t = Instant::now();
        for k in 0..batches {
            let obs = client.step_blocking(&ids, &random_actions(&mut rng))?;
            if obs.len() != ids.len() || obs[0].rgb.len() != VIEWS_RGB_BYTES {
                return Err(EnvBenchError::ShortBatch("IPC"));
            }
            progress(EnvBenchEvent::Position(k as u64));
        }
        let rate = (batches * ids.len()) as f64 / t.elapsed().as_secs_f64();
        client.close_blocking(&ids)?;
        Ok(rate)
    })();
    shutdown.store(true, Ordering::Relaxed);
    match server.join() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => tracing::warn!("the shared-memory server stopped with an error: {e}"),
        Err(_) => tracing::warn!("the shared-memory server thread panicked"),
    }
    result
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_median_pass_and_its_spread() {
        assert_eq!(median_and_spread(vec![3.0, 1.0, 2.0]), (2.0, Some(Passes { count: 3, min: 1.0, max: 3.0 })));
        assert_eq!(median_and_spread(vec![4.0, 1.0, 2.0, 3.0]).0, 2.5);
        assert_eq!(median_and_spread(Vec::new()), (0.0, None));
        let mut seen = Vec::new();
        let (_, spread) = timed_passes(10, 3, |k| {
            seen.push(k);
            Ok::<_, ()>(())
        })
        .unwrap();
        assert_eq!(seen, (0..10).collect::<Vec<_>>());
        assert!(spread.is_none_or(|p| p.count <= 3));
        assert_eq!(timed_passes(5, 2, |k| if k == 3 { Err(k) } else { Ok(()) }), Err(3));
    }

    #[test]
    fn a_small_workload_measures_every_figure() {
        let config = EnvBenchConfig { frames: 32, steps: 8, batches: 2, houses: 1, passes: 2 };
        let mut events = Vec::new();
        let report = run_env_bench(&config, &mut |e| events.push(e)).unwrap();
        for (key, v) in [
            ("frames", report.frames_per_sec_per_core),
            ("steps", report.steps_per_sec_per_core),
            ("grpc", report.grpc_steps_per_sec),
            ("ipc", report.ipc_steps_per_sec),
        ] {
            assert!(v > 0.0 && v.is_finite(), "{key}: {v}");
        }
        assert_eq!(report.resolution, [64, 64]);
        let measured: Vec<&str> = events
            .iter()
            .filter_map(|e| match e {
                EnvBenchEvent::Measured { key, .. } => Some(*key),
                _ => None,
            })
            .collect();
        assert_eq!(
            measured,
            ["frames_per_sec_per_core", "steps_per_sec_per_core", "grpc_steps_per_sec", "ipc_steps_per_sec"]
        );
        let json = serde_json::to_value(&report).unwrap();
        assert_eq!(json["batch"], 16);
        assert_eq!(json["frames_per_sec_per_core"].as_f64(), Some(report.frames_per_sec_per_core.round()));
    }
}
