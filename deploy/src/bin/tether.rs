//! `tether certs`: a deployment's CA, certificates and zenoh configurations.
//! `tether router`: the zenoh router (the zenoh crate in router mode) from one.

use anyhow::{Context, Result, anyhow};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "tether", about = "Tether's deployment tools")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Create a deployment's CA, a certificate per role and every zenoh
    /// configuration (the router's with its access control). Run again with
    /// more --robot to add robots: the CA and existing certificates are kept.
    Certs {
        /// Output directory (keep ca.key off the hosts).
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        deployment: deploy::Deployment,
    },
    /// Run the zenoh router of a deployment until SIGINT or SIGTERM. Refuses a
    /// configuration that is not a router with access control on, unless
    /// --insecure-network.
    Router {
        /// The router's zenoh configuration (router.json5 from `tether certs`).
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        insecure_network: bool,
    },
}

fn main() -> Result<()> {
    node::init_logging();
    match Cli::parse().command {
        Command::Certs { out, deployment } => {
            let w = deploy::write_deployment(&deployment, &out)?;
            if w.reused_ca {
                println!("reused the CA in {}", out.display());
            }
            for stem in &w.issued {
                println!("issued {stem}.pem, {stem}.key");
            }
            for c in &w.configs {
                println!("wrote {}", c.display());
            }
            Ok(())
        }
        Command::Router {
            config,
            insecure_network,
        } => router(config, insecure_network),
    }
}

fn router(config: PathBuf, insecure_network: bool) -> Result<()> {
    let endpoints = node::Endpoints {
        config_file: Some(config.clone()),
        insecure_network,
        ..Default::default()
    };
    let c = node::zenoh_config(&endpoints)?;
    let read = |key: &str| -> Result<serde_json::Value> {
        let json = c.get_json(key).map_err(|e| anyhow!("{key}: {e}"))?;
        Ok(serde_json::from_str(&json)?)
    };
    if read("mode")? != "router" {
        return Err(anyhow!("{}: mode must be \"router\"", config.display()));
    }
    if read("access_control/enabled")? != true {
        if insecure_network {
            tracing::warn!("--insecure-network: the router runs without access control");
        } else {
            return Err(anyhow!(
                "{}: access_control is not enabled: any client could answer act queries or \
                 command robots (use `tether certs`, or pass --insecure-network)",
                config.display()
            ));
        }
    }
    let listen = read("listen/endpoints")?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let session = zenoh::open(c)
            .await
            .map_err(|e| anyhow!("opening the router: {e}"))?;
        tracing::info!("router {} listening on {listen}", session.zid());
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .context("installing the SIGTERM handler")?;
        tokio::select! {
            _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT: stopping"),
            _ = term.recv() => tracing::info!("SIGTERM: stopping"),
        }
        session
            .close()
            .await
            .map_err(|e| anyhow!("closing the router: {e}"))?;
        Ok(())
    })
}
