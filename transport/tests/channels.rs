//! The chunk and weight channels through both transports, in one process (the learner side on
//! its own threads). Nothing here depends on timing: waits poll a condition up to a generous
//! deadline, and bounds are checked where no schedule could break them.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use cogmap_transport::grpc::{
    GrpcChunkSink, GrpcServerConfig, GrpcSinkConfig, GrpcWeightPublisher, GrpcWeightSource, serve_grpc,
};
use cogmap_transport::ipc::{
    ACK_MALFORMED, IpcChunkServer, IpcChunkSink, IpcServerConfig, IpcSinkConfig, IpcWeightConfig, IpcWeightPublisher,
    IpcWeightSource,
};
use cogmap_transport::{
    Bytes, ChunkQueue, ChunkSink, ChunkSource, Envelope, Reconnect, TransportError, WeightPublisher, WeightSource,
};

const DEADLINE: Duration = Duration::from_secs(30);

fn unique(name: &str) -> String {
    cogmap_shm::ipc::unique_name(&format!("cogmap-transport-test-{name}"))
}

fn wait_until(what: &str, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < DEADLINE, "timed out waiting until {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Seeded payloads of varied sizes (empty, odd, >4 MiB).
fn payloads() -> Vec<Vec<u8>> {
    let sizes = [0usize, 1, 7, 4096, 65_536, 1 << 20, (4 << 20) + 13, 300];
    sizes.iter().enumerate().map(|(k, &n)| cogmap_transport::bench::payload(n, 100 + k as u64).to_vec()).collect()
}

fn recv_n(queue: &ChunkQueue, n: usize) -> Vec<Envelope> {
    let start = Instant::now();
    let mut out = Vec::new();
    while out.len() < n {
        assert!(start.elapsed() < DEADLINE, "got {} of {n} chunks", out.len());
        if let Some(c) = queue.recv_timeout(Duration::from_millis(50)).unwrap() {
            out.push(c);
        }
    }
    out
}

fn fast_reconnect() -> Reconnect {
    Reconnect { min_delay: Duration::from_millis(5), max_delay: Duration::from_millis(50), give_up_after: DEADLINE }
}

fn ipc_sink(name: &str, actor: u64, window: usize) -> IpcChunkSink {
    let config =
        IpcSinkConfig { actor_id: actor, incarnation: 3, window, reconnect: fast_reconnect(), ..Default::default() };
    IpcChunkSink::new(name, config).unwrap()
}

/// A gRPC learner on its own runtime thread.
struct GrpcLearner {
    addr: String,
    weights: GrpcWeightPublisher,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<(), TransportError>>>,
}

impl GrpcLearner {
    fn start(queue: Arc<ChunkQueue>, config: GrpcServerConfig, bind: &str) -> GrpcLearner {
        let (addr_tx, addr_rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let weights = GrpcWeightPublisher::new(0);
        let feed = weights.feed();
        let bind = bind.to_string();
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
            rt.block_on(async move {
                let listener = tokio::net::TcpListener::bind(&bind).await.unwrap();
                addr_tx.send(listener.local_addr().unwrap().to_string()).unwrap();
                serve_grpc(listener, queue, feed, config, async move {
                    let _ = stop_rx.await;
                })
                .await
            })
        });
        let addr = addr_rx.recv().unwrap();
        GrpcLearner { addr, weights, stop: Some(stop_tx), thread: Some(thread) }
    }

    fn stop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            t.join().unwrap().unwrap();
        }
    }
}

impl Drop for GrpcLearner {
    fn drop(&mut self) {
        self.stop();
    }
}

fn grpc_sink(addr: &str, actor: u64, window: usize) -> GrpcChunkSink {
    let config =
        GrpcSinkConfig { actor_id: actor, incarnation: 3, window, reconnect: fast_reconnect(), ..Default::default() };
    GrpcChunkSink::new(addr, config).unwrap()
}

/// Sends `payloads` and returns what the learner received.
fn send_all(sink: &mut dyn ChunkSink, queue: &ChunkQueue, payloads: &[Vec<u8>]) -> Vec<Envelope> {
    std::thread::scope(|s| {
        let receiver = s.spawn(|| recv_n(queue, payloads.len()));
        for (k, p) in payloads.iter().enumerate() {
            assert_eq!(sink.send(10 + k as u64, p).unwrap(), k as u64);
        }
        sink.flush().unwrap();
        assert_eq!(sink.in_flight(), 0);
        receiver.join().unwrap()
    })
}

fn check_delivery(got: &[Envelope], payloads: &[Vec<u8>], actor: u64) {
    assert_eq!(got.len(), payloads.len());
    for (k, (c, p)) in got.iter().zip(payloads).enumerate() {
        assert_eq!(c.header.actor_id, actor);
        assert_eq!(c.header.incarnation, 3);
        assert_eq!(c.header.seq, k as u64, "in order");
        assert_eq!(c.header.weight_version, 10 + k as u64);
        assert_eq!(c.header.byte_len, p.len() as u64);
        assert!(c.payload[..] == p[..], "chunk {k} differs");
    }
}

#[test]
fn ipc_round_trip_and_identical_to_grpc() {
    let payloads = payloads();
    let name = unique("round-trip");
    let queue = ChunkQueue::new(4);
    let _server = IpcChunkServer::start(&name, queue.clone(), IpcServerConfig::default()).unwrap();
    let mut sink = ipc_sink(&name, 5, 3);
    let ipc = send_all(&mut sink, &queue, &payloads);
    check_delivery(&ipc, &payloads, 5);
    wait_until("the actor is counted", || queue.connected_actors() == 1);

    let gqueue = ChunkQueue::new(4);
    let learner = GrpcLearner::start(gqueue.clone(), GrpcServerConfig::default(), "127.0.0.1:0");
    let mut gsink = grpc_sink(&learner.addr, 5, 3);
    let grpc = send_all(&mut gsink, &gqueue, &payloads);
    check_delivery(&grpc, &payloads, 5);
    assert_eq!(gqueue.connected_actors(), 1);
    // byte-identical, header and payload, in the same order
    assert_eq!(ipc, grpc);

    // send_bytes takes the same path
    let seq = gsink.send_bytes(1, Bytes::from_static(b"abc")).unwrap();
    gsink.flush().unwrap();
    let c = recv_n(&gqueue, 1).remove(0);
    assert_eq!((c.header.seq, &c.payload[..]), (seq, &b"abc"[..]));
}

#[test]
fn many_actors_into_one_queue() {
    let name = unique("many");
    let queue = ChunkQueue::new(3);
    let _server = IpcChunkServer::start(&name, queue.clone(), IpcServerConfig::default()).unwrap();
    let learner = GrpcLearner::start(queue.clone(), GrpcServerConfig::default(), "127.0.0.1:0");
    let per_actor = 40u64;
    std::thread::scope(|s| {
        for actor in 0..3u64 {
            let name = name.clone();
            s.spawn(move || {
                let mut sink = ipc_sink(&name, actor, 2);
                for k in 0..per_actor {
                    sink.send(k, &cogmap_transport::bench::payload(1000 + k as usize, actor * 1000 + k)).unwrap();
                }
                sink.flush().unwrap();
            });
        }
        let addr = learner.addr.clone();
        s.spawn(move || {
            let mut sink = grpc_sink(&addr, 3, 2);
            for k in 0..per_actor {
                sink.send(k, &cogmap_transport::bench::payload(1000 + k as usize, 3000 + k)).unwrap();
            }
            sink.flush().unwrap();
        });
        let got = recv_n(&queue, 4 * per_actor as usize);
        let mut next = [0u64; 4];
        for c in got {
            let a = c.header.actor_id as usize;
            assert_eq!(c.header.seq, next[a], "actor {a} in order");
            let k = next[a];
            assert!(c.payload == cogmap_transport::bench::payload(1000 + k as usize, a as u64 * 1000 + k));
            next[a] += 1;
        }
        assert_eq!(next, [per_actor; 4]);
    });
}

/// A learner that does not take chunks stops the actor after at most queue + window (+1 held by
/// the intake) chunks; once it takes them, everything arrives.
fn backpressure(sink: impl ChunkSink + Send + 'static, queue: Arc<ChunkQueue>, window: usize) {
    let total = 30u64;
    let returned = Arc::new(AtomicU64::new(0));
    let r = returned.clone();
    let mut sink = sink;
    let sender = std::thread::spawn(move || {
        for k in 0..total {
            sink.send(0, &cogmap_transport::bench::payload(50_000, k)).unwrap();
            r.store(k + 1, Ordering::SeqCst);
        }
        sink.flush().unwrap();
    });
    wait_until("the queue is full", || queue.queue_depth() == queue.queue_capacity());
    let bound = (queue.queue_capacity() + window + 1) as u64;
    std::thread::sleep(Duration::from_millis(200));
    assert!(
        returned.load(Ordering::SeqCst) <= bound,
        "sent {} past a bound of {bound}",
        returned.load(Ordering::SeqCst)
    );
    assert!(returned.load(Ordering::SeqCst) < total, "the sender was not held back");
    assert_eq!(queue.queue_depth(), queue.queue_capacity());
    let got = recv_n(&queue, total as usize);
    sender.join().unwrap();
    for (k, c) in got.iter().enumerate() {
        assert_eq!(c.header.seq, k as u64);
        assert!(c.payload == cogmap_transport::bench::payload(50_000, k as u64));
    }
}

#[test]
fn ipc_backpressure_holds_the_actor_and_loses_nothing() {
    let name = unique("backpressure");
    let queue = ChunkQueue::new(2);
    let _server = IpcChunkServer::start(&name, queue.clone(), IpcServerConfig::default()).unwrap();
    backpressure(ipc_sink(&name, 1, 2), queue, 2);
}

#[test]
fn grpc_backpressure_holds_the_actor_and_loses_nothing() {
    let queue = ChunkQueue::new(2);
    let learner = GrpcLearner::start(queue.clone(), GrpcServerConfig::default(), "127.0.0.1:0");
    backpressure(grpc_sink(&learner.addr, 1, 2), queue, 2);
}

#[test]
fn ipc_actor_reconnects_when_the_learner_comes_back() {
    let name = unique("restart");
    let queue = ChunkQueue::new(4);
    let server = IpcChunkServer::start(&name, queue.clone(), IpcServerConfig::default()).unwrap();
    let mut sink = ipc_sink(&name, 1, 2);
    sink.send(0, b"first").unwrap();
    sink.flush().unwrap();
    assert_eq!(&recv_n(&queue, 1)[0].payload[..], b"first");
    server.stop().unwrap();
    // the learner is gone: the next chunk is reported lost, never half-delivered
    match sink.send(0, b"lost") {
        Err(TransportError::Disconnected { lost, .. }) => assert!(lost >= 1),
        other => panic!("expected a disconnect, got {other:?}"),
    }
    assert!(!sink.is_connected());
    // a new learner on the same name: the actor's next send finds it by itself
    let queue2 = ChunkQueue::new(4);
    let name2 = name.clone();
    let q2 = queue2.clone();
    let restarter = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(100));
        IpcChunkServer::start(&name2, q2, IpcServerConfig::default()).unwrap()
    });
    let seq = sink.send(0, b"after").unwrap();
    sink.flush().unwrap();
    let c = recv_n(&queue2, 1).remove(0);
    assert_eq!((&c.payload[..], c.header.seq), (&b"after"[..], seq));
    drop(restarter.join().unwrap());
    assert!(queue.try_recv().is_none());
}

#[test]
fn grpc_actor_reconnects_when_the_learner_comes_back() {
    let queue = ChunkQueue::new(4);
    let mut learner = GrpcLearner::start(queue.clone(), GrpcServerConfig::default(), "127.0.0.1:0");
    let addr = learner.addr.clone();
    let mut sink = grpc_sink(&addr, 1, 2);
    sink.send(0, b"first").unwrap();
    sink.flush().unwrap();
    assert_eq!(&recv_n(&queue, 1)[0].payload[..], b"first");
    learner.stop();
    // the first send may still go into the stream; its flush sees the learner gone
    match sink.send(0, b"maybe lost").and_then(|_| sink.flush()) {
        Ok(()) => panic!("acknowledged by a stopped learner"),
        Err(TransportError::Disconnected { .. }) => {}
        Err(e) => panic!("expected a disconnect, got {e}"),
    }
    let queue2 = ChunkQueue::new(4);
    let q2 = queue2.clone();
    let a2 = addr.clone();
    let restarter = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(100));
        GrpcLearner::start(q2, GrpcServerConfig::default(), &a2)
    });
    let seq = sink.send(0, b"after").unwrap();
    sink.flush().unwrap();
    let c = recv_n(&queue2, 1).remove(0);
    assert_eq!((&c.payload[..], c.header.seq), (&b"after"[..], seq));
    drop(restarter.join().unwrap());
}

#[test]
fn oversized_and_malformed_chunks_are_refused() {
    // actor-side limit: refused before anything is sent
    let name = unique("limits");
    let queue = ChunkQueue::new(4);
    let config = IpcServerConfig { max_chunk_bytes: 1000, ..Default::default() };
    let _server = IpcChunkServer::start(&name, queue.clone(), config).unwrap();
    let mut small = IpcChunkSink::new(&name, IpcSinkConfig { max_chunk_bytes: 10, ..Default::default() }).unwrap();
    assert!(matches!(small.send(0, &[0; 11]), Err(TransportError::TooLarge { len: 11, max: 10 })));
    // learner-side limit: the learner refuses it, and goes on with the next chunk
    let mut sink = ipc_sink(&name, 1, 2);
    sink.send(0, &[1; 2000]).unwrap();
    match sink.flush() {
        Err(TransportError::Refused { seq: 0, reason }) => assert!(reason.contains("limit"), "{reason}"),
        other => panic!("expected a refusal, got {other:?}"),
    }
    sink.send(0, &[2; 1000]).unwrap();
    sink.flush().unwrap();
    let c = recv_n(&queue, 1).remove(0);
    assert_eq!((c.header.seq, c.payload.len()), (1, 1000));

    // a malformed request straight through iceoryx2 gets the malformed code
    {
        use iceoryx2::prelude::*;
        let node = NodeBuilder::new().create::<ipc_threadsafe::Service>().unwrap();
        let service_name = ServiceName::new(&format!("{name}/chunks")).unwrap();
        let rr = node.service_builder(&service_name).request_response::<[u8], u64>().open().unwrap();
        let client = rr.client_builder().initial_max_slice_len(64).create().unwrap();
        let request = client.loan_slice_uninit(20).unwrap().write_from_slice(&[7u8; 20]);
        let pending = request.send().unwrap();
        let start = Instant::now();
        let code = loop {
            if let Some(r) = pending.receive().unwrap() {
                break *r.payload();
            }
            assert!(start.elapsed() < DEADLINE);
            std::thread::sleep(Duration::from_millis(2));
        };
        assert_eq!(code, ACK_MALFORMED);
    }
    assert!(queue.try_recv().is_none());

    // gRPC: oversized and malformed messages end the stream with clear codes
    let gqueue = ChunkQueue::new(4);
    let config = GrpcServerConfig { max_chunk_bytes: 1000, ..Default::default() };
    let learner = GrpcLearner::start(gqueue.clone(), config, "127.0.0.1:0");
    let mut gsink = grpc_sink(&learner.addr, 1, 2);
    // the sink learns the learner's limit from Info
    assert!(matches!(gsink.send(0, &[0; 1001]), Err(TransportError::TooLarge { len: 1001, max: 1000 })));
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let addr = format!("http://{}", learner.addr);
    let status_of = |msg: cogmap_proto::v1::ChunkMessage| {
        rt.block_on(async {
            let mut client =
                cogmap_proto::v1::learner_service_client::LearnerServiceClient::connect(addr.clone()).await.unwrap();
            let mut acks = client.push_chunks(tokio_stream::iter(vec![msg])).await.unwrap().into_inner();
            acks.message().await.unwrap_err()
        })
    };
    let base = cogmap_proto::v1::ChunkMessage {
        actor_id: 1,
        incarnation: 0,
        seq: 0,
        weight_version: 0,
        byte_len: 5,
        payload: Bytes::from_static(b"hello"),
    };
    let s = status_of(cogmap_proto::v1::ChunkMessage { byte_len: 6, ..base.clone() });
    assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s}");
    let s = status_of(cogmap_proto::v1::ChunkMessage { byte_len: 1001, payload: Bytes::from(vec![0; 1001]), ..base });
    assert_eq!(s.code(), tonic::Code::OutOfRange, "{s}");
    assert!(gqueue.try_recv().is_none());
}

#[test]
fn ipc_weights_are_newest_wins_and_never_go_back() {
    let name = unique("weights");
    let mut publisher = IpcWeightPublisher::create(&name, 0, IpcWeightConfig::default()).unwrap();
    let big = cogmap_transport::bench::payload(9 << 20, 1).to_vec();
    publisher.publish(1, b"one").unwrap();
    publisher.publish(2, &big).unwrap();
    assert!(matches!(publisher.publish(2, b"again"), Err(TransportError::StaleVersion { version: 2, current: 2 })));
    // a late subscriber gets the current weights (history), not the older ones
    let mut source = IpcWeightSource::new(&name, 0, fast_reconnect()).unwrap();
    let mut got = None;
    wait_until("the current weights arrive", || {
        got = source.latest().unwrap();
        got.is_some()
    });
    let w = got.unwrap();
    assert_eq!(w.version, 2);
    assert!(w.data[..] == big[..]);
    assert_eq!(source.version(), 2);
    assert!(source.latest().unwrap().is_none(), "nothing new");
    publisher.publish(3, b"three").unwrap();
    publisher.publish(4, b"four").unwrap();
    let mut got = None;
    wait_until("version 4 arrives", || {
        got = source.latest().unwrap();
        got.is_some()
    });
    assert_eq!(got.unwrap(), cogmap_transport::Weights { version: 4, data: Bytes::from_static(b"four") });
    // a source that already holds a newer version ignores older ones
    let mut ahead = IpcWeightSource::new(&name, 10, fast_reconnect()).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    assert!(ahead.latest().unwrap().is_none());
    assert_eq!(ahead.version(), 10);
}

#[test]
fn ipc_weight_source_may_start_before_the_learner() {
    let name = unique("weights-late");
    let mut source = IpcWeightSource::new(&name, 0, fast_reconnect()).unwrap();
    assert!(source.latest().unwrap().is_none());
    assert!(!source.is_connected());
    let mut publisher = IpcWeightPublisher::create(&name, 0, IpcWeightConfig::default()).unwrap();
    publisher.publish(7, b"seven").unwrap();
    let mut got = None;
    wait_until("the weights arrive", || {
        got = source.latest().unwrap();
        got.is_some()
    });
    assert_eq!(got.unwrap().version, 7);
}

#[test]
fn grpc_weights_are_newest_wins_and_larger_than_4_mib() {
    let mut learner = GrpcLearner::start(ChunkQueue::new(1), GrpcServerConfig::default(), "127.0.0.1:0");
    let big = cogmap_transport::bench::payload(9 << 20, 2).to_vec();
    let mut source = GrpcWeightSource::new(&learner.addr, 1, 0, fast_reconnect(), 64 << 20).unwrap();
    wait_until("the weights stream is open", || source.is_connected());
    assert!(source.latest().unwrap().is_none());
    learner.weights.publish(1, b"one").unwrap();
    learner.weights.publish(2, &big).unwrap();
    assert!(matches!(learner.weights.publish(1, b"x"), Err(TransportError::StaleVersion { .. })));
    let mut got = None;
    wait_until("version 2 arrives", || {
        got = source.latest().unwrap();
        got.as_ref().is_some_and(|w| w.version == 2)
    });
    assert!(got.unwrap().data[..] == big[..]);
    assert!(source.latest().unwrap().is_none());
    assert_eq!(source.version(), 2);
    // a source that joins late gets the current weights at once
    let mut late = GrpcWeightSource::new(&learner.addr, 2, 0, fast_reconnect(), 64 << 20).unwrap();
    let mut got = None;
    wait_until("the late source gets version 2", || {
        got = late.latest().unwrap();
        got.is_some()
    });
    assert_eq!(got.unwrap().version, 2);
    learner.stop();
}
