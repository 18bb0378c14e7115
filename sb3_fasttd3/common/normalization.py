"""Running statistics kept as ``nn.Module`` buffers, so they live on the training device and
are saved with the model's state dicts."""

from typing import NamedTuple

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.type_aliases import PyTorchObs
from torch import nn

from sb3_fasttd3.common.type_aliases import BOX_KEY


class Moments(NamedTuple):
    """Count, mean and (biased) variance per feature of a set of samples."""

    count: th.Tensor  # 0-d, float64 (a float32 count stops growing after 2**24 samples)
    mean: th.Tensor  # (*shape,), float32
    var: th.Tensor  # (*shape,), float32

    @classmethod
    def of(cls, batch: th.Tensor) -> "Moments":
        """:param batch: Samples, shape ``(batch_size, *shape)``"""
        batch = batch.float()
        # (th.full, not th.tensor: no host-to-device copy, which would wait for the GPU at every step)
        count = th.full((), batch.shape[0], dtype=th.float64, device=batch.device)
        return cls(count, batch.mean(dim=0), batch.var(dim=0, unbiased=False))

    @classmethod
    def pooled(cls, counts: th.Tensor, means: th.Tensor, variances: th.Tensor) -> "Moments":
        """
        :param counts: The counts of several sets of samples, ``(n_sets,)``, float64
        :param means: Their means, ``(n_sets, *shape)``, float64
        :param variances: Their variances, ``(n_sets, *shape)``, float64
        :return: The moments of all the sets together (the within-set and between-set variances)
        """
        weights = (counts / counts.sum()).reshape(-1, *[1] * (means.dim() - 1))
        mean = (weights * means).sum(0)
        variance = (weights * (variances + (means - mean).square())).sum(0)
        return cls(counts.sum(), mean.float(), variance.float())

    def merged(self, other: "Moments") -> "Moments":
        """:return: The moments of both sets of samples together (Chan et al.'s parallel update)."""
        total = self.count + other.count
        # Fraction of the merged sample that the other set represents (1 when this one is empty)
        weight = (other.count / total).float()
        delta = other.mean - self.mean
        mean = self.mean + weight * delta
        var = th.lerp(self.var, other.var, weight) + weight * (1.0 - weight) * delta.square()
        return Moments(total, mean, var)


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
        self.merge(Moments.of(batch))

    @th.no_grad()
    def merge(self, moments: "Moments") -> None:
        """Merge the moments of a batch (possibly the combined moments of several ranks' batches)."""
        merged = Moments(self.count, self.mean, self.var).merged(moments)
        self.mean.copy_(merged.mean)
        self.var.copy_(merged.var)
        self.count.copy_(merged.count)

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
        self.merge(Moments.of(returns), returns.abs().max())

    @th.no_grad()
    def merge(self, moments: Moments, max_abs_return: th.Tensor) -> None:
        """
        :param moments: The moments of the current discounted returns (possibly of several ranks' envs)
        :param max_abs_return: Their largest magnitude (a 0-d tensor)
        """
        self.return_stats.merge(moments)
        self.max_abs_seen.copy_(th.maximum(self.max_abs_seen, max_abs_return))

    def scale(self) -> th.Tensor:
        """:return: The factor rewards are multiplied by (a 0-d tensor)."""
        denominator = th.maximum(self.return_stats.var.sqrt() + self.epsilon, self.max_abs_seen / self.max_abs_return)
        return 1.0 / denominator

    def forward(self, rewards: th.Tensor) -> th.Tensor:
        return rewards * self.scale()


class ObservationNormalizer(nn.Module):
    """
    SB3's preprocessing of observations (float Box values, one-hot Discrete and MultiDiscrete,
    float MultiBinary) followed by a :class:`RunningNormalizer` for each Box part: the networks'
    inputs, before their features extractors. One-hot and binary parts are already in [0, 1] and
    are not standardised (a rare category would be blown up).

    :param observation_space: The observation space: a Box, Discrete, MultiDiscrete or MultiBinary
        space, or a Dict of them
    :param normalize: Standardise the Box parts with running statistics (else preprocessing only)
    """

    def __init__(self, observation_space: spaces.Space, normalize: bool = True):
        super().__init__()
        self.observation_space = observation_space
        parts = observation_space.spaces if isinstance(observation_space, spaces.Dict) else {BOX_KEY: observation_space}
        self.normalizers = nn.ModuleDict(
            {
                key: RunningNormalizer(space.shape)
                for key, space in parts.items()
                if normalize and isinstance(space, spaces.Box)
            }
        )

    def _normalize(self, key: str, value: th.Tensor, dtype: th.dtype) -> th.Tensor:
        return self.normalizers[key](value, dtype) if key in self.normalizers else value.to(dtype)

    def forward(self, obs: PyTorchObs, dtype: th.dtype = th.float32) -> PyTorchObs:
        """
        :param obs: Raw observations (a Dict observation may lack keys, e.g. critic-only ones at deployment)
        :param dtype: Dtype of the result (bf16 for the networks under bf16 autocast: rounded once, here)
        :return: The preprocessed, normalised observations
        """
        obs = preprocess_obs(obs, self.observation_space, normalize_images=False)
        if isinstance(obs, dict):
            return {key: self._normalize(key, value, dtype) for key, value in obs.items()}
        return self._normalize(BOX_KEY, obs, dtype)

    @th.no_grad()
    def update(self, obs: PyTorchObs) -> None:
        """Merge a batch of raw observations into the running statistics."""
        self.merge(self.moments(obs))

    @th.no_grad()
    def moments(self, obs: PyTorchObs) -> dict[str, Moments]:
        """:return: The moments of a batch of raw observations, per standardised part (none without normalisation)."""
        if not self.normalizers:
            return {}
        obs = preprocess_obs(obs, self.observation_space, normalize_images=False)
        parts = obs if isinstance(obs, dict) else {BOX_KEY: obs}
        return {key: Moments.of(parts[key]) for key in self.normalizers}

    @th.no_grad()
    def merge(self, moments: dict[str, Moments]) -> None:
        """Merge the moments of a batch (possibly of several ranks' batches), as given by :meth:`moments`."""
        for key, part_moments in moments.items():
            self.normalizers[key].merge(part_moments)
