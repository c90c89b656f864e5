//! The aggregates of an evaluation, with 95% confidence intervals.
//!
//! For `n` episodes, episode `i` with minimal steps `d_i`, length `L_i` and success `S_i`:
//!
//! - success within `k` times the minimal steps: the fraction with `S_i` and `L_i <= k d_i`;
//! - SPL (Anderson et al. 2018): the mean of `S_i d_i / max(L_i, d_i)` (1 for a success at `d_i = 0`).
//!
//! A success rate `p = x / n` gets the Wilson score interval
//!
//! `(p + z^2 / 2n -/+ z sqrt(p (1 - p) / n + z^2 / 4n^2)) / (1 + z^2 / n)`,
//!
//! which stays inside [0, 1] and is not empty at `p = 0` or `p = 1`, where the normal approximation
//! collapses to a point. SPL and the mean length get the normal approximation of the mean,
//! `mean -/+ z s / sqrt(n)` with `s` the sample standard deviation (`n - 1` in the denominator): a
//! point for fewer than two episodes. `z` is the 97.5% quantile of the standard normal.

use serde::{Deserialize, Serialize};

use super::EpisodeRecord;

/// The multiples of the minimal steps the success rates are reported for.
pub const MS_MULTIPLES: [u32; 5] = [1, 2, 3, 4, 5];

/// The 97.5% quantile of the standard normal distribution (two-sided 95% intervals).
pub const Z95: f64 = 1.959_963_984_540_054;

/// A confidence interval.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// The lower bound.
    pub lo: f64,
    /// The upper bound.
    pub hi: f64,
}

/// The Wilson score interval of `successes` out of `n` at quantile `z` (`[0, 0]` for `n = 0`).
pub fn wilson(successes: usize, n: usize, z: f64) -> Interval {
    if n == 0 {
        return Interval::default();
    }
    let (n, p) = (n as f64, successes as f64 / n as f64);
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    Interval { lo: (centre - half).max(0.0), hi: (centre + half).min(1.0) }
}

/// The normal-approximation interval of the mean of `values` at quantile `z` (`[0, 0]` for none,
/// the mean itself for one).
pub fn mean_interval(values: &[f64], z: f64) -> Interval {
    let n = values.len() as f64;
    if values.is_empty() {
        return Interval::default();
    }
    let mean = total(values.iter().copied()) / n;
    if values.len() < 2 {
        return Interval { lo: mean, hi: mean };
    }
    let var = total(values.iter().map(|v| (v - mean) * (v - mean))) / (n - 1.0);
    let half = z * (var / n).sqrt();
    Interval { lo: mean - half, hi: mean + half }
}

/// The SPL of one episode: `success * min_steps / max(length, min_steps)`.
pub fn spl(success: bool, length: u32, min_steps: u32) -> f64 {
    if !success {
        return 0.0;
    }
    let best = f64::from(min_steps);
    if best == 0.0 { 1.0 } else { best / f64::from(length).max(best) }
}

/// The sum from +0.0 in iteration order (`Iterator::sum` starts from -0.0).
fn total(values: impl IntoIterator<Item = f64>) -> f64 {
    values.into_iter().fold(0.0, |a, b| a + b)
}

/// Whether an episode succeeded within `k` times its minimal steps.
fn within(e: &EpisodeRecord, k: u32) -> bool {
    e.success && u64::from(e.length) <= u64::from(k) * u64::from(e.min_steps)
}

/// The figures of an evaluation.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Fraction of episodes that succeeded within 1, 2, 3, 4 and 5 times their minimal steps.
    pub success_within_ms: [f64; 5],
    /// Fraction of episodes that succeeded within the step limit.
    pub success_rate: f64,
    /// Success weighted by path length: mean of `success * min_steps / max(length, min_steps)`.
    pub spl: f64,
    /// Mean episode length in steps (a failure counts the step limit).
    pub average_length: f64,
    /// Mean undiscounted return.
    pub average_return: f64,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Wilson intervals of [`EvalReport::success_within_ms`].
    #[serde(default)]
    pub success_within_ms_ci: [Interval; 5],
    /// Wilson interval of the success rate.
    #[serde(default)]
    pub success_rate_ci: Interval,
    /// Normal-approximation interval of the SPL.
    #[serde(default)]
    pub spl_ci: Interval,
    /// Normal-approximation interval of the mean length.
    #[serde(default)]
    pub average_length_ci: Interval,
    /// Mean length of the successful episodes (0 if none).
    #[serde(default)]
    pub success_average_length: f64,
    /// Mean minimal steps of the starts.
    #[serde(default)]
    pub average_min_steps: f64,
}

impl EvalReport {
    /// The figures of a set of episodes (all zero for none). Sums run in the order (house,
    /// minimal steps, length, id), so the figures do not depend on the records' order.
    pub fn from_episodes(episodes: &[EpisodeRecord]) -> Self {
        let mut order: Vec<&EpisodeRecord> = episodes.iter().collect();
        order.sort_by_key(|e| (e.house.index, e.min_steps, e.length, e.id));
        let n = order.len();
        let nf = n.max(1) as f64;
        let count = |f: &dyn Fn(&EpisodeRecord) -> bool| order.iter().filter(|e| f(e)).count();
        let within_counts = MS_MULTIPLES.map(|k| count(&|e| within(e, k)));
        let successes = count(&|e| e.success);
        let spls: Vec<f64> = order.iter().map(|e| spl(e.success, e.length, e.min_steps)).collect();
        let lengths: Vec<f64> = order.iter().map(|e| f64::from(e.length)).collect();
        let success_length = total(order.iter().filter(|e| e.success).map(|e| f64::from(e.length)));
        Self {
            success_within_ms: within_counts.map(|w| w as f64 / nf),
            success_rate: successes as f64 / nf,
            spl: total(spls.iter().copied()) / nf,
            average_length: total(lengths.iter().copied()) / nf,
            average_return: total(order.iter().map(|e| f64::from(e.episode_return))) / nf,
            episodes: n,
            success_within_ms_ci: within_counts.map(|w| wilson(w, n, Z95)),
            success_rate_ci: wilson(successes, n, Z95),
            spl_ci: mean_interval(&spls, Z95),
            average_length_ci: mean_interval(&lengths, Z95),
            success_average_length: if successes == 0 { 0.0 } else { success_length / successes as f64 },
            average_min_steps: total(order.iter().map(|e| f64::from(e.min_steps))) / nf,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Interval, lo: f64, hi: f64) -> bool {
        (a.lo - lo).abs() < 1e-12 && (a.hi - hi).abs() < 1e-12
    }

    #[test]
    fn wilson_intervals_by_hand() {
        // 3 of 4: p = 0.75, z^2 = 3.8415; centre (0.75 + 0.4802) / 1.9604 = 0.6275, half 0.3269.
        assert!(close(wilson(3, 4, Z95), 0.300_641_842_582_401_84, 0.954_412_739_190_299_5), "{:?}", wilson(3, 4, Z95));
        // 0 of 10: the lower bound is 0, the upper z^2 / (n + z^2) = 0.2775.
        let none = wilson(0, 10, Z95);
        assert!(close(none, 0.0, Z95 * Z95 / (10.0 + Z95 * Z95)), "{none:?}");
        // 10 of 10 mirrors it.
        assert!(close(wilson(10, 10, Z95), 1.0 - none.hi, 1.0), "{:?}", wilson(10, 10, Z95));
        assert!(close(wilson(1, 2, Z95), 0.094_531_205_734_230_74, 0.905_468_794_265_769_3));
        assert_eq!(wilson(0, 0, Z95), Interval::default());
    }

    #[test]
    fn mean_intervals_by_hand() {
        // [1, 2, 3, 4]: mean 2.5, s = sqrt(5 / 3), half-width z s / 2 = 1.2652.
        let i = mean_interval(&[1.0, 2.0, 3.0, 4.0], Z95);
        let half = Z95 * (5.0f64 / 3.0).sqrt() / 2.0;
        assert!(close(i, 2.5 - half, 2.5 + half), "{i:?}");
        assert!(close(i, 1.234_848_688_118_34, 3.765_151_311_881_66), "{i:?}");
        assert_eq!(mean_interval(&[7.0], Z95), Interval { lo: 7.0, hi: 7.0 });
        assert_eq!(mean_interval(&[], Z95), Interval::default());
        assert_eq!(mean_interval(&[2.0, 2.0, 2.0], Z95), Interval { lo: 2.0, hi: 2.0 });
    }

    #[test]
    fn spl_by_hand() {
        assert_eq!(spl(true, 10, 10), 1.0);
        assert_eq!(spl(true, 25, 10), 0.4);
        assert_eq!(spl(false, 10, 10), 0.0);
        assert_eq!(spl(true, 0, 0), 1.0);
        assert_eq!(spl(true, 5, 10), 1.0, "a length below the minimum counts as the minimum");
    }
}
