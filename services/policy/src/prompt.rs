//! The text path: chat template, `<image>` expansion, tokenization and the action token.
//!
//! What it owns: rendering the processor's chat template for one user message (one image entry
//! per image, then the instruction; `add_generation_prompt` false), the SmolVLM2 expansion of
//! each `<image>` into `<fake_token_around_image><global-img>` + image_seq_len × `<image>` +
//! `<fake_token_around_image>`, tokenization with the folder's `tokenizer.json`, and appending
//! the action token last. It does not touch pixels.
//!
//! In: a processor folder (tokenizer.json; chat_template.json, chat_template.jinja or
//! tokenizer_config.json's `chat_template`; optional processor_config.json), the number of
//! images and the instruction. Out: [`Prompt`]. Spec: foundry-vla.md §1.5, §5.4, §9 item 3.
//!
//! The template runs in minijinja configured like transformers' jinja environment
//! (`trim_blocks`, `lstrip_blocks`, loop controls, `raise_exception`, Python string methods).
//! Without any chat template the reference falls back to `"<image> " × n + text`; so does this.

use std::path::Path;

use serde::Serialize;

use crate::config::read_limited;
use crate::error::{PolicyError, Result};

/// SmolVLM2's image placeholder.
pub const IMAGE_TOKEN: &str = "<image>";
/// Wraps each image's tokens.
pub const FAKE_IMAGE_TOKEN: &str = "<fake_token_around_image>";
/// Marks the global (only, without splitting) tile.
pub const GLOBAL_IMAGE_TOKEN: &str = "<global-img>";

const MAX_PROCESSOR_FILE_BYTES: u64 = 64 << 20;

/// A compiled chat template plus the special-token strings it may reference.
#[derive(Debug)]
pub struct ChatTemplate {
    // Boxed: the environment is large and templates travel inside enums.
    env: Box<minijinja::Environment<'static>>,
    special: Vec<(String, String)>,
}

#[derive(Serialize)]
struct Content<'a> {
    #[serde(rename = "type")]
    kind: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    text: Option<&'a str>,
}

#[derive(Serialize)]
struct Message<'a> {
    role: &'static str,
    content: Vec<Content<'a>>,
}

impl ChatTemplate {
    /// Compiles a template source. `special` are variables such as `bos_token`.
    pub fn new(source: &str, special: Vec<(String, String)>) -> Result<Self> {
        let mut env = minijinja::Environment::new();
        env.set_trim_blocks(true);
        env.set_lstrip_blocks(true);
        env.set_unknown_method_callback(minijinja_contrib::pycompat::unknown_method_callback);
        env.add_function(
            "raise_exception",
            |msg: String| -> std::result::Result<String, minijinja::Error> {
                Err(minijinja::Error::new(
                    minijinja::ErrorKind::InvalidOperation,
                    msg,
                ))
            },
        );
        env.add_template_owned("chat", source.to_string())
            .map_err(|e| PolicyError::ChatTemplate {
                message: e.to_string(),
            })?;
        Ok(Self {
            env: Box::new(env),
            special,
        })
    }

    /// Renders one user message with `num_images` image entries then `instruction`.
    pub fn render(&self, num_images: usize, instruction: &str) -> Result<String> {
        let mut content: Vec<Content<'_>> = (0..num_images)
            .map(|_| Content {
                kind: "image",
                text: None,
            })
            .collect();
        content.push(Content {
            kind: "text",
            text: Some(instruction),
        });
        let messages = vec![Message {
            role: "user",
            content,
        }];
        let mut ctx = serde_json::Map::new();
        for (k, v) in &self.special {
            ctx.insert(k.clone(), serde_json::Value::String(v.clone()));
        }
        ctx.insert(
            "messages".into(),
            serde_json::to_value(&messages).unwrap_or_default(),
        );
        ctx.insert(
            "add_generation_prompt".into(),
            serde_json::Value::Bool(false),
        );
        let tmpl = self
            .env
            .get_template("chat")
            .map_err(|e| PolicyError::ChatTemplate {
                message: e.to_string(),
            })?;
        tmpl.render(&ctx).map_err(|e| PolicyError::ChatTemplate {
            message: format!("{e:#}"),
        })
    }

    /// Finds the template in a processor folder: chat_template.json, then chat_template.jinja,
    /// then tokenizer_config.json's `chat_template` (a string, or a list whose `default` entry
    /// is used). `None` when the folder has none.
    pub fn from_dir(dir: &Path) -> Result<Option<Self>> {
        let special = special_tokens(dir)?;
        let json = dir.join("chat_template.json");
        if json.exists() {
            let v = read_json(&json)?;
            let src = v
                .get("chat_template")
                .and_then(|t| t.as_str())
                .ok_or_else(|| PolicyError::Config {
                    file: json.display().to_string(),
                    message: "no string `chat_template` key".into(),
                })?;
            return Self::new(src, special).map(Some);
        }
        let jinja = dir.join("chat_template.jinja");
        if jinja.exists() {
            return Self::new(&read_limited(&jinja, MAX_PROCESSOR_FILE_BYTES)?, special).map(Some);
        }
        let tc = dir.join("tokenizer_config.json");
        if tc.exists() {
            let v = read_json(&tc)?;
            match v.get("chat_template") {
                Some(serde_json::Value::String(s)) => return Self::new(s, special).map(Some),
                Some(serde_json::Value::Array(list)) => {
                    let pick = list
                        .iter()
                        .find(|e| e.get("name").and_then(|n| n.as_str()) == Some("default"))
                        .and_then(|e| e.get("template"))
                        .and_then(|t| t.as_str());
                    if let Some(s) = pick {
                        return Self::new(s, special).map(Some);
                    }
                }
                _ => {}
            }
        }
        Ok(None)
    }
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = read_limited(path, MAX_PROCESSOR_FILE_BYTES)?;
    serde_json::from_str(&text).map_err(|e| PolicyError::Config {
        file: path.display().to_string(),
        message: e.to_string(),
    })
}

/// `bos_token`, `eos_token`, `pad_token`, `unk_token` from tokenizer_config.json, as strings or
/// `{content: ...}` objects.
fn special_tokens(dir: &Path) -> Result<Vec<(String, String)>> {
    let path = dir.join("tokenizer_config.json");
    if !path.exists() {
        return Ok(Vec::new());
    }
    let v = read_json(&path)?;
    let mut out = Vec::new();
    for key in ["bos_token", "eos_token", "pad_token", "unk_token"] {
        let s = match v.get(key) {
            Some(serde_json::Value::String(s)) => Some(s.clone()),
            Some(obj) => obj
                .get("content")
                .and_then(|c| c.as_str())
                .map(str::to_string),
            None => None,
        };
        if let Some(s) = s {
            out.push((key.to_string(), s));
        }
    }
    Ok(out)
}

/// The reference's `apply_chat_template`: the template when there is one, else the plain
/// `"<image> " × n + text` fallback.
pub fn render_prompt(
    template: Option<&ChatTemplate>,
    num_images: usize,
    instruction: &str,
) -> Result<String> {
    match template {
        Some(t) => t.render(num_images, instruction),
        None => Ok(format!(
            "{}{instruction}",
            format!("{IMAGE_TOKEN} ").repeat(num_images)
        )),
    }
}

/// Replaces each `<image>` with SmolVLM2's single-image block; the placeholder count must equal
/// `num_images`, as the HF processor requires.
pub fn expand_image_tokens(text: &str, num_images: usize, image_seq_len: usize) -> Result<String> {
    let placeholders = text.matches(IMAGE_TOKEN).count();
    if placeholders != num_images {
        return Err(PolicyError::ImagePlaceholderMismatch {
            token: IMAGE_TOKEN.into(),
            placeholders,
            images: num_images,
        });
    }
    let block = format!(
        "{FAKE_IMAGE_TOKEN}{GLOBAL_IMAGE_TOKEN}{}{FAKE_IMAGE_TOKEN}",
        IMAGE_TOKEN.repeat(image_seq_len)
    );
    Ok(text.replace(IMAGE_TOKEN, &block))
}

/// The tokenized prompt of one sample.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Prompt {
    /// The chat-templated text, before image expansion (the reference's `processor_text`).
    pub text: String,
    /// Token ids of the expanded text, with the action token appended last.
    pub input_ids: Vec<u32>,
    /// How many ids are `<image>`.
    pub image_token_count: usize,
}

/// Chat template + tokenizer + SmolVLM2 expansion of one processor folder.
#[derive(Debug)]
pub struct PromptProcessor {
    template: Option<ChatTemplate>,
    tokenizer: tokenizers::Tokenizer,
    image_seq_len: usize,
    image_token_id: u32,
    action_token_id: u32,
}

impl PromptProcessor {
    /// Loads a processor folder. `image_seq_len` comes from processor_config.json when present,
    /// else from `fallback_image_seq_len` (the data params' `img_num_tokens`). `action_token_id`
    /// defaults to the tokenizer's vocabulary size including added tokens, which is the base
    /// vocab size the backbone extends for SmolVLM2 (49280); pass the model config's value when
    /// known.
    pub fn from_dir(
        dir: &Path,
        fallback_image_seq_len: Option<usize>,
        action_token_id: Option<u32>,
    ) -> Result<Self> {
        let tok_path = dir.join("tokenizer.json");
        if !tok_path.exists() {
            return Err(PolicyError::MissingProcessorFile {
                dir: dir.to_path_buf(),
                file: "tokenizer.json".into(),
            });
        }
        let tok_text = read_limited(&tok_path, MAX_PROCESSOR_FILE_BYTES)?;
        let tokenizer = tokenizer_from_str(&tok_text)?;
        let pc = dir.join("processor_config.json");
        let from_file = if pc.exists() {
            read_json(&pc)?
                .get("image_seq_len")
                .and_then(|v| v.as_u64())
                .map(|n| n as usize)
        } else {
            None
        };
        let image_seq_len = from_file.or(fallback_image_seq_len).ok_or_else(|| PolicyError::MissingProcessorFile {
            dir: dir.to_path_buf(),
            file: "processor_config.json with image_seq_len (or img_num_tokens in the data params)".into(),
        })?;
        Self::new(
            ChatTemplate::from_dir(dir)?,
            tokenizer,
            image_seq_len,
            action_token_id,
        )
    }

    /// Assembles a processor from parts.
    pub fn new(
        template: Option<ChatTemplate>,
        tokenizer: tokenizers::Tokenizer,
        image_seq_len: usize,
        action_token_id: Option<u32>,
    ) -> Result<Self> {
        let id = |t: &str| {
            tokenizer
                .token_to_id(t)
                .ok_or_else(|| PolicyError::MissingSpecialToken { token: t.into() })
        };
        let image_token_id = id(IMAGE_TOKEN)?;
        id(FAKE_IMAGE_TOKEN)?;
        id(GLOBAL_IMAGE_TOKEN)?;
        let action_token_id = action_token_id.unwrap_or(tokenizer.get_vocab_size(true) as u32);
        Ok(Self {
            template,
            tokenizer,
            image_seq_len,
            image_token_id,
            action_token_id,
        })
    }

    /// Image tokens per image.
    pub fn image_seq_len(&self) -> usize {
        self.image_seq_len
    }

    /// The id appended last.
    pub fn action_token_id(&self) -> u32 {
        self.action_token_id
    }

    /// The id of the `<image>` placeholder.
    pub fn image_token_id(&self) -> u32 {
        self.image_token_id
    }

    /// The tokenizer's vocabulary size, added tokens included.
    pub fn vocab_size(&self) -> usize {
        self.tokenizer.get_vocab_size(true)
    }

    /// The chat template, if the folder has one.
    pub fn template(&self) -> Option<&ChatTemplate> {
        self.template.as_ref()
    }

    /// Builds the prompt for `num_images` images and `instruction`.
    pub fn build(&self, num_images: usize, instruction: &str) -> Result<Prompt> {
        let text = render_prompt(self.template.as_ref(), num_images, instruction)?;
        self.tokenize(text, num_images)
    }

    /// Expands and tokenizes an already rendered text.
    pub fn tokenize(&self, text: String, num_images: usize) -> Result<Prompt> {
        let expanded = expand_image_tokens(&text, num_images, self.image_seq_len)?;
        let enc = self
            .tokenizer
            .encode(expanded.as_str(), true)
            .map_err(|e| PolicyError::Tokenizer {
                message: e.to_string(),
            })?;
        let mut input_ids = enc.get_ids().to_vec();
        let image_token_count = input_ids
            .iter()
            .filter(|&&i| i == self.image_token_id)
            .count();
        if image_token_count != num_images * self.image_seq_len {
            return Err(PolicyError::ImagePlaceholderMismatch {
                token: format!("{IMAGE_TOKEN} (id {})", self.image_token_id),
                placeholders: image_token_count,
                images: num_images * self.image_seq_len,
            });
        }
        input_ids.push(self.action_token_id);
        Ok(Prompt {
            text,
            input_ids,
            image_token_count,
        })
    }
}

/// Parses tokenizer.json text.
pub fn tokenizer_from_str(text: &str) -> Result<tokenizers::Tokenizer> {
    text.parse::<tokenizers::Tokenizer>()
        .map_err(|e| PolicyError::Tokenizer {
            message: e.to_string(),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fallback_prompt_matches_the_reference() {
        assert_eq!(render_prompt(None, 2, "go").unwrap(), "<image> <image> go");
    }

    #[test]
    fn expansion_counts_placeholders() {
        let s = expand_image_tokens("a<image>b", 1, 2).unwrap();
        assert_eq!(
            s,
            "a<fake_token_around_image><global-img><image><image><fake_token_around_image>b"
        );
        assert!(matches!(
            expand_image_tokens("<image>", 2, 2),
            Err(PolicyError::ImagePlaceholderMismatch {
                placeholders: 1,
                images: 2,
                ..
            })
        ));
    }
}
