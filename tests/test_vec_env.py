"""The tensor-step protocol and its reference env, BatchedPendulumEnv."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.common.buffers import DeviceReplayBuffer
from sb3_fasttd3.common.vec_env import has_tensor_step
from sb3_fasttd3.envs import BatchedPendulumEnv
from tests.helpers import SMALL_PENDULUM, small_model


def test_dynamics_match_gymnasium_pendulum():
    batch = BatchedPendulumEnv(num_envs=5, seed=0)
    batch.reset()
    references = [gym.make("Pendulum-v1").unwrapped for _ in range(5)]
    for index, reference in enumerate(references):
        reference.reset(seed=index)
        reference.state = np.array([batch._theta[index].item(), batch._theta_dot[index].item()])
    rng = np.random.default_rng(0)
    for _ in range(50):
        actions = rng.uniform(-2.5, 2.5, size=(5, 1)).astype(np.float32)
        obs, rewards, dones, _ = batch.step(actions)
        for index, reference in enumerate(references):
            expected_obs, expected_reward, *_ = reference.step(actions[index])
            np.testing.assert_allclose(obs[index], expected_obs, atol=1e-4)
            assert rewards[index] == pytest.approx(expected_reward, abs=1e-4)
        assert not dones.any()


def test_numpy_api_truncates_with_the_final_observation():
    env = BatchedPendulumEnv(num_envs=3, max_episode_steps=4, seed=1)
    obs = env.reset()
    assert obs.shape == (3, 3) and obs.dtype == np.float32
    returns = np.zeros(3)
    for _ in range(4):
        obs, rewards, dones, infos = env.step(np.zeros((3, 1), dtype=np.float32))
        returns += rewards
        final = th.stack([env._theta.cos(), env._theta.sin(), env._theta_dot], 1).numpy()
    assert dones.all()
    for index, info in enumerate(infos):
        assert info["TimeLimit.truncated"]
        assert info["episode"]["l"] == 4 and info["episode"]["r"] == pytest.approx(returns[index], rel=1e-5)
        # The final observation is kept; the returned one starts the next episode
        assert info["terminal_observation"].shape == (3,)
        assert not np.allclose(info["terminal_observation"], obs[index])
        np.testing.assert_allclose(obs[index], final[index])


def test_protocol_is_detected_on_the_env_class_only():
    env = BatchedPendulumEnv(num_envs=2)
    assert has_tensor_step(env)
    # A wrapper forwards attributes to its env but must not be bypassed
    assert hasattr(VecMonitor(env), "step_tensors") and not has_tensor_step(VecMonitor(env))
    assert not has_tensor_step(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))


def test_tensor_path_and_numpy_path_fill_the_same_buffer():
    models = []
    for env in (
        BatchedPendulumEnv(num_envs=4, max_episode_steps=30, seed=7),
        VecMonitor(BatchedPendulumEnv(num_envs=4, max_episode_steps=30, seed=7)),
    ):
        model = small_model(env, config=SMALL_PENDULUM, seed=3, amp=False)
        model.learn(4 * 50)
        models.append(model)
    tensor_path, numpy_path = models
    assert tensor_path._env_stepper.uses_tensor_step and not numpy_path._env_stepper.uses_tensor_step
    for name in DeviceReplayBuffer._tensor_attributes:
        assert th.equal(getattr(tensor_path.replay_buffer, name), getattr(numpy_path.replay_buffer, name)), name
    assert th.equal(
        tensor_path.replay_buffer.observations["observation"], numpy_path.replay_buffer.observations["observation"]
    )
    assert tensor_path.replay_buffer.dones.any()  # episodes of 30 steps ended
    for a, b in zip(tensor_path.policy.parameters(), numpy_path.policy.parameters()):
        assert th.equal(a, b)
    assert [ep["r"] for ep in tensor_path.ep_info_buffer] == pytest.approx([ep["r"] for ep in numpy_path.ep_info_buffer])


def test_tensor_path_makes_one_host_transfer_per_step(monkeypatch):
    model = small_model(BatchedPendulumEnv(num_envs=4, seed=0), config=SMALL_PENDULUM, learning_starts=10_000)
    calls = []
    original = th.Tensor.cpu
    monkeypatch.setattr(th.Tensor, "cpu", lambda self, *a, **k: calls.append(1) or original(self, *a, **k))
    model.learn(4 * 20)
    monkeypatch.undo()
    # reset() goes through the numpy API once; then one transfer per step (no episode ended in 20 steps)
    assert len(calls) == 1 + 20


class NaNRewardPendulum(BatchedPendulumEnv):
    def _step_tensors(self, actions):
        obs, rewards, terminations, truncations, final_obs = super()._step_tensors(actions)
        if self._elapsed[0] == 5:
            rewards = rewards.clone()
            rewards[2] = float("nan")
        return obs, rewards, terminations, truncations, final_obs


def test_tensor_path_refuses_non_finite_outputs():
    model = FastTD3("MlpPolicy", NaNRewardPendulum(num_envs=3, seed=0), **SMALL_PENDULUM)
    with pytest.raises(ValueError, match="non-finite observation or reward from step_tensors\\(\\) for env index 2"):
        model.learn(300)
    assert th.isfinite(model.replay_buffer.rewards).all()


def test_importing_the_envs_imports_neither_envpool_nor_jax():
    # The backends import their packages when an env is made (sb3_fasttd3.envs.make_envpool_env / make_playground_env)
    code = (
        "import sys, sb3_fasttd3.envs as e; "
        "print(callable(e.make_envpool_env), 'envpool' in sys.modules, 'jax' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.stdout.split() == ["True", "False", "False"], result.stderr[-2000:]
