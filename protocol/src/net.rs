//! The zenoh configuration every Tether process starts from (feature `zenoh`).
//! Building a config is not I/O: opening the session stays with the caller.

use std::path::PathBuf;

/// Where a process finds its peers.
#[derive(Debug, Clone, Default)]
pub struct Endpoints {
    /// A zenoh JSON5 configuration file (real deployments); overrides the rest.
    pub config_file: Option<PathBuf>,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
}

/// The file if given (or `ZENOH_CONFIG`), else a peer listening on `listen` and
/// connecting to `connect`, with multicast and gossip scouting off (Tether runs
/// on explicit endpoints) and connections retried every 250 ms–1 s, so a process
/// that starts before its peer, or outlives its restart, finds it again quickly.
pub fn zenoh_config(e: &Endpoints) -> Result<zenoh::Config, String> {
    let env_file = std::env::var_os("ZENOH_CONFIG").map(PathBuf::from);
    if let Some(f) = e.config_file.clone().or(env_file) {
        return zenoh::Config::from_file(&f).map_err(|err| format!("{}: {err}", f.display()));
    }
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|err| format!("zenoh config {k} = {v}: {err}"))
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
    set(&mut c, "connect/timeout_ms", "1000".into())?;
    set(
        &mut c,
        "connect/retry",
        "{ period_init_ms: 250, period_max_ms: 1000, period_increase_factor: 2 }".into(),
    )?;
    Ok(c)
}

/// One query with a deadline: the payload of the first reply. Errors say what
/// happened (a transport error, an error reply, silence, nobody answering).
pub fn query(
    session: &zenoh::Session,
    key: &str,
    payload: Vec<u8>,
    deadline: std::time::Duration,
) -> Result<Vec<u8>, String> {
    use zenoh::Wait;
    let replies = session
        .get(key)
        .payload(payload)
        .timeout(deadline)
        .wait()
        .map_err(|e| format!("get {key}: {e}"))?;
    match replies.recv_timeout(deadline) {
        Ok(Some(r)) => match r.result() {
            Ok(s) => Ok(s.payload().to_bytes().to_vec()),
            Err(e) => Err(format!(
                "error reply: {}",
                e.payload().try_to_string().unwrap_or_default()
            )),
        },
        Ok(None) => Err(format!("no reply within {} ms", deadline.as_millis())),
        Err(_) => Err("no reply (nobody answers the key)".into()),
    }
}
