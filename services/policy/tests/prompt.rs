//! The text path with a tiny WordLevel tokenizer and a SmolVLM2-style chat template written by
//! the test: exact ids, image-token count, action token last, and typed errors for placeholder
//! mismatches, missing files and missing special tokens.

use std::path::PathBuf;

use vla_policy::prompt::{render_prompt, ChatTemplate, PromptProcessor};
use vla_policy::PolicyError;

const VOCAB: [&str; 12] = [
    "<unk>",
    "User",
    ":",
    "pick",
    "up",
    "<image>",
    "<fake_token_around_image>",
    "<global-img>",
    "<|im_start|>",
    "<end_of_utterance>",
    "the",
    "cup",
];

const SPECIAL: [usize; 6] = [0, 5, 6, 7, 8, 9];

/// SmolVLM2's template shape: role capitalized, ':' directly before images, `<image>` per image
/// entry, the text, `<end_of_utterance>`.
const TEMPLATE: &str = "<|im_start|>{% for message in messages %}{{message['role'] | capitalize}}{% if message['content'][0]['type'] == 'image' %}{{':'}}{% else %}{{': '}}{% endif %}{% for line in message['content'] %}{% if line['type'] == 'text' %}{{line['text']}}{% elif line['type'] == 'image' %}{{ '<image>' }}{% endif %}{% endfor %}<end_of_utterance>\n{% endfor %}{% if add_generation_prompt %}{{ 'Assistant:' }}{% endif %}";

fn tokenizer_json(skip: Option<&str>) -> String {
    let vocab: serde_json::Map<String, serde_json::Value> = VOCAB
        .iter()
        .enumerate()
        .filter(|(_, t)| Some(**t) != skip)
        .map(|(i, t)| (t.to_string(), serde_json::json!(i)))
        .collect();
    let added: Vec<serde_json::Value> = SPECIAL
        .iter()
        .filter(|&&i| Some(VOCAB[i]) != skip)
        .map(|&i| {
            serde_json::json!({"id": i, "content": VOCAB[i], "single_word": false, "lstrip": false,
                               "rstrip": false, "normalized": false, "special": true})
        })
        .collect();
    serde_json::json!({
        "version": "1.0", "truncation": null, "padding": null, "added_tokens": added,
        "normalizer": null, "pre_tokenizer": {"type": "Whitespace"}, "post_processor": null, "decoder": null,
        "model": {"type": "WordLevel", "vocab": vocab, "unk_token": "<unk>"}
    })
    .to_string()
}

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> Self {
        let p =
            std::env::temp_dir().join(format!("vla-policy-prompt-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Self(p)
    }
    fn write(&self, name: &str, text: &str) {
        std::fs::write(self.0.join(name), text).unwrap();
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn processor_dir(tag: &str) -> TempDir {
    let d = TempDir::new(tag);
    d.write("tokenizer.json", &tokenizer_json(None));
    d.write(
        "chat_template.json",
        &serde_json::json!({ "chat_template": TEMPLATE }).to_string(),
    );
    d.write(
        "processor_config.json",
        r#"{"image_seq_len": 4, "processor_class": "SmolVLMProcessor"}"#,
    );
    d
}

#[test]
fn prompt_ids_are_exact_with_images_expanded_and_the_action_token_last() {
    let d = processor_dir("exact");
    let p = PromptProcessor::from_dir(&d.0, Some(64), None).unwrap();
    assert_eq!(
        p.image_seq_len(),
        4,
        "processor_config.json wins over img_num_tokens"
    );
    let prompt = p.build(2, "pick up the cup").unwrap();
    assert_eq!(
        prompt.text,
        "<|im_start|>User:<image><image>pick up the cup<end_of_utterance>\n"
    );
    let image_block = [6, 7, 5, 5, 5, 5, 6];
    let mut want = vec![8, 1, 2];
    want.extend(image_block);
    want.extend(image_block);
    want.extend([3, 4, 10, 11, 9]);
    want.push(12); // base vocab size: the action token
    assert_eq!(prompt.input_ids, want);
    assert_eq!(prompt.image_token_count, 8);
    assert_eq!(*prompt.input_ids.last().unwrap(), p.action_token_id());

    let p = PromptProcessor::from_dir(&d.0, None, Some(49280)).unwrap();
    assert_eq!(*p.build(1, "cup").unwrap().input_ids.last().unwrap(), 49280);
}

#[test]
fn placeholder_image_mismatch_is_a_typed_error() {
    let d = processor_dir("mismatch");
    let p = PromptProcessor::from_dir(&d.0, None, None).unwrap();
    let err = p
        .tokenize("<image> pick up the cup".to_string(), 3)
        .unwrap_err();
    assert!(
        matches!(
            err,
            PolicyError::ImagePlaceholderMismatch {
                placeholders: 1,
                images: 3,
                ..
            }
        ),
        "{err}"
    );
    let err = p.tokenize("pick up the cup".to_string(), 1).unwrap_err();
    assert!(matches!(
        err,
        PolicyError::ImagePlaceholderMismatch {
            placeholders: 0,
            images: 1,
            ..
        }
    ));
}

#[test]
fn missing_processor_files_are_named() {
    let d = TempDir::new("missing");
    let err = PromptProcessor::from_dir(&d.0, Some(4), None).unwrap_err();
    assert!(
        matches!(err, PolicyError::MissingProcessorFile { ref file, .. } if file == "tokenizer.json"),
        "{err}"
    );
    d.write("tokenizer.json", &tokenizer_json(None));
    // Without processor_config.json or img_num_tokens the image length is unknown.
    let err = PromptProcessor::from_dir(&d.0, None, None).unwrap_err();
    assert!(err.to_string().contains("image_seq_len"), "{err}");
    let err = vla_policy::SmolVlmImageConfig::from_dir(&d.0).unwrap_err();
    assert!(
        matches!(err, PolicyError::MissingProcessorFile { ref file, .. } if file == "preprocessor_config.json")
    );
}

#[test]
fn a_tokenizer_without_the_smolvlm_tokens_is_refused() {
    let d = TempDir::new("nospecial");
    d.write("tokenizer.json", &tokenizer_json(Some("<global-img>")));
    let err = PromptProcessor::from_dir(&d.0, Some(4), None).unwrap_err();
    assert!(
        matches!(err, PolicyError::MissingSpecialToken { ref token } if token == "<global-img>"),
        "{err}"
    );
}

#[test]
fn template_falls_back_to_tokenizer_config_then_to_plain_text() {
    let d = TempDir::new("fallback");
    d.write("tokenizer.json", &tokenizer_json(None));
    let tc = serde_json::json!({"bos_token": {"content": "<|im_start|>"}, "chat_template":
        "{{ bos_token }}{% for m in messages %}\n{% for c in m.content %}\n{% if c.type == 'image' %}<image>{% else %}{{ c.text.strip() }}{% endif %}\n{% endfor %}\n{% endfor %}"});
    d.write("tokenizer_config.json", &tc.to_string());
    let t = ChatTemplate::from_dir(&d.0)
        .unwrap()
        .expect("template from tokenizer_config.json");
    // trim_blocks/lstrip_blocks as in transformers: block lines leave no newlines behind.
    assert_eq!(t.render(1, "  pick  ").unwrap(), "<|im_start|><image>pick");
    let p = PromptProcessor::from_dir(&d.0, Some(2), None).unwrap();
    assert_eq!(
        p.build(1, "cup").unwrap().input_ids,
        vec![8, 6, 7, 5, 5, 6, 11, 12]
    );

    assert_eq!(
        render_prompt(None, 2, "pick up").unwrap(),
        "<image> <image> pick up"
    );
    let plain = TempDir::new("plain");
    plain.write("tokenizer.json", &tokenizer_json(None));
    assert!(ChatTemplate::from_dir(&plain.0).unwrap().is_none());
    let p = PromptProcessor::from_dir(&plain.0, Some(1), None).unwrap();
    assert_eq!(
        p.build(1, "cup").unwrap().input_ids,
        vec![6, 7, 5, 6, 11, 12]
    );
}

#[test]
fn template_errors_are_typed() {
    let err = ChatTemplate::new("{% for %}", vec![]).unwrap_err();
    assert!(matches!(err, PolicyError::ChatTemplate { .. }));
    let t = ChatTemplate::new("{{ raise_exception('no system role') }}", vec![]).unwrap();
    let err = t.render(0, "x").unwrap_err();
    assert!(
        matches!(err, PolicyError::ChatTemplate { ref message } if message.contains("no system role")),
        "{err}"
    );
}
