//! `vla-mesh init-model`: a randomly initialised model folder, so demos, tests and benchmarks
//! never need a download.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{anyhow, Result};
use vla_runtime::models::foundry_vla::init::{element_count, write_model, Preset};
use vla_runtime::weights::StoreAs;

/// Arguments of `vla-mesh init-model`.
#[derive(clap::Args)]
pub struct Args {
    /// Model size: `tiny` or `foundry-vla-1.7b`.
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
    let preset = Preset::from_name(&args.preset)
        .ok_or_else(|| anyhow!("unknown preset `{}` (tiny, foundry-vla-1.7b)", args.preset))?;
    let store = match args.dtype.as_str() {
        "f32" => StoreAs::F32,
        "bf16" => StoreAs::Bf16,
        other => return Err(anyhow!("unknown dtype `{other}` (f32, bf16)")),
    };
    let bytes_per = if store == StoreAs::F32 { 4 } else { 2 };
    let bar = super::progress_bar((element_count(preset)? * bytes_per) as u64, "weights");
    write_model(preset, args.seed, &args.out, store, &|n| {
        bar.set_position((n * bytes_per) as u64)
    })?;
    bar.finish_and_clear();
    println!("wrote {} model to {}", preset.name(), args.out.display());
    Ok(ExitCode::SUCCESS)
}
