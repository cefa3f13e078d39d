//! The zenoh files of deploy/zenoh as a working multi-machine topology, on loopback: sessions
//! opened from the shipped files (endpoints moved to free loopback ports, the mode changed where
//! vla-mesh's --mode flag would) must route liveliness and queries between a worker behind a
//! worker-host router, the vla-mesh router process at the hub and a robot.

use std::time::Duration;

use super::common::free_port;
use super::promql::repo;

/// Opens a session from a shipped zenoh file with loopback endpoints put in (and the mode
/// changed, as vla-mesh's --mode flag does).
async fn open_from(
    file: &str,
    mode: Option<&str>,
    listen: Option<u16>,
    connect: Option<u16>,
) -> zenoh::Session {
    let path = repo().join("deploy/zenoh").join(file);
    let mut config = zenoh::Config::from_file(&path).expect("zenoh config");
    let set = |config: &mut zenoh::Config, key: &str, port: u16| {
        config
            .insert_json5(key, &format!("[\"tcp/127.0.0.1:{port}\"]"))
            .expect("endpoint");
    };
    if let Some(mode) = mode {
        config
            .insert_json5("mode", &format!("\"{mode}\""))
            .expect("mode");
    }
    if let Some(port) = listen {
        set(&mut config, "listen/endpoints", port);
    }
    if let Some(port) = connect {
        set(&mut config, "connect/endpoints", port);
    }
    tokio::time::timeout(Duration::from_secs(20), zenoh::open(config))
        .await
        .unwrap_or_else(|_| panic!("{file}: session did not open in 20 s"))
        .unwrap_or_else(|e| panic!("{file}: {e}"))
}

/// Waits (bounded) until `session` sees a liveliness token under `key`.
async fn sees_token(session: &zenoh::Session, key: &str) -> bool {
    for _ in 0..50 {
        let replies = session.liveliness().get(key).await.expect("liveliness get");
        if let Ok(Ok(reply)) =
            tokio::time::timeout(Duration::from_secs(2), replies.recv_async()).await
        {
            if reply.result().is_ok() {
                return true;
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    false
}

/// Asks `key` once and returns the answer as text.
async fn ask(session: &zenoh::Session, key: &str) -> String {
    let replies = session.get(key).await.expect("get");
    let reply = tokio::time::timeout(Duration::from_secs(5), replies.recv_async())
        .await
        .unwrap_or_else(|_| panic!("no answer on {key} in 5 s"))
        .expect("answer");
    let sample = reply.into_result().expect("ok reply");
    sample
        .payload()
        .try_to_string()
        .expect("utf-8")
        .into_owned()
}

/// The multi-machine topology of deploy/zenoh, on loopback: the hub, a worker host's router
/// connected to it, a worker (member.json5, a client) behind the host router, the vla-mesh
/// router process (member.json5 with --mode peer) and a robot (robot-client.json5) at the hub.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn zenoh_configs_route_a_worker_behind_a_host_router_to_the_router_and_a_robot() {
    let (hub_port, host_port) = (free_port(), free_port());
    let hub = open_from("hub.json5", None, Some(hub_port), None).await;
    let host = open_from("worker-host.json5", None, Some(host_port), Some(hub_port)).await;
    let worker = open_from("member.json5", None, None, Some(host_port)).await;
    let router = open_from("member.json5", Some("peer"), None, Some(hub_port)).await;
    let robot = open_from("robot-client.json5", None, None, Some(hub_port)).await;

    // Each side declares its queryable before its liveliness token, as the worker and router
    // processes do: declarations travel each link in order, so whoever sees a token can reach
    // the queryable declared before it (the other order failed on a loaded machine: the
    // router saw the token while the queryable was still on its way and got no answer).
    let base = format!("vla-obs-test/{}", std::process::id());
    let work = worker
        .declare_queryable(format!("{base}/stage/llm"))
        .await
        .expect("worker queryable");
    let token = worker
        .liveliness()
        .declare_token(format!("{base}/worker/llm-a"))
        .await
        .expect("token");
    let serve_work = tokio::spawn(async move {
        while let Ok(query) = work.recv_async().await {
            let key = query.key_expr().clone();
            query.reply(key, "batch done").await.expect("reply");
        }
    });
    let entry = router
        .declare_queryable(format!("{base}/infer"))
        .await
        .expect("router queryable");
    let router_token = router
        .liveliness()
        .declare_token(format!("{base}/router/r1"))
        .await
        .expect("router token");
    let serve_entry = tokio::spawn(async move {
        if let Ok(query) = entry.recv_async().await {
            let key = query.key_expr().clone();
            query.reply(key, "actions").await.expect("reply");
        }
    });

    // The router sees the worker's token through two routers and reaches its queryable; the
    // robot sees the router's token and reaches its queryable.
    assert!(
        sees_token(&router, &format!("{base}/worker/**")).await,
        "the router never saw the worker's liveliness token"
    );
    assert_eq!(
        ask(&router, &format!("{base}/stage/llm")).await,
        "batch done"
    );
    assert!(
        sees_token(&robot, &format!("{base}/router/**")).await,
        "the robot never saw the router's liveliness token"
    );
    assert_eq!(ask(&robot, &format!("{base}/infer")).await, "actions");
    serve_entry.await.expect("router queryable task");

    drop((token, router_token));
    for session in [worker, router, robot, host, hub] {
        session.close().await.expect("close");
    }
    serve_work.await.expect("worker queryable task");
}
