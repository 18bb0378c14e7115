"""Train FastTD3 on a gymnasium MuJoCo task with the package's tuned settings, evaluate it, save it.

    python examples/train_mujoco.py --env HalfCheetah-v5
    python examples/train_mujoco.py --env Humanoid-v5 --timesteps 3000000 --device cuda

The settings are the ``hyperparams/fasttd3.yml`` entry for the task (the same file RL Zoo uses
for ``--algo fasttd3``); ``--timesteps`` overrides its ``n_timesteps``. Training shows SB3's
progress bar and a line every minute (return, transitions/s, elapsed time).
"""

import argparse
import time
from pathlib import Path

import mujoco
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common.callbacks import ProgressLogCallback
from sb3_fasttd3.zoo import tuned_hyperparameters


def show_mujoco_warnings_once() -> None:
    """MuJoCo prints its warnings for every env it compiles (one per env): show each distinct one once."""
    seen = set()

    def warn(message: str) -> None:
        if message not in seen:
            seen.add(message)
            print(f"MuJoCo warning (shown once): {message}")

    mujoco.set_mju_user_warning(warn)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--timesteps", type=int, default=None, help="transitions to train for (default: the entry's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--save-path", type=Path, default=None)
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)
    show_mujoco_warnings_once()

    entry = tuned_hyperparameters(args.env)
    timesteps = args.timesteps or entry.n_timesteps
    env = make_vec_env(args.env, n_envs=entry.n_envs, seed=args.seed)
    model = FastTD3(entry.policy, env, seed=args.seed, device=args.device, **entry.kwargs)
    print(f"Training FastTD3 on {args.env} for {timesteps:,} transitions ({entry.n_envs} envs, device {model.device})")
    start = time.perf_counter()
    model.learn(timesteps, callback=ProgressLogCallback(interval_seconds=60), progress_bar=True)
    minutes = (time.perf_counter() - start) / 60

    mean, std = evaluate_policy(model, make_vec_env(args.env, n_envs=10, seed=args.seed + 1000), n_eval_episodes=10)
    save_path = args.save_path or Path(f"fasttd3_{args.env}.zip")
    model.save(save_path)
    print(f"{args.env}: {timesteps} transitions in {minutes:.1f} min, return {mean:.0f} +- {std:.0f}; saved {save_path}")


if __name__ == "__main__":
    main()
