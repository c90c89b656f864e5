//! A tiny chapter 4 study end to end: both settings train, the four cells are evaluated and kept,
//! `tables.md` holds both tables, and a second run resumes everything without changing a byte.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use cogmap_models::nets::PlannerConfig;
use cogmap_models::nets::planner::FuserKind;
use cogmap_pretrain::Silent;
use cogmap_pretrain::ch4::plan_ch4;
use cogmap_pretrain::run::{NetConfig, ValConfig};
use cogmap_sim::topdown::SEMANTIC_SCALES;

#[test]
fn a_tiny_study_writes_both_tables_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = plan_ch4(dir.path()).unwrap();
    let net = PlannerConfig {
        num_classes: cogmap_models::nets::COGMAP_CLASSES,
        ..PlannerConfig::tiny(FuserKind::TargetGated)
    };
    for s in [&mut cfg.setting1, &mut cfg.setting2] {
        let d = s.dataset.as_mut().unwrap();
        d.houses = d.houses.min(2);
        d.samples_per_house = 16;
        d.sample.image_size = 16;
        d.sample.planner_cells = 8;
        d.sample.planner_extents_m = SEMANTIC_SCALES;
        s.run.net = NetConfig::Planner(net.clone());
        s.run.train.steps = 3;
        s.run.train.batch = 4;
        s.run.train.eval_every = 3;
        s.run.train.checkpoint_every = 3;
        s.run.val.samples_per_house = 8;
        s.run.val.houses = 1;
    }
    cfg.new_scenes = ValConfig { houses: 1, ..ValConfig::test() };
    cfg.episodes.count = 2;
    cfg.episodes.max_steps = 8;
    cfg.episodes.draw = 1;
    cfg.check().unwrap();
    let first = cfg.run(&mut Silent).unwrap();
    let tables = std::fs::read_to_string(dir.path().join("tables.md")).unwrap();
    assert_eq!(tables.matches("### Table 4-").count(), 2, "{tables}");
    assert!(tables.contains("| planner, sampled |"));
    for cell in ["s1_trained_targets", "s1_new_targets", "s2_trained_scenes", "s2_new_scenes"] {
        assert_eq!(first["cells"][cell]["episodes"], 2, "{cell}");
        assert!(dir.path().join("cells").join(format!("{cell}.json")).exists());
        assert!(dir.path().join("figures").join(format!("value_map_{cell}_0.png")).exists());
    }
    let cells = std::fs::read(dir.path().join("cells/s2_new_scenes.json")).unwrap();
    let again = cfg.run(&mut Silent).unwrap();
    assert_eq!(again["cells"], first["cells"]);
    assert_eq!(std::fs::read(dir.path().join("cells/s2_new_scenes.json")).unwrap(), cells);
    assert_eq!(again["settings"]["setting1"]["resumed_from"], 3);
}
