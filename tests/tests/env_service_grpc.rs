//! The gRPC EnvService end to end: a real server on 127.0.0.1:0 inside the test, driven through
//! the Rust client (`GrpcEnvClient`, one Session stream) and through raw tonic clients.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::time::Duration;

use cogmap_env_server::client::{ClientError, EnvClient, GrpcEnvClient};
use cogmap_env_server::grpc::{ServerConfig, ServiceError, serve_grpc};
use cogmap_env_server::pool::{EnvPool, HouseSource, ObsSpec, Observation, PoolConfig};
use cogmap_proto::v1 as pb;
use cogmap_proto::v1::env_service_client::EnvServiceClient;
use cogmap_sim::category::num_classes;
use cogmap_sim::episode::EpisodeConfig;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::Code;

struct TestServer {
    addr: String,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<Result<(), ServiceError>>,
}

impl TestServer {
    async fn start(config: ServerConfig) -> TestServer {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let pool = Arc::new(EnvPool::new(config.pool.clone()));
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(serve_grpc(listener, pool, config, async {
            let _ = stopped.await;
        }));
        TestServer { addr, stop: Some(stop), task }
    }

    async fn client(&self) -> GrpcEnvClient {
        GrpcEnvClient::connect(&self.addr).await.unwrap()
    }

    async fn raw(&self) -> EnvServiceClient<tonic::transport::Channel> {
        EnvServiceClient::connect(format!("http://{}", self.addr)).await.unwrap()
    }

    async fn active(&self) -> u32 {
        self.raw().await.info(pb::InfoRequest {}).await.unwrap().into_inner().active_envs
    }

    /// Polls `Info.active_envs` until it equals `want` (bounded: about 20 s), returning the last value.
    async fn wait_active(&self, want: u32) -> u32 {
        let mut last = self.active().await;
        for _ in 0..400 {
            if last == want {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
            last = self.active().await;
        }
        last
    }

    async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.task.await.unwrap().unwrap();
    }
}

fn houses(seeds: &[u64]) -> Vec<HouseSource> {
    seeds.iter().map(|&s| HouseSource::Seed(s)).collect()
}

fn full_spec(width: usize, height: usize) -> ObsSpec {
    ObsSpec {
        width,
        height,
        rgb: true,
        depth: true,
        semantic: true,
        free_space_map: true,
        semantic_maps: true,
        target_mask: true,
        map_size: 16,
        ..ObsSpec::default()
    }
}

fn code<T>(result: Result<T, ClientError>) -> (Code, String) {
    match result {
        Err(ClientError::Status { code, message }) => (code, message),
        Err(other) => panic!("expected a refusal with a status, got {other}"),
        Ok(_) => panic!("expected a refusal with a status, got a success"),
    }
}

/// The observation with its environment id blanked, for comparing runs.
fn without_id(mut o: Observation) -> Observation {
    o.env_id = 0;
    o
}

async fn run_fixed(client: &mut GrpcEnvClient, seed: u64, actions: &[u32]) -> Vec<Observation> {
    let first = client.create(houses(&[3, 4]), full_spec(24, 16), EpisodeConfig::default(), seed).await.unwrap();
    let ids: Vec<u64> = first.iter().map(|o| o.env_id).collect();
    let mut all: Vec<Observation> = first.into_iter().map(without_id).collect();
    for &a in actions {
        let obs = client.step(&ids, &[a, (a + 1) % 6]).await.unwrap();
        all.extend(obs.into_iter().map(without_id));
    }
    all
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn create_step_round_trip_sizes_and_determinism() {
    let server = TestServer::start(ServerConfig::default()).await;
    let mut client = server.client().await;
    let spec = full_spec(24, 16);
    let obs = client.create(houses(&[3, 4]), spec.clone(), EpisodeConfig::default(), 9).await.unwrap();
    assert_eq!(obs.len(), 2);
    assert_ne!(obs[0].env_id, obs[1].env_id);
    let (w, h, m) = (24, 16, 16);
    let stepped = client.step(&[obs[0].env_id, obs[1].env_id], &[4, 0]).await.unwrap();
    for o in obs.iter().chain(&stepped) {
        assert_eq!((o.width, o.height, o.map_size), (24, 16, 16));
        assert_eq!(o.rgb.len(), 4 * w * h * 3);
        assert_eq!(o.depth.len(), 4 * w * h);
        assert_eq!(o.semantic.len(), 4 * w * h);
        assert_eq!(o.target_mask.len(), w * h);
        assert_eq!(o.free_space_map.len(), m * m);
        assert_eq!(o.semantic_maps.len(), 3 * m * m * num_classes());
        assert!(o.depth.iter().all(|d| d.is_finite() && *d >= 0.0));
        // the mask is the front view's target class
        let class = o.target.class_id();
        let front = &o.semantic[..w * h];
        assert!(o.target_mask.iter().zip(front).all(|(&t, &c)| (t == 1) == (c == class)));
    }
    assert_eq!(stepped[0].env_id, obs[0].env_id);
    assert_eq!(stepped[1].env_id, obs[1].env_id);
    // a rotation never collides and advances the step counter (unless it ended the episode)
    assert!(!stepped[0].collision);
    assert!(stepped[0].done || stepped[0].step == 1);
    client.close(&[obs[0].env_id, obs[1].env_id]).await.unwrap();

    // the same seed gives the same bytes in a fresh session; another seed does not
    let actions = [0, 4, 0, 2, 5, 0, 1, 3];
    let a = run_fixed(&mut client, 21, &actions).await;
    let mut other = server.client().await;
    let b = run_fixed(&mut other, 21, &actions).await;
    assert_eq!(a, b);
    let c = run_fixed(&mut other, 22, &actions).await;
    assert_ne!(a, c);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_request_steps_a_batch_of_envs() {
    let server = TestServer::start(ServerConfig::default()).await;
    let mut client = server.client().await;
    let spec = ObsSpec { width: 16, height: 16, depth: true, ..ObsSpec::default() };
    let first = client.create(houses(&[1, 2, 3, 4, 5, 6, 7, 8]), spec, EpisodeConfig::default(), 5).await.unwrap();
    let ids: Vec<u64> = first.iter().map(|o| o.env_id).collect();
    assert_eq!(ids.len(), 8);
    assert_eq!(server.active().await, 8);
    let mut steps: Vec<u32> = first.iter().map(|o| o.step).collect();
    for round in 0..5u32 {
        let actions: Vec<u32> = (0..8).map(|k| (k + round) % 6).collect();
        let obs = client.step(&ids, &actions).await.unwrap();
        assert_eq!(obs.iter().map(|o| o.env_id).collect::<Vec<_>>(), ids, "observations come in request order");
        for (k, o) in obs.iter().enumerate() {
            assert_eq!(o.rgb.len(), 4 * 16 * 16 * 3);
            assert_eq!(o.depth.len(), 4 * 16 * 16);
            let want = if o.done { 0 } else { steps[k] + 1 };
            assert_eq!(o.step, want, "env {k} round {round}");
            steps[k] = o.step;
        }
    }
    // a reset batch starts new episodes
    let reset = client.reset(&ids[..3]).await.unwrap();
    assert!(reset.iter().all(|o| o.step == 0 && !o.done));
    assert_eq!(client.close(&ids).await.unwrap(), 8);
    assert_eq!(server.active().await, 0);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_inputs_get_clear_statuses_and_change_nothing() {
    let config = ServerConfig { pool: PoolConfig { max_envs: 3, ..PoolConfig::default() }, ..ServerConfig::default() };
    let server = TestServer::start(config).await;
    let mut client = server.client().await;
    let spec = ObsSpec { width: 16, height: 16, ..ObsSpec::default() };
    let first = client.create(houses(&[1, 2]), spec.clone(), EpisodeConfig::default(), 1).await.unwrap();
    let ids: Vec<u64> = first.iter().map(|o| o.env_id).collect();

    let unknown = ids.iter().max().unwrap() + 1000;
    let (c, m) = code(client.step(&[ids[0], unknown], &[0, 0]).await);
    assert_eq!(c, Code::NotFound);
    assert!(m.contains(&unknown.to_string()), "{m}");

    let (c, m) = code(client.step(&ids, &[0, 6]).await);
    assert_eq!(c, Code::InvalidArgument);
    assert!(m.contains("action 6"), "{m}");

    let (c, m) = code(client.step(&ids, &[0]).await);
    assert_eq!(c, Code::InvalidArgument);
    assert!(m.contains("2 environment ids but 1 actions"), "{m}");

    let (c, _) = code(client.step(&[ids[0], ids[0]], &[0, 0]).await);
    assert_eq!(c, Code::InvalidArgument);
    let (c, _) = code(client.step(&[], &[]).await);
    assert_eq!(c, Code::InvalidArgument);
    let (c, _) = code(client.reset(&[unknown]).await);
    assert_eq!(c, Code::NotFound);

    // none of the refused batches moved an environment: the next step is each one's first
    let obs = client.step(&ids, &[4, 4]).await.unwrap();
    assert!(obs.iter().all(|o| o.step == 1), "{:?}", obs.iter().map(|o| o.step).collect::<Vec<_>>());

    // the pool holds 3: two more are refused, and nothing is left half-created
    let (c, m) = code(client.create(houses(&[3, 4]), spec.clone(), EpisodeConfig::default(), 2).await);
    assert_eq!(c, Code::ResourceExhausted);
    assert!(m.contains("limit of 3"), "{m}");
    assert_eq!(server.active().await, 2);

    let bad_json = vec![HouseSource::Json("{\"version\": 1, \"rooms\": [".into())];
    let (c, m) = code(client.create(bad_json, spec.clone(), EpisodeConfig::default(), 3).await);
    assert_eq!(c, Code::InvalidArgument);
    assert!(m.contains("house 0") && m.contains("JSON"), "{m}");

    let (c, m) = code(
        client
            .create(houses(&[3]), ObsSpec { width: 4096, height: 4096, ..spec.clone() }, EpisodeConfig::default(), 3)
            .await,
    );
    assert_eq!(c, Code::InvalidArgument);
    assert!(m.contains("view size"), "{m}");

    // unary: a bad split name and an empty house spec
    let mut raw = server.raw().await;
    let request = |house: pb::HouseSpec| pb::CreateEnvsRequest { houses: vec![house], ..Default::default() };
    let split = pb::HouseSpec {
        source: Some(pb::house_spec::Source::SplitIndex(pb::SplitIndex { split: "nope".into(), index: 0 })),
    };
    let status = raw.create_envs(request(split)).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("unknown split \"nope\""), "{}", status.message());
    let status = raw.create_envs(request(pb::HouseSpec { source: None })).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    // target sets: an unknown category, or both a set and exclusions
    let seeded = || pb::HouseSpec { source: Some(pb::house_spec::Source::Seed(3)) };
    let with_episode = |episode: pb::EpisodeSpec| pb::CreateEnvsRequest {
        houses: vec![seeded()],
        episode: Some(episode),
        ..Default::default()
    };
    let unknown_target = pb::EpisodeSpec { targets: vec!["unicorn".into()], ..Default::default() };
    let status = raw.create_envs(with_episode(unknown_target)).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("unicorn"), "{}", status.message());
    let both =
        pb::EpisodeSpec { targets: vec!["sofa".into()], exclude_targets: vec!["bed".into()], ..Default::default() };
    let status = raw.create_envs(with_episode(both)).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("not both"), "{}", status.message());
    let nan_shaping = pb::EpisodeSpec {
        shaping: Some(pb::RewardShaping { distance: f32::NAN, step_penalty: 0.01 }),
        ..Default::default()
    };
    let status = raw.create_envs(with_episode(nan_shaping)).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().contains("shaping"), "{}", status.message());
    let status = raw.step(pb::StepRequest { env_ids: vec![unknown], actions: vec![0] }).await.unwrap_err();
    assert_eq!(status.code(), Code::NotFound);

    // the session survived every refusal, and the budget is intact
    let more = client.create(houses(&[3]), spec, EpisodeConfig::default(), 4).await.unwrap();
    assert_eq!(more.len(), 1);
    assert_eq!(server.active().await, 3);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_requests_are_refused_and_the_server_keeps_serving() {
    let config = ServerConfig { max_request_bytes: 64 << 10, ..ServerConfig::default() };
    let server = TestServer::start(config).await;
    let big = "x".repeat(200 << 10);

    // unary
    let mut raw = server.raw().await;
    let request = pb::CreateEnvsRequest {
        houses: vec![pb::HouseSpec { source: Some(pb::house_spec::Source::HouseJson(big.clone())) }],
        ..Default::default()
    };
    let status = raw.create_envs(request).await.unwrap_err();
    assert!(matches!(status.code(), Code::OutOfRange | Code::ResourceExhausted), "{status:?}");
    assert!(status.message().contains("too large"), "{}", status.message());
    let info = raw.info(pb::InfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.active_envs, 0);

    // on a session: the stream ends with a status, and a new session works
    let mut client = server.client().await;
    let result = client.create(vec![HouseSource::Json(big)], ObsSpec::default(), EpisodeConfig::default(), 1).await;
    let (c, m) = code(result);
    assert!(matches!(c, Code::OutOfRange | Code::ResourceExhausted), "{c:?}: {m}");
    let mut fresh = server.client().await;
    let obs = fresh.create(houses(&[1]), ObsSpec::default(), EpisodeConfig::default(), 1).await.unwrap();
    assert_eq!(obs[0].rgb.len(), 4 * 64 * 64 * 3);
    assert_eq!(server.active().await, 1);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn batches_whose_answer_exceeds_the_response_limit_are_refused_before_moving() {
    // one 64x64 RGB observation is 48 KiB; the limit admits two per response, not three
    let config = ServerConfig { max_response_bytes: 120 << 10, ..ServerConfig::default() };
    let server = TestServer::start(config).await;
    let mut client = server.client().await;
    let spec = ObsSpec::default();
    let (c, m) = code(client.create(houses(&[1, 2, 3]), spec.clone(), EpisodeConfig::default(), 1).await);
    assert_eq!(c, Code::ResourceExhausted);
    assert!(m.contains("response limit"), "{m}");
    assert_eq!(server.active().await, 0);
    let mut ids: Vec<u64> = client
        .create(houses(&[1, 2]), spec.clone(), EpisodeConfig::default(), 1)
        .await
        .unwrap()
        .iter()
        .map(|o| o.env_id)
        .collect();
    ids.push(client.create(houses(&[3]), spec, EpisodeConfig::default(), 2).await.unwrap()[0].env_id);
    let (c, _) = code(client.step(&ids, &[4, 4, 4]).await);
    assert_eq!(c, Code::ResourceExhausted);
    let (c, _) = code(client.reset(&ids).await);
    assert_eq!(c, Code::ResourceExhausted);
    // nothing moved: every environment's next step is its first
    let obs = client.step(&ids[..2], &[4, 4]).await.unwrap();
    assert!(obs.iter().all(|o| o.step == 1));
    assert_eq!(client.step(&ids[2..], &[4]).await.unwrap()[0].step, 1);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_goes_away_frees_its_envs() {
    let server = TestServer::start(ServerConfig::default()).await;
    let spec = ObsSpec { width: 16, height: 16, ..ObsSpec::default() };
    let mut keeper = server.client().await;
    let kept = keeper.create(houses(&[1]), spec.clone(), EpisodeConfig::default(), 1).await.unwrap();
    let mut leaver = server.client().await;
    leaver.create(houses(&[2, 3, 4]), spec, EpisodeConfig::default(), 2).await.unwrap();
    assert_eq!(leaver.info().await.unwrap().active_envs, 4);
    drop(leaver);
    assert_eq!(server.wait_active(1).await, 1, "the dropped session's environments must be freed");
    // the other session's environment is untouched
    let obs = keeper.step(&[kept[0].env_id], &[4]).await.unwrap();
    assert_eq!(obs[0].env_id, kept[0].env_id);
    drop(keeper);
    assert_eq!(server.wait_active(0).await, 0);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unary_envs_live_until_closed_or_their_lease_runs_out() {
    // long enough that a loaded machine never reaps the environments between the calls below,
    // short enough for `wait_active` (up to 20 s) to see the idle one reaped
    let config = ServerConfig { lease: Duration::from_secs(3), ..ServerConfig::default() };
    let server = TestServer::start(config).await;
    let mut raw = server.raw().await;
    let house = |s: u64| pb::HouseSpec { source: Some(pb::house_spec::Source::Seed(s)) };
    let created = raw
        .create_envs(pb::CreateEnvsRequest { houses: vec![house(1), house(2)], seed: 3, ..Default::default() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(created.env_ids.len(), 2);
    assert_eq!(created.num_classes as usize, num_classes());
    assert_eq!(created.observations[0].rgb.len(), 4 * 64 * 64 * 3, "rgb is on when the spec leaves it unset");
    let stepped =
        raw.step(pb::StepRequest { env_ids: created.env_ids.clone(), actions: vec![4, 5] }).await.unwrap().into_inner();
    assert_eq!(stepped.observations.len(), 2);
    let closed = raw.close_envs(pb::CloseEnvsRequest { env_ids: vec![created.env_ids[0]] }).await.unwrap();
    assert_eq!(closed.into_inner().closed, 1);

    // a session's environments are not under the lease
    let mut client = server.client().await;
    let session = client.create(houses(&[5]), ObsSpec::default(), EpisodeConfig::default(), 1).await.unwrap();
    assert_eq!(server.wait_active(1).await, 1, "the idle unary environment must be reaped");
    let obs = client.step(&[session[0].env_id], &[4]).await.unwrap();
    assert_eq!(obs[0].env_id, session[0].env_id);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_reports_serving_and_reflection_lists_the_service() {
    let server = TestServer::start(ServerConfig::default()).await;
    let channel =
        tonic::transport::Endpoint::from_shared(format!("http://{}", server.addr)).unwrap().connect().await.unwrap();

    use tonic_health::pb::health_check_response::ServingStatus;
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let status = health
        .check(tonic_health::pb::HealthCheckRequest { service: "cogmap.v1.EnvService".into() })
        .await
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(status, ServingStatus::Serving as i32);

    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut responses =
        reflection.server_reflection_info(tokio_stream::iter(vec![request])).await.unwrap().into_inner();
    let response = responses.message().await.unwrap().unwrap();
    let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
        panic!("expected a service list, got {response:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.iter().any(|n| n == "cogmap.v1.EnvService"), "{names:?}");

    let info = server.client().await.info().await.unwrap();
    assert_eq!(info.num_classes as usize, num_classes());
    assert_eq!(info.class_names.len(), num_classes());
    assert_eq!(info.max_envs, 256);
    server.stop().await;
}
