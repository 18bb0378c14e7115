"""FastTD3 beside SB3's TD3 and SAC at equal training wall-clock: the ratio of each side-by-side pair.

Reads the runs of ``bash benchmarks/run_learning.sh sb3pairs``: per task and seed, ``results/<task>/fasttd3-vs-<peer>
_seed<N>.csv`` and ``<peer>-vs-fasttd3_seed<N>.csv``, the two written side by side in one invocation, each pinned
to its own core with one torch thread. A pair is compared only within itself (the two runs shared the machine's
load): per pair, each run's last evaluation at the budget with the transitions and gradient updates behind it,
FastTD3's return over the peer's, and whether that ratio meets the target (1.5x by default). A peer at or below 0
has no ratio: the pair meets the target when FastTD3's return is above 0. Since one evaluation can swing (a peer
between 45 and 2,600 over its last 300 s), each pair also gives the ratio of the two runs' means over their last
five evaluations (``--last``), which the verdict does not use. Each pair names its processor (from the runs'
metadata: model, vector instructions, bf16 units or not).

    python benchmarks/pairs_table.py [--at SECONDS] [--target RATIO] [--last N]
"""

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from common import each_once, mean_of_last, processor
from defaults_table import rows_within

RESULTS = Path(__file__).parent / "results"
TASKS = ["HalfCheetah-v5", "Hopper-v5", "Walker2d-v5"]
PEERS = {"td3": "SB3 TD3", "sac": "SB3 SAC"}


def pair_ratio(ours: float, theirs: float) -> float | None:
    """:return: FastTD3's return over the peer's, or None where the peer's is not above 0."""
    return ours / theirs if theirs > 0 else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--at", type=float, default=1200.0, help="training seconds at which the pairs are compared")
    parser.add_argument("--target", type=float, default=1.5, help="the ratio FastTD3 must reach in every pair")
    parser.add_argument("--last", type=int, default=5, help="evaluations in the means of the second ratio")
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args()
    print(
        f"| task | peer | seed | FastTD3 at {args.at:.0f} s | transitions | updates | peer | transitions | updates "
        f"| ratio | >= {args.target:g}x | ratio of the last {args.last} evaluations' means | processor |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---|")
    met, compared, processors = 0, 0, []
    for task in TASKS:
        for peer, peer_name in PEERS.items():
            for path in sorted((args.results / task).glob(f"fasttd3-vs-{peer}_seed*.csv")):
                seed = path.stem.rsplit("_seed", 1)[1]
                our_rows = rows_within(path, args.at)
                their_rows = rows_within(args.results / task / f"{peer}-vs-fasttd3_seed{seed}.csv", args.at)
                if our_rows is None or their_rows is None:
                    print(f"| {task} | {peer_name} | {seed} | not run to {args.at:.0f} s | | | | | | | | | |")
                    continue
                ours, theirs = our_rows[-1], their_rows[-1]
                late_ratio = pair_ratio(
                    mean_of_last([row["eval_return_mean"] for row in our_rows], args.last),
                    mean_of_last([row["eval_return_mean"] for row in their_rows], args.last),
                )
                run_processor = processor(path.with_suffix(".json"))
                processors.append(run_processor)
                ratio = pair_ratio(ours["eval_return_mean"], theirs["eval_return_mean"])
                meets = ours["eval_return_mean"] > 0 if ratio is None else ratio >= args.target
                compared += 1
                met += meets
                print(
                    f"| {task} | {peer_name} | {seed} | {ours['eval_return_mean']:.0f} | {ours['transitions']:.0f} "
                    f"| {ours['gradient_steps']:.0f} | {theirs['eval_return_mean']:.0f} | {theirs['transitions']:.0f} "
                    f"| {theirs['gradient_steps']:.0f} | {'n/a' if ratio is None else f'{ratio:.2f}'} "
                    f"| {'yes' if meets else 'no'} | {'n/a' if late_ratio is None else f'{late_ratio:.2f}'} "
                    f"| {run_processor} |"
                )
    print(f"\nFastTD3 reaches {args.target:g}x its peer in {met} of {compared} pairs; processors: {each_once(processors)}")


if __name__ == "__main__":
    main()
