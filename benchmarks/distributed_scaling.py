"""Data-parallel scaling of FastTD3's update: measured with 1 and N ranks here, and planned on paper.

    python benchmarks/distributed_scaling.py --ranks 2 --threads 1 --configs cpu-halfcheetah cpu-humanoid
    python benchmarks/distributed_scaling.py --plan-only          # the paper-network plan alone

Measured: each configuration's gradient steps on a filled buffer (``update_throughput.py``'s
synthetic model) in one process, then in ``--ranks`` processes started here with torchrun's
environment variables (gloo on CPU, NCCL on GPUs), all ranks taking the same number of steps. The
table gives the samples/s of all ranks together, its ratio to the single process measured in the
same run, and the time of the gradient all-reduces alone (one bucket per network per step).

Planned: the bytes each gradient step all-reduces for the paper's networks, the update's compute
per rank, and from them the scaling on NVLink, PCIe and Ethernet (``--gpu-tflops`` is an
assumption until ``benchmarks/gpu/run_distributed_scaling.sh`` measures it).
"""

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import torch as th

sys.path.insert(0, str(Path(__file__).parent))
from update_throughput import CONFIGS, filled_model, gradient_step_flops, synchronize

#: Interconnects of the plan: name -> (all-reduce bus bandwidth in GB/s per GPU, latency of one collective in us).
#: Typical NCCL figures: NVLink 4 (H100 SXM) about 360 GB/s bus bandwidth; PCIe 4.0 x16 about 20 GB/s; Ethernet
#: at line rate with RoCE (100 GbE) or TCP (10 GbE); latencies are those of small all-reduces.
INTERCONNECTS = {
    "NVLink 4 (one node)": (360.0, 15.0),
    "PCIe 4.0 x16 (one node)": (20.0, 25.0),
    "100 GbE RoCE (nodes)": (11.0, 40.0),
    "10 GbE TCP (nodes)": (1.1, 80.0),
}


def parameter_counts(config_name: str) -> tuple[int, int]:
    """:return: The numbers of critic (both twins) and actor parameters of a configuration's networks."""
    model = filled_model(CONFIGS[config_name], th.device("cpu"), amp=False, compile=False)
    return sum(p.numel() for p in model.critic.parameters()), sum(p.numel() for p in model.actor.parameters())


def bytes_per_step(critic: int, actor: int, policy_delay: int = 2) -> float:
    """Gradient bytes all-reduced per gradient step: the critics' every step, the actor's every ``policy_delay``."""
    return 4.0 * (critic + actor / policy_delay)


def all_reduce_seconds(ranks: int, gradient_bytes: float, bandwidth_gb_s: float, latency_us: float) -> float:
    """
    A gradient step's all-reduces in the ring model: each rank sends and receives 2 (N - 1) / N of the
    bytes; 1.5 collectives per step (the critics' and, every second step, the actor's), each of 2 (N - 1)
    latency hops. Not overlapped with compute (the buckets are reduced after the backward pass).
    """
    transfer = 2 * (ranks - 1) / ranks * gradient_bytes / (bandwidth_gb_s * 1e9)
    return transfer + 1.5 * 2 * (ranks - 1) * latency_us * 1e-6


def worker(config_name: str, steps: int, windows: int, device: str) -> None:
    """One rank (or the single process): time ``windows`` windows of ``steps`` gradient steps, print one JSON line."""
    config = CONFIGS[config_name]
    model = filled_model(config, th.device(device), amp=False, compile=False)
    model.train(gradient_steps=4, batch_size=config.batch_size)  # warm-up
    best = float("inf")
    for _ in range(windows):
        synchronize(model.device)
        start = time.perf_counter()
        model.train(gradient_steps=steps, batch_size=config.batch_size)
        synchronize(model.device)
        best = min(best, (time.perf_counter() - start) / steps)
    # The all-reduces alone, as a gradient step makes them (critic every step, actor every second)
    communication = 0.0
    data_parallel = model._ranks
    if data_parallel.world_size > 1:
        critic, actor = list(model.critic.parameters()), list(model.actor.parameters())
        for parameter in [*critic, *actor]:
            parameter.grad = th.zeros_like(parameter)
        synchronize(model.device)
        start = time.perf_counter()
        for step in range(steps):
            data_parallel.average_gradients(critic)
            if step % 2 == 0:
                data_parallel.average_gradients(actor)
        synchronize(model.device)
        communication = (time.perf_counter() - start) / steps
    rank = data_parallel.rank if data_parallel is not None else 0
    print("RESULT " + json.dumps(dict(rank=rank, seconds_per_step=best, communication=communication)), flush=True)


def launch(config_name: str, ranks: int, steps: int, windows: int, threads: int, device: str) -> list[dict]:
    """:return: Each rank's result, with ``ranks`` processes (a single process without torch.distributed for 1)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    processes = []
    for rank in range(ranks):
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        if ranks > 1:
            env.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(ranks), MASTER_ADDR="127.0.0.1",
                       MASTER_PORT=str(port))  # fmt: skip
        command = [sys.executable, __file__, "--worker", config_name, "--steps", str(steps), "--windows", str(windows)]
        command += ["--threads", str(threads), "--device", device]
        processes.append(subprocess.Popen(command, env=env, stdout=subprocess.PIPE, text=True))
    results = []
    for process in processes:
        stdout, _ = process.communicate(timeout=1800)
        if process.returncode != 0:
            raise RuntimeError(f"a rank of {config_name} failed (return code {process.returncode})")
        results += [json.loads(line[7:]) for line in stdout.splitlines() if line.startswith("RESULT ")]
    return results


def measured_table(args: argparse.Namespace) -> None:
    print(f"Measured on {args.device}, {args.threads} torch thread(s) per rank; each cell the best of {args.windows} windows")
    print()
    print("| config | batch per rank | ranks | samples/s (all ranks) | vs 1 process | all-reduce ms per step | of the step |")
    print("|---|---|---|---|---|---|---|")
    for name in args.configs:
        batch = CONFIGS[name].batch_size
        (single,) = launch(name, 1, args.steps, args.windows, args.threads, args.device)
        baseline = batch / single["seconds_per_step"]
        print(f"| {name} | {batch} | 1 | {baseline:,.0f} | 1.00x | - | - |", flush=True)
        results = launch(name, args.ranks, args.steps, args.windows, args.threads, args.device)
        # The ranks step together: the slowest rank's time is the step's
        seconds = max(result["seconds_per_step"] for result in results)
        communication = max(result["communication"] for result in results)
        total = args.ranks * batch / seconds
        print(
            f"| {name} | {batch} | {args.ranks} | {total:,.0f} | {total / baseline:.2f}x | {1e3 * communication:.2f} | "
            f"{100 * communication / seconds:.0f}% |",
            flush=True,
        )
    print()


def plan_table(args: argparse.Namespace) -> None:
    config = CONFIGS["paper-32768"]
    critic, actor = parameter_counts("paper-32768")
    gradient_bytes = bytes_per_step(critic, actor)
    flops_per_sample = gradient_step_flops(config)
    print(
        f"Plan: the paper's networks (Humanoid sizes: critic {config.critic} x 2 twins, {config.num_atoms} atoms; actor "
        f"{config.actor}): {critic:,} critic and {actor:,} actor parameters, so {gradient_bytes / 1e6:.1f} MB of fp32 "
        f"gradients all-reduced per gradient step (critics every step, actor every 2nd); {flops_per_sample / 1e6:.1f} "
        f"MFLOP per sample per gradient step; an assumed {args.gpu_tflops:.0f} TFLOP/s achieved per GPU"
    )
    print()
    print("| interconnect | batch per rank | compute ms | all-reduce ms (8 ranks) | efficiency at 2 / 8 / 64 ranks |")
    print("|---|---|---|---|---|")
    for interconnect, (bandwidth, latency_us) in INTERCONNECTS.items():
        for batch in (4096, 32768):
            compute = batch * flops_per_sample / (args.gpu_tflops * 1e12)
            efficiencies = " / ".join(
                f"{100 * compute / (compute + all_reduce_seconds(n, gradient_bytes, bandwidth, latency_us)):.0f}%"
                for n in (2, 8, 64)
            )
            eight_ranks = all_reduce_seconds(8, gradient_bytes, bandwidth, latency_us)
            print(f"| {interconnect} | {batch} | {1e3 * compute:.2f} | {1e3 * eight_ranks:.2f} | {efficiencies} |")
    print()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="*", default=["cpu-halfcheetah", "cpu-humanoid"], choices=list(CONFIGS))
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per rank")
    parser.add_argument("--device", default="cpu", help="cpu, or cuda (each rank its own GPU)")
    parser.add_argument("--steps", type=int, default=40, help="gradient steps per timing window")
    parser.add_argument("--windows", type=int, default=3)
    parser.add_argument("--gpu-tflops", type=float, default=200.0, help="achieved TFLOP/s per GPU assumed by the plan")
    parser.add_argument("--plan-only", action="store_true")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    th.set_num_threads(args.threads)
    if args.worker is not None:
        device = f"cuda:{os.environ.get('LOCAL_RANK', 0)}" if args.device == "cuda" else args.device
        worker(args.worker, args.steps, args.windows, device)
        return
    plan_table(args)
    if not args.plan_only:
        measured_table(args)


if __name__ == "__main__":
    main()
