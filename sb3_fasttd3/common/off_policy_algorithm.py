"""The machinery FastTD3 and FastSAC share: device buffer, rollouts, normalisers, logging and checkpoints."""

import inspect
import io
import pathlib
import pickle
import warnings
from collections import deque
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm, maybe_make_env
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import ActionNoise, VectorizedActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import (
    GymEnv,
    MaybeCallback,
    PyTorchObs,
    RolloutReturn,
    Schedule,
    TrainFreq,
    TrainFrequencyUnit,
)
from stable_baselines3.common.utils import FloatSchedule, get_parameters_by_name, should_collect_more_steps
from stable_baselines3.common.vec_env import VecEnv

from sb3_fasttd3.common.acceleration import CompiledFunction, autocast, resolve_amp, resolve_compile_mode
from sb3_fasttd3.common.buffers import DeviceReplayBuffer, DeviceReplaySamples, check_buffer_size, observation_shapes
from sb3_fasttd3.common.checkpoints import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    atomic_file,
    capture_rng_states,
    check_checkpoint,
    final_path,
    restore_rng_states,
)
from sb3_fasttd3.common.diagnostics import EpisodeValueTracker, clip_gradients, normalizer_statistics
from sb3_fasttd3.common.distributed import DataParallel, is_main_process, rank_device
from sb3_fasttd3.common.distributional import categorical_projection, expectation, pessimistic_distribution
from sb3_fasttd3.common.env_state import restore_vec_env, snapshot_vec_env
from sb3_fasttd3.common.health import (
    CHECK_INTERVAL,
    SUPPORT_CLIPPED_LIMIT,
    TrainingDivergedError,
    TrainingHealth,
    non_finite_parameters,
)
from sb3_fasttd3.common.normalization import Moments, RewardScaler
from sb3_fasttd3.common.policies import FastPolicy
from sb3_fasttd3.common.rollout import (
    NonFiniteActionsError,
    RolloutStep,
    VecEnvStepper,
    check_finite,
    check_observation_shapes,
)
from sb3_fasttd3.common.simba import hyper_weights, project_to_sphere
from sb3_fasttd3.common.type_aliases import TensorObs
from sb3_fasttd3.common.utils import CosineSchedule, DeviceMeans, interrupts_deferred, to_device, weighted_mean
from sb3_fasttd3.common.validation import check_spaces
from sb3_fasttd3.common.vec_env import to_numpy
from sb3_fasttd3.version import __version__

SelfFastOffPolicyAlgorithm = TypeVar("SelfFastOffPolicyAlgorithm", bound="FastOffPolicyAlgorithm")

#: Slots per env when ``buffer_size=None``, and vector steps of random actions when ``learning_starts=None``
DEFAULT_SLOTS_PER_ENV = 10240
DEFAULT_WARMUP_STEPS = 10


class FastOffPolicyAlgorithm(OffPolicyAlgorithm):
    """
    Base class of the algorithms of this package: SB3's ``OffPolicyAlgorithm`` with a replay
    buffer on the training device (allocated by ``learn()``), rollouts that keep their data on
    the device, running normalisers of observations (in the policy) and of rewards, training
    statistics accumulated on the device, bf16 autocast and ``torch.compile`` settings, and
    checkpoints that record their format.

    A subclass validates its arguments (:func:`~sb3_fasttd3.common.validation.check_off_policy_arguments`
    and its own), builds its policy in :meth:`_setup_model` (calling this class's), and provides
    :meth:`_exploration_actions` and ``train``. Arguments are those of SB3's ``OffPolicyAlgorithm``
    and of :class:`~sb3_fasttd3.FastTD3`, which documents them.
    """

    policy: FastPolicy
    replay_buffer: DeviceReplayBuffer | None  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[FastPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule,
        buffer_size: int | None,
        learning_starts: int | None,
        batch_size: int,
        tau: float,
        gamma: float,
        train_freq: int | tuple[int, str],
        gradient_steps: int,
        action_noise: ActionNoise | None,
        replay_buffer_class: type[DeviceReplayBuffer] | None,
        replay_buffer_kwargs: dict[str, Any] | None,
        optimize_memory_usage: bool,
        n_steps: int,
        use_cdq: bool,
        num_atoms: int,
        v_min: float,
        v_max: float,
        normalize_obs: bool,
        normalize_reward: bool,
        max_grad_norm: float | None,
        amp: bool | str,
        compile: bool | str,
        distributed: bool | str,
        stats_window_size: int,
        policy_kwargs: dict[str, Any] | None,
        tensorboard_log: str | None,
        verbose: int,
        seed: int | None,
        device: th.device | str,
    ):
        # Only rank 0 of a distributed launch prints; each rank trains on its own GPU
        if distributed is not False and not is_main_process():
            verbose = 0
        device = rank_device(device, distributed)
        try:
            super().__init__(
                policy,
                env,
                learning_rate,
                buffer_size,  # type: ignore[arg-type]
                learning_starts,  # type: ignore[arg-type]
                batch_size,
                tau,
                gamma,
                train_freq,
                gradient_steps,
                action_noise=action_noise,
                replay_buffer_class=replay_buffer_class,
                replay_buffer_kwargs=replay_buffer_kwargs,
                optimize_memory_usage=optimize_memory_usage,
                n_steps=n_steps,
                policy_kwargs=policy_kwargs,
                stats_window_size=stats_window_size,
                tensorboard_log=tensorboard_log,
                verbose=verbose,
                device=device,
                seed=seed,
                sde_support=False,
                support_multi_env=True,
                supported_action_spaces=(spaces.Box,),
            )
        except AssertionError:
            # SB3's check of the supported action spaces, reworded
            if hasattr(self, "action_space") and not isinstance(self.action_space, spaces.Box):
                check_spaces(type(self).__name__, self.observation_space, self.action_space)
            raise
        self.use_cdq = use_cdq
        self.num_atoms = num_atoms
        self.v_min = v_min
        self.v_max = v_max
        self.normalize_obs = normalize_obs
        self.normalize_reward = normalize_reward
        self.max_grad_norm = max_grad_norm
        self.amp = amp
        self.compile = compile
        self.distributed = distributed
        # The ranks training this model together (found by _setup_model); None for a single process
        self._data_parallel: DataParallel | None = None
        self._fasttd3_checkpoint_format = CHECKPOINT_FORMAT
        self._fasttd3_version = __version__
        self._fasttd3_algorithm = type(self).__name__
        # Set by save() for the file only: the random generators' states and the envs' snapshot
        self._rng_states: dict[str, Any] | None = None
        self._env_snapshot: bytes | None = None
        # Steps (and episodes) of the current rollout already collected, so that a run saved in a
        # callback during a rollout resumes it where it was (0 between rollouts)
        self._rollout_position = (0, 0)
        # The file the last save() wrote (named when training diverges)
        self._last_checkpoint: str | None = None
        self._last_obs_tensor: TensorObs | None = None
        if self.env is not None:
            check_spaces(type(self).__name__, self.observation_space, self.action_space)
            self._resolve_per_env_defaults()

    @classmethod
    def _shared_arguments(cls, arguments: dict[str, Any]) -> dict[str, Any]:
        """:return: The arguments of this base class's constructor, taken from a subclass constructor's ``locals()``."""
        names = list(inspect.signature(FastOffPolicyAlgorithm.__init__).parameters)[1:]
        return {name: arguments[name] for name in names}

    # ------------------------------------------------------------------ setup

    def _check_sizes(self) -> None:
        """Refuse a batch smaller than the number of envs and a buffer too small or too large, before allocating."""
        if self.batch_size < self.n_envs:
            raise ValueError(
                f"batch_size={self.batch_size} is smaller than n_envs={self.n_envs}: "
                "each gradient step draws batch_size // n_envs samples from every env"
            )
        if self.batch_size % self.n_envs != 0:
            warnings.warn(
                f"batch_size={self.batch_size} is not a multiple of n_envs={self.n_envs}: "
                f"each gradient step uses {self.batch_size // self.n_envs * self.n_envs} samples"
            )
        check_buffer_size(self.buffer_size, self.n_envs, self.n_steps, self.observation_space, self.action_space, self.device)

    def _setup_lr_schedule(self) -> None:
        learning_rate_end = self.policy_kwargs.get("learning_rate_end")
        if learning_rate_end is None:
            self.lr_schedule = FloatSchedule(self.learning_rate)
        elif callable(self.learning_rate):
            raise ValueError("policy_kwargs['learning_rate_end'] needs a float learning_rate, not a schedule")
        else:
            self.lr_schedule = CosineSchedule(self.learning_rate, learning_rate_end)

    def _resolve_per_env_defaults(self) -> None:
        """``buffer_size=None`` and ``learning_starts=None`` mean "per env": resolved once the number of envs is known."""
        if self.buffer_size is None:
            self.buffer_size = DEFAULT_SLOTS_PER_ENV * self.n_envs
        if self.learning_starts is None:
            self.learning_starts = DEFAULT_WARMUP_STEPS * self.n_envs

    def _setup_model(self) -> None:
        self._data_parallel = DataParallel.detect(self.distributed, self.device)
        if self._data_parallel is not None and not self._data_parallel.is_main:
            self.verbose = 0
        self._resolve_per_env_defaults()
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        # The buffer is allocated by learn(): loading a model to evaluate it must not reserve its memory
        policy_kwargs = {key: value for key, value in self.policy_kwargs.items() if key != "learning_rate_end"}
        self.policy = self.policy_class(
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            num_atoms=self.num_atoms,
            v_min=self.v_min,
            v_max=self.v_max,
            normalize_obs=self.normalize_obs,
            **policy_kwargs,
        ).to(self.device)
        if self.verbose >= 1 and isinstance(self.observation_space, spaces.Dict):
            print(f"{type(self).__name__}: {self.policy.describe_keys()}")
        self._create_aliases()
        self.reward_scaler = RewardScaler(min(abs(self.v_min), abs(self.v_max))).to(self.device)
        self._setup_exploration()
        # Per-env discounted returns, for reward scaling (saved with the model)
        self.discounted_returns = th.zeros(self.n_envs, device=self.device)
        self._train_stats = DeviceMeans()
        self._episode_values = EpisodeValueTracker(self.n_envs, self.gamma, self.device)
        self._health = TrainingHealth(self.device)
        self._next_health_check = self._n_updates + CHECK_INTERVAL
        self._convert_train_freq()
        self._use_amp = resolve_amp(self.amp, self.device)
        self._compile_mode = resolve_compile_mode(self.compile)
        self._cudagraph_steps = self._compile_mode in ("reduce-overhead", "max-autotune") and self.device.type == "cuda"
        self._setup_compiled_functions()
        if self._data_parallel is not None:
            # Every rank starts from rank 0's networks and normaliser statistics
            self._data_parallel.broadcast_([*self.policy.state_dict().values(), *self.reward_scaler.state_dict().values()])

    def set_random_seed(self, seed: int | None = None) -> None:
        """
        SB3's seeding; in a distributed run rank ``r`` uses ``seed + r * n_envs``, so that the ranks' envs
        (seeded ``seed + i`` by their VecEnv) and exploration noise all differ.
        """
        data_parallel = getattr(self, "_data_parallel", None)
        if seed is not None and data_parallel is not None:
            seed += data_parallel.rank * self.n_envs
        super().set_random_seed(seed)

    @property
    def _is_main_process(self) -> bool:
        """Whether this process logs and writes files: rank 0 of a distributed run, or a single process."""
        return self._data_parallel is None or self._data_parallel.is_main

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        self._critic_params = list(self.critic.parameters())
        self._critic_target_params = list(self.critic_target.parameters())
        # What the critic loss trains (not a features extractor shared with the actor)
        self._critic_trained_params = [p for group in self.critic.optimizer.param_groups for p in group["params"]]
        # SimbaV2 weight matrices, kept on the unit sphere after each step of their optimiser
        self._sphere_weights = {
            self.actor.optimizer: hyper_weights(self.actor),
            self.critic.optimizer: [w for w in hyper_weights(self.critic) if any(w is p for p in self._critic_trained_params)],
        }
        # Running statistics of normalisation layers in custom features extractors: copied, as SB3's TD3 does
        self._critic_batch_norm_stats = get_parameters_by_name(self.critic, ["running_"])
        self._critic_target_batch_norm_stats = get_parameters_by_name(self.critic_target, ["running_"])

    def _setup_exploration(self) -> None:
        """Create the algorithm's per-env exploration state (called right after the policy is built)."""

    def _setup_compiled_functions(self) -> None:
        """Wrap the losses and the rollout policy in :class:`CompiledFunction` (``self._compile_mode``)."""

    def _compiled(self, function: Any, name: str) -> CompiledFunction:
        """:return: ``function`` compiled with this model's ``compile`` setting."""
        return CompiledFunction(function, self._compile_mode, name)

    @property
    def _network_dtype(self) -> th.dtype:
        """The dtype the networks compute in: their inputs are rounded to it once, by the normalisers."""
        return th.bfloat16 if self._use_amp else th.float32

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        assert self.env is not None, "You must set the environment before calling learn()"
        envs_reset = reset_num_timesteps or self._last_obs is None
        if self.replay_buffer is None:
            self._check_sizes()
            buffer_class = self.replay_buffer_class or DeviceReplayBuffer
            self.replay_buffer = buffer_class(
                self.buffer_size,
                self.observation_space,
                self.action_space,
                device=self.device,
                n_envs=self.n_envs,
                n_steps=self.n_steps,
                gamma=self.gamma,
                optimize_memory_usage=self.optimize_memory_usage,
                **self.replay_buffer_kwargs,
            )
        # n-step returns are computed at sample time, so these may change between runs
        self.replay_buffer.set_n_step_return(self.n_steps, self.gamma)
        if self._vec_normalize_env is not None:
            warnings.warn(
                f"{type(self).__name__} normalises observations itself (normalize_obs=True) and stores what the env "
                "returns: VecNormalize's statistics are not re-applied to replayed samples"
            )
        if self.action_noise is not None and self.n_envs > 1 and not isinstance(self.action_noise, VectorizedActionNoise):
            self.action_noise = VectorizedActionNoise(self.action_noise, self.n_envs)
        if not self._is_main_process:
            # Rank 0 alone logs: the other ranks' logger writes nothing (and creates no TensorBoard folder)
            self.set_logger(Logger(folder=None, output_formats=[]))
            progress_bar = False
        # (OffPolicyAlgorithm._setup_learn only adds, to this, the truncation of the last episode in its
        # numpy buffer; the device buffer ends interrupted episodes itself, below)
        total_timesteps, callback = BaseAlgorithm._setup_learn(
            self, total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        if envs_reset:
            # The envs were reset: the episodes in the buffer end where they were interrupted
            self.replay_buffer.interrupt_episodes()
            check_observation_shapes(self._last_obs, self.observation_space, self.n_envs, "reset()")
            check_finite(self._last_obs, "observation", "reset()")  # type: ignore[arg-type]
        if envs_reset or self._last_obs_tensor is None:
            self._last_obs_tensor = to_device(self._last_obs, self.device)  # type: ignore[arg-type]
        self._env_stepper = VecEnvStepper(self.env, self.device)
        # A model loaded for a different number of envs starts fresh per-env state
        if self.discounted_returns.shape[0] != self.n_envs:
            self._setup_exploration()
            self.discounted_returns = th.zeros(self.n_envs, device=self.device)
        return total_timesteps, callback

    # ------------------------------------------------------------------ rollouts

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
        Step the envs with the exploration policy and store the transitions on the device.

        Actions are uniform random before ``learning_starts``, then those of
        :meth:`_exploration_actions`; ``action_noise``, when given, is added to them (as in SB3).
        Each vector step completes all its bookkeeping before the callbacks run (and a Ctrl-C waits
        for it), so that a model saved by a callback, or after an interruption, is consistent and
        resumes the rollout where it was.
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
        self.policy.obs_normalizer.merge(self._merged_over_ranks(self.policy.obs_normalizer.moments(obs)))
        with th.no_grad():
            if self.num_timesteps < learning_starts:
                scaled_actions = 2.0 * th.rand((env.num_envs, self.policy.action_dim), device=self.device) - 1.0
            else:
                scaled_actions = self._exploration_actions(obs)
            if action_noise is not None:
                noise = th.as_tensor(action_noise(), dtype=th.float32, device=self.device)
                scaled_actions = (scaled_actions + noise.reshape(scaled_actions.shape)).clamp(-1.0, 1.0)
            actions = self.policy.unscale_action_tensor(scaled_actions)
            values = self._twin_q_values(self.policy.obs_normalizer(obs), scaled_actions)

        try:
            step = self._env_stepper.step(actions)
        except NonFiniteActionsError:
            # Usually non-finite weights: say so, naming the loss and the update where it began
            self._check_training_health()
            raise
        replay_buffer.store(obs, step.next_obs, scaled_actions, step.rewards, step.terminations, step.truncations)
        self._last_obs, self._last_obs_tensor = step.env_obs, step.last_obs
        ended = step.terminations | step.truncations
        self._on_episodes_end(ended)
        self._record_episode_values(values, step.rewards, ended)
        n_finished = int(step.dones.sum())
        if self.normalize_reward:
            self.discounted_returns = self.gamma * self.discounted_returns + step.rewards
        self._episode_num += self._merge_step_statistics(n_finished)
        if self.normalize_reward:
            self.discounted_returns = self.discounted_returns * (~ended)

        self.num_timesteps += env.num_envs
        self._update_info_buffer(step.infos, step.dones)
        self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
        if n_finished > 0 and action_noise is not None:
            finished = np.flatnonzero(step.dones).tolist()
            action_noise.reset(**(dict(indices=finished) if env.num_envs > 1 else {}))
        return step

    def _rewards_in_critic_units(self, rewards: th.Tensor) -> th.Tensor:
        """:return: ``rewards`` as the critics learn them: scaled by the reward scaler with ``normalize_reward``."""
        return self.reward_scaler(rewards) if self.normalize_reward else rewards

    def _record_episode_values(self, values: th.Tensor, rewards: th.Tensor, ended: th.Tensor) -> None:
        """Add the critic's start values and the realised discounted returns of the episodes that just ended."""
        with th.no_grad():
            start_values, returns, n_ended = self._episode_values.step(values, self._rewards_in_critic_units(rewards), ended)
        self._train_stats.add_weighted("q_episode_start", start_values, n_ended)
        self._train_stats.add_weighted("discounted_return", returns, n_ended)

    def _merged_over_ranks(self, moments: dict[str, Moments]) -> dict[str, Moments]:
        """:return: The moments of all ranks' batches together (``moments`` itself in a single process)."""
        if self._data_parallel is None or not moments:
            return moments
        return self._data_parallel.merge_moments(moments, th.zeros(0, device=self.device))[0]

    def _merge_step_statistics(self, n_finished: int) -> int:
        """
        Merge the current discounted returns into the reward scaler (with ``normalize_reward``), and count
        the episodes that ended: over all ranks in a distributed run (one all-gather).

        :param n_finished: The number of this process's episodes that ended at this step
        :return: The number of episodes that ended at this step over all ranks (so that every rank
            dumps its logs, which gathers the ranks' episode statistics, at the same step)
        """
        returns = self.discounted_returns
        moments = {"returns": Moments.of(returns)} if self.normalize_reward else {}
        if self._data_parallel is None:
            if self.normalize_reward:
                self.reward_scaler.merge(moments["returns"], returns.abs().max())
            return n_finished
        max_abs_return = returns.abs().max() if self.normalize_reward else th.zeros((), device=self.device)
        moments, gathered = self._data_parallel.merge_moments(
            moments, th.stack([max_abs_return, th.full((), float(n_finished), device=self.device)])
        )
        if self.normalize_reward:
            self.reward_scaler.merge(moments["returns"], gathered[:, 0].max())
        return int(gathered[:, 1].sum())

    # ------------------------------------------------------------------ training

    def _gradient_steps(self, gradient_steps: int, batch_size: int) -> Iterator[DeviceReplaySamples]:
        """
        Count and yield the batch of each of ``gradient_steps`` gradient steps. A Ctrl-C during a step is
        raised when the step is done, so that an interrupted model is never left between a critic and an
        actor update (or a critic update and its Polyak step).
        """
        assert self.replay_buffer is not None
        for _ in range(gradient_steps):
            with interrupts_deferred():
                self._n_updates += 1
                data = self.replay_buffer.sample(batch_size)
                if self._cudagraph_steps:
                    # CUDA graphs replay into fixed buffers: each gradient step is marked as a new step
                    th.compiler.cudagraph_mark_step_begin()
                yield data

    def _optimizer_step(self, optimizer: th.optim.Optimizer, loss: th.Tensor) -> th.Tensor:
        """
        One step of ``optimizer`` on ``loss``: zero_grad, backward, gradient clipping to ``max_grad_norm``
        (if set), step; then the projection of the network's SimbaV2 weight matrices back onto the unit
        sphere, as the SimbaV2 paper prescribes.

        :return: The L2 norm of the gradient before clipping (0-d tensor, on the device)
        """
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        parameters = [p for group in optimizer.param_groups for p in group["params"]]
        if self._data_parallel is not None:
            # Every rank steps with the gradient of all ranks' batches (the mean of their means)
            self._data_parallel.average_gradients(parameters)
        gradient_norm = clip_gradients(parameters, self.max_grad_norm)
        optimizer.step()
        sphere_weights = self._sphere_weights.get(optimizer)
        if sphere_weights:
            project_to_sphere(sphere_weights)
        return gradient_norm

    def _update_critic_target(self) -> None:
        """
        Move the critic targets toward the critics by ``tau`` (one fused kernel for all parameters),
        and copy the critics' normalisation-layer statistics, if any, as SB3's TD3 does (called after
        the last forward pass of a gradient step, which updates those statistics).
        """
        th._foreach_lerp_(self._critic_target_params, self._critic_params, self.tau)
        if self._critic_batch_norm_stats:
            th._foreach_copy_(self._critic_target_batch_norm_stats, self._critic_batch_norm_stats)

    def _target_actions(self, next_obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor | None]:
        """
        :param next_obs: Normalised next observations (in the networks' dtype)
        :return: The scaled actions at which the critic targets are evaluated, and a per-sample shift of
            the target's values before discounting (``None`` for none; an entropy bonus for SAC)
        """
        raise NotImplementedError

    def _critic_loss(self, data: DeviceReplaySamples) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        Cross-entropy of the twin C51 critics against the projected target distribution: the target
        critics' distribution at ``(s', a')`` (:meth:`_target_actions`), shifted to
        ``R + gamma^k * (z + shift)`` and projected onto the support; with clipped double Q, per sample the
        projected distribution of the twin with the smaller expectation is the target of both.

        :return: The loss (summed over twins, weighted mean over the batch), and statistics: the mean
            expected Q, and the shares of the target mass that fell below and above the support (clipped
            to its ends: a support too small for the task's returns shows there)
        """
        support = self.critic.support
        normalize = self.policy.obs_normalizer
        with autocast(self.device, self._use_amp):
            obs = normalize(data.observations, self._network_dtype)
            with th.no_grad():
                next_obs = normalize(data.next_observations, self._network_dtype)
                returns = self._rewards_in_critic_units(data.rewards)
                next_actions, value_shift = self._target_actions(next_obs)
                if value_shift is not None:
                    returns = returns + data.discounts * value_shift
                next_probs = self.critic_target(next_obs, next_actions).softmax(dim=-1)  # [n_critics, batch, atoms]
                target = categorical_projection(next_probs, returns, data.discounts, support)
                if self.use_cdq:
                    # Per sample, the projected distribution of the twin with the smaller expectation, for both twins
                    target = pessimistic_distribution(target, support)
            log_probs = self.critic(obs, data.actions).log_softmax(dim=-1)  # [n_critics, batch, atoms], fp32
        cross_entropy = -(target * log_probs).sum(dim=-1).sum(dim=0)  # [batch], summed over twins
        critic_loss = weighted_mean(cross_entropy, data.weights)
        with th.no_grad():
            shifted = returns.unsqueeze(-1) + data.discounts.unsqueeze(-1) * support  # [batch, atoms]
            stats = {
                "q_mean": weighted_mean(expectation(log_probs.exp(), support).mean(dim=0), data.weights),
                "target_mass_below_support": weighted_mean(
                    (next_probs * (shifted < support[0])).sum(-1).mean(0), data.weights
                ),
                "target_mass_above_support": weighted_mean(
                    (next_probs * (shifted > support[-1])).sum(-1).mean(0), data.weights
                ),
            }
        return critic_loss, stats

    def _twin_q_values(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """:return: The twins' expected values of ``actions``: their minimum with clipped double Q, else their mean."""
        q_values = self.critic.q_values(obs, actions)  # [n_critics, batch], fp32
        return q_values.min(dim=0).values if self.use_cdq else q_values.mean(dim=0)

    def _record_training(self, **values: th.Tensor) -> None:
        """
        Add a gradient step's losses and statistics (0-d tensors) to the means logged under ``train/``,
        note non-finite losses on the device, and read that record every ``CHECK_INTERVAL`` updates.
        """
        self._train_stats.add(**values)
        self._health.record(self._n_updates, **{name: value for name, value in values.items() if name.endswith("_loss")})
        if self._n_updates >= self._next_health_check:
            self._next_health_check = self._n_updates + CHECK_INTERVAL
            self._check_training_health()

    def _check_training_health(self) -> None:
        """
        :raises TrainingDivergedError: If a loss or a parameter went non-finite (naming which, the first update at
            which a loss did, and the last checkpoint), or if the critic targets fell mostly outside the support
        """
        problems = [f"the {name.replace('_', ' ')} became NaN or infinite at update {update}" for name, update in
                    self._health.first_non_finite().items()]  # fmt: skip
        parameters = non_finite_parameters({"critic": self.critic, "actor": self.actor, "critic_target": self.critic_target})
        if parameters:
            problems.append(f"non-finite parameters: {parameters}")
        checkpoint = f"last checkpoint saved: {self._last_checkpoint}" if self._last_checkpoint else "no checkpoint was saved"
        if problems:
            raise TrainingDivergedError(
                f"{type(self).__name__} stopped training at update {self._n_updates}: {'; '.join(problems)} ({checkpoint}). "
                "Usual causes: a learning rate too high, rewards of very large magnitude (normalize_reward=True), "
                "observations with extreme values"
            )
        means = self._train_stats.means()
        if self._train_stats.count("q_mean") < 100:
            return
        for end, key in (("below", "target_mass_below_support"), ("above", "target_mass_above_support")):
            if means.get(key, 0.0) > SUPPORT_CLIPPED_LIMIT:
                raise TrainingDivergedError(
                    f"{type(self).__name__} stopped training at update {self._n_updates}: {means[key]:.0%} of the critic "
                    f"targets' mass fell {end} the support [v_min={self.v_min}, v_max={self.v_max}] over the last "
                    f"{self._train_stats.count(key)} updates ({checkpoint}). The support is too small for this task's "
                    "returns: widen v_min / v_max to the range of the discounted returns, or scale the rewards "
                    "(normalize_reward=True)"
                )

    def learn(
        self: SelfFastOffPolicyAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "run",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfFastOffPolicyAlgorithm:
        super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)
        self._check_training_health()
        return self

    def _state_statistics(self) -> dict[str, th.Tensor]:
        """:return: Statistics of the current training state logged at each dump under ``train/`` (0-d tensors)."""
        statistics = normalizer_statistics(self.policy.obs_normalizer)
        if self.normalize_reward:
            statistics["reward_scale"] = self.reward_scaler.scale()
        return statistics

    def dump_logs(self) -> None:
        self._check_training_health()
        # Training statistics accumulate on the device and are read once per log dump
        self._train_stats.add(**self._state_statistics())
        for name, value in self._train_stats.pop().items():
            self.logger.record(f"train/{name}", value)
        if self._data_parallel is None:
            super().dump_logs()
            return
        # Episode statistics of all ranks (every rank gets here at the same step: episodes are counted over ranks)
        own_buffers = self.ep_info_buffer, self.ep_success_buffer
        gathered = self._data_parallel.all_gather_objects((list(self.ep_info_buffer), list(self.ep_success_buffer)))
        window = self._stats_window_size * self._data_parallel.world_size
        self.ep_info_buffer = deque((info for infos, _ in gathered for info in infos), maxlen=window)
        self.ep_success_buffer = deque((success for _, successes in gathered for success in successes), maxlen=window)
        self.logger.record("time/ranks", self._data_parallel.world_size)
        self.logger.record("time/total_timesteps_all_ranks", self.num_timesteps * self._data_parallel.world_size)
        try:
            super().dump_logs()
        finally:
            self.ep_info_buffer, self.ep_success_buffer = own_buffers

    # ------------------------------------------------------------------ saving and loading

    def _excluded_save_params(self) -> list[str]:
        excluded = [
            *super()._excluded_save_params(),
            "actor",
            "critic",
            "critic_target",
            "_critic_params",
            "_critic_target_params",
            "_critic_trained_params",
            "_sphere_weights",
            "_critic_batch_norm_stats",
            "_critic_target_batch_norm_stats",
            "_train_stats",
            "_episode_values",
            "_health",
            "_last_obs_tensor",
            "_use_amp",
            "_compile_mode",
            "_cudagraph_steps",
            "_env_stepper",
            "_data_parallel",
        ]
        excluded += [name for name, value in vars(self).items() if isinstance(value, CompiledFunction)]
        # Tensor-step envs leave device tensors there, which must not be pickled
        last_obs = self._last_obs
        if isinstance(last_obs, th.Tensor) or (
            isinstance(last_obs, dict) and any(isinstance(v, th.Tensor) for v in last_obs.values())
        ):
            excluded.append("_last_obs")
        return excluded

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer", "critic.optimizer", "reward_scaler"], ["discounted_returns"]

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        SB3's ``save``, plus what an exact resume needs (the random generators' states, the envs'
        snapshot where they have one, the position in the current rollout), written to a temporary file
        renamed into place: a crash or Ctrl-C during a save leaves the previous file intact. In a
        distributed run only rank 0 writes (the others return at once: the ranks hold the same model).
        """
        if not self._is_main_process:
            return
        self._rng_states = capture_rng_states(self.device)
        self._env_snapshot = snapshot_vec_env(self.env)
        # Device tensors from tensor-step envs: kept on the host, as SB3 keeps numpy observations
        if self._last_obs is not None:
            self._last_obs = to_numpy(to_device(self._last_obs, self.device))  # type: ignore[assignment]
        if isinstance(path, (str, pathlib.Path)):
            with atomic_file(path, "zip") as temporary:
                super().save(temporary, exclude, include)
            self._last_checkpoint = str(final_path(path, "zip"))
        else:
            super().save(path, exclude, include)
        self._rng_states = self._env_snapshot = None

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        SB3's ``save_replay_buffer``, written to a temporary file renamed into place (never half-written). In a
        distributed run only rank 0 writes: its own buffer (each rank holds its own envs' transitions).
        """
        if not self._is_main_process:
            return
        if isinstance(path, (str, pathlib.Path)):
            with atomic_file(path, "pkl") as temporary:
                super().save_replay_buffer(temporary)
        else:
            super().save_replay_buffer(path)

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfFastOffPolicyAlgorithm],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs,
    ) -> SelfFastOffPolicyAlgorithm:
        """
        SB3's ``load``, after checking the file (a checkpoint of this algorithm in this package's format,
        for the env's spaces). With ``force_reset=False`` and an env that was snapshotted at save time,
        the envs are put back into their saved state, so that ``learn(n, reset_num_timesteps=False)``
        continues the saved run exactly on CPU; the random generators' states are restored too.

        A loaded model trains data-parallel when it is loaded under a launch of several ranks, whatever the run
        that saved it (``distributed="auto"``; pass ``distributed=...`` to decide otherwise).
        """
        kwargs.setdefault("distributed", "auto")
        spaces_of = cls._wrap_env(maybe_make_env(env, 0), 0) if env is not None else None
        check_checkpoint(
            path,
            cls.__name__,
            None if spaces_of is None else spaces_of.observation_space,
            None if spaces_of is None else spaces_of.action_space,
        )
        model = super().load(path, spaces_of, device, custom_objects, print_system_info, force_reset, **kwargs)
        if model._rng_states is not None:
            restore_rng_states(model._rng_states)
        if model.env is not None and not force_reset:
            problem = "it was saved without one" if model._env_snapshot is None else None
            problem = problem or restore_vec_env(model.env, model._env_snapshot)
            if problem is not None:
                # The saved last observation does not match the envs' state: they start new episodes instead
                model._last_obs = None
                warnings.warn(
                    f"The envs' state could not be restored ({problem}): they are reset at the next learn() "
                    "(new episodes; the learning state is restored exactly)"
                )
        model._rng_states = model._env_snapshot = None
        return model

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        Load a replay buffer saved with ``save_replay_buffer`` (on any device) onto this model's device.

        :param path: Path to the pickled replay buffer
        :param truncate_last_traj: Unused (only meaningful for ``HerReplayBuffer``)
        :raises CheckpointError: For a file that is not a replay buffer, a truncated one, or one of another model
        """
        try:
            super().load_replay_buffer(path, truncate_last_traj)
        except (pickle.UnpicklingError, EOFError, ValueError, AttributeError, IndexError) as error:
            raise CheckpointError(
                f"{path} is not a replay buffer saved by save_replay_buffer(), or it is truncated or damaged "
                f"({type(error).__name__}: {error})"
            ) from error
        buffer = self.replay_buffer
        if not isinstance(buffer, DeviceReplayBuffer):
            raise CheckpointError(f"{path} holds a {type(buffer).__name__}, not a DeviceReplayBuffer saved by this package")
        if buffer.n_envs != self.n_envs or buffer.obs_shapes != observation_shapes(self.observation_space):
            raise CheckpointError(
                f"The replay buffer was saved for {buffer.n_envs} envs with observations {buffer.obs_shapes}, "
                f"but this model has {self.n_envs} envs with {observation_shapes(self.observation_space)}"
            )
        buffer.to(self.device)
