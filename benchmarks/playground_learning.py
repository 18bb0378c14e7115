"""Learning benchmark of the T1/G1 humanoids on either backend: EnvPool's C++ port or MuJoCo Playground (JAX).

The two backends get the same settings: the package's hyperparameter entry (``--variant cpu``: the CPU entries of
``hyperparams/fasttd3.yml``, ``gpu``: the paper's), observation noise on (both tasks' default), pushes and domain
randomisation off (the FastTD3 authors' Playground setup; EnvPool's port has no domain randomiser). Training stops
after ``--budget-seconds`` of wall-clock, JAX's compilation included. Every ``--log-every`` seconds a CSV row
records the transitions, gradient steps and the mean return and length of the last 100 training episodes
(exploration noise on: on a CPU, deterministic evaluations of Playground's up-to-1000-step episodes would cost
more than the training, and a separate evaluation env would compile for minutes). ``--final-eval`` closes the
run with one deterministic episode per training env (on a GPU: cheap).

Only the package, torch and the backend are imported (no RL Zoo, no sb3-contrib): this script also runs on a bare
GPU machine (``benchmarks/gpu/train_playground_t1.sh``).

    python benchmarks/playground_learning.py --backend envpool --budget-seconds 600 &
    python benchmarks/playground_learning.py --backend playground --budget-seconds 600 &
"""

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch as th
import yaml
from stable_baselines3.common.callbacks import BaseCallback

sys.path.insert(0, str(Path(__file__).parent))
from common import write_csv

import sb3_fasttd3
from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common.evaluation import evaluate_batched
from sb3_fasttd3.envs import make_envpool_env, make_playground_env
from sb3_fasttd3.zoo import tuned_hyperparameters

COLUMNS = ["wall_clock_s", "transitions", "gradient_steps", "episodes", "train_return_mean", "train_length_mean"]


class BudgetLog(BaseCallback):
    """A CSV row every ``every`` seconds of training; stops after ``budget`` seconds."""

    def __init__(self, budget: float, every: float, csv_path: Path):
        super().__init__()
        self.budget, self.every, self.csv_path = budget, every, csv_path
        self.rows: list[dict] = []
        self.start = 0.0

    def _on_training_start(self) -> None:
        self.start = time.perf_counter()
        self.next_row = self.every

    def log_row(self) -> None:
        episodes = list(self.model.ep_info_buffer)
        row = {
            "wall_clock_s": round(time.perf_counter() - self.start, 1),
            "transitions": self.model.num_timesteps,
            "gradient_steps": self.model._n_updates,
            "episodes": self.model._episode_num,
            "train_return_mean": round(float(np.mean([e["r"] for e in episodes])), 3) if episodes else "",
            "train_length_mean": round(float(np.mean([e["l"] for e in episodes])), 1) if episodes else "",
        }
        self.rows.append(row)
        print(json.dumps(row), flush=True)
        write_csv(self.csv_path, COLUMNS, self.rows)

    def _on_step(self) -> bool:
        elapsed = time.perf_counter() - self.start
        if elapsed >= self.next_row:
            self.log_row()
            self.next_row += self.every
        return elapsed < self.budget

    def _on_training_end(self) -> None:
        self.log_row()


def make_env(backend: str, task: str, n_envs: int, seed: int, threads: int, device: str):
    if backend == "envpool":
        # The Playground defaults FastTD3's reference uses: pushes off (EnvPool's port enables them by default)
        return make_envpool_env(f"{task}-v1", n_envs, seed, device=device, num_threads=threads, push_enable=False)
    return make_playground_env(task, n_envs, seed, device=device, verbose=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backend", choices=["envpool", "playground"], required=True)
    parser.add_argument("--task", default="T1JoystickFlatTerrain", help="Playground's name (EnvPool's: with -v1)")
    parser.add_argument("--variant", choices=["cpu", "gpu"], default="cpu", help="hyperparameter file")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--budget-seconds", type=float, default=600.0, help="training wall-clock, compilation included")
    parser.add_argument("--log-every", type=float, default=60.0)
    parser.add_argument("--final-eval", action="store_true", help="one deterministic episode per training env at the end")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (and EnvPool workers)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="override hyperparameters (YAML values)")
    parser.add_argument("--out", type=Path, default=None, help="default: benchmarks/results/playground-humanoids/")
    args = parser.parse_args()

    th.set_num_threads(args.threads)
    entry_id = ("envpool/" + args.task + "-v1") if args.backend == "envpool" else ("playground/" + args.task)
    entry = tuned_hyperparameters(entry_id, args.variant)
    kwargs = dict(entry.kwargs)
    for pair in args.set:
        key, value = pair.split("=", 1)
        kwargs[key] = yaml.safe_load(value)
    n_envs = int(kwargs.pop("n_envs", entry.n_envs))
    name = f"{args.task}_{args.backend}_{args.variant}_seed{args.seed}.csv"
    out = args.out or Path(__file__).parent / "results" / "playground-humanoids" / name
    out.parent.mkdir(parents=True, exist_ok=True)

    env = make_env(args.backend, args.task, n_envs, args.seed, args.threads, args.device)
    model = FastTD3(entry.policy, env, seed=args.seed, device=args.device, **kwargs)
    metadata = {
        "command": " ".join(["python", *sys.argv]),
        "backend": args.backend,
        "task": args.task,
        "hyperparams_entry": f"{entry_id} ({args.variant})",
        "hyperparams": {key: str(value) for key, value in kwargs.items()},
        "n_envs": n_envs,
        "budget_seconds": args.budget_seconds,
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "torch": th.__version__,
            "torch_threads": th.get_num_threads(),
            "cuda": th.cuda.get_device_name() if th.cuda.is_available() else None,
            "python": platform.python_version(),
            "sb3_fasttd3": sb3_fasttd3.__version__,
        },
    }
    callback = BudgetLog(args.budget_seconds, args.log_every, out)
    model.learn(entry.n_timesteps, callback=callback)
    metadata["final"] = callback.rows[-1]
    if args.final_eval:
        started = time.perf_counter()
        # On the training envs (training is over): a new Playground env would compile its own step
        mean, std = evaluate_batched(model, env)
        metadata["final_eval"] = {
            "episodes": n_envs,
            "return_mean": round(mean, 3),
            "return_std": round(std, 3),
            "seconds": round(time.perf_counter() - started, 1),
        }
        print(json.dumps(metadata["final_eval"]), flush=True)
    out.with_suffix(".json").write_text(json.dumps(metadata, indent=2))


if __name__ == "__main__":
    main()
