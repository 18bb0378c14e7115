"""The critics' support fitted to the rewards seen (v_min="auto", v_max="auto"), and what a support too small does."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.common.distributional import (
    categorical_projection,
    fit_support_,
    fitted_support_bounds,
    make_support,
    tilted_logits,
    twin_categorical_loss,
)
from tests.helpers import assert_learns, pendulum_eval_env

TINY = dict(batch_size=64, learning_starts=80, amp=False, policy_kwargs=dict(net_arch=[32, 32]))
# Pendulum's rewards lie in [-16.3, 0]: returns down to about -1630 at gamma 0.99
PENDULUM_REWARD_MIN = -(math.pi**2 + 0.1 * 8**2 + 0.001 * 2**2)


class ScaledRewards(gym.RewardWrapper):
    def __init__(self, env: gym.Env, scale: float):
        super().__init__(env)
        self.scale = scale

    def reward(self, reward: float) -> float:
        return reward * self.scale


def scaled_pendulum(scale: float, n_envs: int = 4, seed: int = 0):
    return make_vec_env("Pendulum-v1", n_envs=n_envs, seed=seed, wrapper_class=ScaledRewards, wrapper_kwargs=dict(scale=scale))


class Records(KVWriter):
    """Keeps every value the logger dumps."""

    def __init__(self):
        self.values: dict[str, list] = {}

    def write(self, key_values, key_excluded, step=0):
        for key, value in key_values.items():
            self.values.setdefault(key, []).append(value)


# ------------------------------------------------------------------ the pieces, against hand-worked cases


def test_the_fitted_bounds_hold_every_discounted_return_of_the_rewards_seen():
    assert fitted_support_bounds(th.tensor([-2.0, 3.0]), 0.9).tolist() == pytest.approx([-20.0, 30.0])
    # Rewards of one sign: the other bound is 0, the value after a termination
    assert fitted_support_bounds(th.tensor([0.0, 1.0]), 0.99).tolist() == pytest.approx([0.0, 100.0])
    # The critics' units: with normalize_reward, the scaled rewards'
    assert fitted_support_bounds(th.tensor([-2.0, 3.0]), 0.9, th.tensor(0.5)).tolist() == pytest.approx([-10.0, 15.0])
    # No reward seen yet (or only zeros): a unit support until one is
    assert fitted_support_bounds(th.zeros(2), 0.99).tolist() == [-1.0, 1.0]


@settings(max_examples=50, deadline=None)
@given(
    low=st.floats(-100, 0),
    high=st.floats(0, 100),
    gamma=st.floats(0.5, 0.999),
    reward_fractions=st.lists(st.floats(0, 1), min_size=1, max_size=8),
)
def test_targets_of_rewards_in_the_range_stay_in_the_fitted_support(low, high, gamma, reward_fractions):
    # r + gamma * z for any reward r seen and any atom z lies within the support again: nothing is clipped
    bounds = fitted_support_bounds(th.tensor([low, high], dtype=th.float64), gamma)
    support = th.linspace(bounds[0].item(), bounds[1].item(), 11, dtype=th.float64)
    rewards = th.tensor([low + f * (high - low) for f in reward_fractions], dtype=th.float64)
    targets = rewards.unsqueeze(-1) + gamma * support
    assert (targets >= support[0] - 1e-9).all() and (targets <= support[-1] + 1e-9).all()


def test_fitting_moves_the_critics_atoms_and_the_targets_only_while_untrained():
    support, target = make_support(-1.0, 1.0, 5), make_support(-1.0, 1.0, 5)
    fit_support_(support, target, th.tensor([-4.0, 4.0]), untrained=True)
    assert support.tolist() == [-4.0, -2.0, 0.0, 2.0, 4.0] and th.equal(target, support)
    fit_support_(support, target, th.tensor([0.0, 8.0]), untrained=False)
    assert support.tolist() == [0.0, 2.0, 4.0, 6.0, 8.0] and target.tolist() == [-4.0, -2.0, 0.0, 2.0, 4.0]


@settings(max_examples=60, deadline=None)
@given(low=st.floats(-1000, 0), width=st.floats(0.1, 2000), num_atoms=st.integers(2, 101), fraction=st.floats(0.06, 0.94))
def test_the_tilted_start_is_the_most_uniform_distribution_with_the_expectation_asked(low, width, num_atoms, fraction):
    support = th.linspace(low, low + width, num_atoms, dtype=th.float64)
    mean = low + fraction * width
    logits = tilted_logits(support, mean)
    probs = logits.exp()
    assert probs.sum().item() == pytest.approx(1.0, abs=1e-9)
    # The expectation asked, where a tilt of at most 20 reaches it
    assert (probs * support).sum().item() == pytest.approx(mean, abs=1e-6 * width)
    # The maximum-entropy distribution with a given mean is the exponential family: log-probabilities affine in
    # the atoms (equal steps from one atom to the next), which determines it uniquely
    steps = logits.diff()
    assert (steps - steps.mean()).abs().max().item() < 1e-9


def test_the_tilted_start_is_uniform_at_the_midpoint_and_bounded_at_the_ends():
    support = th.linspace(-600.0, 400.0, 101)
    assert th.allclose(tilted_logits(support, -100.0).exp(), th.full((101,), 1 / 101), atol=1e-7)
    for end, sign in ((400.0, 1.0), (-600.0, -1.0)):
        logits = tilted_logits(support, end)
        # The top atom at most exp(20) times as likely as the bottom one: the nearest expectation that allows
        assert sign * (logits[-1] - logits[0]).item() == pytest.approx(20.0, abs=1e-4)


def brute_force_projection(probs, rewards, discounts, support, source_support):
    """The categorical projection one atom at a time, with plain Python numbers."""
    atoms = support.tolist()
    delta = (atoms[-1] - atoms[0]) / (len(atoms) - 1)
    projected = [[0.0] * len(atoms) for _ in range(len(rewards))]
    for i, (reward, discount) in enumerate(zip(rewards.tolist(), discounts.tolist())):
        for j, z in enumerate(source_support.tolist()):
            value = min(max(reward + discount * z, atoms[0]), atoms[-1])
            position = (value - atoms[0]) / delta
            lower = min(math.floor(position), len(atoms) - 2)
            projected[i][lower] += probs[i, j].item() * (lower + 1 - position)
            projected[i][lower + 1] += probs[i, j].item() * (position - lower)
    return th.tensor(projected, dtype=th.float64)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), num_atoms=st.integers(2, 21), shift=st.floats(-0.5, 0.5), width=st.floats(0.1, 1.0))
def test_projection_from_other_atoms_against_a_brute_force_loop(seed, num_atoms, shift, width):
    # The target critics' atoms of a fitted support differ from the critics' while it moves
    generator = th.Generator().manual_seed(seed)
    batch = 6
    support = th.linspace(-20.0, 20.0, num_atoms, dtype=th.float64)
    source_support = support * width / 2 + shift
    probs = th.rand(batch, num_atoms, generator=generator, dtype=th.float64).softmax(-1)
    rewards = (th.rand(batch, generator=generator, dtype=th.float64) - 0.5) * 4
    discounts = th.rand(batch, generator=generator, dtype=th.float64)
    projected = categorical_projection(probs, rewards, discounts, support, source_support)
    assert th.allclose(projected, brute_force_projection(probs, rewards, discounts, support, source_support), atol=1e-9)
    # Mass is conserved; the expectation is preserved (no shifted atom leaves [-20, 20] here)
    assert th.allclose(projected.sum(-1), th.ones(batch, dtype=th.float64))
    expected = rewards + discounts * (probs * source_support).sum(-1)
    assert th.allclose((projected * support).sum(-1), expected, atol=1e-9)


def test_the_loss_with_the_targets_own_atoms_is_the_loss_with_their_projection():
    generator = th.Generator().manual_seed(0)
    support, next_support = th.linspace(-5.0, 5.0, 11), th.linspace(-4.0, 4.0, 11)
    log_probs = th.randn(2, 8, 11, generator=generator).log_softmax(-1)
    next_probs = th.randn(2, 8, 11, generator=generator).softmax(-1)
    # (Returns within +-1: every target atom r + 0.9 z stays within the critics' support)
    returns, discounts, weights = th.rand(8, generator=generator) * 2 - 1, th.full((8,), 0.9), th.ones(8)
    loss, statistics = twin_categorical_loss(log_probs, next_probs, returns, discounts, support, next_support, weights)
    target = categorical_projection(next_probs, returns, discounts, support, next_support)
    expectations = (target * support).sum(-1)  # [2, batch]: clipped double Q takes the smaller twin per sample
    pessimistic = target.gather(0, expectations.argmin(0).view(1, -1, 1).expand(1, 8, 11))
    assert th.allclose(loss, -(pessimistic * log_probs).sum(-1).sum(0).mean())
    assert statistics["target_mass_below_support"] == 0 and statistics["target_mass_above_support"] == 0


# ------------------------------------------------------------------ the default: a support fitted during training


@pytest.mark.parametrize("algorithm", [FastTD3, FastSAC])
def test_the_default_support_fits_the_rewards_seen_and_clips_nothing(algorithm):
    records = Records()
    model = algorithm("MlpPolicy", scaled_pendulum(1.0), seed=0, **TINY)
    model.set_logger(Logger(folder=None, output_formats=[records]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning about clipped targets
        model.learn(1000, log_interval=1)  # (episodes of 200 steps end at step 200: a log dump)
    assert (model.v_min, model.v_max) == ("auto", "auto")
    # (1000 transitions fill none of the buffer's slots twice: the buffer holds every reward seen)
    lowest_reward = model.replay_buffer.rewards.min().item()
    assert model.reward_range.tolist() == [pytest.approx(lowest_reward), 0.0] and lowest_reward > PENDULUM_REWARD_MIN
    assert model.critic.support[0].item() == pytest.approx(lowest_reward / (1 - model.gamma), rel=1e-5)
    assert model.critic.support[-1].item() == 0.0
    # (Nothing but rounding: r_min + gamma * r_min / (1 - gamma) can fall a hair below r_min / (1 - gamma))
    assert max(records.values["train/target_mass_clipped"]) < 1e-3
    assert records.values["train/support_min"][-1] == pytest.approx(model.critic.support[0].item())
    # The target critics' atoms follow the critics' (Polyak averaging) and stay within the same range
    assert model.critic_target.support[0].item() == pytest.approx(model.critic.support[0].item(), rel=0.05)


@pytest.mark.parametrize("algorithm", [FastTD3, FastSAC])
def test_the_critics_of_a_fitted_support_start_halfway_to_its_top_where_fixed_supports_start_at_their_midpoint(algorithm):
    # Rewards in [-3, 1] (as Ant's random actions reach lower than higher): the support's midpoint, -100, is below 0,
    # where critics would value ending an episode above living on
    low, high = -3.0, 1.0
    model = algorithm("MlpPolicy", scaled_pendulum(1.0), seed=0, **TINY)
    v_min, v_max = low / (1 - model.gamma), high / (1 - model.gamma)
    fixed = algorithm("MlpPolicy", scaled_pendulum(1.0), seed=0, v_min=v_min, v_max=v_max, **TINY)
    model.reward_range = th.tensor([low, high])
    model.policy.fit_support_(model._fitted_bounds(), untrained=True)
    assert model.critic.support[[0, -1]].tolist() == [pytest.approx(v_min), pytest.approx(v_max)]
    obs, actions = 3.0 * th.randn(512, 3, generator=th.Generator().manual_seed(0)), th.rand(512, 1) * 2 - 1
    for critic in (model.critic, model.critic_target):
        values = critic.q_values(obs, actions)  # [twins, batch]
        # Every input and both twins: near v_max / 2 = 50 (the initial weights add a little per input)
        assert (values - v_max / 2).abs().max().item() < 0.03 * (v_max - v_min)
    # The same bounds set by hand keep PyTorch's initialisation, near the midpoint (bit for bit as before)
    assert (fixed.critic.q_values(obs, actions) - (v_min + v_max) / 2).abs().max().item() < 0.05 * (v_max - v_min)
    # Critics that have trained keep what they learnt when the support is refitted
    biases = [q_network[-1].bias.clone() for q_network in model.critic.q_networks]
    model.policy.fit_support_(model._fitted_bounds() * 2, untrained=False)
    assert all(th.equal(q_network[-1].bias, bias) for q_network, bias in zip(model.critic.q_networks, biases))


def test_the_fitted_support_scales_with_the_rewards_so_training_does_not_depend_on_their_unit():
    def trained(scale: float, **kwargs) -> FastTD3:
        return FastTD3("MlpPolicy", scaled_pendulum(scale), seed=0, **{**TINY, **kwargs}).learn(800)

    observations = th.randn(100, 3, generator=th.Generator().manual_seed(0)).numpy()
    unscaled_model = trained(1.0)
    unscaled = unscaled_model.predict(observations, deterministic=True)[0]
    for scale in (100.0, 0.01):
        model = trained(scale)
        # (Rounding moves the states visited a little, and the lowest reward seen with them: 0.2% after 800 steps)
        assert model.critic.support[0].item() == pytest.approx(scale * unscaled_model.critic.support[0].item(), rel=1e-2)
        # The same run up to rounding: the actions agree
        assert np.abs(model.predict(observations, deterministic=True)[0] - unscaled).max() < 0.05
    # ... where a fixed support meets rewards 100 times larger with its targets clipped: another policy
    fixed = trained(100.0, v_min=-250.0, v_max=250.0)
    assert np.abs(fixed.predict(observations, deterministic=True)[0] - unscaled).max() > 0.2


def test_a_data_parallel_rank_and_a_single_process_fit_the_same_way_from_the_same_rewards():
    # (The ranks' reward ranges are merged over all ranks in tests/distributed_check.py; here: a model fits its
    # support from its reward range alone, so equal ranges give equal supports)
    a = FastTD3("MlpPolicy", scaled_pendulum(1.0), seed=0, **TINY)
    b = FastTD3("MlpPolicy", scaled_pendulum(1.0), seed=1, **TINY)
    for model in (a, b):
        model.reward_range = th.tensor([-3.0, 2.0])
        fit_support_(model.critic.support, model.critic_target.support, model._fitted_bounds(), untrained=True)
    assert th.equal(a.critic.support, b.critic.support) and a.critic.support[0].item() == pytest.approx(-300.0)


# ------------------------------------------------------------------ a fixed support too small: a warning, not a stop


def test_a_fixed_support_too_small_warns_once_with_the_figures_and_logs_the_clipped_share():
    records = Records()
    model = FastTD3("MlpPolicy", scaled_pendulum(1.0, n_envs=2), seed=0, **{**TINY, "v_min": -10.0, "v_max": 10.0})
    model.set_logger(Logger(folder=None, output_formats=[records]))
    with pytest.warns(UserWarning) as caught:
        model.learn(1000, log_interval=1)  # (two log dumps: the episodes end at steps 200 and 400)
    messages = [str(w.message) for w in caught if "critic targets' mass fell outside the support" in str(w.message)]
    assert len(messages) == 1, messages  # once per model, though many logging windows clipped
    assert "[v_min=-10.0, v_max=10.0]" in messages[0] and "below" in messages[0] and "v_min='auto'" in messages[0]
    clipped = records.values["train/target_mass_clipped"]
    assert sum(share > 0.1 for share in clipped) >= 2 and model._n_updates > 0  # trained on, not stopped


@pytest.mark.parametrize("v_min, v_max", [(-20.0, 20.0), (-5.0, 5.0)])
def test_a_resumed_model_refuses_bounds_that_cannot_hold_the_rewards_it_has_seen(tmp_path, v_min, v_max):
    model = FastTD3("MlpPolicy", scaled_pendulum(1.0), seed=0, **TINY).learn(400)
    model.save(tmp_path / "model.zip")
    if v_min <= model.reward_range[0].item():
        loaded = FastTD3.load(tmp_path / "model.zip", env=scaled_pendulum(1.0), v_min=v_min, v_max=v_max)
        assert loaded.critic.support.tolist() == pytest.approx(np.linspace(v_min, v_max, 101).tolist(), abs=1e-5)
        assert th.equal(loaded.critic_target.support, loaded.critic.support)
        return
    with pytest.raises(ValueError, match=r"cannot hold the rewards this FastTD3 model has already seen, from -1"):
        FastTD3.load(tmp_path / "model.zip", env=scaled_pendulum(1.0), v_min=v_min, v_max=v_max)
    with pytest.raises(ValueError, match="v_min and v_max must both be 'auto'"):
        FastTD3.load(tmp_path / "model.zip", env=scaled_pendulum(1.0), v_max=3.0)


def test_a_fitted_support_is_saved_and_loaded_exactly(tmp_path):
    model = FastSAC("MlpPolicy", scaled_pendulum(1.0), seed=0, **TINY).learn(400)
    model.save(tmp_path / "model.zip")
    loaded = FastSAC.load(tmp_path / "model.zip")
    assert (loaded.v_min, loaded.v_max) == ("auto", "auto")
    for name in ("critic", "critic_target"):
        assert th.equal(getattr(loaded, name).support, getattr(model, name).support)
    assert th.equal(loaded.reward_range, model.reward_range)


# ------------------------------------------------------------------ learning: the reward's unit does not matter


@pytest.mark.slow
@pytest.mark.parametrize("scale", [100.0, 0.01])
def test_pendulum_with_scaled_rewards_learns_with_the_defaults_to_the_unscaled_return(scale):
    # The shipped Pendulum settings without their support: trained on rewards * scale, evaluated on Pendulum-v1
    model = FastTD3(
        "MlpPolicy",
        scaled_pendulum(scale, n_envs=16, seed=0),
        seed=0,
        batch_size=512,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], qf=[256, 256])),
    )
    assert_learns(model, pendulum_eval_env, seed=0, threshold=-250.0)
