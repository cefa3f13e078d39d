//! `vla-mesh convert`: vla_foundry checkpoints (`.pt`) → `model.safetensors`.
//!
//! Either one file (`convert CHECKPOINT.pt --output model.safetensors`) or a whole model folder
//! (`convert --model DIR`), where the checkpoint is picked as the reference server picks it:
//! `checkpoints/ema_N.pt` when config.yaml has `ema.enabled`, else `checkpoints/checkpoint_N.pt`,
//! highest N. The top-level key (`state_dict` / `ema_state_dict`) is found automatically and the
//! `_orig_mod.` / `module.` prefixes are stripped.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use vla_checkpoint::{read_checkpoint_with_options, write_safetensors_with_progress, ReadOptions};
use vla_runtime::models::foundry_vla::config::{read_yaml, RawExperiment};

/// Arguments of `vla-mesh convert`.
#[derive(clap::Args)]
pub struct Args {
    /// A checkpoint file (checkpoint_N.pt or ema_N.pt).
    checkpoint: Option<PathBuf>,
    /// Where to write the safetensors file (with CHECKPOINT).
    #[arg(long, short)]
    output: Option<PathBuf>,
    /// A model folder: converts its checkpoints/ into DIR/model.safetensors.
    #[arg(long, conflicts_with_all = ["checkpoint", "output"])]
    model: Option<PathBuf>,
}

/// Runs the conversion.
pub fn run(args: Args) -> Result<ExitCode> {
    let (input, output) = match (args.checkpoint, args.output, args.model) {
        (Some(input), Some(output), None) => (input, output),
        (None, None, Some(dir)) => (
            pick_checkpoint(&dir)?,
            vla_runtime::models::foundry_vla::weights_path(&dir),
        ),
        _ => bail!("give either CHECKPOINT --output FILE, or --model DIR"),
    };
    convert_file(&input, &output)?;
    println!("wrote {}", output.display());
    Ok(ExitCode::SUCCESS)
}

/// Converts one `.pt` file, with progress bars for the read and the write.
pub fn convert_file(input: &Path, output: &Path) -> Result<()> {
    let bar = super::progress_bar(0, "reading");
    let mut on_read = |done: u64, total: u64| {
        bar.set_length(total);
        bar.set_position(done);
    };
    let dict = read_checkpoint_with_options(input, &ReadOptions::default(), Some(&mut on_read))
        .with_context(|| format!("reading {}", input.display()))?;
    bar.finish_and_clear();
    let bar = super::progress_bar(0, "writing");
    let mut on_write = |done: u64, total: u64| {
        bar.set_length(total);
        bar.set_position(done);
    };
    write_safetensors_with_progress(output, &dict, None, Some(&mut on_write))
        .with_context(|| format!("writing {}", output.display()))?;
    bar.finish_and_clear();
    Ok(())
}

/// The checkpoint the reference server would load from a model folder.
pub fn pick_checkpoint(dir: &Path) -> Result<PathBuf> {
    let config: RawExperiment = read_yaml(&dir.join("config.yaml"))?;
    let ema = config.ema.is_some_and(|e| e.enabled);
    let prefix = if ema { "ema_" } else { "checkpoint_" };
    let folder = dir.join("checkpoints");
    let entries =
        std::fs::read_dir(&folder).with_context(|| format!("listing {}", folder.display()))?;
    let mut best: Option<(u64, PathBuf)> = None;
    for entry in entries {
        let path = entry?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let Some(number) = name
            .strip_prefix(prefix)
            .and_then(|n| n.strip_suffix(".pt"))
        else {
            continue;
        };
        if let Ok(n) = number.parse::<u64>() {
            if best.as_ref().is_none_or(|(b, _)| n > *b) {
                best = Some((n, path));
            }
        }
    }
    match best {
        Some((_, path)) => Ok(path),
        None => bail!(
            "{} has no {prefix}N.pt (config.yaml has ema.enabled: {ema})",
            folder.display()
        ),
    }
}
