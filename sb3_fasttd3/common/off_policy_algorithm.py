"""The machinery FastTD3 and FastSAC share: device buffer, rollouts, normalisers, logging and checkpoints."""

import io
import json
import pathlib
import warnings
import zipfile
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise, VectorizedActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import open_path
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
from sb3_fasttd3.common.distributional import categorical_projection, expectation, pessimistic_distribution
from sb3_fasttd3.common.normalization import RewardScaler
from sb3_fasttd3.common.policies import FastPolicy
from sb3_fasttd3.common.rollout import VecEnvStepper, check_finite
from sb3_fasttd3.common.type_aliases import TensorObs
from sb3_fasttd3.common.utils import CosineSchedule, DeviceMeans, to_device, weighted_mean
from sb3_fasttd3.common.validation import check_spaces
from sb3_fasttd3.version import __version__

SelfFastOffPolicyAlgorithm = TypeVar("SelfFastOffPolicyAlgorithm", bound="FastOffPolicyAlgorithm")

#: Version of the layout of saved models; a checkpoint with another one is refused at load time
CHECKPOINT_FORMAT = 1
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
        amp: bool | str,
        compile: bool | str,
        stats_window_size: int,
        policy_kwargs: dict[str, Any] | None,
        tensorboard_log: str | None,
        verbose: int,
        seed: int | None,
        device: th.device | str,
    ):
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
        self.amp = amp
        self.compile = compile
        self._fasttd3_checkpoint_format = CHECKPOINT_FORMAT
        self._fasttd3_version = __version__
        self._last_obs_tensor: TensorObs | None = None
        if self.env is not None:
            check_spaces(type(self).__name__, self.observation_space, self.action_space)
            self._resolve_per_env_defaults()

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
        self._convert_train_freq()
        self._use_amp = resolve_amp(self.amp, self.device)
        self._compile_mode = resolve_compile_mode(self.compile)
        # CUDA graphs replay into fixed buffers: each gradient step is marked as a new step
        self._cudagraph_steps = self._compile_mode in ("reduce-overhead", "max-autotune") and self.device.type == "cuda"
        self._setup_compiled_functions()

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        self._critic_params = list(self.critic.parameters())
        self._critic_target_params = list(self.critic_target.parameters())
        # What the critic loss trains (not a features extractor shared with the actor)
        self._critic_trained_params = [p for group in self.critic.optimizer.param_groups for p in group["params"]]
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
        # (OffPolicyAlgorithm._setup_learn only adds, to this, the truncation of the last episode in its
        # numpy buffer; the device buffer ends interrupted episodes itself, below)
        total_timesteps, callback = BaseAlgorithm._setup_learn(
            self, total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        if envs_reset:
            # The envs were reset: the episodes in the buffer end where they were interrupted
            self.replay_buffer.interrupt_episodes()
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
        """
        self.policy.set_training_mode(False)
        num_collected_steps, num_collected_episodes = 0, 0
        assert train_freq.frequency > 0, "Should at least collect one step or episode."
        if env.num_envs > 1:
            assert train_freq.unit == TrainFrequencyUnit.STEP, "You must use only one env when doing episodic training."

        callback.on_rollout_start()
        continue_training = True
        while should_collect_more_steps(train_freq, num_collected_steps, num_collected_episodes):
            obs = self._last_obs_tensor
            assert obs is not None
            self.policy.update_normalizer(obs)
            with th.no_grad():
                if self.num_timesteps < learning_starts:
                    scaled_actions = 2.0 * th.rand((env.num_envs, self.policy.action_dim), device=self.device) - 1.0
                else:
                    scaled_actions = self._exploration_actions(obs)
                if action_noise is not None:
                    noise = th.as_tensor(action_noise(), dtype=th.float32, device=self.device)
                    scaled_actions = (scaled_actions + noise.reshape(scaled_actions.shape)).clamp(-1.0, 1.0)
                actions = self.policy.unscale_action_tensor(scaled_actions)

            step = self._env_stepper.step(actions)
            replay_buffer.store(obs, step.next_obs, scaled_actions, step.rewards, step.terminations, step.truncations)
            self._last_obs, self._last_obs_tensor = step.env_obs, step.last_obs
            ended = step.terminations | step.truncations
            self._on_episodes_end(ended)
            if self.normalize_reward:
                self.discounted_returns = self.gamma * self.discounted_returns + step.rewards
                self.reward_scaler.update(self.discounted_returns)
                self.discounted_returns = self.discounted_returns * (~ended)

            self.num_timesteps += env.num_envs
            num_collected_steps += 1
            # SB3's names for callbacks that read the rollout's locals
            new_obs, rewards, dones, infos = step.env_obs, step.env_rewards, step.dones, step.infos
            callback.update_locals(locals())
            if not callback.on_step():
                return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training=False)

            self._update_info_buffer(infos, dones)
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            n_finished = int(dones.sum())
            if n_finished > 0:
                num_collected_episodes += n_finished
                episodes_before = self._episode_num
                self._episode_num += n_finished
                if action_noise is not None:
                    finished = np.flatnonzero(dones).tolist()
                    action_noise.reset(**(dict(indices=finished) if env.num_envs > 1 else {}))
                # Dump once when the episode count passes a multiple of log_interval
                if log_interval is not None and self._episode_num // log_interval > episodes_before // log_interval:
                    self.dump_logs()

        callback.on_rollout_end()
        return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training)

    # ------------------------------------------------------------------ training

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

    def _critic_loss(self, data: DeviceReplaySamples) -> tuple[th.Tensor, th.Tensor]:
        """
        Cross-entropy of the twin C51 critics against the projected target distribution: the target
        critics' distribution at ``(s', a')`` (:meth:`_target_actions`), shifted to
        ``R + gamma^k * (z + shift)`` and projected onto the support; with clipped double Q, per sample the
        projected distribution of the twin with the smaller expectation is the target of both.

        :return: The loss (summed over twins, weighted mean over the batch) and the mean expected Q
        """
        support = self.critic.support
        normalize = self.policy.obs_normalizer
        with autocast(self.device, self._use_amp):
            obs = normalize(data.observations, self._network_dtype)
            with th.no_grad():
                next_obs = normalize(data.next_observations, self._network_dtype)
                returns = self.reward_scaler(data.rewards) if self.normalize_reward else data.rewards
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
            q_mean = weighted_mean(expectation(log_probs.exp(), support).mean(dim=0), data.weights)
        return critic_loss, q_mean

    def _twin_q_values(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """:return: The twins' expected values of ``actions``: their minimum with clipped double Q, else their mean."""
        q_values = self.critic.q_values(obs, actions)  # [n_critics, batch], fp32
        return q_values.min(dim=0).values if self.use_cdq else q_values.mean(dim=0)

    def dump_logs(self) -> None:
        # Training statistics accumulate on the device and are read once per log dump
        for name, value in self._train_stats.pop().items():
            self.logger.record(f"train/{name}", value)
        super().dump_logs()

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
            "_critic_batch_norm_stats",
            "_critic_target_batch_norm_stats",
            "_train_stats",
            "_last_obs_tensor",
            "_use_amp",
            "_compile_mode",
            "_cudagraph_steps",
            "_env_stepper",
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
        _check_checkpoint_format(path, cls.__name__)
        return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        Load a replay buffer saved with ``save_replay_buffer`` (on any device) onto this model's device.

        :param path: Path to the pickled replay buffer
        :param truncate_last_traj: Unused (only meaningful for ``HerReplayBuffer``)
        """
        super().load_replay_buffer(path, truncate_last_traj)
        buffer = self.replay_buffer
        if not isinstance(buffer, DeviceReplayBuffer):
            raise ValueError(f"Expected a DeviceReplayBuffer, got {type(buffer).__name__}")
        if buffer.n_envs != self.n_envs or buffer.obs_shapes != observation_shapes(self.observation_space):
            raise ValueError(
                f"The replay buffer was saved for {buffer.n_envs} envs with observations {buffer.obs_shapes}, "
                f"but this model has {self.n_envs} envs with {observation_shapes(self.observation_space)}"
            )
        buffer.to(self.device)


def _check_checkpoint_format(path: str | pathlib.Path | io.BufferedIOBase, algorithm: str) -> None:
    """Refuse, with the versions involved, a zip that is not a checkpoint of this package's format."""
    file = open_path(path, "r", verbose=0, suffix="zip")
    start = file.tell()
    try:
        with zipfile.ZipFile(file) as archive:
            data = json.loads(archive.read("data")) if "data" in archive.namelist() else {}
    finally:
        if isinstance(path, (str, pathlib.Path)):
            file.close()
        else:
            file.seek(start)
    saved_format = data.get("_fasttd3_checkpoint_format")
    saved_version = data.get("_fasttd3_version", "unknown")
    if saved_format is None:
        raise ValueError(f"{path} is not a {algorithm} checkpoint (no sb3-fasttd3 checkpoint format in its data)")
    if saved_format != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} was saved by sb3-fasttd3 {saved_version} (checkpoint format {saved_format}); "
            f"this sb3-fasttd3 {__version__} reads format {CHECKPOINT_FORMAT}. "
            f"Load it with sb3-fasttd3=={saved_version}."
        )
