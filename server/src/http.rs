//! The server's HTTP side: `/healthz` (the process answers), `/readyz` (what it
//! serves and who is alive; 503 until there is something to serve) and
//! `/metrics` (Prometheus text format). The portal's routes (the study and the
//! operator dashboard) merge into the same router.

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
pub fn spawn(addr: SocketAddr, app: Router) -> std::io::Result<HttpServer> {
    let listener = std::net::TcpListener::bind(addr)?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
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
                    Err(e) => return tracing::error!("http listener: {e}"),
                };
                let served = axum::serve(listener, app)
                    .with_graceful_shutdown(async {
                        let _ = rx.await;
                    })
                    .await;
                if let Err(e) = served {
                    tracing::error!("http stopped: {e}");
                }
            });
        })?;
    Ok(HttpServer {
        addr,
        stop: Some(tx),
        thread: Some(thread),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::ModelInfo;
    use axum::body::Body;
    use axum::http::Request;
    use tower::ServiceExt;

    async fn get(app: Router, path: &str) -> (StatusCode, String) {
        let r = app
            .oneshot(Request::get(path).body(Body::empty()).unwrap())
            .await
            .unwrap();
        let status = r.status();
        let bytes = axum::body::to_bytes(r.into_body(), 1 << 20).await.unwrap();
        (status, String::from_utf8(bytes.to_vec()).unwrap())
    }

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
    }

    #[test]
    fn health_readiness_and_metrics() {
        rt().block_on(async {
            let state = AppState::default();
            let app = router(state.clone());
            assert_eq!(
                get(app.clone(), "/healthz").await,
                (StatusCode::OK, "ok\n".into())
            );
            // Nothing to serve yet: not ready.
            let (code, body) = get(app.clone(), "/readyz").await;
            assert_eq!(code, StatusCode::SERVICE_UNAVAILABLE);
            let v: serde_json::Value = serde_json::from_str(&body).unwrap();
            assert_eq!(v["ready"], false);

            state.models.lock().unwrap().insert(
                "m".into(),
                ModelInfo {
                    version: 3,
                    method: "td3oe".into(),
                    eps_max: 0.5,
                    path: "models/m/3/model.onnx".into(),
                },
            );
            state.set_alive("robot", "r1", true);
            state.set_alive("worker", "w1", true);
            state.set_alive("worker", "w1", false);
            state.metrics.act_queries.inc();
            state.metrics.reply("projected");
            state.metrics.error(409);
            state.metrics.act_latency.observe(0.0004);
            state.metrics.transition_workers_waiting.set(2);
            let (code, body) = get(app.clone(), "/readyz").await;
            assert_eq!(code, StatusCode::OK);
            let v: serde_json::Value = serde_json::from_str(&body).unwrap();
            assert_eq!(v["models"]["m"]["version"], 3);
            assert_eq!(v["alive"]["robot"][0], "r1");
            assert_eq!(v["alive"]["worker"].as_array().unwrap().len(), 0);

            let (code, text) = get(app, "/metrics").await;
            assert_eq!(code, StatusCode::OK);
            for line in [
                "tether_act_queries_total 1",
                "tether_act_replies_total{status=\"projected\"} 1",
                "tether_act_errors_total{code=\"409\"} 1",
                "tether_act_latency_seconds_count 1",
                "tether_act_latency_seconds_bucket{le=\"0.00064\"} 1",
                "tether_alive{role=\"robot\"} 1",
                "tether_alive{role=\"worker\"} 0",
                "tether_transition_workers_waiting 2",
            ] {
                assert!(
                    text.lines().any(|l| l == line),
                    "missing {line:?} in\n{text}"
                );
            }
        });
    }
}
