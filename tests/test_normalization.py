"""Running observation statistics against numpy over the concatenated batches."""

import numpy as np
import torch as th
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_fasttd3.common.normalization import Moments, RewardScaler, RunningNormalizer


@settings(max_examples=30, deadline=None)
@given(batch_sizes=st.lists(st.integers(1, 40), min_size=1, max_size=6), seed=st.integers(0, 2**16))
def test_merged_statistics_match_numpy(batch_sizes, seed):
    rng = np.random.default_rng(seed)
    batches = [rng.normal(3.0, 2.0, size=(n, 4)) * rng.uniform(0.1, 10.0, size=4) for n in batch_sizes]
    normalizer = RunningNormalizer((4,))
    for batch in batches:
        normalizer.update(th.as_tensor(batch, dtype=th.float32))
    everything = np.concatenate(batches)
    assert normalizer.count.item() == len(everything)
    np.testing.assert_allclose(normalizer.mean.numpy(), everything.mean(axis=0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(normalizer.var.numpy(), everything.var(axis=0), rtol=1e-4, atol=1e-5)


@settings(max_examples=30, deadline=None)
@given(rank_sizes=st.lists(st.integers(1, 30), min_size=1, max_size=5), seed=st.integers(0, 2**16))
def test_moments_pooled_over_ranks_are_those_of_all_samples(rank_sizes, seed):
    # What a distributed update merges: each rank's batch moments, pooled (as DataParallel.merge_moments does)
    rng = np.random.default_rng(seed)
    batches = [rng.normal(-2.0, 3.0, size=(n, 3)) * rng.uniform(0.1, 10.0, size=3) for n in rank_sizes]
    per_rank = [Moments.of(th.as_tensor(batch, dtype=th.float32)) for batch in batches]
    pooled = Moments.pooled(
        th.stack([m.count for m in per_rank]),
        th.stack([m.mean.double() for m in per_rank]),
        th.stack([m.var.double() for m in per_rank]),
    )
    everything = np.concatenate(batches)
    assert pooled.count.item() == len(everything) and pooled.mean.dtype == th.float32
    np.testing.assert_allclose(pooled.mean.numpy(), everything.mean(axis=0), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pooled.var.numpy(), everything.var(axis=0), rtol=1e-4, atol=1e-5)
    # Merged into a normaliser, they give what one process seeing every rank's envs would have
    distributed, single = RunningNormalizer((3,)), RunningNormalizer((3,))
    distributed.update(th.ones(5, 3))
    single.update(th.ones(5, 3))
    distributed.merge(pooled)
    single.update(th.as_tensor(everything, dtype=th.float32))
    th.testing.assert_close(distributed.mean, single.mean, rtol=1e-5, atol=1e-5)
    th.testing.assert_close(distributed.var, single.var, rtol=1e-4, atol=1e-5)
    assert distributed.count.item() == single.count.item()


def test_reward_scaler_update_is_its_merge_of_the_batch_moments():
    returns = th.tensor([3.0, -7.0, 1.5, 0.0])
    updated, merged = RewardScaler(10.0), RewardScaler(10.0)
    updated.update(returns)
    merged.merge(Moments.of(returns), th.tensor(7.0))
    assert th.equal(updated.scale(), merged.scale()) and merged.max_abs_seen.item() == 7.0
    assert merged.return_stats.var.item() == returns.var(unbiased=False).item()


def test_normalised_inputs_are_rounded_once_to_the_network_dtype():
    normalizer = RunningNormalizer((3,), min_std=0.5)
    normalizer.update(th.tensor([[0.0, 10.0, 1.0], [2.0, 30.0, 1.0]]))  # third feature constant: std clamped
    x = th.randn(64, 3) * 10
    expected = (x - th.tensor([1.0, 20.0, 1.0])) / th.tensor([1.0, 10.0, 0.5])
    th.testing.assert_close(normalizer(x), expected)
    bf16 = normalizer(x, th.bfloat16)
    assert bf16.dtype == th.bfloat16 and th.equal(bf16, normalizer(x).to(th.bfloat16))
