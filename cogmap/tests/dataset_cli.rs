//! `cogmap dataset` end to end on 2 tiny houses: the manifest and shards, the JSON summary, a
//! resumed re-run, and clear refusals of a changed spec and bad arguments.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

fn cogmap(args: &[&str], out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cogmap")).arg("dataset").args(args).arg("--out").arg(out).output().unwrap()
}

fn last_json(out: &Output) -> serde_json::Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(stdout.lines().last().unwrap_or_default()).unwrap()
}

const TINY: [&str; 7] = ["--houses", "2", "--samples-per-house", "3", "--image-size", "16", "--seed"];

#[test]
fn writes_resumes_and_refuses_a_changed_spec() {
    let tmp = tempfile::tempdir().unwrap();
    for kind in ["mapper", "segmenter", "planner"] {
        let dir = tmp.path().join(kind);
        let mut args = vec![kind];
        args.extend(TINY);
        args.push("4");
        let out = cogmap(&args, &dir);
        assert!(out.status.success(), "{kind}: {}", String::from_utf8_lossy(&out.stderr));
        let j = last_json(&out);
        assert_eq!(j["kind"], kind);
        assert_eq!((j["houses"].as_u64(), j["shards"].as_u64(), j["samples"].as_u64()), (Some(2), Some(2), Some(6)));
        assert_eq!((j["complete"].as_bool(), j["houses_resumed"].as_u64()), (Some(true), Some(0)));
        assert!(j["samples_per_sec"].as_f64().unwrap() > 0.0);
        let ds = cogmap_dataset::Dataset::open(&dir).unwrap();
        assert_eq!(ds.kind().to_string(), kind);
        assert_eq!(ds.load_all().unwrap().len(), 6);

        // the same command again: everything resumed, nothing changes
        let before = std::fs::read(dir.join("manifest.json")).unwrap();
        let again = cogmap(&args, &dir);
        assert!(again.status.success());
        assert_eq!(last_json(&again)["houses_resumed"].as_u64(), Some(2));
        assert_eq!(std::fs::read(dir.join("manifest.json")).unwrap(), before);

        // another seed into the same directory is refused
        *args.last_mut().unwrap() = "5";
        let refused = cogmap(&args, &dir);
        assert!(!refused.status.success());
        let err = String::from_utf8_lossy(&refused.stderr);
        assert!(err.contains("different spec"), "{err}");
    }
}

#[test]
fn bad_arguments_are_refused_clearly() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    let cases: [(&[&str], &str); 4] = [
        (&["painter", "--houses", "1"], "unknown dataset kind"),
        (&["mapper", "--houses", "1", "--split", "dev"], "unknown split"),
        (&["mapper", "--houses", "0"], "houses must be at least 1"),
        (&["mapper", "--houses", "1", "--image-size", "0"], "image size"),
    ];
    for (args, want) in cases {
        let out = cogmap(args, &dir);
        assert!(!out.status.success(), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{args:?}: {err}");
    }
    // an output path below a regular file cannot be written
    std::fs::write(tmp.path().join("file"), b"x").unwrap();
    let out = cogmap(&["mapper", "--houses", "1"], &tmp.path().join("file").join("d"));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("writing the mapper dataset"));
}
