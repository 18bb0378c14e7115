"""The C51 projection: the library's scatter form against alternatives, same inputs, same results.

- ``scatter``: ``scatter_add_`` of the lower and upper shares along the atom dimension (the library's form)
- ``index_add``: ``index_add_`` into the flattened ``(batch * atoms)`` view with per-row offsets (the
  reference implementation's form)
- ``dense``: no scatter: the "hat" weights ``max(0, 1 - |b_j - i|)`` as a ``(batch, atoms, atoms)``
  tensor contracted with the probabilities (matmul-friendly, ``atoms`` times more memory)

    python benchmarks/projection.py --threads 1
    python benchmarks/projection.py --device cuda
"""

import argparse
import sys
import time
from pathlib import Path

import torch as th

sys.path.insert(0, str(Path(__file__).parent))
from common import machine_info

from sb3_fasttd3.common.distributional import categorical_projection, make_support


def shifted_positions(rewards, discounts, support):
    num_atoms = support.shape[0]
    v_min, v_max = support[0], support[-1]
    delta_z = (v_max - v_min) / (num_atoms - 1)
    target_z = (rewards.unsqueeze(-1) + discounts.unsqueeze(-1) * support).clamp(v_min, v_max)
    return ((target_z - v_min) / delta_z).clamp(0, num_atoms - 1)


def index_add_projection(probs, rewards, discounts, support):
    num_atoms = support.shape[0]
    position = shifted_positions(rewards, discounts, support)
    lower = position.floor().clamp(0, num_atoms - 2)
    upper_weight = position - lower
    rows = probs.shape[:-1].numel()
    offsets = (th.arange(rows, device=probs.device) * num_atoms).view(*probs.shape[:-1], 1)
    lower_index = (lower.long().expand_as(probs) + offsets).flatten()
    projected = th.zeros_like(probs)
    projected.view(-1).index_add_(0, lower_index, (probs * (1.0 - upper_weight)).flatten())
    projected.view(-1).index_add_(0, lower_index + 1, (probs * upper_weight).flatten())
    return projected


def dense_projection(probs, rewards, discounts, support):
    num_atoms = support.shape[0]
    position = shifted_positions(rewards, discounts, support)  # [batch, source atoms]
    atoms = th.arange(num_atoms, device=probs.device, dtype=probs.dtype)
    hat = (1.0 - (position.unsqueeze(-1) - atoms).abs()).clamp(min=0.0)  # [batch, source, target]
    return th.einsum("...bs,bst->...bt", probs, hat)


METHODS = {"scatter": categorical_projection, "index_add": index_add_projection, "dense": dense_projection}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batches", nargs="*", type=int, default=[4096, 32768])
    parser.add_argument("--atoms", type=int, default=101)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    device = th.device(args.device)
    info = machine_info()
    gpu = info["cuda"] or "no GPU"
    print(f"Machine: {info['cpu']}, {info['cores']} cores, {gpu}; device {device}, {args.threads} threads")
    print()
    print("| batch (x2 twins) | atoms | method | ms per projection | vs scatter | max abs difference |")
    print("|---|---|---|---|---|---|")
    support = make_support(-250.0, 250.0, args.atoms, device=device)
    for batch in args.batches:
        generator = th.Generator(device=device).manual_seed(0)
        probs = th.rand(2, batch, args.atoms, device=device, generator=generator).softmax(-1)
        rewards = th.randn(batch, device=device, generator=generator) * 10
        discounts = 0.99 * (th.rand(batch, device=device, generator=generator) > 0.05)
        reference = categorical_projection(probs, rewards, discounts, support)
        timings = {}
        for name, method in METHODS.items():
            result = method(probs, rewards, discounts, support)
            difference = (result - reference).abs().max().item()
            if device.type == "cuda":
                th.cuda.synchronize()
            best = float("inf")
            for _ in range(5):
                start = time.perf_counter()
                for _ in range(5):
                    method(probs, rewards, discounts, support)
                if device.type == "cuda":
                    th.cuda.synchronize()
                best = min(best, (time.perf_counter() - start) / 5)
            timings[name] = best
            ratio = timings["scatter"] / best
            print(f"| {batch} | {args.atoms} | {name} | {best * 1e3:.2f} | {ratio:.2f}x | {difference:.1e} |", flush=True)


if __name__ == "__main__":
    main()
