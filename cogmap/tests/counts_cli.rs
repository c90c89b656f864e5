//! Counts that make no sense at zero (no environments, no actors, no steps, an empty benchmark
//! workload) are refused by the argument parser with the option's name, before any process or
//! server starts and before a benchmark prints a figure of 0 (or -1) as if it had measured it.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn zero_counts_are_refused_before_anything_starts() {
    let out = tempfile::tempdir().unwrap();
    let out = out.path().join("run").display().to_string();
    let cases: Vec<Vec<&str>> = vec![
        vec!["env-server", "--grpc", "127.0.0.1:0", "--max-envs", "0"],
        vec!["env-server", "--grpc", "127.0.0.1:0", "--max-batch", "0"],
        vec!["env-server", "--grpc", "127.0.0.1:0", "--lease-secs", "0"],
        vec!["env-server", "--grpc", "127.0.0.1:0", "--max-request-bytes", "0"],
        vec!["env-server", "--grpc", "127.0.0.1:0", "--max-ipc-clients", "0"],
        vec!["env-client", "--addr", "http://127.0.0.1:1", "--envs", "0"],
        vec!["env-client", "--addr", "http://127.0.0.1:1", "--steps", "0"],
        vec!["train", "--preset", "tiny", "--out", &out, "--actors", "0"],
        vec!["bench", "env", "--frames", "0"],
        vec!["bench", "env", "--steps", "0"],
        vec!["bench", "env", "--batches", "0"],
        vec!["bench", "env", "--houses", "0"],
        vec!["bench", "models", "--threads", "0"],
        vec!["bench", "transport", "--seconds", "0"],
        vec!["bench", "transport", "--chunk-sizes", "65536,0"],
        vec!["bench", "transport", "--rtt-samples", "0"],
        vec!["bench", "train", "--seconds", "0"],
    ];
    for args in cases {
        let mut child = Command::new(env!("CARGO_BIN_EXE_cogmap"))
            .args(&args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // a command that accepted the count would go on serving or training: stop it and fail
        let start = Instant::now();
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break Some(s);
            }
            if start.elapsed() > Duration::from_secs(60) {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let err = std::io::read_to_string(child.stderr.take().unwrap()).unwrap();
        let printed = std::io::read_to_string(child.stdout.take().unwrap()).unwrap();
        let status = status.unwrap_or_else(|| panic!("{args:?} was accepted and kept running"));
        assert!(!status.success(), "{args:?} succeeded: {err}");
        let option = args[args.len() - 2];
        assert!(err.contains("invalid value") && err.contains(option), "{args:?}: unclear error: {err}");
        assert!(printed.is_empty(), "{args:?} printed figures: {printed}");
    }
    assert!(!std::path::Path::new(&out).exists(), "a refused train must write nothing");
}
