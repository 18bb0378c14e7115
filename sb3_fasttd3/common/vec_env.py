"""The tensor-step protocol: VecEnvs whose data already lives on the training device.

A GPU (or batched torch/JAX) simulator has its observations, rewards and done flags on the
device already; round-tripping them through numpy on every step would cost more than the step.
A :class:`TensorVecEnv` offers :meth:`~TensorVecEnv.step_tensors`, which FastTD3's rollout uses
when the env provides it, and still answers SB3's ordinary numpy ``VecEnv`` API (``reset``,
``step``, ``info["terminal_observation"]``...) for evaluation tools, callbacks and wrappers.
"""

from abc import abstractmethod
from collections.abc import Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from sb3_fasttd3.common.type_aliases import TensorObs


class TensorStep(NamedTuple):
    """One step of all envs, as tensors on the env's device (leading dimension ``num_envs``)."""

    #: Observations after the step; for envs whose episode ended, the first observation of the next one
    observations: TensorObs
    #: Rewards, float32
    rewards: th.Tensor
    #: The episode ended in a terminal state (no bootstrapping)
    terminations: th.Tensor
    #: The episode was cut short (time limit): bootstrap from ``final_observations``
    truncations: th.Tensor
    #: True next observations: the final observation of the episode where it ended, else ``observations``
    final_observations: TensorObs
    #: Return and length of the episode that just ended (meaningful where it ended)
    episode_returns: th.Tensor
    episode_lengths: th.Tensor


def has_tensor_step(env: VecEnv) -> bool:
    """
    Whether ``env`` itself implements the tensor-step protocol.

    The method is looked up on the class, not the instance: SB3's ``VecEnvWrapper`` forwards
    unknown attributes to the wrapped env, and a wrapper that changes observations (such as
    ``VecNormalize``) must not be bypassed through its inner env's ``step_tensors``.
    """
    return callable(getattr(type(env), "step_tensors", None))


def truncation_flags(dones: np.ndarray, infos: list[dict[str, Any]]) -> np.ndarray:
    """:return: Which of the finished envs of an SB3 VecEnv step were truncated (``info["TimeLimit.truncated"]``)."""
    return np.array([bool(done) and info.get("TimeLimit.truncated", False) for done, info in zip(dones, infos)], dtype=bool)


def to_numpy(obs: TensorObs) -> np.ndarray | dict[str, np.ndarray]:
    if isinstance(obs, dict):
        return {key: value.detach().cpu().numpy() for key, value in obs.items()}
    return obs.detach().cpu().numpy()


class TensorVecEnv(VecEnv):
    """
    Base class of batched envs computed with torch tensors (the template for GPU simulators).

    Subclasses implement :meth:`_reset_tensors` and :meth:`_step_tensors` (with auto-reset, the
    true final observation kept); this class tracks episode returns and lengths on the device and
    provides both the tensor API (:meth:`reset_tensors`, :meth:`step_tensors`) and SB3's numpy
    ``VecEnv`` API on top of it.

    :param num_envs: Number of envs in the batch
    :param observation_space: Observation space of one env
    :param action_space: Action space of one env
    :param device: Device of the env's tensors
    """

    def __init__(self, num_envs: int, observation_space: spaces.Space, action_space: spaces.Space, device: th.device | str):
        self.render_mode = None
        self.tensor_device = th.device(device)
        super().__init__(num_envs, observation_space, action_space)
        self._episode_returns = th.zeros(num_envs, device=self.tensor_device)
        self._episode_lengths = th.zeros(num_envs, dtype=th.long, device=self.tensor_device)
        self._pending_seed: int | None = None
        self._actions: th.Tensor | None = None

    # ------------------------------------------------------------------ to implement

    @abstractmethod
    def _reset_tensors(self, seed: int | None) -> TensorObs:
        """Reset every env (seeding the simulator first if ``seed`` is given) and return the observations."""

    @abstractmethod
    def _step_tensors(self, actions: th.Tensor) -> tuple[TensorObs, th.Tensor, th.Tensor, th.Tensor, TensorObs]:
        """
        Step every env with ``actions`` and reset those whose episode ended.

        :return: ``(observations, rewards, terminations, truncations, final_observations)`` as in :class:`TensorStep`
        """

    def _simulator_state(self) -> dict[str, Any]:
        """:return: The simulator's state as a dict of tensors (for snapshots); not implemented by default."""
        raise NotImplementedError(f"{type(self).__name__} cannot be snapshotted")

    def _load_simulator_state(self, state: dict[str, Any]) -> None:
        raise NotImplementedError(f"{type(self).__name__} cannot be snapshotted")

    # ------------------------------------------------------------------ snapshots

    def state_dict(self) -> dict[str, Any]:
        """
        :return: The envs' whole state (episode returns and lengths, and the simulator's), CPU tensors,
            so that a saved model can continue the same episodes (see :mod:`sb3_fasttd3.common.env_state`)
        :raises NotImplementedError: If the subclass does not implement ``_simulator_state``
        """
        state = {"episode_returns": self._episode_returns, "episode_lengths": self._episode_lengths}
        state.update(self._simulator_state())
        return {key: value.cpu().clone() if isinstance(value, th.Tensor) else value for key, value in state.items()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Put the envs back into a state of :meth:`state_dict`."""
        device = self.tensor_device
        self._episode_returns = state["episode_returns"].to(device)
        self._episode_lengths = state["episode_lengths"].to(device)
        self._load_simulator_state({key: value for key, value in state.items() if not key.startswith("episode_")})

    # ------------------------------------------------------------------ tensor API

    def reset_tensors(self) -> TensorObs:
        """Reset every env; a seed set with :meth:`seed` is used for this reset only."""
        seed, self._pending_seed = self._pending_seed, None
        self._episode_returns.zero_()
        self._episode_lengths.zero_()
        return self._reset_tensors(seed)

    def step_tensors(self, actions: th.Tensor) -> TensorStep:
        """
        :param actions: Actions in the action space's bounds, ``(num_envs, *action_shape)``, on any device
        :return: The step, on the env's device
        """
        obs, rewards, terminations, truncations, final_obs = self._step_tensors(actions.to(self.tensor_device))
        self._episode_returns += rewards
        self._episode_lengths += 1
        episode_returns, episode_lengths = self._episode_returns.clone(), self._episode_lengths.clone()
        ongoing = ~(terminations | truncations)
        self._episode_returns *= ongoing
        self._episode_lengths *= ongoing
        return TensorStep(obs, rewards, terminations, truncations, final_obs, episode_returns, episode_lengths)

    # ------------------------------------------------------------------ numpy VecEnv API

    def reset(self) -> VecEnvObs:
        return to_numpy(self.reset_tensors())

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = th.as_tensor(np.asarray(actions), dtype=th.float32, device=self.tensor_device)

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_async() must be called before step_wait()"
        step = self.step_tensors(self._actions)
        dones = (step.terminations | step.truncations).cpu().numpy()
        truncations = step.truncations.cpu().numpy()
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            final_obs = to_numpy(step.final_observations)
            returns, lengths = step.episode_returns.cpu().numpy(), step.episode_lengths.cpu().numpy()
            for index in np.flatnonzero(dones):
                terminal = (
                    {key: value[index] for key, value in final_obs.items()}
                    if isinstance(final_obs, dict)
                    else final_obs[index]
                )
                infos[index] = {
                    "terminal_observation": terminal,
                    "TimeLimit.truncated": bool(truncations[index] and not step.terminations[index]),
                    "episode": {"r": float(returns[index]), "l": int(lengths[index]), "t": 0.0},
                }
        return to_numpy(step.observations), step.rewards.cpu().numpy(), dones, infos

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the simulator at the next reset (one generator for the whole batch)."""
        self._pending_seed = seed
        return [None if seed is None else seed + index for index in range(self.num_envs)]

    def close(self) -> None:
        pass

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        result = getattr(self, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]
