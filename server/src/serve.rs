//! The policy server: a zenoh node answering `tether/policy/{model}/act` queries
//! with the certified action.
//!
//! - The model repository ([`artifacts::models`]: `DIR/NAME/VERSION/model.onnx`);
//!   the highest version of each name is served; a scan every `reload_every`
//!   picks up new versions, and a version that fails to load is logged and
//!   skipped (the previous one keeps serving).
//! - Queries are decoded and checked on the zenoh thread that delivers them
//!   (the queryable's callback; no hop to a loop of ours). A query that finds
//!   its model idle and nothing queued is inferred, projected and answered
//!   right there: one client pays no thread hop and no delay. Otherwise (the
//!   server is under load) it joins the model's queue, and the model's runner
//!   thread takes what is queued as one batch (up to `max_batch`, after
//!   waiting up to `max_delay` for a fuller one) into one ONNX call; while it
//!   waits, arrivals queue behind it. Queries of one zenoh session arrive
//!   on one link, in order: a burst from a single session is answered one by
//!   one, bursts from several sessions are batched.
//! - Every reply is certified ([`certificate::Certifier`]): projected onto the
//!   trust region of the request's expert action, then, with the safety layer
//!   on (the default), checked against the request's newest scan and moved to
//!   the nearest safe command when it is not safe; a failed inference or a
//!   non-finite output answers with the expert's action (itself checked) and
//!   the reason. The reply's status says which bound acted.
//! - Malformed queries get an `ErrorReply`; nothing a client sends stops the server.

use crate::hub::{Hub, HubConfig, HubError};
use crate::state::{Metrics, ModelInfo, ServerState};
use artifacts::ModelRepository;
use certificate::{
    Certifier, CertifyError, Obstacles, RegionError, Shield, ShieldConfig, Situation,
};
use protocol::{
    ActReply, ActRequest, ErrorReply, Message, ObservationLayout, RobotBody, VelocityLimits, keys,
};
use sim_worker::policy::{InferError, OnnxPolicy, PolicyError, PolicyOutput, PolicySession};
use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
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
    /// The safety layer's settings (None: off, the trust region alone).
    pub shield: Option<ShieldConfig>,
    /// The robots' footprint and acceleration limits the safety layer
    /// simulates commands with.
    pub body: RobotBody,
    /// How long a robot holds a command before the next (s): the safety
    /// layer's horizon before braking.
    pub control_period: f64,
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
    pub fn validate(&self) -> Result<(), ServeConfigError> {
        Certifier::new(self.default_limits, self.eps_max, self.make_shield()?)?;
        Ok(())
    }

    /// The safety layer these settings ask for, over the models' scans.
    pub fn make_shield(&self) -> Result<Option<Shield>, certificate::ShieldError> {
        Shield::from_settings(self.shield, self.body, self.control_period, &self.layout)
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
            shield: Some(ShieldConfig::default()),
            body: RobotBody::PAPER,
            control_period: sim_worker::world::WorldConfig::default()
                .episode
                .control_period,
        }
    }
}

/// Serving settings that certify nothing.
#[derive(Debug, thiserror::Error)]
pub enum ServeConfigError {
    #[error(transparent)]
    Region(#[from] RegionError),
    #[error(transparent)]
    Shield(#[from] certificate::ShieldError),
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
    #[error(transparent)]
    Shield(#[from] certificate::ShieldError),
}

/// One pending act query.
struct Pending {
    query: Query,
    request: ActRequest,
    received: Instant,
}

struct Served {
    version: u32,
    queue: Arc<ActQueue>,
}

/// A lock that a panic elsewhere does not make unusable: what it guards
/// (a queue, a session and its buffers) stays consistent between statements.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The certificate of a model: the trust region its card certifies (its
/// eps_max, inside the robot's limits and the card's action box: an actor
/// whose box is wider than the robot, as the paper's 2 tanh(.), is projected
/// into what the robot executes), and the safety layer if it is on.
fn certifier_for(policy: &OnnxPolicy, cfg: &ServeConfig) -> Result<Certifier, NotServable> {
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
    Ok(Certifier::new(limits, Some(eps), cfg.make_shield()?)?)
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

/// The act queue of one model version: queries wait here while a batch
/// runs; its runner thread takes them in batches.
struct ActQueue {
    name: String,
    version: u32,
    certifier: Certifier,
    /// The observation's layout: where the newest scan is.
    layout: ObservationLayout,
    max_batch: usize,
    max_delay: Duration,
    max_age: Duration,
    /// Bounded ([`ServeConfig::queue`]): a full queue answers 503.
    capacity: usize,
    state: Arc<ServerState>,
    pending: Mutex<VecDeque<Pending>>,
    /// Signalled at every arrival and at retirement (the runner thread waits on it).
    arrived: Condvar,
    /// Held by whoever runs a batch: the runner thread, or a callback
    /// answering a lone query.
    runner: Mutex<Runner>,
    /// Set (under the `pending` lock) when a newer version replaces this one
    /// or the server stops: the runner thread answers what is queued and ends.
    retired: AtomicBool,
}

/// What running a batch needs, reused from batch to batch.
struct Runner {
    session: PolicySession,
    batch: Vec<Pending>,
    obs: Vec<f32>,
    experts: Vec<[f32; 2]>,
    /// The safety layer's scan points, reused from request to request.
    obstacles: Obstacles,
}

/// Why a query was not queued.
enum Refused {
    Full,
    /// A newer version took over (or the server is stopping) since the
    /// query looked its model up.
    Retired,
}

impl ActQueue {
    /// Answer `p` here if the model is idle with nothing queued; otherwise
    /// queue it for the runner thread.
    /// A query not taken comes back with the reason.
    fn submit(&self, p: Pending) -> Option<(Pending, Refused)> {
        let mut q = lock(&self.pending);
        if q.is_empty()
            && let Ok(mut runner) = self.runner.try_lock()
        {
            drop(q);
            runner.batch.clear();
            runner.batch.push(p);
            self.run_batch(&mut runner);
            return None;
        }
        if self.retired.load(Ordering::Acquire) {
            return Some((p, Refused::Retired));
        }
        if q.len() >= self.capacity {
            return Some((p, Refused::Full));
        }
        q.push_back(p);
        drop(q);
        self.arrived.notify_one();
        None
    }

    /// The runner thread: batches of what is queued, until retired.
    fn run(&self) {
        loop {
            {
                let mut q = lock(&self.pending);
                while q.is_empty() {
                    if self.retired.load(Ordering::Acquire) {
                        return;
                    }
                    q = self
                        .arrived
                        .wait(q)
                        .unwrap_or_else(|poisoned| poisoned.into_inner());
                }
            }
            let mut runner = lock(&self.runner);
            while self.take_batch(&mut runner.batch) {
                self.run_batch(&mut runner);
            }
        }
    }

    /// Under the `pending` lock, so the runner thread cannot miss it between
    /// its check and its wait.
    fn retire(&self) {
        let _q = lock(&self.pending);
        self.retired.store(true, Ordering::Release);
        self.arrived.notify_all();
    }

    /// Move the next batch into `batch`: what is queued, up to `max_batch`,
    /// after waiting up to `max_delay` for a full one. False when empty.
    fn take_batch(&self, batch: &mut Vec<Pending>) -> bool {
        let mut q = lock(&self.pending);
        if q.is_empty() {
            return false;
        }
        if !self.max_delay.is_zero() {
            let deadline = Instant::now() + self.max_delay;
            while q.len() < self.max_batch {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    break;
                }
                q = self
                    .arrived
                    .wait_timeout(q, left)
                    .unwrap_or_else(|poisoned| poisoned.into_inner())
                    .0;
            }
        }
        let n = q.len().min(self.max_batch);
        batch.clear();
        batch.extend(q.drain(..n));
        true
    }

    /// Run one batch: answer the stale, infer the rest in one call, project
    /// each action, reply.
    fn run_batch(&self, r: &mut Runner) {
        let metrics = &self.state.metrics;
        let max_age = self.max_age;
        // Answer what waited too long without running it: its robot has
        // fallen back already, and running it would delay the rest.
        r.batch.retain(|p| {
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
        if r.batch.is_empty() {
            return;
        }
        let n = r.batch.len();
        metrics.batch_size.observe(n as f64);
        r.experts.clear();
        r.experts.extend(r.batch.iter().map(|p| p.request.expert));
        // A lone query's observation is the batch: no copy of its 11.5 KB.
        let obs: &[f32] = if let [p] = r.batch.as_slice() {
            &p.request.observation
        } else {
            r.obs.clear();
            for p in &r.batch {
                r.obs.extend_from_slice(&p.request.observation);
            }
            &r.obs
        };
        let outputs = r.session.infer_batch(obs, &r.experts).and_then(|v| {
            // A model that answers with the wrong size is a failed inference, not a panic.
            if v.len() == 2 * n {
                Ok(v)
            } else {
                Err(InferError::Outputs {
                    values: v.len(),
                    rows: n,
                })
            }
        });
        for (i, p) in r.batch.drain(..).enumerate() {
            self.answer(
                &p,
                outputs.as_ref().map(|v| [v[2 * i], v[2 * i + 1]]),
                &mut r.obstacles,
            );
        }
    }

    /// Certify one action for its request and reply.
    fn answer(&self, p: &Pending, output: Result<[f32; 2], &InferError>, obs: &mut Obstacles) {
        let metrics = &self.state.metrics;
        let req = &p.request;
        let e = [req.expert[0] as f64, req.expert[1] as f64];
        let raw = match output {
            Ok(a) => [a[0] as f64, a[1] as f64],
            Err(_) => [f64::NAN, f64::NAN],
        };
        // The newest scan is the window's last (the size was checked on arrival).
        // The request carries no queue of commands: a base that executes late
        // is checked with its queue by its robot agent, which refuses a reply
        // its own check finds unsafe.
        let beams = self.layout.beams;
        let newest = (self.layout.history - 1) * beams;
        let situation = Situation::new(
            &req.observation[newest..newest + beams],
            [req.velocity[0] as f64, req.velocity[1] as f64],
        );
        let c = match self.certifier.certify_with(raw, e, Some(&situation), obs) {
            Ok(c) => c,
            Err(CertifyError::Infeasible(why)) => {
                error_reply(metrics, &p.query, req.request_id, 422, why);
                return;
            }
            Err(e) => {
                error_reply(metrics, &p.query, req.request_id, 400, e.to_string());
                return;
            }
        };
        let reason = match output {
            Err(err) => format!("inference failed: {err}; {}", c.reason),
            Ok(_) => c.reason,
        };
        metrics.reply(c.status.name());
        self.state.robot_reply(&self.name, &req.robot, c.status);
        reply_message(
            &p.query,
            &Message::ActReply(ActReply {
                request_id: req.request_id,
                status: c.status,
                reason,
                model: self.name.clone(),
                model_version: self.version,
                certified: c.action,
                raw,
                deviation: c.deviation,
                eps_max: self
                    .certifier
                    .region
                    .as_ref()
                    .map_or(f64::NAN, |r| r.eps_max),
            }),
        );
        metrics.observe_act_latency(p.received.elapsed().as_secs_f64());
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
        if lock(models)
            .get(&name)
            .is_some_and(|s| s.version >= version)
        {
            continue;
        }
        let loaded = (|| -> Result<_, NotServable> {
            let p = OnnxPolicy::load(&name, &path, cfg.layout)?;
            if p.card.output != PolicyOutput::Command {
                return Err(NotServable::NotACommand);
            }
            let certifier = certifier_for(&p, cfg)?;
            let session = p.session()?;
            Ok((p, certifier, session))
        })();
        match loaded {
            Ok((policy, certifier, session)) => {
                let eps_max = certifier.region.as_ref().map_or(f64::NAN, |r| r.eps_max);
                let shielded = certifier.shield.is_some();
                let queue = Arc::new(ActQueue {
                    name: name.clone(),
                    version,
                    certifier,
                    layout: cfg.layout,
                    max_batch: cfg.max_batch.max(1),
                    max_delay: cfg.max_delay,
                    max_age: cfg.max_age,
                    capacity: cfg.queue.max(1),
                    state: state.clone(),
                    pending: Mutex::new(VecDeque::new()),
                    arrived: Condvar::new(),
                    runner: Mutex::new(Runner {
                        session,
                        batch: Vec::new(),
                        obs: Vec::new(),
                        experts: Vec::new(),
                        obstacles: Obstacles::default(),
                    }),
                    retired: AtomicBool::new(false),
                });
                let runner = queue.clone();
                std::thread::Builder::new()
                    .name(format!("act-{name}-{version}"))
                    .spawn(move || runner.run())
                    .expect("spawn an act runner");
                log.push(format!(
                    "serving {name} version {version} ({}, eps_max {eps_max}, safety layer {})",
                    policy.card.method,
                    if shielded { "on" } else { "off" }
                ));
                let mut infos = state.models.lock().expect("models lock");
                infos.insert(
                    name.clone(),
                    ModelInfo {
                        version,
                        method: policy.card.method.clone(),
                        eps_max,
                        path: path.display().to_string(),
                    },
                );
                state.metrics.models_loaded.set(infos.len() as i64);
                if let Some(old) = lock(models).insert(name, Served { version, queue }) {
                    old.queue.retire();
                }
            }
            Err(e) => {
                log.push(format!(
                    "not loading {name} version {version} ({}): {e}",
                    path.display()
                ));
                // Do not retry a broken version every scan: remember it as seen.
                if let Some(s) = lock(models).get_mut(&name) {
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
    let _commands = watch_commands(&session, state.clone())?;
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
    let acts = ActDispatch {
        models: models.clone(),
        obs_dim: cfg.layout.dim(),
        state: state.clone(),
    };
    // Queries are handled on the zenoh thread that delivers them (see the
    // module doc): no hop to a loop of ours.
    let _queryable = session
        .declare_queryable(key.clone())
        .callback(move |query| acts.handle(query))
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
                "stopping after {} act queries: {} inside, {} projected, {} expert, {} by the safety layer; errors 400 {} 404 {} 409 {} 503 {}",
                m.act_queries.get(),
                m.replies("policy"),
                m.replies("projected"),
                m.replies("expert"),
                m.replies("shielded") + m.replies("shielded_outside") + m.replies("brake"),
                m.errors(400),
                m.errors(404),
                m.errors(409),
                m.errors(503),
            );
            for served in lock(&models).values() {
                served.queue.retire();
            }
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
        std::thread::sleep(Duration::from_millis(100));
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

/// Keep each robot's mode (how its agent drove it last) from the commands
/// the agents publish.
fn watch_commands(
    session: &zenoh::Session,
    state: Arc<ServerState>,
) -> Result<zenoh::pubsub::Subscriber<()>, node::NodeError> {
    let key = keys::robot("*", keys::ROBOT_COMMAND);
    session
        .declare_subscriber(key.clone())
        .callback(move |sample| {
            let id = sample.key_expr().as_str().split('/').nth(2).unwrap_or("");
            if !keys::valid_name(id) {
                return;
            }
            if let Ok(Message::Twist(t)) = Message::decode(&sample.payload().to_bytes()) {
                state.robot_command(id, t.source);
            }
        })
        .wait()
        .map_err(|source| node::NodeError::Declare {
            what: "the robot command subscriber",
            key,
            source,
        })
}

/// What the act queryable's callback needs: the served models and the
/// request checks.
struct ActDispatch {
    models: Arc<Mutex<HashMap<String, Served>>>,
    obs_dim: usize,
    state: Arc<ServerState>,
}

impl ActDispatch {
    /// Decode and check one query, then queue it on its model (which may run
    /// it here and now); every refusal is answered.
    fn handle(&self, query: Query) {
        let metrics = &self.state.metrics;
        metrics.act_queries.inc();
        let received = Instant::now();
        let key = query.key_expr().clone();
        let name = key.as_str().split('/').nth(2).unwrap_or_default();
        let fail = |code: u16, id: u64, msg: String| error_reply(metrics, &query, id, code, msg);
        // The payload's bytes, copied only when zenoh holds them in pieces.
        let decoded = match query.payload() {
            Some(p) => Message::decode(&p.to_bytes()),
            None => Message::decode(&[]),
        };
        let request = match decoded {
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
        if request.observation.len() != self.obs_dim {
            return fail(
                409,
                request.request_id,
                format!(
                    "observation has {} values, the served models take {}",
                    request.observation.len(),
                    self.obs_dim
                ),
            );
        }
        let queue = {
            let m = lock(&self.models);
            match m.get(name) {
                Some(served) => served.queue.clone(),
                None => {
                    let known: Vec<&String> = m.keys().collect();
                    let msg = format!("no model {name:?} (serving {known:?})");
                    drop(m);
                    return fail(404, request.request_id, msg);
                }
            }
        };
        let pending = Pending {
            query,
            request,
            received,
        };
        let (p, why) = match queue.submit(pending) {
            None => return,
            Some((p, Refused::Full)) => {
                metrics.dropped("queue_full");
                let why = format!(
                    "model {name} is overloaded: {} queries queued",
                    queue.capacity
                );
                (p, why)
            }
            Some((p, Refused::Retired)) => (p, format!("model {name} is reloading")),
        };
        error_reply(metrics, &p.query, p.request.request_id, 503, why);
    }
}
