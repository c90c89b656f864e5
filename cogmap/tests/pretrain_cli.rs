//! `cogmap pretrain` end to end on a tiny dataset: the last stdout line is the result JSON with
//! the network's keys (also in OUT/result.json), a re-run resumes from the checkpoint, and a
//! dataset of the wrong kind is refused with a clear message and nothing written.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

use cogmap_dataset::{DatasetSpec, Kind, SampleConfig, Split};

fn cogmap() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cogmap"))
}

fn dataset(kind: Kind, dir: &Path) {
    let spec = DatasetSpec {
        kind,
        split: Split::Train,
        first_house: 0,
        houses: 1,
        samples_per_house: 6,
        seed: 1,
        sample: SampleConfig::default(),
    };
    cogmap_dataset::write(&spec, dir, &mut |_, _| {}).unwrap();
}

fn last_json(stdout: &[u8]) -> serde_json::Value {
    let text = String::from_utf8_lossy(stdout);
    let line = text.lines().last().unwrap_or_default();
    serde_json::from_str(line).unwrap_or_else(|e| panic!("last line {line:?} is not JSON: {e}"))
}

#[test]
fn mapper_run_prints_its_metrics_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, out) = (tmp.path().join("data"), tmp.path().join("out"));
    dataset(Kind::Mapper, &data);
    let args = |steps: &str| {
        let mut c = cogmap();
        c.args(["pretrain", "mapper", "--data"]).arg(&data).arg("--out").arg(&out);
        c.args(["--steps", steps, "--batch", "2", "--val-houses", "1", "--eval-every", "2", "--checkpoint-every", "2"]);
        c
    };
    let first = args("2").output().unwrap();
    assert!(first.status.success(), "{}", String::from_utf8_lossy(&first.stderr));
    let result = last_json(&first.stdout);
    for key in ["mean_iou", "pixel_accuracy"] {
        assert!(result[key].as_f64().is_some_and(|v| (0.0..=1.0).contains(&v)), "{key}: {result}");
    }
    assert_eq!(result["steps"], 2);
    let written: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("result.json")).unwrap()).unwrap();
    assert_eq!(written, result);
    assert!(out.join("curve.png").exists() && out.join("checkpoint.safetensors").exists());
    // a longer run in the same directory continues from step 2
    let second = args("3").output().unwrap();
    assert!(second.status.success(), "{}", String::from_utf8_lossy(&second.stderr));
    let result = last_json(&second.stdout);
    assert_eq!((result["resumed_from"].as_u64(), result["steps"].as_u64()), (Some(2), Some(3)));
}

#[test]
fn wrong_kind_dataset_is_refused_clearly() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, out) = (tmp.path().join("data"), tmp.path().join("out"));
    dataset(Kind::Mapper, &data);
    let o = cogmap().args(["pretrain", "segmenter", "--data"]).arg(&data).arg("--out").arg(&out).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("holds mapper samples, but this run trains the segmenter"), "{err}");
    assert!(!out.exists());
    let o = cogmap()
        .args(["pretrain", "mapper", "--fuser", "plain", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--fuser applies to the planner only"));
    let o = cogmap().args(["pretrain", "mapper", "--out"]).arg(&out).output().unwrap();
    assert!(!o.status.success(), "neither --data nor --preset");
}
