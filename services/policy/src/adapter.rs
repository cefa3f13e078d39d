//! One robot client's in-process policy session (`InferenceDiffusionPolicy.step` with its
//! `PolicyDataAdapter`): the buffers and cadence of [`crate::cadence`] plus the encoding and
//! decoding of [`crate::replan`], with the model call as a closure.
//!
//! What it owns: gluing the three steps of a policy step together for a caller that has the
//! model at hand (tests replay recorded chunks, the mesh reference runs the in-process runtime).
//! A robot that reaches the model over the network uses the same two halves through
//! `vla-robot` and `vla-gateway` instead.
//!
//! In: [`Observation`]s. Out: [`StepOutput`] (the action to execute). Spec: foundry-vla.md §5.2,
//! §3; golden README `policy_io` → `adapter_trace.json` ("Behaviors the trace pins").
//!
//! So the first model call happens on the 8th call after a reset and then every 7 calls (with
//! open_loop_steps 8). If the model call fails, the observation has been absorbed but the action
//! buffer and the counter are untouched, so the next step replans again.

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::cadence::PolicyState;
use crate::error::{Result, StepError};
use crate::gripper::GripperDecision;
use crate::images::RgbImage;
use crate::observation::{Observation, PosesAndGrippers};
pub use crate::replan::{ImageSlot, ModelInputs};
use crate::spec::PolicySpec;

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

/// One client's policy session (an `InferenceDiffusionPolicy` entry keyed by client id).
#[derive(Debug, Clone)]
pub struct PolicySession {
    spec: Arc<PolicySpec>,
    state: PolicyState<RgbImage>,
}

impl PolicySession {
    /// A session that resets from its first observation.
    pub fn new(spec: Arc<PolicySpec>) -> Self {
        let state = PolicyState::new(Arc::clone(spec.layout()));
        Self { spec, state }
    }

    /// `reset_batch` for this client: the next step resets from its observation, and the
    /// open-loop counter restarts at 0.
    pub fn reset(&mut self) {
        self.state.reset();
    }

    /// The shared spec.
    pub fn spec(&self) -> &Arc<PolicySpec> {
        &self.spec
    }

    /// The buffers and cadence.
    pub fn state(&self) -> &PolicyState<RgbImage> {
        &self.state
    }

    /// The open-loop counter.
    pub fn open_loop_counter(&self) -> usize {
        self.state.open_loop_counter()
    }

    /// The instruction the next prompt uses.
    pub fn language_instruction(&self) -> &str {
        self.state.language_instruction()
    }

    /// The absolute action buffer, one entry per timestep in the absolute action layout.
    pub fn action_buffer(&self) -> &[Vec<f64>] {
        self.state.action_buffer()
    }

    /// Which buffer entries are fresh predictions.
    pub fn action_buffer_mask(&self) -> &[bool] {
        self.state.action_buffer_mask()
    }

    /// The current past_mask.
    pub fn past_mask(&self) -> &[bool] {
        self.state.past_mask()
    }

    /// Gripper state (true = open) of an absolute gripper field.
    pub fn gripper_state(&self, field: &str) -> Option<bool> {
        self.state.gripper_state(field)
    }

    /// `get_remaining_actions_in_buffer`: (fresh actions from the execution index on, slots).
    pub fn remaining_actions_in_buffer(&self) -> (usize, usize) {
        self.state.remaining_actions_in_buffer()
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
        let spec = Arc::clone(&self.spec);
        let window = self.state.observe(
            &obs.actual,
            &obs.images,
            &obs.language_instruction,
            |_, img: &RgbImage| -> Result<RgbImage> { spec.preprocess_frame(img) },
        )?;
        let mut replan = None;
        if let Some(window) = window {
            let encoded = spec.encode_window(&window)?;
            let chunk = model(encoded.inputs).map_err(StepError::Model)?;
            let decoded = spec.decode_chunk(&encoded.reference, &chunk)?;
            replan = Some(ReplanRecord {
                reference: encoded.reference,
                lowdim_before_normalization: encoded.lowdim_before_normalization,
                action_buffer_after_update: decoded.rows.clone(),
            });
            self.state.apply_chunk(decoded.rows, decoded.fresh)?;
        }
        let executed = self.state.execute()?;
        Ok(StepOutput {
            action: executed.action,
            replanned: executed.replanned,
            open_loop_counter: executed.open_loop_counter,
            gripper_decisions: executed.gripper_decisions,
            replan,
        })
    }
}
