//! Where an actor's environments live. [`EnvBatch`] is what the actor loop steps: one batch of
//! actions in, one transition per environment out (reward, the episode's summary if it ended, the
//! next observation as the policy's f32 planes). [`LocalEnvs`] steps in-process [`Env`]s;
//! [`RemoteEnvs`] drives environments on one or more env-servers (iceoryx2 on this host, gRPC
//! otherwise), one `StepRequest` per server for all of its environments, and builds exactly the
//! planes [`ground_truth`] builds from the server's observations. Either batch can instead make
//! the predicted planes of a frozen mapper and segmenter ([`Predictor`]) from the RGB cross-views
//! (an env-server is then asked for RGB only), one batched prediction per step and server. A
//! server that goes away is reconnected with backoff and its environments are created again; the
//! step then reports [`Stepped::Restarted`] so that the actor drops the chunk in progress.
//! A policy with a memory map gets its third plane here too: each batch keeps one
//! [`MemoryMaps`] canvas per environment, started afresh with each episode (and when a server's
//! environments are created again).

use std::fmt;
use std::str::FromStr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use cogmap_env_server::client::{ClientError, EnvClient, GrpcEnvClient};
use cogmap_env_server::ipc::{IpcClientOptions, IpcEnvClient, ObservationView};
use cogmap_env_server::pool::{self, HouseSource, Observation};
use cogmap_models::nets::{PolicyConfig, PolicyVariant};
use cogmap_rollout::EpisodeSummary;
use cogmap_rollout::memory::MemoryMaps;
use cogmap_rollout::obs::{ObsError, PlaneSpec, ground_truth};
use cogmap_rollout::predicted::{Predictor, PredictorPaths, ViewsRef};
use cogmap_sim::category::num_classes;
use cogmap_sim::episode::{Env, EpisodeConfig};
use cogmap_sim::nav::{Action, State};
use cogmap_sim::procgen::Split;
use cogmap_sim::seed::splitmix64;
use cogmap_transport::Reconnect;
use tonic::Code;

use crate::ActorError;

/// One environment's observation as the policy's input planes (one `Vec` per plane, in
/// [`PolicyConfig::inputs`] order).
pub type Planes = Vec<Vec<f32>>;

/// What one environment did in one step.
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    /// The step's reward.
    pub reward: f32,
    /// The summary of the episode the step ended, if it ended one (the environment has then
    /// started its next episode).
    pub end: Option<EpisodeSummary>,
    /// The observation after the step (the next episode's start after an end).
    pub next: Planes,
}

/// The outcome of stepping a batch.
#[derive(Clone, Debug, PartialEq)]
pub enum Stepped {
    /// Every environment took its action: one transition per environment, in order.
    Moved(Vec<Transition>),
    /// Environments were lost (an env-server went away) and built again; these are the current
    /// observations of every environment. The steps of the chunk in progress must be dropped.
    Restarted(Vec<Planes>),
    /// `stop` was set while environments were being rebuilt; nothing moved.
    Stopped,
}

/// A batch of environments the actor steps together.
pub trait EnvBatch: Send {
    /// How many environments the batch holds.
    fn len(&self) -> usize;

    /// Whether the batch holds no environment.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The current observation of every environment (the actor asks once, before its first step).
    fn observations(&mut self) -> Result<Vec<Planes>, ActorError>;

    /// Steps environment `i` with `actions[i]`, every environment at once. Rebuilding lost
    /// environments checks `stop` between attempts.
    fn step(&mut self, actions: &[Action], stop: &AtomicBool) -> Result<Stepped, ActorError>;

    /// Where the environments run, for logs and summaries ("local", "ipc:NAME", "grpc:ADDR").
    fn describe(&self) -> String;
}

/// The default seed of the episodes of an actor: every environment `i` of actor `actor_id` is
/// seeded with `env_seed(episode_seed(seed, actor_id), i)`, in process or on one env-server.
pub fn episode_seed(seed: u64, actor_id: u64) -> u64 {
    splitmix64(seed ^ splitmix64(actor_id))
}

/// In-process environments (today's path: tests, and `cogmap actor` without an env-server).
pub struct LocalEnvs {
    envs: Vec<Env>,
    policy: PolicyConfig,
    obs: PlaneSpec,
    predictor: Option<Arc<Predictor>>,
    /// The policy's memory map of each environment (`Err`: its configuration is refused, which
    /// the first observation reports).
    memory: Result<Option<MemoryMaps>, ObsError>,
}

impl fmt::Debug for LocalEnvs {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LocalEnvs")
            .field("envs", &self.envs.len())
            .field("predicted", &self.predictor.as_ref().map(|p| p.paths()))
            .finish()
    }
}

impl LocalEnvs {
    /// A batch over `envs`, observed for `policy` as `obs` says (ground truth).
    pub fn new(envs: Vec<Env>, policy: PolicyConfig, obs: PlaneSpec) -> Self {
        let memory = MemoryMaps::new(&policy, &obs);
        Self { envs, policy, obs, predictor: None, memory }
    }

    /// A batch over `envs` whose planes `predictor` makes from the rendered cross-views (it must
    /// have been loaded for `policy`).
    pub fn predicted(envs: Vec<Env>, policy: PolicyConfig, obs: PlaneSpec, predictor: Arc<Predictor>) -> Self {
        let memory = MemoryMaps::new(&policy, &obs);
        Self { envs, policy, obs, predictor: Some(predictor), memory }
    }

    fn planes(&mut self) -> Result<Vec<Planes>, ActorError> {
        let mut planes = match &self.predictor {
            Some(p) => p.predict_envs(&self.envs)?,
            None => self.envs.iter().map(|e| ground_truth(e, &self.policy, &self.obs)).collect::<Result<_, _>>()?,
        };
        if let Some(maps) = self.memory.as_mut().map_err(|e| e.clone())? {
            for (i, (e, p)) in self.envs.iter().zip(&mut planes).enumerate() {
                maps.observe(i, e.episode(), e.state(), p)?;
            }
        }
        Ok(planes)
    }

    /// The environments.
    pub fn envs(&self) -> &[Env] {
        &self.envs
    }
}

impl EnvBatch for LocalEnvs {
    fn len(&self) -> usize {
        self.envs.len()
    }

    fn observations(&mut self) -> Result<Vec<Planes>, ActorError> {
        self.planes()
    }

    fn step(&mut self, actions: &[Action], _stop: &AtomicBool) -> Result<Stepped, ActorError> {
        check_actions(actions.len(), self.envs.len())?;
        let mut moved = Vec::with_capacity(self.envs.len());
        for (env, &action) in self.envs.iter_mut().zip(actions) {
            let r = env.step(action);
            let end = r.done.then(|| {
                let s = env.stats();
                EpisodeSummary { episode_return: s.ret, length: s.steps, success: s.success, min_steps: s.min_steps }
            });
            if end.is_some() {
                env.reset()?;
            }
            moved.push((r.reward, end));
        }
        let planes = self.planes()?;
        let out = moved.into_iter().zip(planes).map(|((reward, end), next)| Transition { reward, end, next }).collect();
        Ok(Stepped::Moved(out))
    }

    fn describe(&self) -> String {
        "local".into()
    }
}

fn check_actions(actions: usize, envs: usize) -> Result<(), ActorError> {
    if actions == envs { Ok(()) } else { Err(ActorError::Config(format!("{actions} actions for {envs} environments"))) }
}

/// An env-server to drive environments on.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum EnvServerAddr {
    /// Its gRPC address (host:port or a URI).
    Grpc(String),
    /// Its iceoryx2 service name (this host).
    Ipc(String),
}

impl fmt::Display for EnvServerAddr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EnvServerAddr::Grpc(a) => write!(f, "grpc:{a}"),
            EnvServerAddr::Ipc(n) => write!(f, "ipc:{n}"),
        }
    }
}

impl FromStr for EnvServerAddr {
    type Err = String;

    /// `grpc:ADDR` or `ipc:NAME`.
    fn from_str(s: &str) -> Result<Self, String> {
        match s.split_once(':') {
            Some(("grpc", a)) if !a.is_empty() => Ok(EnvServerAddr::Grpc(a.to_string())),
            Some(("ipc", n)) if !n.is_empty() => Ok(EnvServerAddr::Ipc(n.to_string())),
            _ => Err(format!("{s:?} is not grpc:ADDR or ipc:NAME")),
        }
    }
}

/// Everything that shapes a [`RemoteEnvs`].
#[derive(Clone, Debug, PartialEq)]
pub struct RemoteConfig {
    /// The env-servers; the environments are split over them in contiguous blocks, in order.
    pub servers: Vec<EnvServerAddr>,
    /// Environments in all.
    pub envs: usize,
    /// Training houses: environment `g` (global index) plays train-split house
    /// `first_house + g % houses`.
    pub houses: u64,
    /// The first training house's train-split index.
    pub first_house: u64,
    /// The episodes.
    pub episode: EpisodeConfig,
    /// Seed of the episodes: server `k` creates its environments with seed `seed + k` (so one
    /// server with [`episode_seed`] replays [`crate::make_envs`]'s episodes).
    pub seed: u64,
    /// The policy the planes are made for.
    pub policy: PolicyConfig,
    /// How the planes are made.
    pub obs: PlaneSpec,
    /// Predict the planes with these frozen networks from the servers' RGB cross-views
    /// (`None`: the servers' ground truth).
    pub predicted: Option<PredictorPaths>,
    /// Backoff between connection attempts; the first connection gives up after
    /// `give_up_after`, a lost server is retried until `stop`.
    pub reconnect: Reconnect,
    /// Longest wait for one iceoryx2 answer.
    pub ipc_timeout: Duration,
}

/// One connection to an env-server.
enum Conn {
    Grpc(Box<GrpcEnvClient>),
    Ipc(Box<IpcEnvClient>),
}

/// One env-server's share of the batch.
struct Server {
    addr: EnvServerAddr,
    /// Global index of its first environment.
    first: usize,
    count: usize,
    conn: Option<Conn>,
    ids: Vec<u64>,
    tracks: Vec<Track>,
    /// The memory maps of its environments.
    memory: Option<MemoryMaps>,
    /// Creations so far (they seed the episodes differently).
    created: u64,
}

/// Client-side episode statistics of one remote environment.
#[derive(Clone, Copy, Debug)]
struct Track {
    ret: f32,
    steps: u32,
    min_steps: u32,
}

impl Track {
    fn start(o: &ObsRef<'_>) -> Track {
        Track { ret: 0.0, steps: o.step, min_steps: o.episode_min_steps }
    }

    /// Accounts one step; the observation after an end already describes the next episode, so
    /// the ended episode's length and oracle distance come from the tracked values.
    fn step(&mut self, o: &ObsRef<'_>) -> Option<EpisodeSummary> {
        self.ret += o.reward;
        self.steps += 1;
        if !o.done {
            return None;
        }
        let end = EpisodeSummary {
            episode_return: self.ret,
            length: self.steps,
            success: o.success,
            min_steps: self.min_steps,
        };
        *self = Track::start(o);
        Some(end)
    }
}

/// Environments on one or more env-servers.
pub struct RemoteEnvs {
    cfg: RemoteConfig,
    predictor: Option<Arc<Predictor>>,
    spec: pool::ObsSpec,
    servers: Vec<Server>,
    first: Vec<Planes>,
    rt: Option<tokio::runtime::Runtime>,
    attempts: Arc<AtomicU64>,
}

impl fmt::Debug for RemoteEnvs {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("RemoteEnvs").field("servers", &self.cfg.servers).field("envs", &self.cfg.envs).finish()
    }
}

/// Whether an env-server error may pass by reconnecting and creating the environments again.
fn retryable(e: &ClientError) -> bool {
    match e {
        ClientError::Connect { .. } | ClientError::Disconnected(_) => true,
        ClientError::Status { code, .. } => !matches!(
            code,
            Code::InvalidArgument
                | Code::OutOfRange
                | Code::Unimplemented
                | Code::PermissionDenied
                | Code::Unauthenticated
                | Code::FailedPrecondition
        ),
        ClientError::Protocol(_) => false,
    }
}

impl RemoteEnvs {
    /// Connects to every server and creates the environments there; a server that cannot be
    /// reached within `cfg.reconnect.give_up_after` (or refuses the environments) is an error, and
    /// so are predictor checkpoints that do not load or do not fit the policy (checked first).
    pub fn connect(cfg: RemoteConfig) -> Result<Self, ActorError> {
        let predictor = match &cfg.predicted {
            Some(paths) => Some(Arc::new(Predictor::load(paths, &cfg.policy, &cfg.obs)?)),
            None => None,
        };
        Self::connect_with(cfg, predictor)
    }

    /// [`RemoteEnvs::connect`] with an already loaded predictor (`cfg.predicted` is not read):
    /// `Some` makes predicted planes, `None` ground truth.
    pub fn connect_with(cfg: RemoteConfig, predictor: Option<Arc<Predictor>>) -> Result<Self, ActorError> {
        if cfg.servers.is_empty() || cfg.envs < cfg.servers.len() || cfg.houses == 0 {
            return Err(ActorError::Config(format!(
                "{} environments over {} env-servers and {} houses: every server needs at least one \
                 environment and there must be a house",
                cfg.envs,
                cfg.servers.len(),
                cfg.houses
            )));
        }
        let spec = remote_spec(&cfg.policy, &cfg.obs, predictor.is_some())?;
        let memory = MemoryMaps::new(&cfg.policy, &cfg.obs)?;
        let rt = if cfg.servers.iter().any(|s| matches!(s, EnvServerAddr::Grpc(_))) {
            Some(
                tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(1)
                    .thread_name("env-client")
                    .enable_all()
                    .build()
                    .map_err(|e| ActorError::Config(format!("starting the env-client runtime: {e}")))?,
            )
        } else {
            None
        };
        let n = cfg.servers.len();
        let mut first = 0;
        let servers = cfg
            .servers
            .iter()
            .enumerate()
            .map(|(k, addr)| {
                let count = cfg.envs / n + usize::from(k < cfg.envs % n);
                let s = Server {
                    addr: addr.clone(),
                    first,
                    count,
                    conn: None,
                    ids: Vec::new(),
                    tracks: Vec::new(),
                    memory: memory.clone(),
                    created: 0,
                };
                first += count;
                s
            })
            .collect();
        let mut me =
            Self { cfg, predictor, spec, servers, first: Vec::new(), rt, attempts: Arc::new(AtomicU64::new(0)) };
        let mut planes = Vec::with_capacity(me.cfg.envs);
        for k in 0..me.servers.len() {
            let deadline = Instant::now() + me.cfg.reconnect.give_up_after;
            match me.rebuild(k, &AtomicBool::new(false), Some(deadline))? {
                Some(p) => planes.extend(p),
                None => return Err(ActorError::Config("stopped while connecting".into())),
            }
        }
        me.first = planes;
        Ok(me)
    }

    /// Connection attempts so far (shared, so that a test can watch a reconnection happen).
    pub fn attempts(&self) -> Arc<AtomicU64> {
        self.attempts.clone()
    }

    /// The env-servers, as "ipc:NAME" / "grpc:ADDR".
    pub fn servers(&self) -> Vec<String> {
        self.cfg.servers.iter().map(ToString::to_string).collect()
    }

    /// Connects server `k` and creates its environments, retrying with backoff until it works,
    /// `stop` is set (`None`) or `deadline` passes (the last error).
    fn rebuild(
        &mut self,
        k: usize,
        stop: &AtomicBool,
        deadline: Option<Instant>,
    ) -> Result<Option<Vec<Planes>>, ActorError> {
        let reconnect = self.cfg.reconnect.clone();
        let attempt = || {
            let attempt = self.attempts.fetch_add(1, Ordering::AcqRel) + 1;
            let created = self.create(k);
            match &created {
                Ok(planes) => {
                    tracing::info!(server = %self.servers[k].addr, envs = planes.len(), attempt, "environments created");
                }
                Err(ActorError::EnvServer { addr, source }) if retryable(source) => {
                    tracing::warn!(server = %addr, attempt, "env-server unavailable ({source}); retrying");
                }
                Err(_) => {}
            }
            created
        };
        let retry = |e: &ActorError| matches!(e, ActorError::EnvServer { source, .. } if retryable(source));
        reconnect.retry_until(deadline, Some(stop), attempt, retry)
    }

    /// One attempt: (re)connects server `k`, creates its environments and returns their planes.
    fn create(&mut self, k: usize) -> Result<Vec<Planes>, ActorError> {
        let (houses, first_house) = (self.cfg.houses, self.cfg.first_house);
        let s = &mut self.servers[k];
        s.conn = None;
        s.ids.clear();
        s.tracks.clear();
        let addr = s.addr.clone();
        let err = |source: ClientError| ActorError::EnvServer { addr: addr.to_string(), source };
        let house_list: Vec<HouseSource> = (s.first..s.first + s.count)
            .map(|g| HouseSource::Split { split: Split::Train, index: first_house + g as u64 % houses })
            .collect();
        let base = self.cfg.seed.wrapping_add(k as u64);
        let seed = if s.created == 0 { base } else { base ^ splitmix64(s.created) };
        let (conn, obs) = match &addr {
            EnvServerAddr::Grpc(a) => {
                let rt = self.rt.as_ref().ok_or_else(|| ActorError::Config("no gRPC runtime".into()))?;
                let mut c = rt.block_on(GrpcEnvClient::connect(a)).map_err(err)?;
                let obs = rt
                    .block_on(c.create(house_list, self.spec.clone(), self.cfg.episode.clone(), seed))
                    .map_err(err)?;
                (Conn::Grpc(Box::new(c)), obs)
            }
            EnvServerAddr::Ipc(name) => {
                let options = IpcClientOptions { timeout: self.cfg.ipc_timeout };
                let mut c = IpcEnvClient::connect_with(name, options).map_err(|e| err(e.into()))?;
                let obs =
                    c.create_blocking(&house_list, &self.spec, &self.cfg.episode, seed).map_err(|e| err(e.into()))?;
                (Conn::Ipc(Box::new(c)), obs)
            }
        };
        if obs.len() != s.count {
            return Err(err(ClientError::Protocol(format!("{} observations for {} environments", obs.len(), s.count))));
        }
        let refs: Vec<ObsRef<'_>> = obs.iter().map(ObsRef::of).collect();
        let mut planes = planes_batch(&refs, &self.cfg.policy, &self.cfg.obs, self.predictor.as_deref())?;
        if let Some(maps) = &mut s.memory {
            // New environments: episode counters may repeat the old ones'.
            maps.reset_all();
            remember(maps, &refs, &mut planes)?;
        }
        s.tracks = refs.iter().map(Track::start).collect();
        s.ids = obs.iter().map(|o| o.env_id).collect();
        s.conn = Some(conn);
        s.created += 1;
        Ok(planes)
    }
}

/// How a batch's observations become planes.
#[derive(Clone, Copy)]
struct Planer<'a> {
    policy: &'a PolicyConfig,
    spec: &'a PlaneSpec,
    predictor: Option<&'a Predictor>,
}

/// Steps one server's environments with one request; `Err` carries the client error.
fn step_server(
    s: &mut Server,
    rt: Option<&tokio::runtime::Runtime>,
    actions: &[u32],
    planer: Planer<'_>,
) -> Result<Result<Vec<Transition>, ActorError>, ClientError> {
    let Server { conn, ids, tracks, memory, .. } = s;
    match conn {
        Some(Conn::Ipc(c)) => c
            .step_with(ids, actions, |views: &[ObservationView<'_>]| {
                if views.len() != tracks.len() {
                    return Err(ActorError::Config(format!(
                        "the env-server answered {} observations for {} environments",
                        views.len(),
                        tracks.len()
                    )));
                }
                convert(&views.iter().map(ObsRef::view).collect::<Vec<_>>(), tracks, memory, planer)
            })
            .map_err(ClientError::from),
        Some(Conn::Grpc(c)) => {
            let rt = rt.ok_or_else(|| ClientError::Protocol("no gRPC runtime".into()))?;
            let obs = rt.block_on(c.step(ids, actions))?;
            Ok(convert(&obs.iter().map(ObsRef::of).collect::<Vec<_>>(), tracks, memory, planer))
        }
        None => Err(ClientError::Disconnected("not connected".into())),
    }
}

/// Adds each observation to its environment's memory map and its memory plane to its planes.
fn remember(maps: &mut MemoryMaps, views: &[ObsRef<'_>], planes: &mut [Planes]) -> Result<(), ObsError> {
    for (i, (o, p)) in views.iter().zip(planes).enumerate() {
        maps.observe(i, o.episode, o.agent, p)?;
    }
    Ok(())
}

/// The transitions of one server's observations, accounting the episodes in `tracks`.
fn convert(
    views: &[ObsRef<'_>],
    tracks: &mut [Track],
    memory: &mut Option<MemoryMaps>,
    planer: Planer<'_>,
) -> Result<Vec<Transition>, ActorError> {
    let mut planes = planes_batch(views, planer.policy, planer.spec, planer.predictor)?;
    if let Some(maps) = memory {
        remember(maps, views, &mut planes)?;
    }
    Ok(views
        .iter()
        .zip(tracks.iter_mut())
        .zip(planes)
        .map(|((r, t), next)| Transition { reward: r.reward, end: t.step(r), next })
        .collect())
}

/// The planes of a batch of env-server observations: [`planes_of`] each, or one batched
/// prediction of `predictor` from their RGB cross-views and targets.
pub fn planes_batch(
    views: &[ObsRef<'_>],
    policy: &PolicyConfig,
    spec: &PlaneSpec,
    predictor: Option<&Predictor>,
) -> Result<Vec<Planes>, ActorError> {
    let Some(p) = predictor else {
        return Ok(views.iter().map(|r| planes_of(r, policy, spec)).collect::<Result<_, _>>()?);
    };
    let side = policy.image_size;
    if let Some(o) = views.iter().find(|o| o.width as usize != side || o.height as usize != side) {
        return Err(ObsError::Camera { width: o.width as usize, height: o.height as usize, side }.into());
    }
    let batch: Vec<ViewsRef<'_>> = views.iter().map(|o| ViewsRef { rgb: o.rgb, target: o.target }).collect();
    Ok(p.predict(&batch)?)
}

impl EnvBatch for RemoteEnvs {
    fn len(&self) -> usize {
        self.cfg.envs
    }

    fn observations(&mut self) -> Result<Vec<Planes>, ActorError> {
        Ok(self.first.clone())
    }

    fn step(&mut self, actions: &[Action], stop: &AtomicBool) -> Result<Stepped, ActorError> {
        check_actions(actions.len(), self.cfg.envs)?;
        let actions: Vec<u32> = actions.iter().map(|&a| a as u32).collect();
        let planer = Planer { policy: &self.cfg.policy, spec: &self.cfg.obs, predictor: self.predictor.as_deref() };
        let rt = self.rt.as_ref();
        let results: Vec<Result<Result<Vec<Transition>, ActorError>, ClientError>> = if self.servers.len() == 1 {
            self.servers.iter_mut().map(|s| step_server(s, rt, &actions, planer)).collect()
        } else {
            std::thread::scope(|scope| {
                let handles: Vec<_> = self
                    .servers
                    .iter_mut()
                    .map(|s| {
                        let a = &actions[s.first..s.first + s.count];
                        scope.spawn(move || step_server(s, rt, a, planer))
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| {
                        h.join().unwrap_or_else(|_| Err(ClientError::Protocol("a stepping thread panicked".into())))
                    })
                    .collect()
            })
        };
        let mut moved = Vec::with_capacity(self.cfg.envs);
        let mut lost = Vec::new();
        for (k, r) in results.into_iter().enumerate() {
            match r {
                Ok(t) => moved.push(Some(t?)),
                Err(e) if retryable(&e) => {
                    tracing::warn!(server = %self.servers[k].addr, "lost the env-server: {e}; reconnecting");
                    self.servers[k].conn = None;
                    lost.push(k);
                    moved.push(None);
                }
                Err(e) => return Err(ActorError::EnvServer { addr: self.servers[k].addr.to_string(), source: e }),
            }
        }
        if lost.is_empty() {
            return Ok(Stepped::Moved(moved.into_iter().flatten().flatten().collect()));
        }
        let mut planes = Vec::with_capacity(self.cfg.envs);
        for (k, m) in moved.into_iter().enumerate() {
            match m {
                Some(t) => planes.extend(t.into_iter().map(|t| t.next)),
                None => match self.rebuild(k, stop, None)? {
                    Some(p) => planes.extend(p),
                    None => return Ok(Stepped::Stopped),
                },
            }
        }
        Ok(Stepped::Restarted(planes))
    }

    fn describe(&self) -> String {
        self.servers().join(",")
    }
}

/// The env-server observation spec that carries what [`ground_truth`] builds for `policy`, or
/// with `predicted` what a [`Predictor`] needs (the RGB cross-views; the target category comes
/// with every observation).
pub fn remote_spec(policy: &PolicyConfig, obs: &PlaneSpec, predicted: bool) -> Result<pool::ObsSpec, ObsError> {
    let side = policy.image_size;
    let base = pool::ObsSpec {
        width: side,
        height: side,
        rgb: false,
        depth: false,
        semantic: false,
        free_space_map: false,
        semantic_maps: false,
        target_mask: false,
        map_size: policy.map_size.max(1),
        map_extent: obs.map_extent,
    };
    if predicted {
        return Ok(pool::ObsSpec { rgb: true, ..base });
    }
    Ok(match policy.variant {
        PolicyVariant::Ours => pool::ObsSpec { free_space_map: true, target_mask: true, ..base },
        PolicyVariant::Aop => {
            if policy.rgb_channels != 3 {
                return Err(ObsError::Config(format!(
                    "ground-truth RGB has 3 channels, the policy takes {}",
                    policy.rgb_channels
                )));
            }
            pool::ObsSpec { rgb: true, target_mask: true, ..base }
        }
        PolicyVariant::Gaple => {
            if policy.seg_classes != num_classes() {
                return Err(ObsError::Config(format!(
                    "the simulator has {} classes, the policy takes {}",
                    num_classes(),
                    policy.seg_classes
                )));
            }
            if !(obs.depth_max.is_finite() && obs.depth_max > 0.0) {
                return Err(ObsError::Config(format!("depth_max {} must be positive", obs.depth_max)));
            }
            pool::ObsSpec { semantic: true, depth: true, ..base }
        }
    })
}

/// An env-server observation, owned (gRPC) or read in place from shared memory (iceoryx2).
#[derive(Clone, Copy, Debug)]
pub struct ObsRef<'a> {
    /// The environment's episode counter (of the possibly new episode).
    pub episode: u64,
    /// The agent's state (in the possibly new episode).
    pub agent: State,
    /// Steps taken in the (possibly new) episode.
    pub step: u32,
    /// Reward of the step.
    pub reward: f32,
    /// The step ended the episode.
    pub done: bool,
    /// The step reached a goal.
    pub success: bool,
    /// Oracle distance from the (possibly new) episode's start.
    pub episode_min_steps: u32,
    /// Class id of the (possibly new) episode's target category.
    pub target: u8,
    /// View width.
    pub width: u32,
    /// View height.
    pub height: u32,
    /// Cells per side of the maps.
    pub map_size: u32,
    /// RGB of the 4 views.
    pub rgb: &'a [u8],
    /// Depth of the 4 views.
    pub depth: Depth<'a>,
    /// Class ids of the 4 views.
    pub semantic: &'a [u8],
    /// Free-space map (1 occupied).
    pub free_space_map: &'a [u8],
    /// Front-view target mask (0/1).
    pub target_mask: &'a [u8],
}

/// Depth values as the two transports carry them.
#[derive(Clone, Copy, Debug)]
pub enum Depth<'a> {
    /// Decoded metres.
    F32(&'a [f32]),
    /// Little-endian f32 bytes.
    Le(&'a [u8]),
}

impl Depth<'_> {
    fn len(&self) -> usize {
        match self {
            Depth::F32(v) => v.len(),
            Depth::Le(b) => b.len() / 4,
        }
    }

    fn get(&self, i: usize) -> f32 {
        match self {
            Depth::F32(v) => v[i],
            Depth::Le(b) => f32::from_le_bytes([b[4 * i], b[4 * i + 1], b[4 * i + 2], b[4 * i + 3]]),
        }
    }
}

impl<'a> ObsRef<'a> {
    /// A view of an owned observation.
    pub fn of(o: &'a Observation) -> Self {
        ObsRef {
            episode: o.episode,
            agent: o.agent,
            step: o.step,
            reward: o.reward,
            done: o.done,
            success: o.success,
            episode_min_steps: o.episode_min_steps,
            target: o.target.class_id(),
            width: o.width,
            height: o.height,
            map_size: o.map_size,
            rgb: &o.rgb,
            depth: Depth::F32(&o.depth),
            semantic: &o.semantic,
            free_space_map: &o.free_space_map,
            target_mask: &o.target_mask,
        }
    }

    /// A view of an observation in shared memory.
    pub fn view(o: &ObservationView<'a>) -> Self {
        ObsRef {
            episode: o.episode,
            agent: o.agent,
            step: o.step,
            reward: o.reward,
            done: o.done,
            success: o.success,
            episode_min_steps: o.episode_min_steps,
            target: o.target.class_id(),
            width: o.width,
            height: o.height,
            map_size: o.map_size,
            rgb: o.rgb,
            depth: Depth::Le(o.depth_le),
            semantic: o.semantic,
            free_space_map: o.free_space_map,
            target_mask: o.target_mask,
        }
    }
}

/// The planes [`ground_truth`] would build, from an env-server observation asked for with
/// [`remote_spec`]; refuses an observation of other sizes.
pub fn planes_of(o: &ObsRef<'_>, policy: &PolicyConfig, spec: &PlaneSpec) -> Result<Planes, ObsError> {
    let side = policy.image_size;
    let n = side * side;
    if o.width as usize != side || o.height as usize != side {
        return Err(ObsError::Camera { width: o.width as usize, height: o.height as usize, side });
    }
    let short = |what: &str, found: usize, want: usize| {
        ObsError::Config(format!("the env-server sent {found} {what} values, the policy needs {want}"))
    };
    let mask = || {
        if o.target_mask.len() != n {
            return Err(short("target-mask", o.target_mask.len(), n));
        }
        Ok(o.target_mask.iter().map(|&v| f32::from(v != 0)).collect::<Vec<f32>>())
    };
    match policy.variant {
        PolicyVariant::Ours => {
            let cells = policy.map_size * policy.map_size;
            if o.map_size as usize != policy.map_size || o.free_space_map.len() != cells {
                return Err(short("free-space map", o.free_space_map.len(), cells));
            }
            let map = o.free_space_map.iter().map(|&c| f32::from(c == 0)).collect();
            Ok(vec![map, mask()?])
        }
        PolicyVariant::Aop => {
            if o.rgb.len() != 4 * 3 * n {
                return Err(short("RGB", o.rgb.len(), 4 * 3 * n));
            }
            let mut rgb = vec![0f32; 3 * n];
            for (p, px) in o.rgb[..3 * n].chunks_exact(3).enumerate() {
                for (c, &v) in px.iter().enumerate() {
                    rgb[c * n + p] = f32::from(v) / 255.0;
                }
            }
            Ok(vec![rgb, mask()?])
        }
        PolicyVariant::Gaple => {
            let k = num_classes();
            if o.semantic.len() != 4 * n {
                return Err(short("semantic", o.semantic.len(), 4 * n));
            }
            if o.depth.len() != 4 * n {
                return Err(short("depth", o.depth.len(), 4 * n));
            }
            let mut seg = vec![0f32; k * n];
            for (p, &c) in o.semantic[..n].iter().enumerate() {
                if let Some(v) = seg.get_mut(usize::from(c) * n + p) {
                    *v = 1.0;
                }
            }
            let depth = (0..n).map(|i| (o.depth.get(i) / spec.depth_max).clamp(0.0, 1.0)).collect();
            Ok(vec![seg, depth])
        }
    }
}
