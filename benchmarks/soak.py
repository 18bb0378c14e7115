"""Soak run: train for a long wall-clock budget and watch memory and speed over time.

Every ``--interval`` seconds of training it records the process's resident memory (RSS), the device
memory (CUDA: allocated and reserved by torch), the transitions and gradient steps so far, and the
rate of both over the last interval; it saves the model every ``--save-every`` seconds (as long runs
do, through the atomic save). At the end it reports, after a warm-up (the first ``--warmup`` share
of the run, when the buffer, the allocator and the caches settle), the growth of memory and the
change of speed between the first and the last fifth of the rest, and writes a CSV, a JSON summary
and a plot.

    python benchmarks/soak.py --algo fasttd3 --env HalfCheetah-v5 --minutes 30 --threads 1
"""

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

sys.path.insert(0, str(Path(__file__).parent))
from common import load_hyperparams, machine_info, to_constructor_kwargs, write_csv

from sb3_fasttd3.zoo import algorithm_classes

COLUMNS = ["seconds", "transitions", "gradient_steps", "rss_mb", "cuda_allocated_mb", "cuda_reserved_mb",
           "transitions_per_s", "gradient_steps_per_s"]  # fmt: skip


class SoakRecorder(BaseCallback):
    """Records memory and speed every ``interval`` s, saves the model every ``save_every`` s, stops at ``budget`` s."""

    def __init__(self, budget: float, interval: float, save_every: float, save_folder: Path):
        super().__init__()
        self.budget, self.interval, self.save_every, self.save_folder = budget, interval, save_every, save_folder
        self.rows: list[dict] = []
        self.process = psutil.Process()

    def _on_training_start(self) -> None:
        self.start = time.perf_counter()
        self.next_record, self.next_save = 0.0, self.save_every
        self.last = (0.0, self.model.num_timesteps, self.model._n_updates)

    def _record(self, seconds: float) -> None:
        last_seconds, last_transitions, last_updates = self.last
        elapsed = max(seconds - last_seconds, 1e-9)
        cuda = th.cuda.is_available() and self.model.device.type == "cuda"
        row = {
            "seconds": round(seconds, 1),
            "transitions": self.model.num_timesteps,
            "gradient_steps": self.model._n_updates,
            "rss_mb": round(self.process.memory_info().rss / 2**20, 1),
            "cuda_allocated_mb": round(th.cuda.memory_allocated() / 2**20, 1) if cuda else 0.0,
            "cuda_reserved_mb": round(th.cuda.memory_reserved() / 2**20, 1) if cuda else 0.0,
            "transitions_per_s": round((self.model.num_timesteps - last_transitions) / elapsed, 1),
            "gradient_steps_per_s": round((self.model._n_updates - last_updates) / elapsed, 2),
        }
        self.rows.append(row)
        self.last = (seconds, self.model.num_timesteps, self.model._n_updates)
        print(json.dumps(row), flush=True)

    def _on_step(self) -> bool:
        seconds = time.perf_counter() - self.start
        if seconds >= self.next_record:
            self._record(seconds)
            self.next_record += self.interval
        if seconds >= self.next_save:
            self.model.save(self.save_folder / "soak.zip")
            self.next_save += self.save_every
        return seconds < self.budget


def summarize(rows: list[dict], warmup: float) -> dict:
    """Memory growth and speed change after the warm-up: the last fifth of the rest against its first fifth."""
    seconds = np.array([row["seconds"] for row in rows])
    settled = [row for row, t in zip(rows, seconds) if t >= warmup * seconds[-1] and row["transitions_per_s"] > 0]
    fifth = max(1, len(settled) // 5)
    first, last = settled[:fifth], settled[-fifth:]

    def mean(part, key):
        return float(np.mean([row[key] for row in part]))

    hours = max((last[-1]["seconds"] - first[0]["seconds"]) / 3600, 1e-9)
    return {
        "rss_mb_after_warmup": mean(first, "rss_mb"),
        "rss_mb_at_end": mean(last, "rss_mb"),
        "rss_growth_mb": mean(last, "rss_mb") - mean(first, "rss_mb"),
        "rss_growth_mb_per_hour": (mean(last, "rss_mb") - mean(first, "rss_mb")) / hours,
        "rss_max_mb": max(row["rss_mb"] for row in rows),
        "cuda_reserved_growth_mb": mean(last, "cuda_reserved_mb") - mean(first, "cuda_reserved_mb"),
        "transitions_per_s_after_warmup": mean(first, "transitions_per_s"),
        "transitions_per_s_at_end": mean(last, "transitions_per_s"),
        "speed_at_end_vs_after_warmup": mean(last, "transitions_per_s") / mean(first, "transitions_per_s"),
    }


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    minutes = [row["seconds"] / 60 for row in rows]
    figure, (memory, speed) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    memory.plot(minutes, [row["rss_mb"] for row in rows], label="process RSS")
    if any(row["cuda_reserved_mb"] for row in rows):
        memory.plot(minutes, [row["cuda_reserved_mb"] for row in rows], label="CUDA reserved")
    memory.set_ylabel("MiB")
    memory.legend()
    memory.set_title(title)
    speed.plot(minutes, [row["transitions_per_s"] for row in rows])
    speed.set_ylabel("transitions/s (per interval)")
    speed.set_xlabel("training wall-clock (min)")
    figure.tight_layout()
    figure.savefig(path, dpi=100)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=sorted(algorithm_classes()), default="fasttd3")
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--interval", type=float, default=30.0, help="seconds between two records")
    parser.add_argument("--save-every", type=float, default=300.0, help="seconds between two saves of the model")
    parser.add_argument("--warmup", type=float, default=0.2, help="share of the run left out of the summary")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "soak")
    args = parser.parse_args()

    th.set_num_threads(args.threads)
    entry, hyperparams = load_hyperparams(args.algo, args.env)
    env = make_vec_env(args.env, n_envs=int(hyperparams.get("n_envs", 1)), seed=args.seed)
    kwargs = to_constructor_kwargs(hyperparams, env.action_space.shape[0])
    model = algorithm_classes()[args.algo](hyperparams.get("policy", "MlpPolicy"), env, seed=args.seed, **kwargs)
    args.out.mkdir(parents=True, exist_ok=True)
    name = f"{args.algo}_{args.env}"
    with tempfile.TemporaryDirectory() as folder:
        recorder = SoakRecorder(args.minutes * 60, args.interval, args.save_every, Path(folder))
        model.learn(10**12, callback=recorder)
    rows = recorder.rows
    write_csv(args.out / f"{name}.csv", COLUMNS, rows)
    summary = {
        "command": " ".join(["python", *sys.argv]),
        "hyperparams_entry": entry,
        "machine": machine_info(),
        **summarize(rows, args.warmup),
    }
    (args.out / f"{name}.json").write_text(json.dumps(summary, indent=2))
    plot(
        rows,
        args.out / f"{name}.png",
        f"{args.algo} on {args.env}: soak run, {args.minutes:.0f} min, {args.threads} thread(s)",
    )
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
