//! VAT, the Vision Action Transformer (Li et al. 2025, arXiv 2512.06013; sellerbubble/V_A_T at
//! f34b283), specified in shared/spec/vat.md.
//!
//! ```text
//! cameras ─► patch_embed + pos_embed ─► v ─┐   (per camera, shared weights)
//! action_token + action PE ──────────► a ─┼─► depth_run × VatBlock ─► a ─► L1 head ─► [chunk, 7]
//! task id ─► task_embedding ─► FiLM ──────┘                                   └► un-normalise
//! ```
//!
//! One model, one forward: a SigLIP-style ViT whose visual tokens attend only within their
//! camera, with a parallel action stream that FiLM-modulates its queries from a task embedding
//! and cross-attends, in every block, to that block's layer-normalised input visual tokens. The
//! last `end_lastlayer − 1` blocks are in the checkpoint but never run, and no final norm is
//! applied. There is no sampling and no cache: a request is cameras + task id, the answer one
//! action chunk.
//!
//! - [`config`]: `config.json` / `eval_config.yaml` → [`VatConfig`] (spec §1, §12).
//! - `block`: one block, both streams and FiLM (spec §5), on the shared packed attention.
//! - [`head`]: the L1 MLP-ResNet head (spec §6).
//! - [`stats`]: BOUNDS_Q99 un-normalisation and the LIBERO gripper mapping (spec §9).
//! - [`tasks`]: the instruction → task id tables (spec §2).
//! - [`init`]: seeded model folders in the same layout (`vat-tiny`, `vat-libero`).
//!
//! A model folder holds `config.json`, `model.safetensors` (both checkpoint files' state dicts
//! under their own names: `model.*` is the action head, everything else the backbone, as in
//! shared/golden/vat_tiny), `dataset_statistics.json` and optionally `eval_config.yaml`. The
//! loader is strict like the reference's `strict=True`: every key the architecture implies
//! must be present with its shape, unused ones included, and no other key may be.
//!
//! Batches are packed without padding: the vision attention runs one segment per camera per
//! sample and the cross-attention one per sample, and every product is row-independent, so a
//! sample's result is bitwise the same whatever it is batched with.

mod block;
pub mod config;
pub mod head;
pub mod init;
pub mod stats;
pub mod tasks;
pub mod work;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

pub use config::VatConfig;
pub use head::L1RegressionHead;
pub use stats::ActionStatistics;
pub use tasks::TaskTable;

use crate::layers::patch_embed::PatchEmbed;
use crate::precision::{KernelKind, Precision};
use crate::trace::{record, Trace};
use crate::weights::{WeightFile, Weights};
use crate::{Result, RuntimeError};
use block::{join, Streams, VatBlock};

/// Key prefix of the action head inside `model.safetensors`.
pub const HEAD_PREFIX: &str = "model";

/// The weights file of a model folder.
pub fn weights_path(dir: &Path) -> PathBuf {
    dir.join("model.safetensors")
}

/// The statistics file of a model folder.
pub fn statistics_path(dir: &Path) -> PathBuf {
    dir.join("dataset_statistics.json")
}

/// One request: the cameras' images and the task id.
#[derive(Clone, Copy, Debug)]
pub struct VatInput<'a> {
    /// `[cameras, 3, height, width]`, normalised as the model's image transform says (see
    /// [`VatModel::pixels_from_rgb8`]); cameras in the checkpoint's order (agentview, wrist).
    pub pixels: &'a [f32],
    /// Cameras in `pixels`.
    pub cameras: usize,
    /// Image height.
    pub height: usize,
    /// Image width.
    pub width: usize,
    /// Row of the task-embedding table.
    pub task_id: u32,
}

/// How [`VatModel::load_with`] prepares the model.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LoadOptions {
    /// Replace every block's FiLM MLP by its `(γ, β)` for each task id ([`VatModel::fold_film`]).
    pub fold_film: bool,
}

/// A loaded VAT model. Immutable after loading; `forward` takes `&self`.
#[derive(Clone, Debug)]
pub struct VatModel {
    cfg: VatConfig,
    patch_embed: PatchEmbed,
    /// `[P, D]`, added to every camera.
    pos_embed: Vec<f32>,
    /// `[A, D]`: `action_embed[s] + dim_embed[d]` at token `s·action_dim + d`.
    action_pos_embed: Vec<f32>,
    /// `[A, D]`: `action_token + action_pos_embed`, the same for every request.
    action_tokens: Vec<f32>,
    /// `[tasks, D]`.
    task_embedding: Vec<f32>,
    blocks: Vec<VatBlock>,
    head: L1RegressionHead,
    stats: Option<ActionStatistics>,
    tasks: Option<TaskTable>,
}

impl VatModel {
    /// Loads a model folder with FiLM unfolded, as checkpointed.
    pub fn load(dir: &Path) -> Result<Self> {
        Self::load_with(dir, LoadOptions::default())
    }

    /// Loads a model folder: config, weights, `dataset_statistics.json`, the task table; in f32.
    pub fn load_with(dir: &Path, options: LoadOptions) -> Result<Self> {
        Self::load_with_precision(dir, options, Precision::F32)
    }

    /// Like [`load_with`](Self::load_with), with the products in `precision` (bf16 Linear and
    /// patch-embedding products; norms, attention, FiLM tables and embeddings stay f32).
    pub fn load_with_precision(
        dir: &Path,
        options: LoadOptions,
        precision: Precision,
    ) -> Result<Self> {
        let cfg = VatConfig::from_dir(dir)?;
        let stats = ActionStatistics::from_file(
            &statistics_path(dir),
            cfg.unnorm_key.as_deref(),
            cfg.head_out,
        )?;
        let file = WeightFile::open(&weights_path(dir))?;
        let root = file.weights_with(precision)?;
        let mut model = Self::from_weights(cfg, &root)?.with_statistics(stats)?;
        if options.fold_film {
            model.fold_film();
        }
        Ok(model)
    }

    /// Builds the model from a checkpoint view holding the backbone keys and `model.*`. No
    /// statistics are attached ([`with_statistics`](Self::with_statistics)); the task table
    /// comes from the config's suite.
    pub fn from_weights(cfg: VatConfig, root: &Weights) -> Result<Self> {
        check_key_set(&cfg, root)?;
        let (d, p, na) = (cfg.dim, cfg.patches(), cfg.action_tokens());
        let pos_embed = root.get("pos_embed", &[1, p, d])?;
        let action_token = root.get("action_token", &[1, na, d])?;
        let pe = root.pp("action_pos_embed_generator");
        let action_embed = pe.get("action_embed", &[cfg.chunk, d])?;
        let dim_embed = pe.get("dim_embed", &[cfg.action_dim, d])?;
        let mut action_pos_embed = Vec::with_capacity(na * d);
        for s in 0..cfg.chunk {
            for k in 0..cfg.action_dim {
                let (row_s, row_k) = (&action_embed[s * d..][..d], &dim_embed[k * d..][..d]);
                action_pos_embed.extend(row_s.iter().zip(row_k).map(|(x, y)| x + y));
            }
        }
        let action_tokens = action_token
            .iter()
            .zip(&action_pos_embed)
            .map(|(x, y)| x + y)
            .collect();
        let blocks = (0..cfg.depth_run)
            .map(|i| VatBlock::load(&root.pp(format!("blocks.{i}")), &cfg))
            .collect::<Result<_>>()?;
        let tasks = cfg.task_suite.as_deref().and_then(TaskTable::for_suite);
        if let Some(t) = &tasks {
            if t.len() > cfg.num_tasks {
                return Err(RuntimeError::config(
                    "task_suite_name (eval_config.yaml)",
                    format!(
                        "suite `{}` has {} tasks, more than the {} task-embedding rows",
                        t.suite(),
                        t.len(),
                        cfg.num_tasks
                    ),
                ));
            }
        }
        Ok(VatModel {
            patch_embed: PatchEmbed::load(&root.pp("patch_embed").pp("proj"), 3, cfg.patch, d)?,
            pos_embed,
            action_pos_embed,
            action_tokens,
            task_embedding: root.get("task_embedding.weight", &[cfg.num_tasks, d])?,
            blocks,
            head: L1RegressionHead::load(&root.pp(HEAD_PREFIX), &cfg)?,
            stats: None,
            tasks,
            cfg,
        })
    }

    /// Attaches un-normalisation statistics (their width must be the head's output width).
    pub fn with_statistics(mut self, stats: ActionStatistics) -> Result<Self> {
        if stats.dim() != self.cfg.head_out {
            return Err(RuntimeError::config(
                "dataset_statistics.json",
                format!(
                    "`{}` has {} action dimensions, the head outputs {}",
                    stats.key,
                    stats.dim(),
                    self.cfg.head_out
                ),
            ));
        }
        self.stats = Some(stats);
        Ok(self)
    }

    /// Folds every block's FiLM MLP into a `[tasks, 2D]` table of `(γ | β)` and drops the MLP
    /// weights (a third of the backbone at real size). Results are bitwise unchanged.
    pub fn fold_film(&mut self) {
        for block in &mut self.blocks {
            block.film.fold(&self.task_embedding, self.cfg.num_tasks);
        }
    }

    /// Whether FiLM runs from folded tables.
    pub fn film_folded(&self) -> bool {
        self.blocks
            .iter()
            .all(|b| matches!(b.film, block::Film::Table { .. }))
    }

    /// The precision the products run in.
    pub fn precision(&self) -> Precision {
        self.patch_embed.precision()
    }

    /// The bf16 kernel in use (`None` in f32).
    pub fn kernel(&self) -> Option<KernelKind> {
        self.patch_embed.kernel()
    }

    /// The resolved config.
    pub fn config(&self) -> &VatConfig {
        &self.cfg
    }

    /// The statistics in use, when attached.
    pub fn statistics(&self) -> Option<&ActionStatistics> {
        self.stats.as_ref()
    }

    /// The instruction table of the model folder's suite, when it has one.
    pub fn task_table(&self) -> Option<&TaskTable> {
        self.tasks.as_ref()
    }

    /// The task id of `instruction` (exact match in the suite's table).
    pub fn task_id(&self, instruction: &str) -> Result<u32> {
        match &self.tasks {
            Some(t) => t.lookup(instruction),
            None => Err(RuntimeError::input(
                "instruction",
                match &self.cfg.task_suite {
                    Some(s) => {
                        format!("suite `{s}` has no built-in instruction table; send a task id")
                    }
                    None => "the model folder names no task suite; send a task id".to_owned(),
                },
            )),
        }
    }

    /// RGB frames `[cameras, h, w, 3]` u8 → `[cameras, 3, h, w]` f32 as torchvision's
    /// ToTensor + Normalize computes them: `((x / 255) − mean) / std`, each op in f32.
    pub fn pixels_from_rgb8(
        &self,
        rgb: &[u8],
        cameras: usize,
        h: usize,
        w: usize,
    ) -> Result<Vec<f32>> {
        let side = self.cfg.img_size;
        if h != side || w != side {
            return Err(RuntimeError::input(
                "images_uint8",
                format!("image size {h}×{w}, the model takes {side}×{side}"),
            ));
        }
        let plane = h * w;
        if rgb.len() != cameras * plane * 3 {
            return Err(RuntimeError::input(
                "images_uint8",
                format!(
                    "expected {cameras}×{h}×{w}×3 = {} bytes, got {}",
                    cameras * plane * 3,
                    rgb.len()
                ),
            ));
        }
        let (mean, std) = (self.cfg.pixel_mean, self.cfg.pixel_std);
        let mut out = vec![0.0f32; rgb.len()];
        for (cam, frame) in rgb.chunks_exact(plane * 3).enumerate() {
            let base = cam * 3 * plane;
            for (i, px) in frame.chunks_exact(3).enumerate() {
                for c in 0..3 {
                    out[base + c * plane + i] = (px[c] as f32 / 255.0 - mean[c]) / std[c];
                }
            }
        }
        Ok(out)
    }

    fn check_input(&self, i: usize, input: &VatInput) -> Result<()> {
        let cfg = &self.cfg;
        let side = cfg.img_size;
        if input.cameras != cfg.cameras {
            return Err(RuntimeError::input(
                "pixel_values",
                format!(
                    "sample {i}: {} cameras, the model was trained on {}",
                    input.cameras, cfg.cameras
                ),
            ));
        }
        if input.height != side || input.width != side {
            return Err(RuntimeError::input(
                "pixel_values",
                format!(
                    "sample {i}: image size {}×{}, the model takes {side}×{side} (resize before)",
                    input.height, input.width
                ),
            ));
        }
        let want = cfg.cameras * 3 * side * side;
        if input.pixels.len() != want {
            return Err(RuntimeError::input(
                "pixel_values",
                format!(
                    "sample {i}: expected {}×3×{side}×{side} = {want} values, got {}",
                    cfg.cameras,
                    input.pixels.len()
                ),
            ));
        }
        if let Some(at) = input.pixels.iter().position(|v| !v.is_finite()) {
            return Err(RuntimeError::input(
                "pixel_values",
                format!("sample {i}: value {at} is not finite"),
            ));
        }
        self.check_task(i, input.task_id)
    }

    fn check_task(&self, i: usize, task_id: u32) -> Result<()> {
        if task_id as usize >= self.cfg.num_tasks {
            return Err(RuntimeError::input(
                "task_id",
                format!(
                    "sample {i}: task id {task_id} is out of range 0..{}",
                    self.cfg.num_tasks
                ),
            ));
        }
        Ok(())
    }

    fn task_rows(&self, task_ids: &[u32]) -> Vec<f32> {
        let d = self.cfg.dim;
        task_ids
            .iter()
            .flat_map(|&t| self.task_embedding[t as usize * d..][..d].iter().copied())
            .collect()
    }

    /// Runs the whole model on a packed batch; returns normalised actions `[B, chunk, out]`.
    /// With a trace, every intermediate is recorded under its shared/golden/vat_tiny name.
    pub fn forward(&self, batch: &[VatInput], mut trace: Option<&mut Trace>) -> Result<Vec<f32>> {
        if batch.is_empty() {
            return Err(RuntimeError::input("batch", "no samples"));
        }
        for (i, input) in batch.iter().enumerate() {
            self.check_input(i, input)?;
        }
        let cfg = &self.cfg;
        let (b, d, p, c) = (batch.len(), cfg.dim, cfg.patches(), cfg.cameras);
        let (na, nv, side) = (cfg.action_tokens(), cfg.visual_tokens(), cfg.img_size);
        let mut pixels = Vec::with_capacity(b * c * 3 * side * side);
        for input in batch {
            pixels.extend_from_slice(input.pixels);
        }
        let mut vis = self.patch_embed.forward(&pixels, b * c, side, side);
        drop(pixels);
        record(&mut trace, |t| {
            t.set("patch_embeddings", vec![b, c, p, d], vis.clone())
        });
        for camera in vis.chunks_exact_mut(p * d) {
            for (x, pe) in camera.iter_mut().zip(&self.pos_embed) {
                *x += pe;
            }
        }
        let act = self.action_tokens.repeat(b);
        let task_ids: Vec<u32> = batch.iter().map(|x| x.task_id).collect();
        let task_emb = self.task_rows(&task_ids);
        record(&mut trace, |t| {
            t.set(
                "action_pos_embed",
                vec![1, na, d],
                self.action_pos_embed.clone(),
            );
            t.set("task_embedding", vec![b, 1, d], task_emb.clone());
            t.set("tokens_in", vec![b, na + nv, d], join(&act, &vis, b));
        });
        let mut streams = Streams { batch: b, act, vis };
        for block in &self.blocks {
            block.forward(
                &mut streams,
                &task_ids,
                &task_emb,
                cfg,
                trace.as_deref_mut(),
            );
        }
        record(&mut trace, |t| {
            t.set_i64(
                "blocks_run",
                vec![self.blocks.len()],
                (0..self.blocks.len() as i64).collect(),
            );
            t.set("visual_output", vec![b, nv, d], streams.vis.clone());
            t.set("action_output", vec![b, na, d], streams.act.clone());
        });
        Ok(self.head.forward(&streams.act, b, trace))
    }

    /// Runs block `index` alone on full sequences `[B, A + C·P, D]` (action tokens first) with
    /// one task id per sample; returns the block's output in the same layout.
    pub fn forward_block(
        &self,
        index: usize,
        tokens: &[f32],
        task_ids: &[u32],
    ) -> Result<Vec<f32>> {
        let cfg = &self.cfg;
        let Some(block) = self.blocks.get(index) else {
            return Err(RuntimeError::input(
                "block",
                format!(
                    "block {index} does not run; blocks 0..{} do",
                    self.blocks.len()
                ),
            ));
        };
        let b = task_ids.len();
        let (na, nv, d) = (cfg.action_tokens(), cfg.visual_tokens(), cfg.dim);
        if b == 0 || tokens.len() != b * (na + nv) * d {
            return Err(RuntimeError::input(
                "tokens",
                format!(
                    "expected {b}×{}×{d} values for {b} task ids, got {}",
                    na + nv,
                    tokens.len()
                ),
            ));
        }
        for (i, &t) in task_ids.iter().enumerate() {
            self.check_task(i, t)?;
        }
        let mut streams = Streams {
            batch: b,
            act: Vec::with_capacity(b * na * d),
            vis: Vec::with_capacity(b * nv * d),
        };
        for sample in tokens.chunks_exact((na + nv) * d) {
            let (a, v) = sample.split_at(na * d);
            streams.act.extend_from_slice(a);
            streams.vis.extend_from_slice(v);
        }
        let task_emb = self.task_rows(task_ids);
        block.forward(&mut streams, task_ids, &task_emb, cfg, None);
        Ok(join(&streams.act, &streams.vis, b))
    }

    /// Runs the head alone on the last block's action tokens `[B, A, D]`; returns `[B, chunk, out]`.
    pub fn forward_head(
        &self,
        action_tokens: &[f32],
        batch: usize,
        trace: Option<&mut Trace>,
    ) -> Result<Vec<f32>> {
        let want = batch * self.cfg.action_tokens() * self.cfg.dim;
        if batch == 0 || action_tokens.len() != want {
            return Err(RuntimeError::input(
                "action_output",
                format!(
                    "expected {want} values for batch {batch}, got {}",
                    action_tokens.len()
                ),
            ));
        }
        Ok(self.head.forward(action_tokens, batch, trace))
    }

    /// Normalised actions `[…, out]` → dataset units (f64), with the attached statistics.
    pub fn unnormalize(&self, normalized: &[f32]) -> Result<Vec<f64>> {
        match &self.stats {
            Some(s) => s.unnormalize(normalized),
            None => Err(RuntimeError::config(
                "dataset_statistics.json",
                "no statistics are attached to this model",
            )),
        }
    }

    /// Un-normalised actions → the actions the LIBERO env takes (gripper `−sign(2g − 1)`).
    pub fn env_actions(&self, unnormalized: &[f64]) -> Result<Vec<f64>> {
        stats::env_actions(unnormalized, self.cfg.head_out)
    }
}

/// The reference loads strictly: every key the architecture implies must be there with its
/// shape, and nothing else may be. Keys the forward never reads (the dropped blocks, the MAP
/// head, the final norms) are checked by shape only, without reading their data.
fn check_key_set(cfg: &VatConfig, root: &Weights) -> Result<()> {
    let expected = init::state_dict_shapes(cfg);
    for (name, shape) in &expected {
        let actual = root.shape(name)?;
        if &actual != shape {
            return Err(RuntimeError::ShapeMismatch {
                key: root.key(name),
                expected: shape.clone(),
                actual,
            });
        }
    }
    let known: BTreeSet<String> = expected.iter().map(|(n, _)| root.key(n)).collect();
    let prefix = root.key("");
    if let Some(extra) = root
        .keys()
        .into_iter()
        .find(|k| k.starts_with(&prefix) && !known.contains(k))
    {
        return Err(RuntimeError::config(
            "model",
            format!(
                "the checkpoint holds `{extra}`, which this config's architecture does not have \
                 (the reference loads with strict=True)"
            ),
        ));
    }
    Ok(())
}
