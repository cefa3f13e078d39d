//! Zenoh session flags shared by every networked subcommand, and the session they open.
//!
//! Defaults keep a mesh on one machine and off the network: every process listens on
//! `tcp/127.0.0.1:0` unless told otherwise, the router listens on `tcp/127.0.0.1:7447`, and
//! processes with nothing to connect to connect there. Multicast scouting is always off, also
//! when a config file turns it on: a mesh is built from explicit endpoints (workers' hosts run
//! zenohd routers; robots connect as clients). Large messages to processes on the same machine
//! go through zenoh's shared memory where [`shared_memory`] finds that safe, which also sizes
//! its pool.
//!
//! [`MetricsArgs`] is the `--metrics-listen` flag of the same processes: off unless given, and
//! a bare port binds 127.0.0.1 only.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;

use anyhow::{anyhow, Context, Result};
use vla_telemetry::{Exporter, MetricsServer};

use crate::shared_memory;

/// Where the router listens when nothing else is said, and where others connect by default.
pub const DEFAULT_ROUTER_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// Zenoh connection flags.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct MeshArgs {
    /// Fleet name: the first segment of every key expression, so fleets can share a network.
    #[arg(long, default_value = "default")]
    pub fleet: String,
    /// Zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.5:7447.
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh endpoint to listen on (repeatable), e.g. tcp/127.0.0.1:7448.
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Zenoh mode: peer, client or router. Default: the --zenoh-config file's mode when it
    /// states one, else peer (client for robots).
    #[arg(long)]
    pub mode: Option<String>,
    /// A zenoh JSON5 configuration file; the flags given override it.
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
}

/// What a process does when its flags name no endpoints.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// Listen on the well-known router endpoint; connect nowhere.
    Hub,
    /// Listen on an ephemeral loopback port; connect to the well-known router endpoint.
    Member,
    /// Connect to the well-known router endpoint as a client.
    Client,
}

impl MeshArgs {
    /// The zenoh configuration these flags describe for a process of `role`.
    pub fn zenoh_config(&self, role: Role) -> Result<zenoh::Config> {
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| anyhow!("{e}"))
                .with_context(|| format!("reading zenoh config {}", path.display()))?,
            None => zenoh::Config::default(),
        };
        let set = |config: &mut zenoh::Config, key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| anyhow!("zenoh config {key} = {value}: {e}"))
        };
        let file_mode = || {
            self.zenoh_config.as_ref()?;
            serde_json::from_str::<String>(&config.get_json("mode").ok()?).ok()
        };
        let mode = self.mode.clone().or_else(file_mode).unwrap_or_else(|| {
            if role == Role::Client {
                "client"
            } else {
                "peer"
            }
            .to_owned()
        });
        let mode = mode.as_str();
        if !["peer", "client", "router"].contains(&mode) {
            return Err(anyhow!(
                "--mode must be peer, client or router, got `{mode}`"
            ));
        }
        set(&mut config, "mode", format!("{mode:?}"))?;
        set(&mut config, "scouting/multicast/enabled", "false".into())?;
        shared_memory::apply(&mut config)?;
        let listen = self.listen_endpoints(role)?;
        let connect = match (self.connect.is_empty(), role) {
            (false, _) => self.connect.clone(),
            (true, Role::Hub) => vec![],
            (true, _) => vec![DEFAULT_ROUTER_ENDPOINT.to_owned()],
        };
        if mode != "client" && (self.zenoh_config.is_none() || !self.listen.is_empty()) {
            set(
                &mut config,
                "listen/endpoints",
                serde_json::to_string(&listen)?,
            )?;
        }
        if self.zenoh_config.is_none() || !self.connect.is_empty() {
            set(
                &mut config,
                "connect/endpoints",
                serde_json::to_string(&connect)?,
            )?;
        }
        Ok(config)
    }

    /// The endpoints a process of `role` listens on, with any `tcp/HOST:0` made concrete by
    /// picking a free port, so the process can tell others where to connect.
    pub fn listen_endpoints(&self, role: Role) -> Result<Vec<String>> {
        let listen = match (self.listen.is_empty(), role) {
            (false, _) => self.listen.clone(),
            (true, Role::Hub) => vec![DEFAULT_ROUTER_ENDPOINT.to_owned()],
            (true, Role::Member) => vec!["tcp/127.0.0.1:0".to_owned()],
            (true, Role::Client) => vec![],
        };
        listen.into_iter().map(|e| concrete(&e)).collect()
    }

    /// These flags with the listen endpoints fixed to `listen`.
    pub fn listening_on(&self, listen: Vec<String>) -> MeshArgs {
        MeshArgs {
            listen,
            ..self.clone()
        }
    }

    /// Opens a session for a process of `role`.
    pub async fn open(&self, role: Role) -> Result<zenoh::Session> {
        let config = self.zenoh_config(role)?;
        zenoh::open(config)
            .await
            .map_err(|e| anyhow!("opening the zenoh session: {e}"))
    }
}

/// `tcp/HOST:0` → `tcp/HOST:PORT` with a port that was free a moment ago; other endpoints as
/// they are.
fn concrete(endpoint: &str) -> Result<String> {
    let Some(address) = endpoint.strip_prefix("tcp/") else {
        return Ok(endpoint.to_owned());
    };
    let Some(host) = address.strip_suffix(":0") else {
        return Ok(endpoint.to_owned());
    };
    let probe = std::net::TcpListener::bind((host.trim_matches(['[', ']']), 0))
        .with_context(|| format!("finding a free port on {host}"))?;
    let port = probe.local_addr()?.port();
    Ok(format!("tcp/{host}:{port}"))
}

/// The metrics listener flag shared by every long-running subcommand.
#[derive(clap::Args, Clone, Debug, Default)]
pub struct MetricsArgs {
    /// Serve Prometheus metrics (/metrics), /healthz and /readyz over HTTP on HOST:PORT, e.g.
    /// 127.0.0.1:9464; port 0 picks a free port, a bare PORT means 127.0.0.1:PORT. Off when not
    /// given.
    #[arg(long, value_name = "HOST:PORT", value_parser = parse_listen)]
    pub metrics_listen: Option<SocketAddr>,
}

impl MetricsArgs {
    /// Serves `exporter` when a listener was asked for, printing its URL; `None` otherwise.
    pub async fn serve(&self, exporter: Exporter) -> Result<Option<MetricsServer>> {
        let Some(addr) = self.metrics_listen else {
            return Ok(None);
        };
        let server = exporter
            .serve(addr)
            .await
            .with_context(|| format!("--metrics-listen {addr}"))?;
        println!("metrics listening on {}", server.url());
        Ok(Some(server))
    }
}

/// `HOST:PORT` (a name is resolved, its first address used) or a bare `PORT` on 127.0.0.1.
pub fn parse_listen(text: &str) -> Result<SocketAddr, String> {
    if let Ok(port) = text.parse::<u16>() {
        return Ok(SocketAddr::from(([127, 0, 0, 1], port)));
    }
    text.to_socket_addrs()
        .map_err(|e| format!("`{text}` is not HOST:PORT: {e}"))?
        .next()
        .ok_or_else(|| format!("`{text}` resolves to no address"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mode_of(config: &zenoh::Config) -> String {
        serde_json::from_str(&config.get_json("mode").expect("mode is set")).expect("a string")
    }

    /// Writes `json5` to a file of its own under the temp folder.
    fn config_file(name: &str, json5: &str) -> PathBuf {
        let path =
            std::env::temp_dir().join(format!("vla-mesh-{}-{name}.json5", std::process::id()));
        std::fs::write(&path, json5).expect("write the config file");
        path
    }

    #[test]
    fn without_flag_or_file_processes_are_peers_and_robots_clients() {
        let args = MeshArgs::default();
        assert_eq!(mode_of(&args.zenoh_config(Role::Member).unwrap()), "peer");
        assert_eq!(mode_of(&args.zenoh_config(Role::Hub).unwrap()), "peer");
        assert_eq!(mode_of(&args.zenoh_config(Role::Client).unwrap()), "client");
    }

    #[test]
    fn a_config_files_mode_stands_unless_the_flag_is_given() {
        let path = config_file(
            "client-mode",
            r#"{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7447"] } }"#,
        );
        let from_file = MeshArgs {
            zenoh_config: Some(path.clone()),
            ..MeshArgs::default()
        };
        assert_eq!(
            mode_of(&from_file.zenoh_config(Role::Member).unwrap()),
            "client"
        );
        let overridden = MeshArgs {
            mode: Some("peer".into()),
            ..from_file
        };
        assert_eq!(
            mode_of(&overridden.zenoh_config(Role::Member).unwrap()),
            "peer"
        );
        // A file that states no mode leaves the role's default.
        let silent = config_file("no-mode", "{ scouting: { multicast: { enabled: false } } }");
        let robot = MeshArgs {
            zenoh_config: Some(silent.clone()),
            ..MeshArgs::default()
        };
        assert_eq!(
            mode_of(&robot.zenoh_config(Role::Client).unwrap()),
            "client"
        );
        assert_eq!(mode_of(&robot.zenoh_config(Role::Member).unwrap()), "peer");
        std::fs::remove_file(silent).expect("remove the config file");
        // Multicast scouting is forced off whatever the file says.
        let config = overridden.zenoh_config(Role::Member).unwrap();
        assert_eq!(
            config.get_json("scouting/multicast/enabled").unwrap(),
            "false"
        );
        std::fs::remove_file(path).expect("remove the config file");
    }

    #[test]
    fn an_unknown_mode_is_an_error_naming_it() {
        let args = MeshArgs {
            mode: Some("gossip".into()),
            ..MeshArgs::default()
        };
        let err = args.zenoh_config(Role::Member).unwrap_err().to_string();
        assert!(err.contains("`gossip`"), "{err}");
    }
}
