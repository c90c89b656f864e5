//! `DIR/tables.md` of a training run: the evaluation after training as Markdown tables, one per
//! protocol and group, with the trained policy (greedy and sampling) and the random baseline:
//! success within 1-5x the minimal steps, the success rate and SPL, each with its 95% interval.

use std::fmt::Write as _;

use cogmap_rollout::eval::{EvalReport, Interval, MS_MULTIPLES};
use cogmap_sim::episode::StartRule;

use crate::train::{GroupReport, Summary};

/// A percentage with its interval: `12.0 [8.1, 17.3]`.
pub fn percent(v: f64, ci: Interval) -> String {
    format!("{:.1} [{:.1}, {:.1}]", 100.0 * v, 100.0 * ci.lo, 100.0 * ci.hi)
}

/// What a protocol's starts are, in words.
pub fn describe(g: &GroupReport) -> String {
    let start = match g.start {
        StartRule::Hard => "starts uniformly anywhere at least `min_distance` steps from the goals".to_string(),
        StartRule::ThesisCalibrated(d) => format!(
            "start distance drawn from a {:?} law, parameter {}, up to {} steps",
            d.law, d.parameter, d.max_distance
        ),
    };
    if g.max_steps == 0 { start } else { format!("{start}; {} steps at most", g.max_steps) }
}

/// The rows of one group: greedy, sampling, random.
pub fn group_table(g: &GroupReport) -> String {
    let mut md = String::from("| policy |");
    for k in MS_MULTIPLES {
        let _ = write!(md, " {k} x ms |");
    }
    md.push_str(" success | SPL | average length | episodes |\n|---|");
    md.push_str(&"---|".repeat(MS_MULTIPLES.len() + 4));
    md.push('\n');
    let rows: [(&str, &EvalReport); 3] =
        [("trained, greedy", &g.trained), ("trained, sampling", &g.trained_sampled), ("random", &g.random)];
    for (label, r) in rows {
        let _ = write!(md, "| {label} |");
        for (v, ci) in r.success_within_ms.iter().zip(&r.success_within_ms_ci) {
            let _ = write!(md, " {} |", percent(*v, *ci));
        }
        let _ = writeln!(
            md,
            " {} | {:.3} [{:.3}, {:.3}] | {:.1} | {} |",
            percent(r.success_rate, r.success_rate_ci),
            r.spl,
            r.spl_ci.lo,
            r.spl_ci.hi,
            r.average_length,
            r.episodes
        );
    }
    md
}

/// The run's tables: every group under every protocol, in the summary's order.
pub fn run_tables(s: &Summary) -> String {
    let mut md = format!(
        "# {} after {} frames\n\nSuccess rates [%] within n times the minimal steps (n x ms), the success rate \
         [%] and SPL, each with its 95% interval (Wilson for rates, normal for SPL).\n",
        s.preset, s.total_frames
    );
    for g in &s.evaluations {
        let _ = write!(
            md,
            "\n## {} — {} protocol\n\n{} houses of the {} split; {}.\n\n",
            g.name,
            g.protocol,
            g.houses.len(),
            g.split.name(),
            describe(g)
        );
        md.push_str(&group_table(g));
    }
    md
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use cogmap_sim::episode::TargetSet;
    use cogmap_sim::procgen::Split;

    #[test]
    fn tables_name_every_protocol_and_group_with_intervals() {
        let report = EvalReport {
            success_within_ms: [0.1, 0.2, 0.3, 0.4, 0.5],
            success_within_ms_ci: [Interval { lo: 0.05, hi: 0.15 }; 5],
            success_rate: 0.6,
            spl: 0.25,
            episodes: 100,
            ..EvalReport::default()
        };
        let group = |protocol: &str, start| GroupReport {
            name: "new_houses".into(),
            protocol: protocol.into(),
            start,
            max_steps: 1000,
            split: Split::Test,
            houses: vec![0, 1],
            targets: TargetSet::Any,
            trained: report.clone(),
            trained_sampled: report.clone(),
            random: report.clone(),
        };
        let s = Summary {
            preset: "quick".into(),
            transport: "ipc".into(),
            envs: "local".into(),
            representation: "ground_truth".into(),
            actors: 1,
            train_houses: vec![0],
            test_houses: 2,
            trained: report.clone(),
            trained_sampled: report.clone(),
            random: report.clone(),
            evaluations: vec![group("hard", StartRule::Hard), group("thesis_calibrated", StartRule::THESIS)],
            total_frames: 5,
            total_updates: 1,
            train_seconds: 1.0,
            wall_seconds: 2.0,
        };
        let md = run_tables(&s);
        assert!(md.contains("## new_houses — hard protocol") && md.contains("## new_houses — thesis_calibrated"));
        assert!(md.contains("| trained, sampling | 10.0 [5.0, 15.0] |"), "{md}");
        assert!(md.contains("| 0.250 [0.000, 0.000] | 0.0 | 100 |"), "{md}");
        assert!(md.contains("Geometric law") && md.contains("1000 steps at most"), "{md}");
    }
}
