//! `cogmap render` end to end: the files it promises, byte-identical for the same seed, and a
//! clear refusal of a bad house file.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;

fn cogmap() -> Command {
    Command::new(env!("CARGO_BIN_EXE_cogmap"))
}

/// Names of the files that differ between two listings (empty when identical).
fn differing(a: &[(String, Vec<u8>)], b: &[(String, Vec<u8>)]) -> Vec<String> {
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(a), names(b), "different file sets");
    a.iter().zip(b).filter(|(x, y)| x.1 != y.1).map(|(x, _)| x.0.clone()).collect()
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    cogmap_tests::dir_files(dir)
}

#[test]
fn same_seed_gives_byte_identical_files() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    for out in [&a, &b] {
        let status = cogmap().args(["render", "--seed", "3", "--out"]).arg(out).status().unwrap();
        assert!(status.success());
    }
    let (fa, fb) = (files(&a), files(&b));
    let names: Vec<&str> = fa.iter().map(|(n, _)| n.as_str()).collect();
    for expected in [
        "house.json",
        "house_topdown.png",
        "front_rgb.png",
        "right_depth.png",
        "back_semantic.png",
        "left_rgb.png",
        "target_mask.png",
        "free_space_map.png",
        "semantic_map_4m.png",
        "semantic_map_2m.png",
        "semantic_map_1m.png",
        "episode.json",
    ] {
        assert!(names.contains(&expected), "missing {expected} in {names:?}");
    }
    assert!(differing(&fa, &fb).is_empty(), "differ: {:?}", differing(&fa, &fb));
    // and a different seed gives a different house
    let c = tmp.path().join("c");
    assert!(cogmap().args(["render", "--seed", "4", "--out"]).arg(&c).status().unwrap().success());
    assert_ne!(std::fs::read(a.join("house.json")).unwrap(), std::fs::read(c.join("house.json")).unwrap());
}

#[test]
fn a_saved_house_renders_back_identically() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a");
    assert!(cogmap().args(["render", "--seed", "5", "--out"]).arg(&a).status().unwrap().success());
    let b = tmp.path().join("b");
    let status = cogmap().args(["render", "--house"]).arg(a.join("house.json")).arg("--out").arg(&b).status().unwrap();
    assert!(status.success());
    let (fa, fb) = (files(&a), files(&b));
    assert!(differing(&fa, &fb).is_empty(), "differ: {:?}", differing(&fa, &fb));
}

#[test]
fn a_bad_house_file_is_refused_clearly_and_nothing_is_overwritten() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    assert!(cogmap().args(["render", "--seed", "6", "--out"]).arg(&out).status().unwrap().success());
    let before = files(&out);
    let bad = tmp.path().join("bad.json");
    let mut house: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("house.json")).unwrap()).unwrap();
    house["objects"][0]["size"] = serde_json::json!([-1.0, 1.0, 1.0]);
    std::fs::write(&bad, serde_json::to_vec(&house).unwrap()).unwrap();
    let run = cogmap().args(["render", "--house"]).arg(&bad).arg("--out").arg(&out).output().unwrap();
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("size"), "unclear error: {err}");
    std::fs::write(&bad, b"{ not json").unwrap();
    let run = cogmap().args(["render", "--house"]).arg(&bad).arg("--out").arg(&out).output().unwrap();
    assert!(!run.status.success());
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("JSON"), "unclear error: {err}");
    // the parser's words come once, not once per error of the chain
    let detail = err.split("invalid house JSON: ").nth(1).and_then(|d| d.lines().next()).unwrap_or_default();
    assert!(!detail.is_empty() && err.matches(detail).count() == 1, "repeated error: {err}");
    let after = files(&out);
    assert!(differing(&before, &after).is_empty(), "a refused house must leave the earlier output untouched");
}

#[test]
fn a_bad_camera_or_target_is_refused_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let cases: [(&[&str], &[&str]); 3] = [
        (&["--eye-height", "3.5"], &["eye height 3.5 m", "ceiling"]),
        (&["--target", "unicorn"], &["unknown target category", "unicorn"]),
        // seed 6's house has no piano: not a target there
        (&["--target", "piano"], &["piano", "not a target"]),
    ];
    for (extra, words) in cases {
        let run = cogmap().args(["render", "--seed", "6"]).args(extra).arg("--out").arg(&out).output().unwrap();
        assert!(!run.status.success(), "{extra:?} was accepted");
        let err = String::from_utf8_lossy(&run.stderr);
        assert!(words.iter().all(|w| err.contains(w)), "{extra:?}: unclear error: {err}");
        assert!(!out.exists(), "{extra:?}: a refused render must write nothing");
    }
}
