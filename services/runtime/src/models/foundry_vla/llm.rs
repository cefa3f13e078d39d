//! The LLM stage: prompt + image tokens → the action-token conditioning
//! (`vision_language_backbones/vlm_foundry_backbone.py`, `models/vlm.py`).
//!
//! In, per request: the prompt ids **without** the action token, and that request's image-token
//! embeddings `[n_images · tokens_per_image, dim]` in image order. The stage appends the action
//! token (id = base vocab size), embeds the ids, scatters the image embeddings row-major into the
//! positions whose id is `image_token_id` (their count must match exactly), and runs the causal
//! LLM over the packed prompts. Out, per request: the pre-final-norm outputs of the last `k`
//! layers at the last position (the action token), concatenated in ascending layer order:
//! `[k · dim]`. The final norm and the LM head do not contribute and are never loaded.
//!
//! On the serving path the last layer computes only the action-token query. With a trace it
//! computes every layer in full, so `llm_layer_outputs` can be compared position by position.

use crate::layers::embedding::Embedding;
use crate::precision::{KernelKind, Precision};
use crate::trace::{record, Trace};
use crate::weights::Weights;
use crate::{Result, RuntimeError};

use super::config::FoundryVlaConfig;
use super::transformer::{tail_rows, Taps, Transformer};
use super::MAX_PASS_ROWS;

/// Longest prompt (in tokens, action token included) the stage accepts.
pub const MAX_PROMPT_TOKENS: usize = 16384;

/// One request's LLM input.
#[derive(Clone, Copy, Debug)]
pub struct PromptInput<'a> {
    /// Prompt ids, action token not included.
    pub input_ids: &'a [i64],
    /// Image-token embeddings `[count, dim]`, in placeholder order.
    pub image_tokens: &'a [f32],
}

/// Token embeddings and the causal LLM.
#[derive(Clone, Debug)]
pub struct LanguageModel {
    embeddings: Embedding,
    transformer: Transformer,
    vocab_rows: usize,
    image_token_id: i64,
    action_token_id: i64,
    cond_layers: usize,
}

impl LanguageModel {
    /// Loads `transformer.*` under the backbone root (`vision_language_backbone._model.`).
    pub fn load(vb: &Weights, cfg: &FoundryVlaConfig) -> Result<Self> {
        let t = vb.pp("transformer");
        let rows = cfg.llm.vocab_rows;
        Ok(LanguageModel {
            embeddings: Embedding::load(&t.pp("embeddings"), "weight", rows, cfg.llm.dim)?,
            transformer: Transformer::load(&t, &cfg.llm)?,
            vocab_rows: rows,
            image_token_id: cfg.image_token_id,
            action_token_id: cfg.action_token_id(),
            cond_layers: cfg.cond_layers,
        })
    }

    /// The precision the stage's products run in.
    pub fn precision(&self) -> Precision {
        self.transformer.precision()
    }

    /// The bf16 kernel in use (`None` in f32).
    pub fn kernel(&self) -> Option<KernelKind> {
        self.transformer.kernel()
    }

    /// Bytes of weights the stage holds.
    pub fn weight_bytes(&self) -> usize {
        self.embeddings.bytes() + self.transformer.weight_bytes()
    }

    /// Width of the conditioning vector.
    pub fn cond_dim(&self) -> usize {
        self.transformer.config().dim * self.cond_layers
    }

    /// The ids the LLM sees (prompt + action token), after checking them.
    fn full_ids(&self, index: usize, prompt: &PromptInput) -> Result<Vec<i64>> {
        let d = self.transformer.config().dim;
        let name = "input_ids";
        if prompt.input_ids.is_empty() || prompt.input_ids.len() + 1 > MAX_PROMPT_TOKENS {
            return Err(RuntimeError::input(
                name,
                format!(
                    "request {index}: prompt length {} is outside 1..{MAX_PROMPT_TOKENS}",
                    prompt.input_ids.len()
                ),
            ));
        }
        if let Some(&bad) = prompt
            .input_ids
            .iter()
            .find(|&&id| id < 0 || id >= self.vocab_rows as i64 || id == self.action_token_id)
        {
            return Err(RuntimeError::input(
                name,
                format!(
                    "request {index}: token id {bad} is outside the prompt vocabulary 0..{}",
                    self.action_token_id
                ),
            ));
        }
        let placeholders = prompt
            .input_ids
            .iter()
            .filter(|&&id| id == self.image_token_id)
            .count();
        if !prompt.image_tokens.len().is_multiple_of(d)
            || placeholders != prompt.image_tokens.len() / d
        {
            return Err(RuntimeError::input(
                name,
                format!(
                    "request {index}: {placeholders} <image> placeholders (id {}) but {} image tokens",
                    self.image_token_id,
                    prompt.image_tokens.len() as f64 / d as f64
                ),
            ));
        }
        let mut ids = prompt.input_ids.to_vec();
        ids.push(self.action_token_id);
        Ok(ids)
    }

    /// Conditioning for each request: `[requests, k · dim]`.
    pub fn forward(
        &self,
        prompts: &[PromptInput],
        mut trace: Option<&mut Trace>,
    ) -> Result<Vec<f32>> {
        let d = self.transformer.config().dim;
        let ids: Vec<Vec<i64>> = prompts
            .iter()
            .enumerate()
            .map(|(i, p)| self.full_ids(i, p))
            .collect::<Result<_>>()?;
        let seq_lens: Vec<usize> = ids.iter().map(Vec::len).collect();
        let total: usize = seq_lens.iter().sum();
        let mut x = Vec::with_capacity(total * d);
        for (seq, prompt) in ids.iter().zip(prompts) {
            let mut image_rows = prompt.image_tokens.chunks_exact(d);
            for &id in seq {
                if id == self.image_token_id {
                    // Counted in full_ids: there is one image row per placeholder.
                    x.extend_from_slice(image_rows.next().unwrap_or_default());
                } else if !self.embeddings.push_row(id as usize, &mut x) {
                    // full_ids admits only ids below vocab_rows, the table's row count.
                    return Err(RuntimeError::input(
                        "input_ids",
                        format!("token id {id} has no embedding row"),
                    ));
                }
            }
        }
        let b = prompts.len();
        let uniform = seq_lens.windows(2).all(|w| w[0] == w[1]);
        let first_tap = self.transformer.config().layers - self.cond_layers;
        let cond = if let (Some(t), true) = (trace.as_deref_mut(), uniform) {
            let l = seq_lens[0];
            t.set_i64("vlm_input_ids", vec![b, l], ids.concat());
            t.set("llm_inputs_embeds", vec![b, l, d], x.clone());
            let out = self.transformer.forward(
                x,
                &seq_lens,
                Taps {
                    first_layer: 0,
                    tail: None,
                },
                false,
            );
            for layer in &out.layers {
                t.push("llm_layer_outputs", &[b, l, d], layer);
            }
            let last_rows: Vec<Vec<f32>> = out.layers[first_tap..]
                .iter()
                .map(|layer| tail_rows(layer, &seq_lens, 1, d))
                .collect();
            interleave(&last_rows, b, d)
        } else {
            let taps = Taps {
                first_layer: first_tap,
                tail: Some(1),
            };
            // Passes of whole prompts, at most MAX_PASS_ROWS rows each (one prompt may be longer).
            let mut cond = Vec::with_capacity(b * self.cond_dim());
            let mut rest = x.as_slice();
            for pass in passes(&seq_lens, MAX_PASS_ROWS) {
                let rows: usize = seq_lens[pass.clone()].iter().sum();
                let (rows_x, tail) = rest.split_at(rows * d);
                rest = tail;
                let out =
                    self.transformer
                        .forward(rows_x.to_vec(), &seq_lens[pass.clone()], taps, false);
                cond.extend(interleave(&out.layers, pass.len(), d));
            }
            cond
        };
        record(&mut trace, |t| {
            t.set("conditioning", vec![b, 1, self.cond_dim()], cond.clone())
        });
        Ok(cond)
    }
}

/// Consecutive ranges of `lens` whose sums stay within `limit` (a single longer entry makes its
/// own range).
fn passes(lens: &[usize], limit: usize) -> Vec<std::ops::Range<usize>> {
    let mut out = Vec::new();
    let mut start = 0;
    while start < lens.len() {
        let mut end = start + 1;
        let mut rows = lens[start];
        while end < lens.len() && rows + lens[end] <= limit {
            rows += lens[end];
            end += 1;
        }
        out.push(start..end);
        start = end;
    }
    out
}

/// `[layer][request][dim]` → `[request][layer · dim]` (ascending layers per request).
fn interleave(layers: &[Vec<f32>], requests: usize, d: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(layers.len() * requests * d);
    for r in 0..requests {
        for layer in layers {
            out.extend_from_slice(&layer[r * d..(r + 1) * d]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::passes;

    #[test]
    fn passes_cover_every_prompt_in_order_within_the_limit() {
        assert_eq!(passes(&[560; 5], 2304), vec![0..4, 4..5]);
        assert_eq!(passes(&[3000, 10, 10, 2300], 2304), vec![0..1, 1..3, 3..4]);
        assert_eq!(passes(&[], 2304), Vec::<std::ops::Range<usize>>::new());
    }
}
