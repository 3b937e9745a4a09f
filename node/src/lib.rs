//! What every Tether process starts from: where its zenoh peers are
//! ([`ZenohArgs`], flattened into each binary's command line), its session
//! ([`open`]), queries with a deadline ([`query`]), its liveliness token
//! ([`alive`]), and its log ([`init_logging`], zenoh's own diagnostics
//! included).
//!
//! Tether runs on explicit endpoints: multicast and gossip scouting are off
//! unless a zenoh configuration file says otherwise. Before a session opens,
//! [`security::check`] refuses any link another host could reach that is not
//! mutually authenticated TLS, unless `--insecure-network` waives it.
//!
//! zenoh's own threads: [`set_zenoh_runtime`], first thing in a binary's
//! main, runs zenoh's receiving side on two worker threads.

pub mod ros2;
pub mod security;
pub mod shutdown;

use std::path::PathBuf;
use std::time::Duration;
use zenoh::Wait;

/// zenoh's receiving, accepting and network runtimes (rx, acc, net) handed
/// over to its app runtime, of two worker threads; its transmit runtime (tx)
/// stays its own: `ZENOH_RUNTIME`'s syntax (the zenoh-runtime crate).
/// zenoh's default is five runtimes of six threads; a message handled where
/// it arrives is not woken across several, which on two cores takes a third
/// off the CPU a lone act costs the server (docs/BENCHMARKS.md, "zenoh's
/// threads"). Two app threads, not one: while one answers an act inline, the
/// other still receives, so the server's queue, batches and load shedding
/// work. tx apart: a callback replying with a large payload (an actor) waits
/// for tx to drain it, which on the callback's own runtime it did not.
pub const ZENOH_RUNTIME: &str =
    "(rx: (handover: app), acc: (handover: app), net: (handover: app), app: (worker_threads: 2))";

/// Sets `ZENOH_RUNTIME` to [`ZENOH_RUNTIME`] unless the environment already
/// names a runtime configuration (which then wins). zenoh reads it when its
/// first runtime starts, and child processes inherit it; call it first thing
/// in main, before any thread starts (it writes the environment).
pub fn set_zenoh_runtime() {
    if std::env::var_os("ZENOH_RUNTIME").is_none() {
        // SAFETY: called before any other thread exists (see above), so no
        // thread reads the environment meanwhile.
        unsafe { std::env::set_var("ZENOH_RUNTIME", ZENOH_RUNTIME) };
    }
}

/// The endpoint a server listens on and its clients connect to by default.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// The zenoh options of every Tether binary.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ZenohArgs {
    /// zenoh endpoint(s) to connect to (a server, a router). Default for
    /// workers and robot agents: tcp/127.0.0.1:7447.
    #[arg(long)]
    pub connect: Vec<String>,
    /// zenoh endpoint(s) to listen on. Default for the server:
    /// tcp/127.0.0.1:7447.
    #[arg(long)]
    pub listen: Vec<String>,
    /// zenoh JSON5 configuration file (overrides --connect and --listen;
    /// ZENOH_CONFIG names one too).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Allow plain (unencrypted, unauthenticated) zenoh links off loopback,
    /// and multicast scouting: only on a network you trust.
    #[arg(long)]
    pub insecure_network: bool,
}

/// Which side of the default endpoint a process is on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// Listens on [`DEFAULT_ENDPOINT`] when no --listen is given (the server).
    Listen,
    /// Connects to [`DEFAULT_ENDPOINT`] when no --connect is given (workers,
    /// bodies, robot agents).
    Connect,
}

impl ZenohArgs {
    pub fn endpoints(&self, side: Side) -> Endpoints {
        let or_default = |v: &[String], on: bool| {
            if v.is_empty() && on {
                vec![DEFAULT_ENDPOINT.to_string()]
            } else {
                v.to_vec()
            }
        };
        Endpoints {
            config_file: self.zenoh_config.clone(),
            listen: or_default(&self.listen, side == Side::Listen),
            connect: or_default(&self.connect, side == Side::Connect),
            insecure_network: self.insecure_network,
        }
    }
}

/// Where a process finds its peers.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Endpoints {
    /// A zenoh JSON5 configuration file (real deployments); overrides the rest.
    pub config_file: Option<PathBuf>,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// Waive [`security::check`]'s refusals (each is logged as a warning).
    pub insecure_network: bool,
}

impl Endpoints {
    /// Connect to `endpoint`, listen on nothing.
    pub fn connect_to(endpoint: &str) -> Endpoints {
        Endpoints {
            connect: vec![endpoint.to_string()],
            ..Default::default()
        }
    }

    /// Listen on `endpoint`, connect to nothing.
    pub fn listen_on(endpoint: &str) -> Endpoints {
        Endpoints {
            listen: vec![endpoint.to_string()],
            ..Default::default()
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("zenoh configuration {}: {source}", path.display())]
    ConfigFile {
        path: PathBuf,
        #[source]
        source: zenoh::Error,
    },
    #[error("zenoh configuration {key} = {value}: {source}")]
    Config {
        key: String,
        value: String,
        #[source]
        source: zenoh::Error,
    },
    #[error(transparent)]
    Insecure(#[from] security::NetworkPolicyError),
    #[error("opening the zenoh session: {0}")]
    Open(#[source] zenoh::Error),
    #[error("declaring {what} on {key}: {source}")]
    Declare {
        what: &'static str,
        key: String,
        #[source]
        source: zenoh::Error,
    },
}

/// The file if given (or `ZENOH_CONFIG`), else a peer listening on `listen`
/// and connecting to `connect`, with multicast and gossip scouting off and
/// connections retried every 250 ms–1 s, so a process that starts before its
/// peer, or outlives its restart, finds it again quickly. Either way it must
/// pass [`security::check`].
pub fn zenoh_config(e: &Endpoints) -> Result<zenoh::Config, NodeError> {
    let c = unchecked_config(e)?;
    for waiver in security::check(&c, e.insecure_network)? {
        tracing::warn!("--insecure-network: {waiver}");
    }
    Ok(c)
}

fn unchecked_config(e: &Endpoints) -> Result<zenoh::Config, NodeError> {
    let env_file = std::env::var_os("ZENOH_CONFIG").map(PathBuf::from);
    if let Some(path) = e.config_file.clone().or(env_file) {
        return zenoh::Config::from_file(&path)
            .map_err(|source| NodeError::ConfigFile { path, source });
    }
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, key: &str, value: String| {
        c.insert_json5(key, &value)
            .map_err(|source| NodeError::Config {
                key: key.to_string(),
                value,
                source,
            })
    };
    set(&mut c, "mode", "\"peer\"".into())?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    let list = |v: &[String]| {
        format!(
            "[{}]",
            v.iter()
                .map(|s| format!("\"{s}\""))
                .collect::<Vec<_>>()
                .join(",")
        )
    };
    set(&mut c, "listen/endpoints", list(&e.listen))?;
    set(&mut c, "connect/endpoints", list(&e.connect))?;
    set(&mut c, "connect/exit_on_failure", "false".into())?;
    set(
        &mut c,
        "transport/link/rx/max_message_size",
        protocol::MAX_MESSAGE.to_string(),
    )?;
    set(&mut c, "connect/timeout_ms", "1000".into())?;
    set(
        &mut c,
        "connect/retry",
        "{ period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2 }".into(),
    )?;
    Ok(c)
}

/// Opens a zenoh session on these endpoints (one per process: everything in
/// it shares the session).
pub fn open(e: &Endpoints) -> Result<zenoh::Session, NodeError> {
    zenoh::open(zenoh_config(e)?)
        .wait()
        .map_err(NodeError::Open)
}

/// [`open`], tried again every 200 ms for up to `limit`: a client's first
/// connection fails rather than waits, so a client started with its router
/// (or a slow handshake under load) needs the retry. The last error if none
/// opened.
pub fn open_within(e: &Endpoints, limit: Duration) -> Result<zenoh::Session, NodeError> {
    let t0 = std::time::Instant::now();
    loop {
        match open(e) {
            Err(NodeError::Open(_)) if t0.elapsed() < limit => {
                std::thread::sleep(Duration::from_millis(200))
            }
            other => return other,
        }
    }
}

/// Declares this process's liveliness token `tether/alive/{role}/{id}`; it
/// lives until dropped (or the process ends).
pub fn alive(
    session: &zenoh::Session,
    role: &str,
    id: &str,
) -> Result<zenoh::liveliness::LivelinessToken, NodeError> {
    let key = protocol::keys::alive(role, id);
    session
        .liveliness()
        .declare_token(key.clone())
        .wait()
        .map_err(|source| NodeError::Declare {
            what: "a liveliness token",
            key,
            source,
        })
}

/// Why a query brought no payload back.
#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    #[error("get {key}: {source}")]
    Get {
        key: String,
        #[source]
        source: zenoh::Error,
    },
    #[error("error reply: {0}")]
    ErrorReply(String),
    #[error("no reply within {} ms", .0.as_millis())]
    Timeout(Duration),
    #[error("no reply (nobody answers the key)")]
    NoAnswer,
}

/// One query with a deadline: the payload of the first reply.
pub fn query(
    session: &zenoh::Session,
    key: &str,
    payload: impl Into<zenoh::bytes::ZBytes>,
    deadline: Duration,
) -> Result<Vec<u8>, QueryError> {
    let replies = session
        .get(key)
        .payload(payload)
        .timeout(deadline)
        .wait()
        .map_err(|source| QueryError::Get {
            key: key.to_string(),
            source,
        })?;
    let t0 = std::time::Instant::now();
    match replies.recv_timeout(deadline) {
        Ok(Some(r)) => match r.result() {
            Ok(s) => Ok(s.payload().to_bytes().to_vec()),
            Err(e) => Err(QueryError::ErrorReply(
                e.payload().try_to_string().unwrap_or_default().into_owned(),
            )),
        },
        Ok(None) => Err(QueryError::Timeout(deadline)),
        // zenoh ends the query at its own timeout (the same deadline) by
        // closing the channel: that is a timeout too, not "nobody answers".
        Err(_) if t0.elapsed() >= deadline.mul_f64(0.9) => Err(QueryError::Timeout(deadline)),
        Err(_) => Err(QueryError::NoAnswer),
    }
}

/// Sends this process's log to stderr through `tracing`: `RUST_LOG` sets the
/// filter (default `info` for Tether, `warn` for zenoh, whose crates log
/// through `tracing` too), less the zenoh warnings [`HarmlessZenohWarnings`]
/// drops. Tables and progress bars stay on stdout.
pub fn init_logging() {
    use tracing_subscriber::EnvFilter;
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn"));
    // A second call (tests that run two binaries' mains) keeps the first.
    let _ = tracing_subscriber::registry()
        .with(filter)
        .with(HarmlessZenohWarnings)
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::io::stderr)
                .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())),
        )
        .try_init();
}

/// zenoh's warnings that every Tether process would print at every start
/// and that say nothing an operator could act on, dropped from the log so
/// that a warning means something:
/// - "Gossip is disabled: cannot de-duplicate data traversing region
///   gateways" (zenoh's peer routing, at session open). Tether turns gossip
///   off on purpose (explicit endpoints only, [`zenoh_config`]) and has no region
///   gateways: its processes are clients and peers of one router or of each
///   other, so there is nothing to de-duplicate.
pub struct HarmlessZenohWarnings;

/// The messages [`HarmlessZenohWarnings`] drops, as zenoh writes them.
pub const HARMLESS_ZENOH_WARNINGS: [&str; 1] =
    ["Gossip is disabled: cannot de-duplicate data traversing region gateways"];

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for HarmlessZenohWarnings {
    fn event_enabled(
        &self,
        event: &tracing::Event<'_>,
        _: tracing_subscriber::layer::Context<'_, S>,
    ) -> bool {
        let meta = event.metadata();
        if *meta.level() != tracing::Level::WARN || !meta.target().starts_with("zenoh") {
            return true;
        }
        let mut message = MessageField(None);
        event.record(&mut message);
        !message
            .0
            .is_some_and(|m| HARMLESS_ZENOH_WARNINGS.contains(&m.as_str()))
    }
}

/// An event's `message` field, as text.
struct MessageField(Option<String>);

impl tracing::field::Visit for MessageField {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = Some(format!("{value:?}"));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    /// The gossip warning zenoh prints at a session's start is dropped; a
    /// zenoh warning of another text, the same text from another crate, and
    /// zenoh's errors are kept.
    #[test]
    fn only_the_harmless_zenoh_warnings_are_dropped() {
        use std::sync::{Arc, Mutex};
        use tracing_subscriber::layer::SubscriberExt;
        #[derive(Clone, Default)]
        struct Seen(Arc<Mutex<Vec<String>>>);
        impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for Seen {
            fn on_event(
                &self,
                event: &tracing::Event<'_>,
                _: tracing_subscriber::layer::Context<'_, S>,
            ) {
                let mut m = MessageField(None);
                event.record(&mut m);
                self.0.lock().unwrap().push(m.0.unwrap_or_default());
            }
        }
        let seen = Seen::default();
        let subscriber = tracing_subscriber::registry()
            .with(HarmlessZenohWarnings)
            .with(seen.clone());
        let gossip = HARMLESS_ZENOH_WARNINGS[0];
        tracing::subscriber::with_default(subscriber, || {
            tracing::warn!(target: "zenoh::net::routing::hat::peer", "{gossip}");
            tracing::warn!(target: "zenoh::net::routing::hat::peer", "a link went down");
            tracing::warn!(target: "server", "{gossip}");
            tracing::error!(target: "zenoh::net::routing::hat::peer", "{gossip}");
        });
        let seen = seen.0.lock().unwrap().clone();
        assert_eq!(seen, ["a link went down", gossip, gossip]);
    }

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        zenoh: ZenohArgs,
    }

    #[test]
    fn each_side_gets_the_default_endpoint_it_needs() {
        let none = Cli::parse_from(["x"]).zenoh;
        assert_eq!(
            none.endpoints(Side::Listen),
            Endpoints::listen_on(DEFAULT_ENDPOINT)
        );
        assert_eq!(
            none.endpoints(Side::Connect),
            Endpoints::connect_to(DEFAULT_ENDPOINT)
        );
        // A server told where to connect still listens on its default.
        let c = Cli::parse_from(["x", "--connect", "tcp/10.0.0.1:7447"]).zenoh;
        let e = c.endpoints(Side::Listen);
        assert_eq!(e.listen, vec![DEFAULT_ENDPOINT]);
        assert_eq!(e.connect, vec!["tcp/10.0.0.1:7447"]);
        let l = Cli::parse_from(["x", "--listen", "tcp/127.0.0.1:9000"]).zenoh;
        assert_eq!(l.endpoints(Side::Listen).listen, vec!["tcp/127.0.0.1:9000"]);
    }

    #[test]
    fn the_receive_limit_is_the_largest_legitimate_message() {
        let c = zenoh_config(&Endpoints::listen_on("tcp/127.0.0.1:7447")).unwrap();
        let v = c.get_json("transport/link/rx/max_message_size").unwrap();
        assert_eq!(v, protocol::MAX_MESSAGE.to_string());
    }

    #[test]
    fn a_bad_endpoint_is_refused_with_the_key() {
        let e = Endpoints::listen_on("tcp/127.0.0.1:7447\"]");
        let err = zenoh_config(&e).unwrap_err().to_string();
        assert!(err.contains("listen/endpoints"), "{err}");
    }
}
