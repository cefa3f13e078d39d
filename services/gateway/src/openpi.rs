//! The gateway behind the openpi WebSocket endpoint: [`vla_openpi::PolicyBackend`] for a
//! [`PolicyFront`], so robots integrated with openpi's `WebsocketClientPolicy` get this mesh's
//! actions unchanged.
//!
//! What it owns: checking a key map against the served policy (every camera, every arm pose and
//! gripper the fields read), turning a mapped observation into an [`ActWindow`] with the
//! per-connection history the reference keeps per client (foundry-vla.md §5.2), and the chunk
//! sent back. The sockets, msgpack-numpy and the key map itself are `vla-openpi`'s.
//!
//! An openpi client has no notion of the reference's buffers: it calls `infer` once per replan
//! and executes a prefix of the returned chunk open loop. So one infer is one replan, and the
//! session (one per connection) keeps what the next replan reads:
//! - the measured states of the last `past + 1` infers (all copies of the first one at first);
//! - the frames of the last image timesteps, the first infer's frames counting as the reference's
//!   raw reset frames;
//! - the last chunk: the client is taken to execute `executed_steps` of its actions (default
//!   `open_loop_steps − 1`, the reference's cadence), so the past actions of the next replan are
//!   the last `past` of those, exactly the reference's buffer rows; before the first chunk they
//!   are the current pose, as right after a reset, and past_mask is rolled once per infer as
//!   the reference rolls it once per call;
//! - the gripper hysteresis, run over the executed prefix.
//!
//! The reply is `actions` `[1 + future, A]` float64: the rows from "now" on, absolute, in
//! `data.action_fields` order (rot_6d as decoded), grippers snapped. The previous *infer's*
//! frames stand in for the reference's previous *tick*, which openpi never sends. So with
//! `executed_steps` 1 an infer is exactly the reference's step with `open_loop_steps` 1, and the
//! reply's first row is its executed action. A failed infer leaves the session as it was.

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use tokio::net::TcpListener;
pub use vla_openpi::KeyMap;
use vla_openpi::{
    ActionChunk as OpenpiChunk, BackendError, MappedObservation, PolicyBackend, Value,
};
use vla_policy::gripper::GripperDebouncer;
use vla_policy::observation::{FieldComponent, FieldMapping};
use vla_policy::{ArmPose, PosesAndGrippers, RgbImage};
use vla_robot::CameraImage;

use crate::error::GatewayError;
use crate::front::{ActWindow, PolicyFront, WindowImage};

/// Settings of the openpi backend.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OpenpiConfig {
    /// Actions the client executes per infer (its replan interval).
    pub executed_steps: usize,
    /// Instruction when the key map gives none.
    pub default_instruction: String,
    /// Seed of each connection's first replan, the k-th using `seed + k` (reproducible runs);
    /// `None` lets the mesh choose.
    pub first_seed: Option<u64>,
}

/// One openpi connection's history.
#[derive(Debug, Clone)]
pub struct OpenpiSession {
    /// The robot id its requests carry (`openpi-N`, the gateway's N-th connection), so the
    /// router tells connections apart: its per-robot limit and logs are per connection.
    robot_id: String,
    states: Vec<PosesAndGrippers>,
    frames: Vec<BTreeMap<String, (RgbImage, bool)>>,
    last_rows: Option<Vec<Vec<f64>>>,
    gripper: GripperDebouncer,
    infers: usize,
}

impl OpenpiSession {
    /// The robot id this connection's requests carry.
    pub fn robot_id(&self) -> &str {
        &self.robot_id
    }
}

/// The gateway as an openpi backend.
#[derive(Debug, Clone)]
pub struct OpenpiBackend {
    front: PolicyFront,
    config: OpenpiConfig,
    connections: Arc<AtomicU64>,
}

fn keymap_error(reason: String) -> GatewayError {
    GatewayError::Mismatch {
        what: "openpi key map",
        policy: reason,
        model: "the served policy's cameras and fields".into(),
    }
}

impl OpenpiBackend {
    /// Checks `keymap` against the front's policy: its cameras must be the policy's (all of them
    /// unless the policy pads missing cameras), and its state fields must give every arm pose
    /// (xyz and rot_6d) and gripper the action and proprio fields read.
    pub fn new(
        front: PolicyFront,
        keymap: &KeyMap,
        config: OpenpiConfig,
    ) -> Result<Self, GatewayError> {
        let layout = front.layout();
        let steps = layout.action_timesteps() - layout.past();
        if config.executed_steps == 0 || config.executed_steps > steps {
            return Err(keymap_error(format!(
                "executed_steps {} must be in 1..={steps} (the rows from now on)",
                config.executed_steps
            )));
        }
        let cameras: Vec<&str> = keymap.camera_names().collect();
        if let Some(unknown) = cameras
            .iter()
            .find(|c| !layout.cameras().iter().any(|l| l == *c))
        {
            return Err(keymap_error(format!(
                "camera `{unknown}` is not one of the policy's {:?}",
                layout.cameras()
            )));
        }
        if !layout.pad_missing_images() {
            if let Some(missing) = layout
                .cameras()
                .iter()
                .find(|c| !cameras.contains(&c.as_str()))
            {
                return Err(keymap_error(format!("maps no key to camera `{missing}`")));
            }
        }
        let mut given = Vec::new();
        for (name, width) in keymap.state_fields() {
            let mapping = FieldMapping::parse(name).map_err(|e| keymap_error(e.to_string()))?;
            let dim = mapping.component.dim();
            if width.is_some_and(|w| w != dim) {
                return Err(keymap_error(format!(
                    "state `{name}` slices {} values, the field has {dim}",
                    width.unwrap_or(0)
                )));
            }
            given.push(mapping.component);
        }
        for f in layout.action_fields().iter().chain(layout.proprio_fields()) {
            let needs: Vec<FieldComponent> = match &f.mapping.component {
                FieldComponent::Xyz { robot } | FieldComponent::Rot6d { robot } => vec![
                    FieldComponent::Xyz {
                        robot: robot.clone(),
                    },
                    FieldComponent::Rot6d {
                        robot: robot.clone(),
                    },
                ],
                g @ FieldComponent::Gripper { .. } => vec![g.clone()],
            };
            for need in needs {
                if !given.contains(&need) {
                    return Err(keymap_error(format!(
                        "no state field gives the {need:?} that `{}` reads",
                        f.mapping.field
                    )));
                }
            }
        }
        Ok(Self {
            front,
            config,
            connections: Arc::new(AtomicU64::new(0)),
        })
    }

    fn state_of(&self, obs: &MappedObservation) -> Result<PosesAndGrippers, BackendError> {
        let mut xyz: BTreeMap<String, [f64; 3]> = BTreeMap::new();
        let mut rot: BTreeMap<String, [f64; 6]> = BTreeMap::new();
        let mut out = PosesAndGrippers::default();
        for (name, values) in &obs.state {
            let mapping = FieldMapping::parse(name)
                .map_err(|e| BackendError::invalid_request(e.to_string()))?;
            let dim = mapping.component.dim();
            if values.len() != dim {
                return Err(BackendError::invalid_request(format!(
                    "state `{name}`: {} values, the field has {dim}",
                    values.len()
                )));
            }
            match mapping.component {
                FieldComponent::Xyz { robot } => {
                    xyz.insert(robot, [values[0], values[1], values[2]]);
                }
                FieldComponent::Rot6d { robot } => {
                    let mut r = [0.0; 6];
                    r.copy_from_slice(values);
                    rot.insert(robot, r);
                }
                FieldComponent::Gripper { gripper } => {
                    out.grippers.insert(gripper, values[0]);
                }
            }
        }
        for (robot, translation) in xyz {
            let Some(r) = rot.get(&robot) else { continue };
            // Only the first two rows are read (rot_6d); the third completes a right-handed frame.
            let (a, b) = ([r[0], r[1], r[2]], [r[3], r[4], r[5]]);
            let c = [
                a[1] * b[2] - a[2] * b[1],
                a[2] * b[0] - a[0] * b[2],
                a[0] * b[1] - a[1] * b[0],
            ];
            out.poses.insert(
                robot,
                ArmPose {
                    translation,
                    rotation: [a, b, c],
                },
            );
        }
        Ok(out)
    }
}

impl PolicyBackend for OpenpiBackend {
    type Session = OpenpiSession;

    fn metadata(&self) -> Value {
        let layout = self.front.layout();
        let fields = layout
            .params()
            .action_fields
            .iter()
            .map(|f| Value::from(f.as_str()))
            .collect();
        Value::map([
            ("model", Value::from(self.front.config().model_id.as_str())),
            (
                "action_horizon",
                Value::from(layout.action_timesteps() - layout.past()),
            ),
            ("action_dim", Value::from(layout.action_dim())),
            ("action_fields", Value::Array(fields)),
            ("executed_steps", Value::from(self.config.executed_steps)),
        ])
    }

    fn open_session(&self) -> OpenpiSession {
        let layout = self.front.layout();
        let connection = self.connections.fetch_add(1, Ordering::Relaxed);
        OpenpiSession {
            robot_id: format!("openpi-{connection}"),
            states: Vec::new(),
            frames: Vec::new(),
            last_rows: None,
            infers: 0,
            gripper: GripperDebouncer::new(
                layout.gripper_fields().to_vec(),
                layout.options().gripper_open_threshold,
                layout.options().gripper_close_threshold,
            ),
        }
    }

    async fn infer(
        &self,
        session: &mut OpenpiSession,
        observation: MappedObservation,
    ) -> Result<OpenpiChunk, BackendError> {
        let layout = Arc::clone(self.front.layout());
        let (past, t) = (layout.past(), layout.action_timesteps());
        let current = self.state_of(&observation)?;
        let mut images = BTreeMap::new();
        for (cam, img) in observation.images {
            let rgb = RgbImage::from_raw(&cam, img.width, img.height, 3, img.rgb)
                .map_err(|e| BackendError::invalid_request(e.to_string()))?;
            images.insert(cam, rgb);
        }
        let invalid = |e: vla_policy::PolicyError| BackendError::invalid_request(e.to_string());
        let now_action = layout.read_action(&current).map_err(invalid)?;

        let mut next = session.clone();
        if next.states.is_empty() {
            next.states = vec![current.clone(); past + 1];
            let reset: BTreeMap<String, (RgbImage, bool)> = images
                .iter()
                .map(|(c, i)| (c.clone(), (i.clone(), true)))
                .collect();
            next.frames = vec![reset; layout.image_buffer_len()];
        }
        next.states.push(current);
        next.states.remove(0);
        if !next.frames.is_empty() {
            next.frames
                .push(images.into_iter().map(|(c, i)| (c, (i, false))).collect());
            next.frames.remove(0);
        }
        next.infers += 1;
        let h = self.config.executed_steps;
        let past_actions = match &next.last_rows {
            Some(rows) => rows[h..h + past].to_vec(),
            None => vec![now_action; past],
        };
        // The reference rolls past_mask once per call: after n calls the last n are valid.
        let valid = next.infers.min(past);
        let mask = (0..past).map(|i| i >= past - valid).collect();
        let window = ActWindow {
            robot_id: session.robot_id.clone(),
            instruction: observation
                .prompt
                .unwrap_or_else(|| self.config.default_instruction.clone()),
            images: layout
                .image_slots()
                .iter()
                .filter_map(|slot| {
                    let (img, reset) = next.frames.get(slot.buffer_index)?.get(&slot.camera)?;
                    Some(WindowImage {
                        camera: slot.camera.clone(),
                        frame: slot.index,
                        image: CameraImage::Rgb(img.clone()),
                        reset_frame: *reset,
                    })
                })
                .collect(),
            states: next.states.clone(),
            past_actions: past_actions
                .iter()
                .map(|r| layout.action_parts(r))
                .collect::<Result<Vec<_>, _>>()
                .map_err(invalid)?,
            past_mask: Some(mask),
            noise_seed: self
                .config
                .first_seed
                .map(|s| s.wrapping_add(next.infers as u64 - 1)),
            timeout: None,
        };
        let chunk = self
            .front
            .act(window)
            .await
            .map_err(|e| BackendError::new(e.code(), e.to_string()))?;
        // Snap grippers as the reference does per executed action; the executed prefix moves
        // the session's hysteresis, the rest is a forecast from there.
        let mut rows: Vec<Vec<f64>> = chunk.rows[past..t].to_vec();
        let mut forecast = None;
        for (i, row) in rows.iter_mut().enumerate() {
            if i == h {
                forecast = Some(next.gripper.clone());
            }
            let debouncer = forecast.as_mut().unwrap_or(&mut next.gripper);
            for f in layout.action_fields() {
                if matches!(f.mapping.component, FieldComponent::Gripper { .. }) {
                    if let Some(d) = debouncer.debounce(&f.mapping.absolute, row[f.offset]) {
                        row[f.offset] = d.snapped;
                    }
                }
            }
        }
        next.last_rows = Some(chunk.rows);
        let reply = OpenpiChunk::from_rows(&rows).map_err(|e| {
            BackendError::new(vla_mesh_protocol::ErrorCode::Internal, e.to_string())
        })?;
        *session = next;
        Ok(reply)
    }
}

/// Reads an openpi key map file (the YAML format of `vla-openpi`).
pub fn load_keymap(path: &std::path::Path) -> Result<KeyMap, GatewayError> {
    Ok(KeyMap::from_file(path)?)
}

/// Serves openpi clients on `listener` with `backend` until `shutdown` resolves.
pub async fn serve_openpi(
    listener: TcpListener,
    backend: OpenpiBackend,
    keymap: KeyMap,
    shutdown: impl Future<Output = ()> + Send,
) -> Result<(), GatewayError> {
    vla_openpi::serve(listener, Arc::new(backend), keymap, shutdown).await?;
    Ok(())
}
