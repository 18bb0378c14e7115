"""Update throughput: samples/s of one full FastTD3 gradient step, against SB3's TD3 and the matmul roofline.

A gradient step is a critic step, the actor step every ``policy_delay`` critic steps (counted
as its share), and the Polyak update of the critic targets. For each configuration and mode
(fp32 and bf16 eager, each with and without the fused Linear+ReLU kernels of the CPU, fp32
compiled, bf16 compiled) the table gives samples/s (batch size times gradient steps per second),
the achieved matmul FLOP/s as a share of this machine's measured fp32 or bf16 matmul throughput
(the roofline), the ratio to fp32 eager, and the first-call (compilation) time. The modes of a
configuration and the roofline are measured in interleaved rounds (best window each), so the
ratios between them hold on a shared machine whose speed drifts. SB3's ``TD3.train`` at its
defaults is measured in the same run. The ``simbav2-*`` configurations use SimbaV2 networks (their
weight projection onto the sphere included in the step; the fused kernels do not apply to them).

    python benchmarks/update_throughput.py --threads 1
    python benchmarks/update_throughput.py --configs cpu-halfcheetah simbav2-cpu-halfcheetah --modes "fp32 eager" "bf16 eager"
    python benchmarks/update_throughput.py --device cuda --configs paper-4096 paper-32768
"""

import argparse
import sys
import time
from dataclasses import dataclass
from functools import partial
from itertools import pairwise
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.logger import configure

sys.path.insert(0, str(Path(__file__).parent))
from common import machine_info

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common import simba
from sb3_fasttd3.common.buffers import DeviceReplayBuffer


@dataclass
class Config:
    name: str
    obs_dim: int
    action_dim: int
    actor: list[int]
    critic: list[int]
    batch_size: int
    num_atoms: int = 101
    #: "mlp", or "simbav2" (``actor`` / ``critic`` then give one width per block)
    network: str = "mlp"


#: The SimbaV2 sizes of hyperparams/fasttd3_simbav2.yml (one width per block)
SIMBA_CPU = dict(actor=[128], critic=[128, 128], network="simbav2")
CONFIGS = {
    # The paper's architecture with Humanoid-v5 sizes
    "paper-4096": Config("paper-4096", 348, 17, [512, 256, 128], [1024, 512, 256], 4096),
    "paper-32768": Config("paper-32768", 348, 17, [512, 256, 128], [1024, 512, 256], 32768),
    # The CPU configurations of hyperparams/fasttd3.yml for HalfCheetah-v5 and Humanoid-v5
    "cpu-halfcheetah": Config("cpu-halfcheetah", 17, 6, [256, 256], [256, 256], 1024),
    "cpu-humanoid": Config("cpu-humanoid", 348, 17, [256, 256], [512, 512, 256], 2048),
    # SimbaV2: the FastTD3 reference's recipe (Humanoid-v5 sizes), and hyperparams/fasttd3_simbav2.yml's CPU sizes
    "simbav2-recipe": Config("simbav2-recipe", 348, 17, [256], [512, 512], 8192, network="simbav2"),
    "simbav2-cpu-halfcheetah": Config("simbav2-cpu-halfcheetah", 17, 6, batch_size=1024, **SIMBA_CPU),
    "simbav2-cpu-humanoid": Config("simbav2-cpu-humanoid", 348, 17, batch_size=2048, **SIMBA_CPU),
}
# mode: (amp, compile, fuse_linear_relu): the policy's switch of the fused Linear+ReLU CPU kernels
# (None, the default: fused under bf16 autocast only; the other two are the ablations of that choice)
MODES = {
    "fp32 eager": (False, False, None),
    "fp32 eager, fused": (False, False, True),
    "bf16 eager, unfused": (True, False, False),
    "bf16 eager": (True, False, None),
    "fp32 compile": (False, True, None),
    "bf16 compile": (True, True, None),
}


class ShapeEnv(gym.Env):
    """An env with the given sizes, only used to build models."""

    def __init__(self, obs_dim: int, action_dim: int):
        self.observation_space = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (action_dim,), np.float32)

    def reset(self, *, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def layer_shapes(network: str, in_dim: int, hidden: list[int], out_dim: int) -> list[tuple[int, int]]:
    """
    The ``(in, out)`` sizes of a network's linear layers, input layer first: an MLP's, or a SimbaV2
    network's (an embedding of the input and its shift feature, an expand and a contract layer per block,
    the head's two layers).
    """
    if network == "mlp":
        return list(pairwise([in_dim, *hidden, out_dim]))
    width, expanded = hidden[0], hidden[0] * simba.EXPANSION
    return [(in_dim + 1, width), *[(width, expanded), (expanded, width)] * len(hidden), (width, width), (width, out_dim)]


def matmul_flops(shapes: list[tuple[int, int]]) -> int:
    """Multiply-add FLOPs (2 per MAC) of one forward pass through linear layers of these shapes."""
    return sum(2 * a * b for a, b in shapes)


def gradient_step_flops(config: Config, policy_delay: int = 2, n_critics: int = 2, td3: bool = False) -> float:
    """
    Matmul FLOPs per sample of one gradient step. A backward pass costs one matmul per layer for
    the weight gradient and one for the input gradient, except where the network's input needs
    no gradient (the first layer's input gradient is skipped) or needs it for some columns only.

    FastTD3: critic step = target actor forward (A) + target critics forward (C) + critics
    forward, weight and input gradients (3C - C1); actor step = actor forward (A) + critics
    forward (C) + critics input gradients, for the action columns only in the first layer
    (C - C1 + C1a: the critics' weights need no gradient there) + actor weight and input gradients
    (2A - A1), counted once per ``policy_delay`` critic steps. SB3's TD3 (``td3=True``): the
    actor loss uses the first critic only, computes its weight gradients too, and its first
    layer's input gradient for every column.
    """
    actor = layer_shapes(config.network, config.obs_dim, config.actor, config.action_dim)
    critic = layer_shapes(config.network, config.obs_dim + config.action_dim, config.critic, config.num_atoms)
    a, c = matmul_flops(actor), n_critics * matmul_flops(critic)
    a1, c1 = matmul_flops(actor[:1]), n_critics * matmul_flops(critic[:1])
    c1_actions = n_critics * 2 * config.action_dim * critic[0][1]
    critic_step = a + c + 3 * c - c1
    actor_step = 3 * a - a1 + (1.5 * c if td3 else 2 * c - c1 + c1_actions)
    return critic_step + actor_step / policy_delay


def matmul_roofline(device: th.device, dtype: th.dtype, repeats: int = 2) -> float:
    """Measured FLOP/s of a large matmul, the best of ``repeats`` windows (the peak the update's matmuls can reach)."""
    a = th.randn(4096, 1024, device=device, dtype=dtype)
    b = th.randn(1024, 1024, device=device, dtype=dtype)
    best = 0.0
    for _ in range(repeats):
        for _ in range(3):
            a @ b
        synchronize(device)
        start = time.perf_counter()
        for _ in range(10):
            a @ b
        synchronize(device)
        best = max(best, 2 * 4096 * 1024 * 1024 * 10 / (time.perf_counter() - start))
    return best


def synchronize(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize()


def filled_model(config: Config, device: th.device, amp: bool, compile: bool, fuse_linear_relu: bool | None = None) -> FastTD3:
    model = FastTD3(
        "SimbaV2Policy" if config.network == "simbav2" else "MlpPolicy",
        ShapeEnv(config.obs_dim, config.action_dim),
        batch_size=config.batch_size,
        buffer_size=20_000,
        num_atoms=config.num_atoms,
        amp=amp,
        compile=compile,
        device=device,
        seed=0,
        policy_kwargs=dict(net_arch=dict(pi=config.actor, qf=config.critic), fuse_linear_relu=fuse_linear_relu),
    )
    model.set_logger(configure(folder=None, format_strings=[]))
    buffer = DeviceReplayBuffer(20_000, model.observation_space, model.action_space, device, n_envs=1)
    generator = th.Generator(device=device).manual_seed(0)
    for _ in range(2000):
        ended = th.rand(1, device=device, generator=generator) < 0.01
        buffer.store(
            th.randn(1, config.obs_dim, device=device, generator=generator),
            th.randn(1, config.obs_dim, device=device, generator=generator),
            th.rand(1, config.action_dim, device=device, generator=generator) * 2 - 1,
            th.randn(1, device=device, generator=generator),
            ended,
            th.zeros_like(ended),
        )
    model.replay_buffer = buffer
    model.policy.update_normalizer(buffer.observations["observation"][0, :2000])
    return model


def time_steps(train_step, device: th.device, min_seconds: float, min_steps: int, windows: int = 3) -> float:
    """
    Seconds per gradient step: the best of ``windows`` timing windows (each at least ``min_steps``
    steps and ``min_seconds / windows`` seconds), which discounts interference on a shared machine.
    """
    best = float("inf")
    for _ in range(windows):
        synchronize(device)
        steps, start = 0, time.perf_counter()
        while steps < min_steps or time.perf_counter() - start < min_seconds / windows:
            train_step()
            steps += 2
        synchronize(device)
        best = min(best, (time.perf_counter() - start) / steps)
    return best


def fasttd3_samples_per_second(
    config: Config, device: th.device, modes: list[str], min_seconds: float, rounds: int = 3
) -> tuple[dict[str, tuple[float, float]], dict[bool, float]]:
    """
    :return: For each mode, samples/s and the first call's seconds (compilation included); and the
        fp32 (``False``) and bf16 (``True``) matmul rooflines. The modes and the rooflines are
        measured in ``rounds`` interleaved rounds, each one's best window counting: a slow spell of
        the shared machine then hits every mode and the roofline instead of the one it happens to overlap.
    """
    models, first_calls = {}, {}
    seconds = dict.fromkeys(modes, float("inf"))
    for mode in modes:
        amp, compile, fuse_linear_relu = MODES[mode]
        model = filled_model(config, device, amp, compile, fuse_linear_relu)
        start = time.perf_counter()
        model.train(gradient_steps=2, batch_size=config.batch_size)  # compiles, if compiling
        synchronize(device)
        first_calls[mode] = time.perf_counter() - start
        model.train(gradient_steps=2, batch_size=config.batch_size)
        if compile and not model._critic_loss_fn.is_compiled:
            print(f"  ({config.name}: compilation failed, measured eagerly)")
        models[mode] = model
    peaks = dict.fromkeys((False, True), 0.0)
    for _ in range(rounds):
        for amp, dtype in ((False, th.float32), (True, th.bfloat16)):
            peaks[amp] = max(peaks[amp], matmul_roofline(device, dtype))
        for mode, model in models.items():
            step = partial(model.train, gradient_steps=2, batch_size=config.batch_size)
            seconds[mode] = min(seconds[mode], time_steps(step, device, min_seconds / rounds, 4, windows=1))
    return {mode: (config.batch_size / seconds[mode], first_calls[mode]) for mode in modes}, peaks


def td3_samples_per_second(device: th.device, obs_dim: int, action_dim: int, min_seconds: float) -> tuple[float, int]:
    """SB3 TD3 at its defaults (batch 256, net_arch [400, 300]) on a filled buffer."""
    model = TD3("MlpPolicy", ShapeEnv(obs_dim, action_dim), buffer_size=20_000, device=device, seed=0)
    model.set_logger(configure(folder=None, format_strings=[]))
    buffer = model.replay_buffer
    rng = np.random.default_rng(0)
    buffer.observations[:] = rng.normal(size=buffer.observations.shape)
    buffer.next_observations[:] = rng.normal(size=buffer.next_observations.shape)
    buffer.actions[:] = rng.uniform(-1, 1, size=buffer.actions.shape)
    buffer.rewards[:] = rng.normal(size=buffer.rewards.shape)
    buffer.full = True
    model.train(gradient_steps=10, batch_size=model.batch_size)
    seconds = time_steps(lambda: model.train(gradient_steps=2, batch_size=model.batch_size), device, min_seconds, 20)
    return model.batch_size / seconds, model.batch_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--configs", nargs="*", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--modes", nargs="*", default=list(MODES), choices=list(MODES))
    parser.add_argument(
        "--min-seconds", type=float, default=9.0, help="timing seconds per cell, split over the interleaved rounds"
    )
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    device = th.device(args.device)

    info = machine_info()
    print(f"Machine: {info['cpu']}, {info['cores']} cores, {info['cuda'] or 'no GPU'}; torch {info['torch']}")
    print(f"Device: {device}; torch threads: {th.get_num_threads()}")
    print(
        "Matmul roofline: a 4096x1024 @ 1024x1024 matmul, measured in each timing round (the best counts, per configuration)"
    )
    print()
    print("| config | batch | mode | samples/s | vs fp32 eager | GFLOP/s | roofline | first call (s) |")
    print("|---|---|---|---|---|---|---|---|")
    rooflines = []
    for name in args.configs:
        config = CONFIGS[name]
        flops = gradient_step_flops(config)
        measured, peaks = fasttd3_samples_per_second(config, device, args.modes, args.min_seconds)
        rooflines.append(f"{name}: fp32 {peaks[False] / 1e9:.0f}, bf16 {peaks[True] / 1e9:.0f}")
        baseline = measured["fp32 eager"][0] if "fp32 eager" in measured else None
        for mode, (samples, first_call) in measured.items():
            amp = MODES[mode][0]
            ratio = f"{samples / baseline:.2f}x" if baseline else "-"
            achieved = samples * flops
            print(
                f"| {name} | {config.batch_size} | {mode} | {samples:,.0f} | {ratio} | {achieved / 1e9:.0f} | "
                f"{100 * achieved / peaks[amp]:.0f}% of {'bf16' if amp else 'fp32'} | {first_call:.1f} |",
                flush=True,
            )
        td3_samples, td3_batch = td3_samples_per_second(device, config.obs_dim, config.action_dim, args.min_seconds)
        td3_config = Config("td3", config.obs_dim, config.action_dim, [400, 300], [400, 300], td3_batch, num_atoms=1)
        td3_flops = gradient_step_flops(td3_config, td3=True)
        print(
            f"| SB3 TD3 defaults, {config.obs_dim}-d obs | {td3_batch} | fp32 eager | {td3_samples:,.0f} | - | "
            f"{td3_samples * td3_flops / 1e9:.0f} | {100 * td3_samples * td3_flops / peaks[False]:.0f}% of fp32 | - |",
            flush=True,
        )
    print()
    print("Matmul roofline (GFLOP/s): " + "; ".join(rooflines))


if __name__ == "__main__":
    main()
