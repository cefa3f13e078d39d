#!/usr/bin/env python3
"""Eager-PyTorch baseline for `vla-mesh bench`: one Foundry-VLA replan in fp32 and under CPU bf16 autocast.

Builds the Foundry-VLA architecture of shared/spec/foundry-vla.md §1-2 in plain PyTorch from a
vla-mesh / vla_foundry model folder (config.yaml, vlm_config_model.yaml, model.safetensors), then
times one replan at batch B -- vision (ViT, pixel shuffle, projector), LLM (conditioning from the
last k layers at the action token) and flow (the flow-matching sampler) -- in fp32 and under
`torch.autocast("cpu", dtype=torch.bfloat16)` over fp32 weights (the reference's "amp_bf16"), and
prints per-stage and end-to-end times and the peak resident set size.

With `--inputs`/`--check` pointing at a golden set's inputs.safetensors / intermediates.safetensors it
also checks the fp32 actions against `actions_final` (max |diff| <= 1e-4) and reports the bf16 ones
against `actions_bf16_autocast`. With `--serve` it loads once and then times one replan per batch
size read from stdin, so that `vla-mesh bench` can alternate its own replans with these on a shared
machine. It is a benchmark tool, not part of the test suite; see README.md.
"""

import argparse
import os
import resource
import sys
import time

import torch
import torch.nn.functional as F
import yaml
from safetensors.torch import load_file

BACKBONE = "vision_language_backbone._model."


def swiglu_hidden(dim):
    """vla_foundry's SwiGLU width: 256 * ceil(floor(8h/3) / 256)."""
    return (8 * dim // 3 + 255) // 256 * 256


class Config:
    """The sizes the forward pass needs, read the way the Rust runtime reads them."""

    def __init__(self, folder):
        with open(os.path.join(folder, "config.yaml")) as f:
            exp = yaml.safe_load(f)
        with open(os.path.join(folder, "vlm_config_model.yaml")) as f:
            vlm = yaml.safe_load(f)
        m, data, vit, llm = exp["model"], exp["data"], vlm["vit"], vlm["transformer"]
        self.vit_dim, self.vit_layers, self.vit_heads = vit["hidden_dim"], vit["n_layers"], vit["n_heads"]
        self.vit_mlp, self.patch, self.img = vit["inter_dim"], vit["patch_size"], vit["img_size"]
        self.vit_eps, self.shuffle = float(vit["ln_eps"]), vit["projector_pixel_shuffle_factor"]
        self.llm = self._transformer(llm)
        self.head = self._transformer(m["transformer"])
        self.base_vocab = llm["vocab_size"]
        self.image_token_id = vlm["image_token_id"]
        self.cond_layers = m["vision_language_backbone"]["num_vlm_layers_to_use"]
        self.conditioning = m["diffusion_step_conditioning"]
        self.clamp = tuple(float(c) for c in m["noise_scheduler"]["clamp_range"])
        self.num_timesteps = m["noise_scheduler"]["num_timesteps"]
        self.action_dim, self.proprio_dim = m["action_dim"], m["proprioception_dim"]
        self.past, self.future = data["lowdim_past_timesteps"], data["lowdim_future_timesteps"]
        self.images = len(data["image_names"])
        self.grid = self.img // self.patch
        self.tokens_per_image = (self.grid // self.shuffle) ** 2
        self.horizon = self.past + 1 + self.future
        self.cond_dim = self.llm["dim"] * self.cond_layers

    @staticmethod
    def _transformer(t):
        return {
            "dim": t["hidden_dim"],
            "layers": t["n_layers"],
            "heads": t["n_heads"],
            "ffn": swiglu_hidden(t["hidden_dim"]),
            "eps": float(t["norm_eps"]),
            "causal": bool(t["is_causal"]),
            "post_embed_norm": bool(t.get("post_embed_norm", False)),
        }


def linear(sd, prefix, bias=True):
    """An nn.Linear holding the checkpoint's weight (and bias) as fp32 parameters."""
    w = sd[prefix + "weight"].float()
    layer = torch.nn.Linear(w.shape[1], w.shape[0], bias=bias)
    with torch.no_grad():
        layer.weight.copy_(w)
        if bias:
            layer.bias.copy_(sd[prefix + "bias"].float())
    return layer


def layer_norm(sd, prefix, eps):
    w = sd[prefix + "weight"].float()
    norm = torch.nn.LayerNorm(w.shape[0], eps=eps)
    with torch.no_grad():
        norm.weight.copy_(w)
        norm.bias.copy_(sd[prefix + "bias"].float())
    return norm


def rotate_half(x):
    a, b = x.chunk(2, dim=-1)
    return torch.cat((-b, a), dim=-1)


class Block(torch.nn.Module):
    """vla_foundry's pre-norm block: x += out_proj(attn(rope(in_proj(ln(x))))); x += w3(silu(g) * v)."""

    def __init__(self, sd, prefix, t):
        super().__init__()
        self.heads, self.causal = t["heads"], t["causal"]
        self.attention_norm = layer_norm(sd, prefix + "attention_norm.", t["eps"])
        self.in_proj = linear(sd, prefix + "attention.in_proj.", bias=False)
        self.out_proj = linear(sd, prefix + "attention.out_proj.", bias=False)
        self.register_buffer("inv_freq", sd[prefix + "attention.pos_embed.inv_freq"].float())
        self.ffn_norm = layer_norm(sd, prefix + "ffn_norm.", t["eps"])
        self.w12 = linear(sd, prefix + "feed_forward.w12.", bias=False)
        self.w3 = linear(sd, prefix + "feed_forward.w3.", bias=False)

    def forward(self, x):
        b, n, d = x.shape
        q, k, v = self.in_proj(self.attention_norm(x)).chunk(3, dim=-1)
        q, k, v = (t.reshape(b, n, self.heads, d // self.heads).transpose(1, 2) for t in (q, k, v))
        # NeoX rotate-half RoPE, angles pos * inv_freq in fp32, the table the frequencies twice.
        angles = torch.arange(n, dtype=torch.float32)[:, None] * self.inv_freq[None, :]
        emb = torch.cat((angles, angles), dim=-1)
        cos, sin = emb.cos(), emb.sin()
        q = q * cos + rotate_half(q) * sin
        k = k * cos + rotate_half(k) * sin
        o = F.scaled_dot_product_attention(q, k, v, is_causal=self.causal)
        x = x + self.out_proj(o.transpose(1, 2).reshape(b, n, d))
        gate, value = self.w12(self.ffn_norm(x)).chunk(2, dim=-1)
        return x + self.w3(F.silu(gate) * value)


class Transformer(torch.nn.Module):
    """The block stack; returns every block's pre-final-norm output (the final norm is never used)."""

    def __init__(self, sd, prefix, t):
        super().__init__()
        self.post = layer_norm(sd, prefix + "post_embed_norm.", t["eps"]) if t["post_embed_norm"] else None
        self.layers = torch.nn.ModuleList(Block(sd, f"{prefix}layers.{i}.", t) for i in range(t["layers"]))

    def forward(self, x):
        if self.post is not None:
            x = self.post(x)
        outs = []
        for layer in self.layers:
            x = layer(x)
            outs.append(x)
        return outs


class Vision(torch.nn.Module):
    """ViT (conv patches + learned positions, pre-norm blocks, final LN) -> pixel shuffle -> projector."""

    def __init__(self, sd, c):
        super().__init__()
        self.c = c
        p = BACKBONE + "vit."
        w = sd[p + "patch_embedding.conv.weight"].float()
        self.conv = torch.nn.Conv2d(3, c.vit_dim, kernel_size=c.patch, stride=c.patch)
        with torch.no_grad():
            self.conv.weight.copy_(w)
            self.conv.bias.copy_(sd[p + "patch_embedding.conv.bias"].float())
        self.register_buffer("pos", sd[p + "patch_embedding.position_embedding"].float())
        self.blocks = torch.nn.ModuleList()
        for i in range(c.vit_layers):
            q = f"{p}blocks.{i}."
            self.blocks.append(torch.nn.ModuleDict({
                "ln1": layer_norm(sd, q + "ln1.", c.vit_eps),
                "qkv": linear(sd, q + "attn.qkv_proj."),
                "out": linear(sd, q + "attn.out_proj."),
                "ln2": layer_norm(sd, q + "ln2.", c.vit_eps),
                "fc1": linear(sd, q + "mlp.fc1."),
                "fc2": linear(sd, q + "mlp.fc2."),
            }))
        self.norm = layer_norm(sd, p + "layer_norm.", c.vit_eps)
        self.proj = linear(sd, BACKBONE + "projection.proj.", bias=False)

    def forward(self, pixels):
        c = self.c
        if pixels.shape[-1] != c.img or pixels.shape[-2] != c.img:
            pixels = F.interpolate(pixels, size=(c.img, c.img), mode="bilinear", align_corners=False)
        x = self.conv(pixels).flatten(2).transpose(1, 2) + self.pos
        n, t, d = x.shape
        h = c.vit_heads
        for blk in self.blocks:
            q, k, v = blk["qkv"](blk["ln1"](x)).chunk(3, dim=-1)
            q, k, v = (z.reshape(n, t, h, d // h).transpose(1, 2) for z in (q, k, v))
            o = F.scaled_dot_product_attention(q, k, v)
            x = x + blk["out"](o.transpose(1, 2).reshape(n, t, d))
            x = x + blk["fc2"](F.gelu(blk["fc1"](blk["ln2"](x)), approximate="tanh"))
        x = self.norm(x)
        g, f = c.grid, c.shuffle
        # Output token (i, j) concatenates patches (fi+r, fj+s) with r major, s minor.
        x = x.reshape(n, g // f, f, g // f, f, d).permute(0, 1, 3, 2, 4, 5).reshape(n, (g // f) ** 2, f * f * d)
        return self.proj(x)


class Llm(torch.nn.Module):
    def __init__(self, sd, c):
        super().__init__()
        self.c = c
        self.register_buffer("embeddings", sd[BACKBONE + "transformer.embeddings.weight"].float())
        self.transformer = Transformer(sd, BACKBONE + "transformer.", c.llm)

    def forward(self, ids, image_tokens):
        """ids [B, L] without the action token; image_tokens [B, n*tokens, D] -> conditioning [B, k*D]."""
        c = self.c
        action = torch.full((ids.shape[0], 1), c.base_vocab, dtype=ids.dtype)
        ids = torch.cat((ids, action), dim=1)
        x = self.embeddings[ids].clone()
        x[ids == c.image_token_id] = image_tokens.reshape(-1, x.shape[-1]).to(x.dtype)
        outs = self.transformer(x)
        return torch.cat([o[:, -1, :] for o in outs[-c.cond_layers:]], dim=-1)


class Head(torch.nn.Module):
    def __init__(self, sd, c):
        super().__init__()
        self.c = c
        self.register_buffer("time", sd["time_encoding.weight"].float())
        self.condition_encode = linear(sd, "condition_encode.")
        self.proprioception_encode = linear(sd, "proprioception_encode.")
        self.action_encode = linear(sd, "action_encode.")
        self.output_layer = linear(sd, "output_layer.")
        self.transformer = Transformer(sd, "transformer.", c.head)

    def forward(self, cond, proprio, actions, past_mask, noise, steps):
        """The flow-matching sampler (spec §2); the state x stays fp32 under autocast."""
        c = self.c
        b, t = actions.shape[0], c.horizon
        m = past_mask.to(torch.float32)[..., None]
        x = actions * m + noise * (1 - m)
        step = max(1, c.num_timesteps // steps)
        proprio_tokens = self.proprioception_encode(proprio)
        for ts in range(c.num_timesteps - 1, 0, -step):
            row = self.time[ts].expand(b, -1)
            if c.conditioning == "add":
                cond_tokens = self.condition_encode(cond + row)[:, None, :]
            else:
                cond_tokens = self.condition_encode(torch.stack((row, cond), dim=1))
            seq = torch.cat((cond_tokens, proprio_tokens, self.action_encode(x)), dim=1)
            v = self.output_layer(self.transformer(seq)[-1][:, -t:, :])
            x = (x - v * (step / c.num_timesteps)).clamp(*c.clamp)
            x = torch.where(past_mask[..., None], actions, x)
        return x


def demo_prompt(c, instruction_tokens, seed):
    """A prompt shaped like SmolVLM2's: wrappers, 64-token image blocks, instruction text."""
    gen = torch.Generator().manual_seed(seed)
    img = c.image_token_id
    fake, glob, end = img - 1, img - 2, c.base_vocab - 1
    ids = [1, 2, 3]
    for _ in range(c.images):
        ids += [fake, glob] + [img] * c.tokens_per_image + [fake]
    hi = max(min(c.base_vocab, img), 13)
    ids += torch.randint(12, hi, (instruction_tokens,), generator=gen).tolist()
    return ids + [end, 4]


def synthetic_inputs(c, batch, instruction_tokens):
    gen = torch.Generator().manual_seed(0)
    ids = torch.tensor([demo_prompt(c, instruction_tokens, i) for i in range(batch)], dtype=torch.int64)
    return {
        "input_ids": ids,
        "pixel_values": torch.randn(batch, c.images, 3, c.img, c.img, generator=gen),
        "proprioception": torch.full((batch, c.past + 1, c.proprio_dim), 0.1),
        "actions": torch.zeros(batch, c.horizon, c.action_dim),
        "past_mask": (torch.arange(c.horizon) < c.past).expand(batch, -1).clone(),
        "noise": torch.randn(batch, c.horizon, c.action_dim, generator=gen),
    }


def peak_rss_gib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (1 << 20)  # Linux reports KiB


def replan(model, inp, steps, stages=("vision", "llm", "flow")):
    """One replan, timed per stage: returns (actions, {stage: seconds}).

    A stage left out of `stages` is not timed; the next stage gets seeded random inputs of the
    shape the skipped one would have produced (`--stages flow` times the flow head alone)."""
    vision, llm, head = model
    b = inp["input_ids"].shape[0]
    c = llm.c
    gen = torch.Generator().manual_seed(7)
    times = {}
    t0 = time.perf_counter()
    if "vision" in stages:
        px = inp["pixel_values"]
        tokens = vision(px.reshape(-1, *px.shape[2:])).reshape(b, -1, c.llm["dim"])
    else:
        tokens = torch.randn(b, c.images * c.tokens_per_image, c.llm["dim"], generator=gen)
    t1 = time.perf_counter()
    if "llm" in stages:
        cond = llm(inp["input_ids"], tokens)
    else:
        cond = torch.randn(b, c.cond_dim, generator=gen)
    t2 = time.perf_counter()
    actions = None
    if "flow" in stages:
        actions = head(cond, inp["proprioception"], inp["actions"], inp["past_mask"], inp["noise"], steps)
    t3 = time.perf_counter()
    for name, dt in (("vision", t1 - t0), ("llm", t2 - t1), ("flow", t3 - t2)):
        if name in stages:
            times[name] = dt
    times["total"] = sum(times.values())
    return (actions.float() if actions is not None else None), times


def run(model, inp, steps, repeats, bf16, stages=("vision", "llm", "flow")):
    """Fastest of `repeats` replans: each stage's time and the total are from the fastest replan."""
    best, out = None, None
    for _ in range(max(1, repeats)):
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out, times = replan(model, inp, steps, stages)
        if best is None or times["total"] < best["total"]:
            best = times
    return out, best


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", required=True, help="model folder: config.yaml, vlm_config_model.yaml, model.safetensors")
    ap.add_argument("--batch", type=int, default=1, help="requests per batch (synthetic inputs)")
    ap.add_argument("--batches", help="comma-separated batch sizes run in turn after one load (overrides --batch)")
    ap.add_argument("--flow-steps", type=int, default=None,
                    help="sampler steps (default: the golden set's meta.json with --inputs, else 8)")
    ap.add_argument("--instruction-tokens", type=int, default=18)
    ap.add_argument("--repeats", type=int, default=2, help="timed replans per precision; the fastest is reported")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="torch intra-op threads")
    ap.add_argument("--precision", choices=["both", "fp32", "bf16"], default="both")
    ap.add_argument("--stages", default="vision,llm,flow",
                    help="comma-separated subset of vision,llm,flow (skipped stages feed random inputs on)")
    ap.add_argument("--json", action="store_true",
                    help="also print one 'BENCH_JSON {...}' line per precision and batch (for vla-mesh bench)")
    ap.add_argument("--inputs", help="a golden inputs.safetensors to run instead of synthetic inputs")
    ap.add_argument("--check", help="a golden intermediates.safetensors: compare with actions_final")
    ap.add_argument("--serve", action="store_true",
                    help="after the load, read one batch size per line from stdin and answer each with one "
                         "timed replan as a BENCH_JSON line, until stdin closes (needs --precision fp32 or bf16; "
                         "vla-mesh bench alternates its own replans with these)")
    args = ap.parse_args()
    stages = tuple(s for s in args.stages.split(",") if s)
    if not stages or any(s not in ("vision", "llm", "flow") for s in stages):
        ap.error(f"--stages takes a subset of vision,llm,flow, got {args.stages!r}")
    batches = [int(b) for b in args.batches.split(",")] if args.batches else [args.batch]
    if any(b < 1 for b in batches):
        ap.error(f"batch sizes must be at least 1, got {batches}")
    if args.serve and (args.precision == "both" or args.inputs or args.check):
        ap.error("--serve runs one precision (fp32 or bf16) on synthetic inputs: no --inputs or --check")

    torch.set_num_threads(args.threads)
    c = Config(args.model)
    t0 = time.perf_counter()
    sd = load_file(os.path.join(args.model, "model.safetensors"))
    model = (Vision(sd, c).eval(), Llm(sd, c).eval(), Head(sd, c).eval())
    del sd
    load_s = time.perf_counter() - t0
    if args.flow_steps is None:
        args.flow_steps = 8
        meta = os.path.join(os.path.dirname(os.path.abspath(args.inputs or "")), "meta.json")
        if args.inputs and os.path.exists(meta):
            import json

            with open(meta) as f:
                args.flow_steps = json.load(f)["sampler"]["num_inference_steps"]
    if args.serve:
        print(f"pytorch baseline: torch {torch.__version__}, serving {args.precision} replans, "
              f"{torch.get_num_threads()} threads, stages {','.join(stages)}, load {load_s:.1f} s", flush=True)
        return serve(model, c, args, stages)
    results = {}
    for bi, batch in enumerate(batches):
        if args.inputs:
            inp = load_file(args.inputs)
            inp["past_mask"] = inp["past_mask"].bool()
            inp = {k: (v.float() if v.is_floating_point() else v) for k, v in inp.items()}
        else:
            inp = synthetic_inputs(c, batch, args.instruction_tokens)
        b, seq = inp["input_ids"].shape[0], inp["input_ids"].shape[1] + 1
        if bi == 0:
            print(f"pytorch baseline: torch {torch.__version__}, {c.images} images of {c.img}², "
                  f"prompt {seq} tokens, {args.flow_steps} flow steps, {torch.get_num_threads()} threads, "
                  f"stages {','.join(stages)}, load {load_s:.1f} s")
        print(f"batch {b}")
        print(f"{'precision':<10} {'vision ms':>10} {'llm ms':>10} {'flow ms':>10} {'total ms':>10}")
        for name in (["fp32", "bf16"] if args.precision == "both" else [args.precision]):
            out, t = run(model, inp, args.flow_steps, args.repeats, name == "bf16", stages)
            results[name] = out
            cell = lambda k: f"{t[k]*1e3:>10.1f}" if k in t else f"{'-':>10}"
            print(f"{name:<10} {cell('vision')} {cell('llm')} {cell('flow')} {cell('total')}")
            if args.json:
                record = dict(t, mode=name, batch=b, seq=seq, peak_rss_bytes=peak_rss_gib() * (1 << 30))
                print("BENCH_JSON " + json_dumps(record), flush=True)
        print(f"peak resident memory: {peak_rss_gib():.2f} GiB", flush=True)

    if args.check:
        golden = load_file(args.check)
        ok = True
        for name, key, tol in (("fp32", "actions_final", 1e-4), ("bf16", "actions_bf16_autocast", None)):
            if results.get(name) is None or key not in golden:
                continue
            d = (results[name] - golden[key].float()).abs().max().item()
            if tol is None:
                print(f"check: max|{name} - {key}| = {d:.3e} (informational)")
            else:
                ok &= d <= tol
                print(f"check: max|{name} - {key}| = {d:.3e} ({'ok' if d <= tol else 'FAIL'}, limit {tol:g})")
        return 0 if ok else 1
    return 0


def serve(model, c, args, stages):
    """One timed replan per stdin line (a batch size), each answered by one BENCH_JSON line.

    BENCH_READY first says the load is over, so that the caller's own timings never overlap it.
    Only the latest batch size's inputs are kept: at batch 16 the images alone are 77 MB."""
    print("BENCH_READY", flush=True)
    inp, inp_batch = None, None
    for line in sys.stdin:
        word = line.strip()
        if not word:
            continue
        if not word.isdigit() or int(word) < 1:
            print(f"--serve reads batch sizes of at least 1, one per line; got {word!r}", file=sys.stderr)
            return 2
        batch = int(word)
        if batch != inp_batch:
            inp, inp_batch = synthetic_inputs(c, batch, args.instruction_tokens), batch
        _, t = run(model, inp, args.flow_steps, 1, args.precision == "bf16", stages)
        seq = inp["input_ids"].shape[1] + 1
        record = dict(t, mode=args.precision, batch=batch, seq=seq, peak_rss_bytes=peak_rss_gib() * (1 << 30))
        print("BENCH_JSON " + json_dumps(record), flush=True)
    return 0


def json_dumps(record):
    import json

    return json.dumps(record)


if __name__ == "__main__":
    sys.exit(main())
