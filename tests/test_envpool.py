"""The EnvPool backend against step-by-step gymnasium references, and FastTD3 on its asymmetric humanoid."""

import sys

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_fasttd3 import FastTD3
from sb3_fasttd3.envs.envpool import make_envpool_env

envpool = pytest.importorskip("envpool")


def sync_reference(reference, obs: np.ndarray, n_qpos: int) -> None:
    """Put a gymnasium Hopper/HalfCheetah in the state an observation describes (x is not observed: 0)."""
    qpos = np.concatenate([[0.0], obs[: n_qpos - 1]])
    reference.set_state(qpos, obs[n_qpos - 1 :])


# Short HalfCheetah episodes: the chaotic dynamics amplify the float32 rounding of the synced state
@pytest.mark.parametrize("task, n_qpos, max_steps", [("Hopper-v5", 6, 25), ("HalfCheetah-v5", 9, 8)])
def test_transitions_match_gymnasium_step_by_step(task, n_qpos, max_steps):
    n_envs = 3
    env = make_envpool_env(task, n_envs=n_envs, seed=1, max_episode_steps=max_steps)
    references = [gym.make(task).unwrapped for _ in range(n_envs)]
    for reference in references:
        reference.reset(seed=0)
    obs = env.reset_tensors().numpy()
    for index, reference in enumerate(references):
        sync_reference(reference, obs[index], n_qpos)
    # (Re-synced from float32 observations after each reset, hence the 1e-3 tolerances)
    elapsed = np.zeros(n_envs, dtype=int)
    rng = np.random.default_rng(0)
    counts = {"terminated": 0, "truncated": 0}
    for _ in range(120):
        # Large actions make the hopper fall: both terminations and truncations happen
        actions = rng.uniform(-1, 1, size=(n_envs, *env.action_space.shape)).astype(np.float32)
        step = env.step_tensors(th.as_tensor(actions))
        elapsed += 1
        for index, reference in enumerate(references):
            expected_obs, expected_reward, expected_terminated, _, _ = reference.step(actions[index])
            expected_truncated = elapsed[index] >= max_steps and not expected_terminated
            np.testing.assert_allclose(step.final_observations[index].numpy(), expected_obs, rtol=1e-3, atol=1e-3)
            assert step.rewards[index].item() == pytest.approx(expected_reward, rel=1e-3, abs=1e-3)
            assert step.terminations[index].item() == expected_terminated
            assert step.truncations[index].item() == expected_truncated
            if expected_terminated or expected_truncated:
                counts["terminated" if expected_terminated else "truncated"] += 1
                # The reset step was taken inside the adapter: the next observation starts a new episode
                new_obs = step.observations[index].numpy()
                assert not np.allclose(new_obs, expected_obs)
                sync_reference(reference, new_obs, n_qpos)
                elapsed[index] = 0
            else:
                np.testing.assert_allclose(step.observations[index].numpy(), expected_obs, rtol=1e-3, atol=1e-3)
    if task == "Hopper-v5":
        assert counts["terminated"] > 0 and counts["truncated"] > 0
    else:
        assert counts == {"terminated": 0, "truncated": n_envs * (120 // max_steps)}


def test_numpy_api_reports_terminal_observations():
    env = make_envpool_env("HalfCheetah-v5", n_envs=2, seed=0, max_episode_steps=3)
    obs = env.reset()
    assert obs.shape == (2, 17) and obs.dtype == np.float32
    for _ in range(3):
        obs, _, dones, infos = env.step(np.zeros((2, 6), dtype=np.float32))
    assert dones.all()
    for index, info in enumerate(infos):
        assert info["TimeLimit.truncated"] and info["episode"]["l"] == 3
        assert not np.allclose(info["terminal_observation"], obs[index])


def test_bad_requests_name_the_fix(monkeypatch):
    with pytest.raises(ValueError, match=r"Unknown EnvPool task 'Humanoid-v9'; close matches: \[.*'Humanoid-v5'"):
        make_envpool_env("Humanoid-v9", n_envs=2)
    monkeypatch.setitem(sys.modules, "envpool", None)
    with pytest.raises(ImportError, match=r"pip install 'sb3-fasttd3\[envpool\]'"):
        make_envpool_env("Humanoid-v5", n_envs=2)


def test_fasttd3_trains_asymmetric_on_the_t1_humanoid():
    env = make_envpool_env("T1JoystickFlatTerrain-v1", n_envs=4, seed=0)
    model = FastTD3(
        "MultiInputPolicy",
        env,
        batch_size=64,
        learning_starts=40,
        gamma=0.97,
        v_min=-10.0,
        v_max=10.0,
        policy_kwargs=dict(net_arch=[64, 64]),
        seed=0,
    )
    assert (model.policy.actor_keys, model.policy.critic_only_keys) == (["state"], ["privileged_state"])
    model.learn(200)
    assert model._env_stepper.uses_tensor_step and model._n_updates == 2 * (200 - 40) // 4
    assert model.actor.mu[0].in_features == 85 and model.critic.q_networks[0][0].in_features == 85 + 180 + 23
    action, _ = model.predict({"state": np.zeros(85, dtype=np.float32)}, deterministic=True)
    assert action.shape == (23,)
