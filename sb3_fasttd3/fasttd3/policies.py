"""Actor, twin C51 critic and the FastTD3 policy that holds them with the observation normaliser."""

import math
from itertools import pairwise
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
from sb3_fasttd3.common.normalization import RunningNormalizer

DEFAULT_NET_ARCH = {"pi": [512, 256, 128], "qf": [1024, 512, 256]}


class Actor(nn.Module):
    """
    Deterministic policy network ``obs -> hidden... -> tanh(action)``.

    :param input_dim: Size of the (normalised) actor observation
    :param action_dim: Number of action dimensions
    :param net_arch: Hidden layer sizes
    :param activation_fn: Activation after each hidden layer
    :param output_init_std: Standard deviation of the output layer's initial weights (zero bias),
        so that the initial policy is close to the zero action
    """

    def __init__(
        self,
        input_dim: int,
        action_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        output_init_std: float = 0.01,
    ):
        super().__init__()
        self.mu = nn.Sequential(*create_mlp(input_dim, action_dim, net_arch, activation_fn, squash_output=True))
        output_layer = self.mu[-2]
        assert isinstance(output_layer, nn.Linear)
        nn.init.normal_(output_layer.weight, 0.0, output_init_std)
        nn.init.zeros_(output_layer.bias)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return self.mu(obs)


class EnsembleLinear(nn.Module):
    """
    ``n_members`` independent linear layers evaluated with one batched matmul.

    Each member is initialised like ``nn.Linear`` (uniform in ``+-1/sqrt(in_features)``).

    :param n_members: Number of independent layers
    :param in_features: Input size
    :param out_features: Output size
    """

    def __init__(self, n_members: int, in_features: int, out_features: int):
        super().__init__()
        self.in_features, self.out_features = in_features, out_features
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: th.Tensor) -> th.Tensor:
        # x: [n_members, batch, in_features] -> [n_members, batch, out_features]
        return th.baddbmm(self.bias, x, self.weight)

    def extra_repr(self) -> str:
        return f"n_members={self.weight.shape[0]}, in_features={self.in_features}, out_features={self.out_features}"


class DistributionalCritic(nn.Module):
    """
    ``n_critics`` independent C51 critics ("twins"): each maps ``(obs, action)`` to logits over
    the fixed support ``linspace(v_min, v_max, num_atoms)``. The twins are stored stacked and run
    as one batched matmul per layer; their parameters never mix.

    :param input_dim: Size of the critic observation plus the action
    :param net_arch: Hidden layer sizes
    :param activation_fn: Activation after each hidden layer
    :param num_atoms: Number of atoms of the support
    :param v_min: Smallest value of the support
    :param v_max: Largest value of the support
    :param n_critics: Number of independent critics
    """

    support: th.Tensor

    def __init__(
        self,
        input_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        num_atoms: int = 101,
        v_min: float = -250.0,
        v_max: float = 250.0,
        n_critics: int = 2,
    ):
        super().__init__()
        self.n_critics = n_critics
        sizes = [input_dim, *net_arch]
        layers: list[nn.Module] = []
        for in_size, out_size in pairwise(sizes):
            layers += [EnsembleLinear(n_critics, in_size, out_size), activation_fn()]
        layers.append(EnsembleLinear(n_critics, sizes[-1], num_atoms))
        self.net = nn.Sequential(*layers)
        self.register_buffer("support", make_support(v_min, v_max, num_atoms))

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """:return: Logits in float32 (also under bf16 autocast), ``[n_critics, batch, num_atoms]``"""
        x = th.cat([obs, actions.to(obs.dtype)], dim=-1)
        # Softmax, projection and cross-entropy downstream stay in float32
        return self.net(x.expand(self.n_critics, *x.shape)).float()

    def q_values(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """:return: Expected values of every twin, ``[n_critics, batch]``"""
        return expectation(self(obs, actions).softmax(dim=-1), self.support)


class FastTD3Policy(BasePolicy):
    """
    Policy of FastTD3: the actor, the twin C51 critic with its Polyak target (there is no target
    actor), and the running observation normaliser applied to every network input.

    :param observation_space: Observation space (a flat Box)
    :param action_space: Action space (a Box)
    :param lr_schedule: Learning rate schedule (its value at progress 1 sets the optimisers' initial rate)
    :param net_arch: Hidden sizes: ``dict(pi=[...], qf=[...])``, or one list for both networks.
        Default: ``dict(pi=[512, 256, 128], qf=[1024, 512, 256])``
    :param activation_fn: Activation function of both networks
    :param num_atoms: Number of atoms of the critic's support
    :param v_min: Smallest value of the support
    :param v_max: Largest value of the support
    :param n_critics: Number of independent critics (2: the twins)
    :param normalize_obs: Standardise observations with running statistics
    :param actor_output_init_std: Standard deviation of the actor's initial output weights
    :param optimizer_class: Optimiser of both networks (AdamW by default)
    :param optimizer_kwargs: Optimiser arguments other than the learning rate.
        With AdamW, ``weight_decay`` defaults to 0.1; with Adam or AdamW, ``fused`` defaults to True
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        num_atoms: int = 101,
        v_min: float = -250.0,
        v_max: float = 250.0,
        n_critics: int = 2,
        normalize_obs: bool = True,
        actor_output_init_std: float = 0.01,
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
        self.num_atoms, self.v_min, self.v_max = num_atoms, v_min, v_max
        self.n_critics = n_critics
        self.normalize_obs = normalize_obs
        self.actor_output_init_std = actor_output_init_std

        obs_dim = int(np.prod(observation_space.shape))  # type: ignore[arg-type]
        action_dim = get_action_dim(action_space)
        actor_arch, critic_arch = get_actor_critic_arch(self.net_arch)

        self.obs_normalizer = RunningNormalizer((obs_dim,)) if normalize_obs else None
        self.actor = Actor(obs_dim, action_dim, actor_arch, activation_fn, actor_output_init_std)
        critic_kwargs = dict(
            input_dim=obs_dim + action_dim,
            net_arch=critic_arch,
            activation_fn=activation_fn,
            num_atoms=num_atoms,
            v_min=v_min,
            v_max=v_max,
            n_critics=n_critics,
        )
        self.critic = DistributionalCritic(**critic_kwargs)  # type: ignore[arg-type]
        self.critic_target = DistributionalCritic(**critic_kwargs)  # type: ignore[arg-type]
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
        self.register_buffer("action_low", th.as_tensor(action_space.low, dtype=th.float32), persistent=False)
        self.register_buffer("action_high", th.as_tensor(action_space.high, dtype=th.float32), persistent=False)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                num_atoms=self.num_atoms,
                v_min=self.v_min,
                v_max=self.v_max,
                n_critics=self.n_critics,
                normalize_obs=self.normalize_obs,
                actor_output_init_std=self.actor_output_init_std,
                lr_schedule=self._dummy_schedule,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
            )
        )
        return data

    # ------------------------------------------------------------------ inputs

    def normalize(self, obs: PyTorchObs) -> th.Tensor:
        """:return: The network input for raw observations ``obs`` (flattened, normalised if enabled)."""
        assert isinstance(obs, th.Tensor)
        flat = obs.float().flatten(1)
        return flat if self.obs_normalizer is None else self.obs_normalizer(flat)

    def update_normalizer(self, obs: PyTorchObs) -> None:
        """Merge a batch of raw rollout observations into the running statistics."""
        if self.obs_normalizer is not None:
            assert isinstance(obs, th.Tensor)
            self.obs_normalizer.update(obs.float().flatten(1))

    # ------------------------------------------------------------------ acting

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        # TD3's policy is deterministic: exploration noise is added by the algorithm
        return self.actor(self.normalize(observation))

    def forward(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(observation, deterministic=deterministic)

    def exploration_action(self, observation: PyTorchObs, noise_std: th.Tensor) -> th.Tensor:
        """
        :param observation: Raw observations, ``(n_envs, ...)``
        :param noise_std: Per-env standard deviation of the Gaussian exploration noise, ``(n_envs, 1)``
        :return: ``clip(actor(obs) + noise_std * N(0, I), -1, 1)``, scaled actions
        """
        action = self._predict(observation)
        return (action + noise_std * th.randn_like(action)).clamp(-1.0, 1.0)

    def unscale_action_tensor(self, scaled_action: th.Tensor) -> th.Tensor:
        """Map actions from [-1, 1] to the action space's ``[low, high]`` (torch twin of ``unscale_action``)."""
        return self.action_low + 0.5 * (scaled_action + 1.0) * (self.action_high - self.action_low)

    def set_training_mode(self, mode: bool) -> None:
        self.actor.train(mode)
        self.critic.train(mode)
        self.training = mode


MlpPolicy = FastTD3Policy
