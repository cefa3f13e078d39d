//! openpi-compatible WebSocket policy endpoint (msgpack-numpy framing) for vla-mesh.
