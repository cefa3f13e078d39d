//! `vla-mesh convert`: torch checkpoints (`.pt`) → `model.safetensors`.
//!
//! Either one file (`convert CHECKPOINT.pt --output model.safetensors`) or a whole model folder
//! (`convert --model DIR`). The folder's layout picks the family:
//!
//! - **Foundry-VLA** (a vla_foundry folder with `config.yaml`): the checkpoint is picked as the
//!   reference server picks it, `checkpoints/ema_N.pt` when config.yaml has `ema.enabled`, else
//!   `checkpoints/checkpoint_N.pt`, highest N, and written to `DIR/model.safetensors` with its
//!   provenance marker (or, for a read-only folder, to its cache folder, which is then the one
//!   to serve): the same code as convert-on-first-use, [`vla_checkpoint::published`]. Weights
//!   whose marker names the same checkpoint are left as they are, so running it again is cheap;
//!   a newer checkpoint, or weights without a marker, are converted. The
//!   top-level key (`state_dict` / `ema_state_dict`) is found automatically and the
//!   `_orig_mod.` / `module.` prefixes are stripped.
//! - **VAT** (the authors' checkpoint folder: `vision_backbone--STEP_checkpoint.pt`,
//!   `action_head--STEP_checkpoint.pt`, `dataset_statistics.json`): both state dicts are merged
//!   into `model.safetensors` of a servable folder (`--out DIR`, default the checkpoint folder),
//!   with `config.json` from `--config FILE` or `--preset vat-tiny|vat-libero` (the authors'
//!   folder has none), and `eval_config.yaml` from `--eval-config FILE` or the preset; see
//!   [`vat`].

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use vla_checkpoint::published::{
    ConvertPhase, PrepareOptions, PreparedWeights, PublishedFolder, WeightsOrigin, MODEL_FILES,
};
use vla_checkpoint::{
    read_checkpoint_with_options, write_safetensors_with_progress, ReadOptions, StateDict,
};

mod vat;

/// Arguments of `vla-mesh convert`.
#[derive(clap::Args)]
pub struct Args {
    /// A checkpoint file (checkpoint_N.pt or ema_N.pt).
    checkpoint: Option<PathBuf>,
    /// Where to write the safetensors file (with CHECKPOINT).
    #[arg(long, short)]
    output: Option<PathBuf>,
    /// A model folder: a vla_foundry folder (converts its checkpoints/ into
    /// DIR/model.safetensors) or the authors' VAT checkpoint folder (merges its
    /// vision_backbone and action_head files into a servable VAT folder).
    #[arg(long, conflicts_with_all = ["checkpoint", "output"])]
    model: Option<PathBuf>,
    /// VAT: the folder to write (model.safetensors, config.json, eval_config.yaml,
    /// dataset_statistics.json); default: the --model folder itself.
    #[arg(long, requires = "model")]
    out: Option<PathBuf>,
    /// VAT: the config.json to use (the layout of golden/vat_tiny), since the authors' folder
    /// has none.
    #[arg(long, requires = "model", conflicts_with = "preset")]
    config: Option<PathBuf>,
    /// VAT: the eval_config.yaml to use (its task_suite_name picks the instruction table and
    /// the un-normalisation key).
    #[arg(long, requires = "model")]
    eval_config: Option<PathBuf>,
    /// VAT: write config.json (and eval_config.yaml unless --eval-config) from this preset:
    /// vat-tiny or vat-libero (the released LIBERO size).
    #[arg(long, requires = "model")]
    preset: Option<String>,
    /// VAT with --preset: the LIBERO suite (libero_spatial, libero_object, libero_goal,
    /// libero_10); default: the statistics file's single <suite>_no_noops key, else the preset's.
    #[arg(long, requires = "preset")]
    suite: Option<String>,
}

/// Runs the conversion.
pub fn run(args: Args) -> Result<ExitCode> {
    if let Some(dir) = args.model.as_deref() {
        if !dir.join("config.yaml").is_file() && vat::is_vat_checkpoint_dir(dir) {
            let source = vat::ConfigSource {
                config: args.config,
                eval_config: args.eval_config,
                preset: args.preset,
                suite: args.suite,
            };
            let out = vat::convert(dir, args.out.as_deref(), &source)?;
            println!("wrote VAT model folder {}", out.display());
            return Ok(ExitCode::SUCCESS);
        }
        let vat_only = [
            ("--out", args.out.is_some()),
            ("--config", args.config.is_some()),
            ("--eval-config", args.eval_config.is_some()),
            ("--preset", args.preset.is_some()),
        ];
        if let Some((flag, _)) = vat_only.iter().find(|(_, given)| *given) {
            bail!(
                "{flag} applies to the authors' VAT checkpoint folders only, and {} is not one \
                 (it has no vision_backbone--STEP_checkpoint.pt)",
                dir.display()
            );
        }
    }
    match (args.checkpoint, args.output, args.model) {
        (Some(input), Some(output), None) => {
            convert_file(&input, &output)?;
            println!("wrote {}", output.display());
        }
        (None, None, Some(dir)) => {
            // Weights this command converted from the same checkpoint are kept, so a deployment
            // can run it on every start; weights of unknown origin are replaced, as asked.
            let mut prepared = convert_model_dir(&dir, false)?;
            if prepared.origin == WeightsOrigin::AsGiven {
                prepared = convert_model_dir(&dir, true)?;
            }
            match prepared.origin {
                WeightsOrigin::UpToDate => println!(
                    "{} is up to date with its checkpoint",
                    prepared.weights.display()
                ),
                _ => println!("wrote {}", prepared.weights.display()),
            }
        }
        _ => bail!("give either CHECKPOINT --output FILE, or --model DIR"),
    }
    Ok(ExitCode::SUCCESS)
}

/// Prepares a vla_foundry folder's `model.safetensors` from the checkpoint the reference server
/// would load ([`vla_checkpoint::published`]): in the folder when it is writable, else in its
/// cache folder. `force` converts even when up-to-date weights exist. Progress bars on stderr.
pub fn convert_model_dir(dir: &Path, force: bool) -> Result<PreparedWeights> {
    let folder = PublishedFolder::open(dir, &MODEL_FILES)?;
    if force && folder.checkpoint().is_none() {
        let prefix = if folder.ema_enabled() {
            "ema_"
        } else {
            "checkpoint_"
        };
        bail!(
            "{} has no checkpoints/{prefix}N.pt to convert (config.yaml has ema.enabled: {})",
            dir.display(),
            folder.ema_enabled()
        );
    }
    let bar = super::progress_bar(0, "reading");
    let mut phase_seen = ConvertPhase::Reading;
    let mut on_progress = |phase: ConvertPhase, done: u64, total: u64| {
        if phase != phase_seen {
            phase_seen = phase;
            bar.set_message("writing");
        }
        bar.set_length(total);
        bar.set_position(done);
    };
    let options = PrepareOptions {
        force,
        ..PrepareOptions::default()
    };
    let prepared = folder
        .prepare_weights(&options, Some(&mut on_progress))
        .with_context(|| format!("preparing the weights of {}", dir.display()))?;
    bar.finish_and_clear();
    if prepared.model_dir != dir {
        eprintln!(
            "{} is read-only: serve the converted folder {}",
            dir.display(),
            prepared.model_dir.display()
        );
    }
    Ok(prepared)
}

/// The folder to load a Foundry-VLA model from, for every command that loads one (`serve`,
/// `up`, `infer`, `bench`). A folder with its own `model.safetensors` is returned as it is; a
/// published one (config files and `checkpoints/`, as vla_foundry writes it) has its checkpoint
/// converted on first use, as `convert --model` would, and later calls find it up to date. The
/// answer is the folder itself, or its cache folder when it is read-only. Three workers
/// starting on one folder convert it once (the conversion holds a file lock). Folders of other
/// families come back unchanged: a VAT folder is converted by `convert --model`, which needs a
/// config the authors' folder lacks.
pub fn servable_model_dir(dir: &Path) -> Result<PathBuf> {
    if !dir.join("config.yaml").is_file() {
        return Ok(dir.to_path_buf());
    }
    let prepared = convert_model_dir(dir, false)?;
    let (weights, source) = (prepared.weights.display(), prepared.source.as_deref());
    match (prepared.origin, source) {
        (WeightsOrigin::Converted, Some(checkpoint)) => tracing::info!(
            %weights, checkpoint = %checkpoint.display(), "converted the published checkpoint"
        ),
        (WeightsOrigin::UpToDate, Some(checkpoint)) => tracing::info!(
            %weights, checkpoint = %checkpoint.display(), "the published checkpoint was converted before"
        ),
        _ => {}
    }
    Ok(prepared.model_dir)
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
    write_with_progress(&dict, output)
}

/// Writes a state dict as safetensors with a progress bar.
pub fn write_with_progress(dict: &StateDict, output: &Path) -> Result<()> {
    let bar = super::progress_bar(0, "writing");
    let mut on_write = |done: u64, total: u64| {
        bar.set_length(total);
        bar.set_position(done);
    };
    write_safetensors_with_progress(output, dict, None, Some(&mut on_write))
        .with_context(|| format!("writing {}", output.display()))?;
    bar.finish_and_clear();
    Ok(())
}
