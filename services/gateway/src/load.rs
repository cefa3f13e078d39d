//! Loading a published policy folder plus a processor folder into a served [`PolicySpec`].
//!
//! What it owns: checking the published layout (spec/foundry-vla.md §0: config.yaml,
//! config_model.yaml, config_normalizer.yaml, config_processor.yaml, preprocessing_config.yaml,
//! stats.json, vlm_config_model.yaml, and weights or checkpoints/), reading the policy files with
//! `vla-policy` and the model config with `vla-runtime`, and refusing a combination whose numbers
//! disagree (image count, image tokens per image, `<image>` id, vocabulary, field widths,
//! windows) before the first robot does. It never opens the weights: workers do.
//!
//! In: the two folders and the serving options. Out: [`LoadedPolicy`].

use std::path::Path;
use std::sync::Arc;

use vla_checkpoint::published::{PublishedFolder, POLICY_FILES};
use vla_policy::{
    CheckpointConfigs, PolicyOptions, PolicySpec, PromptProcessor, SmolVlmImageConfig, TextPipeline,
};
use vla_runtime::models::foundry_vla::FoundryVlaConfig;

use crate::error::GatewayError;

/// A policy ready to serve.
#[derive(Debug, Clone)]
pub struct LoadedPolicy {
    /// The policy I/O path.
    pub spec: Arc<PolicySpec>,
    /// The model's resolved config (what the router and workers run).
    pub model: FoundryVlaConfig,
    /// The inventoried folder (its checkpoint choice, for logs).
    pub folder: PublishedFolder,
}

fn mismatch(what: &'static str, policy: impl ToString, model: impl ToString) -> GatewayError {
    GatewayError::Mismatch {
        what,
        policy: policy.to_string(),
        model: model.to_string(),
    }
}

/// Loads `policy_dir` (a published Foundry-VLA folder) with the tokenizer, chat template and
/// image-processor settings of `processor_dir`.
pub fn load_policy(
    policy_dir: &Path,
    processor_dir: &Path,
    options: PolicyOptions,
) -> Result<LoadedPolicy, GatewayError> {
    let folder = PublishedFolder::open(policy_dir, &POLICY_FILES)?;
    let model =
        FoundryVlaConfig::from_dir(policy_dir).map_err(|error| GatewayError::ModelConfig {
            dir: policy_dir.to_path_buf(),
            error: Box::new(error),
        })?;
    let configs = CheckpointConfigs::load(policy_dir)?;
    let image_config = SmolVlmImageConfig::from_dir(processor_dir)?;
    let action_token = u32::try_from(model.action_token_id())
        .map_err(|_| mismatch("action token id", "a u32", model.action_token_id()))?;
    let prompt = PromptProcessor::from_dir(
        processor_dir,
        configs.data.img_num_tokens,
        Some(action_token),
    )?;

    if prompt.image_seq_len() != model.vit.tokens_per_image() {
        return Err(mismatch(
            "image tokens per image (processor image_seq_len)",
            prompt.image_seq_len(),
            model.vit.tokens_per_image(),
        ));
    }
    if i64::from(prompt.image_token_id()) != model.image_token_id {
        return Err(mismatch(
            "`<image>` token id (tokenizer.json)",
            prompt.image_token_id(),
            model.image_token_id,
        ));
    }
    if prompt.vocab_size() > model.base_vocab {
        return Err(mismatch(
            "tokenizer vocabulary size (ids must be below the base vocabulary)",
            prompt.vocab_size(),
            model.base_vocab,
        ));
    }
    let spec = PolicySpec::new(
        configs,
        image_config,
        TextPipeline::Tokenize(Box::new(prompt)),
        options,
    )?;
    let layout = spec.layout();
    let checks = [
        (
            "images per sample (data.image_names)",
            layout.image_slots().len(),
            model.images_per_sample,
        ),
        ("action width", layout.action_dim(), model.action_dim),
        (
            "proprioception width",
            layout.proprio_dim(),
            model.proprio_dim,
        ),
        ("lowdim_past_timesteps", layout.past(), model.past),
        ("lowdim_future_timesteps", layout.future(), model.future),
    ];
    for (what, policy, model) in checks {
        if policy != model {
            return Err(mismatch(what, policy, model));
        }
    }
    Ok(LoadedPolicy {
        spec: Arc::new(spec),
        model,
        folder,
    })
}
