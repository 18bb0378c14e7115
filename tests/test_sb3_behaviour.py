"""SB3's generic behaviours with FastTD3 in place of TD3 and FastSAC in place of SAC (in the patterns of SB3's tests)."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common.buffers import DeviceReplayBuffer

# (tests/test_sb3_parity.py imports space_env from here)
from tests.envs import pendulum, space_env
from tests.helpers import SMALL, SMALL_SPACE_ENV, actor_input_size, assert_same_state, both_algorithms, small_model

# ---------------------------------------------------------------------------------------- action noise


@both_algorithms
@pytest.mark.parametrize("noise_class", [NormalActionNoise, OrnsteinUhlenbeckActionNoise])
def test_deterministic_training_with_action_noise(noise_class, algorithm):
    # SB3's test_deterministic_training_common: same seed, same action noise, identical parameters
    params = []
    for _ in range(2):
        noise = noise_class(np.zeros(1), 0.1 * np.ones(1))
        model = small_model(pendulum(seed=3), algorithm, seed=3, learning_starts=20, action_noise=noise)
        model.learn(120)
        params.append(model.get_parameters())
    assert_same_state(params[0], params[1])


def test_action_noise_replaces_the_per_env_noise():
    # A noise of mean 0.3 and no spread: every rollout action is clip(actor(obs) + 0.3) (an actor
    # that does not change: no gradient step, no running normalisation)
    noise = NormalActionNoise(0.3 * np.ones(1), np.zeros(1))
    fixed = dict(learning_starts=0, gradient_steps=0, normalize_obs=False, **SMALL)
    model = FastTD3("MlpPolicy", pendulum(n_envs=3), seed=0, action_noise=noise, **fixed)
    model.learn(30)
    buffer = model.replay_buffer
    obs = buffer.observations["observation"][:, :10].reshape(-1, 3)
    with th.no_grad():
        expected = (model.policy._predict(obs) + 0.3).clamp(-1, 1)
    assert th.allclose(buffer.actions[:, :10].reshape(-1, 1), expected, atol=1e-6)
    # Without action noise, the per-env scales perturb the actions
    model = FastTD3("MlpPolicy", pendulum(n_envs=3), seed=0, **fixed)
    model.learn(30)
    with th.no_grad():
        deterministic = model.policy._predict(model.replay_buffer.observations["observation"][:, :10].reshape(-1, 3))
    assert not th.allclose(model.replay_buffer.actions[:, :10].reshape(-1, 1), deterministic, atol=1e-3)


@both_algorithms
def test_action_noise_is_reset_for_finished_envs(algorithm):
    noise = OrnsteinUhlenbeckActionNoise(np.zeros(1), 0.2 * np.ones(1))
    model = small_model(pendulum(n_envs=2), algorithm, learning_starts=0, action_noise=noise)
    model.learn(2 * 200)  # one Pendulum episode per env: both noises reset when it ends
    assert all(np.array_equal(process.noise_prev, np.zeros(1)) for process in model.action_noise.noises)


# ---------------------------------------------------------------------------------------- arguments


@both_algorithms
def test_tau_zero_leaves_the_targets_unchanged(algorithm):
    model = small_model(algorithm=algorithm, learning_starts=0, tau=0.0)
    before = [p.clone() for p in model.critic_target.parameters()]
    model.learn(60)
    assert model._n_updates > 0
    assert all(th.equal(a, b) for a, b in zip(before, model.critic_target.parameters()))
    assert any(not th.equal(a, b) for a, b in zip(before, model.critic.parameters()))


class BiggerBuffer(DeviceReplayBuffer):
    def __init__(self, *args, tag: str = "", **kwargs):
        super().__init__(*args, **kwargs)
        self.tag = tag


@both_algorithms
def test_replay_buffer_class_kwargs_and_memory_option(algorithm):
    model = algorithm(
        "MlpPolicy", pendulum(), learning_starts=0, replay_buffer_class=BiggerBuffer, replay_buffer_kwargs=dict(tag="x"),
        optimize_memory_usage=True, **SMALL,
    )  # fmt: skip
    model.learn(20)
    assert isinstance(model.replay_buffer, BiggerBuffer) and model.replay_buffer.tag == "x"
    assert model.optimize_memory_usage is True  # stored as given: the device buffer stores each observation once anyway
    with pytest.raises(ValueError, match="replay_buffer_class must be DeviceReplayBuffer or a subclass of it"):
        algorithm("MlpPolicy", "NoSuchEnv-v0", replay_buffer_class=ReplayBuffer)
    with pytest.raises(ValueError, match=r"replay_buffer_kwargs must not set \['n_steps'\]"):
        algorithm("MlpPolicy", "NoSuchEnv-v0", replay_buffer_kwargs=dict(n_steps=3))
    with pytest.raises(ValueError, match=r"arguments \['tag'\] that DeviceReplayBuffer does not take"):
        algorithm("MlpPolicy", "NoSuchEnv-v0", replay_buffer_kwargs=dict(tag="x"))
    # SB3's handle_timeout_termination=False (truncations as terminations) is accepted; a non-bool is not
    with pytest.raises(ValueError, match=r"handle_timeout_termination must be True .* or False .*, got 'no'"):
        algorithm("MlpPolicy", "NoSuchEnv-v0", replay_buffer_kwargs=dict(handle_timeout_termination="no"))


# ---------------------------------------------------------------------------------------- spaces


@both_algorithms
def test_multi_dimensional_box_actions(algorithm):
    action_space = spaces.Box(-2.0, 1.0, (2, 2), np.float32)
    model = small_model(space_env(spaces.Box(-1, 1, (3,), np.float32), action_space), algorithm, config=SMALL_SPACE_ENV)
    model.learn(64)  # SpaceEnv asserts that every action has the space's shape and bounds
    single, _ = model.predict(np.zeros(3, np.float32), deterministic=True)
    batch, _ = model.predict(np.zeros((5, 3), np.float32), deterministic=True)
    assert single.shape == (2, 2) and batch.shape == (5, 2, 2)
    assert model.replay_buffer.actions.shape[-1] == 4
    assert action_space.contains(model.actor.predict(np.zeros(3, np.float32))[0])


@both_algorithms
@pytest.mark.parametrize(
    "observation_space, features",
    [
        (spaces.Discrete(5), 5),
        (spaces.MultiDiscrete([3, 4]), 7),
        (spaces.MultiBinary(6), 6),
        (spaces.Box(-1, 1, (2, 3), np.float32), 6),
    ],
)
def test_discrete_binary_and_multi_dimensional_observations(observation_space, features, algorithm):
    model = small_model(space_env(observation_space), algorithm, config=SMALL_SPACE_ENV)
    assert actor_input_size(model) == features  # one-hot / flattened, as SB3 preprocesses them
    model.learn(64)
    obs = observation_space.sample()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (2,)
    # Only Box parts are standardised: one-hot and binary inputs stay in [0, 1]
    assert set(model.policy.obs_normalizer.normalizers) == (
        {"observation"} if isinstance(observation_space, spaces.Box) else set()
    )


@both_algorithms
def test_dict_observations_with_mixed_subspaces(tmp_path, algorithm):
    observation_space = spaces.Dict(
        {
            "position": spaces.Box(-1, 1, (3,), np.float32),
            "mode": spaces.Discrete(3),
            "flags": spaces.MultiBinary(2),
            "grid": spaces.MultiDiscrete([2, 3]),
        }
    )
    model = small_model(space_env(observation_space), algorithm, config=SMALL_SPACE_ENV)
    assert model.policy.actor_keys == list(observation_space.spaces) and model.policy.critic_only_keys == []
    assert actor_input_size(model) == 3 + 3 + 2 + 5
    model.learn(64)
    model.save(tmp_path / "model.zip")
    loaded = algorithm.load(tmp_path / "model.zip")
    obs = {key: np.stack([space.sample() for _ in range(4)]) for key, space in observation_space.spaces.items()}
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])


@both_algorithms
def test_unsupported_spaces_are_refused_as_sb3_refuses_them(algorithm):
    # SB3's check of supported action spaces raises an AssertionError: so do FastTD3 and FastSAC, with their own wording
    for error_type in (AssertionError, ValueError):
        with pytest.raises(
            error_type, match=rf"{algorithm.__name__} needs a continuous \(Box\) action space, got Discrete\(2\)"
        ):
            algorithm("MlpPolicy", "CartPole-v1")
    tuple_space = spaces.Tuple((spaces.Box(-1, 1, (2,)), spaces.Discrete(2)))
    with pytest.raises(AssertionError, match="takes Box, Discrete, MultiDiscrete and MultiBinary observations"):
        algorithm("MlpPolicy", space_env(tuple_space))


# ---------------------------------------------------------------------------------------- Dict keys


@both_algorithms
def test_a_state_key_alone_hides_nothing_from_the_actor(algorithm):
    # Only the whole simulator pair (state + privileged_state) makes a key critic-only
    observation_space = spaces.Dict(
        {"state": spaces.Box(-1, 1, (3,), np.float32), "goal": spaces.Box(-1, 1, (2,), np.float32)}
    )
    model = small_model(space_env(observation_space), algorithm, config=SMALL_SPACE_ENV)
    assert model.policy.actor_keys == ["goal", "state"] and model.policy.critic_only_keys == []
    model.learn(64)
    obs = {"state": np.zeros((8, 3), np.float32), "goal": np.random.default_rng(0).uniform(-1, 1, (8, 2)).astype(np.float32)}
    other_goal = {**obs, "goal": -obs["goal"]}
    assert not np.allclose(model.predict(obs, deterministic=True)[0], model.predict(other_goal, deterministic=True)[0])


@both_algorithms
def test_the_convention_pair_makes_its_second_key_critic_only_and_says_so(capsys, algorithm):
    observation_space = spaces.Dict(
        {
            "policy": spaces.Box(-1, 1, (3,), np.float32),
            "critic": spaces.Box(-1, 1, (4,), np.float32),
            "command": spaces.Box(-1, 1, (2,), np.float32),
        }
    )
    model = small_model(space_env(observation_space), algorithm, config=SMALL_SPACE_ENV, verbose=1)
    assert model.policy.actor_keys == ["command", "policy"] and model.policy.critic_only_keys == ["critic"]
    assert (
        "the actor sees the keys ['command', 'policy']; the critic sees them and ['critic'] (the policy/critic convention)"
        in (capsys.readouterr().out)
    )


# ---------------------------------------------------------------------------------------- policies


class BatchNormExtractor(BaseFeaturesExtractor):
    def __init__(self, observation_space: spaces.Box, features_dim: int = 8):
        super().__init__(observation_space, features_dim)
        self.net = th.nn.Sequential(th.nn.Linear(observation_space.shape[0], features_dim), th.nn.BatchNorm1d(features_dim))

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.net(observations)


def batch_norm_stats(module) -> list[th.Tensor]:
    return [buffer.clone() for name, buffer in module.named_buffers() if "running_" in name and "features_extractor" in name]


@both_algorithms
def test_custom_features_extractor_with_batch_norm_changes_its_statistics_only_in_training(algorithm):
    # As SB3's test_bn_running_stats_update: rollouts (eval mode) leave them, training steps change them
    policy_kwargs = dict(
        net_arch=[32], features_extractor_class=BatchNormExtractor, features_extractor_kwargs=dict(features_dim=8)
    )
    model = small_model(algorithm=algorithm, learning_starts=40, policy_kwargs=policy_kwargs)
    actor_stats, critic_stats = batch_norm_stats(model.actor), batch_norm_stats(model.critic)
    model.learn(40)  # rollouts only (random actions, then the first policy actions), no gradient step
    model.predict(np.random.randn(16, 3).astype(np.float32))
    assert all(th.equal(a, b) for a, b in zip(actor_stats, batch_norm_stats(model.actor)))
    assert all(th.equal(a, b) for a, b in zip(critic_stats, batch_norm_stats(model.critic)))
    model.learn(20, reset_num_timesteps=False)
    assert model._n_updates > 0
    assert not all(th.equal(a, b) for a, b in zip(actor_stats, batch_norm_stats(model.actor)))
    assert not all(th.equal(a, b) for a, b in zip(critic_stats, batch_norm_stats(model.critic)))
    # The targets hold the critics' statistics (copied, as SB3's TD3 does)
    assert all(th.equal(a, b) for a, b in zip(batch_norm_stats(model.critic), batch_norm_stats(model.critic_target)))
    assert not model.critic_target.training


@both_algorithms
def test_shared_features_extractor_is_trained_by_the_actor_only(algorithm):
    policy_kwargs = dict(net_arch=[32], features_extractor_class=BatchNormExtractor, share_features_extractor=True)
    model = small_model(algorithm=algorithm, learning_starts=0, policy_kwargs=policy_kwargs)
    assert model.critic.features_extractor is model.actor.features_extractor
    critic_optimized = {id(p) for group in model.critic.optimizer.param_groups for p in group["params"]}
    assert not critic_optimized & {id(p) for p in model.actor.features_extractor.parameters()}
    before = [p.clone() for p in model.actor.features_extractor.parameters()]
    model.learn(40)
    assert any(not th.equal(a, b) for a, b in zip(before, model.actor.features_extractor.parameters()))
    with pytest.raises(ValueError, match="share_features_extractor=True needs the critic to see the actor's keys only"):
        observation_space = spaces.Dict({"state": spaces.Box(-1, 1, (3,)), "privileged_state": spaces.Box(-1, 1, (3,))})
        small_model(
            space_env(observation_space), algorithm, config=SMALL_SPACE_ENV, policy_kwargs=dict(share_features_extractor=True)
        )


@both_algorithms
def test_actor_predict_policy_predict_and_policy_save_load(tmp_path, algorithm):
    model = small_model(algorithm=algorithm, learning_starts=20)
    model.learn(60)
    obs = np.random.default_rng(1).normal(size=(6, 3)).astype(np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(model.actor.predict(obs, deterministic=True)[0], expected)
    assert np.array_equal(model.policy.predict(obs, deterministic=True)[0], expected)
    model.policy.set_training_mode(True)
    assert model.actor.training and model.critic.training and not model.critic_target.training
    model.policy.set_training_mode(False)
    assert not model.actor.training and not model.critic.training
    model.policy.save(tmp_path / "policy.pth")
    policy = type(model.policy).load(tmp_path / "policy.pth")
    assert_same_state(model.policy.state_dict(), policy.state_dict())
    assert np.array_equal(policy.predict(obs, deterministic=True)[0], expected)


@both_algorithms
def test_multi_env_with_many_envs(algorithm):
    env = make_vec_env("Pendulum-v1", n_envs=8, seed=0)
    model = small_model(env, algorithm, learning_starts=16)
    model.learn(160)
    assert model.replay_buffer.observations["observation"].shape[:2] == (8, model.buffer_size // 8)
    assert model._n_updates == 2 * (160 - 16) // 8
