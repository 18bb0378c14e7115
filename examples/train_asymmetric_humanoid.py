"""Train an asymmetric FastTD3 on the T1 humanoid: the actor sees ``state``, the critic also ``privileged_state``.

    python examples/train_asymmetric_humanoid.py                                          # EnvPool's T1 port, CPU
    python examples/train_asymmetric_humanoid.py --backend playground --variant gpu --device cuda  # the paper's run

Both backends run offline: Playground's T1 reads its robot files from the packaged menagerie (the
``[playground]`` extra), with pushes and domain randomisation off as in the reference. The settings are
the ``hyperparams`` entries of the RL Zoo files: ``fasttd3.yml`` (``--variant cpu``, CPU-sized) or
``fasttd3_gpu.yml`` (``--variant gpu``, the paper's: 1024 envs, batch 32768).
"""

import argparse
import time
from pathlib import Path

import torch as th

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common.callbacks import ProgressLogCallback
from sb3_fasttd3.common.evaluation import evaluate_batched
from sb3_fasttd3.zoo import make_backend_env, tuned_hyperparameters

TASKS = {"envpool": "envpool/T1JoystickFlatTerrain-v1", "playground": "playground/T1JoystickFlatTerrain"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backend", choices=list(TASKS), default="envpool")
    parser.add_argument("--variant", choices=["cpu", "gpu"], default="cpu", help="hyperparameter file")
    parser.add_argument("--timesteps", type=int, default=None, help="default: the entry's n_timesteps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--save-path", type=Path, default=Path("fasttd3_t1_humanoid.zip"))
    args = parser.parse_args()

    env_id = TASKS[args.backend]
    entry = tuned_hyperparameters(env_id, args.variant)
    timesteps = args.timesteps or entry.n_timesteps
    env = make_backend_env(env_id, entry.n_envs, seed=args.seed)
    model = FastTD3(entry.policy, env, seed=args.seed, device=args.device, **entry.kwargs)
    print(f"actor keys {model.policy.actor_keys}, critic-only keys {model.policy.critic_only_keys}, device {model.device}")
    start = time.perf_counter()
    model.learn(timesteps, callback=ProgressLogCallback(interval_seconds=60), progress_bar=True)
    minutes = (time.perf_counter() - start) / 60
    model.save(args.save_path)

    eval_env = make_backend_env(env_id, 16, seed=args.seed + 10_000)
    with th.no_grad():
        mean, std = evaluate_batched(model, eval_env)
    print(f"{env_id}: {timesteps} transitions in {minutes:.1f} min, return {mean:.1f} +- {std:.1f}; saved {args.save_path}")


if __name__ == "__main__":
    main()
