"""SB3 behaviours its own generic tests found missing (issue 31): actor save/load, handle_timeout_termination=False,
and a message for TD3's ``actor_target``."""

import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_fasttd3 import FastSAC, FastTD3
from sb3_fasttd3.common.buffers import DeviceReplayBuffer
from tests.envs import pendulum, space_env
from tests.helpers import SMALL, both_algorithms

# ---------------------------------------------------------------------------------------- policy and actor save/load


@both_algorithms
@pytest.mark.parametrize(
    "setting",
    [
        dict(),
        dict(simnorm=8),
        dict(simnorm=8, simnorm_layer_norm=False),
        dict(network="simbav2", net_arch=[16], simnorm=8),
        dict(dict_obs=True),
    ],
    ids=["mlp", "mlp-simnorm", "mlp-simnorm-format-3", "simbav2-simnorm", "dict-asymmetric"],
)
def test_actor_and_policy_save_load(tmp_path, algorithm, setting):
    """SB3's test_save_load_policy: ``actor.save`` / ``Actor.load`` and ``policy.save`` / ``Policy.load`` answer the same."""
    setting = dict(setting)
    if setting.pop("dict_obs", False):
        box = spaces.Box(-1.0, 1.0, (3,), np.float32)
        env = space_env(spaces.Dict({"state": box, "privileged_state": box, "extra": spaces.Discrete(3)}))
        policy = "MultiInputPolicy"
    else:
        env, policy = pendulum(), "MlpPolicy"
    kwargs = {**SMALL, "policy_kwargs": {**SMALL["policy_kwargs"], **setting}}
    model = algorithm(policy, env, seed=0, learning_starts=16, **kwargs)
    model.learn(48)  # (the normaliser's statistics are no longer the initial ones)
    observations = {key: np.stack(values) for key, values in _samples(env.observation_space, 7).items()}
    if not isinstance(env.observation_space, spaces.Dict):
        observations = observations["obs"]

    for network in (model.actor, model.policy):
        path = tmp_path / f"{type(network).__name__}.pkl"
        network.save(path)
        loaded = type(network).load(path)
        assert type(loaded) is type(network)
        assert loaded.state_dict().keys() == network.state_dict().keys()
        for key, value in network.state_dict().items():
            assert th.equal(loaded.state_dict()[key], value), key
        expected, _ = network.predict(observations, deterministic=True)
        actions, _ = loaded.predict(observations, deterministic=True)
        np.testing.assert_array_equal(actions, expected)
    # The actor alone answers as the policy
    np.testing.assert_array_equal(
        model.actor.predict(observations, deterministic=True)[0], model.policy.predict(observations, deterministic=True)[0]
    )


def _samples(space: spaces.Space, n: int) -> dict[str, list]:
    space.seed(1)
    if isinstance(space, spaces.Dict):
        draws = [space.sample() for _ in range(n)]
        return {key: [draw[key] for draw in draws] for key in space.spaces}
    return {"obs": [space.sample() for _ in range(n)]}


# ---------------------------------------------------------------------------------------- handle_timeout_termination

GAMMA = 0.9
#: Per env, per step: (reward, terminated, truncated); each env ends with an open episode
FLAGS = [
    [(1.0, False, False), (2.0, False, True), (3.0, False, False), (4.0, True, False), (5.0, False, False),
     (6.0, False, False), (7.0, False, True), (8.0, True, True), (9.0, False, False), (10.0, False, False)],
    [(0.5, False, True), (1.5, False, False), (2.5, False, False), (3.5, False, True), (4.5, True, False),
     (5.5, False, False), (6.5, False, False), (7.5, False, False), (8.5, False, True), (9.5, False, False)],
]  # fmt: skip


def expected_returns(steps, n_steps: int, handle_timeout_termination: bool) -> list[tuple[float, float]]:
    """
    Plain Python: the n-step return and bootstrap discount of each transition of one env. A return stops after
    an episode's last step or at the latest observation; its discount is ``gamma ** k``, 0 after a termination,
    and after a truncation too with ``handle_timeout_termination=False`` (SB3: truncations as terminations).
    """
    answers = []
    for start in range(len(steps)):
        total, k = 0.0, 0
        for reward, terminated, truncated in steps[start : start + n_steps]:
            total += GAMMA**k * reward
            k += 1
            if terminated or truncated:
                break
        no_bootstrap = terminated or (truncated and not handle_timeout_termination)
        answers.append((total, 0.0 if no_bootstrap else GAMMA**k))
    return answers


@pytest.mark.parametrize("n_steps", [1, 3])
@pytest.mark.parametrize("handle_timeout_termination", [True, False])
def test_handle_timeout_termination_sets_the_discount_of_truncations(handle_timeout_termination, n_steps):
    """SB3's handle_timeout_termination=False: a truncated transition's discount is 0, as a termination's."""
    n_envs, dim = len(FLAGS), 2
    buffer = DeviceReplayBuffer(
        64,
        spaces.Box(-10.0, 10.0, (dim,), np.float32),
        spaces.Box(-1.0, 1.0, (1,), np.float32),
        device="cpu",
        n_envs=n_envs,
        n_steps=n_steps,
        gamma=GAMMA,
        handle_timeout_termination=handle_timeout_termination,
    )
    assert buffer.handle_timeout_termination is handle_timeout_termination
    for t in range(len(FLAGS[0])):
        rewards, terminated, truncated = (th.tensor([FLAGS[env][t][i] for env in range(n_envs)]) for i in range(3))
        obs = th.full((n_envs, dim), float(t))
        buffer.store(obs, obs + 1, th.zeros(n_envs, 1), rewards, terminated.bool(), truncated.bool())

    # Every slot of every env once: the transitions are the slots of weight 1, in the order they were stored
    slots = th.arange(int(buffer._head.max())).repeat(n_envs, 1)
    samples = buffer._get_samples(slots)
    weights = samples.weights.view(n_envs, -1)
    for env in range(n_envs):
        real = weights[env] == 1
        returns = samples.rewards.view(n_envs, -1)[env][real].tolist()
        discounts = samples.discounts.view(n_envs, -1)[env][real].tolist()
        expected = expected_returns(FLAGS[env], n_steps, handle_timeout_termination)
        assert len(returns) == len(expected)
        assert returns == pytest.approx([total for total, _ in expected], rel=1e-6)
        assert discounts == pytest.approx([discount for _, discount in expected], rel=1e-6, abs=1e-7)
        truncations = [t for t, (_, terminated, truncated) in enumerate(FLAGS[env]) if truncated and not terminated]
        assert truncations and all((discounts[t] == 0.0) is not handle_timeout_termination for t in truncations)


@both_algorithms
def test_handle_timeout_termination_false_is_accepted(algorithm):
    """SB3's test_warn_buffer passes replay_buffer_kwargs=dict(handle_timeout_termination=False)."""
    model = algorithm(
        "MlpPolicy", pendulum(), learning_starts=16, replay_buffer_kwargs=dict(handle_timeout_termination=False), **SMALL
    )
    model.learn(32)
    assert model.replay_buffer.handle_timeout_termination is False
    with pytest.raises(ValueError, match=r"handle_timeout_termination must be True .* or False"):
        algorithm("MlpPolicy", "NoSuchEnv-v0", replay_buffer_kwargs=dict(handle_timeout_termination="no"))


class InfiniteHorizonEnv(gym.Env):
    """SB3's tests/test_gae.py env: reward 1 at every step, never terminates (a TimeLimit truncates it)."""

    observation_space = spaces.Discrete(4)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = 0
        return self.state, {}

    def step(self, action):
        self.state = (self.state + 1) % 4
        return self.state, 1.0, False, False, {}


@pytest.mark.slow
@both_algorithms
@pytest.mark.parametrize("handle_timeout_termination", [True, False])
def test_infinite_horizon_value(algorithm, handle_timeout_termination):
    """
    SB3's test_gae.py::test_infinite_horizon through the package's critic API: bootstrapping truncations, the critic
    learns the infinite-horizon value 1 / (1 - gamma) = 50 of the first state; treating them as terminations (SB3's
    handle_timeout_termination=False), a value the 8-step horizon keeps near 7 (TD3's fixed point: 7.2).
    """
    gamma = 0.98
    model = algorithm(
        "MlpPolicy",
        gym.wrappers.TimeLimit(InfiniteHorizonEnv(), 8),
        gamma=gamma,
        seed=1,
        policy_kwargs=dict(net_arch=[16], n_critics=1),
        replay_buffer_kwargs=dict(handle_timeout_termination=handle_timeout_termination),
        tau=0.5,
        learning_rate=0.01,
        learning_starts=0,
        batch_size=256,
    )
    model.learn(500)
    obs = model.policy.obs_normalizer(model.policy.obs_to_tensor(0)[0])
    with th.no_grad():
        value = model.critic.q_values(obs, model.actor(obs))[0].item()
    if handle_timeout_termination:
        assert abs(value - 1 / (1 - gamma)) < 1.0
    else:
        assert value < 10.0


@both_algorithms
def test_tensorboard_run_folders(tmp_path, algorithm):
    """SB3's test_tensorboard.py::test_tensorboard with the default run name, the algorithm's (FastTD3_1, not TD3_1)."""
    model = algorithm("MlpPolicy", pendulum(n_envs=1), tensorboard_log=str(tmp_path), learning_starts=50, **SMALL)
    model.learn(100)
    model.learn(100, reset_num_timesteps=False)
    assert (tmp_path / f"{algorithm.__name__}_1").is_dir()
    assert not (tmp_path / f"{algorithm.__name__}_2").exists()
    model.learn(100, tb_log_name="tb_multiple_runs")
    model.learn(100, tb_log_name="tb_multiple_runs")
    assert (tmp_path / "tb_multiple_runs_1").is_dir() and (tmp_path / "tb_multiple_runs_2").is_dir()


# ---------------------------------------------------------------------------------------- actor_target


@pytest.mark.parametrize(
    "algorithm, message",
    [
        (FastTD3, r"FastTD3 has no target actor.*online actor \(model.actor\) with target policy smoothing"),
        (FastSAC, r"FastSAC has no target actor.*a' ~ pi\(.\|s'\) from the online actor \(model.actor\)"),
    ],
    ids=["FastTD3", "FastSAC"],
)
def test_actor_target_says_there_is_none(tmp_path, algorithm, message):
    model = algorithm("MlpPolicy", pendulum(), learning_starts=16, **SMALL)
    with pytest.raises(AttributeError, match=message) as error:
        model.actor_target  # noqa: B018
    assert "model.critic_target" in str(error.value)
    assert not hasattr(model, "actor_target")
    model.save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        assert b"actor_target" not in archive.read("data")
    loaded = algorithm.load(tmp_path / "model.zip")
    assert "actor_target" not in vars(loaded)
    with pytest.raises(AttributeError, match=message):
        loaded.actor_target  # noqa: B018
