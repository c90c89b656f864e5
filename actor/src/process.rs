//! One actor process: builds its environments (in process, or on env-servers), connects to the
//! learner (iceoryx2 or gRPC) and runs the actor loop until it is asked to stop or has run its
//! rounds.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use cogmap_models::nets::PolicyConfig;
use cogmap_rollout::eval::{EvalError, load_houses};
use cogmap_rollout::obs::PlaneSpec;
use cogmap_rollout::predicted::{Predictor, PredictorPaths};
use cogmap_sim::episode::EpisodeConfig;
use cogmap_sim::procgen::Split;
use cogmap_transport::grpc::{DEFAULT_MAX_WEIGHT_BYTES, GrpcChunkSink, GrpcSinkConfig, GrpcWeightSource};
use cogmap_transport::ipc::{IpcChunkSink, IpcSinkConfig, IpcWeightSource};
use cogmap_transport::{ChunkSink, Reconnect, WeightSource};
use serde::Serialize;

use crate::{
    Actor, ActorConfig, ActorError, ActorStats, EnvServerAddr, LocalEnvs, RemoteConfig, RemoteEnvs, episode_seed,
    make_envs,
};

/// Where the learner is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum LearnerAddr {
    /// The iceoryx2 service name of a learner on this host.
    Ipc(String),
    /// The gRPC address (`host:port`) of a learner anywhere.
    Grpc(String),
}

/// Everything one actor process runs with.
#[derive(Clone, Debug)]
pub struct ProcessConfig {
    /// The learner.
    pub learner: LearnerAddr,
    /// This actor's id.
    pub id: u64,
    /// This process's incarnation (a restarted actor must take a new one).
    pub incarnation: u64,
    /// Seed of the episodes and of the action sampling.
    pub seed: u64,
    /// Environments driven together.
    pub envs: usize,
    /// Training houses: train-split indices `first_house..first_house + houses`.
    pub first_house: u64,
    /// How many.
    pub houses: u64,
    /// The training episodes.
    pub episode: EpisodeConfig,
    /// Steps per environment in each chunk.
    pub chunk_steps: usize,
    /// The policy (the learner's).
    pub policy: PolicyConfig,
    /// Seed of the initial weights (the learner's).
    pub weight_seed: u64,
    /// Env-servers to drive the environments on (none: in process).
    pub env_servers: Vec<EnvServerAddr>,
    /// The frozen networks of predicted representations (`None`: ground truth).
    pub predicted: Option<PredictorPaths>,
    /// Stop after this many rounds.
    pub max_rounds: Option<u64>,
}

/// What the process did (`cogmap actor`'s last line).
#[derive(Clone, Debug, Serialize)]
pub struct ProcessReport {
    /// This actor's id.
    pub actor_id: u64,
    /// Its incarnation.
    pub incarnation: u64,
    /// What the actor loop did.
    #[serde(flatten)]
    pub stats: ActorStats,
    /// The weights' version at the end.
    pub weight_version: u64,
    /// Where the environments ran.
    pub envs: String,
    /// `ground_truth` or `predicted`.
    pub representation: &'static str,
    /// Hits, misses and entries of the prediction memo, on predicted representations.
    pub prediction_memo: Option<serde_json::Value>,
}

/// Why an actor process could not run.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    /// The training houses could not be generated.
    #[error("generating the training houses: {0}")]
    Houses(#[from] EvalError),
    /// The actor failed.
    #[error(transparent)]
    Actor(#[from] ActorError),
}

/// How the actor reconnects to a learner that went away.
const LEARNER_RECONNECT: Reconnect = Reconnect {
    min_delay: Duration::from_millis(20),
    max_delay: Duration::from_secs(1),
    give_up_after: Duration::from_secs(3),
};

/// How the actor reconnects to an env-server that went away.
const ENV_RECONNECT: Reconnect = Reconnect {
    min_delay: Duration::from_millis(50),
    max_delay: Duration::from_secs(2),
    give_up_after: Duration::from_secs(30),
};

/// Runs the actor process until `stop` is set or `cfg.max_rounds` are done.
pub fn run(cfg: &ProcessConfig, stop: &AtomicBool) -> Result<ProcessReport, ProcessError> {
    let actor_cfg = ActorConfig {
        actor_id: cfg.id,
        incarnation: cfg.incarnation,
        chunk_steps: cfg.chunk_steps,
        seed: cfg.seed,
        policy: cfg.policy.clone(),
        weight_seed: cfg.weight_seed,
        obs: PlaneSpec::default(),
    };
    let predictor = match &cfg.predicted {
        Some(paths) => Some(Arc::new(Predictor::load(paths, &cfg.policy, &actor_cfg.obs).map_err(ActorError::from)?)),
        None => None,
    };
    let representation = if predictor.is_some() { "predicted" } else { "ground_truth" };
    let memo = predictor.clone();
    let mut actor = if cfg.env_servers.is_empty() {
        let worlds = load_houses(Split::Train, cfg.first_house, cfg.houses)?;
        let envs = make_envs(&worlds, &cfg.policy, &cfg.episode, cfg.envs, cfg.id, cfg.seed)?;
        match predictor {
            Some(p) => Actor::with_envs(
                actor_cfg.clone(),
                Box::new(LocalEnvs::predicted(envs, cfg.policy.clone(), actor_cfg.obs, p)),
            ),
            None => Actor::new(actor_cfg, envs),
        }?
    } else {
        let remote = RemoteEnvs::connect_with(
            RemoteConfig {
                servers: cfg.env_servers.clone(),
                envs: cfg.envs,
                houses: cfg.houses,
                first_house: cfg.first_house,
                episode: cfg.episode.clone(),
                seed: episode_seed(cfg.seed, cfg.id),
                policy: cfg.policy.clone(),
                obs: actor_cfg.obs,
                predicted: cfg.predicted.clone(),
                reconnect: ENV_RECONNECT,
                ipc_timeout: Duration::from_secs(120),
            },
            predictor,
        )?;
        Actor::with_envs(actor_cfg, Box::new(remote))?
    };
    let reconnect = LEARNER_RECONNECT;
    let (mut sink, mut weights): (Box<dyn ChunkSink>, Box<dyn WeightSource>) = match &cfg.learner {
        LearnerAddr::Ipc(name) => {
            let sink = IpcSinkConfig {
                actor_id: cfg.id,
                incarnation: cfg.incarnation,
                reconnect: reconnect.clone(),
                ..IpcSinkConfig::default()
            };
            (
                Box::new(IpcChunkSink::new(name, sink).map_err(ActorError::from)?),
                Box::new(IpcWeightSource::new(name, 0, reconnect.clone()).map_err(ActorError::from)?),
            )
        }
        LearnerAddr::Grpc(addr) => {
            let sink = GrpcSinkConfig {
                actor_id: cfg.id,
                incarnation: cfg.incarnation,
                reconnect: reconnect.clone(),
                ..GrpcSinkConfig::default()
            };
            (
                Box::new(GrpcChunkSink::new(addr, sink).map_err(ActorError::from)?),
                Box::new(
                    GrpcWeightSource::new(addr, cfg.id, 0, reconnect.clone(), DEFAULT_MAX_WEIGHT_BYTES)
                        .map_err(ActorError::from)?,
                ),
            )
        }
    };
    let env_source = actor.env_source();
    tracing::info!(id = cfg.id, incarnation = cfg.incarnation, houses = cfg.houses, envs = %env_source, representation, "actor running");
    let stats = actor.run(sink.as_mut(), weights.as_mut(), stop, cfg.max_rounds, &reconnect)?;
    let memo = memo.map(|p| p.memo_stats());
    tracing::info!(?stats, ?memo, "actor stopped");
    Ok(ProcessReport {
        actor_id: cfg.id,
        incarnation: cfg.incarnation,
        stats,
        weight_version: actor.weight_version(),
        envs: env_source,
        representation,
        prediction_memo: memo.map(|m| serde_json::json!({"hits": m.hits, "misses": m.misses, "entries": m.entries})),
    })
}
