//! How cogmap's processes stop: Ctrl-C or SIGTERM asks once (a learner writes its final
//! checkpoint), a second signal ends the process at once; a closed standard input asks as a
//! signal does (how `cogmap train` stops its children, and how they stop when it dies).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::error::{Context, Result};

/// While set, a shutdown signal ends the process at once: [`exit_on_signal`].
static EXIT_ON_SIGNAL: AtomicBool = AtomicBool::new(false);

/// Calls `then` once standard input reaches its end or fails, from a thread of its own.
pub fn on_stdin_eof(then: impl FnOnce() + Send + 'static) -> Result<()> {
    std::thread::Builder::new()
        .name("stdin-eof".into())
        .spawn(move || {
            use std::io::Read;
            let mut buf = [0u8; 256];
            let mut stdin = std::io::stdin();
            while matches!(stdin.read(&mut buf), Ok(n) if n > 0) {}
            then();
        })
        .context("starting the stdin watcher")?;
    Ok(())
}

/// While `on`, Ctrl-C or SIGTERM ends the process at once instead of asking it to stop, for
/// phases with nothing left to save (`cogmap train`'s evaluation after the final checkpoint).
pub fn exit_on_signal(on: bool) {
    EXIT_ON_SIGNAL.store(on, Ordering::Release);
}

/// [`exit_on_signal`] for as long as it lives.
#[derive(Debug)]
pub struct ExitOnSignal(());

impl ExitOnSignal {
    /// Turns [`exit_on_signal`] on until the guard is dropped.
    pub fn on() -> Self {
        exit_on_signal(true);
        ExitOnSignal(())
    }
}

impl Drop for ExitOnSignal {
    fn drop(&mut self) {
        exit_on_signal(false);
    }
}

/// Sets `flag` on Ctrl-C or SIGTERM (from a small background thread); a second signal, or any
/// while [`exit_on_signal`] is on, ends the process at once with status 130.
pub fn on_shutdown_signal(flag: Arc<AtomicBool>) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("signal runtime")?;
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            rt.block_on(async move {
                #[cfg(unix)]
                let Ok(mut term) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) else {
                    return;
                };
                let mut requests = 0u32;
                loop {
                    #[cfg(unix)]
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                    #[cfg(not(unix))]
                    let _ = tokio::signal::ctrl_c().await;
                    requests += 1;
                    if requests > 1 || EXIT_ON_SIGNAL.load(Ordering::Acquire) {
                        tracing::warn!("stopping at once");
                        std::process::exit(130);
                    }
                    tracing::info!("shutdown requested (once more to stop at once)");
                    flag.store(true, Ordering::Release);
                }
            });
        })
        .context("starting the signal thread")?;
    Ok(())
}

/// A flag that Ctrl-C, SIGTERM and (with `stdin_eof`) a closed standard input set.
pub fn stop_flag(stdin_eof: bool) -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    on_shutdown_signal(stop.clone())?;
    if stdin_eof {
        let s = stop.clone();
        on_stdin_eof(move || {
            tracing::info!("standard input closed: stopping");
            s.store(true, Ordering::Release);
        })?;
    }
    Ok(stop)
}
