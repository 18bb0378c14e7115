"""Plots and threshold tables from the CSVs written by ``learning.py``.

For every task folder in ``benchmarks/results/`` this writes ``<task>_wallclock.png`` and
``<task>_transitions.png`` (evaluation return against training wall-clock and against
transitions; mean over seeds with the min-max band) and prints a markdown table of the training
wall-clock each algorithm needed to reach the task's return thresholds (per seed, the mean, and from
3 seeds the median). With ``--at``, it also prints each algorithm's return at those training wall-clocks
across seeds: the interquartile mean (IQM, with a 95% bootstrap interval over seeds), the median and the
worst seed. ``--lanes`` keeps some algorithms only and ``--name`` gives their plots a name of their own.

    python benchmarks/plot.py
    python benchmarks/plot.py --results benchmarks/results --tasks HalfCheetah-v5
    python benchmarks/plot.py --tasks HalfCheetah-v5 --lanes fastsac fasttd3-paired --name fastsac --at 600
"""

import argparse
import csv
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

THRESHOLDS = {
    "HalfCheetah-v5": [3000, 5000, 8000],
    "Humanoid-v5": [1000, 3000, 5000],
    "Hopper-v5": [2000, 3000],
    "Walker2d-v5": [2000, 3000],
    "Pendulum-v1": [-400, -250, -200],
}
LABELS = {
    "fasttd3": "FastTD3",
    "fasttd3-2x2048": "FastTD3, 2 steps of 2048 (previous setting)",
    "fasttd3-8envs-2x512": "FastTD3, 8 envs, 2 steps of 512",
    "fasttd3-compile": "FastTD3, compile=True",
    "fasttd3-eager": "FastTD3, eager beside compile seed 2",
    "fasttd3-paired": "FastTD3, beside FastSAC (same load)",
    "fasttd3-simbav2": "FastTD3 + SimbaV2 (CPU widths)",
    "fasttd3-2ranks": "FastTD3, 2 data-parallel ranks (torchrun)",
    "fastsac": "FastSAC",
    "td3": "SB3 TD3",
    "sac": "SB3 SAC",
    "tqc": "sb3-contrib TQC",
}


def read_runs(task_folder: Path) -> dict[str, list[dict[str, np.ndarray]]]:
    """:return: For each algorithm, one dict of columns per seed."""
    runs = defaultdict(list)
    for path in sorted(task_folder.glob("*_seed*.csv")):
        algo = path.stem.rsplit("_seed", 1)[0]
        with open(path) as file:
            rows = list(csv.DictReader(file))
        if rows:
            runs[algo].append({key: np.array([float(row[key]) for row in rows]) for key in rows[0]})
    return runs


def first_time_reaching(run: dict[str, np.ndarray], threshold: float, x: str = "wall_clock_s") -> float | None:
    """Training wall-clock (or transitions) at the first evaluation whose mean return reaches ``threshold``."""
    reached = np.flatnonzero(run["eval_return_mean"] >= threshold)
    return float(run[x][reached[0]]) if len(reached) else None


def return_at(run: dict[str, np.ndarray], seconds: float) -> float:
    """The last evaluation at or before ``seconds`` of training wall-clock (the run's return at that budget)."""
    done = np.flatnonzero(run["wall_clock_s"] <= seconds + 1.0)  # evaluations land a fraction of a second late
    if not len(done):
        raise ValueError(f"the run has no evaluation by {seconds} s")
    return float(run["eval_return_mean"][done[-1]])


def interquartile_mean(values: np.ndarray) -> float:
    """Mean of the middle half: a quarter of the values (rounded down) cut at each end, as ``scipy.stats.trim_mean``."""
    values = np.sort(np.asarray(values, dtype=np.float64))
    cut = int(0.25 * len(values))
    return float(values[cut : len(values) - cut].mean())


def bootstrap_interval(
    values: np.ndarray, statistic=interquartile_mean, draws: int = 5000, seed: int = 0
) -> tuple[float, float]:
    """95% percentile bootstrap interval of ``statistic`` over seeds resampled with replacement."""
    values = np.asarray(values, dtype=np.float64)
    rng = np.random.default_rng(seed)
    samples = [statistic(values[rng.integers(len(values), size=len(values))]) for _ in range(draws)]
    low, high = np.percentile(samples, [2.5, 97.5])
    return float(low), float(high)


def budget_table(task: str, runs: dict[str, list[dict[str, np.ndarray]]], seconds: float) -> str:
    """Per algorithm, the return at ``seconds`` of training across seeds: IQM [95% CI], median, worst seed, per seed."""
    header = [f"{task} at {seconds:.0f} s", "seeds", "IQM [95% CI]", "median", "worst seed", "per seed"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for algo, seeds in sorted(runs.items()):
        finished = [run for run in seeds if run["wall_clock_s"][-1] >= seconds - 1.0]
        if not finished:
            continue
        returns = np.array([return_at(run, seconds) for run in finished])
        low, high = bootstrap_interval(returns)
        cells = [
            LABELS.get(algo, algo),
            str(len(returns)),
            f"{format_return(interquartile_mean(returns))} [{format_return(low)}, {format_return(high)}]",
            format_return(float(np.median(returns))),
            format_return(float(returns.min())),
            "; ".join(format_return(value) for value in returns),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_task(task: str, runs: dict[str, list[dict[str, np.ndarray]]], out_folder: Path, name: str = "") -> None:
    for x, label in (("wall_clock_s", "training wall-clock (s)"), ("transitions", "transitions")):
        figure, axes = plt.subplots(figsize=(7, 4.5))
        for algo, seeds in sorted(runs.items()):
            grid = np.linspace(0, min(run[x][-1] for run in seeds), 200)
            curves = np.stack([np.interp(grid, run[x], run["eval_return_mean"]) for run in seeds])
            seed_count = f"{len(seeds)} seed" + ("s" if len(seeds) > 1 else "")
            line = axes.plot(grid, curves.mean(axis=0), label=f"{LABELS.get(algo, algo)} ({seed_count})")[0]
            axes.fill_between(grid, curves.min(axis=0), curves.max(axis=0), color=line.get_color(), alpha=0.2)
        for threshold in THRESHOLDS.get(task, []):
            axes.axhline(threshold, color="grey", linewidth=0.5, linestyle=":")
        axes.set_xlabel(label)
        axes.set_ylabel("evaluation return (10 episodes, deterministic)")
        axes.set_title(task)
        axes.legend()
        figure.tight_layout()
        suffix = "wallclock" if x == "wall_clock_s" else "transitions"
        figure.savefig(out_folder / f"{task}{'_' + name if name else ''}_{suffix}.png", dpi=120)
        plt.close(figure)


def format_return(value: float) -> str:
    return f"{value:.0f}" if abs(value) >= 100 else f"{value:.2f}"


def threshold_table(task: str, runs: dict[str, list[dict[str, np.ndarray]]]) -> str:
    """
    Per algorithm: the wall-clock to each threshold (per seed, their mean or how many reached it, and
    from 3 seeds the median), the best and final evaluations and the transitions (per seed).
    """
    thresholds = THRESHOLDS.get(task, [])
    header = [task, "seeds", *(f"time to {t} (s)" for t in thresholds), "best return (at s)", "final return", "transitions"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for algo, seeds in sorted(runs.items()):
        cells = [LABELS.get(algo, algo), str(len(seeds))]
        for threshold in thresholds:
            times = [first_time_reaching(run, threshold) for run in seeds]
            reached = [t for t in times if t is not None]
            per_seed = "; ".join("not reached" if t is None else f"{t:.0f}" for t in times)
            summary = f"mean {np.mean(reached):.0f}" if len(reached) == len(times) else f"{len(reached)}/{len(times)} reached"
            if len(times) >= 3:
                # A seed that never reached the threshold counts as the slowest
                median = np.median([np.inf if t is None else t for t in times])
                summary += ", median " + ("not reached" if np.isinf(median) else f"{median:.0f}")
            cells.append(f"{summary} ({per_seed})")
        best = [int(np.argmax(run["eval_return_mean"])) for run in seeds]
        cells.append(
            "; ".join(
                f"{format_return(run['eval_return_mean'][i])} ({run['wall_clock_s'][i]:.0f})" for run, i in zip(seeds, best)
            )
        )
        cells.append("; ".join(format_return(run["eval_return_mean"][-1]) for run in seeds))
        cells.append("; ".join(f"{run['transitions'][-1]:,.0f}" for run in seeds))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--tasks", nargs="*", default=None)
    parser.add_argument("--lanes", nargs="*", default=None, help="algorithms (CSV name prefixes) to keep")
    parser.add_argument("--name", default="", help="a name for the plots of these lanes: <task>_<name>_wallclock.png")
    parser.add_argument("--at", nargs="*", type=float, default=[], help="training wall-clocks (s) for the IQM table")
    args = parser.parse_args()
    for task_folder in sorted(path for path in args.results.iterdir() if path.is_dir()):
        if args.tasks and task_folder.name not in args.tasks:
            continue
        runs = read_runs(task_folder)
        if args.lanes is not None:
            runs = {algo: seeds for algo, seeds in runs.items() if algo in args.lanes}
        if runs:
            plot_task(task_folder.name, runs, task_folder, args.name)
            print(threshold_table(task_folder.name, runs))
            print()
            for seconds in args.at:
                print(budget_table(task_folder.name, runs, seconds))
                print()


if __name__ == "__main__":
    main()
