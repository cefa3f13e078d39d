#!/usr/bin/env python3
"""How far an int8 (W8A8) Foundry-VLA replan lands from the golden fp32 actions, beside bf16 autocast.

A question for issue 6, not a product path: AVX-512 VNNI's `VPDPBUSD` does twice the arithmetic of
`VDPBF16PS` per instruction (`avx512_probe` measures both), so an int8 path could run the matrix
products twice as fast on a CPU without AMX. This script asks whether its numbers could be served.
Over each golden set (`--golden DIR`, default ../shared/golden) it runs pytorch_baseline.py's model
three ways on the set's own inputs and noise, and prints each one's max |actions - actions_final|:

- fp32 (the parity check: about 1e-6);
- bf16 autocast (this torch), and the reference's own autocast distance from the fixture
  (`actions_bf16_autocast`), which the bf16 path's tests hold vla-mesh to;
- W8A8: every nn.Linear with symmetric per-output-channel int8 weights and symmetric per-row int8
  activations (what a VNNI kernel would compute, exactly, with int32 accumulation). The patch
  convolution, attention products, norms and the sampler stay fp32, which flatters it.

The last column is W8A8's distance over the reference's autocast distance: above 1, it falls
outside what the bf16 path must hold. Same install as pytorch_baseline.py (torch, safetensors,
pyyaml); see README.md.
"""

import argparse
import json
import os
import sys

import torch
from safetensors.torch import load_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import pytorch_baseline as pb  # noqa: E402

SETS = ("tiny_add_causal", "tiny_concat_bidir", "real_geometry")


def int8_round_trip(x, dim):
    """x rounded to 255 levels per slice along `dim` (symmetric, scale = absmax / 127)."""
    scale = x.abs().amax(dim=dim, keepdim=True).clamp_min(1e-12) / 127.0
    return (x / scale).round().clamp(-127, 127) * scale


def w8a8_linear(self, x):
    return torch.nn.functional.linear(int8_round_trip(x, -1), int8_round_trip(self.weight, 1), self.bias)


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    default = os.path.join(here, "..", "..", "..", "..", "shared", "golden")
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--golden", default=os.environ.get("VLA_GOLDEN_DIR", default))
    args = ap.parse_args()
    fp32_linear = torch.nn.Linear.forward
    print(f"{'set':<18} {'fp32':>9} {'autocast':>9} {'reference':>10} {'w8a8':>9} {'w8a8/reference':>15}")
    for name in SETS:
        d = os.path.join(args.golden, name)
        c = pb.Config(d)
        sd = load_file(os.path.join(d, "model.safetensors"))
        model = (pb.Vision(sd, c).eval(), pb.Llm(sd, c).eval(), pb.Head(sd, c).eval())
        inp = load_file(os.path.join(d, "inputs.safetensors"))
        inp["past_mask"] = inp["past_mask"].bool()
        inp = {k: (v.float() if v.is_floating_point() else v) for k, v in inp.items()}
        with open(os.path.join(d, "meta.json")) as f:
            steps = json.load(f)["sampler"]["num_inference_steps"]
        golden = load_file(os.path.join(d, "intermediates.safetensors"))
        want = golden["actions_final"].float()
        dist = lambda got: (got - want).abs().max().item()
        reference = (golden["actions_bf16_autocast"].float() - want).abs().max().item()
        with torch.inference_mode():
            fp32, _ = pb.replan(model, inp, steps)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                autocast, _ = pb.replan(model, inp, steps)
            torch.nn.Linear.forward = w8a8_linear
            try:
                w8a8, _ = pb.replan(model, inp, steps)
            finally:
                torch.nn.Linear.forward = fp32_linear
        print(f"{name:<18} {dist(fp32):>9.2e} {dist(autocast):>9.2e} {reference:>10.2e} "
              f"{dist(w8a8):>9.2e} {dist(w8a8) / reference:>15.2f}")


if __name__ == "__main__":
    main()
