"""The policy network in PyTorch beside our engine, on the same cores, in one run.

The network is matchingd's correspondence-aware graph network (`daemon/policy`, README "The
network") written the way a PyTorch user would write it: `nn.Linear`, `nn.LayerNorm`, tanh-GELU,
attention over each query's key list by gather, masking and softmax, the PointNet encoder
max-pooled with `index_reduce`. Its parameters are loaded from our safetensors checkpoint
(`models/default/policy.safetensors`), its inputs from the batches our engine built
(`policy-export` writes both), so both sides compute the same function on the same numbers:

1. agreement: the chunk's and the training batch's outputs against our engine's (goal: max
   absolute difference <= 1e-4), and the training batch's parameter gradients;
2. the warm chunk's network passes (current segment once, action segment once per DDIM step,
   demo segment cached) and the training step (forward, backward with the encoder frozen,
   global-norm clipping at 1, AdamW at lr 1e-5, weight decay 1e-2 on matrices), timed after
   our engine's timings of the same work, with as many threads as our engine used.

Usage (from the repository root; torch is a benchmark dependency only, see bench/README.md):

    python bench/pytorch/compare.py [--quick] [--out DIR] [--engine PATH-TO-policy-export]

Writes DIR/compare.json (both sides' figures and the ratios) and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from safetensors import safe_open
from torch import nn

ROOT = pathlib.Path(__file__).resolve().parents[2]
SEGMENTS = ("demo", "current", "action")
OUTPUT_WIDTH = 7
LN_EPS = 1e-5


class Attention(nn.Module):
    """Pre-norm attention over each query's key list, an additive edge bias per head."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.norm = nn.LayerNorm(width, eps=LN_EPS)
        self.q, self.k, self.v, self.o = (nn.Linear(width, width) for _ in range(4))

    def keys_values(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        n = self.norm(x)
        return n, self.k(n), self.v(n)

    def forward(self, x, normed, k_all, v_all, edges: "EdgeList", bias):
        rows, width = x.shape
        h = self.heads
        dh = width // h
        q = self.q(normed).view(rows, 1, h, dh)
        k = k_all[edges.index].view(rows, -1, h, dh)
        v = v_all[edges.index].view(rows, -1, h, dh)
        scores = (q * k).sum(-1) * dh**-0.5 + bias
        scores = scores.masked_fill(~edges.valid, -1e9)
        probs = torch.softmax(scores, dim=1) * edges.valid  # a query with no key mixes nothing
        mixed = (probs.unsqueeze(-1) * v).sum(1).reshape(rows, width)
        return x + self.o(mixed)


class Block(nn.Module):
    """Spatial attention, identity attention, MLP (GELU), each residual."""

    def __init__(self, width: int, heads: int, hidden: int):
        super().__init__()
        self.spatial = Attention(width, heads)
        self.identity = Attention(width, heads)
        self.mlp_norm = nn.LayerNorm(width, eps=LN_EPS)
        self.up = nn.Linear(width, hidden)
        self.down = nn.Linear(hidden, width)

    def mlp(self, x):
        return x + self.down(F.gelu(self.up(self.mlp_norm(x)), approximate="tanh"))


class Network(nn.Module):
    """Our network's modules, named as our checkpoint names its tensors."""

    def __init__(self, c: dict, point_features: int, token_features: int, edge_features: int):
        super().__init__()
        w, e = c["width"], c["encoder"]
        self.blocks_n, self.heads = c["blocks"], c["heads"]
        self.encoder_in = nn.Linear(point_features, e["hidden"])
        self.encoder_out = nn.Linear(e["hidden"], e["width"])
        self.embed_features = nn.Linear(token_features, w)
        self.embed_geometry = nn.Linear(e["width"], w, bias=False)
        bias_cols = c["blocks"] * c["heads"]
        self.spatial_bias = nn.Linear(edge_features, bias_cols, bias=False)
        self.identity_bias = nn.Linear(edge_features, bias_cols, bias=False)
        self.blocks = nn.ModuleList(
            Block(w, c["heads"], c["mlp_hidden"]) for _ in range(c["blocks"])
        )
        self.head_norm = nn.LayerNorm(w, eps=LN_EPS)
        self.head = nn.Linear(w, OUTPUT_WIDTH)
        for module in (self.encoder_in, self.encoder_out):
            module.requires_grad_(False)  # pre-trained and frozen, as in our trainer

    def encode_groups(self, seg: "SegmentInput") -> torch.Tensor:
        with torch.no_grad():
            points = self.encoder_out(
                F.gelu(self.encoder_in(seg.point_features), approximate="tanh")
            )
            pooled = points.new_zeros(seg.rows, points.shape[1])
            return pooled.index_reduce_(0, seg.group_of_point, points, "amax", include_self=False)

    def segment(self, seg: "SegmentInput", cache: list[dict], is_action: bool):
        """Runs one segment, appending its keys and values to `cache` (per block: the keys and
        values of every earlier segment); returns the action outputs or None."""
        rows = seg.rows
        bias_shape = (rows, -1, self.blocks_n, self.heads)
        spatial_bias = self.spatial_bias(seg.spatial.features).view(bias_shape)
        identity_bias = self.identity_bias(seg.identity.features).view(bias_shape)
        x = self.embed_features(seg.features) + self.embed_geometry(self.encode_groups(seg))
        for l, block in enumerate(self.blocks):
            last = l + 1 == self.blocks_n
            kv = cache[l]
            for kind, attention, edges, bias in (
                ("spatial", block.spatial, seg.spatial, spatial_bias),
                ("identity", block.identity, seg.identity, identity_bias),
            ):
                normed, k, v = attention.keys_values(x)
                kv[kind + "_k"].append(k)
                kv[kind + "_v"].append(v)
                if kind == "identity" and last and not is_action:
                    return None  # a context segment's last block only leaves its keys
                k_all = torch.cat(kv[kind + "_k"]) if len(kv[kind + "_k"]) > 1 else k
                v_all = torch.cat(kv[kind + "_v"]) if len(kv[kind + "_v"]) > 1 else v
                x = attention(x, normed, k_all, v_all, edges, bias[:, :, l, :])
            x = block.mlp(x)
        return self.head(self.head_norm(x))

    def new_cache(self) -> list[dict]:
        return [
            {key: [] for key in ("spatial_k", "spatial_v", "identity_k", "identity_v")}
            for _ in range(self.blocks_n)
        ]

    def forward(self, batch: dict[str, "SegmentInput"]) -> torch.Tensor:
        cache = self.new_cache()
        self.segment(batch["demo"], cache, False)
        self.segment(batch["current"], cache, False)
        return self.segment(batch["action"], cache, True)

    def checkpoint_names(self) -> dict[str, str]:
        """Each module's name, and the prefix of its tensors in our checkpoint."""
        names = {
            "encoder_in": "encoder.in",
            "encoder_out": "encoder.out",
            "embed_features": "embed.features",
            "embed_geometry": "embed.geometry",
            "spatial_bias": "edges.spatial",
            "identity_bias": "edges.identity",
            "head_norm": "head.norm",
            "head": "head.out",
        }
        for l in range(self.blocks_n):
            for kind in ("spatial", "identity"):
                for part in ("norm", "q", "k", "v", "o"):
                    names[f"blocks.{l}.{kind}.{part}"] = f"blocks.{l}.{kind}.{part}"
            for ours, module in (("norm", "mlp_norm"), ("up", "up"), ("down", "down")):
                names[f"blocks.{l}.{module}"] = f"blocks.{l}.mlp.{ours}"
        return names

    def checkpoint_parameters(self) -> dict[str, tuple[nn.Parameter, bool]]:
        """Every parameter by its name in our checkpoint, and whether ours is its transpose
        (our linear weights are `[fan_in, fan_out]`, `nn.Linear`'s `[out, in]`)."""
        out = {}
        for module_name, ours in self.checkpoint_names().items():
            module = self.get_submodule(module_name)
            if isinstance(module, nn.LayerNorm):
                out[f"{ours}.gamma"] = (module.weight, False)
                out[f"{ours}.beta"] = (module.bias, False)
            else:
                out[f"{ours}.weight"] = (module.weight, True)
                if module.bias is not None:
                    out[f"{ours}.bias"] = (module.bias, False)
        return out

    def load_checkpoint(self, tensors: dict[str, torch.Tensor]) -> None:
        """Our checkpoint's tensors into the modules; every tensor must find its place."""
        params = self.checkpoint_parameters()
        if set(params) != set(tensors):
            raise ValueError(
                "checkpoint and PyTorch network differ: only in the checkpoint "
                f"{sorted(set(tensors) - set(params))}, only here {sorted(set(params) - set(tensors))}"
            )
        with torch.no_grad():
            for name, (param, transposed) in params.items():
                value = tensors[name]
                param.copy_(value.t() if transposed else value)


@dataclass
class EdgeList:
    index: torch.Tensor  # [rows, slots] global key rows, no key -> 0
    valid: torch.Tensor  # [rows, slots, 1]
    features: torch.Tensor  # [rows * slots, edge features]


@dataclass
class SegmentInput:
    rows: int
    features: torch.Tensor
    point_features: torch.Tensor
    group_of_point: torch.Tensor
    spatial: EdgeList
    identity: EdgeList


def read_batches(path: pathlib.Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """Every batch in our export (`bench/src/export.rs`), as PyTorch inputs, and its other tensors."""
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    batches = {}
    for name in ("chunk", "train"):
        batch = {}
        for seg in SEGMENTS:
            p = f"{name}.{seg}"
            offsets = tensors[f"{p}.group_offsets"]
            rows = offsets.numel() - 1

            def edges(kind: str) -> EdgeList:
                keys = tensors[f"{p}.{kind}_keys"]
                return EdgeList(
                    index=keys.clamp(min=0),
                    valid=(keys >= 0).unsqueeze(-1),
                    features=tensors[f"{p}.{kind}_features"],
                )

            batch[seg] = SegmentInput(
                rows=rows,
                features=tensors[f"{p}.features"],
                point_features=tensors[f"{p}.point_features"],
                group_of_point=torch.repeat_interleave(torch.arange(rows), offsets.diff()),
                spatial=edges("spatial"),
                identity=edges("identity"),
            )
            expected = sum(batch[s].rows for s in SEGMENTS[: SEGMENTS.index(seg)])
            if int(meta[f"{p}.row_offset"]) != expected:
                raise ValueError(f"{p}: segments are not laid out in order")
        batches[name] = batch
    return batches | {"meta": meta}, tensors


def percentiles(times_s: list[float]) -> dict:
    times = sorted(times_s)
    at = lambda q: times[round((len(times) - 1) * q)] * 1e3  # noqa: E731
    return {"runs": len(times), "p50_ms": at(0.5), "p99_ms": at(0.99)}


def timed(warmup: int, runs: int, run) -> list[float]:
    for _ in range(warmup):
        run()
    out = []
    for _ in range(runs):
        t = time.perf_counter()
        run()
        out.append(time.perf_counter() - t)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer chunks and steps")
    parser.add_argument("--out", type=pathlib.Path, default=ROOT / "target/bench-pytorch")
    parser.add_argument(
        "--engine",
        type=pathlib.Path,
        help="a built policy-export binary (default: cargo run --release of the working tree)",
    )
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    # Our engine first: the batches, its outputs and gradients, its timings.
    engine_args = ["--out", str(args.out)] + (["--quick"] if args.quick else [])
    command = (
        [str(args.engine)]
        if args.engine
        else ["cargo", "run", "--release", "-q", "-p", "matching-bench", "--bin", "policy-export", "--"]
    )
    ours = json.loads(subprocess.run(command + engine_args, check=True, cwd=ROOT,
                                     stdout=subprocess.PIPE, text=True).stdout)
    threads = ours["threads"]
    torch.set_num_threads(threads)
    torch.set_num_interop_threads(1)

    batches, tensors = read_batches(args.out / "batches.safetensors")
    with safe_open(str(args.out / "policy.safetensors"), framework="pt") as f:
        checkpoint = {k: f.get_tensor(k) for k in f.keys()}
        config = json.loads(f.metadata()["network"])
    chunk, train = batches["chunk"], batches["train"]
    net = Network(
        config,
        point_features=chunk["demo"].point_features.shape[1],
        token_features=chunk["demo"].features.shape[1],
        edge_features=chunk["demo"].spatial.features.shape[1],
    )
    net.load_checkpoint(checkpoint)

    # 1. Agreement.
    with torch.no_grad():
        chunk_diff = (net(chunk) - tensors["chunk.output"]).abs().max().item()
    output = net(train)
    train_diff = (output.detach() - tensors["train.output"]).abs().max().item()
    output.backward(torch.full_like(output, float(batches["meta"]["train.output_gradient"])))
    # Each parameter's gradient against ours, relative to its own size; a gradient that is
    # zero by construction (the key biases: a query's scores all move by the same q·b, which
    # the softmax ignores; both sides leave ~1e-8 of rounding there) relative to 1e-4 of the
    # largest gradient of the network instead.
    grads = {
        name: (param.grad.t() if transposed else param.grad, tensors[f"train.grad.{name}"])
        for name, (param, transposed) in net.checkpoint_parameters().items()
        if param.requires_grad
    }
    largest = max(theirs.abs().max().item() for _, theirs in grads.values())
    grad_rel = max(
        (mine - theirs).abs().max().item() / max(theirs.abs().max().item(), 1e-4 * largest)
        for mine, theirs in grads.values()
    )
    net.zero_grad(set_to_none=True)

    # 2. The same timings.
    steps = int(batches["meta"]["chunk.ddim_steps"])
    chunks, train_steps = (50, 5) if args.quick else (500, 30)
    with torch.inference_mode():
        demo_cache = net.new_cache()
        net.segment(chunk["demo"], demo_cache, False)

        def chunk_passes():
            cache = [{k: list(v) for k, v in block.items()} for block in demo_cache]
            net.segment(chunk["current"], cache, False)
            # The demo and current keys joined once per chunk, reused by every step.
            cache = [{k: [torch.cat(v)] for k, v in block.items()} for block in cache]
            for _ in range(steps):
                step_cache = [{k: list(v) for k, v in block.items()} for block in cache]
                net.segment(chunk["action"], step_cache, True)

        torch_chunk = percentiles(timed(10, chunks, chunk_passes))

    trainable = [p for p in net.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(
        [
            {"params": [p for p in trainable if p.dim() > 1], "weight_decay": 1e-2},
            {"params": [p for p in trainable if p.dim() <= 1], "weight_decay": 0.0},
        ],
        lr=1e-5, betas=(0.9, 0.999), eps=1e-8,
    )
    gradient = torch.full((train["action"].rows, OUTPUT_WIDTH), 1e-3)

    def training_step():
        optimizer.zero_grad(set_to_none=False)
        net(train).backward(gradient)
        torch.nn.utils.clip_grad_norm_(trainable, 1.0)
        optimizer.step()

    torch_step = percentiles(timed(2, train_steps, training_step))
    samples = int(batches["meta"]["train.samples"])
    torch_samples_per_s = samples / (torch_step["p50_ms"] / 1e3)

    report = {
        "threads": threads,
        "torch": torch.__version__,
        "agreement": {
            "chunk_output_max_abs_diff": chunk_diff,
            "train_output_max_abs_diff": train_diff,
            "train_gradient_max_rel_diff": grad_rel,
            "train_gradient_largest": largest,
        },
        "ours": ours,
        "pytorch": {
            "chunk_passes": torch_chunk,
            "training_step": torch_step,
            "training_samples_per_s_at_p50": torch_samples_per_s,
        },
        "pytorch_over_ours": {
            "chunk_passes_p50": torch_chunk["p50_ms"] / ours["chunk_passes"]["p50_ms"],
            "chunk_passes_p99": torch_chunk["p99_ms"] / ours["chunk_passes"]["p99_ms"],
            "training_step_p50": torch_step["p50_ms"] / ours["training_step"]["p50_ms"],
        },
    }
    (args.out / "compare.json").write_text(json.dumps(report, indent=2))
    r = report["pytorch_over_ours"]
    print(f"| | matching-policy | PyTorch {torch.__version__} (eager) | PyTorch / ours |")
    print("|---|---|---|---|")
    print(f"| warm chunk's passes p50 / p99 (ms) | {ours['chunk_passes']['p50_ms']:.2f} / "
          f"{ours['chunk_passes']['p99_ms']:.2f} | {torch_chunk['p50_ms']:.2f} / "
          f"{torch_chunk['p99_ms']:.2f} | {r['chunk_passes_p50']:.2f} / {r['chunk_passes_p99']:.2f} |")
    print(f"| training step p50 (ms), batch {samples} | {ours['training_step']['p50_ms']:.1f} | "
          f"{torch_step['p50_ms']:.1f} | {r['training_step_p50']:.2f} |")
    print(f"| training samples/s | {ours['training_samples_per_s_at_p50']:.0f} | "
          f"{torch_samples_per_s:.0f} | |")
    a = report["agreement"]
    print(f"\nagreement: chunk output max |diff| {a['chunk_output_max_abs_diff']:.2e}, training "
          f"output {a['train_output_max_abs_diff']:.2e}, gradients max relative "
          f"{a['train_gradient_max_rel_diff']:.2e}; {threads} threads each")
    ok = max(chunk_diff, train_diff) <= 1e-4
    if not ok:
        print("the outputs disagree by more than 1e-4", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
