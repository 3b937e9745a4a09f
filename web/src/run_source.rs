//! The port between the operator dashboard and wherever runs are stored: the
//! views the dashboard draws (runs, training records, Table I rows, the live
//! network) and the [`RunSource`] trait that the server's run store
//! implements. The web crate knows nothing of the store behind it.

use crate::AppError;
use serde::Serialize;

/// A mean with its 95% CI (Student t) over `n` values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Ci {
    pub mean: f64,
    pub low: f64,
    pub high: f64,
    pub n: usize,
}

/// One run as listed.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    pub name: String,
    /// `train` or `eval`.
    pub kind: String,
    /// Training: the method; evaluation: its methods.
    pub methods: Vec<String>,
    /// Training: the expert; evaluation: the reference planner.
    pub expert: String,
    /// `in-process`, `zenoh` or `files`.
    pub source: String,
    pub finished: bool,
    pub created_ms: i64,
    /// Training: the last record's environment steps and updates.
    pub env_steps: Option<i64>,
    pub updates: Option<i64>,
    pub models: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModelView {
    pub label: String,
    pub sha256: String,
    pub bytes: i64,
    pub modified_ms: i64,
}

/// A training run: its records (metrics.jsonl lines) and exported models.
#[derive(Debug, Clone, Serialize)]
pub struct TrainingView {
    pub run: RunSummary,
    pub config: String,
    pub records: Vec<serde_json::Value>,
    pub models: Vec<ModelView>,
}

/// One (evaluation run, method): a row of the compare view.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize)]
pub struct RowRef {
    pub run: String,
    pub method: String,
}

impl RowRef {
    /// `run/method`.
    pub fn parse(s: &str) -> Result<RowRef, AppError> {
        match s.split_once('/') {
            Some((run, method)) if !run.is_empty() && !method.is_empty() => Ok(RowRef {
                run: run.into(),
                method: method.into(),
            }),
            _ => Err(AppError::BadRequest(format!(
                "{s:?} is not a run/method pair"
            ))),
        }
    }
    pub fn key(&self) -> String {
        format!("{}/{}", self.run, self.method)
    }
}

/// What an evaluation's metrics count, in its own words (its manifest's).
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize)]
pub struct Definitions {
    pub proximity: String,
    pub stuck: String,
    pub contacts: String,
    /// The safety layer it ran with, if any.
    pub shield: Option<String>,
}

/// Contacts over a row's episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ContactsView {
    pub total: usize,
    /// With people (on foot or in a wheelchair).
    pub people: usize,
    /// The robot's velocity had a positive component towards the contact point.
    pub at_fault: usize,
    pub at_fault_people: usize,
    /// Per km of path driven.
    pub per_km: Option<f64>,
    pub at_fault_per_km: Option<f64>,
}

/// One row of Table I, with the per-episode values the figures draw.
#[derive(Debug, Clone, Serialize)]
pub struct CompareRow {
    pub key: RowRef,
    /// How the row is named in tables and legends.
    pub label: String,
    pub episodes: usize,
    pub reached: usize,
    pub aborted: usize,
    pub timeouts: usize,
    /// Steps over the episodes that reached the goal.
    pub steps: Option<Ci>,
    pub proximity: Option<Ci>,
    /// Stuck steps as a % of all steps (pooled).
    pub stuck_pct: f64,
    pub rmse: Option<Ci>,
    /// The planner the RMSE is measured against (the evaluation's reference).
    pub rmse_reference: String,
    pub collisions: usize,
    /// Contacts by kind and fault (None: its episodes do not record them).
    pub contacts: Option<ContactsView>,
    /// % of the commands the safety layer changed (None: it was off).
    pub shield_changed_pct: Option<f64>,
    /// Its evaluation's definitions (None: its manifest predates them).
    pub definitions: Option<Definitions>,
    /// Against the baseline row: delta % of the means and Welch's p.
    pub steps_delta_pct: Option<f64>,
    pub steps_p: Option<f64>,
    pub proximity_delta_pct: Option<f64>,
    pub proximity_p: Option<f64>,
    pub is_baseline: bool,
    #[serde(skip)]
    pub rmse_values: Vec<f64>,
    /// Every step's distance from the LiDAR to the nearest return (Fig. 6;
    /// filled only when asked for).
    #[serde(skip)]
    pub min_ranges: Vec<f64>,
}

/// A transfer suite as listed.
#[derive(Debug, Clone, Serialize)]
pub struct SuiteSummary {
    pub name: String,
    pub reference: String,
    pub conditions: Vec<String>,
    pub created_ms: i64,
}

/// A suite's transfer table (the runs of one `eval --suite`): every method
/// per condition, its change from the reference condition, and the focus
/// method's degradation against each other method's.
#[derive(Debug, Clone, Serialize)]
pub struct TransferView {
    pub suite: String,
    pub reference: String,
    pub focus: Option<String>,
    /// Every method of the suite (the focus can be any of them).
    pub methods: Vec<String>,
    /// The columns of [`TransferRowView::cells`] and [`VersusView::gaps`]:
    /// (key, label), e.g. ("reached", "reached %"); whether a larger value
    /// is better follows in [`TransferView::higher_is_better`].
    pub metrics: Vec<(String, String)>,
    pub higher_is_better: Vec<bool>,
    pub conditions: Vec<TransferConditionView>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TransferConditionView {
    pub name: String,
    pub description: String,
    pub map: String,
    pub is_reference: bool,
    /// Its episodes are the reference's: the changes are paired t-tests
    /// (otherwise Welch's).
    pub paired: bool,
    pub rows: Vec<TransferRowView>,
    pub versus: Vec<VersusView>,
}

#[derive(Debug, Clone, Serialize)]
pub struct TransferRowView {
    pub method: String,
    /// Training seeds pooled (0: a planner).
    pub seeds: usize,
    pub episodes: usize,
    pub aborted: usize,
    /// Steps over the episodes that reached the goal.
    pub steps: TransferCell,
    /// One per metric of [`TransferView::metrics`].
    pub cells: Vec<TransferCell>,
}

/// A mean (95% CI half-width) and its change from the reference condition.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct TransferCell {
    pub mean: Option<f64>,
    pub half_width: f64,
    pub delta: Option<f64>,
    pub p: Option<f64>,
}

/// The focus against another method: per metric, the change of the
/// per-episode gap (focus - other) from the reference condition.
#[derive(Debug, Clone, Serialize)]
pub struct VersusView {
    pub other: String,
    pub gaps: Vec<TransferCell>,
}

/// What is alive on the zenoh network and how serving goes.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LiveView {
    /// False when this process hosts no zenoh node (the portal alone).
    pub connected: bool,
    /// role -> ids holding a liveliness token.
    pub alive: Vec<(String, Vec<String>)>,
    pub models: Vec<LiveModel>,
    /// Act queries per second over the last seconds.
    pub act_rate_hz: f64,
    /// Mean act latency (arrival to reply) over the same window, ms.
    pub act_latency_ms: Option<f64>,
    pub replies_inside: u64,
    pub replies_projected: u64,
    pub replies_expert: u64,
    /// Replies the safety layer chose (shielded, outside the trust region,
    /// braking).
    pub replies_shielded: u64,
    /// One row per robot the server answered or heard commanded.
    pub robots: Vec<LiveRobot>,
    /// Projected / (inside + projected) over all replies so far.
    pub projection_share: Option<f64>,
    pub training: Option<LiveTraining>,
}

/// One robot on the live view.
#[derive(Debug, Clone, Serialize)]
pub struct LiveRobot {
    pub robot: String,
    /// The model it asked last ("" if it asked none).
    pub model: String,
    /// How its agent drove it last (policy, projected, shielded, fallback,
    /// stop, brake), or, when its commands are not heard, the status of the
    /// server's last reply to it.
    pub mode: String,
    /// Replies to it per second over the last seconds.
    pub acts_per_s: f64,
    /// Of its replies over the same window: the share the safety layer
    /// chose, and the share that fell back to the expert.
    pub shielded_share: Option<f64>,
    /// Of the commands its agent published over the window: the share that
    /// were fallbacks or stops.
    pub fallback_share: Option<f64>,
    /// Its replies so far, by status name.
    pub replies: Vec<(String, u64)>,
}

#[derive(Debug, Clone, Serialize)]
pub struct LiveModel {
    pub name: String,
    pub version: u32,
    pub method: String,
    pub eps_max: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct LiveTraining {
    pub run: String,
    pub updates: u64,
    pub target_updates: u64,
    pub actor_version: u32,
    pub episodes: u64,
    /// (worker, transitions sent, actor version of its latest batch).
    pub workers: Vec<(String, u64, u32)>,
}

/// A run source that failed (its database, its files), with the cause.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct SourceError(#[source] pub Box<dyn std::error::Error + Send + Sync>);

impl SourceError {
    pub fn new(e: impl Into<Box<dyn std::error::Error + Send + Sync>>) -> SourceError {
        SourceError(e.into())
    }
}

impl From<SourceError> for AppError {
    fn from(e: SourceError) -> AppError {
        AppError::Internal(e.to_string())
    }
}

/// Where the dashboard's runs come from (the server's run store).
#[async_trait::async_trait]
pub trait RunSource: Send + Sync + 'static {
    /// Every run, newest first.
    async fn runs(&self) -> Result<Vec<RunSummary>, SourceError>;
    /// A training run (None if there is no training run of that name).
    async fn training(&self, run: &str) -> Result<Option<TrainingView>, SourceError>;
    /// Table I rows for `rows`, with deltas and p-values against `baseline`
    /// (which is one of `rows`). An unknown row is an error naming it.
    /// `min_ranges` fills [`CompareRow::min_ranges`] from every step's signals
    /// (only Fig. 6 needs them; empty otherwise).
    async fn compare(
        &self,
        rows: &[RowRef],
        baseline: &RowRef,
        min_ranges: bool,
    ) -> Result<Vec<CompareRow>, CompareError>;
    /// Every transfer suite, newest first.
    async fn suites(&self) -> Result<Vec<SuiteSummary>, SourceError>;
    /// The transfer table of the suite `suite` (None: no such suite), with
    /// `focus` tested against every other method (an unknown focus is an
    /// error naming the suite's methods).
    async fn transfer(
        &self,
        suite: &str,
        focus: Option<&str>,
    ) -> Result<Option<TransferView>, CompareError>;
    /// The zenoh network as this process sees it.
    async fn live(&self) -> LiveView;
}

#[derive(Debug, thiserror::Error)]
pub enum CompareError {
    #[error("{0}")]
    Unknown(String),
    #[error(transparent)]
    Internal(#[from] SourceError),
}

impl From<CompareError> for AppError {
    fn from(e: CompareError) -> AppError {
        match e {
            CompareError::Unknown(m) => AppError::NotFound(m),
            CompareError::Internal(e) => e.into(),
        }
    }
}
