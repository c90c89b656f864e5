//! A Prometheus endpoint for the learner: `GET /metrics` answers, in the Prometheus text
//! exposition format (0.0.4), the figures of the latest [`MetricsSnapshot`] and of the latest
//! periodic evaluation. Totals are counters (`*_total`), everything else gauges; a figure without
//! data in the latest window (e.g. the loss before the first update) is left out.
//!
//! The server is a single thread on a std TCP listener answering one short request at a time
//! (socket timeouts bound a slow client); scrapes are rare and tiny, so nothing more is needed.

use std::fmt::Write as _;
use std::io::{Read, Write};
use std::net::{Ipv4Addr, Ipv6Addr, SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::evaluator::EvalPoint;
use crate::metrics::MetricsSnapshot;

/// Prefix of every metric name.
pub const PREFIX: &str = "cogmap_learner_";

/// Longest request head read (bytes).
const MAX_REQUEST: usize = 8 * 1024;

/// Socket read/write timeout of one request.
const IO_TIMEOUT: Duration = Duration::from_secs(2);

/// Why the endpoint could not start.
#[derive(Debug, thiserror::Error)]
pub enum PrometheusError {
    /// The address could not be bound (or resolved).
    #[error("prometheus endpoint: binding {addr}: {source}")]
    Bind {
        /// The address asked for.
        addr: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The server thread could not be started.
    #[error("prometheus endpoint: starting the thread: {0}")]
    Spawn(std::io::Error),
}

#[derive(Default)]
struct State {
    snapshot: Option<MetricsSnapshot>,
    eval: Option<EvalPoint>,
    evals: u64,
    evals_skipped: u64,
}

/// The running endpoint; dropping it stops the server thread.
pub struct PrometheusServer {
    addr: SocketAddr,
    state: Arc<Mutex<State>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for PrometheusServer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PrometheusServer").field("addr", &self.addr).finish_non_exhaustive()
    }
}

impl PrometheusServer {
    /// Binds `addr` (e.g. `127.0.0.1:9100`; port 0 picks a free one) and starts serving.
    pub fn bind(addr: &str) -> Result<Self, PrometheusError> {
        let bind_err = |source| PrometheusError::Bind { addr: addr.to_string(), source };
        let addrs: Vec<SocketAddr> = addr.to_socket_addrs().map_err(bind_err)?.collect();
        let listener = TcpListener::bind(&addrs[..]).map_err(bind_err)?;
        let local = listener.local_addr().map_err(bind_err)?;
        let state = Arc::new(Mutex::new(State::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let (s, st) = (state.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("prometheus".into())
            .spawn(move || serve(&listener, &s, &st))
            .map_err(PrometheusError::Spawn)?;
        tracing::info!(addr = %local, "prometheus endpoint on /metrics");
        Ok(Self { addr: local, state, stop, thread: Some(thread) })
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Serves `snapshot`'s figures from now on.
    pub fn set_snapshot(&self, snapshot: &MetricsSnapshot) {
        self.lock().snapshot = Some(snapshot.clone());
    }

    /// Serves `point` as the latest evaluation and counts it.
    pub fn set_eval(&self, point: &EvalPoint) {
        let mut s = self.lock();
        s.eval = Some(point.clone());
        s.evals += 1;
    }

    /// Counts a periodic evaluation skipped because the previous one was still running.
    pub fn count_eval_skipped(&self) {
        self.lock().evals_skipped += 1;
    }

    /// The text the endpoint serves now.
    pub fn render(&self) -> String {
        let s = self.lock();
        render(s.snapshot.as_ref(), s.eval.as_ref(), s.evals, s.evals_skipped)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

impl Drop for PrometheusServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Release);
        // Wake the blocking accept with a connection of our own.
        let wake = match self.addr {
            SocketAddr::V4(a) if a.ip().is_unspecified() => SocketAddr::from((Ipv4Addr::LOCALHOST, a.port())),
            SocketAddr::V6(a) if a.ip().is_unspecified() => SocketAddr::from((Ipv6Addr::LOCALHOST, a.port())),
            a => a,
        };
        let woke = TcpStream::connect_timeout(&wake, IO_TIMEOUT).is_ok();
        if let Some(t) = self.thread.take()
            && woke
        {
            let _ = t.join();
        }
    }
}

fn serve(listener: &TcpListener, state: &Mutex<State>, stop: &AtomicBool) {
    for conn in listener.incoming() {
        if stop.load(Ordering::Acquire) {
            return;
        }
        match conn {
            Ok(stream) => {
                if let Err(e) = answer(stream, state) {
                    tracing::debug!("prometheus endpoint: {e}");
                }
            }
            Err(e) => {
                tracing::debug!("prometheus endpoint: accept: {e}");
                std::thread::sleep(Duration::from_millis(10));
            }
        }
    }
}

fn answer(mut stream: TcpStream, state: &Mutex<State>) -> std::io::Result<()> {
    stream.set_read_timeout(Some(IO_TIMEOUT))?;
    stream.set_write_timeout(Some(IO_TIMEOUT))?;
    let mut head = Vec::with_capacity(512);
    let mut buf = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") && !head.windows(2).any(|w| w == b"\n\n") {
        let n = stream.read(&mut buf)?;
        if n == 0 {
            break;
        }
        head.extend_from_slice(&buf[..n]);
        if head.len() > MAX_REQUEST {
            return respond(&mut stream, "431 Request Header Fields Too Large", "text/plain", b"request too large\n");
        }
    }
    let text = String::from_utf8_lossy(&head);
    let mut words = text.lines().next().unwrap_or("").split_whitespace();
    let (method, target) = (words.next().unwrap_or(""), words.next().unwrap_or(""));
    let path = target.split('?').next().unwrap_or("");
    match (method, path) {
        ("GET" | "HEAD", "/metrics") => {
            let body = {
                let s = state.lock().unwrap_or_else(PoisonError::into_inner);
                render(s.snapshot.as_ref(), s.eval.as_ref(), s.evals, s.evals_skipped)
            };
            let body = if method == "HEAD" { Vec::new() } else { body.into_bytes() };
            respond(&mut stream, "200 OK", "text/plain; version=0.0.4; charset=utf-8", &body)
        }
        ("GET" | "HEAD", "/") => respond(&mut stream, "200 OK", "text/plain", b"cogmap learner: see /metrics\n"),
        ("GET" | "HEAD", _) => respond(&mut stream, "404 Not Found", "text/plain", b"not found; see /metrics\n"),
        _ => respond(&mut stream, "405 Method Not Allowed", "text/plain", b"only GET\n"),
    }
}

fn respond(stream: &mut TcpStream, status: &str, content_type: &str, body: &[u8]) -> std::io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes())?;
    stream.write_all(body)?;
    stream.flush()
}

/// One metric family being written.
struct Family<'a> {
    out: &'a mut String,
}

impl Family<'_> {
    fn head(&mut self, name: &str, kind: &str, help: &str) {
        let _ = writeln!(self.out, "# HELP {PREFIX}{name} {help}");
        let _ = writeln!(self.out, "# TYPE {PREFIX}{name} {kind}");
    }

    fn sample(&mut self, name: &str, labels: &str, value: f64) {
        let v = if value.is_nan() {
            "NaN".to_string()
        } else if value.is_infinite() {
            if value > 0.0 { "+Inf".to_string() } else { "-Inf".to_string() }
        } else {
            format!("{value}")
        };
        if labels.is_empty() {
            let _ = writeln!(self.out, "{PREFIX}{name} {v}");
        } else {
            let _ = writeln!(self.out, "{PREFIX}{name}{{{labels}}} {v}");
        }
    }

    /// A family of one unlabelled sample (left out entirely without a value).
    fn one(&mut self, name: &str, kind: &str, help: &str, value: Option<f64>) {
        if let Some(v) = value {
            self.head(name, kind, help);
            self.sample(name, "", v);
        }
    }

    /// A family of labelled samples (left out entirely if none has a value).
    fn labelled(&mut self, name: &str, kind: &str, help: &str, samples: &[(&str, Option<f64>)]) {
        if samples.iter().all(|(_, v)| v.is_none()) {
            return;
        }
        self.head(name, kind, help);
        for (labels, v) in samples {
            if let Some(v) = v {
                self.sample(name, labels, *v);
            }
        }
    }
}

/// The exposition text of a snapshot and an evaluation (either may be absent), with the numbers
/// of evaluations done and skipped.
pub fn render(snapshot: Option<&MetricsSnapshot>, eval: Option<&EvalPoint>, evals: u64, evals_skipped: u64) -> String {
    let mut out = String::new();
    let mut f = Family { out: &mut out };
    let n = |x: u64| Some(x as f64);
    if let Some(s) = snapshot {
        f.one("up_seconds", "gauge", "Seconds since the learner started.", Some(s.elapsed_secs));
        f.one("weight_version", "gauge", "Version of the learner's weights.", n(s.version));
        f.one("updates_total", "counter", "Gradient updates applied.", n(s.updates));
        f.one("frames_total", "counter", "Environment steps learnt from.", n(s.frames));
        f.one("episodes_total", "counter", "Episodes finished in the applied chunks.", n(s.episodes));
        let w = "(latest metrics window)";
        f.one(
            "frames_per_second",
            "gauge",
            &format!("Environment steps learnt from per second {w}."),
            Some(s.frames_per_sec),
        );
        f.one("updates_per_second", "gauge", &format!("Gradient updates per second {w}."), Some(s.updates_per_sec));
        f.labelled(
            "policy_lag",
            "gauge",
            &format!("Policy lag of the applied chunks in versions {w}."),
            &[(r#"stat="min""#, s.lag_min), (r#"stat="mean""#, s.lag_mean), (r#"stat="max""#, s.lag_max)],
        );
        f.one("episode_return", "gauge", &format!("Mean return of the finished episodes {w}."), s.episode_return);
        f.one("episode_length", "gauge", &format!("Mean length of the finished episodes {w}."), s.episode_length);
        f.one(
            "success_rate",
            "gauge",
            &format!("Fraction of the finished episodes that succeeded {w}."),
            s.success_rate,
        );
        f.labelled(
            "loss",
            "gauge",
            &format!("Mean loss term per update {w}."),
            &[
                (r#"term="total""#, s.loss_total),
                (r#"term="value""#, s.loss_value),
                (r#"term="policy""#, s.loss_policy),
            ],
        );
        f.one("entropy", "gauge", &format!("Mean policy entropy per step {w}."), s.entropy);
        f.one("grad_norm", "gauge", &format!("Mean gradient norm before clipping {w}."), s.grad_norm);
        f.one("learning_rate", "gauge", &format!("Mean learning rate {w}."), s.lr);
        f.one("mean_rho", "gauge", &format!("Mean truncated importance weight, 1 without V-trace {w}."), s.mean_rho);
        f.one("queue_depth", "gauge", "Chunks waiting in the learner's queue.", n(s.queue_depth));
        f.one("connected_actors", "gauge", "Actors connected.", n(s.connected_actors));
        f.labelled(
            "chunks_rejected_total",
            "counter",
            "Chunks not applied, by reason (invalid includes undecodable).",
            &[
                (r#"reason="stale""#, n(s.dropped_stale)),
                (r#"reason="invalid""#, n(s.refused_invalid)),
                (r#"reason="undecodable""#, n(s.undecodable)),
                (r#"reason="duplicate""#, n(s.duplicates)),
            ],
        );
    }
    f.one("evals_total", "counter", "Periodic evaluations finished.", n(evals));
    f.one("evals_skipped_total", "counter", "Periodic evaluations skipped because one was running.", n(evals_skipped));
    if let Some(p) = eval {
        let e = &p.report;
        let within: Vec<(String, Option<f64>)> = e
            .success_within_ms
            .iter()
            .enumerate()
            .map(|(k, v)| (format!("multiple=\"{}\"", k + 1), Some(*v)))
            .collect();
        let within: Vec<(&str, Option<f64>)> = within.iter().map(|(l, v)| (l.as_str(), *v)).collect();
        let latest = "(latest periodic evaluation, greedy policy, held-out houses)";
        f.labelled(
            "eval_success_within_ms",
            "gauge",
            &format!("Fraction of episodes that succeeded within MULTIPLE times the minimal steps {latest}."),
            &within,
        );
        f.one(
            "eval_success_rate",
            "gauge",
            &format!("Fraction of episodes that succeeded {latest}."),
            Some(e.success_rate),
        );
        f.one("eval_spl", "gauge", &format!("Success weighted by path length {latest}."), Some(e.spl));
        f.one("eval_average_length", "gauge", &format!("Mean episode length {latest}."), Some(e.average_length));
        f.one("eval_average_return", "gauge", &format!("Mean episode return {latest}."), Some(e.average_return));
        f.one("eval_episodes", "gauge", &format!("Episodes {latest}."), n(e.episodes as u64));
        f.one("eval_update", "gauge", &format!("Learner update of the evaluated weights {latest}."), n(p.update));
        f.one("eval_seconds", "gauge", &format!("Seconds the evaluation took {latest}."), Some(p.eval_secs));
    }
    out
}

/// Parses exposition text into (name with labels, value) pairs, skipping comments; for tests and
/// for tools that read the endpoint back.
pub fn parse(text: &str) -> Vec<(String, f64)> {
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .filter_map(|l| {
            let (name, value) = l.rsplit_once(' ')?;
            let v = match value {
                "NaN" => f64::NAN,
                "+Inf" => f64::INFINITY,
                "-Inf" => f64::NEG_INFINITY,
                v => v.parse().ok()?,
            };
            Some((name.to_string(), v))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learner::{ApplyOutcome, Counters, LossTerms, UpdateOutcome};
    use crate::metrics::Metrics;

    #[test]
    fn a_full_window_renders_every_figure() {
        let mut m = Metrics::new(0.0);
        let update = UpdateOutcome {
            version: 1,
            chunks: 2,
            frames: 40,
            loss: LossTerms { total: 1.5, value: 2.0, policy: -0.25, entropy: 80.0, steps: 40, mean_rho: 1.0 },
            grad_norm: 3.0,
            lr: 1e-3,
            lag_min: 1,
            lag_mean: 2.5,
            lag_max: 4,
        };
        m.record(&ApplyOutcome { updates: vec![update], ..ApplyOutcome::default() });
        let snap = m.snapshot(2.0, 1, &Counters { updates: 1, frames: 40, ..Counters::default() });
        let text = render(Some(&snap), None, 0, 0);
        let s = parse(&text);
        let v = |k: &str| s.iter().find(|(n, _)| n == k).map(|x| x.1);
        assert_eq!(v("cogmap_learner_frames_per_second"), Some(20.0));
        assert_eq!(v("cogmap_learner_updates_per_second"), Some(0.5));
        assert_eq!(v(r#"cogmap_learner_policy_lag{stat="min"}"#), Some(1.0));
        assert_eq!(v(r#"cogmap_learner_policy_lag{stat="mean"}"#), Some(2.5));
        assert_eq!(v(r#"cogmap_learner_policy_lag{stat="max"}"#), Some(4.0));
        assert_eq!(v(r#"cogmap_learner_loss{term="total"}"#), Some(1.5));
        assert_eq!(v(r#"cogmap_learner_loss{term="policy"}"#), Some(-0.25));
        assert_eq!(v("cogmap_learner_entropy"), Some(2.0));
        assert_eq!(v("cogmap_learner_learning_rate"), Some(1e-3));
        assert_eq!(v("cogmap_learner_episode_return"), None, "no episodes in the window");
        assert!(v("cogmap_learner_eval_spl").is_none());
        assert_eq!(text.matches("# TYPE cogmap_learner_loss gauge").count(), 1);
    }

    #[test]
    fn parse_reads_special_values() {
        let s = parse("# HELP x y\nx NaN\ny{a=\"b c\"} +Inf\nz -Inf\nw 1e-3\n\nbad\n");
        assert_eq!(s.len(), 4);
        assert!(s[0].1.is_nan());
        assert_eq!((s[1].0.as_str(), s[1].1), ("y{a=\"b c\"}", f64::INFINITY));
        assert_eq!(s[3].1, 1e-3);
    }
}
