//! `cogmap bench env --json` end to end on a small workload: the last line of stdout is the JSON
//! object the README documents, with every figure measured (positive) and the renderer's kernels.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

/// Runs `cogmap ARGS`, which must succeed, and returns its last stdout line and that line as JSON.
fn last_json_line(args: &[&str]) -> (String, serde_json::Value) {
    let out = Command::new(env!("CARGO_BIN_EXE_cogmap")).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8(out.stdout).unwrap();
    let last = stdout.lines().last().expect("a JSON line").to_string();
    let v = serde_json::from_str(&last).unwrap();
    (last, v)
}

#[test]
fn bench_env_prints_its_figures_as_the_last_json_line() {
    let (last, v) = last_json_line(&[
        "bench",
        "env",
        "--json",
        "--frames",
        "64",
        "--steps",
        "16",
        "--batches",
        "2",
        "--houses",
        "1",
    ]);
    for key in ["frames_per_sec_per_core", "steps_per_sec_per_core", "grpc_steps_per_sec", "ipc_steps_per_sec"] {
        let x = v[key].as_f64().unwrap_or_else(|| panic!("{key} missing in {last}"));
        assert!(x > 0.0, "{key} = {x}");
    }
    assert_eq!(v["resolution"], serde_json::json!([64, 64]));
    assert!(["scalar", "sse2", "avx2"].contains(&v["simd"].as_str().unwrap()), "{last}");
}

#[test]
fn bench_env_refuses_a_bad_count() {
    let out = Command::new(env!("CARGO_BIN_EXE_cogmap")).args(["bench", "env", "--frames", "many"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--frames"));
}

#[test]
fn bench_transport_measures_both_transports_against_a_child_learner() {
    let (last, v) = last_json_line(&[
        "bench",
        "transport",
        "--json",
        "--chunk-sizes",
        "65536",
        "--seconds",
        "0.2",
        "--rtt-samples",
        "10",
    ]);
    assert_eq!(v["chunk_sizes"], serde_json::json!([65536, 1 << 20]), "{last}");
    assert_eq!(v["between_processes"], serde_json::json!(true));
    for t in ["ipc", "grpc"] {
        let x = v[format!("{t}_mb_per_sec")].as_f64().unwrap_or_else(|| panic!("{t}_mb_per_sec missing in {last}"));
        assert!(x > 0.0, "{t}: {x}");
        assert_eq!(v[t].as_array().map(Vec::len), Some(2), "{last}");
    }
}
