//! A secure multi-host deployment of Tether, as zenoh's users deploy one: a
//! zenoh router in the middle, every other process a client of it over
//! mutual TLS, and the router's access control keyed on each certificate's
//! common name ([`acl`]).
//!
//! [`write_deployment`] creates (or reuses) the deployment's CA, a
//! certificate and key per role ([`pki`]), the router's configuration with
//! the access control, and each zenoh role's client configuration; `tether
//! certs` is its command line, and `tether router` runs the router.
//!
//! Files, in one directory (the configurations name them under
//! `--install-dir`, where each host keeps its role's files):
//!
//! | file | what |
//! |---|---|
//! | `ca.pem`, `ca.key` | the CA (keep `ca.key` off the hosts; it only signs) |
//! | `{role}.pem`, `{role}.key` | a role's certificate and key (`router`, `server`, `worker`, `portal`, `robot-{id}`, `agent-{id}`) |
//! | `router.json5` | the router: TLS listener, mTLS, access control |
//! | `{role}.json5` | a zenoh client of the router (not for `portal`) |

pub mod acl;
pub mod pki;

use acl::Role;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

/// What a deployment is made of (also `tether certs`' options).
#[derive(Debug, Clone, clap::Args)]
pub struct Deployment {
    /// How clients reach the router (IP or DNS name; repeat for each): the
    /// router's certificate is valid for each, and clients connect to the first.
    #[arg(long = "router-host", required = true)]
    pub router_hosts: Vec<String>,
    /// The router's TLS port.
    #[arg(long, default_value_t = 7447)]
    pub port: u16,
    /// Where the router listens (default `tls/0.0.0.0:{port}`). Clients
    /// connect with the same link: `tls/`, or `quic/` on loopback in a build
    /// with QUIC (a comparison, not a deployment: see the network rule).
    #[arg(long)]
    pub listen: Option<String>,
    /// A robot id (repeat for each): each gets a body and an agent certificate.
    #[arg(long = "robot")]
    pub robots: Vec<String>,
    /// A host name of the portal's HTTPS certificate, besides localhost
    /// (repeat for each).
    #[arg(long = "portal-host")]
    pub portal_hosts: Vec<String>,
    /// Certificate lifetime (days).
    #[arg(long, default_value_t = 365)]
    pub days: u32,
    /// Where each host keeps its files, as written in the configurations
    /// (default: the output directory).
    #[arg(long)]
    pub install_dir: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum DeployError {
    #[error(transparent)]
    Pki(#[from] pki::PkiError),
    #[error("{0}")]
    Invalid(String),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// What [`write_deployment`] did.
#[derive(Debug, Default)]
pub struct Written {
    /// The CA was already in the directory and was reused.
    pub reused_ca: bool,
    /// Certificates issued now (file stems); existing ones are kept.
    pub issued: Vec<String>,
    pub configs: Vec<PathBuf>,
}

impl Deployment {
    fn validate(&self) -> Result<(), DeployError> {
        if self.router_hosts.is_empty() {
            return Err(DeployError::Invalid(
                "name at least one --router-host (how clients reach the router)".into(),
            ));
        }
        for id in &self.robots {
            if !protocol::keys::valid_name(id) {
                return Err(DeployError::Invalid(format!(
                    "robot id {id:?}: 1-64 characters of [A-Za-z0-9_.-]"
                )));
            }
        }
        if self.days == 0 {
            return Err(DeployError::Invalid("--days must be at least 1".into()));
        }
        match self.scheme() {
            "tls" => {}
            "quic" => {
                let host = self.connect();
                let listen = self.listen();
                for e in [&host, &listen] {
                    let address = e.split_once('/').map_or("", |(_, a)| a);
                    if !node::security::is_loopback(address) {
                        return Err(DeployError::Invalid(format!(
                            "{e}: QUIC is for comparisons on loopback; a deployment's \
                             router listens on tls/"
                        )));
                    }
                }
            }
            other => {
                return Err(DeployError::Invalid(format!(
                    "--listen {}: the router listens on tls/ (plain {other}/ would carry \
                     the certificates' traffic unencrypted)",
                    self.listen()
                )));
            }
        }
        Ok(())
    }

    /// The link the router listens on and clients connect with.
    fn scheme(&self) -> &str {
        self.listen
            .as_deref()
            .and_then(|l| l.split_once('/'))
            .map_or("tls", |(scheme, _)| scheme)
    }

    fn listen(&self) -> String {
        self.listen
            .clone()
            .unwrap_or_else(|| format!("tls/0.0.0.0:{}", self.port))
    }

    fn connect(&self) -> String {
        let host = &self.router_hosts[0];
        let scheme = self.scheme();
        // An IPv6 address goes in brackets in a locator.
        if host.parse::<std::net::Ipv6Addr>().is_ok() {
            format!("{scheme}/[{host}]:{}", self.port)
        } else {
            format!("{scheme}/{host}:{}", self.port)
        }
    }
}

fn path_str(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// The router's zenoh configuration.
pub fn router_config(d: &Deployment, files: &Path) -> Value {
    let f = |n: &str| path_str(&files.join(n));
    json!({
        "mode": "router",
        "listen": { "endpoints": [d.listen()] },
        "connect": { "endpoints": [] },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": { "link": {
            "rx": { "max_message_size": protocol::MAX_MESSAGE },
            "tls": {
            "root_ca_certificate": f("ca.pem"),
            "listen_certificate": f("router.pem"),
            "listen_private_key": f("router.key"),
            "enable_mtls": true,
            "close_link_on_expiration": true,
        } } },
        "adminspace": { "enabled": false },
        "access_control": acl::access_control(&acl::roles(&d.robots)),
    })
}

/// A zenoh role's client configuration: connects to the router only, and
/// keeps retrying (every 250 ms–1 s) so it outlives a router restart.
pub fn client_config(d: &Deployment, role: &Role, files: &Path) -> Value {
    let f = |n: String| path_str(&files.join(n));
    let stem = role.file_stem();
    json!({
        "mode": "client",
        "connect": {
            "endpoints": [d.connect()],
            "timeout_ms": 1000,
            "exit_on_failure": false,
            "retry": { "period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2 },
        },
        "listen": { "endpoints": [] },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": { "link": {
            "rx": { "max_message_size": protocol::MAX_MESSAGE },
            "tls": {
            "root_ca_certificate": f("ca.pem".into()),
            "connect_certificate": f(format!("{stem}.pem")),
            "connect_private_key": f(format!("{stem}.key")),
            // Without it zenoh's client sends no certificate.
            "enable_mtls": true,
            "verify_name_on_connect": true,
            "close_link_on_expiration": true,
        } } },
    })
}

/// Creates the CA (unless `out` has one), every role's certificate not yet
/// there, and every configuration (always rewritten: adding a robot is
/// running this again with it).
pub fn write_deployment(d: &Deployment, out: &Path) -> Result<Written, DeployError> {
    d.validate()?;
    std::fs::create_dir_all(out).map_err(|source| DeployError::Io {
        path: out.to_path_buf(),
        source,
    })?;
    let files = match &d.install_dir {
        Some(p) => p.clone(),
        None => std::path::absolute(out).map_err(|source| DeployError::Io {
            path: out.to_path_buf(),
            source,
        })?,
    };
    let mut w = Written::default();
    let ca = match pki::read(out, "ca")? {
        Some(ca) => {
            w.reused_ca = true;
            ca
        }
        None => {
            let ca = pki::new_ca("Tether deployment CA", d.days)?;
            pki::write(out, "ca", &ca)?;
            w.issued.push("ca".into());
            ca
        }
    };
    let roles = acl::roles(&d.robots);
    for role in &roles {
        let stem = role.file_stem();
        if pki::read(out, &stem)?.is_some() {
            continue;
        }
        let hosts = match role {
            Role::Router => d.router_hosts.clone(),
            Role::Portal => {
                let mut h = vec!["localhost".to_string(), "127.0.0.1".to_string()];
                h.extend(d.portal_hosts.iter().cloned());
                h
            }
            _ => vec![],
        };
        let pem = pki::issue(&ca, &role.common_name(), &hosts, d.days)?;
        pki::write(out, &stem, &pem)?;
        w.issued.push(stem);
    }
    let mut write_json = |name: String, v: Value| -> Result<(), DeployError> {
        let path = out.join(name);
        let text = serde_json::to_string_pretty(&v).expect("a JSON value serialises");
        std::fs::write(&path, text + "\n").map_err(|source| DeployError::Io {
            path: path.clone(),
            source,
        })?;
        w.configs.push(path);
        Ok(())
    };
    write_json("router.json5".into(), router_config(d, &files))?;
    for role in roles.iter().filter(|r| r.on_zenoh()) {
        write_json(
            format!("{}.json5", role.file_stem()),
            client_config(d, role, &files),
        )?;
    }
    Ok(w)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn deployment() -> Deployment {
        Deployment {
            router_hosts: vec!["10.0.0.1".into()],
            port: 7447,
            listen: None,
            robots: vec!["r1".into()],
            portal_hosts: vec![],
            days: 30,
            install_dir: None,
        }
    }

    #[test]
    fn every_config_passes_the_network_rule_and_zenoh_reads_it() {
        let dir = std::env::temp_dir().join(format!("tether-deploy-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let w = write_deployment(&deployment(), &dir).unwrap();
        assert!(!w.reused_ca);
        assert_eq!(w.configs.len(), 5, "{:?}", w.configs);
        for path in &w.configs {
            let c = zenoh::Config::from_file(path).unwrap();
            assert_eq!(
                node::security::check(&c, false).unwrap(),
                Vec::<String>::new(),
                "{}",
                path.display()
            );
        }
        // Private keys are the owner's only.
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(dir.join("worker.key"))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o600);
        // Again with a second robot: the CA and the first certificates stay.
        let before = std::fs::read_to_string(dir.join("server.pem")).unwrap();
        let mut d = deployment();
        d.robots.push("r2".into());
        let w = write_deployment(&d, &dir).unwrap();
        assert!(w.reused_ca);
        assert_eq!(w.issued, ["robot-r2", "agent-r2"]);
        assert_eq!(
            std::fs::read_to_string(dir.join("server.pem")).unwrap(),
            before
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn bad_deployments_are_refused() {
        let mut d = deployment();
        d.router_hosts.clear();
        assert!(write_deployment(&d, Path::new("/nonexistent")).is_err());
        let mut d = deployment();
        d.robots = vec!["r 1".into()];
        let err = write_deployment(&d, Path::new("/nonexistent")).unwrap_err();
        assert!(err.to_string().contains("robot id"), "{err}");
        let mut d = deployment();
        d.listen = Some("tcp/0.0.0.0:7447".into());
        let err = write_deployment(&d, Path::new("/nonexistent")).unwrap_err();
        assert!(err.to_string().contains("listens on tls/"), "{err}");
        let mut d = deployment();
        d.listen = Some("quic/0.0.0.0:7447".into());
        let err = write_deployment(&d, Path::new("/nonexistent")).unwrap_err();
        assert!(err.to_string().contains("QUIC"), "{err}");
    }

    #[test]
    fn clients_connect_with_the_link_the_router_listens_on() {
        let d = Deployment {
            router_hosts: vec!["127.0.0.1".into()],
            port: 7460,
            listen: Some("quic/127.0.0.1:7460".into()),
            ..deployment()
        };
        d.validate().unwrap();
        let files = Path::new("/etc/tether");
        assert_eq!(
            router_config(&d, files)["listen"]["endpoints"][0],
            "quic/127.0.0.1:7460"
        );
        let c = client_config(&d, &Role::Worker, files);
        assert_eq!(c["connect"]["endpoints"][0], "quic/127.0.0.1:7460");
        assert_eq!(
            client_config(&deployment(), &Role::Worker, files)["connect"]["endpoints"][0],
            "tls/10.0.0.1:7447"
        );
    }

    /// deploy/example/ is this command's output (README's example):
    /// `tether certs --out DIR --router-host 10.0.0.1 --robot r1 --robot r2
    /// --install-dir /etc/tether`, configurations only.
    #[test]
    fn the_committed_example_is_what_the_command_writes() {
        let dir = std::env::temp_dir().join(format!("tether-example-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let d = Deployment {
            robots: vec!["r1".into(), "r2".into()],
            install_dir: Some("/etc/tether".into()),
            ..deployment()
        };
        let w = write_deployment(&d, &dir).unwrap();
        let example = Path::new(env!("CARGO_MANIFEST_DIR")).join("example");
        for path in &w.configs {
            let name = path.file_name().unwrap();
            let committed = std::fs::read_to_string(example.join(name))
                .unwrap_or_else(|e| panic!("deploy/example/{}: {e}", name.to_string_lossy()));
            assert_eq!(
                std::fs::read_to_string(path).unwrap(),
                committed,
                "deploy/example/{} is stale: regenerate it",
                name.to_string_lossy()
            );
        }
        assert_eq!(
            std::fs::read_dir(&example).unwrap().count(),
            w.configs.len()
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
