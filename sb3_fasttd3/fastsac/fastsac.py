from typing import Any, ClassVar, TypeVar

import numpy as np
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
from sb3_fasttd3.fastsac.policies import (
    FastSACPolicy,
    GaussianActor,
    MlpPolicy,
    MultiInputPolicy,
    SimbaV2MultiInputPolicy,
    SimbaV2Policy,
)

SelfFastSAC = TypeVar("SelfFastSAC", bound="FastSAC")


def initial_ent_coef(ent_coef: str | float) -> float | None:
    """:return: The initial value of a learned entropy coefficient (``"auto"``: 1, ``"auto_0.1"``: 0.1), None if fixed."""
    if not isinstance(ent_coef, str):
        return None
    return float(ent_coef.split("_", 1)[1]) if "_" in ent_coef else 1.0


class FastSAC(FastOffPolicyAlgorithm):
    """
    FastSAC: the FastTD3 recipe applied to SAC (soft actor-critic with a learned temperature):
    massively parallel envs, large batches, the same distributional (C51) twin critic, device
    replay buffer, rollouts, normalisers and acceleration as :class:`~sb3_fasttd3.FastTD3`.

    The critic target of twin ``k`` is its target distribution at ``(s', a')`` with
    ``a' ~ pi(.|s')``, shifted to ``R + gamma^k * (z - alpha * log pi(a'|s'))`` and projected onto the
    support; with clipped double Q, per sample the projected distribution of the twin with the
    smaller expectation is the target of both. The actor minimises ``alpha * log pi(a|s) - Q(s, a)``
    on the twins' expectations (their minimum with CDQ), and the temperature ``alpha`` is learned
    toward ``target_entropy``. Polyak critic targets, no target actor; exploration comes from the
    policy's samples and the deterministic ``predict`` is ``tanh(mean)``.

    Where it differs from SB3's SAC (SB3's defaults in brackets), and why:

    - A C51 twin critic and clipped double Q per sample (as FastTD3) [scalar twins, min of the values].
    - ``ent_coef="auto_0.001"``: a learned temperature starting at 0.001, the FastSAC authors' value
      (FastTD3 repository, ``fastsac`` branch; Holosoma's FastSAC) ["auto": 1.0, which Adam at 3e-4 takes
      about 15k gradient steps to bring down by two orders of magnitude, most of a short parallel run].
    - ``target_entropy="auto"`` is ``-dim(A)``, as SB3 and the FastTD3 authors' FastSAC (Holosoma uses 0).
    - ``policy_delay=2``: the actor and the temperature are updated every second critic step, as in the
      FastSAC authors' code [every step]; ``tau=0.1`` as FastTD3 [0.005].
    - The temperature loss ``-log(alpha) * (log pi + target_entropy)`` is SB3's; it uses the log-probabilities
      of the actor step's samples (drawn before the actor's update, as SB3's), with no extra forward pass
      (the FastSAC authors draw new ones after the update).
    - The log standard deviation is bounded smoothly to ``[-5, 2]`` (the FastSAC authors') [clamped to ``[-20, 2]``];
      the tanh's Jacobian uses the exact stable form [an epsilon of 1e-6].
    - No gSDE: ``use_sde=True`` is refused.

    Counts follow SB3 as for FastTD3: ``buffer_size``, ``learning_starts`` and ``total_timesteps``
    are in transitions summed over envs; each gradient step draws ``batch_size // n_envs`` samples
    from every env. Arguments shared with FastTD3 have its meaning (see :class:`~sb3_fasttd3.FastTD3`);
    those of SAC:

    :param ent_coef: Entropy coefficient ``alpha``: a float (fixed), ``"auto"`` (learned, starting at 1) or
        ``"auto_<value>"`` (learned, starting at ``value``)
    :param target_entropy: Target entropy of the learned temperature, ``"auto"`` for ``-dim(A)``
    :param target_update_interval: Update the critic targets every ``target_update_interval`` gradient steps
    :param policy_delay: The actor and the temperature are updated every ``policy_delay`` critic steps
    :param use_sde: Must be False (gSDE is not supported); ``sde_sample_freq`` and ``use_sde_at_warmup``
        are accepted for SB3's signature and unused
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "MultiInputPolicy": MultiInputPolicy,
        "SimbaV2Policy": SimbaV2Policy,
        "SimbaV2MultiInputPolicy": SimbaV2MultiInputPolicy,
    }
    policy: FastSACPolicy
    actor: GaussianActor
    critic: DistributionalCritic
    critic_target: DistributionalCritic

    def __init__(
        self,
        policy: str | type[FastSACPolicy],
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
        ent_coef: str | float = "auto_0.001",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        policy_delay: int = 2,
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
        if isinstance(ent_coef, str):
            try:
                valid = ent_coef == "auto" or (ent_coef.startswith("auto_") and initial_ent_coef(ent_coef) > 0)  # type: ignore[operator]
            except ValueError:
                valid = False
            checker.require(valid, f"ent_coef must be a float, 'auto' or 'auto_<initial value > 0>' (got {ent_coef!r})")
        else:
            checker.number("ent_coef", ent_coef, 0.0)
        if target_entropy != "auto":
            checker.number("target_entropy", target_entropy)
        checker.number("target_update_interval", target_update_interval, 1, integer=True)
        checker.number("policy_delay", policy_delay, 1, integer=True)
        checker.require(
            use_sde is False, "use_sde=True is not supported: FastSAC explores with its policy's Gaussian samples (no gSDE)"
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
        self.ent_coef = ent_coef
        self.target_entropy = target_entropy
        self.target_update_interval = target_update_interval
        self.policy_delay = policy_delay
        self.sde_sample_freq = sde_sample_freq
        self.use_sde_at_warmup = use_sde_at_warmup
        self.log_ent_coef: th.Tensor | None = None
        self.ent_coef_optimizer: th.optim.Optimizer | None = None
        if _init_setup_model:
            # (A model being loaded is checked against its saved sizes when learn() allocates its buffer)
            self._check_sizes()
            self._setup_model()

    # ------------------------------------------------------------------ setup

    def _setup_model(self) -> None:
        super()._setup_model()
        if self.target_entropy == "auto":
            self.target_entropy = -float(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        self.target_entropy = float(self.target_entropy)
        initial = initial_ent_coef(self.ent_coef)
        if initial is None:
            # A fixed temperature
            self.ent_coef_tensor = th.tensor(float(self.ent_coef), device=self.device)
        else:
            self.log_ent_coef = th.log(th.full((1,), initial, device=self.device)).requires_grad_(True)
            # fused: the step count stays on the device (no host synchronisation per step)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=self.lr_schedule(1), fused=True)

    def _setup_compiled_functions(self) -> None:
        self._critic_loss_fn = self._compiled(self._critic_loss, "the critic loss")
        self._actor_loss_fn = self._compiled(self._actor_loss, "the actor loss")
        self._exploration_fn = self._compiled(self.policy.exploration_action, "the rollout policy")

    def _current_ent_coef(self) -> th.Tensor:
        """:return: The temperature ``alpha`` (a tensor, detached)."""
        return self.ent_coef_tensor if self.log_ent_coef is None else self.log_ent_coef.detach().exp()

    # ------------------------------------------------------------------ rollouts

    def _exploration_actions(self, obs: TensorObs) -> th.Tensor:
        return self._exploration_fn(obs)

    # ------------------------------------------------------------------ training

    def train(self, gradient_steps: int, batch_size: int = 32768) -> None:
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers.append(self.ent_coef_optimizer)
        self._update_learning_rate(optimizers)

        for data in self._gradient_steps(gradient_steps, batch_size):
            # The target actions are sampled with the actor in evaluation mode (as FastTD3's)
            self.actor.set_training_mode(False)
            critic_loss, critic_stats = self._critic_loss_fn(data)
            critic_grad_norm = self._optimizer_step(self.critic.optimizer, critic_loss, self.max_grad_norm)
            self._record_training(
                critic_loss=critic_loss,
                critic_grad_norm=critic_grad_norm,
                **critic_stats,
                ent_coef=self._current_ent_coef().squeeze(),
            )

            if self._n_updates % self.policy_delay == 0:
                self.actor.set_training_mode(True)
                # The actor loss differentiates through the critic but needs none of its weight gradients
                with frozen(self._critic_trained_params):
                    actor_loss, log_prob, actor_stats = self._actor_loss_fn(data)
                    actor_grad_norm = self._optimizer_step(self.actor.optimizer, actor_loss, self.max_grad_norm)
                self._record_training(actor_loss=actor_loss, actor_grad_norm=actor_grad_norm, **actor_stats)
                if self.ent_coef_optimizer is not None:
                    ent_coef_loss = self._ent_coef_loss(log_prob, data.weights)
                    self._optimizer_step(self.ent_coef_optimizer, ent_coef_loss, max_grad_norm=None)
                    self._record_training(ent_coef_loss=ent_coef_loss)

            if self._n_updates % self.target_update_interval == 0:
                self._update_critic_target()

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def _critic_loss(self, data: DeviceReplaySamples) -> tuple[th.Tensor, dict[str, th.Tensor]]:
        """
        :return: The C51 loss of the twin critics (:func:`~sb3_fasttd3.common.distributional.twin_categorical_loss`)
            against the target critics at ``(s', a' ~ pi(.|s'))`` with the entropy bonus, and its statistics
        """
        normalize = self.policy.obs_normalizer
        with autocast(self.device, self._use_amp):
            obs = normalize(data.observations, self._network_dtype)
            with th.no_grad():
                next_obs = normalize(data.next_observations, self._network_dtype)
                # a' ~ pi(.|s') from the online actor (there is no target actor)
                next_actions, next_log_prob = self.actor.action_log_prob(next_obs)
                next_probs = self.critic_target(next_obs, next_actions).softmax(dim=-1)  # [n_critics, batch, atoms]
            log_probs = self.critic(obs, data.actions).log_softmax(dim=-1)  # [n_critics, batch, atoms], fp32
        # The entropy bonus -alpha * log pi(a'|s') shifts the target's values before discounting
        entropy_bonus = -self._current_ent_coef() * next_log_prob
        returns = self._rewards_in_critic_units(data.rewards) + data.discounts * entropy_bonus
        supports = self.critic.support, self.critic_target.support
        return twin_categorical_loss(log_probs, next_probs, returns, data.discounts, *supports, data.weights, self.use_cdq)

    def _actor_loss(self, data: DeviceReplaySamples) -> tuple[th.Tensor, th.Tensor, dict[str, th.Tensor]]:
        """
        :return: ``alpha * log pi(a|s) - Q(s, a)`` for sampled actions (weighted mean), their log-probabilities,
            and the share of the sampled actions' components whose tanh is saturated (``|pre-tanh| > 3``)
        """
        with autocast(self.device, self._use_amp):
            obs = self.policy.obs_normalizer(data.observations, self._network_dtype)
            actions, log_prob = self.actor.action_log_prob(obs)
            q_values = self._twin_q_values(obs, actions)
        loss = weighted_mean(self._current_ent_coef() * log_prob - q_values, data.weights)
        return loss, log_prob.detach(), {"actor_tanh_saturation": tanh_saturation(actions)}

    def _ent_coef_loss(self, log_prob: th.Tensor, weights: th.Tensor) -> th.Tensor:
        """:return: SB3's temperature loss ``-log(alpha) * (log pi + target_entropy)`` (weighted mean)."""
        assert self.log_ent_coef is not None
        return -weighted_mean(self.log_ent_coef * (log_prob + self.target_entropy), weights)

    # ------------------------------------------------------------------ SB3 hooks

    def learn(
        self: SelfFastSAC,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "FastSAC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfFastSAC:
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "log_ent_coef", "ent_coef_optimizer", "ent_coef_tensor"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        if self.ent_coef_optimizer is not None:
            return [*state_dicts, "ent_coef_optimizer"], [*tensors, "log_ent_coef"]
        return state_dicts, [*tensors, "ent_coef_tensor"]

    @property
    def actor_target(self) -> GaussianActor:
        """:raises AttributeError: Always (so ``hasattr`` answers False), with what takes the place of a target actor."""
        raise AttributeError(
            "FastSAC has no target actor (model.actor_target), as SB3's SAC: the critic targets' actions are "
            "sampled a' ~ pi(.|s') from the online actor (model.actor); the critic targets are model.critic_target"
        )
