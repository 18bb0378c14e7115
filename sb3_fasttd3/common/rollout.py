"""
The rollouts: env stepping for numpy VecEnvs and tensor-step envs (true final observations, finite checks),
and the rollout loop that stores every transition in the device buffer.
"""

import warnings
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise, VectorizedActionNoise
from stable_baselines3.common.type_aliases import RolloutReturn, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import should_collect_more_steps
from stable_baselines3.common.vec_env import VecEnv

from sb3_fasttd3.common.buffers import DeviceReplayBuffer
from sb3_fasttd3.common.normalization import Moments
from sb3_fasttd3.common.type_aliases import TensorObs
from sb3_fasttd3.common.utils import interrupts_deferred, to_device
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


class DeviceRollouts:
    """
    The rollouts of :class:`~sb3_fasttd3.common.off_policy_algorithm.FastOffPolicyAlgorithm` (SB3's
    ``collect_rollouts``): the envs are stepped with the exploration policy and every transition goes to the
    device buffer without a round trip through numpy; the observation normaliser, the reward scaler's returns,
    the training monitor's episode values and SB3's counters are updated at each vector step.

    A mixin of the algorithm class, which provides the policy, the normalisers, the monitor, the ranks and
    the env stepper; an algorithm provides :meth:`_exploration_actions` and may reset per-env state in
    :meth:`_on_episodes_end`.
    """

    def _start_rollouts(self, envs_reset: bool) -> None:
        """
        Prepare the rollouts of a ``learn()`` call (SB3's action noise vectorised for several envs). After a reset of
        the envs (``envs_reset``), their episodes in the buffer end where they were interrupted, and the first
        observations are checked.
        """
        if self._vec_normalize_env is not None:
            warnings.warn(
                f"{type(self).__name__} normalises observations itself (normalize_obs=True) and stores what the env "
                "returns: VecNormalize's statistics are not re-applied to replayed samples"
            )
        if self.action_noise is not None and self.n_envs > 1 and not isinstance(self.action_noise, VectorizedActionNoise):
            self.action_noise = VectorizedActionNoise(self.action_noise, self.n_envs)
        if envs_reset:
            self.replay_buffer.interrupt_episodes()
            check_observation_shapes(self._last_obs, self.observation_space, self.n_envs, "reset()")
            check_finite(self._last_obs, "observation", "reset()")
        if envs_reset or self._last_obs_tensor is None:
            self._last_obs_tensor = to_device(self._last_obs, self.device)
        self._env_stepper = VecEnvStepper(self.env, self.device)

    def _exploration_actions(self, obs: TensorObs) -> th.Tensor:
        """:return: The exploration policy's actions for ``obs``, scaled to [-1, 1], ``(n_envs, action_dim)``."""
        raise NotImplementedError

    def _on_episodes_end(self, dones: th.Tensor) -> None:
        """Reset per-env exploration state of the envs whose episode ended (``dones``: ``(n_envs,)`` bool)."""

    def collect_rollouts(  # type: ignore[override]
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: DeviceReplayBuffer,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        """
        Step the envs with the exploration policy and store the transitions on the device: uniform random
        actions before ``learning_starts``, then :meth:`_exploration_actions`, plus ``action_noise`` when given
        (as in SB3). Each vector step completes its bookkeeping before the callbacks run (and a Ctrl-C waits for
        it), so that a model saved by a callback, or after an interruption, is consistent and resumes the rollout
        where it was.
        """
        self.policy.set_training_mode(False)
        num_collected_steps, num_collected_episodes = self._rollout_position
        assert train_freq.frequency > 0, "Should at least collect one step or episode."
        if env.num_envs > 1:
            assert train_freq.unit == TrainFrequencyUnit.STEP, "You must use only one env when doing episodic training."

        callback.on_rollout_start()
        while should_collect_more_steps(train_freq, num_collected_steps, num_collected_episodes):
            # (Episodes are counted over all ranks in a distributed run, so that every rank decides alike)
            episodes_before = self._episode_num
            with interrupts_deferred():
                step = self._rollout_step(env, replay_buffer, action_noise, learning_starts)
                num_collected_steps += 1
                num_collected_episodes += self._episode_num - episodes_before
                self._rollout_position = (num_collected_steps, num_collected_episodes)
            # SB3's names for callbacks that read the rollout's locals
            new_obs, rewards, dones, infos = step.env_obs, step.env_rewards, step.dones, step.infos
            callback.update_locals(locals())
            if not callback.on_step():
                return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training=False)
            # Dump once when the episode count passes a multiple of log_interval
            if log_interval is not None and self._episode_num // log_interval > episodes_before // log_interval:
                self.dump_logs()

        callback.on_rollout_end()
        self._rollout_position = (0, 0)
        return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training=True)

    def _rollout_step(
        self, env: VecEnv, replay_buffer: DeviceReplayBuffer, action_noise: ActionNoise | None, learning_starts: int
    ) -> RolloutStep:
        """One vector step: act, step the envs, store the transitions, and update every per-env and counting state."""
        obs = self._last_obs_tensor
        assert obs is not None
        normalizer = self.policy.obs_normalizer
        normalizer.merge(self._ranks.merge_moments(normalizer.moments(obs), th.zeros(0, device=self.device))[0])
        with th.no_grad():
            if self.num_timesteps < learning_starts:
                scaled_actions = 2.0 * th.rand((env.num_envs, self.policy.action_dim), device=self.device) - 1.0
            else:
                scaled_actions = self._exploration_actions(obs)
            if action_noise is not None:
                noise = th.as_tensor(action_noise(), dtype=th.float32, device=self.device)
                scaled_actions = (scaled_actions + noise.reshape(scaled_actions.shape)).clamp(-1.0, 1.0)
            actions = self.policy.unscale_action_tensor(scaled_actions)
            values = self._twin_q_values(normalizer(obs), scaled_actions)

        try:
            step = self._env_stepper.step(actions)
        except NonFiniteActionsError:
            # Usually non-finite weights: say so, naming the loss and the update where it began
            self._check_health()
            raise
        replay_buffer.store(obs, step.next_obs, scaled_actions, step.rewards, step.terminations, step.truncations)
        self._last_obs, self._last_obs_tensor = step.env_obs, step.last_obs
        ended = step.terminations | step.truncations
        self._on_episodes_end(ended)
        self._monitor.record_episodes(values, self._rewards_in_critic_units(step.rewards), ended)
        self._episode_num += self._merge_step_statistics(step.rewards, ended, int(step.dones.sum()))

        self.num_timesteps += env.num_envs
        self._update_info_buffer(step.infos, step.dones)
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        if step.dones.any() and action_noise is not None:
            finished = np.flatnonzero(step.dones).tolist()
            action_noise.reset(**(dict(indices=finished) if env.num_envs > 1 else {}))
        return step

    def _merge_step_statistics(self, rewards: th.Tensor, ended: th.Tensor, n_finished: int) -> int:
        """
        Widen the range of rewards seen (which a fitted support holds); with ``normalize_reward``, update the per-env
        discounted returns and merge them into the reward scaler; count the episodes that ended at this step. All
        over the ranks, in one collective.

        :return: The number of episodes that ended at this step over all ranks
        """
        moments: dict[str, Moments] = {}
        max_abs_return = th.zeros((), device=self.device)
        if self.normalize_reward:
            self.discounted_returns = self.gamma * self.discounted_returns + rewards
            moments["returns"] = Moments.of(self.discounted_returns)
            max_abs_return = self.discounted_returns.abs().max()
        maxima = th.stack([max_abs_return, -rewards.min().float(), rewards.max().float()])
        moments, maxima, n_finished = self._ranks.merge_step(moments, maxima, n_finished)
        # (Starting from 0, the value after a termination, which the support holds)
        low, high = th.minimum(self.reward_range[0], -maxima[1]), th.maximum(self.reward_range[1], maxima[2])
        self.reward_range = th.stack([low, high])
        if self.normalize_reward:
            self.reward_scaler.merge(moments["returns"], maxima[0])
            self.discounted_returns = self.discounted_returns * (~ended)
        return n_finished
