//! One client's buffers and replan cadence (`PolicyDataAdapter` state driven by
//! `InferenceDiffusionPolicy.step`), independent of where the model runs.
//!
//! What it owns: the absolute action buffer (past + 1 + future entries) and its freshness mask,
//! the measured states of the last past + 1 steps (the proprio buffer), the image buffer (one
//! frame per camera and image timestep), past_mask, the gripper hysteresis, the instruction and
//! the open-loop counter. It decides *when* to replan and hands out the [`ReplanWindow`]; turning
//! a window into model tensors and a chunk back into absolute actions is [`crate::replan`]'s job,
//! and the model call is the caller's. So the same state serves the in-process
//! [`crate::PolicySession`] and a robot-side client that asks a gateway over the network.
//!
//! In: measured states, camera frames and instructions. Out: [`ExecutedAction`]s.
//! Spec: foundry-vla.md §5.2; golden README `policy_io` → "Behaviors the trace pins".
//!
//! A step, in the reference's order, is three calls:
//! 1. [`PolicyState::observe`]: after a reset request, reset from this observation (every action
//!    slot the current actual action, every state slot this state, every image slot the *raw*
//!    frame, past_mask all false); then absorb it (append the state, push the preprocessed
//!    frames, take the instruction, roll past_mask). When
//!    `counter % open_loop_steps == open_loop_steps − 1` it returns the window to replan from.
//! 2. only then, after the model call succeeded: [`PolicyState::apply_chunk`] with the decoded
//!    absolute rows, which refills the buffer and resets the counter;
//! 3. [`PolicyState::execute`]: take `buffer[past]`, shift the buffer left duplicating the last
//!    entry, snap the grippers, increment the counter.
//!
//! If the model call fails, skip steps 2 and 3: the observation stays absorbed while the buffer
//! and counter are untouched, so the next step replans again. `execute` refuses to run while a
//! returned window has not been applied, so a caller cannot silently skip a replan.
//!
//! The frame type `I` is whatever the caller buffers: preprocessed crops in-process, the camera's
//! own bytes on a robot (the gateway preprocesses them).

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::error::{PolicyError, Result};
use crate::gripper::{GripperDebouncer, GripperDecision};
use crate::layout::PolicyLayout;
use crate::observation::{FieldComponent, PosesAndGrippers};

/// One buffered camera frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame<I> {
    /// The frame.
    pub image: I,
    /// True for a frame stored at reset, which the reference hands to the processor without its
    /// resize-and-crop.
    pub reset_frame: bool,
}

/// Everything a replan reads, as the reference has it right before `get_model_input`.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplanWindow<I> {
    /// One entry per image slot of the layout, in model order; `None` when the camera never sent
    /// a frame for that slot.
    pub images: Vec<Option<Frame<I>>>,
    /// Measured states of the last past + 1 steps, oldest first; the last is now and is the
    /// reference of the relative poses.
    pub states: Vec<PosesAndGrippers>,
    /// The absolute action buffer, `past + 1 + future` rows; rows `..past` are the executed
    /// actions the sampler in-paints.
    pub actions: Vec<Vec<f64>>,
    /// past_mask, one entry per action row.
    pub past_mask: Vec<bool>,
    /// The instruction of this step.
    pub instruction: String,
}

/// The result of [`PolicyState::execute`].
#[derive(Debug, Clone, PartialEq)]
pub struct ExecutedAction {
    /// The command: translation, Gram-Schmidt rotation, snapped grippers.
    pub action: PosesAndGrippers,
    /// The absolute action vector before hysteresis.
    pub raw: Vec<f64>,
    /// Whether this step applied a fresh chunk.
    pub replanned: bool,
    /// The open-loop counter after the step.
    pub open_loop_counter: usize,
    /// What the gripper hysteresis did.
    pub gripper_decisions: Vec<GripperDecision>,
}

#[derive(Debug, Clone)]
struct Buffers<I> {
    actions: Vec<Vec<f64>>,
    actions_fresh: Vec<bool>,
    states: Vec<PosesAndGrippers>,
    images: Vec<BTreeMap<String, Frame<I>>>,
    past_mask: Vec<bool>,
    gripper: GripperDebouncer,
}

/// One client's policy state.
#[derive(Debug, Clone)]
pub struct PolicyState<I> {
    layout: Arc<PolicyLayout>,
    buffers: Option<Buffers<I>>,
    should_reset: bool,
    counter: usize,
    instruction: String,
    pending_replan: bool,
    replanned: bool,
}

impl<I: Clone> PolicyState<I> {
    /// A state that resets from its first observation.
    pub fn new(layout: Arc<PolicyLayout>) -> Self {
        Self {
            layout,
            buffers: None,
            should_reset: true,
            counter: 0,
            instruction: "Do the task".into(),
            pending_replan: false,
            replanned: false,
        }
    }

    /// `reset_batch`: the next observation resets the buffers, the counter restarts at 0.
    pub fn reset(&mut self) {
        self.should_reset = true;
        self.counter = 0;
        self.pending_replan = false;
    }

    /// The layout.
    pub fn layout(&self) -> &Arc<PolicyLayout> {
        &self.layout
    }

    /// The open-loop counter.
    pub fn open_loop_counter(&self) -> usize {
        self.counter
    }

    /// The instruction the next prompt uses.
    pub fn language_instruction(&self) -> &str {
        &self.instruction
    }

    /// The absolute action buffer.
    pub fn action_buffer(&self) -> &[Vec<f64>] {
        self.buffers.as_ref().map_or(&[], |b| &b.actions)
    }

    /// Which buffer entries are fresh predictions.
    pub fn action_buffer_mask(&self) -> &[bool] {
        self.buffers.as_ref().map_or(&[], |b| &b.actions_fresh)
    }

    /// The current past_mask.
    pub fn past_mask(&self) -> &[bool] {
        self.buffers.as_ref().map_or(&[], |b| &b.past_mask)
    }

    /// Gripper state (true = open) of an absolute gripper field.
    pub fn gripper_state(&self, field: &str) -> Option<bool> {
        self.buffers.as_ref()?.gripper.state(field)
    }

    /// `get_remaining_actions_in_buffer`: (fresh actions from the execution index on, slots).
    pub fn remaining_actions_in_buffer(&self) -> (usize, usize) {
        let mask = self.action_buffer_mask();
        let start = self.layout.past().min(mask.len());
        (
            mask[start..].iter().filter(|&&m| m).count(),
            mask.len() - start,
        )
    }

    /// Step 1: resets if asked, absorbs the observation, and returns the window when this step
    /// replans. `preprocess` turns a camera frame into what the buffer keeps (the reference's
    /// resize-and-crop); it is not applied to reset frames.
    pub fn observe<P>(
        &mut self,
        actual: &PosesAndGrippers,
        images: &BTreeMap<String, I>,
        instruction: &str,
        mut preprocess: P,
    ) -> Result<Option<ReplanWindow<I>>>
    where
        P: FnMut(&str, &I) -> Result<I>,
    {
        self.pending_replan = false;
        self.replanned = false;
        let layout = Arc::clone(&self.layout);
        if self.should_reset || self.buffers.is_none() {
            self.buffers = Some(initial_buffers(&layout, actual, images)?);
            self.should_reset = false;
        }
        // Read every field now, as the reference does on each call, so a missing arm is an error
        // at this step rather than at the next replan.
        layout.read_proprio(actual)?;
        layout.read_action(actual)?;
        let mut frames = BTreeMap::new();
        for cam in layout.cameras() {
            if let Some(img) = images.get(cam) {
                frames.insert(
                    cam.clone(),
                    Frame {
                        image: preprocess(cam, img)?,
                        reset_frame: false,
                    },
                );
            }
        }
        let b = self.buffers.as_mut().ok_or(PolicyError::NotReset)?;
        b.states.push(actual.clone());
        if b.states.len() > layout.past() + 1 {
            b.states.remove(0);
        }
        if !b.images.is_empty() {
            b.images.push(frames);
            b.images.remove(0);
        }
        let past = layout.past();
        if past > 0 {
            b.past_mask.copy_within(1..past, 0);
            b.past_mask[past - 1] = true;
        }
        self.instruction = instruction.to_string();

        let ol = layout.options().open_loop_steps;
        if self.counter % ol != ol - 1 {
            return Ok(None);
        }
        let window = ReplanWindow {
            images: layout
                .image_slots()
                .iter()
                .map(|slot| {
                    b.images
                        .get(slot.buffer_index)
                        .and_then(|f| f.get(&slot.camera))
                        .cloned()
                })
                .collect(),
            states: b.states.clone(),
            actions: b.actions.clone(),
            past_mask: b.past_mask.clone(),
            instruction: self.instruction.clone(),
        };
        self.pending_replan = true;
        Ok(Some(window))
    }

    /// Step 2: `update_action` with decoded absolute rows, of which the first `fresh` are model
    /// outputs (the rest padding). Resets the counter.
    pub fn apply_chunk(&mut self, rows: Vec<Vec<f64>>, fresh: usize) -> Result<()> {
        let layout = Arc::clone(&self.layout);
        let b = self.buffers.as_mut().ok_or(PolicyError::NotReset)?;
        let t = layout.action_timesteps();
        if rows.len() != t || fresh > t {
            return Err(PolicyError::ShapeMismatch {
                what: "decoded action chunk (timesteps)".into(),
                expected: t,
                actual: rows.len(),
            });
        }
        if let Some(row) = rows.iter().find(|r| r.len() != layout.action_dim()) {
            return Err(PolicyError::ShapeMismatch {
                what: "decoded action chunk (row width)".into(),
                expected: layout.action_dim(),
                actual: row.len(),
            });
        }
        b.actions = rows;
        b.actions_fresh = (0..t).map(|i| i < fresh).collect();
        self.counter = 0;
        self.pending_replan = false;
        self.replanned = true;
        Ok(())
    }

    /// Step 3: `step_action` (no lag compensation) + hysteresis + `create_pose_and_gripper`.
    pub fn execute(&mut self) -> Result<ExecutedAction> {
        if self.pending_replan {
            return Err(PolicyError::ReplanPending);
        }
        let layout = Arc::clone(&self.layout);
        let b = self.buffers.as_mut().ok_or(PolicyError::NotReset)?;
        let idx = layout.past().min(b.actions.len().saturating_sub(1));
        let raw = b.actions.get(idx).cloned().ok_or(PolicyError::NotReset)?;
        if let Some(last) = b.actions.last().cloned() {
            b.actions.remove(0);
            b.actions.push(last);
        }
        if !b.actions_fresh.is_empty() {
            b.actions_fresh.remove(0);
            b.actions_fresh.push(false);
        }
        let mut current = raw.clone();
        let mut gripper_decisions = Vec::new();
        for f in layout.action_fields() {
            if matches!(f.mapping.component, FieldComponent::Gripper { .. }) {
                if let Some(d) = b.gripper.debounce(&f.mapping.absolute, current[f.offset]) {
                    current[f.offset] = d.snapped;
                    gripper_decisions.push(d);
                }
            }
        }
        let action = layout.executable(&current)?;
        self.counter += 1;
        Ok(ExecutedAction {
            action,
            raw,
            replanned: std::mem::take(&mut self.replanned),
            open_loop_counter: self.counter,
            gripper_decisions,
        })
    }
}

fn initial_buffers<I: Clone>(
    layout: &PolicyLayout,
    actual: &PosesAndGrippers,
    images: &BTreeMap<String, I>,
) -> Result<Buffers<I>> {
    let action = layout.read_action(actual)?;
    layout.read_proprio(actual)?;
    let raw: BTreeMap<String, Frame<I>> = layout
        .cameras()
        .iter()
        .filter_map(|c| {
            images.get(c).map(|img| {
                (
                    c.clone(),
                    Frame {
                        image: img.clone(),
                        reset_frame: true,
                    },
                )
            })
        })
        .collect();
    let t = layout.action_timesteps();
    Ok(Buffers {
        actions: vec![action; t],
        actions_fresh: (0..t).map(|i| i == 0).collect(),
        states: vec![actual.clone(); layout.past() + 1],
        images: vec![raw; layout.image_buffer_len()],
        past_mask: vec![false; t],
        gripper: GripperDebouncer::new(
            layout.gripper_fields().to_vec(),
            layout.options().gripper_open_threshold,
            layout.options().gripper_close_threshold,
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout::LayoutParams;
    use crate::observation::ArmPose;
    use crate::spec::PolicyOptions;

    fn layout(open_loop_steps: usize) -> Arc<PolicyLayout> {
        let mut options = PolicyOptions::lbm_launch_defaults();
        options.open_loop_steps = open_loop_steps;
        Arc::new(
            PolicyLayout::new(LayoutParams {
                action_fields: vec![
                    "robot__action__poses__a__xyz".into(),
                    "robot__action__poses__a__rot_6d".into(),
                ],
                proprioception_fields: vec!["robot__actual__poses__a__xyz".into()],
                image_names: vec!["cam_t-1".into(), "cam_t0".into()],
                past: 2,
                future: 1,
                grippers: vec![],
                options,
                pad_missing_images: false,
            })
            .unwrap(),
        )
    }

    fn state(x: f64) -> PosesAndGrippers {
        let mut s = PosesAndGrippers::default();
        s.poses.insert(
            "a".into(),
            ArmPose {
                translation: [x, 0.0, 0.0],
                rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            },
        );
        s
    }

    fn frames(v: u8) -> BTreeMap<String, u8> {
        [("cam".to_string(), v)].into()
    }

    #[test]
    fn first_replan_on_the_eighth_call_then_every_seventh() {
        let mut s = PolicyState::new(layout(8));
        let mut replans = Vec::new();
        for call in 1..=23u8 {
            let w = s
                .observe(
                    &state(call as f64),
                    &frames(call),
                    "go",
                    |_, &v| Ok(v + 100),
                )
                .unwrap();
            if let Some(w) = w {
                replans.push(call);
                let t = w.actions.len();
                s.apply_chunk(vec![vec![call as f64; 9]; t], t).unwrap();
            }
            let out = s.execute().unwrap();
            assert_eq!(out.replanned, replans.last() == Some(&call));
        }
        assert_eq!(replans, [8, 15, 22]);
    }

    #[test]
    fn a_replan_on_call_one_sees_the_raw_reset_frame_at_t_minus_1() {
        let mut s = PolicyState::new(layout(1));
        let w = s
            .observe(&state(0.5), &frames(7), "go", |_, &v| Ok(v + 100))
            .unwrap()
            .expect("replans on call 1");
        assert_eq!(
            w.images,
            [
                Some(Frame {
                    image: 7,
                    reset_frame: true
                }),
                Some(Frame {
                    image: 107,
                    reset_frame: false
                })
            ]
        );
        assert_eq!(w.past_mask, [false, true, false, false]);
        assert_eq!(w.states.len(), 3);
        assert_eq!(w.actions[0][0], 0.5);
    }

    #[test]
    fn an_unapplied_replan_blocks_execution_and_is_retried() {
        let mut s = PolicyState::new(layout(2));
        s.observe(&state(0.0), &frames(1), "go", |_, &v| Ok(v))
            .unwrap();
        s.execute().unwrap();
        assert!(s
            .observe(&state(0.0), &frames(2), "go", |_, &v| Ok(v))
            .unwrap()
            .is_some());
        assert!(matches!(s.execute(), Err(PolicyError::ReplanPending)));
        assert_eq!(s.open_loop_counter(), 1);
        // The model call failed: the next observation replans again.
        assert!(s
            .observe(&state(0.0), &frames(3), "go", |_, &v| Ok(v))
            .unwrap()
            .is_some());
        let bad = s.apply_chunk(vec![vec![0.0; 9]; 3], 3).unwrap_err();
        assert!(matches!(
            bad,
            PolicyError::ShapeMismatch { expected: 4, .. }
        ));
        s.apply_chunk(vec![vec![0.25; 9]; 4], 4).unwrap();
        assert_eq!(s.execute().unwrap().raw[0], 0.25);
    }
}
