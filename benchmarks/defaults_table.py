"""The defaults lane's table: FastTD3 with its defaults beside SB3's TD3 at equal training wall-clock, per MuJoCo v5 task.

Reads the runs of ``bash benchmarks/run_learning.sh defaults`` (``results/<task>/fasttd3-defaults_seed0.csv`` and
``td3-paired_seed0.csv``, or another ``--seed``'s, written side by side, each on its own core) and prints, per task,
each run's last evaluation at the budget with the transitions and gradient updates behind it, their ratio and the
verdict. A task both solve (a return at its ceiling) is a tie, which does not count as beaten. Where the task has a
shipped entry and ``bash benchmarks/run_learning.sh shipped`` has run it (``fasttd3-shipped_seed0.csv``), the
defaults' return is also given as a share of the entry's at the same budget (the target: at least 80%). Each row
names the processor of its pair (from the FastTD3 run's metadata). ``--ours``, ``--theirs`` and ``--entry`` name
other lanes to compare (each a list: per task, the first lane with a run), e.g. a candidate's runs beside the TD3
runs made with them where there are some, and the earlier ones elsewhere; a FastTD3 row from a lane other than the
first names its lane.

    python benchmarks/defaults_table.py [--at SECONDS] [--seed N] [--ours LANE...] [--theirs LANE...] [--entry LANE...]
"""

import argparse
import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import each_once, format_return, processor

RESULTS = Path(__file__).parent / "results"
TASKS = [
    *("InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Reacher-v5", "Pusher-v5", "Swimmer-v5", "Hopper-v5"),
    *("HalfCheetah-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5", "HumanoidStandup-v5"),
]
#: Returns at which a task is solved: two runs at or above it are a tie
CEILINGS = {"InvertedPendulum-v5": 1000.0, "InvertedDoublePendulum-v5": 9300.0}
#: The share of its shipped entry's return that the defaults must reach
ENTRY_SHARE_TARGET = 0.8


def rows_within(path: Path, seconds: float) -> list[dict[str, float]] | None:
    """:return: The run's evaluations at or before ``seconds`` of training, oldest first (None without the file, or
    for a run that did not reach ``seconds``)."""
    if not path.exists():
        return None
    with open(path) as file:
        rows = [{key: float(value) for key, value in row.items()} for row in csv.DictReader(file)]
    if not rows or rows[-1]["wall_clock_s"] < seconds - 1.0:
        return None  # a run still going, or stopped before the budget
    return [row for row in rows if row["wall_clock_s"] <= seconds + 1.0] or None


def last_row_within(path: Path, seconds: float) -> dict[str, float] | None:
    """:return: The run's last evaluation at or before ``seconds`` of training (None as for :func:`rows_within`)."""
    rows = rows_within(path, seconds)
    return rows[-1] if rows else None


def first_run(task_dir: Path, lanes: list[str], seed: str, seconds: float) -> tuple[dict[str, float] | None, Path]:
    """:return: The last evaluation at ``seconds`` of the first of ``lanes`` with a run of the task, and its CSV path."""
    for lane in lanes:
        path = task_dir / f"{lane}_{seed}.csv"
        row = last_row_within(path, seconds)
        if row is not None:
            return row, path
    return None, task_dir / f"{lanes[0]}_{seed}.csv"


def format_ratio(ours: float, theirs: float) -> str:
    """Ours over theirs; a ratio says nothing where their return is not positive (the verdict still compares)."""
    return f"{ours / theirs:.2f}" if theirs > 0 else "n/a"


def verdict(task: str, ours: float, theirs: float) -> str:
    ceiling = CEILINGS.get(task)
    if ceiling is not None and ours >= ceiling and theirs >= ceiling:
        return "tie (both solve)"
    return "beats" if ours > theirs else "loses"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--at", type=float, default=600.0, help="training seconds at which the runs are compared")
    parser.add_argument("--seed", type=int, default=0, help="the seed whose runs are compared")
    parser.add_argument("--ours", nargs="+", default=["fasttd3-defaults"], help="FastTD3's lanes, in order of preference")
    parser.add_argument("--theirs", nargs="+", default=["td3-paired"], help="TD3's lanes, in order of preference")
    parser.add_argument("--entry", nargs="+", default=["fasttd3-shipped"], help="the entries' lanes, in order of preference")
    args = parser.parse_args()
    seed = f"seed{args.seed}"
    # What FastTD3's runs are: its defaults, or the lane named first
    runs = "defaults" if args.ours[0] == parser.get_default("ours")[0] else args.ours[0]
    print(
        f"| task | FastTD3 {runs} at {args.at:.0f} s | transitions | updates | SB3 TD3 | transitions | updates "
        f"| ratio | verdict | shipped entry | {runs} / entry | processor |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---|")
    beaten, compared, processors = 0, 0, []
    entries_reached, entries_compared = 0, 0
    for task in TASKS:
        ours, ours_path = first_run(RESULTS / task, args.ours, seed, args.at)
        theirs, _ = first_run(RESULTS / task, args.theirs, seed, args.at)
        if ours is None or theirs is None:
            print(f"| {task} | not run | | | | | | | | | | |")
            continue
        lane = ours_path.name.rsplit("_", 1)[0]
        row_name = task if lane == args.ours[0] else f"{task} ({lane})"
        run_processor = processor(ours_path.with_suffix(".json"))
        processors.append(run_processor)
        compared += 1
        outcome = verdict(task, ours["eval_return_mean"], theirs["eval_return_mean"])
        beaten += outcome == "beats"
        entry, _ = first_run(RESULTS / task, args.entry, seed, args.at)
        entry_cells = "| | |"
        if entry is not None:
            share = ours["eval_return_mean"] / entry["eval_return_mean"] if entry["eval_return_mean"] > 0 else float("nan")
            entries_compared += 1
            entries_reached += share >= ENTRY_SHARE_TARGET
            entry_cells = f"| {format_return(entry['eval_return_mean'])} | {100 * share:.1f}% |"
        print(
            f"| {row_name} | {format_return(ours['eval_return_mean'])} "
            f"| {ours['transitions']:.0f} | {ours['gradient_steps']:.0f} "
            f"| {format_return(theirs['eval_return_mean'])} | {theirs['transitions']:.0f} | {theirs['gradient_steps']:.0f} "
            f"| {format_ratio(ours['eval_return_mean'], theirs['eval_return_mean'])} | {outcome} {entry_cells} "
            f"{run_processor} |"
        )
    print(f"\nFastTD3 ({runs}) beats SB3 TD3 on {beaten} of {compared} tasks run; processors: {each_once(processors)}")
    if entries_compared:
        print(
            f"It reaches {100 * ENTRY_SHARE_TARGET:.0f}% of its shipped entry's return on {entries_reached} of the "
            f"{entries_compared} tasks whose entry has run"
        )


if __name__ == "__main__":
    main()
