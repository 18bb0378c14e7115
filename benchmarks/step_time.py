"""Milliseconds per gradient step of the package on ``PYTHONPATH``: a quick check that a change kept the update speed.

FastTD3 on HalfCheetah-v5 with the CPU settings (32 envs, batch 1024, 256-wide networks, one thread; fp32, or bf16
autocast with ``--amp bf16``), its buffer filled with random transitions; prints the best of ``--windows`` windows of
10 gradient steps. Compare two versions (or the two precisions) in alternating processes, e.g. against a worktree
of an earlier commit:

    git worktree add --detach /tmp/base 3c52a3e
    for round in 1 2 3; do
        PYTHONPATH=/tmp/base python benchmarks/step_time.py; PYTHONPATH=. python benchmarks/step_time.py
    done
"""

import argparse
import json
import time

import torch as th
from stable_baselines3.common.env_util import make_vec_env

import sb3_fasttd3
from sb3_fasttd3 import FastTD3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--windows", type=int, default=5)
    parser.add_argument("--support", choices=["fixed", "fitted"], default="fixed")
    parser.add_argument("--amp", choices=["fp32", "bf16"], default="fp32")
    args = parser.parse_args()
    th.set_num_threads(1)
    support = dict(v_min=-250.0, v_max=1250.0) if args.support == "fixed" else dict(v_min="auto", v_max="auto")
    model = FastTD3(
        "MlpPolicy",
        make_vec_env("HalfCheetah-v5", n_envs=32, seed=0),
        seed=0,
        gradient_steps=4,
        batch_size=1024,
        amp=args.amp == "bf16",
        learning_starts=10**9,  # random actions only: learn() fills the buffer without training
        policy_kwargs=dict(net_arch=dict(pi=[256, 256], qf=[256, 256])),
        **support,
    )
    model.learn(32 * 40)
    best = float("inf")
    for _ in range(args.windows):
        start = time.perf_counter()
        model.train(gradient_steps=10, batch_size=1024)
        best = min(best, (time.perf_counter() - start) / 10)
    figures = {"package": sb3_fasttd3.__file__, "support": args.support, "amp": args.amp}
    print(json.dumps({**figures, "ms_per_update": round(best * 1000, 2)}))


if __name__ == "__main__":
    main()
