//! `vla-mesh infer`: the black-box entry to the model. One in-process forward from a
//! safetensors file of inputs named as in the golden `inputs.safetensors`; writes
//! `actions_final` and, with `--intermediates`, every intermediate under its golden name.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use vla_runtime::models::foundry_vla::{FoundryVla, SampleInputs};
use vla_runtime::trace::Trace;
use vla_runtime::weights::{write_safetensors, NamedTensor, StoreAs};

/// Arguments of `vla-mesh infer`.
#[derive(clap::Args)]
pub struct Args {
    /// Model folder (config.yaml, vlm_config_model.yaml, and model.safetensors or a published
    /// checkpoint, converted on first use).
    #[arg(long)]
    model: PathBuf,
    /// Inputs: input_ids, pixel_values, proprioception, actions, past_mask and optionally noise.
    #[arg(long)]
    inputs: PathBuf,
    /// Where to write the outputs (safetensors).
    #[arg(long)]
    output: PathBuf,
    /// Flow-matching Euler steps (not in the config files; the reference launch script uses 8).
    #[arg(long, default_value_t = 8)]
    flow_steps: usize,
    /// Also write every intermediate under the golden fixtures' names.
    #[arg(long)]
    intermediates: bool,
    /// Noise seed used when the inputs carry no `noise` tensor.
    #[arg(long)]
    seed: Option<u64>,
}

/// Runs the forward pass.
pub fn run(args: Args) -> Result<ExitCode> {
    let dir = super::convert::servable_model_dir(&args.model)?;
    let model = FoundryVla::load(&dir).with_context(|| format!("loading {}", dir.display()))?;
    let samples = SampleInputs::read_batch(&args.inputs, args.seed)
        .with_context(|| format!("reading {}", args.inputs.display()))?;
    let mut trace = Trace::new();
    let actions = model.generate(
        &samples,
        args.flow_steps,
        args.intermediates.then_some(&mut trace),
    )?;
    let cfg = &model.config;
    let mut tensors = if args.intermediates {
        trace.tensors().to_vec()
    } else {
        vec![NamedTensor::f32(
            "actions_final",
            vec![samples.len(), cfg.horizon(), cfg.action_dim],
            actions,
        )]
    };
    tensors.sort_by(|a, b| a.name.cmp(&b.name));
    write_safetensors(&args.output, &tensors, StoreAs::F32)?;
    println!(
        "wrote {} tensors to {}",
        tensors.len(),
        args.output.display()
    );
    Ok(ExitCode::SUCCESS)
}
