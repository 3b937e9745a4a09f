//! The dashboard's data ([`web::run_source::RunSource`]) from the run store
//! and, when the portal runs inside the zenoh server, from the server's state.
//!
//! Table I rows come from `sim_worker::eval::summarize_method`, the same
//! function `sim_worker eval` prints its table with, so the dashboard and the
//! command line cannot disagree.

use crate::runs::{RunRow, RunStore};
use crate::state::RobotActs;
use crate::state::ServerState;
use sim_worker::eval::{MethodSummary, summarize_method};
use sim_worker::suite::SuiteRecord;
use sim_worker::transfer::{self, Metric, TransferError, TransferTable, transfer_table};
use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use web::run_source::{
    Ci, CompareError, CompareRow, ContactsView, Definitions, LiveModel, LiveRobot, LiveTraining,
    LiveView, ModelView, RowRef, RunSource, RunSummary, SourceError, SuiteSummary, TrainingView,
    TransferCell, TransferConditionView, TransferRowView, TransferView, VersusView,
};

impl From<crate::runs::RunStoreError> for SourceError {
    fn from(e: crate::runs::RunStoreError) -> SourceError {
        SourceError::new(e)
    }
}

/// Rates on the live view are measured over about this long.
const RATE_WINDOW: Duration = Duration::from_secs(5);

#[derive(Clone)]
struct Sample {
    at: Instant,
    queries: u64,
    latency_sum: f64,
    latency_count: u64,
    /// Each robot's counts (replies by status, commands by source).
    robots: BTreeMap<String, RobotActs>,
}

pub struct DashboardSource {
    store: RunStore,
    server: Option<Arc<ServerState>>,
    samples: Mutex<VecDeque<Sample>>,
}

impl DashboardSource {
    /// `server`: the zenoh server's state when the portal runs in its process.
    pub fn new(store: RunStore, server: Option<Arc<ServerState>>) -> DashboardSource {
        DashboardSource {
            store,
            server,
            samples: Mutex::new(VecDeque::new()),
        }
    }
}

fn ci(s: &Option<stats::Summary>) -> Option<Ci> {
    s.as_ref().map(|s| Ci {
        mean: s.mean,
        low: s.ci_low,
        high: s.ci_high,
        n: s.n,
    })
}

async fn summary_of(store: &RunStore, r: RunRow) -> Result<RunSummary, SourceError> {
    let (env_steps, updates, models) = if r.kind == "train" {
        let last = store.last_metrics(&r.name).await?;
        let get = |k: &str| {
            last.as_ref()
                .and_then(|l| l.get(k))
                .and_then(|v| v.as_i64())
        };
        (
            get("env_steps"),
            get("updates"),
            store.models(&r.name).await?.len(),
        )
    } else {
        (None, None, 0)
    };
    Ok(RunSummary {
        methods: r.method.split(',').map(str::to_string).collect(),
        name: r.name,
        kind: r.kind,
        expert: r.expert,
        source: r.source,
        finished: r.finished != 0,
        created_ms: r.created_ms,
        env_steps,
        updates,
        models,
    })
}

/// The transfer table as the dashboard draws it: the metrics in
/// [`Metric::ALL`]'s order, every method of any condition.
fn transfer_view(suite: &str, t: TransferTable) -> TransferView {
    let cell = |mean: Option<&transfer::Mean>, change: Option<&transfer::Change>| TransferCell {
        mean: mean.map(|m| m.mean),
        half_width: mean.map_or(0.0, |m| m.half_width),
        delta: change.map(|c| c.delta),
        p: change.and_then(|c| c.p),
    };
    let mut methods: Vec<String> = Vec::new();
    for c in &t.conditions {
        for cell in &c.cells {
            if !methods.contains(&cell.method) {
                methods.push(cell.method.clone());
            }
        }
    }
    TransferView {
        suite: suite.to_string(),
        reference: t.reference.clone(),
        focus: t.focus.clone(),
        methods,
        metrics: Metric::ALL
            .iter()
            .map(|m| (m.key().to_string(), m.name().to_string()))
            .collect(),
        higher_is_better: Metric::ALL.iter().map(|m| m.higher_is_better()).collect(),
        conditions: t
            .conditions
            .into_iter()
            .map(|c| TransferConditionView {
                is_reference: c.condition == t.reference,
                name: c.condition,
                description: c.description,
                map: c.map,
                paired: c.paired,
                rows: c
                    .cells
                    .iter()
                    .map(|r| TransferRowView {
                        method: r.method.clone(),
                        seeds: r.seeds,
                        episodes: r.episodes,
                        aborted: r.aborted,
                        steps: cell(r.steps.as_ref(), r.steps_change.as_ref()),
                        cells: Metric::ALL
                            .iter()
                            .map(|m| cell(r.means.get(m), r.changes.get(m)))
                            .collect(),
                    })
                    .collect(),
                versus: c
                    .versus
                    .iter()
                    .map(|v| VersusView {
                        other: v.other.clone(),
                        gaps: Metric::ALL
                            .iter()
                            .map(|m| cell(None, v.gap_change.get(m)))
                            .collect(),
                    })
                    .collect(),
            })
            .collect(),
    }
}

/// An evaluation's definitions as its manifest records them.
fn definitions_of(manifest: &str) -> Option<Definitions> {
    let m: artifacts::EvalManifest = serde_json::from_str(manifest).ok()?;
    let d = m.definitions?;
    Some(Definitions {
        proximity: d.proximity,
        stuck: d.stuck,
        contacts: d.contacts,
        shield: m
            .shield
            .and_then(|v| serde_json::from_value::<certificate::ShieldConfig>(v).ok())
            .map(|s| sim_worker::eval::shield_description(&s)),
    })
}

#[allow(clippy::too_many_arguments)]
fn compare_row(
    key: &RowRef,
    label: String,
    s: MethodSummary,
    reference: &str,
    definitions: Option<Definitions>,
    is_baseline: bool,
    rmse_values: Vec<f64>,
    min_ranges: Vec<f64>,
) -> CompareRow {
    CompareRow {
        contacts: s.contacts.map(|c| ContactsView {
            total: c.counts.total(),
            people: c.people,
            at_fault: c.counts.at_fault,
            at_fault_people: c.counts.at_fault_people,
            per_km: c.per_km,
            at_fault_per_km: c.at_fault_per_km,
        }),
        shield_changed_pct: s.shield.map(|s| s.changed_pct),
        definitions,
        key: key.clone(),
        label,
        episodes: s.episodes,
        reached: s.reached,
        aborted: s.aborted,
        timeouts: s.timeouts,
        steps: ci(&s.steps),
        proximity: ci(&s.proximity_pct),
        stuck_pct: s.stuck_pct,
        rmse: ci(&s.rmse),
        rmse_reference: reference.into(),
        collisions: s.collisions,
        steps_delta_pct: s.steps_delta_pct,
        steps_p: s.steps_p,
        proximity_delta_pct: s.proximity_delta_pct,
        proximity_p: s.proximity_p,
        is_baseline,
        rmse_values,
        min_ranges,
    }
}

#[async_trait::async_trait]
impl RunSource for DashboardSource {
    async fn runs(&self) -> Result<Vec<RunSummary>, SourceError> {
        let rows = self.store.runs().await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            out.push(summary_of(&self.store, r).await?);
        }
        Ok(out)
    }

    async fn training(&self, run: &str) -> Result<Option<TrainingView>, SourceError> {
        let Some(r) = self.store.run(run).await? else {
            return Ok(None);
        };
        if r.kind != "train" {
            return Ok(None);
        }
        let config = r.config.clone();
        let records = self.store.metrics(run).await?;
        let models = self
            .store
            .models(run)
            .await?
            .into_iter()
            .map(|m| ModelView {
                label: m.label,
                sha256: m.sha256,
                bytes: m.bytes,
                modified_ms: m.modified_ms,
            })
            .collect();
        Ok(Some(TrainingView {
            run: summary_of(&self.store, r).await?,
            config,
            records,
            models,
        }))
    }

    async fn compare(
        &self,
        rows: &[RowRef],
        baseline: &RowRef,
        with_min_ranges: bool,
    ) -> Result<Vec<CompareRow>, CompareError> {
        let internal = |e: crate::runs::RunStoreError| CompareError::Internal(e.into());
        let mut loaded = Vec::with_capacity(rows.len());
        for key in rows {
            let run = self
                .store
                .run(&key.run)
                .await
                .map_err(internal)?
                .filter(|r| r.kind == "eval")
                .ok_or_else(|| CompareError::Unknown(format!("no evaluation run {:?}", key.run)))?;
            let eps = self
                .store
                .episodes(&key.run, &key.method)
                .await
                .map_err(internal)?;
            if eps.is_empty() {
                return Err(CompareError::Unknown(format!(
                    "evaluation {:?} has no method {:?}",
                    key.run, key.method
                )));
            }
            loaded.push((key, (run.expert, definitions_of(&run.manifest)), eps));
        }
        let base = loaded
            .iter()
            .find(|(k, _, _)| *k == baseline)
            .map(|(_, _, e)| e.clone())
            .ok_or_else(|| CompareError::Unknown("the baseline is not among the rows".into()))?;
        let one_run = rows.iter().all(|r| r.run == rows[0].run);
        let mut out = Vec::with_capacity(loaded.len());
        for (key, (reference, definitions), eps) in loaded {
            let is_baseline = key == baseline;
            let summary = summarize_method(&eps, (!is_baseline).then_some(base.as_slice()));
            let label = if one_run {
                key.method.clone()
            } else {
                format!("{} ({})", key.method, key.run)
            };
            let min_ranges = if with_min_ranges {
                self.store
                    .min_ranges(&key.run, &key.method)
                    .await
                    .map_err(internal)?
            } else {
                Vec::new()
            };
            out.push(compare_row(
                key,
                label,
                summary,
                &reference,
                definitions,
                is_baseline,
                eps.iter().map(|e| e.rmse).collect(),
                min_ranges,
            ));
        }
        Ok(out)
    }

    async fn suites(&self) -> Result<Vec<SuiteSummary>, SourceError> {
        Ok(self
            .store
            .suites()
            .await?
            .into_iter()
            .map(|r| SuiteSummary {
                name: r.name,
                reference: r.reference,
                conditions: r.conditions.split(',').map(str::to_string).collect(),
                created_ms: r.created_ms,
            })
            .collect())
    }

    async fn transfer(
        &self,
        suite: &str,
        focus: Option<&str>,
    ) -> Result<Option<TransferView>, CompareError> {
        let Some(row) = self.store.suite(suite).await.map_err(SourceError::from)? else {
            return Ok(None);
        };
        let record: SuiteRecord = serde_json::from_str(&row.manifest).map_err(SourceError::new)?;
        let mut evaluations = Vec::with_capacity(record.conditions.len());
        for c in &record.conditions {
            let run = crate::runs::suite_condition_run(suite, &c.name);
            let Some(indexed) = self.store.run(&run).await.map_err(SourceError::from)? else {
                return Err(SourceError::new(format!(
                    "suite {suite}: its condition {} was not indexed (run {run})",
                    c.name
                ))
                .into());
            };
            let methods = serde_json::from_str::<artifacts::EvalManifest>(&indexed.manifest)
                .map_err(SourceError::new)?
                .methods;
            let mut episodes = Vec::new();
            for m in self
                .store
                .eval_methods(&run)
                .await
                .map_err(SourceError::from)?
            {
                episodes.extend(
                    self.store
                        .episodes(&run, &m)
                        .await
                        .map_err(SourceError::from)?,
                );
            }
            evaluations.push(sim_worker::seeds::Evaluated { episodes, methods });
        }
        let table = match transfer_table(&record, &evaluations, focus) {
            Ok(t) => t,
            Err(e @ TransferError::NoMethod { .. }) => {
                return Err(CompareError::Unknown(format!("suite {suite}: {e}")));
            }
            Err(e) => return Err(SourceError::new(e).into()),
        };
        Ok(Some(transfer_view(suite, table)))
    }

    async fn live(&self) -> LiveView {
        let Some(s) = &self.server else {
            return LiveView::default();
        };
        let m = &s.metrics;
        let now = Sample {
            at: Instant::now(),
            queries: m.act_queries.get(),
            latency_sum: m.act_latency_sum_us.get() as f64 * 1e-6,
            latency_count: m.act_latency_n.get(),
            robots: s.robots.lock().expect("robots lock").clone(),
        };
        let (rate, latency, robots) = {
            let mut q = self.samples.lock().expect("samples lock");
            while q.len() > 1 && q[1].at.elapsed() >= RATE_WINDOW {
                q.pop_front();
            }
            let old = q.front().cloned();
            let dt = old
                .as_ref()
                .map_or(0.0, |o| now.at.duration_since(o.at).as_secs_f64());
            let rates = old.as_ref().filter(|_| dt > 0.2).map(|old| {
                let n = now.latency_count.saturating_sub(old.latency_count);
                (
                    now.queries.saturating_sub(old.queries) as f64 / dt,
                    (n > 0).then(|| 1e3 * (now.latency_sum - old.latency_sum) / n as f64),
                )
            });
            let robots = live_robots(&now.robots, old.as_ref().map(|o| &o.robots), dt);
            if q.back()
                .is_none_or(|b| b.at.elapsed() >= Duration::from_millis(500))
            {
                q.push_back(now);
            }
            let (rate, latency) = rates.unwrap_or((0.0, None));
            (rate, latency, robots)
        };
        let (inside, projected, expert) = (
            m.replies("policy"),
            m.replies("projected"),
            m.replies("expert"),
        );
        LiveView {
            connected: true,
            alive: s
                .alive
                .lock()
                .expect("alive lock")
                .iter()
                .filter(|(_, ids)| !ids.is_empty())
                .map(|(role, ids)| (role.clone(), ids.iter().cloned().collect()))
                .collect(),
            models: s
                .models
                .lock()
                .expect("models lock")
                .iter()
                .map(|(name, m)| LiveModel {
                    name: name.clone(),
                    version: m.version,
                    method: m.method.clone(),
                    eps_max: m.eps_max,
                })
                .collect(),
            act_rate_hz: rate,
            act_latency_ms: latency,
            replies_inside: inside,
            replies_projected: projected,
            replies_expert: expert,
            replies_shielded: protocol::ActStatus::ALL
                .iter()
                .filter(|s| s.is_shield())
                .map(|s| m.replies(s.name()))
                .sum(),
            robots,
            projection_share: (inside + projected > 0)
                .then(|| projected as f64 / (inside + projected) as f64),
            training: s
                .training
                .lock()
                .expect("training lock")
                .as_ref()
                .map(|t| LiveTraining {
                    run: t.run.clone(),
                    updates: t.updates,
                    target_updates: t.target_updates,
                    actor_version: t.actor_version,
                    episodes: t.episodes,
                    workers: t
                        .transitions_by_worker
                        .iter()
                        .map(|(k, v)| {
                            let version = t.actor_version_by_worker.get(k).copied().unwrap_or(0);
                            (k.clone(), *v, version)
                        })
                        .collect(),
                }),
        }
    }
}

/// The live view's row per robot: its counts now against `old` (the oldest
/// sample in the rate window, `dt` seconds before).
fn live_robots(
    now: &BTreeMap<String, RobotActs>,
    old: Option<&BTreeMap<String, RobotActs>>,
    dt: f64,
) -> Vec<LiveRobot> {
    now.iter()
        .map(|(name, r)| {
            let before = old.and_then(|o| o.get(name)).cloned().unwrap_or_default();
            let since = |now: &[u64], then: &[u64]| -> Vec<u64> {
                now.iter()
                    .zip(then)
                    .map(|(a, b)| a.saturating_sub(*b))
                    .collect()
            };
            let d_replies = since(&r.counts, &before.counts);
            let d_commands = since(&r.commands, &before.commands);
            let share = |part: u64, all: u64| (all > 0).then(|| part as f64 / all as f64);
            let replies: u64 = d_replies.iter().sum();
            let shielded: u64 = protocol::ActStatus::ALL
                .iter()
                .filter(|s| s.is_shield())
                .map(|s| d_replies[*s as usize])
                .sum();
            use protocol::CommandSource as C;
            let commands: u64 = d_commands.iter().sum();
            let fallbacks = d_commands[C::Fallback as usize] + d_commands[C::Stop as usize];
            LiveRobot {
                robot: name.clone(),
                model: r.model.clone(),
                mode: r.mode.unwrap_or(r.last).to_string(),
                acts_per_s: if dt > 0.2 { replies as f64 / dt } else { 0.0 },
                shielded_share: share(shielded, replies),
                fallback_share: share(fallbacks, commands),
                replies: protocol::ActStatus::ALL
                    .iter()
                    .map(|s| (s.name().to_string(), r.counts[*s as usize]))
                    .filter(|(_, n)| *n > 0)
                    .collect(),
            }
        })
        .collect()
}

/// A figure of the compare page.
type Figure = fn(&[CompareRow]) -> Result<String, web::figures::FigureError>;

/// `f` over the dashboard's source of the runs under `runs`: the store over
/// a scratch SQLite file, indexed once (every run must read), then removed.
fn with_indexed_runs<T>(
    runs: &std::path::Path,
    f: impl AsyncFnOnce(&DashboardSource) -> anyhow::Result<T>,
) -> anyhow::Result<T> {
    // A store of its own per call: two calls at once (the figures of two
    // evaluations, two tests of one binary) must not migrate one file.
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let scratch =
        std::env::temp_dir().join(format!("tether-figures-{}-{call}", std::process::id()));
    std::fs::create_dir_all(&scratch)?;
    let url = format!("sqlite://{}", scratch.join("runs.db").display());
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let result = rt.block_on(async {
        let store = RunStore::connect(&url).await?;
        let report = crate::runs::index_root(&store, runs, None).await?;
        anyhow::ensure!(
            report.problems.is_empty(),
            "reading {}: {}",
            runs.display(),
            report.problems.join("; ")
        );
        f(&DashboardSource::new(store, None)).await
    });
    let _ = std::fs::remove_dir_all(&scratch);
    result
}

/// Writes each `(file, svg)` into `out`; the paths written.
fn write_svgs(
    out: &std::path::Path,
    svgs: impl IntoIterator<Item = anyhow::Result<(String, String)>>,
) -> anyhow::Result<Vec<std::path::PathBuf>> {
    use anyhow::Context;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = Vec::new();
    for svg in svgs {
        let (name, svg) = svg?;
        let p = out.join(name);
        artifacts::write_atomic(&p, svg.as_bytes())?;
        written.push(p);
    }
    Ok(written)
}

/// Figures 4–8 of the evaluations under `runs` (each `eval --out runs/NAME`),
/// drawn as the dashboard's compare page draws them, written to `out` as
/// fig4.svg .. fig8.svg. `rows` and `baseline` are `EVAL/METHOD`.
pub fn write_figures(
    runs: &std::path::Path,
    rows: &[String],
    baseline: &str,
    out: &std::path::Path,
) -> anyhow::Result<Vec<std::path::PathBuf>> {
    let parse = |s: &str| RowRef::parse(s).map_err(|e| anyhow::anyhow!("{s}: {e}"));
    let keys: Vec<RowRef> = rows.iter().map(|r| parse(r)).collect::<Result<_, _>>()?;
    let base = parse(baseline)?;
    let compared = with_indexed_runs(runs, async |source| {
        source
            .compare(&keys, &base, true)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))
    })?;
    let draw: [(&str, Figure); 5] = [
        ("fig4.svg", web::figures::fig4_steps_proximity),
        ("fig5.svg", web::figures::fig5_rmse),
        ("fig6.svg", web::figures::fig6_obstacle_distance),
        ("fig7.svg", web::figures::fig7_stuck_aborted),
        ("fig8.svg", web::figures::fig8_contacts),
    ];
    write_svgs(
        out,
        draw.into_iter().map(|(name, f)| {
            let svg = f(&compared).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
            Ok((name.to_string(), svg))
        }),
    )
}

/// Writes the transfer page's degradation figures of the suite `suite`
/// under `runs` (`degradation_METRIC.svg` into `out`), the SVGs the
/// dashboard serves, with `focus` as the page's.
pub fn write_transfer_figures(
    runs: &std::path::Path,
    suite: &str,
    focus: Option<&str>,
    out: &std::path::Path,
) -> anyhow::Result<Vec<std::path::PathBuf>> {
    let view = with_indexed_runs(runs, async |source| {
        source
            .transfer(suite, focus)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .ok_or_else(|| anyhow::anyhow!("no suite {suite:?} under {}", runs.display()))
    })?;
    write_svgs(
        out,
        view.metrics.iter().enumerate().map(|(k, (key, _))| {
            let svg =
                web::figures::degradation(&view, k).map_err(|e| anyhow::anyhow!("{key}: {e}"))?;
            Ok((format!("degradation_{key}.svg"), svg))
        }),
    )
}
