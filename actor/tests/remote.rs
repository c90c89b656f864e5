//! The actor's environments on env-servers: a pool served in-process over gRPC and iceoryx2
//! gives exactly the planes, rewards and episode ends of in-process environments with the same
//! houses, seeds and actions; a server stopped and started again mid-chunk costs the chunk in
//! progress and nothing else.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use cogmap_actor::{
    Actor, ActorConfig, ActorError, EnvBatch, EnvServerAddr, LocalEnvs, Planes, RemoteConfig, RemoteEnvs, Stepped,
    episode_seed, make_envs,
};
use cogmap_env_server::grpc::{ServerConfig, serve_grpc};
use cogmap_env_server::ipc::{IpcError, serve_ipc};
use cogmap_env_server::pool::{EnvPool, PoolConfig};
use cogmap_models::nets::{
    Mapper, MapperConfig, MemoryMap, Model, PolicyConfig, PolicyVariant, Segmenter, SegmenterConfig,
};
use cogmap_rollout::eval::load_houses;
use cogmap_rollout::obs::PlaneSpec;
use cogmap_rollout::predicted::{Predictor, PredictorPaths};
use cogmap_sim::category::num_classes;
use cogmap_sim::episode::EpisodeConfig;
use cogmap_sim::nav::Action;
use cogmap_sim::procgen::Split;
use cogmap_transport::Reconnect;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const HOUSES: u64 = 2;
const SEED: u64 = 9;
const ACTOR: u64 = 4;
/// Bound on every wait for a condition (never a timing assertion).
const PATIENCE: Duration = Duration::from_secs(120);

fn episode() -> EpisodeConfig {
    EpisodeConfig { max_steps: 8, min_distance: 5, success_reward: 1.0, ..EpisodeConfig::default() }
}

fn reconnect() -> Reconnect {
    Reconnect {
        min_delay: Duration::from_millis(5),
        max_delay: Duration::from_millis(50),
        give_up_after: Duration::from_secs(30),
    }
}

fn remote_cfg(servers: Vec<EnvServerAddr>, policy: &PolicyConfig, envs: usize) -> RemoteConfig {
    RemoteConfig {
        servers,
        envs,
        houses: HOUSES,
        first_house: 0,
        episode: episode(),
        seed: episode_seed(SEED, ACTOR),
        policy: policy.clone(),
        obs: PlaneSpec::default(),
        predicted: None,
        reconnect: reconnect(),
        ipc_timeout: Duration::from_secs(60),
    }
}

/// A gRPC env-server on its own runtime, restartable on the same port.
struct GrpcServer {
    rt: tokio::runtime::Runtime,
    addr: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl GrpcServer {
    fn start() -> GrpcServer {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
        let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let mut s = GrpcServer { rt, addr, stop: None, task: None };
        s.serve(listener);
        s
    }

    fn serve(&mut self, listener: tokio::net::TcpListener) {
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let pool = Arc::new(EnvPool::new(PoolConfig::default()));
        let fut = serve_grpc(listener, pool, ServerConfig::default(), async {
            let _ = rx.await;
        });
        self.task = Some(self.rt.spawn(async move { fut.await.unwrap() }));
        self.stop = Some(tx);
    }

    fn stop(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(task) = self.task.take() {
            self.rt.block_on(task).unwrap();
        }
    }

    fn restart(&mut self) {
        let listener = self.rt.block_on(tokio::net::TcpListener::bind(self.addr.as_str())).unwrap();
        self.serve(listener);
    }
}

impl Drop for GrpcServer {
    fn drop(&mut self) {
        self.stop();
    }
}

/// An iceoryx2 env-server on a thread, restartable under the same name.
struct IpcServer {
    name: String,
    shutdown: Arc<AtomicBool>,
    thread: Option<JoinHandle<Result<(), IpcError>>>,
}

impl IpcServer {
    fn start() -> IpcServer {
        let name = cogmap_shm::ipc::unique_name("cogmap-actor-test");
        let mut s = IpcServer { name, shutdown: Arc::new(AtomicBool::new(false)), thread: None };
        s.restart();
        s
    }

    fn restart(&mut self) {
        self.shutdown = Arc::new(AtomicBool::new(false));
        let (name, flag) = (self.name.clone(), self.shutdown.clone());
        let pool = Arc::new(EnvPool::new(PoolConfig::default()));
        self.thread = Some(std::thread::spawn(move || serve_ipc(&name, pool, flag)));
    }

    fn stop(&mut self) {
        self.shutdown.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.join().unwrap().unwrap();
        }
    }
}

impl Drop for IpcServer {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Connects, retrying while an IPC server thread is still coming up.
fn remote(cfg: RemoteConfig) -> RemoteEnvs {
    RemoteEnvs::connect(cfg).unwrap()
}

fn assert_same_planes(a: &[Planes], b: &[Planes], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: environments");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert_eq!(x.len(), y.len(), "{what}: planes of env {i}");
        for (p, (u, v)) in x.iter().zip(y).enumerate() {
            assert!(u == v, "{what}: plane {p} of env {i} differs");
        }
    }
}

/// Steps in-process environments and `remote` with the same random actions and compares
/// everything they return.
fn compare(policy: &PolicyConfig, remote: &mut dyn EnvBatch, envs: usize, steps: usize) {
    let worlds = load_houses(Split::Train, 0, HOUSES).unwrap();
    let mut local = LocalEnvs::new(
        make_envs(&worlds, policy, &episode(), envs, ACTOR, SEED).unwrap(),
        policy.clone(),
        PlaneSpec::default(),
    );
    compare_batches(&mut local, remote, envs, steps);
}

/// Steps `local` and `remote` with the same random actions and compares everything they return.
fn compare_batches(local: &mut dyn EnvBatch, remote: &mut dyn EnvBatch, envs: usize, steps: usize) {
    assert_same_planes(&local.observations().unwrap(), &remote.observations().unwrap(), "first observations");
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let stop = AtomicBool::new(false);
    let mut ends = 0;
    for t in 0..steps {
        let actions: Vec<Action> = (0..envs).map(|_| Action::from_index(rng.random_range(0..6)).unwrap()).collect();
        let (Stepped::Moved(a), Stepped::Moved(b)) =
            (local.step(&actions, &stop).unwrap(), remote.step(&actions, &stop).unwrap())
        else {
            panic!("both batches move")
        };
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert_eq!(x.reward.to_bits(), y.reward.to_bits(), "reward of env {i} at step {t}");
            assert_eq!(x.end, y.end, "episode end of env {i} at step {t}");
            ends += usize::from(x.end.is_some());
        }
        let next = |v: &[cogmap_actor::Transition]| v.iter().map(|x| x.next.clone()).collect::<Vec<_>>();
        assert_same_planes(&next(&a), &next(&b), &format!("step {t}"));
    }
    assert!(ends >= envs, "8-step episodes end within {steps} steps ({ends} ends)");
}

fn variants() -> Vec<PolicyConfig> {
    vec![
        PolicyConfig::tiny(PolicyVariant::Ours),
        PolicyConfig::tiny(PolicyVariant::Aop),
        PolicyConfig { seg_classes: num_classes(), ..PolicyConfig::tiny(PolicyVariant::Gaple) },
        // The memory map accumulates over episodes that end and start again.
        PolicyConfig { memory: Some(MemoryMap { cells: 8, scale: 2 }), ..PolicyConfig::tiny(PolicyVariant::Ours) },
    ]
}

#[test]
fn grpc_envs_give_the_in_process_planes() {
    let server = GrpcServer::start();
    for policy in variants() {
        let mut r = remote(remote_cfg(vec![EnvServerAddr::Grpc(server.addr.clone())], &policy, 3));
        compare(&policy, &mut r, 3, 20);
    }
}

#[test]
fn ipc_envs_give_the_in_process_planes() {
    let server = IpcServer::start();
    for policy in variants() {
        let mut r = remote(remote_cfg(vec![EnvServerAddr::Ipc(server.name.clone())], &policy, 3));
        compare(&policy, &mut r, 3, 20);
    }
}

#[test]
fn two_servers_share_the_batch() {
    let a = GrpcServer::start();
    let b = IpcServer::start();
    let policy = PolicyConfig::tiny(PolicyVariant::Ours);
    let servers = vec![EnvServerAddr::Grpc(a.addr.clone()), EnvServerAddr::Ipc(b.name.clone())];
    let mut r = remote(remote_cfg(servers, &policy, 5));
    assert_eq!(r.len(), 5);
    assert_eq!(r.describe(), format!("grpc:{},ipc:{}", a.addr, b.name));
    let stop = AtomicBool::new(false);
    for _ in 0..12 {
        let Stepped::Moved(t) = r.step(&[Action::RotateLeft; 5], &stop).unwrap() else { panic!("moved") };
        assert_eq!(t.len(), 5);
    }
    // The first server's block (3 environments) replays the in-process episodes.
    let first = remote(remote_cfg(vec![EnvServerAddr::Grpc(a.addr.clone())], &policy, 3));
    let mut r2 =
        remote(remote_cfg(vec![EnvServerAddr::Grpc(a.addr.clone()), EnvServerAddr::Ipc(b.name.clone())], &policy, 5));
    let mut first = first;
    assert_same_planes(&first.observations().unwrap(), &r2.observations().unwrap()[..3], "first block");
}

#[test]
fn a_missing_server_is_an_error_at_the_start() {
    let policy = PolicyConfig::tiny(PolicyVariant::Ours);
    let mut cfg = remote_cfg(vec![EnvServerAddr::Ipc(format!("cogmap-nobody-{}", std::process::id()))], &policy, 2);
    cfg.reconnect.give_up_after = Duration::from_millis(50);
    assert!(matches!(RemoteEnvs::connect(cfg), Err(ActorError::EnvServer { .. })));
    assert_eq!("grpc:127.0.0.1:5".parse::<EnvServerAddr>(), Ok(EnvServerAddr::Grpc("127.0.0.1:5".into())));
    assert_eq!("ipc:x".parse::<EnvServerAddr>(), Ok(EnvServerAddr::Ipc("x".into())));
    assert!("tcp:x".parse::<EnvServerAddr>().is_err() && "ipc:".parse::<EnvServerAddr>().is_err());
}

/// Runs `action` once, just before step `at` of the inner batch.
struct Interrupt<B> {
    inner: B,
    steps: usize,
    at: usize,
    action: Option<Box<dyn FnOnce() + Send>>,
}

impl<B: EnvBatch> EnvBatch for Interrupt<B> {
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn observations(&mut self) -> Result<Vec<Planes>, ActorError> {
        self.inner.observations()
    }
    fn step(&mut self, actions: &[Action], stop: &AtomicBool) -> Result<Stepped, ActorError> {
        if self.steps == self.at
            && let Some(a) = self.action.take()
        {
            a();
        }
        self.steps += 1;
        self.inner.step(actions, stop)
    }
    fn describe(&self) -> String {
        self.inner.describe()
    }
}

/// Waits (bounded) until `attempts` passed `past + 2`: the batch tried and failed to reconnect.
fn after_failed_attempts(attempts: &AtomicU64, past: u64) {
    let start = Instant::now();
    while attempts.load(Ordering::Acquire) < past + 2 {
        assert!(start.elapsed() < PATIENCE, "the batch never retried");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn actor_cfg(policy: &PolicyConfig, steps: usize) -> ActorConfig {
    ActorConfig {
        actor_id: ACTOR,
        incarnation: 1,
        chunk_steps: steps,
        seed: SEED,
        policy: policy.clone(),
        weight_seed: 5,
        obs: PlaneSpec::default(),
    }
}

/// Two rounds of 6-step chunks over 2 environments with the server going away before step
/// `6 + 3` (mid-way through the second round's chunks) and back only after failed reconnects.
fn check_restart(actor: &mut Actor, policy: &PolicyConfig) {
    let first = actor.collect().unwrap();
    assert_eq!(first.len(), 2);
    let second = actor.collect().unwrap();
    let stats = actor.stats();
    assert_eq!((stats.env_restarts, stats.steps_discarded), (1, 3 * 2), "{stats:?}");
    assert_eq!(stats.steps, (6 + 3 + 6) * 2);
    for (k, c) in first.iter().chain(&second).enumerate() {
        c.validate(policy, 6).unwrap();
        assert_eq!((c.steps(), c.header.sequence), (6, k as u64), "whole chunks, numbered on");
    }
    // The second round starts where the rebuilt environments start, not where the first ended.
    let n = second[0].planes[0].obs_len();
    assert_ne!(&first[0].planes[0].data[6 * n..], &second[0].planes[0].data[..n]);
    // And goes on normally afterwards.
    let third = actor.collect().unwrap();
    for p in 0..2 {
        let n = second[1].planes[p].obs_len();
        assert_eq!(&second[1].planes[p].data[6 * n..], &third[1].planes[p].data[..n]);
    }
    assert_eq!(actor.stats().env_restarts, 1);
}

#[test]
fn a_grpc_server_that_restarts_costs_the_chunk_in_progress() {
    let policy = PolicyConfig::tiny(PolicyVariant::Ours);
    let server = Arc::new(std::sync::Mutex::new(GrpcServer::start()));
    let addr = server.lock().unwrap().addr.clone();
    let inner = remote(remote_cfg(vec![EnvServerAddr::Grpc(addr)], &policy, 2));
    let attempts = inner.attempts();
    let s = server.clone();
    let action: Box<dyn FnOnce() + Send> = Box::new(move || {
        s.lock().unwrap().stop();
        let past = attempts.load(Ordering::Acquire);
        std::thread::spawn(move || {
            after_failed_attempts(&attempts, past);
            s.lock().unwrap().restart();
        });
    });
    let batch = Interrupt { inner, steps: 0, at: 6 + 3, action: Some(action) };
    let mut actor = Actor::with_envs(actor_cfg(&policy, 6), Box::new(batch)).unwrap();
    check_restart(&mut actor, &policy);
}

#[test]
fn an_ipc_server_that_restarts_costs_the_chunk_in_progress() {
    let policy = PolicyConfig::tiny(PolicyVariant::Ours);
    let server = Arc::new(std::sync::Mutex::new(IpcServer::start()));
    let name = server.lock().unwrap().name.clone();
    let inner = remote(remote_cfg(vec![EnvServerAddr::Ipc(name)], &policy, 2));
    let attempts = inner.attempts();
    let s = server.clone();
    let action: Box<dyn FnOnce() + Send> = Box::new(move || {
        s.lock().unwrap().stop();
        let past = attempts.load(Ordering::Acquire);
        std::thread::spawn(move || {
            after_failed_attempts(&attempts, past);
            s.lock().unwrap().restart();
        });
    });
    let batch = Interrupt { inner, steps: 0, at: 6 + 3, action: Some(action) };
    let mut actor = Actor::with_envs(actor_cfg(&policy, 6), Box::new(batch)).unwrap();
    check_restart(&mut actor, &policy);
}

#[test]
fn stop_ends_a_reconnection() {
    let policy = PolicyConfig::tiny(PolicyVariant::Ours);
    let mut server = IpcServer::start();
    let mut r = remote(remote_cfg(vec![EnvServerAddr::Ipc(server.name.clone())], &policy, 2));
    server.stop();
    let stop = Arc::new(AtomicBool::new(false));
    let attempts = r.attempts();
    let past = attempts.load(Ordering::Acquire);
    let s = stop.clone();
    let watcher = std::thread::spawn(move || {
        after_failed_attempts(&attempts, past);
        s.store(true, Ordering::Release);
    });
    assert_eq!(r.step(&[Action::MoveForward; 2], &stop).unwrap(), Stepped::Stopped);
    watcher.join().unwrap();
}

/// Tiny randomly initialised mapper (4 x 32 px views to an 8 x 8 map over 3.2 m) and segmenter
/// checkpoints in `dir`.
fn tiny_checkpoints(dir: &std::path::Path) -> PredictorPaths {
    let paths = PredictorPaths { mapper: dir.join("mapper.safetensors"), segmenter: dir.join("segmenter.safetensors") };
    let mapper = MapperConfig { image_size: 32, encoder_channels: vec![8, 8, 8], ..MapperConfig::tiny() };
    let device = candle_core::Device::Cpu;
    Model::<Mapper>::new(&mapper, 1, &device).unwrap().save(&paths.mapper).unwrap();
    Model::<Segmenter>::new(&SegmenterConfig::tiny(num_classes()), 2, &device).unwrap().save(&paths.segmenter).unwrap();
    paths
}

fn predicted_policy() -> PolicyConfig {
    PolicyConfig { image_size: 32, ..PolicyConfig::tiny(PolicyVariant::Ours) }
}

fn predicted_local(policy: &PolicyConfig, paths: &PredictorPaths, envs: usize) -> LocalEnvs {
    let worlds = load_houses(Split::Train, 0, HOUSES).unwrap();
    let predictor = Arc::new(Predictor::load(paths, policy, &PlaneSpec::default()).unwrap());
    LocalEnvs::predicted(
        make_envs(&worlds, policy, &episode(), envs, ACTOR, SEED).unwrap(),
        policy.clone(),
        PlaneSpec::default(),
        predictor,
    )
}

#[test]
fn predicted_planes_are_the_same_in_process_and_on_env_servers() {
    let dir = tempfile::tempdir().unwrap();
    let paths = tiny_checkpoints(dir.path());
    let policy = predicted_policy();
    let grpc = GrpcServer::start();
    let ipc = IpcServer::start();
    for server in [EnvServerAddr::Grpc(grpc.addr.clone()), EnvServerAddr::Ipc(ipc.name.clone())] {
        let cfg = RemoteConfig { predicted: Some(paths.clone()), ..remote_cfg(vec![server.clone()], &policy, 3) };
        let mut r = remote(cfg);
        let first = r.observations().unwrap();
        for planes in &first {
            assert_eq!((planes.len(), planes[0].len(), planes[1].len()), (2, 8 * 8, 32 * 32));
            assert!(planes.iter().flatten().all(|&v| v == 0.0 || v == 1.0), "{server}: binary planes");
        }
        let mut local = predicted_local(&policy, &paths, 3);
        compare_batches(&mut local, &mut r, 3, 20);
    }
    // Two servers stepped on two threads predict with one shared predictor; the first server's
    // block replays the in-process episodes.
    let servers = vec![EnvServerAddr::Grpc(grpc.addr.clone()), EnvServerAddr::Ipc(ipc.name.clone())];
    let mut two = remote(RemoteConfig { predicted: Some(paths.clone()), ..remote_cfg(servers, &policy, 5) });
    let local = predicted_local(&policy, &paths, 3).observations().unwrap();
    assert_same_planes(&local, &two.observations().unwrap()[..3], "first block");
    let stop = AtomicBool::new(false);
    for _ in 0..4 {
        let Stepped::Moved(t) = two.step(&[Action::RotateLeft; 5], &stop).unwrap() else { panic!("moved") };
        assert!(t.iter().all(|x| x.next[0].len() == 64 && x.next[1].len() == 1024));
    }
}

#[test]
fn an_actor_runs_on_predicted_planes() {
    let dir = tempfile::tempdir().unwrap();
    let paths = tiny_checkpoints(dir.path());
    let policy = predicted_policy();
    let local = predicted_local(&policy, &paths, 2);
    let mut actor = Actor::with_envs(actor_cfg(&policy, 5), Box::new(local)).unwrap();
    for _ in 0..2 {
        for c in actor.collect().unwrap() {
            c.validate(&policy, 5).unwrap();
            assert!(c.planes.iter().all(|p| p.data.iter().all(|&v| v == 0.0 || v == 1.0)));
        }
    }
    assert_eq!(actor.stats().steps, 2 * 5 * 2);
}

#[test]
fn predictor_checkpoints_are_checked_before_connecting() {
    let dir = tempfile::tempdir().unwrap();
    let paths = tiny_checkpoints(dir.path());
    let policy = predicted_policy();
    let nobody = vec![EnvServerAddr::Ipc(format!("cogmap-nobody-{}", std::process::id()))];
    let missing = PredictorPaths { segmenter: dir.path().join("missing.safetensors"), ..paths.clone() };
    let cfg = RemoteConfig { predicted: Some(missing), ..remote_cfg(nobody.clone(), &policy, 2) };
    let e = RemoteEnvs::connect(cfg).unwrap_err();
    assert!(matches!(e, ActorError::Predict(_)) && e.to_string().contains("missing.safetensors"), "{e}");
    // The 16 px images of the tiny policy are not the mapper's 32 px views.
    let cfg =
        RemoteConfig { predicted: Some(paths), ..remote_cfg(nobody, &PolicyConfig::tiny(PolicyVariant::Ours), 2) };
    let e = RemoteEnvs::connect(cfg).unwrap_err().to_string();
    assert!(e.contains("32 x 32 views") && e.contains("16 x 16"), "{e}");
}
