//! The roles of a local run as child processes of the `cogmap` executable: starting them,
//! waiting until the env-server answers, and stopping them through their standard input.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use cogmap_env_server::client::{EnvClient, GrpcClientConfig, GrpcEnvClient, ServiceInfo};
use cogmap_env_server::ipc::{IpcClientOptions, IpcEnvClient};

use crate::error::{Context, ExperimentError, Result, bail};
use crate::train::Transport;

pub(crate) fn spawn(exe: &Path, args: &[String], stdin: Stdio) -> Result<Child> {
    Command::new(exe)
        .args(args)
        .stdin(stdin)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {} {}", exe.display(), args.join(" ")))
}

/// Two distinct free loopback ports (both listeners are held until both are known).
pub(crate) fn free_ports() -> Result<[u16; 2]> {
    let bind = || std::net::TcpListener::bind("127.0.0.1:0").context("finding a free port");
    let (a, b) = (bind()?, bind()?);
    let port = |l: &std::net::TcpListener| l.local_addr().context("finding a free port").map(|a| a.port());
    Ok([port(&a)?, port(&b)?])
}

/// Longest wait for the env-server to answer after it started (a loaded machine, a debug build).
const ENV_SERVER_READY: Duration = Duration::from_secs(90);

/// Grace period of a child between its stdin closing and being killed.
const STOP_GRACE: Duration = Duration::from_secs(20);

/// Starts `cogmap env-server` (gRPC on `port`, iceoryx2 as `ipc_name`), sized for `envs`
/// environments and `actors` clients, and waits until it answers over `transport`. Returns the
/// child and the flags that point an actor at it.
pub(crate) fn start_env_server(
    exe: &Path,
    transport: Transport,
    ipc_name: &str,
    port: u16,
    envs: usize,
    actors: usize,
) -> Result<(Child, Vec<String>)> {
    let addr = format!("127.0.0.1:{port}");
    // Headroom: a reconnecting actor's old environments may outlive its session for a moment.
    let max_envs = (2 * envs).max(256);
    let args: Vec<String> = vec![
        "env-server".into(),
        "--grpc".into(),
        addr.clone(),
        "--ipc".into(),
        ipc_name.into(),
        "--max-envs".into(),
        max_envs.to_string(),
        "--max-ipc-clients".into(),
        (2 * actors + 2).max(16).to_string(),
        "--exit-on-stdin-eof".into(),
    ];
    let mut child = spawn(exe, &args, Stdio::piped())?;
    let actor_flags = match transport {
        Transport::Ipc => vec!["--env-ipc".to_string(), ipc_name.to_string()],
        Transport::Grpc => vec!["--env-grpc".to_string(), addr.clone()],
    };
    let ready = wait_env_server(&mut child, transport, ipc_name, &addr).and_then(|info| {
        if (info.max_envs as usize) < envs {
            bail!("the env-server holds at most {} environments; the actors need {envs}", info.max_envs);
        }
        Ok(info)
    });
    match ready {
        Ok(info) => {
            let (pid, max_envs, threads) = (child.id(), info.max_envs, info.threads);
            tracing::info!(pid, grpc = %addr, ipc = ipc_name, max_envs, threads, "the env-server is ready");
            Ok((child, actor_flags))
        }
        Err(e) => {
            let _ = child.kill();
            let _ = child.wait();
            Err(e)
        }
    }
}

/// Polls the env-server over `transport` until it reports its info, it exits, or
/// [`ENV_SERVER_READY`] passes.
fn wait_env_server(child: &mut Child, transport: Transport, ipc_name: &str, addr: &str) -> Result<ServiceInfo> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().context("probe runtime")?;
    let deadline = Instant::now() + ENV_SERVER_READY;
    loop {
        if let Some(status) = child.try_wait().context("watching the env-server")? {
            bail!("the env-server exited before it was ready ({status})");
        }
        let probe = match transport {
            Transport::Ipc => {
                IpcEnvClient::connect_with(ipc_name, IpcClientOptions { timeout: Duration::from_secs(5) })
                    .and_then(|mut c| c.info_blocking())
                    .map(ServiceInfo::from)
                    .map_err(|e| format!("iceoryx2 {ipc_name}: {e}"))
            }
            Transport::Grpc => rt.block_on(async {
                let config =
                    GrpcClientConfig { connect_timeout: Duration::from_secs(2), ..GrpcClientConfig::default() };
                let info = tokio::time::timeout(Duration::from_secs(5), async {
                    GrpcEnvClient::connect_with(addr, config).await?.info().await
                });
                match info.await {
                    Ok(r) => r.map_err(|e| format!("gRPC {addr}: {e}")),
                    Err(_) => Err(format!("gRPC {addr}: no answer within 5 s")),
                }
            }),
        };
        match probe {
            Ok(info) => return Ok(info),
            Err(e) if Instant::now() >= deadline => {
                return Err(ExperimentError::Failed(format!(
                    "the env-server did not answer within {ENV_SERVER_READY:?}: {e}"
                )));
            }
            Err(e) => tracing::debug!("env-server not ready yet: {e}"),
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Closes the children's stdin (which tells them to stop) and waits for them, killing those
/// still running after [`STOP_GRACE`].
pub(crate) fn stop_children(children: &mut [Child], what: &str) {
    for c in children.iter_mut() {
        drop(c.stdin.take());
    }
    let deadline = Instant::now() + STOP_GRACE;
    for c in children.iter_mut() {
        loop {
            match c.try_wait() {
                Ok(Some(status)) => {
                    if !status.success() {
                        tracing::warn!(pid = c.id(), "{what} ended with {status}");
                    }
                    break;
                }
                Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
                _ => {
                    tracing::warn!(pid = c.id(), "{what} did not stop; killing it");
                    let _ = c.kill();
                    let _ = c.wait();
                    break;
                }
            }
        }
    }
}

/// Waits for the learner to end. Once `interrupted` is set (a signal reached this process, not
/// necessarily the learner: `kill PID`, `docker stop`), closes the learner's stdin, which asks it
/// to stop as a signal would: final checkpoint, then exit.
pub(crate) fn wait_for_learner(learner: &mut Child, interrupted: &AtomicBool) -> Result<std::process::ExitStatus> {
    loop {
        if let Some(status) = learner.try_wait().context("waiting for the learner")? {
            return Ok(status);
        }
        if interrupted.load(Ordering::Acquire) && learner.stdin.take().is_some() {
            tracing::info!(pid = learner.id(), "asking the learner to stop");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}
