//! Value parsers the subcommands share for arguments clap's types do not bound.

/// Parses a count (`usize`, `u64`, ...) that must be at least 1: a workload of nothing, or no
/// actors, is a mistake that would otherwise run and report figures as if it had measured
/// something. (clap's own range parser says "0 is not in 1..18446744073709551615".)
pub fn count<T>(s: &str) -> Result<T, String>
where
    T: std::str::FromStr + Default + PartialEq,
    T::Err: std::fmt::Display,
{
    match s.parse::<T>() {
        Ok(n) if n == T::default() => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// Parses a duration in seconds, which must be positive and finite.
pub fn positive_secs(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
        Ok(x) => Err(format!("{x} is not a positive number of seconds")),
        Err(e) => Err(e.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_durations_refuse_zero_and_junk() {
        assert_eq!(count::<usize>("3"), Ok(3));
        assert_eq!(count::<u64>("7"), Ok(7));
        assert!(count::<usize>("0").is_err() && count::<usize>("-1").is_err() && count::<u64>("many").is_err());
        assert_eq!(positive_secs("0.5"), Ok(0.5));
        for bad in ["0", "-2", "inf", "NaN", "soon"] {
            assert!(positive_secs(bad).is_err(), "{bad}");
        }
    }
}
