"""Categorical (C51) value distributions: support, projection, expectation, and the twin critics' loss."""

import torch as th

from sb3_fasttd3.common.utils import weighted_mean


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
    source_support: th.Tensor | None = None,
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
    :param support: Atoms projected onto, evenly spaced, shape ``(num_atoms,)``
    :param source_support: Atoms of ``probs`` when they are not ``support``'s (a fitted support's target critics,
        which follow the critics' support by Polyak averaging), shape ``(num_atoms,)``, any spacing
    :return: Projected probabilities, same shape as ``probs``
    """
    num_atoms = support.shape[0]
    v_min, v_max = support[0], support[-1]
    delta_z = (v_max - v_min) / (num_atoms - 1)
    source_support = support if source_support is None else source_support

    # Shifted atoms and their fractional position on the support: (batch, num_atoms)
    target_z = (rewards.unsqueeze(-1) + discounts.unsqueeze(-1) * source_support).clamp(v_min, v_max)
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


def tilted_logits(support: th.Tensor, mean: float, max_tilt: float = 20.0) -> th.Tensor:
    """
    The most uniform distribution on the atoms whose expectation is ``mean`` (the maximum-entropy one):
    ``p_j`` proportional to ``exp(tilt * x_j)``, with ``x_j`` the atoms' positions from 0 (``v_min``) to 1
    (``v_max``) and the tilt found by bisection. The tilt is bounded by ``max_tilt``: the top atom is at most
    ``exp(max_tilt)`` times as likely as the bottom one, so a mean within about ``1 / max_tilt`` of the width of
    either end gets the nearest expectation that allows.

    :param support: The atoms, ``(num_atoms,)``, evenly spaced and increasing
    :param mean: The expectation wanted, in the support's units
    :param max_tilt: The largest tilt, either way
    :return: Logits (log-probabilities), ``(num_atoms,)``, on the support's device; uniform for the midpoint
    """
    # (The atoms are evenly spaced: their positions do not depend on the support's unit, nor do the logits)
    positions = th.linspace(0.0, 1.0, support.shape[0], dtype=th.float64)
    low_atom, high_atom = support[[0, -1]].tolist()
    target = (mean - low_atom) / (high_atom - low_atom)
    low, high = -max_tilt, max_tilt
    for _ in range(60):  # the expectation increases with the tilt
        tilt = (low + high) / 2
        if (positions * (tilt * positions).softmax(dim=-1)).sum().item() < target:
            low = tilt
        else:
            high = tilt
    return (tilt * positions).log_softmax(dim=-1).to(support.device, support.dtype)


def twin_categorical_loss(
    log_probs: th.Tensor,
    next_probs: th.Tensor,
    returns: th.Tensor,
    discounts: th.Tensor,
    support: th.Tensor,
    next_support: th.Tensor,
    weights: th.Tensor,
    use_cdq: bool = True,
) -> tuple[th.Tensor, dict[str, th.Tensor]]:
    """
    The C51 loss of twin critics: the cross-entropy of each critic's distribution at ``(s, a)`` against the
    target distribution, the target critics' distributions at ``(s', a')`` shifted to ``returns + discounts * z``
    and projected onto the support. With clipped double Q, per sample the projected distribution of the twin
    with the smaller expectation is the target of both (expectations taken in value space, over ``support``).

    :param log_probs: The critics' log-probabilities at ``(s, a)``, ``(n_critics, batch, num_atoms)``
    :param next_probs: The target critics' probabilities at ``(s', a')`` (no gradient), ``(n_critics, batch, num_atoms)``
    :param returns: The (n-step) returns in the critics' units, including any shift of the target's values
        before discounting (SAC's entropy bonus), ``(batch,)``
    :param discounts: Bootstrap discounts ``gamma^k * (1 - terminated)``, ``(batch,)``
    :param support: The critics' atoms, ``(num_atoms,)``
    :param next_support: The target critics' atoms, ``(num_atoms,)``: the critics' for a fixed support; a fitted
        support's, which follow the critics' by Polyak averaging, differ from them while the support moves
    :param weights: Per-sample weights (0 for samples to ignore), ``(batch,)``
    :param use_cdq: Clipped double Q (else each twin bootstraps from its own target)
    :return: The loss (summed over twins, weighted mean over the batch), and statistics: the mean expected Q,
        and the shares of the target mass that fell below and above the support (clipped to its ends: a support
        too small for the task's returns shows there)
    """
    with th.no_grad():
        target = categorical_projection(next_probs, returns, discounts, support, next_support)
        if use_cdq:
            target = pessimistic_distribution(target, support)
    cross_entropy = -(target * log_probs).sum(dim=-1).sum(dim=0)  # [batch], summed over twins
    loss = weighted_mean(cross_entropy, weights)
    with th.no_grad():
        shifted = returns.unsqueeze(-1) + discounts.unsqueeze(-1) * next_support  # [batch, atoms]
        statistics = {
            "q_mean": weighted_mean(expectation(log_probs.exp(), support).mean(dim=0), weights),
            "target_mass_below_support": weighted_mean((next_probs * (shifted < support[0])).sum(-1).mean(0), weights),
            "target_mass_above_support": weighted_mean((next_probs * (shifted > support[-1])).sum(-1).mean(0), weights),
        }
    return loss, statistics


def fitted_support_bounds(reward_range: th.Tensor, gamma: float, scale: th.Tensor | float = 1.0) -> th.Tensor:
    """
    The support that holds every discounted return of the rewards seen: ``[r_min / (1 - gamma), r_max / (1 - gamma)]``
    with ``r_min <= 0 <= r_max`` the smallest and largest rewards seen (bounded by 0, the value after a termination).
    Any target ``r + gamma * z`` of a reward in that range and an atom ``z`` of the support lies in it again, so no
    target mass is clipped; a new extreme reward widens it.

    :param reward_range: The smallest and largest rewards seen, each bounded by 0, ``(2,)``
    :param gamma: Discount factor
    :param scale: The factor rewards are multiplied by before the critics learn them (``normalize_reward``)
    :return: ``(v_min, v_max)``, ``(2,)``; ``(-1, 1)`` while every reward seen is 0
    """
    bounds = reward_range * scale / (1.0 - gamma)
    empty = (bounds[1] - bounds[0]) <= 0
    return th.where(empty, th.linspace(-1.0, 1.0, 2, device=bounds.device), bounds)


def fit_support_(support: th.Tensor, target_support: th.Tensor, bounds: th.Tensor, untrained: bool) -> None:
    """
    Set the critics' atoms to ``num_atoms`` evenly spaced values from ``bounds[0]`` to ``bounds[1]``, in place and on
    the device. The target critics' atoms then follow them by Polyak averaging, as their weights follow the critics'
    (their distributions are projected from their own atoms onto the critics'); ``untrained`` critics have no values
    to keep, and their targets take the new atoms at once.

    :param support: The critics' atoms, ``(num_atoms,)``
    :param target_support: The target critics' atoms, ``(num_atoms,)``
    :param bounds: ``(v_min, v_max)``, ``(2,)`` (:func:`fitted_support_bounds`)
    :param untrained: Whether the critics have made no gradient step yet
    """
    positions = th.linspace(0.0, 1.0, support.shape[0], device=support.device)
    support.copy_(bounds[0] + (bounds[1] - bounds[0]) * positions)
    if untrained:
        target_support.copy_(support)


def describe_support(v_min: float | str, v_max: float | str, support: th.Tensor) -> str:
    """:return: The critics' support in words: its bounds, and for a fitted one its current atoms' (read from the device)."""
    if v_min != "auto":
        return f"[v_min={v_min}, v_max={v_max}]"
    low, high = support[[0, -1]].tolist()
    return f"[{low:.4g}, {high:.4g}] (fitted to the rewards seen: v_min='auto', v_max='auto')"
