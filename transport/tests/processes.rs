//! Actors and learners in separate processes, killed with SIGKILL mid-stream. The child processes
//! are this test binary run again with `COGMAP_TRANSPORT_CHILD` set (see `child_entry`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use cogmap_transport::bench::payload;
use cogmap_transport::ipc::{IpcChunkServer, IpcChunkSink, IpcServerConfig, IpcSinkConfig};
use cogmap_transport::{ChunkQueue, ChunkSink, ChunkSource, Reconnect, TransportError};

const DEADLINE: Duration = Duration::from_secs(30);
const CHILD_VAR: &str = "COGMAP_TRANSPORT_CHILD";

fn unique(name: &str) -> String {
    cogmap_shm::ipc::unique_name(&format!("cogmap-transport-ptest-{name}"))
}

fn chunk_payload(actor: u64, seq: u64) -> Vec<u8> {
    payload(20_000 + (seq as usize % 7) * 3, actor * 1_000_000 + seq).to_vec()
}

fn reconnect() -> Reconnect {
    Reconnect { min_delay: Duration::from_millis(5), max_delay: Duration::from_millis(50), give_up_after: DEADLINE }
}

/// The child roles. `actor:NAME:ID` sends chunks to NAME forever; `learner:NAME` serves NAME and
/// prints `GOT <actor> <seq> <ok>` per chunk (ok: the payload is the expected one).
#[test]
fn child_entry() {
    let Ok(role) = std::env::var(CHILD_VAR) else { return };
    let parts: Vec<&str> = role.split(':').collect();
    match parts.as_slice() {
        ["actor", name, id] => {
            let actor: u64 = id.parse().unwrap();
            let config = IpcSinkConfig { actor_id: actor, window: 2, reconnect: reconnect(), ..Default::default() };
            let mut sink = IpcChunkSink::new(name, config).unwrap();
            for seq in 0.. {
                sink.send(0, &chunk_payload(actor, seq)).unwrap();
            }
        }
        ["learner", name] => {
            let queue = ChunkQueue::new(2);
            let _server = IpcChunkServer::start(name, queue.clone(), IpcServerConfig::default()).unwrap();
            println!("READY");
            loop {
                if let Some(c) = queue.recv_timeout(Duration::from_secs(1)).unwrap() {
                    let ok = c.payload[..] == chunk_payload(c.header.actor_id, c.header.seq)[..];
                    println!("GOT {} {} {}", c.header.actor_id, c.header.seq, ok);
                }
            }
        }
        other => panic!("unknown child role {other:?}"),
    }
}

fn spawn_child(role: &str) -> Child {
    Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "child_entry", "--nocapture", "--test-threads", "1"])
        .env(CHILD_VAR, role)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap()
}

fn wait_until(what: &str, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < DEADLINE, "timed out waiting until {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn a_killed_actor_loses_at_most_its_in_flight_chunks_and_the_learner_goes_on() {
    let name = unique("kill-actor");
    let queue = ChunkQueue::new(4);
    let _server = IpcChunkServer::start(&name, queue.clone(), IpcServerConfig::default()).unwrap();
    let mut child = spawn_child(&format!("actor:{name}:9"));
    let mut next = 0u64;
    let take = |queue: &ChunkQueue, next: &mut u64| {
        let c = queue.recv_timeout(Duration::from_millis(50)).unwrap();
        if let Some(c) = &c
            && c.header.actor_id == 9
        {
            {
                assert_eq!(c.header.seq, *next, "actor 9 in order, none missing");
                assert!(c.payload[..] == chunk_payload(9, c.header.seq)[..], "chunk {} intact", c.header.seq);
                *next += 1;
            }
        }
        c
    };
    let start = Instant::now();
    while next < 30 {
        assert!(start.elapsed() < DEADLINE, "the child actor sent {next} chunks");
        take(&queue, &mut next);
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    // what the dead actor had delivered is still whole; a second actor goes on as before
    let mut sink = IpcChunkSink::new(
        &name,
        IpcSinkConfig { actor_id: 2, window: 2, reconnect: reconnect(), ..Default::default() },
    )
    .unwrap();
    let mut from_two = 0;
    std::thread::scope(|s| {
        s.spawn(|| {
            for seq in 0..10 {
                sink.send(0, &chunk_payload(2, seq)).unwrap();
            }
            sink.flush().unwrap();
        });
        let start = Instant::now();
        while from_two < 10 {
            assert!(start.elapsed() < DEADLINE);
            if let Some(c) = take(&queue, &mut next)
                && c.header.actor_id == 2
            {
                assert_eq!(c.header.seq, from_two);
                assert!(c.payload[..] == chunk_payload(2, c.header.seq)[..]);
                from_two += 1;
            }
        }
    });
    // the dead actor's port is cleaned up: only the live one is counted
    wait_until("the dead actor is no longer counted", || queue.connected_actors() == 1);
    drop(sink);
    wait_until("no actor is counted", || queue.connected_actors() == 0);
}

struct LearnerChild {
    child: Child,
    lines: std::io::Lines<BufReader<std::process::ChildStdout>>,
}

impl LearnerChild {
    fn start(name: &str) -> LearnerChild {
        let mut child = spawn_child(&format!("learner:{name}"));
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        loop {
            let line = lines.next().expect("the learner child exited").unwrap();
            // libtest prints "test child_entry ... " before the test's own output
            if line.ends_with("READY") {
                break;
            }
        }
        LearnerChild { child, lines }
    }

    /// The next chunk the child reports: (actor, seq, intact).
    fn next_chunk(&mut self) -> (u64, u64, bool) {
        loop {
            let line = self.lines.next().expect("the learner child exited").unwrap();
            if let Some(rest) = line.strip_prefix("GOT ") {
                let f: Vec<&str> = rest.split(' ').collect();
                return (f[0].parse().unwrap(), f[1].parse().unwrap(), f[2] == "true");
            }
        }
    }
}

#[test]
fn an_actor_reconnects_by_itself_after_its_learner_was_killed_and_restarted() {
    let name = unique("kill-learner");
    let mut learner = LearnerChild::start(&name);
    let mut sink = IpcChunkSink::new(
        &name,
        IpcSinkConfig { actor_id: 4, window: 2, reconnect: reconnect(), ..Default::default() },
    )
    .unwrap();
    for seq in 0..5 {
        assert_eq!(sink.send(0, &chunk_payload(4, seq)).unwrap(), seq);
    }
    sink.flush().unwrap();
    for seq in 0..5 {
        assert_eq!(learner.next_chunk(), (4, seq, true));
    }
    learner.child.kill().unwrap(); // SIGKILL: its ports stay behind until dead-node cleanup
    learner.child.wait().unwrap();
    // the actor notices (dead-node cleanup) and reports what may be lost, never blocks forever
    match sink.send(0, &chunk_payload(4, 5)).and_then(|_| sink.flush()) {
        Ok(()) => panic!("chunk 5 acknowledged by a killed learner"),
        Err(TransportError::Disconnected { lost, .. }) => assert!(lost >= 1),
        Err(e) => panic!("expected a disconnect, got {e}"),
    }
    // a new learner process: the next send reconnects by itself and is delivered
    let mut learner = LearnerChild::start(&name);
    let seq = sink.send(0, &chunk_payload(4, sink.next_seq())).unwrap();
    sink.flush().unwrap();
    assert_eq!(learner.next_chunk(), (4, seq, true));
    learner.child.kill().unwrap();
    learner.child.wait().unwrap();
}
