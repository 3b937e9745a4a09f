//! Tether's web portal: the user study's participant pages, the
//! admin pages (login, videos, studies, participants, results, CSV export) and
//! the video files, as one axum [`Router`] over one [`AppState`].
//!
//! Layout follows the axum examples: one state, one error enum
//! ([`AppError`]), one router per module merged in [`router`], askama
//! templates in `web/templates/` (HTML-escaped by default).

pub mod admin;
pub mod auth;
pub mod dashboard;
pub mod error;
pub mod figures;
pub mod hardening;
pub mod login_guard;
pub mod media;
pub mod participant;
pub mod results;
pub mod run_source;
pub mod tls;

pub use error::AppError;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use std::path::PathBuf;
use std::sync::Arc;
use survey::store::Store;

/// Form posts are small: 64 KiB is far above a page of ratings.
pub const FORM_BODY_LIMIT: usize = 64 * 1024;

/// The server-side watch-time rule's verdict on a rating posted before the
/// video could have played to its end since its page was served
/// (`survey::store::watched_enough`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EarlyRatings {
    /// 409, nothing stored: the participant is asked to watch to the end.
    Refuse,
    /// Stored; the CSV's `early` column says so.
    Flag,
}

/// A value of `--early-ratings` that is neither `refuse` nor `flag`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0:?}: expected refuse or flag")]
pub struct UnknownEarlyRatings(pub String);

impl std::str::FromStr for EarlyRatings {
    type Err = UnknownEarlyRatings;
    fn from_str(s: &str) -> Result<EarlyRatings, UnknownEarlyRatings> {
        match s {
            "refuse" => Ok(EarlyRatings::Refuse),
            "flag" => Ok(EarlyRatings::Flag),
            other => Err(UnknownEarlyRatings(other.to_string())),
        }
    }
}

#[derive(Debug, Clone)]
pub struct PortalConfig {
    /// Where uploaded and rendered videos live (`<sha256>.<ext>`).
    pub media_dir: PathBuf,
    /// Largest accepted video upload.
    pub max_upload_bytes: usize,
    /// Mark the session cookie `Secure` (browsers treat 127.0.0.1 and
    /// localhost as secure origins, so this works on loopback too).
    pub secure_cookies: bool,
    pub session_hours: i64,
    /// A session without a request for this long is over.
    pub session_idle: std::time::Duration,
    /// What a rating posted before its video could have played to the end
    /// gets ([`EarlyRatings`]).
    pub early_ratings: EarlyRatings,
    /// Login attempts per client address per minute (a burst of 5; ten
    /// times as many over all addresses).
    pub login_per_minute: u32,
    /// The delay of a second wrong password from an address, doubling with
    /// each further one ([`login_guard`]).
    pub login_base_delay: std::time::Duration,
    /// What this portal shows, for the page at `/` and the top of the
    /// dashboard: paragraphs of plain text (the quick start says what its
    /// table compares). None: `/` goes to the admin login.
    pub welcome: Option<String>,
}

impl PortalConfig {
    pub fn new(media_dir: PathBuf) -> PortalConfig {
        PortalConfig {
            media_dir,
            max_upload_bytes: 200 * 1024 * 1024,
            secure_cookies: true,
            session_hours: 12,
            session_idle: std::time::Duration::from_secs(30 * 60),
            early_ratings: EarlyRatings::Refuse,
            welcome: None,
            login_per_minute: 10,
            login_base_delay: std::time::Duration::from_millis(250),
        }
    }
}

#[derive(Clone)]
pub struct AppState(Arc<Inner>);

pub struct Inner {
    pub store: Store,
    pub config: PortalConfig,
    /// Studies and their conditions never change once created: participant
    /// pages read them from here instead of the database on every request.
    studies: std::sync::RwLock<std::collections::HashMap<String, Arc<StudyInfo>>>,
    /// The runs the operator dashboard shows (None: a study-only portal).
    pub runs: Option<Arc<dyn run_source::RunSource>>,
    pub login: login_guard::LoginGuard,
}

/// A study with its conditions (by position), its sorted method names and
/// their blinded labels.
pub struct StudyInfo {
    pub study: survey::store::Study,
    pub conditions: Vec<survey::store::Condition>,
    pub methods: Vec<String>,
    /// `labels[i]` is how `methods[i]` is shown to participants.
    pub labels: Vec<String>,
}

impl StudyInfo {
    /// The blinded label participants see for `method` ("Robot A", ...).
    pub fn label_of(&self, method: &str) -> String {
        self.methods
            .iter()
            .position(|m| m == method)
            .map(|i| self.labels[i].clone())
            .unwrap_or_else(|| "Robot".into())
    }
}

impl Inner {
    /// The study, or a 404 naming it.
    pub async fn study_or_404(&self, id: &str) -> Result<Arc<StudyInfo>, AppError> {
        self.study_info(id)
            .await?
            .ok_or_else(|| AppError::NotFound(format!("no study {id:?}")))
    }

    /// The study, from the cache or the database.
    pub async fn study_info(&self, id: &str) -> Result<Option<Arc<StudyInfo>>, AppError> {
        if let Some(s) = self.studies.read().expect("not poisoned").get(id) {
            return Ok(Some(s.clone()));
        }
        let Some(study) = self.store.study(id).await? else {
            return Ok(None);
        };
        let conditions = self.store.conditions(id).await?;
        let methods = survey::store::methods_of(&conditions);
        let labels = survey::design::blinded_labels(methods.len(), study.seed as u64);
        let info = Arc::new(StudyInfo {
            study,
            conditions,
            methods,
            labels,
        });
        self.studies
            .write()
            .expect("not poisoned")
            .insert(id.to_string(), info.clone());
        Ok(Some(info))
    }
}

impl std::ops::Deref for AppState {
    type Target = Inner;
    fn deref(&self) -> &Inner {
        &self.0
    }
}

impl AppState {
    pub fn new(store: Store, config: PortalConfig) -> std::io::Result<AppState> {
        Self::with_runs(store, config, None)
    }

    /// A portal whose dashboard reads `runs`.
    pub fn with_runs(
        store: Store,
        config: PortalConfig,
        runs: Option<Arc<dyn run_source::RunSource>>,
    ) -> std::io::Result<AppState> {
        std::fs::create_dir_all(&config.media_dir)?;
        // Uploads cut short by a killed process: never under a real name, so
        // nothing refers to them.
        for entry in std::fs::read_dir(&config.media_dir)?.flatten() {
            if entry.file_name().to_string_lossy().starts_with(".upload-") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
        let login = login_guard::LoginGuard::new(config.login_per_minute, config.login_base_delay);
        Ok(AppState(Arc::new(Inner {
            store,
            config,
            studies: Default::default(),
            runs,
            login,
        })))
    }
}

/// The whole portal. Every route's body is limited to [`FORM_BODY_LIMIT`]
/// except the video upload, which has its own limit; every response has the
/// security headers, every request a timeout ([`hardening`]).
pub fn router(state: AppState) -> Router {
    let app = Router::new()
        .merge(participant::routes())
        .merge(admin::routes(&state))
        .merge(media::routes())
        .merge(dashboard::routes())
        .merge(hardening::routes())
        .route("/", axum::routing::get(welcome))
        .layer(DefaultBodyLimit::max(FORM_BODY_LIMIT))
        .with_state(state);
    hardening::harden(app)
}

#[derive(askama::Template)]
#[template(path = "welcome.html")]
struct WelcomePage {
    paragraphs: Vec<String>,
}

/// The configured welcome (public: it says what the portal shows, nothing
/// more), or the admin login.
async fn welcome(
    axum::extract::State(state): axum::extract::State<AppState>,
) -> Result<axum::response::Response, AppError> {
    use askama::Template;
    use axum::response::IntoResponse;
    match &state.config.welcome {
        None => Ok(axum::response::Redirect::to("/admin").into_response()),
        Some(text) => {
            let page = WelcomePage {
                paragraphs: paragraphs(text),
            };
            Ok(axum::response::Html(page.render()?).into_response())
        }
    }
}

/// Plain text split at blank lines.
pub fn paragraphs(text: &str) -> Vec<String> {
    text.split("\n\n")
        .map(|p| p.split_whitespace().collect::<Vec<_>>().join(" "))
        .filter(|p| !p.is_empty())
        .collect()
}

/// Serves the portal on `listener` until `shutdown` resolves.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    // With each connection's peer address: the login limit is per address.
    axum::serve(
        listener,
        router(state).into_make_service_with_connect_info::<std::net::SocketAddr>(),
    )
    .with_graceful_shutdown(shutdown)
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn early_ratings_parse_or_name_what_they_got() {
        assert_eq!("flag".parse(), Ok(EarlyRatings::Flag));
        assert_eq!("refuse".parse(), Ok(EarlyRatings::Refuse));
        assert_eq!(
            "later".parse::<EarlyRatings>(),
            Err(UnknownEarlyRatings("later".into()))
        );
    }
}
