"""Which observation features a trained model's normaliser saw drift: the per-feature view behind ``train/obs_mean_abs_max``.

Loads a model saved by ``learning.py --save-model``, lists the features with the largest ``|running mean|`` (the
normaliser's statistics over every observation of training) with their running std, and beside them the mean
and the range of the same feature over deterministic evaluation episodes of the trained policy.

Example (HalfCheetah-v5's feature 1 is the body pitch, in radians: near +-pi the cheetah runs on its back)::

    python benchmarks/normalizer_features.py --model fp32_seed2.zip --env HalfCheetah-v5 --top 5
"""

import argparse

import numpy as np
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3.zoo import algorithm_classes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="a zip saved by learning.py --save-model")
    parser.add_argument("--algo", choices=sorted(algorithm_classes()), default="fasttd3")
    parser.add_argument("--env", required=True, help="a gymnasium id (the model's task)")
    parser.add_argument("--top", type=int, default=5, help="how many features to list")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=10_000)
    args = parser.parse_args()

    model = algorithm_classes()[args.algo].load(args.model, device="cpu")
    normalizers = model.policy.obs_normalizer.normalizers
    if len(normalizers) != 1:
        raise ValueError("normalizer_features.py reads Box observations only (one normaliser)")
    (normalizer,) = normalizers.values()
    running_mean = normalizer.mean.double().numpy()
    running_std = normalizer.var.double().sqrt().numpy()

    env = make_vec_env(args.env, n_envs=args.episodes, seed=args.seed)
    observations, obs, done = [], env.reset(), np.zeros(args.episodes, dtype=bool)
    while not done.all():  # the first episode of each env, until the last one ends
        observations.append(obs[~done])
        action, _ = model.predict(obs, deterministic=True)
        obs, _, dones, _ = env.step(action)
        done |= dones
    visited = np.concatenate(observations)

    print(f"{args.model}: {model.num_timesteps} transitions; {len(visited)} evaluation steps over {args.episodes} episodes")
    print("| feature | running mean | running std | evaluation mean | evaluation min | evaluation max |")
    print("|---|---|---|---|---|---|")
    for feature in np.argsort(-np.abs(running_mean))[: args.top]:
        column = visited[:, feature]
        print(
            f"| {feature} | {running_mean[feature]:.3f} | {running_std[feature]:.3f} | {column.mean():.3f} "
            f"| {column.min():.3f} | {column.max():.3f} |"
        )


if __name__ == "__main__":
    main()
