# Zenoh sessions inside the cluster: the zenohd hub behind the `vla-mesh-zenohd` Service, and the
# session config every vla-mesh pod (router and workers) and in-cluster robot client reads.
# Same choices as deploy/zenoh/*.json5 (commented there key by key): multicast and gossip off,
# 3 s lease; here the hub listens on the pod network and the members reach it by Service name.
apiVersion: v1
kind: ConfigMap
metadata:
  name: vla-mesh-zenoh
  namespace: vla-mesh
  labels:
    app.kubernetes.io/part-of: vla-mesh
data:
  hub.json5: |
    {
      mode: "router",
      metadata: { name: "vla-mesh-hub" },
      // The pod's own network; the Service is the only way in.
      listen: { endpoints: ["tcp/0.0.0.0:7447"] },
      connect: { endpoints: [] },
      scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
      transport: { link: { tx: { lease: 3000, keep_alive: 4 } } },
      adminspace: { enabled: true, permissions: { read: true, write: false } },
    }
  member.json5: |
    {
      // Workers are clients (this mode), the router the hub's one peer with --mode peer (see
      // deploy/zenoh/member.json5 for why).
      mode: "client",
      connect: {
        endpoints: ["tcp/vla-mesh-zenohd:7447"],
        // Pods may start before the hub: retry forever rather than crash-loop.
        timeout_ms: -1,
        exit_on_failure: false,
        retry: { period_init_ms: 250, period_max_ms: 2000, period_increase_factor: 2 },
      },
      listen: { endpoints: { peer: ["tcp/127.0.0.1:0"] } },
      scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
      transport: { link: { tx: { lease: 3000, keep_alive: 4 } } },
    }
  robot-client.json5: |
    {
      mode: "client",
      connect: {
        endpoints: ["tcp/vla-mesh-zenohd:7447"],
        timeout_ms: -1,
        exit_on_failure: false,
        retry: { period_init_ms: 250, period_max_ms: 2000, period_increase_factor: 2 },
      },
      scouting: { multicast: { enabled: false } },
      transport: { link: { tx: { lease: 3000, keep_alive: 4 } } },
    }
