//! The iceoryx2 shared-memory EnvService: a pool served by `serve_ipc` on a thread, driven by
//! `IpcEnvClient`s in the same process (and one in a child process that gets killed).
//!
//! Every test uses its own service name (process id + counter): iceoryx2 state lives in the
//! system temp dir and POSIX shared memory, shared by tests running in parallel.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use cogmap_env_server::ipc::{ErrorCode, IpcEnvClient, IpcError, IpcServerConfig, serve_ipc_with};
use cogmap_env_server::{ClientError, EnvClient, EnvPool, HouseSource, ObsSpec, Observation, PoolConfig};
use cogmap_sim::episode::EpisodeConfig;

/// Upper bound for things that must happen "soon" (generous: the CI machine is loaded).
const PATIENCE: Duration = Duration::from_secs(60);
const CHILD_ENV: &str = "COGMAP_IPC_TEST_CHILD_SERVICE";

fn unique_name() -> String {
    cogmap_shm::ipc::unique_name("cogmap-test-ipc")
}

fn small_spec() -> ObsSpec {
    ObsSpec { width: 16, height: 16, rgb: true, depth: true, semantic: true, target_mask: true, ..ObsSpec::default() }
}

fn houses(seeds: std::ops::Range<u64>) -> Vec<HouseSource> {
    seeds.map(HouseSource::Seed).collect()
}

/// A pool served over IPC on its own thread.
struct Served {
    name: String,
    pool: Arc<EnvPool>,
    shutdown: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<(), IpcError>>>,
}

impl Served {
    fn start(config: PoolConfig) -> Served {
        Served::start_with(config, IpcServerConfig::default())
    }

    fn start_with(config: PoolConfig, ipc: IpcServerConfig) -> Served {
        let name = unique_name();
        let pool = Arc::new(EnvPool::new(config));
        let shutdown = Arc::new(AtomicBool::new(false));
        let thread = {
            let (name, pool, shutdown) = (name.clone(), pool.clone(), shutdown.clone());
            std::thread::spawn(move || serve_ipc_with(&name, pool, shutdown, &ipc))
        };
        Served { name, pool, shutdown, thread: Some(thread) }
    }

    fn connect(&self) -> IpcEnvClient {
        connect(&self.name)
    }

    /// Sets the shutdown flag and waits (bounded) for the server thread to return.
    fn stop(&mut self) -> Result<(), IpcError> {
        self.shutdown.store(true, Ordering::Release);
        let thread = self.thread.take().expect("server already stopped");
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let _ = tx.send(thread.join());
        });
        rx.recv_timeout(PATIENCE).expect("server thread did not stop after shutdown").expect("server thread panicked")
    }
}

impl Drop for Served {
    /// Stops the server so that it releases its iceoryx2 resources before the process exits.
    fn drop(&mut self) {
        self.shutdown.store(true, Ordering::Release);
        if let Some(thread) = self.thread.take() {
            let (tx, rx) = mpsc::channel();
            std::thread::spawn(move || {
                let _ = tx.send(thread.join());
            });
            let _ = rx.recv_timeout(PATIENCE);
        }
    }
}

/// Connects, retrying while the server thread is still setting up.
fn connect(name: &str) -> IpcEnvClient {
    let start = Instant::now();
    loop {
        match IpcEnvClient::connect(name) {
            Ok(c) => return c,
            Err(IpcError::NoServer(_)) if start.elapsed() < PATIENCE => std::thread::sleep(Duration::from_millis(10)),
            Err(e) => panic!("cannot connect to {name}: {e}"),
        }
    }
}

fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < PATIENCE, "timed out waiting until {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn remote_code(e: &IpcError) -> Option<ErrorCode> {
    match e {
        IpcError::Remote { code, .. } => Some(*code),
        _ => None,
    }
}

#[test]
fn create_and_step_round_trip_deliver_what_the_pool_computes() {
    let served = Served::start(PoolConfig::default());
    let direct = EnvPool::new(PoolConfig::default());
    let mut client = served.connect();
    let (spec, episode, seed) = (small_spec(), EpisodeConfig::default(), 42);

    let over_ipc = client.create_blocking(&houses(10..13), &spec, &episode, seed).unwrap();
    let owner = direct.new_owner();
    let local = direct.create(owner, houses(10..13), spec.clone(), episode.clone(), seed).unwrap();
    assert_eq!(over_ipc.len(), 3);
    assert_eq!(served.pool.active(), 3);
    let ids: Vec<u64> = over_ipc.iter().map(|o| o.env_id).collect();
    let local_ids: Vec<u64> = local.iter().map(|o| o.env_id).collect();
    let same_but_id = |a: &[Observation], b: &[Observation]| {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert_eq!(Observation { env_id: 0, ..x.clone() }, Observation { env_id: 0, ..y.clone() });
        }
    };
    same_but_id(&over_ipc, &local);
    let first = &over_ipc[0];
    assert_eq!(first.rgb.len(), 4 * 16 * 16 * 3);
    assert_eq!(first.depth.len(), 4 * 16 * 16);
    assert_eq!(first.semantic.len(), 4 * 16 * 16);
    assert_eq!(first.target_mask.len(), 16 * 16);
    assert!(first.depth.iter().any(|&d| d > 0.0), "depth carries no data");

    let mut reused = Vec::new();
    for round in 0..12u32 {
        let actions: Vec<u32> = (0..3).map(|k| (round + k) % 6).collect();
        let a = if round % 2 == 0 {
            client.step_blocking(&ids, &actions).unwrap()
        } else {
            client.step_into(&ids, &actions, &mut reused).unwrap();
            reused.clone()
        };
        let b = direct.step(&local_ids, &actions).unwrap();
        assert_eq!(a.iter().map(|o| o.env_id).collect::<Vec<_>>(), ids, "observations out of request order");
        same_but_id(&a, &b);
    }
    // the in-place view sees the same bytes
    let actions = [0, 4, 5];
    let b = direct.step(&local_ids, &actions).unwrap();
    let rgb_sums = client
        .step_with(&ids, &actions, |views| {
            views.iter().map(|v| v.rgb.iter().map(|&x| u64::from(x)).sum::<u64>()).collect::<Vec<_>>()
        })
        .unwrap();
    assert_eq!(rgb_sums, b.iter().map(|o| o.rgb.iter().map(|&x| u64::from(x)).sum::<u64>()).collect::<Vec<_>>());

    let a = client.reset_blocking(&ids).unwrap();
    same_but_id(&a, &direct.reset(&local_ids).unwrap());
    let info = client.info_blocking().unwrap();
    assert_eq!(info.active_envs, 3);
    assert_eq!(info.ipc_service, served.name);
    assert_eq!(client.close_blocking(&ids[..2]).unwrap(), 2);
    assert_eq!(served.pool.active(), 1);
}

#[test]
fn bad_input_gets_its_error_code_and_the_server_keeps_serving() {
    let served = Served::start(PoolConfig { max_envs: 4, max_batch: 8, ..PoolConfig::default() });
    let mut client = served.connect();
    let spec = small_spec();
    let obs = client.create_blocking(&houses(1..3), &spec, &EpisodeConfig::default(), 7).unwrap();
    let ids: Vec<u64> = obs.iter().map(|o| o.env_id).collect();
    let unknown = ids.iter().max().unwrap() + 1000;

    let e = client.step_blocking(&[ids[0], unknown], &[0, 0]).unwrap_err();
    assert_eq!(remote_code(&e), Some(ErrorCode::NotFound), "{e}");
    let e = client.reset_blocking(&[unknown]).unwrap_err();
    assert_eq!(remote_code(&e), Some(ErrorCode::NotFound), "{e}");
    let e = client.step_blocking(&ids, &[0, 6]).unwrap_err();
    assert_eq!(remote_code(&e), Some(ErrorCode::InvalidArgument), "{e}");
    let e = client.step_blocking(&ids, &[0]).unwrap_err();
    assert_eq!(remote_code(&e), Some(ErrorCode::InvalidArgument), "{e}");
    let e = client.create_blocking(&houses(10..13), &spec, &EpisodeConfig::default(), 7).unwrap_err();
    assert_eq!(remote_code(&e), Some(ErrorCode::ResourceExhausted), "{e}");
    let e = client.create_blocking(&[], &spec, &EpisodeConfig::default(), 7).unwrap_err();
    assert_eq!(remote_code(&e), Some(ErrorCode::InvalidArgument), "{e}");
    let bad_house = [HouseSource::Json("{ not json".into())];
    let e = client.create_blocking(&bad_house, &spec, &EpisodeConfig::default(), 7).unwrap_err();
    assert_eq!(remote_code(&e), Some(ErrorCode::InvalidArgument), "{e}");

    // nothing moved, nothing leaked, and the same session still works
    assert_eq!(served.pool.active(), 2);
    let after = client.step_blocking(&ids, &[1, 2]).unwrap();
    assert_eq!(after.iter().map(|o| o.step).collect::<Vec<_>>(), vec![1, 1]);
}

#[test]
fn an_oversized_response_is_refused_without_leaking_environments() {
    // one 16x16 observation with rgb, depth, semantics and mask takes 8544 bytes
    let ipc = IpcServerConfig { max_response_bytes: 32 << 10, ..IpcServerConfig::default() };
    let served = Served::start_with(PoolConfig::default(), ipc);
    let mut client = served.connect();
    let small = client.create_blocking(&houses(1..3), &small_spec(), &EpisodeConfig::default(), 1).unwrap();
    let e = client.create_blocking(&houses(3..7), &small_spec(), &EpisodeConfig::default(), 1).unwrap_err();
    assert_eq!(remote_code(&e), Some(ErrorCode::ResourceExhausted), "{e}");
    assert_eq!(served.pool.active(), 2, "the refused create left environments behind");
    let ids: Vec<u64> = small.iter().map(|o| o.env_id).collect();
    assert_eq!(client.step_blocking(&ids, &[0, 0]).unwrap().len(), 2);
}

#[test]
fn environments_idle_past_the_lease_are_closed_while_the_client_stays() {
    let ipc = IpcServerConfig {
        lease: Duration::from_millis(1),
        housekeeping: Duration::from_millis(10),
        ..Default::default()
    };
    let served = Served::start_with(PoolConfig::default(), ipc);
    let mut client = served.connect();
    let obs = client.create_blocking(&houses(1..3), &small_spec(), &EpisodeConfig::default(), 1).unwrap();
    wait_until("the idle environments are closed", || served.pool.active() == 0);
    let e = client.step_blocking(&[obs[0].env_id], &[0]).unwrap_err();
    assert_eq!(remote_code(&e), Some(ErrorCode::NotFound), "{e}");
    // the session itself is still good
    assert_eq!(client.create_blocking(&houses(1..2), &small_spec(), &EpisodeConfig::default(), 1).unwrap().len(), 1);
}

#[test]
fn dropped_clients_free_their_environments_and_only_theirs() {
    let served = Served::start(PoolConfig::default());
    let mut keeper = served.connect();
    let kept = keeper.create_blocking(&houses(1..2), &small_spec(), &EpisodeConfig::default(), 1).unwrap();
    {
        let mut leaver = served.connect();
        leaver.create_blocking(&houses(2..5), &small_spec(), &EpisodeConfig::default(), 2).unwrap();
        assert_eq!(served.pool.active(), 4);
    }
    wait_until("the dropped client's environments are closed", || served.pool.active() == 1);
    let ids = [kept[0].env_id];
    assert_eq!(keeper.step_blocking(&ids, &[0]).unwrap()[0].env_id, ids[0]);
}

#[test]
fn clients_on_several_threads_are_served_at_once() {
    let served = Arc::new(Served::start(PoolConfig::default()));
    let workers: Vec<_> = (0..3u64)
        .map(|t| {
            let served = served.clone();
            std::thread::spawn(move || {
                let mut client = served.connect();
                let obs = client
                    .create_blocking(&houses(t * 2..t * 2 + 2), &small_spec(), &EpisodeConfig::default(), t)
                    .unwrap();
                let ids: Vec<u64> = obs.iter().map(|o| o.env_id).collect();
                for k in 0..10u32 {
                    let stepped = client.step_blocking(&ids, &[k % 6, (k + 1) % 6]).unwrap();
                    assert_eq!(stepped.iter().map(|o| o.env_id).collect::<Vec<_>>(), ids);
                }
                ids
            })
        })
        .collect();
    let mut all: Vec<u64> = workers.into_iter().flat_map(|w| w.join().unwrap()).collect();
    all.sort_unstable();
    all.dedup();
    assert_eq!(all.len(), 6, "clients got overlapping environment ids");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_env_client_trait_works_over_ipc() {
    async fn drive<C: EnvClient>(client: &mut C) -> Result<Vec<Observation>, ClientError> {
        let obs = client.create(houses(3..5), small_spec(), EpisodeConfig::default(), 9).await?;
        let ids: Vec<u64> = obs.iter().map(|o| o.env_id).collect();
        let info = client.info().await?;
        assert_eq!(info.active_envs, 2);
        let err = client.step(&ids, &[0, 9]).await.unwrap_err();
        assert_eq!(err.code(), Some(tonic::Code::InvalidArgument), "{err}");
        let stepped = client.step(&ids, &[0, 1]).await?;
        assert_eq!(client.close(&ids).await?, 2);
        Ok(stepped)
    }
    let served = Served::start(PoolConfig::default());
    let mut client = served.connect();
    let stepped = drive(&mut client).await.unwrap();
    assert_eq!(stepped.len(), 2);
    assert_eq!(served.pool.active(), 0);
}

#[test]
fn shutdown_stops_the_server_and_clients_get_clear_errors() {
    assert!(matches!(IpcEnvClient::connect(&unique_name()), Err(IpcError::NoServer(_))));
    let mut served = Served::start(PoolConfig::default());
    let mut client = served.connect();
    let obs = client.create_blocking(&houses(1..3), &small_spec(), &EpisodeConfig::default(), 3).unwrap();
    served.stop().unwrap();
    // the server closes its sessions' environments when it stops
    assert_eq!(served.pool.active(), 0);
    let e = client.step_blocking(&[obs[0].env_id], &[0]).unwrap_err();
    assert!(matches!(e, IpcError::ServerGone(_)), "{e:?}");
    drop(client);
    assert!(matches!(IpcEnvClient::connect(&served.name), Err(IpcError::NoServer(_))));
}

/// Run as a child process by `a_killed_client_process_frees_its_environments`: creates
/// environments, reports, and waits to be killed.
#[test]
#[ignore = "helper: only runs as the child process of another test"]
fn ipc_child_client() {
    let Ok(name) = std::env::var(CHILD_ENV) else { return };
    let mut client = connect(&name);
    client.create_blocking(&houses(5..8), &small_spec(), &EpisodeConfig::default(), 5).unwrap();
    println!("child ready");
    std::thread::sleep(PATIENCE * 10);
}

#[test]
fn a_killed_client_process_frees_its_environments() {
    let served = Served::start(PoolConfig::default());
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "ipc_child_client", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, &served.name)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while served.pool.active() != 3 {
        if let Some(status) = child.try_wait().unwrap() {
            panic!("child client exited early: {status}");
        }
        assert!(start.elapsed() < PATIENCE, "the child client never created its environments");
        std::thread::sleep(Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    wait_until("the killed client's environments are closed", || served.pool.active() == 0);
}
