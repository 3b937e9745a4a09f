//! Admin pages: login/logout, changing the password, the home page (videos and studies), video
//! upload, study creation, a study's page (its videos, participant links and
//! their progress, adding participants). Every page needs a session
//! ([`Admin`]); every POST checks the session's CSRF token.

use crate::auth::{self, Admin, LOGIN_CSRF_COOKIE, SESSION_COOKIE};
use crate::error::FormError;
use crate::media::Incoming;
use crate::{AppError, AppState};
use askama::Template;
use axum::Router;
use axum::extract::{DefaultBodyLimit, Form, Multipart, Path, State};
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum_extra::extract::cookie::CookieJar;
use std::collections::BTreeMap;
use survey::store::{NewStudy, Study, Video, random_token};

pub fn routes(state: &AppState) -> Router<AppState> {
    // The upload route alone accepts large bodies: the configured limit plus
    // room for the multipart framing and the CSRF field.
    let upload_limit = state.config.max_upload_bytes + 64 * 1024;
    Router::new()
        .route("/admin/login", get(login_page).post(login))
        .route("/admin/logout", post(logout))
        .route("/admin/password", post(change_password))
        .route("/admin", get(home))
        .route(
            "/admin/videos",
            post(upload).layer(DefaultBodyLimit::max(upload_limit)),
        )
        .route("/admin/studies", post(create_study))
        .route("/admin/studies/{id}", get(study_page))
        .route("/admin/studies/{id}/participants", post(add_participants))
        .merge(crate::results::routes())
}

#[derive(Template)]
#[template(path = "login.html")]
struct LoginPage {
    csrf: String,
    error: Option<String>,
}

async fn login_page(State(state): State<AppState>, jar: CookieJar) -> Result<Response, AppError> {
    let csrf = random_token(16);
    let jar = jar.add(auth::cookie(LOGIN_CSRF_COOKIE, csrf.clone(), &state));
    Ok((jar, Html(LoginPage { csrf, error: None }.render()?)).into_response())
}

/// Login CSRF uses a double-submit cookie (there is no session yet).
async fn login(
    State(state): State<AppState>,
    extensions: axum::http::Extensions,
    jar: CookieJar,
    Form(form): Form<BTreeMap<String, String>>,
) -> Result<Response, AppError> {
    let address = crate::login_guard::client_address(&extensions);
    if let Err(crate::login_guard::TooMany(wait)) = state.login.admit(address) {
        tracing::warn!("login attempts from {address} refused: too many");
        let secs = wait.as_secs().max(1).to_string();
        return Ok((
            axum::http::StatusCode::TOO_MANY_REQUESTS,
            [(axum::http::header::RETRY_AFTER, secs.clone())],
            format!("too many login attempts: try again in {secs} s"),
        )
            .into_response());
    }
    let cookie_csrf = jar.get(LOGIN_CSRF_COOKIE).map(|c| c.value().to_string());
    match (cookie_csrf, form.get("csrf")) {
        (Some(a), Some(b)) if auth::same_secret(&a, b) => {}
        _ => {
            return Err(AppError::Forbidden(
                "the login form's security token is missing or stale; reload the page".into(),
            ));
        }
    }
    let password = form.get("password").cloned().unwrap_or_default();
    let hash = state.store.admin_password_hash().await?;
    if !state.login.attempt(address, password, hash).await {
        let csrf = random_token(16);
        let jar = jar.add(auth::cookie(LOGIN_CSRF_COOKIE, csrf.clone(), &state));
        let page = LoginPage {
            csrf,
            error: Some("wrong password".into()),
        };
        return Ok((
            axum::http::StatusCode::UNAUTHORIZED,
            jar,
            Html(page.render()?),
        )
            .into_response());
    }
    let session = auth::start_session(&state).await?;
    let jar = jar.remove(LOGIN_CSRF_COOKIE).add(session);
    Ok((jar, Redirect::to("/admin")).into_response())
}

async fn logout(
    State(state): State<AppState>,
    admin: Admin,
    jar: CookieJar,
    Form(form): Form<BTreeMap<String, String>>,
) -> Result<Response, AppError> {
    admin.check_form(&form)?;
    state
        .store
        .delete_session(&admin.session.token_sha256)
        .await?;
    Ok((jar.remove(SESSION_COOKIE), Redirect::to("/admin/login")).into_response())
}

/// A new admin password: the current one, the new one twice. On success
/// every session ends (this one too) and this browser gets a new one.
async fn change_password(
    State(state): State<AppState>,
    admin: Admin,
    extensions: axum::http::Extensions,
    jar: CookieJar,
    Form(form): Form<BTreeMap<String, String>>,
) -> Result<Response, AppError> {
    admin.check_form(&form)?;
    let field = |k: &str| form.get(k).cloned().unwrap_or_default();
    let (current, new) = (field("current"), field("new"));
    if new.chars().count() < auth::MIN_PASSWORD_LEN {
        return Err(FormError(format!(
            "the new password must have at least {} characters",
            auth::MIN_PASSWORD_LEN
        ))
        .into());
    }
    if new != field("confirm") {
        return Err(FormError("the new password and its confirmation differ".into()).into());
    }
    // The current password is checked like a login: limited, delayed, on the pool.
    let address = crate::login_guard::client_address(&extensions);
    if state.login.admit(address).is_err() {
        return Err(AppError::Forbidden(
            "too many password attempts: try again later".into(),
        ));
    }
    let hash = state.store.admin_password_hash().await?;
    if !state.login.attempt(address, current, hash).await {
        return Err(AppError::Forbidden("the current password is wrong".into()));
    }
    let hash = tokio::task::spawn_blocking(move || auth::hash_password(&new))
        .await
        .map_err(|e| AppError::Internal(format!("hashing the password: {e}")))??;
    state.store.set_admin_password_hash(&hash).await?;
    tracing::info!("admin password changed from {address}; every session ended");
    let session = auth::start_session(&state).await?;
    Ok((jar.add(session), Redirect::to("/admin")).into_response())
}

pub struct StudyRow {
    pub study: Study,
    pub videos: usize,
    pub participants: usize,
    pub completed: usize,
}

#[derive(Template)]
#[template(path = "admin_home.html")]
struct HomePage {
    csrf: String,
    videos: Vec<Video>,
    studies: Vec<StudyRow>,
    max_upload_mib: usize,
}

async fn home(State(state): State<AppState>, admin: Admin) -> Result<Response, AppError> {
    let mut studies = Vec::new();
    for study in state.store.studies().await? {
        let parts = state.store.participants(&study.id).await?;
        studies.push(StudyRow {
            videos: state.store.conditions(&study.id).await?.len(),
            participants: parts.len(),
            completed: parts.iter().filter(|p| p.completed_ms.is_some()).count(),
            study,
        });
    }
    let page = HomePage {
        csrf: admin.session.csrf,
        videos: state.store.videos().await?,
        studies,
        max_upload_mib: state.config.max_upload_bytes / (1024 * 1024),
    };
    Ok(Html(page.render()?).into_response())
}

/// Multipart upload: a `csrf` field first, then a `video` file field, streamed
/// to disk (never held whole in memory), type checked by content, stored under
/// its SHA-256.
async fn upload(
    State(state): State<AppState>,
    admin: Admin,
    mut multipart: Multipart,
) -> Result<Response, AppError> {
    let bad = |e: axum::extract::multipart::MultipartError| {
        if e.status() == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
            AppError::PayloadTooLarge(format!("the upload is too large: {e}"))
        } else {
            AppError::BadRequest(format!("malformed upload: {e}"))
        }
    };
    let mut csrf_ok = false;
    let mut stored = None;
    while let Some(mut field) = multipart.next_field().await.map_err(bad)? {
        match field.name() {
            Some("csrf") => {
                let v = field.text().await.map_err(bad)?;
                admin.check_csrf(&v)?;
                csrf_ok = true;
            }
            Some("video") => {
                if !csrf_ok {
                    return Err(AppError::Forbidden(
                        "the security token must come before the file".into(),
                    ));
                }
                let name = field.file_name().unwrap_or("upload").to_string();
                let mut inc = Incoming::new(&state)?;
                while let Some(chunk) = field.chunk().await.map_err(bad)? {
                    inc.write(&chunk)?;
                }
                stored = Some(inc.finish(&state, &name)?);
            }
            other => {
                return Err(AppError::BadRequest(format!(
                    "unexpected form field {:?}",
                    other.unwrap_or("")
                )));
            }
        }
    }
    let video = stored.ok_or_else(|| AppError::BadRequest("no video file in the upload".into()))?;
    state.store.insert_video(&video).await?;
    Ok(Redirect::to("/admin").into_response())
}

/// Parses the study form's video list: one line per video,
/// `method, scenario, video` where video is its SHA-256 or a unique prefix
/// (at least 8 characters) of it.
pub fn parse_condition_lines(
    text: &str,
    videos: &[Video],
) -> Result<Vec<(String, String, String)>, FormError> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let parts: Vec<&str> = line.split(',').map(str::trim).collect();
        let [method, scenario, video] = parts[..] else {
            return Err(FormError(format!(
                "line {}: expected `method, scenario, video`, got {line:?}",
                n + 1
            )));
        };
        let ok_name = |s: &str| {
            !s.is_empty()
                && s.len() <= 64
                && s.chars()
                    .all(|c| c.is_alphanumeric() || "_-+. ".contains(c))
        };
        if !ok_name(method) || !ok_name(scenario) {
            return Err(FormError(format!(
                "line {}: method and scenario are 1-64 letters, digits or _-+. ",
                n + 1
            )));
        }
        if video.len() < 8 {
            return Err(FormError(format!(
                "line {}: give at least 8 characters of the video's SHA-256",
                n + 1
            )));
        }
        let matches: Vec<&Video> = videos
            .iter()
            .filter(|v| v.sha256.starts_with(&video.to_ascii_lowercase()))
            .collect();
        let sha = match matches[..] {
            [v] => v.sha256.clone(),
            [] => return Err(FormError(format!("line {}: no video {video:?}", n + 1))),
            _ => {
                return Err(FormError(format!(
                    "line {}: {video:?} matches several videos",
                    n + 1
                )));
            }
        };
        out.push((method.to_string(), scenario.to_string(), sha));
    }
    Ok(out)
}

async fn create_study(
    State(state): State<AppState>,
    admin: Admin,
    Form(form): Form<BTreeMap<String, String>>,
) -> Result<Response, AppError> {
    admin.check_form(&form)?;
    let get = |k: &str| {
        form.get(k)
            .map(|s| s.trim().to_string())
            .unwrap_or_default()
    };
    let seed: u64 = match get("seed").as_str() {
        "" => rand::random(),
        s => s
            .parse()
            .map_err(|_| AppError::BadRequest(format!("seed {s:?} is not a whole number")))?,
    };
    let videos = state.store.videos().await?;
    let conditions = parse_condition_lines(&get("videos"), &videos)?;
    let study = state
        .store
        .create_study(&NewStudy {
            name: get("name"),
            seed,
            baseline: get("baseline"),
            attention_check: form.get("attention_check").is_some_and(|v| v == "yes"),
            conditions,
        })
        .await?;
    Ok(Redirect::to(&format!("/admin/studies/{}", study.id)).into_response())
}

pub struct ConditionRow {
    pub id: String,
    pub method: String,
    pub scenario: String,
    pub label: String,
    pub video_url: String,
}

pub struct ParticipantRow {
    pub number: i64,
    pub link: String,
    pub rated: usize,
    pub status: &'static str,
}

#[derive(Template)]
#[template(path = "admin_study.html")]
struct StudyPage {
    csrf: String,
    study: Study,
    conditions: Vec<ConditionRow>,
    participants: Vec<ParticipantRow>,
}

async fn study_page(
    State(state): State<AppState>,
    admin: Admin,
    Path(id): Path<String>,
) -> Result<Response, AppError> {
    let info = state.study_or_404(&id).await?;
    let mut conditions = Vec::new();
    for c in &info.conditions {
        let video = state.store.video(&c.video_sha256).await?;
        conditions.push(ConditionRow {
            label: info.label_of(&c.method),
            video_url: video
                .map(|v| format!("/media/{}", v.file_name()))
                .unwrap_or_default(),
            id: c.id.clone(),
            method: c.method.clone(),
            scenario: c.scenario.clone(),
        });
    }
    let mut rated_by: std::collections::HashMap<String, usize> = Default::default();
    for r in state.store.export(&id).await? {
        *rated_by.entry(r.participant).or_default() += 1;
    }
    let mut participants = Vec::new();
    for p in state.store.participants(&id).await? {
        let rated = rated_by.get(&p.token).copied().unwrap_or(0);
        participants.push(ParticipantRow {
            number: p.number,
            link: format!("/s/{}", p.token),
            rated,
            status: if p.completed_ms.is_some() {
                "completed"
            } else if p.consented_ms.is_some() {
                "in progress"
            } else {
                "not started"
            },
        });
    }
    let page = StudyPage {
        csrf: admin.session.csrf,
        study: info.study.clone(),
        conditions,
        participants,
    };
    Ok(Html(page.render()?).into_response())
}

async fn add_participants(
    State(state): State<AppState>,
    admin: Admin,
    Path(id): Path<String>,
    Form(form): Form<BTreeMap<String, String>>,
) -> Result<Response, AppError> {
    admin.check_form(&form)?;
    let count = form.get("count").map(String::as_str).unwrap_or("");
    let count: usize = count
        .trim()
        .parse()
        .map_err(|_| AppError::BadRequest(format!("{count:?} is not a number of participants")))?;
    state.store.add_participants(&id, count).await?;
    Ok(Redirect::to(&format!("/admin/studies/{id}")).into_response())
}
