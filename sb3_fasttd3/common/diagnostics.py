"""
Training diagnostics logged under ``train/``: value estimates against realised returns, tanh
saturation, gradient norms, and the normaliser statistics. All are computed on the device and read
with the other training statistics once per log dump (no host synchronisation per step).
"""

import math
from collections.abc import Iterable

import torch as th

from sb3_fasttd3.common.normalization import ObservationNormalizer

#: ``|pre-tanh| > 3`` counts as saturated: there tanh's derivative ``1 - tanh^2`` is below 1%
TANH_SATURATION_THRESHOLD = 3.0


def tanh_saturation(squashed: th.Tensor, threshold: float = TANH_SATURATION_THRESHOLD) -> th.Tensor:
    """
    :param squashed: Outputs of a tanh (the actor's scaled actions), any shape
    :param threshold: The ``|pre-tanh|`` beyond which a component counts as saturated
    :return: The share of components whose pre-tanh value exceeds ``threshold`` in magnitude, a 0-d tensor
        (read from the outputs: ``|tanh x| > tanh(threshold)`` exactly when ``|x| > threshold``)
    """
    return (squashed.detach().float().abs() > math.tanh(threshold)).float().mean()


def clip_gradients(parameters: Iterable[th.Tensor], max_norm: float | None) -> th.Tensor:
    """
    :param parameters: Parameters whose ``.grad`` were just computed
    :param max_norm: Rescale the gradients so that their joint L2 norm is at most this (``None``: leave them)
    :return: The joint L2 norm of the gradients before clipping, a 0-d tensor on their device
    """
    parameters = [p for p in parameters if p.grad is not None]
    norm = th.nn.utils.get_total_norm([p.grad for p in parameters], foreach=True)
    if max_norm is not None:
        th.nn.utils.clip_grads_with_norm_(parameters, max_norm, norm, foreach=True)
    return norm


class EpisodeValueTracker:
    """
    Per env, the critic's value of the first step it saw of the current episode, ``Q(s_0, a_0)``, and
    the discounted return realised from there, ``sum_t gamma^t r_t``. When an episode ends, both go to
    the sums read at log time: start values far above the realised returns show an over-estimating
    critic (what clipped double Q is there to prevent), far below an under-estimating one.

    The comparison is approximate by design: the realised return follows the exploration policy (noisy
    actions) while the critic values the actor's; an episode cut by a time limit lacks the return after
    it (``gamma^1000 < 1e-4`` for 1000 steps at ``gamma = 0.99``); FastSAC's values include its entropy
    bonus, which the rewards do not.

    :param n_envs: Number of envs
    :param gamma: Discount factor
    :param device: Where the per-env state lives
    """

    def __init__(self, n_envs: int, gamma: float, device: th.device):
        self.gamma = gamma
        self.start_values = th.zeros(n_envs, device=device)
        self.returns = th.zeros(n_envs, device=device)
        self.discounts = th.ones(n_envs, device=device)
        self.at_start = th.ones(n_envs, dtype=th.bool, device=device)

    def step(self, values: th.Tensor, rewards: th.Tensor, ended: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        :param values: The critic's values of this step's observations and actions, ``(n_envs,)``
        :param rewards: The rewards of this step (in the critic's units), ``(n_envs,)``
        :param ended: Whether each env's episode ended at this step, ``(n_envs,)`` bool
        :return: Over the episodes that ended at this step: the sum of their start values, the sum of
            their realised discounted returns, and their number (0-d tensors)
        """
        self.start_values = th.where(self.at_start, values.float(), self.start_values)
        self.returns = self.returns + self.discounts * rewards.float()
        self.discounts = self.discounts * self.gamma
        weights = ended.float()
        sums = (self.start_values * weights).sum(), (self.returns * weights).sum(), weights.sum()
        self.returns = self.returns * (~ended)
        self.discounts = th.where(ended, 1.0, self.discounts)
        self.at_start = ended.clone()
        return sums


def normalizer_statistics(obs_normalizer: ObservationNormalizer) -> dict[str, th.Tensor]:
    """
    :return: Per standardised observation part (suffixed ``_<key>`` for Dict observations): the largest
        ``|running mean|`` and the smallest and largest running standard deviation over its features,
        as 0-d tensors (a feature whose std stays at the floor, or a mean that keeps drifting, shows there)
    """
    statistics = {}
    for key, normalizer in obs_normalizer.normalizers.items():
        suffix = "" if len(obs_normalizer.normalizers) == 1 else f"_{key}"
        std = normalizer.var.sqrt()
        statistics[f"obs_mean_abs_max{suffix}"] = normalizer.mean.abs().max()
        statistics[f"obs_std_min{suffix}"] = std.min()
        statistics[f"obs_std_max{suffix}"] = std.max()
    return statistics
