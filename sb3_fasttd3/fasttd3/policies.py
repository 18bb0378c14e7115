"""FastTD3's deterministic actor and the policy that holds it with the shared twin C51 critic."""

from typing import Any

import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_fasttd3.common.fused import mlp_forward
from sb3_fasttd3.common.policies import FastPolicy


class Actor(nn.Module):
    """
    Deterministic policy network ``obs -> hidden... -> tanh(action)``.

    :param input_dim: Size of the (normalised) actor observation
    :param action_dim: Number of action dimensions
    :param net_arch: Hidden layer sizes
    :param activation_fn: Activation after each hidden layer
    :param output_init_std: Standard deviation of the output layer's initial weights (zero bias),
        so that the initial policy is close to the zero action
    :param fused: Dtypes in which Linear+ReLU layers run fused (see :func:`~sb3_fasttd3.common.fused.fused_dtypes`)
    """

    def __init__(
        self,
        input_dim: int,
        action_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        output_init_std: float = 0.01,
        fused: frozenset[th.dtype] = frozenset(),
    ):
        super().__init__()
        self.fused = fused
        self.mu = nn.Sequential(*create_mlp(input_dim, action_dim, net_arch, activation_fn, squash_output=True))
        output_layer = self.mu[-2]
        assert isinstance(output_layer, nn.Linear)
        nn.init.normal_(output_layer.weight, 0.0, output_init_std)
        nn.init.zeros_(output_layer.bias)

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return mlp_forward(self.mu, obs, fused=self.fused)


class FastTD3Policy(FastPolicy):
    """
    Policy of FastTD3: the deterministic actor, the twin C51 critic with its Polyak target (there
    is no target actor), and the running observation normalisers applied to every network input.
    Arguments are those of :class:`~sb3_fasttd3.common.policies.FastPolicy`, plus:

    :param actor_output_init_std: Standard deviation of the actor's initial output weights
    """

    actor: Actor

    def __init__(self, *args: Any, actor_output_init_std: float = 0.01, **kwargs: Any):
        self.actor_output_init_std = actor_output_init_std
        super().__init__(*args, **kwargs)

    def make_actor(self, input_dim: int, net_arch: list[int]) -> Actor:
        return Actor(input_dim, self.action_dim, net_arch, self.activation_fn, self.actor_output_init_std, self.fused)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "actor_output_init_std": self.actor_output_init_std}

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        # TD3's policy is deterministic: exploration noise is added by the algorithm.
        # Only the actor keys are read: critic-only (privileged) observations never reach the actor
        return self.actor(self.actor_input(observation))

    def exploration_action(self, observation: PyTorchObs, noise_std: th.Tensor) -> th.Tensor:
        """
        :param observation: Raw observations, ``(n_envs, ...)``
        :param noise_std: Per-env standard deviation of the Gaussian exploration noise, ``(n_envs, 1)``
        :return: ``clip(actor(obs) + noise_std * N(0, I), -1, 1)``, scaled actions
        """
        action = self._predict(observation)
        return (action + noise_std * th.randn_like(action)).clamp(-1.0, 1.0)


MlpPolicy = FastTD3Policy


class MultiInputPolicy(FastTD3Policy):
    """FastTD3 policy for Dict observations (asymmetric actor-critic); see :class:`FastTD3Policy`."""
