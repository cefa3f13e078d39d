//! The robot-side client library: step(observation) -> action over a vla-mesh fleet.
