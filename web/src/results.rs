//! A study's results: the paper's Table II (MOS per method and item, 95% CI by
//! Student t over participants, n shown), the paired Wilcoxon signed-rank
//! comparison of each method against a baseline, and the CSV export of every
//! rating. The statistics are `survey::results` over `stats`.

use crate::auth::Admin;
use crate::{AppError, AppState};
use askama::Template;
use axum::Json;
use axum::Router;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use serde::{Deserialize, Serialize};
use survey::questionnaire::Item;
use survey::results::{Comparison, MosTable, compare_to_baseline, mos_table};
use survey::store::Study;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/admin/studies/{id}/results", get(results_page))
        .route("/admin/studies/{id}/results.json", get(results_json))
        .route("/admin/studies/{id}/ratings.csv", get(ratings_csv))
}

#[derive(Deserialize)]
pub struct ResultsQuery {
    pub baseline: Option<String>,
}

#[derive(Serialize)]
pub struct StudyResults {
    pub study: Study,
    pub baseline: String,
    pub methods: Vec<String>,
    pub table: MosTable,
    pub comparisons: Vec<Comparison>,
    pub participants_in_results: usize,
    pub excluded_by_attention_check: usize,
}

pub async fn compute(
    state: &AppState,
    id: &str,
    baseline: Option<String>,
) -> Result<StudyResults, AppError> {
    let info = state.study_or_404(id).await?;
    let (study, methods) = (info.study.clone(), info.methods.clone());
    let baseline = baseline.unwrap_or_else(|| study.baseline.clone());
    if !methods.contains(&baseline) {
        return Err(AppError::BadRequest(format!(
            "baseline {baseline:?} is not one of the study's methods ({})",
            methods.join(", ")
        )));
    }
    let (ratings, excluded) = state.store.ratings_for_results(&study).await?;
    let mut people: Vec<&str> = ratings.iter().map(|r| r.participant.as_str()).collect();
    people.sort();
    people.dedup();
    Ok(StudyResults {
        participants_in_results: people.len(),
        table: mos_table(&ratings),
        comparisons: compare_to_baseline(&ratings, &baseline),
        study,
        baseline,
        methods,
        excluded_by_attention_check: excluded,
    })
}

pub struct Cell {
    pub text: String,
    pub n: usize,
}

pub struct Row {
    pub method: String,
    pub cells: Vec<Cell>,
}

pub struct ComparisonRow {
    pub method: String,
    pub item: &'static str,
    pub n: usize,
    pub diff: String,
    pub w: String,
    pub p: String,
}

#[derive(Template)]
#[template(path = "results.html")]
struct ResultsPage {
    results: StudyResults,
    items: Vec<&'static str>,
    rows: Vec<Row>,
    comparisons: Vec<ComparisonRow>,
}

async fn results_page(
    State(state): State<AppState>,
    _admin: Admin,
    Path(id): Path<String>,
    Query(q): Query<ResultsQuery>,
) -> Result<Response, AppError> {
    let results = compute(&state, &id, q.baseline).await?;
    let rows = results
        .methods
        .iter()
        .map(|m| Row {
            method: m.clone(),
            cells: Item::ALL
                .iter()
                .map(|&i| match results.table.cell(m, i) {
                    Some(c) => Cell {
                        text: format!("{:.2} [{:.2}, {:.2}]", c.mos, c.ci_low, c.ci_high),
                        n: c.participants,
                    },
                    None => Cell {
                        text: "–".into(),
                        n: 0,
                    },
                })
                .collect(),
        })
        .collect();
    let comparisons = results
        .comparisons
        .iter()
        .map(|c| ComparisonRow {
            method: c.method.clone(),
            item: c.item.title(),
            n: c.participants,
            diff: format!("{:+.2}", c.mean_difference),
            w: c.wilcoxon_statistic
                .map_or("–".into(), |w| format!("{w:.1}")),
            p: c.p.map_or("–".into(), |p| format!("{p:.4}")),
        })
        .collect();
    let page = ResultsPage {
        results,
        items: Item::ALL.iter().map(|i| i.title()).collect(),
        rows,
        comparisons,
    };
    Ok(Html(page.render()?).into_response())
}

async fn results_json(
    State(state): State<AppState>,
    _admin: Admin,
    Path(id): Path<String>,
    Query(q): Query<ResultsQuery>,
) -> Result<Json<serde_json::Value>, AppError> {
    let r = compute(&state, &id, q.baseline).await?;
    // MosTable's map has tuple keys: flatten it for JSON.
    let cells: Vec<serde_json::Value> = r
        .table
        .cells
        .iter()
        .map(|((m, i), c)| serde_json::json!({"method": m, "item": i.key(), "cell": c}))
        .collect();
    Ok(Json(serde_json::json!({
        "study": r.study,
        "baseline": r.baseline,
        "methods": r.methods,
        "mos": cells,
        "comparisons": r.comparisons,
        "participants_in_results": r.participants_in_results,
        "excluded_by_attention_check": r.excluded_by_attention_check,
    })))
}

/// Every rating, one per line: participant, video, method, scenario, item,
/// rating, order position, timestamps (ms since the Unix epoch), when the
/// video's page was first served, its duration, and whether the first rating
/// came before the video could have ended (`early`).
async fn ratings_csv(
    State(state): State<AppState>,
    _admin: Admin,
    Path(id): Path<String>,
) -> Result<Response, AppError> {
    state.study_or_404(&id).await?;
    let rows = state.store.export(&id).await?;
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "participant",
        "participant_number",
        "video_sha256",
        "condition",
        "method",
        "scenario",
        "item",
        "rating",
        "order_position",
        "first_rated_ms",
        "updated_ms",
        "revisions",
        "video_served_ms",
        "video_last_served_ms",
        "video_serves",
        "video_duration_ms",
        "early",
    ])
    .map_err(|e| AppError::Internal(e.to_string()))?;
    for r in rows {
        let early = r.early();
        w.write_record([
            r.participant,
            r.participant_number.to_string(),
            r.video_sha256,
            r.condition_id,
            r.method,
            r.scenario,
            r.item,
            r.rating.to_string(),
            r.order_position.to_string(),
            r.first_ms.to_string(),
            r.updated_ms.to_string(),
            r.revisions.to_string(),
            r.video_served_ms.map(|t| t.to_string()).unwrap_or_default(),
            r.video_last_served_ms
                .map(|t| t.to_string())
                .unwrap_or_default(),
            r.video_serves.map(|n| n.to_string()).unwrap_or_default(),
            r.video_duration_ms
                .map(|t| t.to_string())
                .unwrap_or_default(),
            early.to_string(),
        ])
        .map_err(|e| AppError::Internal(e.to_string()))?;
    }
    let body = w
        .into_inner()
        .map_err(|e| AppError::Internal(e.to_string()))?;
    Ok((
        [
            (header::CONTENT_TYPE, "text/csv; charset=utf-8".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"study-{id}-ratings.csv\""),
            ),
        ],
        body,
    )
        .into_response())
}
