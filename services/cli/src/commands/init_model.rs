//! `vla-mesh init-model`: a randomly initialised model folder, so demos, tests and benchmarks
//! never need a download.
//!
//! The preset name picks the family: `tiny` and `foundry-vla-1.7b` write a Foundry-VLA folder in
//! vla_foundry's layout (config.yaml, vlm_config_model.yaml, model.safetensors); `vat-tiny` (the
//! golden vat_tiny geometry) and `vat-libero` (the released LIBERO size) write a VAT folder in
//! the layout of shared/golden/vat_tiny (config.json, eval_config.yaml, dataset_statistics.json,
//! model.safetensors).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{anyhow, Result};
use vla_runtime::models::foundry_vla::init as foundry;
use vla_runtime::models::vat::init as vat;
use vla_runtime::weights::StoreAs;

/// Arguments of `vla-mesh init-model`.
#[derive(clap::Args)]
pub struct Args {
    /// Model size: `tiny` or `foundry-vla-1.7b` (Foundry-VLA), `vat-tiny` or `vat-libero` (VAT).
    #[arg(long, default_value = "tiny")]
    preset: String,
    /// Seed of the random weights.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Storage dtype of model.safetensors: `f32` or `bf16`.
    #[arg(long, default_value = "f32")]
    dtype: String,
}

/// Writes the folder.
pub fn run(args: Args) -> Result<ExitCode> {
    let store = match args.dtype.as_str() {
        "f32" => StoreAs::F32,
        "bf16" => StoreAs::Bf16,
        other => return Err(anyhow!("unknown dtype `{other}` (f32, bf16)")),
    };
    let bytes_per = if store == StoreAs::F32 { 4 } else { 2 };
    let name = if let Some(preset) = foundry::Preset::from_name(&args.preset) {
        let bar = super::progress_bar(
            (foundry::element_count(preset)? * bytes_per) as u64,
            "weights",
        );
        foundry::write_model(preset, args.seed, &args.out, store, &|n| {
            bar.set_position((n * bytes_per) as u64)
        })?;
        bar.finish_and_clear();
        preset.name()
    } else if let Some(preset) = vat::Preset::from_name(&args.preset) {
        let (backbone, head) = vat::parameter_count(preset)?;
        let bar = super::progress_bar(((backbone + head) * bytes_per) as u64, "weights");
        vat::write_model_with(preset, args.seed, &args.out, store, &|n| {
            bar.set_position((n * bytes_per) as u64)
        })?;
        bar.finish_and_clear();
        preset.name()
    } else {
        return Err(anyhow!(
            "unknown preset `{}` (tiny, foundry-vla-1.7b, vat-tiny, vat-libero)",
            args.preset
        ));
    };
    println!("wrote {name} model to {}", args.out.display());
    Ok(ExitCode::SUCCESS)
}
