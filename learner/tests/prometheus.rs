//! The learner's Prometheus endpoint, scraped over loopback like Prometheus would: the latest
//! metrics snapshot and evaluation come back as parseable exposition text.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::{Read, Write};
use std::net::TcpStream;

use cogmap_learner::prometheus::{PrometheusServer, parse};
use cogmap_learner::{ApplyOutcome, Counters, EvalPoint, Metrics};
use cogmap_rollout::EvalReport;

fn get(server: &PrometheusServer, path: &str) -> (String, String) {
    let mut s = TcpStream::connect(server.local_addr()).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: localhost\r\nAccept: text/plain\r\n\r\n").unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    let (head, body) = text.split_once("\r\n\r\n").unwrap();
    (head.to_string(), body.to_string())
}

fn value(samples: &[(String, f64)], name: &str) -> f64 {
    samples.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("{name} missing from {samples:?}")).1
}

#[test]
fn scrape_over_loopback() {
    let server = PrometheusServer::bind("127.0.0.1:0").unwrap();
    let (head, body) = get(&server, "/metrics");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(head.contains("text/plain; version=0.0.4"), "{head}");
    let before = parse(&body);
    assert_eq!(value(&before, "cogmap_learner_evals_total"), 0.0);
    assert!(before.iter().all(|(n, _)| !n.contains("frames")), "no snapshot yet: {body}");

    let mut m = Metrics::new(0.0);
    m.record(&ApplyOutcome::default());
    m.set_queue_depth(5);
    m.set_connected_actors(2);
    let counters = Counters {
        updates: 40,
        frames: 8000,
        episodes: 12,
        dropped_stale: 3,
        refused_invalid: 2,
        undecodable: 1,
        duplicates: 4,
        ..Counters::default()
    };
    let snap = m.snapshot(4.0, 41, &counters);
    server.set_snapshot(&snap);
    server.set_eval(&EvalPoint {
        update: 30,
        version: 30,
        frames: 6000,
        wall_secs: 3.0,
        eval_secs: 0.5,
        houses: 2,
        report: EvalReport {
            success_within_ms: [0.125, 0.25, 0.5, 0.5, 0.75],
            success_rate: 0.75,
            spl: 0.375,
            average_length: 42.5,
            average_return: 0.5,
            episodes: 8,
            ..EvalReport::default()
        },
    });
    server.count_eval_skipped();

    let (_, body) = get(&server, "/metrics");
    assert_eq!(body, server.render());
    let s = parse(&body);
    assert_eq!(value(&s, "cogmap_learner_updates_total"), 40.0);
    assert_eq!(value(&s, "cogmap_learner_frames_total"), 8000.0);
    assert_eq!(value(&s, "cogmap_learner_weight_version"), 41.0);
    assert_eq!(value(&s, "cogmap_learner_frames_per_second"), 0.0);
    assert_eq!(value(&s, "cogmap_learner_queue_depth"), 5.0);
    assert_eq!(value(&s, "cogmap_learner_connected_actors"), 2.0);
    assert_eq!(value(&s, r#"cogmap_learner_chunks_rejected_total{reason="stale"}"#), 3.0);
    assert_eq!(value(&s, r#"cogmap_learner_chunks_rejected_total{reason="invalid"}"#), 2.0);
    assert_eq!(value(&s, r#"cogmap_learner_chunks_rejected_total{reason="undecodable"}"#), 1.0);
    assert_eq!(value(&s, r#"cogmap_learner_chunks_rejected_total{reason="duplicate"}"#), 4.0);
    assert_eq!(value(&s, r#"cogmap_learner_eval_success_within_ms{multiple="1"}"#), 0.125);
    assert_eq!(value(&s, r#"cogmap_learner_eval_success_within_ms{multiple="5"}"#), 0.75);
    assert_eq!(value(&s, "cogmap_learner_eval_spl"), 0.375);
    assert_eq!(value(&s, "cogmap_learner_eval_average_length"), 42.5);
    assert_eq!(value(&s, "cogmap_learner_eval_update"), 30.0);
    assert_eq!((value(&s, "cogmap_learner_evals_total"), value(&s, "cogmap_learner_evals_skipped_total")), (1.0, 1.0));
    // An empty window has no loss or lag: those families are left out rather than reported as 0.
    assert!(!body.contains("cogmap_learner_loss"), "{body}");
    assert!(!body.contains("cogmap_learner_policy_lag"), "{body}");
    // Every sample belongs to a family with HELP and TYPE lines.
    for (name, _) in &s {
        let family = name.split('{').next().unwrap();
        assert!(body.contains(&format!("# TYPE {family} ")), "{family}");
        assert!(body.contains(&format!("# HELP {family} ")), "{family}");
    }

    let (head, _) = get(&server, "/nope");
    assert!(head.starts_with("HTTP/1.1 404"), "{head}");
    let addr = server.local_addr();
    drop(server);
    assert!(TcpStream::connect(addr).is_err(), "the endpoint stops when dropped");
}

#[test]
fn a_bad_address_is_an_error() {
    assert!(PrometheusServer::bind("not an address").is_err());
    let taken = PrometheusServer::bind("127.0.0.1:0").unwrap();
    assert!(PrometheusServer::bind(&taken.local_addr().to_string()).is_err());
}
