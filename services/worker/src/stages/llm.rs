//! The llm stage: a request's prompt and image tokens → its action-token conditioning.
//!
//! In, per item: `input_ids` `[L]` (i64 or i32; the chat-templated prompt with its `<image>`
//! placeholders, **without** the action token, every id in `0..base_vocab`, L + 1 within the
//! runtime's longest prompt) and `image_tokens` `[placeholders, llm_dim]` (the vision stage's
//! output, one row per `<image>` id in the prompt, finite). Out, per item: `conditioning`
//! `[k · llm_dim]` f32. The runtime appends the action token and runs the causal LLM over every
//! prompt of the batch packed without padding ([`LanguageModel::forward`]; shared/spec/foundry-vla.md
//! §1).

use vla_mesh_protocol::messages::tensor_names::{CONDITIONING, IMAGE_TOKENS, INPUT_IDS};
use vla_mesh_protocol::{BatchItem, Stage as StageKind, WireTensor};
use vla_runtime::models::foundry_vla::llm::MAX_PROMPT_TOKENS;
use vla_runtime::models::foundry_vla::{
    FoundryVlaConfig, LanguageModel, PromptInput, BACKBONE_PREFIX,
};

use vla_runtime::precision::{KernelKind, Precision};

use super::{
    compute_error, expect_rank, finite_f32, integers, invalid, load_foundry, output_f32,
    ItemTensors, Stage,
};
use crate::{WorkerConfig, WorkerError};

/// The loaded language model.
pub struct Llm {
    cfg: FoundryVlaConfig,
    model: LanguageModel,
}

/// One item's checked prompt.
#[derive(Debug)]
pub struct LlmInput {
    input_ids: Vec<i64>,
    image_tokens: Vec<f32>,
}

impl Stage for Llm {
    const KIND: StageKind = StageKind::Llm;
    const ACCEPTS: &'static str = "`input_ids` and `image_tokens`";
    type Input = LlmInput;

    fn load(config: &WorkerConfig) -> Result<Self, WorkerError> {
        let (cfg, model) = load_foundry(config, |cfg, root| {
            LanguageModel::load(&root.pp(BACKBONE_PREFIX), cfg)
        })?;
        Ok(Llm { cfg, model })
    }

    fn describe(&self) -> String {
        let c = &self.cfg;
        format!(
            "prompts of up to {} ids (vocabulary {}, <image> = {}) → conditioning of width {} \
             (last {} of {} layers)",
            MAX_PROMPT_TOKENS - 1,
            c.base_vocab,
            c.image_token_id,
            c.cond_dim(),
            c.cond_layers,
            c.llm.layers
        )
    }

    fn precision(&self) -> Precision {
        self.model.precision()
    }

    fn kernel(&self) -> Option<KernelKind> {
        self.model.kernel()
    }

    fn validate(&self, _: &BatchItem, mut t: ItemTensors) -> Result<LlmInput, WorkerError> {
        let item = t.item();
        let ids = t.required(INPUT_IDS)?;
        let tokens = t.required(IMAGE_TOKENS)?;
        t.finish::<Self>()?;
        expect_rank(item, &ids, 1)?;
        let len = ids.shape[0];
        if len == 0 || len + 1 > MAX_PROMPT_TOKENS {
            return Err(invalid(
                item,
                INPUT_IDS,
                format!(
                    "prompt length {len} is outside 1..={} (the action token is appended)",
                    MAX_PROMPT_TOKENS - 1
                ),
            ));
        }
        let input_ids = integers(item, &ids)?;
        let vocab = self.cfg.base_vocab as i64;
        if let Some(at) = input_ids.iter().position(|&id| !(0..vocab).contains(&id)) {
            return Err(invalid(
                item,
                INPUT_IDS,
                format!(
                    "id {} at position {at} is outside the prompt vocabulary 0..{vocab} \
                     (the action token {vocab} is appended by the mesh)",
                    input_ids[at]
                ),
            ));
        }
        let image_id = self.cfg.image_token_id;
        let placeholders = input_ids.iter().filter(|&&id| id == image_id).count();
        let dim = self.cfg.llm.dim;
        expect_rank(item, &tokens, 2)?;
        if tokens.shape[1] != dim || tokens.shape[0] != placeholders {
            return Err(invalid(
                item,
                IMAGE_TOKENS,
                format!(
                    "expected shape [{placeholders}, {dim}] (one row per <image> id {image_id} \
                     in input_ids), got {:?}",
                    tokens.shape
                ),
            ));
        }
        Ok(LlmInput {
            input_ids,
            image_tokens: finite_f32(item, &tokens)?,
        })
    }

    fn item_flop(&self, input: &LlmInput) -> f64 {
        // The runtime appends the action token.
        self.cfg.llm_work(&[input.input_ids.len() + 1]).flops()
    }

    fn compute(&self, inputs: &[LlmInput]) -> Result<Vec<Vec<WireTensor>>, WorkerError> {
        let prompts: Vec<PromptInput> = inputs
            .iter()
            .map(|i| PromptInput {
                input_ids: &i.input_ids,
                image_tokens: &i.image_tokens,
            })
            .collect();
        let cond = self
            .model
            .forward(&prompts, None)
            .map_err(|err| compute_error(Self::KIND, err))?;
        let width = self.cfg.cond_dim();
        if cond.len() != inputs.len() * width {
            return Err(WorkerError::Internal(format!(
                "language model returned {} values, expected {} × {width}",
                cond.len(),
                inputs.len()
            )));
        }
        // chunks_exact(0) panics; a zero width yields no chunks, which compute_isolated reports.
        cond.chunks_exact(width.max(1))
            .map(|row| Ok(vec![output_f32(CONDITIONING, vec![width], row)?]))
            .collect()
    }
}
