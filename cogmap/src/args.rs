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

/// Parses a `HOST:PORT` listen or connect address; the host may be a name (resolved when used), an
/// IPv4 address or a bracketed IPv6 address.
pub fn host_port(s: &str) -> Result<String, String> {
    let Some((host, port)) = s.rsplit_once(':') else {
        return Err(format!("{s:?} is not HOST:PORT"));
    };
    if host.is_empty() {
        return Err(format!("{s:?} has no host (e.g. 0.0.0.0:{port} for every interface)"));
    }
    if host.contains(':') && !(host.starts_with('[') && host.ends_with(']')) {
        return Err(format!("{s:?}: an IPv6 host goes in brackets, e.g. [::1]:{port}"));
    }
    port.parse::<u16>().map_err(|_| format!("{s:?}: {port:?} is not a port number (0-65535)"))?;
    Ok(s.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_ports_take_names_and_refuse_junk() {
        for good in ["localhost:50051", "127.0.0.1:0", "envhost:1", "[::1]:9000", "env-server.default.svc:50051"] {
            assert_eq!(host_port(good).as_deref(), Ok(good));
        }
        for bad in ["localhost", ":80", "host:http", "host:70000", "::1:80", ""] {
            assert!(host_port(bad).is_err(), "{bad}");
        }
    }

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
