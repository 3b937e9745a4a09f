//! The operator dashboard: runs, the compare view (the paper's
//! Table I for any runs against any baseline, sortable, as CSV), the paper's
//! Figures 4–7 and the training curves as SVG, and the live view of the zenoh
//! network. Behind the admin login.
//!
//! The web crate does not know where runs are stored: the server's run store
//! implements [`RunSource`] (the arrow points from `server` to `web`).

use crate::auth::Admin;
use crate::run_source::*;
use crate::{AppError, AppState, figures};
use askama::Template;
use axum::Router;
use axum::extract::{Path, RawQuery, State};
use axum::http::header;
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/ops", get(dashboard))
        .route("/ops/runs/{name}", get(training_page))
        .route("/ops/runs/{name}/curves/{file}", get(training_curve))
        .route("/ops/runs/{name}/metrics.json", get(training_json))
        .route("/ops/compare", get(compare_page))
        .route("/ops/compare.csv", get(compare_csv))
        .route("/ops/compare/{file}", get(compare_figure))
        .route("/ops/transfer/{suite}", get(transfer_page))
        .route("/ops/transfer/{suite}/{file}", get(transfer_figure))
        .route("/ops/live", get(live_page))
        .route("/ops/live.json", get(live_json))
}

fn source(state: &AppState) -> Result<&dyn RunSource, AppError> {
    state
        .runs
        .as_deref()
        .ok_or_else(|| AppError::NotFound("this portal has no run store".into()))
}

fn internal(e: impl std::fmt::Display) -> AppError {
    AppError::Internal(e.to_string())
}

fn ms_to_utc(ms: &i64) -> String {
    let secs = ms.div_euclid(1000);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + (m <= 2) as i64;
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02} UTC",
        rem / 3600,
        rem % 3600 / 60
    )
}

#[derive(Template)]
#[template(path = "ops_dashboard.html")]
struct DashboardPage {
    csrf: String,
    /// The portal's welcome, if it has one: what these runs are.
    welcome: Vec<String>,
    training: Vec<RunSummary>,
    evals: Vec<RunSummary>,
    suites: Vec<SuiteSummary>,
    live: LiveView,
}

impl DashboardPage {
    fn when(&self, ms: &i64) -> String {
        ms_to_utc(ms)
    }
}

async fn dashboard(State(state): State<AppState>, admin: Admin) -> Result<Response, AppError> {
    let src = source(&state)?;
    let runs = src.runs().await.map_err(internal)?;
    let (training, evals) = runs.into_iter().partition(|r| r.kind == "train");
    let suites = src.suites().await.map_err(internal)?;
    let page = DashboardPage {
        csrf: admin.session.csrf,
        welcome: state
            .config
            .welcome
            .as_deref()
            .map(crate::paragraphs)
            .unwrap_or_default(),
        training,
        evals,
        suites,
        live: src.live().await,
    };
    Ok(Html(page.render()?).into_response())
}

#[derive(Template)]
#[template(path = "ops_training.html")]
struct TrainingPage {
    view: TrainingView,
    curves: Vec<(&'static str, &'static str)>,
    last: Vec<(String, String)>,
}

impl TrainingPage {
    fn when(&self, ms: &i64) -> String {
        ms_to_utc(ms)
    }
}

async fn load_training(state: &AppState, name: &str) -> Result<TrainingView, AppError> {
    source(state)?
        .training(name)
        .await
        .map_err(internal)?
        .ok_or_else(|| AppError::NotFound(format!("no training run {name:?}")))
}

async fn training_page(
    State(state): State<AppState>,
    _admin: Admin,
    Path(name): Path<String>,
) -> Result<Response, AppError> {
    let view = load_training(&state, &name).await?;
    let last = view
        .records
        .last()
        .and_then(|r| r.as_object())
        .map(|o| {
            o.iter()
                .map(|(k, v)| {
                    let text = match v.as_f64() {
                        Some(x) if x.fract() != 0.0 => format!("{x:.4}"),
                        _ => v.to_string(),
                    };
                    (k.clone(), text)
                })
                .collect()
        })
        .unwrap_or_default();
    let page = TrainingPage {
        view,
        curves: figures::CURVES.to_vec(),
        last,
    };
    Ok(Html(page.render()?).into_response())
}

fn svg(body: String) -> Response {
    (
        [
            (header::CONTENT_TYPE, "image/svg+xml"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        body,
    )
        .into_response()
}

async fn training_curve(
    State(state): State<AppState>,
    _admin: Admin,
    Path((name, file)): Path<(String, String)>,
) -> Result<Response, AppError> {
    let metric = file
        .strip_suffix(".svg")
        .ok_or_else(|| AppError::NotFound(format!("no figure {file:?}")))?;
    let view = load_training(&state, &name).await?;
    let drawn = figures::training_curve(&view, metric)
        .ok_or_else(|| AppError::NotFound(format!("no training curve {metric:?}")))?;
    Ok(svg(drawn.map_err(internal)?))
}

async fn training_json(
    State(state): State<AppState>,
    _admin: Admin,
    Path(name): Path<String>,
) -> Result<Response, AppError> {
    let view = load_training(&state, &name).await?;
    Ok(axum::Json(view).into_response())
}

/// The transfer view's query: the method tested against every other.
#[derive(Debug, Clone, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransferQuery {
    pub focus: Option<String>,
}

async fn load_transfer(
    state: &AppState,
    suite: &str,
    q: &TransferQuery,
) -> Result<TransferView, AppError> {
    let focus = q.focus.as_deref().filter(|f| !f.is_empty());
    source(state)?
        .transfer(suite, focus)
        .await?
        .ok_or_else(|| AppError::NotFound(format!("no suite {suite:?}")))
}

#[derive(Template)]
#[template(path = "ops_transfer.html")]
struct TransferPage {
    view: TransferView,
    /// The figures: (file, caption).
    figures: Vec<(String, String)>,
    query: String,
    colors: Vec<(String, String)>,
}

impl TransferPage {
    fn cell(&self, c: &TransferCell, prec: usize) -> String {
        fmt_transfer_cell(c, prec)
    }
    fn gap(&self, c: &TransferCell, prec: usize) -> String {
        match c.delta {
            None => "–".into(),
            Some(d) => format!("{d:+.prec$} (p {})", fmt_p(c.p)),
        }
    }
    fn precision(&self, k: &usize) -> usize {
        match self.view.metrics.get(*k).map(|(key, _)| key.as_str()) {
            Some("rmse") => 3,
            Some("proximity") => 2,
            _ => 1,
        }
    }
}

fn fmt_p(p: Option<f64>) -> String {
    match p {
        None => "–".into(),
        Some(p) if p < 0.001 => "<0.001".into(),
        Some(p) => format!("{p:.3}"),
    }
}

/// `mean ± half-width (Δ, p)`, the change only where there is one.
pub fn fmt_transfer_cell(c: &TransferCell, prec: usize) -> String {
    let Some(m) = c.mean else {
        return "–".into();
    };
    let mut s = format!("{m:.prec$} ± {:.prec$}", c.half_width);
    if let Some(d) = c.delta {
        s += &format!(" ({d:+.prec$}, p {})", fmt_p(c.p));
    }
    s
}

async fn transfer_page(
    State(state): State<AppState>,
    _admin: Admin,
    Path(suite): Path<String>,
    axum::extract::Query(q): axum::extract::Query<TransferQuery>,
) -> Result<Response, AppError> {
    let view = load_transfer(&state, &suite, &q).await?;
    let query = match &view.focus {
        Some(f) => format!(
            "?{}",
            serde_urlencoded::to_string([("focus", f)]).unwrap_or_default()
        ),
        None => String::new(),
    };
    let figures = view
        .metrics
        .iter()
        .map(|(key, label)| (format!("{key}.svg"), label.clone()))
        .collect();
    let colors = view
        .methods
        .iter()
        .enumerate()
        .map(|(i, m)| (m.clone(), figures::method_color_hex(i)))
        .collect();
    let page = TransferPage {
        view,
        figures,
        query,
        colors,
    };
    Ok(Html(page.render()?).into_response())
}

async fn transfer_figure(
    State(state): State<AppState>,
    _admin: Admin,
    Path((suite, file)): Path<(String, String)>,
    axum::extract::Query(q): axum::extract::Query<TransferQuery>,
) -> Result<Response, AppError> {
    let view = load_transfer(&state, &suite, &q).await?;
    let key = file.strip_suffix(".svg").unwrap_or("");
    let k = view
        .metrics
        .iter()
        .position(|(m, _)| m == key)
        .ok_or_else(|| AppError::NotFound(format!("no figure {file:?}")))?;
    Ok(svg(figures::degradation(&view, k).map_err(internal)?))
}

/// The compare view's query: `rows` (repeated or comma-separated
/// `run/method`), `baseline`, `sort`, `desc`.
#[derive(Debug, Clone)]
pub struct CompareQuery {
    pub rows: Vec<RowRef>,
    pub baseline: RowRef,
    pub sort: SortKey,
    pub desc: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SortKey {
    None,
    Method,
    Steps,
    Proximity,
    Stuck,
    Aborted,
    Rmse,
    Reached,
}

impl SortKey {
    fn parse(s: &str) -> Result<SortKey, AppError> {
        Ok(match s {
            "" => SortKey::None,
            "method" => SortKey::Method,
            "steps" => SortKey::Steps,
            "proximity" => SortKey::Proximity,
            "stuck" => SortKey::Stuck,
            "aborted" => SortKey::Aborted,
            "rmse" => SortKey::Rmse,
            "reached" => SortKey::Reached,
            other => {
                return Err(AppError::BadRequest(format!(
                    "cannot sort by {other:?}: method, steps, proximity, stuck, aborted, rmse or reached"
                )));
            }
        })
    }
    fn name(self) -> &'static str {
        match self {
            SortKey::None => "",
            SortKey::Method => "method",
            SortKey::Steps => "steps",
            SortKey::Proximity => "proximity",
            SortKey::Stuck => "stuck",
            SortKey::Aborted => "aborted",
            SortKey::Rmse => "rmse",
            SortKey::Reached => "reached",
        }
    }
}

/// At most this many rows in one comparison (the palette has 10 colours).
pub const MAX_COMPARE_ROWS: usize = 10;

impl CompareQuery {
    pub fn parse(raw: Option<&str>) -> Result<CompareQuery, AppError> {
        let pairs: Vec<(String, String)> = serde_urlencoded::from_str(raw.unwrap_or(""))
            .map_err(|e| AppError::BadRequest(format!("bad query string: {e}")))?;
        let mut rows: Vec<RowRef> = Vec::new();
        let (mut baseline, mut sort, mut desc) = (None, SortKey::None, false);
        for (k, v) in &pairs {
            match k.as_str() {
                "rows" => {
                    for part in v.split(',').filter(|p| !p.is_empty()) {
                        let r = RowRef::parse(part)?;
                        if !rows.contains(&r) {
                            rows.push(r);
                        }
                    }
                }
                "baseline" => baseline = Some(RowRef::parse(v)?),
                "sort" => sort = SortKey::parse(v)?,
                "desc" => desc = v == "1" || v == "true",
                "csrf" => {}
                other => {
                    return Err(AppError::BadRequest(format!("unknown parameter {other:?}")));
                }
            }
        }
        if rows.is_empty() {
            return Err(AppError::BadRequest(
                "pick at least one run/method to compare".into(),
            ));
        }
        let baseline = baseline.unwrap_or_else(|| rows[0].clone());
        if !rows.contains(&baseline) {
            rows.insert(0, baseline.clone());
        }
        if rows.len() > MAX_COMPARE_ROWS {
            return Err(AppError::BadRequest(format!(
                "at most {MAX_COMPARE_ROWS} rows in one comparison ({} asked)",
                rows.len()
            )));
        }
        Ok(CompareQuery {
            rows,
            baseline,
            sort,
            desc,
        })
    }

    /// The query string for the same selection with another sort.
    pub fn with_sort(&self, sort: &str, desc: bool) -> String {
        let rows = self
            .rows
            .iter()
            .map(RowRef::key)
            .collect::<Vec<_>>()
            .join(",");
        let mut pairs = vec![("rows", rows), ("baseline", self.baseline.key())];
        if !sort.is_empty() {
            pairs.push(("sort", sort.to_string()));
            if desc {
                pairs.push(("desc", "1".into()));
            }
        }
        serde_urlencoded::to_string(pairs).unwrap_or_default()
    }
}

fn ci_key(c: &Option<Ci>) -> f64 {
    c.map_or(f64::INFINITY, |c| c.mean)
}

/// Rows in the asked order; ties keep the selection's order.
pub fn sort_rows(rows: &mut [CompareRow], key: SortKey, desc: bool) {
    use std::cmp::Ordering;
    let cmp = |a: &CompareRow, b: &CompareRow| -> Ordering {
        match key {
            SortKey::None => Ordering::Equal,
            SortKey::Method => a.label.cmp(&b.label),
            SortKey::Steps => ci_key(&a.steps).total_cmp(&ci_key(&b.steps)),
            SortKey::Proximity => ci_key(&a.proximity).total_cmp(&ci_key(&b.proximity)),
            SortKey::Stuck => a.stuck_pct.total_cmp(&b.stuck_pct),
            SortKey::Aborted => a.aborted.cmp(&b.aborted),
            SortKey::Rmse => ci_key(&a.rmse).total_cmp(&ci_key(&b.rmse)),
            SortKey::Reached => a.reached.cmp(&b.reached),
        }
    };
    rows.sort_by(|a, b| if desc { cmp(b, a) } else { cmp(a, b) });
}

/// Rows in selection order (colours follow it), then a sorted copy for the table.
async fn compared(
    state: &AppState,
    q: &CompareQuery,
    min_ranges: bool,
) -> Result<(Vec<CompareRow>, Vec<CompareRow>), AppError> {
    let rows = source(state)?
        .compare(&q.rows, &q.baseline, min_ranges)
        .await?;
    let mut sorted = rows.clone();
    sort_rows(&mut sorted, q.sort, q.desc);
    Ok((rows, sorted))
}

pub fn fmt_ci(c: &Option<Ci>) -> String {
    match c {
        Some(c) if c.n > 1 => format!("{:.2} [{:.2}, {:.2}]", c.mean, c.low, c.high),
        Some(c) => format!("{:.2} (n = 1)", c.mean),
        None => "—".into(),
    }
}

pub fn fmt_delta(d: &Option<f64>, p: &Option<f64>) -> String {
    match (d, p) {
        (Some(d), Some(p)) if *p < 0.001 => format!("{d:+.1}% (p < 0.001)"),
        (Some(d), Some(p)) => format!("{d:+.1}% (p = {p:.3})"),
        _ => "—".into(),
    }
}

#[derive(Template)]
#[template(path = "ops_compare.html")]
struct ComparePage {
    query: CompareQuery,
    rows: Vec<CompareRow>,
    /// Each distinct set of definitions among the rows' evaluations, with
    /// the evaluations that use it; last, those whose manifests record none.
    definitions: Vec<(Definitions, String)>,
    undefined: String,
    colors: Vec<(String, String)>,
    figure_query: String,
    csv_query: String,
}

impl ComparePage {
    fn ci(&self, c: &Option<Ci>) -> String {
        fmt_ci(c)
    }
    fn delta(&self, d: &Option<f64>, p: &Option<f64>) -> String {
        fmt_delta(d, p)
    }
    /// The header link sorting by `key` (toggling the direction if it is the current key).
    fn sort_link(&self, key: &str) -> String {
        let desc = self.query.sort.name() == key && !self.query.desc;
        format!("/ops/compare?{}", self.query.with_sort(key, desc))
    }
    /// A contact count of a row: `total`, `people` or `at_fault`.
    fn count(&self, c: &Option<ContactsView>, what: &str) -> String {
        c.as_ref().map_or("—".into(), |c| {
            match what {
                "people" => c.people,
                "at_fault" => c.at_fault,
                _ => c.total,
            }
            .to_string()
        })
    }
    fn per_km(&self, c: &Option<ContactsView>) -> String {
        c.and_then(|c| c.per_km)
            .map_or("—".into(), |k| format!("{k:.2}"))
    }
    fn pct(&self, p: &Option<f64>) -> String {
        p.map_or("off".into(), |p| format!("{p:.2}"))
    }
    fn arrow(&self, key: &str) -> &'static str {
        match (self.query.sort.name() == key, self.query.desc) {
            (true, false) => " ▲",
            (true, true) => " ▼",
            _ => "",
        }
    }
}

async fn compare_page(
    State(state): State<AppState>,
    _admin: Admin,
    RawQuery(raw): RawQuery,
) -> Result<Response, AppError> {
    let q = CompareQuery::parse(raw.as_deref())?;
    let (in_order, sorted) = compared(&state, &q, false).await?;
    let colors = in_order
        .iter()
        .enumerate()
        .map(|(i, r)| (r.label.clone(), figures::method_color_hex(i)))
        .collect();
    let figure_query = q.with_sort("", false);
    let mut definitions: Vec<(Definitions, String)> = Vec::new();
    let mut undefined: Vec<String> = Vec::new();
    for r in &in_order {
        let run = r.key.run.clone();
        match &r.definitions {
            Some(d) => match definitions.iter_mut().find(|(e, _)| e == d) {
                Some((_, runs)) if !runs.split(", ").any(|x| x == run) => {
                    runs.push_str(", ");
                    runs.push_str(&run);
                }
                Some(_) => {}
                None => definitions.push((d.clone(), run)),
            },
            None if !undefined.contains(&run) => undefined.push(run),
            None => {}
        }
    }
    let page = ComparePage {
        csv_query: q.with_sort(q.sort.name(), q.desc),
        definitions,
        undefined: undefined.join(", "),
        query: q,
        rows: sorted,
        colors,
        figure_query,
    };
    Ok(Html(page.render()?).into_response())
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x}")).unwrap_or_default()
}

/// Table I as CSV, one row per compared run/method, in the table's order.
pub fn compare_csv_text(rows: &[CompareRow]) -> Result<String, AppError> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let header = [
        "run",
        "method",
        "baseline",
        "episodes",
        "reached",
        "aborted",
        "timeouts",
        "steps_mean",
        "steps_ci_low",
        "steps_ci_high",
        "steps_n",
        "steps_delta_pct",
        "steps_welch_p",
        "proximity_pct_mean",
        "proximity_ci_low",
        "proximity_ci_high",
        "proximity_delta_pct",
        "proximity_welch_p",
        "stuck_pct",
        "rmse_mean",
        "rmse_ci_low",
        "rmse_ci_high",
        "rmse_reference",
        "collisions",
        "contacts",
        "contacts_people",
        "at_fault_contacts",
        "at_fault_people",
        "contacts_per_km",
        "at_fault_per_km",
        "shield_changed_pct",
    ];
    let internal = |e: csv::Error| AppError::Internal(e.to_string());
    w.write_record(header).map_err(internal)?;
    for r in rows {
        let c = |x: &Option<Ci>, f: fn(&Ci) -> f64| opt(x.as_ref().map(f));
        w.write_record([
            r.key.run.clone(),
            r.key.method.clone(),
            (r.is_baseline as u8).to_string(),
            r.episodes.to_string(),
            r.reached.to_string(),
            r.aborted.to_string(),
            r.timeouts.to_string(),
            c(&r.steps, |c| c.mean),
            c(&r.steps, |c| c.low),
            c(&r.steps, |c| c.high),
            r.steps.map_or(0, |c| c.n).to_string(),
            opt(r.steps_delta_pct),
            opt(r.steps_p),
            c(&r.proximity, |c| c.mean),
            c(&r.proximity, |c| c.low),
            c(&r.proximity, |c| c.high),
            opt(r.proximity_delta_pct),
            opt(r.proximity_p),
            format!("{}", r.stuck_pct),
            c(&r.rmse, |c| c.mean),
            c(&r.rmse, |c| c.low),
            c(&r.rmse, |c| c.high),
            r.rmse_reference.clone(),
            r.collisions.to_string(),
            r.contacts.map_or(String::new(), |c| c.total.to_string()),
            r.contacts.map_or(String::new(), |c| c.people.to_string()),
            r.contacts.map_or(String::new(), |c| c.at_fault.to_string()),
            r.contacts
                .map_or(String::new(), |c| c.at_fault_people.to_string()),
            opt(r.contacts.and_then(|c| c.per_km)),
            opt(r.contacts.and_then(|c| c.at_fault_per_km)),
            opt(r.shield_changed_pct),
        ])
        .map_err(internal)?;
    }
    let bytes = w
        .into_inner()
        .map_err(|e| AppError::Internal(e.to_string()))?;
    String::from_utf8(bytes).map_err(|e| AppError::Internal(e.to_string()))
}

async fn compare_csv(
    State(state): State<AppState>,
    _admin: Admin,
    RawQuery(raw): RawQuery,
) -> Result<Response, AppError> {
    let q = CompareQuery::parse(raw.as_deref())?;
    let (_, sorted) = compared(&state, &q, false).await?;
    Ok((
        [
            (header::CONTENT_TYPE, "text/csv; charset=utf-8"),
            (
                header::CONTENT_DISPOSITION,
                "attachment; filename=\"table1.csv\"",
            ),
        ],
        compare_csv_text(&sorted)?,
    )
        .into_response())
}

async fn compare_figure(
    State(state): State<AppState>,
    _admin: Admin,
    Path(file): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, AppError> {
    let draw: fn(&[CompareRow]) -> Result<String, figures::FigureError> = match file.as_str() {
        "fig4.svg" => figures::fig4_steps_proximity,
        "fig5.svg" => figures::fig5_rmse,
        "fig6.svg" => figures::fig6_obstacle_distance,
        "fig7.svg" => figures::fig7_stuck_aborted,
        "fig8.svg" => figures::fig8_contacts,
        other => return Err(AppError::NotFound(format!("no figure {other:?}"))),
    };
    let q = CompareQuery::parse(raw.as_deref())?;
    let (in_order, _) = compared(&state, &q, file == "fig6.svg").await?;
    Ok(svg(draw(&in_order).map_err(internal)?))
}

#[derive(Template)]
#[template(path = "ops_live.html")]
struct LivePage {
    live: LiveView,
}

impl LivePage {
    fn pct(&self, x: &f64) -> String {
        format!("{:.1}%", 100.0 * x)
    }
}

async fn live_page(State(state): State<AppState>, _admin: Admin) -> Result<Response, AppError> {
    let live = source(&state)?.live().await;
    Ok(Html(LivePage { live }.render()?).into_response())
}

async fn live_json(State(state): State<AppState>, _admin: Admin) -> Result<Response, AppError> {
    Ok(axum::Json(source(&state)?.live().await).into_response())
}
