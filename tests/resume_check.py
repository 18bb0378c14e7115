"""Runs for tests/test_hardening.py's exact-resume test, each in its own process:

    python tests/resume_check.py uninterrupted <case> <folder>   # learn N1 + N2 transitions in one run
    python tests/resume_check.py first <case> <folder>           # the same run, saved at N1 by a callback, then stopped
    python tests/resume_check.py resume <case> <folder>          # a fresh process: load both files, learn the rest

Each prints the digest of the trained parameters (actor, critic, critic target) and their optimiser states.
"""

import hashlib
import sys
from pathlib import Path

import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.envs import BatchedPendulumEnv
from tests.helpers import RESUME

FIRST, TOTAL = 160, 320
CASES = {
    # name: (algorithm, env maker, arguments)
    "fasttd3-pendulum-fp32": (FastTD3, lambda: make_vec_env("Pendulum-v1", n_envs=4, seed=1), dict(amp=False)),
    "fasttd3-tensor-bf16": (FastTD3, lambda: BatchedPendulumEnv(8, seed=2, max_episode_steps=30), dict(amp=True, n_steps=3)),
    "fastsac-pendulum-fp32": (FastSAC, lambda: make_vec_env("Pendulum-v1", n_envs=4, seed=3), dict(amp=False)),
    # A fitted support (rewards seen, critics' and target critics' atoms) resumes with the rest
    "fasttd3-pendulum-fitted-support": (
        FastTD3,
        lambda: make_vec_env("Pendulum-v1", n_envs=4, seed=5),
        dict(amp=False, v_min="auto", v_max="auto", normalize_reward=False),
    ),
    "fasttd3-halfcheetah-fp32": (FastTD3, lambda: make_vec_env("HalfCheetah-v5", n_envs=2, seed=4), dict(amp=False)),
}


class SaveAndStop(BaseCallback):
    """Saves the model and its replay buffer when ``at`` transitions are reached (a checkpoint), then stops: a crash."""

    def __init__(self, at: int, folder: Path):
        super().__init__()
        self.at, self.folder = at, folder

    def _on_step(self) -> bool:
        if self.model.num_timesteps < self.at:
            return True
        self.model.save(self.folder / "model.zip")
        self.model.save_replay_buffer(self.folder / "buffer.pkl")
        return False


def digest(model) -> str:
    state = [*model.actor.parameters(), *model.critic.parameters(), *model.critic_target.parameters()]
    state += [model.critic.support, model.critic_target.support, model.reward_range]
    for optimizer in (model.actor.optimizer, model.critic.optimizer):
        state += [value for values in optimizer.state.values() for value in values.values()]
    data = b"".join(tensor.detach().cpu().contiguous().numpy().tobytes() for tensor in state)
    return hashlib.sha256(data).hexdigest()[:16]


def main() -> None:
    mode, case, folder = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    th.set_num_threads(1)
    algorithm, make_env, kwargs = CASES[case]
    if mode == "resume":
        model = algorithm.load(folder / "model.zip", env=make_env(), force_reset=False)
        model.load_replay_buffer(folder / "buffer.pkl")
        model.learn(TOTAL - model.num_timesteps, reset_num_timesteps=False)
    else:
        model = algorithm("MlpPolicy", make_env(), seed=0, **{**RESUME, **kwargs})
        model.learn(TOTAL, callback=SaveAndStop(FIRST, folder) if mode == "first" else None)
    print(model.num_timesteps, model._n_updates, digest(model))


if __name__ == "__main__":
    main()
