# A whole vla-mesh on one Docker host: the zenohd hub, the router, the Foundry-VLA stage workers
# (vision, two LLM replicas, flow), Prometheus and Grafana. From the repository root:
#
#   docker compose -f deploy/compose.yaml up --build
#   docker compose -f deploy/compose.yaml --profile demo up robots     # a simulated fleet
#   docker compose -f deploy/compose.yaml up --scale llm=4             # more LLM replicas
#
# Grafana: http://127.0.0.1:3000 (dashboards in the vla-mesh folder); Prometheus:
# http://127.0.0.1:9090; robots on this host connect to tcp/127.0.0.1:7447. Published ports bind
# to the host's loopback only. The model is the seeded tiny preset written by the `models`
# service; for real weights, mount a model folder at /models/foundry-vla (a published one with
# only checkpoints/ is converted once, by the same service).
name: vla-mesh

# Every mesh process shares the zenohd's IPC namespace, so they have one /dev/shm, and may lock
# memory without limit: zenoh then passes the large frames between them (images, batches,
# replies) through shared memory instead of the containers' network. zenoh locks every pool it
# maps, and vla-mesh keeps shared memory off in a process that may not (deploy/README.md).
x-mesh-process: &mesh-process
  image: vla-mesh:latest
  restart: unless-stopped
  ipc: "service:zenohd"
  ulimits:
    memlock: { soft: -1, hard: -1 }
  volumes:
    - models:/models:ro
  depends_on:
    models:
      condition: service_completed_successfully
    zenohd:
      condition: service_started
  environment:
    RUST_LOG: info,zenoh=warn
  healthcheck:
    test: ["CMD", "curl", "-fsS", "http://127.0.0.1:9400/readyz"]
    interval: 5s
    timeout: 2s
    retries: 60

services:
  # Prepares the model folder in the shared volume, then exits: converts a published folder's
  # checkpoint (a no-op once converted), or writes the seeded tiny preset when there is none.
  models:
    image: vla-mesh:latest
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    restart: "no"
    user: root
    volumes:
      - models:/models
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        if [ -d /models/foundry-vla/checkpoints ]; then exec vla-mesh convert --model /models/foundry-vla;
        elif [ ! -f /models/foundry-vla/model.safetensors ]; then exec vla-mesh init-model --preset tiny --seed 7 --out /models/foundry-vla;
        fi

  # The hub router (`vla-mesh zenohd`; Eclipse's zenohd reads the same file). In a container,
  # 0.0.0.0 is the container's own network only.
  zenohd:
    image: vla-mesh:latest
    restart: unless-stopped
    # The IPC namespace the mesh processes join. Each process takes at most an eighth of the
    # free /dev/shm for its pool (64 MiB at most): 1 GiB holds the pools of 16 processes.
    ipc: shareable
    shm_size: 1gb
    ulimits:
      memlock: { soft: -1, hard: -1 }
    command: ["vla-mesh", "zenohd", "--config", "/etc/vla-mesh/zenoh/hub.json5", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "127.0.0.1:7447:7447"

  router:
    <<: *mesh-process
    command:
      - vla-mesh
      - serve
      - router
      - --model
      - foundry-vla=/models/foundry-vla
      - --zenoh-config
      - /etc/vla-mesh/zenoh/member.json5
      - --mode
      - peer
      - --connect
      - tcp/zenohd:7447
      - --metrics-listen
      - 0.0.0.0:9400

  vision:
    <<: *mesh-process
    command:
      - vla-mesh
      - serve
      - vision
      - --model
      - /models/foundry-vla
      - --model-id
      - foundry-vla
      - --zenoh-config
      - /etc/vla-mesh/zenoh/member.json5
      - --mode
      - client
      - --connect
      - tcp/zenohd:7447
      - --metrics-listen
      - 0.0.0.0:9400

  llm:
    <<: *mesh-process
    deploy:
      replicas: 2
    command:
      - vla-mesh
      - serve
      - llm
      - --model
      - /models/foundry-vla
      - --model-id
      - foundry-vla
      - --zenoh-config
      - /etc/vla-mesh/zenoh/member.json5
      - --mode
      - client
      - --connect
      - tcp/zenohd:7447
      - --metrics-listen
      - 0.0.0.0:9400

  flow:
    <<: *mesh-process
    command:
      - vla-mesh
      - serve
      - flow
      - --model
      - /models/foundry-vla
      - --model-id
      - foundry-vla
      - --zenoh-config
      - /etc/vla-mesh/zenoh/member.json5
      - --mode
      - client
      - --connect
      - tcp/zenohd:7447
      - --metrics-listen
      - 0.0.0.0:9400

  # A simulated fleet, only with `--profile demo`.
  robots:
    <<: *mesh-process
    profiles: [demo]
    restart: "no"
    healthcheck:
      disable: true
    depends_on:
      router:
        condition: service_healthy
    command:
      - vla-mesh
      - robots
      - --model
      - /models/foundry-vla
      - --model-id
      - foundry-vla
      - --count
      - "16"
      - --rate
      - "5"
      - --duration
      - "600"
      - --connect
      - tcp/zenohd:7447

  prometheus:
    image: prom/prometheus:v2.53.0
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
      - --web.listen-address=0.0.0.0:9090
    volumes:
      - ./prometheus:/etc/prometheus:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"

  grafana:
    image: grafana/grafana:11.1.0
    restart: unless-stopped
    depends_on:
      - prometheus
    environment:
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/vla-mesh/fleet-overview.json
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ../dashboards:/var/lib/grafana/dashboards/vla-mesh:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"

volumes:
  models:
  prometheus-data:
  grafana-data:
