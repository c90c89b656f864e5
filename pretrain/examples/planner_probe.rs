//! Planner diagnostics: data statistics and a short instrumented training run.
#![allow(clippy::unwrap_used, clippy::expect_used)]
use candle_core::{DType, Device, Tensor};
use cogmap_dataset::{Dataset, Samples};
use cogmap_models::loss::{class_cross_entropy, set_cross_entropy};
use cogmap_models::nets::planner::{FuserKind, PlannerHead};
use cogmap_models::nets::{Model, Planner, PlannerConfig};
use cogmap_models::optim::{Adam, AdamConfig, Optimizer, clip_grad_norm};
use cogmap_pretrain::batch::planner_batch;
use rand::{Rng, SeedableRng};

fn load(p: &str) -> cogmap_dataset::PlannerSamples {
    match Dataset::open(std::path::Path::new(p)).unwrap().load_all().unwrap() {
        Samples::Planner(s) => s,
        _ => panic!("not planner"),
    }
}

fn ensure(dir: &str, split: cogmap_dataset::Split, houses: usize, per: usize) {
    let spec = cogmap_dataset::DatasetSpec {
        kind: cogmap_dataset::Kind::Planner,
        split,
        first_house: 0,
        houses,
        samples_per_house: per,
        seed: 7,
        sample: cogmap_dataset::SampleConfig::default(),
    };
    cogmap_dataset::write(&spec, std::path::Path::new(dir), &mut |_, _| {}).unwrap();
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    ensure(&args[1], cogmap_dataset::Split::Train, 20, 300);
    ensure(&args[2], cogmap_dataset::Split::Val, 10, 60);
    let train = load(&args[1]);
    let val = load(&args[2]);
    let steps: u64 = args.get(3).map_or(300, |s| s.parse().unwrap());
    let lr: f64 = args.get(4).map_or(2e-3, |s| s.parse().unwrap());
    let iters: usize = args.get(5).map_or(10, |s| s.parse().unwrap());
    let (c, m) = (train.classes, train.cells);
    // data statistics
    let mut marg = [0usize; 6];
    let mut in_map = 0usize;
    let mut nopt = 0usize;
    for i in 0..train.n {
        marg[train.actions[i] as usize] += 1;
        nopt += train.optimal[i * 6..i * 6 + 6].iter().filter(|&&o| o != 0).count();
        let t = train.targets[i] as usize;
        let base = i * 3 * c * m * m + t * m * m;
        if train.maps[base..base + m * m].iter().any(|&v| v != 0) {
            in_map += 1;
        }
    }
    println!(
        "train n {} classes {c} cells {m}; label marginal {marg:?}; mean optimal {:.2}; target in 4m map {:.3}",
        train.n,
        nopt as f64 / train.n as f64,
        in_map as f64 / train.n as f64
    );
    for a in 0..6 {
        let hit = (0..val.n).filter(|&i| val.optimal[i * 6 + a] != 0).count();
        println!("  constant action {a}: val action_accuracy {:.3}", hit as f64 / val.n as f64);
    }
    let fuser = if std::env::var("PLAIN").is_ok() { FuserKind::Plain } else { FuserKind::TargetGated };
    let head = if std::env::var("LAST").is_ok() { PlannerHead::LastValueCrop } else { PlannerHead::AllScales };
    let cfg = PlannerConfig { fuser_hidden: 16, vi_iterations: iters, fuser, head, ..PlannerConfig::default() };
    let set_loss = std::env::var("SETLOSS").is_ok();
    println!("config {cfg:?} set_loss {set_loss}");
    let model = Model::<Planner>::new(&cfg, 1, &Device::Cpu).unwrap();
    if let Ok(f) = std::env::var("DAMP") {
        cogmap_pretrain::planner::damp_value_iteration(&model, f.parse().unwrap()).unwrap();
    }
    let mut adam = Adam::from_varmap(model.varmap(), AdamConfig { lr, ..AdamConfig::default() }).unwrap();
    let vars = adam.vars();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let dev = Device::Cpu;
    let t0 = std::time::Instant::now();
    for step in 0..=steps {
        let idx: Vec<usize> = (0..32).map(|_| rng.random_range(0..train.n)).collect();
        let b = planner_batch(&train, &idx, &[false; 32], &dev).unwrap();
        let out = model.net.forward(&b.input).unwrap();
        let loss = if set_loss {
            let sets: Vec<f32> = b.optimal.iter().map(|&o| f32::from(o)).collect();
            set_cross_entropy(&out.logits, &Tensor::from_vec(sets, (32, 6), &dev).unwrap()).unwrap()
        } else {
            class_cross_entropy(&out.logits, &b.actions).unwrap()
        };
        let mut grads = loss.backward().unwrap();
        let gn = clip_grad_norm(&mut grads, &vars, 5.0).unwrap();
        adam.step(&grads).unwrap();
        if step % 25 == 0 {
            let vstats: Vec<String> = out
                .values
                .iter()
                .map(|v| {
                    let a = v.abs().unwrap().flatten_all().unwrap();
                    format!(
                        "{:.2}/{:.2}",
                        a.mean_all().unwrap().to_scalar::<f32>().unwrap(),
                        a.max(0).unwrap().to_scalar::<f32>().unwrap()
                    )
                })
                .collect();
            let lstd = out
                .logits
                .to_dtype(DType::F32)
                .unwrap()
                .var_keepdim(0)
                .unwrap()
                .mean_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            // val accuracy on 512 samples
            let vidx: Vec<usize> = (0..val.n.min(512)).collect();
            let vb = planner_batch(&val, &vidx, &vec![false; vidx.len()], &dev).unwrap();
            let pred = model.net.forward(&vb.input).unwrap().logits.argmax(1).unwrap().to_vec1::<u32>().unwrap();
            let acc = pred.iter().enumerate().filter(|(k, a)| vb.optimal[k * 6 + **a as usize] != 0).count() as f64
                / vidx.len() as f64;
            let hist: Vec<usize> = (0..6).map(|a| pred.iter().filter(|&&p| p == a).count()).collect();
            println!(
                "step {step} loss {:.4} gnorm {gn:.3} |V| {vstats:?} logit-var {lstd:.4} val acc {acc:.3} pred hist {hist:?} t {:.0}s",
                loss.to_scalar::<f32>().unwrap(),
                t0.elapsed().as_secs_f64()
            );
        }
    }
    let _ = Tensor::zeros(1, DType::F32, &dev);
}
