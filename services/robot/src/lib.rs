//! `vla-robot`: the robot-side client library of a vla-mesh fleet, `step(observation) → action`.
//!
//! A robot's control loop runs at 10–50 Hz and calls [`PolicyClient::step`] every tick with what
//! it measured and saw. The client keeps the per-robot state of TRI's reference policy server
//! (foundry-vla.md §5.2: the action buffer, the replan cadence of `open_loop_steps`, the executed
//! actions fed back as past actions, past_mask, the gripper hysteresis), executes from its buffer
//! between replans, and at a replan sends its observation window to the policy gateway on
//! `vla/<fleet>/act/<model>` (protocol `act_request`), which runs the image chain, prompt,
//! normalization and the mesh's model and answers with absolute poses. The numbers equal the
//! in-process `vla_policy::PolicySession` on the same observations and noise seeds: both run
//! [`vla_policy::PolicyState`] for the state and the same encode/decode for the model side.
//!
//! - [`client`]: [`PolicyClient`], its config, [`fetch_info`] and raw [`act`] calls;
//! - [`wire`]: conversions between the act messages and the `vla-policy` types, shared with the
//!   gateway;
//! - [`error`]: [`RobotError`], with [`RobotError::code`] for back-off / fall-back decisions.
//!
//! ```no_run
//! # async fn demo(session: zenoh::Session, obs: vla_robot::RobotObservation) -> vla_robot::Result<()> {
//! use vla_robot::{ClientConfig, PolicyClient};
//! let mut client = PolicyClient::connect(session, ClientConfig::new("foundry-vla", "robot-17")).await?;
//! let step = client.step(&obs).await?;
//! println!("execute {:?}", step.action);
//! # Ok(()) }
//! ```

#![deny(missing_docs)]

pub mod client;
pub mod error;
pub mod wire;

pub use client::{
    act, act_bytes, fetch_info, ClientConfig, NoiseSeeds, PolicyClient, RobotObservation, RobotStep,
};
pub use error::{Result, RobotError};
pub use wire::CameraImage;
