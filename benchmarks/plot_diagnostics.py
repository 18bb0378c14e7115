"""Plots of the training diagnostics (``train/...``) of runs logged with ``learning.py --log-dir``.

One panel per signal against gradient steps (comparable across runs whatever the machine's load), one
line per run, with the evaluation return (from the run's CSV) on the first panel, to compare the seeds
that learn with those that stall. ``run_learning.sh reliability`` writes the logs of
``results/<task>/fasttd3-<label>_seed<N>.csv`` to ``results/<task>/diagnostics/<label>_seed<N>/``::

    python benchmarks/plot_diagnostics.py --runs seed0=benchmarks/results/HalfCheetah-v5/diagnostics/init0_seed0 \
        seed2=benchmarks/results/HalfCheetah-v5/diagnostics/init0_seed2 --out hc_diagnostics.png
"""

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

SIGNALS = [
    ("eval/return", "evaluation return"),
    ("train/q_episode_start", "episodes: critic's value at the start (o), realised discounted return (x)"),
    ("train/q_mean", "mean Q of the batch"),
    ("train/target_mass_above_support", "target mass above the support"),
    ("train/target_mass_below_support", "target mass below the support"),
    ("train/actor_tanh_saturation", "actor tanh saturation (|pre-tanh| > 3)"),
    ("train/critic_grad_norm", "critic gradient norm"),
    ("train/actor_grad_norm", "actor gradient norm"),
    ("train/obs_std_max", "largest observation std"),
    ("train/obs_mean_abs_max", "largest |observation mean|"),
    ("train/critic_loss", "critic loss"),
]


def read_run(log_dir: Path) -> dict[str, list[tuple[float, float]]]:
    """:return: Per signal, its (gradient steps, value) pairs over the run's log dumps."""
    series: dict[str, list[tuple[float, float]]] = {}
    with open(log_dir / "progress.csv") as file:
        for row in csv.DictReader(file):
            if not row.get("train/n_updates"):
                continue  # a dump before the first gradient step
            for name in [name for name, _ in SIGNALS] + ["train/discounted_return"]:
                if row.get(name):
                    series.setdefault(name, []).append((float(row["train/n_updates"]), float(row[name])))
    evaluations = log_dir.parent.parent / f"fasttd3-{log_dir.name}.csv"
    if evaluations.exists():
        with open(evaluations) as file:
            series["eval/return"] = [
                (float(row["gradient_steps"]), float(row["eval_return_mean"])) for row in csv.DictReader(file)
            ]
    return series


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", nargs="+", required=True, metavar="LABEL=LOG_DIR")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--title", default="")
    args = parser.parse_args()

    runs = {label: read_run(Path(path)) for label, path in (run.rsplit("=", 1) for run in args.runs)}
    columns = 4
    rows = -(-len(SIGNALS) // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.0 * rows), squeeze=False)
    for axis, (name, title) in zip(axes.flat, SIGNALS):
        for index, (label, series) in enumerate(runs.items()):
            colour = f"C{index}"
            if name in series:
                steps, values = zip(*series[name])
                axis.plot(steps, values, marker="o" if name == "train/q_episode_start" else ".", color=colour, label=label)
            if name == "train/q_episode_start" and "train/discounted_return" in series:
                steps, values = zip(*series["train/discounted_return"])
                axis.plot(steps, values, marker="x", linestyle="--", color=colour)
        axis.set_title(title, fontsize=9)
        axis.set_xlabel("gradient steps", fontsize=8)
        axis.tick_params(labelsize=7)
    next(axis for axis in axes.flat if axis.lines).legend(fontsize=7)
    for axis in list(axes.flat)[len(SIGNALS) :]:
        axis.axis("off")
    figure.suptitle(args.title)
    figure.tight_layout()
    figure.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
