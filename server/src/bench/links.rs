//! `server bench-links`: the act path over each zenoh link a deployment can
//! run on, through `tether router` as a deployment runs it, with the cost to
//! the server and to the router per act and the time to an answer after the
//! server is killed.
//!
//! For each link, as separate processes on loopback:
//! - `tether certs` writes a fresh deployment (CA, certificates, access
//!   control) for a router on 127.0.0.1, and `tether router` runs it;
//! - `server serve` connects to the router with the server's certificate, and
//!   a bare zenoh queryable (`bench-act-echo`, an act's sizes, no work) with
//!   the same certificate;
//! - `bench-act-client` processes connect with a robot agent's certificate:
//!   one client, then `--clients` at once (the phases of `bench-act`).
//!
//! The links:
//! - `tcp`: the deployment's configurations with plain TCP endpoints, the TLS
//!   keys removed and the router's access control off (it keys on the
//!   certificates' names, which a plain link does not carry): the reference;
//! - `tls`: the deployment exactly as `tether certs` writes it (Tether's link,
//!   zenoh-link-tls with its reader and writer separated);
//! - `quic`: the same certificates and access control on zenoh's QUIC link;
//!   only in a build with the `quic` feature (`--features node/quic`).
//!
//! After the phases the server is killed (SIGKILL) `--kills` times and
//! started again at once, while a client in this process asks every 10 ms
//! (200 ms deadline): the time from the kill to its first answer is the
//! server's start plus the link's reconnect to the router.

use super::act::{self, MetricsEndpoint, Party, Phase, QUIET, Target, free_port, phase};
use anyhow::{Context, Result, anyhow, bail};
use protocol::{Message, keys};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// A zenoh link between the deployment's processes and its router.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Link {
    Tcp,
    Tls,
    Quic,
}

impl Link {
    fn scheme(self) -> &'static str {
        match self {
            Link::Tcp => "tcp",
            Link::Tls => "tls",
            Link::Quic => "quic",
        }
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct LinkBenchConfig {
    /// The links to measure, one after the other.
    #[arg(long, value_delimiter = ',', default_value = "tcp,tls")]
    pub links: Vec<Link>,
    /// Queries per phase, split between its clients.
    #[arg(long, default_value_t = 4000)]
    pub queries: usize,
    /// The concurrent phase's client processes.
    #[arg(long, default_value_t = 8)]
    pub clients: usize,
    /// Server kills per link for the time to an answer.
    #[arg(long, default_value_t = 5)]
    pub kills: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The exported actor to serve (default: an untrained actor of the
    /// default networks).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// The deployment tool (`cargo build -p deploy`); default: `tether`
    /// beside this binary.
    #[arg(long)]
    pub tether: Option<PathBuf>,
}

/// One link's figures.
#[derive(Debug, Serialize)]
pub struct LinkRow {
    pub link: Link,
    pub phases: Vec<Phase>,
    /// From each SIGKILL of the server to the first act answered by the
    /// server started again at once (ms).
    pub kill_to_answer_ms: Vec<f64>,
}

#[derive(Debug, Serialize)]
pub struct LinkBench {
    pub query_bytes: usize,
    pub reply_bytes: usize,
    pub rows: Vec<LinkRow>,
}

/// A deployment on loopback for `link`: its directory and the router's flags.
struct Deployment {
    dir: PathBuf,
    router_args: Vec<String>,
}

impl Deployment {
    fn config(&self, role: &str) -> PathBuf {
        self.dir.join(format!("{role}.json5"))
    }

    fn write(tether: &Path, link: Link, dir: &Path) -> Result<Deployment> {
        let port = free_port()?;
        let listen_scheme = if link == Link::Quic { "quic" } else { "tls" };
        let out = Command::new(tether)
            .args(["certs", "--router-host", "127.0.0.1", "--robot", "r1"])
            .args(["--port", &port.to_string()])
            .args(["--listen", &format!("{listen_scheme}/127.0.0.1:{port}")])
            .arg("--out")
            .arg(dir)
            .env("RUST_LOG", QUIET)
            .output()
            .with_context(|| format!("running {}", tether.display()))?;
        if !out.status.success() {
            bail!(
                "tether certs: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        let mut router_args = Vec::new();
        if link == Link::Tcp {
            // The same deployment on plain TCP: no TLS keys, and no access
            // control (its subjects are certificate names).
            for entry in std::fs::read_dir(dir)? {
                let path = entry?.path();
                if path.extension().is_some_and(|e| e == "json5") {
                    let mut v: serde_json::Value =
                        serde_json::from_str(&std::fs::read_to_string(&path)?)
                            .with_context(|| path.display().to_string())?;
                    for side in ["listen", "connect"] {
                        if let Some(eps) = v[side]["endpoints"].as_array_mut() {
                            for e in eps {
                                let plain = e
                                    .as_str()
                                    .ok_or_else(|| anyhow!("an endpoint that is not a string"))?
                                    .replacen("tls/", "tcp/", 1);
                                *e = plain.into();
                            }
                        }
                    }
                    if let Some(link) = v["transport"]["link"].as_object_mut() {
                        link.remove("tls");
                    }
                    if let Some(o) = v.as_object_mut() {
                        o.remove("access_control");
                    }
                    std::fs::write(&path, serde_json::to_string_pretty(&v)?)?;
                }
            }
            router_args.push("--insecure-network".to_string());
        }
        Ok(Deployment {
            dir: dir.to_path_buf(),
            router_args,
        })
    }
}

/// The server of the deployment, serving the model in `models`.
fn server(exe: &Path, d: &Deployment, models: &Path, http: std::net::SocketAddr) -> Result<Party> {
    let mut cmd = Command::new(exe);
    cmd.arg("serve")
        .arg("--zenoh-config")
        .arg(d.config("server"))
        .args(["--http", &http.to_string()])
        .arg("--models")
        .arg(models)
        .env("RUST_LOG", QUIET);
    Party::spawn_quiet(cmd, "the server")
}

fn tether_tool(cfg: &LinkBenchConfig, exe: &Path) -> Result<PathBuf> {
    let p = cfg
        .tether
        .clone()
        .unwrap_or_else(|| exe.with_file_name("tether"));
    if !p.exists() {
        bail!(
            "{} is missing: `cargo build -p deploy` in the same profile, or --tether",
            p.display()
        );
    }
    Ok(p)
}

/// Every link in turn: its phases, then its kills.
pub fn bench_links(cfg: &LinkBenchConfig) -> Result<LinkBench> {
    let exe = std::env::current_exe().context("this binary's path")?;
    let tether = tether_tool(cfg, &exe)?;
    let root = std::env::temp_dir().join(format!("tether-bench-links-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root)?;
    let (_, obs_dim) = act::store_model(cfg.model.as_deref(), cfg.seed, &root)?;
    let reply_bytes = act::reply_bytes();
    let query = act::act_request(&mut ChaCha8Rng::seed_from_u64(0), 0, obs_dim);
    let act_key = keys::act("bench");
    // A key the server's certificate may answer and an agent's may ask.
    let echo_key = keys::act("echo");

    let mut rows = Vec::new();
    for &link in &cfg.links {
        let d = Deployment::write(&tether, link, &root.join(link.scheme()))?;
        let mut router_cmd = Command::new(&tether);
        router_cmd
            .arg("router")
            .arg("--config")
            .arg(d.config("router"))
            .args(&d.router_args)
            .env("RUST_LOG", QUIET);
        let router = Party::spawn_quiet(router_cmd, "the router")?;
        // The router is up when a client's session opens (QUIC's port is UDP).
        let session = node::open_within(
            &node::Endpoints {
                config_file: Some(d.config("agent-r1")),
                ..Default::default()
            },
            Duration::from_secs(30),
        )
        .with_context(|| format!("{link:?}: no session through the router within 30 s"))?;
        let http: std::net::SocketAddr = format!("127.0.0.1:{}", free_port()?).parse()?;
        let mut server = server(&exe, &d, &root.join("models"), http)?;
        let mut echo_cmd = Command::new(&exe);
        echo_cmd
            .arg("bench-act-echo")
            .arg("--zenoh-config")
            .arg(d.config("server"))
            .args(["--key", &echo_key])
            .args(["--reply-bytes", &reply_bytes.to_string()])
            .env("RUST_LOG", QUIET);
        let mut echo = Party::spawn(echo_cmd, "the echo")?;
        echo.expect_ready()?;
        let client_net = vec![
            "--zenoh-config".to_string(),
            d.config("agent-r1").display().to_string(),
        ];
        let metrics = MetricsEndpoint::new(http)?;
        let bare = Target {
            name: "bare get",
            net: client_net.clone(),
            key: &echo_key,
            pid: echo.pid(),
            relay: Some(router.pid()),
            bare_bytes: Some(query.len()),
            metrics: None,
        };
        let tether_target = Target {
            name: "tether",
            net: client_net.clone(),
            key: &act_key,
            pid: server.pid(),
            relay: Some(router.pid()),
            bare_bytes: None,
            metrics: Some(&metrics),
        };
        let run = |t: &Target, k: usize| phase(&exe, t, k, cfg.queries, obs_dim, cfg.seed);
        let phases = vec![
            run(&bare, 1)?,
            run(&tether_target, 1)?,
            run(&tether_target, cfg.clients)?,
            run(&bare, cfg.clients)?,
        ];
        drop(echo);

        let mut kill_to_answer_ms = Vec::new();
        for _ in 0..cfg.kills {
            drop(server); // SIGKILL, reaped
            let t0 = Instant::now();
            server = self::server(&exe, &d, &root.join("models"), http)?;
            loop {
                if t0.elapsed() > Duration::from_secs(60) {
                    bail!("{link:?}: no answer within 60 s of a restart");
                }
                let answered = node::query(
                    &session,
                    &act_key,
                    query.clone(),
                    Duration::from_millis(200),
                )
                .ok()
                .is_some_and(|b| matches!(Message::decode(&b), Ok(Message::ActReply(_))));
                if answered {
                    break;
                }
                std::thread::sleep(Duration::from_millis(10));
            }
            kill_to_answer_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        drop(session);
        drop(server);
        drop(router);
        rows.push(LinkRow {
            link,
            phases,
            kill_to_answer_ms,
        });
    }
    let _ = std::fs::remove_dir_all(&root);
    Ok(LinkBench {
        query_bytes: query.len(),
        reply_bytes,
        rows,
    })
}
