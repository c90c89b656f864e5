//! `cogmap calibrate-starts`: chooses the thesis-calibrated start law
//! ([`cogmap_sim::episode::StartRule::ThesisCalibrated`]) so that the uniformly random policy
//! succeeds within 1-5x the minimal steps as often as the thesis's does in new houses (Table 3-2
//! row a: [`THESIS_RANDOM`]).
//!
//! Every candidate law of a grid (geometric ratios and power-law exponents, each truncated at
//! every given maximal distance) runs the random policy on the same seeded episodes of the
//! calibration houses (the validation split by default), with the thesis's 1000-step limit and
//! best-view goals. The candidate whose largest gap to the thesis's row is smallest wins (ties:
//! the smaller sum of squared gaps, then the grid's order). It is then checked on other houses
//! (the test split) with its own episodes; the hard protocol runs on both for comparison.

use std::fmt::Write as _;

use cogmap_models::nets::PolicyConfig;
use cogmap_rollout::eval::{EvalConfig, EvalPolicy, EvalReport, MS_MULTIPLES, evaluate, load_houses};
use cogmap_sim::episode::{DistanceLaw, StartDistances, StartRule};
use cogmap_sim::procgen::Split;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use crate::error::{Context, Result, bail};

/// Table 3-2 a, new scenes: the random policy's success [%] within 1 to 5 times the minimal steps.
pub const THESIS_RANDOM: [f64; 5] = [9.2, 14.8, 18.8, 21.9, 25.6];

/// Houses and episodes of one stage of the calibration.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Houses {
    /// The split.
    pub split: Split,
    /// The first house's index in the split.
    pub first: u64,
    /// Houses `first..first + houses`.
    pub houses: u64,
    /// Episodes per house.
    pub episodes_per_house: usize,
    /// Seed of the episodes and of the random policy.
    pub seed: u64,
}

/// What `cogmap calibrate-starts` does.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrateOptions {
    /// The houses the law is chosen on.
    pub fit: Houses,
    /// The houses the chosen law is checked on.
    pub check: Option<Houses>,
    /// Steps after which an episode fails (the thesis's 1000).
    pub max_steps: u32,
    /// The camera's side in pixels (it decides the best-view goals).
    pub image_size: usize,
    /// The hard protocol's minimal start distance (for the comparison rows).
    pub min_distance: u32,
    /// The geometric ratios tried.
    pub ratios: Vec<f64>,
    /// The power-law exponents tried.
    pub exponents: Vec<f64>,
    /// The truncations tried.
    pub max_distances: Vec<u32>,
}

impl CalibrateOptions {
    /// The documented calibration: 100 validation houses x 30 episodes to fit, 200 test houses x 15
    /// episodes to check, ratios 0.20-0.98 by 0.02, exponents 0.5-4.0 by 0.1, truncated at 30 or 60.
    pub fn standard() -> Self {
        Self {
            fit: Houses { split: Split::Val, first: 0, houses: 100, episodes_per_house: 30, seed: 11 },
            check: Some(Houses { split: Split::Test, first: 0, houses: 200, episodes_per_house: 15, seed: 12 }),
            max_steps: 1000,
            image_size: 64,
            min_distance: 5,
            ratios: (0..=39).map(|i| f64::from(20 + 2 * i) / 100.0).collect(),
            exponents: (0..=35).map(|i| f64::from(5 + i) / 10.0).collect(),
            max_distances: vec![30, 60],
        }
    }

    /// The candidate laws, in grid order.
    pub fn candidates(&self) -> Vec<StartDistances> {
        let mut out = Vec::new();
        for &max_distance in &self.max_distances {
            let laws = self.ratios.iter().map(|&p| (DistanceLaw::Geometric, p));
            let laws = laws.chain(self.exponents.iter().map(|&p| (DistanceLaw::PowerLaw, p)));
            out.extend(laws.map(|(law, parameter)| StartDistances { law, parameter, max_distance }));
        }
        out
    }
}

/// One candidate's figures on the calibration houses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// The law.
    pub distances: StartDistances,
    /// The random policy's success [%] within 1 to 5 times the minimal steps.
    pub success_within_ms: [f64; 5],
    /// The largest gap to [`THESIS_RANDOM`], in points.
    pub max_gap: f64,
    /// The sum of the squared gaps.
    pub squared_gaps: f64,
}

impl Candidate {
    fn of(distances: StartDistances, report: &EvalReport) -> Self {
        let success_within_ms = report.success_within_ms.map(|v| 100.0 * v);
        let gaps = success_within_ms.iter().zip(THESIS_RANDOM).map(|(a, b)| a - b);
        let max_gap = gaps.clone().fold(0.0f64, |m, g| m.max(g.abs()));
        let squared_gaps = gaps.map(|g| g * g).sum();
        Self { distances, success_within_ms, max_gap, squared_gaps }
    }
}

/// The random policy under one protocol on one stage's houses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// `hard` or `thesis_calibrated`.
    pub protocol: String,
    /// The houses.
    pub houses: Houses,
    /// The figures, with their intervals.
    pub report: EvalReport,
}

/// What the calibration found.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// What was run.
    pub options: CalibrateOptions,
    /// The chosen law.
    pub chosen: StartDistances,
    /// Every candidate, in grid order.
    pub candidates: Vec<Candidate>,
    /// The random policy: the chosen law and the hard protocol, on the calibration houses and
    /// then on the check houses.
    pub rows: Vec<Row>,
}

/// Runs the calibration (a progress bar per stage on stderr).
pub fn calibrate(opts: &CalibrateOptions) -> Result<Calibration> {
    let candidates = opts.candidates();
    if candidates.is_empty() {
        bail!("calibrate-starts: the grid is empty (give ratios or exponents, and max distances)");
    }
    if let Some(bad) = candidates.iter().find_map(|c| c.validate().err()) {
        bail!("calibrate-starts: {bad}");
    }
    let policy = PolicyConfig { image_size: opts.image_size, ..PolicyConfig::small() };
    let run = |worlds: &_, houses: &Houses, start: StartRule| {
        let cfg = EvalConfig {
            episodes_per_house: houses.episodes_per_house,
            max_steps: opts.max_steps,
            min_distance: opts.min_distance,
            start,
            seed: houses.seed,
            ..EvalConfig::default()
        };
        evaluate(&EvalPolicy::Random, &policy, worlds, &cfg).map(|(r, _)| r).context("evaluating the random policy")
    };
    let fit_worlds = load(&opts.fit)?;
    let bar = bar(candidates.len() as u64, "fitting");
    let mut fitted = Vec::with_capacity(candidates.len());
    for c in candidates {
        let report = run(&fit_worlds, &opts.fit, StartRule::ThesisCalibrated(c))?;
        fitted.push(Candidate::of(c, &report));
        bar.inc(1);
    }
    bar.finish();
    let best = fitted
        .iter()
        .min_by(|a, b| a.max_gap.total_cmp(&b.max_gap).then(a.squared_gaps.total_cmp(&b.squared_gaps)))
        .context("no candidate")?;
    let chosen = best.distances;
    tracing::info!(?chosen, max_gap = best.max_gap, "chose the start law");
    let mut rows = Vec::new();
    let stages: Vec<&Houses> = std::iter::once(&opts.fit).chain(opts.check.as_ref()).collect();
    for houses in stages {
        let worlds = if *houses == opts.fit { fit_worlds.clone() } else { load(houses)? };
        for start in [StartRule::ThesisCalibrated(chosen), StartRule::Hard] {
            let report = run(&worlds, houses, start)?;
            rows.push(Row { protocol: start.name().into(), houses: *houses, report });
        }
    }
    Ok(Calibration { options: opts.clone(), chosen, candidates: fitted, rows })
}

fn load(h: &Houses) -> Result<Vec<std::sync::Arc<cogmap_sim::episode::World>>> {
    load_houses(h.split, h.first, h.houses).with_context(|| format!("generating the {} houses", h.split.name()))
}

fn bar(total: u64, prefix: &'static str) -> ProgressBar {
    let bar = ProgressBar::new(total);
    let style = ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} ({elapsed} < {eta})")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(prefix);
    bar
}

impl Calibration {
    /// Writes `dir/calibration.json` (everything, every candidate) and `dir/calibration.md` (the
    /// table).
    pub fn write(&self, dir: &std::path::Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let json = serde_json::to_vec_pretty(self).context("encoding the calibration")?;
        for (name, bytes) in [("calibration.json", json), ("calibration.md", self.table().into_bytes())] {
            let path = dir.join(name);
            cogmap_fs::write_atomic(&path, &bytes).with_context(|| format!("writing {}", path.display()))?;
        }
        Ok(())
    }

    /// The result as a Markdown table: the random policy's success within each multiple with its
    /// 95% interval, per protocol and houses, and the thesis's row.
    pub fn table(&self) -> String {
        let mut md = String::from("| protocol | houses | episodes |");
        for k in MS_MULTIPLES {
            let _ = write!(md, " {k} x ms |");
        }
        md.push_str(" SPL |\n|---|---|---|");
        md.push_str(&"---|".repeat(MS_MULTIPLES.len() + 1));
        md.push('\n');
        for r in &self.rows {
            let h = &r.houses;
            let _ = write!(
                md,
                "| {} | {} {}..{} | {} |",
                r.protocol,
                h.split.name(),
                h.first,
                h.first + h.houses,
                r.report.episodes
            );
            for (v, ci) in r.report.success_within_ms.iter().zip(&r.report.success_within_ms_ci) {
                let _ = write!(md, " {:.1} [{:.1}, {:.1}] |", 100.0 * v, 100.0 * ci.lo, 100.0 * ci.hi);
            }
            let _ = writeln!(md, " {:.3} [{:.3}, {:.3}] |", r.report.spl, r.report.spl_ci.lo, r.report.spl_ci.hi);
        }
        md.push_str("| thesis, Table 3-2 a (new scenes) | | |");
        for v in THESIS_RANDOM {
            let _ = write!(md, " {v:.1} |");
        }
        md.push_str(" |\n");
        md
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn tiny() -> CalibrateOptions {
        CalibrateOptions {
            fit: Houses { split: Split::Val, first: 0, houses: 1, episodes_per_house: 6, seed: 1 },
            check: Some(Houses { split: Split::Test, first: 0, houses: 1, episodes_per_house: 4, seed: 2 }),
            max_steps: 60,
            image_size: 16,
            min_distance: 5,
            ratios: vec![0.3, 0.9],
            exponents: vec![2.0],
            max_distances: vec![10],
        }
    }

    #[test]
    fn a_tiny_calibration_picks_the_closest_candidate_and_checks_it() {
        let c = calibrate(&tiny()).unwrap();
        assert_eq!(c.candidates.len(), 3);
        let best = c.candidates.iter().map(|x| x.max_gap).fold(f64::INFINITY, f64::min);
        let chosen = c.candidates.iter().find(|x| x.distances == c.chosen).unwrap();
        assert_eq!(chosen.max_gap, best);
        let names: Vec<(&str, Split, usize)> =
            c.rows.iter().map(|r| (r.protocol.as_str(), r.houses.split, r.report.episodes)).collect();
        assert_eq!(
            names,
            vec![
                ("thesis_calibrated", Split::Val, 6),
                ("hard", Split::Val, 6),
                ("thesis_calibrated", Split::Test, 4),
                ("hard", Split::Test, 4)
            ]
        );
        // the calibrated starts are no farther than 10 steps; the hard ones at least 5
        assert!(c.rows[0].report.average_min_steps <= 10.0 && c.rows[1].report.average_min_steps >= 5.0);
        assert_eq!(calibrate(&tiny()).unwrap(), c, "seeded");
        let table = c.table();
        assert_eq!(table.lines().count(), 2 + 4 + 1, "{table}");
        assert!(table.contains("| thesis_calibrated | val 0..1 | 6 |") && table.contains(" 25.6 |"), "{table}");
    }

    #[test]
    fn the_standard_grid_and_bad_grids() {
        let s = CalibrateOptions::standard();
        assert_eq!(s.candidates().len(), (40 + 36) * 2);
        assert_eq!((s.fit.split, s.check.map(|c| c.split), s.max_steps), (Split::Val, Some(Split::Test), 1000));
        let empty = CalibrateOptions { ratios: vec![], exponents: vec![], ..tiny() };
        assert!(calibrate(&empty).unwrap_err().to_string().contains("empty"));
        let bad = CalibrateOptions { ratios: vec![1.5], ..tiny() };
        assert!(calibrate(&bad).unwrap_err().to_string().contains("parameter"));
    }
}
