//! Sampling temperatures of a trained planner, on the episodes of its own evaluation.
//!
//! `cargo run --release -p cogmap-pretrain --example planner_sweep -- OUT EPISODES T1,T2,.. [SETTINGS]`
//! reads `OUT/run.json` and `OUT/checkpoint.safetensors` (a finished `cogmap pretrain planner`
//! run), and runs the sampling planner at each temperature on the first EPISODES episodes of each
//! setting (`train_houses`, `heldout_houses`; default both), the same episodes and sampling seeds
//! as the run's evaluation, next to the random policy. One JSON line per setting and temperature.
#![allow(clippy::unwrap_used, clippy::expect_used)]
use candle_core::Device;
use cogmap_dataset::DatasetSpec;
use cogmap_models::nets::{Model, Planner};
use cogmap_pretrain::planner::PlannerPolicy;
use cogmap_pretrain::run::{harness, setting_episodes};
use cogmap_pretrain::trainer::mix;
use cogmap_pretrain::{EpisodeOptions, NetConfig, ValConfig};
use cogmap_rollout::eval::{EvalReport, RandomAgent, Streams};
use std::path::Path;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out = Path::new(&args[1]);
    let count: usize = args[2].parse().unwrap();
    let temps: Vec<f64> = args[3].split(',').map(|t| t.parse().unwrap()).collect();
    let settings: Vec<String> = args.get(4).map_or_else(
        || vec!["train_houses".into(), "heldout_houses".into()],
        |s| s.split(',').map(String::from).collect(),
    );
    let record: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("run.json")).unwrap()).unwrap();
    let net_cfg: NetConfig = serde_json::from_value(record["net"].clone()).unwrap();
    let spec: DatasetSpec = serde_json::from_value(record["data_spec"].clone()).unwrap();
    let val: ValConfig = serde_json::from_value(record["val"].clone()).unwrap();
    let NetConfig::Planner(cfg) = net_cfg else { panic!("not a planner run") };
    let device = Device::Cpu;
    let model = Model::<Planner>::new(&cfg, 0, &device).unwrap();
    model.load(&out.join("checkpoint.safetensors")).unwrap();
    let opts = EpisodeOptions::default();
    let train_houses: Vec<u64> = spec.house_indices().collect();
    let val_houses: Vec<u64> = (val.first_house..val.first_house + val.houses as u64).collect();
    let streams = |seed: u64| Streams::new((0..count).map(|i| mix(seed, i as u64)));
    for name in &settings {
        let (worlds, specs) = match name.as_str() {
            "train_houses" => setting_episodes(spec.split, &train_houses, count, mix(opts.seed, 1)).unwrap(),
            "heldout_houses" => setting_episodes(val.split, &val_houses, count, mix(opts.seed, 2)).unwrap(),
            other => panic!("unknown setting {other}"),
        };
        let h = harness(&worlds, &spec, &opts);
        let mut random = RandomAgent(streams(mix(opts.seed, 17)));
        let r = EvalReport::from_episodes(&h.run(&specs, &mut random, &mut |_, _| {}).unwrap());
        for &t in &temps {
            let started = std::time::Instant::now();
            let mut policy = PlannerPolicy::sampled(&model.net, &device, streams(mix(opts.seed, 23)), t);
            let s = EvalReport::from_episodes(&h.run(&specs, &mut policy, &mut |_, _| {}).unwrap());
            println!(
                "{}",
                serde_json::json!({
                    "setting": name, "temperature": t, "episodes": s.episodes,
                    "success_rate": s.success_rate, "average_length": s.average_length,
                    "success_average_length": s.success_average_length, "spl": s.spl,
                    "random_success_rate": r.success_rate, "random_average_length": r.average_length,
                    "seconds": started.elapsed().as_secs_f64(),
                })
            );
        }
    }
}
