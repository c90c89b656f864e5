//! cogmap's roles as separate processes of the `cogmap` executable: `cogmap learner` and `cogmap
//! actor` over iceoryx2 (an actor killed with SIGKILL mid-stream costs only its in-flight chunks
//! and training goes on; a learner restarted with `--resume` continues from its checkpoint's
//! counters and the surviving actor reconnects by itself), `cogmap train` end to end through its
//! env-server, its config round trip, its stop on SIGTERM, and the thesis study at test size.
//! Budgets are update counts, not times.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const DEADLINE: Duration = Duration::from_secs(120);

fn cogmap() -> Command {
    Command::new(cogmap_tests::cogmap_exe())
}

fn learner(name: &str, out: &Path, max_updates: u64, resume: bool) -> Child {
    let mut c = cogmap();
    c.args(["learner", "--ipc", name, "--preset", "tiny", "--metrics-secs", "0.2", "--max-updates"])
        .arg(max_updates.to_string())
        .arg("--out")
        .arg(out);
    if resume {
        c.arg("--resume");
    }
    c.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::null()).spawn().unwrap()
}

fn actor(name: &str, id: u64) -> Child {
    cogmap()
        .args(["actor", "--ipc", name, "--preset", "tiny", "--envs", "2", "--exit-on-stdin-eof", "--id"])
        .arg(id.to_string())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// Waits for `child` to exit (killing it at the deadline) and returns its last stdout line as JSON.
fn finish(child: Child) -> serde_json::Value {
    finish_within(child, DEADLINE)
}

/// [`finish`] with its own deadline.
fn finish_within(child: Child, deadline: Duration) -> serde_json::Value {
    let out = wait_output(child, deadline);
    assert!(out.status.success(), "{:?}", out.status);
    let text = String::from_utf8(out.stdout).unwrap();
    serde_json::from_str(text.lines().last().expect("a JSON line")).unwrap()
}

/// Waits for `child` to exit (killing it and failing at the deadline) and returns its output.
fn wait_output(mut child: Child, deadline: Duration) -> std::process::Output {
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > deadline {
            child.kill().unwrap();
            panic!("a process did not finish in time");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

/// `cogmap train --preset tiny --seconds 600` into `out`, with `extra` arguments.
fn train_tiny(out: &Path, extra: &[&str]) -> Child {
    cogmap()
        .args(["train", "--preset", "tiny", "--seconds", "600", "--out"])
        .arg(out)
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn updates_so_far(out: &Path) -> u64 {
    let Ok(text) = std::fs::read_to_string(out.join("metrics.jsonl")) else { return 0 };
    text.lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["updates"].as_u64())
        .max()
        .unwrap_or(0)
}

#[test]
fn killed_actor_and_resumed_learner() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let name = format!("cogmap-train-cli-{}", std::process::id());
    let l1 = learner(&name, &out, 400, false);
    let mut a0 = actor(&name, 0);
    let mut a1 = actor(&name, 1);
    let start = Instant::now();
    while updates_so_far(&out) < 20 {
        assert!(start.elapsed() < DEADLINE, "no updates");
        std::thread::sleep(Duration::from_millis(20));
    }
    a1.kill().unwrap(); // SIGKILL mid-stream
    a1.wait().unwrap();
    let r1 = finish(l1);
    assert!(r1["updates"].as_u64().unwrap() >= 400, "training went on without actor 1: {r1}");
    assert_eq!((r1["refused_invalid"].as_u64(), r1["undecodable"].as_u64()), (Some(0), Some(0)), "{r1}");

    // Only actor 0 is left; the resumed learner reaches its budget only if it reconnects.
    let l2 = learner(&name, &out, 800, true);
    let r2 = finish(l2);
    assert!(r2["updates"].as_u64().unwrap() >= 800, "{r2}");
    assert!(r2["frames"].as_u64().unwrap() > r1["frames"].as_u64().unwrap(), "counters carried over: {r1} {r2}");
    assert_eq!(r2["duplicates"].as_u64(), Some(0), "{r2}");
    drop(a0.stdin.take());
    let s0 = finish(a0);
    assert!(
        s0["weight_version"].as_u64().unwrap() > r1["version"].as_u64().unwrap(),
        "follows the resumed learner: {s0}"
    );
    assert!(s0["chunks_lost"].as_u64().unwrap() < s0["chunks_sent"].as_u64().unwrap() / 10, "{s0}");
}

/// `cogmap train` with its own env-server child: the actor's environments live on the server,
/// training reaches its update budget, the summary is written and the env-server is gone after.
#[test]
fn train_through_env_server() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let train = train_tiny(&out, &["--max-updates", "30"]);
    let env_service = format!("cogmap-train-{}-env", train.id());
    let summary = finish(train);
    assert_eq!(summary["envs"], "env-server", "{summary}");
    assert!(summary["total_updates"].as_u64().unwrap() >= 30, "{summary}");
    assert!(summary["total_frames"].as_u64().unwrap() > 0, "{summary}");
    assert!(out.join("summary.json").is_file());
    let protocols: Vec<&str> =
        summary["evaluations"].as_array().unwrap().iter().map(|g| g["protocol"].as_str().unwrap()).collect();
    assert_eq!(protocols, ["hard", "thesis_calibrated"], "{summary}");
    let tables = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(tables.contains("## new_houses — hard protocol") && tables.contains("| random |"), "{tables}");

    // The run wrote its resolved config first; training again from it writes the same bytes, and
    // the learner (which reads it) agrees.
    let config = std::fs::read(out.join("config.toml")).unwrap();
    let text = String::from_utf8(config.clone()).unwrap();
    assert!(text.contains("name = \"tiny\"") && text.contains("[learner.a3c]"), "{text}");
    let again = dir.path().join("again");
    let config_path = out.join("config.toml").display().to_string();
    let repeat = cogmap()
        .args(["train", "--config", &config_path, "--max-updates", "2", "--local-envs", "--out"])
        .arg(&again)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let repeated = finish(repeat);
    assert_eq!(repeated["preset"], "tiny", "{repeated}");
    assert_eq!(std::fs::read(again.join("config.toml")).unwrap(), config, "config.toml is not byte-identical");

    let probe = cogmap()
        .args(["env-client", "--ipc", &env_service, "--steps", "1", "--envs", "1"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(!probe.success(), "the env-server {env_service} still answers after cogmap train ended");
}

/// SIGTERM to `cogmap train` alone (as `kill PID` or `docker stop` send it, not to the process
/// group as Ctrl-C does) stops the whole run: the learner writes its final checkpoint and every
/// child is gone, with no evaluation and no summary.
#[cfg(unix)]
#[test]
fn sigterm_to_train_alone_stops_the_learner_with_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let train = train_tiny(&out, &[]);
    let start = Instant::now();
    while updates_so_far(&out) < 5 {
        assert!(start.elapsed() < DEADLINE, "no training within the deadline");
        std::thread::sleep(Duration::from_millis(100));
    }
    let term = Command::new("kill").args(["-TERM", &train.id().to_string()]).status().unwrap();
    assert!(term.success());
    let output = wait_output(train, DEADLINE);
    assert!(output.status.success(), "{:?}", output.status);
    assert!(output.stdout.is_empty(), "an interrupted run prints no summary");
    assert!(!out.join("summary.json").exists());
    let checkpoints: Vec<_> = std::fs::read_dir(out.join("checkpoints")).unwrap().collect();
    assert!(!checkpoints.is_empty(), "the learner wrote no checkpoint");
    // the learner (and every other child) is gone: nothing writes metrics any more
    let before = std::fs::metadata(out.join("metrics.jsonl")).unwrap().len();
    std::thread::sleep(Duration::from_millis(1500));
    assert_eq!(std::fs::metadata(out.join("metrics.jsonl")).unwrap().len(), before, "the learner still runs");
}

/// `cogmap train --preset thesis-tiny`: the study's four runs (settings 1 and 2, on ground truth
/// and on the predicted representations of two tiny frozen networks), through the env-server,
/// each evaluated on its two groups; the study's summary and tables are written.
#[test]
fn thesis_tiny_study_runs_every_setting_and_representation() {
    use cogmap_models::nets::{Mapper, MapperConfig, Model, Segmenter, SegmenterConfig};
    let dir = tempfile::tempdir().unwrap();
    let (mapper, segmenter) = (dir.path().join("mapper.safetensors"), dir.path().join("segmenter.safetensors"));
    let device = candle_core::Device::Cpu;
    let mapper_cfg = MapperConfig { image_size: 32, encoder_channels: vec![8, 8, 8], ..MapperConfig::tiny() };
    Model::<Mapper>::new(&mapper_cfg, 1, &device).unwrap().save(&mapper).unwrap();
    let classes = cogmap_sim::category::num_classes();
    Model::<Segmenter>::new(&SegmenterConfig::tiny(classes), 2, &device).unwrap().save(&segmenter).unwrap();
    let out = dir.path().join("study");
    let study = || {
        cogmap()
            .args(["train", "--preset", "thesis-tiny", "--max-updates", "4", "--seconds", "600", "--mapper"])
            .arg(&mapper)
            .arg("--segmenter")
            .arg(&segmenter)
            .arg("--out")
            .arg(&out)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap()
    };
    let summary = finish_within(study(), Duration::from_secs(600));
    let runs = summary["runs"].as_array().unwrap();
    let names: Vec<&str> = runs.iter().map(|r| r["name"].as_str().unwrap()).collect();
    assert_eq!(
        names,
        ["thesis-tiny-s1-gt", "thesis-tiny-s1-predicted", "thesis-tiny-s2-gt", "thesis-tiny-s2-predicted"]
    );
    for r in runs {
        let s = &r["summary"];
        let want = if r["representation"] == "predicted" { "predicted" } else { "ground_truth" };
        assert_eq!(s["representation"], want, "{r}");
        assert!(s["total_updates"].as_u64().unwrap() >= 4, "{r}");
        let groups: Vec<(&str, &str)> = s["evaluations"]
            .as_array()
            .unwrap()
            .iter()
            .map(|g| (g["protocol"].as_str().unwrap(), g["name"].as_str().unwrap()))
            .collect();
        let names: &[&str] =
            if r["setting"] == 1 { &["new_targets", "trained_targets"] } else { &["new_scenes", "trained_scenes"] };
        let want: Vec<(&str, &str)> =
            ["hard", "thesis_calibrated"].iter().flat_map(|p| names.iter().map(move |n| (*p, *n))).collect();
        assert_eq!(groups, want, "{r}");
        for g in s["evaluations"].as_array().unwrap() {
            for policy in ["trained", "trained_sampled", "random"] {
                assert_eq!(g[policy]["success_within_ms"].as_array().unwrap().len(), 5, "{g}");
                assert!(g[policy]["episodes"].as_u64().unwrap() > 0, "{g}");
            }
        }
        assert!(out.join(r["name"].as_str().unwrap()).join("summary.json").is_file());
    }
    // setting 1 trains on some targets of its house and tests the others
    let s1 = &runs[0]["summary"]["evaluations"];
    let (new, trained) = (&s1[0]["targets"]["except"], &s1[1]["targets"]["only"]);
    assert_eq!(new, trained, "{s1}");
    assert_eq!(trained.as_array().unwrap().len(), 6, "{s1}");
    let tables = std::fs::read_to_string(out.join("tables.md")).unwrap();
    for protocol in ["thesis_calibrated", "hard"] {
        for setting in [1, 2] {
            assert!(tables.contains(&format!("## Setting {setting}, {protocol} protocol")), "{tables}");
        }
    }
    let calibrated = tables.find("thesis_calibrated protocol").unwrap();
    assert!(calibrated < tables.find("hard protocol").unwrap(), "the calibrated protocol comes first: {tables}");
    assert_eq!(tables.matches("| thesis f) ours, ground truth |").count(), 2, "the thesis's rows, once a setting");
    let run_tables = std::fs::read_to_string(out.join("thesis-tiny-s2-gt").join("tables.md")).unwrap();
    assert!(run_tables.contains("## new_scenes — thesis_calibrated protocol"), "{run_tables}");
    assert!(tables.contains("ours, predicted, greedy") && tables.contains("new_scenes 5 x ms"), "{tables}");
    assert!(tables.contains("| thesis f) ours, ground truth | 28.0 | 40.1 |"), "{tables}");

    // a second start keeps the finished runs instead of training again
    let second = finish_within(study(), Duration::from_secs(120));
    assert_eq!(second["runs"], summary["runs"]);
}

/// Bad run configs are refused with the key's name before anything is written.
#[test]
fn bad_configs_are_refused_by_key_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&[&str], &str); 4] = [
        (&["--set", "learner.a3c.gammma=0.9"], "gammma"),
        (&["--set", "episode.max_steps=\"long\""], "episode.max_steps"),
        (&["--set", "envs_per_actor=0"], "envs_per_actor"),
        (&["--gamma", "0.9", "--set", "chunk_steps=100000"], "chunk_steps"),
    ];
    for (i, (extra, key)) in cases.iter().enumerate() {
        let out = dir.path().join(format!("run{i}"));
        let output = cogmap()
            .args(["train", "--preset", "tiny", "--out"])
            .arg(&out)
            .args(*extra)
            .stdin(Stdio::null())
            .output()
            .unwrap();
        assert!(!output.status.success(), "{extra:?}");
        let err = String::from_utf8_lossy(&output.stderr);
        assert!(err.contains(key), "{extra:?}: {err}");
        assert!(!out.exists(), "{extra:?} wrote {}", out.display());
    }
}

/// `cogmap presets` lists the presets and `cogmap presets show` prints one that `--config` takes.
#[test]
fn presets_list_and_show_a_config_that_loads() {
    let list = cogmap().arg("presets").output().unwrap();
    assert!(list.status.success());
    let text = String::from_utf8(list.stdout).unwrap();
    for name in ["quick", "tiny", "thesis", "thesis-tiny", "thesis-s2-gt"] {
        assert!(text.contains(name), "{text}");
    }
    let shown = cogmap().args(["presets", "show", "tiny"]).output().unwrap();
    assert!(shown.status.success());
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("tiny.toml"), &shown.stdout).unwrap();
    let unknown = cogmap().args(["presets", "show", "nope"]).output().unwrap();
    assert!(!unknown.status.success() && String::from_utf8_lossy(&unknown.stderr).contains("unknown preset"));
    // The shown config drives a learner: it writes the same config back.
    let out = dir.path().join("learner");
    let name = format!("cogmap-presets-{}", std::process::id());
    let learner = cogmap()
        .args(["learner", "--ipc", &name, "--max-updates", "0", "--eval-every-secs", "0", "--config"])
        .arg(dir.path().join("tiny.toml"))
        .arg("--out")
        .arg(&out)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    finish(learner);
    assert_eq!(std::fs::read(out.join("config.toml")).unwrap(), shown.stdout);
}

/// `cogmap env-server --grpc localhost:PORT` resolves the host name and serves.
#[test]
fn env_server_listens_on_a_host_name() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let mut server = cogmap()
        .args(["env-server", "--grpc", &format!("localhost:{port}"), "--exit-on-stdin-eof"])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let addr = format!("http://localhost:{port}");
    let ok = loop {
        let probe = cogmap()
            .args(["env-client", "--addr", &addr, "--steps", "1", "--envs", "1"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .unwrap();
        if probe.success() || start.elapsed() > DEADLINE {
            break probe.success();
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    drop(server.stdin.take());
    let _ = wait_output(server, DEADLINE);
    assert!(ok, "no env-server answered at {addr}");
}
