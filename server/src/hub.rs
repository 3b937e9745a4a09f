//! Distributed training: the server hosts one run's learner and any number of
//! sim workers (`sim_worker train`, on any machine) feed it over zenoh.
//!
//! - Workers send `TransitionBatch`es as queries on `tether/train/{run}/transitions`;
//!   each is validated (sizes, the world's observation layout, magnitudes), pooled
//!   and queued for the learner thread. The queue is bounded: when it is full the
//!   reply is a `TrainAck` with `accepted = 0` and a retry delay, the worker keeps
//!   its batch and sends it again, so a fast worker slows down instead of filling
//!   memory, and nothing acknowledged is lost.
//! - The learner does one update per ingested transition after the warm-up (the
//!   update-to-data ratio of Algorithm 1), taking new batches only while it owes
//!   fewer than `max_owed` updates: that is where the backpressure comes from.
//! - Every `publish_every` updates it exports the actor to ONNX and publishes an
//!   `ActorVersion` on `tether/train/{run}/actor` (a get there returns the latest,
//!   for workers that join late), and writes it into the model repository as
//!   `models/{run}/{version}/model.onnx`, so the act server serves it too.
//! - Workers come and go: nothing in the learner waits for a particular one.
//!
//! Unlike `server train`, a distributed run is not repeatable: which worker's
//! batch arrives first depends on timing.

use crate::learner::nets::pool_observation;
use crate::learner::replay::{ReplayBuffer, Transition};
use crate::learner::train::{Learner, Method, Progress, TrainConfig, Window, save};
use crate::state::{ServerState, TrainingInfo};
use protocol::{ActorVersion, ErrorReply, Message, TrainAck, TransitionBatch, keys};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sim_worker::planner::PlannerKind;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::query::Query;

/// Largest magnitude accepted in an observation or reward: beyond it a value is
/// a sensor or worker fault, and one such transition can wreck the critic.
pub const MAX_MAGNITUDE: f32 = 1e4;

#[derive(Debug, Clone)]
pub struct HubConfig {
    pub run: String,
    pub method: Method,
    pub expert: PlannerKind,
    /// Stop after this many learner updates.
    pub updates: u64,
    pub seed: u64,
    /// Run directory: metrics.jsonl, episodes.jsonl, checkpoint/, model.onnx, summary.json.
    pub out: PathBuf,
    pub publish_every: u64,
    /// Ingest queue, in batches.
    pub queue_batches: usize,
    /// Updates the learner may owe before it stops taking batches.
    pub max_owed: u64,
    /// The retry delay a refused worker is told.
    pub retry_after: Duration,
    pub train: TrainConfig,
}

impl HubConfig {
    pub fn new(run: &str, method: Method, expert: PlannerKind, out: PathBuf) -> HubConfig {
        HubConfig {
            run: run.to_string(),
            method,
            expert,
            updates: 100_000,
            seed: 1,
            out,
            publish_every: 250,
            queue_batches: 8,
            max_owed: 256,
            retry_after: Duration::from_millis(100),
            train: TrainConfig::default(),
        }
    }

    fn validate(&self) -> Result<(), String> {
        if !keys::valid_name(&self.run) {
            return Err(format!(
                "run name {:?}: 1-64 characters of [A-Za-z0-9_.-]",
                self.run
            ));
        }
        if !matches!(self.method, Method::Td3oe | Method::Td3) {
            return Err(format!(
                "distributed training runs td3oe and td3 (workers act with a command actor); {} trains with `server train`",
                self.method.name()
            ));
        }
        if self.publish_every == 0 || self.queue_batches == 0 || self.max_owed == 0 {
            return Err("publish_every, queue_batches and max_owed must be positive".into());
        }
        // Updates are owed from the warm-up's end on; they need a full batch.
        if (self.train.warmup_steps as usize) < self.train.td3.batch {
            return Err(format!(
                "warmup_steps ({}) must be at least the batch size ({})",
                self.train.warmup_steps, self.train.td3.batch
            ));
        }
        self.train.validate().map_err(|e| e.to_string())
    }
}

/// One validated, pooled transition on its way to the learner.
struct Pooled {
    obs: Vec<f32>,
    action: Vec<f32>,
    expert: [f32; 2],
    next_expert: [f32; 2],
    reward: f32,
    next_obs: Vec<f32>,
    done: bool,
}

struct Ingest {
    worker: String,
    /// The actor version the worker acted with.
    actor_version: u32,
    transitions: Vec<Pooled>,
}

/// What the zenoh callbacks and the learner thread share.
#[derive(Default)]
struct Shared {
    updates: AtomicU64,
    buffered: AtomicU64,
    actor_version: AtomicU32,
    /// The latest `ActorVersion`, encoded.
    latest_actor: Mutex<Option<Vec<u8>>>,
    stop: AtomicBool,
    /// Batches waiting for the learner (the queue's length).
    queued: AtomicUsize,
    /// False once the learner has stopped taking transitions. Checked and
    /// acted on under the lock, so no batch is acknowledged after the learner
    /// has drained the queue for the last time.
    accepting: Mutex<bool>,
}

pub struct Hub {
    shared: Arc<Shared>,
    thread: Option<std::thread::JoinHandle<Result<(), String>>>,
    _transitions: zenoh::query::Queryable<()>,
    _actor: zenoh::query::Queryable<()>,
    _episodes: zenoh::pubsub::Subscriber<()>,
}

impl Hub {
    pub fn start(
        session: &zenoh::Session,
        cfg: HubConfig,
        models: &Path,
        state: Arc<ServerState>,
    ) -> Result<Hub, String> {
        cfg.validate()?;
        std::fs::create_dir_all(&cfg.out).map_err(|e| format!("{}: {e}", cfg.out.display()))?;
        let learner = Learner::new(cfg.method, &cfg.train, cfg.seed).map_err(|e| e.to_string())?;
        let net = cfg.train.net_for(cfg.method);
        let shared = Arc::new(Shared {
            accepting: Mutex::new(true),
            ..Default::default()
        });
        let (tx, rx) = std::sync::mpsc::sync_channel::<Ingest>(cfg.queue_batches);
        let (etx, erx) = std::sync::mpsc::channel::<protocol::EpisodeRecord>();
        *state.training.lock().expect("training lock") = Some(TrainingInfo {
            run: cfg.run.clone(),
            method: cfg.method.name().into(),
            expert: cfg.expert.name().into(),
            target_updates: cfg.updates,
            ..Default::default()
        });

        let ingest = IngestCheck {
            obs_dim: cfg.train.world.observation_dim(),
            action_dim: net.action_dim(),
            capacity: cfg.train.buffer as u64,
            retry_ms: cfg.retry_after.as_millis() as u32,
            queue_batches: cfg.queue_batches,
            net: net.clone(),
        };
        let (sh, st) = (shared.clone(), state.clone());
        let transitions = session
            .declare_queryable(keys::transitions(&cfg.run))
            .callback(move |q| ingest.handle(q, &tx, &sh, &st))
            .wait()
            .map_err(|e| format!("transitions queryable: {e}"))?;
        let sh = shared.clone();
        let actor = session
            .declare_queryable(keys::actor(&cfg.run))
            .callback(move |q| {
                let latest = sh.latest_actor.lock().expect("actor lock").clone();
                let bytes = latest.unwrap_or_else(|| {
                    Message::ErrorReply(ErrorReply {
                        request_id: 0,
                        code: 503,
                        message:
                            "no actor yet: the learner is warming up (act with the noisy expert)"
                                .into(),
                    })
                    .encode()
                    .expect("error replies encode")
                });
                if let Err(e) = q.reply(q.key_expr().clone(), bytes).wait() {
                    eprintln!("hub: actor reply failed: {e}");
                }
            })
            .wait()
            .map_err(|e| format!("actor queryable: {e}"))?;
        let episodes = session
            .declare_subscriber(keys::episodes(&cfg.run))
            .callback(move |s| match Message::decode(&s.payload().to_bytes()) {
                Ok(Message::EpisodeRecord(e)) => {
                    let _ = etx.send(e);
                }
                Ok(other) => eprintln!("hub: ignoring a {:?} on the episodes key", other.kind()),
                Err(e) => eprintln!("hub: malformed episode record: {e}"),
            })
            .wait()
            .map_err(|e| format!("episodes subscriber: {e}"))?;

        let ctx = LearnerLoop {
            cfg: cfg.clone(),
            models: models.to_path_buf(),
            session: session.clone(),
            shared: shared.clone(),
            state,
            learner,
            buffer: ReplayBuffer::new(net.pooled_dim(), net.action_dim(), cfg.train.buffer),
        };
        let thread = std::thread::Builder::new()
            .name(format!("learner-{}", cfg.run))
            .spawn(move || ctx.run(rx, erx))
            .map_err(|e| format!("spawn learner: {e}"))?;
        eprintln!(
            "hub: training {} ({} against {}) for {} updates; workers send to {}",
            cfg.run,
            cfg.method.name(),
            cfg.expert.name(),
            cfg.updates,
            keys::transitions(&cfg.run)
        );
        Ok(Hub {
            shared,
            thread: Some(thread),
            _transitions: transitions,
            _actor: actor,
            _episodes: episodes,
        })
    }

    /// The learner has stopped taking transitions (done, or failed).
    pub fn finished(&self) -> bool {
        !*self.shared.accepting.lock().expect("gate lock")
    }

    /// Stop the learner (if it has not finished) and wait for it to save.
    pub fn stop(mut self) -> Result<(), String> {
        self.shared.stop.store(true, Ordering::Release);
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err("the learner thread panicked".into()),
            None => Ok(()),
        }
    }
}

fn reply(q: Query, m: Message) {
    let bytes = m.encode().expect("acks encode");
    if let Err(e) = q.reply(q.key_expr().clone(), bytes).wait() {
        eprintln!("hub: ack failed: {e}");
    }
}

/// Validation of incoming batches (runs on zenoh's threads).
struct IngestCheck {
    obs_dim: usize,
    action_dim: usize,
    capacity: u64,
    retry_ms: u32,
    queue_batches: usize,
    net: crate::learner::nets::NetConfig,
}

impl IngestCheck {
    fn handle(&self, q: Query, tx: &SyncSender<Ingest>, sh: &Shared, st: &ServerState) {
        let ack = |accepted: u32, retry_after_ms: u32, reason: String| {
            Message::TrainAck(TrainAck {
                accepted,
                buffered: sh.buffered.load(Ordering::Relaxed),
                capacity: self.capacity,
                updates: sh.updates.load(Ordering::Relaxed),
                actor_version: sh.actor_version.load(Ordering::Relaxed),
                retry_after_ms,
                reason,
            })
        };
        let busy = || {
            st.metrics.transition_batches_deferred.inc();
            ack(0, self.retry_ms, "learner busy: send again".into())
        };
        // A full queue answers before decoding: a waiting worker's resends
        // must not take CPU from the learner.
        if sh.queued.load(Ordering::Acquire) >= self.queue_batches {
            return reply(q, busy());
        }
        let bytes = q
            .payload()
            .map(|p| p.to_bytes().to_vec())
            .unwrap_or_default();
        let reply_msg = match self.check(&bytes) {
            Err(msg) => {
                st.metrics.transition_batches_rejected.inc();
                eprintln!("hub: rejected a transition batch: {msg}");
                Message::ErrorReply(ErrorReply {
                    request_id: 0,
                    code: 400,
                    message: msg,
                })
            }
            Ok(ingest) => {
                let n = ingest.transitions.len() as u32;
                let accepting = sh.accepting.lock().expect("gate lock");
                if !*accepting {
                    drop(accepting);
                    return reply(q, ack(0, 0, "the run has finished".into()));
                }
                // Count first: the learner may take the batch before try_send returns.
                sh.queued.fetch_add(1, Ordering::AcqRel);
                match tx.try_send(ingest) {
                    Ok(()) => {
                        st.metrics.transitions_ingested.inc_by(n as u64);
                        ack(n, 0, String::new())
                    }
                    Err(TrySendError::Full(_)) => {
                        sh.queued.fetch_sub(1, Ordering::AcqRel);
                        busy()
                    }
                    Err(TrySendError::Disconnected(_)) => {
                        sh.queued.fetch_sub(1, Ordering::AcqRel);
                        ack(0, 0, "the run has stopped".into())
                    }
                }
            }
        };
        reply(q, reply_msg);
    }

    fn check(&self, bytes: &[u8]) -> Result<Ingest, String> {
        let batch: TransitionBatch = match Message::decode(bytes) {
            Ok(Message::TransitionBatch(b)) => b,
            Ok(other) => {
                return Err(format!(
                    "expected a TransitionBatch, got {:?}",
                    other.kind()
                ));
            }
            Err(e) => return Err(format!("malformed transition batch: {e}")),
        };
        if !keys::valid_name(&batch.worker) {
            return Err(format!(
                "worker name {:?} is not a valid name",
                batch.worker
            ));
        }
        let mut transitions = Vec::with_capacity(batch.transitions.len());
        for (i, t) in batch.transitions.iter().enumerate() {
            if t.observation.len() != self.obs_dim || t.action.len() != self.action_dim {
                return Err(format!(
                    "transition {i}: observation {} and action {} values, this run takes {} and {}",
                    t.observation.len(),
                    t.action.len(),
                    self.obs_dim,
                    self.action_dim
                ));
            }
            let big = |v: &[f32]| v.iter().any(|x| x.abs() > MAX_MAGNITUDE);
            if big(&t.observation)
                || big(&t.next_observation)
                || big(&t.action)
                || big(&t.expert)
                || big(&t.next_expert)
                || t.reward.abs() > MAX_MAGNITUDE
            {
                return Err(format!(
                    "transition {i}: a value beyond +-{MAX_MAGNITUDE} (a sensor or worker fault)"
                ));
            }
            transitions.push(Pooled {
                obs: pool_observation(&self.net, &t.observation),
                action: t.action.clone(),
                expert: t.expert,
                next_expert: t.next_expert,
                reward: t.reward,
                next_obs: pool_observation(&self.net, &t.next_observation),
                // A time limit is not a terminal state: bootstrap (see train.rs).
                done: t.done,
            });
        }
        Ok(Ingest {
            worker: batch.worker,
            actor_version: batch.actor_version,
            transitions,
        })
    }
}

struct LearnerLoop {
    cfg: HubConfig,
    models: PathBuf,
    session: zenoh::Session,
    shared: Arc<Shared>,
    state: Arc<ServerState>,
    learner: Learner,
    buffer: ReplayBuffer,
}

impl LearnerLoop {
    fn run(
        mut self,
        rx: Receiver<Ingest>,
        episodes: Receiver<protocol::EpisodeRecord>,
    ) -> Result<(), String> {
        let r = self.train(&rx, &episodes);
        // Whatever happened (an error too), stop taking transitions.
        *self.shared.accepting.lock().expect("gate lock") = false;
        if let Some(t) = self.state.training.lock().expect("training lock").as_mut() {
            t.finished = true;
        }
        r
    }

    fn train(
        &mut self,
        rx: &Receiver<Ingest>,
        episodes_rx: &Receiver<protocol::EpisodeRecord>,
    ) -> Result<(), String> {
        let cfg = self.cfg.clone();
        let e = |x: &dyn std::fmt::Display| x.to_string();
        let out = &cfg.out;
        let open = |name: &str| {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(out.join(name))
                .map_err(|x| format!("{}: {x}", out.join(name).display()))
        };
        std::fs::write(
            out.join("config.toml"),
            toml::to_string(&cfg.train).map_err(|x| e(&x))?,
        )
        .map_err(|x| e(&x))?;
        crate::runs::RunManifest {
            method: cfg.method.name().into(),
            expert: cfg.expert.name().into(),
            seed: cfg.seed,
            target: cfg.updates,
            source: "zenoh".into(),
            created_ms: crate::runs::now_ms(),
        }
        .write(out)
        .map_err(|x| e(&x))?;
        let mut metrics = open("metrics.jsonl")?;
        let mut episodes_log = open("episodes.jsonl")?;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x4855_4200);
        let warmup = cfg.train.warmup_steps;
        let (mut env_steps, mut owed, mut episodes) = (0u64, 0u64, 0u64);
        let mut window = Window::default();
        let mut recent: Vec<protocol::EpisodeRecord> = Vec::new();
        let t0 = Instant::now();
        let mut last_log = Instant::now();
        let (mut steps_at_log, mut updates_at_log) = (0u64, 0u64);
        let mut version = 0u32;
        let mut by_worker = std::collections::BTreeMap::<String, u64>::new();
        loop {
            let updates = self.learner.updates() as u64;
            if self.shared.stop.load(Ordering::Acquire) || updates >= cfg.updates {
                break;
            }
            if owed < cfg.max_owed {
                let got = if owed == 0 {
                    match rx.recv_timeout(Duration::from_millis(100)) {
                        Ok(b) => Some(b),
                        Err(RecvTimeoutError::Timeout) => None,
                        Err(RecvTimeoutError::Disconnected) => break,
                    }
                } else {
                    rx.try_recv().ok()
                };
                if let Some(batch) = got {
                    self.shared.queued.fetch_sub(1, Ordering::AcqRel);
                    let before = env_steps;
                    env_steps += self.push(batch, &mut by_worker)?;
                    owed += env_steps.saturating_sub(before.max(warmup));
                }
            }
            while let Ok(ep) = episodes_rx.try_recv() {
                episodes += 1;
                let line = serde_json::json!({
                    "worker": ep.worker, "episode": ep.episode, "seed": ep.seed,
                    "outcome": ep.outcome, "steps": ep.steps, "episode_return": ep.episode_return,
                    "collisions": ep.collisions, "env_step": env_steps,
                });
                writeln!(episodes_log, "{line}").map_err(|x| e(&x))?;
                recent.push(ep);
            }
            if owed == 0 || self.buffer.len() < cfg.train.td3.batch {
                continue;
            }
            let u = self
                .learner
                .update(&self.buffer, &mut rng)
                .map_err(|x| e(&x))?;
            owed -= 1;
            window.record(&u);
            let n = self.learner.updates() as u64;
            self.shared.updates.store(n, Ordering::Relaxed);
            self.state.metrics.learner_updates.set(n as i64);
            if n.is_multiple_of(cfg.publish_every) {
                version += 1;
                self.publish(version, n)?;
            }
            if n.is_multiple_of(cfg.train.log_every) {
                let dt = last_log.elapsed().as_secs_f64().max(1e-9);
                let sps = (env_steps - steps_at_log) as f64 / dt;
                let ups = (n - updates_at_log) as f64 / dt;
                let episodes_window: Vec<(f64, f64, bool)> = recent
                    .iter()
                    .map(|r| (r.episode_return, r.steps as f64, r.outcome == 1))
                    .collect();
                let mut rec = window.record_json(
                    &Progress {
                        updates: n,
                        env_steps,
                        episodes,
                        elapsed_s: t0.elapsed().as_secs_f64(),
                        steps_per_s: sps,
                        updates_per_s: ups,
                    },
                    &cfg.train.td3,
                    &episodes_window,
                );
                rec.insert("actor_version".into(), version.into());
                writeln!(metrics, "{}", serde_json::Value::Object(rec.clone()))
                    .map_err(|x| e(&x))?;
                eprintln!(
                    "hub: {n}/{} updates, {env_steps} transitions ({sps:.0}/s), {ups:.1} upd/s, lambda~ {:.3}, deviation {:.3}, actor v{version}",
                    cfg.updates,
                    rec.get("lambda_tilde")
                        .and_then(|v| v.as_f64())
                        .unwrap_or(f64::NAN),
                    rec.get("deviation_mean")
                        .and_then(|v| v.as_f64())
                        .unwrap_or(f64::NAN),
                );
                window = Window::default();
                recent.clear();
                last_log = Instant::now();
                (steps_at_log, updates_at_log) = (env_steps, n);
            }
            if let Some(t) = self.state.training.lock().expect("training lock").as_mut() {
                t.updates = n;
                t.buffered = self.buffer.len() as u64;
                t.actor_version = version;
                t.episodes = episodes;
                t.transitions_by_worker.clone_from(&by_worker);
            }
        }
        // Close the gate, then keep every batch acknowledged so far: the replay
        // buffer saved below holds all of them.
        *self.shared.accepting.lock().expect("gate lock") = false;
        while let Ok(batch) = rx.try_recv() {
            self.shared.queued.fetch_sub(1, Ordering::AcqRel);
            env_steps += self.push(batch, &mut by_worker)?;
        }
        let n = self.learner.updates() as u64;
        if let Some(t) = self.state.training.lock().expect("training lock").as_mut() {
            t.updates = n;
            t.buffered = self.buffer.len() as u64;
            t.transitions_by_worker.clone_from(&by_worker);
        }
        save(
            &self.learner,
            &self.buffer,
            &out.join("checkpoint"),
            &out.join("replay.bin"),
            env_steps,
            episodes,
        )
        .map_err(|x| e(&x))?;
        let bytes = self
            .learner
            .export_onnx(cfg.method, cfg.expert, env_steps)
            .map_err(|x| e(&x))?;
        std::fs::write(out.join("model.onnx"), bytes).map_err(|x| e(&x))?;
        let summary = serde_json::json!({
            "run": cfg.run, "method": cfg.method, "expert": cfg.expert,
            "updates": n, "env_steps": env_steps, "episodes": episodes,
            "actor_versions": version, "wall_s": t0.elapsed().as_secs_f64(),
            "transitions_by_worker": by_worker,
        });
        std::fs::write(
            out.join("summary.json"),
            serde_json::to_string_pretty(&summary).expect("summary serialises"),
        )
        .map_err(|x| e(&x))?;
        eprintln!(
            "hub: {} finished: {n} updates from {env_steps} transitions by {} workers",
            cfg.run,
            by_worker.len()
        );
        Ok(())
    }

    /// Put a batch into the replay buffer; returns how many transitions it held.
    fn push(
        &mut self,
        batch: Ingest,
        by_worker: &mut std::collections::BTreeMap<String, u64>,
    ) -> Result<u64, String> {
        for t in &batch.transitions {
            self.buffer
                .push(&Transition {
                    obs: &t.obs,
                    action: &t.action,
                    expert: t.expert,
                    next_expert: t.next_expert,
                    reward: t.reward,
                    next_obs: &t.next_obs,
                    done: t.done,
                })
                .map_err(|x| x.to_string())?;
        }
        let n = batch.transitions.len() as u64;
        if let Some(t) = self.state.training.lock().expect("training lock").as_mut() {
            t.actor_version_by_worker
                .insert(batch.worker.clone(), batch.actor_version);
        }
        *by_worker.entry(batch.worker).or_default() += n;
        self.shared
            .buffered
            .store(self.buffer.len() as u64, Ordering::Relaxed);
        self.state.metrics.replay_size.set(self.buffer.len() as i64);
        Ok(n)
    }

    /// Export, publish and store actor `version`.
    fn publish(&self, version: u32, updates: u64) -> Result<(), String> {
        let onnx = self
            .learner
            .export_onnx(self.cfg.method, self.cfg.expert, updates)
            .map_err(|e| e.to_string())?;
        store_version(&self.models, &self.cfg.run, version, &onnx)?;
        let msg = Message::ActorVersion(ActorVersion {
            run: self.cfg.run.clone(),
            version,
            updates,
            onnx,
        })
        .encode()
        .map_err(|e| e.to_string())?;
        *self.shared.latest_actor.lock().expect("actor lock") = Some(msg.clone());
        self.shared.actor_version.store(version, Ordering::Relaxed);
        self.state.metrics.actor_version.set(version as i64);
        self.session
            .put(keys::actor(&self.cfg.run), msg)
            .wait()
            .map_err(|e| format!("publishing actor {version}: {e}"))
    }
}

/// Versions of a run kept in the model repository.
const KEEP_VERSIONS: u32 = 3;

/// Write `models/{run}/{version}/model.onnx` so that a reader never sees a
/// half-written file (a temporary directory renamed into place), and drop all
/// but the last few versions.
pub fn store_version(models: &Path, run: &str, version: u32, onnx: &[u8]) -> Result<(), String> {
    let dir = models.join(run);
    let tmp = dir.join(format!(".{version}.tmp"));
    let err = |p: &Path, e: std::io::Error| format!("{}: {e}", p.display());
    std::fs::create_dir_all(&tmp).map_err(|e| err(&tmp, e))?;
    let f = tmp.join("model.onnx");
    std::fs::write(&f, onnx).map_err(|e| err(&f, e))?;
    let dst = dir.join(version.to_string());
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::rename(&tmp, &dst).map_err(|e| err(&dst, e))?;
    if version > KEEP_VERSIONS {
        let _ = std::fs::remove_dir_all(dir.join((version - KEEP_VERSIONS).to_string()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_hub_configs_are_refused_with_the_reason() {
        let ok = HubConfig::new("run1", Method::Td3oe, PlannerKind::Dwa, "out".into());
        assert!(ok.validate().is_ok());
        let mut c = ok.clone();
        c.train.warmup_steps = 10;
        assert!(
            c.validate()
                .unwrap_err()
                .contains("at least the batch size")
        );
        let mut c = ok.clone();
        c.method = Method::Residual;
        assert!(
            c.validate()
                .unwrap_err()
                .contains("distributed training runs td3oe and td3")
        );
        let mut c = ok.clone();
        c.run = "a/b".into();
        assert!(c.validate().unwrap_err().contains("run name"));
        let mut c = ok;
        c.queue_batches = 0;
        assert!(c.validate().is_err());
    }
}
