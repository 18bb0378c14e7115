"""FastSAC's tanh-squashed Gaussian actor and the policy that holds it with the shared twin C51 critic."""

import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn
from torch.nn import functional as F

from sb3_fasttd3.common.fused import mlp_forward
from sb3_fasttd3.common.normalization import ObservationNormalizer
from sb3_fasttd3.common.policies import FastActor, FastPolicy
from sb3_fasttd3.common.simba import make_network

#: Bounds of the actor's log standard deviation (the FastSAC authors'; SB3's SAC clamps to [-20, 2])
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def squashed_gaussian_log_prob(pre_tanh: th.Tensor, noise: th.Tensor, log_std: th.Tensor) -> th.Tensor:
    """
    Log-density of ``tanh(pre_tanh)`` where ``pre_tanh = mean + exp(log_std) * noise`` is Gaussian:
    ``log N(pre_tanh; mean, std) - sum log(1 - tanh(pre_tanh)^2)``, with the Jacobian term in the
    exact, stable form ``2 (log 2 - x - softplus(-2x))`` (SB3 adds an epsilon of 1e-6 inside the log instead).

    :param pre_tanh: The Gaussian sample before the tanh, ``[batch, action_dim]``
    :param noise: The standard normal noise it was drawn with, ``(pre_tanh - mean) / std``
    :param log_std: The log standard deviation
    :return: The log-probability of the squashed action, ``[batch]``
    """
    gaussian = -0.5 * noise.square() - log_std - 0.5 * math.log(2 * math.pi)
    jacobian = 2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))
    return (gaussian - jacobian).sum(dim=-1)


class GaussianActor(FastActor):
    """
    Stochastic policy network: ``features(obs) -> hidden... -> (mean, log_std)``, actions
    ``tanh(mean + std * N(0, I))`` (deterministic: ``tanh(mean)``); ``actor.predict(obs)`` answers as
    SB3's SAC actor does. ``forward`` and :meth:`action_log_prob` take observations already
    preprocessed and normalised (see :class:`~sb3_fasttd3.common.policies.FastActor`).

    The log standard deviation is bounded smoothly, ``log_std_min + (log_std_max - log_std_min) *
    (tanh(x) + 1) / 2`` (the FastSAC authors' form; SB3 clamps it), and the distribution is computed
    in float32 under bf16 autocast.

    :param observation_space: The observation space (its actor keys are read)
    :param action_space: The action space
    :param net_arch: Hidden layer sizes
    :param features_extractor: Network to extract features from the actor's observation keys
    :param features_dim: Number of features
    :param obs_normalizer: The policy's observation normaliser
    :param activation_fn: Activation after each hidden layer
    :param log_std_min: Smallest log standard deviation
    :param log_std_max: Largest log standard deviation
    :param output_init_std: Standard deviation of the MLP's initial output weights of the mean (zero bias)
    :param fused: Dtypes in which Linear+ReLU layers run fused (see :func:`~sb3_fasttd3.common.fused.fused_dtypes`)
    :param network: ``"mlp"`` or ``"simbav2"`` (see :func:`~sb3_fasttd3.common.simba.make_network`); its
        ``2 * action_dim`` outputs are the mean and the unbounded log standard deviation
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
        log_std_min: float = LOG_STD_MIN,
        log_std_max: float = LOG_STD_MAX,
        output_init_std: float = 0.01,
        fused: frozenset[th.dtype] = frozenset(),
        network: str = "mlp",
        simnorm_group_size: int | None = None,
        simnorm_layer_norm: bool = True,
    ):
        super().__init__(observation_space, action_space, features_extractor, obs_normalizer, fused)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        self.net_arch, self.features_dim, self.activation_fn = net_arch, features_dim, activation_fn
        self.output_init_std, self.network, self.simnorm_group_size = output_init_std, network, simnorm_group_size
        self.simnorm_layer_norm = simnorm_layer_norm
        self.net = make_network(
            network, features_dim, 2 * self.action_dim, net_arch, activation_fn, simnorm_group_size, False, simnorm_layer_norm
        )
        output_layer = self.net[-1]
        if isinstance(output_layer, nn.Linear):  # (SimbaV2's head has its own initialisation)
            nn.init.normal_(output_layer.weight[: self.action_dim], 0.0, output_init_std)
            nn.init.zeros_(output_layer.bias[: self.action_dim])

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {
            **super()._get_constructor_parameters(),
            "net_arch": self.net_arch,
            "features_dim": self.features_dim,
            "activation_fn": self.activation_fn,
            "log_std_min": self.log_std_min,
            "log_std_max": self.log_std_max,
            "output_init_std": self.output_init_std,
            "network": self.network,
            "simnorm_group_size": self.simnorm_group_size,
            "simnorm_layer_norm": self.simnorm_layer_norm,
        }

    def distribution(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """:return: The mean and the bounded log standard deviation before the tanh, float32."""
        mean, unbounded = mlp_forward(self.net, self.features_extractor(obs), fused=self.fused).float().chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (unbounded.tanh() + 1.0)
        return mean, log_std

    def action_log_prob(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """:return: Sampled actions in [-1, 1] (reparameterised) and their log-probabilities, ``[batch]``."""
        mean, log_std = self.distribution(obs)
        noise = th.randn_like(mean)
        pre_tanh = mean + log_std.exp() * noise
        return pre_tanh.tanh(), squashed_gaussian_log_prob(pre_tanh, noise, log_std)

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """:return: Actions scaled to [-1, 1]: sampled, or the mean's with ``deterministic``."""
        mean, log_std = self.distribution(obs)
        if deterministic:
            return mean.tanh()
        return (mean + log_std.exp() * th.randn_like(mean)).tanh()


class FastSACPolicy(FastPolicy):
    """
    Policy of FastSAC: the tanh-squashed Gaussian actor, the twin C51 critic with its Polyak target,
    and the observation normaliser applied to every network input. Arguments are those of
    :class:`~sb3_fasttd3.common.policies.FastPolicy`, plus:

    :param log_std_min: Smallest log standard deviation of the actor
    :param log_std_max: Largest log standard deviation of the actor
    :param actor_output_init_std: Standard deviation of the mean head's initial weights
    """

    actor: GaussianActor

    def __init__(
        self,
        *args: Any,
        log_std_min: float = LOG_STD_MIN,
        log_std_max: float = LOG_STD_MAX,
        actor_output_init_std: float = 0.01,
        **kwargs: Any,
    ):
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        self.actor_output_init_std = actor_output_init_std
        super().__init__(*args, **kwargs)

    def make_actor(self, features_extractor: BaseFeaturesExtractor, net_arch: list[int]) -> GaussianActor:
        return GaussianActor(
            self.observation_space,
            self.action_space,  # type: ignore[arg-type]
            net_arch,
            features_extractor,
            features_extractor.features_dim,
            self.obs_normalizer,
            self.activation_fn,
            self.log_std_min,
            self.log_std_max,
            self.actor_output_init_std,
            self.fused,
            self.network,
            self.actor_simnorm,
            simnorm_layer_norm=self.simnorm_layer_norm,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {
            **super()._get_constructor_parameters(),
            "log_std_min": self.log_std_min,
            "log_std_max": self.log_std_max,
            "actor_output_init_std": self.actor_output_init_std,
        }

    def exploration_action(self, observation: PyTorchObs) -> th.Tensor:
        """:return: Actions sampled from the policy for raw observations, scaled to [-1, 1]."""
        return self.actor(self.obs_normalizer(observation))


class SimbaV2Policy(FastSACPolicy):
    """FastSAC's policy with SimbaV2 networks (``network="simbav2"``): see :mod:`sb3_fasttd3.common.simba`."""

    default_network = "simbav2"


# (The policies choose their features extractor by the observation space: one class serves both aliases)
MlpPolicy = MultiInputPolicy = FastSACPolicy
SimbaV2MultiInputPolicy = SimbaV2Policy
