//! The server's HTTP side: `/healthz` (the process answers), `/readyz` (what it
//! serves and who is alive; 503 until there is something to serve) and
//! `/metrics` (Prometheus text format). The portal's routes (issues 5, 6) merge
//! into the same router.

use crate::state::{ModelInfo, ServerState, TrainingInfo};
use axum::Json;
use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::sync::Arc;

pub type AppState = Arc<ServerState>;

pub fn router(state: AppState) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .with_state(state)
}

async fn healthz() -> &'static str {
    "ok\n"
}

#[derive(Serialize)]
struct Readiness {
    ready: bool,
    models: BTreeMap<String, ModelInfo>,
    alive: BTreeMap<String, BTreeSet<String>>,
    training: Option<TrainingInfo>,
}

async fn readyz(State(s): State<AppState>) -> impl IntoResponse {
    let r = Readiness {
        ready: s.ready(),
        models: s.models.lock().expect("models lock").clone(),
        alive: s.alive.lock().expect("alive lock").clone(),
        training: s.training.lock().expect("training lock").clone(),
    };
    let code = if r.ready {
        StatusCode::OK
    } else {
        StatusCode::SERVICE_UNAVAILABLE
    };
    (code, Json(r))
}

async fn metrics(State(s): State<AppState>) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        s.metrics.encode(),
    )
}

/// A running HTTP server; dropping it stops it.
pub struct HttpServer {
    pub addr: SocketAddr,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for HttpServer {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Bind `addr` now (so a taken port is an error here, not in a thread) and serve
/// `app` on a one-thread tokio runtime.
pub fn spawn(addr: SocketAddr, app: Router) -> Result<HttpServer, String> {
    let listener =
        std::net::TcpListener::bind(addr).map_err(|e| format!("http bind {addr}: {e}"))?;
    listener
        .set_nonblocking(true)
        .map_err(|e| format!("http listener: {e}"))?;
    let addr = listener
        .local_addr()
        .map_err(|e| format!("http listener: {e}"))?;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::Builder::new()
        .name("http".into())
        .spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .expect("tokio runtime");
            rt.block_on(async move {
                let listener = match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => l,
                    Err(e) => return eprintln!("server: http listener: {e}"),
                };
                let served = axum::serve(listener, app)
                    .with_graceful_shutdown(async {
                        let _ = rx.await;
                    })
                    .await;
                if let Err(e) = served {
                    eprintln!("server: http stopped: {e}");
                }
            });
        })
        .map_err(|e| format!("spawn http thread: {e}"))?;
    Ok(HttpServer {
        addr,
        stop: Some(tx),
        thread: Some(thread),
    })
}
