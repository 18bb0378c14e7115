"""Running observation statistics against numpy over the concatenated batches."""

import numpy as np
import torch as th
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_fasttd3.common.normalization import RunningNormalizer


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


def test_normalised_inputs_are_rounded_once_to_the_network_dtype():
    normalizer = RunningNormalizer((3,), min_std=0.5)
    normalizer.update(th.tensor([[0.0, 10.0, 1.0], [2.0, 30.0, 1.0]]))  # third feature constant: std clamped
    x = th.randn(64, 3) * 10
    expected = (x - th.tensor([1.0, 20.0, 1.0])) / th.tensor([1.0, 10.0, 0.5])
    th.testing.assert_close(normalizer(x), expected)
    bf16 = normalizer(x, th.bfloat16)
    assert bf16.dtype == th.bfloat16 and th.equal(bf16, normalizer(x).to(th.bfloat16))
