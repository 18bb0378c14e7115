"""FastTD3's deterministic actor and the policy that holds it with the shared twin C51 critic."""

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_fasttd3.common.fused import mlp_forward
from sb3_fasttd3.common.normalization import ObservationNormalizer
from sb3_fasttd3.common.policies import FastActor, FastPolicy
from sb3_fasttd3.common.simba import make_network


class Actor(FastActor):
    """
    Deterministic policy network ``features(obs) -> hidden... -> tanh(action)``; ``actor.predict(obs)``
    answers as SB3's TD3 actor does (see :class:`~sb3_fasttd3.common.policies.FastActor`).

    :param observation_space: The observation space (its actor keys are read)
    :param action_space: The action space
    :param net_arch: Hidden layer sizes
    :param features_extractor: Network to extract features from the actor's observation keys
    :param features_dim: Number of features
    :param obs_normalizer: The policy's observation normaliser
    :param activation_fn: Activation after each hidden layer
    :param output_init_std: Standard deviation of the MLP's output layer's initial weights (zero bias),
        so that the initial policy is close to the zero action
    :param fused: Dtypes in which Linear+ReLU layers run fused (see :func:`~sb3_fasttd3.common.fused.fused_dtypes`)
    :param network: ``"mlp"`` or ``"simbav2"`` (see :func:`~sb3_fasttd3.common.simba.make_network`)
    :param simnorm_group_size: SimNorm on the penultimate features, with groups of this size (None: none)
    :param simnorm_layer_norm: A LayerNorm before the MLP's SimNorm (see :func:`~sb3_fasttd3.common.simba.make_network`)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        obs_normalizer: ObservationNormalizer,
        activation_fn: type[nn.Module] = nn.ReLU,
        output_init_std: float = 0.01,
        fused: frozenset[th.dtype] = frozenset(),
        network: str = "mlp",
        simnorm_group_size: int | None = None,
        simnorm_layer_norm: bool = True,
    ):
        super().__init__(observation_space, action_space, features_extractor, obs_normalizer, fused)
        self.net_arch, self.features_dim, self.activation_fn = net_arch, features_dim, activation_fn
        self.output_init_std, self.network, self.simnorm_group_size = output_init_std, network, simnorm_group_size
        self.simnorm_layer_norm = simnorm_layer_norm
        self.mu = make_network(
            network, features_dim, self.action_dim, net_arch, activation_fn, simnorm_group_size, True, simnorm_layer_norm
        )
        output_layer = self.mu[-2]
        if isinstance(output_layer, nn.Linear):  # (SimbaV2's head has its own initialisation)
            nn.init.normal_(output_layer.weight, 0.0, output_init_std)
            nn.init.zeros_(output_layer.bias)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {
            **super()._get_constructor_parameters(),
            "net_arch": self.net_arch,
            "features_dim": self.features_dim,
            "activation_fn": self.activation_fn,
            "output_init_std": self.output_init_std,
            "network": self.network,
            "simnorm_group_size": self.simnorm_group_size,
            "simnorm_layer_norm": self.simnorm_layer_norm,
        }

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        # (TD3's actor is deterministic: exploration noise is added by the algorithm)
        return mlp_forward(self.mu, self.features_extractor(obs), fused=self.fused)


class FastTD3Policy(FastPolicy):
    """
    Policy of FastTD3: the deterministic actor, the twin C51 critic with its Polyak target (there
    is no target actor), and the observation normaliser applied to every network input. Arguments
    are those of :class:`~sb3_fasttd3.common.policies.FastPolicy`, plus:

    :param actor_output_init_std: Standard deviation of the actor's initial output weights
    """

    actor: Actor

    def __init__(self, *args: Any, actor_output_init_std: float = 0.01, **kwargs: Any):
        self.actor_output_init_std = actor_output_init_std
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor, net_arch: list[int]) -> Actor:
        return Actor(
            self.observation_space,
            self.action_space,  # type: ignore[arg-type]
            net_arch,
            features_extractor,
            features_extractor.features_dim,
            self.obs_normalizer,
            self.activation_fn,
            self.actor_output_init_std,
            self.fused,
            self.network,
            self.actor_simnorm,
            simnorm_layer_norm=self.simnorm_layer_norm,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "actor_output_init_std": self.actor_output_init_std}

    def exploration_action(self, observation: PyTorchObs, noise_std: th.Tensor) -> th.Tensor:
        """
        :param observation: Raw observations, ``(n_envs, ...)``
        :param noise_std: Per-env standard deviation of the Gaussian exploration noise, ``(n_envs, 1)``
        :return: ``clip(actor(obs) + noise_std * N(0, I), -1, 1)``, scaled actions
        """
        action = self._predict(observation)
        return (action + noise_std * th.randn_like(action)).clamp(-1.0, 1.0)


class SimbaV2Policy(FastTD3Policy):
    """FastTD3's policy with SimbaV2 networks (``network="simbav2"``): see :mod:`sb3_fasttd3.common.simba`."""

    default_network = "simbav2"


# (The policies choose their features extractor by the observation space: one class serves both aliases)
MlpPolicy = MultiInputPolicy = FastTD3Policy
SimbaV2MultiInputPolicy = SimbaV2Policy
