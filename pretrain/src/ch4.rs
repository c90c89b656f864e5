//! Chapter 4's study as one command (`cogmap pretrain planner --preset ch4 --out DIR`): the
//! planner trained in setting 1 (one house, some of its targets) and setting 2 (several houses,
//! every target), each evaluated greedy and sampling its actions against the random policy on the
//! same episodes, with 95% Wilson intervals: trained against new targets in the trained house
//! (Table 4-1) and trained scenes against new (test) scenes (Table 4-2). It writes `tables.md`,
//! `result.json`, value-map figures like Fig. 4.4 (`figures/value_map_*.png`) and, given mapper
//! and segmenter checkpoints, their predictions beside the ground truth in test houses like
//! Figs. 3.9/3.10 (`figures/mapper_segmenter.png`).
//!
//! Resumable: each setting is a pre-training pipeline in `OUT/setting{1,2}` (dataset and training
//! resume from what is on disk), and each evaluated cell is kept in `OUT/cells/*.json`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use cogmap_dataset::{Kind, MAP_OCCUPIED, SampleConfig, Split, sample_house};
use cogmap_models::nets::{Mapper, Model, Planner, Segmenter};
use cogmap_sim::category::Category;
use cogmap_sim::episode::{GoalKind, TargetSet, World};
use cogmap_sim::procgen::generate_split;
use cogmap_sim::viz::{free_space_image, rgb_image, semantic_image, upscale};
use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::batch::{mapper_batch, segmenter_batch};
use crate::draw::{paste, save_png};
use crate::error::{PretrainError, Result};
use crate::preset::{Preset, PretrainConfig, plan};
use crate::progress::Progress;
use crate::run::{CHECKPOINT_FILE, EpisodeOptions, ValConfig, harness_for, planner_setting, setting_episodes};
use crate::trainer::mix;

/// The study's configuration (`OUT/config.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ch4Config {
    /// The output directory.
    pub out: PathBuf,
    /// Setting 1: one house, the trained targets only (`dataset.sample.planner_targets`).
    pub setting1: PretrainConfig,
    /// Setting 2: several houses, every target.
    pub setting2: PretrainConfig,
    /// Setting 1's trained targets (the house's other targets are the new ones).
    pub trained_targets: Vec<Category>,
    /// Setting 2's new scenes.
    pub new_scenes: ValConfig,
    /// Episodes of every cell (count, step limit, seed, drawings per cell, temperature).
    pub episodes: EpisodeOptions,
    /// A mapper checkpoint (`cogmap pretrain mapper`) whose predictions are drawn.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mapper_checkpoint: Option<PathBuf>,
    /// A segmenter checkpoint (`cogmap pretrain segmenter`) whose predictions are drawn.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segmenter_checkpoint: Option<PathBuf>,
    /// Test houses of the mapper and segmenter figure.
    pub figure_houses: usize,
}

/// The usable targets of a house, in the simulator's order.
fn house_targets(split: Split, index: u64, sample: &SampleConfig) -> Result<Vec<Category>> {
    let world = World::new(generate_split(split, index)?)?;
    Ok(world.targets_for(GoalKind::BestViews, &sample.camera()))
}

/// The study writing into `out`: setting 2 is the quick planner preset; setting 1 trains in the
/// first training house with at least 4 targets on every other one of them.
pub fn plan_ch4(out: &Path) -> Result<Ch4Config> {
    let quiet = EpisodeOptions { count: 0, draw: 0, ..EpisodeOptions::default() };
    let s2 = plan(Kind::Planner, Preset::Quick, &out.join("setting2"));
    let mut setting2 = PretrainConfig { dataset: Some(s2.dataset), run: s2.run };
    setting2.run.episodes = quiet.clone();
    setting2.run.test = ValConfig { houses: 0, ..ValConfig::test() };

    let s1 = plan(Kind::Planner, Preset::Quick, &out.join("setting1"));
    let mut dataset = s1.dataset;
    let mut house = 0;
    let mut targets = house_targets(dataset.split, house, &dataset.sample)?;
    while targets.len() < 4 && house < 50 {
        house += 1;
        targets = house_targets(dataset.split, house, &dataset.sample)?;
    }
    let trained: Vec<Category> = targets.iter().copied().step_by(2).collect();
    dataset.first_house = house;
    dataset.houses = 1;
    dataset.samples_per_house = 6000;
    dataset.sample.planner_targets = TargetSet::Only(trained.clone());
    let mut run = s1.run;
    run.train.steps = 800;
    run.train.eval_every = 200;
    run.train.checkpoint_every = 200;
    // validation: new states of the trained house and targets
    run.val =
        ValConfig { houses: 1, first_house: house, split: dataset.split, samples_per_house: 300, seed: 1_000_019 };
    run.test = ValConfig { houses: 0, ..ValConfig::test() };
    run.episodes = quiet;
    Ok(Ch4Config {
        out: out.to_path_buf(),
        setting1: PretrainConfig { dataset: Some(dataset), run },
        setting2,
        trained_targets: trained,
        new_scenes: ValConfig { houses: 10, ..ValConfig::test() },
        episodes: EpisodeOptions { count: 60, draw: 2, ..EpisodeOptions::default() },
        mapper_checkpoint: None,
        segmenter_checkpoint: None,
        figure_houses: 3,
    })
}

impl Ch4Config {
    /// The config moved to `out` (both settings go along).
    pub fn with_out(mut self, out: &Path) -> Self {
        self.setting1 = self.setting1.with_out(&out.join("setting1"));
        self.setting2 = self.setting2.with_out(&out.join("setting2"));
        self.out = out.to_path_buf();
        self
    }

    /// What can be checked before anything is written.
    pub fn check(&self) -> Result<()> {
        self.setting1.check()?;
        self.setting2.check()?;
        self.episodes.validate()?;
        if self.episodes.count == 0 || self.trained_targets.is_empty() || self.new_scenes.houses == 0 {
            return Err(PretrainError::Config(
                "ch4 needs episodes, trained targets and new-scene houses (each at least 1)".into(),
            ));
        }
        for (what, c) in [("setting1", &self.setting1), ("setting2", &self.setting2)] {
            if c.dataset.is_none() {
                return Err(PretrainError::Config(format!("ch4's {what} must be a pipeline with a dataset")));
            }
        }
        Ok(())
    }

    /// Runs the study (resuming what is done) and returns its result (also `OUT/result.json`).
    pub fn run(&self, progress: &mut dyn Progress) -> Result<Value> {
        self.check()?;
        let started = std::time::Instant::now();
        let mut settings = serde_json::Map::new();
        for (name, c) in [("setting1", &self.setting1), ("setting2", &self.setting2)] {
            tracing::info!(setting = name, "training");
            settings.insert(name.into(), c.run(progress)?);
        }
        let device = Device::Cpu;
        let load = |c: &PretrainConfig| -> Result<Model<Planner>> {
            Ok(Model::<Planner>::from_checkpoint(&c.run.out.join(CHECKPOINT_FILE), &device)?.0)
        };
        let (p1, p2) = (load(&self.setting1)?, load(&self.setting2)?);
        let mut cells = serde_json::Map::new();
        for cell in self.cells() {
            let net = if cell.setting == 1 { &p1 } else { &p2 };
            let value = self.cell(&cell, &net.net, &device, progress)?;
            cells.insert(cell.name.to_string(), value);
        }
        let figures = self.out.join("figures");
        let mut drawn = Vec::new();
        if let Some(p) = self.prediction_figure(&figures, &device)? {
            drawn.push(p);
        }
        let tables = tables_md(&cells, &self.trained_targets);
        let path = self.out.join("tables.md");
        cogmap_fs::write_atomic(&path, tables.as_bytes()).map_err(|source| PretrainError::Io { path, source })?;
        let result = json!({
            "cells": cells,
            "settings": settings,
            "trained_targets": self.trained_targets.iter().map(|c| c.name()).collect::<Vec<_>>(),
            "figures": drawn,
            "seconds": (started.elapsed().as_secs_f64() * 10.0).round() / 10.0,
        });
        write_json(&self.out.join("result.json"), &result)?;
        Ok(result)
    }

    fn cells(&self) -> Vec<Cell> {
        let s1 = self.setting1.dataset.as_ref().map(|d| (d.split, d.house_indices().collect::<Vec<_>>()));
        let s2 = self.setting2.dataset.as_ref().map(|d| (d.split, d.house_indices().collect::<Vec<_>>()));
        let (s1, s2) = (s1.unwrap_or((Split::Train, vec![0])), s2.unwrap_or((Split::Train, vec![0])));
        let trained = TargetSet::Only(self.trained_targets.clone());
        let new = TargetSet::Except(self.trained_targets.clone());
        // setting 2's new scenes first: the headline cell is measured first when a run is cut short
        vec![
            Cell {
                name: "s2_new_scenes",
                setting: 2,
                split: self.new_scenes.split,
                houses: self.new_scenes.house_indices(),
                targets: TargetSet::Any,
            },
            Cell { name: "s2_trained_scenes", setting: 2, split: s2.0, houses: s2.1, targets: TargetSet::Any },
            Cell { name: "s1_new_targets", setting: 1, split: s1.0, houses: s1.1.clone(), targets: new },
            Cell { name: "s1_trained_targets", setting: 1, split: s1.0, houses: s1.1, targets: trained },
        ]
    }

    /// One cell's episodes (kept in `OUT/cells/NAME.json`; a later run reads it back).
    fn cell(&self, cell: &Cell, net: &Planner, device: &Device, progress: &mut dyn Progress) -> Result<Value> {
        let path = self.out.join("cells").join(format!("{}.json", cell.name));
        if let Ok(text) = std::fs::read_to_string(&path)
            && let Ok(v) = serde_json::from_str::<Value>(&text)
        {
            return Ok(v);
        }
        let spec = match cell.setting {
            1 => self.setting1.dataset.as_ref(),
            _ => self.setting2.dataset.as_ref(),
        }
        .ok_or_else(|| PretrainError::Config("a setting without a dataset".into()))?;
        let seed =
            mix(self.episodes.seed, cell.name.bytes().fold(7u64, |h, b| h.wrapping_mul(31).wrapping_add(u64::from(b))));
        let (worlds, specs) = setting_episodes(cell.split, &cell.houses, self.episodes.count, seed)?;
        let harness = harness_for(&worlds, spec, &self.episodes, cell.targets.clone());
        let (summary, records) = planner_setting(net, &harness, (cell.name, &specs), &self.episodes, device, progress)?;
        let mut files = Vec::new();
        for (i, r) in records.iter().take(self.episodes.draw).enumerate() {
            let file = format!("value_map_{}_{i}.png", cell.name);
            let world = worlds.get(r.house.index).ok_or_else(|| PretrainError::Config("no house to draw".into()))?;
            crate::figure::draw_episode(net, world, r, device, &self.out.join("figures").join(&file))?;
            files.push(json!({ "file": file, "target": r.target.name(), "success": r.success, "steps": r.length,
                "min_steps": r.min_steps, "house": r.house.split_index }));
        }
        let mut v = summary;
        if let Some(obj) = v.as_object_mut() {
            obj.insert("figures".into(), json!(files));
            obj.insert("split".into(), json!(cell.split));
            obj.insert("houses".into(), json!(cell.houses));
        }
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|source| PretrainError::Io { path: dir.to_path_buf(), source })?;
        }
        write_json(&path, &v)?;
        Ok(v)
    }

    /// Figs. 3.9/3.10: per test house, the 4 cross-views, the mapper's free-space map beside the
    /// ground truth, and the front view's segmentation beside the ground truth.
    fn prediction_figure(&self, dir: &Path, device: &Device) -> Result<Option<Value>> {
        if self.mapper_checkpoint.is_none() && self.segmenter_checkpoint.is_none() {
            return Ok(None);
        }
        let mapper = self
            .mapper_checkpoint
            .as_ref()
            .map(|p| Model::<Mapper>::from_checkpoint(p, device))
            .transpose()?
            .map(|m| m.0);
        let segmenter = self
            .segmenter_checkpoint
            .as_ref()
            .map(|p| Model::<Segmenter>::from_checkpoint(p, device))
            .transpose()?
            .map(|m| m.0);
        let sample = SampleConfig::default();
        let (zoom_map, zoom_img) = (4u32, 2u32);
        let (h, m) = (sample.image_size as u32, sample.map_cells as u32);
        let pad = 6u32;
        let tile = (h * zoom_img).max(m * zoom_map);
        let columns = 4 + 2 + 2;
        let rows = self.figure_houses as u32;
        let mut img =
            RgbImage::from_pixel(columns * (tile + pad) + pad, rows * (tile + pad) + pad, Rgb([255, 255, 255]));
        for row in 0..self.figure_houses {
            let y = pad + row as u32 * (tile + pad);
            let x_of = |c: u32| pad + c * (tile + pad);
            let house = row as u64;
            let ms = sample_house(Kind::Mapper, Split::Test, house, 1, 3, &sample)?.into_mapper()?;
            let view = 3 * (h * h) as usize;
            for v in 0..4 {
                let chw = &ms.views[v * view..(v + 1) * view];
                let mut rgb = vec![0u8; view];
                for (p, px) in rgb.chunks_exact_mut(3).enumerate() {
                    for (c, value) in px.iter_mut().enumerate() {
                        *value = chw[c * (h * h) as usize + p];
                    }
                }
                paste(&mut img, &upscale(&rgb_image(h as usize, h as usize, &rgb), zoom_img), x_of(v as u32), y);
            }
            let occupied = |labels: &[u8]| labels.iter().map(|&l| u8::from(l == MAP_OCCUPIED)).collect::<Vec<u8>>();
            let truth = occupied(&ms.maps);
            paste(&mut img, &upscale(&free_space_image(m as usize, &truth), zoom_map), x_of(4), y);
            if let Some(net) = &mapper {
                let (x, _) = mapper_batch(&ms, &[0], &[false], device)?;
                let pred = argmax_plane(&net.net.forward_t(&x, false)?)?;
                paste(&mut img, &upscale(&free_space_image(m as usize, &occupied(&pred)), zoom_map), x_of(5), y);
            }
            let ss = sample_house(Kind::Segmenter, Split::Test, house, 1, 3, &sample)?.into_segmenter()?;
            let side = ss.image_size;
            paste(&mut img, &upscale(&semantic_image(side, side, &ss.labels), zoom_img), x_of(6), y);
            if let Some(net) = &segmenter {
                let (x, _) = segmenter_batch(&ss, &[0], &[false], device)?;
                let pred = argmax_plane(&net.net.forward_t(&x, false)?)?;
                paste(&mut img, &upscale(&semantic_image(side, side, &pred), zoom_img), x_of(7), y);
            }
        }
        let file = "mapper_segmenter.png";
        save_png(&img, &dir.join(file))?;
        Ok(Some(json!({
            "file": file,
            "columns": ["front", "right", "back", "left", "free space (truth)", "free space (mapper)",
                "segmentation of front (truth)", "segmentation of front (segmenter)"],
            "houses": (0..self.figure_houses).collect::<Vec<_>>(),
            "split": "test",
        })))
    }
}

/// The arg-max class of each pixel of a (1, K, H, W) logit tensor, row-major.
fn argmax_plane(logits: &Tensor) -> Result<Vec<u8>> {
    let a = logits.argmax(1)?.flatten_all()?.to_vec1::<u32>()?;
    Ok(a.into_iter().map(|v| u8::try_from(v).unwrap_or(u8::MAX)).collect())
}

/// One evaluated cell of the tables.
struct Cell {
    name: &'static str,
    setting: u8,
    split: Split,
    houses: Vec<u64>,
    targets: TargetSet,
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|source| PretrainError::Io { path: dir.to_path_buf(), source })?;
    }
    let bytes =
        serde_json::to_vec_pretty(value).map_err(|source| PretrainError::Json { path: path.to_path_buf(), source })?;
    cogmap_fs::write_atomic(path, &bytes).map_err(|source| PretrainError::Io { path: path.to_path_buf(), source })
}

/// `12.5% [5.4, 26.1]` from a cell's rate and interval keys.
fn rate(cell: &Value, key: &str) -> String {
    let r = cell.get(key).and_then(Value::as_f64).unwrap_or(f64::NAN);
    let ci = cell.get(format!("{key}_ci")).and_then(Value::as_array);
    let bound = |i: usize| ci.and_then(|c| c.get(i)).and_then(Value::as_f64).unwrap_or(f64::NAN) * 100.0;
    format!("{:.1}% [{:.1}, {:.1}]", r * 100.0, bound(0), bound(1))
}

fn num(cell: &Value, key: &str) -> String {
    format!("{:.1}", cell.get(key).and_then(Value::as_f64).unwrap_or(f64::NAN))
}

/// The two tables in Markdown, thesis figures beside cogmap's.
pub fn tables_md(cells: &serde_json::Map<String, Value>, trained: &[Category]) -> String {
    let null = Value::Null;
    let get = |k: &str| cells.get(k).unwrap_or(&null);
    let mut md = String::new();
    let table = |md: &mut String, title: &str, cols: [(&str, &str); 2], thesis: [[&str; 4]; 2]| {
        let _ = writeln!(md, "### {title}\n");
        let _ = writeln!(
            md,
            "| policy | {a}: success [95% CI] | {a}: avg length (successes) | {b}: success [95% CI] | {b}: avg length (successes) |",
            a = cols[0].0,
            b = cols[1].0
        );
        let _ = writeln!(md, "|---|---|---|---|---|");
        let (x, y) = (get(cols[0].1), get(cols[1].1));
        let row = |md: &mut String, name: &str, k: &str, len: &str, slen: &str| {
            let _ = writeln!(
                md,
                "| {name} | {} | {} ({}) | {} | {} ({}) |",
                rate(x, k),
                num(x, len),
                num(x, slen),
                rate(y, k),
                num(y, len),
                num(y, slen)
            );
        };
        row(md, "random", "random_success_rate", "random_average_length", "random_success_average_length");
        row(md, "planner, greedy", "success_rate", "average_length", "success_average_length");
        row(md, "planner, sampled", "sampled_success_rate", "sampled_average_length", "sampled_success_average_length");
        let _ = writeln!(
            md,
            "| thesis: random | {} | {} | {} | {} |",
            thesis[0][0], thesis[0][1], thesis[0][2], thesis[0][3]
        );
        let _ = writeln!(
            md,
            "| thesis: ours | {} | {} | {} | {} |",
            thesis[1][0], thesis[1][1], thesis[1][2], thesis[1][3]
        );
        let n = x.get("episodes").and_then(Value::as_u64).unwrap_or(0);
        let _ = writeln!(md, "\n{n} episodes per cell, 500-step limit, the same episodes for every policy.\n");
    };
    let names: Vec<&str> = trained.iter().map(|c| c.name()).collect();
    table(
        &mut md,
        &format!("Table 4-1, setting 1: one house, trained targets ({}) against its other targets", names.join(", ")),
        [("new targets", "s1_new_targets"), ("trained targets", "s1_trained_targets")],
        [["21.35%", "470.13", "21.35%", "480.32"], ["29.51%", "338.24", "100.0%", "34.27"]],
    );
    table(
        &mut md,
        "Table 4-2, setting 2: several houses, new (test) scenes against trained scenes",
        [("new scenes", "s2_new_scenes"), ("trained scenes", "s2_trained_scenes")],
        [["25.62%", "463.18", "21.46%", "433.45"], ["18.75%", "370.18", "99.0%", "25.58"]],
    );
    md
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn tables_show_every_policy_with_intervals() {
        let cell = json!({ "success_rate": 0.5, "success_rate_ci": [0.3, 0.7], "sampled_success_rate": 0.25,
            "sampled_success_rate_ci": [0.1, 0.4], "random_success_rate": 0.1, "random_success_rate_ci": [0.02, 0.3],
            "average_length": 250.0, "episodes": 20 });
        let mut cells = serde_json::Map::new();
        for k in ["s1_new_targets", "s1_trained_targets", "s2_new_scenes", "s2_trained_scenes"] {
            cells.insert(k.into(), cell.clone());
        }
        let md = tables_md(&cells, &[Category::ALL[0]]);
        assert!(md.contains("| planner, greedy | 50.0% [30.0, 70.0] | 250.0"), "{md}");
        assert!(md.contains("| random | 10.0% [2.0, 30.0]"), "{md}");
        assert!(md.contains("20 episodes per cell"));
        assert_eq!(md.matches("### Table 4-").count(), 2);
    }
}
