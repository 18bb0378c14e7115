"""Soak run: train for a long wall-clock budget and watch memory and speed over time.

Every ``--interval`` seconds of training it records the process's resident memory (RSS, and its part not
backed by files: the shared libraries' pages count in the RSS as they are first touched), the bytes
malloc has handed out and not had back (glibc's ``mallinfo2``: a leak shows here before fragmentation
blurs it in the RSS), the device memory (CUDA: allocated and reserved by torch), whether the replay
buffer is full, the transitions and gradient steps so far, and the rate of both over the last interval;
it saves the model every ``--save-every`` seconds (as long runs do, through the atomic save).

At the end it judges the part of the run after the buffer has filled and after the warm-up (the first
``--warmup`` share of the run): the RSS slope in MB/h fitted by least squares over every record there,
the growth between its first and last fifth, and the speed of its last fifth against its first. It
writes a CSV, a JSON summary and a plot. Size the buffer (``--buffer-size``) to fill within the first
half of the run, or nothing after the fill is judged.

    python benchmarks/soak.py --algo fastsac --env HalfCheetah-v5 --minutes 90 --buffer-size 131072 --threads 1
    python benchmarks/soak.py --algo fasttd3 --env envpool/T1JoystickFlatTerrain-v1 --minutes 90 \
        --buffer-size 65536 --threads 1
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

sys.path.insert(0, str(Path(__file__).parent))
from common import load_hyperparams, machine_info, make_env, to_constructor_kwargs, write_csv

from sb3_fasttd3.common.utils import malloc_in_use
from sb3_fasttd3.zoo import algorithm_classes

COLUMNS = ["seconds", "transitions", "gradient_steps", "buffer_full", "rss_mb", "rss_anon_mb", "malloc_in_use_mb",
           "cuda_allocated_mb", "cuda_reserved_mb", "transitions_per_s", "gradient_steps_per_s"]  # fmt: skip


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
        memory = self.process.memory_info()
        row = {
            "seconds": round(seconds, 1),
            "transitions": self.model.num_timesteps,
            "gradient_steps": self.model._n_updates,
            "buffer_full": int(self.model.replay_buffer.full),
            "rss_mb": round(memory.rss / 2**20, 1),
            # Resident memory not backed by files (the shared libraries' code pages fault in as new paths first run)
            "rss_anon_mb": round((memory.rss - getattr(memory, "shared", 0)) / 2**20, 1),
            "malloc_in_use_mb": round((malloc_in_use() or 0) / 2**20, 1),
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


def fitted_slope_per_hour(rows: list[dict], key: str) -> float:
    """:return: The least-squares slope of ``key`` against time over ``rows``, per hour."""
    hours = np.array([row["seconds"] for row in rows]) / 3600
    return float(np.polyfit(hours, np.array([row[key] for row in rows], dtype=float), 1)[0])


def summarize(rows: list[dict], warmup: float) -> dict:
    """
    Memory and speed over the records after the buffer filled and after the warm-up: fitted slopes, and the
    last fifth against the first.
    """
    end = rows[-1]["seconds"]
    filled_at = next((row["seconds"] for row in rows if row["buffer_full"]), None)
    start = None if filled_at is None else max(warmup * end, filled_at)
    judged = [row for row in rows if start is not None and row["seconds"] >= start and row["transitions_per_s"] > 0]
    summary: dict = {"buffer_filled_at_s": filled_at, "judged_from_s": start, "records_judged": len(judged)}
    if len(judged) < 5:
        return {**summary, "verdict": "too few records after the buffer filled: size it to fill in the first half"}
    fifth = len(judged) // 5
    first, last = judged[:fifth], judged[-fifth:]

    def mean(part, key):
        return float(np.mean([row[key] for row in part]))

    return {
        **summary,
        "rss_slope_mb_per_hour": fitted_slope_per_hour(judged, "rss_mb"),
        "rss_anon_slope_mb_per_hour": fitted_slope_per_hour(judged, "rss_anon_mb") if "rss_anon_mb" in judged[0] else None,
        "malloc_in_use_slope_mb_per_hour": fitted_slope_per_hour(judged, "malloc_in_use_mb"),
        "rss_mb_first_fifth": mean(first, "rss_mb"),
        "rss_mb_last_fifth": mean(last, "rss_mb"),
        "rss_growth_mb": mean(last, "rss_mb") - mean(first, "rss_mb"),
        "rss_max_mb": max(row["rss_mb"] for row in rows),
        "cuda_reserved_growth_mb": mean(last, "cuda_reserved_mb") - mean(first, "cuda_reserved_mb"),
        "transitions_per_s_first_fifth": mean(first, "transitions_per_s"),
        "transitions_per_s_last_fifth": mean(last, "transitions_per_s"),
        "speed_last_vs_first_fifth": mean(last, "transitions_per_s") / mean(first, "transitions_per_s"),
    }


def plot(rows: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    minutes = [row["seconds"] / 60 for row in rows]
    figure, (memory, speed) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    memory.plot(minutes, [row["rss_mb"] for row in rows], label="process RSS")
    memory.plot(minutes, [row["malloc_in_use_mb"] for row in rows], label="malloc in use")
    filled_at = next((row["seconds"] / 60 for row in rows if row["buffer_full"]), None)
    if filled_at is not None:
        memory.axvline(filled_at, color="grey", linestyle=":", label="buffer full")
    if any(row["cuda_reserved_mb"] for row in rows):
        memory.plot(minutes, [row["cuda_reserved_mb"] for row in rows], label="CUDA reserved")
    memory.set_ylabel("MiB")
    memory.legend()
    memory.set_title(title)
    rates = [row["transitions_per_s"] for row in rows]
    speed.plot(minutes, rates)
    # The random warm-up runs at env speed: the scale is the training's
    speed.set_ylim(0, 1.5 * float(np.median(rates)))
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
    parser.add_argument("--buffer-size", type=int, default=None, help="transitions over all envs (default: the entry's)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "soak")
    args = parser.parse_args()

    th.set_num_threads(args.threads)
    entry, hyperparams = load_hyperparams(args.algo, args.env)
    if args.buffer_size is not None:
        hyperparams["buffer_size"] = args.buffer_size
    n_envs = int(hyperparams.get("n_envs", 1))
    env = make_env(args.env, n_envs, args.seed, args.threads)
    kwargs = to_constructor_kwargs(hyperparams, env.action_space.shape[0])
    model = algorithm_classes()[args.algo](hyperparams.get("policy", "MlpPolicy"), env, seed=args.seed, **kwargs)
    args.out.mkdir(parents=True, exist_ok=True)
    name = f"{args.algo}_{args.env.replace('/', '-')}"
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
