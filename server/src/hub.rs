//! Distributed training: the server hosts one run's learner loop and any
//! number of sim workers (`sim_worker train`, on any machine) feed it over
//! zenoh. The loop is the learner crate's, the same as `server train`'s; this
//! module is its zenoh feed.
//!
//! - Workers send `TransitionBatch`es as queries on `tether/train/{run}/transitions`;
//!   each is validated (sizes, the world's observation layout, magnitudes), pooled
//!   and queued for the learner thread. The queue is bounded: when it is full the
//!   reply is a `TrainAck` with `accepted = 0` and a retry delay, the worker keeps
//!   its batch and sends it again, so a fast worker slows down instead of filling
//!   memory. A slot that frees goes to the worker deferred longest
//!   ([`crate::admission`]), so a fast worker cannot starve a slow one.
//! - A batch is written to the run's transition journal ([`crate::journal`])
//!   before it is acknowledged; a checkpoint records the last journal record
//!   it holds. `--resume` replays the records past it, so a server killed at
//!   any moment loses no acknowledged transition (and resumes without a
//!   checkpoint from the journal alone). A batch sent again because its
//!   acknowledgement was lost is acknowledged without being stored twice.
//! - The learner does one update per ingested transition after the warm-up (the
//!   update-to-data ratio of Algorithm 1), taking new batches only while it owes
//!   fewer than `max_owed` updates: that is where the backpressure comes from.
//! - Every `publish_every` updates it exports the actor to ONNX and publishes an
//!   `ActorVersion` on `tether/train/{run}/actor` (a get there returns the latest,
//!   for workers that join late), and stores it in the model repository as
//!   `{run}/{version}/model.onnx`, so the act server serves it too.
//! - Workers come and go: nothing in the learner waits for a particular one.
//!
//! Unlike `server train`, a distributed run is not repeatable: which worker's
//! batch arrives first depends on timing.

use crate::admission::{Admission, Turn};
use crate::journal::{self, Journal, JournalError};
use crate::state::{ServerState, TrainingInfo};
use artifacts::{ModelRepository, RunDir, RunManifest, now_ms};
use learner::TrainError;
use learner::config::TrainConfig;
use learner::learner_loop::{
    Arrival, Budget, Feed, LearnerLoop, LoopConfig, LoopStatus, Next, PooledTransition,
};
use learner::method::{Learner, Method};
use learner::nets::NetConfig;
use learner::run::{EpisodeLine, MetricsRecord, RunWriter};
use planners::PlannerKind;
use protocol::{ActorVersion, ErrorReply, Message, TrainAck, TransitionBatch, keys};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::query::Query;

/// Largest magnitude accepted in an observation or reward: beyond it a value is
/// a sensor or worker fault, and one such transition can wreck the critic.
pub const MAX_MAGNITUDE: f32 = 1e4;

/// Versions of a run kept in the model repository.
pub const KEEP_VERSIONS: u32 = 3;

#[derive(Debug, Clone)]
pub struct HubConfig {
    pub run: String,
    pub method: Method,
    pub expert: PlannerKind,
    /// Stop after this many learner updates.
    pub updates: u64,
    pub seed: u64,
    /// The run directory.
    pub out: PathBuf,
    pub publish_every: u64,
    /// Ingest queue, in batches.
    pub queue_batches: usize,
    /// Updates the learner may owe before it stops taking batches.
    pub max_owed: u64,
    /// The retry delay a refused worker is told.
    pub retry_after: Duration,
    pub train: TrainConfig,
    /// Continue the run in `out` from its last checkpoint and journal.
    pub resume: bool,
    /// Flush each journal record to the disk before acknowledging it (off:
    /// acknowledged batches survive a killed server, not a power cut).
    pub journal_sync: bool,
    /// Checkpoint at least this often (besides every `checkpoint_every`
    /// transitions): the learning a killed server has to redo.
    pub checkpoint_interval: Duration,
}

#[derive(Debug, thiserror::Error)]
pub enum HubError {
    #[error("invalid training run: {0}")]
    Config(String),
    #[error(transparent)]
    Train(#[from] TrainError),
    #[error(transparent)]
    Node(#[from] node::NodeError),
    #[error("starting the learner thread: {0}")]
    Thread(#[source] std::io::Error),
    #[error("the learner thread panicked")]
    Panicked,
    #[error(transparent)]
    Journal(#[from] JournalError),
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
            resume: false,
            journal_sync: true,
            checkpoint_interval: Duration::from_secs(300),
        }
    }

    fn validate(&self) -> Result<(), HubError> {
        let bad = |m: String| Err(HubError::Config(m));
        if !keys::valid_name(&self.run) {
            return bad(format!(
                "run name {:?}: 1-64 characters of [A-Za-z0-9_.-]",
                self.run
            ));
        }
        if !matches!(self.method, Method::Td3oe | Method::Td3) {
            return bad(format!(
                "distributed training runs td3oe and td3 (workers act with a command actor); {} trains with `server train`",
                self.method.name()
            ));
        }
        if self.publish_every == 0 || self.queue_batches == 0 || self.max_owed == 0 {
            return bad("publish_every, queue_batches and max_owed must be positive".into());
        }
        if self.checkpoint_interval.is_zero() {
            return bad("the checkpoint interval must be positive".into());
        }
        // Updates are owed from the warm-up's end on; they need a full batch.
        if (self.train.warmup_steps as usize) < self.train.td3.batch {
            return bad(format!(
                "warmup_steps ({}) must be at least the batch size ({})",
                self.train.warmup_steps, self.train.td3.batch
            ));
        }
        Ok(self.train.validate()?)
    }
}

/// What the zenoh callbacks and the learner thread share.
struct Shared {
    updates: AtomicU64,
    buffered: AtomicU64,
    actor_version: AtomicU32,
    /// The latest `ActorVersion`, encoded.
    latest_actor: Mutex<Option<Vec<u8>>>,
    stop: AtomicBool,
    /// Batches waiting for the learner (the queue's length).
    queued: AtomicUsize,
    /// Whose batch a free slot of the queue takes.
    admission: Mutex<Admission>,
    gate: Mutex<Gate>,
}

/// What a batch passes, under one lock, before it is acknowledged.
struct Gate {
    /// False once the learner has stopped taking transitions: checked and
    /// acted on under the lock, so no batch is acknowledged after the learner
    /// has drained the queue for the last time.
    accepting: bool,
    journal: Journal,
}

pub struct Hub {
    shared: Arc<Shared>,
    thread: Option<std::thread::JoinHandle<Result<(), HubError>>>,
    _transitions: zenoh::query::Queryable<()>,
    _actor: zenoh::query::Queryable<()>,
    _episodes: zenoh::pubsub::Subscriber<()>,
}

/// Episode records queued for the learner loop at most (it drains them every
/// iteration; more are dropped and counted).
const EPISODE_QUEUE: usize = 4096;

fn declare_error(what: &'static str, key: String) -> impl FnOnce(zenoh::Error) -> HubError {
    move |source| HubError::Node(node::NodeError::Declare { what, key, source })
}

impl Hub {
    pub fn start(
        session: &zenoh::Session,
        cfg: HubConfig,
        models: ModelRepository,
        state: Arc<ServerState>,
    ) -> Result<Hub, HubError> {
        cfg.validate()?;
        let net = cfg.train.net_for(cfg.method, cfg.expert);
        let dir = RunDir::create(&cfg.out).map_err(TrainError::from)?;
        // A resumed run goes on from its checkpoint (written every
        // `checkpoint_every` transitions and on a stop) and the journal's
        // records past it, its actor versions from the newest one in the
        // repository.
        let journal_dir = dir.journal();
        if cfg.resume && !learner::train::has_checkpoint(&dir)? && !journal_dir.exists() {
            return Err(HubError::Config(format!(
                "--resume: no checkpoint and no transition journal in {}",
                cfg.out.display()
            )));
        }
        let (learner, buffer, start) = learner::train::starting_point(
            cfg.method, cfg.expert, &cfg.train, cfg.seed, &dir, cfg.resume,
        )?;
        let last_version = if cfg.resume {
            models
                .latest()
                .into_iter()
                .find(|m| m.name == cfg.run)
                .map_or(0, |m| m.version)
        } else {
            0
        };
        let writer = RunWriter::open(
            dir,
            &cfg.train,
            &RunManifest {
                method: cfg.method.name().into(),
                expert: cfg.expert.name().into(),
                seed: cfg.seed,
                target: cfg.updates,
                source: "zenoh".into(),
                created_ms: now_ms(),
            },
            cfg.resume,
        )?;
        let ingest = IngestCheck::new(&cfg, net.clone());
        // What was acknowledged after the checkpoint, for the learner first.
        let mut replayed = std::collections::VecDeque::new();
        let (journal, n) = Journal::open(
            &journal_dir,
            cfg.resume,
            cfg.journal_sync,
            start.journal,
            &mut |record, payload| {
                let mut a = ingest.check(payload).map_err(|e| JournalError::Invalid {
                    record,
                    why: e.to_string(),
                })?;
                a.journal = Some(record);
                replayed.push_back(a);
                Ok(())
            },
        )?;
        if cfg.resume {
            tracing::info!(
                "resuming {} at {} transitions: {n} journal records past the checkpoint to replay",
                cfg.run,
                start.env_steps
            );
        }
        let shared = Arc::new(Shared {
            updates: AtomicU64::new(learner.updates() as u64),
            buffered: AtomicU64::new(buffer.len() as u64),
            actor_version: AtomicU32::new(last_version),
            latest_actor: Mutex::new(None),
            stop: AtomicBool::new(false),
            queued: AtomicUsize::new(0),
            admission: Mutex::new(Admission::for_retry(cfg.retry_after)),
            gate: Mutex::new(Gate {
                accepting: true,
                journal,
            }),
        });
        let (tx, rx) = std::sync::mpsc::sync_channel::<Arrival>(cfg.queue_batches);
        // Bounded: a flood of episode records is dropped and counted, not queued.
        let (etx, erx) = std::sync::mpsc::sync_channel::<EpisodeLine>(EPISODE_QUEUE);
        *state.training.lock().expect("training lock") = Some(TrainingInfo {
            run: cfg.run.clone(),
            method: cfg.method.name().into(),
            expert: cfg.expert.name().into(),
            target_updates: cfg.updates,
            ..Default::default()
        });

        let (sh, st) = (shared.clone(), state.clone());
        let key = keys::transitions(&cfg.run);
        let transitions = session
            .declare_queryable(key.clone())
            .callback(move |q| ingest.handle(q, &tx, &sh, &st))
            .wait()
            .map_err(declare_error("the transitions queryable", key))?;
        let sh = shared.clone();
        let key = keys::actor(&cfg.run);
        let actor = session
            .declare_queryable(key.clone())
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
                    tracing::warn!("actor reply failed: {e}");
                }
            })
            .wait()
            .map_err(declare_error("the actor queryable", key))?;
        let key = keys::episodes(&cfg.run);
        let counted = state.clone();
        let episodes = session
            .declare_subscriber(key.clone())
            .callback(move |s| match Message::decode(&s.payload().to_bytes()) {
                Ok(Message::EpisodeRecord(e)) => {
                    let sent = etx.try_send(EpisodeLine {
                        worker: Some(e.worker),
                        episode: e.episode,
                        seed: e.seed,
                        env_step: 0,
                        outcome: e.outcome,
                        steps: e.steps as usize,
                        episode_return: e.episode_return,
                        collisions: e.collisions as usize,
                        shielded_steps: None,
                    });
                    if let Err(std::sync::mpsc::TrySendError::Full(_)) = sent {
                        counted.metrics.episodes_dropped.inc();
                    }
                }
                Ok(other) => {
                    tracing::warn!("ignoring a {:?} on the episodes key", other.kind())
                }
                Err(e) => tracing::warn!("malformed episode record: {e}"),
            })
            .wait()
            .map_err(declare_error("the episodes subscriber", key))?;

        let mut feed = ZenohFeed {
            run: cfg.run.clone(),
            method: cfg.method,
            expert: cfg.expert,
            target: cfg.updates,
            models,
            session: session.clone(),
            shared: shared.clone(),
            state: state.clone(),
            batches: rx,
            replayed,
            episodes: erx,
            version: last_version,
        };
        let thread_cfg = cfg.clone();
        let thread = std::thread::Builder::new()
            .name(format!("learner-{}", cfg.run))
            .spawn(move || {
                let cfg = thread_cfg;
                let lc = LoopConfig {
                    budget: Budget::Updates(cfg.updates),
                    max_owed: cfg.max_owed,
                    publish_every: cfg.publish_every,
                    first_version: Some(last_version),
                    checkpoint_interval: Some(cfg.checkpoint_interval),
                };
                let run = LearnerLoop {
                    method: cfg.method,
                    expert: cfg.expert,
                    seed: cfg.seed,
                    cfg: &cfg.train,
                    learner,
                    buffer,
                    writer,
                    start,
                    run: Some(cfg.run.clone()),
                };
                let r = run.run(&mut feed, &lc, 0.0);
                // Whatever happened (an error too), stop taking transitions.
                feed.shut();
                if let Some(t) = state.training.lock().expect("training lock").as_mut() {
                    t.finished = true;
                }
                let (summary, _) = r?;
                tracing::info!(
                    "{} finished: {} updates from {} transitions by {} workers",
                    cfg.run,
                    summary.updates,
                    summary.env_steps,
                    summary.transitions_by_worker.len()
                );
                Ok(())
            })
            .map_err(HubError::Thread)?;
        tracing::info!(
            "training {} ({} against {}) for {} updates; workers send to {}",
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
        !self.shared.gate.lock().expect("gate lock").accepting
    }

    /// Stop the learner (if it has not finished) and wait for it to save.
    pub fn stop(mut self) -> Result<(), HubError> {
        self.shared.stop.store(true, Ordering::Release);
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(HubError::Panicked),
            None => Ok(()),
        }
    }
}

/// The learner loop's feed: validated batches from the queryable's queue,
/// episode records from the subscriber; actors out to the repository and
/// the workers.
struct ZenohFeed {
    run: String,
    method: Method,
    expert: PlannerKind,
    target: u64,
    models: ModelRepository,
    session: zenoh::Session,
    shared: Arc<Shared>,
    state: Arc<ServerState>,
    batches: Receiver<Arrival>,
    /// Journal records past the checkpoint, taken before any new batch.
    replayed: std::collections::VecDeque<Arrival>,
    episodes: Receiver<EpisodeLine>,
    version: u32,
}

impl ZenohFeed {
    /// Closes the gate: no batch is acknowledged from now on.
    fn shut(&self) {
        self.shared.gate.lock().expect("gate lock").accepting = false;
    }

    fn took(&self, a: &Arrival) {
        self.shared.queued.fetch_sub(1, Ordering::AcqRel);
        if let Some((worker, version)) = &a.worker
            && let Some(t) = self.state.training.lock().expect("training lock").as_mut()
        {
            t.actor_version_by_worker.insert(worker.clone(), *version);
        }
    }
}

impl Feed for ZenohFeed {
    fn next(&mut self, wait: bool) -> Result<Next, TrainError> {
        if let Some(a) = self.replayed.pop_front() {
            return Ok(Next::Arrival(a));
        }
        let batch = if wait {
            match self.batches.recv_timeout(Duration::from_millis(100)) {
                Ok(b) => Some(b),
                Err(RecvTimeoutError::Timeout) => None,
                Err(RecvTimeoutError::Disconnected) => return Ok(Next::Closed),
            }
        } else {
            match self.batches.try_recv() {
                Ok(b) => Some(b),
                Err(TryRecvError::Empty) => None,
                Err(TryRecvError::Disconnected) => return Ok(Next::Closed),
            }
        };
        if let Some(b) = &batch {
            self.took(b);
        }
        let mut a = batch.unwrap_or_default();
        a.episodes.extend(self.episodes.try_iter());
        Ok(if a.transitions.is_empty() && a.episodes.is_empty() {
            Next::Idle
        } else {
            Next::Arrival(a)
        })
    }

    fn publish(&mut self, learner: &Learner, updates: u64) -> Result<Option<u32>, TrainError> {
        self.version += 1;
        let version = self.version;
        let onnx = learner.export_onnx(self.method, self.expert, updates)?;
        self.models
            .store(&self.run, version, &onnx, KEEP_VERSIONS)?;
        let msg = Message::ActorVersion(ActorVersion {
            run: self.run.clone(),
            version,
            updates,
            onnx,
        })
        .encode()
        .map_err(|e| TrainError::Publish {
            version,
            message: e.to_string(),
        })?;
        *self.shared.latest_actor.lock().expect("actor lock") = Some(msg.clone());
        self.shared.actor_version.store(version, Ordering::Relaxed);
        self.state.metrics.actor_version.set(version as i64);
        self.session
            .put(keys::actor(&self.run), msg)
            .wait()
            .map_err(|e| TrainError::Publish {
                version,
                message: e.to_string(),
            })?;
        Ok(Some(version))
    }

    fn progress(&mut self, p: &LoopStatus, record: Option<&MetricsRecord>) {
        self.shared.updates.store(p.updates, Ordering::Relaxed);
        self.shared
            .buffered
            .store(p.buffered as u64, Ordering::Relaxed);
        self.state.metrics.learner_updates.set(p.updates as i64);
        self.state.metrics.replay_size.set(p.buffered as i64);
        if let Some(t) = self.state.training.lock().expect("training lock").as_mut() {
            t.updates = p.updates;
            t.buffered = p.buffered as u64;
            t.actor_version = p.actor_version.unwrap_or(0);
            t.episodes = p.episodes;
            t.transitions_by_worker.clone_from(&p.by_worker);
        }
        if let Some(r) = record {
            tracing::info!(
                "{}/{} updates, {} transitions ({:.0}/s), {:.1} upd/s, lambda~ {:.3}, deviation {:.3}, actor v{}",
                r.updates,
                self.target,
                r.env_steps,
                r.steps_per_s,
                r.updates_per_s,
                r.get("lambda_tilde").unwrap_or(f64::NAN),
                r.get("deviation_mean").unwrap_or(f64::NAN),
                p.actor_version.unwrap_or(0),
            );
        }
    }

    fn stop_requested(&self) -> bool {
        self.shared.stop.load(Ordering::Acquire)
    }

    fn close(&mut self) -> Result<Vec<Arrival>, TrainError> {
        // Close the gate, then keep every batch acknowledged so far.
        self.shut();
        let mut rest: Vec<Arrival> = self.replayed.drain(..).collect();
        while let Ok(b) = self.batches.try_recv() {
            self.took(&b);
            rest.push(b);
        }
        Ok(rest)
    }

    fn checkpointed(&mut self, journal: u64) -> Result<(), TrainError> {
        let mut gate = self.shared.gate.lock().expect("gate lock");
        gate.journal
            .checkpointed(journal)
            .map_err(|e| TrainError::Feed(Box::new(e)))
    }
}

/// `f` on the hub's waiting line, its length published after.
fn in_line<T>(sh: &Shared, st: &ServerState, f: impl FnOnce(&mut Admission) -> T) -> T {
    let mut a = sh.admission.lock().expect("admission lock");
    let t = f(&mut a);
    st.metrics
        .transition_workers_waiting
        .set(a.waiting() as i64);
    t
}

fn reply(q: Query, m: Message) {
    let bytes = m.encode().expect("acks encode");
    if let Err(e) = q.reply(q.key_expr().clone(), bytes).wait() {
        tracing::warn!("ack failed: {e}");
    }
}

/// Validation of incoming batches (runs on zenoh's threads).
struct IngestCheck {
    obs_dim: usize,
    action_dim: usize,
    capacity: u64,
    retry_ms: u32,
    queue_batches: usize,
    net: NetConfig,
}

/// Why a batch was refused.
#[derive(Debug, thiserror::Error)]
enum Refused {
    #[error("expected a TransitionBatch, got {0:?}")]
    Kind(protocol::Kind),
    #[error("malformed transition batch: {0}")]
    Malformed(#[from] protocol::DecodeError),
    #[error("worker name {0:?} is not a valid name")]
    Worker(String),
    #[error(
        "transition {index}: observation {obs} and action {action} values, this run takes {want_obs} and {want_action}"
    )]
    Size {
        index: usize,
        obs: usize,
        action: usize,
        want_obs: usize,
        want_action: usize,
    },
    #[error("transition {0}: a value beyond +-{MAX_MAGNITUDE} (a sensor or worker fault)")]
    Magnitude(usize),
}

impl IngestCheck {
    /// The checks of `cfg`'s run, whose networks are `net`.
    fn new(cfg: &HubConfig, net: NetConfig) -> IngestCheck {
        IngestCheck {
            obs_dim: cfg.train.world.observation_dim(),
            action_dim: net.action_dim(),
            capacity: cfg.train.buffer as u64,
            retry_ms: cfg.retry_after.as_millis() as u32,
            queue_batches: cfg.queue_batches,
            net,
        }
    }

    fn handle(&self, q: Query, tx: &SyncSender<Arrival>, sh: &Shared, st: &ServerState) {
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
        // Whose turn it is, from the sender's name alone, read from the
        // payload's first slice: a waiting worker's resends must not take CPU
        // from the learner (a batch of hundreds of KiB arrives in fragments,
        // and is not copied whole to be told "busy"). A batch whose name
        // cannot be read, or is not a valid name, takes no place in the line;
        // it goes on to the full check and its clear refusal when there is
        // room.
        let worker = q
            .payload()
            .and_then(|p| {
                let first = p.slices().next().unwrap_or(&[]);
                match TransitionBatch::peek_worker(first) {
                    // The name runs past the first slice.
                    Err(protocol::DecodeError::Truncated { .. }) => {
                        TransitionBatch::peek_worker(&p.to_bytes())
                    }
                    read => read,
                }
                .ok()
            })
            .filter(|w| keys::valid_name(w));
        let turn = |free: usize| match &worker {
            Some(w) => in_line(sh, st, |a| a.offer(w, free, Instant::now())),
            None if free > 0 => Turn::Admit,
            None => Turn::Defer,
        };
        let free = self
            .queue_batches
            .saturating_sub(sh.queued.load(Ordering::Acquire));
        if turn(free) == Turn::Defer {
            return reply(q, busy());
        }
        // Answered otherwise than "busy" or "send again": out of the line.
        let leave = || {
            if let Some(w) = &worker {
                in_line(sh, st, |a| a.taken(w));
            }
        };
        // A fragmented payload is gathered once, here, and moved, not
        // copied again.
        let bytes = q
            .payload()
            .map(|p| p.to_bytes().into_owned())
            .unwrap_or_default();
        // A batch the server could not journal is sent again: its sender
        // keeps its place in the line.
        let mut keep_place = false;
        let reply_msg = match self.check(&bytes) {
            Err(refused) => {
                st.metrics.transition_batches_rejected.inc();
                tracing::warn!("rejected a transition batch: {refused}");
                Message::ErrorReply(ErrorReply {
                    request_id: 0,
                    code: 400,
                    message: refused.to_string(),
                })
            }
            Ok(mut arrival) => {
                let n = arrival.transitions.len() as u32;
                let d = journal::digest(&bytes);
                let mut gate = sh.gate.lock().expect("gate lock");
                if !gate.accepting {
                    drop(gate);
                    leave();
                    return reply(q, ack(0, 0, "the run has finished".into()));
                }
                if gate.journal.holds(&d) {
                    // Sent again: its acknowledgement was lost (a restart).
                    drop(gate);
                    leave();
                    st.metrics.transition_batches_repeated.inc();
                    return reply(q, ack(n, 0, "already journaled".into()));
                }
                // Only this path (under the gate) adds to the queue, and the
                // channel never holds more than `queued`: past this check
                // the send cannot find it full.
                if sh.queued.load(Ordering::Acquire) >= self.queue_batches {
                    drop(gate);
                    // Admitted, but another batch took the slot: in the line
                    // (where it was, if it was waiting).
                    turn(0);
                    return reply(q, busy());
                }
                match gate.journal.append(&bytes, d) {
                    Err(e) => {
                        tracing::error!("transition batch not acknowledged: {e}");
                        keep_place = true;
                        Message::ErrorReply(ErrorReply {
                            request_id: 0,
                            code: 503,
                            message: "the server could not journal the batch: send again".into(),
                        })
                    }
                    Ok(record) => {
                        arrival.journal = Some(record);
                        // Count first: the learner may take the batch before try_send returns.
                        sh.queued.fetch_add(1, Ordering::AcqRel);
                        match tx.try_send(arrival) {
                            Ok(()) => {
                                st.metrics.transitions_ingested.inc_by(n as u64);
                                ack(n, 0, String::new())
                            }
                            // Journaled all the same: a resumed run takes it.
                            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                                sh.queued.fetch_sub(1, Ordering::AcqRel);
                                ack(n, 0, "journaled; the learner has stopped".into())
                            }
                        }
                    }
                }
            }
        };
        if keep_place {
            turn(0);
        } else {
            leave();
        }
        reply(q, reply_msg);
    }

    fn check(&self, bytes: &[u8]) -> Result<Arrival, Refused> {
        let batch: TransitionBatch = match Message::decode(bytes)? {
            Message::TransitionBatch(b) => b,
            other => return Err(Refused::Kind(other.kind())),
        };
        if !keys::valid_name(&batch.worker) {
            return Err(Refused::Worker(batch.worker));
        }
        for (index, t) in batch.transitions.iter().enumerate() {
            if t.observation.len() != self.obs_dim || t.action.len() != self.action_dim {
                return Err(Refused::Size {
                    index,
                    obs: t.observation.len(),
                    action: t.action.len(),
                    want_obs: self.obs_dim,
                    want_action: self.action_dim,
                });
            }
            let big = |v: &[f32]| v.iter().any(|x| x.abs() > MAX_MAGNITUDE);
            if big(&t.observation)
                || big(&t.next_observation)
                || big(&t.action)
                || big(&t.expert)
                || big(&t.next_expert)
                || t.reward.abs() > MAX_MAGNITUDE
            {
                return Err(Refused::Magnitude(index));
            }
        }
        let transitions = batch
            .transitions
            .into_iter()
            .map(|t| PooledTransition::of(&self.net, t))
            .collect();
        Ok(Arrival {
            worker: Some((batch.worker, batch.actor_version)),
            transitions,
            episodes: Vec::new(),
            journal: None,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::WireTransition;

    fn ingest() -> IngestCheck {
        let cfg = HubConfig::new("run1", Method::Td3oe, PlannerKind::Dwa, "out".into());
        let net = cfg.train.net_for(cfg.method, cfg.expert);
        IngestCheck::new(&cfg, net)
    }

    fn batch(worker: &str, obs: usize, edit: impl Fn(&mut WireTransition)) -> Vec<u8> {
        let mut t = WireTransition {
            observation: vec![0.5; obs],
            action: vec![0.1, 0.2],
            expert: [0.1, 0.0],
            next_expert: [0.2, 0.0],
            reward: 1.0,
            next_observation: vec![0.5; obs],
            done: false,
            truncated: false,
        };
        edit(&mut t);
        Message::TransitionBatch(TransitionBatch {
            worker: worker.into(),
            actor_version: 0,
            transitions: vec![t],
        })
        .encode()
        .unwrap()
    }

    /// Every kind of bad batch is refused with its reason, before anything
    /// is journaled; a good one is pooled.
    #[test]
    fn a_bad_batch_is_refused_with_its_reason() {
        let c = ingest();
        let d = c.obs_dim;
        let why = |bytes: &[u8]| {
            c.check(bytes)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default()
        };
        assert!(c.check(&batch("w1", d, |_| ())).is_ok());
        assert!(why(b"hello").contains("malformed transition batch"));
        let ack = Message::TrainAck(TrainAck {
            accepted: 0,
            buffered: 0,
            capacity: 0,
            updates: 0,
            actor_version: 0,
            retry_after_ms: 0,
            reason: String::new(),
        });
        assert!(why(&ack.encode().unwrap()).contains("expected a TransitionBatch"));
        assert!(why(&batch("a/b", d, |_| ())).contains("not a valid name"));
        assert!(why(&batch("w1", d + 1, |_| ())).contains("this run takes"));
        assert!(why(&batch("w1", d, |t| t.reward = 2e4)).contains("sensor or worker fault"));
        assert!(
            why(&batch("w1", d, |t| t.next_observation[3] = -1e5))
                .contains("sensor or worker fault")
        );
    }

    #[test]
    fn bad_hub_configs_are_refused_with_the_reason() {
        let ok = HubConfig::new("run1", Method::Td3oe, PlannerKind::Dwa, "out".into());
        assert!(ok.validate().is_ok());
        let why = |c: &HubConfig| c.validate().unwrap_err().to_string();
        let mut c = ok.clone();
        c.train.warmup_steps = 10;
        assert!(why(&c).contains("at least the batch size"));
        let mut c = ok.clone();
        c.method = Method::Residual;
        assert!(why(&c).contains("distributed training runs td3oe and td3"));
        let mut c = ok.clone();
        c.run = "a/b".into();
        assert!(why(&c).contains("run name"));
        let mut c = ok;
        c.queue_batches = 0;
        assert!(c.validate().is_err());
    }
}
