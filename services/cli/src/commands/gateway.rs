//! `vla-mesh gateway`: serve a published Foundry-VLA policy to robots, next to a router.
//!
//! The gateway loads the policy side of a published folder (config.yaml, config_model.yaml,
//! config_normalizer.yaml, config_processor.yaml, preprocessing_config.yaml, stats.json,
//! vlm_config_model.yaml, checkpoints/) plus a processor folder (tokenizer.json, the chat
//! template, preprocessor_config.json, processor_config.json), checks them against each other,
//! and answers act requests on `vla/<fleet>/act/<model>` by sending model requests to the
//! router serving the same model id. It never opens the weights: the stage workers started on
//! the same folder convert its checkpoint on first use. With
//! `--openpi-listen` and `--openpi-keymap` the same policy is also served to openpi clients
//! over WebSocket (`vla_gateway::openpi`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use vla_gateway::{FrontConfig, OpenpiBackend, OpenpiConfig, PolicyFront, ServeConfig};
use vla_policy::PolicyOptions;

use crate::commands::serve::{runtime, shutdown_signal};
use crate::mesh_args::{MeshArgs, Role};

/// Arguments of `vla-mesh gateway`.
#[derive(clap::Args)]
pub struct Args {
    /// The published policy folder (vla_foundry's HF layout).
    #[arg(long)]
    policy: PathBuf,
    /// The processor folder: tokenizer.json, chat_template.json (or .jinja, or
    /// tokenizer_config.json's chat_template), preprocessor_config.json, processor_config.json.
    #[arg(long)]
    processor: PathBuf,
    /// Model id: the act key's `<model>` and the router's model id (default: the policy
    /// folder's name, as for `serve`).
    #[arg(long)]
    model_id: Option<String>,
    /// The replan cadence robots are told to use (the reference's --open_loop_steps).
    #[arg(long, default_value_t = 8)]
    open_loop_steps: usize,
    /// Gripper hysteresis: closed → open above this, in [0, 1] space.
    #[arg(long, default_value_t = vla_policy::gripper::DEFAULT_OPEN_THRESHOLD)]
    gripper_open_threshold: f64,
    /// Gripper hysteresis: open → closed below this.
    #[arg(long, default_value_t = vla_policy::gripper::DEFAULT_CLOSE_THRESHOLD)]
    gripper_close_threshold: f64,
    /// Deadline of requests that carry none, in milliseconds.
    #[arg(long, default_value_t = 10_000)]
    default_timeout_ms: u64,
    /// Most act requests handled at once; more are answered overloaded.
    #[arg(long, default_value_t = 64)]
    max_in_flight: usize,
    /// Also serve openpi clients (WebsocketClientPolicy) on this TCP address, e.g.
    /// 127.0.0.1:8000.
    #[arg(long, value_name = "HOST:PORT", requires = "openpi_keymap")]
    openpi_listen: Option<String>,
    /// The key map from the openpi clients' observation keys to the policy's cameras, state
    /// fields and prompt (YAML; see services/openpi/README.md).
    #[arg(long, value_name = "FILE", requires = "openpi_listen")]
    openpi_keymap: Option<PathBuf>,
    /// Actions an openpi client executes per infer (default: open-loop steps − 1, the
    /// reference's cadence); the last of them are the next replan's past actions.
    #[arg(long, requires = "openpi_listen")]
    openpi_executed_steps: Option<usize>,
    #[command(flatten)]
    mesh: MeshArgs,
}

/// Runs the gateway until SIGINT or SIGTERM.
pub fn run(args: Args) -> Result<ExitCode> {
    let options = PolicyOptions {
        open_loop_steps: args.open_loop_steps,
        gripper_open_threshold: args.gripper_open_threshold,
        gripper_close_threshold: args.gripper_close_threshold,
    };
    let loaded = vla_gateway::load_policy(&args.policy, &args.processor, options)
        .with_context(|| format!("loading the policy {}", args.policy.display()))?;
    let model_id = match &args.model_id {
        Some(id) => id.clone(),
        None => args
            .policy
            .file_name()
            .and_then(|n| n.to_str())
            .map(str::to_owned)
            .context("cannot take a model id from the policy folder's name; pass --model-id")?,
    };
    let mut front = FrontConfig::new(model_id);
    front.fleet = args.mesh.fleet.clone();
    front.default_timeout = Duration::from_millis(args.default_timeout_ms);
    let serve = ServeConfig {
        max_in_flight: args.max_in_flight,
        ..ServeConfig::default()
    };
    runtime()?.block_on(async move {
        let session = args.mesh.open(Role::Member).await?;
        let front = PolicyFront::new(session.clone(), loaded.spec, front);
        let openpi = match (&args.openpi_listen, &args.openpi_keymap) {
            (Some(addr), Some(path)) => {
                let keymap = vla_gateway::openpi::load_keymap(path)
                    .with_context(|| format!("reading the openpi key map {}", path.display()))?;
                let config = OpenpiConfig {
                    executed_steps: args
                        .openpi_executed_steps
                        .unwrap_or(args.open_loop_steps.saturating_sub(1).max(1)),
                    default_instruction: "Do the task".into(),
                    first_seed: None,
                };
                let backend = OpenpiBackend::new(front.clone(), &keymap, config)?;
                let listener = tokio::net::TcpListener::bind(addr)
                    .await
                    .with_context(|| format!("binding the openpi endpoint on {addr}"))?;
                println!("openpi endpoint on ws://{}", listener.local_addr()?);
                let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
                let task = tokio::spawn(vla_gateway::serve_openpi(
                    listener,
                    backend,
                    keymap,
                    async move {
                        let _ = stopped.await;
                    },
                ));
                Some((stop, task))
            }
            _ => None,
        };
        let handle = vla_gateway::start(session, front, serve).await?;
        println!("gateway serving {}", handle.key());
        shutdown_signal().await;
        handle.stop().await;
        if let Some((stop, task)) = openpi {
            let _ = stop.send(());
            task.await.context("the openpi endpoint task")??;
        }
        Ok(ExitCode::SUCCESS)
    })
}
