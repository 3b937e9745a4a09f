//! The network rule every Tether process checks before it opens zenoh:
//! anything another host could reach is encrypted and mutually
//! authenticated, or the process refuses to start.
//!
//! | link | allowed |
//! |---|---|
//! | plain (`tcp`, `udp`, `ws`, …) on a loopback address (`127.0.0.0/8`, `::1`, `localhost`) or a Unix socket | always |
//! | plain on any other address, a wildcard (`0.0.0.0`, `[::]`) or a host name | only with `--insecure-network` |
//! | `tls` | when mutual TLS is configured: a CA (`root_ca_certificate`), `enable_mtls`, and this side's certificate and key (`listen_*` to listen, `connect_*` to connect) |
//! | `quic` (only in a build with the `quic` feature) | on loopback, with mutual TLS configured as for `tls`; never off loopback, even with `--insecure-network`: Tether's secure link is `tls` (docs/BENCHMARKS.md, "Secure links under load") |
//! | any link, with UDP multicast scouting on | only with `--insecure-network` (scouting announces the process and connects to what answers) |
//!
//! The endpoints checked are the ones zenoh will use: a configuration file
//! that names none gets zenoh's defaults for its mode (a router listens on
//! `tcp/[::]:7447`, a peer on `tcp/[::]:0`), so such a file is refused too.

use std::net::IpAddr;

/// Why the network configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum NetworkPolicyError {
    #[error(
        "{side} endpoint {endpoint} is not on loopback and not TLS: other hosts could reach it \
         unencrypted and unauthenticated. Use a tls/ endpoint with certificates \
         (`tether certs`), or pass --insecure-network on a network you trust"
    )]
    PlainOffLoopback {
        side: &'static str,
        endpoint: String,
    },
    #[error(
        "{side} endpoint {endpoint} is TLS but mutual authentication is not configured: \
         missing {missing}"
    )]
    TlsIncomplete {
        side: &'static str,
        endpoint: String,
        missing: String,
    },
    #[error(
        "UDP multicast scouting is on (scouting/multicast/enabled): Tether uses explicit \
         endpoints; turn it off, or pass --insecure-network"
    )]
    MulticastScouting,
    #[error(
        "{side} endpoint {endpoint} is QUIC off loopback: Tether deploys on its TLS link \
         (tls/, measured against QUIC in docs/BENCHMARKS.md), and QUIC is built in only \
         to compare on loopback. Use tls/ with the same certificates"
    )]
    QuicOffLoopback {
        side: &'static str,
        endpoint: String,
    },
    #[error("reading {key} from the zenoh configuration: {message}")]
    Unreadable { key: String, message: String },
}

/// Which way an endpoint is used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    Listen,
    Connect,
}

impl Direction {
    fn name(self) -> &'static str {
        match self {
            Direction::Listen => "listen",
            Direction::Connect => "connect",
        }
    }
}

/// What [`check`] found acceptable only because of `--insecure-network`
/// (one line each, for the log).
pub type Waivers = Vec<String>;

/// Applies the rule of the module doc to `config`. With `insecure`, what
/// would be refused is returned as waivers instead.
pub fn check(config: &zenoh::Config, insecure: bool) -> Result<Waivers, NetworkPolicyError> {
    let mode = get(config, "mode")?.as_str().unwrap_or("peer").to_string();
    let mut waivers = Vec::new();
    let mut refuse = |e: NetworkPolicyError| -> Result<(), NetworkPolicyError> {
        if insecure {
            waivers.push(e.to_string());
            Ok(())
        } else {
            Err(e)
        }
    };
    let multicast = get(config, "scouting/multicast/enabled")?;
    // Unset means zenoh's default, which is on.
    if multicast.as_bool() != Some(false) {
        refuse(NetworkPolicyError::MulticastScouting)?;
    }
    let tls = Tls::read(config)?;
    for (dir, key) in [
        (Direction::Listen, "listen/endpoints"),
        (Direction::Connect, "connect/endpoints"),
    ] {
        for endpoint in endpoints(&get(config, key)?, &mode) {
            match check_endpoint(&endpoint, dir, &tls) {
                // Not a network the operator could trust: no waiver.
                Err(e @ NetworkPolicyError::QuicOffLoopback { .. }) => return Err(e),
                Err(e) => refuse(e)?,
                Ok(()) => {}
            }
        }
    }
    Ok(waivers)
}

fn get(config: &zenoh::Config, key: &str) -> Result<serde_json::Value, NetworkPolicyError> {
    let unreadable = |message: String| NetworkPolicyError::Unreadable {
        key: key.to_string(),
        message,
    };
    let json = config
        .get_json(key)
        .map_err(|e| unreadable(e.to_string()))?;
    serde_json::from_str(&json).map_err(|e| unreadable(e.to_string()))
}

/// A list of endpoints, or zenoh's mode-dependent `{router: [...], peer: [...]}`.
fn endpoints(v: &serde_json::Value, mode: &str) -> Vec<String> {
    let list = match v {
        serde_json::Value::Object(m) => m.get(mode).cloned().unwrap_or_default(),
        other => other.clone(),
    };
    list.as_array()
        .map(|a| {
            a.iter()
                .filter_map(|e| e.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default()
}

/// The TLS settings that make a link mutually authenticated.
#[derive(Debug, Default)]
struct Tls {
    root_ca: bool,
    mtls: bool,
    listen_cert: bool,
    listen_key: bool,
    connect_cert: bool,
    connect_key: bool,
}

impl Tls {
    fn read(config: &zenoh::Config) -> Result<Tls, NetworkPolicyError> {
        let set = |name: &str| -> Result<bool, NetworkPolicyError> {
            let file = get(config, &format!("transport/link/tls/{name}"))?;
            let inline = get(config, &format!("transport/link/tls/{name}_base64"))?;
            Ok(!file.is_null() || !inline.is_null())
        };
        Ok(Tls {
            root_ca: set("root_ca_certificate")?,
            mtls: get(config, "transport/link/tls/enable_mtls")?.as_bool() == Some(true),
            listen_cert: set("listen_certificate")?,
            listen_key: set("listen_private_key")?,
            connect_cert: set("connect_certificate")?,
            connect_key: set("connect_private_key")?,
        })
    }

    fn missing(&self, dir: Direction) -> Vec<&'static str> {
        let mut m = Vec::new();
        if !self.root_ca {
            m.push("transport/link/tls/root_ca_certificate");
        }
        // Both sides: a listener asks for the client's certificate, a client
        // sends one, only with it.
        if !self.mtls {
            m.push("transport/link/tls/enable_mtls = true");
        }
        match dir {
            Direction::Listen => {
                if !self.listen_cert {
                    m.push("transport/link/tls/listen_certificate");
                }
                if !self.listen_key {
                    m.push("transport/link/tls/listen_private_key");
                }
            }
            Direction::Connect => {
                if !self.connect_cert {
                    m.push("transport/link/tls/connect_certificate");
                }
                if !self.connect_key {
                    m.push("transport/link/tls/connect_private_key");
                }
            }
        }
        m
    }
}

fn check_endpoint(endpoint: &str, dir: Direction, tls: &Tls) -> Result<(), NetworkPolicyError> {
    // proto/address?metadata#config
    let (proto, rest) = endpoint.split_once('/').unwrap_or(("", endpoint));
    let address = rest.split(['?', '#']).next().unwrap_or_default();
    let mutual = || {
        let missing = tls.missing(dir);
        if missing.is_empty() {
            Ok(())
        } else {
            Err(NetworkPolicyError::TlsIncomplete {
                side: dir.name(),
                endpoint: endpoint.to_string(),
                missing: missing.join(", "),
            })
        }
    };
    match proto {
        "tls" => mutual(),
        "quic" if is_loopback(address) => mutual(),
        "quic" => Err(NetworkPolicyError::QuicOffLoopback {
            side: dir.name(),
            endpoint: endpoint.to_string(),
        }),
        "unixsock-stream" | "unixpipe" => Ok(()),
        _ if is_loopback(address) => Ok(()),
        _ => Err(NetworkPolicyError::PlainOffLoopback {
            side: dir.name(),
            endpoint: endpoint.to_string(),
        }),
    }
}

/// `host:port`, `[v6]:port`: is the host a loopback address?
pub fn is_loopback(address: &str) -> bool {
    let host = match address.rsplit_once(':') {
        Some((h, port)) if port.chars().all(|c| c.is_ascii_digit()) => h,
        _ => address,
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.eq_ignore_ascii_case("localhost") {
        return true;
    }
    host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(json5: &str) -> zenoh::Config {
        zenoh::Config::from_json5(json5).unwrap()
    }

    #[test]
    fn loopback_addresses_are_told_apart_from_the_rest() {
        for a in [
            "127.0.0.1:7447",
            "127.3.0.9:1",
            "[::1]:7447",
            "localhost:7447",
        ] {
            assert!(is_loopback(a), "{a}");
        }
        for a in [
            "0.0.0.0:7447",
            "[::]:7447",
            "10.0.0.1:7447",
            "robot.local:7447",
            "[fe80::1]:7447",
        ] {
            assert!(!is_loopback(a), "{a}");
        }
    }

    #[test]
    fn plain_tcp_off_loopback_is_refused_unless_waived() {
        let c = config(
            r#"{ mode: "peer", scouting: { multicast: { enabled: false } },
                 listen: { endpoints: ["tcp/0.0.0.0:7447"] } }"#,
        );
        let err = check(&c, false).unwrap_err();
        assert!(
            matches!(err, NetworkPolicyError::PlainOffLoopback { .. }),
            "{err}"
        );
        assert!(err.to_string().contains("tcp/0.0.0.0:7447"), "{err}");
        let waived = check(&c, true).unwrap();
        assert_eq!(waived.len(), 1, "{waived:?}");
        let c = config(
            r#"{ mode: "client", scouting: { multicast: { enabled: false } },
                 connect: { endpoints: ["tcp/192.168.1.5:7447"] } }"#,
        );
        assert!(check(&c, false).is_err());
    }

    #[test]
    fn loopback_is_allowed() {
        let c = config(
            r#"{ mode: "peer", scouting: { multicast: { enabled: false } },
                 listen: { endpoints: ["tcp/127.0.0.1:7447"] },
                 connect: { endpoints: ["tcp/[::1]:7448"] } }"#,
        );
        assert_eq!(check(&c, false).unwrap(), Waivers::new());
    }

    #[test]
    fn a_file_without_endpoints_gets_zenohs_wildcard_defaults_and_is_refused() {
        let c = config(r#"{ mode: "router", scouting: { multicast: { enabled: false } } }"#);
        let err = check(&c, false).unwrap_err().to_string();
        assert!(err.contains("tcp/[::]:7447"), "{err}");
    }

    #[test]
    fn multicast_scouting_is_refused_unless_off() {
        let c = config(r#"{ mode: "peer", listen: { endpoints: [] } }"#);
        let err = check(&c, false).unwrap_err();
        assert!(
            matches!(err, NetworkPolicyError::MulticastScouting),
            "{err}"
        );
    }

    #[test]
    fn tls_needs_a_ca_and_both_sides_certificates() {
        let c = config(
            r#"{ mode: "router", scouting: { multicast: { enabled: false } },
                 listen: { endpoints: ["tls/10.0.0.1:7447"] },
                 transport: { link: { tls: { listen_certificate: "r.pem", listen_private_key: "r.key" } } } }"#,
        );
        let err = check(&c, false).unwrap_err().to_string();
        assert!(
            err.contains("root_ca_certificate") && err.contains("enable_mtls"),
            "{err}"
        );
        let c = config(
            r#"{ mode: "router", scouting: { multicast: { enabled: false } },
                 listen: { endpoints: ["tls/10.0.0.1:7447"] },
                 transport: { link: { tls: { root_ca_certificate: "ca.pem", enable_mtls: true,
                   listen_certificate: "r.pem", listen_private_key: "r.key" } } } }"#,
        );
        assert_eq!(check(&c, false).unwrap(), Waivers::new());
        let c = config(
            r#"{ mode: "client", scouting: { multicast: { enabled: false } },
                 connect: { endpoints: ["tls/10.0.0.1:7447"] },
                 transport: { link: { tls: { root_ca_certificate: "ca.pem" } } } }"#,
        );
        let err = check(&c, false).unwrap_err().to_string();
        assert!(err.contains("connect_certificate"), "{err}");
    }

    #[test]
    fn quic_is_refused_off_loopback_even_when_waived_and_needs_mtls_on_it() {
        let mtls = r#"transport: { link: { tls: { root_ca_certificate: "ca.pem", enable_mtls: true,
                   connect_certificate: "c.pem", connect_private_key: "c.key" } } }"#;
        let c = config(&format!(
            r#"{{ mode: "client", scouting: {{ multicast: {{ enabled: false }} }},
                 connect: {{ endpoints: ["quic/10.0.0.1:7447"] }}, {mtls} }}"#
        ));
        for insecure in [false, true] {
            let err = check(&c, insecure).unwrap_err();
            assert!(
                matches!(err, NetworkPolicyError::QuicOffLoopback { .. }),
                "{err}"
            );
            assert!(err.to_string().contains("Use tls/"), "{err}");
        }
        let c = config(&format!(
            r#"{{ mode: "client", scouting: {{ multicast: {{ enabled: false }} }},
                 connect: {{ endpoints: ["quic/127.0.0.1:7447"] }}, {mtls} }}"#
        ));
        assert_eq!(check(&c, false).unwrap(), Waivers::new());
        let c = config(
            r#"{ mode: "client", scouting: { multicast: { enabled: false } },
                 connect: { endpoints: ["quic/127.0.0.1:7447"] } }"#,
        );
        let err = check(&c, false).unwrap_err().to_string();
        assert!(err.contains("connect_certificate"), "{err}");
    }
}
