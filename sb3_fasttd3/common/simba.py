"""SimbaV2 networks (Lee et al., 2025, https://arxiv.org/abs/2502.15280) and simplicial normalisation (SimNorm).

SimbaV2 keeps every hidden representation on the unit hypersphere: the input, with a constant
shift feature appended, is L2-normalised and embedded; residual blocks interpolate (LERP, with a
learnable per-feature rate) between a block's input and its MLP's output and renormalise; learnable
per-feature scalers replace normalisation layers; the weight matrices have unit-norm rows, kept so by
:func:`project_to_sphere` after every optimiser step (which the FastTD3 reference implementation
omits). A :class:`SimbaV2Network` ends with a head whose output is an action (actor) or C51 logits
(critic).

SimNorm (Lavoie et al., 2022, https://arxiv.org/abs/2204.00616) splits features into groups of
``group_size`` and applies a softmax within each group, so that every group lies on a simplex; the
networks apply it to their penultimate features when asked.
"""

import math

import torch as th
from stable_baselines3.common.torch_layers import create_mlp
from torch import nn

#: The constant feature appended to SimbaV2's input before its normalisation (the reference's value)
SHIFT = 3.0
#: Expansion of the hidden width inside a SimbaV2 block's MLP
EXPANSION = 4


def l2_normalize(x: th.Tensor, eps: float = 1e-8) -> th.Tensor:
    """:return: ``x`` divided by its L2 norm along the last dimension."""
    return x / (x.norm(dim=-1, keepdim=True) + eps)


class SimNorm(nn.Module):
    """
    Simplicial normalisation: the softmax of each group of ``group_size`` consecutive features.

    :param group_size: Features per group (the number of features must be a multiple of it)
    """

    def __init__(self, group_size: int):
        super().__init__()
        self.group_size = group_size

    def forward(self, x: th.Tensor) -> th.Tensor:
        groups = x.unflatten(-1, (-1, self.group_size))
        return groups.softmax(dim=-1).flatten(-2)

    def extra_repr(self) -> str:
        return f"group_size={self.group_size}"


class Scaler(nn.Module):
    """
    A learnable per-feature scale, ``x * s``. The parameter is stored as ``s * scale / init`` so that
    its optimiser step works at the same relative size whatever ``init`` is (SimbaV2's parametrisation).

    :param dim: Number of features
    :param init: Initial value of the scale
    :param scale: Value the stored parameter starts at
    """

    def __init__(self, dim: int, init: float, scale: float):
        super().__init__()
        self.scale = nn.Parameter(th.full((dim,), scale))
        self.factor = init / scale

    def forward(self, x: th.Tensor) -> th.Tensor:
        return x * (self.scale * self.factor).to(x.dtype)


class HyperLinear(nn.Linear):
    """A linear layer without bias, orthogonally initialised, with unit-norm rows (:func:`project_to_sphere` keeps them so)."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__(in_features, out_features, bias=False)
        nn.init.orthogonal_(self.weight)
        with th.no_grad():
            self.weight.copy_(l2_normalize(self.weight))


class HyperEmbedding(nn.Module):
    """``normalize(scale(W normalize([x, shift])))``: the input onto the hypersphere."""

    def __init__(self, in_dim: int, hidden_dim: int):
        super().__init__()
        self.linear = HyperLinear(in_dim + 1, hidden_dim)
        self.scaler = Scaler(hidden_dim, math.sqrt(2.0 / hidden_dim), math.sqrt(2.0 / hidden_dim))

    def forward(self, x: th.Tensor) -> th.Tensor:
        shifted = th.cat([x, x.new_full((*x.shape[:-1], 1), SHIFT)], dim=-1)
        return l2_normalize(self.scaler(self.linear(l2_normalize(shifted))))


class LerpBlock(nn.Module):
    """
    A residual block on the hypersphere: ``normalize(x + alpha * (mlp(x) - x))`` with ``mlp`` an
    inverted bottleneck (``EXPANSION`` times wider), its output normalised, and ``alpha`` learnable per feature.

    :param hidden_dim: Width of the block
    :param num_blocks: Number of blocks of the network (sets the interpolation rate's initial value)
    """

    def __init__(self, hidden_dim: int, num_blocks: int):
        super().__init__()
        inner = hidden_dim * EXPANSION
        self.expand = HyperLinear(hidden_dim, inner)
        scale = math.sqrt(2.0 / hidden_dim) / math.sqrt(EXPANSION)
        self.scaler = Scaler(inner, scale, scale)
        self.contract = HyperLinear(inner, hidden_dim)
        self.alpha = Scaler(hidden_dim, 1.0 / (num_blocks + 1), 1.0 / math.sqrt(hidden_dim))

    def forward(self, x: th.Tensor) -> th.Tensor:
        # (A tiny epsilon keeps the bottleneck's output away from the zero vector, which has no direction)
        hidden = th.relu(self.scaler(self.expand(x))) + 1e-8
        update = l2_normalize(self.contract(hidden))
        return l2_normalize(x + self.alpha(update - x))


class SimbaV2Network(nn.Module):
    """
    ``embedding -> num_blocks LERP blocks -> head``, the head being ``W2 scale(W1 h) + b`` (with SimNorm on
    its hidden features when ``simnorm_group_size`` is given).

    :param in_dim: Input features
    :param out_dim: Outputs (actions, or the atoms of a C51 critic)
    :param hidden_dim: Width of the embedding and the blocks
    :param num_blocks: Number of residual blocks
    :param simnorm_group_size: Group size of SimNorm on the head's hidden features (None: no SimNorm)
    """

    def __init__(
        self, in_dim: int, out_dim: int, hidden_dim: int, num_blocks: int, simnorm_group_size: int | None = None
    ) -> None:
        super().__init__()
        self.embedding = HyperEmbedding(in_dim, hidden_dim)
        self.blocks = nn.Sequential(*(LerpBlock(hidden_dim, num_blocks) for _ in range(num_blocks)))
        self.head_hidden = HyperLinear(hidden_dim, hidden_dim)
        self.head_scaler = Scaler(hidden_dim, 1.0, 1.0)
        self.simnorm = SimNorm(simnorm_group_size) if simnorm_group_size else nn.Identity()
        self.head_output = HyperLinear(hidden_dim, out_dim)
        self.head_bias = nn.Parameter(th.zeros(out_dim))

    def forward(self, *inputs: th.Tensor) -> th.Tensor:
        """:param inputs: Input feature blocks, ``[batch, features_i]`` each (concatenated)"""
        x = inputs[0] if len(inputs) == 1 else th.cat([part.to(inputs[0].dtype) for part in inputs], dim=-1)
        h = self.blocks(self.embedding(x))
        h = self.simnorm(self.head_scaler(self.head_hidden(h)))
        return self.head_output(h) + self.head_bias.to(h.dtype)


def hyper_weights(module: nn.Module) -> list[th.Tensor]:
    """:return: The weights of ``module``'s :class:`HyperLinear` layers (the ones kept on the unit sphere)."""
    return [layer.weight for layer in module.modules() if isinstance(layer, HyperLinear)]


@th.no_grad()
def project_to_sphere(weights: list[th.Tensor]) -> None:
    """Normalise each row of each weight matrix to unit L2 norm (SimbaV2's projection after an optimiser step)."""
    for weight in weights:
        weight.div_(weight.norm(dim=1, keepdim=True).clamp(min=1e-8))


#: The networks a policy can build (``policy_kwargs["network"]``)
NETWORKS = ("mlp", "simbav2")


def make_network(
    network: str,
    input_dim: int,
    output_dim: int,
    net_arch: list[int],
    activation_fn: type[nn.Module],
    simnorm_group_size: int | None = None,
    squash_output: bool = False,
    simnorm_layer_norm: bool = True,
) -> nn.Sequential:
    """
    :param network: ``"mlp"`` (SB3's ``create_mlp``) or ``"simbav2"`` (a :class:`SimbaV2Network` of
        ``len(net_arch)`` blocks of width ``net_arch[0]``: the sizes must be equal)
    :param input_dim: Input features
    :param output_dim: Outputs
    :param net_arch: Hidden sizes (MLP), or one width per block (SimbaV2)
    :param activation_fn: Activation of the MLP's hidden layers
    :param simnorm_group_size: SimNorm on the penultimate features (for the MLP, in place of the last
        hidden layer's activation), with groups of this size; None: no SimNorm
    :param squash_output: A final tanh
    :param simnorm_layer_norm: In the MLP, a LayerNorm before SimNorm, as the FastTD3 authors' SimbaV2 code and
        TD-MPC2 have it (the group softmax then does not depend on the scale the last hidden layer drifts to);
        ``False``: SimNorm straight after the Linear, the layout of checkpoint format 3
    :return: The network, as a ``Sequential`` (which :func:`~sb3_fasttd3.common.fused.mlp_forward` runs)
    """
    if network == "simbav2" and (not net_arch or len(set(net_arch)) != 1):
        raise ValueError(f"SimbaV2 needs net_arch as one width per block, all equal (e.g. [512, 512]), got {net_arch}")
    if simnorm_group_size and (not net_arch or net_arch[-1] % simnorm_group_size != 0):
        raise ValueError(
            f"SimNorm's group size {simnorm_group_size} must divide the width of the penultimate layer (net_arch {net_arch})"
        )
    if network == "simbav2":
        layers: list[nn.Module] = [SimbaV2Network(input_dim, output_dim, net_arch[0], len(net_arch), simnorm_group_size)]
        return nn.Sequential(*layers, *([nn.Tanh()] if squash_output else []))
    layers = create_mlp(input_dim, output_dim, net_arch, activation_fn, squash_output=squash_output)
    if simnorm_group_size:
        # The activation of the last hidden layer: just before the output layer (and its tanh)
        position = len(layers) - (3 if squash_output else 2)
        layers[position] = SimNorm(simnorm_group_size)
        if simnorm_layer_norm:
            layers.insert(position, nn.LayerNorm(net_arch[-1]))
    return nn.Sequential(*layers)
