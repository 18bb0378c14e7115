"""Categorical (C51) value distributions: fixed support, projection and expectation."""

import torch as th


def make_support(
    v_min: float, v_max: float, num_atoms: int, device: th.device | str = "cpu", dtype: th.dtype = th.float32
) -> th.Tensor:
    """
    The fixed atoms ``z_j = v_min + j * (v_max - v_min) / (num_atoms - 1)``.

    :param v_min: Smallest representable return
    :param v_max: Largest representable return
    :param num_atoms: Number of atoms (at least 2)
    :param device: Device of the returned tensor
    :param dtype: Data type of the returned tensor
    :return: Support of shape ``(num_atoms,)``
    """
    if num_atoms < 2:
        raise ValueError(f"num_atoms must be at least 2, got {num_atoms}")
    if not v_min < v_max:
        raise ValueError(f"v_min must be smaller than v_max, got v_min={v_min}, v_max={v_max}")
    return th.linspace(v_min, v_max, num_atoms, device=device, dtype=dtype)


def expectation(probs: th.Tensor, support: th.Tensor) -> th.Tensor:
    """
    Expected value ``sum_j p_j z_j`` of categorical distributions.

    :param probs: Probabilities, shape ``(..., num_atoms)``
    :param support: Atoms, shape ``(num_atoms,)``
    :return: Expected values, shape ``(...)``
    """
    return (probs * support).sum(dim=-1)


def categorical_projection(
    probs: th.Tensor,
    rewards: th.Tensor,
    discounts: th.Tensor,
    support: th.Tensor,
) -> th.Tensor:
    """
    Project the shifted distributions ``rewards + discounts * z`` back onto the support
    (the categorical projection of Bellemare et al., 2017).

    Each shifted atom ``T z_j`` is clamped to ``[v_min, v_max]`` and its mass split
    between its two neighbouring atoms in proportion to their distance. The lower atom
    index is clamped to ``num_atoms - 2`` so the upper neighbour always exists: when
    ``T z_j`` falls exactly on an atom the whole mass goes to that atom, never lost or
    counted twice. Mass is conserved for every input and the expectation is preserved
    whenever no shifted atom is clamped.

    :param probs: Next-state probabilities, shape ``(..., batch, num_atoms)``
        (e.g. one row per twin critic)
    :param rewards: (n-step) returns, shape ``(batch,)``
    :param discounts: Bootstrap discounts ``gamma^k * (1 - terminated)``, shape ``(batch,)``
    :param support: Atoms, shape ``(num_atoms,)``
    :return: Projected probabilities, same shape as ``probs``
    """
    num_atoms = support.shape[0]
    v_min, v_max = support[0], support[-1]
    delta_z = (v_max - v_min) / (num_atoms - 1)

    # Shifted atoms and their fractional position on the support: (batch, num_atoms)
    target_z = (rewards.unsqueeze(-1) + discounts.unsqueeze(-1) * support).clamp(v_min, v_max)
    # Clamped again because rounding can put ``position`` a hair outside [0, num_atoms - 1]
    position = ((target_z - v_min) / delta_z).clamp(0, num_atoms - 1)
    lower = position.floor().clamp(0, num_atoms - 2)
    upper_weight = position - lower
    lower_index = lower.long().expand_as(probs)

    projected = th.zeros_like(probs)
    projected.scatter_add_(-1, lower_index, probs * (1.0 - upper_weight))
    projected.scatter_add_(-1, lower_index + 1, probs * upper_weight)
    return projected


def pessimistic_distribution(dists: th.Tensor, support: th.Tensor) -> th.Tensor:
    """
    Clipped double Q for distributions: per sample, the distribution of the critic whose
    expectation is the smallest.

    :param dists: Probabilities of every critic, shape ``(n_critics, batch, num_atoms)``
    :param support: Atoms, shape ``(num_atoms,)``
    :return: The selected probabilities, shape ``(1, batch, num_atoms)`` (broadcasts over critics)
    """
    pessimistic_critic = expectation(dists, support).argmin(dim=0)  # [batch]
    index = pessimistic_critic.view(1, -1, 1).expand(1, *dists.shape[1:])
    return dists.gather(0, index)


def gaussian_logits(support: th.Tensor, centre: float, std: float) -> th.Tensor:
    """
    :param support: The atoms, ``(num_atoms,)``
    :param centre: Where the distribution is centred (clipped to the support)
    :param std: Its standard deviation, in the support's units
    :return: Logits (log-probabilities) of a Gaussian discretised on the atoms, ``(num_atoms,)``, each atom's
        probability floored at ``exp(-20)`` times the peak's: the Gaussian's tails would otherwise reach float32's
        subnormal numbers (below ``exp(-87)``), which CPUs compute many times slower (the critic steps took 1.6x)
    """
    centre = min(max(centre, support[0].item()), support[-1].item())
    return (-0.5 * ((support - centre) / std) ** 2).clamp(min=-20.0).log_softmax(dim=-1)
