"""Env stepping for the rollouts: numpy VecEnvs and tensor-step envs, true final observations, finite checks."""

from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_fasttd3.common.type_aliases import TensorObs
from sb3_fasttd3.common.utils import to_device
from sb3_fasttd3.common.vec_env import has_tensor_step, truncation_flags


class RolloutStep(NamedTuple):
    """One vector step as the rollout needs it: device tensors for the buffer, host values for SB3's bookkeeping."""

    next_obs: TensorObs  # true next observations (final observations where an episode ended)
    last_obs: TensorObs  # observations to act from next (after auto-reset)
    rewards: th.Tensor
    terminations: th.Tensor
    truncations: th.Tensor
    dones: np.ndarray  # host copy, for callbacks and episode counting
    infos: list[dict[str, Any]]
    env_obs: Any  # what the env returned (numpy arrays, or tensors for tensor-step envs)
    env_rewards: Any


class NonFiniteActionsError(ValueError):
    """The policy produced NaN or infinite actions (the envs were not stepped with them)."""


def check_finite(values: np.ndarray | dict[str, np.ndarray], what: str, origin: str) -> None:
    """Refuse NaN or infinite env outputs before they reach the buffer (and the weights)."""
    items = values.items() if isinstance(values, dict) else [(None, values)]
    for key, array in items:
        array = np.asarray(array)
        if np.issubdtype(array.dtype, np.number) and not np.isfinite(array).all():
            bad_envs = np.flatnonzero(~np.isfinite(array.reshape(array.shape[0], -1)).all(axis=1))
            name = what if key is None else f"{what} {key!r}"
            raise ValueError(
                f"The env returned a non-finite {name} from {origin} for env index {bad_envs[0]} "
                f"(all bad env indices: {bad_envs.tolist()}): {array[bad_envs[0]]}"
            )


def check_observation_shapes(obs: Any, observation_space: spaces.Space, n_envs: int, origin: str) -> None:
    """Refuse observations whose shape is not the observation space's (an env whose observations change shape)."""
    parts = observation_space.spaces if isinstance(observation_space, spaces.Dict) else {None: observation_space}
    for key, space in parts.items():
        value = obs if key is None else obs.get(key) if isinstance(obs, dict) else None
        shape = None if value is None else tuple(value.shape)
        if shape != (n_envs, *space.shape):
            name = "observation" if key is None else f"observation {key!r}"
            raise ValueError(
                f"The env returned an {name} of shape {shape} from {origin}, but its observation space {space} "
                f"has shape {tuple(space.shape)} ({n_envs} envs: {(n_envs, *space.shape)}): an env whose observations "
                "change shape cannot be trained on"
            )


class VecEnvStepper:
    """
    Steps a VecEnv for the rollouts and returns its step as device tensors, with the true next
    observation of every env (the final observation where an episode ended). Envs of the
    tensor-step protocol keep their data on the device; other VecEnvs go through numpy.

    :param env: The training envs
    :param device: The training device
    """

    def __init__(self, env: VecEnv, device: th.device):
        self.env = env
        self.device = device
        self.uses_tensor_step = has_tensor_step(env)
        self._action_shape = env.action_space.shape
        self._observation_space = env.observation_space

    def step(self, actions: th.Tensor) -> RolloutStep:
        """
        :param actions: Actions in the action space's bounds, ``(n_envs, action_dim)`` on the training device
        :return: The step
        """
        actions = actions.reshape(self.env.num_envs, *self._action_shape)  # type: ignore[misc]
        return self._step_tensors(actions) if self.uses_tensor_step else self._step_numpy(actions)

    def _step_numpy(self, actions: th.Tensor) -> RolloutStep:
        """Step an ordinary VecEnv; ``info["terminal_observation"]`` gives the true final observations."""
        host_actions = actions.cpu().numpy()
        if not np.isfinite(host_actions).all():
            raise NonFiniteActionsError(
                f"The policy produced non-finite actions: {host_actions[~np.isfinite(host_actions)][:4]}"
            )
        new_obs, rewards, dones, infos = self.env.step(host_actions)
        truncated = truncation_flags(dones, infos)
        next_obs = new_obs
        if dones.any():
            next_obs = {key: value.copy() for key, value in new_obs.items()} if isinstance(new_obs, dict) else new_obs.copy()
            for index in np.flatnonzero(dones):
                terminal_obs = infos[index].get("terminal_observation")
                if terminal_obs is None:
                    continue
                if isinstance(next_obs, dict):
                    for key in next_obs:
                        next_obs[key][index] = terminal_obs[key]
                else:
                    next_obs[index] = terminal_obs
        check_observation_shapes(new_obs, self._observation_space, self.env.num_envs, "step()")
        check_finite(new_obs, "observation", "step()")
        check_finite(next_obs, "terminal observation", "step()")
        check_finite(rewards, "reward", "step()")
        return RolloutStep(
            next_obs=to_device(next_obs, self.device),
            last_obs=to_device(new_obs, self.device),
            rewards=th.as_tensor(rewards, dtype=th.float32, device=self.device),
            terminations=th.as_tensor(dones & ~truncated, device=self.device),
            truncations=th.as_tensor(truncated, device=self.device),
            dones=dones,
            infos=infos,
            env_obs=new_obs,
            env_rewards=rewards,
        )

    def _step_tensors(self, actions: th.Tensor) -> RolloutStep:
        """
        Step an env of the tensor-step protocol: the data stays on the device. The only host
        transfer is one small tensor per step (the done flags with the non-finite checks of the
        actions and the step), needed for SB3's episode bookkeeping and callbacks; episode returns
        follow when episodes end.
        """
        env, device = self.env, self.device
        bad_actions = ~th.isfinite(actions).flatten(1).all(dim=1)
        step = env.step_tensors(actions)  # type: ignore[attr-defined]
        check_observation_shapes(step.observations, self._observation_space, env.num_envs, "step_tensors()")
        next_obs, last_obs = to_device(step.final_observations, device), to_device(step.observations, device)
        rewards = to_device(step.rewards, device)
        terminations, truncations = step.terminations.to(device).bool(), step.truncations.to(device).bool()
        ended = terminations | truncations
        non_finite = ~th.isfinite(rewards)
        for value in (next_obs, last_obs):
            for tensor in value.values() if isinstance(value, dict) else [value]:
                non_finite |= ~th.isfinite(tensor).flatten(1).all(dim=1)
        dones, bad, bad_actions = th.stack([ended, non_finite, bad_actions.to(device)]).cpu().numpy()
        if bad_actions.any():
            raise NonFiniteActionsError(
                f"The policy produced non-finite actions for env indices {np.flatnonzero(bad_actions).tolist()}"
            )
        if bad.any():
            bad_envs = np.flatnonzero(bad)
            raise ValueError(
                f"The env returned a non-finite observation or reward from step_tensors() for env index {bad_envs[0]} "
                f"(all bad env indices: {bad_envs.tolist()})"
            )
        infos: list[dict[str, Any]] = [{} for _ in range(env.num_envs)]
        if dones.any():
            finished = np.flatnonzero(dones)
            returns = step.episode_returns[finished].tolist()
            lengths = step.episode_lengths[finished].tolist()
            for index, episode_return, length in zip(finished, returns, lengths):
                infos[index] = {"episode": {"r": episode_return, "l": length, "t": 0.0}}
        return RolloutStep(next_obs, last_obs, rewards, terminations, truncations, dones, infos, last_obs, rewards)
