//! Tiny end-to-end runs of the pre-training pipeline: the loss falls, an interrupted run resumes
//! to the same result as an uninterrupted one, bad inputs are refused without touching the output
//! directory, the result JSON has its keys, and the episode evaluation is right for the oracle.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use candle_core::Device;
use cogmap_dataset::{DatasetSpec, Kind, SampleConfig, Split, sample_house};
use cogmap_models::nets::planner::FuserKind;
use cogmap_models::nets::{Mapper, MapperConfig, Model, PlannerConfig, SegmenterConfig};
use cogmap_pretrain::mapper::MapperTask;
use cogmap_pretrain::run::{
    CHECKPOINT_FILE, EpisodeOptions, NetConfig, RUN_FILE, RunConfig, ValConfig, setting_episodes,
};
use cogmap_pretrain::trainer::{TrainConfig, TrainOptions, train};
use cogmap_pretrain::{PretrainError, Silent, run};
use cogmap_rollout::eval::{EvalReport, Harness, Lockstep, OracleAgent, RandomAgent, Streams};
use cogmap_sim::episode::{EpisodeConfig, World};

fn sample_cfg() -> SampleConfig {
    SampleConfig { image_size: 16, map_cells: 8, planner_cells: 8, ..SampleConfig::default() }
}

fn write_dataset(kind: Kind, dir: &Path, houses: usize, samples: usize, sample: SampleConfig) {
    let spec =
        DatasetSpec { kind, split: Split::Train, first_house: 0, houses, samples_per_house: samples, seed: 3, sample };
    cogmap_dataset::write(&spec, dir, &mut |_, _| {}).unwrap();
}

fn tiny_train(steps: u64) -> TrainConfig {
    TrainConfig {
        steps,
        batch: 8,
        lr: 3e-3,
        warmup: 2,
        eval_every: 10,
        checkpoint_every: 5,
        seed: 5,
        ..TrainConfig::default()
    }
}

fn mapper_task() -> MapperTask {
    let cfg = sample_cfg();
    let train = sample_house(Kind::Mapper, Split::Train, 0, 48, 1, &cfg).unwrap().into_mapper().unwrap();
    let val = sample_house(Kind::Mapper, Split::Val, 0, 16, 1, &cfg).unwrap().into_mapper().unwrap();
    MapperTask { train, val, device: Device::Cpu }
}

fn var_bytes(model: &Model<Mapper>) -> Vec<(String, Vec<f32>)> {
    let data = model.varmap().data().lock().unwrap();
    let mut v: Vec<(String, Vec<f32>)> =
        data.iter().map(|(k, v)| (k.clone(), v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn mapper_loss_falls_on_a_tiny_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let task = mapper_task();
    let model = Model::<Mapper>::new(&MapperConfig::tiny(), 1, &Device::Cpu).unwrap();
    let cfg = TrainConfig { steps: 150, eval_every: 150, checkpoint_every: 150, ..tiny_train(150) };
    let out =
        train(&task, &model, &cfg, &dir.path().join("c.safetensors"), &TrainOptions::default(), &mut Silent).unwrap();
    let l = &out.history.loss;
    assert_eq!(l.len(), 150);
    let first: f32 = l[..5].iter().sum::<f32>() / 5.0;
    let last: f32 = l[145..].iter().sum::<f32>() / 5.0;
    assert!(last < 0.6 * first, "loss {first} -> {last}");
    let val = out.history.last_val().unwrap();
    assert_eq!(val.step, 150);
    assert!(val.metrics["pixel_accuracy"] > 0.5, "{:?}", val.metrics);
}

#[test]
fn an_interrupted_run_resumes_to_the_uninterrupted_result() {
    let dir = tempfile::tempdir().unwrap();
    let task = mapper_task();
    let cfg = tiny_train(14);
    let full_path = dir.path().join("full.safetensors");
    let full = Model::<Mapper>::new(&MapperConfig::tiny(), 1, &Device::Cpu).unwrap();
    let a = train(&task, &full, &cfg, &full_path, &TrainOptions::default(), &mut Silent).unwrap();

    let path = dir.path().join("resumed.safetensors");
    let first = Model::<Mapper>::new(&MapperConfig::tiny(), 1, &Device::Cpu).unwrap();
    let stop = TrainOptions { stop_at: Some(7) };
    let b = train(&task, &first, &cfg, &path, &stop, &mut Silent).unwrap();
    assert_eq!((b.step, b.history.loss.len()), (7, 7));
    let meta = cogmap_models::checkpoint::read_meta(&path).unwrap();
    assert_eq!(meta.counters["step"], 7);
    assert_eq!(meta.optimizer.as_ref().unwrap().counters["steps"], 7);
    // a new process: fresh weights from another seed, everything comes from the checkpoint
    let second = Model::<Mapper>::new(&MapperConfig::tiny(), 99, &Device::Cpu).unwrap();
    let c = train(&task, &second, &cfg, &path, &TrainOptions::default(), &mut Silent).unwrap();
    assert_eq!((c.resumed_from, c.step), (7, 14));
    assert_eq!(c.history.loss, a.history.loss, "same batches, same losses");
    assert_eq!(var_bytes(&second), var_bytes(&full), "same weights and batch-norm statistics");
    assert_eq!(c.history.val, a.history.val);
    let (ma, mc) = (
        cogmap_models::checkpoint::read_meta(&full_path).unwrap(),
        cogmap_models::checkpoint::read_meta(&path).unwrap(),
    );
    assert_eq!(ma.checksum, mc.checksum, "identical checkpoints, optimizer state included");
    // a finished run re-run does no more steps
    let again = train(&task, &second, &cfg, &path, &TrainOptions::default(), &mut Silent).unwrap();
    assert_eq!((again.resumed_from, again.step), (14, 14));
}

fn tiny_run(kind: Kind, data: &Path, out: &Path) -> RunConfig {
    let net = match kind {
        Kind::Mapper => NetConfig::Mapper(MapperConfig::tiny()),
        Kind::Segmenter => NetConfig::Segmenter(SegmenterConfig::tiny(cogmap_models::nets::COGMAP_CLASSES)),
        Kind::Planner => NetConfig::Planner(PlannerConfig {
            num_classes: cogmap_models::nets::COGMAP_CLASSES,
            ..PlannerConfig::tiny(FuserKind::TargetGated)
        }),
    };
    RunConfig {
        data: data.to_path_buf(),
        out: out.to_path_buf(),
        net,
        train: TrainConfig { steps: 6, batch: 4, eval_every: 3, checkpoint_every: 3, ..tiny_train(6) },
        val: ValConfig { houses: 1, samples_per_house: 8, ..ValConfig::default() },
        test: ValConfig { houses: 1, samples_per_house: 4, ..ValConfig::test() },
        episodes: EpisodeOptions { count: 2, max_steps: 20, draw: 1, seed: 4, temperature: 1.0 },
    }
}

#[test]
fn mapper_run_writes_its_files_and_result_keys() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    write_dataset(Kind::Mapper, &data, 1, 12, sample_cfg());
    let out = dir.path().join("out");
    let result = run(&tiny_run(Kind::Mapper, &data, &out), &mut Silent).unwrap();
    for key in ["mean_iou", "pixel_accuracy", "steps", "train_samples", "val_samples"] {
        assert!(result.get(key).is_some(), "missing {key}: {result}");
    }
    assert!((0.0..=1.0).contains(&result["mean_iou"].as_f64().unwrap()));
    for f in [RUN_FILE, CHECKPOINT_FILE, "curve.png", "curve.json", "result.json"] {
        assert!(out.join(f).exists(), "{f}");
    }
    let written: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("result.json")).unwrap()).unwrap();
    assert_eq!(written, result);
    // re-running the finished run resumes at its end and reports again
    let again = run(&tiny_run(Kind::Mapper, &data, &out), &mut Silent).unwrap();
    assert_eq!(again["resumed_from"], 6);
    assert_eq!(again["mean_iou"], result["mean_iou"]);
}

#[test]
fn wrong_kind_dataset_and_foreign_checkpoint_are_refused_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    write_dataset(Kind::Mapper, &data, 1, 8, sample_cfg());
    let out = dir.path().join("out");
    let err = run(&tiny_run(Kind::Planner, &data, &out), &mut Silent).unwrap_err();
    assert!(matches!(err, PretrainError::WrongKind { .. }), "{err}");
    assert!(err.to_string().contains("holds mapper samples"), "{err}");
    assert!(!out.exists(), "nothing written on refusal");

    let missing = run(&tiny_run(Kind::Mapper, &dir.path().join("nope"), &out), &mut Silent).unwrap_err();
    assert!(missing.to_string().contains("manifest"), "{missing}");

    let mut cfg = tiny_run(Kind::Mapper, &data, &out);
    cfg.train.steps = 3;
    run(&cfg, &mut Silent).unwrap();
    let before = std::fs::read(out.join(CHECKPOINT_FILE)).unwrap();
    let run_before = std::fs::read(out.join(RUN_FILE)).unwrap();
    cfg.net = NetConfig::Mapper(MapperConfig { fc_hidden: 16, ..MapperConfig::tiny() });
    let err = run(&cfg, &mut Silent).unwrap_err().to_string();
    assert!(err.contains("another network or configuration"), "{err}");
    assert_eq!(std::fs::read(out.join(CHECKPOINT_FILE)).unwrap(), before);
    assert_eq!(std::fs::read(out.join(RUN_FILE)).unwrap(), run_before);
    // a checkpoint of another configuration without a run record is refused too
    std::fs::remove_file(out.join(RUN_FILE)).unwrap();
    let err = run(&cfg, &mut Silent).unwrap_err().to_string();
    assert!(err.contains("is a checkpoint of a mapper with configuration"), "{err}");
    assert_eq!(std::fs::read(out.join(CHECKPOINT_FILE)).unwrap(), before);
}

#[test]
fn corrupt_dataset_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    write_dataset(Kind::Mapper, &data, 1, 8, sample_cfg());
    let shard = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .unwrap();
    let mut bytes = std::fs::read(&shard).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0xff;
    std::fs::write(&shard, bytes).unwrap();
    let out = dir.path().join("out");
    let err = run(&tiny_run(Kind::Mapper, &data, &out), &mut Silent).unwrap_err();
    assert!(matches!(err, PretrainError::Dataset(_)), "{err}");
    assert!(err.to_string().contains("checksum"), "{err}");
    assert!(!out.exists());
}

#[test]
fn planner_run_reports_both_settings_and_draws_maps() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    write_dataset(Kind::Planner, &data, 1, 16, sample_cfg());
    let out = dir.path().join("out");
    let result = run(&tiny_run(Kind::Planner, &data, &out), &mut Silent).unwrap();
    for key in ["action_accuracy", "success_rate", "random_success_rate", "average_length", "spl"] {
        assert!(result[key].is_number(), "missing {key}: {result}");
        for setting in ["train_houses", "heldout_houses"] {
            assert!(result[setting][key].is_number(), "missing {setting}.{key}: {result}");
        }
    }
    assert_eq!(result["train_houses"]["episodes"], 2);
    assert_eq!(result["success_rate"], result["train_houses"]["success_rate"]);
    assert!(result["average_length"].as_f64().unwrap() <= 20.0);
    assert!(out.join("episodes").join("train_houses_0.png").exists());
    assert!(out.join("episodes").join("heldout_houses_0.png").exists());
    assert!(out.join("episodes").join("episodes.json").exists());
}

fn harness(worlds: &[std::sync::Arc<World>], max_steps: u32) -> Harness<'_> {
    Harness {
        worlds,
        camera: sample_cfg().camera(),
        episode: EpisodeConfig { max_steps, ..EpisodeConfig::default() },
        lockstep: Lockstep::All,
        record_paths: true,
    }
}

#[test]
fn oracle_always_succeeds_and_random_runs_the_same_episodes() {
    let (worlds, specs) = setting_episodes(Split::Train, &[0], 4, 11).unwrap();
    let h = harness(&worlds, 500);
    let oracle = h.run(&specs, &mut OracleAgent, &mut |_, _| {}).unwrap();
    let s = EvalReport::from_episodes(&oracle);
    assert_eq!((s.success_rate, s.spl), (1.0, 1.0));
    for r in &oracle {
        assert!(r.success);
        assert_eq!(r.length, r.min_steps, "the oracle takes a shortest path");
        assert_eq!(r.path.len() as u32, r.length + 1);
        assert_eq!((r.house.split, r.house.split_index), (Some(Split::Train), Some(0)));
    }
    let random = h.run(&specs, &mut RandomAgent(Streams::new([2, 3, 4, 5])), &mut |_, _| {}).unwrap();
    for (o, r) in oracle.iter().zip(&random) {
        assert_eq!((o.seed, o.target, o.min_steps, o.start), (r.seed, r.target, r.min_steps, r.start));
        assert_eq!(o.path[0], r.path[0], "same start state");
        assert!(r.success || r.length == 500);
    }
    let again = h.run(&specs, &mut RandomAgent(Streams::new([2, 3, 4, 5])), &mut |_, _| {}).unwrap();
    assert_eq!(again, random, "the random baseline is seeded");
    assert!(EvalReport::from_episodes(&random).success_rate < 1.0 || random.iter().any(|r| r.length > r.min_steps));
}

/// FNV-1a over the states of a path (x, y, heading as 32-bit words).
fn path_hash(path: &[cogmap_sim::nav::State]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for s in path {
        for v in [s.x as u32, s.y as u32, u32::from(s.heading)] {
            h = (h ^ u64::from(v)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

/// The planner (greedy and sampled), random and oracle policies walk the same paths through the
/// shared harness as through the planner's own episode loop that it replaced.
#[test]
fn the_planner_through_the_harness_walks_its_earlier_paths() {
    use cogmap_models::nets::{COGMAP_CLASSES, Planner};
    use cogmap_pretrain::planner::{PlannerPolicy, damp_value_iteration};
    use cogmap_pretrain::trainer::mix;
    use cogmap_rollout::eval::Agent;

    let cfg = PlannerConfig { num_classes: COGMAP_CLASSES, ..PlannerConfig::tiny(FuserKind::TargetGated) };
    let model = Model::<Planner>::new(&cfg, 5, &Device::Cpu).unwrap();
    damp_value_iteration(&model, 0.25).unwrap();
    let (worlds, specs) = setting_episodes(Split::Train, &[0, 1], 5, 11).unwrap();
    let h = harness(&worlds, 40);
    let streams = |seed: u64| Streams::new((0..5).map(|i| mix(seed, i)));
    let mut policies: Vec<(&str, Box<dyn Agent>)> = vec![
        ("greedy", Box::new(PlannerPolicy::greedy(&model.net, &Device::Cpu))),
        ("sampled", Box::new(PlannerPolicy::sampled(&model.net, &Device::Cpu, streams(23), 0.7))),
        ("random", Box::new(RandomAgent(streams(2)))),
        ("oracle", Box::new(OracleAgent)),
    ];
    let want: [(&str, [u64; 5]); 4] = [
        (
            "greedy",
            [0x8b58a73ff8e2e84d, 0x814684effe7539bb, 0x8145677759672948, 0xd21d2e57650ab35e, 0x7448b967f436f355],
        ),
        (
            "sampled",
            [0x4f53c745deb6ff3d, 0xb9bade05311a475b, 0x69de6b63f9744a7f, 0x8082ebf271350765, 0xa975a1fb1aee6d8c],
        ),
        (
            "random",
            [0xb4f49e74cc9d336f, 0x6120e47be99003f7, 0xd4b7451a38ad4275, 0x3aa4b614963fd2d7, 0xcc32d6be0fcf2a38],
        ),
        (
            "oracle",
            [0x0bcf3011e00e3646, 0xad46470aabe6b12f, 0x3405b349592b1942, 0x36daec3f4b384edc, 0xcafe4932ac242861],
        ),
    ];
    for ((name, policy), (wname, hashes)) in policies.iter_mut().zip(want) {
        assert_eq!(*name, wname);
        let records = h.run(&specs, policy.as_mut(), &mut |_, _| {}).unwrap();
        let targets: Vec<&str> = records.iter().map(|r| r.target.name()).collect();
        assert_eq!(targets, ["bathtub", "bed", "microwave", "dining_table", "dresser"]);
        assert_eq!(records.iter().map(|r| r.min_steps).collect::<Vec<_>>(), [51, 23, 41, 55, 10]);
        assert_eq!(records.iter().map(|r| path_hash(&r.path)).collect::<Vec<_>>(), hashes, "{name}");
    }
}
