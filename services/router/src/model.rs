//! What the router knows about each served model: its pipeline of stages, which request tensors
//! each stage consumes, what each stage must give back, and the geometry requests are checked
//! against.
//!
//! A [`ModelSpec`] is built once at start-up from the model folder's configuration files only
//! (never its weights: the router computes nothing). The family is recognised from the files in
//! the folder:
//!
//! - **Foundry-VLA** (`config.yaml` + `vlm_config_model.yaml`, read by
//!   [`FoundryVlaConfig::from_dir`]): pipeline `[vision, llm, flow]`. Vision takes `images` and
//!   gives `image_tokens` `[N · tokens_per_image, llm_dim]`; llm takes `input_ids` and
//!   `image_tokens` and gives `conditioning` `[k · llm_dim]`; flow takes `conditioning`,
//!   `proprio`, `past_actions` and the optional `past_mask` and `noise`, draws its noise from the
//!   item's seed otherwise, and gives `actions` `[T, A]` (mesh.md, "Data flow").
//! - **VAT** (`config.json`, read by [`VatConfig::from_dir`] together with the optional
//!   `eval_config.yaml` that names the LIBERO suite): pipeline `[vat]`, the whole model as one
//!   stage. It takes `images` `[cameras, 3, img_size, img_size]` plus the request's task (a
//!   `task_id`, or an `instruction` the router resolves in the suite's table, see
//!   [`crate::validation`]) and gives `actions` `[chunk, 7]` f32 **un-normalised**: the
//!   dataset-unit actions the authors' `VATModel` returns, gripper column still in the dataset
//!   convention (≈0 close, ≈1 open), so a LIBERO client applies only `−sign(2g − 1)` itself.
//!   (Foundry-VLA's reply stays normalised, in the space of its request's `past_actions`; a VAT
//!   robot sends no actions and holds no statistics, so it gets the units it executes.)
//!
//! A folder with neither layout is refused at start-up with the reason.
//!
//! Every tensor a request carries is consumed by exactly one stage, so the router moves tensors
//! from the request into the batch instead of copying them, and frees camera images as soon as
//! the vision stage has run.

use std::path::Path;

use vla_mesh_protocol::messages::tensor_names as names;
use vla_mesh_protocol::{DType, Stage, WireTensor};
use vla_runtime::models::foundry_vla::FoundryVlaConfig;
use vla_runtime::models::vat::{TaskTable, VatConfig};

use crate::RouterError;

/// One input tensor of a stage, taken from the request (or from an earlier stage's output).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StageInput {
    /// Tensor name, without the `"<item>/"` prefix.
    pub name: &'static str,
    /// Whether every item must carry it (optional inputs, like `noise`, may be absent).
    pub required: bool,
}

/// One output tensor a stage must give back per item: name, dtype and exact shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StageOutput {
    /// Tensor name, without the `"<item>/"` prefix.
    pub name: &'static str,
    /// The only dtype accepted.
    pub dtype: DType,
    /// The exact shape.
    pub shape: Vec<usize>,
}

/// One stage of a model's pipeline, as the router drives it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StageSpec {
    /// Which stage service runs it.
    pub stage: Stage,
    /// Tensors moved from the request into this stage's batch items.
    pub inputs: Vec<StageInput>,
    /// Tensors every successful item must come back with.
    pub outputs: Vec<StageOutput>,
    /// Whether this stage draws the sampler's initial noise, so its batch items carry the
    /// request's `noise_seed`.
    pub draws_noise: bool,
}

/// The Foundry-VLA geometry requests are validated against (all from the config files).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FoundryVlaRules {
    /// Images per request (`data.image_names`), timestep-major then camera.
    pub images: usize,
    /// The ViT's square input size; other sizes are resized by the vision stage.
    pub img_size: usize,
    /// Image tokens per image after the pixel shuffle.
    pub tokens_per_image: usize,
    /// Id of the `<image>` placeholder.
    pub image_token_id: i64,
    /// Base vocabulary size; valid prompt ids are `0..base_vocab` (the action token, id
    /// `base_vocab`, is appended by the llm stage and must not be sent).
    pub base_vocab: usize,
    /// LLM width.
    pub llm_dim: usize,
    /// Conditioning width `k · llm_dim`.
    pub cond_dim: usize,
    /// Past timesteps.
    pub past: usize,
    /// Proprioception width.
    pub proprio_dim: usize,
    /// Action width.
    pub action_dim: usize,
    /// Action window `past + 1 + future`.
    pub horizon: usize,
}

impl FoundryVlaRules {
    /// The rules of a resolved config.
    pub fn from_config(cfg: &FoundryVlaConfig) -> Self {
        FoundryVlaRules {
            images: cfg.images_per_sample,
            img_size: cfg.vit.img_size,
            tokens_per_image: cfg.vit.tokens_per_image(),
            image_token_id: cfg.image_token_id,
            base_vocab: cfg.base_vocab,
            llm_dim: cfg.llm.dim,
            cond_dim: cfg.cond_dim(),
            past: cfg.past,
            proprio_dim: cfg.proprio_dim,
            action_dim: cfg.action_dim,
            horizon: cfg.horizon(),
        }
    }
}

/// The VAT geometry and task table requests are validated against (all from `config.json` and
/// `eval_config.yaml`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VatRules {
    /// Cameras per request, in the checkpoint's order (agentview, then wrist).
    pub cameras: usize,
    /// The only image side accepted (the reference resizes with PIL, which the mesh cannot
    /// reproduce, so robots send the model's size).
    pub img_size: usize,
    /// Rows of the task embedding: valid task ids are `0..num_tasks`.
    pub num_tasks: usize,
    /// Action steps per chunk.
    pub chunk: usize,
    /// Action width per step (the head's output, 7).
    pub action_dim: usize,
    /// The LIBERO suite of `eval_config.yaml`, when named.
    pub suite: Option<String>,
    /// The suite's instruction table, when it has one; without it only task ids are accepted.
    pub tasks: Option<TaskTable>,
}

impl VatRules {
    /// The rules of a resolved config.
    pub fn from_config(cfg: &VatConfig) -> Self {
        VatRules {
            cameras: cfg.cameras,
            img_size: cfg.img_size,
            num_tasks: cfg.num_tasks,
            chunk: cfg.chunk,
            action_dim: cfg.head_out,
            suite: cfg.task_suite.clone(),
            tasks: cfg.task_suite.as_deref().and_then(TaskTable::for_suite),
        }
    }
}

/// The model families the router can serve.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelFamily {
    /// TRI's Foundry-VLA: vision → llm → flow.
    FoundryVla(FoundryVlaRules),
    /// VAT, the Vision Action Transformer: one fused `vat` stage.
    Vat(VatRules),
}

/// Everything the router needs to serve one model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelSpec {
    /// The model id robots name in their key expression (`vla/<fleet>/infer/<id>`).
    pub id: String,
    /// The family, with its request rules.
    pub family: ModelFamily,
    /// The stages in pipeline order.
    pub stages: Vec<StageSpec>,
}

impl ModelSpec {
    /// Reads the model folder's configuration (never its weights) and builds the spec.
    pub fn from_dir(id: &str, dir: &Path) -> Result<Self, RouterError> {
        if dir.join("config.yaml").is_file() && dir.join("vlm_config_model.yaml").is_file() {
            let cfg =
                FoundryVlaConfig::from_dir(dir).map_err(|source| RouterError::ModelConfig {
                    id: id.to_owned(),
                    dir: dir.to_owned(),
                    source: Box::new(source),
                })?;
            return Ok(Self::foundry_vla(id, &cfg));
        }
        if dir.join("config.json").is_file() {
            let cfg = VatConfig::from_dir(dir).map_err(|source| RouterError::ModelConfig {
                id: id.to_owned(),
                dir: dir.to_owned(),
                source: Box::new(source),
            })?;
            return Ok(Self::vat(id, &cfg));
        }
        let reason = if !dir.is_dir() {
            "it is not a directory"
        } else {
            "it has neither config.yaml + vlm_config_model.yaml (Foundry-VLA) nor config.json (VAT)"
        };
        Err(RouterError::UnsupportedModel {
            id: id.to_owned(),
            dir: dir.to_owned(),
            reason,
        })
    }

    /// The spec of a Foundry-VLA model with the given config.
    pub fn foundry_vla(id: &str, cfg: &FoundryVlaConfig) -> Self {
        let rules = FoundryVlaRules::from_config(cfg);
        let input = |name, required| StageInput { name, required };
        let f32_out = |name, shape| StageOutput {
            name,
            dtype: DType::F32,
            shape,
        };
        let stages = vec![
            StageSpec {
                stage: Stage::Vision,
                inputs: vec![input(names::IMAGES, true)],
                outputs: vec![f32_out(
                    names::IMAGE_TOKENS,
                    vec![rules.images * rules.tokens_per_image, rules.llm_dim],
                )],
                draws_noise: false,
            },
            StageSpec {
                stage: Stage::Llm,
                inputs: vec![
                    input(names::INPUT_IDS, true),
                    input(names::IMAGE_TOKENS, true),
                ],
                outputs: vec![f32_out(names::CONDITIONING, vec![rules.cond_dim])],
                draws_noise: false,
            },
            StageSpec {
                stage: Stage::Flow,
                inputs: vec![
                    input(names::CONDITIONING, true),
                    input(names::PROPRIO, true),
                    input(names::PAST_ACTIONS, true),
                    input(names::PAST_MASK, false),
                    input(names::NOISE, false),
                ],
                outputs: vec![f32_out(
                    names::ACTIONS,
                    vec![rules.horizon, rules.action_dim],
                )],
                draws_noise: true,
            },
        ];
        ModelSpec {
            id: id.to_owned(),
            family: ModelFamily::FoundryVla(rules),
            stages,
        }
    }

    /// The spec of a VAT model with the given config: the one stage `vat`, `images` in,
    /// un-normalised `actions` `[chunk, 7]` out.
    pub fn vat(id: &str, cfg: &VatConfig) -> Self {
        let rules = VatRules::from_config(cfg);
        let stages = vec![StageSpec {
            stage: Stage::Vat,
            inputs: vec![StageInput {
                name: names::IMAGES,
                required: true,
            }],
            outputs: vec![StageOutput {
                name: names::ACTIONS,
                dtype: DType::F32,
                shape: vec![rules.chunk, rules.action_dim],
            }],
            draws_noise: false,
        }];
        ModelSpec {
            id: id.to_owned(),
            family: ModelFamily::Vat(rules),
            stages,
        }
    }

    /// The stages in pipeline order.
    pub fn pipeline(&self) -> Vec<Stage> {
        self.stages.iter().map(|s| s.stage).collect()
    }

    /// The name of the tensor the last stage returns to the robot.
    pub fn result_tensor(&self) -> &'static str {
        names::ACTIONS
    }
}

impl StageSpec {
    /// Checks one item's outputs from a worker: exactly the declared tensors, each with the
    /// declared dtype and shape. Returns the outputs in declaration order.
    pub fn check_outputs(&self, mut tensors: Vec<WireTensor>) -> Result<Vec<WireTensor>, String> {
        let mut out = Vec::with_capacity(self.outputs.len());
        for spec in &self.outputs {
            let Some(pos) = tensors.iter().position(|t| t.name == spec.name) else {
                return Err(format!(
                    "{} stage returned no {:?} tensor",
                    self.stage, spec.name
                ));
            };
            let tensor = tensors.swap_remove(pos);
            if tensor.dtype != spec.dtype || tensor.shape != spec.shape {
                return Err(format!(
                    "{} stage returned {:?} as {} {:?}, expected {} {:?}",
                    self.stage, spec.name, tensor.dtype, tensor.shape, spec.dtype, spec.shape
                ));
            }
            if let Err(err) = tensor.validate() {
                return Err(format!("{} stage returned a bad tensor: {err}", self.stage));
            }
            out.push(tensor);
        }
        if let Some(extra) = tensors.first() {
            return Err(format!(
                "{} stage returned an unexpected tensor {:?}",
                self.stage, extra.name
            ));
        }
        Ok(out)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use std::path::PathBuf;

    use super::*;

    /// The golden fixture folder, or `None` (after a notice) when it is absent outside CI.
    pub(crate) fn golden_dir() -> Option<PathBuf> {
        let base = std::env::var_os("VLA_GOLDEN_DIR").map_or_else(
            || PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/golden"),
            PathBuf::from,
        );
        if base.is_dir() {
            return Some(base);
        }
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "golden fixtures missing at {} (set VLA_GOLDEN_DIR)",
            base.display()
        );
        eprintln!(
            "notice: golden fixtures not found at {}; skipping",
            base.display()
        );
        None
    }

    pub(crate) fn tiny_spec() -> Option<ModelSpec> {
        let dir = golden_dir()?.join("tiny_add_causal");
        Some(ModelSpec::from_dir("tiny", &dir).expect("tiny_add_causal config"))
    }

    #[test]
    fn foundry_vla_folder_gives_the_three_stage_pipeline_with_its_geometry() {
        let Some(spec) = tiny_spec() else { return };
        assert_eq!(spec.pipeline(), [Stage::Vision, Stage::Llm, Stage::Flow]);
        let ModelFamily::FoundryVla(rules) = &spec.family else {
            panic!("tiny_add_causal is a Foundry-VLA folder: {spec:?}")
        };
        // tiny_add_causal: 8 images of 56², 4 tokens each, LLM 64 wide, last 4 layers,
        // action 20, proprio 18, past 2 / future 8.
        assert_eq!(
            (rules.images, rules.img_size, rules.tokens_per_image),
            (8, 56, 4)
        );
        assert_eq!((rules.llm_dim, rules.cond_dim), (64, 256));
        assert_eq!(
            (
                rules.past,
                rules.proprio_dim,
                rules.action_dim,
                rules.horizon
            ),
            (2, 18, 20, 11)
        );
        assert_eq!((rules.image_token_id, rules.base_vocab), (256, 300));
        assert_eq!(spec.stages[0].outputs[0].shape, [32, 64]);
        assert_eq!(spec.stages[2].outputs[0].shape, [11, 20]);
        assert!(spec.stages[2].draws_noise && !spec.stages[0].draws_noise);
    }

    pub(crate) fn vat_spec() -> Option<ModelSpec> {
        let dir = golden_dir()?.join("vat_tiny");
        Some(ModelSpec::from_dir("vat", &dir).expect("vat_tiny config"))
    }

    #[test]
    fn vat_folder_gives_the_one_stage_pipeline_with_its_geometry_and_task_table() {
        let Some(spec) = vat_spec() else { return };
        assert_eq!(spec.pipeline(), [Stage::Vat]);
        let ModelFamily::Vat(rules) = &spec.family else {
            panic!("vat_tiny is a VAT folder: {spec:?}")
        };
        // vat_tiny: 2 cameras of 224², 30 task rows, chunk 4 × 7, suite libero_spatial.
        assert_eq!(
            (rules.cameras, rules.img_size, rules.num_tasks),
            (2, 224, 30)
        );
        assert_eq!((rules.chunk, rules.action_dim), (4, 7));
        assert_eq!(rules.suite.as_deref(), Some("libero_spatial"));
        assert_eq!(rules.tasks.as_ref().map(TaskTable::len), Some(10));
        let stage = &spec.stages[0];
        assert_eq!(stage.inputs.len(), 1);
        assert_eq!(stage.inputs[0].name, "images");
        assert_eq!(stage.outputs[0].shape, [4, 7]);
        assert!(!stage.draws_noise);
        assert_eq!(spec.result_tensor(), "actions");
    }

    #[test]
    fn folders_of_no_known_family_are_refused_with_the_reason() {
        let Some(golden) = golden_dir() else { return };
        match ModelSpec::from_dir("x", &golden.join("no-such-model")) {
            Err(RouterError::UnsupportedModel { reason, .. }) => {
                assert!(reason.contains("not a directory"), "{reason}")
            }
            other => panic!("expected UnsupportedModel, got {other:?}"),
        }
        let empty = std::env::temp_dir().join(format!("vla-router-empty-{}", std::process::id()));
        std::fs::create_dir_all(&empty).unwrap();
        let result = ModelSpec::from_dir("x", &empty);
        std::fs::remove_dir_all(&empty).ok();
        match result {
            Err(RouterError::UnsupportedModel { reason, .. }) => {
                assert!(reason.contains("config.json (VAT)"), "{reason}")
            }
            other => panic!("expected UnsupportedModel, got {other:?}"),
        }
    }

    #[test]
    fn a_broken_vat_config_is_a_model_config_error_naming_the_field() {
        let Some(golden) = golden_dir() else { return };
        let dir = std::env::temp_dir().join(format!("vla-router-badvat-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let text = std::fs::read_to_string(golden.join("vat_tiny/config.json")).unwrap();
        let mut json: serde_json::Value = serde_json::from_str(&text).unwrap();
        json["model"]["num_cameras"] = serde_json::json!(4);
        std::fs::write(dir.join("config.json"), json.to_string()).unwrap();
        let result = ModelSpec::from_dir("bad", &dir);
        std::fs::remove_dir_all(&dir).ok();
        match result {
            Err(err @ RouterError::ModelConfig { .. }) => {
                assert!(err.to_string().contains("model.num_cameras"), "{err}")
            }
            other => panic!("expected ModelConfig, got {other:?}"),
        }
    }

    #[test]
    fn stage_outputs_are_checked_by_name_dtype_and_shape() {
        let Some(spec) = tiny_spec() else { return };
        let flow = &spec.stages[2];
        let good = WireTensor::from_f32("actions", vec![11, 20], &[0.0; 220]).unwrap();
        let checked = flow.check_outputs(vec![good.clone()]).unwrap();
        assert_eq!(checked.len(), 1);
        assert_eq!(checked[0], good);
        let short = WireTensor::from_f32("actions", vec![10, 20], &[0.0; 200]).unwrap();
        let err = flow.check_outputs(vec![short]).unwrap_err();
        assert!(
            err.contains("[10, 20]") && err.contains("[11, 20]"),
            "{err}"
        );
        let err = flow.check_outputs(vec![]).unwrap_err();
        assert!(err.contains("no \"actions\""), "{err}");
        let extra = WireTensor::from_f32("junk", vec![1], &[0.0]).unwrap();
        assert!(flow
            .check_outputs(vec![good, extra])
            .unwrap_err()
            .contains("unexpected"));
    }
}
