//! Zenoh key expressions of the mesh: the only code that builds or parses them.
//!
//! Everything lives under `vla/<fleet>/`, so several fleets (or a test and a demo) can share one
//! Zenoh network without seeing each other. The scheme (DESIGN.md §3):
//!
//! | key expression | who declares it | what it is |
//! |---|---|---|
//! | `vla/<fleet>/infer/<model>` | router: queryable | robots send `get` queries whose payload is an encoded `InferRequest`; the reply is an `InferReply` |
//! | `vla/<fleet>/stage/<stage>/<model>/<worker_id>` | worker: queryable | the router sends one `StageBatchRequest` per query; the reply is a `StageBatchReply` |
//! | `vla/<fleet>/info/<stage>/<model>/<worker_id>` | worker: queryable (optional) | a query with an empty payload is answered with a `WorkerInfo` frame |
//! | `vla/<fleet>/live/worker/<stage>/<model>/<worker_id>/<capacity>` | worker: liveliness token | announces a replica and its capacity (max items per batch) |
//! | `vla/<fleet>/live/router/<router_id>` | router: liveliness token | announces a router |
//! | `vla/<fleet>/act/<model>` | policy gateway: queryable | robots send `ActRequest` frames (raw observations); the reply is an `ActReply`; an empty query gets a `PolicyInfo` |
//!
//! Wildcard selectors, for liveliness subscriptions: [`all_workers`] (`vla/<fleet>/live/worker/**`),
//! [`workers_of`] (`vla/<fleet>/live/worker/<stage>/<model>/*/*`), [`all_routers`] and
//! [`infer_all`] (a router serving every model of a fleet).
//!
//! Chunks that come from configuration (fleet, model, worker id, router id) are validated by
//! [`validate_chunk`]: non-empty, at most [`MAX_CHUNK_BYTES`] bytes, only `[A-Za-z0-9._-]`. That
//! keeps Zenoh's special characters (`/`, `*`, `$`, `?`, `#`) out, so a model name can never turn a
//! key into a wildcard or add a level. Stages are the closed [`Stage`] enum. What goes into or
//! comes out of this module is plain `String`s; nothing here talks to Zenoh.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::ProtocolError;

/// The first chunk of every key expression of the mesh.
pub const ROOT: &str = "vla";

/// Longest allowed chunk (fleet, model, worker id, router id), in bytes.
pub const MAX_CHUNK_BYTES: usize = 64;

/// One stage service of the mesh.
///
/// Foundry-VLA runs vision → llm → flow; VAT runs as the single fused `vat` stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Foundry-VLA: ViT, pixel shuffle and projector, image tensors in, image embeddings out.
    Vision,
    /// Foundry-VLA: the causal LLM over prompt and image embeddings, conditioning out.
    Llm,
    /// Foundry-VLA: the flow-matching action head and Euler sampler, actions out.
    Flow,
    /// VAT: the whole model in one stage.
    Vat,
}

impl Stage {
    /// Every stage, in pipeline order.
    pub const ALL: [Stage; 4] = [Stage::Vision, Stage::Llm, Stage::Flow, Stage::Vat];

    /// The stage's name in key expressions, messages and metric labels.
    pub const fn as_str(self) -> &'static str {
        match self {
            Stage::Vision => "vision",
            Stage::Llm => "llm",
            Stage::Flow => "flow",
            Stage::Vat => "vat",
        }
    }
}

impl fmt::Display for Stage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Stage {
    type Err = ProtocolError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Stage::ALL
            .into_iter()
            .find(|stage| stage.as_str() == s)
            .ok_or_else(|| ProtocolError::UnknownStage(s.to_owned()))
    }
}

/// Checks one configurable chunk of a key expression.
///
/// `what` names the chunk in the error ("fleet", "model", "worker id", "router id").
pub fn validate_chunk(what: &'static str, chunk: &str) -> Result<(), ProtocolError> {
    let reason = if chunk.is_empty() {
        Some("it is empty")
    } else if chunk.len() > MAX_CHUNK_BYTES {
        Some("it is longer than 64 bytes")
    } else if !chunk
        .bytes()
        .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'))
    {
        Some("only A-Z, a-z, 0-9, '.', '_' and '-' are allowed")
    } else {
        None
    };
    match reason {
        None => Ok(()),
        Some(reason) => Err(ProtocolError::InvalidKeyChunk {
            what,
            chunk: chunk.to_owned(),
            reason,
        }),
    }
}

/// The router's inference queryable for one model: `vla/<fleet>/infer/<model>`.
pub fn infer(fleet: &str, model: &str) -> Result<String, ProtocolError> {
    validate_chunk("fleet", fleet)?;
    validate_chunk("model", model)?;
    Ok(format!("{ROOT}/{fleet}/infer/{model}"))
}

/// The policy gateway's queryable for one policy: `vla/<fleet>/act/<model>`.
pub fn act(fleet: &str, model: &str) -> Result<String, ProtocolError> {
    validate_chunk("fleet", fleet)?;
    validate_chunk("model", model)?;
    Ok(format!("{ROOT}/{fleet}/act/{model}"))
}

/// The inference queryable of every model of a fleet: `vla/<fleet>/infer/*`.
pub fn infer_all(fleet: &str) -> Result<String, ProtocolError> {
    validate_chunk("fleet", fleet)?;
    Ok(format!("{ROOT}/{fleet}/infer/*"))
}

/// Fleet and model named by a concrete inference key expression.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InferKey {
    /// The fleet chunk.
    pub fleet: String,
    /// The model chunk.
    pub model: String,
}

/// Parses `vla/<fleet>/infer/<model>`, for a router whose queryable is [`infer_all`] and which
/// learns the model from the query's key expression.
pub fn parse_infer(key: &str) -> Result<InferKey, ProtocolError> {
    let [fleet, model] = split_fixed(key, "infer", &[])?;
    validate_in_key(key, "fleet", fleet)?;
    validate_in_key(key, "model", model)?;
    Ok(InferKey {
        fleet: fleet.to_owned(),
        model: model.to_owned(),
    })
}

/// One worker's batch queryable: `vla/<fleet>/stage/<stage>/<model>/<worker_id>`.
pub fn stage(
    fleet: &str,
    stage: Stage,
    model: &str,
    worker_id: &str,
) -> Result<String, ProtocolError> {
    validate_chunk("fleet", fleet)?;
    validate_chunk("model", model)?;
    validate_chunk("worker id", worker_id)?;
    Ok(format!("{ROOT}/{fleet}/stage/{stage}/{model}/{worker_id}"))
}

/// One worker's (optional) info queryable: `vla/<fleet>/info/<stage>/<model>/<worker_id>`.
pub fn worker_info(
    fleet: &str,
    stage: Stage,
    model: &str,
    worker_id: &str,
) -> Result<String, ProtocolError> {
    validate_chunk("fleet", fleet)?;
    validate_chunk("model", model)?;
    validate_chunk("worker id", worker_id)?;
    Ok(format!("{ROOT}/{fleet}/info/{stage}/{model}/{worker_id}"))
}

/// A worker's liveliness token:
/// `vla/<fleet>/live/worker/<stage>/<model>/<worker_id>/<capacity>`.
///
/// Prefer [`crate::WorkerToken::key`], which also parses back.
pub fn worker_liveliness(
    fleet: &str,
    stage: Stage,
    model: &str,
    worker_id: &str,
    capacity: u32,
) -> Result<String, ProtocolError> {
    validate_chunk("fleet", fleet)?;
    validate_chunk("model", model)?;
    validate_chunk("worker id", worker_id)?;
    if capacity == 0 {
        return Err(ProtocolError::InvalidCapacity {
            value: capacity.to_string(),
        });
    }
    Ok(format!(
        "{ROOT}/{fleet}/live/worker/{stage}/{model}/{worker_id}/{capacity}"
    ))
}

/// A router's liveliness token: `vla/<fleet>/live/router/<router_id>`.
pub fn router_liveliness(fleet: &str, router_id: &str) -> Result<String, ProtocolError> {
    validate_chunk("fleet", fleet)?;
    validate_chunk("router id", router_id)?;
    Ok(format!("{ROOT}/{fleet}/live/router/{router_id}"))
}

/// Selector of every worker token of a fleet: `vla/<fleet>/live/worker/**`.
pub fn all_workers(fleet: &str) -> Result<String, ProtocolError> {
    validate_chunk("fleet", fleet)?;
    Ok(format!("{ROOT}/{fleet}/live/worker/**"))
}

/// Selector of the worker tokens of one (stage, model):
/// `vla/<fleet>/live/worker/<stage>/<model>/*/*`.
pub fn workers_of(fleet: &str, stage: Stage, model: &str) -> Result<String, ProtocolError> {
    validate_chunk("fleet", fleet)?;
    validate_chunk("model", model)?;
    Ok(format!("{ROOT}/{fleet}/live/worker/{stage}/{model}/*/*"))
}

/// Selector of every router token of a fleet: `vla/<fleet>/live/router/*`.
pub fn all_routers(fleet: &str) -> Result<String, ProtocolError> {
    validate_chunk("fleet", fleet)?;
    Ok(format!("{ROOT}/{fleet}/live/router/*"))
}

/// Splits `vla/<fleet>/<kind>/<literal...>/<rest...>` into `N` variable chunks: the fleet first,
/// then the chunks after `kind` and the `literals`.
pub(crate) fn split_fixed<'k, const N: usize>(
    key: &'k str,
    kind: &str,
    literals: &[&str],
) -> Result<[&'k str; N], ProtocolError> {
    let malformed = |reason: String| ProtocolError::MalformedKey {
        key: key.to_owned(),
        reason,
    };
    let parts: Vec<&str> = key.split('/').collect();
    // Layout: ROOT, fleet, kind, literals..., then N - 1 variable chunks.
    let expected = 3 + literals.len() + N.saturating_sub(1);
    if parts.len() != expected {
        return Err(malformed(format!(
            "expected {expected} '/'-separated chunks, found {}",
            parts.len()
        )));
    }
    if parts[0] != ROOT {
        return Err(malformed(format!("must start with \"{ROOT}/\"")));
    }
    if parts[2] != kind {
        return Err(malformed(format!(
            "third chunk must be {kind:?}, found {:?}",
            parts[2]
        )));
    }
    for (i, literal) in literals.iter().enumerate() {
        if parts[3 + i] != *literal {
            return Err(malformed(format!(
                "chunk {} must be {literal:?}, found {:?}",
                4 + i,
                parts[3 + i]
            )));
        }
    }
    let mut out = [""; N];
    if N > 0 {
        out[0] = parts[1];
        for (slot, part) in out.iter_mut().skip(1).zip(&parts[3 + literals.len()..]) {
            *slot = part;
        }
    }
    Ok(out)
}

/// [`validate_chunk`] for a chunk taken out of a received key, reported as a malformed key so the
/// error shows the whole key expression.
pub(crate) fn validate_in_key(
    key: &str,
    what: &'static str,
    chunk: &str,
) -> Result<(), ProtocolError> {
    validate_chunk(what, chunk).map_err(|err| ProtocolError::MalformedKey {
        key: key.to_owned(),
        reason: err.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_names_round_trip_and_unknown_names_are_rejected() {
        for stage in Stage::ALL {
            assert_eq!(stage.as_str().parse::<Stage>(), Ok(stage));
        }
        assert_eq!(
            ["vision", "llm", "flow", "vat"],
            Stage::ALL.map(|s| s.as_str())
        );
        for bad in ["Vision", "LLM", "", "audio", "vision "] {
            assert_eq!(
                bad.parse::<Stage>(),
                Err(ProtocolError::UnknownStage(bad.into()))
            );
        }
    }

    #[test]
    fn keys_follow_the_documented_scheme() {
        assert_eq!(
            infer("lab-1", "foundry-vla-1.7b").unwrap(),
            "vla/lab-1/infer/foundry-vla-1.7b"
        );
        assert_eq!(infer_all("f").unwrap(), "vla/f/infer/*");
        assert_eq!(act("f", "m").unwrap(), "vla/f/act/m");
        assert_eq!(
            stage("f", Stage::Llm, "m", "w_0").unwrap(),
            "vla/f/stage/llm/m/w_0"
        );
        assert_eq!(
            worker_info("f", Stage::Vat, "m", "w").unwrap(),
            "vla/f/info/vat/m/w"
        );
        assert_eq!(
            worker_liveliness("f", Stage::Flow, "m", "w", 16).unwrap(),
            "vla/f/live/worker/flow/m/w/16"
        );
        assert_eq!(
            router_liveliness("f", "r1").unwrap(),
            "vla/f/live/router/r1"
        );
        assert_eq!(all_workers("f").unwrap(), "vla/f/live/worker/**");
        assert_eq!(
            workers_of("f", Stage::Vision, "m").unwrap(),
            "vla/f/live/worker/vision/m/*/*"
        );
        assert_eq!(all_routers("f").unwrap(), "vla/f/live/router/*");
    }

    #[test]
    fn invalid_chunks_are_rejected_with_the_chunk_named() {
        let long = "a".repeat(MAX_CHUNK_BYTES + 1);
        let cases: [(&str, &str); 9] = [
            ("", "it is empty"),
            (long.as_str(), "it is longer than 64 bytes"),
            ("a/b", "only"),
            ("*", "only"),
            ("**", "only"),
            ("a$b", "only"),
            ("a b", "only"),
            ("mödel", "only"),
            ("a?b", "only"),
        ];
        for (chunk, reason) in cases {
            match infer("fleet", chunk) {
                Err(ProtocolError::InvalidKeyChunk {
                    what,
                    chunk: got,
                    reason: r,
                }) => {
                    assert_eq!(what, "model");
                    assert_eq!(got, chunk);
                    assert!(r.starts_with(reason), "{r}");
                }
                other => panic!("{chunk:?}: expected InvalidKeyChunk, got {other:?}"),
            }
        }
        assert!(validate_chunk("model", &"a".repeat(MAX_CHUNK_BYTES)).is_ok());
        assert!(matches!(
            stage("f", Stage::Llm, "m", "w/x"),
            Err(ProtocolError::InvalidKeyChunk {
                what: "worker id",
                ..
            })
        ));
        assert!(matches!(
            all_workers(""),
            Err(ProtocolError::InvalidKeyChunk { what: "fleet", .. })
        ));
        assert!(matches!(
            worker_liveliness("f", Stage::Llm, "m", "w", 0),
            Err(ProtocolError::InvalidCapacity { .. })
        ));
    }

    #[test]
    fn infer_keys_parse_back_and_malformed_ones_are_rejected() {
        let key = infer("fleet.a", "m_1").unwrap();
        assert_eq!(
            parse_infer(&key).unwrap(),
            InferKey {
                fleet: "fleet.a".into(),
                model: "m_1".into()
            }
        );
        for bad in [
            "vla/f/infer",
            "vla/f/infer/m/extra",
            "vlx/f/infer/m",
            "vla/f/stage/m",
            "vla/f/infer/*",
            "vla//infer/m",
            "",
        ] {
            assert!(
                matches!(parse_infer(bad), Err(ProtocolError::MalformedKey { .. })),
                "{bad:?} was accepted"
            );
        }
    }
}
