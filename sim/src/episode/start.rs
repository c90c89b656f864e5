//! Where an episode starts: the rule that draws the start state by its oracle distance to the
//! nearest goal ([`StartRule`]).
//!
//! cogmap's own rule ([`StartRule::Hard`]) starts anywhere in the house at least `min_distance`
//! steps away. The thesis's episodes start much nearer their goals (its random policy succeeds
//! within the minimal steps in 9.2% of them, Table 3-2 a), so [`StartRule::ThesisCalibrated`]
//! draws the distance first, from a truncated law ([`StartDistances`]) whose parameters were
//! chosen on validation houses to reproduce that row (`cogmap calibrate-starts`,
//! docs/experiments/eval-protocols.md).

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::nav::State;

/// How an episode's start state is drawn.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StartRule {
    /// Uniformly among the free states at oracle distance at least `max(min_distance, 1)`, or
    /// among the farthest reachable ones when none is that far (cogmap's harder protocol).
    #[default]
    Hard,
    /// A distance drawn from the law, then a start uniformly among the free states at that
    /// distance (at the nearest distance there is, the smaller on a tie, when none is that far);
    /// `min_distance` is not used.
    ThesisCalibrated(StartDistances),
}

impl StartRule {
    /// The thesis-calibrated rule with [`StartDistances::THESIS`].
    pub const THESIS: StartRule = StartRule::ThesisCalibrated(StartDistances::THESIS);

    /// A short name: `hard` or `thesis_calibrated`.
    pub fn name(&self) -> &'static str {
        match self {
            StartRule::Hard => "hard",
            StartRule::ThesisCalibrated(_) => "thesis_calibrated",
        }
    }

    /// Refuses a law no episode can draw from.
    pub fn validate(&self) -> Result<(), String> {
        match self {
            StartRule::Hard => Ok(()),
            StartRule::ThesisCalibrated(d) => d.validate(),
        }
    }

    /// One start and its distance from `reachable` (every free state that reaches a goal, with its
    /// oracle distance, in a fixed order), drawn with `rng`; `None` when no state is at distance
    /// 1 or more.
    pub fn draw(&self, reachable: &[(State, u32)], min_distance: u32, rng: &mut impl Rng) -> Option<(State, u32)> {
        let pool = match self {
            StartRule::Hard => hard_pool(reachable, min_distance),
            StartRule::ThesisCalibrated(law) => {
                let want = law.sample(rng);
                let d = nearest_distance(reachable, want)?;
                reachable.iter().copied().filter(|&(_, e)| e == d).collect()
            }
        };
        if pool.is_empty() {
            return None;
        }
        Some(pool[rng.random_range(0..pool.len())])
    }
}

/// The hard rule's candidates: the states at distance `max(min_distance, 1)` or more, else the
/// farthest ones (none if every state is a goal).
fn hard_pool(reachable: &[(State, u32)], min_distance: u32) -> Vec<(State, u32)> {
    let far = min_distance.max(1);
    let pool: Vec<(State, u32)> = reachable.iter().copied().filter(|&(_, d)| d >= far).collect();
    if !pool.is_empty() {
        return pool;
    }
    let max = reachable.iter().map(|&(_, d)| d).max().unwrap_or(0);
    if max == 0 {
        return Vec::new();
    }
    reachable.iter().copied().filter(|&(_, d)| d == max).collect()
}

/// The distance of 1 or more in `reachable` nearest to `want` (the smaller on a tie).
pub fn nearest_distance(reachable: &[(State, u32)], want: u32) -> Option<u32> {
    reachable.iter().map(|&(_, d)| d).filter(|&d| d >= 1).min_by_key(|&d| (d.abs_diff(want), d))
}

/// The shape of [`StartDistances`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DistanceLaw {
    /// `P(d) ∝ parameter^(d - 1)`: each step farther is `parameter` times as likely.
    Geometric,
    /// `P(d) ∝ d^(-parameter)`: a heavier tail than the geometric law.
    PowerLaw,
}

/// A law over the start's oracle distance `d` in `1..=max_distance`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartDistances {
    /// The law's shape.
    pub law: DistanceLaw,
    /// The geometric ratio (in (0, 1]) or the power law's exponent (0 or more).
    pub parameter: f64,
    /// The largest distance drawn.
    pub max_distance: u32,
}

impl StartDistances {
    /// The law `cogmap calibrate-starts` chose on the validation houses (see
    /// docs/experiments/eval-protocols.md).
    pub const THESIS: StartDistances =
        StartDistances { law: DistanceLaw::Geometric, parameter: 0.56, max_distance: 30 };

    /// Refuses parameters that give no distribution.
    pub fn validate(&self) -> Result<(), String> {
        let ok = match self.law {
            DistanceLaw::Geometric => self.parameter > 0.0 && self.parameter <= 1.0,
            DistanceLaw::PowerLaw => self.parameter.is_finite() && self.parameter >= 0.0,
        };
        if !ok {
            return Err(format!(
                "start distances: parameter {} is out of range for {:?} (geometric: (0, 1], power law: >= 0)",
                self.parameter, self.law
            ));
        }
        if self.max_distance == 0 {
            return Err("start distances: max_distance must be at least 1".into());
        }
        Ok(())
    }

    /// The probability of each distance, `d = 1` first (empty for a law that fails `validate`).
    pub fn probabilities(&self) -> Vec<f64> {
        if self.validate().is_err() {
            return Vec::new();
        }
        let weight = |d: u32| match self.law {
            DistanceLaw::Geometric => self.parameter.powi(d as i32 - 1),
            DistanceLaw::PowerLaw => f64::from(d).powf(-self.parameter),
        };
        let w: Vec<f64> = (1..=self.max_distance).map(weight).collect();
        let total: f64 = w.iter().sum();
        w.into_iter().map(|x| x / total).collect()
    }

    /// One distance in `1..=max_distance` (1 for a law that fails `validate`).
    pub fn sample(&self, rng: &mut impl Rng) -> u32 {
        let p = self.probabilities();
        let u: f64 = rng.random();
        let mut acc = 0.0;
        for (i, &q) in p.iter().enumerate() {
            acc += q;
            if u < acc {
                return i as u32 + 1;
            }
        }
        p.len().max(1) as u32
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn law(law: DistanceLaw, parameter: f64, max_distance: u32) -> StartDistances {
        StartDistances { law, parameter, max_distance }
    }

    #[test]
    fn probabilities_follow_their_laws() {
        let g = law(DistanceLaw::Geometric, 0.5, 3).probabilities();
        let want = [4.0 / 7.0, 2.0 / 7.0, 1.0 / 7.0];
        assert!(g.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12), "{g:?}");
        let p = law(DistanceLaw::PowerLaw, 2.0, 2).probabilities();
        assert!((p[0] - 0.8).abs() < 1e-12 && (p[1] - 0.2).abs() < 1e-12, "{p:?}");
        let flat = law(DistanceLaw::PowerLaw, 0.0, 4).probabilities();
        assert!(flat.iter().all(|&x| (x - 0.25).abs() < 1e-12));
        assert!(StartDistances::THESIS.validate().is_ok());
    }

    #[test]
    fn bad_laws_are_refused() {
        for bad in [
            law(DistanceLaw::Geometric, 0.0, 5),
            law(DistanceLaw::Geometric, 1.5, 5),
            law(DistanceLaw::Geometric, f64::NAN, 5),
            law(DistanceLaw::PowerLaw, -1.0, 5),
            law(DistanceLaw::PowerLaw, f64::INFINITY, 5),
            law(DistanceLaw::PowerLaw, 1.0, 0),
        ] {
            assert!(StartRule::ThesisCalibrated(bad).validate().is_err(), "{bad:?}");
            assert!(bad.probabilities().is_empty());
        }
        assert!(StartRule::Hard.validate().is_ok());
    }

    #[test]
    fn samples_match_the_probabilities_and_are_seeded() {
        let l = law(DistanceLaw::Geometric, 0.6, 8);
        let p = l.probabilities();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 20_000;
        let mut counts = vec![0usize; 8];
        for _ in 0..n {
            let d = l.sample(&mut rng);
            assert!((1..=8).contains(&d));
            counts[d as usize - 1] += 1;
        }
        for (c, q) in counts.iter().zip(&p) {
            let f = *c as f64 / n as f64;
            assert!((f - q).abs() < 0.015, "{counts:?} against {p:?}");
        }
        let draws = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..50).map(|_| l.sample(&mut rng)).collect::<Vec<_>>()
        };
        assert_eq!(draws(9), draws(9));
        assert_ne!(draws(9), draws(10));
    }

    fn st(x: i32) -> State {
        State { x, y: 0, heading: 0 }
    }

    #[test]
    fn the_nearest_distance_falls_back_to_the_smaller_on_a_tie() {
        // distances 0 (a goal), 1, 2, 5, 5 and 9
        let r: Vec<(State, u32)> = [0, 1, 2, 5, 5, 9].iter().enumerate().map(|(i, &d)| (st(i as i32), d)).collect();
        assert_eq!(nearest_distance(&r, 2), Some(2));
        assert_eq!(nearest_distance(&r, 0), Some(1), "never a goal");
        assert_eq!(nearest_distance(&r, 3), Some(2));
        assert_eq!(nearest_distance(&r, 4), Some(5));
        assert_eq!(nearest_distance(&r, 7), Some(5), "a tie goes to the smaller");
        assert_eq!(nearest_distance(&r, 40), Some(9));
        assert_eq!(nearest_distance(&r[..1], 3), None);
    }

    #[test]
    fn calibrated_draws_respect_the_law_and_fall_back() {
        let r: Vec<(State, u32)> = (0..40).map(|i| (st(i), (i % 4) as u32)).collect();
        // every draw beyond 3 falls back to 3
        let rule = StartRule::ThesisCalibrated(law(DistanceLaw::PowerLaw, 0.0, 10));
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut at = [0usize; 4];
        for _ in 0..2000 {
            let (s, d) = rule.draw(&r, 5, &mut rng).unwrap();
            assert_eq!((s.x % 4) as u32, d);
            at[d as usize] += 1;
        }
        assert_eq!(at[0], 0);
        assert!(at[3] > 1400 && at[1] > 100 && at[2] > 100, "{at:?}");
        // the hard rule ignores the law and keeps to min_distance (relaxed to the farthest)
        for _ in 0..50 {
            assert_eq!(StartRule::Hard.draw(&r, 5, &mut rng).unwrap().1, 3);
            assert!(StartRule::Hard.draw(&r, 2, &mut rng).unwrap().1 >= 2);
        }
        let goals_only: Vec<(State, u32)> = (0..3).map(|i| (st(i), 0)).collect();
        assert_eq!(rule.draw(&goals_only, 5, &mut rng), None);
        assert_eq!(StartRule::Hard.draw(&goals_only, 5, &mut rng), None);
    }

    #[test]
    fn rules_read_and_write_as_json() {
        let json = serde_json::to_string(&StartRule::Hard).unwrap();
        assert_eq!(json, "\"hard\"");
        let t = StartRule::ThesisCalibrated(law(DistanceLaw::PowerLaw, 1.5, 30));
        let json = serde_json::to_string(&t).unwrap();
        assert_eq!(json, r#"{"thesis_calibrated":{"law":"power_law","parameter":1.5,"max_distance":30}}"#);
        assert_eq!(serde_json::from_str::<StartRule>(&json).unwrap(), t);
        assert_eq!((StartRule::Hard.name(), t.name()), ("hard", "thesis_calibrated"));
    }
}
