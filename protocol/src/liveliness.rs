//! Liveliness tokens: how workers and routers announce themselves (DESIGN.md §3).
//!
//! A worker declares a Zenoh liveliness token on [`WorkerToken::key`] for as long as it serves;
//! the router subscribes to [`crate::keys::all_workers`] or [`crate::keys::workers_of`] with
//! history, turns each Put event back into a [`WorkerToken`] with [`WorkerToken::parse`], and drops
//! the replica on the matching Delete (Zenoh sends it when the worker's session dies). All the
//! router needs to dispatch to a replica is in the key itself: stage, model, worker id and capacity
//! (the most items the worker takes in one batch), so no extra round trip is needed on discovery.
//!
//! Routers announce themselves the same way with a [`RouterToken`], so robots and operators can
//! see whether any router is up. This module only formats and parses keys; declaring the tokens is
//! the worker's and router's job.

use crate::error::ProtocolError;
use crate::keys::{self, split_fixed, validate_in_key, Stage};

/// A worker replica as announced by its liveliness token.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct WorkerToken {
    /// Fleet the worker serves.
    pub fleet: String,
    /// Stage the worker runs.
    pub stage: Stage,
    /// Model the worker has loaded.
    pub model: String,
    /// Unique id of the worker within (fleet, stage, model).
    pub worker_id: String,
    /// The most items the worker accepts in one `StageBatchRequest`; at least 1.
    pub capacity: u32,
}

impl WorkerToken {
    /// A token, with every chunk validated.
    pub fn new(
        fleet: impl Into<String>,
        stage: Stage,
        model: impl Into<String>,
        worker_id: impl Into<String>,
        capacity: u32,
    ) -> Result<Self, ProtocolError> {
        let token = WorkerToken {
            fleet: fleet.into(),
            stage,
            model: model.into(),
            worker_id: worker_id.into(),
            capacity,
        };
        token.key()?;
        Ok(token)
    }

    /// The liveliness key expression:
    /// `vla/<fleet>/live/worker/<stage>/<model>/<worker_id>/<capacity>`.
    ///
    /// Fails when a chunk is invalid or the capacity is 0 (the fields are public, so they are
    /// checked here rather than trusted).
    pub fn key(&self) -> Result<String, ProtocolError> {
        keys::worker_liveliness(
            &self.fleet,
            self.stage,
            &self.model,
            &self.worker_id,
            self.capacity,
        )
    }

    /// The worker's batch queryable: `vla/<fleet>/stage/<stage>/<model>/<worker_id>`.
    pub fn stage_key(&self) -> Result<String, ProtocolError> {
        keys::stage(&self.fleet, self.stage, &self.model, &self.worker_id)
    }

    /// Parses a liveliness key expression received from a subscription.
    pub fn parse(key: &str) -> Result<WorkerToken, ProtocolError> {
        let [fleet, stage, model, worker_id, capacity] = split_fixed(key, "live", &["worker"])?;
        validate_in_key(key, "fleet", fleet)?;
        let stage: Stage =
            stage
                .parse()
                .map_err(|err: ProtocolError| ProtocolError::MalformedKey {
                    key: key.to_owned(),
                    reason: err.to_string(),
                })?;
        validate_in_key(key, "model", model)?;
        validate_in_key(key, "worker id", worker_id)?;
        let capacity = parse_capacity(capacity)?;
        Ok(WorkerToken {
            fleet: fleet.to_owned(),
            stage,
            model: model.to_owned(),
            worker_id: worker_id.to_owned(),
            capacity,
        })
    }
}

/// A router as announced by its liveliness token.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RouterToken {
    /// Fleet the router serves.
    pub fleet: String,
    /// Unique id of the router within the fleet.
    pub router_id: String,
}

impl RouterToken {
    /// A token, with both chunks validated.
    pub fn new(
        fleet: impl Into<String>,
        router_id: impl Into<String>,
    ) -> Result<Self, ProtocolError> {
        let token = RouterToken {
            fleet: fleet.into(),
            router_id: router_id.into(),
        };
        token.key()?;
        Ok(token)
    }

    /// The liveliness key expression: `vla/<fleet>/live/router/<router_id>`.
    pub fn key(&self) -> Result<String, ProtocolError> {
        keys::router_liveliness(&self.fleet, &self.router_id)
    }

    /// Parses a router liveliness key expression.
    pub fn parse(key: &str) -> Result<RouterToken, ProtocolError> {
        let [fleet, router_id] = split_fixed(key, "live", &["router"])?;
        validate_in_key(key, "fleet", fleet)?;
        validate_in_key(key, "router id", router_id)?;
        Ok(RouterToken {
            fleet: fleet.to_owned(),
            router_id: router_id.to_owned(),
        })
    }
}

/// Capacity must be canonical decimal so that one worker state has exactly one key: `u32`'s own
/// parser would also take "+8" and "008".
fn parse_capacity(text: &str) -> Result<u32, ProtocolError> {
    let invalid = || ProtocolError::InvalidCapacity {
        value: text.to_owned(),
    };
    let canonical = !text.is_empty()
        && text.bytes().all(|b| b.is_ascii_digit())
        && !(text.len() > 1 && text.starts_with('0'));
    if !canonical {
        return Err(invalid());
    }
    match text.parse::<u32>() {
        Ok(0) | Err(_) => Err(invalid()),
        Ok(capacity) => Ok(capacity),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worker_token_formats_and_parses_back() {
        for stage in Stage::ALL {
            for capacity in [1, 16, u32::MAX] {
                let token =
                    WorkerToken::new("fleet-a", stage, "foundry.vla", "w_3", capacity).unwrap();
                let key = token.key().unwrap();
                assert_eq!(
                    key,
                    format!("vla/fleet-a/live/worker/{stage}/foundry.vla/w_3/{capacity}")
                );
                assert_eq!(WorkerToken::parse(&key).unwrap(), token);
            }
        }
        let token = WorkerToken::new("f", Stage::Llm, "m", "w", 4).unwrap();
        assert_eq!(token.stage_key().unwrap(), "vla/f/stage/llm/m/w");
    }

    #[test]
    fn malformed_worker_keys_are_rejected() {
        let malformed = [
            "vla/f/live/worker/llm/m/w",
            "vla/f/live/worker/llm/m/w/4/extra",
            "vla/f/live/router/llm/m/w/4",
            "vla/f/stage/worker/llm/m/w/4",
            "xla/f/live/worker/llm/m/w/4",
            "vla/f/live/worker/audio/m/w/4",
            "vla/f/live/worker/llm/m*/w/4",
            "vla/f/live/worker/llm//w/4",
            "vla/f/live/worker/llm/m/w$/4",
            "",
        ];
        for key in malformed {
            assert!(
                matches!(
                    WorkerToken::parse(key),
                    Err(ProtocolError::MalformedKey { .. })
                ),
                "{key:?}: {:?}",
                WorkerToken::parse(key)
            );
        }
        for capacity in ["0", "", "+4", "04", "-1", "4294967296", "1e3", "four"] {
            let key = format!("vla/f/live/worker/llm/m/w/{capacity}");
            assert_eq!(
                WorkerToken::parse(&key),
                Err(ProtocolError::InvalidCapacity {
                    value: capacity.into()
                }),
                "{key:?}"
            );
        }
    }

    #[test]
    fn worker_token_with_invalid_fields_does_not_make_a_key() {
        assert!(matches!(
            WorkerToken::new("f", Stage::Flow, "m/x", "w", 1),
            Err(ProtocolError::InvalidKeyChunk { what: "model", .. })
        ));
        assert!(matches!(
            WorkerToken::new("f", Stage::Flow, "m", "w", 0),
            Err(ProtocolError::InvalidCapacity { .. })
        ));
        let mut token = WorkerToken::new("f", Stage::Flow, "m", "w", 1).unwrap();
        token.worker_id = "**".into();
        assert!(token.key().is_err());
    }

    #[test]
    fn router_token_formats_and_parses_back() {
        let token = RouterToken::new("f", "router-0").unwrap();
        let key = token.key().unwrap();
        assert_eq!(key, "vla/f/live/router/router-0");
        assert_eq!(RouterToken::parse(&key).unwrap(), token);
        for bad in [
            "vla/f/live/router",
            "vla/f/live/router/r/x",
            "vla/f/live/worker/r",
            "vla/f/live/router/*",
        ] {
            assert!(RouterToken::parse(bad).is_err(), "{bad:?}");
        }
    }
}
