import numbers
from typing import Any, ClassVar, TypeVar

import torch as th
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_fasttd3.common.acceleration import autocast
from sb3_fasttd3.common.buffers import DeviceReplayBuffer, DeviceReplaySamples
from sb3_fasttd3.common.diagnostics import tanh_saturation
from sb3_fasttd3.common.distributional import twin_categorical_loss
from sb3_fasttd3.common.off_policy_algorithm import FastOffPolicyAlgorithm
from sb3_fasttd3.common.policies import DistributionalCritic
from sb3_fasttd3.common.type_aliases import TensorObs
from sb3_fasttd3.common.utils import frozen, weighted_mean
from sb3_fasttd3.common.validation import ArgumentChecker, check_off_policy_arguments
from sb3_fasttd3.fasttd3.policies import (
    Actor,
    FastTD3Policy,
    MlpPolicy,
    MultiInputPolicy,
    SimbaV2MultiInputPolicy,
    SimbaV2Policy,
)

SelfFastTD3 = TypeVar("SelfFastTD3", bound="FastTD3")


class FastTD3(FastOffPolicyAlgorithm):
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
        ``policy_kwargs["learning_rate_end"]`` turns a float into a cosine decay to that value, and
        ``policy_kwargs["actor_learning_rate"]`` sets the actor's own (the critics' staying ``learning_rate``),
        which follows the schedule in proportion
    :param buffer_size: Replay buffer size in transitions over all envs; ``None``: 10240 per env
    :param learning_starts: Transitions of uniform random actions before learning; ``None``: 10 vector steps
    :param batch_size: Samples per gradient step, drawn evenly from every env (at least ``n_envs``)
    :param tau: Polyak coefficient of the critic targets, updated after every critic step
    :param gamma: Discount factor
    :param train_freq: Update the model every ``train_freq`` steps (or ``(n, "step")``)
    :param gradient_steps: Gradient steps after each rollout (-1: as many as transitions collected)
    :param action_noise: SB3 action noise; when given, it replaces the per-env noise scales: the
        rollout actions are ``clip(actor(obs) + action_noise(), -1, 1)``, as in TD3
    :param replay_buffer_class: ``DeviceReplayBuffer`` (``None``) or a subclass of it
    :param replay_buffer_kwargs: Arguments of the replay buffer other than those set from the
        algorithm's (``buffer_size``, ``n_steps``, ``gamma``...)
    :param optimize_memory_usage: Accepted for SB3's API, either value: the device buffer always
        stores each observation once (SB3's memory-optimised layout, without its caveats)
    :param n_steps: Steps of the n-step return (computed at sample time)
    :param policy_delay: The actor is updated every ``policy_delay`` critic steps
    :param target_policy_noise: Standard deviation of the smoothing noise on target actions
    :param target_noise_clip: Bound on the absolute value of the smoothing noise
    :param std_min: Smallest per-env exploration noise scale
    :param std_max: Largest per-env exploration noise scale
    :param use_cdq: Clipped double Q: target from the twin with the smaller expectation
        (and actor loss on the smaller twin); otherwise each twin bootstraps from itself and
        the actor maximises their mean
    :param num_atoms: Number of atoms of the critic's support
    :param v_min: Smallest value of the critics' support, or ``"auto"`` (with ``v_max="auto"``): a support fitted
        to the rewards seen, ``[r_min / (1 - gamma), r_max / (1 - gamma)]`` with ``r_min <= 0 <= r_max`` the
        smallest and largest rewards so far (in the critics' units), refitted on the device before each
        ``train()``; the target critics' atoms follow it by Polyak averaging and their distributions are projected
        onto it. It holds every discounted return of those rewards, so no target is clipped, and it scales with
        the rewards, so a task learns the same whatever their unit. Its critics start halfway between 0 and its
        top (:meth:`~sb3_fasttd3.common.policies.FastPolicy.fit_support_`). A number fixes the support
    :param v_max: Largest value of the support, or ``"auto"`` (with ``v_min="auto"``)
    :param strict_support: Stop training with ``TrainingDivergedError`` when over a logging window more than 90%
        of the critic targets' mass falls outside the support; otherwise training warns once when more than 10%
        does (``train/target_mass_clipped`` logs the share)
    :param normalize_obs: Normalise observations with running mean and variance
    :param normalize_reward: Scale rewards by the running std of the discounted return, bounded so that returns
        stay within ``min(|v_min|, |v_max|)`` for a fixed support (a fitted support follows the scaled rewards)
    :param max_grad_norm: Clip the gradient of each network (critics, actor) to this L2 norm before its
        optimiser step (``None``: no clipping). The norms before clipping are logged as ``train/*_grad_norm``
    :param amp: bf16 autocast of the gradient steps: ``True``, ``False``, or ``"auto"`` (bf16 on
        CUDA and on CPUs with bf16 matrix units such as AMX, fp32 elsewhere). Softmax, projection,
        losses and optimiser states stay in fp32
    :param compile: ``torch.compile`` the losses and the rollout policy: ``False``, ``True``
        (mode ``"default"``) or a mode (``"reduce-overhead"`` uses CUDA graphs on GPUs). If compiling
        a function fails, training warns once and runs it eagerly
    :param distributed: Data-parallel training over the ranks of a ``torch.distributed`` launch
        (``torchrun``): ``"auto"`` trains data-parallel when there are several ranks (initialising the
        process group from torchrun's environment if the script did not), ``True`` requires several
        ranks, ``False`` trains each process on its own. ``n_envs``, ``batch_size`` and
        ``buffer_size`` are per rank; see docs/guide/distributed.md
    :param stats_window_size: Window size for the rollout logging (episodes)
    :param policy_kwargs: Additional arguments for the policy (``net_arch``, ``activation_fn``,
        ``optimizer_class``, ``optimizer_kwargs``...), plus ``learning_rate_end`` (cosine schedule) and
        ``actor_learning_rate`` (the actor's rate, where it differs from the critics')
    :param tensorboard_log: The log location for tensorboard (if None, no logging)
    :param verbose: Verbosity level: 0 no output, 1 info, 2 debug
    :param seed: Seed for the pseudo random generators
    :param device: Device on which the code runs (``"auto"``: CUDA if available)
    :param _init_setup_model: Whether or not to build the networks at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "MultiInputPolicy": MultiInputPolicy,
        "SimbaV2Policy": SimbaV2Policy,
        "SimbaV2MultiInputPolicy": SimbaV2MultiInputPolicy,
    }
    _per_rank_attributes = (*FastOffPolicyAlgorithm._per_rank_attributes, "exploration_std")
    policy: FastTD3Policy
    actor: Actor
    critic: DistributionalCritic
    critic_target: DistributionalCritic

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
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[DeviceReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        policy_delay: int = 2,
        target_policy_noise: float = 0.001,
        target_noise_clip: float = 0.5,
        std_min: float = 0.001,
        std_max: float = 0.4,
        use_cdq: bool = True,
        num_atoms: int = 101,
        v_min: float | str = "auto",
        v_max: float | str = "auto",
        strict_support: bool = False,
        normalize_obs: bool = True,
        normalize_reward: bool = False,
        max_grad_norm: float | None = None,
        amp: bool | str = "auto",
        compile: bool | str = False,
        distributed: bool | str = "auto",
        stats_window_size: int = 100,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        # Arguments are checked before the env is even created
        checker = ArgumentChecker(type(self).__name__)
        check_off_policy_arguments(checker, type(self), locals())
        checker.number("policy_delay", policy_delay, 1, integer=True)
        checker.number("target_policy_noise", target_policy_noise, 0.0)
        checker.number("target_noise_clip", target_noise_clip, 0.0)
        checker.number("std_min", std_min, 0.0)
        checker.number("std_max", std_max, 0.0)
        if all(isinstance(std, numbers.Real) for std in (std_min, std_max)):
            checker.require(
                not std_min > std_max, f"std_min must not exceed std_max (got std_min={std_min}, std_max={std_max})"
            )
        checker.raise_problems()
        super().__init__(
            policy=policy,
            env=env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            use_cdq=use_cdq,
            num_atoms=num_atoms,
            v_min=v_min,
            v_max=v_max,
            strict_support=strict_support,
            normalize_obs=normalize_obs,
            normalize_reward=normalize_reward,
            max_grad_norm=max_grad_norm,
            amp=amp,
            compile=compile,
            distributed=distributed,
            stats_window_size=stats_window_size,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
        )
        self.policy_delay = policy_delay
        self.target_policy_noise = target_policy_noise
        self.target_noise_clip = target_noise_clip
        self.std_min = std_min
        self.std_max = std_max
        if _init_setup_model:
            # (A model being loaded is checked against its saved sizes when learn() allocates its buffer)
            self._check_sizes()
            self._setup_model()

    # ------------------------------------------------------------------ setup

    def _setup_exploration(self) -> None:
        # Per-env exploration noise scales, saved with the model
        self.exploration_std = self._draw_noise_std(self.n_envs)

    def _setup_compiled_functions(self) -> None:
        self._critic_loss_fn = self._compiled(self._critic_loss, "the critic loss")
        self._actor_loss_fn = self._compiled(self._actor_loss, "the actor loss")
        self._exploration_fn = self._compiled(self.policy.exploration_action, "the rollout policy")
        self._deterministic_fn = self._compiled(self.policy._predict, "the deterministic policy")

    def _draw_noise_std(self, n: int) -> th.Tensor:
        """:return: ``n`` noise scales ``~ U[std_min, std_max]``, shape ``(n, 1)``."""
        return self.std_min + (self.std_max - self.std_min) * th.rand(n, 1, device=self.device)

    # ------------------------------------------------------------------ rollouts

    def _exploration_actions(self, obs: TensorObs) -> th.Tensor:
        if self.action_noise is not None:
            # SB3's TD3 exploration: the deterministic action, to which the rollout adds action_noise
            return self._deterministic_fn(obs)
        return self._exploration_fn(obs, self.exploration_std)

    def _on_episodes_end(self, dones: th.Tensor) -> None:
        # Finished envs draw a new noise scale
        self.exploration_std = th.where(dones.unsqueeze(1), self._draw_noise_std(self.n_envs), self.exploration_std)

    # ------------------------------------------------------------------ training

    def train(self, gradient_steps: int, batch_size: int = 32768) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])

        for data in self._gradient_steps(gradient_steps, batch_size):
            # Target actions come from the online actor in evaluation mode (SB3's TD3 uses its target actor)
            self.actor.set_training_mode(False)
            critic_loss, critic_stats = self._critic_loss_fn(data)
            critic_grad_norm = self._optimizer_step(self.critic.optimizer, critic_loss, self.max_grad_norm)
            self._record_training(critic_loss=critic_loss, critic_grad_norm=critic_grad_norm, **critic_stats)

            if self._n_updates % self.policy_delay == 0:
                self.actor.set_training_mode(True)
                # The actor loss differentiates through the critic but needs none of its weight gradients
                with frozen(self._critic_trained_params):
                    actor_loss, actor_stats = self._actor_loss_fn(data)
                    actor_grad_norm = self._optimizer_step(self.actor.optimizer, actor_loss, self.max_grad_norm)
                self._record_training(actor_loss=actor_loss, actor_grad_norm=actor_grad_norm, **actor_stats)

            # After every critic step (the actor step reads the critics only, not their targets)
            self._update_critic_target()

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def _critic_loss(self, data: DeviceReplaySamples) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        :return: The C51 loss of the twin critics (:func:`~sb3_fasttd3.common.distributional.twin_categorical_loss`)
            against the target critics at ``(s', a')``, and its statistics
        """
        normalize = self.policy.obs_normalizer
        with autocast(self.device, self._use_amp):
            obs = normalize(data.observations, self._network_dtype)
            with th.no_grad():
                next_obs = normalize(data.next_observations, self._network_dtype)
                # Target policy smoothing on the online actor's actions (there is no target actor)
                next_actions = self.actor(next_obs)
                noise = th.randn_like(next_actions, dtype=th.float32) * self.target_policy_noise
                next_actions = (next_actions + noise.clamp(-self.target_noise_clip, self.target_noise_clip)).clamp(-1.0, 1.0)
                next_probs = self.critic_target(next_obs, next_actions).softmax(dim=-1)  # [n_critics, batch, atoms]
            log_probs = self.critic(obs, data.actions).log_softmax(dim=-1)  # [n_critics, batch, atoms], fp32
        returns = self._rewards_in_critic_units(data.rewards)
        supports = self.critic.support, self.critic_target.support
        return twin_categorical_loss(log_probs, next_probs, returns, data.discounts, *supports, data.weights, self.use_cdq)

    def _actor_loss(self, data: DeviceReplaySamples) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        :return: Minus the twins' expected value of the actor's actions (their min with CDQ, else their mean),
            and the share of the actions' components whose tanh is saturated (``|pre-tanh| > 3``)
        """
        with autocast(self.device, self._use_amp):
            obs = self.policy.obs_normalizer(data.observations, self._network_dtype)
            actions = self.actor(obs)
            q_values = self._twin_q_values(obs, actions)
        return -weighted_mean(q_values, data.weights), {"actor_tanh_saturation": tanh_saturation(actions)}

    def _state_statistics(self) -> dict[str, th.Tensor]:
        statistics = super()._state_statistics()
        if self.action_noise is None:
            # The per-env exploration noise scales in use
            statistics.update(
                exploration_std_mean=self.exploration_std.mean(),
                exploration_std_min=self.exploration_std.min(),
                exploration_std_max=self.exploration_std.max(),
            )
        return statistics

    # ------------------------------------------------------------------ SB3 hooks

    def learn(
        self: SelfFastTD3,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "FastTD3",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfFastTD3:
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        return state_dicts, [*tensors, "exploration_std"]

    @property
    def actor_target(self) -> Actor:
        """:raises AttributeError: Always (so ``hasattr`` answers False), with what replaces TD3's target actor."""
        raise AttributeError(
            "FastTD3 has no target actor (model.actor_target), by design: the critic targets' actions come from "
            "the online actor (model.actor) with target policy smoothing (target_policy_noise, target_noise_clip); "
            "the critic targets are model.critic_target"
        )
