//! The gateway's Zenoh side: a queryable on `vla/<fleet>/act/<model>` in front of a
//! [`PolicyFront`].
//!
//! What it owns: receiving queries, bounding how many are in flight (beyond the bound a query is
//! answered `overloaded` at once, before its payload is decoded), decoding `act_request` frames
//! under the frame [`Limits`], answering an empty query with the [`PolicyInfo`] frame, and
//! sending exactly one `act_reply` per act query, always on the gateway's own key (a query's
//! key may be a wildcard). Every request runs in its own task, so a bad frame, a corrupt image
//! or a router error is that request's typed error and nobody else's.
//!
//! Protocol: `protocol/README.md`, "act_request" / "act_reply" / "policy_info".

use std::future::Future;
use std::sync::Arc;

use tokio::sync::{oneshot, Semaphore};
use tokio::task::JoinHandle;
use vla_mesh_protocol::act::{ActOutcome, ActReply, ActRequest};
use vla_mesh_protocol::{decode, encode, keys, ErrorBody, ErrorCode, Limits};
use zenoh::query::Query;
use zenoh::Session;

use crate::error::GatewayError;
use crate::front::{ActWindow, PolicyFront};

/// Serving settings.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServeConfig {
    /// Most act requests handled at once; more are answered `overloaded`.
    pub max_in_flight: usize,
    /// Frame limits for requests.
    pub limits: Limits,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            max_in_flight: 64,
            limits: Limits::default(),
        }
    }
}

/// A gateway serving in the background.
#[derive(Debug)]
pub struct GatewayHandle {
    key: String,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<()>,
}

impl GatewayHandle {
    /// The key expression served.
    pub fn key(&self) -> &str {
        &self.key
    }

    /// Stops accepting queries and waits until the serving loop has ended (requests already
    /// started still get their replies).
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        let _ = (&mut self.task).await;
    }
}

/// Declares the queryable and serves in the background.
pub async fn start(
    session: Session,
    front: PolicyFront,
    config: ServeConfig,
) -> Result<GatewayHandle, GatewayError> {
    let (tx, rx) = oneshot::channel();
    let (key, queryable) = declare(&session, &front).await?;
    let task = tokio::spawn(serve(queryable, key.clone(), front, config, async move {
        let _ = rx.await;
    }));
    Ok(GatewayHandle {
        key,
        stop: Some(tx),
        task,
    })
}

/// Serves until `shutdown` resolves.
pub async fn run(
    session: Session,
    front: PolicyFront,
    config: ServeConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), GatewayError> {
    let (key, queryable) = declare(&session, &front).await?;
    serve(queryable, key, front, config, shutdown).await;
    Ok(())
}

type ActQueryable = zenoh::query::Queryable<zenoh::handlers::FifoChannelHandler<Query>>;

async fn declare(
    session: &Session,
    front: &PolicyFront,
) -> Result<(String, ActQueryable), GatewayError> {
    let c = front.config();
    let key = keys::act(&c.fleet, &c.model_id)?;
    let queryable =
        session
            .declare_queryable(key.clone())
            .await
            .map_err(|e| GatewayError::Zenoh {
                what: "declare the act queryable",
                message: e.to_string(),
            })?;
    tracing::info!(%key, "policy gateway serving");
    Ok((key, queryable))
}

async fn serve(
    queryable: ActQueryable,
    key: String,
    front: PolicyFront,
    config: ServeConfig,
    shutdown: impl Future<Output = ()>,
) {
    let permits = Arc::new(Semaphore::new(config.max_in_flight.max(1)));
    let limits = Arc::new(config.limits);
    let key = Arc::new(key);
    tokio::pin!(shutdown);
    loop {
        let query = tokio::select! {
            q = queryable.recv_async() => match q {
                Ok(q) => q,
                Err(_) => break,
            },
            _ = &mut shutdown => break,
        };
        match Arc::clone(&permits).try_acquire_owned() {
            Ok(permit) => {
                let (front, limits, key) = (front.clone(), Arc::clone(&limits), Arc::clone(&key));
                tokio::spawn(async move {
                    handle(&front, &limits, &key, query).await;
                    drop(permit);
                });
            }
            Err(_) => {
                let err = GatewayError::Overloaded {
                    limit: config.max_in_flight,
                };
                send(&key, query, reply(0, &front, Err(err.body()))).await;
            }
        }
    }
}

fn reply(request_id: u64, front: &PolicyFront, result: Result<ActOutcome, ErrorBody>) -> Vec<u8> {
    let model = front.config().model_id.clone();
    let result = result.unwrap_or_else(ActOutcome::Err);
    let message = ActReply {
        request_id,
        model: model.clone(),
        result,
    };
    encode(&message, &[]).unwrap_or_else(|err| {
        let body = ErrorBody::new(
            ErrorCode::Internal,
            format!("could not encode the reply: {err}"),
        );
        let fallback = ActReply {
            request_id,
            model,
            result: ActOutcome::Err(body),
        };
        encode(&fallback, &[]).unwrap_or_default()
    })
}

async fn send(key: &str, query: Query, frame: Vec<u8>) {
    if let Err(err) = query.reply(key, frame).await {
        tracing::warn!(%err, "could not send the reply");
    }
}

async fn handle(front: &PolicyFront, limits: &Limits, key: &str, query: Query) {
    let payload = query.payload().map(|p| p.to_bytes().into_owned());
    let Some(bytes) = payload.filter(|b| !b.is_empty()) else {
        let frame = encode(&front.info(), &[]).unwrap_or_else(|err| {
            let body = ErrorBody::new(ErrorCode::Internal, format!("policy info: {err}"));
            reply(0, front, Err(body))
        });
        send(key, query, frame).await;
        return;
    };
    let (request_id, result) = match decode::<ActRequest>(&bytes, limits) {
        Err(err) => (0, Err(GatewayError::from(err))),
        Ok((request, tensors)) => {
            let id = request.request_id;
            let robot = request.robot_id.clone();
            let outcome = if request.model != front.config().model_id {
                Err(GatewayError::InvalidRequest {
                    field: "model".into(),
                    reason: format!(
                        "`{}` does not match this key's model `{}`",
                        request.model,
                        front.config().model_id
                    ),
                })
            } else {
                match ActWindow::from_request(request, tensors) {
                    Ok(window) => front.act(window).await,
                    Err(err) => Err(err),
                }
            };
            if let Err(err) = &outcome {
                tracing::info!(request_id = id, robot = %robot, code = %err.code(), %err, "act request failed");
            }
            (id, outcome)
        }
    };
    let result = result
        .map(|chunk| ActOutcome::Ok {
            steps: chunk.wire_steps(),
            timings: chunk.timings.clone(),
            gateway_ms: chunk.gateway_ms,
        })
        .map_err(|e| e.body());
    send(key, query, reply(request_id, front, result)).await;
}
