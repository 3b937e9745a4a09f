//! The policy server: a zenoh node answering `tether/policy/{model}/act` queries
//! with the certified action.
//!
//! - The model repository ([`artifacts::models`]: `DIR/NAME/VERSION/model.onnx`);
//!   the highest version of each name is served; a scan every `reload_every`
//!   picks up new versions, and a version that fails to load is logged and
//!   skipped (the previous one keeps serving).
//! - Each model has a batcher thread: concurrent queries are gathered for up to
//!   `max_delay` or `max_batch` and run as one ONNX call.
//! - Every reply is projected onto the trust region of the request's expert action
//!   (`TrustRegion::project`); a failed inference, a non-finite output or a failed
//!   solve answers with the expert's action and the reason.
//! - Malformed queries get an `ErrorReply`; nothing a client sends stops the server.

use crate::hub::{Hub, HubConfig, HubError};
use crate::state::{Metrics, ModelInfo, ServerState};
use crate::trust_region::{ProjectionKind, RegionError, TrustRegion};
use artifacts::ModelRepository;
use protocol::{
    ActReply, ActRequest, ActStatus, ErrorReply, Message, ObservationLayout, VelocityLimits, keys,
};
use sim_worker::policy::{InferError, OnnxPolicy, PolicyError, PolicyOutput, PolicySession};
use std::collections::HashMap;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::query::Query;

#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Where the zenoh node listens and connects (or its configuration file).
    pub endpoints: node::Endpoints,
    pub models: ModelRepository,
    /// The observation the models must take.
    pub layout: ObservationLayout,
    pub max_batch: usize,
    pub max_delay: Duration,
    pub reload_every: Duration,
    /// HTTP address of /healthz, /readyz, /metrics (None: no HTTP).
    pub http: Option<std::net::SocketAddr>,
    /// Host a training run: ingest transitions, train, publish actors.
    pub training: Option<HubConfig>,
    /// The robot's velocity limits: the trust region's box (inside the card's).
    pub default_limits: VelocityLimits,
    /// A radius tighter than the cards' to project onto (None: each card's).
    pub eps_max: Option<f64>,
    /// Act queries waiting per model at most; more are answered 503 and
    /// counted (`tether_act_dropped{reason="queue_full"}`).
    pub queue: usize,
    /// An act query that waited longer than this when its batch runs is
    /// answered 503 instead of run: its robot has fallen back already
    /// (`tether_act_dropped{reason="stale"}`).
    pub max_age: Duration,
}

impl ServeConfig {
    /// Settings that cannot serve anything, refused before the node starts.
    pub fn validate(&self) -> Result<(), RegionError> {
        if let Some(e) = self.eps_max {
            TrustRegion::new(e, self.default_limits)?;
        }
        Ok(())
    }
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            endpoints: node::Endpoints::listen_on(node::DEFAULT_ENDPOINT),
            models: ModelRepository::new("models"),
            layout: sim_worker::world::WorldConfig::default().observation_layout(),
            max_batch: 32,
            max_delay: Duration::ZERO,
            reload_every: Duration::from_secs(1),
            http: None,
            training: None,
            default_limits: VelocityLimits::PAPER,
            queue: 256,
            max_age: Duration::from_millis(250),
            eps_max: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Node(#[from] node::NodeError),
    #[error(transparent)]
    Hub(#[from] HubError),
    #[error("http on {addr}: {source}")]
    Http {
        addr: std::net::SocketAddr,
        #[source]
        source: std::io::Error,
    },
    #[error("the act queryable closed: {0}")]
    Closed(String),
}

/// Why a model version is not served.
#[derive(Debug, thiserror::Error)]
enum NotServable {
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error("outputs planner parameters, not a command: not servable by act")]
    NotACommand,
    #[error("the model has no eps_max in its card: it carries no certificate")]
    NoCertificate,
    #[error(
        "--eps-max {e} is looser than the {certified} the model's card certifies: only a tighter radius may override it"
    )]
    LooserThanCertified { e: f64, certified: f64 },
    #[error("the card's action box {0:?}..{1:?} does not overlap the robot's velocity limits")]
    DisjointBox([f64; 2], [f64; 2]),
    #[error(transparent)]
    Region(#[from] RegionError),
}

/// One pending act query.
struct Pending {
    query: Query,
    request: ActRequest,
    received: Instant,
}

struct Served {
    version: u32,
    /// Bounded ([`ServeConfig::queue`]): a full queue answers 503.
    tx: SyncSender<Pending>,
}

/// The trust region a model's card certifies: its eps_max, inside the robot's
/// limits and the card's action box (an actor whose box is wider than the
/// robot, as the paper's 2 tanh(.), is projected into what the robot executes).
fn region_for(policy: &OnnxPolicy, cfg: &ServeConfig) -> Result<TrustRegion, NotServable> {
    let certified = policy.card.eps_max.ok_or(NotServable::NoCertificate)?;
    let eps = match cfg.eps_max {
        Some(e) if e > certified => return Err(NotServable::LooserThanCertified { e, certified }),
        Some(e) => e,
        None => certified,
    };
    let limits = match policy.card.velocity_box() {
        Some((low, high)) => VelocityLimits { low, high }
            .intersect(&cfg.default_limits)
            .ok_or(NotServable::DisjointBox(low, high))?,
        None => cfg.default_limits,
    };
    Ok(TrustRegion::new(eps, limits)?)
}

fn reply_message(query: &Query, m: &Message) {
    let bytes = m
        .encode()
        .expect("replies are within the protocol's limits");
    if let Err(e) = query.reply(query.key_expr().clone(), bytes).wait() {
        tracing::warn!("reply failed: {e}");
    }
}

/// Answers with an error, counted by its code.
fn error_reply(metrics: &Metrics, query: &Query, request_id: u64, code: u16, message: String) {
    metrics.error(code);
    reply_message(
        query,
        &Message::ErrorReply(ErrorReply {
            request_id,
            code,
            message,
        }),
    );
}

/// The batcher of one model version: gather, run once, project, reply.
struct Batcher {
    name: String,
    version: u32,
    session: PolicySession,
    region: TrustRegion,
    max_batch: usize,
    max_delay: Duration,
    max_age: Duration,
    state: Arc<ServerState>,
}

fn batcher(b: Batcher, rx: Receiver<Pending>) {
    let Batcher {
        name,
        version,
        mut session,
        region,
        max_batch,
        max_delay,
        max_age,
        state,
    } = b;
    let metrics = &state.metrics;
    let obs_dim = session.policy.obs_dim;
    while let Ok(first) = rx.recv() {
        let mut batch = vec![first];
        let deadline = Instant::now() + max_delay;
        while batch.len() < max_batch {
            let left = deadline.saturating_duration_since(Instant::now());
            match rx.recv_timeout(left) {
                Ok(p) => batch.push(p),
                Err(_) => break,
            }
        }
        // Answer what waited too long without running it: its robot has
        // fallen back already, and running it would delay the rest.
        batch.retain(|p| {
            let waited = p.received.elapsed();
            if waited <= max_age {
                return true;
            }
            metrics.dropped("stale");
            let message = format!(
                "stale: waited {} ms, more than {} ms",
                waited.as_millis(),
                max_age.as_millis()
            );
            error_reply(metrics, &p.query, p.request.request_id, 503, message);
            false
        });
        if batch.is_empty() {
            continue;
        }
        metrics.batch_size.observe(batch.len() as f64);
        let mut obs = Vec::with_capacity(batch.len() * obs_dim);
        let experts: Vec<[f32; 2]> = batch.iter().map(|p| p.request.expert).collect();
        for p in &batch {
            obs.extend_from_slice(&p.request.observation);
        }
        let outputs = session.infer_batch(&obs, &experts).and_then(|v| {
            // A model that answers with the wrong size is a failed inference, not a panic.
            if v.len() == 2 * batch.len() {
                Ok(v)
            } else {
                Err(InferError::Outputs {
                    values: v.len(),
                    rows: batch.len(),
                })
            }
        });
        for (i, p) in batch.iter().enumerate() {
            let e = [p.request.expert[0] as f64, p.request.expert[1] as f64];
            let raw = match &outputs {
                Ok(v) => [v[2 * i] as f64, v[2 * i + 1] as f64],
                Err(_) => [f64::NAN, f64::NAN],
            };
            let proj = region.project(raw, e);
            if let ProjectionKind::Infeasible(why) = &proj.kind {
                error_reply(metrics, &p.query, p.request.request_id, 422, why.clone());
                continue;
            }
            let (status, reason) = match (&proj.kind, &outputs) {
                (_, Err(err)) => (ActStatus::Expert, format!("inference failed: {err}")),
                (ProjectionKind::Inside, _) => (ActStatus::Policy, String::new()),
                (ProjectionKind::Ball | ProjectionKind::Solver, _) => {
                    (ActStatus::Projected, String::new())
                }
                (ProjectionKind::Expert(r) | ProjectionKind::Infeasible(r), _) => {
                    (ActStatus::Expert, r.clone())
                }
            };
            metrics.reply(match status {
                ActStatus::Policy => "policy",
                ActStatus::Projected => "projected",
                ActStatus::Expert => "expert",
            });
            reply_message(
                &p.query,
                &Message::ActReply(ActReply {
                    request_id: p.request.request_id,
                    status,
                    reason,
                    model: name.clone(),
                    model_version: version,
                    certified: proj.action,
                    raw,
                    deviation: proj.deviation,
                    eps_max: region.eps_max,
                }),
            );
            metrics.observe_act_latency(p.received.elapsed().as_secs_f64());
        }
    }
}

/// Load (or reload) the repository's models; returns what changed, for the log.
fn refresh(
    models: &Mutex<HashMap<String, Served>>,
    cfg: &ServeConfig,
    state: &Arc<ServerState>,
) -> Vec<String> {
    let mut log = Vec::new();
    for artifacts::ModelVersion {
        name,
        version,
        path,
    } in cfg.models.latest()
    {
        {
            let m = models.lock().expect("models lock");
            if m.get(&name).is_some_and(|s| s.version >= version) {
                continue;
            }
        }
        let loaded = (|| -> Result<_, NotServable> {
            let p = OnnxPolicy::load(&name, &path, cfg.layout)?;
            if p.card.output != PolicyOutput::Command {
                return Err(NotServable::NotACommand);
            }
            let region = region_for(&p, cfg)?;
            let session = p.session()?;
            Ok((p, region, session))
        })();
        match loaded {
            Ok((policy, region, session)) => {
                let (tx, rx) = sync_channel(cfg.queue.max(1));
                let b = Batcher {
                    name: name.clone(),
                    version,
                    session,
                    region: region.clone(),
                    max_batch: cfg.max_batch.max(1),
                    max_delay: cfg.max_delay,
                    max_age: cfg.max_age,
                    state: state.clone(),
                };
                std::thread::Builder::new()
                    .name(format!("batcher-{name}-{version}"))
                    .spawn(move || batcher(b, rx))
                    .expect("spawn batcher");
                log.push(format!(
                    "serving {name} version {version} ({}, eps_max {})",
                    policy.card.method, region.eps_max
                ));
                let mut infos = state.models.lock().expect("models lock");
                infos.insert(
                    name.clone(),
                    ModelInfo {
                        version,
                        method: policy.card.method.clone(),
                        eps_max: region.eps_max,
                        path: path.display().to_string(),
                    },
                );
                state.metrics.models_loaded.set(infos.len() as i64);
                models
                    .lock()
                    .expect("models lock")
                    .insert(name, Served { version, tx });
            }
            Err(e) => {
                log.push(format!(
                    "not loading {name} version {version} ({}): {e}",
                    path.display()
                ));
                // Do not retry a broken version every scan: remember it as seen.
                let mut m = models.lock().expect("models lock");
                if let Some(s) = m.get_mut(&name) {
                    s.version = s.version.max(version);
                }
            }
        }
    }
    log
}

/// How long a server whose training run has finished keeps answering.
const FINISHED_LINGER: Duration = Duration::from_secs(3);

/// Run the server until `stop` returns true (checked every 100 ms) or, with a
/// training run, until the run has finished.
pub fn serve(cfg: ServeConfig, stop: &dyn Fn() -> bool) -> Result<(), ServeError> {
    serve_with_state(cfg, Arc::new(ServerState::default()), stop)
}

/// [`serve`] updating `state` (shared with a portal in the same process).
pub fn serve_with_state(
    cfg: ServeConfig,
    state: Arc<ServerState>,
    stop: &dyn Fn() -> bool,
) -> Result<(), ServeError> {
    let session = node::open(&cfg.endpoints)?;
    let id = format!("{}", session.zid());
    let _token = node::alive(&session, "server", &id)?;
    let _alive = watch_liveliness(&session, state.clone())?;
    let _http = match cfg.http {
        Some(addr) => {
            let h = crate::http::spawn(addr, crate::http::router(state.clone()))
                .map_err(|source| ServeError::Http { addr, source })?;
            tracing::info!("http on http://{}", h.addr);
            Some(h)
        }
        None => None,
    };
    let models: Arc<Mutex<HashMap<String, Served>>> = Arc::new(Mutex::new(HashMap::new()));
    for line in refresh(&models, &cfg, &state) {
        tracing::info!("{line}");
    }
    let hub = match &cfg.training {
        Some(t) => Some(Hub::start(
            &session,
            t.clone(),
            cfg.models.clone(),
            state.clone(),
        )?),
        None => None,
    };
    let key = format!("{}/policy/*/act", keys::PREFIX);
    let queryable = session
        .declare_queryable(key.clone())
        .wait()
        .map_err(|source| node::NodeError::Declare {
            what: "the act queryable",
            key: key.clone(),
            source,
        })?;
    tracing::info!("listening on {:?}, answering {key}", cfg.endpoints.listen);
    let mut last_scan = Instant::now();
    let mut finished_at: Option<Instant> = None;
    loop {
        if finished_at.is_none() && hub.as_ref().is_some_and(|h| h.finished()) {
            finished_at = Some(Instant::now());
        }
        // Once a run is over, keep answering a little while, so that every
        // worker hears "finished" instead of a silence it would wait out.
        let lingered = finished_at.is_some_and(|t| t.elapsed() >= FINISHED_LINGER);
        if stop() || lingered {
            let m = &state.metrics;
            tracing::info!(
                "stopping after {} act queries: {} inside, {} projected, {} expert; errors 400 {} 404 {} 409 {} 503 {}",
                m.act_queries.get(),
                m.replies("policy"),
                m.replies("projected"),
                m.replies("expert"),
                m.errors(400),
                m.errors(404),
                m.errors(409),
                m.errors(503),
            );
            return match hub {
                Some(h) => Ok(h.stop()?),
                None => Ok(()),
            };
        }
        if last_scan.elapsed() >= cfg.reload_every {
            for line in refresh(&models, &cfg, &state) {
                tracing::info!("{line}");
            }
            last_scan = Instant::now();
        }
        let query = match queryable.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(q)) => q,
            Ok(None) => continue,
            Err(e) => return Err(ServeError::Closed(e.to_string())),
        };
        state.metrics.act_queries.inc();
        handle_query(query, &models, &cfg, &state);
    }
}

/// Keep `state.alive` in step with the liveliness tokens on the network.
fn watch_liveliness(
    session: &zenoh::Session,
    state: Arc<ServerState>,
) -> Result<zenoh::pubsub::Subscriber<()>, node::NodeError> {
    session
        .liveliness()
        .declare_subscriber(keys::alive_all())
        .history(true)
        .callback(move |sample| {
            let key = sample.key_expr().as_str();
            let mut parts = key.split('/').skip(2);
            if let (Some(role), Some(id)) = (parts.next(), parts.next()) {
                let alive = sample.kind() == zenoh::sample::SampleKind::Put;
                state.set_alive(role, id, alive);
            }
        })
        .wait()
        .map_err(|source| node::NodeError::Declare {
            what: "the liveliness subscriber",
            key: keys::alive_all(),
            source,
        })
}

fn handle_query(
    query: Query,
    models: &Mutex<HashMap<String, Served>>,
    cfg: &ServeConfig,
    state: &ServerState,
) {
    let key = query.key_expr().as_str().to_string();
    let name = key.split('/').nth(2).unwrap_or_default().to_string();
    let bytes = query
        .payload()
        .map(|p| p.to_bytes().to_vec())
        .unwrap_or_default();
    let received = Instant::now();
    let fail = |code: u16, id: u64, msg: String| error_reply(&state.metrics, &query, id, code, msg);
    let request = match Message::decode(&bytes) {
        Ok(Message::ActRequest(r)) => r,
        Ok(other) => {
            return fail(
                400,
                0,
                format!("expected an ActRequest, got {:?}", other.kind()),
            );
        }
        Err(e) => return fail(400, 0, format!("malformed request: {e}")),
    };
    if request.observation.len() != cfg.layout.dim() {
        return fail(
            409,
            request.request_id,
            format!(
                "observation has {} values, the served models take {}",
                request.observation.len(),
                cfg.layout.dim()
            ),
        );
    }
    let m = models.lock().expect("models lock");
    let Some(served) = m.get(&name) else {
        let known: Vec<&String> = m.keys().collect();
        let msg = format!("no model {name:?} (serving {known:?})");
        drop(m);
        return fail(404, request.request_id, msg);
    };
    let pending = Pending {
        query,
        request,
        received,
    };
    let (p, why) = match served.tx.try_send(pending) {
        Ok(()) => return,
        Err(TrySendError::Full(p)) => {
            state.metrics.dropped("queue_full");
            (
                p,
                format!("model {name} is overloaded: {} queries queued", cfg.queue),
            )
        }
        Err(TrySendError::Disconnected(p)) => (p, format!("model {name} is reloading")),
    };
    drop(m);
    error_reply(&state.metrics, &p.query, p.request.request_id, 503, why);
}
