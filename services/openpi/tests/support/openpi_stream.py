"""Drive an openpi-compatible endpoint with openpi-client's own WebsocketClientPolicy.

Used by vla-openpi's tests/python_client.rs and the root tests/openpi_client.rs. The only
argument is a JSON spec:

  host, port          where the endpoint listens
  steps               observations to send
  seed                numpy RNG seed for image pixels and state jitter
  images_hwc          {key: [height, width]}: random uint8 [H, W, 3] images, or a list of
                      [key or [key, subkey, ...], [height, width]] for nested dicts
  images_chw          the same for random uint8 [3, H, W] images
  state               {key: [floats]}: float32 vectors, plus uniform jitter per step
  jitter              half-width of that jitter (default 0)
  prompt_key, prompt  the instruction, when set
  check_error         send a bad observation, expect a RuntimeError, then send a good one

Prints one JSON object per line (metadata, each step's actions, the error, done) so the Rust
test can check them; any failure of the client itself ends the script with a traceback.
"""

import json
import sys
import time

import numpy as np
from openpi_client import websocket_client_policy


def jsonable(value):
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return {"ndarray": value.tolist(), "dtype": str(value.dtype)}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return value


def emit(obj):
    print(json.dumps(obj), flush=True)


def entries(images):
    """(path, (h, w)) pairs of an images spec (a dict of flat keys, or a list of pairs)."""
    pairs = images.items() if isinstance(images, dict) else images
    return [([k] if isinstance(k, str) else list(k), dims) for k, dims in pairs]


def put(obs, path, value):
    for key in path[:-1]:
        obs = obs.setdefault(key, {})
    obs[path[-1]] = value


def observation(spec, rng):
    obs = {}
    for path, (h, w) in entries(spec.get("images_hwc", {})):
        put(obs, path, rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8))
    for path, (h, w) in entries(spec.get("images_chw", {})):
        put(obs, path, rng.integers(0, 256, size=(3, h, w), dtype=np.uint8))
    jitter = spec.get("jitter", 0.0)
    for key, values in spec.get("state", {}).items():
        base = np.asarray(values, dtype=np.float32)
        obs[key] = (base + rng.uniform(-jitter, jitter, size=base.shape)).astype(np.float32)
    if "prompt_key" in spec:
        obs[spec["prompt_key"]] = spec["prompt"]
    return obs


def describe(out):
    actions = out["actions"]
    return {
        "type": type(actions).__name__,
        "shape": list(actions.shape),
        "dtype": str(actions.dtype),
        "finite": bool(np.isfinite(actions).all()),
        "actions": actions.tolist(),
        "keys": sorted(out.keys()),
        "server_infer_ms": out.get("server_timing", {}).get("infer_ms"),
    }


def main():
    spec = json.loads(sys.argv[1])
    policy = websocket_client_policy.WebsocketClientPolicy(host=spec["host"], port=spec["port"])
    emit({"metadata": jsonable(policy.get_server_metadata())})
    rng = np.random.default_rng(spec.get("seed", 0))
    obs = None
    for step in range(spec["steps"]):
        obs = observation(spec, rng)
        start = time.monotonic()
        out = policy.infer(obs)
        reply = describe(out)
        reply["step"] = step
        reply["ms"] = (time.monotonic() - start) * 1e3
        reply["state"] = {k: obs[k].tolist() for k in spec.get("state", {})}
        emit(reply)
    if spec.get("check_error", False):
        try:
            policy.infer({"not_a_mapped_key": np.zeros(3, dtype=np.float32)})
            emit({"error": None})
        except RuntimeError as e:
            emit({"error": str(e)})
        after = describe(policy.infer(obs))
        emit({"after_error": after})
    emit({"done": True})


if __name__ == "__main__":
    main()
