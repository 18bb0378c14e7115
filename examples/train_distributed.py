"""Train FastTD3 data-parallel on several processes (GPUs, or CPU cores) with torch.distributed.

One machine, N processes (one per GPU; on CPUs, one per group of cores):

    torchrun --nproc_per_node=2 examples/train_distributed.py --env HalfCheetah-v5 --threads 1

Several machines (the same command on each, with its --node_rank; the first one's address):

    torchrun --nnodes=2 --nproc_per_node=8 --node_rank=0 --master_addr=10.0.0.1 --master_port=29500 \\
        examples/train_distributed.py --env Humanoid-v5 --device cuda

FastTD3 finds torchrun's environment and initialises the process group itself (NCCL on GPUs, gloo
on CPUs); each rank steps its own envs into its own buffer, gradients are averaged at every step and
the normalisers merge all ranks' statistics, so the ranks hold one model. ``n_envs``, ``batch_size``
and ``buffer_size`` of the tuned entry are per rank, as is ``--timesteps``: N ranks collect N times
the transitions, in about the time one rank takes for its share. Rank 0 alone prints, logs and
saves; the script is the single-process one, unchanged apart from the evaluation (rank 0's).
"""

import argparse
import time
from pathlib import Path

import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common.callbacks import ProgressLogCallback
from sb3_fasttd3.common.distributed import is_main_process, launched_ranks
from sb3_fasttd3.zoo import tuned_hyperparameters


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--timesteps", type=int, default=None, help="transitions per rank (default: the entry's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto", help="'auto' and 'cuda' mean each rank's own GPU")
    parser.add_argument("--threads", type=int, default=None, help="torch threads per rank (default: torch's)")
    parser.add_argument("--save-path", type=Path, default=None)
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)

    entry = tuned_hyperparameters(args.env)
    timesteps = args.timesteps or entry.n_timesteps
    # Every rank makes its envs; the model seeds them apart (rank r: seed + r * n_envs + i)
    env = make_vec_env(args.env, n_envs=entry.n_envs, seed=args.seed)
    model = FastTD3(entry.policy, env, seed=args.seed, device=args.device, **entry.kwargs)
    ranks = launched_ranks()
    if is_main_process():
        print(f"Training FastTD3 on {args.env}: {ranks} ranks x {entry.n_envs} envs, {timesteps:,} transitions per rank")
    start = time.perf_counter()
    model.learn(timesteps, callback=ProgressLogCallback(interval_seconds=60))
    minutes = (time.perf_counter() - start) / 60

    if is_main_process():
        mean, std = evaluate_policy(model, make_vec_env(args.env, n_envs=10, seed=args.seed + 1000), n_eval_episodes=10)
        save_path = args.save_path or Path(f"fasttd3_{args.env}_{ranks}ranks.zip")
        model.save(save_path)
        print(f"{args.env}: {ranks} x {timesteps:,} transitions in {minutes:.1f} min, return {mean:.0f} +- {std:.0f}; "
              f"saved {save_path}")  # fmt: skip


if __name__ == "__main__":
    main()
