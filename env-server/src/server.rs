//! One env-server process: a pool of environments served over gRPC and, when named, over iceoryx2
//! shared memory on a thread of its own, until a shutdown future completes or the iceoryx2 server
//! ends (either ends both).

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::grpc::{ServerConfig, ServiceError, serve_grpc};
use crate::ipc::{IpcError, IpcServerConfig, serve_ipc_with};
use crate::pool::EnvPool;

/// What one env-server serves.
#[derive(Clone, Debug)]
pub struct EnvServerConfig {
    /// The gRPC listen address, `HOST:PORT` (a host name is resolved).
    pub grpc: String,
    /// The gRPC service's settings (pool limits included); its `ipc_service` is set from `ipc`.
    pub server: ServerConfig,
    /// Also serve this host's clients through iceoryx2 under this service name.
    pub ipc: Option<String>,
    /// The iceoryx2 server's settings.
    pub ipc_server: IpcServerConfig,
}

/// Why an env-server stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum EnvServerError {
    /// The gRPC address could not be bound.
    #[error("cannot listen on {addr} for gRPC: {source}")]
    Bind {
        /// The address.
        addr: String,
        /// Why.
        source: std::io::Error,
    },
    /// The gRPC server failed.
    #[error("the gRPC server failed: {0}")]
    Grpc(#[from] ServiceError),
    /// The iceoryx2 server failed.
    #[error("the iceoryx2 server failed: {0}")]
    Ipc(#[from] IpcError),
    /// The iceoryx2 server's thread could not start or panicked.
    #[error("the iceoryx2 server thread {0}")]
    IpcThread(&'static str),
}

/// Binds the gRPC address; returns the bound address (a port of 0 picks a free one) and a future
/// that serves until `shutdown` completes.
pub async fn bind(
    cfg: EnvServerConfig,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(SocketAddr, impl Future<Output = Result<(), EnvServerError>>), EnvServerError> {
    let bind_err = |source| EnvServerError::Bind { addr: cfg.grpc.clone(), source };
    let listener = tokio::net::TcpListener::bind(cfg.grpc.as_str()).await.map_err(bind_err)?;
    let addr = listener.local_addr().map_err(bind_err)?;
    Ok((addr, serve(listener, cfg, shutdown)))
}

async fn serve(
    listener: tokio::net::TcpListener,
    cfg: EnvServerConfig,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), EnvServerError> {
    let server = ServerConfig { ipc_service: cfg.ipc.clone(), ..cfg.server };
    let pool = Arc::new(EnvPool::new(server.pool.clone()));
    let ipc_stop = Arc::new(AtomicBool::new(false));
    let (ipc_ended_tx, ipc_ended_rx) = tokio::sync::oneshot::channel::<String>();
    let ipc_thread = match &cfg.ipc {
        Some(name) => {
            let (name, pool, stop, ipc_cfg) = (name.clone(), pool.clone(), ipc_stop.clone(), cfg.ipc_server.clone());
            tracing::info!(service = %name, max_clients = ipc_cfg.max_clients, "env-server serving iceoryx2 shared memory");
            let thread = std::thread::Builder::new().name("ipc-server".into()).spawn(move || {
                let result = serve_ipc_with(&name, pool, stop, &ipc_cfg);
                let _ = ipc_ended_tx.send(match &result {
                    Ok(()) => "stopped".to_string(),
                    Err(e) => e.to_string(),
                });
                result
            });
            Some(thread.map_err(|_| EnvServerError::IpcThread("could not start"))?)
        }
        None => None,
    };
    let shutdown = async {
        let ipc_ended = async {
            match ipc_ended_rx.await {
                Ok(why) => tracing::error!("the iceoryx2 server ended ({why}); shutting down"),
                Err(_) => std::future::pending::<()>().await,
            }
        };
        tokio::select! {
            () = shutdown => {}
            () = ipc_ended => {}
        }
    };
    let served = serve_grpc(listener, pool, server, shutdown).await;
    ipc_stop.store(true, Ordering::SeqCst);
    if let Some(thread) = ipc_thread {
        match tokio::task::spawn_blocking(move || thread.join()).await {
            Ok(Ok(result)) => result?,
            _ => return Err(EnvServerError::IpcThread("panicked")),
        }
    }
    served?;
    tracing::info!("env-server stopped");
    Ok(())
}
