"""Batched envs: a pure-torch pendulum (the tensor-step template) and the EnvPool and MuJoCo Playground backends.

The backends import EnvPool or JAX only when an env is made: importing this module imports neither.
"""

from sb3_fasttd3.envs.envpool import EnvPoolVecEnv, make_envpool_env
from sb3_fasttd3.envs.pendulum import BatchedPendulumEnv
from sb3_fasttd3.envs.playground import PlaygroundVecEnv, make_playground_env

__all__ = ["BatchedPendulumEnv", "EnvPoolVecEnv", "PlaygroundVecEnv", "make_envpool_env", "make_playground_env"]
