//! The portal's own HTTPS and its network rule, on the real `server portal`
//! binary: with `--tls-cert/--tls-key` it serves HTTPS (a client trusting
//! the certificate's CA gets the pages, with HSTS and a Secure cookie; a
//! client trusting another CA does not complete the handshake; plain HTTP
//! gets no page); without TLS it refuses an address off loopback unless
//! `--insecure-http` is given; an unreadable certificate fails the start.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::Command;
use std::sync::Arc;
use std::time::Duration;
use system_tests::{Proc, free_port, temp_dir, wait_for};

/// A CA and a portal certificate for 127.0.0.1 and localhost, written to `dir`.
fn certificates(dir: &std::path::Path) -> deploy::pki::Pem {
    let ca = deploy::pki::new_ca("tether test CA", 2).unwrap();
    let hosts = ["127.0.0.1".to_string(), "localhost".to_string()];
    let portal = deploy::pki::issue(&ca, "tether-portal", &hosts, 2).unwrap();
    deploy::pki::write(dir, "portal", &portal).unwrap();
    ca
}

fn tls_client(ca_pem: &str) -> rustls::ClientConfig {
    use rustls::pki_types::CertificateDer;
    use rustls::pki_types::pem::PemObject;
    let mut roots = rustls::RootCertStore::empty();
    for c in CertificateDer::pem_slice_iter(ca_pem.as_bytes()) {
        roots.add(c.unwrap()).unwrap();
    }
    // ring, as the portal's (see web::tls).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth()
}

/// GET `path` over TLS; the whole response as text, or the TLS error.
fn https_get(port: u16, config: rustls::ClientConfig, path: &str) -> Result<String, String> {
    let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
    let mut conn = rustls::ClientConnection::new(Arc::new(config), name).unwrap();
    let mut sock = TcpStream::connect(("127.0.0.1", port)).map_err(|e| e.to_string())?;
    sock.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    let mut tls = rustls::Stream::new(&mut conn, &mut sock);
    let req = format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n");
    tls.write_all(req.as_bytes()).map_err(|e| e.to_string())?;
    let mut out = Vec::new();
    match tls.read_to_end(&mut out) {
        Ok(_) => {}
        // A peer closing without close_notify after a complete response.
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof && !out.is_empty() => {}
        Err(e) => return Err(e.to_string()),
    }
    Ok(String::from_utf8_lossy(&out).into_owned())
}

fn portal(dir: &std::path::Path, listen: &str) -> Command {
    system_tests::portal_command_on(dir, listen, "correct horse battery")
}

#[test]
fn the_portal_serves_https_with_its_certificate() {
    let dir = temp_dir("portal-tls");
    let ca = certificates(&dir);
    let port = free_port();
    let mut cmd = portal(&dir, &format!("127.0.0.1:{port}"));
    cmd.arg("--tls-cert")
        .arg(dir.join("portal.pem"))
        .arg("--tls-key")
        .arg(dir.join("portal.key"));
    let _portal = Proc::spawn("portal", &mut cmd, &dir);
    let page = wait_for("the HTTPS portal", Duration::from_secs(30), || {
        https_get(port, tls_client(&ca.certificate), "/admin/login").ok()
    });
    assert!(page.starts_with("HTTP/1.1 200"), "{page}");
    let lower = page.to_ascii_lowercase();
    assert!(
        lower.contains("strict-transport-security: max-age=31536000"),
        "{page}"
    );
    let cookie = lower
        .lines()
        .find(|l| l.starts_with("set-cookie: tether_login_csrf="))
        .unwrap_or_else(|| panic!("a login cookie: {page}"));
    assert!(
        cookie.contains("secure") && cookie.contains("httponly"),
        "{cookie}"
    );
    assert!(page.contains("csrf"), "the login form");

    // A client that trusts another CA: no handshake, no page.
    let other = deploy::pki::new_ca("another CA", 2).unwrap();
    let err = https_get(port, tls_client(&other.certificate), "/admin/login").unwrap_err();
    assert!(err.to_lowercase().contains("certificate"), "{err}");
    // Plain HTTP to the HTTPS port gets no page.
    let plain = system_tests::http_get(port, "/admin/login");
    assert!(
        plain.as_ref().is_none_or(|(status, _)| *status != 200),
        "{plain:?}"
    );
}

#[test]
fn plain_http_off_loopback_is_refused_unless_waived() {
    let dir = temp_dir("portal-plain");
    let out = portal(&dir, "0.0.0.0:0").output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("--tls-cert") && err.contains("--insecure-http"),
        "{err}"
    );

    let port = free_port();
    let mut cmd = portal(&dir, &format!("0.0.0.0:{port}"));
    cmd.arg("--insecure-http");
    let _portal = Proc::spawn("portal-insecure", &mut cmd, &dir);
    system_tests::wait_for_portal(port);

    // A certificate that is not there: a clear error at start.
    let mut cmd = portal(&dir, "127.0.0.1:0");
    cmd.args([
        "--tls-cert",
        "/nonexistent/cert.pem",
        "--tls-key",
        "/nonexistent/key.pem",
    ]);
    let out = cmd.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("--tls-cert") && err.contains("/nonexistent/cert.pem"),
        "{err}"
    );
}
