"""Running statistics kept as ``nn.Module`` buffers, so they live on the training device and
are saved with the model's state dicts."""

import torch as th
from torch import nn


class RunningNormalizer(nn.Module):
    """
    Running mean and variance per feature, merged batch by batch with Chan et al.'s parallel
    update, used to standardise inputs: ``(x - mean) / max(std, min_std)``.

    :param shape: Shape of one sample (without the batch dimension)
    :param min_std: Lower bound on the standard deviation used to normalise, so that a feature
        that has been (nearly) constant so far is not blown up when it starts to vary
    """

    mean: th.Tensor
    var: th.Tensor
    count: th.Tensor

    def __init__(self, shape: tuple[int, ...], min_std: float = 1e-2):
        super().__init__()
        self.min_std = min_std
        self.register_buffer("mean", th.zeros(shape))
        self.register_buffer("var", th.ones(shape))
        # float64: a float32 count stops growing after 2**24 samples
        self.register_buffer("count", th.zeros((), dtype=th.float64))

    @th.no_grad()
    def update(self, batch: th.Tensor) -> None:
        """
        Merge the statistics of a batch of samples.

        :param batch: Samples, shape ``(batch_size, *shape)``
        """
        batch = batch.float()
        batch_count = batch.shape[0]
        batch_mean = batch.mean(dim=0)
        batch_var = batch.var(dim=0, unbiased=False)
        total = self.count + batch_count
        # Fraction of the merged sample that the new batch represents (1 for the first batch)
        weight = (batch_count / total).float()
        delta = batch_mean - self.mean
        self.mean.add_(weight * delta)
        self.var.lerp_(batch_var, weight).add_(weight * (1.0 - weight) * delta.square())
        self.count.copy_(total)

    @property
    def std(self) -> th.Tensor:
        return self.var.sqrt().clamp(min=self.min_std)

    def forward(self, x: th.Tensor, dtype: th.dtype = th.float32) -> th.Tensor:
        """
        :param x: Samples, shape ``(batch_size, *shape)``
        :param dtype: Dtype of the result; computed in float32 and rounded once (bf16 for the
            networks under bf16 autocast: one pass over the batch instead of a cast per network)
        :return: The standardised samples
        """
        return ((x.float() - self.mean) / self.std).to(dtype)


class RewardScaler(nn.Module):
    """
    Scales rewards by the running standard deviation of the discounted return
    ``G_t = gamma * G_{t-1} * (1 - done_{t-1}) + r_t``, with the scale bounded so that the
    largest return seen so far maps to at most ``max_abs_return`` (the edge of the critic's
    support).

    :param max_abs_return: Bound on ``|G|`` after scaling, ``min(|v_min|, |v_max|)``
    :param epsilon: Added to the standard deviation to avoid dividing by zero
    """

    max_abs_seen: th.Tensor

    def __init__(self, max_abs_return: float, epsilon: float = 1e-8):
        super().__init__()
        self.max_abs_return = max_abs_return
        self.epsilon = epsilon
        self.return_stats = RunningNormalizer((), min_std=0.0)
        self.register_buffer("max_abs_seen", th.zeros(()))

    @th.no_grad()
    def update(self, returns: th.Tensor) -> None:
        """
        :param returns: Current discounted returns of every env, shape ``(n_envs,)``
        """
        self.return_stats.update(returns)
        self.max_abs_seen.copy_(th.maximum(self.max_abs_seen, returns.abs().max()))

    def scale(self) -> th.Tensor:
        """:return: The factor rewards are multiplied by (a 0-d tensor)."""
        denominator = th.maximum(self.return_stats.var.sqrt() + self.epsilon, self.max_abs_seen / self.max_abs_return)
        return 1.0 / denominator

    def forward(self, rewards: th.Tensor) -> th.Tensor:
        return rewards * self.scale()
