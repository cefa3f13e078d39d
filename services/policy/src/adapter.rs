//! One robot client's policy state and step logic (`PolicyDataAdapter` driven by
//! `InferenceDiffusionPolicy.step`).
//!
//! What it owns: the absolute action buffer (past + 1 + future entries), the proprio buffer
//! (past + 1), the image buffer (one frame per image timestep), past_mask, the reference pose,
//! the gripper hysteresis state, the instruction and the open-loop counter; building the model
//! inputs at a replan and decoding the model's normalized chunk back into absolute actions.
//! The model call itself is a closure, so tests replay recorded chunks and the mesh client makes
//! a network call.
//!
//! In: [`Observation`]s. Out: [`StepOutput`] (the action to execute). Spec: foundry-vla.md §5.2,
//! §3 (relative encoding, denormalization, hysteresis); golden README `policy_io` →
//! `adapter_trace.json` ("Behaviors the trace pins").
//!
//! A step, as the reference orders it:
//! 1. after a reset request, reset from this observation: every action slot and proprio slot is
//!    the current actual pose, every image slot the *raw* frame, past_mask all false;
//! 2. absorb the observation: append proprio, push the preprocessed images, take the
//!    instruction, roll past_mask (`[F, T, F…]` after the first call, `[T, T, F…]` after);
//! 3. if `counter % open_loop_steps == open_loop_steps − 1`: set the reference to the current
//!    actual poses, encode the buffers relative to it in f64, round to f32, normalize per
//!    timestep, call the model, denormalize in f32, decode relative → absolute in f64, refill the
//!    buffer, and reset the counter to 0;
//! 4. execute `buffer[past]`, shift the buffer left duplicating the last entry, snap grippers
//!    through the hysteresis, and increment the counter.
//!
//! So the first model call happens on the 8th call after a reset and then every 7 calls.
//! If the model call fails, the observation has been absorbed but the action buffer and the
//! counter are untouched, so the next step replans again.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::error::{PolicyError, Result, StepError};
use crate::gripper::{GripperDebouncer, GripperDecision};
use crate::images::{center_crop, resize_and_crop_image, RgbImage};
use crate::normalizer::WindowShape;
use crate::observation::{ArmPose, FieldComponent, Observation, PosesAndGrippers};
use crate::poses::{
    inverse_lu, pose_to_absolute, pose_to_relative, rot6d_to_matrix, to_pose_matrix,
};
use crate::processor::PixelValues;
use crate::prompt::{render_prompt, Prompt};
use crate::spec::{LowdimField, PolicySpec, RelativePoseGroup, TextPipeline};

/// Where an image handed to the processor came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageSlot {
    /// `<camera>_t<index>`.
    pub name: String,
    /// false when the frame is a raw reset frame that never went through resize and crop.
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

/// Intermediate values of a replan, for logs and parity checks.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplanRecord {
    /// Reference values by actual field name.
    pub reference: BTreeMap<String, Vec<f64>>,
    /// Per field, the f32 window before normalization (`[T, d]` for actions, `[past + 1, d]` for
    /// proprio), relative fields already encoded.
    pub lowdim_before_normalization: Vec<(String, Vec<f32>)>,
    /// The absolute action buffer right after decoding the chunk.
    pub action_buffer_after_update: Vec<Vec<f64>>,
}

/// The result of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutput {
    /// The action to execute: translation, Gram-Schmidt rotation, snapped grippers.
    pub action: PosesAndGrippers,
    /// Whether the model was called on this step.
    pub replanned: bool,
    /// The open-loop counter after the step.
    pub open_loop_counter: usize,
    /// What the gripper hysteresis did.
    pub gripper_decisions: Vec<GripperDecision>,
    /// Set on replans.
    pub replan: Option<ReplanRecord>,
}

/// The xyz and rot_6d of one robot's action, gathered field by field.
type PoseParts = (Option<[f64; 3]>, Option<[f64; 6]>);

#[derive(Debug, Clone)]
struct Frame {
    image: RgbImage,
    processed: bool,
}

#[derive(Debug, Clone)]
struct AdapterState {
    action_buffer: Vec<Vec<f64>>,
    action_buffer_mask: Vec<bool>,
    proprio_buffer: Vec<Vec<f64>>,
    image_buffer: Vec<BTreeMap<String, Frame>>,
    reference: BTreeMap<String, Vec<f64>>,
    past_mask: Vec<bool>,
    gripper: GripperDebouncer,
}

/// One client's policy session (an `InferenceDiffusionPolicy` entry keyed by client id).
#[derive(Debug, Clone)]
pub struct PolicySession {
    spec: Arc<PolicySpec>,
    state: Option<AdapterState>,
    should_reset: bool,
    counter: usize,
    language_instruction: String,
}

fn read_fields(fields: &[LowdimField], obs: &Observation) -> Result<Vec<f64>> {
    let mut out = Vec::with_capacity(fields.iter().map(|f| f.dim).sum());
    for f in fields {
        out.extend(f.mapping.read(obs)?);
    }
    Ok(out)
}

fn arr<const N: usize>(v: &[f64]) -> [f64; N] {
    let mut a = [0.0; N];
    a.copy_from_slice(&v[..N]);
    a
}

impl PolicySession {
    /// A session that resets from its first observation.
    pub fn new(spec: Arc<PolicySpec>) -> Self {
        Self {
            spec,
            state: None,
            should_reset: true,
            counter: 0,
            language_instruction: "Do the task".into(),
        }
    }

    /// `reset_batch` for this client: the next step resets from its observation, and the
    /// open-loop counter restarts at 0.
    pub fn reset(&mut self) {
        self.should_reset = true;
        self.counter = 0;
    }

    /// The shared spec.
    pub fn spec(&self) -> &Arc<PolicySpec> {
        &self.spec
    }

    /// The open-loop counter.
    pub fn open_loop_counter(&self) -> usize {
        self.counter
    }

    /// The instruction the next prompt uses.
    pub fn language_instruction(&self) -> &str {
        &self.language_instruction
    }

    /// The absolute action buffer, one entry per timestep in the absolute action layout.
    pub fn action_buffer(&self) -> &[Vec<f64>] {
        self.state.as_ref().map_or(&[], |s| &s.action_buffer)
    }

    /// Which buffer entries are fresh predictions.
    pub fn action_buffer_mask(&self) -> &[bool] {
        self.state.as_ref().map_or(&[], |s| &s.action_buffer_mask)
    }

    /// The current past_mask.
    pub fn past_mask(&self) -> &[bool] {
        self.state.as_ref().map_or(&[], |s| &s.past_mask)
    }

    /// Gripper state (true = open) of an absolute gripper field.
    pub fn gripper_state(&self, field: &str) -> Option<bool> {
        self.state.as_ref()?.gripper.state(field)
    }

    /// `get_remaining_actions_in_buffer`: (fresh actions from the execution index on, slots).
    pub fn remaining_actions_in_buffer(&self) -> (usize, usize) {
        let mask = self.action_buffer_mask();
        let start = self.spec.past.min(mask.len());
        (
            mask[start..].iter().filter(|&&m| m).count(),
            mask.len() - start,
        )
    }

    /// Runs one policy step. `model` receives the inputs at a replan and returns the normalized
    /// chunk `[T, A]` (row-major, past rows included).
    pub fn step<F, E>(
        &mut self,
        obs: &Observation,
        mut model: F,
    ) -> std::result::Result<StepOutput, StepError<E>>
    where
        F: FnMut(ModelInputs) -> std::result::Result<Vec<f32>, E>,
    {
        if self.should_reset || self.state.is_none() {
            self.state = Some(self.initial_state(obs)?);
            self.should_reset = false;
        }
        let spec = Arc::clone(&self.spec);
        let state = self.state.as_mut().ok_or(PolicyError::NotReset)?;
        state.absorb(&spec, obs)?;
        self.language_instruction = obs.language_instruction.clone();

        let ol = spec.options.open_loop_steps;
        let replanned = self.counter % ol == ol - 1;
        let mut replan = None;
        if replanned {
            let mut next = state.clone();
            let (inputs, reference, lowdim) =
                next.model_inputs(&spec, obs, &self.language_instruction)?;
            let chunk = model(inputs).map_err(StepError::Model)?;
            next.update_action(&spec, &chunk)?;
            replan = Some(ReplanRecord {
                reference,
                lowdim_before_normalization: lowdim,
                action_buffer_after_update: next.action_buffer.clone(),
            });
            *state = next;
            self.counter = 0;
        }
        let (action, gripper_decisions) = state.step_action(&spec);
        self.counter += 1;
        Ok(StepOutput {
            action,
            replanned,
            open_loop_counter: self.counter,
            gripper_decisions,
            replan,
        })
    }

    fn initial_state(&self, obs: &Observation) -> Result<AdapterState> {
        let spec = &self.spec;
        let action = read_fields(&spec.action_fields, obs)?;
        let proprio = read_fields(&spec.proprio_fields, obs)?;
        let raw: BTreeMap<String, Frame> = spec
            .cameras
            .iter()
            .filter_map(|c| {
                obs.images.get(c).map(|img| {
                    (
                        c.clone(),
                        Frame {
                            image: img.clone(),
                            processed: false,
                        },
                    )
                })
            })
            .collect();
        let t = spec.action_timesteps();
        let mut state = AdapterState {
            action_buffer: vec![action; t],
            action_buffer_mask: (0..t).map(|i| i == 0).collect(),
            proprio_buffer: vec![proprio; spec.past + 1],
            image_buffer: vec![raw; spec.image_buffer_len],
            reference: BTreeMap::new(),
            past_mask: vec![false; t],
            gripper: GripperDebouncer::new(
                spec.gripper_fields.clone(),
                spec.options.gripper_open_threshold,
                spec.options.gripper_close_threshold,
            ),
        };
        state.update_reference(spec, obs)?;
        Ok(state)
    }
}

impl AdapterState {
    fn absorb(&mut self, spec: &PolicySpec, obs: &Observation) -> Result<()> {
        let proprio = read_fields(&spec.proprio_fields, obs)?;
        let mut frames = BTreeMap::new();
        for cam in &spec.cameras {
            if let Some(img) = obs.images.get(cam) {
                let (w, h) = spec.resize_size;
                let resized = resize_and_crop_image(img, w, h, spec.resize_method)?;
                let cropped = center_crop(&resized, spec.crop_hw.0, spec.crop_hw.1);
                frames.insert(
                    cam.clone(),
                    Frame {
                        image: cropped,
                        processed: true,
                    },
                );
            }
        }
        self.proprio_buffer.push(proprio);
        if self.proprio_buffer.len() > spec.past + 1 {
            self.proprio_buffer.remove(0);
        }
        if !self.image_buffer.is_empty() {
            self.image_buffer.push(frames);
            self.image_buffer.remove(0);
        }
        let past = spec.past;
        if past > 0 {
            self.past_mask.copy_within(1..past, 0);
            self.past_mask[past - 1] = true;
        }
        Ok(())
    }

    fn update_reference(&mut self, spec: &PolicySpec, obs: &Observation) -> Result<()> {
        for f in spec.action_fields.iter().chain(&spec.proprio_fields) {
            self.reference
                .insert(f.mapping.actual.clone(), f.mapping.read(obs)?);
        }
        Ok(())
    }

    /// `_stack_fields`: per field, the f32 window of `buffer`, relative fields encoded against
    /// the reference (one SE(3) conversion per pose group).
    fn stack_fields(
        &self,
        buffer: &[Vec<f64>],
        fields: &[LowdimField],
        groups: &[RelativePoseGroup],
    ) -> Result<Vec<Vec<f32>>> {
        let mut out: Vec<Vec<f32>> = fields
            .iter()
            .map(|f| {
                buffer
                    .iter()
                    .flat_map(|e| e[f.offset..f.offset + f.dim].iter().map(|&v| v as f32))
                    .collect()
            })
            .collect();
        for g in groups {
            let (fx, fr) = (&fields[g.xyz], &fields[g.rot]);
            let reference = |key: &str| {
                self.reference
                    .get(key)
                    .ok_or_else(|| PolicyError::MissingObservation {
                        kind: "reference",
                        name: key.into(),
                        field: fx.mapping.field.clone(),
                    })
            };
            let ref_pose = to_pose_matrix(
                &arr(reference(&fx.mapping.actual)?),
                &arr(reference(&fr.mapping.actual)?),
            );
            let ref_inv = inverse_lu(&ref_pose)?;
            let (mut xs, mut rs) = (Vec::new(), Vec::new());
            for e in buffer {
                let (x, r) =
                    pose_to_relative(&arr(&e[fx.offset..]), &arr(&e[fr.offset..]), &ref_inv);
                xs.extend(x.iter().map(|&v| v as f32));
                rs.extend(r.iter().map(|&v| v as f32));
            }
            out[g.xyz] = xs;
            out[g.rot] = rs;
        }
        Ok(out)
    }

    #[allow(clippy::type_complexity)]
    fn model_inputs(
        &mut self,
        spec: &PolicySpec,
        obs: &Observation,
        instruction: &str,
    ) -> Result<(
        ModelInputs,
        BTreeMap<String, Vec<f64>>,
        Vec<(String, Vec<f32>)>,
    )> {
        self.update_reference(spec, obs)?;
        let actions_raw = self.stack_fields(
            &self.action_buffer,
            &spec.action_fields,
            &spec.action_groups,
        )?;
        let proprio_raw = self.stack_fields(
            &self.proprio_buffer,
            &spec.proprio_fields,
            &spec.proprio_groups,
        )?;
        let t = self.action_buffer.len();
        let p = self.proprio_buffer.len();
        let normalize = spec.data.normalization.enabled;
        let anchor = Some(spec.past);
        let norm = |f: &LowdimField, raw: &[f32], steps: usize| -> Result<Vec<f32>> {
            let name = &f.mapping.field;
            if normalize
                && spec
                    .normalizer
                    .params()
                    .include_fields
                    .iter()
                    .any(|i| i == name)
            {
                spec.normalizer.normalize(
                    name,
                    raw,
                    WindowShape {
                        batch: 1,
                        timesteps: steps,
                        dim: f.dim,
                    },
                    anchor,
                )
            } else {
                Ok(raw.to_vec())
            }
        };
        let mut actions = vec![0f32; t * spec.action_dim];
        for (f, raw) in spec.action_fields.iter().zip(&actions_raw) {
            let n = norm(f, raw, t)?;
            for (ti, row) in n.chunks_exact(f.dim).enumerate() {
                actions[ti * spec.action_dim + f.offset..][..f.dim].copy_from_slice(row);
            }
        }
        let mut proprioception = vec![0f32; p * spec.proprio_dim];
        for (f, raw) in spec.proprio_fields.iter().zip(&proprio_raw) {
            let n = norm(f, raw, p)?;
            for (ti, row) in n.chunks_exact(f.dim).enumerate() {
                proprioception[ti * spec.proprio_dim + f.offset..][..f.dim].copy_from_slice(row);
            }
        }

        let (images, image_slots) = self.images_for_processor(spec);
        let pixel_values = spec.image_processor.process(&images)?;
        let (prompt_text, input_ids) = match &spec.text {
            TextPipeline::Tokenize(pp) => {
                let Prompt {
                    text, input_ids, ..
                } = pp.build(images.len(), instruction)?;
                (text, input_ids)
            }
            TextPipeline::RenderOnly(tmpl) => (
                render_prompt(tmpl.as_ref(), images.len(), instruction)?,
                Vec::new(),
            ),
        };
        let lowdim = spec
            .action_fields
            .iter()
            .zip(actions_raw)
            .chain(spec.proprio_fields.iter().zip(proprio_raw))
            .map(|(f, v)| (f.mapping.field.clone(), v))
            .collect();
        let inputs = ModelInputs {
            actions,
            actions_shape: [t, spec.action_dim],
            proprioception,
            proprioception_shape: [p, spec.proprio_dim],
            past_mask: self.past_mask.clone(),
            pixel_values,
            images,
            image_slots,
            prompt_text,
            input_ids,
        };
        Ok((inputs, self.reference.clone(), lowdim))
    }

    /// `get_images_for_processor` + the processor's missing-camera handling.
    fn images_for_processor(&self, spec: &PolicySpec) -> (Vec<RgbImage>, Vec<ImageSlot>) {
        let mut found: Vec<(ImageSlot, Option<RgbImage>)> = Vec::new();
        for slot in &spec.image_slots {
            let frame = self
                .image_buffer
                .get(slot.buffer_index)
                .and_then(|f| f.get(&slot.camera));
            match frame {
                Some(fr) => found.push((
                    ImageSlot {
                        name: slot.name.clone(),
                        processed: fr.processed,
                    },
                    Some(fr.image.clone()),
                )),
                None if spec.data.pad_missing_images => found.push((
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

    /// `update_action` + `ActionMapping.from_action_model`.
    fn update_action(&mut self, spec: &PolicySpec, chunk: &[f32]) -> Result<()> {
        let a = spec.action_dim;
        let t = self.action_buffer.len();
        if chunk.is_empty() || chunk.len() % a != 0 || chunk.len() / a > t {
            return Err(PolicyError::BadModelOutput {
                actual: chunk.len(),
                action_dim: a,
                max_timesteps: t,
            });
        }
        let t_out = chunk.len() / a;
        let missing = t - t_out;
        let mut full = chunk.to_vec();
        let last = chunk[(t_out - 1) * a..].to_vec();
        for _ in 0..missing {
            full.extend_from_slice(&last);
        }
        // Denormalize each field's slice in f32, then widen to f64.
        let mut fields: Vec<Vec<f64>> = Vec::with_capacity(spec.action_fields.len());
        for f in &spec.action_fields {
            let slice: Vec<f32> = full
                .chunks_exact(a)
                .flat_map(|row| row[f.offset..f.offset + f.dim].iter().copied())
                .collect();
            let shape = WindowShape {
                batch: 1,
                timesteps: t,
                dim: f.dim,
            };
            let d =
                spec.normalizer
                    .denormalize(&f.mapping.field, &slice, shape, Some(spec.past))?;
            fields.push(d.into_iter().map(f64::from).collect());
        }
        for g in &spec.action_groups {
            let (fx, fr) = (&spec.action_fields[g.xyz], &spec.action_fields[g.rot]);
            let get = |key: &str| {
                self.reference
                    .get(key)
                    .ok_or_else(|| PolicyError::MissingObservation {
                        kind: "reference",
                        name: key.into(),
                        field: fx.mapping.field.clone(),
                    })
            };
            let (rx, rr) = (
                arr::<3>(get(&fx.mapping.actual)?),
                arr::<6>(get(&fr.mapping.actual)?),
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
        self.action_buffer = (0..t)
            .map(|ti| {
                let mut e = vec![0.0; a];
                for (f, vals) in spec.action_fields.iter().zip(&fields) {
                    e[f.offset..f.offset + f.dim]
                        .copy_from_slice(&vals[ti * f.dim..(ti + 1) * f.dim]);
                }
                e
            })
            .collect();
        self.action_buffer_mask = (0..t).map(|i| i < t_out).collect();
        Ok(())
    }

    /// `step_action` (no lag compensation) + hysteresis + `create_pose_and_gripper`.
    fn step_action(&mut self, spec: &PolicySpec) -> (PosesAndGrippers, Vec<GripperDecision>) {
        let idx = spec.past.min(self.action_buffer.len().saturating_sub(1));
        let mut current = self.action_buffer[idx].clone();
        if let Some(last) = self.action_buffer.last().cloned() {
            self.action_buffer.remove(0);
            self.action_buffer.push(last);
        }
        self.action_buffer_mask.remove(0);
        self.action_buffer_mask.push(false);

        let mut decisions = Vec::new();
        for f in &spec.action_fields {
            if matches!(f.mapping.component, FieldComponent::Gripper { .. }) {
                if let Some(d) = self
                    .gripper
                    .debounce(&f.mapping.absolute, current[f.offset])
                {
                    current[f.offset] = d.snapped;
                    decisions.push(d);
                }
            }
        }
        let mut out = PosesAndGrippers::default();
        let mut partial: BTreeMap<&str, PoseParts> = BTreeMap::new();
        for f in &spec.action_fields {
            let v = &current[f.offset..f.offset + f.dim];
            match &f.mapping.component {
                FieldComponent::Gripper { gripper } => {
                    out.grippers.insert(gripper.clone(), v[0]);
                }
                FieldComponent::Xyz { robot } => partial.entry(robot).or_default().0 = Some(arr(v)),
                FieldComponent::Rot6d { robot } => {
                    partial.entry(robot).or_default().1 = Some(arr(v))
                }
            }
        }
        for (robot, parts) in partial {
            // The spec guarantees both parts exist for every robot.
            if let (Some(translation), Some(rot)) = parts {
                out.poses.insert(
                    robot.to_string(),
                    ArmPose {
                        translation,
                        rotation: rot6d_to_matrix(&rot),
                    },
                );
            }
        }
        (out, decisions)
    }
}
