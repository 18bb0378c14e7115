"""Plots and tables across seeds from the CSVs written by ``learning.py``.

For every task folder in ``benchmarks/results/`` this writes ``<task>_wallclock.png`` and
``<task>_transitions.png`` (evaluation return against training wall-clock and against transitions; mean over
seeds with the min-max band) and ``<task>_profile.png`` (rliable's performance profile: the fraction of seeds
whose return is above each value, with its 95% stratified bootstrap band, one curve per algorithm, of the
return at the largest ``--at`` point or else of the final return), and prints markdown tables:

- per seed, the training wall-clock each algorithm needed to reach the task's return thresholds (or
  ``--threshold``), the best and final returns and the transitions;
- across seeds, the time to each threshold: the interquartile mean (IQM) with its 95% stratified bootstrap
  interval, the median, the worst seed and how many seeds reached it;
- with ``--at``, the return at those training wall-clocks across seeds: IQM [95% CI], median, worst seed,
  and the worst seed's mean over its last 5 evaluations by the last point (a seed that got there and fell back
  shows there); with ``--at-transitions``, the same at those numbers of transitions (runs evaluated every N
  transitions, ``learning.py --eval-every-transitions``).

The IQM and its intervals are rliable's (``aggregate_iqm``, ``get_interval_estimates``: a score matrix of
(seeds, 1 task), resampled over seeds, percentile intervals, ``--reps`` resamples, the resampling generator
seeded so that the tables are reproducible). Conventions:

- A run's return at ``t`` is its last evaluation at or before ``t`` (evaluations land up to a second late);
  a run whose training ended before ``t`` is left out at ``t`` and the table says how many were.
- A seed that never reached a threshold is censored at its budget and counts as +inf. The IQM is then
  finite only while at most a quarter of the seeds are unreached (they are the ones cut from the top);
  otherwise it, like a median or bound that lands on an unreached seed, is written ``> B``: not reached,
  B the longest any unreached seed of the lane trained.

``--lanes`` keeps some algorithms only, ``--seeds`` some seeds only, ``--name`` gives the plots of a
selection a name of their own (``<task>_<name>_profile.png``), and ``--markdown FILE`` writes the tables to
``FILE`` as well (to paste into a README).

    python benchmarks/plot.py
    python benchmarks/plot.py --results benchmarks/results --tasks HalfCheetah-v5
    python benchmarks/plot.py --tasks HalfCheetah-v5 --lanes fastsac fasttd3-paired --name fastsac --at 600
    python benchmarks/plot.py --tasks HalfCheetah-v5 --lanes fasttd3 --at 120 240 480 600 --threshold 5000 \\
        --markdown /tmp/hc_report.md
"""

import argparse
import contextlib
import csv
import sys
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from rliable import library, metrics, plot_utils

sys.path.insert(0, str(Path(__file__).parent))
from common import each_once, format_return, mean_of_last, processor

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
    "fasttd3-fp32": "FastTD3, default learning_starts (fp32 machine)",
    "fasttd3-init0": "FastTD3, critics start at 0 (fp32 machine)",
    "fasttd3-ls10k": "FastTD3, learning_starts=10000 (fp32 machine)",
    "fasttd3-ls10k-n3": "FastTD3, learning_starts=10000, 3-step returns (fp32 machine)",
    "fasttd3-ls10k-tpn02": "FastTD3, learning_starts=10000, target policy noise 0.2 (fp32 machine)",
    "fasttd3-tpn02": "FastTD3, target policy noise 0.2 (fp32 machine)",
    "fasttd3-defaults": "FastTD3, no entry (the CPU preset, fitted support)",
    "fasttd3-defaults-ls10k": "FastTD3, no entry, learning_starts=10000 (the preset's screening)",
    "fasttd3-shipped": "FastTD3, its entry (the defaults lane's harness)",
    "fasttd3-defaults-midpoint": "FastTD3, no entry (the previous default)",
    "fasttd3-defaults-reward100": "FastTD3, no entry, training rewards x100",
    "fasttd3-defaults-reward0.01": "FastTD3, no entry, training rewards x0.01",
    "fasttd3-work": "FastTD3, its entry",
    "fasttd3-screen-4x1024": "FastTD3, its previous entry (4 steps of 1024)",
    "fasttd3-8x512-gamma099": "FastTD3, Walker2d's previous entry (gamma 0.99, fp32 machine)",
    "fasttd3-entry-bf16": "FastTD3, Walker2d's previous entry (gamma 0.99)",
    "fasttd3-work-bf16": "FastTD3, its entry (bf16 machine)",
    "fasttd3-screen-16x256": "FastTD3, 16 steps of 256 (bf16 machine)",
    "fasttd3-screen-ls10k": "FastTD3, learning_starts=10000 (bf16 machine)",
    "fasttd3-vs-td3": "FastTD3, beside SB3 TD3 (same load)",
    "fasttd3-vs-sac": "FastTD3, beside SB3 SAC (same load)",
    "td3-paired": "SB3 TD3, beside FastTD3's defaults",
    "td3-vs-fasttd3": "SB3 TD3, beside FastTD3 (same load)",
    "sac-vs-fasttd3": "SB3 SAC, beside FastTD3 (same load)",
    "fastsac": "FastSAC",
    "td3": "SB3 TD3",
    "sac": "SB3 SAC",
    "tqc": "sb3-contrib TQC",
}
BOOTSTRAP_SEED = 0
BOOTSTRAP_REPS = 5000
PROFILE_REPS = 2000  # rliable's default for profiles
LATE = 1.0  # seconds an evaluation may land after the wall-clock it was due at
LATE_TRANSITIONS = 0.01  # share of a transitions count an evaluation may land after it (the vector step it ends)
LAST_EVALUATIONS = 5  # the worst seed's mean over its last evaluations: whether the seeds that got there stayed
# The IQM of resamples holding kept +inf values, capped so that the bootstrap percentiles stay defined (numpy's
# interpolation between two infinities is nan); mapped back to +inf afterwards
CAP = np.finfo(np.float64).max

Run = dict[str, np.ndarray]


def read_runs(task_folder: Path, seeds: list[int] | None = None) -> dict[str, list[Run]]:
    """
    :param seeds: keep these seeds only (all by default)
    :return: For each algorithm, one dict of columns per seed, in seed order; ``"seed"`` holds the seed (0-d).
    """
    runs = defaultdict(list)
    for path in task_folder.glob("*_seed*.csv"):
        algo, seed = path.stem.rsplit("_seed", 1)
        if not seed.isdigit() or (seeds is not None and int(seed) not in seeds):
            continue
        with open(path) as file:
            rows = list(csv.DictReader(file))
        if rows:
            run = {key: np.array([float(row[key]) for row in rows]) for key in rows[0]}
            run["seed"] = np.array(int(seed))
            run["processor"] = np.array(processor(path.with_suffix(".json")))
            runs[algo].append(run)
    for seeds_of_algo in runs.values():
        seeds_of_algo.sort(key=lambda run: int(run["seed"]))  # seed10 after seed9, not after seed1
    return dict(sorted(runs.items()))


def first_time_reaching(run: Run, threshold: float, x: str = "wall_clock_s") -> float | None:
    """Training wall-clock (or transitions) at the first evaluation whose mean return reaches ``threshold``."""
    reached = np.flatnonzero(run["eval_return_mean"] >= threshold)
    return float(run[x][reached[0]]) if len(reached) else None


def time_to_threshold(run: Run, threshold: float) -> float:
    """:return: The training wall-clock of the first evaluation reaching ``threshold``; +inf if none did (censored)."""
    seconds = first_time_reaching(run, threshold)
    return np.inf if seconds is None else seconds


def lateness(point: float, x: str) -> float:
    """How far after ``point`` (seconds, or transitions where ``x`` is ``"transitions"``) an evaluation due there lands."""
    return LATE_TRANSITIONS * point if x == "transitions" else LATE


def trained_for(run: Run, point: float, x: str = "wall_clock_s") -> bool:
    """Whether the run's training lasted ``point`` (seconds, or transitions with ``x="transitions"``)."""
    return bool(run[x][-1] >= point - lateness(point, x))


def returns_by(run: Run, point: float, x: str = "wall_clock_s") -> np.ndarray:
    """The returns of the evaluations at or before ``point`` of training wall-clock, or of transitions, in order."""
    returns = run["eval_return_mean"][run[x] <= point + lateness(point, x)]
    if not len(returns):
        raise ValueError(f"the run has no evaluation by {point} ({x})")
    return returns


def return_at(run: Run, point: float, x: str = "wall_clock_s") -> float:
    """The last evaluation at or before ``point`` of training wall-clock, or of transitions (the return at that budget)."""
    return float(returns_by(run, point, x)[-1])


def last_evaluations_mean(run: Run, point: float, x: str = "wall_clock_s", count: int = LAST_EVALUATIONS) -> float:
    """The mean return of the last ``count`` evaluations at or before ``point``: low for a seed that falls back."""
    return mean_of_last(returns_by(run, point, x).tolist(), count)


def returns_at(seeds: list[Run], point: float, x: str = "wall_clock_s") -> np.ndarray:
    """:return: The return at ``point`` of each run that trained that long; the runs that ended earlier are left out."""
    return np.array([return_at(run, point, x) for run in seeds if trained_for(run, point, x)], dtype=np.float64)


@contextlib.contextmanager
def seeded_global_rng(seed: int) -> Iterator[None]:
    """
    Seed numpy's global generator for the block, then restore its state. rliable's ``StratifiedBootstrap``
    draws its resamples with ``np.random.choice`` (the global generator: its ``random_state`` argument never
    reaches them), so this is what makes its intervals reproducible.
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _capped_iqm(scores: np.ndarray) -> np.ndarray:
    return np.array([min(metrics.aggregate_iqm(scores), CAP)])


def iqm_interval(values: np.ndarray, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:
    """
    The interquartile mean over seeds and its 95% stratified bootstrap interval (rliable, percentile method).

    :param values: one value per seed; +inf for a censored one (a threshold not reached)
    :param reps: bootstrap resamples
    :param seed: seed of the resampling generator
    :return: IQM, lower bound, upper bound; +inf where unreached seeds make them so
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1 or not len(values):
        raise ValueError(f"expected one value per seed, got shape {values.shape}")
    if np.isnan(values).any() or np.isneginf(values).any():
        raise ValueError("the values must be numbers or +inf")
    if len(values) == 1:
        # Every resample of a single seed is that seed: rliable's interval is the value itself
        return (float(values[0]),) * 3
    with seeded_global_rng(seed):
        # A score matrix of (runs, tasks): the seeds of one task
        points, intervals = library.get_interval_estimates(
            {"": values[:, None]}, _capped_iqm, reps=reps, confidence_interval_size=0.95
        )
    estimates = np.array([points[""][0], intervals[""][0, 0], intervals[""][1, 0]])
    if np.isinf(values).any():
        # An IQM of finite values is at most their maximum (give or take rounding): anything far above it took in
        # a capped +inf, or is a percentile interpolated toward one
        finite = values[np.isfinite(values)]
        if not len(finite):
            return np.inf, np.inf, np.inf
        largest = finite.max()
        estimates[estimates > largest + 1e-6 * max(1.0, abs(largest))] = np.inf
    return float(estimates[0]), float(estimates[1]), float(estimates[2])


def plot_task(task: str, runs: dict[str, list[Run]], out_folder: Path, name: str = "") -> None:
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


def _fraction_above(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    # rliable's score distribution (fraction of runs with a score above each tau), vectorised over the taus:
    # its own np.vectorize loop costs about 50x more per resample
    return np.mean(scores.reshape(-1, 1) > np.asarray(taus), axis=0)


def plot_profile(
    task: str,
    runs: dict[str, list[Run]],
    out_folder: Path,
    name: str = "",
    seconds: float | None = None,
    reps: int = PROFILE_REPS,
) -> Path | None:
    """
    Performance profiles across seeds (rliable): per algorithm, the fraction of seeds whose return is above
    each value, with its 95% stratified bootstrap band.

    :param seconds: profile the return at this training wall-clock (runs that ended earlier left out); the final
        return if None
    :return: The PNG written, or None if no run has a return to profile.
    """
    scores = {}
    for algo, seeds in sorted(runs.items()):
        final = np.array([run["eval_return_mean"][-1] for run in seeds])
        values = final if seconds is None else returns_at(seeds, seconds)
        if len(values):
            seed_count = f"{len(values)} seed" + ("s" if len(values) > 1 else "")
            scores[f"{LABELS.get(algo, algo)} ({seed_count})"] = values[:, None]
    if not scores:
        return None
    every_score = np.concatenate(list(scores.values()))
    margin = 0.05 * float(every_score.max() - every_score.min()) or 1.0
    taus = np.linspace(every_score.min() - margin, every_score.max() + margin, 201)
    profiles, bands = {}, {}
    for key, values in scores.items():
        # One seeded bootstrap per algorithm: its band does not depend on which other lanes are plotted
        with seeded_global_rng(BOOTSTRAP_SEED):
            profile, band = library.create_performance_profile(
                {key: values}, taus, custom_profile_func=_fraction_above, reps=reps
            )
        profiles.update(profile)
        bands.update(band)
    figure, axes = plt.subplots(figsize=(7, 4.5))
    what = "final return" if seconds is None else f"return at {seconds:.0f} s of training"
    plot_utils.plot_performance_profiles(
        profiles,
        taus,
        performance_profile_cis=bands,
        ax=axes,
        xlabel=f"{what} ($\\tau$)",
        ylabel="fraction of seeds with return $> \\tau$",
        labelsize="medium",
        ticklabelsize="medium",
        legend=True,
        legendsize="small",
    )
    axes.set_title(f"{task}: performance profile across seeds (95% stratified bootstrap)", fontsize="medium")
    figure.tight_layout()
    path = out_folder / f"{task}{'_' + name if name else ''}_profile.png"
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def format_time(seconds: float, budget: float) -> str:
    """A time to a threshold; ``> budget`` where it is not reached."""
    return f"> {budget:.0f}" if np.isinf(seconds) else f"{seconds:.0f}"


def seeds_cell(seeds: list[Run]) -> str:
    """How many seeds, and which where they are known: ``3 (0, 1, 2)``."""
    if all("seed" in run for run in seeds):
        return f"{len(seeds)} ({', '.join(str(int(run['seed'])) for run in seeds)})"
    return str(len(seeds))


def processors_cell(seeds: list[Run]) -> str:
    """The processors the seeds ran on (each once, in seed order)."""
    return each_once(str(run.get("processor", "unknown")) for run in seeds)


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in rows])


def returns_table(
    task: str, runs: dict[str, list[Run]], points: list[float], reps: int = BOOTSTRAP_REPS, x: str = "wall_clock_s"
) -> str:
    """
    One row per algorithm: the seeds, then at each training wall-clock in ``points`` (or each number of
    transitions, with ``x="transitions"``) the IQM of the return across seeds with its 95% stratified bootstrap
    interval, the median and the worst seed, then the mean of each seed's last ``LAST_EVALUATIONS`` evaluations by
    the last point (the worst seed's, and the median), and last the return of each seed at the last point. Runs
    that ended before a point are left out there, and counted.
    """

    def at(point: float) -> str:
        return f"{point:,.0f} transitions" if x == "transitions" else f"{point:.0f} s"

    header = [task, "seeds"]
    for point in points:
        header += [f"return at {at(point)}: IQM [95% CI]", "median", "worst seed"]
    header.append(f"mean of the last {LAST_EVALUATIONS} evaluations by {at(points[-1])}: worst seed (median)")
    header.append(f"per seed at {at(points[-1])}")
    rows = []
    for algo, seeds in sorted(runs.items()):
        cells = [LABELS.get(algo, algo), seeds_cell(seeds)]
        for point in points:
            returns = returns_at(seeds, point, x)
            left_out = len(seeds) - len(returns)
            if not len(returns):
                cells += [f"no run trained {at(point)}", "", ""]
                continue
            iqm, low, high = iqm_interval(returns, reps)
            interval = f"{format_return(iqm)} [{format_return(low)}, {format_return(high)}]"
            if left_out:
                interval += f" ({len(returns)} of {len(seeds)} seeds: {left_out} ended before {at(point)})"
            cells += [interval, format_return(float(np.median(returns))), format_return(float(returns.min()))]
        last = points[-1]
        means = [last_evaluations_mean(run, last, x) for run in seeds if trained_for(run, last, x)]
        cells.append(f"{format_return(min(means))} ({format_return(float(np.median(means)))})" if means else "")
        cells.append(
            "; ".join(
                format_return(return_at(run, last, x)) if trained_for(run, last, x) else f"ended at {at(run[x][-1])}"
                for run in seeds
            )
        )
        rows.append(cells)
    return markdown_table(header, rows)


def work_to_threshold(seeds: list[Run], threshold: float, x: str) -> str:
    """
    The transitions or gradient updates (``x``) each seed took to ``threshold``: their IQM and the worst seed's,
    ``> B`` where unreached seeds make them infinite (B: the most any unreached seed had done).
    """
    work = np.array([np.inf if (at := first_time_reaching(run, threshold, x)) is None else at for run in seeds])
    done = max((float(run[x][-1]) for run, at in zip(seeds, work) if np.isinf(at)), default=0.0)

    def cell(value: float) -> str:
        return f"> {done:,.0f}" if np.isinf(value) else f"{value:,.0f}"

    return f"{cell(float(metrics.aggregate_iqm(work)))} (worst {cell(float(work.max()))})"


def time_table(task: str, runs: dict[str, list[Run]], thresholds: list[float], reps: int = BOOTSTRAP_REPS) -> str:
    """
    One row per algorithm and threshold: how many seeds reached it, and the training wall-clock to it across
    seeds (unreached seeds counted as +inf): IQM [95% CI], median and worst (slowest) seed; ``> B`` where
    unreached seeds make a figure infinite, B the longest any unreached seed trained (the censoring time). Then
    the same threshold in units of work, which do not depend on the processor: the transitions and the gradient
    updates to it (IQM, and the worst seed's).
    """
    header = [task, "threshold", "reached", "time to it (s): IQM [95% CI]", "median", "worst seed"]
    header += ["transitions to it: IQM (worst)", "updates to it: IQM (worst)"]
    rows = []
    for algo, seeds in sorted(runs.items()):
        for threshold in thresholds:
            times = np.array([time_to_threshold(run, threshold) for run in seeds])
            budget = max(
                (float(run["wall_clock_s"][-1]) for run in seeds if first_time_reaching(run, threshold) is None), default=0
            )
            iqm, low, high = iqm_interval(times, reps)
            rows.append(
                [
                    LABELS.get(algo, algo),
                    f"{threshold:g}",
                    f"{int(np.isfinite(times).sum())}/{len(times)}",
                    f"{format_time(iqm, budget)} [{format_time(low, budget)}, {format_time(high, budget)}]",
                    format_time(float(np.median(times)), budget),
                    format_time(float(times.max()), budget),
                    work_to_threshold(seeds, threshold, "transitions"),
                    work_to_threshold(seeds, threshold, "gradient_steps"),
                ]
            )
    return markdown_table(header, rows)


def threshold_table(task: str, runs: dict[str, list[Run]], thresholds: list[float] | None = None) -> str:
    """
    Per algorithm: the wall-clock to each threshold (per seed with the transitions and gradient updates behind
    it, their mean or how many reached it, and from 3 seeds the median), the best and final evaluations, the
    transitions and gradient updates (per seed), and the processors.

    :param thresholds: the task's ``THRESHOLDS`` by default
    """
    thresholds = THRESHOLDS.get(task, []) if thresholds is None else thresholds
    header = [task, "seeds", *(f"time to {t:g}: s (transitions t / updates u)" for t in thresholds)]
    header += ["best return (at s)", "final return", "transitions", "gradient updates", "processor"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for algo, seeds in sorted(runs.items()):
        cells = [LABELS.get(algo, algo), str(len(seeds))]
        for threshold in thresholds:
            times = [first_time_reaching(run, threshold) for run in seeds]
            reached = [t for t in times if t is not None]
            per_seed = "; ".join(
                "not reached"
                if t is None
                else f"{t:.0f} ({first_time_reaching(run, threshold, 'transitions'):,.0f} t / "
                f"{first_time_reaching(run, threshold, 'gradient_steps'):,.0f} u)"
                for run, t in zip(seeds, times)
            )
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
        cells.append("; ".join(f"{run['gradient_steps'][-1]:,.0f}" for run in seeds))
        cells.append(processors_cell(seeds))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report(
    task: str,
    runs: dict[str, list[Run]],
    points: list[float],
    thresholds: list[float] | None = None,
    reps: int = BOOTSTRAP_REPS,
    transitions_points: list[float] | None = None,
) -> str:
    """All the tables of a task, in markdown, with the note on how the intervals were computed."""
    thresholds = THRESHOLDS.get(task, []) if thresholds is None else thresholds
    sections = [f"## {task}", threshold_table(task, runs, thresholds)]
    if thresholds:
        sections.append(time_table(task, runs, thresholds, reps))
    if points:
        sections.append(returns_table(task, runs, points, reps))
    if transitions_points:
        sections.append(returns_table(task, runs, transitions_points, reps, x="transitions"))
    sections.append(
        f"IQM: interquartile mean over seeds; 95% CI: rliable's stratified bootstrap over seeds ({reps} resamples, "
        f"seed {BOOTSTRAP_SEED}, percentile). A seed that did not reach a threshold counts as +inf; `> B`: not "
        "reached, B the longest an unreached seed trained (s); an IQM is so when more than a quarter of the seeds "
        "did not reach it."
    )
    return "\n\n".join(sections)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--tasks", nargs="*", default=None)
    parser.add_argument("--lanes", nargs="*", default=None, help="algorithms (CSV name prefixes) to keep")
    parser.add_argument("--seeds", nargs="*", type=int, default=None, help="seeds to keep (all by default)")
    parser.add_argument("--name", default="", help="a name for the plots of these lanes: <task>_<name>_wallclock.png")
    parser.add_argument("--at", nargs="*", type=float, default=[], help="training wall-clocks (s) for the return table")
    parser.add_argument(
        "--at-transitions", nargs="*", type=float, default=[], help="transitions for a return table per unit of work"
    )
    parser.add_argument(
        "--threshold", nargs="*", type=float, default=None, help="returns for the time tables (default: the task's)"
    )
    parser.add_argument("--reps", type=int, default=BOOTSTRAP_REPS, help="bootstrap resamples for the intervals")
    parser.add_argument("--markdown", type=Path, default=None, help="also write the tables to this file")
    args = parser.parse_args()
    reports = []
    for task_folder in sorted(path for path in args.results.iterdir() if path.is_dir()):
        if args.tasks and task_folder.name not in args.tasks:
            continue
        runs = read_runs(task_folder, args.seeds)
        if args.lanes is not None:
            runs = {algo: seeds for algo, seeds in runs.items() if algo in args.lanes}
        if runs:
            plot_task(task_folder.name, runs, task_folder, args.name)
            plot_profile(task_folder.name, runs, task_folder, args.name, max(args.at) if args.at else None)
            reports.append(report(task_folder.name, runs, args.at, args.threshold, args.reps, args.at_transitions))
            print(reports[-1])
            print()
    if args.markdown is not None:
        args.markdown.write_text("\n\n".join(reports) + "\n")


if __name__ == "__main__":
    main()
