//! `vla-mesh convert --model DIR` for the authors' VAT checkpoint folder (shared/spec/vat.md §8):
//! `vision_backbone--<step>_checkpoint.pt` + `action_head--<step>_checkpoint.pt` +
//! `dataset_statistics.json` in, a servable VAT model folder (the layout of
//! shared/golden/vat_tiny) out.
//!
//! - **Weights.** Both files are read (`module.` / `_orig_mod.` are stripped by the reader, and
//!   the backbone's `featurizer.` as the authors' loader does), merged with
//!   [`vla_checkpoint::merge`] under their own names (the head's keys are `model.*`, the
//!   backbone's bare) and written as `model.safetensors`. The step is the one backbone file's;
//!   with several, the folder name's `--<step>_ckpt` picks one, as the authors' loader does.
//!   Files of the variants the runtime does not serve (proprio projector, diffusion projector)
//!   are refused rather than dropped.
//! - **Config.** The authors' folder has no architecture file (the sizes are constructor
//!   arguments), so `config.json` comes from `--config FILE` (copied) or `--preset NAME` (the
//!   preset's; `vat-libero` is the released LIBERO size). `eval_config.yaml`, which names the
//!   LIBERO suite (task table and un-normalisation key), comes from `--eval-config FILE` or the
//!   preset. With a preset the suite is `--suite`, else the suite named by the statistics
//!   file's single `<suite>_no_noops` key, else the preset's own. Without either flag, a
//!   `config.json` already in the output folder is used.
//! - **Check before writing.** The config must resolve, the merged state dict must hold exactly
//!   the keys and shapes that config implies (the runtime's strict loader would refuse anything
//!   else), and the statistics must have the config's key with the head's width.
//!
//! The output folder is `--out DIR`, or the checkpoint folder itself.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use vla_checkpoint::{merge, read_checkpoint_with_options, ReadOptions, StateDict};
use vla_runtime::models::vat::config::{
    read_json, read_small_text, read_yaml, RawEvalConfig, RawVatFile,
};
use vla_runtime::models::vat::init::{state_dict_shapes, Preset};
use vla_runtime::models::vat::stats::RawStatisticsFile;
use vla_runtime::models::vat::{statistics_path, weights_path, ActionStatistics, VatConfig};

/// The backbone file's name stem and suffix.
const BACKBONE: (&str, &str) = ("vision_backbone--", "_checkpoint.pt");
/// The head file's.
const HEAD: (&str, &str) = ("action_head--", "_checkpoint.pt");
/// Files of variants the runtime does not serve (spec §8, §11).
const UNSUPPORTED: [&str; 2] = ["proprio_projector--", "noisy_action_projector--"];

/// Where the config of the converted folder comes from.
#[derive(Debug, Default)]
pub struct ConfigSource {
    /// A `config.json` to copy.
    pub config: Option<PathBuf>,
    /// An `eval_config.yaml` to copy.
    pub eval_config: Option<PathBuf>,
    /// A preset to write the config (and eval config) from.
    pub preset: Option<String>,
    /// The LIBERO suite written into a preset's eval config.
    pub suite: Option<String>,
}

/// Whether `dir` is in the authors' VAT checkpoint layout (holds a backbone checkpoint file).
pub fn is_vat_checkpoint_dir(dir: &Path) -> bool {
    backbone_steps(dir).is_ok_and(|steps| !steps.is_empty())
}

/// The steps of the `vision_backbone--<step>_checkpoint.pt` files in `dir`.
fn backbone_steps(dir: &Path) -> Result<Vec<u64>> {
    let mut steps = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let name = entry?.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(step) = name
            .strip_prefix(BACKBONE.0)
            .and_then(|rest| rest.strip_suffix(BACKBONE.1))
            .and_then(|digits| digits.parse::<u64>().ok())
        {
            steps.push(step);
        }
    }
    steps.sort_unstable();
    Ok(steps)
}

/// The step the folder name states (`…--<digits>_ckpt`), when it does.
fn folder_step(dir: &Path) -> Option<u64> {
    let name = dir.file_name()?.to_str()?;
    let digits = name.strip_suffix("_ckpt")?.rsplit_once("--")?.1;
    digits.parse().ok()
}

/// The two checkpoint files of `dir`.
pub fn checkpoint_files(dir: &Path) -> Result<(PathBuf, PathBuf)> {
    let steps = backbone_steps(dir)?;
    let step = match steps.as_slice() {
        [] => bail!(
            "{} has no {}<step>{} file",
            dir.display(),
            BACKBONE.0,
            BACKBONE.1
        ),
        [one] => *one,
        many => match folder_step(dir) {
            Some(step) if many.contains(&step) => step,
            _ => bail!(
                "{} holds backbone checkpoints of steps {many:?}; the folder name does not end in \
                 --<step>_ckpt naming one of them, so which to convert is ambiguous",
                dir.display()
            ),
        },
    };
    for entry in std::fs::read_dir(dir)? {
        let name = entry?.file_name().to_string_lossy().into_owned();
        if let Some(prefix) = UNSUPPORTED.iter().find(|p| name.starts_with(*p)) {
            bail!(
                "{} holds {name}: the `{}` variant (proprio or diffusion) is not served; only \
                 the L1-regression, proprio-free VAT of the released LIBERO scripts is",
                dir.display(),
                prefix.trim_end_matches("--")
            );
        }
    }
    let backbone = dir.join(format!("{}{step}{}", BACKBONE.0, BACKBONE.1));
    let head = dir.join(format!("{}{step}{}", HEAD.0, HEAD.1));
    if !head.is_file() {
        bail!(
            "{} has {} but no {}",
            dir.display(),
            file_name(&backbone),
            file_name(&head)
        );
    }
    Ok((backbone, head))
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
}

/// Reads both files and merges them into the served key layout.
pub fn merged_state_dict(backbone: &Path, head: &Path) -> Result<StateDict> {
    let read = |path: &Path| {
        read_checkpoint_with_options(path, &ReadOptions::default(), None)
            .with_context(|| format!("reading {}", path.display()))
    };
    let mut backbone_dict = read(backbone)?;
    if !backbone_dict.is_empty() && backbone_dict.names().all(|n| n.starts_with("featurizer.")) {
        backbone_dict = backbone_dict.strip_prefix("featurizer.")?;
    }
    if let Some(bad) = backbone_dict.names().find(|n| n.starts_with("model.")) {
        bail!(
            "{}: backbone key `{bad}` starts with `model.`, the head's namespace",
            backbone.display()
        );
    }
    let head_dict = read(head)?;
    if let Some(bad) = head_dict.names().find(|n| !n.starts_with("model.")) {
        bail!(
            "{}: head key `{bad}` does not start with `model.` (the L1 head's state dict)",
            head.display()
        );
    }
    Ok(merge(vec![backbone_dict, head_dict])?)
}

/// Every tensor the config implies must be in `dict` with its shape, and nothing else.
fn check_against_config(dict: &StateDict, cfg: &VatConfig) -> Result<()> {
    let expected = state_dict_shapes(cfg);
    for (name, shape) in &expected {
        let Some(tensor) = dict.get(name) else {
            bail!("the checkpoint has no `{name}`, which the config's architecture needs");
        };
        if &tensor.shape != shape {
            bail!(
                "`{name}` is {:?} in the checkpoint, the config implies {shape:?} (is the config \
                 for this checkpoint?)",
                tensor.shape
            );
        }
    }
    if let Some(extra) = dict.names().find(|n| !expected.iter().any(|(e, _)| e == n)) {
        bail!("the checkpoint holds `{extra}`, which the config's architecture does not have");
    }
    Ok(())
}

/// The suite of a statistics file's single `<suite>_no_noops` key, when it has exactly one.
fn suite_from_statistics(stats: &RawStatisticsFile) -> Option<String> {
    let mut suites = stats.keys().filter_map(|k| k.strip_suffix("_no_noops"));
    let suite = suites.next()?;
    suites.next().is_none().then(|| suite.to_owned())
}

/// A flat YAML mapping, one `key: value` line per field (JSON scalars are YAML scalars).
fn flat_yaml(eval: &RawEvalConfig) -> Result<String> {
    let value = serde_json::to_value(eval)?;
    let map = value
        .as_object()
        .ok_or_else(|| anyhow!("the eval config did not serialise as a mapping"))?;
    let mut out = String::from(
        "# GenerateConfig flags of the authors' run_libero_eval.py, written by vla-mesh convert.\n",
    );
    for (key, value) in map {
        if value.is_object() || value.is_array() {
            bail!("eval config field `{key}` is not a scalar");
        }
        out.push_str(&format!("{key}: {value}\n"));
    }
    Ok(out)
}

/// Converts the checkpoint folder `dir` into a model folder at `out` (`dir` when `None`).
pub fn convert(dir: &Path, out: Option<&Path>, source: &ConfigSource) -> Result<PathBuf> {
    let out = out.unwrap_or(dir).to_owned();
    let (backbone, head) = checkpoint_files(dir)?;
    let stats_path = statistics_path(dir);
    let stats: RawStatisticsFile = read_json(&stats_path)
        .with_context(|| format!("the checkpoint folder needs {}", stats_path.display()))?;

    let preset = match &source.preset {
        Some(name) => Some(
            Preset::from_name(name)
                .ok_or_else(|| anyhow!("unknown VAT preset `{name}` (vat-tiny, vat-libero)"))?,
        ),
        None => None,
    };
    if source.suite.is_some() && preset.is_none() {
        bail!(
            "--suite sets the suite of a preset's eval config; with --eval-config, edit that file"
        );
    }
    let preset_files = preset.map(|preset| {
        let (mut file, mut eval) = preset.config();
        let suite = source
            .suite
            .clone()
            .or_else(|| suite_from_statistics(&stats))
            .or_else(|| eval.task_suite_name.clone());
        if let Some(suite) = suite {
            file.unnorm_key = Some(format!("{suite}_no_noops"));
            eval.task_suite_name = Some(suite);
        }
        file.fixture = None;
        file.source = Some(format!(
            "converted by vla-mesh from {} (config from preset {})",
            dir.display(),
            preset.name()
        ));
        eval.pretrained_checkpoint = Some(dir.display().to_string());
        (file, eval)
    });

    // (parsed, text to write): a file given, the preset's, or what the output folder has.
    let (raw, config_text): (RawVatFile, Option<String>) = match (&source.config, &preset_files) {
        (Some(path), _) => {
            let text = read_small_text(path)?;
            let raw = serde_json::from_str(&text)
                .with_context(|| format!("parsing {}", path.display()))?;
            (raw, Some(text))
        }
        (None, Some((file, _))) => (file.clone(), Some(serde_json::to_string_pretty(file)?)),
        (None, None) => {
            let existing = out.join("config.json");
            if !existing.is_file() {
                bail!(
                    "the authors' VAT folder carries no config.json (its sizes are constructor \
                     arguments): give --config FILE (a config.json in the layout of \
                     golden/vat_tiny) or --preset vat-tiny|vat-libero"
                );
            }
            (read_json(&existing)?, None)
        }
    };
    let (eval, eval_text): (Option<RawEvalConfig>, Option<String>) =
        match (&source.eval_config, &preset_files) {
            (Some(path), _) => (Some(read_yaml(path)?), Some(read_small_text(path)?)),
            (None, Some((_, eval))) => (Some(eval.clone()), Some(flat_yaml(eval)?)),
            (None, None) => {
                let existing = out.join("eval_config.yaml");
                let eval = existing
                    .is_file()
                    .then(|| read_yaml(&existing))
                    .transpose()?;
                (eval, None)
            }
        };
    let cfg = VatConfig::resolve(&raw, eval.as_ref()).context("the VAT config does not resolve")?;
    ActionStatistics::resolve(&stats, cfg.unnorm_key.as_deref(), cfg.head_out)
        .with_context(|| format!("checking {} against the config", stats_path.display()))?;

    let dict = merged_state_dict(&backbone, &head)?;
    check_against_config(&dict, &cfg).with_context(|| {
        format!(
            "{} + {} do not fit the config",
            file_name(&backbone),
            file_name(&head)
        )
    })?;

    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let weights = weights_path(&out);
    super::write_with_progress(&dict, &weights)?;
    if let Some(text) = &config_text {
        std::fs::write(out.join("config.json"), text)?;
    }
    if let Some(text) = &eval_text {
        std::fs::write(out.join("eval_config.yaml"), text)?;
    }
    let out_stats = statistics_path(&out);
    if out_stats != stats_path {
        std::fs::copy(&stats_path, &out_stats)
            .with_context(|| format!("copying {}", stats_path.display()))?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_folder_name_gives_the_step_as_the_authors_loader_reads_it() {
        assert_eq!(
            folder_step(Path::new("/x/vat_libero_spatial--33120_ckpt")),
            Some(33120)
        );
        assert_eq!(
            folder_step(Path::new("/x/VAT_libero_spatial_siglip_step33120_ckpt")),
            None
        );
    }

    #[test]
    fn a_single_no_noops_key_names_the_suite() {
        let mut stats = RawStatisticsFile::new();
        let text = r#"{"action": {"q01": [0.0], "q99": [1.0]}}"#;
        let entry: vla_runtime::models::vat::stats::RawDatasetStats =
            serde_json::from_str(text).unwrap();
        stats.insert("libero_10_no_noops".into(), entry.clone());
        assert_eq!(suite_from_statistics(&stats).as_deref(), Some("libero_10"));
        stats.insert("libero_goal_no_noops".into(), entry);
        assert_eq!(suite_from_statistics(&stats), None);
    }

    #[test]
    fn the_eval_config_is_written_as_flat_yaml_that_reads_back() {
        let (_, eval) = Preset::VatTiny.config();
        let text = flat_yaml(&eval).unwrap();
        let dir = std::env::temp_dir().join(format!("vla-cli-yaml-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("eval_config.yaml");
        std::fs::write(&path, &text).unwrap();
        let back: RawEvalConfig = read_yaml(&path).unwrap();
        std::fs::remove_dir_all(&dir).ok();
        assert_eq!(back, eval, "{text}");
    }
}
