//! `vla-mesh zenohd`: a Zenoh router process, our stand-in for Eclipse zenohd.
//!
//! DESIGN.md §3: "machines that host workers run Zenoh routers (zenohd) when the mesh spans
//! machines". The real `zenohd` is a separate crates.io binary whose build (plugins, REST,
//! storage manager) takes far longer than CI allows, so this subcommand runs the same zenoh
//! crate the rest of the mesh links, in router mode, and nothing else: no plugins, no REST, no
//! storage. It is the router of the multi-host tests (`tests/multihost.rs`) and of any
//! deployment that wants a zenohd without building one. It also differs in one build setting:
//! zenoh's TCP links close without lingering (`.cargo/config.toml`), so the links of a machine
//! that dropped off the network do not hold the router's RX threads for 10 s.
//!
//! In: a zenohd-style JSON5 config (`--config`, read with [`zenoh::Config::from_file`], so every
//! key of zenoh's `DEFAULT_CONFIG.json5` applies: leases, keep-alives, connect retries, ...) and
//! optional `--listen`/`--connect` endpoints that replace the file's. Out: a router that serves
//! until SIGINT or SIGTERM, then closes its session (peers see their links end at once instead
//! of after a lease).
//!
//! What it forces, whatever the file says: mode `router` (that is what this process is) and
//! multicast scouting off (a mesh is built from explicit endpoints, DESIGN.md §3). Where neither
//! the file nor the flags name listen endpoints it listens on `tcp/127.0.0.1:7447`, not on
//! `tcp/[::]:7447` as Eclipse's zenohd would: defaults stay on loopback. Its shared-memory pool
//! is sized as every other process's ([`shared_memory`]), so what it forwards from another
//! machine to a process on its own goes through shared memory.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{anyhow, Context, Result};

use crate::mesh_args::DEFAULT_ROUTER_ENDPOINT;
use crate::shared_memory;

/// Arguments of `vla-mesh zenohd`.
#[derive(clap::Args)]
pub struct Args {
    /// A zenohd JSON5 configuration file (zenoh's DEFAULT_CONFIG.json5 keys); mode is forced to
    /// router and multicast scouting off.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Endpoint to listen on (repeatable), replacing the file's, e.g. tcp/10.0.0.1:7447.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Endpoint of another router to connect to (repeatable), replacing the file's.
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
}

impl Args {
    /// The zenoh configuration of the router these flags describe.
    pub fn zenoh_config(&self) -> Result<zenoh::Config> {
        let mut config = match &self.config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| anyhow!("{e}"))
                .with_context(|| format!("reading zenohd config {}", path.display()))?,
            None => zenoh::Config::default(),
        };
        if let Ok(mode) = config.get_json("mode") {
            if !matches!(mode.trim(), "null" | "\"router\"") {
                tracing::warn!(%mode, "zenohd always runs in router mode; ignoring the file's mode");
            }
        }
        set(&mut config, "mode", "\"router\"".into())?;
        set(&mut config, "scouting/multicast/enabled", "false".into())?;
        shared_memory::apply(&mut config)?;
        let listen = if !self.listen.is_empty() {
            Some(self.listen.clone())
        } else if listens_by_default(&config) {
            Some(vec![DEFAULT_ROUTER_ENDPOINT.to_owned()])
        } else {
            None
        };
        if let Some(listen) = listen {
            set(
                &mut config,
                "listen/endpoints",
                serde_json::to_string(&listen)?,
            )?;
        }
        if !self.connect.is_empty() {
            set(
                &mut config,
                "connect/endpoints",
                serde_json::to_string(&self.connect)?,
            )?;
        }
        Ok(config)
    }
}

fn set(config: &mut zenoh::Config, key: &str, value: String) -> Result<()> {
    config
        .insert_json5(key, &value)
        .map_err(|e| anyhow!("zenohd config {key} = {value}: {e}"))
}

/// Whether `config`'s listen endpoints are zenoh's built-in ones (the file named none), which
/// for a router mean every interface.
fn listens_by_default(config: &zenoh::Config) -> bool {
    let built_in = zenoh::Config::default().get_json("listen/endpoints").ok();
    let ours = config.get_json("listen/endpoints").ok();
    ours.is_none() || ours == built_in
}

/// The endpoints `config` listens on, for the start-up line.
fn listen_text(config: &zenoh::Config) -> String {
    config
        .get_json("listen/endpoints")
        .unwrap_or_else(|_| "[]".into())
}

/// Runs the router until SIGINT or SIGTERM.
pub fn run(args: Args) -> Result<ExitCode> {
    let config = args.zenoh_config()?;
    super::serve::runtime()?.block_on(async move {
        let endpoints = listen_text(&config);
        let session = zenoh::open(config)
            .await
            .map_err(|e| anyhow!("starting the zenoh router: {e}"))?;
        println!(
            "zenohd {} listening on {endpoints}",
            session.info().zid().await
        );
        super::serve::shutdown_signal().await;
        session
            .close()
            .await
            .map_err(|e| anyhow!("closing the zenoh router: {e}"))?;
        Ok(ExitCode::SUCCESS)
    })
}
