//! `server portal`: the web portal on its own tokio runtime — the
//! study's storage (an SQLite file created on first start, or PostgreSQL by
//! URL), the admin password settled at start, optional video imports, then
//! the axum server until Ctrl-C / SIGTERM.

use crate::dashboard::DashboardSource;
use crate::runs::RunStore;
use crate::state::ServerState;
use anyhow::{Context, Result, bail};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use survey::store::{SqliteSync, Store};
use web::auth::{AdminPassword, ensure_admin_password};
use web::{AppState, PortalConfig};

#[derive(Debug, Clone)]
pub struct PortalOptions {
    pub listen: SocketAddr,
    /// `sqlite://PATH` (created if missing) or `postgres://...`.
    pub database: String,
    pub sqlite_sync: SqliteSync,
    /// The web portal's own settings: the media directory, upload limit,
    /// cookies, sessions, the watch-time verdict, login limits.
    pub web: PortalConfig,
    /// Video files to add to the library at start (printed with their SHA-256).
    pub import: Vec<PathBuf>,
    /// TETHER_ADMIN_PASSWORD, if set.
    pub admin_password: Option<String>,
    /// Run directories to index for the dashboard (None: no dashboard).
    pub runs: Option<PathBuf>,
    /// The model repository whose versions the dashboard lists.
    pub models: Option<PathBuf>,
    /// Serve HTTPS with this certificate chain and key (PEM).
    pub tls: Option<PortalTls>,
    /// Serve plain HTTP on an address other than loopback (behind a reverse
    /// proxy on another host that terminates TLS, or a trusted network).
    pub insecure_http: bool,
}

/// The portal's own TLS: a PEM certificate chain and its PEM private key.
#[derive(Debug, Clone)]
pub struct PortalTls {
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl PortalOptions {
    /// The defaults of `server portal` (tests and the quick start start here).
    pub fn new(listen: SocketAddr, database: String, media: PathBuf) -> PortalOptions {
        PortalOptions {
            listen,
            database,
            sqlite_sync: SqliteSync::Full,
            web: PortalConfig::new(media),
            import: Vec::new(),
            admin_password: None,
            runs: None,
            models: None,
            tls: None,
            insecure_http: false,
        }
    }
}

/// How often the run directories are indexed.
pub const INDEX_EVERY: std::time::Duration = std::time::Duration::from_secs(2);

/// Opens the study store, and with `opts.runs` the run store and its
/// indexer (first pass done before this returns), then the state.
/// `server`: the zenoh server's state when the portal runs in its process.
pub async fn open_with(
    opts: &PortalOptions,
    server: Option<Arc<ServerState>>,
) -> Result<(AppState, Option<tokio::task::JoinHandle<()>>)> {
    let Some(root) = &opts.runs else {
        return Ok((open(opts).await?, None));
    };
    // The study store first: it creates the SQLite file's directory.
    let (store, cfg) = open_store(opts).await?;
    let runs = RunStore::connect(&opts.database)
        .await
        .with_context(|| format!("opening the run store in {}", opts.database))?;
    let first = crate::runs::index_root(&runs, root, opts.models.as_deref())
        .await
        .with_context(|| format!("indexing {}", root.display()))?;
    for p in &first.problems {
        tracing::warn!("{p}");
    }
    let indexer =
        crate::runs::spawn_indexer(runs.clone(), root.clone(), opts.models.clone(), INDEX_EVERY);
    let source = Arc::new(DashboardSource::new(runs, server));
    let state = AppState::with_runs(store, cfg, Some(source))
        .with_context(|| format!("creating {}", opts.web.media_dir.display()))?;
    Ok((state, Some(indexer)))
}

/// Opens the store (creating the SQLite file's directory) and the state.
pub async fn open(opts: &PortalOptions) -> Result<AppState> {
    let (store, cfg) = open_store(opts).await?;
    AppState::new(store, cfg).with_context(|| format!("creating {}", opts.web.media_dir.display()))
}

/// The study store (creating the SQLite file's directory) and the portal's configuration.
async fn open_store(opts: &PortalOptions) -> Result<(Store, PortalConfig)> {
    if let Some(path) = opts.database.strip_prefix("sqlite://")
        && let Some(dir) = std::path::Path::new(path.split('?').next().unwrap_or(path)).parent()
        && !dir.as_os_str().is_empty()
    {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let store = Store::connect(&opts.database, opts.sqlite_sync)
        .await
        .with_context(|| format!("opening the database {}", opts.database))?;
    Ok((store, opts.web.clone()))
}

pub fn run(opts: PortalOptions) -> Result<()> {
    run_with(opts, None, shutdown_signal())
}

/// The portal until `shutdown` resolves; `server` as for [`open_with`].
pub fn run_with(
    opts: PortalOptions,
    server: Option<Arc<ServerState>>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    rt.block_on(async move {
        let (state, indexer) = open_with(&opts, server).await?;
        match ensure_admin_password(&state.store, opts.admin_password.as_deref())
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?
        {
            // For the operator's eyes, not the log: stdout, like the URL below.
            AdminPassword::Generated(p) => println!(
                "portal: no admin password was set; generated one (shown once, change it by \
                 restarting with TETHER_ADMIN_PASSWORD): {p}"
            ),
            AdminPassword::FromEnvironment => {
                tracing::info!("admin password set from TETHER_ADMIN_PASSWORD")
            }
            AdminPassword::Existing => {}
        }
        for problem in web::media::backfill_durations(&state)
            .await
            .map_err(|e| anyhow::anyhow!("reading the videos' durations: {e}"))?
        {
            tracing::warn!(
                "video without a readable duration (watch time checked by page serving only): {problem}"
            );
        }
        for path in &opts.import {
            let v = web::media::import_file(&state, path)
                .await
                .map_err(|e| anyhow::anyhow!("importing {}: {e}", path.display()))?;
            println!(
                "imported {} as {} ({})",
                path.display(),
                v.sha256,
                v.media_type
            );
        }
        // Read before binding: a bad certificate fails the start, not a client.
        let tls = match &opts.tls {
            Some(t) => Some(
                web::tls::server_config(&t.cert, &t.key)
                    .context("the portal's --tls-cert / --tls-key")?,
            ),
            None => None,
        };
        check_listen(opts.listen, tls.is_some(), opts.insecure_http)?;
        let listener = tokio::net::TcpListener::bind(opts.listen)
            .await
            .with_context(|| format!("binding {}", opts.listen))?;
        println!(
            "portal: {}://{}/admin ({} database {}){}",
            if tls.is_some() { "https" } else { "http" },
            listener.local_addr()?,
            state.store.backend(),
            opts.database,
            match &opts.runs {
                Some(r) => format!("; dashboard /ops over {}", r.display()),
                None => String::new(),
            }
        );
        match tls {
            Some(config) => web::tls::serve_tls(listener, state.clone(), config, shutdown).await?,
            None => web::serve(listener, state.clone(), shutdown).await?,
        }
        if let Some(i) = indexer {
            i.abort();
        }
        state.store.close().await;
        Ok(())
    })
}

/// The portal's network rule: plain HTTP only on loopback (a reverse proxy
/// on the same host terminates TLS), HTTPS anywhere; plain HTTP elsewhere
/// only with `--insecure-http`, and then with a warning.
pub fn check_listen(listen: SocketAddr, tls: bool, insecure_http: bool) -> Result<()> {
    if tls || listen.ip().is_loopback() {
        return Ok(());
    }
    if !insecure_http {
        bail!(
            "the portal would serve plain HTTP on {listen}, reachable from the network: give it \
             --tls-cert and --tls-key, or listen on 127.0.0.1 behind a reverse proxy that \
             terminates TLS, or pass --insecure-http to accept plain HTTP there"
        );
    }
    tracing::warn!("serving plain HTTP on {listen} (--insecure-http): logins travel in clear");
    Ok(())
}

pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}

/// `--sqlite-sync full|normal`.
pub fn parse_sqlite_sync(s: &str) -> Result<SqliteSync> {
    match s {
        "full" => Ok(SqliteSync::Full),
        "normal" => Ok(SqliteSync::Normal),
        other => bail!("--sqlite-sync {other:?}: expected full or normal"),
    }
}
