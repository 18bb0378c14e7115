"""EnvPool backend: C++ batched envs (gymnasium MuJoCo v5 tasks, Playground humanoid ports) as a VecEnv.

EnvPool resets an env one step late: the step that returns ``done`` carries the final
observation, and the *next* step of that env is a reset step whose action is ignored and whose
reward is 0. :class:`EnvPoolVecEnv` hides it: right after a step where envs finished, it steps
only those envs once more (EnvPool accepts a subset of env ids), so every step it returns is a
real transition, with the true final observation kept apart and the reset observation ready to
act from. The reset step itself is never returned, so it can never be stored as a transition.
"""

import difflib
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_fasttd3.common.type_aliases import TensorObs
from sb3_fasttd3.common.utils import to_device
from sb3_fasttd3.common.vec_env import TensorVecEnv

INSTALL_HINT = "EnvPool is not installed: pip install 'sb3-fasttd3[envpool]' (EnvPool 1.2.5 ships its assets in its wheels)"


def _float32_space(space: spaces.Space) -> spaces.Space:
    """The same Box (or Dict of Boxes) with float32 values: FastTD3 works in float32."""
    if isinstance(space, spaces.Dict):
        return spaces.Dict({key: _float32_space(value) for key, value in space.spaces.items()})
    assert isinstance(space, spaces.Box)
    return spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), space.shape, np.float32)


class EnvPoolVecEnv(TensorVecEnv):
    """
    An EnvPool pool as a VecEnv: the numpy VecEnv API plus the tensor-step protocol, with
    gymnasium's auto-reset semantics (final observation in ``final_observations`` /
    ``info["terminal_observation"]``, truncation told apart from termination).

    :param pool: A pool made with ``envpool.make(task_id, env_type="gymnasium", ...)``
    :param device: Device of the returned tensors
    """

    def __init__(self, pool: Any, device: th.device | str = "cpu"):
        self.pool = pool
        self._action_dtype = pool.action_space.dtype
        num_envs = pool.config["num_envs"]
        super().__init__(num_envs, _float32_space(pool.observation_space), _float32_space(pool.action_space), device)
        self._all_ids = np.arange(num_envs, dtype=np.int32)

    def _reset_tensors(self, seed: int | None) -> TensorObs:
        # EnvPool is seeded when the pool is made (make_envpool_env(seed=...)); a later seed cannot be applied
        obs, _ = self.pool.reset()
        return to_device(obs, self.tensor_device)

    def _step_tensors(self, actions: th.Tensor) -> tuple[TensorObs, th.Tensor, th.Tensor, th.Tensor, TensorObs]:
        raw_actions = actions.detach().cpu().numpy().astype(self._action_dtype)
        obs, rewards, terminations, truncations, _ = self.pool.step(raw_actions, self._all_ids)
        ended = terminations | truncations
        final_obs = obs
        if ended.any():
            # Step the finished envs through EnvPool's reset step now: its action is ignored
            finished = np.flatnonzero(ended).astype(np.int32)
            reset_obs, *_ = self.pool.step(np.zeros_like(raw_actions[finished]), finished)
            if isinstance(obs, dict):
                obs = {key: value.copy() for key, value in obs.items()}
                for key in obs:
                    obs[key][finished] = reset_obs[key]
            else:
                obs = obs.copy()
                obs[finished] = reset_obs
        # Termination wins when both flags are set
        truncations = truncations & ~terminations
        device = self.tensor_device
        return (
            to_device(obs, device),
            to_device(rewards, device),
            to_device(terminations, device, th.bool),
            to_device(truncations, device, th.bool),
            to_device(final_obs, device),
        )

    def close(self) -> None:
        self.pool.close()


def make_envpool_env(
    task_id: str,
    n_envs: int = 64,
    seed: int = 0,
    device: th.device | str = "cpu",
    num_threads: int = 0,
    **envpool_kwargs: Any,
) -> EnvPoolVecEnv:
    """
    Make an EnvPool pool of ``n_envs`` envs of ``task_id`` as a VecEnv for FastTD3.

    :param task_id: EnvPool task, e.g. ``"Humanoid-v5"`` or ``"T1JoystickFlatTerrain-v1"``
        (asymmetric ``state`` / ``privileged_state`` observations: use ``"MultiInputPolicy"``)
    :param n_envs: Number of envs stepped together
    :param seed: Seed of the pool (env ``i`` is seeded from it by EnvPool)
    :param device: Device of the tensors the tensor-step protocol returns
    :param num_threads: EnvPool worker threads (0: EnvPool's default)
    :param envpool_kwargs: Other ``envpool.make`` arguments (e.g. ``max_episode_steps``)
    :raises ImportError: If EnvPool is not installed, naming the extra to install
    :raises ValueError: For an unknown task, listing the close matches
    """
    try:
        import envpool
    except ImportError as error:
        raise ImportError(INSTALL_HINT) from error
    tasks = list(envpool.list_all_envs())
    if task_id not in tasks:
        matches = difflib.get_close_matches(task_id, tasks, n=5, cutoff=0.4)
        raise ValueError(f"Unknown EnvPool task {task_id!r}; close matches: {matches or 'none'}")
    # EnvPool takes int32 seeds (RL Zoo draws uint32 ones)
    pool = envpool.make(
        task_id, env_type="gymnasium", num_envs=n_envs, seed=seed % 2**31, num_threads=num_threads, **envpool_kwargs
    )
    return EnvPoolVecEnv(pool, device)
