//! [`PolicyClient`]: one robot's control-loop interface, `step(observation) → action`, over a
//! policy gateway reached through Zenoh.
//!
//! What it owns: the robot's [`PolicyState`] (action buffer, replan cadence, past actions, past
//! mask, gripper hysteresis: foundry-vla.md §5.2, the reference server's per-client state), the
//! act-protocol calls that replace the reference's in-process model call, and the request ids and
//! noise seeds of its replans. It does not preprocess images or touch model tensors: the gateway
//! does that ([`vla_policy::PolicySpec::encode_window`] and `decode_chunk` on its side), so a
//! robot needs no tokenizer, statistics or weights, only the [`PolicyInfo`] it fetches on
//! [`PolicyClient::connect`].
//!
//! In: [`RobotObservation`]s, one per control tick. Out: [`RobotStep`]s, the command to execute.
//! Between replans a step is local and instant; at a replan (the 8th call after a reset, then
//! every 7th with open_loop_steps 8) it sends one [`ActRequest`] and waits for the chunk.
//! A failed replan (a typed gateway error, no reply) returns the error and leaves the buffer and
//! counter as they were, so the next step replans again, exactly like the reference's failed
//! model call; the robot decides whether to hold, retry or fall back from [`RobotError::code`].
//! With [`ClientConfig::verify_frames`] (the default) a JPEG or PNG frame that does not decode
//! is refused at its own step, before it enters the buffers.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use vla_mesh_protocol::act::{ActOutcome, ActReply, ActRequest, PolicyInfo};
use vla_mesh_protocol::{decode, encode, keys, Limits, StageTimings, WireTensor};
use vla_policy::gripper::GripperDecision;
use vla_policy::{PolicyLayout, PolicyOptions, PolicyState, PosesAndGrippers, ReplanWindow};
use zenoh::query::ConsolidationMode;
use zenoh::Session;

use crate::error::{Result, RobotError};
use crate::wire::{action_from_wire, action_to_wire, info_to_layout, state_to_wire, CameraImage};

/// Where the sampler's noise seeds come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseSeeds {
    /// The mesh picks a fresh seed per replan.
    Mesh,
    /// Replan `k` after [`PolicyClient::connect`] uses seed `first + k` (reproducible runs).
    Sequence {
        /// Seed of the first replan.
        first: u64,
    },
}

/// How a client talks to its gateway.
#[derive(Debug, Clone, PartialEq)]
pub struct ClientConfig {
    /// Fleet of the key expressions.
    pub fleet: String,
    /// The policy's model id.
    pub model: String,
    /// This robot's id (logs, per-robot accounting).
    pub robot_id: String,
    /// Deadline budget of one replan, sent as the request's `timeout_ms`; the client waits this
    /// long plus [`ClientConfig::network_margin`].
    pub timeout: Duration,
    /// Extra wait beyond `timeout` for the gateway's pre- and post-processing (image chain,
    /// prompt, normalization: outside the router's deadline) and the reply's way back.
    pub network_margin: Duration,
    /// Noise seeds of the replans.
    pub noise: NoiseSeeds,
    /// The robot's own cadence and hysteresis thresholds; `None` takes the gateway's.
    pub options: Option<PolicyOptions>,
    /// Decode every JPEG/PNG frame before it enters the buffers, so a corrupt frame is refused
    /// at its own step, locally. Without it the gateway finds it at the next replan, and every
    /// replan whose window still holds the frame fails (up to one per image timestep).
    pub verify_frames: bool,
}

impl ClientConfig {
    /// Fleet `default`, a 10 s replan budget, 5 s margin, mesh-chosen noise, gateway options,
    /// frames verified.
    pub fn new(model: impl Into<String>, robot_id: impl Into<String>) -> Self {
        Self {
            fleet: "default".into(),
            model: model.into(),
            robot_id: robot_id.into(),
            timeout: Duration::from_secs(10),
            network_margin: Duration::from_secs(5),
            noise: NoiseSeeds::Mesh,
            options: None,
            verify_frames: true,
        }
    }
}

/// One control tick's observation.
#[derive(Debug, Clone, Default)]
pub struct RobotObservation {
    /// Measured poses and grippers (`robot.actual`).
    pub actual: PosesAndGrippers,
    /// Camera frames by camera name (the semantic names of the policy's `camera_names`).
    pub images: BTreeMap<String, CameraImage>,
    /// The task instruction.
    pub instruction: String,
}

/// What to execute this tick.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotStep {
    /// The command: translation, Gram-Schmidt rotation, snapped grippers.
    pub action: PosesAndGrippers,
    /// Whether this tick fetched a new chunk.
    pub replanned: bool,
    /// The open-loop counter after the tick.
    pub open_loop_counter: usize,
    /// What the gripper hysteresis did.
    pub gripper_decisions: Vec<GripperDecision>,
    /// The mesh's timings of the replan, when there was one.
    pub timings: Option<StageTimings>,
}

/// One robot's policy client.
#[derive(Debug)]
pub struct PolicyClient {
    session: Session,
    config: ClientConfig,
    key: String,
    info: PolicyInfo,
    state: PolicyState<CameraImage>,
    next_request_id: u64,
    replans: u64,
}

/// Asks the gateway of `fleet` for the description of `model`.
pub async fn fetch_info(
    session: &Session,
    fleet: &str,
    model: &str,
    timeout: Duration,
) -> Result<PolicyInfo> {
    let key = keys::act(fleet, model)?;
    let bytes = query(session, &key, Vec::new(), timeout).await?;
    match decode::<PolicyInfo>(&bytes, &Limits::default()) {
        Ok((info, _)) => Ok(info),
        // A gateway that refused the query answers with an act reply carrying the error.
        Err(err) => match decode::<ActReply>(&bytes, &Limits::default()) {
            Ok((
                ActReply {
                    result: ActOutcome::Err(body),
                    ..
                },
                _,
            )) => Err(RobotError::Gateway(body)),
            _ => Err(err.into()),
        },
    }
}

/// Sends one act request and returns the gateway's reply (a typed error reply is `Ok` here).
pub async fn act(
    session: &Session,
    fleet: &str,
    request: &ActRequest,
    tensors: &[WireTensor],
    timeout: Duration,
) -> Result<ActReply> {
    let key = keys::act(fleet, &request.model)?;
    act_bytes(session, &key, encode(request, tensors)?, timeout).await
}

/// Sends raw bytes as an act query on `key` (for tests of malformed frames) and decodes the reply.
pub async fn act_bytes(
    session: &Session,
    key: &str,
    payload: Vec<u8>,
    timeout: Duration,
) -> Result<ActReply> {
    let bytes = query(session, key, payload, timeout).await?;
    Ok(decode::<ActReply>(&bytes, &Limits::default())?.0)
}

/// One query, one reply's payload (an error reply's payload too, when it is a frame).
async fn query(
    session: &Session,
    key: &str,
    payload: Vec<u8>,
    timeout: Duration,
) -> Result<Vec<u8>> {
    let no_reply = || RobotError::NoReply {
        key: key.to_owned(),
        timeout,
    };
    let mut get = session
        .get(key)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout);
    if !payload.is_empty() {
        get = get.payload(payload);
    }
    let replies = get.await.map_err(|err| RobotError::Zenoh {
        key: key.to_owned(),
        message: err.to_string(),
    })?;
    // Zenoh ends the query at its timeout; the outer guard only covers a stalled channel.
    let reply = tokio::time::timeout(timeout + Duration::from_secs(1), replies.recv_async())
        .await
        .map_err(|_| no_reply())?
        .map_err(|_| no_reply())?;
    match reply.result() {
        Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
        Err(err) => {
            let bytes = err.payload().to_bytes().into_owned();
            if bytes.starts_with(&vla_mesh_protocol::MAGIC) {
                return Ok(bytes);
            }
            let message = String::from_utf8_lossy(&bytes[..bytes.len().min(512)]).into_owned();
            if message == "Timeout" {
                return Err(no_reply());
            }
            Err(RobotError::ErrorReply {
                key: key.to_owned(),
                message,
            })
        }
    }
}

impl PolicyClient {
    /// Fetches the policy's description from its gateway and starts a client that resets on its
    /// first observation.
    pub async fn connect(session: Session, config: ClientConfig) -> Result<Self> {
        let info = fetch_info(
            &session,
            &config.fleet,
            &config.model,
            config.timeout + config.network_margin,
        )
        .await?;
        Self::with_info(session, config, info)
    }

    /// A client for an already fetched description.
    pub fn with_info(session: Session, config: ClientConfig, info: PolicyInfo) -> Result<Self> {
        let key = keys::act(&config.fleet, &config.model)?;
        let mut layout = info_to_layout(&info)?;
        if let Some(options) = config.options {
            layout = layout.with_options(options)?;
        }
        Ok(Self {
            session,
            key,
            info,
            state: PolicyState::new(Arc::new(layout)),
            next_request_id: 1,
            replans: 0,
            config,
        })
    }

    /// `reset_batch`: the next step resets the buffers from its observation.
    pub fn reset(&mut self) {
        self.state.reset();
    }

    /// The gateway's description of the policy.
    pub fn info(&self) -> &PolicyInfo {
        &self.info
    }

    /// The layout the client runs with (the gateway's, with the client's options).
    pub fn layout(&self) -> &Arc<PolicyLayout> {
        self.state.layout()
    }

    /// The buffers and cadence.
    pub fn state(&self) -> &PolicyState<CameraImage> {
        &self.state
    }

    /// The key expression this client queries.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// One control tick: absorbs the observation, fetches a new chunk when the cadence says so,
    /// and returns the command to execute.
    pub async fn step(&mut self, obs: &RobotObservation) -> Result<RobotStep> {
        if self.config.verify_frames {
            // Before the state is touched, so a refused observation leaves no trace.
            for cam in self.state.layout().cameras() {
                if let Some(img @ (CameraImage::Jpeg(_) | CameraImage::Png(_))) =
                    obs.images.get(cam)
                {
                    img.decode(cam)?;
                }
            }
        }
        let window = self.state.observe(
            &obs.actual,
            &obs.images,
            &obs.instruction,
            |_, img: &CameraImage| Ok(img.clone()),
        )?;
        let mut timings = None;
        if let Some(window) = window {
            let (rows, t) = self.replan(&window).await?;
            let fresh = rows.len();
            self.state.apply_chunk(rows, fresh)?;
            timings = Some(t);
        }
        let executed = self.state.execute()?;
        Ok(RobotStep {
            action: executed.action,
            replanned: executed.replanned,
            open_loop_counter: executed.open_loop_counter,
            gripper_decisions: executed.gripper_decisions,
            timings,
        })
    }

    /// The act request of a replan window (public for tools that send it themselves).
    pub fn request_for(
        &self,
        window: &ReplanWindow<CameraImage>,
        request_id: u64,
        noise_seed: Option<u64>,
    ) -> Result<(ActRequest, Vec<WireTensor>)> {
        let layout = self.state.layout();
        let past = layout.past();
        let mut images = Vec::new();
        let mut tensors = Vec::new();
        for (slot, frame) in layout.image_slots().iter().zip(&window.images) {
            if let Some(frame) = frame {
                let (entry, tensor) =
                    frame
                        .image
                        .to_wire(&slot.camera, slot.index, frame.reset_frame)?;
                images.push(entry);
                tensors.push(tensor);
            }
        }
        let past_actions = window.actions[..past.min(window.actions.len())]
            .iter()
            .map(|row| Ok(action_to_wire(&layout.action_parts(row)?, false)))
            .collect::<Result<Vec<_>>>()?;
        let request = ActRequest {
            model: self.config.model.clone(),
            robot_id: self.config.robot_id.clone(),
            request_id,
            timeout_ms: u32::try_from(self.config.timeout.as_millis()).unwrap_or(u32::MAX),
            noise_seed,
            instruction: window.instruction.clone(),
            images,
            states: window.states.iter().map(state_to_wire).collect(),
            past_actions,
            past_mask: Some(window.past_mask[..past.min(window.past_mask.len())].to_vec()),
        };
        Ok((request, tensors))
    }

    async fn replan(
        &mut self,
        window: &ReplanWindow<CameraImage>,
    ) -> Result<(Vec<Vec<f64>>, StageTimings)> {
        let request_id = self.next_request_id;
        self.next_request_id += 1;
        let noise_seed = match self.config.noise {
            NoiseSeeds::Mesh => None,
            NoiseSeeds::Sequence { first } => Some(first.wrapping_add(self.replans)),
        };
        let (request, tensors) = self.request_for(window, request_id, noise_seed)?;
        let wait = self.config.timeout + self.config.network_margin;
        let frame = encode(&request, &tensors)?;
        let reply = act_bytes(&self.session, &self.key, frame, wait).await?;
        // The seed is spent whether or not the replan succeeds, as a retry is a new draw.
        self.replans += 1;
        if reply.request_id != request_id {
            return Err(RobotError::InvalidMessage {
                field: "act_reply.request_id".into(),
                reason: format!("{} does not answer request {request_id}", reply.request_id),
            });
        }
        let (steps, timings) = match reply.result {
            ActOutcome::Ok { steps, timings, .. } => (steps, timings),
            ActOutcome::Err(body) => return Err(RobotError::Gateway(body)),
        };
        let layout = self.state.layout();
        if steps.len() != layout.action_timesteps() {
            return Err(RobotError::InvalidMessage {
                field: "act_reply.steps".into(),
                reason: format!(
                    "{} steps, the policy's window is {}",
                    steps.len(),
                    layout.action_timesteps()
                ),
            });
        }
        let rows = steps
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let parts = action_from_wire(&format!("act_reply.steps[{i}]"), s)?;
                Ok(layout.action_row(&parts)?)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok((rows, timings))
    }
}
