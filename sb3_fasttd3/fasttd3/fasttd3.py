import io
import json
import pathlib
import warnings
import zipfile
from collections.abc import Callable
from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.save_util import open_path
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, RolloutReturn, Schedule, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import FloatSchedule, should_collect_more_steps
from stable_baselines3.common.vec_env import VecEnv

from sb3_fasttd3 import __version__
from sb3_fasttd3.common.acceleration import CompiledFunction, autocast, resolve_amp, resolve_compile_mode
from sb3_fasttd3.common.buffers import DeviceReplayBuffer, DeviceReplaySamples, check_buffer_size, observation_shapes
from sb3_fasttd3.common.distributional import categorical_projection, expectation, pessimistic_distribution
from sb3_fasttd3.common.normalization import RewardScaler
from sb3_fasttd3.common.utils import CosineSchedule
from sb3_fasttd3.common.vec_env import TensorObs, has_tensor_step
from sb3_fasttd3.fasttd3.policies import Actor, DistributionalCritic, FastTD3Policy, MlpPolicy, MultiInputPolicy

SelfFastTD3 = TypeVar("SelfFastTD3", bound="FastTD3")

#: Version of the layout of saved models; a checkpoint with another one is refused at load time
CHECKPOINT_FORMAT = 1
#: Slots per env when ``buffer_size=None``, and vector steps of random actions when ``learning_starts=None``
DEFAULT_SLOTS_PER_ENV = 10240
DEFAULT_WARMUP_STEPS = 10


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


class FastTD3(OffPolicyAlgorithm):
    """
    FastTD3: TD3 with massively parallel envs, large batches, a distributional (C51) twin critic,
    a replay buffer on the training device and per-env exploration noise
    (Seo et al., 2025, https://arxiv.org/abs/2505.22642).

    Differences from SB3's TD3: the twin critics are categorical distributions over a fixed
    support; the critic target uses clipped double Q per sample (the projected distribution of
    the twin with the smaller expectation); there is no target actor; each env ``i`` explores
    with its own noise scale ``sigma_i ~ U[std_min, std_max]``, redrawn when its episode ends;
    observations are normalised with running statistics.

    Counts follow SB3: ``buffer_size``, ``learning_starts`` and ``total_timesteps`` are in
    transitions summed over envs, and the buffer keeps ``buffer_size // n_envs`` transitions per
    env (the paper's "N per env" is ``buffer_size = N * n_envs``). Each gradient step draws
    ``batch_size // n_envs`` samples from every env.

    :param policy: The policy model to use (``"MlpPolicy"``, or ``"MultiInputPolicy"`` for Dict observations,
        where ``policy_kwargs`` can name the ``actor_keys`` and ``critic_only_keys``)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: Learning rate of both optimisers, a float or an SB3 schedule.
        ``policy_kwargs["learning_rate_end"]`` turns a float into a cosine decay to that value
    :param buffer_size: Replay buffer size in transitions over all envs; ``None``: 10240 per env
    :param learning_starts: Transitions of uniform random actions before learning; ``None``: 10 vector steps
    :param batch_size: Samples per gradient step, drawn evenly from every env (at least ``n_envs``)
    :param tau: Polyak coefficient of the critic targets, updated after every critic step
    :param gamma: Discount factor
    :param train_freq: Update the model every ``train_freq`` steps (or ``(n, "step")``)
    :param gradient_steps: Gradient steps after each rollout (-1: as many as transitions collected)
    :param policy_delay: The actor is updated every ``policy_delay`` critic steps
    :param target_policy_noise: Standard deviation of the smoothing noise on target actions
    :param target_noise_clip: Bound on the absolute value of the smoothing noise
    :param std_min: Smallest per-env exploration noise scale
    :param std_max: Largest per-env exploration noise scale
    :param n_steps: Steps of the n-step return (computed at sample time)
    :param use_cdq: Clipped double Q: target from the twin with the smaller expectation
        (and actor loss on the smaller twin); otherwise each twin bootstraps from itself and
        the actor maximises their mean
    :param num_atoms: Number of atoms of the critic's support
    :param v_min: Smallest value of the support
    :param v_max: Largest value of the support
    :param normalize_obs: Normalise observations with running mean and variance
    :param normalize_reward: Scale rewards by the running std of the discounted return,
        bounded so that returns stay within ``min(|v_min|, |v_max|)``
    :param amp: bf16 autocast of the gradient steps: ``True``, ``False``, or ``"auto"`` (bf16 on
        CUDA and on CPUs with bf16 matrix units such as AMX, fp32 elsewhere). Softmax, projection,
        losses and optimiser states stay in fp32
    :param compile: ``torch.compile`` the losses and the rollout policy: ``False``, ``True``
        (mode ``"default"``) or a mode (``"reduce-overhead"`` uses CUDA graphs on GPUs). If compiling
        fails, training warns once and continues eagerly
    :param stats_window_size: Window size for the rollout logging (episodes)
    :param policy_kwargs: Additional arguments for the policy (``net_arch``, ``activation_fn``,
        ``optimizer_class``, ``optimizer_kwargs``...), plus ``learning_rate_end`` (cosine schedule)
    :param tensorboard_log: The log location for tensorboard (if None, no logging)
    :param verbose: Verbosity level: 0 no output, 1 info, 2 debug
    :param seed: Seed for the pseudo random generators
    :param device: Device on which the code runs (``"auto"``: CUDA if available)
    :param _init_setup_model: Whether or not to build the networks at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy, "MultiInputPolicy": MultiInputPolicy}
    policy: FastTD3Policy
    actor: Actor
    critic: DistributionalCritic
    critic_target: DistributionalCritic
    replay_buffer: DeviceReplayBuffer | None  # type: ignore[assignment]

    def __init__(
        self,
        policy: str | type[FastTD3Policy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int | None = None,
        learning_starts: int | None = None,
        batch_size: int = 32768,
        tau: float = 0.1,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 2,
        policy_delay: int = 2,
        target_policy_noise: float = 0.001,
        target_noise_clip: float = 0.5,
        std_min: float = 0.001,
        std_max: float = 0.4,
        n_steps: int = 1,
        use_cdq: bool = True,
        num_atoms: int = 101,
        v_min: float = -250.0,
        v_max: float = 250.0,
        normalize_obs: bool = True,
        normalize_reward: bool = False,
        amp: bool | str = "auto",
        compile: bool | str = False,
        stats_window_size: int = 100,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        # Hyperparameters are checked before the env is even created
        _check_hyperparameters(
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            policy_delay=policy_delay,
            target_policy_noise=target_policy_noise,
            std_min=std_min,
            std_max=std_max,
            n_steps=n_steps,
            num_atoms=num_atoms,
            v_min=v_min,
            v_max=v_max,
        )
        resolve_compile_mode(compile)
        if amp not in (True, False, "auto"):
            raise ValueError(f"Invalid FastTD3 hyperparameters: amp must be True, False or 'auto' (got {amp!r})")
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
            n_steps=n_steps,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            support_multi_env=True,
        )
        self.policy_delay = policy_delay
        self.target_policy_noise = target_policy_noise
        self.target_noise_clip = target_noise_clip
        self.std_min = std_min
        self.std_max = std_max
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
        self._last_obs_tensor: th.Tensor | dict[str, th.Tensor] | None = None

        if self.env is not None:
            self._check_spaces()
        if _init_setup_model:
            # (A model being loaded is checked against its saved sizes when learn() allocates its buffer)
            self._check_sizes()
            self._setup_model()

    # ------------------------------------------------------------------ setup

    @property
    def resolved_buffer_size(self) -> int:
        """Replay buffer size in transitions (``buffer_size``, or 10240 per env when it is ``None``)."""
        return DEFAULT_SLOTS_PER_ENV * self.n_envs if self.buffer_size is None else self.buffer_size

    @property
    def resolved_learning_starts(self) -> int:
        """Transitions of random actions (``learning_starts``, or 10 vector steps when it is ``None``)."""
        return DEFAULT_WARMUP_STEPS * self.n_envs if self.learning_starts is None else self.learning_starts

    def _check_spaces(self) -> None:
        """Refuse spaces FastTD3 cannot train on."""
        if not isinstance(self.action_space, spaces.Box):
            raise ValueError(f"FastTD3 needs a continuous (Box) action space, got {self.action_space}")
        obs_spaces = (
            self.observation_space.spaces
            if isinstance(self.observation_space, spaces.Dict)
            else {"observation": self.observation_space}
        )
        for key, space in obs_spaces.items():
            if is_image_space(space, check_channels=False):
                raise ValueError(
                    f"Image observations are not supported yet by FastTD3 ({key!r}: {space}); "
                    "use a flat (1-D) Box observation, e.g. features from a pre-trained encoder"
                )
            if not isinstance(space, spaces.Box) or len(space.shape) != 1:
                raise ValueError(
                    f"FastTD3 needs flat (1-D) Box observations, got {key!r}: {space}; "
                    "flatten it first, e.g. with gymnasium.wrappers.FlattenObservation"
                )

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
        check_buffer_size(
            self.resolved_buffer_size, self.n_envs, self.n_steps, self.observation_space, self.action_space, self.device
        )

    def _setup_lr_schedule(self) -> None:
        learning_rate_end = self.policy_kwargs.get("learning_rate_end")
        if learning_rate_end is None:
            self.lr_schedule = FloatSchedule(self.learning_rate)
        elif callable(self.learning_rate):
            raise ValueError("policy_kwargs['learning_rate_end'] needs a float learning_rate, not a schedule")
        else:
            self.lr_schedule = CosineSchedule(self.learning_rate, learning_rate_end)

    def _setup_model(self) -> None:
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
        self._create_aliases()
        self.reward_scaler = RewardScaler(min(abs(self.v_min), abs(self.v_max))).to(self.device)
        # Per-env rollout state, saved with the model
        self.exploration_std = self._draw_noise_std(self.n_envs)
        self.discounted_returns = th.zeros(self.n_envs, device=self.device)
        # Sums of [critic loss, Q, critic steps, actor loss, actor steps] since the last log dump
        self._train_stats = th.zeros(5, device=self.device)
        self._convert_train_freq()
        self._setup_acceleration()

    def _setup_acceleration(self) -> None:
        """Resolve ``amp`` for this device and wrap the losses and the rollout policy for ``torch.compile``."""
        self._use_amp = resolve_amp(self.amp, self.device)
        mode = resolve_compile_mode(self.compile)
        # CUDA graphs replay into fixed buffers: each gradient step is marked as a new step
        self._cudagraph_steps = mode in ("reduce-overhead", "max-autotune") and self.device.type == "cuda"
        self._critic_loss_fn = CompiledFunction(self._critic_loss, mode, "the critic loss")
        self._actor_loss_fn = CompiledFunction(self._actor_loss, mode, "the actor loss")
        self._exploration_fn = CompiledFunction(self.policy.exploration_action, mode, "the rollout policy")

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target
        self._critic_params = list(self.critic.parameters())
        self._critic_target_params = list(self.critic_target.parameters())

    def _draw_noise_std(self, n: int) -> th.Tensor:
        """:return: ``n`` noise scales ``~ U[std_min, std_max]``, shape ``(n, 1)``."""
        return self.std_min + (self.std_max - self.std_min) * th.rand(n, 1, device=self.device)

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        envs_reset = reset_num_timesteps or self._last_obs is None
        if self.replay_buffer is None:
            self._check_sizes()
            self.replay_buffer = DeviceReplayBuffer(
                self.resolved_buffer_size,
                self.observation_space,
                self.action_space,
                device=self.device,
                n_envs=self.n_envs,
                n_steps=self.n_steps,
                gamma=self.gamma,
            )
        # n-step returns are computed at sample time, so these may change between runs
        self.replay_buffer.n_steps, self.replay_buffer.gamma = self.n_steps, self.gamma
        if self._vec_normalize_env is not None:
            warnings.warn(
                "FastTD3 normalises observations itself (normalize_obs=True) and stores what the env returns: "
                "VecNormalize's statistics are not re-applied to replayed samples"
            )
        total_timesteps, callback = super()._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        if envs_reset:
            # The envs were reset: the episodes in the buffer end where they were interrupted
            self.replay_buffer.interrupt_episodes()
            self._check_finite(self._last_obs, "observation", "reset()")  # type: ignore[arg-type]
        if envs_reset or self._last_obs_tensor is None:
            self._last_obs_tensor = self._to_device(self._last_obs)  # type: ignore[arg-type]
        self._uses_tensor_step = has_tensor_step(self.env)  # type: ignore[arg-type]
        # A model loaded for a different number of envs starts fresh per-env state
        if self.exploration_std.shape[0] != self.n_envs:
            self.exploration_std = self._draw_noise_std(self.n_envs)
        if self.discounted_returns.shape[0] != self.n_envs:
            self.discounted_returns = th.zeros(self.n_envs, device=self.device)
        return total_timesteps, callback

    # ------------------------------------------------------------------ training loop

    def learn(
        self: SelfFastTD3,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "FastTD3",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfFastTD3:
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        callback.on_training_start(locals(), globals())
        assert self.env is not None and isinstance(self.train_freq, TrainFreq)
        learning_starts = self.resolved_learning_starts

        while self.num_timesteps < total_timesteps:
            rollout = self.collect_rollouts(
                self.env,
                callback=callback,
                train_freq=self.train_freq,
                replay_buffer=self.replay_buffer,  # type: ignore[arg-type]
                learning_starts=learning_starts,
                log_interval=log_interval,
            )
            if not rollout.continue_training:
                break
            if self.num_timesteps > 0 and self.num_timesteps > learning_starts:
                gradient_steps = self.gradient_steps if self.gradient_steps >= 0 else rollout.episode_timesteps
                if gradient_steps > 0:
                    self.train(gradient_steps=gradient_steps, batch_size=self.batch_size)

        callback.on_training_end()
        return self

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

        Actions are ``clip(actor(obs) + sigma_i * N(0, I), -1, 1)`` with env ``i``'s own noise
        scale (uniform random actions before ``learning_starts``). ``action_noise`` is not used.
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
                    scaled_actions = 2.0 * th.rand((env.num_envs, *self.action_space.shape), device=self.device) - 1.0
                else:
                    scaled_actions = self._run_compiled(self._exploration_fn, obs, self.exploration_std)
                actions = self.policy.unscale_action_tensor(scaled_actions)

            step = self._step_tensor_env(env, actions) if self._uses_tensor_step else self._step_numpy_env(env, actions)
            replay_buffer.store(obs, step.next_obs, scaled_actions, step.rewards, step.terminations, step.truncations)
            self._last_obs, self._last_obs_tensor = step.env_obs, step.last_obs
            self._update_per_env_state(step.rewards, step.terminations | step.truncations)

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
                # Dump once when the episode count passes a multiple of log_interval
                if log_interval is not None and self._episode_num // log_interval > episodes_before // log_interval:
                    self.dump_logs()

        callback.on_rollout_end()
        return RolloutReturn(num_collected_steps * env.num_envs, num_collected_episodes, continue_training)

    def _step_numpy_env(self, env: VecEnv, actions: th.Tensor) -> RolloutStep:
        """Step an ordinary VecEnv; ``info["terminal_observation"]`` gives the true final observations."""
        new_obs, rewards, dones, infos = env.step(actions.cpu().numpy())
        truncated = np.array([done and info.get("TimeLimit.truncated", False) for done, info in zip(dones, infos)], dtype=bool)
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
        self._check_finite(new_obs, "observation", "step()")
        self._check_finite(next_obs, "terminal observation", "step()")
        self._check_finite(rewards, "reward", "step()")
        return RolloutStep(
            next_obs=self._to_device(next_obs),
            last_obs=self._to_device(new_obs),
            rewards=th.as_tensor(rewards, dtype=th.float32, device=self.device),
            terminations=th.as_tensor(dones & ~truncated, device=self.device),
            truncations=th.as_tensor(truncated, device=self.device),
            dones=dones,
            infos=infos,
            env_obs=new_obs,
            env_rewards=rewards,
        )

    def _step_tensor_env(self, env: VecEnv, actions: th.Tensor) -> RolloutStep:
        """
        Step an env of the tensor-step protocol: the data stays on the device. The only host
        transfer is one small tensor per step (the done flags with a non-finite check), needed
        for SB3's episode bookkeeping and callbacks; episode returns follow when episodes end.
        """
        step = env.step_tensors(actions)  # type: ignore[attr-defined]
        move = self._to_device
        next_obs, last_obs, rewards = move(step.final_observations), move(step.observations), move(step.rewards)
        terminations, truncations = move(step.terminations).bool(), move(step.truncations).bool()
        ended = terminations | truncations
        non_finite = ~th.isfinite(rewards)
        for value in (next_obs, last_obs):
            for tensor in value.values() if isinstance(value, dict) else [value]:
                non_finite |= ~th.isfinite(tensor).flatten(1).all(dim=1)
        dones, bad = th.stack([ended, non_finite]).cpu().numpy()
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

    def _to_device(self, obs: Any) -> TensorObs:
        """:return: Observations (numpy arrays or tensors, or dicts of them) as float32 tensors on the training device."""
        if isinstance(obs, dict):
            return {key: th.as_tensor(value, dtype=th.float32, device=self.device) for key, value in obs.items()}
        return th.as_tensor(obs, dtype=th.float32, device=self.device)

    @staticmethod
    def _check_finite(values: np.ndarray | dict[str, np.ndarray], what: str, origin: str) -> None:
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

    def _update_per_env_state(self, rewards: th.Tensor, dones: th.Tensor) -> None:
        """Redraw the noise scale of finished envs and track discounted returns for reward scaling."""
        self.exploration_std = th.where(dones.unsqueeze(1), self._draw_noise_std(self.n_envs), self.exploration_std)
        if self.normalize_reward:
            self.discounted_returns = self.gamma * self.discounted_returns + rewards
            self.reward_scaler.update(self.discounted_returns)
            self.discounted_returns = self.discounted_returns * (~dones)

    def train(self, gradient_steps: int, batch_size: int = 32768) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        assert self.replay_buffer is not None

        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size)
            if self._cudagraph_steps:
                th.compiler.cudagraph_mark_step_begin()

            critic_loss, q_mean = self._run_compiled(self._critic_backward, data)
            self.critic.optimizer.step()
            # Polyak update of the critic targets after every critic step
            th._foreach_lerp_(self._critic_target_params, self._critic_params, self.tau)
            self._train_stats[:3] += th.stack([critic_loss, q_mean, th.ones_like(q_mean)])

            if self._n_updates % self.policy_delay == 0:
                actor_loss = self._run_compiled(self._actor_backward, data)
                self.actor.optimizer.step()
                self._train_stats[3:] += th.stack([actor_loss, th.ones_like(actor_loss)])

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    @property
    def _network_dtype(self) -> th.dtype:
        """The dtype the networks compute in: their inputs are rounded to it once, by the normalisers."""
        return th.bfloat16 if self._use_amp else th.float32

    def _critic_loss(self, data: DeviceReplaySamples) -> tuple[th.Tensor, th.Tensor]:
        """
        Cross-entropy of the twin C51 critics against the projected target distribution.

        :return: The loss (summed over twins, weighted mean over the batch) and the mean expected Q
        """
        support = self.critic.support
        weight_sum = data.weights.sum().clamp(min=1.0)
        dtype = self._network_dtype
        with autocast(self.device, self._use_amp):
            _, critic_obs = self.policy.network_inputs(data.observations, dtype)
            with th.no_grad():
                next_actor_obs, next_critic_obs = self.policy.network_inputs(data.next_observations, dtype)
                returns = self.reward_scaler(data.rewards) if self.normalize_reward else data.rewards
                # Target policy smoothing; the target action comes from the online actor (no target actor)
                noise = (th.randn_like(data.actions) * self.target_policy_noise).clamp(
                    -self.target_noise_clip, self.target_noise_clip
                )
                next_actions = (self.actor(next_actor_obs) + noise).clamp(-1.0, 1.0)
                next_probs = self.critic_target(next_critic_obs, next_actions).softmax(dim=-1)  # [n_critics, batch, atoms]
                target = categorical_projection(next_probs, returns, data.discounts, support)
                if self.use_cdq:
                    # Per sample, the projected distribution of the twin with the smaller expectation, for both twins
                    target = pessimistic_distribution(target, support)
            log_probs = self.critic(critic_obs, data.actions).log_softmax(dim=-1)  # [n_critics, batch, atoms], fp32
        cross_entropy = -(target * log_probs).sum(dim=-1).sum(dim=0)  # [batch], summed over twins
        critic_loss = (cross_entropy * data.weights).sum() / weight_sum
        with th.no_grad():
            q_mean = (expectation(log_probs.exp(), support).mean(dim=0) * data.weights).sum() / weight_sum
        return critic_loss, q_mean

    def _actor_loss(self, data: DeviceReplaySamples) -> th.Tensor:
        """:return: Minus the twins' expected value of the actor's actions (their min with CDQ, else their mean)."""
        with autocast(self.device, self._use_amp):
            actor_obs, critic_obs = self.policy.network_inputs(data.observations, self._network_dtype)
            q_values = self.critic.q_values(critic_obs, self.actor(actor_obs))  # [n_critics, batch], fp32
        q_values = q_values.min(dim=0).values if self.use_cdq else q_values.mean(dim=0)
        return -(q_values * data.weights).sum() / data.weights.sum().clamp(min=1.0)

    def _critic_backward(self, data: DeviceReplaySamples) -> tuple[th.Tensor, th.Tensor]:
        critic_loss, q_mean = self._critic_loss_fn(data)
        self.critic.optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        return critic_loss.detach(), q_mean

    def _actor_backward(self, data: DeviceReplaySamples) -> th.Tensor:
        # The actor loss differentiates through the critic but never computes the critic's weight
        # gradients (a compiled backward would compute them for every input that requires grad)
        self.critic.requires_grad_(False)
        try:
            actor_loss = self._actor_loss_fn(data)
            self.actor.optimizer.zero_grad(set_to_none=True)
            actor_loss.backward()
        finally:
            self.critic.requires_grad_(True)
        return actor_loss.detach()

    def _run_compiled(self, phase: Callable, *args: Any) -> Any:
        """
        Run a phase that calls compiled functions; if it fails while any function is compiled,
        warn once, run everything eagerly from then on, and redo the phase (which recomputes
        its gradients from scratch: optimiser steps are outside the phases).
        """
        try:
            return phase(*args)
        except Exception as error:
            compiled = [f for f in (self._critic_loss_fn, self._actor_loss_fn, self._exploration_fn) if f.is_compiled]
            if not compiled:
                raise
            warnings.warn(
                f"torch.compile failed ({type(error).__name__}: {error}); FastTD3 continues without compiling "
                "(pass compile=False to skip compilation)"
            )
            for function in compiled:
                function.disable()
            return phase(*args)

    def dump_logs(self) -> None:
        # Training statistics accumulate on the device and are read once per log dump
        critic_loss, q_sum, critic_steps, actor_loss, actor_steps = self._train_stats.tolist()
        if critic_steps > 0:
            self.logger.record("train/critic_loss", critic_loss / critic_steps)
            self.logger.record("train/q_mean", q_sum / critic_steps)
        if actor_steps > 0:
            self.logger.record("train/actor_loss", actor_loss / actor_steps)
        self._train_stats.zero_()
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
            "_train_stats",
            "_last_obs_tensor",
            "_use_amp",
            "_cudagraph_steps",
            "_critic_loss_fn",
            "_actor_loss_fn",
            "_exploration_fn",
            "_uses_tensor_step",
        ]
        # Tensor-step envs leave device tensors there, which must not be pickled
        last_obs = self._last_obs
        if isinstance(last_obs, th.Tensor) or (
            isinstance(last_obs, dict) and any(isinstance(v, th.Tensor) for v in last_obs.values())
        ):
            excluded.append("_last_obs")
        return excluded

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "critic.optimizer", "reward_scaler"]
        return state_dicts, ["exploration_std", "discounted_returns"]

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfFastTD3],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs,
    ) -> SelfFastTD3:
        _check_checkpoint_format(path)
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
            raise ValueError(f"Expected a FastTD3 DeviceReplayBuffer, got {type(buffer).__name__}")
        if buffer.n_envs != self.n_envs or buffer.obs_shapes != observation_shapes(self.observation_space):
            raise ValueError(
                f"The replay buffer was saved for {buffer.n_envs} envs with observations {buffer.obs_shapes}, "
                f"but this model has {self.n_envs} envs with {observation_shapes(self.observation_space)}"
            )
        buffer.to(self.device)


def _check_hyperparameters(
    batch_size: int,
    tau: float,
    gamma: float,
    policy_delay: int,
    target_policy_noise: float,
    std_min: float,
    std_max: float,
    n_steps: int,
    num_atoms: int,
    v_min: float,
    v_max: float,
) -> None:
    """Refuse inconsistent hyperparameters with a message naming them."""
    problems = []
    if not v_min < v_max:
        problems.append(f"v_min must be smaller than v_max (got v_min={v_min}, v_max={v_max})")
    if num_atoms < 2:
        problems.append(f"num_atoms must be at least 2 (got {num_atoms})")
    if not 0.0 <= std_min <= std_max:
        problems.append(f"need 0 <= std_min <= std_max (got std_min={std_min}, std_max={std_max})")
    if n_steps < 1:
        problems.append(f"n_steps must be at least 1 (got {n_steps})")
    if policy_delay < 1:
        problems.append(f"policy_delay must be at least 1 (got {policy_delay})")
    if batch_size < 1:
        problems.append(f"batch_size must be positive (got {batch_size})")
    if not 0.0 < tau <= 1.0:
        problems.append(f"tau must be in (0, 1] (got {tau})")
    if not 0.0 <= gamma <= 1.0:
        problems.append(f"gamma must be in [0, 1] (got {gamma})")
    if target_policy_noise < 0.0:
        problems.append(f"target_policy_noise must be non-negative (got {target_policy_noise})")
    if problems:
        raise ValueError("Invalid FastTD3 hyperparameters: " + "; ".join(problems))


def _check_checkpoint_format(path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """Refuse, with the versions involved, a zip that is not a FastTD3 checkpoint of this format."""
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
        raise ValueError(f"{path} is not a FastTD3 checkpoint (no sb3-fasttd3 checkpoint format in its data)")
    if saved_format != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} was saved by sb3-fasttd3 {saved_version} (checkpoint format {saved_format}); "
            f"this sb3-fasttd3 {__version__} reads format {CHECKPOINT_FORMAT}. "
            f"Load it with sb3-fasttd3=={saved_version}."
        )
