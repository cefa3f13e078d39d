//! [`PolicyFront`]: one observation window in, one decoded action chunk out, through the router.
//!
//! What it owns: checking a window against the served policy's layout, the image chain (decode,
//! the preprocessing resize-and-crop for frames that are not reset frames, the SmolVLM2
//! processor), the prompt, relative encoding and normalization
//! ([`vla_policy::PolicySpec::encode_window`]), the [`InferRequest`] to the router over the shared
//! Zenoh session (`vla_router::client`), and decoding the normalized chunk back into absolute
//! actions ([`vla_policy::PolicySpec::decode_chunk`]). It keeps no per-robot state: the window
//! carries everything a replan reads, so any number of robots (or openpi connections, whose
//! per-connection state lives in `vla-openpi`) share one front.
//!
//! In: [`ActWindow`] (built from an `ActRequest` frame by [`ActWindow::from_request`], or by an
//! adapter such as the openpi endpoint). Out: [`ActionChunk`], or a [`GatewayError`] whose
//! [`GatewayError::code`] is the wire code. Spec: foundry-vla.md §3, §5.2–5.4.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use vla_mesh_protocol::act::{
    image_tensor_name, ActRequest, ActionStep, PolicyInfo, MAX_ACT_IMAGES,
    MAX_ACT_INSTRUCTION_BYTES, MAX_ACT_NAME_BYTES, MAX_ACT_STEPS,
};
use vla_mesh_protocol::messages::tensor_names as names;
use vla_mesh_protocol::{InferOutcome, InferRequest, StageTimings, WireTensor};
use vla_policy::{
    AbsoluteAction, EncodedReplan, Frame, PolicyLayout, PolicySpec, PosesAndGrippers, ReplanWindow,
    RgbImage,
};
use vla_robot::wire::{action_from_wire, action_to_wire, layout_to_info, state_from_wire};
use vla_robot::CameraImage;
use zenoh::Session;

use crate::error::GatewayError;

/// Settings of a front.
#[derive(Debug, Clone, PartialEq)]
pub struct FrontConfig {
    /// Fleet of the router's key expressions.
    pub fleet: String,
    /// The model id the router serves the policy's model under (and the act key's `<model>`).
    pub model_id: String,
    /// Deadline of windows that carry none.
    pub default_timeout: Duration,
    /// Extra wait beyond a request's deadline for the router's reply to travel back.
    pub router_margin: Duration,
}

impl FrontConfig {
    /// Fleet `default`, a 10 s default deadline, 2 s margin.
    pub fn new(model_id: impl Into<String>) -> Self {
        Self {
            fleet: "default".into(),
            model_id: model_id.into(),
            default_timeout: Duration::from_secs(10),
            router_margin: Duration::from_secs(2),
        }
    }
}

/// One camera frame of a window.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowImage {
    /// The camera's semantic name.
    pub camera: String,
    /// The image index: 0 now, −1 the previous frame.
    pub frame: i64,
    /// The frame as captured.
    pub image: CameraImage,
    /// A reset-time frame the reference hands to the processor without resize-and-crop.
    pub reset_frame: bool,
}

/// Everything one replan reads, in robot terms.
#[derive(Debug, Clone, PartialEq)]
pub struct ActWindow {
    /// The robot (logs, the router's per-robot accounting).
    pub robot_id: String,
    /// The instruction.
    pub instruction: String,
    /// One frame per image slot of the policy (slots may be missing only when the policy pads
    /// missing cameras).
    pub images: Vec<WindowImage>,
    /// Measured states of the last `past + 1` steps, oldest first; the last is now.
    pub states: Vec<PosesAndGrippers>,
    /// The `past` executed actions, oldest first.
    pub past_actions: Vec<AbsoluteAction>,
    /// Which past actions are valid; `None` means all.
    pub past_mask: Option<Vec<bool>>,
    /// The sampler's noise seed; `None` lets the mesh choose.
    pub noise_seed: Option<u64>,
    /// The deadline; `None` takes the front's default.
    pub timeout: Option<Duration>,
}

impl ActWindow {
    /// The window of an act request frame's body and tensors (one `u8` tensor per image entry,
    /// named `<camera>_t<frame>`; nothing else).
    pub fn from_request(
        request: ActRequest,
        mut tensors: Vec<WireTensor>,
    ) -> Result<Self, GatewayError> {
        let invalid = |field: &str, reason: String| GatewayError::InvalidRequest {
            field: field.into(),
            reason,
        };
        if request.robot_id.len() > MAX_ACT_NAME_BYTES {
            return Err(invalid(
                "robot_id",
                format!(
                    "{} bytes, over {MAX_ACT_NAME_BYTES}",
                    request.robot_id.len()
                ),
            ));
        }
        if request.instruction.len() > MAX_ACT_INSTRUCTION_BYTES {
            return Err(invalid(
                "instruction",
                format!(
                    "{} bytes, over {MAX_ACT_INSTRUCTION_BYTES}",
                    request.instruction.len()
                ),
            ));
        }
        for (field, len, limit) in [
            ("images", request.images.len(), MAX_ACT_IMAGES),
            ("states", request.states.len(), MAX_ACT_STEPS),
            ("past_actions", request.past_actions.len(), MAX_ACT_STEPS),
        ] {
            if len > limit {
                return Err(invalid(
                    field,
                    format!("{len} entries, over the limit of {limit}"),
                ));
            }
        }
        if tensors.len() != request.images.len() {
            return Err(invalid(
                "tensors",
                format!(
                    "{} tensors for {} image entries (one u8 tensor per entry, nothing else)",
                    tensors.len(),
                    request.images.len()
                ),
            ));
        }
        let mut images = Vec::with_capacity(request.images.len());
        for entry in &request.images {
            let name = image_tensor_name(&entry.camera, entry.frame);
            if entry.camera.is_empty() || entry.camera.len() > MAX_ACT_NAME_BYTES {
                return Err(invalid(
                    "images.camera",
                    format!(
                        "{} bytes, expected 1..={MAX_ACT_NAME_BYTES}",
                        entry.camera.len()
                    ),
                ));
            }
            let at = tensors.iter().position(|t| t.name == name).ok_or_else(|| {
                invalid(
                    &format!("images[{name}]"),
                    "no tensor of that name (or listed twice)".into(),
                )
            })?;
            let tensor = tensors.swap_remove(at);
            images.push(WindowImage {
                camera: entry.camera.clone(),
                frame: entry.frame,
                image: CameraImage::from_wire(entry, tensor)?,
                reset_frame: entry.reset_frame,
            });
        }
        let states = request
            .states
            .iter()
            .enumerate()
            .map(|(i, s)| state_from_wire(&format!("states[{i}]"), s))
            .collect::<Result<Vec<_>, _>>()?;
        let past_actions = request
            .past_actions
            .iter()
            .enumerate()
            .map(|(i, s)| action_from_wire(&format!("past_actions[{i}]"), s))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            robot_id: request.robot_id,
            instruction: request.instruction,
            images,
            states,
            past_actions,
            past_mask: request.past_mask,
            noise_seed: request.noise_seed,
            timeout: (request.timeout_ms > 0)
                .then(|| Duration::from_millis(u64::from(request.timeout_ms))),
        })
    }
}

/// A decoded chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct ActionChunk {
    /// `past + 1 + future` absolute actions; step `past` executes now. Grippers are raw (the
    /// hysteresis is per-robot state).
    pub steps: Vec<AbsoluteAction>,
    /// The same actions as vectors in the layout's order.
    pub rows: Vec<Vec<f64>>,
    /// How many leading steps came from the model.
    pub fresh: usize,
    /// The router's timings.
    pub timings: StageTimings,
    /// Milliseconds of gateway pre- and post-processing.
    pub gateway_ms: f32,
}

impl ActionChunk {
    /// The steps as they go on the wire, with executable rotations.
    pub fn wire_steps(&self) -> Vec<ActionStep> {
        self.steps.iter().map(|a| action_to_wire(a, true)).collect()
    }
}

struct Inner {
    session: Session,
    spec: Arc<PolicySpec>,
    config: FrontConfig,
    next_request_id: AtomicU64,
}

/// The reusable core of the gateway; cheap to clone.
#[derive(Clone)]
pub struct PolicyFront {
    inner: Arc<Inner>,
}

impl std::fmt::Debug for PolicyFront {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyFront")
            .field("config", &self.inner.config)
            .finish_non_exhaustive()
    }
}

impl PolicyFront {
    /// A front that reaches the router through `session`.
    pub fn new(session: Session, spec: Arc<PolicySpec>, config: FrontConfig) -> Self {
        Self {
            inner: Arc::new(Inner {
                session,
                spec,
                config,
                next_request_id: AtomicU64::new(1),
            }),
        }
    }

    /// The served policy.
    pub fn spec(&self) -> &Arc<PolicySpec> {
        &self.inner.spec
    }

    /// The client-side layout.
    pub fn layout(&self) -> &Arc<PolicyLayout> {
        self.inner.spec.layout()
    }

    /// The settings.
    pub fn config(&self) -> &FrontConfig {
        &self.inner.config
    }

    /// The description robots fetch on connect.
    pub fn info(&self) -> PolicyInfo {
        layout_to_info(&self.inner.config.model_id, self.layout())
    }

    /// Runs one replan: checks and encodes the window, asks the router, decodes the chunk.
    pub async fn act(&self, window: ActWindow) -> Result<ActionChunk, GatewayError> {
        let started = Instant::now();
        let replan = self.replan_window(&window)?;
        let spec = Arc::clone(&self.inner.spec);
        let encoded = tokio::task::spawn_blocking(move || encode(&spec, replan))
            .await
            .map_err(|e| GatewayError::Internal(format!("encoding task: {e}")))??;
        let (request, tensors) = self.infer_request(&window, &encoded)?;
        let mut spent = started.elapsed();
        let timeout = Duration::from_millis(u64::from(request.timeout_ms));
        let (reply, mut out) = vla_router::client::infer(
            &self.inner.session,
            &self.inner.config.fleet,
            &request,
            &tensors,
            timeout + self.inner.config.router_margin,
        )
        .await
        .map_err(|e| GatewayError::RouterUnreachable {
            message: e.to_string(),
        })?;
        let after = Instant::now();
        let timings = match reply.result {
            InferOutcome::Ok { timings } => timings,
            InferOutcome::Err(body) => return Err(GatewayError::Router(body)),
        };
        let actions = vla_mesh_protocol::tensor::take(&mut out, names::ACTIONS).map_err(|e| {
            GatewayError::BadRouterReply {
                reason: e.to_string(),
            }
        })?;
        let chunk = actions.to_f32().map_err(|e| GatewayError::BadRouterReply {
            reason: e.to_string(),
        })?;
        let decoded = self
            .inner
            .spec
            .decode_chunk(&encoded.reference, &chunk)
            .map_err(|e| GatewayError::BadRouterReply {
                reason: e.to_string(),
            })?;
        let layout = self.layout();
        let steps = decoded
            .rows
            .iter()
            .map(|r| layout.action_parts(r))
            .collect::<Result<Vec<_>, _>>()?;
        spent += after.elapsed();
        Ok(ActionChunk {
            steps,
            rows: decoded.rows,
            fresh: decoded.fresh,
            timings,
            gateway_ms: spent.as_secs_f32() * 1000.0,
        })
    }

    /// Checks the window's shapes against the layout and lays it out as the reference's buffers
    /// (frames still undecoded).
    fn replan_window(&self, w: &ActWindow) -> Result<ReplanWindow<WindowImage>, GatewayError> {
        let layout = self.layout();
        let invalid = |field: &str, reason: String| GatewayError::InvalidRequest {
            field: field.into(),
            reason,
        };
        let past = layout.past();
        if w.states.len() != past + 1 {
            return Err(invalid(
                "states",
                format!(
                    "{} entries, the policy needs past + 1 = {}",
                    w.states.len(),
                    past + 1
                ),
            ));
        }
        if w.past_actions.len() != past {
            return Err(invalid(
                "past_actions",
                format!(
                    "{} entries, the policy needs past = {past}",
                    w.past_actions.len()
                ),
            ));
        }
        let mut mask = match &w.past_mask {
            Some(m) if m.len() != past => {
                return Err(invalid(
                    "past_mask",
                    format!("{} entries, the policy needs past = {past}", m.len()),
                ))
            }
            Some(m) => m.clone(),
            None => vec![true; past],
        };
        let slots = layout.image_slots();
        let mut images: Vec<Option<Frame<WindowImage>>> = vec![None; slots.len()];
        for img in &w.images {
            let name = image_tensor_name(&img.camera, img.frame);
            let at = slots
                .iter()
                .position(|s| s.camera == img.camera && s.index == img.frame)
                .ok_or_else(|| {
                    let known: Vec<&str> = slots.iter().map(|s| s.name.as_str()).collect();
                    invalid(
                        &format!("images[{name}]"),
                        format!("not an image slot of this policy; its slots are {known:?}"),
                    )
                })?;
            if images[at].is_some() {
                return Err(invalid(&format!("images[{name}]"), "sent twice".into()));
            }
            images[at] = Some(Frame {
                image: img.clone(),
                reset_frame: img.reset_frame,
            });
        }
        if !layout.pad_missing_images() {
            let missing: Vec<&str> = slots
                .iter()
                .zip(&images)
                .filter(|(_, f)| f.is_none())
                .map(|(s, _)| s.name.as_str())
                .collect();
            if !missing.is_empty() {
                return Err(invalid(
                    "images",
                    format!("missing {missing:?}; the policy does not pad missing cameras"),
                ));
            }
        }
        let mut actions = w
            .past_actions
            .iter()
            .enumerate()
            .map(|(i, a)| {
                layout
                    .action_row(a)
                    .map_err(|e| invalid(&format!("past_actions[{i}]"), e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let current = w
            .states
            .last()
            .ok_or_else(|| invalid("states", "empty".into()))?;
        // The rows after the past ones are overwritten by the sampler's noise and never sent;
        // any finite values do, and the current pose is one.
        let filler = layout
            .read_action(current)
            .map_err(|e| invalid("states", e.to_string()))?;
        actions.resize(layout.action_timesteps(), filler);
        mask.resize(layout.action_timesteps(), false);
        Ok(ReplanWindow {
            images,
            states: w.states.clone(),
            actions,
            past_mask: mask,
            instruction: w.instruction.clone(),
        })
    }

    fn infer_request(
        &self,
        w: &ActWindow,
        encoded: &EncodedReplan,
    ) -> Result<(InferRequest, Vec<WireTensor>), GatewayError> {
        let layout = self.layout();
        let inputs = &encoded.inputs;
        let (past, a) = (layout.past(), layout.action_dim());
        let mut ids: Vec<i64> = inputs.input_ids.iter().map(|&i| i64::from(i)).collect();
        // The prompt processor appends the action token; the mesh appends its own.
        if ids.pop().is_none() {
            return Err(GatewayError::Internal("the prompt has no tokens".into()));
        }
        let px = &inputs.pixel_values;
        let tensors = vec![
            WireTensor::from_f32(names::IMAGES, px.shape.to_vec(), &px.data)?,
            WireTensor::from_i64(names::INPUT_IDS, vec![ids.len()], &ids)?,
            WireTensor::from_f32(
                names::PROPRIO,
                inputs.proprioception_shape.to_vec(),
                &inputs.proprioception,
            )?,
            WireTensor::from_f32(
                names::PAST_ACTIONS,
                vec![past, a],
                &inputs.actions[..past * a],
            )?,
            WireTensor::from_bool(names::PAST_MASK, vec![past], &inputs.past_mask[..past])?,
        ];
        let timeout = w.timeout.unwrap_or(self.inner.config.default_timeout);
        let request = InferRequest {
            model: self.inner.config.model_id.clone(),
            robot_id: w.robot_id.clone(),
            request_id: self.inner.next_request_id.fetch_add(1, Ordering::Relaxed),
            timeout_ms: u32::try_from(timeout.as_millis()).unwrap_or(u32::MAX),
            noise_seed: w.noise_seed,
            task_id: None,
            instruction: None,
        };
        Ok((request, tensors))
    }
}

/// Decodes and preprocesses the frames, then encodes the window (CPU work, off the runtime).
fn encode(
    spec: &PolicySpec,
    window: ReplanWindow<WindowImage>,
) -> Result<EncodedReplan, GatewayError> {
    let images = window
        .images
        .into_iter()
        .map(|frame| {
            let Some(frame) = frame else { return Ok(None) };
            let slot = image_tensor_name(&frame.image.camera, frame.image.frame);
            let image_err = |error| GatewayError::Image {
                slot: slot.clone(),
                error,
            };
            let rgb: RgbImage = frame.image.image.decode(&slot).map_err(image_err)?;
            let image = if frame.reset_frame {
                rgb
            } else {
                spec.preprocess_frame(&rgb).map_err(image_err)?
            };
            Ok(Some(Frame {
                image,
                reset_frame: frame.reset_frame,
            }))
        })
        .collect::<Result<Vec<_>, GatewayError>>()?;
    let window = ReplanWindow {
        images,
        states: window.states,
        actions: window.actions,
        past_mask: window.past_mask,
        instruction: window.instruction,
    };
    Ok(spec.encode_window(&window)?)
}
