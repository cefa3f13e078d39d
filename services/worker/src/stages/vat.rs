//! The vat stage: the whole VAT model (shared/spec/vat.md) as one stage, cameras and a task in,
//! an action chunk out.
//!
//! In, per item:
//! - tensor `images` `[cameras, 3, img_size, img_size]` (f32, bf16 or f16 on the wire; every value
//!   finite), cameras in the checkpoint's order (agentview, then wrist), each pixel already
//!   normalised as the model's image transform says, `((x / 255) − mean) / std` with the mean
//!   and std of `config.json → image_transform` (what `VatModel::pixels_from_rgb8` computes).
//!   Only the model's own size is accepted: the reference resizes other sizes with PIL's
//!   antialiased bicubic, which a server cannot reproduce bit for bit (spec §12);
//! - the task, from the [`BatchItem`]: `task_id` (a row of the task embedding, `0..num_tasks`)
//!   or, when it is absent, `instruction`, looked up by exact match in the table of the folder's
//!   LIBERO suite (spec §2). When both are given and the suite has a table, they must name the
//!   same task, so a client bug never silently runs another task's policy. An item with
//!   neither, an id out of range or an unknown instruction is refused `invalid_request`,
//!   naming the value.
//!
//! Out, per item: `actions` `[chunk, 7]` f32, **un-normalised**: the head's BOUNDS_Q99 output
//! mapped back to the dataset's units with `dataset_statistics.json` (spec §9), which is what the
//! authors' `VATModel` returns to its client. The gripper column stays in the dataset convention
//! (≈0 close, ≈1 open); the LIBERO env mapping `−sign(2g − 1)` is the robot's own step
//! (`VatModel::env_actions` computes it), because it is lossy and specific to the env. Unlike
//! Foundry-VLA, whose mesh returns normalised actions in the space of the request's
//! `past_actions`, a VAT robot sends no actions and has no statistics, so the mesh answers in
//! the units the robot executes. The f64 un-normalisation of the runtime is rounded to f32 for
//! the wire (the reference's f64 agrees with an f32 port to about 1e-7 relative anyway).
//!
//! FiLM is folded at load ([`LoadOptions::fold_film`]): each block's FiLM MLP becomes a
//! `(γ, β)` table per task id, bitwise the same results with a third less backbone weight
//! resident. One forward runs the packed batch; a sample's numbers do not depend on its
//! neighbours.

use vla_mesh_protocol::messages::tensor_names::{ACTIONS, IMAGES};
use vla_mesh_protocol::{BatchItem, Stage as StageKind, WireTensor};
use vla_runtime::models::vat::{self, LoadOptions, TaskTable, VatConfig, VatInput, VatModel};
use vla_runtime::RuntimeError;

use vla_runtime::precision::{KernelKind, Precision};

use super::{compute_error, expect_rank, finite_f32, invalid, output_f32, ItemTensors, Stage};
use crate::{WorkerConfig, WorkerError};

/// The loaded VAT model, FiLM folded, with its statistics.
pub struct Vat {
    model: VatModel,
}

/// One item's checked images and resolved task id.
#[derive(Debug)]
pub struct VatItem {
    pixels: Vec<f32>,
    task_id: u32,
}

impl Stage for Vat {
    const KIND: StageKind = StageKind::Vat;
    const ACCEPTS: &'static str = "`images` (plus the item's task_id or instruction)";
    type Input = VatItem;

    fn load(config: &WorkerConfig) -> Result<Self, WorkerError> {
        let options = LoadOptions { fold_film: true };
        let model = VatModel::load_with_precision(&config.model_dir, options, config.precision)
            .map_err(|source| WorkerError::Load {
                stage: config.stage,
                dir: config.model_dir.clone(),
                source,
            })?;
        if model.statistics().is_none() {
            return Err(WorkerError::Internal(
                "the VAT model loaded without statistics, so it cannot un-normalise".into(),
            ));
        }
        Ok(Vat { model })
    }

    fn describe(&self) -> String {
        let c = self.model.config();
        let stats = self.model.statistics().map_or("?", |s| s.key.as_str());
        format!(
            "{} cameras of 3×{}×{} + a task id (0..{}, suite {}) → un-normalised actions [{}, {}] \
             with `{stats}` statistics; {} of {} blocks run, FiLM folded",
            c.cameras,
            c.img_size,
            c.img_size,
            c.num_tasks,
            c.task_suite.as_deref().unwrap_or("none"),
            c.chunk,
            c.head_out,
            c.depth_run,
            c.depth_built
        )
    }

    fn precision(&self) -> Precision {
        self.model.precision()
    }

    fn kernel(&self) -> Option<KernelKind> {
        self.model.kernel()
    }

    fn weights_file(config: &WorkerConfig) -> std::path::PathBuf {
        vat::weights_path(&config.model_dir)
    }

    fn validate(&self, item: &BatchItem, mut t: ItemTensors) -> Result<VatItem, WorkerError> {
        let index = t.item();
        let c = self.model.config();
        let images = t.required(IMAGES)?;
        t.finish::<Self>()?;
        expect_rank(index, &images, 4)?;
        let want = [c.cameras, 3, c.img_size, c.img_size];
        if images.shape != want {
            return Err(invalid(
                index,
                IMAGES,
                format!(
                    "expected shape {want:?} ({} cameras at the model's {}×{}; resize before \
                     sending), got {:?}",
                    c.cameras, c.img_size, c.img_size, images.shape
                ),
            ));
        }
        let task_id = resolve_task(
            c,
            self.model.task_table(),
            item.task_id,
            item.instruction.as_deref(),
        )
        .map_err(|(field, message)| WorkerError::InvalidField {
            item: index,
            field,
            message,
        })?;
        Ok(VatItem {
            pixels: finite_f32(index, &images)?,
            task_id,
        })
    }

    fn item_flop(&self, _: &VatItem) -> f64 {
        self.model
            .config()
            .work(1, !self.model.film_folded())
            .flops()
    }

    fn compute(&self, inputs: &[VatItem]) -> Result<Vec<Vec<WireTensor>>, WorkerError> {
        let c = self.model.config();
        let batch: Vec<VatInput> = inputs
            .iter()
            .map(|i| VatInput {
                pixels: &i.pixels,
                cameras: c.cameras,
                height: c.img_size,
                width: c.img_size,
                task_id: i.task_id,
            })
            .collect();
        let normalized = self
            .model
            .forward(&batch, None)
            .map_err(|err| compute_error(Self::KIND, err))?;
        let actions = self
            .model
            .unnormalize(&normalized)
            .map_err(|err| compute_error(Self::KIND, err))?;
        let per = c.chunk * c.head_out;
        if per == 0 || actions.len() != inputs.len() * per {
            return Err(WorkerError::Internal(format!(
                "the VAT model returned {} actions, expected {} × {} × {}",
                actions.len(),
                inputs.len(),
                c.chunk,
                c.head_out
            )));
        }
        actions
            .chunks_exact(per)
            .map(|chunk| {
                let values: Vec<f32> = chunk.iter().map(|&v| v as f32).collect();
                Ok(vec![output_f32(
                    ACTIONS,
                    vec![c.chunk, c.head_out],
                    &values,
                )?])
            })
            .collect()
    }
}

/// The task id an item asks for: its `task_id` when given (checked against the embedding's rows,
/// and against its `instruction` when both are given and the suite has a table), else its
/// instruction's position in the suite's table. Errors name the field and the value.
pub fn resolve_task(
    cfg: &VatConfig,
    table: Option<&TaskTable>,
    task_id: Option<u32>,
    instruction: Option<&str>,
) -> Result<u32, (&'static str, String)> {
    let rows = cfg.num_tasks;
    let lookup = |text: &str| -> Result<u32, (&'static str, String)> {
        match table {
            Some(table) => table.lookup(text).map_err(|err| match err {
                RuntimeError::InvalidInput { message, .. } => ("instruction", message),
                other => ("instruction", other.to_string()),
            }),
            None => {
                let shown: String = text.chars().take(120).collect();
                Err((
                    "instruction",
                    format!(
                        "cannot look up {shown:?}: the model folder names no suite with an \
                         instruction table (suite: {}); send a task_id",
                        cfg.task_suite.as_deref().unwrap_or("none")
                    ),
                ))
            }
        }
    };
    match (task_id, instruction) {
        (Some(id), _) if id as usize >= rows => Err((
            "task_id",
            format!("{id} is out of range 0..{rows} (the task-embedding rows)"),
        )),
        (Some(id), Some(text)) if table.is_some() => {
            let named = lookup(text)?;
            if named == id {
                Ok(id)
            } else {
                Err((
                    "instruction",
                    format!("names task {named}, but the request's task_id is {id}"),
                ))
            }
        }
        (Some(id), _) => Ok(id),
        (None, Some(text)) => {
            let id = lookup(text)?;
            if id as usize >= rows {
                return Err((
                    "instruction",
                    format!("is task {id}, outside the model's {rows} task-embedding rows"),
                ));
            }
            Ok(id)
        }
        (None, None) => Err((
            "task_id",
            "missing: a VAT request needs a task_id or an instruction".to_owned(),
        )),
    }
}
