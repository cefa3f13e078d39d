//! Prometheus metrics registries and the /metrics, /healthz, /readyz HTTP endpoint shared by every vla-mesh process.
