//! The deployment's certificate authority and one certificate per role
//! (rcgen, ECDSA P-256). Every certificate is valid for both TLS client and
//! server authentication: zenoh uses one key pair per process for mutual TLS.

use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use std::path::Path;
use time::{Duration, OffsetDateTime};

#[derive(Debug, thiserror::Error)]
pub enum PkiError {
    #[error("creating a certificate for {what}: {source}")]
    Rcgen {
        what: String,
        #[source]
        source: rcgen::Error,
    },
    #[error("{}: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
}

fn rc(what: &str) -> impl FnOnce(rcgen::Error) -> PkiError + '_ {
    move |source| PkiError::Rcgen {
        what: what.to_string(),
        source,
    }
}

/// A certificate and its private key, PEM.
#[derive(Debug, Clone)]
pub struct Pem {
    pub certificate: String,
    pub private_key: String,
}

fn validity(p: &mut CertificateParams, days: u32) {
    let now = OffsetDateTime::now_utc();
    // An hour back, for hosts whose clocks are a little behind the CA's.
    p.not_before = now - Duration::hours(1);
    p.not_after = now + Duration::days(i64::from(days));
}

/// A new self-signed CA.
pub fn new_ca(name: &str, days: u32) -> Result<Pem, PkiError> {
    let mut p = CertificateParams::default();
    p.distinguished_name.push(DnType::CommonName, name);
    p.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    p.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    validity(&mut p, days);
    let key = KeyPair::generate().map_err(rc(name))?;
    let cert = p.self_signed(&key).map_err(rc(name))?;
    Ok(Pem {
        certificate: cert.pem(),
        private_key: key.serialize_pem(),
    })
}

/// A certificate for `common_name`, valid for `hosts` (IP addresses or DNS
/// names, as clients name the host), signed by `ca`.
pub fn issue(ca: &Pem, common_name: &str, hosts: &[String], days: u32) -> Result<Pem, PkiError> {
    let ca_key = KeyPair::from_pem(&ca.private_key).map_err(rc("the CA's key"))?;
    let issuer = Issuer::from_ca_cert_pem(&ca.certificate, ca_key).map_err(rc("the CA"))?;
    let mut p = CertificateParams::new(hosts.to_vec()).map_err(rc(common_name))?;
    p.distinguished_name.push(DnType::CommonName, common_name);
    p.is_ca = IsCa::ExplicitNoCa;
    p.key_usages = vec![
        KeyUsagePurpose::DigitalSignature,
        KeyUsagePurpose::KeyEncipherment,
    ];
    p.extended_key_usages = vec![
        ExtendedKeyUsagePurpose::ServerAuth,
        ExtendedKeyUsagePurpose::ClientAuth,
    ];
    p.use_authority_key_identifier_extension = true;
    validity(&mut p, days);
    let key = KeyPair::generate().map_err(rc(common_name))?;
    let cert = p.signed_by(&key, &issuer).map_err(rc(common_name))?;
    Ok(Pem {
        certificate: cert.pem(),
        private_key: key.serialize_pem(),
    })
}

/// Writes `pem` as `{stem}.pem` and `{stem}.key` in `dir`, the key readable by
/// its owner only.
pub fn write(dir: &Path, stem: &str, pem: &Pem) -> Result<(), PkiError> {
    let io = |path: std::path::PathBuf| move |source| PkiError::Io { path, source };
    let cert = dir.join(format!("{stem}.pem"));
    std::fs::write(&cert, &pem.certificate).map_err(io(cert.clone()))?;
    let key = dir.join(format!("{stem}.key"));
    write_private(&key, pem.private_key.as_bytes()).map_err(io(key.clone()))
}

fn write_private(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)?;
    f.write_all(bytes)?;
    f.sync_all()
}

/// Reads `{stem}.pem` and `{stem}.key` from `dir`, if both are there.
pub fn read(dir: &Path, stem: &str) -> Result<Option<Pem>, PkiError> {
    let (cert, key) = (
        dir.join(format!("{stem}.pem")),
        dir.join(format!("{stem}.key")),
    );
    if !cert.exists() || !key.exists() {
        return Ok(None);
    }
    let read = |p: &Path| {
        std::fs::read_to_string(p).map_err(|source| PkiError::Io {
            path: p.to_path_buf(),
            source,
        })
    };
    Ok(Some(Pem {
        certificate: read(&cert)?,
        private_key: read(&key)?,
    }))
}
