"""
The training diagnostics logged under ``train/``: each statistic against values worked out by hand or
by a plain-Python reference, and their presence in a short run's logs.
"""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.common.diagnostics import EpisodeValueTracker, clip_gradients, normalizer_statistics, tanh_saturation
from sb3_fasttd3.common.normalization import ObservationNormalizer
from sb3_fasttd3.common.utils import DeviceMeans
from tests.envs import ConstantRewardEnv
from tests.helpers import RecordingLogger


def test_tanh_saturation_counts_pre_tanh_values_beyond_the_threshold():
    pre_tanh = th.tensor([[0.0, 2.9, 3.1, -3.5], [-2.0, 10.0, -0.1, 1.0]])
    # Beyond 3 in magnitude: 3.1, -3.5, 10.0, so 3 of 8
    assert tanh_saturation(pre_tanh.tanh()).item() == pytest.approx(3 / 8)
    assert tanh_saturation(pre_tanh.tanh(), threshold=1.5).item() == pytest.approx(5 / 8)


def test_clip_gradients_returns_the_norm_before_clipping_and_clips_to_max_norm():
    weights, bias = th.zeros(2, 2, requires_grad=True), th.zeros(2, requires_grad=True)
    weights.grad, bias.grad = th.tensor([[3.0, 0.0], [0.0, 0.0]]), th.tensor([0.0, 4.0])
    # sqrt(3^2 + 4^2) = 5, left alone without max_norm
    assert clip_gradients([weights, bias], None).item() == pytest.approx(5.0)
    assert bias.grad.tolist() == [0.0, 4.0]
    assert clip_gradients([weights, bias], 1.0).item() == pytest.approx(5.0)
    assert weights.grad[0, 0].item() == pytest.approx(0.6) and bias.grad[1].item() == pytest.approx(0.8)
    # A gradient already within the bound is not scaled up
    assert clip_gradients([weights, bias], 10.0).item() == pytest.approx(1.0)
    assert bias.grad[1].item() == pytest.approx(0.8)


def reference_episode_values(values, rewards, ended, gamma):
    """Plain Python: per env, (start value, discounted return) of every episode that ended, in order."""
    n_steps, n_envs = values.shape
    finished = []
    for env in range(n_envs):
        start, ret, t = None, 0.0, 0
        for step in range(n_steps):
            if start is None:
                start, ret, t = values[step, env], 0.0, 0
            ret += gamma**t * rewards[step, env]
            t += 1
            if ended[step, env]:
                finished.append((step, env, start, ret))
                start = None
    return finished


@settings(max_examples=40, deadline=None)
@given(
    n_steps=st.integers(1, 30),
    n_envs=st.integers(1, 4),
    end_probability=st.floats(0.0, 0.6),
    gamma=st.floats(0.5, 1.0),
    seed=st.integers(0, 2**16),
)
def test_episode_value_tracker_against_a_plain_python_reference(n_steps, n_envs, end_probability, gamma, seed):
    rng = np.random.default_rng(seed)
    values = rng.normal(size=(n_steps, n_envs))
    rewards = rng.normal(size=(n_steps, n_envs))
    ended = rng.random((n_steps, n_envs)) < end_probability
    tracker = EpisodeValueTracker(n_envs, gamma, th.device("cpu"))
    expected = reference_episode_values(values, rewards, ended, gamma)
    for step in range(n_steps):
        start_sum, return_sum, count = tracker.step(
            th.tensor(values[step], dtype=th.float32), th.tensor(rewards[step], dtype=th.float32), th.tensor(ended[step])
        )
        at_step = [(start, ret) for s, _, start, ret in expected if s == step]
        assert count.item() == len(at_step)
        assert start_sum.item() == pytest.approx(sum(start for start, _ in at_step), abs=1e-4)
        assert return_sum.item() == pytest.approx(sum(ret for _, ret in at_step), abs=1e-4)


def test_normalizer_statistics_against_numpy():
    space = spaces.Dict({"a": spaces.Box(-10, 10, (3,)), "b": spaces.Box(-10, 10, (2,))})
    normalizer = ObservationNormalizer(space)
    rng = np.random.default_rng(0)
    batch = {"a": rng.normal([1.0, -5.0, 0.0], [0.5, 2.0, 3.0], (500, 3)), "b": rng.normal(2.0, 0.1, (500, 2))}
    normalizer.update({key: th.tensor(value, dtype=th.float32) for key, value in batch.items()})
    statistics = {name: value.item() for name, value in normalizer_statistics(normalizer).items()}
    for key, value in batch.items():
        assert statistics[f"obs_mean_abs_max_{key}"] == pytest.approx(np.abs(value.mean(0)).max(), rel=1e-4)
        assert statistics[f"obs_std_min_{key}"] == pytest.approx(value.std(0).min(), rel=1e-3)
        assert statistics[f"obs_std_max_{key}"] == pytest.approx(value.std(0).max(), rel=1e-3)
    single = normalizer_statistics(ObservationNormalizer(spaces.Box(-1, 1, (4,))))
    assert sorted(single) == ["obs_mean_abs_max", "obs_std_max", "obs_std_min"]


def test_device_means_weighted_statistics():
    means = DeviceMeans()
    means.add(loss=th.tensor(1.0))
    means.add(loss=th.tensor(3.0))
    means.add_weighted("episode_return", th.tensor(0.0), th.tensor(0.0))
    assert means.means() == {"loss": 2.0}  # no episode yet: omitted, not 0 or NaN
    means.add_weighted("episode_return", th.tensor(12.0), th.tensor(3.0))
    means.add_weighted("episode_return", th.tensor(8.0), th.tensor(1.0))
    assert means.pop() == {"loss": 2.0, "episode_return": 5.0}
    assert means.means() == {}


@pytest.mark.parametrize("algorithm", [FastTD3, FastSAC])
def test_a_run_logs_every_diagnostic_under_train(algorithm):
    th.set_num_threads(1)
    gamma, length = 0.9, 20
    env = make_vec_env(ConstantRewardEnv, n_envs=4, seed=0, env_kwargs=dict(length=length))
    model = algorithm(
        "MlpPolicy", env, batch_size=64, learning_starts=80, gamma=gamma, v_min=-20.0, v_max=20.0, max_grad_norm=0.5,
        policy_kwargs=dict(net_arch=[32]), seed=0,
    )  # fmt: skip
    logger = RecordingLogger()
    model.set_logger(logger)
    model.learn(400, log_interval=4)
    logged = {name for dump in logger.dumps for name in dump}
    expected = [
        "q_mean", "q_episode_start", "discounted_return", "target_mass_below_support", "target_mass_above_support",
        "actor_tanh_saturation", "critic_grad_norm", "actor_grad_norm", "obs_mean_abs_max", "obs_std_min", "obs_std_max",
    ]  # fmt: skip
    if algorithm is FastTD3:
        expected += ["exploration_std_mean", "exploration_std_min", "exploration_std_max"]
    assert {f"train/{name}" for name in expected} <= logged
    # Every episode lasts `length` steps with reward 1: its discounted return is (1 - gamma^length) / (1 - gamma)
    returns = [dump["train/discounted_return"] for dump in logger.dumps if "train/discounted_return" in dump]
    assert returns and all(value == pytest.approx((1 - gamma**length) / (1 - gamma), rel=1e-5) for value in returns)
    saturation = [dump["train/actor_tanh_saturation"] for dump in logger.dumps if "train/actor_tanh_saturation" in dump]
    assert all(0.0 <= value <= 1.0 for value in saturation)
    if algorithm is FastTD3:
        std = [dump["train/exploration_std_max"] for dump in logger.dumps if "train/exploration_std_max" in dump]
        assert all(model.std_min <= value <= model.std_max for value in std)
    # Gradients were clipped to max_grad_norm (the last step's remain on the parameters)
    for network in (model.critic, model.actor):
        grads = [p.grad for p in network.parameters() if p.grad is not None]
        assert grads and th.linalg.vector_norm(th.cat([g.flatten() for g in grads])).item() <= 0.5 + 1e-5
    assert max(dump.get("train/critic_grad_norm", 0.0) for dump in logger.dumps) > 0.0
