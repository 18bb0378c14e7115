"""The twin C51 critic and the policy base that FastTD3 and FastSAC share (normalisers, critic, target, keys)."""

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import create_mlp, get_actor_critic_arch
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_fasttd3.common.distributional import expectation, make_support
from sb3_fasttd3.common.fused import fused_dtypes, mlp_forward
from sb3_fasttd3.common.normalization import RunningNormalizer

DEFAULT_NET_ARCH = {"pi": [512, 256, 128], "qf": [1024, 512, 256]}
#: (actor keys, critic-only keys) of the asymmetric Dict observations of common simulators:
#: MuJoCo Playground and EnvPool's Playground ports, then IsaacLab
ASYMMETRIC_KEY_CONVENTIONS = ((("state",), ("privileged_state",)), (("policy",), ("critic",)))


class DistributionalCritic(nn.Module):
    """
    ``n_critics`` independent C51 critics ("twins"): each maps ``(obs, action)`` to logits over
    the fixed support ``linspace(v_min, v_max, num_atoms)``.

    :param input_dim: Size of the critic observation plus the action
    :param net_arch: Hidden layer sizes
    :param activation_fn: Activation after each hidden layer
    :param num_atoms: Number of atoms of the support
    :param v_min: Smallest value of the support
    :param v_max: Largest value of the support
    :param n_critics: Number of independent critics
    :param fused: Dtypes in which Linear+ReLU layers run fused (see :func:`~sb3_fasttd3.common.fused.fused_dtypes`)
    """

    support: th.Tensor

    def __init__(
        self,
        input_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module],
        num_atoms: int,
        v_min: float,
        v_max: float,
        n_critics: int = 2,
        fused: frozenset[th.dtype] = frozenset(),
    ):
        super().__init__()
        self.n_critics = n_critics
        self.fused = fused
        self.q_networks = nn.ModuleList(
            nn.Sequential(*create_mlp(input_dim, num_atoms, net_arch, activation_fn)) for _ in range(n_critics)
        )
        self.register_buffer("support", make_support(v_min, v_max, num_atoms))

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """:return: Logits in float32 (also under bf16 autocast), ``[n_critics, batch, num_atoms]``"""
        actions = actions.to(obs.dtype)
        # Softmax, projection and cross-entropy downstream stay in float32
        return th.stack([mlp_forward(q_network, obs, actions, fused=self.fused) for q_network in self.q_networks]).float()

    def q_values(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """:return: Expected values of every twin, ``[n_critics, batch]``"""
        return expectation(self(obs, actions).softmax(dim=-1), self.support)


def resolve_observation_keys(
    observation_space: spaces.Space, actor_keys: list[str] | None, critic_only_keys: list[str] | None
) -> tuple[list[str] | None, list[str]]:
    """
    Decide which observation keys feed the actor (and the critic) and which feed only the critic.

    Box spaces have no keys (``None, []``). For Dict spaces, given keys are checked; missing ones
    default to the other keys of the space, and when neither is given the asymmetric conventions
    apply (``state`` for the actor and ``privileged_state`` for the critic only, or ``policy`` and
    ``critic``, other keys going to the critic only), else every key feeds both networks.

    :raises ValueError: Naming unknown keys, keys on both sides or an empty actor input
    """
    if not isinstance(observation_space, spaces.Dict):
        if actor_keys is not None or critic_only_keys is not None:
            raise ValueError("actor_keys and critic_only_keys need a Dict observation space")
        return None, []
    keys = list(observation_space.spaces)
    if actor_keys is None and critic_only_keys is None:
        for actor, _ in ASYMMETRIC_KEY_CONVENTIONS:
            if set(actor) <= set(keys) and len(keys) > len(actor):
                actor_keys = list(actor)
                break
        else:
            actor_keys = keys
    if actor_keys is None:
        actor_keys = [key for key in keys if key not in critic_only_keys]  # type: ignore[operator]
    if critic_only_keys is None:
        critic_only_keys = [key for key in keys if key not in actor_keys]
    actor_keys, critic_only_keys = list(actor_keys), list(critic_only_keys)
    unknown = [key for key in actor_keys + critic_only_keys if key not in keys]
    if unknown:
        raise ValueError(f"Observation keys {unknown} are not in the observation space (keys: {keys})")
    both = sorted(set(actor_keys) & set(critic_only_keys))
    if both:
        raise ValueError(f"Observation keys {both} are given both as actor keys and as critic-only keys")
    if not actor_keys:
        raise ValueError(f"The actor needs at least one observation key (keys: {keys}, critic-only: {critic_only_keys})")
    return actor_keys, critic_only_keys


class FastPolicy(BasePolicy):
    """
    Base policy of this package's algorithms: an actor (made by :meth:`make_actor`), the twin C51
    critic with its Polyak target, and the running observation normalisers applied to every
    network input.

    With a Dict observation space the actor input is built from the actor keys only (during
    training and in ``predict``) and the critic sees the actor keys plus the critic-only keys
    (asymmetric actor-critic), each part with its own normaliser.

    :param observation_space: Observation space: a flat Box, or a Dict of flat Boxes
    :param action_space: Action space (a Box)
    :param lr_schedule: Learning rate schedule (its value at progress 1 sets the optimisers' initial rate)
    :param num_atoms: Number of atoms of the critic's support
    :param v_min: Smallest value of the support
    :param v_max: Largest value of the support
    :param net_arch: Hidden sizes: ``dict(pi=[...], qf=[...])``, or one list for both networks.
        Default: ``dict(pi=[512, 256, 128], qf=[1024, 512, 256])``
    :param activation_fn: Activation function of both networks
    :param n_critics: Number of independent critics (2: the twins)
    :param normalize_obs: Standardise observations with running statistics
    :param actor_keys: Dict observations: keys that feed the actor (and the critic).
        Default: see :func:`resolve_observation_keys`
    :param critic_only_keys: Dict observations: keys that feed only the critic (privileged state)
    :param fuse_linear_relu: Fused Linear+ReLU kernels on CPU: ``None`` where they pay (bf16), ``True``
        also in float32, ``False`` never (see :func:`~sb3_fasttd3.common.fused.fused_dtypes`)
    :param optimizer_class: Optimiser of both networks (AdamW by default)
    :param optimizer_kwargs: Optimiser arguments other than the learning rate.
        With AdamW, ``weight_decay`` defaults to 0.1; with Adam or AdamW, ``fused`` defaults to True
    """

    actor: nn.Module

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        num_atoms: int,
        v_min: float,
        v_max: float,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        n_critics: int = 2,
        normalize_obs: bool = True,
        actor_keys: list[str] | None = None,
        critic_only_keys: list[str] | None = None,
        fuse_linear_relu: bool | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.AdamW,
        optimizer_kwargs: dict[str, Any] | None = None,
    ):
        optimizer_kwargs = dict(optimizer_kwargs or {})
        if optimizer_class is th.optim.AdamW:
            optimizer_kwargs.setdefault("weight_decay", 0.1)
        if optimizer_class in (th.optim.Adam, th.optim.AdamW):
            # One kernel per step for all parameters, with the step count kept on the device (no host sync)
            optimizer_kwargs.setdefault("fused", True)
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=False,
        )
        self.net_arch = DEFAULT_NET_ARCH if net_arch is None else net_arch
        self.activation_fn = activation_fn
        self.n_critics = n_critics
        self.normalize_obs = normalize_obs
        self.fuse_linear_relu = fuse_linear_relu
        self.fused = fused_dtypes(fuse_linear_relu)

        self.actor_keys, self.critic_only_keys = resolve_observation_keys(observation_space, actor_keys, critic_only_keys)
        actor_dim = self._input_size(self.actor_keys)
        critic_only_dim = self._input_size(self.critic_only_keys) if self.critic_only_keys else 0
        self.action_dim = get_action_dim(action_space)
        actor_arch, critic_arch = get_actor_critic_arch(self.net_arch)

        # Separate statistics for the actor's inputs and the critic-only (privileged) inputs
        self.obs_normalizer = RunningNormalizer((actor_dim,)) if normalize_obs else None
        self.critic_obs_normalizer = RunningNormalizer((critic_only_dim,)) if normalize_obs and critic_only_dim else None
        self.actor = self.make_actor(actor_dim, actor_arch)
        self.critic_kwargs = dict(
            input_dim=actor_dim + critic_only_dim + self.action_dim,
            net_arch=critic_arch,
            activation_fn=activation_fn,
            num_atoms=num_atoms,
            v_min=v_min,
            v_max=v_max,
            n_critics=n_critics,
            fused=self.fused,
        )
        self.critic = DistributionalCritic(**self.critic_kwargs)  # type: ignore[arg-type]
        self.critic_target = DistributionalCritic(**self.critic_kwargs)  # type: ignore[arg-type]
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.critic_target.train(False)

        self.actor.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        self.critic.optimizer = self.optimizer_class(  # type: ignore[call-arg]
            self.critic.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )
        # Action bounds as tensors, to unscale actions on the device during rollouts
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32).flatten(), persistent=False)
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32).flatten(), persistent=False)

    def make_actor(self, input_dim: int, net_arch: list[int]) -> nn.Module:
        """:return: The actor network, from the (normalised) actor observation of ``input_dim`` features."""
        raise NotImplementedError

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                num_atoms=self.critic_kwargs["num_atoms"],
                v_min=self.critic_kwargs["v_min"],
                v_max=self.critic_kwargs["v_max"],
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                n_critics=self.n_critics,
                normalize_obs=self.normalize_obs,
                actor_keys=self.actor_keys,
                critic_only_keys=self.critic_only_keys or None,
                fuse_linear_relu=self.fuse_linear_relu,
                lr_schedule=self._dummy_schedule,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
            )
        )
        return data

    # ------------------------------------------------------------------ inputs

    def _input_size(self, keys: list[str] | None) -> int:
        if keys is None:
            return int(np.prod(self.observation_space.shape))  # type: ignore[arg-type]
        return sum(int(np.prod(self.observation_space[key].shape)) for key in keys)  # type: ignore[index]

    @staticmethod
    def _features(obs: PyTorchObs, keys: list[str] | None) -> th.Tensor:
        """The raw observation parts named by ``keys`` (the whole Box observation for ``None``), flat and float32."""
        if keys is None:
            assert isinstance(obs, th.Tensor)
            return obs.float().flatten(1)
        assert isinstance(obs, dict)
        return th.cat([obs[key].float().flatten(1) for key in keys], dim=1)

    def actor_input(self, obs: PyTorchObs, dtype: th.dtype = th.float32) -> th.Tensor:
        """
        :param obs: Raw observations
        :param dtype: Dtype the networks compute in (bf16 under bf16 autocast)
        :return: The actor's input: the actor keys, normalised if enabled
        """
        features = self._features(obs, self.actor_keys)
        return features.to(dtype) if self.obs_normalizer is None else self.obs_normalizer(features, dtype)

    def network_inputs(self, obs: PyTorchObs, dtype: th.dtype = th.float32) -> tuple[th.Tensor, th.Tensor]:
        """
        :param obs: Raw observations
        :param dtype: Dtype the networks compute in (bf16 under bf16 autocast)
        :return: The actor's and the critic's inputs (the critic's adds the critic-only keys)
        """
        actor_input = self.actor_input(obs, dtype)
        if not self.critic_only_keys:
            return actor_input, actor_input
        privileged = self._features(obs, self.critic_only_keys)
        if self.critic_obs_normalizer is None:
            privileged = privileged.to(dtype)
        else:
            privileged = self.critic_obs_normalizer(privileged, dtype)
        return actor_input, th.cat([actor_input, privileged], dim=1)

    def update_normalizer(self, obs: PyTorchObs) -> None:
        """Merge a batch of raw rollout observations into the running statistics."""
        if self.obs_normalizer is not None:
            self.obs_normalizer.update(self._features(obs, self.actor_keys))
        if self.critic_obs_normalizer is not None:
            self.critic_obs_normalizer.update(self._features(obs, self.critic_only_keys))

    # ------------------------------------------------------------------ acting

    def forward(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(observation, deterministic=deterministic)

    def unscale_action_tensor(self, scaled_action: th.Tensor) -> th.Tensor:
        """Map actions from [-1, 1] to the action space's ``[low, high]`` (torch twin of ``unscale_action``)."""
        return self.action_low + 0.5 * (scaled_action + 1.0) * (self.action_high - self.action_low)

    def set_training_mode(self, mode: bool) -> None:
        self.actor.train(mode)
        self.critic.train(mode)
        self.training = mode
