//! The stateless half of a replan: a [`ReplanWindow`] into model inputs, and the model's
//! normalized chunk back into absolute actions.
//!
//! What it owns: the reference's `get_model_input` (relative encoding against the current actual
//! pose in f64, rounding to f32, per-timestep normalization, the image slots handed to the
//! processor with its missing-camera handling, the prompt) and `update_action` +
//! `ActionMapping.from_action_model` (padding a short chunk with its last row, denormalization
//! in f32, relative → absolute in f64). It keeps no state, so a gateway can run it for any
//! number of robots while each robot's buffers live elsewhere ([`crate::cadence`]).
//!
//! In: windows whose frames are already what the processor takes ([`PolicySpec::preprocess_frame`]
//! for frames that were not reset frames). Out: [`EncodedReplan`], [`DecodedChunk`].
//! Spec: foundry-vla.md §3 (relative encoding, normalization, denormalization), §5.2 ("Model input
//! at a replan"), §5.3, §5.4; golden README `policy_io` → adapter trace.

use std::collections::BTreeMap;

use crate::cadence::ReplanWindow;
use crate::error::{PolicyError, Result};
use crate::images::{center_crop, resize_and_crop_image, RgbImage};
use crate::layout::{arr, LowdimField};
use crate::normalizer::WindowShape;
use crate::poses::{inverse_lu, pose_to_absolute, pose_to_relative, to_pose_matrix};
use crate::processor::PixelValues;
use crate::prompt::{render_prompt, Prompt};
use crate::spec::{PolicySpec, RelativePoseGroup, TextPipeline};

/// Where an image handed to the processor came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageSlot {
    /// `<camera>_t<index>`.
    pub name: String,
    /// false when the frame is a raw reset frame that never went through resize and crop, or a
    /// zero-padded missing camera.
    pub processed: bool,
}

/// Everything the model needs for one replan (batch size 1).
#[derive(Debug, Clone)]
pub struct ModelInputs {
    /// Normalized actions `[T, A]`; past rows are the last executed actions.
    pub actions: Vec<f32>,
    /// `[T, A]`.
    pub actions_shape: [usize; 2],
    /// Normalized proprioception `[past + 1, P]`.
    pub proprioception: Vec<f32>,
    /// `[past + 1, P]`.
    pub proprioception_shape: [usize; 2],
    /// `[T]`: true where an action row is a real past action to inpaint.
    pub past_mask: Vec<bool>,
    /// Processor output `[N, 3, H, W]`.
    pub pixel_values: PixelValues,
    /// The uint8 images given to the processor, in slot order.
    pub images: Vec<RgbImage>,
    /// Provenance of each image.
    pub image_slots: Vec<ImageSlot>,
    /// The chat-templated prompt before image expansion.
    pub prompt_text: String,
    /// Token ids with the action token last; empty with [`TextPipeline::RenderOnly`].
    pub input_ids: Vec<u32>,
}

/// A window encoded for the model.
#[derive(Debug, Clone)]
pub struct EncodedReplan {
    /// The model inputs.
    pub inputs: ModelInputs,
    /// Reference values by actual field name (the current measured state): decode with these.
    pub reference: BTreeMap<String, Vec<f64>>,
    /// Per field, the f32 window before normalization (`[T, d]` for actions, `[past + 1, d]` for
    /// proprio), relative fields already encoded.
    pub lowdim_before_normalization: Vec<(String, Vec<f32>)>,
}

/// A model chunk decoded into absolute actions.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodedChunk {
    /// `past + 1 + future` absolute action vectors in the layout's order.
    pub rows: Vec<Vec<f64>>,
    /// How many leading rows came from the model (the rest repeat its last row).
    pub fresh: usize,
}

impl PolicySpec {
    /// `resize_and_crop_image` to the preprocessing size, then the center crop to the training
    /// crop: what the reference's adapter stores for every frame but the reset frames.
    pub fn preprocess_frame(&self, img: &RgbImage) -> Result<RgbImage> {
        let (w, h) = self.resize_size;
        let resized = resize_and_crop_image(img, w, h, self.resize_method)?;
        Ok(center_crop(&resized, self.crop_hw.0, self.crop_hw.1))
    }

    /// `get_model_input`: relative encoding against the window's current state, normalization,
    /// processor and prompt.
    pub fn encode_window(&self, window: &ReplanWindow<RgbImage>) -> Result<EncodedReplan> {
        let layout = &self.layout;
        let t = layout.action_timesteps();
        let p = layout.past() + 1;
        let check = |what: &str, expected: usize, actual: usize| {
            if expected == actual {
                Ok(())
            } else {
                Err(PolicyError::ShapeMismatch {
                    what: what.into(),
                    expected,
                    actual,
                })
            }
        };
        check("replan window action rows", t, window.actions.len())?;
        check("replan window past_mask", t, window.past_mask.len())?;
        check("replan window states", p, window.states.len())?;
        check(
            "replan window image slots",
            layout.image_slots().len(),
            window.images.len(),
        )?;
        for row in &window.actions {
            check("replan window action row", layout.action_dim(), row.len())?;
        }
        let current = window.states.last().ok_or(PolicyError::NotReset)?;
        let reference = layout.reference(current)?;
        let proprio_rows = window
            .states
            .iter()
            .map(|s| layout.read_proprio(s))
            .collect::<Result<Vec<_>>>()?;

        let actions_raw = stack_fields(
            &reference,
            &window.actions,
            layout.action_fields(),
            &self.action_groups,
        )?;
        let proprio_raw = stack_fields(
            &reference,
            &proprio_rows,
            layout.proprio_fields(),
            &self.proprio_groups,
        )?;
        let normalize = self.data.normalization.enabled;
        let anchor = Some(layout.past());
        let norm = |f: &LowdimField, raw: &[f32], steps: usize| -> Result<Vec<f32>> {
            let name = &f.mapping.field;
            let included = self
                .normalizer
                .params()
                .include_fields
                .iter()
                .any(|i| i == name);
            if normalize && included {
                let shape = WindowShape {
                    batch: 1,
                    timesteps: steps,
                    dim: f.dim,
                };
                self.normalizer.normalize(name, raw, shape, anchor)
            } else {
                Ok(raw.to_vec())
            }
        };
        let a = layout.action_dim();
        let mut actions = vec![0f32; t * a];
        for (f, raw) in layout.action_fields().iter().zip(&actions_raw) {
            let n = norm(f, raw, t)?;
            for (ti, row) in n.chunks_exact(f.dim).enumerate() {
                actions[ti * a + f.offset..][..f.dim].copy_from_slice(row);
            }
        }
        let pd = layout.proprio_dim();
        let mut proprioception = vec![0f32; p * pd];
        for (f, raw) in layout.proprio_fields().iter().zip(&proprio_raw) {
            let n = norm(f, raw, p)?;
            for (ti, row) in n.chunks_exact(f.dim).enumerate() {
                proprioception[ti * pd + f.offset..][..f.dim].copy_from_slice(row);
            }
        }

        let (images, image_slots) = self.images_for_processor(window);
        let pixel_values = self.image_processor.process(&images)?;
        let (prompt_text, input_ids) = match &self.text {
            TextPipeline::Tokenize(pp) => {
                let Prompt {
                    text, input_ids, ..
                } = pp.build(images.len(), &window.instruction)?;
                (text, input_ids)
            }
            TextPipeline::RenderOnly(tmpl) => (
                render_prompt(tmpl.as_ref(), images.len(), &window.instruction)?,
                Vec::new(),
            ),
        };
        let lowdim_before_normalization = layout
            .action_fields()
            .iter()
            .zip(actions_raw)
            .chain(layout.proprio_fields().iter().zip(proprio_raw))
            .map(|(f, v)| (f.mapping.field.clone(), v))
            .collect();
        Ok(EncodedReplan {
            inputs: ModelInputs {
                actions,
                actions_shape: [t, a],
                proprioception,
                proprioception_shape: [p, pd],
                past_mask: window.past_mask.clone(),
                pixel_values,
                images,
                image_slots,
                prompt_text,
                input_ids,
            },
            reference,
            lowdim_before_normalization,
        })
    }

    /// `get_images_for_processor` + the processor's missing-camera handling.
    fn images_for_processor(
        &self,
        window: &ReplanWindow<RgbImage>,
    ) -> (Vec<RgbImage>, Vec<ImageSlot>) {
        let mut found: Vec<(ImageSlot, Option<RgbImage>)> = Vec::new();
        for (slot, frame) in self.layout.image_slots().iter().zip(&window.images) {
            match frame {
                Some(fr) => found.push((
                    ImageSlot {
                        name: slot.name.clone(),
                        processed: !fr.reset_frame,
                    },
                    Some(fr.image.clone()),
                )),
                None if self.data.pad_missing_images => found.push((
                    ImageSlot {
                        name: slot.name.clone(),
                        processed: false,
                    },
                    None,
                )),
                None => {}
            }
        }
        // Padded slots get zeros shaped like the first present image, as the reference does.
        let pad = found
            .iter()
            .find_map(|(_, img)| img.as_ref().map(|i| (i.width(), i.height())));
        let mut images = Vec::with_capacity(found.len());
        let mut slots = Vec::with_capacity(found.len());
        for (slot, img) in found {
            match (img, pad) {
                (Some(i), _) => images.push(i),
                (None, Some((w, h))) => images.push(RgbImage::zeros(w, h)),
                (None, None) => continue,
            }
            slots.push(slot);
        }
        (images, slots)
    }

    /// `update_action` + `ActionMapping.from_action_model`: `chunk` is the model's normalized
    /// `[t_out, A]` output (t_out ≤ T, row-major), `reference` the one the window was encoded
    /// against.
    pub fn decode_chunk(
        &self,
        reference: &BTreeMap<String, Vec<f64>>,
        chunk: &[f32],
    ) -> Result<DecodedChunk> {
        let layout = &self.layout;
        let a = layout.action_dim();
        let t = layout.action_timesteps();
        if chunk.is_empty() || chunk.len() % a != 0 || chunk.len() / a > t {
            return Err(PolicyError::BadModelOutput {
                actual: chunk.len(),
                action_dim: a,
                max_timesteps: t,
            });
        }
        let t_out = chunk.len() / a;
        let mut full = chunk.to_vec();
        let last = chunk[(t_out - 1) * a..].to_vec();
        for _ in t_out..t {
            full.extend_from_slice(&last);
        }
        // Denormalize each field's slice in f32, then widen to f64.
        let mut fields: Vec<Vec<f64>> = Vec::with_capacity(layout.action_fields().len());
        for f in layout.action_fields() {
            let slice: Vec<f32> = full
                .chunks_exact(a)
                .flat_map(|row| row[f.offset..f.offset + f.dim].iter().copied())
                .collect();
            let shape = WindowShape {
                batch: 1,
                timesteps: t,
                dim: f.dim,
            };
            let d = self.normalizer.denormalize(
                &f.mapping.field,
                &slice,
                shape,
                Some(layout.past()),
            )?;
            fields.push(d.into_iter().map(f64::from).collect());
        }
        for g in &self.action_groups {
            let fields_ = layout.action_fields();
            let (fx, fr) = (&fields_[g.xyz], &fields_[g.rot]);
            let (rx, rr) = (
                arr::<3>(reference_of(reference, &fx.mapping.actual, fx, 3)?),
                arr::<6>(reference_of(reference, &fr.mapping.actual, fx, 6)?),
            );
            let (mut xs, mut rs) = (Vec::with_capacity(3 * t), Vec::with_capacity(6 * t));
            for ti in 0..t {
                let (x, r) = pose_to_absolute(
                    &arr(&fields[g.xyz][ti * 3..]),
                    &arr(&fields[g.rot][ti * 6..]),
                    &rx,
                    &rr,
                );
                xs.extend(x);
                rs.extend(r);
            }
            fields[g.xyz] = xs;
            fields[g.rot] = rs;
        }
        let rows = (0..t)
            .map(|ti| {
                let mut e = vec![0.0; a];
                for (f, vals) in layout.action_fields().iter().zip(&fields) {
                    e[f.offset..f.offset + f.dim]
                        .copy_from_slice(&vals[ti * f.dim..(ti + 1) * f.dim]);
                }
                e
            })
            .collect();
        Ok(DecodedChunk { rows, fresh: t_out })
    }
}

/// A reference entry of at least `len` values.
fn reference_of<'r>(
    reference: &'r BTreeMap<String, Vec<f64>>,
    key: &str,
    field: &LowdimField,
    len: usize,
) -> Result<&'r [f64]> {
    match reference.get(key) {
        Some(v) if v.len() >= len => Ok(v),
        Some(v) => Err(PolicyError::ShapeMismatch {
            what: format!("reference `{key}`"),
            expected: len,
            actual: v.len(),
        }),
        None => Err(PolicyError::MissingObservation {
            kind: "reference",
            name: key.into(),
            field: field.mapping.field.clone(),
        }),
    }
}

/// `_stack_fields`: per field, the f32 window of `rows`, relative fields encoded against the
/// reference (one SE(3) conversion per pose group).
fn stack_fields(
    reference: &BTreeMap<String, Vec<f64>>,
    rows: &[Vec<f64>],
    fields: &[LowdimField],
    groups: &[RelativePoseGroup],
) -> Result<Vec<Vec<f32>>> {
    let mut out: Vec<Vec<f32>> = fields
        .iter()
        .map(|f| {
            rows.iter()
                .flat_map(|e| e[f.offset..f.offset + f.dim].iter().map(|&v| v as f32))
                .collect()
        })
        .collect();
    for g in groups {
        let (fx, fr) = (&fields[g.xyz], &fields[g.rot]);
        let ref_pose = to_pose_matrix(
            &arr(reference_of(reference, &fx.mapping.actual, fx, 3)?),
            &arr(reference_of(reference, &fr.mapping.actual, fx, 6)?),
        );
        let ref_inv = inverse_lu(&ref_pose)?;
        let (mut xs, mut rs) = (Vec::new(), Vec::new());
        for e in rows {
            let (x, r) = pose_to_relative(&arr(&e[fx.offset..]), &arr(&e[fr.offset..]), &ref_inv);
            xs.extend(x.iter().map(|&v| v as f32));
            rs.extend(r.iter().map(|&v| v as f32));
        }
        out[g.xyz] = xs;
        out[g.rot] = rs;
    }
    Ok(out)
}
