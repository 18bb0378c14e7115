"""End-to-end throughput: env transitions/s of FastTD3's ``learn()``, and of the envs alone.

For each task, number of envs and VecEnv class, the table gives the transitions/s of stepping
the envs with random actions (the simulator's ceiling) and of a full ``learn()`` with the task's
``hyperparams/fasttd3.yml`` settings (rollout, storage and 2 gradient steps per vector step),
measured after ``learning_starts``. Use it to pick ``n_envs`` and the VecEnv class for a machine.

    python benchmarks/env_throughput.py --envs HalfCheetah-v5 Humanoid-v5 envpool/Humanoid-v5 --n-envs 16 64 128
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

sys.path.insert(0, str(Path(__file__).parent))
from common import load_hyperparams, machine_info, to_constructor_kwargs

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.zoo import backend_task, make_backend_env

VEC_ENVS = {"dummy": (DummyVecEnv, None), "subproc": (SubprocVecEnv, {"start_method": "fork"})}


def make_env(env_id: str, n_envs: int, vec_env: str):
    if backend_task(env_id) is not None:
        return make_backend_env(env_id, n_envs, seed=0)  # one batched env: its own worker threads
    vec_env_cls, vec_env_kwargs = VEC_ENVS[vec_env]
    return make_vec_env(env_id, n_envs=n_envs, seed=0, vec_env_cls=vec_env_cls, vec_env_kwargs=vec_env_kwargs)


def env_steps_per_second(env, seconds: float) -> float:
    env.reset()
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(rng.uniform(low, high, size=(env.num_envs, *env.action_space.shape)).astype(np.float32))
        steps += 1
    return steps * env.num_envs / (time.perf_counter() - start)


def learn_transitions_per_second(env_id: str, env, seconds: float) -> float:
    _, hyperparams = load_hyperparams("fasttd3", env_id)
    kwargs = to_constructor_kwargs(hyperparams, env.action_space.shape[0])
    model = FastTD3(hyperparams.get("policy", "MlpPolicy"), env, seed=0, **kwargs)
    # Past learning_starts (random actions, no updates) and the first updates
    model.learn(model.learning_starts + 4 * env.num_envs)
    transitions, start = model.num_timesteps, time.perf_counter()
    while time.perf_counter() - start < seconds:
        model.learn(4 * env.num_envs, reset_num_timesteps=False)
    return (model.num_timesteps - transitions) / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="*", default=["HalfCheetah-v5", "Humanoid-v5"])
    parser.add_argument("--n-envs", nargs="*", type=int, default=[16, 64, 128])
    parser.add_argument("--vec-envs", nargs="*", default=["dummy", "subproc"], choices=list(VEC_ENVS))
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement time per cell")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args()
    if args.threads is not None:
        th.set_num_threads(args.threads)

    info = machine_info()
    print(f"Machine: {info['cpu']}, {info['cores']} cores; torch {info['torch']}, {th.get_num_threads()} threads")
    print()
    print("| task | n_envs | VecEnv | env steps/s (random actions) | learn() transitions/s |")
    print("|---|---|---|---|---|")
    for env_id in args.envs:
        for n_envs in args.n_envs:
            # A prefixed id (envpool/...) is one batched env: no VecEnv class to compare
            for vec_env in ["batched"] if backend_task(env_id) else args.vec_envs:
                env = make_env(env_id, n_envs, vec_env)
                raw = env_steps_per_second(env, args.seconds / 4)
                learning = learn_transitions_per_second(env_id, env, args.seconds)
                env.close()
                print(f"| {env_id} | {n_envs} | {vec_env} | {raw:,.0f} | {learning:,.0f} |", flush=True)


if __name__ == "__main__":
    main()
