"""Train FastTD3 on a gymnasium MuJoCo task with the package's tuned settings, evaluate it, save it.

    python examples/train_mujoco.py --env HalfCheetah-v5
    python examples/train_mujoco.py --env Humanoid-v5 --timesteps 3000000 --device cuda

The settings are the ``hyperparams/fasttd3.yml`` entry for the task (the same file RL Zoo uses
for ``--algo fasttd3``); ``--timesteps`` overrides its ``n_timesteps``.
"""

import argparse
import time
from pathlib import Path

import torch as th
import yaml
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from torch import nn  # noqa: F401  (policy_kwargs strings may name activations)

import sb3_fasttd3
from sb3_fasttd3 import FastTD3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--timesteps", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--save-path", type=Path, default=None)
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)

    with open(Path(sb3_fasttd3.__file__).parent / "hyperparams" / "fasttd3.yml") as file:
        hyperparams = dict(yaml.safe_load(file)[args.env])
    n_envs = hyperparams.pop("n_envs", 1)
    timesteps = args.timesteps or int(float(hyperparams.pop("n_timesteps")))
    hyperparams.pop("n_timesteps", None)
    policy = hyperparams.pop("policy", "MlpPolicy")
    if isinstance(hyperparams.get("policy_kwargs"), str):
        hyperparams["policy_kwargs"] = eval(hyperparams["policy_kwargs"])

    env = make_vec_env(args.env, n_envs=n_envs, seed=args.seed)
    model = FastTD3(policy, env, seed=args.seed, device=args.device, verbose=1, **hyperparams)
    start = time.perf_counter()
    model.learn(timesteps, log_interval=max(1, 4 * n_envs))
    minutes = (time.perf_counter() - start) / 60

    mean, std = evaluate_policy(model, make_vec_env(args.env, n_envs=10, seed=args.seed + 1000), n_eval_episodes=10)
    save_path = args.save_path or Path(f"fasttd3_{args.env}.zip")
    model.save(save_path)
    print(f"{args.env}: {timesteps} transitions in {minutes:.1f} min, return {mean:.0f} +- {std:.0f}; saved {save_path}")


if __name__ == "__main__":
    main()
