"""The C51 projection and clipped double Q selection against plain-Python references."""

import math

import numpy as np
import pytest
import torch as th
from hypothesis import given, settings
from hypothesis import strategies as st

from sb3_fasttd3.common.distributional import (
    categorical_projection,
    expectation,
    gaussian_logits,
    make_support,
    pessimistic_distribution,
)


def brute_force_projection(probs, rewards, discounts, v_min, v_max, num_atoms):
    """Bellemare et al.'s projection written as loops over samples and atoms (float64)."""
    delta_z = (v_max - v_min) / (num_atoms - 1)
    support = [v_min + j * delta_z for j in range(num_atoms)]
    projected = np.zeros((len(rewards), num_atoms))
    for i in range(len(rewards)):
        for j in range(num_atoms):
            target_z = min(max(rewards[i] + discounts[i] * support[j], v_min), v_max)
            position = min((target_z - v_min) / delta_z, num_atoms - 1)  # rounding at v_max
            lower, upper = math.floor(position), math.ceil(position)
            if lower == upper:
                projected[i, lower] += probs[i, j]
            else:
                projected[i, lower] += probs[i, j] * (upper - position)
                projected[i, upper] += probs[i, j] * (position - lower)
    return projected


def _random_case(seed, batch, num_atoms, v_min, v_max, on_atoms):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(batch, num_atoms)) * 3
    probs = np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)
    delta_z = (v_max - v_min) / (num_atoms - 1)
    span = v_max - v_min
    if on_atoms:
        # Integer multiples of delta_z with discount 1 or 0: every shifted atom lands exactly on an atom
        rewards = rng.integers(-(num_atoms + 3), num_atoms + 3, size=batch) * delta_z
        discounts = rng.integers(0, 2, size=batch).astype(float)
    else:
        # Rewards up to a full span beyond either end, discounts in [0, 1]
        rewards = rng.uniform(-span, span, size=batch)
        discounts = rng.uniform(0, 1, size=batch) * (rng.uniform(size=batch) > 0.1)
    return probs, rewards, discounts


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    batch=st.integers(1, 16),
    num_atoms=st.integers(2, 64),
    v_min=st.floats(-300, 10, allow_nan=False),
    span=st.floats(0.5, 600, allow_nan=False),
    on_atoms=st.booleans(),
)
def test_projection_matches_brute_force(seed, batch, num_atoms, v_min, span, on_atoms):
    v_max = v_min + span
    probs, rewards, discounts = _random_case(seed, batch, num_atoms, v_min, v_max, on_atoms)
    expected = brute_force_projection(probs, rewards, discounts, v_min, v_max, num_atoms)
    support = make_support(v_min, v_max, num_atoms, dtype=th.float64)
    projected = categorical_projection(th.as_tensor(probs), th.as_tensor(rewards), th.as_tensor(discounts), support).numpy()
    np.testing.assert_allclose(projected, expected, atol=1e-9)
    # Mass is conserved and stays non-negative for every input, clamped ones included
    np.testing.assert_allclose(projected.sum(axis=1), 1.0, atol=1e-12)
    assert (projected >= -1e-15).all()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), num_atoms=st.integers(2, 101), on_atoms=st.booleans())
def test_projection_preserves_expectation_inside_support(seed, num_atoms, on_atoms):
    v_min, v_max = -10.0, 10.0
    rng = np.random.default_rng(seed)
    batch = 8
    probs = rng.dirichlet(np.ones(num_atoms), size=batch)
    discounts = rng.uniform(0, 1, size=batch)
    # Rewards small enough that r + d * z stays inside [v_min, v_max] for every atom
    rewards = rng.uniform(-1, 1, size=batch) * (1 - discounts) * v_max
    if on_atoms:
        discounts = np.ones(batch)
        rewards = np.zeros(batch)
    support = make_support(v_min, v_max, num_atoms, dtype=th.float64)
    projected = categorical_projection(th.as_tensor(probs), th.as_tensor(rewards), th.as_tensor(discounts), support)
    shifted_mean = rewards + discounts * (probs * support.numpy()).sum(axis=1)
    np.testing.assert_allclose(expectation(projected, support).numpy(), shifted_mean, atol=1e-9)


def test_projection_exact_atoms_keep_all_mass_on_the_atom():
    # The case naive code gets wrong: b integer, floor(b) == ceil(b)
    support = make_support(-2.0, 2.0, 5)  # atoms -2, -1, 0, 1, 2
    probs = th.eye(5)
    projected = categorical_projection(probs, th.zeros(5), th.ones(5), support)
    assert th.equal(projected, th.eye(5))
    # Everything shifted past v_max piles up on the last atom
    projected = categorical_projection(probs, th.full((5,), 100.0), th.ones(5), support)
    assert th.equal(projected, th.zeros(5, 5).index_fill_(1, th.tensor([4]), 1.0))


def test_projection_broadcasts_over_twins():
    support = make_support(-5.0, 5.0, 11)
    probs = th.rand(2, 7, 11).softmax(-1)
    rewards, discounts = th.randn(7), th.rand(7)
    both = categorical_projection(probs, rewards, discounts, support)
    for twin in range(2):
        assert th.allclose(both[twin], categorical_projection(probs[twin], rewards, discounts, support))


def test_pessimistic_distribution_matches_loop():
    support = make_support(-5.0, 5.0, 21)
    dists = th.rand(2, 50, 21).softmax(-1)
    chosen = pessimistic_distribution(dists, support)
    assert chosen.shape == (1, 50, 21)
    for i in range(50):
        means = [float((dists[k, i] * support).sum()) for k in range(2)]
        assert th.equal(chosen[0, i], dists[int(np.argmin(means)), i])


@pytest.mark.parametrize("num_atoms, v_min, v_max", [(1, -1.0, 1.0), (11, 1.0, 1.0), (11, 2.0, -2.0)])
def test_bad_support_is_refused(num_atoms, v_min, v_max):
    with pytest.raises(ValueError):
        make_support(v_min, v_max, num_atoms)


@settings(max_examples=50, deadline=None)
@given(v_min=st.floats(-1000.0, 0.0), width=st.floats(1.0, 2000.0), position=st.floats(0.1, 0.9))
def test_gaussian_logits_are_a_distribution_centred_where_asked(v_min, width, position):
    support = make_support(v_min, v_min + width, 101)
    centre = v_min + position * width
    probs = gaussian_logits(support, centre, 0.05 * width).exp()
    assert probs.sum().item() == pytest.approx(1.0, abs=1e-5)
    # 0.1-0.9 of the way: at least 2 stds from either end, so the truncation moves the mean by < 1% of the width
    assert expectation(probs, support).item() == pytest.approx(centre, abs=0.01 * width)
    # A centre outside the support is clipped to its end
    assert gaussian_logits(support, v_min - 10 * width, 0.05 * width).argmax().item() == 0
