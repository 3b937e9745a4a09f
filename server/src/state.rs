//! What the server knows about itself, shared by the zenoh loop, the batchers,
//! the training hub and the HTTP endpoints: Prometheus metrics, the models being
//! served, who is alive on the network, and the training run's progress.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Mutex;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StatusLabel {
    /// policy, projected or expert.
    pub status: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RobotLabel {
    pub model: String,
    /// The request's robot name, `-` when it gave none, `other` past
    /// [`MAX_ROBOTS`] distinct names.
    pub robot: String,
    pub status: &'static str,
}

/// Distinct robots the per-robot counts and the live view keep apart: names
/// come from the network and must not grow the labels without bound.
pub const MAX_ROBOTS: usize = 256;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RoleLabel {
    pub role: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ReasonLabel {
    /// queue_full or stale.
    pub reason: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct CodeLabel {
    pub code: u16,
}

/// The Prometheus metrics (served at `/metrics`).
pub struct Metrics {
    registry: Registry,
    pub act_queries: Counter,
    /// Replies by status: policy (inside), projected, expert (fallback), and
    /// the safety layer's shielded, shielded_outside, brake.
    pub act_replies: Family<StatusLabel, Counter>,
    /// The same per model and robot: the safety layer's interventions by
    /// who they were for.
    pub act_replies_by_robot: Family<RobotLabel, Counter>,
    /// Error replies by code (400, 404, 409, 422, 503).
    pub act_errors: Family<CodeLabel, Counter>,
    /// Act queries answered 503 without running: queue_full, stale.
    pub act_dropped: Family<ReasonLabel, Counter>,
    /// Liveliness tokens ignored: a role that is not one of
    /// `protocol::keys::ROLES`, or an id that is not a valid name.
    pub alive_ignored: Counter,
    /// Episode records dropped because the hub's queue was full.
    pub episodes_dropped: Counter,
    /// Seconds from a query's arrival to its reply being sent.
    pub act_latency: Histogram,
    /// The same latencies summed (µs) and counted, for the live view's mean
    /// (the histogram does not expose its sum outside tests).
    pub act_latency_sum_us: Counter,
    pub act_latency_n: Counter,
    /// Requests per ONNX run.
    pub batch_size: Histogram,
    pub transitions_ingested: Counter,
    /// Batches a worker had to send again because the learner was busy.
    pub transition_batches_deferred: Counter,
    /// Workers in the hub's line: deferred, waiting for a slot of the
    /// ingest queue (`server::admission`).
    pub transition_workers_waiting: Gauge,
    /// Batches refused as invalid.
    pub transition_batches_rejected: Counter,
    /// Batches sent again after their acknowledgement was lost (already in
    /// the journal: acknowledged, not stored twice).
    pub transition_batches_repeated: Counter,
    pub learner_updates: Gauge,
    pub replay_size: Gauge,
    pub actor_version: Gauge,
    pub models_loaded: Gauge,
    pub alive: Family<RoleLabel, Gauge>,
}

impl Default for Metrics {
    fn default() -> Self {
        let mut registry = Registry::with_prefix("tether");
        let m = Metrics {
            act_queries: Counter::default(),
            act_replies: Family::default(),
            act_replies_by_robot: Family::default(),
            act_errors: Family::default(),
            act_dropped: Family::default(),
            alive_ignored: Counter::default(),
            episodes_dropped: Counter::default(),
            // 20 µs .. ~0.65 s
            act_latency: Histogram::new(exponential_buckets(20e-6, 2.0, 16)),
            act_latency_sum_us: Counter::default(),
            act_latency_n: Counter::default(),
            batch_size: Histogram::new(exponential_buckets(1.0, 2.0, 8)),
            transitions_ingested: Counter::default(),
            transition_batches_deferred: Counter::default(),
            transition_workers_waiting: Gauge::default(),
            transition_batches_rejected: Counter::default(),
            transition_batches_repeated: Counter::default(),
            learner_updates: Gauge::default(),
            replay_size: Gauge::default(),
            actor_version: Gauge::default(),
            models_loaded: Gauge::default(),
            alive: Family::default(),
            registry: Registry::default(),
        };
        registry.register("act_queries", "act queries received", m.act_queries.clone());
        registry.register(
            "act_replies",
            "act replies by status (policy, projected, expert, shielded, shielded_outside, brake)",
            m.act_replies.clone(),
        );
        registry.register(
            "act_replies_by_robot",
            "act replies by model, robot and status (the safety layer's interventions per robot)",
            m.act_replies_by_robot.clone(),
        );
        registry.register(
            "act_errors",
            "act error replies by code",
            m.act_errors.clone(),
        );
        registry.register(
            "act_dropped",
            "act queries answered 503 without running, by reason (queue_full, stale)",
            m.act_dropped.clone(),
        );
        registry.register(
            "alive_ignored",
            "liveliness tokens of unknown roles or invalid ids, ignored",
            m.alive_ignored.clone(),
        );
        registry.register(
            "episodes_dropped",
            "episode records dropped: the hub's queue was full",
            m.episodes_dropped.clone(),
        );
        registry.register(
            "act_latency_seconds",
            "time from an act query's arrival to its reply",
            m.act_latency.clone(),
        );
        registry.register(
            "act_batch_size",
            "act requests per ONNX run",
            m.batch_size.clone(),
        );
        registry.register(
            "transitions_ingested",
            "transitions accepted into the replay buffer",
            m.transitions_ingested.clone(),
        );
        registry.register(
            "transition_batches_deferred",
            "transition batches pushed back (learner busy): the worker sends them again",
            m.transition_batches_deferred.clone(),
        );
        registry.register(
            "transition_workers_waiting",
            "workers deferred and waiting in line for a slot of the hub's ingest queue",
            m.transition_workers_waiting.clone(),
        );
        registry.register(
            "transition_batches_rejected",
            "transition batches refused as invalid",
            m.transition_batches_rejected.clone(),
        );
        registry.register(
            "transition_batches_repeated",
            "transition batches sent again after a lost acknowledgement (already journaled)",
            m.transition_batches_repeated.clone(),
        );
        registry.register(
            "learner_updates",
            "learner updates so far",
            m.learner_updates.clone(),
        );
        registry.register(
            "replay_size",
            "transitions in the replay buffer",
            m.replay_size.clone(),
        );
        registry.register(
            "actor_version",
            "newest published actor version",
            m.actor_version.clone(),
        );
        registry.register(
            "models_loaded",
            "models served by act",
            m.models_loaded.clone(),
        );
        registry.register(
            "alive",
            "processes alive on the zenoh network, by role",
            m.alive.clone(),
        );
        Metrics { registry, ..m }
    }
}

impl Metrics {
    /// The Prometheus text exposition.
    pub fn encode(&self) -> String {
        let mut s = String::new();
        prometheus_client::encoding::text::encode(&mut s, &self.registry)
            .expect("writing to a String cannot fail");
        s
    }

    /// One act query answered `secs` after it arrived.
    pub fn observe_act_latency(&self, secs: f64) {
        self.act_latency.observe(secs);
        self.act_latency_sum_us.inc_by((secs * 1e6).round() as u64);
        self.act_latency_n.inc();
    }

    pub fn reply(&self, status: &'static str) {
        self.act_replies
            .get_or_create(&StatusLabel { status })
            .inc();
    }

    pub fn replies(&self, status: &'static str) -> u64 {
        self.act_replies
            .get_or_create(&StatusLabel { status })
            .get()
    }

    pub fn error(&self, code: u16) {
        self.act_errors.get_or_create(&CodeLabel { code }).inc();
    }

    pub fn errors(&self, code: u16) -> u64 {
        self.act_errors.get_or_create(&CodeLabel { code }).get()
    }

    pub fn dropped(&self, reason: &'static str) {
        self.act_dropped
            .get_or_create(&ReasonLabel { reason })
            .inc();
    }

    pub fn drops(&self, reason: &'static str) -> u64 {
        self.act_dropped
            .get_or_create(&ReasonLabel { reason })
            .get()
    }
}

/// What the server answered one robot, for the live view.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RobotActs {
    pub model: String,
    /// The status of the newest reply.
    pub last: &'static str,
    /// Replies by status, in [`protocol::ActStatus::ALL`]'s order.
    pub counts: [u64; protocol::ActStatus::ALL.len()],
    /// How the robot's agent last drove it (its cmd_vel's source), when the
    /// server hears its commands.
    pub mode: Option<&'static str>,
    /// Commands heard by source, in [`protocol::CommandSource`]'s order.
    pub commands: [u64; 7],
}

/// One model as `/readyz` reports it.
#[derive(Debug, Clone, Serialize)]
pub struct ModelInfo {
    pub version: u32,
    pub method: String,
    pub eps_max: f64,
    pub path: String,
}

/// The training run as `/readyz` reports it.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TrainingInfo {
    pub run: String,
    pub method: String,
    pub expert: String,
    pub updates: u64,
    pub target_updates: u64,
    pub buffered: u64,
    pub actor_version: u32,
    pub episodes: u64,
    pub finished: bool,
    /// Workers that sent transitions, and how many each.
    pub transitions_by_worker: BTreeMap<String, u64>,
    /// The actor version each worker's latest batch was made with.
    pub actor_version_by_worker: BTreeMap<String, u32>,
}

#[derive(Default)]
pub struct ServerState {
    pub metrics: Metrics,
    pub models: Mutex<BTreeMap<String, ModelInfo>>,
    /// role -> ids holding a liveliness token.
    pub alive: Mutex<BTreeMap<String, BTreeSet<String>>>,
    pub training: Mutex<Option<TrainingInfo>>,
    /// Robots by name (`-`: requests that named none).
    pub robots: Mutex<BTreeMap<String, RobotActs>>,
}

impl ServerState {
    /// The name a robot is kept under: `-` for none, `other` once
    /// [`MAX_ROBOTS`] names are kept.
    fn robot_key(robots: &BTreeMap<String, RobotActs>, robot: &str) -> String {
        let name = if robot.is_empty() { "-" } else { robot };
        if robots.contains_key(name) || robots.len() < MAX_ROBOTS {
            name.to_string()
        } else {
            "other".to_string()
        }
    }

    /// Counts a reply of `model` to `robot`.
    pub fn robot_reply(&self, model: &str, robot: &str, status: protocol::ActStatus) {
        let mut robots = self.robots.lock().expect("robots lock");
        let key = Self::robot_key(&robots, robot);
        self.metrics
            .act_replies_by_robot
            .get_or_create(&RobotLabel {
                model: model.to_string(),
                robot: key.clone(),
                status: status.name(),
            })
            .inc();
        let r = robots.entry(key).or_default();
        r.model = model.to_string();
        r.last = status.name();
        r.counts[status as usize] += 1;
    }

    /// A command a robot's agent published (its cmd_vel), by source.
    pub fn robot_command(&self, robot: &str, source: protocol::CommandSource) {
        let mut robots = self.robots.lock().expect("robots lock");
        let key = Self::robot_key(&robots, robot);
        let r = robots.entry(key).or_default();
        r.mode = Some(source.name());
        r.commands[source as usize] += 1;
    }

    /// Records a liveliness token; one of an unknown role or with an
    /// invalid id is ignored and counted (names from the network must not
    /// grow the metric labels or the live view without bound).
    pub fn set_alive(&self, role: &str, id: &str, alive: bool) {
        if !protocol::keys::ROLES.contains(&role) || !protocol::keys::valid_name(id) {
            self.metrics.alive_ignored.inc();
            return;
        }
        let mut a = self.alive.lock().expect("alive lock");
        let set = a.entry(role.to_string()).or_default();
        if alive {
            set.insert(id.to_string());
        } else {
            set.remove(id);
        }
        self.metrics
            .alive
            .get_or_create(&RoleLabel {
                role: role.to_string(),
            })
            .set(set.len() as i64);
    }

    /// Ready: something to serve (a model, or a training run taking transitions).
    pub fn ready(&self) -> bool {
        !self.models.lock().expect("models lock").is_empty()
            || self
                .training
                .lock()
                .expect("training lock")
                .as_ref()
                .is_some_and(|t| !t.finished)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn liveliness_of_unknown_roles_or_bad_ids_is_ignored_and_counted() {
        let st = ServerState::default();
        st.set_alive("robot", "r1", true);
        for (role, id) in [
            ("attacker", "x"),
            ("robot", "a/b"),
            ("robot", ""),
            ("worker", &"w".repeat(65)),
        ] {
            st.set_alive(role, id, true);
        }
        let alive = st.alive.lock().unwrap();
        assert_eq!(alive.keys().collect::<Vec<_>>(), ["robot"]);
        assert_eq!(alive["robot"].len(), 1);
        assert_eq!(st.metrics.alive_ignored.get(), 4);
        assert!(!st.metrics.encode().contains("attacker"));
    }
}
