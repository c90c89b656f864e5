//! Writing, resuming and reading datasets: determinism, resume equals an uninterrupted run,
//! refused specs and directories, corrupt and incomplete data detected.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::time::{Duration, SystemTime};

use cogmap_dataset::{
    Dataset, DatasetError, DatasetSpec, Kind, MANIFEST_FILE, Manifest, SampleConfig, Samples, Split, sample_house,
    write,
};

fn spec(kind: Kind) -> DatasetSpec {
    DatasetSpec {
        kind,
        split: Split::Train,
        first_house: 5,
        houses: 3,
        samples_per_house: 6,
        seed: 11,
        sample: SampleConfig {
            image_size: 16,
            map_cells: 16,
            map_extent_m: 1.6,
            planner_cells: 8,
            ..Default::default()
        },
    }
}

fn no_progress() -> impl FnMut(usize, usize) {
    |_, _| {}
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    cogmap_tests::dir_files(dir)
}

fn manifest_of(dir: &Path) -> Manifest {
    serde_json::from_str(&std::fs::read_to_string(dir.join(MANIFEST_FILE)).unwrap()).unwrap()
}

fn store_manifest(dir: &Path, m: &Manifest) {
    std::fs::write(dir.join(MANIFEST_FILE), serde_json::to_string_pretty(m).unwrap() + "\n").unwrap();
}

#[test]
fn same_spec_same_bytes_and_the_data_is_what_sample_house_gives() {
    for kind in Kind::ALL {
        let tmp = tempfile::tempdir().unwrap();
        let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
        let s = spec(kind);
        let mut calls = Vec::new();
        let m = write(&s, &a, &mut |d, t| calls.push((d, t))).unwrap();
        write(&s, &b, &mut no_progress()).unwrap();
        assert_eq!(files(&a), files(&b), "{kind}");
        assert!(m.complete && m.shards.len() == 3 && m.samples == 18);
        assert_eq!(calls.first(), Some(&(0, 3)));
        assert_eq!(calls.last(), Some(&(3, 3)));
        assert!(calls.windows(2).all(|w| w[0].0 <= w[1].0));
        assert!(files(&a).iter().all(|(n, _)| !n.ends_with(".tmp")), "no temporary files left");

        let ds = Dataset::open(&a).unwrap();
        assert_eq!((ds.kind(), ds.len(), ds.shard_count()), (kind, 18, 3));
        assert_eq!(ds.manifest(), &m);
        let all = ds.load_all().unwrap();
        let want = Samples::concat(
            s.house_indices()
                .map(|h| sample_house(kind, s.split, h, s.samples_per_house, s.seed, &s.sample).unwrap())
                .collect(),
        )
        .unwrap();
        assert_eq!(all, want, "{kind}");
        assert_eq!(ds.load_shard(1).unwrap(), sample_house(kind, s.split, 6, 6, 11, &s.sample).unwrap());

        // another seed gives other data
        let c = tmp.path().join("c");
        write(&DatasetSpec { seed: 12, ..s.clone() }, &c, &mut no_progress()).unwrap();
        assert_ne!(Dataset::open(&c).unwrap().load_all().unwrap(), all, "{kind}");
    }
}

#[test]
fn resume_keeps_intact_shards_rewrites_the_rest_and_equals_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let (full, resumed) = (tmp.path().join("full"), tmp.path().join("resumed"));
    let s = DatasetSpec { houses: 4, ..spec(Kind::Mapper) };
    write(&s, &full, &mut no_progress()).unwrap();
    write(&s, &resumed, &mut no_progress()).unwrap();
    // an interrupted run: shard 1 never recorded (its file missing), shard 2 written but not yet
    // recorded, shard 3 recorded but cut short on disk, a temporary file left behind
    let mut m = manifest_of(&resumed);
    let shard = |i: usize| resumed.join(&m.shards[i].file);
    std::fs::remove_file(shard(1)).unwrap();
    let bytes3 = std::fs::read(shard(3)).unwrap();
    std::fs::write(shard(3), &bytes3[..bytes3.len() / 2]).unwrap();
    std::fs::write(resumed.join(".shard-000002.safetensors.tmp"), b"partial").unwrap();
    // the intact shard 0 gets an old timestamp: if it is kept, it keeps it
    let old = SystemTime::UNIX_EPOCH + Duration::from_secs(1_000_000_000);
    std::fs::File::options().write(true).open(shard(0)).unwrap().set_modified(old).unwrap();
    m.shards.retain(|s| s.first_house == 5 || s.first_house == 8);
    m.complete = false;
    m.samples = m.shards.iter().map(|s| s.samples).sum();
    let kept_files: Vec<String> = m.shards.iter().map(|s| s.file.clone()).collect();
    assert_eq!(kept_files, vec!["shard-000000.safetensors", "shard-000003.safetensors"]);
    store_manifest(&resumed, &m);
    assert!(matches!(Dataset::open(&resumed), Err(DatasetError::Incomplete { done: 2, total: 4, .. })));

    let mut calls = Vec::new();
    let m2 = write(&s, &resumed, &mut |d, t| calls.push((d, t))).unwrap();
    assert!(m2.complete);
    assert_eq!(calls.first(), Some(&(1, 4)), "only shard 0 is kept (shard 3 is corrupt)");
    assert_eq!(calls.last(), Some(&(4, 4)));
    let modified = std::fs::metadata(resumed.join("shard-000000.safetensors")).unwrap().modified().unwrap();
    assert_eq!(modified, old, "the intact shard was not rewritten");
    assert_eq!(files(&full), files(&resumed).into_iter().filter(|(n, _)| !n.ends_with(".tmp")).collect::<Vec<_>>());

    // a complete dataset re-run does nothing and reports it done at once
    let mut calls = Vec::new();
    assert_eq!(write(&s, &resumed, &mut |d, t| calls.push((d, t))).unwrap(), m2);
    assert_eq!(calls, vec![(4, 4)]);
}

#[test]
fn an_interrupted_write_resumes_to_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let (full, cut) = (tmp.path().join("full"), tmp.path().join("cut"));
    let s = DatasetSpec { houses: 4, ..spec(Kind::Segmenter) };
    write(&s, &full, &mut no_progress()).unwrap();
    // the progress callback "kills" the run once the first house is in
    let interrupted = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        write(&s, &cut, &mut |done, _| assert!(done == 0, "interrupted"))
    }));
    assert!(interrupted.is_err());
    assert!(!manifest_of(&cut).complete);
    assert!(matches!(Dataset::open(&cut), Err(DatasetError::Incomplete { .. })));
    write(&s, &cut, &mut no_progress()).unwrap();
    assert_eq!(files(&full), files(&cut));
}

#[test]
fn a_different_spec_or_a_foreign_directory_is_refused_untouched() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    let s = spec(Kind::Mapper);
    write(&s, &dir, &mut no_progress()).unwrap();
    let before = files(&dir);
    for other in [
        DatasetSpec { seed: 1, ..s.clone() },
        DatasetSpec { kind: Kind::Planner, ..s.clone() },
        DatasetSpec { houses: 4, ..s.clone() },
        DatasetSpec { sample: SampleConfig { image_size: 32, ..s.sample.clone() }, ..s.clone() },
    ] {
        let err = write(&other, &dir, &mut no_progress()).unwrap_err();
        assert!(matches!(err, DatasetError::SpecMismatch { .. }), "{err}");
        assert!(err.to_string().contains("different spec"), "{err}");
    }
    let err = write(&DatasetSpec { seed: 1, ..s.clone() }, &dir, &mut no_progress()).unwrap_err();
    assert!(err.to_string().contains("(seed: 11 -> 1)"), "{err}");
    let other = DatasetSpec { houses: 4, sample: SampleConfig { image_size: 32, ..s.sample.clone() }, ..s.clone() };
    assert_eq!(s.differences(&other), vec!["houses: 3 -> 4", "sample.image_size: 16 -> 32"]);
    assert_eq!(files(&dir), before);

    let foreign = tmp.path().join("foreign");
    std::fs::create_dir(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), b"mine").unwrap();
    let err = write(&s, &foreign, &mut no_progress()).unwrap_err();
    assert!(matches!(err, DatasetError::NotADatasetDir(_)), "{err}");
    assert_eq!(files(&foreign).len(), 1);

    // a path below a regular file cannot be created
    let err = write(&s, &foreign.join("notes.txt").join("sub"), &mut no_progress()).unwrap_err();
    assert!(matches!(err, DatasetError::Io { .. }), "{err}");

    // bad specs
    for bad in [
        DatasetSpec { houses: 0, ..s.clone() },
        DatasetSpec { samples_per_house: 0, ..s.clone() },
        DatasetSpec { first_house: u64::MAX - 1, ..s.clone() },
        DatasetSpec { sample: SampleConfig { image_size: 0, ..s.sample.clone() }, ..s.clone() },
        DatasetSpec { sample: SampleConfig { map_extent_m: -1.0, ..s.sample.clone() }, ..s.clone() },
    ] {
        let err = write(&bad, &tmp.path().join("bad"), &mut no_progress()).unwrap_err();
        assert!(matches!(err, DatasetError::InvalidSpec(_)), "{err}");
    }
    assert!(matches!("painter".parse::<Kind>(), Err(DatasetError::UnknownKind(_))));
}

#[test]
fn corrupt_missing_and_foreign_data_is_detected_on_open_and_load() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    let s = spec(Kind::Planner);
    let m = write(&s, &dir, &mut no_progress()).unwrap();
    let shard0 = dir.join(&m.shards[0].file);
    let good = std::fs::read(&shard0).unwrap();

    // one flipped byte: open succeeds (sizes match), loading the shard fails on the checksum
    let mut bad = good.clone();
    let at = bad.len() - 10;
    bad[at] ^= 1;
    std::fs::write(&shard0, &bad).unwrap();
    let ds = Dataset::open(&dir).unwrap();
    let err = ds.load_shard(0).unwrap_err();
    assert!(matches!(err, DatasetError::CorruptShard { .. }) && err.to_string().contains("checksum"), "{err}");
    assert!(ds.load_all().is_err());
    assert!(ds.load_shard(1).is_ok());
    assert!(matches!(ds.load_shard(3), Err(DatasetError::ShardOutOfRange { index: 3, count: 3 })));

    // a truncated shard is refused on open; a missing one too
    std::fs::write(&shard0, &good[..100]).unwrap();
    assert!(matches!(Dataset::open(&dir), Err(DatasetError::CorruptShard { .. })));
    std::fs::remove_file(&shard0).unwrap();
    let err = Dataset::open(&dir).unwrap_err();
    assert!(err.to_string().contains("corrupt shard"), "{err}");
    // writing again repairs it
    write(&s, &dir, &mut no_progress()).unwrap();
    assert_eq!(std::fs::read(&shard0).unwrap(), good);
    assert!(Dataset::open(&dir).unwrap().load_all().is_ok());

    // manifests: missing, garbage, another format version
    let err = Dataset::open(tmp.path()).unwrap_err();
    assert!(err.to_string().contains("not a dataset directory"), "{err}");
    let text = std::fs::read_to_string(dir.join(MANIFEST_FILE)).unwrap();
    std::fs::write(dir.join(MANIFEST_FILE), "{ not json").unwrap();
    assert!(matches!(Dataset::open(&dir), Err(DatasetError::BadManifest { .. })));
    assert!(matches!(write(&s, &dir, &mut no_progress()), Err(DatasetError::BadManifest { .. })));
    std::fs::write(dir.join(MANIFEST_FILE), text.replace("\"format_version\": 2", "\"format_version\": 99")).unwrap();
    assert!(matches!(Dataset::open(&dir), Err(DatasetError::FormatVersion { found: 99, expected: 2, .. })));
}

#[test]
fn a_dataset_of_format_version_1_is_refused_with_a_message_to_regenerate_it() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    let s = spec(Kind::Mapper);
    let mut m = write(&s, &dir, &mut no_progress()).unwrap();
    assert_eq!(m.format_version, cogmap_dataset::FORMAT_VERSION);
    m.format_version = 1;
    store_manifest(&dir, &m);
    let before = files(&dir);
    let err = Dataset::open(&dir).unwrap_err();
    assert!(matches!(err, DatasetError::FormatVersion { found: 1, expected: 2, .. }), "{err}");
    let text = err.to_string();
    assert!(text.contains("format version 1") && text.contains("regenerate the dataset"), "{text}");
    // resuming the old dataset is refused the same way, and leaves it untouched
    let err = write(&s, &dir, &mut no_progress()).unwrap_err();
    assert!(matches!(err, DatasetError::FormatVersion { found: 1, .. }), "{err}");
    assert_eq!(files(&dir), before);
}

#[test]
fn samples_concat_and_select_check_kinds_and_sizes() {
    let cfg = spec(Kind::Mapper).sample;
    let a = sample_house(Kind::Mapper, Split::Val, 0, 3, 0, &cfg).unwrap();
    let b = sample_house(Kind::Mapper, Split::Val, 1, 2, 0, &cfg).unwrap();
    let ab = Samples::concat(vec![a.clone(), b.clone()]).unwrap();
    assert_eq!(ab.len(), 5);
    assert_eq!(ab.select(&[0, 1, 2]).unwrap(), a);
    assert_eq!(ab.select(&[3, 4]).unwrap(), b);
    assert!(ab.select(&[5]).is_err());
    let big = sample_house(Kind::Mapper, Split::Val, 0, 1, 0, &SampleConfig { image_size: 20, ..cfg.clone() }).unwrap();
    assert!(Samples::concat(vec![a.clone(), big]).is_err());
    let seg = sample_house(Kind::Segmenter, Split::Val, 0, 1, 0, &cfg).unwrap();
    assert!(Samples::concat(vec![a.clone(), seg.clone()]).is_err());
    assert!(Samples::concat(Vec::new()).is_err());
    assert!(seg.clone().into_mapper().is_err());
    assert!(seg.into_segmenter().is_ok());
    // val houses differ from train houses
    assert_ne!(a, sample_house(Kind::Mapper, Split::Train, 0, 3, 0, &cfg).unwrap());
}

#[test]
fn bytes_do_not_depend_on_the_thread_count() {
    let s = spec(Kind::Planner);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            Kind::ALL
                .map(|k| sample_house(k, Split::Train, 2, 9, 4, &SampleConfig { jitter_m: 0.05, ..s.sample.clone() }))
                .map(Result::unwrap)
        })
    };
    assert_eq!(run(1), run(3));
}
