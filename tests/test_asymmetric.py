"""Dict observations: asymmetric actor-critic (critic-only privileged keys) and symmetric dicts."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.env_util import make_vec_env

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common.policies import resolve_observation_keys

# (tests/test_regression.py and tests/fixtures/make_checkpoints.py import noisy_pendulum from here)
from tests.envs import ImageDictEnv, NoisyPendulum, TransitionRecorder, noisy_pendulum, recorded
from tests.helpers import SMALL_PENDULUM, actor_input_size, assert_learns, both_algorithms, reference_n_step, small_model


def test_key_resolution():
    def space(*keys):
        return spaces.Dict({key: spaces.Box(-1, 1, (2,)) for key in keys})

    assert resolve_observation_keys(spaces.Box(-1, 1, (3,)), None, None) == (None, [])
    assert resolve_observation_keys(space("state", "privileged_state"), None, None) == (["state"], ["privileged_state"])
    assert resolve_observation_keys(space("policy", "critic"), None, None) == (["policy"], ["critic"])
    assert resolve_observation_keys(space("a", "b"), None, None) == (["a", "b"], [])  # symmetric
    # A convention applies only when its whole pair is present; the other keys feed both networks
    assert resolve_observation_keys(space("goal", "state"), None, None) == (["goal", "state"], [])
    assert resolve_observation_keys(space("critic", "command"), None, None) == (["command", "critic"], [])
    assert resolve_observation_keys(space("goal", "privileged_state", "state"), None, None) == (
        ["goal", "state"],
        ["privileged_state"],
    )
    assert resolve_observation_keys(space("a", "b", "c"), ["a"], None) == (["a"], ["b", "c"])
    assert resolve_observation_keys(space("a", "b", "c"), None, ["c"]) == (["a", "b"], ["c"])
    with pytest.raises(ValueError, match=r"\['nope'\] are not in the observation space"):
        resolve_observation_keys(space("a", "b"), ["nope"], None)
    with pytest.raises(ValueError, match=r"\['a'\] are given both"):
        resolve_observation_keys(space("a", "b"), ["a"], ["a", "b"])
    with pytest.raises(ValueError, match="The actor needs at least one observation key"):
        resolve_observation_keys(space("a", "b"), None, ["a", "b"])
    with pytest.raises(ValueError, match="need a Dict observation space"):
        resolve_observation_keys(spaces.Box(-1, 1, (3,)), ["a"], None)


@both_algorithms
def test_actor_never_sees_critic_only_keys(algorithm):
    model = small_model(noisy_pendulum(), algorithm, config=SMALL_PENDULUM)
    assert (model.policy.actor_keys, model.policy.critic_only_keys) == (["state"], ["privileged_state"])
    model.learn(200)
    # Inputs: the actor reads 3 features, the critic 3 + 3 (+1 action)
    assert actor_input_size(model) == 3 and model.critic.q_networks[0][0].in_features == 7
    # Each key has its own running statistics
    assert all(model.policy.obs_normalizer.normalizers[key].count > 0 for key in ("state", "privileged_state"))
    obs = {"state": np.random.randn(16, 3).astype(np.float32), "privileged_state": np.random.randn(16, 3).astype(np.float32)}
    actions, _ = model.predict(obs, deterministic=True)
    perturbed = {"state": obs["state"], "privileged_state": obs["privileged_state"] * 100 + 7}
    assert np.array_equal(model.predict(perturbed, deterministic=True)[0], actions)
    # Deployment: the privileged key may be absent altogether
    assert np.array_equal(model.predict({"state": obs["state"]}, deterministic=True)[0], actions)
    # ...while the critic does depend on it
    obs_tensor = {key: th.as_tensor(value) for key, value in obs.items()}
    perturbed_tensor = {key: th.as_tensor(value) for key, value in perturbed.items()}
    q = model.critic.q_values(model.policy.obs_normalizer(obs_tensor), th.as_tensor(actions) / 2)
    q_perturbed = model.critic.q_values(model.policy.obs_normalizer(perturbed_tensor), th.as_tensor(actions) / 2)
    assert not th.allclose(q, q_perturbed)


def test_buffer_stores_each_key_once_and_samples_the_n_step_transitions_of_every_key():
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0, wrapper_class=lambda env: TransitionRecorder(NoisyPendulum(env)))
    model = small_model(env, config=SMALL_PENDULUM, n_steps=3)  # noisy_pendulum(), recorded
    model.learn(120)
    buffer = model.replay_buffer
    stored = buffer.observations
    assert set(stored) == {"state", "privileged_state"}
    assert all(tensor.shape[:2] == (2, buffer.buffer_size) for tensor in stored.values())
    # Each sampled transition against the env's own record: both keys of its observation and of its observation
    # n_steps later, the discounted sum of its rewards until then, and the discount gamma^n_steps (fewer for the
    # newest transitions, and where learn()'s reset interrupted the episodes)
    histories = recorded(env)
    index_of = {tuple(obs["state"].tolist()): (env_index, i) for env_index, history in enumerate(histories)
                for i, obs in enumerate(history.observations)}  # fmt: skip
    samples = buffer.sample(2 * 500)
    checked = set()
    for row in th.nonzero(samples.weights == 1.0).flatten().tolist():
        env_index, index = index_of[tuple(samples.observations["state"][row].tolist())]
        history = histories[env_index]
        expected_return, next_index, expected_discount = reference_n_step(history.transitions, index, 3, model.gamma)
        for key in ("state", "privileged_state"):
            assert np.array_equal(samples.observations[key][row].numpy(), history.observations[index][key])
            assert np.array_equal(samples.next_observations[key][row].numpy(), history.next_observations[next_index][key])
        assert samples.rewards[row].item() == pytest.approx(expected_return, rel=1e-5, abs=1e-4)
        assert samples.discounts[row].item() == pytest.approx(expected_discount, rel=1e-6)
        checked.add((env_index, index))
    # Every transition was drawn (60 per env), all but the two newest of each env with a whole n-step target
    assert len(checked) == 2 * 60
    discounts = [reference_n_step(history.transitions, i, 3, model.gamma)[2] for history in histories for i in range(60)]
    assert discounts.count(model.gamma**3) == 2 * 58


def test_symmetric_dict_observations():
    def env_fn():
        return gym.wrappers.TransformObservation(
            gym.make("Pendulum-v1"),
            lambda obs: {"angle": obs[:2], "velocity": obs[2:]},
            spaces.Dict({"angle": spaces.Box(-1, 1, (2,)), "velocity": spaces.Box(-8, 8, (1,))}),
        )

    model = small_model(make_vec_env(env_fn, n_envs=2, seed=0), config=SMALL_PENDULUM)
    assert model.policy.actor_keys == ["angle", "velocity"] and model.policy.critic_only_keys == []
    assert set(model.policy.obs_normalizer.normalizers) == {"angle", "velocity"}
    model.learn(100)
    assert model.predict({"angle": np.zeros(2, np.float32), "velocity": np.zeros(1, np.float32)})[0].shape == (1,)


@both_algorithms
def test_save_load_keeps_keys_and_normalizers(tmp_path, algorithm):
    model = small_model(noisy_pendulum(), algorithm, config=SMALL_PENDULUM)
    model.learn(100)
    model.save(tmp_path / "model.zip")
    loaded = algorithm.load(tmp_path / "model.zip")
    assert (loaded.policy.actor_keys, loaded.policy.critic_only_keys) == (["state"], ["privileged_state"])
    for key, value in model.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[key]), key


def test_bad_dict_spaces_are_refused_naming_the_key():
    with pytest.raises(ValueError, match="Image observations are not supported yet by FastTD3 \\('camera'"):
        FastTD3("MultiInputPolicy", ImageDictEnv())
    with pytest.raises(ValueError, match=r"\['proprio'\] are not in the observation space"):
        FastTD3("MultiInputPolicy", noisy_pendulum(), policy_kwargs=dict(actor_keys=["proprio"]))
    with pytest.raises(ValueError, match="The actor needs at least one observation key"):
        FastTD3("MultiInputPolicy", noisy_pendulum(), policy_kwargs=dict(critic_only_keys=["state", "privileged_state"]))


@pytest.mark.slow
def test_asymmetric_agent_learns_from_a_noisy_actor_observation():
    # The actor sees the pendulum through noise (std 0.2 on cos, sin and the velocity); the critic sees the true state
    model = FastTD3(
        "MultiInputPolicy",
        noisy_pendulum(n_envs=16, seed=0),
        seed=0,
        batch_size=512,
        v_min=-1600.0,
        v_max=0.0,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], qf=[256, 256])),
    )
    assert_learns(model, lambda seed: noisy_pendulum(n_envs=10, seed=seed), seed=0, threshold=-400.0)
