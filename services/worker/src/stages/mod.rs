//! The stages a worker can serve, behind one trait.
//!
//! A [`Stage`] owns one stage's weights (and only those), turns one batch item's wire tensors into
//! its own validated input ([`Stage::validate`], against the model config, with errors that name
//! the item and the tensor), and computes a batch of validated inputs into per-item output tensors
//! ([`Stage::compute`]). It knows nothing of Zenoh, frames or queues; `process` calls it on a
//! blocking thread.
//!
//! The stage contracts (notes/mesh.md, "Data flow"):
//!
//! | stage | item tensors in | item tensors out (f32) |
//! |---|---|---|
//! | [`vision`] | `images` `[N, 3, H, W]` | `image_tokens` `[N · tokens_per_image, llm_dim]` |
//! | [`llm`] | `input_ids` `[L]`, `image_tokens` `[<image> ids, llm_dim]` | `conditioning` `[k · llm_dim]` |
//! | [`flow`] | `conditioning`, `proprio`, `past_actions`, `past_mask`?, `noise`? | `actions` `[T, A]` |
//! | [`vat`] | `images` `[cameras, 3, S, S]` + the item's `task_id` or `instruction` | `actions` `[chunk, 7]`, un-normalised |
//!
//! Adding a stage is a file here implementing [`Stage`] plus one arm in [`crate::start`].
//! Shared here: [`ItemTensors`] (take-by-name with a leftover check), the shape and finiteness
//! checks, [`compute_isolated`] (recompute one by one when a batch fails, so a bad item never
//! fails its neighbours) and [`weights_fingerprint`].

pub mod flow;
pub mod llm;
pub mod vat;
pub mod vision;

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use vla_mesh_protocol::{BatchItem, Stage as StageKind, WireTensor};
use vla_runtime::models::foundry_vla::{weights_path, FoundryVlaConfig};
use vla_runtime::precision::{KernelKind, Precision};
use vla_runtime::weights::{WeightFile, Weights};
use vla_runtime::RuntimeError;

use crate::{WorkerConfig, WorkerError};

/// One stage of a model, loaded and ready to compute.
///
/// Implementations are immutable after [`Stage::load`]: `validate` and `compute` take `&self`
/// and may run on several blocking threads at once (when the worker's capacity is above 1).
pub trait Stage: Sized + Send + Sync + 'static {
    /// The stage this type serves.
    const KIND: StageKind;
    /// The tensor names an item may carry, for error messages ("`a`, `b` or optional `c`").
    const ACCEPTS: &'static str;
    /// One item's validated input, owning its data.
    type Input: Send + 'static;

    /// Loads this stage's config and weights, and nothing else, from the model folder.
    fn load(config: &WorkerConfig) -> Result<Self, WorkerError>;

    /// A one-line summary of what is served, for the start-up log.
    fn describe(&self) -> String;

    /// The precision the stage's products run in (as loaded from [`WorkerConfig::precision`]).
    fn precision(&self) -> Precision;

    /// The bf16 GEMM kernel the stage's layers are packed for (`None` in f32).
    fn kernel(&self) -> Option<KernelKind>;

    /// The weights file that [`weights_fingerprint`] identifies a replica's checkpoint by.
    fn weights_file(config: &WorkerConfig) -> PathBuf {
        weights_path(&config.model_dir)
    }

    /// Checks one item's tensors against the model config and converts them.
    ///
    /// `tensors` holds the item's tensors with the `"<i>/"` prefix stripped; every tensor must
    /// be taken, or [`ItemTensors::finish`] reports the first leftover.
    fn validate(&self, item: &BatchItem, tensors: ItemTensors) -> Result<Self::Input, WorkerError>;

    /// The floating-point operations of computing one validated input, counted from the config
    /// ([`vla_runtime::Work`]); a batch's are the sum of its items' (its rows are packed without
    /// padding). Exported as `vla_worker_flop_total`.
    fn item_flop(&self, input: &Self::Input) -> f64;

    /// Computes every input at once; returns one list of output tensors (unprefixed names) per
    /// input, in order.
    fn compute(&self, inputs: &[Self::Input]) -> Result<Vec<Vec<WireTensor>>, WorkerError>;
}

/// Computes `inputs` as one batch, and if that fails, each input alone.
///
/// The runtime rejects a whole batch for one bad request, so a batch error says nothing about
/// which items are fine; computing alone gives each item its own verdict. Results are bitwise
/// the same either way (the runtime's batches are packed without padding), so a recomputed item
/// is not second-class. A lone input is not recomputed.
pub fn compute_isolated<S: Stage>(
    stage: &S,
    inputs: &[S::Input],
) -> Vec<Result<Vec<WireTensor>, WorkerError>> {
    match checked_compute(stage, inputs) {
        Ok(outputs) => outputs.into_iter().map(Ok).collect(),
        Err(err) if inputs.len() == 1 => vec![Err(err)],
        Err(err) => {
            tracing::warn!(
                stage = %S::KIND,
                items = inputs.len(),
                error = %err,
                "batch failed; recomputing its items one by one"
            );
            inputs
                .iter()
                .enumerate()
                .map(|(index, input)| {
                    checked_compute(stage, std::slice::from_ref(input))
                        .map_err(|err| with_item(err, index))
                        .and_then(|mut outputs| {
                            outputs.pop().ok_or_else(|| {
                                WorkerError::Internal("a lone item produced no output".into())
                            })
                        })
                })
                .collect()
        }
    }
}

/// `compute`, checking that it returned one output per input.
fn checked_compute<S: Stage>(
    stage: &S,
    inputs: &[S::Input],
) -> Result<Vec<Vec<WireTensor>>, WorkerError> {
    let outputs = stage.compute(inputs)?;
    if outputs.len() != inputs.len() {
        return Err(WorkerError::Internal(format!(
            "{} stage returned {} outputs for {} inputs",
            S::KIND,
            outputs.len(),
            inputs.len()
        )));
    }
    Ok(outputs)
}

/// Names the batch position in a compute error of a lone item (the runtime calls it request 0).
fn with_item(err: WorkerError, index: usize) -> WorkerError {
    match err {
        WorkerError::Compute { stage, source, .. } => WorkerError::Compute {
            stage,
            item: Some(index),
            source,
        },
        other => other,
    }
}

/// Wraps a runtime failure during compute.
pub(crate) fn compute_error(stage: StageKind, source: RuntimeError) -> WorkerError {
    WorkerError::Compute {
        stage,
        item: None,
        source,
    }
}

/// Reads a Foundry-VLA model folder's config and builds one stage from its weights, in
/// [`WorkerConfig::precision`].
///
/// The weights file is memory-mapped, so only the tensors `build` reads are paged in and
/// copied: a vision worker never touches the LLM's bytes.
pub(crate) fn load_foundry<T>(
    config: &WorkerConfig,
    build: impl FnOnce(&FoundryVlaConfig, &Weights) -> vla_runtime::Result<T>,
) -> Result<(FoundryVlaConfig, T), WorkerError> {
    let dir = &config.model_dir;
    let load_error = |source| WorkerError::Load {
        stage: config.stage,
        dir: dir.clone(),
        source,
    };
    let cfg = FoundryVlaConfig::from_dir(dir).map_err(load_error)?;
    let file = WeightFile::open(&weights_path(dir)).map_err(load_error)?;
    let root = file.weights_with(config.precision).map_err(load_error)?;
    let stage = build(&cfg, &root).map_err(load_error)?;
    Ok((cfg, stage))
}

/// One item's tensors, taken by name; whatever is left over is an error.
#[derive(Debug)]
pub struct ItemTensors {
    item: usize,
    tensors: Vec<WireTensor>,
}

impl ItemTensors {
    /// The tensors of item `item` (prefix already stripped).
    pub fn new(item: usize, tensors: Vec<WireTensor>) -> Self {
        ItemTensors { item, tensors }
    }

    /// Index of the item in its batch.
    pub fn item(&self) -> usize {
        self.item
    }

    /// Removes and returns the tensor `name`, or an error naming it as missing.
    pub fn required(&mut self, name: &str) -> Result<WireTensor, WorkerError> {
        self.optional(name)
            .ok_or_else(|| WorkerError::InvalidTensor {
                item: self.item,
                name: name.to_owned(),
                message: "missing".into(),
            })
    }

    /// Removes and returns the tensor `name` when present.
    pub fn optional(&mut self, name: &str) -> Option<WireTensor> {
        let at = self.tensors.iter().position(|t| t.name == name)?;
        Some(self.tensors.swap_remove(at))
    }

    /// Fails on the first tensor nobody took.
    pub fn finish<S: Stage>(self) -> Result<(), WorkerError> {
        match self.tensors.into_iter().next() {
            None => Ok(()),
            Some(extra) => Err(WorkerError::UnexpectedTensor {
                item: self.item,
                name: extra.name,
                stage: S::KIND,
                accepted: S::ACCEPTS,
            }),
        }
    }

    /// An error about tensor `name` of this item.
    pub fn invalid(&self, name: &str, message: impl Into<String>) -> WorkerError {
        invalid(self.item, name, message)
    }
}

/// An [`WorkerError::InvalidTensor`].
pub(crate) fn invalid(item: usize, name: &str, message: impl Into<String>) -> WorkerError {
    WorkerError::InvalidTensor {
        item,
        name: name.to_owned(),
        message: message.into(),
    }
}

/// Checks a tensor's shape exactly.
pub(crate) fn expect_shape(item: usize, t: &WireTensor, want: &[usize]) -> Result<(), WorkerError> {
    if t.shape == want {
        Ok(())
    } else {
        Err(invalid(
            item,
            &t.name,
            format!("expected shape {want:?}, got {:?}", t.shape),
        ))
    }
}

/// Checks a tensor's rank.
pub(crate) fn expect_rank(item: usize, t: &WireTensor, rank: usize) -> Result<(), WorkerError> {
    if t.shape.len() == rank {
        Ok(())
    } else {
        Err(invalid(
            item,
            &t.name,
            format!("expected rank {rank}, got shape {:?}", t.shape),
        ))
    }
}

/// A float tensor (f32, bf16 or f16 on the wire) as finite f32 values.
pub(crate) fn finite_f32(item: usize, t: &WireTensor) -> Result<Vec<f32>, WorkerError> {
    let values = t
        .to_f32()
        .map_err(|err| invalid(item, &t.name, err.to_string()))?;
    if let Some(at) = values.iter().position(|v| !v.is_finite()) {
        return Err(invalid(
            item,
            &t.name,
            format!("element {at} is {}, not a finite number", values[at]),
        ));
    }
    Ok(values)
}

/// An integer tensor (i64 or i32 on the wire) as i64 values.
pub(crate) fn integers(item: usize, t: &WireTensor) -> Result<Vec<i64>, WorkerError> {
    t.to_i64()
        .map_err(|err| invalid(item, &t.name, err.to_string()))
}

/// A boolean tensor (bool or u8 on the wire).
pub(crate) fn booleans(item: usize, t: &WireTensor) -> Result<Vec<bool>, WorkerError> {
    t.to_bool()
        .map_err(|err| invalid(item, &t.name, err.to_string()))
}

/// An f32 output tensor; the shape comes from the config, so a mismatch is a bug.
pub(crate) fn output_f32(
    name: &str,
    shape: Vec<usize>,
    values: &[f32],
) -> Result<WireTensor, WorkerError> {
    WireTensor::from_f32(name, shape, values)
        .map_err(|err| WorkerError::Internal(format!("output tensor {name:?}: {err}")))
}

/// Bytes hashed from each end of the weights file.
const FINGERPRINT_SAMPLE: u64 = 1 << 20;

/// A cheap identifier of a weights file: FNV-1a 64 over its length, its first and its last MiB
/// (the safetensors header, which lists every tensor, sits at the front).
///
/// Not a cryptographic digest and not a hash of every byte, which would take seconds per GB at
/// every start; it tells replicas of different checkpoints apart, which is what `WorkerInfo`
/// needs it for.
pub fn weights_fingerprint(path: &Path) -> Result<String, std::io::Error> {
    let mut file = File::open(path)?;
    let len = file.metadata()?.len();
    let mut hash = Fnv::new();
    hash.write(&len.to_le_bytes());
    let mut buf = Vec::new();
    (&mut file).take(FINGERPRINT_SAMPLE).read_to_end(&mut buf)?;
    hash.write(&buf);
    if len > FINGERPRINT_SAMPLE {
        let tail = FINGERPRINT_SAMPLE.min(len - FINGERPRINT_SAMPLE);
        file.seek(SeekFrom::Start(len - tail))?;
        buf.clear();
        file.take(tail).read_to_end(&mut buf)?;
        hash.write(&buf);
    }
    Ok(format!("fnv1a64-sampled:{:016x}", hash.0))
}

struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }

    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= u64::from(b);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stage that doubles one f32 and refuses the whole batch when any input is negative.
    struct Doubler;

    impl Stage for Doubler {
        const KIND: StageKind = StageKind::Flow;
        const ACCEPTS: &'static str = "`x`";
        type Input = f32;

        fn load(_: &WorkerConfig) -> Result<Self, WorkerError> {
            Ok(Doubler)
        }

        fn describe(&self) -> String {
            "doubler".into()
        }

        fn precision(&self) -> Precision {
            Precision::F32
        }

        fn kernel(&self) -> Option<KernelKind> {
            None
        }

        fn validate(&self, _: &BatchItem, mut t: ItemTensors) -> Result<f32, WorkerError> {
            let x = t.required("x")?;
            let item = t.item();
            t.finish::<Self>()?;
            expect_shape(item, &x, &[1])?;
            Ok(finite_f32(item, &x)?[0])
        }

        fn item_flop(&self, _: &f32) -> f64 {
            1.0
        }

        fn compute(&self, inputs: &[f32]) -> Result<Vec<Vec<WireTensor>>, WorkerError> {
            if let Some(bad) = inputs.iter().position(|&x| x < 0.0) {
                return Err(compute_error(
                    Self::KIND,
                    RuntimeError::InvalidInput {
                        name: "x".into(),
                        message: format!("request {bad}: negative"),
                    },
                ));
            }
            inputs
                .iter()
                .map(|&x| Ok(vec![output_f32("y", vec![1], &[2.0 * x])?]))
                .collect()
        }
    }

    fn y(out: &Result<Vec<WireTensor>, WorkerError>) -> f32 {
        out.as_ref().unwrap()[0].to_f32().unwrap()[0]
    }

    #[test]
    fn one_bad_item_fails_alone_and_its_neighbours_are_recomputed() {
        let results = compute_isolated(&Doubler, &[1.0, -1.0, 3.0]);
        assert_eq!(results.len(), 3);
        assert_eq!((y(&results[0]), y(&results[2])), (2.0, 6.0));
        match &results[1] {
            Err(WorkerError::Compute { item: Some(1), .. }) => {}
            other => panic!("{other:?}"),
        }
        assert_eq!(
            results[1].as_ref().unwrap_err().code(),
            vla_mesh_protocol::ErrorCode::InvalidRequest
        );
    }

    #[test]
    fn a_good_batch_is_computed_once_and_a_lone_bad_item_keeps_its_error() {
        let results = compute_isolated(&Doubler, &[1.0, 2.0]);
        assert_eq!((y(&results[0]), y(&results[1])), (2.0, 4.0));
        let lone = compute_isolated(&Doubler, &[-2.0]);
        assert!(matches!(
            lone.as_slice(),
            [Err(WorkerError::Compute { item: None, .. })]
        ));
    }

    #[test]
    fn item_tensors_report_missing_and_leftover_names() {
        let x = WireTensor::from_f32("x", vec![1], &[1.0]).unwrap();
        let z = WireTensor::from_f32("z", vec![1], &[1.0]).unwrap();
        let item = BatchItem::new(1, "r");
        let err = Doubler
            .validate(&item, ItemTensors::new(4, vec![]))
            .unwrap_err();
        assert_eq!(err.to_string(), "item 4: tensor \"x\": missing");
        let err = Doubler
            .validate(&item, ItemTensors::new(2, vec![x.clone(), z]))
            .unwrap_err();
        assert!(
            matches!(&err, WorkerError::UnexpectedTensor { item: 2, name, .. } if name == "z"),
            "{err}"
        );
        let nan = WireTensor::from_f32("x", vec![1], &[f32::NAN]).unwrap();
        let err = Doubler
            .validate(&item, ItemTensors::new(0, vec![nan]))
            .unwrap_err();
        assert!(err.to_string().contains("not a finite number"), "{err}");
        let wide = WireTensor::from_f32("x", vec![2], &[1.0, 2.0]).unwrap();
        let err = Doubler
            .validate(&item, ItemTensors::new(0, vec![wide]))
            .unwrap_err();
        assert!(
            err.to_string().contains("expected shape [1], got [2]"),
            "{err}"
        );
        assert_eq!(
            Doubler
                .validate(&item, ItemTensors::new(0, vec![x]))
                .unwrap(),
            1.0
        );
    }

    #[test]
    fn fingerprint_changes_with_content_and_length() {
        let dir = std::env::temp_dir().join(format!("vla-worker-fp-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("w.bin");
        let big = vec![7u8; (FINGERPRINT_SAMPLE as usize) * 3];
        std::fs::write(&path, &big).unwrap();
        let a = weights_fingerprint(&path).unwrap();
        assert_eq!(a, weights_fingerprint(&path).unwrap());
        let mut tail_changed = big.clone();
        *tail_changed.last_mut().unwrap() = 8;
        std::fs::write(&path, &tail_changed).unwrap();
        let b = weights_fingerprint(&path).unwrap();
        std::fs::write(&path, &big[..100]).unwrap();
        let c = weights_fingerprint(&path).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(a != b && b != c && a != c, "{a} {b} {c}");
    }
}
