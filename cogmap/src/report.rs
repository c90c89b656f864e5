//! How a failed command reports its error on stderr.
//!
//! anyhow's own report prints every error of the chain, but many errors (ours through
//! thiserror's `{0}` with `#[from]`, and some of tonic's) already include their source in their
//! message, so the same text came out two or three times. This report drops a cause whose text
//! the message before it already contains.

use std::backtrace::BacktraceStatus;
use std::fmt::Write;

/// The report of `error`: its message, then the causes that add something, then the backtrace if
/// one was captured (`RUST_BACKTRACE=1`).
pub fn render(error: &anyhow::Error) -> String {
    let mut out = error.to_string();
    let mut last = out.clone();
    let mut causes = Vec::new();
    for cause in error.chain().skip(1) {
        let text = cause.to_string();
        if !text.is_empty() && !last.contains(&text) {
            causes.push(text.clone());
        }
        last = text;
    }
    match causes.as_slice() {
        [] => {}
        [one] => {
            let _ = write!(out, "\n\nCaused by:\n    {one}");
        }
        many => {
            out.push_str("\n\nCaused by:");
            for (i, c) in many.iter().enumerate() {
                let _ = write!(out, "\n    {i}: {c}");
            }
        }
    }
    let bt = error.backtrace();
    if bt.status() == BacktraceStatus::Captured {
        let _ = write!(out, "\n\nStack backtrace:\n{bt}");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("invalid house JSON: {0}")]
    struct Wrapping(#[from] std::io::Error);

    fn io(msg: &str) -> std::io::Error {
        std::io::Error::other(msg.to_string())
    }

    fn without_backtrace(s: String) -> String {
        s.split("\n\nStack backtrace:").next().unwrap_or_default().to_string()
    }

    #[test]
    fn a_cause_already_in_the_message_before_it_is_not_repeated() {
        let e = anyhow::Error::new(Wrapping(io("expected a sequence at line 1"))).context("loading house h.json");
        assert_eq!(
            without_backtrace(render(&e)),
            "loading house h.json\n\nCaused by:\n    invalid house JSON: expected a sequence at line 1"
        );
    }

    #[test]
    fn causes_that_add_something_are_all_kept_and_numbered() {
        let e = anyhow::Error::new(io("connection refused"))
            .context("dialing 10.0.0.1:50051")
            .context("starting the actor");
        assert_eq!(
            without_backtrace(render(&e)),
            "starting the actor\n\nCaused by:\n    0: dialing 10.0.0.1:50051\n    1: connection refused"
        );
        let alone = anyhow::anyhow!("no checkpoint in out/ckpt");
        assert_eq!(without_backtrace(render(&alone)), "no checkpoint in out/ckpt");
    }
}
