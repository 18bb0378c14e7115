"""SB3's ``OffPolicyAlgorithm`` adapted to a device replay buffer, device rollouts, normalisers and exact checkpoints."""

import math
from collections.abc import Iterator
from typing import Any, TypeVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, Schedule
from stable_baselines3.common.utils import get_parameters_by_name, update_learning_rate

from sb3_fasttd3.common.acceleration import CompiledFunction, resolve_amp, resolve_compile_mode
from sb3_fasttd3.common.buffers import DeviceReplayBuffer, DeviceReplaySamples, check_batch_size, check_buffer_size
from sb3_fasttd3.common.checkpoints import Checkpointing
from sb3_fasttd3.common.diagnostics import clip_gradients, normalizer_statistics
from sb3_fasttd3.common.distributed import DataParallel, SingleProcess, is_main_process, rank_device
from sb3_fasttd3.common.distributional import describe_support, fitted_support_bounds
from sb3_fasttd3.common.monitor import TrainingMonitor
from sb3_fasttd3.common.normalization import RewardScaler
from sb3_fasttd3.common.policies import FastPolicy
from sb3_fasttd3.common.rollout import DeviceRollouts
from sb3_fasttd3.common.simba import hyper_weights, project_to_sphere
from sb3_fasttd3.common.type_aliases import TensorObs
from sb3_fasttd3.common.utils import LEARNING_RATE_KWARGS, interrupts_deferred, learning_rate_schedule
from sb3_fasttd3.common.validation import check_spaces

SelfFastOffPolicyAlgorithm = TypeVar("SelfFastOffPolicyAlgorithm", bound="FastOffPolicyAlgorithm")

#: Slots per env when ``buffer_size=None``, and vector steps of random actions when ``learning_starts=None``
DEFAULT_SLOTS_PER_ENV = 10240
DEFAULT_WARMUP_STEPS = 10


class FastOffPolicyAlgorithm(Checkpointing, DeviceRollouts, OffPolicyAlgorithm):
    """
    Base class of the algorithms of this package: SB3's ``OffPolicyAlgorithm`` with a replay buffer on the
    training device (allocated by ``learn()``), rollouts that keep their data on the device, running normalisers
    of observations (in the policy) and of rewards, training statistics accumulated on the device
    (:class:`~sb3_fasttd3.common.monitor.TrainingMonitor`), bf16 autocast and ``torch.compile`` settings,
    data-parallel ranks (:class:`~sb3_fasttd3.common.distributed.DataParallel`), and checkpoints that record
    their format and resume exactly (:mod:`~sb3_fasttd3.common.checkpoints`).

    A subclass validates its arguments, builds its policy in :meth:`_setup_model` (calling this class's), and
    provides :meth:`_exploration_actions` and ``train``. Arguments are those of SB3's ``OffPolicyAlgorithm`` and
    of :class:`~sb3_fasttd3.FastTD3`, which documents them.
    """

    policy: FastPolicy
    replay_buffer: DeviceReplayBuffer | None  # type: ignore[assignment]
    #: What differs between the ranks of a distributed run: each rank's save() writes its own (``common.checkpoints``)
    _per_rank_attributes = ("_last_obs", "_last_episode_starts", "_last_original_obs", "discounted_returns", "action_noise")
    #: Attributes rebuilt at setup or at each learn(), never saved
    _runtime_attributes = (
        *("actor", "critic", "critic_target", "_critic_params", "_critic_target_params", "_critic_trained_params"),
        *("_sphere_weights", "_critic_batch_norm_stats", "_critic_target_batch_norm_stats", "_monitor", "_last_obs_tensor"),
        *("_use_amp", "_compile_mode", "_cudagraph_steps", "_env_stepper", "_ranks"),
    )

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
        strict_support: bool,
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
                device=rank_device(device, distributed),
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
        self.strict_support = strict_support
        self.normalize_obs = normalize_obs
        self.normalize_reward = normalize_reward
        self.max_grad_norm = max_grad_norm
        self.amp = amp
        self.compile = compile
        self.distributed = distributed
        # The ranks training this model together (found by _setup_model)
        self._ranks: DataParallel | SingleProcess = SingleProcess()
        # Steps (and episodes) of the current rollout already collected, so that a run saved in a
        # callback during a rollout resumes it where it was (0 between rollouts)
        self._rollout_position = (0, 0)
        self._last_obs_tensor: TensorObs | None = None
        if self.env is not None:
            check_spaces(type(self).__name__, self.observation_space, self.action_space)
            self._resolve_per_env_defaults()

    def _check_sizes(self) -> None:
        """Refuse a batch smaller than the number of envs and a buffer too small or too large, before allocating."""
        check_batch_size(self.batch_size, self.n_envs)
        check_buffer_size(self.buffer_size, self.n_envs, self.n_steps, self.observation_space, self.action_space, self.device)

    def _resolve_per_env_defaults(self) -> None:
        """``buffer_size=None`` and ``learning_starts=None`` mean "per env": resolved once the number of envs is known."""
        if self.buffer_size is None:
            self.buffer_size = DEFAULT_SLOTS_PER_ENV * self.n_envs
        if self.learning_starts is None:
            self.learning_starts = DEFAULT_WARMUP_STEPS * self.n_envs

    def _setup_model(self) -> None:
        self._ranks = DataParallel.detect(self.distributed, self.device)
        if not self._ranks.is_main:
            self.verbose = 0
        self._resolve_per_env_defaults()
        self.lr_schedule = learning_rate_schedule(self.learning_rate, self.policy_kwargs.get("learning_rate_end"))
        self.set_random_seed(self.seed)
        # The buffer is allocated by learn(): loading a model to evaluate it must not reserve its memory
        policy_kwargs = {key: value for key, value in self.policy_kwargs.items() if key not in LEARNING_RATE_KWARGS}
        self.policy = self.policy_class(
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            num_atoms=self.num_atoms,
            # (A fitted support starts at [-1, 1]: the first gradient step fits it to the rewards seen)
            v_min=-1.0 if self._fits_support else self.v_min,
            v_max=1.0 if self._fits_support else self.v_max,
            normalize_obs=self.normalize_obs,
            **policy_kwargs,
        ).to(self.device)
        if self.verbose >= 1 and isinstance(self.observation_space, spaces.Dict):
            print(f"{type(self).__name__}: {self.policy.describe_keys()}")
        self._create_aliases()
        # Rewards are scaled to a fixed support's smaller bound; a fitted support follows the scaled rewards
        bound = math.inf if self._fits_support else min(abs(self.v_min), abs(self.v_max))
        self.reward_scaler = RewardScaler(bound).to(self.device)
        # The smallest and largest rewards seen, from 0 (saved with the model): what a fitted support holds
        self.reward_range = th.zeros(2, device=self.device)
        self._setup_exploration()
        # Per-env discounted returns, for reward scaling (saved with the model)
        self.discounted_returns = th.zeros(self.n_envs, device=self.device)
        self._monitor = TrainingMonitor(
            type(self).__name__, self.n_envs, self.gamma, self.device, self.strict_support, n_updates=self._n_updates
        )
        self._convert_train_freq()
        self._use_amp = resolve_amp(self.amp, self.device)
        self._compile_mode = resolve_compile_mode(self.compile)
        self._cudagraph_steps = self._compile_mode in ("reduce-overhead", "max-autotune") and self.device.type == "cuda"
        self._setup_compiled_functions()
        # Every rank starts from rank 0's networks and normaliser statistics
        self._ranks.broadcast_([*self.policy.state_dict().values(), *self.reward_scaler.state_dict().values()])

    def set_random_seed(self, seed: int | None = None) -> None:
        """SB3's seeding; rank ``r`` of a distributed run uses ``seed + r * n_envs`` (its envs and noise differ)."""
        super().set_random_seed(None if seed is None else seed + self._ranks.rank * self.n_envs)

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
            self.replay_buffer = (self.replay_buffer_class or DeviceReplayBuffer)(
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
            # (A model saved in mid-rollout and loaded without its buffer starts a new rollout: nothing to train on)
            self._rollout_position = (0, 0)
        # n-step returns are computed at sample time, so these may change between runs
        self.replay_buffer.set_n_step_return(self.n_steps, self.gamma)
        if not self._ranks.is_main:
            # Rank 0 alone logs: the other ranks' logger writes nothing (and creates no TensorBoard folder)
            self.set_logger(Logger(folder=None, output_formats=[]))
            progress_bar = False
        # (OffPolicyAlgorithm._setup_learn only adds, to this, the truncation of the last episode in its
        # numpy buffer; the device buffer ends interrupted episodes itself, below)
        total_timesteps, callback = BaseAlgorithm._setup_learn(
            self, total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        self._start_rollouts(envs_reset)
        # A model loaded for a different number of envs starts fresh per-env state
        if self.discounted_returns.shape[0] != self.n_envs:
            self._setup_exploration()
            self.discounted_returns = th.zeros(self.n_envs, device=self.device)
        return total_timesteps, callback

    def _rewards_in_critic_units(self, rewards: th.Tensor) -> th.Tensor:
        """:return: ``rewards`` as the critics learn them: scaled by the reward scaler with ``normalize_reward``."""
        return self.reward_scaler(rewards) if self.normalize_reward else rewards

    def _gradient_steps(self, gradient_steps: int, batch_size: int) -> Iterator[DeviceReplaySamples]:
        """
        Count and yield the batch of each gradient step (after fitting the support, if it is fitted). A Ctrl-C during a
        step is raised when the step is done: a model is never left between a critic update and an actor or Polyak step.
        """
        assert self.replay_buffer is not None
        if self._fits_support:
            self.policy.fit_support_(self._fitted_bounds(), untrained=self._n_updates == 0)
        for _ in range(gradient_steps):
            with interrupts_deferred():
                self._n_updates += 1
                data = self.replay_buffer.sample(batch_size)
                if self._cudagraph_steps:
                    # CUDA graphs replay into fixed buffers: each gradient step is marked as a new step
                    th.compiler.cudagraph_mark_step_begin()
                yield data

    def _optimizer_step(self, optimizer: th.optim.Optimizer, loss: th.Tensor, max_grad_norm: float | None) -> th.Tensor:
        """
        One step of ``optimizer`` on ``loss``: zero_grad, backward, the gradient averaged over the ranks, clipped
        to ``max_grad_norm`` (if set), step; then SimbaV2's weight matrices projected back onto the unit sphere.

        :return: The L2 norm of the gradient before clipping (0-d tensor, on the device)
        """
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        parameters = [p for group in optimizer.param_groups for p in group["params"]]
        self._ranks.average_gradients(parameters)
        gradient_norm = clip_gradients(parameters, max_grad_norm)
        optimizer.step()
        sphere_weights = self._sphere_weights.get(optimizer)
        if sphere_weights:
            project_to_sphere(sphere_weights)
        return gradient_norm

    @th.no_grad()  # else each in-place update extends a graph held by the targets (6.5 KB a step, never freed)
    def _update_critic_target(self) -> None:
        """Move the critic targets toward the critics by ``tau``; copy their normalisation statistics, as SB3's TD3 does."""
        th._foreach_lerp_(self._critic_target_params, self._critic_params, self.tau)
        if self._fits_support:
            # The target critics' atoms follow the critics' as their weights do
            self.critic_target.support.lerp_(self.critic.support, self.tau)
        if self._critic_batch_norm_stats:
            th._foreach_copy_(self._critic_target_batch_norm_stats, self._critic_batch_norm_stats)

    def _twin_q_values(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """:return: The twins' expected values of ``actions``: their minimum with clipped double Q, else their mean."""
        q_values = self.critic.q_values(obs, actions)  # [n_critics, batch], fp32
        return q_values.min(dim=0).values if self.use_cdq else q_values.mean(dim=0)

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        """SB3's, then the actor's own rate where ``policy_kwargs`` sets one (following the schedule in proportion)."""
        super()._update_learning_rate(optimizers)
        if (actor_rate := self.policy_kwargs.get("actor_learning_rate")) is not None:
            actor_rate *= self.lr_schedule(self._current_progress_remaining) / self.lr_schedule(1.0)
            update_learning_rate(self.actor.optimizer, actor_rate)
            self.logger.record("train/actor_learning_rate", actor_rate)

    def _record_training(self, **values: th.Tensor) -> None:
        """Add a gradient step's losses and statistics (0-d tensors) to the training monitor, checking it when due."""
        if self._monitor.record(self._n_updates, **values):
            self._check_health()

    def _check_health(self) -> None:
        """:raises TrainingDivergedError: If training went non-finite (see :meth:`TrainingMonitor.check`)."""
        networks = {"critic": self.critic, "actor": self.actor, "critic_target": self.critic_target}
        self._monitor.check(self._n_updates, networks, self._describe_support, self._last_checkpoint)

    @property
    def _fits_support(self) -> bool:
        """Whether the critics' support is fitted to the rewards seen (``v_min="auto"``), rather than fixed."""
        return self.v_min == "auto"

    def _fitted_bounds(self) -> th.Tensor:
        """:return: The bounds of the support that holds the returns of the rewards seen, in the critics' units, ``(2,)``."""
        return fitted_support_bounds(
            self.reward_range, self.gamma, self.reward_scaler.scale() if self.normalize_reward else 1.0
        )

    def _describe_support(self) -> str:
        """:return: The critics' support in words (reading it from the device)."""
        return describe_support(self.v_min, self.v_max, self.critic.support)

    def _state_statistics(self) -> dict[str, th.Tensor]:
        """:return: Statistics of the current training state logged at each dump under ``train/`` (0-d tensors)."""
        statistics = normalizer_statistics(self.policy.obs_normalizer)
        statistics.update(support_min=self.critic.support[0], support_max=self.critic.support[-1])
        if self.normalize_reward:
            statistics["reward_scale"] = self.reward_scaler.scale()
        return statistics

    def learn(self: SelfFastOffPolicyAlgorithm, *args: Any, **kwargs: Any) -> SelfFastOffPolicyAlgorithm:
        super().learn(*args, **kwargs)  # (each algorithm's learn() gives SB3's signature)
        self._check_health()
        return self

    def dump_logs(self) -> None:
        self._check_health()
        self._monitor.dump(self.logger, self._state_statistics(), self._describe_support)
        # Episode statistics of all ranks (every rank gets here at the same step: episodes are counted over ranks)
        own_buffers = self.ep_info_buffer, self.ep_success_buffer
        self.ep_info_buffer, self.ep_success_buffer = self._ranks.gather_episodes(*own_buffers, self._stats_window_size)
        self._ranks.record(self.logger, self.num_timesteps)
        try:
            super().dump_logs()
        finally:
            self.ep_info_buffer, self.ep_success_buffer = own_buffers

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "actor.optimizer", "critic.optimizer", "reward_scaler"], ["discounted_returns", "reward_range"]
